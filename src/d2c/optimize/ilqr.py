"""iLQR with box control limits, model-free or with model derivatives.

One iteration around the nominal (xbar, ubar), cost J:

1. linearise: A_t, B_t for every t at once. ``derivatives="rollouts"`` (the
   ``ilqr`` method, model-free): :func:`d2c.identify.collect_perturbations`
   (one-control-step rollouts at every t in one batched call, forward
   differences by default, see :class:`ILQROptions`) and the least squares of
   :func:`d2c.identify.identify_ltv`.
   ``derivatives="model"`` (``ilqr-model``): :mod:`d2c.model_derivatives`
   (MuJoCo's ``mjd_transitionFD``; own finite differences for RK4).
2. cost derivatives: analytic (Gauss-Newton), :meth:`d2c.cost.Cost.derivatives`.
3. backward pass: :func:`d2c.lqr.ilqr_backward` (box-QP for the limits,
   Levenberg-Marquardt regularisation mu on Vxx).
4. forward pass / line search: closed-loop rollouts
   u_t = clip(ubar_t + alpha k_t + K_t (x_t (-) xbar_t)) for a batch of step
   sizes alpha at once, stepped one control step at a time (the feedback needs
   x_t). A candidate is accepted only if its cost is lower than J, it did not
   diverge, and the actual decrease is at least ``accept_ratio`` times the
   decrease predicted for *its own* alpha, alpha e0 + alpha^2 e1. The
   lowest-cost accepted candidate wins; when it is the shortest step of its
   batch, the next batch is rolled out too before choosing (the cost may fall
   further at shorter steps: bracketing instead of the first acceptable
   step). If no step size of the schedule is
   accepted, mu grows and steps 3-4 repeat on the same linearisation. After
   an accepted step mu shrinks if the step was long (alpha >= alpha_trusted)
   and grows if it was short (alpha < alpha_distrusted): the step the line
   search had to take says how far the quadratic model can be trusted. The
   growth/shrink factors follow Tassa et al. 2012. On the swimmers, shrinking
   after every accepted step (the textbook rule) left mu at 0 while the line
   search kept needing alpha = 0.01-0.03; the rule above reached the same
   cost in about half the iterations. With bracketing the line search often
   picks alpha = 0.25; with alpha_trusted = 0.5 that left mu frozen (neither
   rule fired) while the 6-link swimmer crept on at alpha = 0.25 for 99
   iterations; alpha_trusted = 0.25 (no step size of the schedule between the
   two thresholds) converged in 67.

A candidate is accepted only once it is linearised too (its perturbed
rollouts may diverge near a stability edge; then the next best is tried), so
the A_t, B_t at hand are always those of the current nominal: the closed loop
reuses the final ones. Checkpoints carry them.

Termination (every loop is bounded): converged when the predicted decrease of
a full step without regularisation (mu = 0; a small prediction with mu > 0
first lowers mu), or the decrease achieved by a previous full step taken at
mu = 0, is below ``tol`` times J, or when J fell by less than ``tol`` per
iteration on average over the last ``stall_window`` iterations. Otherwise the
optimiser stops at ``max_iterations``, at mu > ``mu_max`` (no descent found),
or when the callback asks.

The optimiser contract (callback, checkpoint/resume, divergence) is that of
:mod:`d2c.optimize`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2c.identify import collect_perturbations, identify_ltv
from d2c.lqr import ilqr_backward
from d2c.model_derivatives import transition_jacobians
from d2c.optimize import Callback, Checkpoint, OpenLoopResult, RolloutCounter
from d2c.system import MujocoSystem, SimulationDiverged
from d2c.task import Task

DERIVATIVES = ("rollouts", "model")
# Regularisation decreases allowed per iteration when the predicted decrease is
# small (each halves mu or more; from 1e10 to 0 takes fewer than 20).
_MAX_RELAXATIONS = 30


@dataclass
class ILQROptions:
    """Settings of the iLQR optimiser.

    derivatives: ``rollouts`` (model-free identification) or ``model``.
    max_iterations: iteration cap (an iteration = one linearisation).
    id_samples: perturbations per time step (default nx + nu, the fewest that
        determine A_t, B_t; orthogonal directions make that exact).
    id_sigma: perturbation size (states; controls: times the half-range).
    id_central: central (True) or forward differences. Measured against
        centred ``mjd_transitionFD`` (eps 1e-6) on random nominals, max relative
        error of A / B: forward differences at sigma 1e-7 gave 7e-8 / 1e-8
        (pendulum), 7e-8 / 1e-7 (cart-pole), 1.2e-4 / 6e-6 (swimmer3, the A
        floor is the reference's own error at a joint limit), 2e-6 / 8e-6
        (swimmer6): as accurate as central differences at 1e-6 for half the
        rollouts (N + 1 instead of 2 N per step). Larger sigmas see curvature
        (forward at 1e-4: up to 2e-2 on the swimmers).
    mu_init, mu_min, mu_max, mu_factor: the regularisation schedule.
    alphas: candidate step sizes, largest first.
    line_search_batch: step sizes rolled out together; the next batch is tried
        only if none of a batch is accepted (or, with ``line_search_bracket``,
        if the best accepted one is the batch's shortest).
    line_search_bracket: see the module docstring, step 4.
    accept_ratio: minimum ratio of actual to predicted decrease.
    tol: relative decrease below which the optimiser has converged. At 1e-3
        the swimmers stopped part-way down a slow descent, wherever it first
        fell below 0.1 % per iteration (swimmer6: model-free 1064.8 vs
        ilqr-model 1045.3, seed 0); at 3e-4 both go on to 1017.9 / 1012.7
        (swimmer3: 348.38 / 348.44) in 122 / 140 iterations.
    stall_window: iterations over which an average relative decrease below
        ``tol`` also counts as converged (0: off).
    """

    derivatives: str = "rollouts"
    max_iterations: int = 200
    id_samples: int | None = None
    id_sigma: float = 1e-7
    id_central: bool = False
    mu_init: float = 1e-3
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 2.0
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001)
    regularization: str = "state"
    alpha_trusted: float = 0.25
    alpha_distrusted: float = 0.2
    line_search_batch: int = 2
    line_search_bracket: bool = True
    accept_ratio: float = 0.1
    tol: float = 3e-4
    stall_window: int = 10


def optimize(
    task: Task,
    system: MujocoSystem,
    u_init: np.ndarray,
    options: ILQROptions,
    rng: np.random.Generator,
    callback: Callback | None = None,
    checkpoint: Checkpoint | None = None,
    resume: dict | None = None,
) -> OpenLoopResult:
    """iLQR from ``u_init`` (or from a checkpointed ``resume`` state); see the module docstring."""
    if options.derivatives not in DERIVATIVES:
        raise ValueError(f"unknown derivatives {options.derivatives!r}; use one of {DERIVATIVES}")
    horizon, nu = u_init.shape
    half = 0.5 * (task.control_high - task.control_low)
    counter = RolloutCounter(system.substeps)
    cost_fn = task.cost
    alphas_all = np.asarray(options.alphas, dtype=float)
    batch = max(1, int(options.line_search_batch))
    samples = options.id_samples or system.nx + nu

    def forward(full0, x_nom, u_nom, k, K, alphas):
        """Costs and trajectories of the closed-loop iLQR steps for the step sizes alphas (compiled, all at once)."""
        u_ff = u_nom[None] + alphas[:, None, None] * k[None]  # (n, T, nu)
        out, U = system.closed_loop(full0, u_ff, K, x_nom[:horizon], task.control_low, task.control_high)
        counter.add(alphas.shape[0], horizon)
        counter.diverged += int(out.diverged.sum())
        with np.errstate(invalid="ignore", over="ignore"):
            J = cost_fn.total(out.x, U, out.sensordata)
        J[out.diverged | ~np.isfinite(J)] = np.inf
        return J, out.x, out.full, U, out.sensordata

    def linearise(full, u):
        if options.derivatives == "model":
            # counted as physics steps: the centred differences step every
            # state and control coordinate both ways, plus the nominal
            counter.physics_steps += horizon * system.substeps * (2 * (system.nx + nu) + 1)
            return transition_jacobians(system, full, u)
        dX, dU, dXn = collect_perturbations(
            system, full, u, rng=rng, samples=samples, sigma_x=options.id_sigma, sigma_u=options.id_sigma * half,
            control_low=task.control_low, control_high=task.control_high, central=options.id_central,
        )
        n_roll = (2 * samples if options.id_central else samples + 1) * horizon
        counter.add(n_roll, 1, sensors=False)
        return identify_ltv(dX, dU, dXn)

    if resume is None:
        u = task.clip(u_init)
        out = system.rollout_full(system.full_state(task.x0), u[None], check=False)
        counter.add(1, horizon)
        if out.diverged[0]:
            raise ValueError("the initial controls make the simulation diverge; lower init_noise or the control limits")
        x, full, sens = out.x[0], out.full[0], out.sensordata[0]
        cost = float(cost_fn.total(x, u, sens))
        mu, delta = options.mu_init, 1.0
        k_warm = np.zeros((horizon, nu))
        history = [cost]
        last_decrease, last_alpha, last_mu = np.inf, 0.0, 0.0
        start = 1
        A, B = linearise(full, u)
    else:
        u, x, full, sens = (np.array(resume[key], dtype=float) for key in ("u", "x", "full", "sensordata"))
        cost = float(resume["cost"])
        mu, delta = float(resume["mu"]), float(resume["mu_delta"])
        k_warm = np.array(resume["k_warm"], dtype=float)
        history = [float(h) for h in resume["history"]]
        last_decrease, last_alpha = float(resume["last_decrease"]), float(resume["last_alpha"])
        last_mu = float(resume.get("last_mu", 0.0))
        counter.rollouts, counter.physics_steps = int(resume["rollouts"]), int(resume["physics_steps"])
        counter.diverged = int(resume["diverged"])
        rng.bit_generator.state = resume["rng"]
        start = int(resume["iteration"]) + 1
        A, B = np.array(resume["A"], dtype=float), np.array(resume["B"], dtype=float)

    def increase(mu, delta):
        delta = max(options.mu_factor, delta * options.mu_factor)
        return max(options.mu_min, mu * delta), delta

    def decrease(mu, delta):
        delta = min(1.0 / options.mu_factor, delta / options.mu_factor)
        mu = mu * delta
        return (mu if mu >= options.mu_min else 0.0), delta

    converged = False
    message = "iteration cap reached"
    for it in range(start, options.max_iterations + 1):
        # A, B: the linearisation of the current nominal (made when it was accepted).
        # A full, unregularised step that gained less than tol: converged.
        # With mu > 0 a small gain only says the regularisation shortened
        # the step (swimmer3 stopped at +10 % of ilqr-model's cost that way,
        # its last full step taken at mu = 1); the predicted-decrease test
        # below then lowers mu before it declares convergence.
        if last_decrease < options.tol * abs(cost) and last_alpha == 1.0 and last_mu == 0.0:
            converged, message = True, f"relative cost decrease below {options.tol:g}"
            break
        # Stalled: the cost fell by less than tol per iteration on average
        # over the last ``stall_window`` steps. Without it a long-horizon task
        # creeps on for hundreds of short regularised steps (swimmer3: about
        # 0.1 % each from iteration 80 to 200, 392 -> 341).
        w = options.stall_window
        if w and len(history) > w and history[-1 - w] - cost < w * options.tol * abs(cost):
            converged, message = True, f"cost decrease below {options.tol:g} per iteration over {w} iterations"
            break
        lx, lxx, lu, luu = cost_fn.derivatives(x, u, sens)
        du_low, du_high = task.control_low - u, task.control_high - u
        step = None
        predicted = 0.0
        relaxations = 0
        # Bounded: every pass either grows mu (until mu_max) or, at most
        # _MAX_RELAXATIONS times, shrinks it (geometrically, to 0).
        while step is None:
            bp = ilqr_backward(A, B, lx, lxx, lu, luu, None, mu, du_low, du_high, k_warm, options.regularization)
            if bp.failed_at >= 0:
                mu, delta = increase(mu, delta)
                if mu > options.mu_max:
                    break
                continue
            predicted = -float(bp.expected.sum())
            if predicted < options.tol * abs(cost):
                # A small predicted decrease is convergence only without
                # regularisation: mu (B'B) can dwarf the cost curvature and
                # shrink the step to nothing (e.g. a motor with a huge gear).
                if mu > 0 and relaxations < _MAX_RELAXATIONS:
                    relaxations += 1
                    mu, delta = decrease(mu, delta)
                    continue
                break
            seen = []  # (alphas, J, X, F, U, S, ok) of the batches rolled out so far
            for b0 in range(0, alphas_all.size, batch):
                alphas = alphas_all[b0 : b0 + batch]
                J, X, F, U, S = forward(full[0], x, u, bp.k, bp.K, alphas)
                wanted = -(alphas * bp.expected[0] + alphas**2 * bp.expected[1])
                ok = (J < cost) & (cost - J >= options.accept_ratio * wanted)
                seen.append((alphas, J, X, F, U, S, ok))
                # Bracketing: if the cost still falls at the batch's shortest
                # step, the minimum along the step lies at a shorter one, so
                # the next batch is rolled out before choosing. Taking the
                # first acceptable long step instead sent cart-pole into a
                # worse basin (6854 instead of 5462).
                if (options.line_search_bracket and ok.any() and b0 + batch < alphas_all.size
                        and np.argmin(np.where(ok, J, np.inf)) == alphas.size - 1):
                    continue
                if len(seen) > 1:
                    alphas, J, X, F, U, S, ok = (np.concatenate(z) for z in zip(*seen))
                # Best first; a candidate is taken only if it can also be
                # linearised: near a stability edge the perturbed rollouts
                # around it may diverge even though it did not.
                for j in np.argsort(np.where(ok, J, np.inf))[: int(ok.sum())]:
                    F_j, U_j = np.ascontiguousarray(F[j]), np.ascontiguousarray(U[j])
                    try:
                        A_j, B_j = linearise(F_j, U_j)
                    except SimulationDiverged as exc:
                        counter.diverged += exc.count
                        continue
                    step = (float(alphas[j]), float(J[j]), np.ascontiguousarray(X[j]), F_j, U_j,
                            np.ascontiguousarray(S[j]), A_j, B_j)
                    break
                if step is not None:
                    break
                seen.clear()  # every acceptable candidate so far failed to linearise
            if step is None:
                mu, delta = increase(mu, delta)
                if mu > options.mu_max:
                    break
        if step is None:
            if bp.failed_at < 0 and predicted < options.tol * abs(cost):
                converged, message = True, f"predicted decrease below {options.tol:g} of the cost"
            else:
                message = f"no descent step found with regularisation up to {options.mu_max:g}"
            break
        alpha, new_cost, x, full, u, sens, A, B = step
        last_decrease, last_alpha, last_mu = cost - new_cost, alpha, mu
        cost = new_cost
        k_warm = bp.k
        # Levenberg-Marquardt on the step actually taken: a full step means the
        # quadratic model is trustworthy (less regularisation); needing a short
        # one means it is trustworthy only closer to the nominal (more).
        if alpha >= options.alpha_trusted:
            mu, delta = decrease(mu, delta)
        elif alpha < options.alpha_distrusted:
            mu, delta = increase(mu, delta)
        history.append(cost)
        if checkpoint is not None:
            checkpoint({
                "method": "ilqr" if options.derivatives == "rollouts" else "ilqr-model",
                "iteration": it, "u": u, "x": x, "full": full, "sensordata": sens, "cost": cost,
                "mu": mu, "mu_delta": delta, "k_warm": k_warm, "history": list(history),
                "last_decrease": last_decrease, "last_alpha": last_alpha, "last_mu": last_mu, "rollouts": counter.rollouts,
                "physics_steps": counter.physics_steps, "diverged": counter.diverged, "A": A, "B": B,
                "rng": rng.bit_generator.state,
            })
        info = {"alpha": alpha, "mu": mu, "predicted": predicted, "clamped": bp.clamped,
                "terminal_error": float(cost_fn.terminal_error(x[-1], sens[-1]))}
        if callback is not None and callback(it, cost, info):
            message = "stopped by callback"
            break
    return OpenLoopResult(
        u=u, x=x, full=full, sensordata=sens, cost=cost, iterations=len(history) - 1,
        rollouts=counter.rollouts, physics_steps=counter.physics_steps, converged=converged,
        history=history, message=message, diverged_rollouts=counter.diverged,
        A=A, B=B,
    )
