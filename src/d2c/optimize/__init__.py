"""Open-loop trajectory optimisers (step 1 of D2C).

Each optimiser is a function

    optimize(task, system, u_init, options, rng, callback=None,
             checkpoint=None, resume=None) -> OpenLoopResult

that touches the simulator only through rollouts. The contract every optimiser keeps:

- ``callback(iteration, cost, info)`` after every iteration; a True return stops.
- ``checkpoint(state)`` at the end of every iteration with the *complete*
  optimiser state as a flat dict of numpy arrays, Python scalars, lists and the
  generator state ``rng.bit_generator.state``; ``optimize(..., resume=state)``
  then continues exactly (bit for bit) as the uninterrupted run would.
- Candidates whose rollout diverges (``Rollouts.diverged``) are rejected like a
  cost increase, never accepted, and no NaN/Inf ever reaches the result.

- :mod:`d2c.optimize.ilqr`: iLQR with box limits; A_t, B_t identified from
  perturbed rollouts every iteration (``ilqr``, the default) or from MuJoCo's
  finite-difference derivatives (``ilqr-model``, the model-based reference).
- :mod:`d2c.optimize.gd`: the paper's gradient descent with a perturbation
  (zeroth-order) gradient estimate, Sec. IV-A.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class OpenLoopResult:
    """A nominal trajectory and how it was found.

    u: (T, nu) nominal controls; x: (T+1, nq+nv) nominal states;
    full: (T+1, nstate) full physics states; sensordata: (T+1, nsensordata).
    history: cost after every iteration (history[0]: the initial guess).
    """

    u: np.ndarray
    x: np.ndarray
    full: np.ndarray
    sensordata: np.ndarray
    cost: float
    iterations: int
    rollouts: int
    physics_steps: int
    converged: bool
    history: list[float] = field(default_factory=list)
    message: str = ""
    # Identification around the final nominal, when the method made one
    # (model-free iLQR does every iteration); the closed loop then reuses it.
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    # Rollouts that diverged (NaN/Inf, MuJoCo instability) and were rejected.
    diverged_rollouts: int = 0


# callback(iteration, cost, info) after every iteration; return True to stop early.
Callback = Callable[[int, float, dict], "bool | None"]
# checkpoint(state) at the end of every iteration; state resumes the run exactly.
Checkpoint = Callable[[dict], None]


class RolloutCounter:
    """Counts rollouts and physics steps as a method spends them."""

    def __init__(self, substeps: int) -> None:
        self.substeps = substeps
        self.rollouts = 0
        self.physics_steps = 0
        self.diverged = 0  # rollouts flagged by Rollouts.diverged (and rejected)

    def add(self, n: int, control_steps: int, sensors: bool = True) -> None:
        """n rollouts of control_steps control steps each (+1 sensor step unless sensors=False)."""
        self.rollouts += n
        self.physics_steps += n * (control_steps * self.substeps + (1 if sensors else 0))
