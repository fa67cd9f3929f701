"""Advance several optimiser generators in lockstep, answering their rollouts in shared batches.

Each round sends every live generator the answer to its last request and
collects its next one; requests of the same kind (and horizon) are
concatenated into one simulator call and the answer is split back. Every
request is a batch of independent trajectories, so each generator gets
exactly the answer :func:`d2c.optimize.problem.serve` would have given it
alone: advancing N states together is N separate solves, bit for bit, in
fewer and larger batched calls (multi-start, many replans at once).
"""

from __future__ import annotations

from typing import Any, Generator, Sequence

import numpy as np

from d2c.optimize.problem import ClosedLoop, OneStep, OpenLoop, StepResult
from d2c.system import MujocoSystem, Rollouts


def _split_rollouts(out: Rollouts, sizes: list[int]) -> list[Rollouts]:
    cuts = np.cumsum(sizes)[:-1]
    parts = zip(*(np.split(a, cuts) for a in (out.x, out.sensordata, out.full, out.diverged)))
    return [Rollouts(x=x, sensordata=s, full=f, diverged=d) for x, s, f, d in parts]


def _answer_open_loop(system: MujocoSystem, reqs: list[OpenLoop]) -> list[Rollouts]:
    sizes = [r.controls.shape[0] for r in reqs]
    full0 = np.concatenate([np.broadcast_to(np.atleast_2d(r.full0), (n, system.nstate)) for r, n in zip(reqs, sizes)])
    out = system.rollout_full(full0, np.concatenate([r.controls for r in reqs]), check=False)
    return _split_rollouts(out, sizes)


def _answer_one_step(system: MujocoSystem, reqs: list[OneStep]) -> list[StepResult]:
    sizes = [r.starts.shape[0] for r in reqs]
    x, diverged = system.step_flagged(np.concatenate([r.starts for r in reqs]), np.concatenate([r.controls for r in reqs]))
    cuts = np.cumsum(sizes)[:-1]
    return [StepResult.of(xi, d) for xi, d in zip(np.split(x, cuts), np.split(diverged, cuts))]


def _answer_closed_loop(system: MujocoSystem, reqs: list[ClosedLoop]) -> list[tuple[Rollouts, np.ndarray]]:
    sizes = [r.u_ff.shape[0] for r in reqs]
    horizon = reqs[0].u_ff.shape[1]
    K = np.stack([np.zeros((horizon, system.nu, system.nx)) if r.K is None else r.K for r in reqs])
    full0 = np.concatenate([np.broadcast_to(np.atleast_2d(r.full0), (n, system.nstate)) for r, n in zip(reqs, sizes)])
    out, U = system.closed_loop(full0, np.concatenate([r.u_ff for r in reqs]), K, np.stack([r.x_ref for r in reqs]),
                                reqs[0].low, reqs[0].high, group=np.repeat(np.arange(len(reqs)), sizes))
    return list(zip(_split_rollouts(out, sizes), np.split(U, np.cumsum(sizes)[:-1])))


def _key(request: Any) -> tuple:
    if isinstance(request, OpenLoop):
        return ("open", request.controls.shape[1])
    if isinstance(request, ClosedLoop):
        # one batch needs one control box (the limits are kernel arguments)
        return ("closed", request.u_ff.shape[1], request.low.tobytes(), request.high.tobytes())
    return ("step",)


_ANSWER = {"open": _answer_open_loop, "closed": _answer_closed_loop, "step": _answer_one_step}


def serve_many(system: MujocoSystem, generators: Sequence[Generator], errors: str = "raise") -> list[Any]:
    """Run every generator to its end in lockstep; their return values, in order.

    errors: ``raise`` (the first exception a generator raises propagates) or
    ``return`` (it becomes that generator's result and the others go on).
    """
    gens = list(generators)
    results: list[Any] = [None] * len(gens)
    live = list(range(len(gens)))
    answers: dict[int, Any] = {i: None for i in live}
    while live:
        pending: dict[tuple, list[tuple[int, Any]]] = {}
        for i in live:
            try:
                request = gens[i].send(answers[i])
            except StopIteration as stop:
                results[i] = stop.value
                continue
            except Exception as exc:
                if errors == "raise":
                    raise
                results[i] = exc
                continue
            pending.setdefault(_key(request), []).append((i, request))
        live = [i for group in pending.values() for i, _ in group]
        for key, group in pending.items():
            for (i, _), answer in zip(group, _ANSWER[key[0]](system, [r for _, r in group])):
                answers[i] = answer
    return results
