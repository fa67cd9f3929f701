"""identify_ltv on exact data, and on the real simulator against MuJoCo's own derivatives."""

import mujoco
import numpy as np
import pytest

from d2c import identify_ltv, tasks
from d2c.train import identify_around, initial_controls


def test_recovers_random_ltv_system_exactly():
    rng = np.random.default_rng(0)
    N, T, nx, nu = 9, 7, 5, 3
    A = rng.standard_normal((T, nx, nx))
    B = rng.standard_normal((T, nx, nu))
    # Non-white, badly scaled regressors: the paper's X X' = sigma I shortcut would fail here.
    dX = rng.standard_normal((N, T, nx)) * np.array([1e-3, 1.0, 10.0, 1e-2, 1.0])
    dU = rng.standard_normal((N, T, nu)) * 1e-4 + 0.5 * dX[..., :nu]
    dXn = np.einsum("tij,ntj->nti", A, dX) + np.einsum("tij,ntj->nti", B, dU)
    Ah, Bh = identify_ltv(dX, dU, dXn)
    assert Ah.shape == (T, nx, nx) and Bh.shape == (T, nx, nu)
    np.testing.assert_allclose(Ah, A, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(Bh, B, rtol=1e-6, atol=1e-6)


def test_rejects_bad_data():
    z = np.zeros((3, 2, 2))
    with pytest.raises(ValueError, match="at least 3"):
        identify_ltv(np.ones((2, 2, 2)), np.ones((2, 2, 1)), np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="shapes disagree"):
        identify_ltv(z, np.zeros((3, 1, 1)), z)
    with pytest.raises(ValueError, match="never perturbed"):
        identify_ltv(z, np.zeros((3, 2, 1)), z)


def _control_step_jacobians(model, substeps, x, u):
    """A, B of one control step from MuJoCo's finite differences, chained over substeps."""
    d = mujoco.MjData(model)
    nv, nu = model.nv, model.nu
    d.qpos[:] = x[: model.nq]
    d.qvel[:] = x[model.nq :]
    d.ctrl[:] = u
    A = np.eye(2 * nv)
    B = np.zeros((2 * nv, nu))
    for _ in range(substeps):
        a = np.zeros((2 * nv, 2 * nv))
        b = np.zeros((2 * nv, nu))
        mujoco.mjd_transitionFD(model, d, 1e-7, True, a, b, None, None)
        A, B = a @ A, a @ B + b
        mujoco.mj_step(model, d)
    return A, B


@pytest.mark.parametrize("name", ["pendulum", "swimmer3", "swimmer6"])
def test_identified_system_matches_mujoco_finite_differences(name):
    task = tasks.load(name)
    rng = np.random.default_rng(3)
    u = initial_controls(task, rng)
    if task.init_noise == 0:
        u = task.clip(0.3 * task.control_high * rng.standard_normal(u.shape))
    with task.system(nthread=2) as system:
        nominal = system.rollout(task.x0, u)
        A, B = identify_around(task, system, nominal.full[0], u, rng, samples=None, sigma=1e-6)
    # MuJoCo's derivatives at a few points along the nominal.
    for t in np.linspace(0, task.horizon - 1, 5).astype(int):
        Aref, Bref = _control_step_jacobians(task.model, task.substeps, nominal.x[0, t], u[t])
        # t = 0 is at rest, where the swimmers' fluid drag is not smooth: still 1e-5.
        assert np.abs(A[t] - Aref).max() < 5e-5 * (1 + np.abs(Aref).max()), t
        assert np.abs(B[t] - Bref).max() < 2e-5 * np.abs(Bref).max(), t


def test_cartpole_rk4_matches_central_differences_of_mj_step():
    # mjd_transitionFD refuses RK4; compare with plain central differences of mj_step.
    task = tasks.load("cartpole")
    rng = np.random.default_rng(4)
    u = task.clip(4.0 * rng.standard_normal((task.horizon, task.nu)))
    m = task.model
    with task.system(nthread=2) as system:
        nominal = system.rollout(task.x0, u)
        A, B = identify_around(task, system, nominal.full[0], u, rng, samples=None, sigma=1e-4)
    d = mujoco.MjData(m)

    def step(x, ut):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = x[: m.nq], x[m.nq :], ut
        for _ in range(task.substeps):
            mujoco.mj_step(m, d)
        return np.concatenate([d.qpos, d.qvel])

    h = 1e-6
    for t in (0, 10, 29):
        x, ut = nominal.x[0, t], u[t]
        Aref = np.stack([(step(x + h * e, ut) - step(x - h * e, ut)) / (2 * h) for e in np.eye(4)], axis=1)
        Bref = ((step(x, ut + h) - step(x, ut - h)) / (2 * h))[:, None]
        np.testing.assert_allclose(A[t], Aref, atol=1e-5 * (1 + np.abs(Aref).max()))
        np.testing.assert_allclose(B[t], Bref, atol=1e-5 * (1 + np.abs(Bref).max()))
