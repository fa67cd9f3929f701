"""Open-loop trajectory optimisers (step 1 of D2C), as state machines with one protocol.

Every optimiser module (``ilqr``, ``gd``) has

    Options                                  a dataclass of settings
    State                                    a dataclass whose fields are its checkpoint
    init(problem, u0, options, rng) -> State the state at iteration 0
    step(problem, state, options) -> State   one iteration (``state.done`` when it stopped)
    info(problem, state) -> dict             what a progress callback reports

and touches the simulator only through the rollout requests of
:mod:`d2c.optimize.problem` (so a driver can advance several states in the
same batched rollouts). A step never changes the state it is given. Rules every
optimiser keeps: a candidate whose rollout diverges is rejected like a cost
increase, never accepted, and no NaN/Inf reaches a state.

:func:`solve` is the driver: it runs a method to the end with a progress
callback (a True return stops) and a checkpoint hook; ``solve(..., resume=d)``
with the dict ``d`` of a checkpoint continues bit for bit.

- :mod:`d2c.optimize.ilqr`: iLQR with box limits; A_t, B_t identified from
  perturbed rollouts every iteration (``ilqr``, the default) or from MuJoCo's
  finite-difference derivatives (``ilqr-model``, the model-based reference).
- :mod:`d2c.optimize.gd`: the paper's gradient descent with a perturbation
  (zeroth-order) gradient estimate, Sec. IV-A.
"""

from __future__ import annotations

import dataclasses
from types import ModuleType
from typing import Any, Callable

import numpy as np

from d2c.optimize import gd, ilqr
from d2c.optimize.problem import Problem
from d2c.optimize.state import OpenLoopResult, from_dict, to_dict

# callback(iteration, cost, info) after every iteration; return True to stop early.
Callback = Callable[[int, float, dict], "bool | None"]
# checkpoint(state dict) after every iteration; the dict resumes the run exactly.
Checkpoint = Callable[[dict], None]

def result(state: Any) -> OpenLoopResult:
    """The OpenLoopResult of a state (gd's: its best iterate)."""
    return OpenLoopResult(
        u=getattr(state, "best_u", state.u), x=state.x, full=state.full, sensordata=state.sensordata,
        cost=state.cost, iterations=state.iteration, rollouts=state.rollouts, physics_steps=state.physics_steps,
        converged=state.converged, history=list(state.history), message=state.message,
        A=getattr(state, "A", None), B=getattr(state, "B", None), diverged_rollouts=state.diverged,
    )


def solve(
    method: ModuleType, problem: Problem, u0: np.ndarray, options: Any, rng: np.random.Generator,
    callback: Callback | None = None, checkpoint: Checkpoint | None = None, resume: dict | None = None,
) -> OpenLoopResult:
    """Run ``method`` (the module :mod:`ilqr` or :mod:`gd`) from u0, or from a checkpoint dict ``resume``.

    After every iteration: ``checkpoint(state dict)``, then ``callback(iteration,
    cost, info)`` (checkpoint first, so a stop requested by the callback, e.g.
    Ctrl-C, leaves a state that resumes as if nothing had happened).
    """
    state = method.init(problem, u0, options, rng) if resume is None else from_dict(method.State, resume)
    while not state.done:
        new = method.step(problem, state, options)
        advanced = new.iteration > state.iteration
        state = new
        if not advanced:
            break
        if checkpoint is not None:
            checkpoint(to_dict(state))
        if callback is not None and callback(state.iteration, state.cost, method.info(problem, state)) and not state.done:
            state = dataclasses.replace(state, message="stopped by callback")
            break
    return result(state)


__all__ = ["Problem", "OpenLoopResult", "solve", "result", "gd", "ilqr", "Callback", "Checkpoint"]
