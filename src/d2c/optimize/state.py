"""What every optimiser state shares: checkpoint codec, counters, the random generator.

An optimiser state is a dataclass whose fields *are* its checkpoint:
:func:`to_dict` turns it into a flat dict of numpy arrays, Python scalars,
lists and the generator's state (what :mod:`d2c.checkpoint` writes), and
:func:`from_dict` rebuilds it, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import numpy as np

S = TypeVar("S")


def copy_rng(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator in the same state: a step never advances the generator of the state it came from."""
    bit_generator = type(rng.bit_generator)()
    bit_generator.state = rng.bit_generator.state
    return np.random.Generator(bit_generator)


def stage_iterations(state: Any) -> int:
    """Iterations a state has taken on its current problem: its cost history restarts when a race
    rebases it onto the next stage's, so an iteration cap holds per stage (in a single solve: all of them)."""
    return len(state.history) - 1


def warm_stage_options(options: Any) -> Any:
    """The options of a warm stage (grow's prefixes, a race's stage before the last): the method's own without
    the momentum. A warm stage picks the basin; the momentum is for the final solve's creep
    (docs/design-ilqr.md, "Momentum along the zigzag"). Options without a momentum (gd's) are returned as given."""
    return dataclasses.replace(options, momentum=()) if getattr(options, "momentum", ()) else options


def to_dict(state: Any) -> dict[str, Any]:
    """The checkpoint dict of an optimiser state (the generator as its bit-generator state)."""
    out = {}
    for f in dataclasses.fields(state):
        v = getattr(state, f.name)
        out[f.name] = v.bit_generator.state if isinstance(v, np.random.Generator) else v
    return out


def from_dict(cls: type[S], d: dict[str, Any]) -> S:
    """Rebuild a state of dataclass ``cls`` from :func:`to_dict`'s output (e.g. read back from a checkpoint)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            raise ValueError(f"checkpoint state lacks {f.name!r}; it was written by another d2c version")
        v = d[f.name]
        if f.name == "rng":
            bit_generator = getattr(np.random, v["bit_generator"])()
            bit_generator.state = v
            v = np.random.Generator(bit_generator)
        elif isinstance(v, np.ndarray):
            v = np.array(v, dtype=float)
        elif f.type in ("float", float):
            v = float(v)
        elif f.type in ("int", int):
            v = int(v)
        elif f.type in ("bool", bool):
            v = bool(v)
        elif f.name == "history":
            v = [float(h) for h in v]
        kwargs[f.name] = v
    return cls(**kwargs)


@dataclasses.dataclass
class Counts:
    """Rollouts and physics steps spent, and rollouts that diverged (and were rejected)."""

    rollouts: int = 0
    physics_steps: int = 0
    diverged: int = 0

    def add(self, n: int, control_steps: int, substeps: int, sensors: bool = True) -> None:
        """n rollouts of control_steps control steps each (+1 physics step for the sensors at x_T unless not)."""
        self.rollouts += n
        self.physics_steps += n * (control_steps * substeps + (1 if sensors else 0))


@dataclasses.dataclass
class OpenLoopResult:
    """A nominal trajectory and how it was found.

    u: (T, nu) nominal controls; x: (T+1, nq+nv) nominal states;
    full: (T+1, nstate) full physics states; sensordata: (T+1, nsensordata).
    history: cost after every iteration (history[0]: the initial guess).
    A, B: the linearisation of the final nominal, when the method made one
    (model-free iLQR does at every iteration); the closed loop then reuses it.
    diverged_rollouts: rollouts that diverged (NaN/Inf, MuJoCo instability) and were rejected.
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
    history: list[float] = dataclasses.field(default_factory=list)
    message: str = ""
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    diverged_rollouts: int = 0
