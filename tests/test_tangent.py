"""Tangent-space arithmetic of many states (d2c.tangent): bit for bit what MuJoCo's functions give one
state at a time, compiled or interpreted, on a model with free and ball joints and on the fish."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from d2c import tasks
from d2c.system import MujocoSystem

FREE_AND_BALL = """
<mujoco><worldbody>
  <body><freejoint/><geom size="0.1"/>
    <body pos="0.3 0 0"><joint type="ball"/><geom size="0.05"/>
      <body pos="0.2 0 0"><joint name="hinge" type="hinge" axis="0 0 1"/><geom size="0.05"/></body></body></body>
  <body pos="1 0 0"><joint type="slide" axis="1 0 0"/><geom size="0.1"/></body>
</worldbody><actuator><motor joint="hinge" gear="1"/></actuator></mujoco>
"""


def _one_at_a_time(model, x, x_ref, dx):
    """x (-) x_ref and x_ref (+) dx with MuJoCo's functions, state by state (rows of 2-D arrays)."""
    nq, nv = model.nq, model.nv
    diff = np.empty((x.shape[0], 2 * nv))
    add = np.empty((x.shape[0], nq + nv))
    for i in range(x.shape[0]):
        mujoco.mj_differentiatePos(model, diff[i, :nv], 1.0, x_ref[i, :nq], x[i, :nq])
        diff[i, nv:] = x[i, nq:] - x_ref[i, nq:]
        q = x_ref[i, :nq].copy()
        mujoco.mj_integratePos(model, q, dx[i, :nv], 1.0)
        add[i] = np.concatenate([q, x_ref[i, nq:] + dx[i, nv:]])
    return diff, add


def _states(model, rng, n):
    x = np.zeros((n, model.nq + model.nv))
    data = mujoco.MjData(model)
    for i in range(n):
        data.qpos[:] = model.qpos0 + 0.5 * rng.standard_normal(model.nq)
        mujoco.mj_normalizeQuat(model, data.qpos)
        x[i] = np.concatenate([data.qpos, rng.standard_normal(model.nv)])
    return x


@pytest.mark.parametrize("mode", ["compile", "interpret"])
@pytest.mark.parametrize("which", ["free-and-ball", "fish"])
def test_batched_tangent_arithmetic_is_mujocos_bit_for_bit(monkeypatch, mode, which):
    monkeypatch.setenv("D2C_JIT", mode)
    if which == "fish":
        system = tasks.load("fish").system(1)
    else:
        system = MujocoSystem(mujoco.MjModel.from_xml_string(FREE_AND_BALL), nthread=1)
    model, rng = system.model, np.random.default_rng(3)
    assert system.has_quaternions
    n, horizon = 5, 40  # n x horizon states, as an identification's batch
    x = _states(model, rng, n * horizon).reshape(n, horizon, -1)
    x_ref = _states(model, rng, horizon)  # broadcast over the first axis, as PerturbationPlan.finish does
    dx = rng.standard_normal((n, horizon, system.nx))
    inputs = [a.copy() for a in (x, x_ref, dx)]
    want_diff, want_add = _one_at_a_time(model, x.reshape(n * horizon, -1), np.tile(x_ref, (n, 1)),
                                         dx.reshape(n * horizon, -1))
    got_diff, got_add = system.diff(x, x_ref), system.add(x_ref, dx)
    assert got_diff.shape == (n, horizon, system.nx) and got_add.shape == x.shape
    np.testing.assert_array_equal(got_diff.reshape(n * horizon, -1), want_diff)
    np.testing.assert_array_equal(got_add.reshape(n * horizon, -1), want_add)
    # a single state, and the round trip (quaternions stay unit)
    np.testing.assert_array_equal(system.diff(x[0, 0], x_ref[0]), want_diff[0])
    small = 0.1 * dx
    np.testing.assert_allclose(system.diff(system.add(x_ref, small), x_ref), small, atol=1e-12)
    quat = system.add(x_ref, dx)[..., 3:7]
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-12)
    for a, b in zip((x, x_ref, dx), inputs):  # the kernels write only their output
        np.testing.assert_array_equal(a, b)
