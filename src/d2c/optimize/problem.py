"""What an open-loop optimiser is asked to solve, and how it asks for rollouts.

A :class:`Problem` is a finite-horizon optimal control problem on the
black-box simulator: minimise ``cost`` over controls u_0..u_{T-1} inside the
box [control_low, control_high], from the full physics state ``x0``. It does
not know where it came from: a training run (:meth:`Problem.from_task`, start
at the task's x0, the task's horizon) and a replan from a measured state in
the middle of an episode (any full state, the remaining horizon) are the same
thing to an optimiser.

Optimisers never call the simulator directly. Each step is a generator that
*yields* rollout requests and receives their results (:func:`serve` answers
them one by one). A driver that advances several optimiser states at once
(multi-start) can instead collect the requests of all of them and answer them
in one batched call, because every request is a batch of independent
trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Generator

import numpy as np

from d2c.cost import Cost
from d2c.system import MujocoSystem, Rollouts


@dataclass(frozen=True)
class Problem:
    """min_u cost(x, u) over u (T, nu) in the box, x_0 = x0, x_{t+1} = f(x_t, u_t).

    system: the simulator (dynamics, tangent-space arithmetic, threads).
    cost: the trajectory cost (its derivatives are analytic; the dynamics' are not).
    x0: (nstate,) full physics state at the start (time, activations, ... included).
    horizon: T, control steps.
    control_low, control_high: (nu,) box limits.
    """

    system: MujocoSystem
    cost: Cost
    x0: np.ndarray
    horizon: int
    control_low: np.ndarray
    control_high: np.ndarray

    @classmethod
    def from_task(cls, task: Any, system: MujocoSystem) -> "Problem":
        """The problem of a :class:`d2c.task.Task`: its start state, horizon, limits and cost."""
        return cls(system=system, cost=task.cost, x0=system.full_state(task.x0), horizon=task.horizon,
                   control_low=task.control_low, control_high=task.control_high)

    @property
    def nu(self) -> int:
        return self.system.nu

    @property
    def half_range(self) -> np.ndarray:
        return 0.5 * (self.control_high - self.control_low)

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.control_low, self.control_high)


# --------------------------------------------------------------- requests
@dataclass
class OpenLoop:
    """Open-loop rollouts of controls (n, T, nu) from the full state(s) full0 ((nstate,) or (n, nstate)).

    Answer: :class:`d2c.system.Rollouts` (diverged ones flagged, not raised).
    """

    full0: np.ndarray
    controls: np.ndarray

    def run(self, system: MujocoSystem) -> Rollouts:
        return system.rollout_full(self.full0, self.controls, check=False)


@dataclass
class ClosedLoop:
    """Rollouts under u_t = clip(u_ff[i, t] + K_t (x_t (-) x_ref_t)) from full0 (nstate,).

    u_ff (n, T, nu), K (T, nu, nx), x_ref (T, nq+nv), low/high (nu,).
    Answer: (Rollouts, applied controls (n, T, nu)).
    """

    full0: np.ndarray
    u_ff: np.ndarray
    K: np.ndarray | None
    x_ref: np.ndarray
    low: np.ndarray
    high: np.ndarray

    def run(self, system: MujocoSystem) -> tuple[Rollouts, np.ndarray]:
        return system.closed_loop(self.full0, self.u_ff, self.K, self.x_ref, self.low, self.high)


@dataclass
class OneStep:
    """One control step from each of the full states starts (n, nstate) under controls (n, nu).

    Answer: :class:`StepResult`.
    """

    starts: np.ndarray
    controls: np.ndarray

    def run(self, system: MujocoSystem) -> "StepResult":
        x, diverged = system.step_flagged(self.starts, self.controls)
        return StepResult.of(x, diverged)


@dataclass
class StepResult:
    """End states (n, nq+nv) of a :class:`OneStep`, or None with how many diverged."""

    x_end: np.ndarray | None
    diverged: int

    @classmethod
    def of(cls, x_end: np.ndarray, diverged: np.ndarray) -> "StepResult":
        """From end states and the (n,) divergence flags of the same rollouts."""
        return cls(None if diverged.any() else x_end, int(diverged.sum()))


Request = OpenLoop | ClosedLoop | OneStep


def physics_steps(request: Request, substeps: int) -> int:
    """The physics steps a request asks for, counted as the optimisers' :class:`~d2c.optimize.state.Counts`
    do: n trajectories x (control steps x ``substeps`` + 1 for the sensors at the end), one-step
    rollouts without that one."""
    if isinstance(request, OneStep):
        return int(request.starts.shape[0]) * int(substeps)
    n, steps = (request.controls if isinstance(request, OpenLoop) else request.u_ff).shape[:2]
    return int(n) * (int(steps) * int(substeps) + 1)


def counted(steps: Generator[Request, Any, Any], on_request: Callable[[Request], Any]) -> Generator[Request, Any, Any]:
    """``steps`` passed through unchanged, ``on_request(request)`` called on each of its requests (e.g. to add up
    their :func:`physics_steps`)."""
    answer = None
    while True:
        try:
            request = steps.send(answer)
        except StopIteration as stop:
            return stop.value
        on_request(request)
        answer = yield request


def serve(system: MujocoSystem, steps: Generator[Request, Any, Any]) -> Any:
    """Run an optimiser generator to its end, answering each request on ``system``; its return value."""
    answer = None
    while True:
        try:
            request = steps.send(answer)
        except StopIteration as stop:
            return stop.value
        answer = request.run(system)
