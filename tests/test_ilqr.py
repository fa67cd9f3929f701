"""iLQR: the box-QP, the linear-quadratic limit, line search, limits, model-free vs
model-based, determinism and checkpoint/resume, on the real simulator."""

import copy
import itertools

import mujoco
import numpy as np
import pytest

from d2c import tasks
from d2c.lqr import box_qp, ilqr_backward, tvlqr
from d2c.model_derivatives import transition_jacobians
from d2c.optimize import Problem, ilqr, solve
from d2c.task import build_task
from d2c.train import initial_controls

# A point mass on a slide joint driven by a motor: no gravity along the rail, no
# damping, no limits, semi-implicit Euler. Its dynamics are exactly linear:
# v' = v + dt u / m, q' = q + dt v'.
POINT_MASS = """
<mujoco>
  <option timestep="0.05" integrator="Euler" gravity="0 0 0"/>
  <worldbody>
    <body name="mass">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <geom type="sphere" size="0.1" mass="2"/>
    </body>
  </worldbody>
  <actuator><motor joint="slider" gear="1" ctrllimited="true" ctrlrange="-1000 1000"/></actuator>
</mujoco>
"""
MASS, DT, HORIZON = 2.0, 0.05, 40
W_POS, W_VEL, W_POS_T, W_VEL_T, R_U = 1.0, 0.1, 100.0, 10.0, 0.01


def point_mass_task():
    spec = mujoco.MjSpec.from_string(POINT_MASS)
    config = {
        "name": "point-mass",
        "horizon": HORIZON,
        "initial": {"qpos": [1.0], "qvel": [0.5]},
        "cost": {
            "control": R_U,
            "term": [{"kind": "joint", "name": "slider", "target": 0.0, "running": W_POS, "terminal": W_POS_T,
                      "velocity_running": W_VEL, "velocity_terminal": W_VEL_T}],
        },
    }
    return build_task(spec, config)


def run(task, options, seed=0, **kwargs):
    rng = np.random.default_rng(seed)
    rng_init, rng_open = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(2))
    with task.system(2) as system:
        return solve(ilqr, Problem.from_task(task, system), initial_controls(task, rng_init), options, rng_open, **kwargs)


# ------------------------------------------------------------------ pure math
def test_box_qp_matches_brute_force_over_active_sets():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 5))
        M = rng.standard_normal((n, n))
        H = M @ M.T + 0.1 * np.eye(n)
        g = 3 * rng.standard_normal(n)
        lo, hi = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
        res = box_qp(H, g, lo, hi, x0=rng.uniform(lo, hi))
        assert res.ok and np.all(res.x >= lo) and np.all(res.x <= hi)
        # The exact minimiser: every assignment of each component to low, high or free.
        best = np.inf
        for assign in itertools.product((0, 1, 2), repeat=n):
            x = np.where(np.array(assign) == 0, lo, hi).astype(float)
            free = np.array(assign) == 2
            if free.any():
                x[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, ~free)] @ x[~free]))
            if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
                best = min(best, 0.5 * x @ H @ x + g @ x)
        assert 0.5 * res.x @ H @ res.x + g @ res.x <= best + 1e-9 * (1 + abs(best))


