"""Up-front memory checks: refuse a run the machine cannot hold, before it allocates anything.

A horizon of 10^8 steps or a million noise runs would otherwise allocate for
minutes and then die of memory (or swap the machine to a halt). The estimates
here add up the largest arrays a run holds at its peak, from the task's sizes
alone (horizon T, physics steps per control step s, full state size n_s,
tangent state size nx, controls nu, sensors): the batched rollouts (MuJoCo's
rollout returns every physics step), the identification data, A/B/K and the
cost derivatives, and the checkpoint and policy files serialised in memory.
They are deliberately on the high side of what was measured (see
docs/reliability.md) but of the same order: a run refused here would not fit.

Available memory is MemAvailable of /proc/meminfo (what can be allocated
without swapping), capped by the cgroup's limit when the process runs in a
container. Python ints throughout, so an absurd size cannot overflow.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco

from d2c.task import Task

_F8 = 8  # bytes per float64
# Resident memory of one MjData, which every closed-loop trajectory of a batch has
# (d2c.feedback_rollout): 0.11-0.47 MB measured on the built-in models (of the 25 MB
# each reserves, most is never touched).
_MJDATA = 512 * 1024
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class ResourceError(RuntimeError):
    """A run would need more memory than the machine has; the message says what to lower."""


@dataclass
class Estimate:
    """Bytes a run needs at its peak, by part (the parts are alive at the same time)."""

    parts: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.parts.values())

    def largest(self) -> str:
        return max(self.parts, key=self.parts.get)


@dataclass(frozen=True)
class Sizes:
    """The dimensions the arrays of a run scale with."""

    T: int  # control steps
    s: int  # physics steps per control step
    ns: int  # full physics state
    nxq: int  # nq + nv
    nx: int  # tangent state, 2 nv
    nu: int
    nsens: int

    @classmethod
    def of(cls, task: Task) -> "Sizes":
        return cls.of_model(task.model, task.horizon, task.substeps)

    @classmethod
    def of_model(cls, m: mujoco.MjModel, horizon: int, substeps: int) -> "Sizes":
        return cls(T=int(horizon), s=int(substeps), ns=int(mujoco.mj_stateSize(m, _FULL)),
                   nxq=m.nq + m.nv, nx=2 * m.nv, nu=m.nu, nsens=m.nsensordata)


def _trajectories(z: Sizes, n: int) -> int:
    """n rollouts kept at control steps: full states, x, sensors, controls."""
    return _F8 * n * ((z.T + 1) * (z.ns + z.nxq + z.nsens) + z.T * z.nu)


def _rollout_batch(z: Sizes, n: int) -> int:
    """n open-loop rollouts through mujoco.rollout: every physics step's state and sensors, then the kept ones."""
    steps = z.T * z.s + 1
    return _F8 * n * steps * (z.ns + z.nsens + z.nu) + _trajectories(z, n)


def _identification(z: Sizes, samples: int, central: bool) -> int:
    """The perturbations, the one-step rollouts (every substep's state) and the least squares."""
    m = (2 * samples if central else samples + 1) * z.T  # one-step rollouts
    rollouts = m * (2 * z.ns + z.s * (z.ns + z.nu) + z.nu + 2 * z.nxq)
    data = samples * z.T * (3 * (z.nx + z.nu) + 2 * z.nx + z.nxq)
    least_squares = 3 * z.T * samples * (z.nx + z.nu) + z.T * z.nx * (z.nx + z.nu)
    return _F8 * (rollouts + data + least_squares)


def _linear_model(z: Sizes, copies: int) -> int:
    """A, B, K and the backward pass's cost derivatives and cost-to-go, ``copies`` times A and B."""
    ab = z.T * z.nx * (z.nx + z.nu)
    backward = (z.T + 1) * z.nx * (2 * z.nx + 1) + z.T * z.nu * (2 * z.nx + z.nu + 2)
    return _F8 * (copies * ab + backward)


