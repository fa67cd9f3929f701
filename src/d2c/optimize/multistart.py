"""Multi-start with racing: several initial control sequences optimised side by side.

A local method ends in the basin it starts in. Here N starts are advanced in
lockstep (:func:`d2c.optimize.batch.serve_many`: their rollouts and
identifications share batched simulator calls), and every ``rung`` iterations
the worse half of the survivors is dropped (successive halving), until one
start is left; it then runs on to convergence. A start that converges or stops
early keeps its place in the race with its final cost. With N = 1 this is the
plain single-start solve, bit for bit.

The race state (every start's optimiser state, who is alive, the round) is a
dict of arrays and scalars like an optimiser state, so multi-start runs are
checkpointed and resumed bit for bit too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

import numpy as np

from d2c.optimize.batch import serve_many
from d2c.optimize.problem import Problem
from d2c.optimize.state import from_dict, to_dict


@dataclass
class RaceOptions:
    """How starts are raced.

    rung: iterations between two eliminations.
    keep: fraction of the survivors kept at each elimination (at least one).
    """

    rung: int = 3
    keep: float = 0.5


def survivors(costs: dict[int, float], keep: float) -> list[int]:
    """The indices kept at an elimination: the ceil(keep * n) lowest costs (ties: lower index first)."""
    ranked = sorted(costs, key=lambda i: (costs[i], i))
    return sorted(ranked[: max(1, math.ceil(keep * len(ranked)))])


@dataclass
class RaceState:
    """starts: every start's optimiser state; alive: indices still racing; round: rounds done."""

    starts: list[Any]
    alive: list[int]
    round: int
    eliminated_at: dict[int, int]

    @property
    def best(self) -> int:
        return min(self.alive, key=lambda i: (self.starts[i].cost, i))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"race_round": self.round, "race_alive": list(self.alive), "race_starts": len(self.starts),
                               "race_eliminated_at": {str(k): v for k, v in self.eliminated_at.items()}}
        for i, s in enumerate(self.starts):
            out.update({f"s{i}/{k}": v for k, v in to_dict(s).items()})
        # the surviving best start's fields, unprefixed: what a single-start reader expects (iteration, cost, ...)
        out.update(to_dict(self.starts[self.best]))
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], state_type: type) -> "RaceState":
        n = int(d["race_starts"])
        starts = [from_dict(state_type, {k[len(f"s{i}/"):]: v for k, v in d.items() if k.startswith(f"s{i}/")})
                  for i in range(n)]
        return cls(starts=starts, alive=[int(i) for i in d["race_alive"]], round=int(d["race_round"]),
                   eliminated_at={int(k): int(v) for k, v in d["race_eliminated_at"].items()})


def init(method: ModuleType, problem: Problem, u0s: list[np.ndarray], options: Any,
         rngs: list[np.random.Generator]) -> RaceState:
    """Every start at iteration 0 (rolled out and linearised together)."""
    states = serve_many(problem.system, [method.init_steps(problem, u, options, r) for u, r in zip(u0s, rngs)])
    return RaceState(starts=states, alive=list(range(len(states))), round=0, eliminated_at={})


def step(method: ModuleType, problem: Problem, race: RaceState, options: Any, race_options: RaceOptions) -> RaceState:
    """One round: an iteration of every live start (batched), then an elimination if a rung is complete."""
    live = [i for i in race.alive if not race.starts[i].done]
    new = serve_many(problem.system, [method.step_steps(problem, race.starts[i], options) for i in live])
    starts = list(race.starts)
    for i, s in zip(live, new):
        starts[i] = s
    alive, eliminated = list(race.alive), dict(race.eliminated_at)
    rnd = race.round + 1
    if len(alive) > 1 and rnd % max(1, race_options.rung) == 0:
        kept = survivors({i: starts[i].cost for i in alive}, race_options.keep)
        eliminated.update({i: rnd for i in alive if i not in kept})
        alive = kept
    return RaceState(starts=starts, alive=alive, round=rnd, eliminated_at=eliminated)


def done(race: RaceState) -> bool:
    return all(race.starts[i].done for i in race.alive)


def solve(
    method: ModuleType, problem: Problem, u0s: list[np.ndarray], options: Any, rngs: list[np.random.Generator],
    race_options: RaceOptions | None = None, callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint: Callable[[dict], None] | None = None, resume: dict | None = None,
) -> tuple[Any, RaceState]:
    """Race the starts to the end; (the winner's final optimiser state, the final race state).

    ``callback(round, best cost, info)`` and ``checkpoint(race dict)`` after every
    round, as in :func:`d2c.optimize.solve`; ``resume`` takes such a dict.
    """
    race_options = race_options or RaceOptions()
    if resume is None:
        race = init(method, problem, u0s, options, rngs)
    else:
        race = RaceState.from_dict(resume, method.State)
    while not done(race):
        before = [race.starts[i].iteration for i in race.alive]
        race = step(method, problem, race, options, race_options)
        if [race.starts[i].iteration for i in race.alive] == before and len(race.alive) == len(before):
            continue  # only convergence flags changed: nothing to report
        if checkpoint is not None:
            checkpoint(race.to_dict())
        best = race.starts[race.best]
        info = {**method.info(problem, best), "alive": len(race.alive), "best_start": race.best}
        if callback is not None and callback(race.round, best.cost, info):
            break
    return race.starts[race.best], race

