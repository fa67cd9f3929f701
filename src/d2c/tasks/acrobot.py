"""Acrobot swing-up (the Control Suite's, D2C 2.0's acrobot task).

Control Suite ``acrobot.xml`` as shipped: RK4, timestep 0.01 s, the elbow motor of
gear 2 with ctrlrange +-1 (D2C 2.0 left the motor unbounded; the suite's bound
makes it a real swing-up). 1000 control steps of 0.01 s (one physics step each:
the suite's 10 s episode), from hanging (shoulder 0, elbow 0) to upright
(shoulder pi, elbow 0) at rest. Cost: running 0.5 on the wrapped shoulder error,
0.05 on the elbow, 0.02 on each joint velocity; terminal 3000 / 750 on the
angles and 600 on each velocity; R = 0.2 (D2C 2.0 used 2 diag(1, .05, .01, .01)
running and 1500 diag(2, .5, .1, .1) terminal on a 500-step horizon: about the
same proportions, with the running weights quartered for the doubled horizon).
The issue's trial weights had 150 on the terminal velocities: seed 0 then ended
0.19 from upright (mostly velocity); 600 brought seeds 0-4 to 0.03-0.06.
Initial controls: Gaussian, 0.2 of the range (zero controls at the bottom crawl:
200 iterations without converging, 35 s; 0.2 converged in 15-45).
Terminal error: ||(wrapped shoulder - pi, wrapped elbow, both velocities)||.
"""

from d2c.task import Task, build_task
from d2c.tasks import register
from d2c.tasks._suite import load_spec

CONFIG = {
    "name": "acrobot",
    "description": "swing both links up from hanging to upright in 1000 x 0.01 s",
    "horizon": 1000,
    "control_dt": 0.01,
    "initial": {"qpos": [0.0, 0.0], "qvel": [0.0, 0.0]},
    "limits": {"low": [-1.0], "high": [1.0]},
    "cost": {
        "control": 0.2,
        "term": [
            {"kind": "joint", "name": "shoulder", "target": 3.141592653589793, "running": 0.5, "terminal": 3000.0,
             "velocity_running": 0.02, "velocity_terminal": 600.0},
            {"kind": "joint", "name": "elbow", "target": 0.0, "running": 0.05, "terminal": 750.0,
             "velocity_running": 0.02, "velocity_terminal": 600.0},
        ],
    },
    "feedback": {"Q": 10.0, "R": 2.0, "QT": 100.0},
    "init_noise": 0.2,
}


@register("acrobot")
def acrobot() -> Task:
    return build_task(load_spec("acrobot.xml"), CONFIG)
