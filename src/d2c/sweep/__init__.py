"""Sweeps: every combination of tasks x methods x seeds trained (and evaluated) as one job each, on Ray.

``d2c sweep SWEEP.toml --out DIR [--address ADDR]``. The parts:

- :mod:`d2c.sweep.spec`: the sweep file (``[grid]``, ``[train]``, ``[evaluate]``),
  checked whole before anything runs, and the jobs it defines;
- :mod:`d2c.sweep.job`: one job inside a Ray worker: exactly ``d2c train`` (and
  ``d2c evaluate``) with the sweep's options, into ``DIR/runs/<task>-<method>-s<seed>/``;
- :mod:`d2c.sweep.runner`: the driver: which jobs are finished, which resume, the
  Ray tasks, the progress bar, ``DIR/sweep.json``;
- :mod:`d2c.sweep.report`: ``DIR/sweep.md`` and the noise figures.

Ray is an optional dependency (``pip install "d2c[distributed]"``); everything
but the runner's Ray calls works without it.
"""

from d2c.sweep.spec import Job, Sweep, SweepError, load_sweep

__all__ = ["Job", "Sweep", "SweepError", "load_sweep"]
