"""Cost derivatives against finite differences on the real models."""

import numpy as np
import pytest

from d2c import tasks

EPS = 1e-6


def _perturbed(system, x, t, i, eps):
    dx = np.zeros(system.nx)
    dx[i] = eps
    xp = x.copy()
    xp[t] = system.add(x[t], dx)
    return xp


@pytest.mark.parametrize("name", ["pendulum", "swimmer3"])
def test_gradient_matches_finite_differences(name):
    # pendulum: a wrapped joint term (terminal only); swimmer3: a position term
    # through MuJoCo's kinematic Jacobians, running and terminal.
    task = tasks.load(name)
    cost = task.cost
    rng = np.random.default_rng(0)
    horizon = 6
    with task.system(nthread=1) as system:
        u = task.clip(0.5 * task.control_high * rng.standard_normal((horizon, task.nu)))
        out = system.rollout_full(system.full_state(task.x0), u[None])
        x, sens = out.x[0], out.sensordata[0]
        lx, lxx, lu, luu = cost.derivatives(x, u, sens)

        def stage(xs):
            return cost.stage_costs(xs, u, system.sensors(xs))

        for t in (0, 3, horizon):
            for i in range(system.nx):
                xp, xn = _perturbed(system, x, t, i, EPS), _perturbed(system, x, t, i, -EPS)
                g = (stage(xp)[t] - stage(xn)[t]) / (2 * EPS)
                np.testing.assert_allclose(lx[t, i], g, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(lu, 2 * u @ cost.R.T)
        np.testing.assert_allclose(luu, np.broadcast_to(2 * cost.R, luu.shape))


def test_position_hessian_is_gauss_newton_of_the_residual_jacobian():
    task = tasks.load("swimmer3")
    cost = task.cost
    (term,) = cost.positions
    rng = np.random.default_rng(1)
    horizon = 4
    with task.system(nthread=1) as system:
        u = task.clip(0.5 * rng.standard_normal((horizon, task.nu)))
        out = system.rollout_full(system.full_state(task.x0), u[None])
        x, sens = out.x[0], out.sensordata[0]
        _, lxx, _, _ = cost.derivatives(x, u, sens)
        for t, w in ((1, term.running), (horizon, term.terminal)):
            J = np.empty((term.dims, system.nx))
            for i in range(system.nx):
                xp, xn = _perturbed(system, x, t, i, EPS), _perturbed(system, x, t, i, -EPS)
                J[:, i] = (term.error(system.sensors(xp[t])) - term.error(system.sensors(xn[t]))) / (2 * EPS)
            np.testing.assert_allclose(lxx[t], 2 * w * J.T @ J, rtol=1e-5, atol=1e-6 * w)


def assert_derivatives_match_finite_differences(task, horizon: int, times: tuple[int, ...], seed: int = 1) -> np.ndarray:
    """Along a rollout under uniform random controls: the cost's gradient at ``times`` against central
    differences of the stage cost, and its Hessian against the Gauss-Newton 2 w J'J of every position
    term's residual Jacobian (finite differences too; the task's joint terms are not included). Returns lx."""
    cost = task.cost
    u = task.clip(np.random.default_rng(seed).uniform(-1, 1, (horizon, task.nu)))
    with task.system(nthread=1) as system:
        out = system.rollout_full(system.full_state(task.x0), u[None])
        x, sens = out.x[0], out.sensordata[0]
        lx, lxx, _, _ = cost.derivatives(x, u, sens)
        for t in times:
            g, gn = np.empty(system.nx), np.zeros((system.nx, system.nx))
            Js = [np.empty((p.dims, system.nx)) for p in cost.positions]
            for i in range(system.nx):
                xp, xn = _perturbed(system, x, t, i, EPS), _perturbed(system, x, t, i, -EPS)
                sp, sn = system.sensors(xp), system.sensors(xn)
                g[i] = (cost.stage_costs(xp, u, sp)[t] - cost.stage_costs(xn, u, sn)[t]) / (2 * EPS)
                for J, p in zip(Js, cost.positions):
                    J[:, i] = (p.error(sp[t]) - p.error(sn[t])) / (2 * EPS)
            weights = [p.terminal if t == horizon else p.running for p in cost.positions]
            for J, w in zip(Js, weights):
                gn += 2 * w * J.T @ J
            np.testing.assert_allclose(lx[t], g, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(lxx[t], gn, rtol=1e-5, atol=1e-6 * max([1.0, *weights]))
    return lx
