"""Orientation terms (``axis``): an object's own axis to a world direction; values, derivatives, errors, a turn.

The model is the free-floating box of ``examples/free_body.toml`` (a free joint: quaternion states,
tangent-space perturbations), started turned 90 degrees about z.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from d2c.task import TaskError, build_task
from d2c.taskfile import load_spec, read_config

from conftest import data_at, random_rollout
from test_acrobot_fish import train_and_replay
from test_cost import assert_derivatives_match_finite_differences

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "free_body.toml"
TERM = {"kind": "body", "name": "box", "axis": [1.0, 0.0, 0.0], "target": [0.0, -1.0, 0.0], "running": 1.0,
        "terminal": 1000.0}


def _task(*terms: dict):
    config = read_config(EXAMPLE)
    spec = load_spec(EXAMPLE, config)
    config = {k: v for k, v in config.items() if k != "model"}
    config["cost"]["term"] = [copy.deepcopy(t) for t in terms] or [copy.deepcopy(TERM)]
    return build_task(spec, config, name="free-body-axis")


def test_axis_error_is_the_rotated_axis_minus_the_direction():
    # axis and target are unit directions (scaled when given longer); the site's frame is the box's
    task = _task(TERM, {"kind": "site", "name": "dock", "axis": [0.0, 0.0, 2.0], "target": [0.0, 3.0, 4.0],
                        "terminal": 1.0})
    body, site = task.cost.positions
    assert site.axis == (0.0, 0.0, 1.0) and site.target == pytest.approx((0.0, 0.6, 0.8))
    x, sens, d = random_rollout(task, 12, seed=0)
    for t in (0, 5, 12):
        data_at(task, d, x[t])
        np.testing.assert_allclose(body.error(sens[t]), d.body("box").xmat.reshape(3, 3) @ [1, 0, 0] - [0, -1, 0],
                                   atol=1e-12)
        np.testing.assert_allclose(site.error(sens[t]), d.site("dock").xmat.reshape(3, 3) @ [0, 0, 1] - [0, 0.6, 0.8],
                                   atol=1e-12)
    # turned 90 degrees about z, the box's x axis points along world y: 2 away from -y
    assert task.cost.terminal_error(task.x0, sens[0])[()] == pytest.approx(np.hypot(2.0, np.linalg.norm(
        site.error(sens[0]))))
    assert body.fixed_point is None


def test_axis_gradient_and_hessian_match_finite_differences():
    task = _task(TERM, {"kind": "site", "name": "dock", "axis": [0.0, 1.0, 1.0], "target": [1.0, 0.0, 0.0],
                        "running": 3.0, "terminal": 10.0})
    lx = assert_derivatives_match_finite_differences(task, horizon=5, times=(1, 5))
    assert np.any(lx[:, 3:6] != 0)  # the rotational dofs


@pytest.mark.parametrize(("change", "message"), [
    ({"axis": [1.0, 0.0]}, "axis must be 3 numbers"),
    ({"axis": [0.0, 0.0, 0.0]}, "axis is the zero vector"),
    ({"target": [0.0, 0.0, 0.0]}, "target is the zero vector"),
    ({"target": [0.0, 1.0]}, "with axis, target must be 3 numbers"),
    ({"axis": [1.0, "x", 0.0]}, "axis must be a list of 3 numbers"),
    ({"relative_to": "dock", "relative_kind": "site"}, "axis and relative_to cannot be combined"),
])
def test_bad_axis_terms_are_one_line_errors(change, message):
    term = {**TERM, **change}
    with pytest.raises(TaskError, match=message) as info:
        _task(term)
    assert "\n" not in str(info.value)


def test_the_box_turns_half_a_turn_on_a_replay_of_the_saved_policy(tmp_path: Path):
    # From x along world +y to x along -y: the cost's gradient vanishes exactly at the start's antipode
    # only, which the initial controls leave at once.
    start, error, summary = train_and_replay(_task(), tmp_path / "axis")
    assert start == pytest.approx(2.0)
    assert error < 0.01 and error == pytest.approx(summary["terminal_error"], abs=1e-6)
