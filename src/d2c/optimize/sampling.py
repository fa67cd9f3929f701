"""Sampling warm starts: a global search over a few numbers per control, before a local method refines.

The cross-entropy method (CEM) over a low-dimensional control parameterisation,
as MuJoCo MPC's sampling planners do: the controls are a piecewise-linear
spline through ``knots`` values per control (evenly spaced over the horizon,
in units of the half-range around the middle of the limits, clipped to the
limits). Every iteration draws ``population`` knot vectors from a Gaussian,
rolls all of them out in *one* batched open-loop request, and refits the
Gaussian to the ``elite`` best (mean, and a standard deviation smoothed with the
previous one so it does not collapse in one step). The incumbent mean is always
one of the candidates, so the best cost never rises. The result is the best
candidates seen, distinct, best first: they become the starts of a race
(:mod:`d2c.optimize.multistart`).

Like the optimisers, :func:`cem_steps` is a generator of rollout requests
(:mod:`d2c.optimize.problem`); :func:`cem` answers them. A candidate whose
rollout diverges gets an infinite cost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Generator

import numpy as np

from d2c.optimize.problem import OpenLoop, Problem, serve
from d2c.optimize.state import Counts


@dataclass
class CEMOptions:
    """Settings of the cross-entropy search.

    knots: spline knots per control over the horizon.
    population: candidates per iteration (one batched rollout).
    elite: candidates the Gaussian is refitted to.
    iterations: refits.
    std: initial standard deviation of the knots (fraction of the half-range).
    smoothing: weight of the previous standard deviation in each refit.
    """

    knots: int = 6
    population: int = 64
    elite: int = 8
    iterations: int = 6
    std: float = 0.5
    smoothing: float = 0.3


@dataclass
class CEMResult:
    """The best distinct candidates (controls (T, nu)) and their costs, best first; the work spent."""

    controls: list[np.ndarray]
    costs: list[float]
    history: list[float] = field(default_factory=list)  # best cost after every iteration
    rollouts: int = 0
    physics_steps: int = 0
    diverged: int = 0


def spline(problem: Problem, z: np.ndarray) -> np.ndarray:
    """Controls (n, T, nu) of knot values z (n, knots, nu) in half-range units around the middle."""
    n, knots, nu = z.shape
    grid = np.linspace(0.0, problem.horizon - 1, knots)
    t = np.arange(problem.horizon)
    u = np.empty((n, problem.horizon, nu))
    for a in range(nu):
        u[:, :, a] = np.stack([np.interp(t, grid, z[i, :, a]) for i in range(n)])
    mid = 0.5 * (problem.control_high + problem.control_low)
    return problem.clip(mid + problem.half_range * u)


def cem_steps(problem: Problem, rng: np.random.Generator, options: CEMOptions,
              keep: int = 1) -> Generator[Any, Any, CEMResult]:
    """The generator behind :func:`cem`: ``keep`` best distinct candidates."""
    nu, counts = problem.nu, Counts()
    mean = np.zeros((options.knots, nu))
    std = np.full((options.knots, nu), float(options.std))
    seen_z: list[np.ndarray] = []
    seen_J: list[np.ndarray] = []
    history = []
    for _ in range(options.iterations):
        z = mean + std * rng.standard_normal((options.population, options.knots, nu))
        z[0] = mean
        U = spline(problem, z)
        out = yield OpenLoop(problem.x0, U)
        counts.add(U.shape[0], problem.horizon, problem.system.substeps)
        counts.diverged += int(out.diverged.sum())
        with np.errstate(invalid="ignore", over="ignore"):
            J = problem.cost.total(out.x, U, out.sensordata)
        J[out.diverged | ~np.isfinite(J)] = np.inf
        seen_z.append(z)
        seen_J.append(J)
        elite = z[np.argsort(J, kind="stable")[: options.elite]]
        mean = elite.mean(axis=0)
        std = options.smoothing * std + (1.0 - options.smoothing) * elite.std(axis=0)
        history.append(float(np.min(np.concatenate(seen_J))))
    Z, J = np.concatenate(seen_z), np.concatenate(seen_J)
    picked: list[int] = []
    for i in np.argsort(J, kind="stable"):
        if not np.isfinite(J[i]) or len(picked) == keep:
            break
        if all(not np.array_equal(Z[i], Z[j]) for j in picked):
            picked.append(int(i))
    U = spline(problem, Z[picked]) if picked else np.empty((0, problem.horizon, nu))
    return CEMResult(controls=list(U), costs=[float(J[i]) for i in picked], history=history,
                     rollouts=counts.rollouts, physics_steps=counts.physics_steps, diverged=counts.diverged)


def cem(problem: Problem, rng: np.random.Generator, options: CEMOptions | None = None, keep: int = 1) -> CEMResult:
    """Run the cross-entropy search of the module docstring; its ``keep`` best distinct candidates."""
    return serve(problem.system, cem_steps(problem, rng, options or CEMOptions(), keep))
