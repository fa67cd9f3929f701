"""Position terms relative to another object (``relative_to``): values, derivatives, errors, a solved task.

The model is the Control Suite's ball in cup (a ball on a string under an actuated cup), used as the
installed suite ships it; the goal is a position *relative to the moving cup*, which a world-frame target
cannot express.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from d2c import taskfile
from d2c.task import TaskError, build_task
from d2c.tasks._suite import load_spec, suite_dir

from conftest import data_at, random_rollout
from test_acrobot_fish import train_and_replay
from test_cost import assert_derivatives_match_finite_differences

CONFIG = {
    "name": "ball_in_cup",
    "horizon": 100,
    "control_dt": 0.02,
    "cost": {
        "control": 0.01,
        "term": [{"kind": "site", "name": "ball", "relative_to": "target", "target": [0.0, 0.0, 0.0],
                  "running": 1.0, "terminal": 1000.0}],
    },
}


def _task(config: dict = CONFIG):
    return build_task(load_spec("ball_in_cup.xml"), config)


def test_relative_error_is_the_difference_of_the_world_positions():
    task = _task()
    (term,) = task.cost.positions
    assert term.relative and (term.ref_kind, term.ref_name) == ("site", "target")
    x, sens, d = random_rollout(task, 20, seed=0)
    for t in (0, 7, 20):
        data_at(task, d, x[t])
        np.testing.assert_allclose(term.error(sens[t]), d.site("ball").xpos - d.site("target").xpos, atol=1e-12)
    # an offset target is measured from the reference too
    shifted = copy.deepcopy(CONFIG)
    shifted["cost"]["term"][0]["target"] = [0.0, 0.0, 0.1]
    (moved,) = _task(shifted).cost.positions
    np.testing.assert_allclose(moved.error(sens[3]), term.error(sens[3]) - [0.0, 0.0, 0.1])


def test_relative_gradient_and_hessian_match_finite_differences():
    # The ball and the cup move with different joints: the Jacobian is the difference of both.
    lx = assert_derivatives_match_finite_differences(_task(), horizon=6, times=(2, 6))
    assert np.any(lx[:, :2] != 0) and np.any(lx[:, 2:4] != 0)  # the cup's dofs and the ball's


@pytest.mark.parametrize(("change", "message"), [
    ({"relative_to": "targte"}, "no site named 'targte'; did you mean"),
    ({"relative_to": "world"}, "no site named 'world', but a body is; add relative_kind = \"body\""),
    ({"relative_to": "cup", "relative_kind": "joint"}, "relative_kind must be one of site, body, geom"),
    ({"relative_to": "cup", "relative_kind": ["body"]}, "relative_kind must be one of site, body, geom"),
    ({"relative_to": None, "relative_kind": "body"}, "relative_kind without relative_to"),
    ({"relative_to": "ball"}, "relative_to itself"),
    ({"relative_to": 3}, "relative_to must be the name of a site, body or geom"),
    ({"relative_to": "ball", "relative_kind": "geom"}, None),  # the ball geom, not the ball site: fine
])
def test_bad_references_are_one_line_errors(change, message):
    config = copy.deepcopy(CONFIG)
    term = config["cost"]["term"][0]
    term.update(change)
    for key in [k for k, v in term.items() if v is None]:  # None: the key left out (TOML has no null)
        del term[key]
    if message is None:
        (term,) = _task(config).cost.positions
        assert (term.ref_kind, term.ref_name) == ("geom", "ball")
        return
    with pytest.raises(TaskError, match=message) as info:
        _task(config)
    assert "\n" not in str(info.value)


def test_a_task_file_with_a_relative_term_round_trips(tmp_path: Path):
    # The suite's XML by absolute path (its includes resolve next to it), the key in the TOML;
    # d2c tasks --export writes the same key back.
    text = taskfile.to_toml(CONFIG, model=str(suite_dir() / "ball_in_cup.xml"))
    assert 'relative_to = "target"' in text
    (tmp_path / "bic.toml").write_text(text)
    loaded = taskfile.load(tmp_path / "bic.toml")
    toml, xml = taskfile.export_task(loaded, "bic_model.xml")
    (tmp_path / "bic_export.toml").write_text(toml)
    (tmp_path / "bic_model.xml").write_text(xml)
    again = taskfile.load(tmp_path / "bic_export.toml")
    rng = np.random.default_rng(2)
    u = loaded.clip(rng.uniform(-1, 1, (1, loaded.horizon, loaded.nu)))
    costs = []
    for task in (loaded, again):
        with task.system(nthread=1) as system:
            out = system.rollout_full(system.full_state(task.x0), u)
            costs.append(float(task.cost.total(out.x, u, out.sensordata)[0]))
    assert costs[0] == costs[1]


def test_ball_lands_in_the_cup_on_a_replay_of_the_saved_policy(tmp_path: Path):
    # Seed 0 of the default command (grown: one start): the ball ends 3 mm from the cup's centre,
    # well inside its 5 cm radius; it starts 29 cm below.
    start, error, summary = train_and_replay(_task(), tmp_path / "bic")
    assert start > 0.25
    assert error < 0.02 and error == pytest.approx(summary["terminal_error"], abs=1e-6)


def test_a_relative_target_is_rendered_from_the_side():
    # Fixed position targets mean planar navigation (seen from above, e.g. the swimmer); a target that
    # moves with the cup says nothing about the plane, and the ball in cup moves in x-z.
    from d2c import render, tasks

    ball, swimmer = _task(), tasks.load("swimmer3")
    assert render._free_camera(ball, ball.x0[None]).elevation == pytest.approx(-10.0)
    assert render._free_camera(swimmer, swimmer.x0[None]).elevation == pytest.approx(-89.0)
