"""Cart-pole swing-up, held upright at the rail centre.

Control Suite ``cartpole.xml`` (RK4), edited to a force limit of +-12 N (gear 1,
so the control is the force in newtons, as in the paper) and a 0.05 s timestep:
the paper's models used one RK4 step of 0.1 s; two of 0.05 s end within 1e-4 of
the suite's 0.01 s over a random swing-up (while the cart stays off the rail
limits), at a fifth of the cost. 30 control steps of 0.1 s (2 physics steps each), from pole down (x = 0,
theta = pi) to pole up at x = 0 at rest. Cost as the authors':
Q = 5 diag(2, 8, 0.2, 0.3), Q_T = 900 diag(3, 10, 3, 3) on (x, theta, xdot,
thetadot), R = 0.005. Terminal error: ||(x, wrapped theta, xdot, thetadot)||.
"""

from d2c.task import Task, build_task
from d2c.tasks import register
from d2c.tasks._suite import load_spec, set_ctrlrange

CONFIG = {
    "name": "cartpole",
    "description": "swing the pole up and hold it at rail centre in 30 x 0.1 s",
    "horizon": 30,
    "control_dt": 0.1,
    "initial": {"qpos": [0.0, 3.141592653589793], "qvel": [0.0, 0.0]},
    "limits": {"low": [-12.0], "high": [12.0]},
    "cost": {
        "control": 0.005,
        "term": [
            {"kind": "joint", "name": "slider", "target": 0.0, "running": 10.0, "terminal": 2700.0,
             "velocity_running": 1.0, "velocity_terminal": 2700.0},
            {"kind": "joint", "name": "hinge_1", "target": 0.0, "running": 40.0, "terminal": 9000.0,
             "velocity_running": 1.5, "velocity_terminal": 2700.0},
        ],
    },
    "feedback": {"Q": 10.0, "R": 2.0, "QT": 100.0},
}


@register("cartpole")
def cartpole() -> Task:
    spec = load_spec("cartpole.xml")
    set_ctrlrange(spec, -12.0, 12.0, gear=1.0)
    spec.option.timestep = 0.05
    return build_task(spec, CONFIG)
