"""Several starts for the open loop: their initial controls, the warm-start stage, the default count.

``d2c train --starts N --warm-start W`` optimises N initial control sequences
side by side and keeps the best (:mod:`d2c.optimize.multistart`: one batched
simulator call for the rollouts of all starts, successive halving every few
iterations). This module decides what the starts are:

- start 0 is the task's own initial controls (the single-start run's, drawn
  from the same stream, so ``--starts 1`` is that run bit for bit);
- start 1 is the middle of the control limits when the task draws noisy
  initial controls (a structured start), else another noise draw;
- the others are noise draws of ``init_noise`` times the half-range around the
  middle (0.1 when the task's ``init_noise`` is 0), each from its own stream.

Warm starts (``W``):

- ``unwrap``: a first stage in which every hinge term of the cost aims at one
  fixed copy of its target (theta* + 2 pi k, the nearest below or above the
  start angle; the starts take the copies in turn, nearest first) without the wrap, without
  eliminations, for at most :func:`warm_stage_cap` iterations or until every start has converged or is
  far behind a converged one (:data:`BEHIND_AFTER`); then the race
  goes on with the task's own cost. A wrapped cost has a goal at every turn, and
  iLQR from a poor start often ends a turn too far (cart-pole: 5462 from zero
  controls, one extra turn; the unwrapped first stage finds 3093 from 91 % of
  small random starts, but only after a descent of about 150 iterations). Start
  0 is first grown on its unwrapped goal, the nearest copy (horizon continuation, as ``grow``):
  on cart-pole that finds the best basin known in a fraction of that descent,
  so the others' stage can be cut short; where growing loses (a pendulum that
  must pump) the other starts carry the race.
- ``cem``: the cross-entropy method over spline knots
  (:mod:`d2c.optimize.sampling`) before the race; its best distinct candidates
  replace the noise draws.
- ``grow``: horizon continuation (:mod:`d2c.optimize.continuation`) of start 0:
  its controls solved on ever longer prefixes of the horizon before the race, for
  unstable systems whose initial controls let them run away (an inverted double
  pendulum falls over, the acrobot's swing-up ends in a worse basin).
- ``none``: the starts as drawn.
- ``auto`` (default): ``unwrap`` when the task has wrapped angle goals and more
  than one start; ``grow`` when d2c chose one start (not ``--starts 1``) and an
  iteration is cheap enough (:data:`GROW_ITERATION`); else ``none``; and when no start takes a single step (a
  plateau, :func:`on_plateau`: e.g. a finger that does not yet touch what it
  must turn), the solve is redone with ``cem`` and at least
  :data:`PLATEAU_STARTS` starts (unless ``--starts`` was given). The race keeps
  the plateau's own start, so the answer is never worse; an initial guess that
  is already optimal costs the sampling's time.

The measurements behind these choices and the default count are in
docs/multistart.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable

import numpy as np

from d2c import optimize
from d2c.optimize import OpenLoopResult, Problem, continuation, multistart, sampling
from d2c.system import SimulationDiverged
from d2c.task import Task

WARM_STARTS = ("auto", "none", "unwrap", "cem", "grow")
# Noise of the extra draws when the task's own init_noise is 0 (cart-pole,
# pendulum): the unwrapped stage found cart-pole's best basin from 91 % of
# draws at 0.05-0.1 and from 36-50 % at 0.3-1.0 (docs/multistart.md).
EXTRA_NOISE = 0.1
# Starts of the sampled warm start that follows a plateau (see on_plateau).
PLATEAU_STARTS = 5
# Rounds between eliminations in the race on the task's cost.
RUNG = 3
# Two starts whose controls agree within this fraction of the half-range at every
# step have met in one basin; the worse leaves (why 5 %: docs/multistart.md,
# "Merging at 5 %").
MERGE = 0.05
# Two starts whose controls mirror each other within this fraction of the half-range at every step, at costs
# within it, are the two swings of a symmetric system; the worse leaves (docs/multistart.md, "Mirrored starts").
MIRROR = 0.05
# A task with wrapped angle goals whose iteration costs at most this many physics
# steps (one identification: T x substeps x (nx + nu + 1)) races two starts per
# goal copy plus its own through the unwrapped stage: a time budget (a race costs
# 5-10x one start), not a quality rule. Pendulum (600), cart-pole (360) and the
# held-out cart-pole variants of benchmarks/heldout.py (2400, 4000: single starts
# solved 1 of 10 seeds, races 6 of 10) race; acrobot (6000: a race of 6-14 s for
# a lower cost but no smaller terminal error), the swimmers and fish (>= 10400)
# keep one start (docs/multistart.md).
CHEAP_ITERATION = 5_000
# A task that keeps one start grows it (horizon continuation) under ``auto`` when its iteration costs at most
# this many physics steps. Measured with one start on seeds 0-4 (docs/multistart.md, "Horizon continuation"):
# acrobot (6000) 879-880 on every seed against 1080-1256, the swimmers (10400-33000) lower costs on every seed
# in about the same time; the fish (96000) 0.4-1.5 % worse in 2.2x the time. A line drawn between the
# built-ins after seeing them, like CHEAP_ITERATION: a time budget, not a quality rule.
GROW_ITERATION = 50_000
# The unwrapped stage's cap is this multiple of the optimiser's (a user's small --max-iterations
# bounds it), and at most UNWRAPPED_STAGE_CAP. Without the grown start, the stage had to run to
# convergence: cut short, its starts fell back into the basin of the extra turn, and on cart-pole
# their descent took 140-170 iterations (240 on the held-out heavy cart-pole). With start 0 grown,
# which reaches the cart-pole's best basin known within 1-4 iterations of this stage, the cap is a
# time budget for the others: those that end in a worse basin converge in 25-30 iterations, and
# the long descents no longer decide the race. 80 rather than 40 or 60: on the held-out tasks 40
# lost a seed of the double cart-pole that the uncapped race solves (docs/multistart.md, "Growing
# start 0"); a time budget chosen after seeing them, like CHEAP_ITERATION.
WARM_STAGE_ITERATIONS = 5
UNWRAPPED_STAGE_CAP = 80
# The unwrapped stage ends once every start has converged or, after BEHIND_AFTER iterations, still costs
# more than BEHIND_FACTOR times a converged start (multistart.Stage); all go on to the task's cost, whose
# racing decides. On cart-pole the grown start 0 has converged in the best basin known after 1-3
# iterations while the others descend at 3-4x its cost, and the stage waited for them to its cap.
# Not earlier, and not closer: on the held-out pumping pendulum starts that end in the best basin were
# 200x the converged start 0 at iteration 15 and below it by 20. Not a drop: with --starts 5 on the
# acrobot a start 47x behind a converged one (13x on the task's cost) went on to win on it (docs/multistart.md,
# "Not waiting for the starts far behind").
BEHIND_AFTER = 20
BEHIND_FACTOR = 3.0


def identification_steps(task: Task) -> int:
    """Physics steps of one model-free identification: the cost of an iLQR iteration."""
    return task.horizon * task.substeps * (task.nx + task.nu + 1)


def default_starts(task: Task, method: str) -> int:
    """The documented rule for ``--starts`` (docs/multistart.md).

    1 + 2 x (goal copies) for a task with wrapped angle goals and cheap
    iterations (:data:`CHEAP_ITERATION`) with an iLQR method; 1 otherwise (gd,
    the paper's method, is a yardstick and keeps one start).
    """
    copies = task.cost.goal_copies(task.x0)
    if method != "gd" and copies != [{}] and identification_steps(task) <= CHEAP_ITERATION:
        return 1 + 2 * len(copies)
    return 1


def grows_by_default(task: Task, method: str) -> bool:
    """Whether ``auto`` grows a single start (the rule of :data:`GROW_ITERATION`)."""
    return (method != "gd" and identification_steps(task) <= GROW_ITERATION
            and bool(continuation.horizons(task.horizon, continuation.GrowOptions())))


def resolve_warm_start(name: str, task: Task, starts: int, method: str = "ilqr", starts_given: bool = True) -> str:
    """The warm start ``name`` means for a run of ``starts`` starts (``starts_given``: the user chose the
    number; then ``auto`` never grows, so ``--starts 1`` stays the plain single start)."""
    if name not in WARM_STARTS:
        raise ValueError(f"unknown warm start {name!r}; choose one of {', '.join(WARM_STARTS)}")
    if name != "auto":
        return name
    if starts > 1:
        return "unwrap" if task.cost.goal_copies(task.x0) != [{}] else "none"
    return "grow" if not starts_given and grows_by_default(task, method) else "none"


def _stream(seed: int, *key: int) -> np.random.Generator:
    # Keys (0,), (1,), (2,) are train's own streams (initial controls, open
    # loop, identification); multi-start draws from (3, start, ...), (4,) (cem) and (5,) (grow).
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclass
class Plan:
    """The starts of a race: what each is (label), its initial controls and optimiser stream, the warm stage."""

    labels: list[str]
    u0s: list[np.ndarray]
    rngs: list[np.random.Generator]
    warm: dict[str, Any] = field(default_factory=dict)


def plan(task: Task, problem: Problem, n: int, warm_start: str, u0: np.ndarray, rng_open: np.random.Generator,
         seed: int, method: ModuleType | None = None, options: Any = None, callback: Callable | None = None) -> Plan:
    """Start 0 (the task's own initial controls u0, optimiser stream rng_open) and n - 1 more; ``grow``, and
    ``unwrap`` on its unwrapped goal, solve start 0's prefixes with ``method`` and its ``options``
    (``callback`` after each of their iterations)."""
    mid = 0.5 * (task.control_high + task.control_low)
    half = 0.5 * (task.control_high - task.control_low)
    scale = task.init_noise if task.init_noise > 0 else EXTRA_NOISE
    labels, u0s = ["task"], [u0]
    for k in range(1, n):
        if k == 1 and task.init_noise > 0:
            labels.append("middle")
            u0s.append(np.broadcast_to(mid, (task.horizon, task.nu)).copy())
        else:
            labels.append(f"noise {scale:g}")
            u0s.append(task.clip(mid + scale * half * _stream(seed, 3, k, 0).standard_normal((task.horizon, task.nu))))
    rngs = [rng_open] + [_stream(seed, 3, k, 1) for k in range(1, n)]
    warm: dict[str, Any] = {"kind": warm_start}
    if warm_start == "cem":
        found = sampling.cem(problem, _stream(seed, 4), sampling.CEMOptions(), keep=max(1, n - 1))
        first = 1 if n > 1 else 0
        for j, u in enumerate(found.controls):
            labels[first + j], u0s[first + j] = f"cem {j}", u
        warm.update(best_cost=found.costs[0] if found.costs else None, history=found.history,
                    rollouts=found.rollouts, physics_steps=found.physics_steps, diverged=found.diverged)
    elif warm_start == "grow" or has_warm_stage(task, warm_start):
        if method is None:
            raise ValueError(f"the {warm_start} warm start needs the optimiser (method and options)")
        # unwrap: start 0 grown on its own stage's problem (its goal copy, unwrapped), see the module docstring
        on = problem if warm_start == "grow" else unwrapped_problems(task, problem, 1)[0]
        try:
            # the summary's initial cost is on the task's own cost, whatever goal the prefixes aim at
            grown = continuation.grow(method, on, u0s[0], options, _stream(seed, 5), callback=callback,
                                      report_cost=problem.cost)
        except (ValueError, SimulationDiverged) as exc:
            if warm_start == "grow":
                raise
            # a start of the race, not the whole plan: start 0 races as drawn (it may still fail there)
            warm["grow_failed"] = str(exc)
            return Plan(labels=labels, u0s=u0s, rngs=rngs, warm=warm)
        labels[0], u0s[0] = ("grow" if warm_start == "grow" else "task, grown"), grown.u
        warm.update(initial_cost=grown.initial_cost, horizons=grown.horizons, prefix_costs=grown.costs,
                    iterations=grown.iterations, rollouts=grown.rollouts, physics_steps=grown.physics_steps,
                    diverged=grown.diverged)
    return Plan(labels=labels, u0s=u0s, rngs=rngs, warm=warm)


def grew_start_0(warm: dict[str, Any]) -> bool:
    """Whether a race's warm-stage record says start 0 was grown (``grow``, and ``unwrap`` since it grows too)."""
    return "horizons" in warm


def on_plateau(result: OpenLoopResult, race: dict | None, method: str) -> bool:
    """Whether an iLQR solve (or every start of a race) converged without a single step: the predicted
    decrease of the first backward pass was already below tol, i.e. the controls barely change the
    cost along the initial trajectory. Local steps cannot leave such a plateau; samples can."""
    if method == "gd" or not result.converged:
        return False
    if race is not None and grew_start_0(race["warm_start"]) and race["warm_start"].get("iterations", 0) > 0:
        return False  # the prefixes moved; a final solve with nothing left to do is no plateau
    if race is None:
        return result.iterations == 0
    return all(s["iterations"] == 0 for s in race["per_start"] if not s["failed"])


def warm_stage_cap(max_iterations: int) -> int:
    """The iteration cap of the unwrapped stage, for the optimiser's cap ``max_iterations``."""
    return min(WARM_STAGE_ITERATIONS * max_iterations, UNWRAPPED_STAGE_CAP)


def has_warm_stage(task: Task, warm_start: str) -> bool:
    """Whether a race with (resolved) warm start ``warm_start`` runs the unwrapped stage before the task's cost."""
    return warm_start == "unwrap" and task.cost.goal_copies(task.x0) != [{}]


def stages(task: Task, problem: Problem, n: int, warm_start: str,
           max_iterations: int) -> tuple[list[multistart.Stage], list[dict]]:
    """The race's stages and every start's unwrapped goal ({} without the unwrap stage); the final stage
    has the optimiser's iteration cap ``max_iterations``, the unwrapped one :func:`warm_stage_cap`."""
    final = multistart.Stage([problem] * n)
    if not has_warm_stage(task, warm_start):
        return [final], [{} for _ in range(n)]
    copies = task.cost.goal_copies(task.x0)
    goals = [copies[k % len(copies)] for k in range(n)]
    return [multistart.Stage(unwrapped_problems(task, problem, n), rounds=None, eliminate=False,
                             max_iterations=warm_stage_cap(max_iterations), behind_after=BEHIND_AFTER,
                             behind_factor=BEHIND_FACTOR), final], goals


def unwrapped_problems(task: Task, problem: Problem, n: int) -> list[Problem]:
    """The unwrapped stage's problem of each of n starts: start k aims at goal copy k mod (copies). One
    problem per copy, shared: starts on the same problem can merge."""
    copies = task.cost.goal_copies(task.x0)
    per_copy = [dataclasses.replace(problem, cost=task.cost.with_targets(c)) for c in copies]
    return [per_copy[k % len(copies)] for k in range(n)]


def _record(race: multistart.RaceState, labels: list[str], goals: list[dict], warm: dict) -> dict[str, Any]:
    """summary.json's race record: every start's draw, fate and work; the totals over all starts."""
    rows = []
    for i, s in enumerate(race.starts):
        row: dict[str, Any] = {"start": i, "draw": labels[i], "goal": goals[i] or None,
                               "initial_cost": race.initial_costs.get(i), "failed": race.failed.get(i)}
        if s is not None:
            row.update(final_cost=float(s.cost), iterations=int(s.iteration),
                       eliminated_at_round=race.eliminated_at.get(i), winner=i == race.best,
                       stage_final_costs=[h[-1] for h in race.stage_history.get(i, [])],
                       rollouts=int(s.rollouts), physics_steps=int(s.physics_steps))
        rows.append(row)
    live = [s for s in race.starts if s is not None]
    return {
        "starts": len(race.starts), "winner": race.best, "rounds": race.round, "rung": RUNG, "merge": MERGE, "mirror": MIRROR,
        "warm_start": warm,
        "rollouts": sum(int(s.rollouts) for s in live) + int(warm.get("rollouts", 0)),
        "physics_steps": sum(int(s.physics_steps) for s in live) + int(warm.get("physics_steps", 0)),
        "diverged_rollouts": sum(int(s.diverged) for s in live) + int(warm.get("diverged", 0)),
        "per_start": rows,
    }


def solve(method: ModuleType, problem: Problem, task: Task, options: Any, n: int, warm_start: str, seed: int,
          u0: np.ndarray, rng_open: np.random.Generator, callback: Callable | None = None,
          checkpoint: Callable[[dict], None] | None = None,
          resume: dict | None = None) -> tuple[OpenLoopResult, dict[str, Any]]:
    """Race n starts (see the module docstring); the winner's result and the race record.

    The result's rollouts, physics steps and diverged rollouts are the totals
    over all starts and the warm stage; its history is the winner's on the
    task's cost (the last stage; earlier stages are in the record). ``checkpoint`` gets the race dict (with
    the plan's labels and warm-stage record, so ``resume`` needs nothing else).
    """
    if resume is None:
        p = plan(task, problem, n, warm_start, u0, rng_open, seed, method, options, callback)
        labels, u0s, rngs, warm = p.labels, p.u0s, p.rngs, p.warm
    else:
        labels, warm = list(resume["ms_labels"]), dict(resume["ms_warm"])
        u0s, rngs = [], []
    race_stages, goals = stages(task, problem, len(labels), warm_start, options.max_iterations)

    def save(d: dict) -> None:
        if checkpoint is not None:
            checkpoint({**d, "ms_labels": labels, "ms_warm": warm})

    race = multistart.solve(method, race_stages, u0s, options, rngs, multistart.RaceOptions(rung=RUNG, merge=MERGE, mirror=MIRROR), callback,
                            save if checkpoint is not None else None, resume)
    record = _record(race, labels, goals, warm)
    record["winner_stage_history"] = race.stage_history.get(race.best, [])
    winner = optimize.result(race.starts[race.best])
    result = dataclasses.replace(winner, rollouts=record["rollouts"], physics_steps=record["physics_steps"],
                                 diverged_rollouts=record["diverged_rollouts"])
    return result, record
