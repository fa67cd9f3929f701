"""Multi-start with racing: several initial control sequences optimised side by side.

A local method ends in the basin it starts in. Here N starts are advanced in
lockstep (:func:`d2c.optimize.batch.serve_many`: their rollouts and
identifications share batched simulator calls), and every ``rung`` rounds (a
round is one iteration of every live start) the worse part of the survivors is
dropped (successive halving, ``keep`` of them stay), until one start is left; it
then runs on to convergence. A start that converges early keeps its place in
the race with its final cost. Starts that meet (their controls agree within
``merge`` of the half-range at every step, on the same problem) are in one
basin: the worse one leaves at once, whatever the rung; so does the worse of
two that mirror each other (``mirror``: the controls of one are those of the
other reflected about the middle of the limits, at nearly the same cost): on a
symmetric system the swings to the left and to the right cost the same at
every iteration, so no rung could ever separate them.

The race can run in *stages* (continuation): each stage gives every start its
own :class:`~d2c.optimize.problem.Problem` (the same dynamics, another cost),
and at the stage's last round every surviving start is carried over to the next
stage's problem from where it is (``method.rebase``: the same trajectory and
linearisation, the new cost). Costs are compared only within a stage. The last
stage is the problem to solve; the best start on it wins.

A start whose initial controls cannot be used (their rollout diverges) drops
out before the first round and is reported in ``RaceState.failed``; the race
fails only if every start does.

A stage that does not race (its early costs do not predict its final ones)
need not wait for the hopeless either: with ``behind_after`` set, a start that
after that many iterations of the stage still costs more than ``behind_factor``
times a start that has converged in it counts as finished there, so the stage
ends once every live start has converged or is that far behind; they all go on
to the next stage from where they are, and its own racing decides (the next
stage's costs can reverse the order: on the acrobot a start 47x behind on the
unwrapped cost won on the task's).

The race state (every start's optimiser state, who is alive, the round, the
stage) is a dict of arrays and plain values like an optimiser state, so
multi-start runs are checkpointed and resumed bit for bit too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from types import ModuleType
from typing import Any, Callable, Sequence

import numpy as np

from d2c.optimize.batch import serve_many
from d2c.optimize.problem import Problem
from d2c.optimize.state import from_dict, stage_iterations, to_dict, warm_stage_options


@dataclass
class RaceOptions:
    """How starts are raced.

    rung: rounds between two eliminations.
    keep: fraction of the survivors kept at each elimination (at least one).
    merge: two live starts on the same problem whose controls agree within
        this fraction of the half-range at every step are in one basin: the
        worse one leaves at once (0: never).
    mirror: two live starts whose controls, reflected about the middle of the
        limits, agree within this fraction of the half-range at every step and
        whose costs agree within this fraction of the lower one are mirror
        images (a symmetric system's swing to the left and to the right): the
        worse one leaves at once (0: never). They may be on different problems
        of a stage (mirrored goal copies).
    """

    rung: int = 3
    keep: float = 0.5
    merge: float = 0.0
    mirror: float = 0.0


@dataclass
class Stage:
    """One stage of a race: a problem per start, and its length.

    problems: the problem of every start (index as in the starts).
    rounds: the round after which the next stage begins (None: once every live
        start is done; the last stage always runs to the end).
    eliminate: whether the rung eliminations happen during this stage (a stage
        whose early costs do not predict its final ones should not race).
    max_iterations: every start's iteration cap in this stage (None: the
        optimiser options' own; each stage counts its own iterations).
    behind_after, behind_factor: a start that has taken at least
        ``behind_after`` iterations of this stage and costs more than
        ``behind_factor`` times the best start that has converged in it does not
        hold up the move to the next stage (None: every start does until it is
        done; see the module docstring).
    """

    problems: Sequence[Problem]
    rounds: int | None = None
    eliminate: bool = True
    max_iterations: int | None = None
    behind_after: int | None = None
    behind_factor: float = 3.0


def merged(starts: list[Any], alive: list[int], problems: Sequence[Problem], merge: float,
           mirror: float = 0.0) -> list[int]:
    """The live starts that duplicate a better one or mirror it (see :class:`RaceOptions`, ``merge`` and
    ``mirror``)."""
    if merge <= 0 and mirror <= 0:
        return []
    out: set[int] = set()
    ranked = sorted(alive, key=lambda i: (starts[i].cost, i))
    for a, i in enumerate(ranked):
        if i in out:
            continue
        p = problems[i]
        for j in ranked[a + 1:]:
            if j in out:
                continue
            if merge > 0 and problems[j] is p and np.all(np.abs(starts[i].u - starts[j].u) <= merge * p.half_range):
                out.add(j)
            elif mirror > 0 and mirrored(starts[i], starts[j], p, mirror):
                out.add(j)
    return sorted(out)


def mirrored(better: Any, worse: Any, problem: Problem, tol: float) -> bool:
    """Whether ``worse`` mirrors ``better`` (see :class:`RaceOptions`, ``mirror``): its controls reflected about the
    middle of ``problem``'s limits within ``tol`` of the half-range at every step, its cost within ``tol`` of
    the better one's (which must be finite and positive: a cost of 0 or below is no scale), and the two not
    one sequence near the middle (apart by more than ``tol`` somewhere): controls that have barely left the
    middle mirror anything, and starts on two goal copies must not merge for that."""
    if not (0 < better.cost < np.inf) or worse.cost > (1 + tol) * better.cost:
        return False
    middle, bound = 0.5 * (problem.control_low + problem.control_high), tol * problem.half_range
    return bool(np.all(np.abs((better.u - middle) + (worse.u - middle)) <= bound)
                and np.any(np.abs(better.u - worse.u) > bound))


def behind(starts: list[Any], alive: list[int], after: int | None, factor: float) -> list[int]:
    """The live starts that, after ``after`` iterations of their stage, cost more than ``factor`` times the best
    converged one (see :class:`Stage`; none while no start has converged, or when its cost is not positive):
    the starts a stage need not wait for."""
    if after is None:
        return []
    finished = [starts[j].cost for j in alive if starts[j].converged]
    if not finished or min(finished) <= 0:
        return []
    bar = factor * min(finished)
    return [i for i in alive if not starts[i].done and stage_iterations(starts[i]) >= after and starts[i].cost > bar]


def survivors(costs: dict[int, float], keep: float) -> list[int]:
    """The indices kept at an elimination: the ceil(keep * n) lowest costs (ties: lower index first)."""
    ranked = sorted(costs, key=lambda i: (costs[i], i))
    return sorted(ranked[: max(1, math.ceil(keep * len(ranked)))])


@dataclass
class RaceState:
    """The race after a round.

    starts: every start's optimiser state (None for a failed start);
    alive: indices still racing; round: rounds done; stage: the current stage;
    eliminated_at: round at which each dropped start left;
    failed: why a start could not begin; initial_costs: every start's initial
    controls on the last stage's problem (the one to solve); stage_history:
    every start's cost history in each stage it finished.
    """

    starts: list[Any]
    alive: list[int]
    round: int = 0
    stage: int = 0
    eliminated_at: dict[int, int] = field(default_factory=dict)
    failed: dict[int, str] = field(default_factory=dict)
    initial_costs: dict[int, float] = field(default_factory=dict)
    stage_history: dict[int, list[list[float]]] = field(default_factory=dict)

    @property
    def best(self) -> int:
        return min(self.alive, key=lambda i: (self.starts[i].cost, i))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "race_starts": len(self.starts), "race_alive": list(self.alive), "race_round": self.round,
            "race_stage": self.stage, "race_eliminated_at": {str(k): v for k, v in self.eliminated_at.items()},
            "race_failed": {str(k): v for k, v in self.failed.items()},
            "race_initial_costs": {str(k): v for k, v in self.initial_costs.items()},
            "race_stage_history": {str(k): [list(h) for h in v] for k, v in self.stage_history.items()},
            # what a reader of any checkpoint looks for (d2c.train reports "checkpoint at iteration N")
            "iteration": self.round, "cost": float(self.starts[self.best].cost),
        }
        for i, s in enumerate(self.starts):
            if s is not None:
                out.update({f"s{i}/{k}": v for k, v in to_dict(s).items()})
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], state_type: type) -> "RaceState":
        failed = {int(k): str(v) for k, v in d["race_failed"].items()}
        starts = [None if i in failed else
                  from_dict(state_type, {k[len(f"s{i}/"):]: v for k, v in d.items() if k.startswith(f"s{i}/")})
                  for i in range(int(d["race_starts"]))]
        return cls(starts=starts, alive=[int(i) for i in d["race_alive"]], round=int(d["race_round"]),
                   stage=int(d["race_stage"]), eliminated_at={int(k): int(v) for k, v in d["race_eliminated_at"].items()},
                   failed=failed, initial_costs={int(k): float(v) for k, v in d["race_initial_costs"].items()},
                   stage_history={int(k): [[float(c) for c in h] for h in v]
                                  for k, v in d["race_stage_history"].items()})


def init(method: ModuleType, stages: Sequence[Stage], u0s: Sequence[np.ndarray], options: Any,
         rngs: Sequence[np.random.Generator]) -> RaceState:
    """Every start at iteration 0 (rolled out and linearised together); failed starts are set aside."""
    problems = stages[0].problems
    system = problems[0].system
    results = serve_many(system, [method.init_steps(p, u, options, r) for p, u, r in zip(problems, u0s, rngs)],
                         errors="return")
    failed = {i: str(r) for i, r in enumerate(results) if isinstance(r, Exception)}
    if len(failed) == len(results):
        raise results[0]
    starts = [None if i in failed else r for i, r in enumerate(results)]
    initial = {i: float(stages[-1].problems[i].cost.total(s.x, s.u, s.sensordata))
               for i, s in enumerate(starts) if s is not None}
    return RaceState(starts=starts, alive=[i for i in range(len(starts)) if i not in failed], failed=failed,
                     initial_costs=initial)


def _stage_over(stages: Sequence[Stage], race: RaceState, starts: list[Any], alive: list[int], rnd: int) -> bool:
    stage = stages[race.stage]
    if race.stage == len(stages) - 1:
        return False
    lagging = set(behind(starts, alive, stage.behind_after, stage.behind_factor))
    # done over race.alive, as before the rule: a start merged away in this round still holds the stage up once
    return (stage.rounds is not None and rnd >= stage.rounds) or all(starts[i].done or i in lagging
                                                                     for i in race.alive)


def step(method: ModuleType, stages: Sequence[Stage], race: RaceState, options: Any,
         race_options: RaceOptions) -> RaceState:
    """One round: an iteration of every live start (batched), an elimination if a rung is complete,
    and the move to the next stage at the end of one."""
    problems, cap = stages[race.stage].problems, stages[race.stage].max_iterations
    stage_options = options if cap is None else replace(options, max_iterations=cap)
    if race.stage < len(stages) - 1:
        stage_options = warm_stage_options(stage_options)
    live = [i for i in race.alive if not race.starts[i].done]
    new = serve_many(problems[0].system, [method.step_steps(problems[i], race.starts[i], stage_options) for i in live])
    starts = list(race.starts)
    for i, s in zip(live, new):
        starts[i] = s
    alive, eliminated = list(race.alive), dict(race.eliminated_at)
    rnd = race.round + 1
    gone = merged(starts, alive, problems, race_options.merge, race_options.mirror)
    eliminated.update({i: rnd for i in gone})
    alive = [i for i in alive if i not in gone]
    if stages[race.stage].eliminate and len(alive) > 1 and rnd % max(1, race_options.rung) == 0:
        kept = survivors({i: starts[i].cost for i in alive}, race_options.keep)
        eliminated.update({i: rnd for i in alive if i not in kept})
        alive = kept
    stage, history = race.stage, {k: [list(h) for h in v] for k, v in race.stage_history.items()}
    if _stage_over(stages, race, starts, alive, rnd):
        for i in alive:
            history.setdefault(i, []).append(list(starts[i].history))
            starts[i] = method.rebase(stages[stage + 1].problems[i], starts[i], options)
        stage += 1
    return RaceState(starts=starts, alive=alive, round=rnd, stage=stage, eliminated_at=eliminated,
                     failed=dict(race.failed), initial_costs=dict(race.initial_costs), stage_history=history)


def done(stages: Sequence[Stage], race: RaceState) -> bool:
    return race.stage == len(stages) - 1 and all(race.starts[i].done for i in race.alive)


def solve(
    method: ModuleType, stages: Sequence[Stage], u0s: Sequence[np.ndarray], options: Any,
    rngs: Sequence[np.random.Generator], race_options: RaceOptions | None = None,
    callback: Callable[[int, float, dict], Any] | None = None, checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> RaceState:
    """Race the starts through the stages to the end; the final race state (its ``best`` start won).

    ``callback(round, best cost, info)`` (a True return stops) and
    ``checkpoint(race dict)`` after every round that changed something, as in
    :func:`d2c.optimize.solve`; ``resume`` takes such a dict.
    """
    race_options = race_options or RaceOptions()
    if resume is None:
        race = init(method, stages, u0s, options, rngs)
    else:
        race = RaceState.from_dict(resume, method.State)
    while not done(stages, race):
        before = race
        race = step(method, stages, race, options, race_options)
        if (race.alive == before.alive and race.stage == before.stage
                and all(race.starts[i].iteration == before.starts[i].iteration for i in race.alive)):
            continue  # only convergence flags changed: nothing to report
        if checkpoint is not None:
            checkpoint(race.to_dict())
        best = race.starts[race.best]
        info = {**method.info(stages[race.stage].problems[race.best], best), "alive": len(race.alive),
                "best_start": race.best, "stage": race.stage}
        if callback is not None and callback(race.round, best.cost, info):
            break
    return race
