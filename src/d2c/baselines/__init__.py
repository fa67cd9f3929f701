"""Reinforcement-learning baselines on d2c tasks (optional extra ``d2c[baselines]``).

- :mod:`d2c.baselines.presets`: the algorithms (ddpg, td3, sac), the ``paper`` and ``tuned``
  presets and :class:`RLConfig`, the flat settings of one run;
- :mod:`d2c.baselines.rl`: :func:`train_rl`, one run budgeted in env steps, checkpointed in
  chunks and continued across invocations; :func:`load_agent`;
- :mod:`d2c.baselines.rl_state`: what a checkpoint holds beyond SB3's model.zip;
- :mod:`d2c.baselines.common`: the dependency check, reward scale, greedy episodes, the actor
  as a policy for :func:`d2c.evaluate.evaluate`.
"""
