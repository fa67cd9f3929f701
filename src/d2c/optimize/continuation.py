"""Horizon continuation: solve a few steps first, then ever longer prefixes, each from the last.

Notation of :mod:`d2c.optimize.problem`: a problem of horizon T from x0, controls u (T, nu).
The prefix problem of h < T steps has the same start state, the same running cost on
steps 0..h-1 and the task's terminal cost at x_h. :func:`grow` solves the prefixes of
lengths :func:`horizons` (``first``, then ``ceil(factor h)``, while below T) one after
another with the given optimiser; each starts from the previous solution, extended beyond
its end by the initial controls u0. The result is the controls for the full problem (the
last prefix's solution, then u0), which the caller solves as usual.

Why: on an unstable system the initial controls let the state run far from anything the
first linearisation describes (an inverted double pendulum tilted by 0.1 rad has fallen
over within 0.3 s), and a local method then descends along that trajectory into what it
suggests, e.g. a pole left spinning. On a short prefix the nominal cannot run away, and each
longer prefix starts from a nominal that is right on all but its last third. Measurements
are in docs/multistart.md ("Horizon continuation").
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

import numpy as np

from d2c.optimize import solve
from d2c.optimize.problem import OpenLoop, Problem
from d2c.optimize.state import warm_stage_options


@dataclass
class GrowOptions:
    """Settings of the prefixes.

    first: steps of the first prefix (>= 1).
    factor: growth of the prefix length (> 1).
    tol: the optimiser's convergence tolerance on the prefixes (None: its own); looser than the solve's,
        since a prefix only has to bring its successor into the right basin (docs/multistart.md).
    max_iterations: the iteration cap of each prefix, whatever the solve's cap (>= 1).
    """

    first: int = 5
    factor: float = 1.5
    tol: float | None = 3e-3
    max_iterations: int = 200

    def check(self) -> None:
        if isinstance(self.first, bool) or not isinstance(self.first, int) or self.first < 1:
            raise ValueError(f"the first prefix must be a whole number of steps >= 1, got {self.first!r}")
        if not math.isfinite(self.factor) or self.factor <= 1:
            raise ValueError(f"the prefix growth factor must be > 1, got {self.factor!r}")
        if self.tol is not None and not (math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"the prefix tolerance must be > 0, got {self.tol!r}")
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ValueError(f"the prefix iteration cap must be a whole number >= 1, got {self.max_iterations!r}")


@dataclass
class GrowResult:
    """u (T, nu): initial controls for the full problem; initial_cost: the cost of u0 on the full problem
    (what the prefixes started from; or on grow's ``report_cost``); per prefix its length and final cost; work spent."""

    u: np.ndarray
    initial_cost: float
    horizons: list[int]
    costs: list[float]
    iterations: int
    rollouts: int
    physics_steps: int
    diverged: int


def horizons(T: int, options: GrowOptions) -> list[int]:
    """The prefix lengths solved before the full horizon T: first, ceil(factor h), ... while below T."""
    options.check()
    out, h = [], options.first
    while h < T:
        out.append(h)
        h = max(h + 1, math.ceil(options.factor * h))
    return out


def grow(method: ModuleType, problem: Problem, u0: np.ndarray, method_options: Any, rng: np.random.Generator,
         options: GrowOptions | None = None,
         callback: Callable[[int, float, dict], Any] | None = None, report_cost: Any = None) -> GrowResult:
    """Solve the prefixes of :func:`horizons` with ``method`` (the module ``ilqr`` or ``gd``) and its options
    (the tolerance ``options.tol``), each to its own convergence or iteration cap, the next from the last
    one's controls; see the module docstring. ``callback(prefix iterations so far, cost, {"prefix": h})``
    after every prefix iteration (progress, and a Ctrl-C is seen there); a True return ends the growing
    with the controls so far. ``report_cost``: the cost that ``initial_cost`` is on (default: the problem's;
    a race that grows start 0 on another goal reports the task's, from the same rollout)."""
    options = options or GrowOptions()
    u = np.array(u0, dtype=float, copy=True)
    if options.tol is not None and hasattr(method_options, "tol"):
        method_options = dataclasses.replace(method_options, tol=options.tol)
    # The optimiser's default cap, not the user's: a prefix is a warm start whose result must not depend on
    # a cap meant for the solve (a run resumed with a raised --max-iterations equals a straight run).
    method_options = dataclasses.replace(method_options, max_iterations=options.max_iterations)
    # Nor its momentum: the prefixes are warm stages and keep their plain paths.
    method_options = warm_stage_options(method_options)
    lengths, costs = horizons(problem.horizon, options), []
    out = OpenLoop(problem.x0, u[None]).run(problem.system)
    cost = problem.cost if report_cost is None else report_cost
    initial_cost = float("inf") if out.diverged[0] else float(cost.total(out.x, u[None], out.sensordata)[0])
    iterations, rollouts = 0, 1
    physics_steps, diverged = problem.horizon * problem.system.substeps, int(out.diverged[0])
    stopped = False
    for h in lengths:

        def report(it: int, cost: float, info: dict) -> bool:
            nonlocal stopped
            stopped = bool(callback(iterations + it, cost, {"prefix": h}))
            return stopped

        done = solve(method, dataclasses.replace(problem, horizon=h), u[:h], method_options, rng,
                     callback=report if callback is not None else None)
        u[:h] = done.u
        costs.append(float(done.cost))
        iterations += done.iterations
        rollouts += done.rollouts
        physics_steps += done.physics_steps
        diverged += done.diverged_rollouts
        if stopped:
            lengths = lengths[:len(costs)]
            break
    return GrowResult(u=u, initial_cost=initial_cost, horizons=lengths, costs=costs, iterations=iterations,
                      rollouts=rollouts, physics_steps=physics_steps, diverged=diverged)
