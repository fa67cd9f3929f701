"""The closed-loop D2C policy and its run-directory format.

u_t = clip(ubar_t + K_t (x_t (-) xbar_t), low, high), held for ``substeps``
physics steps, where (-) is the tangent-space difference of :mod:`d2c.system`.

A run directory holds ``policy.npz`` (u_nominal (T, nu), x_nominal (T+1, nq+nv),
K (T, nu, nx), A (T, nx, nx), B (T, nx, nu), control_low, control_high (nu,),
substeps ()), ``model.xml``, ``task.json`` and ``summary.json``. nx = 2 nv: K, A
and B act on tangent-space deviations (which differ from nq + nv with free or
ball joints, whose quaternions have 4 numbers but 3 degrees of freedom).
While training, it holds only ``checkpoint.npz`` (see :mod:`d2c.checkpoint`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from d2c.system import MujocoSystem

POLICY_FILE = "policy.npz"
MODEL_FILE = "model.xml"
TASK_FILE = "task.json"
SUMMARY_FILE = "summary.json"


class RunDirError(ValueError):
    """A run directory is missing or does not hold a usable policy."""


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
    def load(cls, run_dir: str | Path) -> "Policy":
        """Load the policy of a run directory (with its model, for tangent-space differences)."""
        run_dir = Path(run_dir)
        path = run_dir / POLICY_FILE
        if not run_dir.is_dir():
            raise RunDirError(f"{run_dir} is not a directory; give the --out directory of a finished 'd2c train'")
        if not path.is_file():
            if (run_dir / "checkpoint.npz").is_file():
                raise RunDirError(
                    f"{run_dir} holds no {POLICY_FILE}: its training was interrupted; finish it with "
                    f"'d2c train TASK --out {run_dir} --resume'"
                )
            raise RunDirError(f"{run_dir} holds no {POLICY_FILE}; train first with 'd2c train TASK --out {run_dir}'")
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            raise RunDirError(f"{path} cannot be read ({exc}); retrain with 'd2c train ... --out {run_dir} --overwrite'") from None
        missing = {"u_nominal", "x_nominal", "K", "A", "B", "control_low", "control_high", "substeps"} - set(arrays)
        if missing:
            raise RunDirError(f"{path} lacks {', '.join(sorted(missing))}; retrain with --overwrite")
        model = None
        if (run_dir / MODEL_FILE).is_file():
            try:
                model = mujoco.MjModel.from_xml_path(str(run_dir / MODEL_FILE))
            except Exception as exc:
                raise RunDirError(f"{run_dir / MODEL_FILE} does not load: {exc}".replace("\n", " ")) from None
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


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path} is missing; the run directory is incomplete, retrain with --overwrite") from None
    except json.JSONDecodeError as exc:
        raise RunDirError(f"{path} is not valid JSON ({exc}); retrain with --overwrite") from None