def test_backward_pass_without_limits_is_tvlqr():
    # On an LQ problem around the zero nominal the iLQR gains are the LQR gains.
    rng = np.random.default_rng(1)
    T, nx, nu = 12, 3, 2
    A = np.eye(nx) + 0.1 * rng.standard_normal((T, nx, nx))
    B = rng.standard_normal((T, nx, nu))
    Q, R, QT = np.diag([1.0, 2.0, 0.5]), np.diag([0.3, 0.7]), np.diag([5.0, 1.0, 2.0])
    lxx = np.concatenate([np.tile(2 * Q, (T, 1, 1)), 2 * QT[None]])
    luu = np.tile(2 * R, (T, 1, 1))
    big = np.full((T, nu), 1e9)
    bp = ilqr_backward(A, B, np.zeros((T + 1, nx)), lxx, np.zeros((T, nu)), luu, None, 0.0, -big, big)
    K, _ = tvlqr(A, B, Q, R, QT)
    assert bp.failed_at == -1
    np.testing.assert_allclose(bp.K, K, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(bp.k, 0.0)


def random_backward_problem(rng, T, nx, nu):
    A = np.eye(nx) + 0.2 * rng.standard_normal((T, nx, nx))
    B = rng.standard_normal((T, nx, nu))
    M = rng.standard_normal((T + 1, nx, nx))
    N = rng.standard_normal((T, nu, nu))
    lxx = M @ M.transpose(0, 2, 1) / nx + 0.1 * np.eye(nx)
    luu = N @ N.transpose(0, 2, 1) / nu + 0.1 * np.eye(nu)
    lx, lu = rng.standard_normal((T + 1, nx)), 3 * rng.standard_normal((T, nu))
    return A, B, lx, lxx, lu, luu, 0.1 * rng.standard_normal((T, nu, nx))


@pytest.mark.parametrize("regularization,mu", [("state", 0.0), ("state", 0.5), ("control", 0.5)])
def test_backward_pass_with_active_limits_solves_each_box_qp(regularization, mu):
    # Recompute the Q function along the returned gains (plain numpy) and check
    # that every k_t satisfies the KKT conditions of its box-QP, that the
    # feedback rows are those of the free controls and zero for the clamped
    # ones, and that clamped and expected agree with them.
    rng = np.random.default_rng(7)
    T, nx, nu = 25, 4, 3
    A, B, lx, lxx, lu, luu, lux = random_backward_problem(rng, T, nx, nu)
    lo, hi = -rng.uniform(0.1, 0.6, (T, nu)), rng.uniform(0.1, 0.6, (T, nu))
    bp = ilqr_backward(A, B, lx, lxx, lu, luu, lux, mu, lo, hi, rng.uniform(lo, hi), regularization)
    assert bp.failed_at == -1
    Vx, Vxx = lx[T], lxx[T]
    clamped, interior, expected = 0, 0, np.zeros(2)
    for t in range(T - 1, -1, -1):
        Qx, Qu = lx[t] + A[t].T @ Vx, lu[t] + B[t].T @ Vx
        Qxx, Quu, Qux = lxx[t] + A[t].T @ Vxx @ A[t], luu[t] + B[t].T @ Vxx @ B[t], lux[t] + B[t].T @ Vxx @ A[t]
        if regularization == "state":
            H, G = Quu + mu * B[t].T @ B[t], Qux + mu * B[t].T @ A[t]
        else:
            H, G = Quu + mu * np.eye(nu), Qux
        k, K = bp.k[t], bp.K[t]
        assert np.all(k >= lo[t]) and np.all(k <= hi[t])
        grad = Qu + H @ k
        tol = 1e-8 * (1 + np.abs(Qu).max())
        at_low, at_high = k == lo[t], k == hi[t]
        held = (at_low & (grad > tol)) | (at_high & (grad < -tol))
        free = ~held
        np.testing.assert_allclose(grad[free], 0.0, atol=tol)
        assert np.all(grad[at_low] > -tol) and np.all(grad[at_high] < tol)
        np.testing.assert_array_equal(K[held], 0.0)
        np.testing.assert_allclose(H[np.ix_(free, free)] @ K[free], -G[free], atol=1e-8 * (1 + np.abs(G).max()))
        clamped += int(held.sum())
        interior += int((~at_low & ~at_high).sum())
        expected += [k @ Qu, 0.5 * k @ Quu @ k]
        Vx = Qx + K.T @ Qu + Qux.T @ k + K.T @ Quu @ k
        Vxx = Qxx + K.T @ Qux + Qux.T @ K + K.T @ Quu @ K
        Vxx = 0.5 * (Vxx + Vxx.T)
    assert bp.clamped == clamped and 0 < clamped < T * nu and interior > 0
    np.testing.assert_allclose(bp.expected, expected, rtol=1e-9)


@pytest.mark.parametrize("regularization", ["state", "control"])
def test_backward_pass_reports_an_indefinite_quu(regularization):
    rng = np.random.default_rng(8)
    T, nx, nu, bad = 20, 4, 2, 11
    A, B, lx, lxx, lu, luu, lux = random_backward_problem(rng, T, nx, nu)
    B *= 0.1
    luu[bad] = np.diag([1.0, -50.0])  # indefinite, and B'Vxx B is far too small to mend it
    # wide limits: the unconstrained step is kept; tight ones: the box-QP path
    for width, mu in itertools.product((1e9, 0.05), (0.0, 1e-3)):
        lim = np.full((T, nu), width)
        bp = ilqr_backward(A, B, lx, lxx, lu, luu, lux, mu, -lim, lim, None, regularization)
        assert bp.failed_at == bad
        np.testing.assert_array_equal(bp.expected, 0.0)
        assert np.all(bp.k[bad + 1:] != 0) and np.all(bp.k[: bad + 1] == 0)
    # Enough control regularisation makes Q_uu + mu I positive definite again.
    if regularization == "control":
        assert ilqr_backward(A, B, lx, lxx, lu, luu, lux, 100.0, -lim, lim, None, regularization).failed_at == -1
    # box_qp alone reports it for the free set
    res = box_qp(np.diag([1.0, -1.0]), np.array([0.1, 0.1]), -np.ones(2), np.ones(2))
    assert not res.ok and res.chol is None


# ------------------------------------------------------- on the real simulator
def test_linear_quadratic_problem_converges_in_one_iteration_to_lqr():
    task = point_mass_task()
    # mu starts at 0: the first step is then the unregularised Gauss-Newton step,
    # which on an LQ problem is the exact optimum.
    result = run(task, ilqr.ILQROptions(mu_init=0.0))
    # The exact LQ solution from the hand-derived linear dynamics.
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[DT * DT / MASS], [DT / MASS]])
    K, _ = tvlqr(np.tile(A, (HORIZON, 1, 1)), np.tile(B, (HORIZON, 1, 1)),
                 np.diag([W_POS, W_VEL]), np.array([[R_U]]), np.diag([W_POS_T, W_VEL_T]))
    x, u_lqr = task.x0.copy(), []
    for t in range(HORIZON):
        u_lqr.append(K[t] @ x)
        x = A @ x + B @ u_lqr[-1]
    assert result.converged
    assert result.iterations == 1, result.history
    np.testing.assert_allclose(result.u, np.array(u_lqr), rtol=1e-6, atol=1e-6)
    # The identification of the final nominal is the true linear model.
    np.testing.assert_allclose(result.A, np.tile(A, (HORIZON, 1, 1)), atol=1e-6)
    np.testing.assert_allclose(result.B, np.tile(B, (HORIZON, 1, 1)), atol=1e-7)


