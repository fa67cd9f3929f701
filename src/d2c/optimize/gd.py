"""The paper's open-loop method: gradient descent with a perturbation gradient.

Sec. IV-A of the paper perturbs the whole control sequence U (T x nu numbers)
with zero-mean Gaussian noise and estimates dJ/dU from the rollout costs
(eqs. 17-19). This module uses the equivalent batch estimator with two
improvements that keep its spirit (black box, rollouts only):

- antithetic (central) pairs U + dU_j, U - dU_j, so the estimate has no
  O(sigma^2) bias and no variance from the baseline cost;
- directions dU_j from a random orthogonal basis, so with m directions the
  estimate is the exact projection of the gradient onto an m-dimensional random
  subspace (with m = T nu: the finite-difference gradient itself).

The step U <- clip(U - alpha g) takes the best alpha from a batch of candidates
rolled out in parallel; alpha adapts between iterations. Stops when the relative
cost decrease stays below ``tol`` for ``patience`` iterations, when no step size
decreases the cost, or at ``max_iterations``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2c.identify import perturbation_directions
from d2c.optimize import Callback, Checkpoint, OpenLoopResult, RolloutCounter
from d2c.system import MujocoSystem, SimulationDiverged
from d2c.task import Task


@dataclass
class GDOptions:
    """Settings of the gradient-descent optimiser.

    max_iterations: iteration cap.
    directions: perturbation directions per iteration (default min(T nu, 64)).
    sigma: perturbation size as a fraction of the control half-range.
    step: initial step size (in units of the control half-range per unit of
        normalised gradient); adapted by the line search.
    tol: relative cost decrease that counts as progress.
    patience: iterations without progress before stopping.
    """

    max_iterations: int = 2000
    directions: int | None = None
    sigma: float = 1e-3
    step: float = 0.1
    tol: float = 1e-5
    patience: int = 10


# Candidate multipliers of the step size, rolled out together each iteration.
_STEP_FACTORS = np.array([4.0, 2.0, 1.0, 0.5, 0.25, 0.125])


def optimize(
    task: Task,
    system: MujocoSystem,
    u_init: np.ndarray,
    options: GDOptions,
    rng: np.random.Generator,
    callback: Callback | None = None,
    checkpoint: Checkpoint | None = None,
    resume: dict | None = None,
) -> OpenLoopResult:
    """Gradient descent from ``u_init`` (or from a checkpointed ``resume`` state).

    ``checkpoint(state)`` gets the complete state after every iteration; the
    state of a finished run has ``done`` set, and resuming from it returns the
    same result without another rollout.
    """
    horizon, nu = u_init.shape
    half = 0.5 * (task.control_high - task.control_low)
    counter = RolloutCounter(system.substeps)
    x0 = system.full_state(task.x0)

    def costs(U: np.ndarray):
        out = system.rollout_full(x0, U, check=False)
        counter.add(U.shape[0], horizon)
        counter.diverged += int(out.diverged.sum())
        J = task.cost.total(out.x, U, out.sensordata)
        # A diverged rollout (NaN/Inf or MuJoCo's instability reset) never wins.
        J[out.diverged | ~np.isfinite(J)] = np.inf
        return J, out

    dim = horizon * nu
    m = options.directions or min(dim, 64)
    beta1, beta2 = 0.9, 0.999
    if resume is None:
        u = task.clip(u_init)
        J, out = costs(u[None])
        cost = float(J[0])
        if not np.isfinite(cost):
            raise SimulationDiverged(
                "the initial controls make the simulation diverge (NaN/Inf or MuJoCo instability); "
                "lower init_noise or the control limits, or reduce the model timestep"
            )
        best_x, best_full, best_sens = out.x[0], out.full[0], out.sensordata[0]
        history = [cost]
        alpha = options.step
        stalls = 0
        mom = np.zeros((horizon, nu))
        sec = np.zeros((horizon, nu))
        converged, done = False, False
        message = "iteration cap reached"
        it = 0
    else:
        u = np.array(resume["u"], dtype=float)
        if u.shape != (horizon, nu):
            raise ValueError(f"checkpoint controls have shape {u.shape}, the task needs {(horizon, nu)}")
        cost, alpha, stalls = float(resume["cost"]), float(resume["alpha"]), int(resume["stalls"])
        best_x, best_full, best_sens = (np.array(resume[k], dtype=float) for k in ("x", "full", "sensordata"))
        mom, sec = np.array(resume["mom"], dtype=float), np.array(resume["sec"], dtype=float)
        history = [float(v) for v in resume["history"]]
        converged, done, message = bool(resume["converged"]), bool(resume["done"]), str(resume["message"])
        it = int(resume["iteration"])
        counter.rollouts, counter.physics_steps = int(resume["rollouts"]), int(resume["physics_steps"])
        counter.diverged = int(resume["diverged"])
        rng.bit_generator.state = resume["rng"]

    def state() -> dict:
        return {
            "iteration": it, "u": u, "cost": cost, "alpha": alpha, "stalls": stalls, "mom": mom, "sec": sec,
            "x": best_x, "full": best_full, "sensordata": best_sens, "history": list(history),
            "converged": converged, "done": done, "message": message,
            "rollouts": counter.rollouts, "physics_steps": counter.physics_steps, "diverged": counter.diverged,
            "rng": rng.bit_generator.state,
        }

    while not done and it < options.max_iterations:
        it += 1
        # Gradient in normalised control units (u / half-range).
        D = perturbation_directions(rng, m, dim).reshape(m, horizon, nu) * options.sigma
        Up = task.clip(u[None] + D * half)
        Um = task.clip(u[None] - D * half)
        Jpm, _ = costs(np.concatenate([Up, Um]))
        dJ = Jpm[:m] - Jpm[m:]
        # A pair with a diverged side says nothing about the local slope: drop it.
        dJ[~np.isfinite(dJ)] = 0.0
        # Exact projection for orthogonal D: g = D' (D D')^{-1} dJ / 2.
        g = np.einsum("j,jtk->tk", dJ, D) / (2.0 * options.sigma**2 * dim)
        gnorm = np.sqrt(np.mean(g**2))
        if gnorm == 0:
            converged, done, message = True, True, "zero gradient estimate"
        else:
            # Adam-style moments: a first-order method, but scaled per control so the
            # badly conditioned terminal costs do not force tiny steps everywhere.
            mom = beta1 * mom + (1 - beta1) * g
            sec = beta2 * sec + (1 - beta2) * g**2
            mhat, vhat = mom / (1 - beta1**it), sec / (1 - beta2**it)
            direction = mhat / (np.sqrt(vhat) + 1e-12 * gnorm)
            steps = alpha * _STEP_FACTORS
            cand = task.clip(u[None] - steps[:, None, None] * direction[None] * half)
            Jc, outc = costs(cand)
            k = int(np.argmin(Jc))
            if Jc[k] < cost:
                improvement = (cost - Jc[k]) / max(abs(cost), 1e-12)
                u, cost = cand[k], float(Jc[k])
                best_x, best_full, best_sens = outc.x[k], outc.full[k], outc.sensordata[k]
                alpha = float(steps[k])
                stalls = stalls + 1 if improvement < options.tol else 0
            else:
                # Every candidate costs more or diverged: shrink the step and retry.
                alpha *= _STEP_FACTORS[-1] ** 2
                stalls += 1
            history.append(cost)
            if stalls >= options.patience:
                converged, done = True, True
                message = f"relative cost decrease below {options.tol:g} for {options.patience} iterations"
        # Checkpoint before the callback, so a stop requested by the callback
        # (e.g. Ctrl-C) leaves a state that resumes as if nothing had happened.
        if checkpoint is not None:
            checkpoint(state())
        if callback is not None and callback(it, cost, {"alpha": alpha, "diverged": counter.diverged}) and not done:
            message = "stopped by callback"
            break
    return OpenLoopResult(
        u=u,
        x=best_x,
        full=best_full,
        sensordata=best_sens,
        cost=cost,
        iterations=it,
        rollouts=counter.rollouts,
        physics_steps=counter.physics_steps,
        converged=converged,
        history=history,
        message=message,
        diverged_rollouts=counter.diverged,
    )
