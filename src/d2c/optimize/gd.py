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

``init(problem, u0, options, rng)`` and ``step(problem, state, options)`` are
the state machine (as :mod:`d2c.optimize.ilqr`'s). The step is Adam's (a first-order rule with per-control step sizes) at a fixed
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

import dataclasses
from dataclasses import dataclass
from typing import Any, Generator

import numpy as np

from d2c.identify import perturbation_directions
from d2c.optimize.problem import OpenLoop, Problem, serve
from d2c.optimize.state import Counts, copy_rng, stage_iterations
from d2c.system import SimulationDiverged

_BETA1, _BETA2 = 0.9, 0.999  # Adam's moment decay rates


@dataclass
class GDOptions:
    """Settings of the gradient-descent optimiser.

    max_iterations: iteration cap, per stage of a race (see ILQROptions).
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


@dataclass
class GDState:
    """The complete state of a gradient-descent run after an iteration: its fields are the checkpoint.

    u (T, nu): the current iterate; best_u, x, full, sensordata: the best
    iterate so far and its trajectory, of cost ``cost``; lr: the current rate;
    last_progress: the last iteration that improved the best cost by tol;
    mom, sec (T, nu): Adam's moments; history: best cost per iteration.
    """

    iteration: int
    u: np.ndarray
    best_u: np.ndarray
    x: np.ndarray
    full: np.ndarray
    sensordata: np.ndarray
    cost: float
    lr: float
    last_progress: int
    mom: np.ndarray
    sec: np.ndarray
    history: list[float]
    rollouts: int
    physics_steps: int
    diverged: int
    rng: np.random.Generator
    done: bool = False
    converged: bool = False
    message: str = ""


State = GDState  # the protocol's name for it


def info(problem: Problem, state: GDState) -> dict[str, Any]:
    """What a progress callback reports about the last iteration."""
    return {"lr": state.lr, "diverged": state.diverged}


def _costs(problem: Problem, U: np.ndarray, counts: Counts) -> Generator[Any, Any, tuple[np.ndarray, Any]]:
    out = yield OpenLoop(problem.x0, U)
    counts.add(U.shape[0], problem.horizon, problem.system.substeps)
    counts.diverged += int(out.diverged.sum())
    J = problem.cost.total(out.x, U, out.sensordata)
    # A diverged rollout (NaN/Inf or MuJoCo's instability reset) never wins.
    J[out.diverged | ~np.isfinite(J)] = np.inf
    return J, out


def init_steps(problem: Problem, u0: np.ndarray, options: GDOptions,
               rng: np.random.Generator) -> Generator[Any, Any, GDState]:
    """The generator behind :func:`init`."""
    counts = Counts()
    u = problem.clip(u0)
    J, out = yield from _costs(problem, u[None], counts)
    cost = float(J[0])
    if not np.isfinite(cost):
        raise SimulationDiverged(
            "the initial controls make the simulation diverge (NaN/Inf or MuJoCo instability); "
            "lower init_noise or the control limits, or reduce the model timestep"
        )
    return GDState(iteration=0, u=u, best_u=u, x=out.x[0], full=out.full[0], sensordata=out.sensordata[0],
                   cost=cost, lr=options.learning_rate, last_progress=0, mom=np.zeros_like(u), sec=np.zeros_like(u),
                   history=[cost], rollouts=counts.rollouts, physics_steps=counts.physics_steps,
                   diverged=counts.diverged, rng=copy_rng(rng), message="iteration cap reached")


def init(problem: Problem, u0: np.ndarray, options: GDOptions, rng: np.random.Generator) -> GDState:
    """The state at iteration 0: u0 (clipped) rolled out."""
    return serve(problem.system, init_steps(problem, u0, options, rng))


def _gradient(problem: Problem, u: np.ndarray, options: GDOptions, rng: np.random.Generator,
              counts: Counts) -> Generator[Any, Any, np.ndarray]:
    """The antithetic perturbation estimate of dJ/du in normalised control units (u / half-range)."""
    horizon, nu = u.shape
    dim = horizon * nu
    m = options.directions or min(dim, 64)
    half = problem.half_range
    D = perturbation_directions(rng, m, dim).reshape(m, horizon, nu) * options.sigma
    Jpm, _ = yield from _costs(problem, np.concatenate([problem.clip(u[None] + D * half),
                                                        problem.clip(u[None] - D * half)]), counts)
    dJ = Jpm[:m] - Jpm[m:]
    # A pair with a diverged side says nothing about the local slope: drop it.
    dJ[~np.isfinite(dJ)] = 0.0
    # Exact projection for orthogonal D: g = D' (D D')^{-1} dJ / 2.
    return np.einsum("j,jtk->tk", dJ, D) / (2.0 * options.sigma**2 * dim)


def step_steps(problem: Problem, state: GDState, options: GDOptions) -> Generator[Any, Any, GDState]:
    """The generator behind :func:`step`."""
    if state.done:
        return state
    if stage_iterations(state) >= options.max_iterations:
        return dataclasses.replace(state, done=True)
    it = state.iteration + 1
    rng, counts = copy_rng(state.rng), Counts(state.rollouts, state.physics_steps, state.diverged)
    s = dict(u=state.u, best_u=state.best_u, x=state.x, full=state.full, sensordata=state.sensordata,
             cost=state.cost, lr=state.lr, last_progress=state.last_progress, mom=state.mom.copy(),
             sec=state.sec.copy(), history=list(state.history), done=False, converged=False, message=state.message)
    g = yield from _gradient(problem, state.u, options, rng, counts)
    if not np.any(g):
        s.update(converged=True, done=True, message="zero gradient estimate")
    else:
        yield from _adam_step(problem, s, g, it, options, counts)
        _plateau(s, it, options)
    return GDState(iteration=it, **s, rollouts=counts.rollouts, physics_steps=counts.physics_steps,
                   diverged=counts.diverged, rng=rng)


def _adam_step(problem: Problem, s: dict, g: np.ndarray, it: int, options: GDOptions,
               counts: Counts) -> Generator[Any, Any, None]:
    """Adam's step from s["u"] (updates s); the best iterate is kept, a diverged step undone."""
    mom = s["mom"] = _BETA1 * s["mom"] + (1 - _BETA1) * g
    sec = s["sec"] = _BETA2 * s["sec"] + (1 - _BETA2) * g**2
    mhat, vhat = mom / (1 - _BETA1**it), sec / (1 - _BETA2**it)
    step = s["lr"] * mhat / (np.sqrt(vhat) + 1e-12 * np.sqrt(np.mean(vhat)))
    u_new = problem.clip(s["u"] - step * problem.half_range)
    Jn, outn = yield from _costs(problem, u_new[None], counts)
    if not np.isfinite(Jn[0]):
        # Diverged: undo the step from the best point, with a smaller rate.
        s["u"], s["lr"] = s["best_u"], 0.5 * s["lr"]
        s["mom"][:] = 0.0
    else:
        s["u"] = u_new
        if Jn[0] < s["cost"]:
            if (s["cost"] - Jn[0]) > options.tol * abs(s["cost"]):
                s["last_progress"] = it
            s.update(cost=float(Jn[0]), best_u=u_new, x=outn.x[0], full=outn.full[0], sensordata=outn.sensordata[0])
    s["history"].append(s["cost"])


def _plateau(s: dict, it: int, options: GDOptions) -> None:
    """Halve the rate on a plateau (restarting from the best iterate), or stop after ``halvings`` of them."""
    lr = s["lr"]
    plateaus = round(np.log2(options.learning_rate / lr)) if lr < options.learning_rate else 0
    if it - s["last_progress"] >= (options.patience if plateaus == 0 else max(1, options.patience // 4)):
        if plateaus >= options.halvings:
            s.update(converged=True, done=True,
                     message=f"best cost improved less than {options.tol:g} (relative) at {plateaus} rate halvings")
        else:
            s.update(u=s["best_u"], lr=0.5 * lr, last_progress=it)
            s["mom"][:] = 0.0


def rebase(problem: Problem, state: GDState, options: GDOptions) -> GDState:
    """``state``'s best iterate as the start of a run on ``problem`` (the same dynamics and start, another cost).

    The iterate goes on from the best point with the new cost; Adam's moments and
    the plateau count start afresh. No rollouts.
    """
    cost = float(problem.cost.total(state.x, state.best_u, state.sensordata))
    return dataclasses.replace(
        state, u=state.best_u, cost=cost, history=[cost], lr=options.learning_rate, last_progress=state.iteration,
        mom=np.zeros_like(state.u), sec=np.zeros_like(state.u), done=False, converged=False, message="",
    )


def step(problem: Problem, state: GDState, options: GDOptions) -> GDState:
    """One iteration from ``state`` (a new state; ``state`` is left as it was)."""
    return serve(problem.system, step_steps(problem, state, options))

