"""Reinforcement-learning baselines on d2c tasks (optional extra ``d2c[baselines]``).

- :mod:`d2c.baselines.ddpg`: DDPG with Stable-Baselines3, the paper's baseline.
"""
