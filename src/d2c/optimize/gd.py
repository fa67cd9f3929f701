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
from d2c.optimize import Callback, OpenLoopResult, RolloutCounter
from d2c.system import MujocoSystem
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
) -> OpenLoopResult:
    horizon, nu = u_init.shape
    half = 0.5 * (task.control_high - task.control_low)
    counter = RolloutCounter(system.substeps)
    x0 = system.full_state(task.x0)

    def costs(U: np.ndarray):
        out = system.rollout_full(x0, U, check=False)
        counter.add(U.shape[0], horizon)
        J = task.cost.total(out.x, U, out.sensordata)
        J[out.diverged] = np.inf
        return J, out

    u = task.clip(u_init)
    J, out = costs(u[None])
    cost = float(J[0])
    if not np.isfinite(cost):
        raise ValueError("the initial controls make the simulation diverge; lower init_noise or the control limits")
    best = out
    history = [cost]
    dim = horizon * nu
    m = options.directions or min(dim, 64)
    alpha = options.step
    stalls = 0
    beta1, beta2 = 0.9, 0.999
    mom = np.zeros((horizon, nu))
    sec = np.zeros((horizon, nu))
    converged = False
    message = "iteration cap reached"
    it = 0
    for it in range(1, options.max_iterations + 1):
        # Gradient in normalised control units (u / half-range).
        D = perturbation_directions(rng, m, dim).reshape(m, horizon, nu) * options.sigma
        Up = task.clip(u[None] + D * half)
        Um = task.clip(u[None] - D * half)
        Jpm, _ = costs(np.concatenate([Up, Um]))
        dJ = Jpm[:m] - Jpm[m:]
        dJ[~np.isfinite(dJ)] = 0.0
        # Exact projection for orthogonal D: g = D' (D D')^{-1} dJ / 2.
        g = np.einsum("j,jtk->tk", dJ, D) / (2.0 * options.sigma**2 * dim)
        gnorm = np.sqrt(np.mean(g**2))
        if gnorm == 0:
            converged, message = True, "zero gradient estimate"
            break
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
            best = type(outc)(x=outc.x[k : k + 1], sensordata=outc.sensordata[k : k + 1], full=outc.full[k : k + 1], diverged=outc.diverged[k : k + 1])
            alpha = float(steps[k])
            stalls = stalls + 1 if improvement < options.tol else 0
        else:
            alpha *= _STEP_FACTORS[-1] ** 2
            stalls += 1
        history.append(cost)
        if callback is not None and callback(it, cost, {"alpha": alpha}):
            message = "stopped by callback"
            break
        if stalls >= options.patience:
            converged, message = True, f"relative cost decrease below {options.tol:g} for {options.patience} iterations"
            break
    return OpenLoopResult(
        u=u,
        x=best.x[0],
        full=best.full[0],
        sensordata=best.sensordata[0],
        cost=cost,
        iterations=it,
        rollouts=counter.rollouts,
        physics_steps=counter.physics_steps,
        converged=converged,
        history=history,
        message=message,
    )
