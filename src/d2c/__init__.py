"""d2c: Decoupled Data-based Control for MuJoCo models.

The pieces, each a small module:
- ``d2c.system``: the black-box simulator (batched rollouts, tangent-space states);
- ``d2c.task`` / ``d2c.tasks``: task definitions and the built-in registry;
- ``d2c.cost``: quadratic task costs;
- ``d2c.optimize``: open-loop optimisers (step 1);
- ``d2c.identify``: LTV identification, ``identify_ltv`` (step 2);
- ``d2c.lqr``: time-varying LQR, ``tvlqr`` (step 3);
- ``d2c.policy``: the closed-loop ``Policy`` and run-directory format;
- ``d2c.train`` / ``d2c.evaluate``: the pipeline and the noise evaluation.
"""

import os as _os
import sys as _sys

# Offscreen rendering (d2c render) needs an OpenGL back-end chosen before mujoco
# is first imported: EGL works headless on Linux. MUJOCO_GL, if set, wins.
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

from d2c.identify import identify_ltv  # noqa: E402
from d2c.lqr import tvlqr  # noqa: E402
from d2c.policy import Policy  # noqa: E402

__version__ = "0.1.0"
__all__ = ["identify_ltv", "tvlqr", "Policy", "__version__"]
