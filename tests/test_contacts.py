"""A model with contacts end to end: the Control Suite's planar walker, as shipped, kept standing.

Its feet touch the floor and its joints are limited, so every identification rolls out the baseline
steps (no restart is exact) and the LQR acts through contact forces. Uncontrolled (or with the
nominal controls alone under noise) it falls; the D2C policy keeps it standing under process noise.
"""

from __future__ import annotations

import numpy as np

from d2c import rundir
from d2c.evaluate import evaluate
from d2c.task import build_task
from d2c.tasks._suite import load_spec

from test_acrobot_fish import train_and_replay

STAND = {
    "name": "walker_stand",
    "horizon": 60,
    "control_dt": 0.01,
    "cost": {
        "control": 0.01,
        "term": [{"kind": "body", "name": "torso", "target": [0.0, 0.0, 1.3], "running": 10.0, "terminal": 1000.0},
                 {"kind": "joint", "name": "rooty", "target": 0.0, "running": 5.0, "terminal": 500.0,
                  "velocity_terminal": 10.0}],
    },
}


def test_the_walker_stands_on_a_replay_and_its_lqr_holds_it_under_noise(tmp_path):
    task = build_task(load_spec("walker.xml"), STAND)
    with task.system(1) as system:
        assert not system.restarts_exactly  # contacts and joint limits
    _, replay, summary = train_and_replay(task, tmp_path / "run")
    # it starts on its goal, but the initial controls let it sag and tip: standing is the optimiser's work
    assert replay < 0.01 and summary["initial_cost"] > 100 * summary["final_cost"], (replay, summary["initial_cost"])
    policy, saved, _ = rundir.load(tmp_path / "run")
    with saved.system(2) as system:
        res = evaluate(system, policy, saved.cost, saved.x0, np.array([0.3]), 10, seed=0)
    (level,) = res["levels"]
    assert level["closed_loop"]["diverged"] == 0 and level["open_loop"]["diverged"] == 0
    # the feedback, not the nominal, holds it: the open loop under the same draws falls over
    assert level["closed_loop"]["mean"] < 0.01 and level["open_loop"]["mean"] > 10 * level["closed_loop"]["mean"]
