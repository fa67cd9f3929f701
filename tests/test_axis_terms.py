"""Orientation terms (``axis``): an object's own axis to a world direction; values, derivatives, errors, a turn.

The model is the free-floating box of ``examples/free_body.toml`` (a free joint: quaternion states,
tangent-space perturbations), started turned 90 degrees about z.
"""

from __future__ import annotations

import copy
from pathlib import Path

import mujoco
import numpy as np
import pytest

from d2c import rundir
from d2c.task import TaskError, build_task
from d2c.taskfile import load_spec, read_config
from d2c.train import TrainConfig, train

from test_acrobot_fish import replay_error
from test_cost import EPS, _perturbed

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
    rng = np.random.default_rng(0)
    with task.system(nthread=1) as system:
        u = task.clip(rng.uniform(-1, 1, (12, task.nu)))
        out = system.rollout_full(system.full_state(task.x0), u[None])
        x, sens = out.x[0], out.sensordata[0]
        d = mujoco.MjData(task.model)
        for t in (0, 5, 12):
            d.qpos[:], d.qvel[:] = x[t, :task.model.nq], x[t, task.model.nq:]
            mujoco.mj_forward(task.model, d)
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
    cost = task.cost
    rng = np.random.default_rng(1)
    horizon = 5
    with task.system(nthread=1) as system:
        u = task.clip(rng.uniform(-1, 1, (horizon, task.nu)))
        out = system.rollout_full(system.full_state(task.x0), u[None])
        x, sens = out.x[0], out.sensordata[0]
        lx, lxx, _, _ = cost.derivatives(x, u, sens)
        assert np.any(lx[:, 3:6] != 0)  # the rotational dofs
        for t in (1, horizon):
            g = np.empty(system.nx)
            for i in range(system.nx):
                xp, xn = _perturbed(system, x, t, i, EPS), _perturbed(system, x, t, i, -EPS)
                g[i] = (cost.stage_costs(xp, u, system.sensors(xp))[t]
                        - cost.stage_costs(xn, u, system.sensors(xn))[t]) / (2 * EPS)
            np.testing.assert_allclose(lx[t], g, rtol=1e-5, atol=1e-6)
            gn = np.zeros((system.nx, system.nx))
            for term in cost.positions:
                J = np.empty((3, system.nx))
                for i in range(system.nx):
                    xp, xn = _perturbed(system, x, t, i, EPS), _perturbed(system, x, t, i, -EPS)
                    J[:, i] = (term.error(system.sensors(xp[t])) - term.error(system.sensors(xn[t]))) / (2 * EPS)
                gn += 2 * (term.terminal if t == horizon else term.running) * J.T @ J
            np.testing.assert_allclose(lxx[t], gn, rtol=1e-5, atol=1e-5)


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
    task = _task()
    with task.system(1) as system:
        start = float(task.cost.terminal_error(task.x0, system.sensors(task.x0)))
    result = train(task, TrainConfig(task="free-body-axis", seed=0))
    run = rundir.write(tmp_path / "axis", task, result.policy, result.summary, 0)
    error = replay_error(run, task)
    assert start == pytest.approx(2.0)
    assert error < 0.01 and error == pytest.approx(result.summary["terminal_error"], abs=1e-6)
