"""Fish swimming to a target (the Control Suite's fish, D2C 2.0's fish task).

Control Suite ``fish.xml`` as shipped: a free-floating torso (free joint: the
state has a quaternion, d2c works in its tangent space), tail and fins driven
by five position actuators (ctrlrange +-1), fluid forces from the medium's
density, timestep 0.004 s. 600 control steps of 5 physics steps (0.02 s: a
12 s horizon), from the model's rest pose (torso at (0, 0, 0.1), facing +y) to
the model's ``target`` geom at (0, 0.4, 0.1). Cost as D2C 2.0's: 9 per step and
1500 at the end on the torso site's (x, y, z) error, R = 0.1 I. Zero controls
are a stationary point (the fish does not move), so the initial controls are
random, 0.1 of the range. Terminal error: torso-to-target distance.
"""

from d2c.task import Task, build_task
from d2c.tasks import register
from d2c.tasks._suite import load_spec

TARGET = (0.0, 0.4, 0.1)

CONFIG = {
    "name": "fish",
    "description": f"fish: torso to the target {TARGET} in 600 x 0.02 s",
    "horizon": 600,
    "control_dt": 0.02,
    "limits": {"low": [-1.0] * 5, "high": [1.0] * 5},
    "cost": {
        "control": 0.1,
        "term": [{"kind": "site", "name": "torso", "target": list(TARGET), "running": 9.0, "terminal": 1500.0}],
    },
    "feedback": {"Q": 10.0, "R": 2.0, "QT": 100.0},
    "init_noise": 0.1,
}


@register("fish")
def fish() -> Task:
    return build_task(load_spec("fish.xml"), CONFIG)
