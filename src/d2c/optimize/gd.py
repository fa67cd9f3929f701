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

The step is Adam's (a first-order rule with per-control step sizes) at a fixed
learning rate, in units of the control half-range. A greedy line search along
the gradient (tried first) stopped in a local minimum of the cart-pole swing-up
in 10 of 12 starts (terminal error 0.17-1.9); fixed-step Adam carries momentum
through them and solved 12 of 12 (terminal error 0.047-0.067 at lr 0.03, measured
from zero and random starts, seeds 0-2). The best iterate is kept; a step whose
rollout diverges is undone and the learning rate halved. Stops when the best cost
has not improved by a relative ``tol`` for ``patience`` iterations the rate is
halved and the run goes on from the best point (``patience // 4`` iterations per
later plateau); it stops after ``halvings`` such plateaus, or at ``max_iterations``.
A fixed rate plateaued at 0.14 m from the swimmer6 target (the 64-direction
gradient estimate of its 4500 controls is noisy); a smaller rate goes on.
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
    learning_rate: Adam step size, as a fraction of the control half-range.
    tol: relative decrease of the best cost that counts as progress.
    patience: iterations without progress before the first halving of the
        rate (later plateaus: patience // 4).
    halvings: plateaus (rate halvings) before stopping.
    """

    max_iterations: int = 2000
    directions: int | None = None
    sigma: float = 1e-3
    learning_rate: float = 0.03
    tol: float = 1e-4
    patience: int = 200
    halvings: int = 6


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
        best_u, best_x, best_full, best_sens = u, out.x[0], out.full[0], out.sensordata[0]
        history = [cost]  # best cost so far, per iteration
        lr = options.learning_rate
        last_progress = 0
        mom = np.zeros((horizon, nu))
        sec = np.zeros((horizon, nu))
        converged, done = False, False
        message = "iteration cap reached"
        it = 0
    else:
        u = np.array(resume["u"], dtype=float)
        if u.shape != (horizon, nu):
            raise ValueError(f"checkpoint controls have shape {u.shape}, the task needs {(horizon, nu)}")
        best_u = np.array(resume["best_u"], dtype=float)
        cost, lr, last_progress = float(resume["cost"]), float(resume["lr"]), int(resume["last_progress"])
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
            "iteration": it, "u": u, "best_u": best_u, "cost": cost, "lr": lr, "last_progress": last_progress,
            "mom": mom, "sec": sec, "x": best_x, "full": best_full, "sensordata": best_sens, "history": list(history),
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
        if not np.any(g):
            converged, done, message = True, True, "zero gradient estimate"
        else:
            mom = beta1 * mom + (1 - beta1) * g
            sec = beta2 * sec + (1 - beta2) * g**2
            mhat, vhat = mom / (1 - beta1**it), sec / (1 - beta2**it)
            step = lr * mhat / (np.sqrt(vhat) + 1e-12 * np.sqrt(np.mean(vhat)))
            u_new = task.clip(u - step * half)
            Jn, outn = costs(u_new[None])
            if not np.isfinite(Jn[0]):
                # Diverged: undo the step from the best point, with a smaller rate.
                u, lr = best_u, 0.5 * lr
                mom[:] = 0.0
            else:
                u = u_new
                if Jn[0] < cost:
                    if (cost - Jn[0]) > options.tol * abs(cost):
                        last_progress = it
                    cost = float(Jn[0])
                    best_u, best_x, best_full, best_sens = u, outn.x[0], outn.full[0], outn.sensordata[0]
            history.append(cost)
            plateaus = round(np.log2(options.learning_rate / lr)) if lr < options.learning_rate else 0
            if it - last_progress >= (options.patience if plateaus == 0 else max(1, options.patience // 4)):
                if plateaus >= options.halvings:
                    converged, done = True, True
                    message = f"best cost improved less than {options.tol:g} (relative) at {plateaus} rate halvings"
                else:
                    u, lr, last_progress = best_u, 0.5 * lr, it
                    mom[:] = 0.0
        # Checkpoint before the callback, so a stop requested by the callback
        # (e.g. Ctrl-C) leaves a state that resumes as if nothing had happened.
        if checkpoint is not None:
            checkpoint(state())
        if callback is not None and callback(it, cost, {"lr": lr, "diverged": counter.diverged}) and not done:
            message = "stopped by callback"
            break
    return OpenLoopResult(
        u=best_u,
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