def training(task: Task, method: str, id_samples: int | None = None, directions: int | None = None,
             central: bool = False, threads: int | None = None, momentum: int = 0) -> Estimate:
    """The peak memory of ``d2c train`` on ``task`` with ``method`` (ilqr, ilqr-model, gd);
    ``momentum``: the number of iLQR's momentum candidates (``ILQROptions.momentum``)."""
    z = Sizes.of(task)
    samples = max(1, id_samples or z.nx + z.nu)
    e = Estimate()
    # The simulator's MjData: two per rollout thread (with and without sensors, d2c.system).
    e.parts["simulator data (2 MjData per thread)"] = 2 * max(1, threads or os.cpu_count() or 1) * _MJDATA
    # The state, the best candidate and the checkpoint (the state again, and its npz bytes twice).
    state = _trajectories(z, 1) + _F8 * z.T * z.nu * 3
    if method == "gd":
        m = directions or min(z.T * z.nu, 64)
        # The batch, the perturbed controls, and the cost's temporaries over the whole batch.
        e.parts["gradient rollouts"] = _rollout_batch(z, 2 * m) + _trajectories(z, 2 * m) + 3 * _F8 * m * z.T * z.nu
        # The closing identification: central differences (see d2c.train.feedback_design).
        e.parts["identification data"] = _identification(z, samples, central=True)
        e.parts["A, B, K"] = _linear_model(z, 1)
        e.parts["trajectories and checkpoint"] = 4 * state
    else:
        # Every step size of ILQROptions.alphas, when bracketing rolls them all out. The expansion's two
        # longer steps follow only when the full step won, which with the default batches of two ends the
        # search at the first batch: 2 + 2 held then. The momentum candidates come with the first batch.
        line_search = 8 + momentum
        e.parts["line-search rollouts"] = (_trajectories(z, line_search) + _F8 * line_search * z.T * z.nu
                                           + line_search * _MJDATA)
        if method == "ilqr":
            e.parts["identification data"] = _identification(z, samples, central)
        else:  # ilqr-model: mjd_transitionFD per step, no batch
            e.parts["identification data"] = _rollout_batch(z, 1)
        ab = _F8 * z.T * z.nx * (z.nx + z.nu)
        e.parts["A, B, K"] = _linear_model(z, 2)
        e.parts["trajectories and checkpoint"] = 4 * state + 3 * ab
    e.parts["policy file"] = 3 * (_trajectories(z, 1) + _F8 * z.T * z.nx * (z.nx + 2 * z.nu))
    return e


def require_training(task: Task, method: str, options: Any, threads: int | None) -> None:
    """Raise ResourceError if ``d2c train`` (``method`` with its ``options``) would not fit in memory."""
    est = training(task, method, getattr(options, "id_samples", None), getattr(options, "directions", None),
                   central=getattr(options, "id_central", False), threads=threads,
                   momentum=len(getattr(options, "momentum", ())))
    lower = "the horizon or the physics steps per control step (control_dt / timestep)"
    lower += ", or --id-samples" if method == "ilqr" else ""
    if est.largest().startswith("simulator data"):
        lower = "--threads"
    require(est, f"{task.name} (horizon {task.horizon}, {task.substeps} physics steps per control step, "
                 f"--method {method})", lower)


def evaluation(task_or_sizes: Task | Sizes, levels: int, runs: int) -> Estimate:
    """The peak memory of ``d2c evaluate`` with ``levels`` noise levels of ``runs`` runs each."""
    z = task_or_sizes if isinstance(task_or_sizes, Sizes) else Sizes.of(task_or_sizes)
    n = levels * runs
    e = Estimate()
    e.parts["noise"] = 4 * _F8 * n * z.T * z.nu
    # Closed loop and open loop run one after the other; the first one's states are still held.
    e.parts["rollouts"] = _trajectories(z, n) + _F8 * n * (z.T + 1) * (z.nxq + 2 * z.ns)
    e.parts["simulator data (one MjData per run)"] = n * _MJDATA
    return e


# ------------------------------------------------------------------ available
def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def _cgroup_available() -> int | None:
    """What the cgroup (v2, or v1) still lets this process allocate, if it limits memory."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_file).read_text().strip()
            if limit == "max" or int(limit) >= 1 << 60:
                return None
            return max(0, int(limit) - int(Path(usage_file).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def available_bytes() -> int | None:
    """Memory this process can still allocate without swapping (None: unknown)."""
    known = [b for b in (_meminfo_available(), _cgroup_available()) if b is not None]
    return min(known) if known else None


def gb(n: int) -> str:
    """Bytes as GB, readable from 0.01 GB to absurd sizes: "0.35 GB", "7,350 GB", "3.16e+13 GB"."""
    x = n / 1e9
    return f"{x:.2f} GB" if x < 10 else f"{x:,.0f} GB" if x < 1e6 else f"{x:.2e} GB"


def require(estimate: Estimate, what: str, lower: str, available: int | None = None) -> None:
    """Raise ResourceError if ``estimate`` exceeds the available memory.

    ``what``: the run ("swimmer3 with 800 steps"); ``lower``: what the user can lower.
    """
    available = available_bytes() if available is None else available
    if available is None or estimate.total <= available:
        return
    big = estimate.largest()
    raise ResourceError(
        f"{what} needs about {gb(estimate.total)} of memory ({big}: {gb(estimate.parts[big])}), more than the "
        f"{gb(available)} available; lower {lower}"
    )
