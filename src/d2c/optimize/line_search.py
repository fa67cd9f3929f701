"""The iLQR line search: closed-loop rollouts over a schedule of step sizes, with bracketing.

For the backward pass (k, K) of the nominal (xbar, ubar) of cost J, the candidate
of step size alpha is the closed-loop rollout

    u_t = clip(ubar_t + alpha k_t + K_t (x_t (-) xbar_t)),

``line_search_batch`` step sizes at a time (one compiled batch). A candidate is
acceptable if it did not diverge, its cost is below J, and the decrease is at
least ``accept_ratio`` times the decrease predicted for *its own* alpha,
-(alpha e0 + alpha^2 e1) (:func:`acceptable`). The lowest-cost acceptable
candidate wins; when it is the shortest step of its batch, the next batch is
rolled out too before choosing (bracketing: the cost may fall further at
shorter steps; taking the first acceptable long step instead can carry the
nominal into a worse basin). A winner is taken only once it can be linearised
(near a stability edge its perturbed rollouts may diverge); then the next best
is tried. The search ends after the last step size of the schedule.

Expansion: when the winner is the full step (alpha = 1) and it gained at least
``expand_ratio`` times the decrease predicted for it, the quadratic model is
more curved than the cost along k (in a flat valley the Gauss-Newton curvature
exceeds the true one, and every full step falls short by the same factor), so
the longer steps ``expand_alphas`` are rolled out as one more batch; any of
them that lowers the cost competes with the full step. The predicted decrease
of a step beyond the Newton step is not a useful test for it (at alpha = 2 it
is zero), so only the cost decides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Generator

import numpy as np

from d2c.lqr import BackwardPass
from d2c.optimize.problem import ClosedLoop, Problem
from d2c.optimize.state import Counts


@dataclass
class Candidate:
    """An accepted step: its size, cost, trajectory (as in ILQRState) and linearisation."""

    alpha: float
    cost: float
    x: np.ndarray
    full: np.ndarray
    u: np.ndarray
    sensordata: np.ndarray
    A: np.ndarray
    B: np.ndarray


def acceptable(J: np.ndarray, cost: float, predicted: np.ndarray, accept_ratio: float) -> np.ndarray:
    """(n,) True where a candidate of cost J lowers ``cost`` by at least accept_ratio times its predicted decrease."""
    return (J < cost) & (cost - J >= accept_ratio * predicted)


def predicted_decrease(bp: BackwardPass, alphas: np.ndarray) -> np.ndarray:
    """The decrease the quadratic model predicts for each step size."""
    return -(alphas * bp.expected[0] + alphas**2 * bp.expected[1])


def forward(problem: Problem, state: Any, bp: BackwardPass, alphas: np.ndarray,
            counts: Counts, extra: np.ndarray | None = None) -> Generator[Any, Any, tuple[np.ndarray, ...]]:
    """Costs (n,) and trajectories (x, full, u, sensordata) of the candidates of step sizes alphas (n,),
    followed by those of the feedforward controls ``extra`` (m, T, nu) if given (n + m in all)."""
    u_ff = state.u[None] + alphas[:, None, None] * bp.k[None]
    if extra is not None:
        u_ff = np.concatenate([u_ff, extra])
    out, U = yield ClosedLoop(state.full[0], u_ff, bp.K, state.x[:problem.horizon], problem.control_low,
                              problem.control_high)
    counts.add(u_ff.shape[0], problem.horizon, problem.system.substeps)
    counts.diverged += int(out.diverged.sum())
    with np.errstate(invalid="ignore", over="ignore"):
        J = problem.cost.total(out.x, U, out.sensordata)
    J[out.diverged | ~np.isfinite(J)] = np.inf
    return J, out.x, out.full, U, out.sensordata


def expansion_steps(cost: float, bp: BackwardPass, alphas: np.ndarray, J: np.ndarray, ok: np.ndarray,
                    options: Any) -> np.ndarray | None:
    """The step sizes beyond the full step to roll out next (module docstring, "Expansion"), or None.

    cost: the nominal's; alphas, J, ok: the candidates rolled out so far, their costs and acceptance.
    """
    factors = tuple(options.expand_alphas)
    if not factors or not ok.any():
        return None
    j = int(np.argmin(np.where(ok, J, np.inf)))
    if alphas[j] != 1.0:
        return None
    predicted = float(predicted_decrease(bp, np.array([1.0]))[0])
    if predicted <= 0 or cost - J[j] < options.expand_ratio * predicted:
        return None
    return np.asarray(factors, dtype=float)


def search(problem: Problem, state: Any, bp: BackwardPass, options: Any, counts: Counts,
           linearise: Callable[[np.ndarray, np.ndarray], Generator],
           momentum: np.ndarray | None = None) -> Generator[Any, Any, Candidate | None]:
    """The accepted candidate of the module docstring, or None. A generator (see :mod:`d2c.optimize.problem`).

    ``options`` has alphas, line_search_batch, line_search_bracket, accept_ratio,
    expand_alphas, expand_ratio, momentum and alpha_trusted; ``linearise(full, u)`` is a generator
    returning (A, B) or None; ``momentum``: the direction s (T, nu) of the momentum candidates, or None.
    """
    alphas_all = np.asarray(options.alphas, dtype=float)
    batch = max(1, int(options.line_search_batch))
    seen: list[tuple[np.ndarray, ...]] = []  # (alphas, J, X, F, U, S, ok) of the batches rolled out so far
    betas = np.asarray(getattr(options, "momentum", ()) if momentum is not None else (), dtype=float)
    pushed: tuple[np.ndarray, ...] | None = None  # the momentum candidates, as a seen entry
    for b0 in range(0, alphas_all.size, batch):
        alphas = alphas_all[b0 : b0 + batch]
        extra = state.u[None] + betas[:, None, None] * momentum[None] if b0 == 0 and betas.size else None
        J, X, F, U, S = yield from forward(problem, state, bp, alphas, counts, extra=extra)
        if extra is not None:  # split off the momentum candidates
            n = alphas.size
            pushed = (np.full(betas.size, float(options.alpha_trusted)), J[n:], X[n:], F[n:], U[n:], S[n:],
                      acceptable(J[n:], state.cost, np.zeros(betas.size), options.accept_ratio))
            J, X, F, U, S = J[:n], X[:n], F[:n], U[:n], S[:n]
        ok = acceptable(J, state.cost, predicted_decrease(bp, alphas), options.accept_ratio)
        seen.append((alphas, J, X, F, U, S, ok))
        if (options.line_search_bracket and ok.any() and b0 + batch < alphas_all.size
                and np.argmin(np.where(ok, J, np.inf)) == alphas.size - 1):
            continue
        if len(seen) > 1:
            alphas, J, X, F, U, S, ok = (np.concatenate(z) for z in zip(*seen))
        expand = expansion_steps(state.cost, bp, alphas, J, ok, options)
        if expand is not None:
            J2, X2, F2, U2, S2 = yield from forward(problem, state, bp, expand, counts)
            ok2 = acceptable(J2, state.cost, np.zeros_like(J2), options.accept_ratio)  # no prediction: the cost decides
            alphas, J, X, F, U, S, ok = (np.concatenate(z) for z in zip(
                (alphas, J, X, F, U, S, ok), (expand, J2, X2, F2, U2, S2, ok2)))
        if pushed is not None:  # after the expansion's test, which looks at the step sizes' own winner
            alphas, J, X, F, U, S, ok = (np.concatenate(z) for z in zip((alphas, J, X, F, U, S, ok), pushed))
            pushed = None
        for j in np.argsort(np.where(ok, J, np.inf))[: int(ok.sum())]:
            F_j, U_j = np.ascontiguousarray(F[j]), np.ascontiguousarray(U[j])
            AB = yield from linearise(F_j, U_j)
            if AB is None:
                continue
            return Candidate(alpha=float(alphas[j]), cost=float(J[j]), x=np.ascontiguousarray(X[j]), full=F_j,
                             u=U_j, sensordata=np.ascontiguousarray(S[j]), A=AB[0], B=AB[1])
        seen.clear()  # every acceptable candidate so far failed to linearise
    return None
