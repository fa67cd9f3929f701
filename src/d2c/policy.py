"""The closed-loop D2C policy: a nominal trajectory with time-varying linear feedback.

u_t = clip(ubar_t + K_t (x_t (-) xbar_t), low, high), held for ``substeps``
physics steps, where (-) is the tangent-space difference of :mod:`d2c.system`.

Its arrays (:meth:`Policy.arrays`, stored as a run directory's policy.npz by
:mod:`d2c.rundir`): u_nominal (T, nu), x_nominal (T+1, nq+nv), K (T, nu, nx),
A (T, nx, nx), B (T, nx, nu), control_low, control_high (nu,), substeps ().
nx = 2 nv: K, A and B act on tangent-space deviations (which differ from
nq + nv with free or ball joints, whose quaternions have 4 numbers but 3
degrees of freedom).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from d2c.system import MujocoSystem

ARRAY_NAMES = ("u_nominal", "x_nominal", "K", "A", "B", "control_low", "control_high", "substeps")


@dataclass
class Policy:
    """A nominal trajectory with time-varying linear feedback around it."""

    u_nominal: np.ndarray
    x_nominal: np.ndarray
    K: np.ndarray
    A: np.ndarray
    B: np.ndarray
    control_low: np.ndarray
    control_high: np.ndarray
    substeps: int
    model: mujoco.MjModel | None = None

    def __post_init__(self) -> None:
        self._system = MujocoSystem(self.model, self.substeps, nthread=1) if self.model is not None else None

    @property
    def horizon(self) -> int:
        return self.u_nominal.shape[0]

    def dx(self, t: int, x: np.ndarray) -> np.ndarray:
        """Tangent-space deviation of x (..., nq+nv) from the nominal at step t."""
        if self._system is not None:
            return self._system.diff(x, self.x_nominal[t])
        return np.asarray(x) - self.x_nominal[t]

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Control at step t for state(s) x; ``noise`` (already scaled) is added before clipping."""
        u = self.u_nominal[t] + np.einsum("ij,...j->...i", self.K[t], self.dx(t, x))
        if noise is not None:
            u = u + noise
        return np.clip(u, self.control_low, self.control_high)

    # ------------------------------------------------------------------ io
    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays that define the policy, by the names of :data:`ARRAY_NAMES`."""
        return {
            "u_nominal": self.u_nominal,
            "x_nominal": self.x_nominal,
            "K": self.K,
            "A": self.A,
            "B": self.B,
            "control_low": self.control_low,
            "control_high": self.control_high,
            "substeps": np.asarray(self.substeps),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], model: mujoco.MjModel | None = None) -> "Policy":
        """The policy of :meth:`arrays` (``model`` gives tangent-space differences)."""
        return cls(
            u_nominal=arrays["u_nominal"],
            x_nominal=arrays["x_nominal"],
            K=arrays["K"],
            A=arrays["A"],
            B=arrays["B"],
            control_low=arrays["control_low"],
            control_high=arrays["control_high"],
            substeps=int(arrays["substeps"]),
            model=model,
        )

    @classmethod
    def load(cls, run_dir: str | Path) -> "Policy":
        """The policy of a finished run directory: :func:`d2c.rundir.load_policy`."""
        # Imported here: d2c.rundir builds on this module, not the other way round.
        from d2c.rundir import load_policy

        return load_policy(run_dir)