def test_line_search_never_accepts_a_cost_increase_and_limits_hold():
    task = tasks.load("cartpole")
    costs = []
    result = run(task, ilqr.ILQROptions(max_iterations=25), callback=lambda it, c, info: costs.append(c))
    history = np.array(result.history)
    assert np.all(np.diff(history) < 0), history
    np.testing.assert_array_equal(history[1:], costs)
    # The limits are active (the swing-up saturates) and never exceeded.
    assert np.all(result.u >= task.control_low) and np.all(result.u <= task.control_high)
    assert np.any(np.isclose(np.abs(result.u), task.control_high))
    # The reported cost is the cost of the reported trajectory, re-simulated.
    with task.system(2) as system:
        out = system.rollout(task.x0, result.u)
    np.testing.assert_allclose(out.x[0], result.x, rtol=1e-9, atol=1e-9)
    assert task.cost.total(out.x[0], result.u, out.sensordata[0]) == pytest.approx(result.cost, rel=1e-9)


def test_bracketing_line_search_finds_the_better_cartpole_basin():
    # Taking the first acceptable long step (no bracketing) ends in the swing-up
    # that costs about 6850; bracketing reaches about 5460, below the paper's
    # gradient descent (5476 after 2000 Adam iterations). The greedy rule alone: its momentum
    # candidates would rescue part of it (6491).
    task = tasks.load("cartpole")
    greedy = run(task, ilqr.ILQROptions(line_search_bracket=False, alpha_trusted=0.5, momentum=()))
    bracketed = run(task, ilqr.ILQROptions())
    assert greedy.cost > 6500
    assert bracketed.cost < 5476
    assert bracketed.converged


def test_expansion_goes_past_the_full_step_in_a_flat_valley():
    # The pendulum's last 35 iterations are full steps at mu = 0 that gain twice
    # their predicted decrease: longer steps get there in fewer iterations, lower.
    task = tasks.load("pendulum")
    alphas = []
    plain = run(task, ilqr.ILQROptions(expand_alphas=()))
    expanded = run(task, ilqr.ILQROptions(), callback=lambda it, c, info: alphas.append(info["alpha"]))
    assert max(alphas) > 1.0 and set(alphas) - {1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001} <= {3.0, 10.0}
    assert expanded.converged and plain.converged
    assert expanded.cost < plain.cost
    assert expanded.iterations <= 0.8 * plain.iterations, (expanded.iterations, plain.iterations)
    assert np.all(np.diff(expanded.history) < 0)


