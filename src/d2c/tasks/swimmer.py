"""N-link swimmers reaching a target with the nose.

Control Suite swimmer (``dm_control.suite.swimmer.get_model_and_assets``, motor
gear 5e-4, viscous fluid), edited so the model timestep is the control step (as in
the paper's models: one physics step per control step), the torque limits are
+-10 (3 links) / +-20 (6 links), and the ``target`` geom sits at the goal.

Cost as the authors': 9 on the nose-to-target (x, y) error per step, 900 at the
end, R = 0.01 I. The start is at rest at the origin; random initial controls
(30 % of the limit) break the symmetry that makes zero controls a stationary
point (measured: at rest the first-order effect of the joint torques on the position is about zero).

Goals: the 6-link swimmer goes to (0.6, -0.6). The 3-link swimmer cannot reach
that point in 8 s at +-10 (it gets ~0.78 m from rest with a good gait, the point
is 0.85 m away), so its goal is (0.3, -0.4), 0.5 m away: feasible with margin.
Terminal error: nose-to-target distance in (x, y).
"""

from __future__ import annotations

import os
import sys

import mujoco

from d2c.task import Task, build_task
from d2c.tasks import register
from d2c.tasks._suite import set_ctrlrange

TARGETS = {3: (0.3, -0.4), 6: (0.6, -0.6)}
LIMITS = {3: 10.0, 6: 20.0}


def config(n_links: int, horizon: int, control_dt: float, name: str) -> dict:
    limit = LIMITS[n_links]
    return {
        "name": name,
        "description": f"{n_links}-link swimmer: nose to {TARGETS[n_links]} in {horizon} x {control_dt} s",
        "horizon": horizon,
        "control_dt": control_dt,
        "limits": {"low": [-limit] * (n_links - 1), "high": [limit] * (n_links - 1)},
        "cost": {
            "control": 0.01,
            "term": [{"kind": "geom", "name": "nose", "target": list(TARGETS[n_links]), "running": 9.0, "terminal": 900.0}],
        },
        "feedback": {"Q": 10.0, "R": 2.0, "QT": 100.0},
        "init_noise": 0.3,
    }


def swimmer_spec(n_links: int, timestep: float) -> mujoco.MjSpec:
    # Importing the suite imports dm_control's renderer, which picks its OpenGL
    # back-end then, from MUJOCO_GL: unset, it tries GLFW first, which warns
    # "DISPLAY environment variable is missing" on a headless machine (a build
    # of the model renders nothing). EGL, as d2c render uses, if MUJOCO_GL is unset.
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from dm_control.suite import swimmer as suite_swimmer

    xml, assets = suite_swimmer.get_model_and_assets(n_links)
    if isinstance(xml, bytes):
        xml = xml.decode()
    include = {k: (v if isinstance(v, bytes) else v.encode()) for k, v in assets.items()}
    spec = mujoco.MjSpec.from_string(xml, include=include)
    spec.option.timestep = timestep
    limit = LIMITS[n_links]
    set_ctrlrange(spec, -limit, limit)
    target = spec.geom("target")
    target.pos = [TARGETS[n_links][0], TARGETS[n_links][1], target.pos[2]]
    light = spec.light("target_light")
    if light is not None:
        light.pos = [TARGETS[n_links][0], TARGETS[n_links][1], light.pos[2]]
    return spec


def _make(n_links: int, horizon: int, control_dt: float, name: str) -> Task:
    return build_task(swimmer_spec(n_links, control_dt), config(n_links, horizon, control_dt, name))


@register("swimmer3")
def swimmer3() -> Task:
    return _make(3, 800, 0.01, "swimmer3")


@register("swimmer6")
def swimmer6() -> Task:
    return _make(6, 900, 0.01, "swimmer6")


@register("swimmer3-fine")
def swimmer3_fine() -> Task:
    return _make(3, 1600, 0.005, "swimmer3-fine")


@register("swimmer6-fine")
def swimmer6_fine() -> Task:
    return _make(6, 1500, 0.006, "swimmer6-fine")
