"""Pendulum swing-up (the paper's inverted pendulum).

Control Suite ``pendulum.xml`` (semi-implicit Euler, timestep 0.02 s), edited to a
torque limit of +-10 N m (gear 1; the suite's +-1 is too weak for a 3 s swing-up).
30 control steps of 0.1 s (5 physics steps each), from hanging (theta = pi) to
upright (theta = 0, wrapped). Cost as the authors': Q = 0, Q_T = 900 diag(1, 0.1),
R = 0.01. Terminal error: ||(wrapped angle, angular velocity)||.
"""

from d2c.task import Task, build_task
from d2c.tasks import register
from d2c.tasks._suite import load_spec, set_ctrlrange

CONFIG = {
    "name": "pendulum",
    "description": "swing up from hanging to upright in 30 x 0.1 s",
    "horizon": 30,
    "control_dt": 0.1,
    "initial": {"qpos": [3.141592653589793], "qvel": [0.0]},
    "limits": {"low": [-10.0], "high": [10.0]},
    "cost": {
        "control": 0.01,
        "term": [{"kind": "joint", "name": "hinge", "target": 0.0, "terminal": 900.0, "velocity_terminal": 90.0}],
    },
    "feedback": {"Q": 10.0, "R": 2.0, "QT": 100.0},
}


@register("pendulum")
def pendulum() -> Task:
    spec = load_spec("pendulum.xml")
    set_ctrlrange(spec, -10.0, 10.0)
    return build_task(spec, CONFIG)