def test_expansion_needs_a_full_step_that_beat_its_prediction():
    from d2c.lqr import BackwardPass
    from d2c.optimize.line_search import expansion_steps
    options = ilqr.ILQROptions()
    # predicted decrease of the full step: -(e0 + e1) = 1
    bp = BackwardPass(k=np.zeros((1, 1)), K=np.zeros((1, 1, 1)), expected=np.array([-2.0, 1.0]), failed_at=-1,
                      clamped=0)
    alphas, ok = np.array([1.0, 0.5]), np.array([True, True])
    np.testing.assert_array_equal(expansion_steps(10.0, bp, alphas, np.array([8.0, 9.0]), ok, options), [3.0, 10.0])
    assert expansion_steps(10.0, bp, alphas, np.array([8.6, 9.0]), ok, options) is None  # gained 1.4 < 1.5 x 1
    assert expansion_steps(10.0, bp, alphas, np.array([9.0, 8.0]), ok, options) is None  # alpha 0.5 won
    assert expansion_steps(10.0, bp, alphas, np.array([8.0, 9.0]), ok, ilqr.ILQROptions(expand_alphas=())) is None


def test_stall_window_stops_a_slow_creep_and_is_a_convergence():
    task = tasks.load("cartpole")
    # tol 0.1 with a window of one step: the swing-up stalls (a step gaining
    # less than 10 %) before its predicted decrease falls below 10 %.
    result = run(task, ilqr.ILQROptions(stall_window=1, tol=0.1))
    assert result.converged and "over 1 iterations" in result.message
    h = result.history
    assert h[-2] - h[-1] < 0.1 * abs(h[-1])
    assert all(a - b >= 0.1 * abs(b) for a, b in zip(h[:-2], h[1:-1]))


def test_model_free_and_model_based_agree_on_pendulum():
    task = tasks.load("pendulum")
    free = run(task, ilqr.ILQROptions())
    model = run(task, ilqr.ILQROptions(derivatives="model"))
    assert free.converged and model.converged
    assert free.cost == pytest.approx(model.cost, rel=1e-2)
    assert task.cost.terminal_error(free.x[-1], free.sensordata[-1]) < 0.1
    assert np.all(np.abs(free.u) <= task.control_high)
    # The identified linearisation of the final nominal matches MuJoCo's.
    with task.system(2) as system:
        A, B = transition_jacobians(system, free.full, free.u)
    np.testing.assert_allclose(free.A, A, atol=1e-5 * np.abs(A).max())
    np.testing.assert_allclose(free.B, B, atol=1e-5 * np.abs(B).max())


def test_rk4_model_derivatives_match_identification():
    # cart-pole integrates with RK4, which mjd_transitionFD refuses: the own
    # finite differences must agree with the model-free identification.
    task = tasks.load("cartpole")
    rng = np.random.default_rng(3)
    u = task.clip(1.0 * rng.standard_normal((task.horizon, task.nu)))
    with task.system(2) as system:
        out = system.rollout(task.x0, u)
        # away from the rail's end stops, where the dynamics are not smooth
        assert np.all(np.abs(out.x[0, :, 0]) < 0.5 * task.model.jnt_range[0, 1])
        A, B = transition_jacobians(system, out.full[0], u)
        from d2c.identify import collect_perturbations, identify_ltv

        Ai, Bi = identify_ltv(*collect_perturbations(system, out.full[0], u, rng=rng, sigma_x=1e-6, sigma_u=1e-5))
    np.testing.assert_allclose(Ai, A, atol=1e-5 * np.abs(A).max())
    np.testing.assert_allclose(Bi, B, atol=1e-5 * np.abs(B).max())


def test_same_seed_gives_identical_arrays():
    task = tasks.load("cartpole")
    a = run(task, ilqr.ILQROptions(max_iterations=8), seed=5)
    b = run(task, ilqr.ILQROptions(max_iterations=8), seed=5)
    for name in ("u", "x", "full", "sensordata"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.history == b.history


@pytest.mark.parametrize("momentum", [(), (2.0,)])
def test_checkpoint_resume_is_bit_identical(momentum):
    task = tasks.load("cartpole")
    options = ilqr.ILQROptions(max_iterations=10, momentum=momentum)
    states = []
    whole = run(task, options, checkpoint=lambda s: states.append(copy.deepcopy(s)))
    assert [s["iteration"] for s in states] == list(range(1, len(states) + 1))
    mid = states[3]
    assert mid["u_back"].shape[0] == 2  # the momentum's memory is in the checkpoint
    # Resume in a fresh generator whose state is the checkpoint's (as after a restart).
    with task.system(2) as system:
        resumed = solve(ilqr, Problem.from_task(task, system), np.zeros((task.horizon, task.nu)), options,
                        np.random.default_rng(123), resume=mid)
    for name in ("u", "x", "full", "sensordata"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(whole, name))
    assert resumed.history == whole.history
    assert (resumed.rollouts, resumed.physics_steps) == (whole.rollouts, whole.physics_steps)
    if momentum:  # its candidates were rolled out: one more closed loop per iteration after a short step
        assert whole.rollouts != run(task, ilqr.ILQROptions(max_iterations=10, momentum=())).rollouts


def test_momentum_direction_only_after_two_steps_and_not_after_a_newton_step():
    u = np.ones((3, 1))
    state = type("S", (), {})()
    state.u, state.u_back, state.last_alpha, state.last_mu = u, np.zeros((0, 3, 1)), 0.25, 1.0
    on = ilqr.ILQROptions(momentum=(2.0,))
    assert ilqr._momentum(state, on) is None  # no memory yet
    state.u_back = np.stack([np.zeros((3, 1)), 0.5 * np.ones((3, 1))])
    np.testing.assert_array_equal(ilqr._momentum(state, on), u)  # ubar_k - ubar_{k-2}
    assert ilqr._momentum(state, ilqr.ILQROptions(momentum=())) is None  # () turns it off
    state.last_alpha, state.last_mu = 1.0, 0.0
    assert ilqr._momentum(state, on) is None  # after the Newton step the expansion acts instead


def test_momentum_is_on_by_default_and_zero_turns_it_off():
    from d2c.train import TrainConfig, method_options
    assert ilqr.ILQROptions().momentum == (2.0,)
    assert method_options(TrainConfig(task="pendulum"))[1].momentum == (2.0,)
    assert method_options(TrainConfig(task="pendulum", momentum=0))[1].momentum == ()
    assert method_options(TrainConfig(task="pendulum", momentum=1.5))[1].momentum == (1.5,)
    from d2c.train import train
    summary = train(tasks.load("pendulum"), TrainConfig(task="pendulum", starts=1, max_iterations=2)).summary
    assert summary["momentum"] == [2.0] and summary["config"]["momentum"] is None  # the resolved value is recorded
    assert train(tasks.load("pendulum"), TrainConfig(task="pendulum", method="gd", max_iterations=2)).summary[
        "momentum"] is None


def test_momentum_cuts_the_swimmers_zigzag_creep():
    # On the swimmer the accepted steps alternate (consecutive control changes at -0.5 cosine, every
    # other one at +0.9): their two-step sum extended twice gets to the plain run's answer with a
    # fraction of its physics and goes on lower (measured seed 1, T = 300: 0.36x, 308.9 against 314.1).
    import dataclasses
    task = dataclasses.replace(tasks.load("swimmer3"), horizon=300)
    traces = {}
    for momentum in ((), (2.0,)):
        options = ilqr.ILQROptions(momentum=momentum)
        rng_init, rng_open = (np.random.default_rng(s) for s in np.random.SeedSequence(1).spawn(2))
        with task.system(2) as system:
            problem = Problem.from_task(task, system)
            state = ilqr.init(problem, initial_controls(task, rng_init), options, rng_open)
            trace = [(state.physics_steps, state.cost)]
            while not state.done:
                state = ilqr.step(problem, state, options)
                trace.append((state.physics_steps, state.cost))
        assert state.converged, state.message
        traces[momentum] = trace
    plain, fast = traces[()], traces[(2.0,)]
    assert fast[-1][1] <= plain[-1][1]
    reached = next(p for p, j in fast if j <= plain[-1][1])
    assert reached <= 0.7 * plain[-1][0], (reached, plain[-1][0])
