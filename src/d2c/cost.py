"""Quadratic task costs built from weighted squared errors.

The cost of a trajectory is

    J = sum_{t=0}^{T-1} [ sum_k w_k ||r_k(x_t)||^2 + u_t' R u_t ]  +  sum_k W_k ||r_k(x_T)||^2

with running weights ``w_k`` and terminal weights ``W_k`` per term (the terminal
cost is *added* after the last running step, never overwriting it). A residual
``r_k`` is either a joint's wrapped position error / velocity, or the world
position error of a site, body or geom, its position relative to another one, or
the error of one of its axes against a world direction (read from ``framepos`` /
``framequat`` sensors the task adds to the model, so it comes out of batched
rollouts for free).

A task's deadline T can pass inside a plan that runs on (a receding window of
:mod:`d2c.replan` past T): :meth:`Cost.held_from` scores the states from step h of
a trajectory on with the terminal weights, as the task's goal to stay at, the
controls as before.

The cost is known to the user, so its derivatives may be analytic: positions use
MuJoCo's kinematic Jacobians. The *dynamics* are never differentiated here.
Derivatives are with respect to the tangent-space state difference (``2 nv``
entries, see :mod:`d2c.system`) and use the Gauss-Newton Hessian ``2 w J'J``.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field

import mujoco
import mujoco.batch
import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class JointTerm:
    """Squared error of one hinge/slide joint's position (wrapped for hinges) and velocity."""

    name: str
    qpos_adr: int
    dof_adr: int
    wrap: bool
    target: float = 0.0
    running: float = 0.0
    terminal: float = 0.0
    velocity_running: float = 0.0
    velocity_terminal: float = 0.0

    def position_error(self, x: np.ndarray) -> np.ndarray:
        e = x[..., self.qpos_adr] - self.target
        return wrap_angle(e) if self.wrap else e


@dataclass(frozen=True)
class PositionTerm:
    """Squared error of the world position (x, y[, z]) of a site, body or geom, or of its position
    relative to another one (``ref_*``: world position minus the reference's, e.g. a ball in a cup)."""

    name: str
    kind: str  # "site" | "body" | "geom"
    obj_id: int
    sensor_adr: int
    target: tuple[float, ...]
    running: float = 0.0
    terminal: float = 0.0
    ref_kind: str | None = None  # None: the world origin
    ref_name: str | None = None
    ref_id: int = -1
    ref_sensor_adr: int = -1
    # An orientation term instead: the object's own unit axis, rotated into the world, minus the unit
    # world direction ``target``; ``sensor_adr`` is then a framequat sensor's (w, x, y, z).
    axis: tuple[float, float, float] | None = None

    @property
    def dims(self) -> int:
        return len(self.target)

    @property
    def relative(self) -> bool:
        return self.ref_kind is not None

    @property
    def fixed_point(self) -> np.ndarray | None:
        """The world point (3,) the term drives its object to, if it is one (not relative, not an axis)."""
        if self.relative or self.axis is not None:
            return None
        return np.array(list(self.target) + [0.0] * (3 - self.dims))

    def world_axis(self, sensordata: np.ndarray) -> np.ndarray:
        """(..., 3) the object's axis in the world frame (axis terms): its quaternion applied to ``axis``."""
        q = sensordata[..., self.sensor_adr : self.sensor_adr + 4]
        w, u = q[..., :1], q[..., 1:]
        a = np.broadcast_to(np.asarray(self.axis, dtype=float), u.shape)
        t = 2.0 * np.cross(u, a)
        return a + w * t + np.cross(u, t)

    def error(self, sensordata: np.ndarray) -> np.ndarray:
        if self.axis is not None:
            return self.world_axis(sensordata) - np.asarray(self.target)
        e = sensordata[..., self.sensor_adr : self.sensor_adr + self.dims] - np.asarray(self.target)
        if self.relative:
            e = e - sensordata[..., self.ref_sensor_adr : self.ref_sensor_adr + self.dims]
        return e


@dataclass
class Cost:
    """A trajectory cost; see the module docstring.

    Args:
        model: the model the position terms refer to (for their Jacobians).
        R: (nu, nu) control weight.
        joints: joint terms.
        positions: position terms.
        hold: None, or the step h from which on every state of a trajectory is
            scored with the terminal weights (see :meth:`held_from`).
    """

    model: mujoco.MjModel
    R: np.ndarray
    joints: list[JointTerm] = field(default_factory=list)
    positions: list[PositionTerm] = field(default_factory=list)
    hold: int | None = None

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=float)
        self._batches: dict[int, mujoco.batch.Batch] = {}

    def _batch(self, n: int) -> "mujoco.batch.Batch":
        if n not in self._batches:
            self._batches[n] = mujoco.batch.Batch(self.model, n)
        return self._batches[n]

    def _body_of(self, kind: str, obj_id: int) -> int:
        if kind == "site":
            return int(self.model.site_bodyid[obj_id])
        if kind == "geom":
            return int(self.model.geom_bodyid[obj_id])
        return obj_id

    # --------------------------------------------------------------- values
    def held_from(self, h: int | None) -> "Cost":
        """This cost with the states x_h, x_{h+1}, ... of a trajectory scored with the terminal weights (the
        running ones before h; the controls' weight R everywhere; h <= 0: every state). None: as the task."""
        return dataclasses.replace(self, hold=None if h is None else int(h))

    def _terminal_at(self, steps: int) -> np.ndarray:
        """(steps,) bool: which of a trajectory's states x_0..x_{steps-1} get the terminal weights."""
        at = np.zeros(steps, dtype=bool)
        at[-1] = True
        if self.hold is not None:
            at[max(self.hold, 0):] = True
        return at

    def stage_costs(self, x: np.ndarray, u: np.ndarray, sensordata: np.ndarray) -> np.ndarray:
        """Per-step costs (..., T+1): entries 0..T-1 running, entry T terminal (with :attr:`hold`, the
        entries from it on terminal too).

        Args:
            x: (..., T+1, nq+nv) states.
            u: (..., T, nu) controls.
            sensordata: (..., T+1, nsensordata) sensors at the states.
        """
        c = np.zeros(x.shape[:-1])
        c[..., :-1] += np.einsum("...i,ij,...j->...", u, self.R, u)
        terminal = self._terminal_at(x.shape[-2])
        for j in self.joints:
            e = j.position_error(x) ** 2
            v = x[..., self.model.nq + j.dof_adr] ** 2
            c += np.where(terminal, j.terminal, j.running) * e + np.where(terminal, j.velocity_terminal, j.velocity_running) * v
        for p in self.positions:
            c += np.where(terminal, p.terminal, p.running) * np.sum(p.error(sensordata) ** 2, axis=-1)
        return c

    def total(self, x: np.ndarray, u: np.ndarray, sensordata: np.ndarray) -> np.ndarray:
        """Trajectory costs (...,)."""
        return self.stage_costs(x, u, sensordata).sum(axis=-1)

    def terminal_residual(self, x: np.ndarray, sensordata: np.ndarray) -> np.ndarray:
        """Unweighted errors (..., m) of every term that has a terminal weight."""
        parts = []
        for j in self.joints:
            if j.terminal > 0:
                parts.append(j.position_error(x)[..., None])
            if j.velocity_terminal > 0:
                parts.append(x[..., self.model.nq + j.dof_adr, None])
        for p in self.positions:
            if p.terminal > 0:
                parts.append(p.error(sensordata))
        if not parts:
            return np.zeros(x.shape[:-1] + (0,))
        return np.concatenate(parts, axis=-1)

    def terminal_error(self, x_T: np.ndarray, sensordata_T: np.ndarray) -> np.ndarray:
        """The task's terminal error: norm of the terminal residuals (the paper's metric)."""
        return np.linalg.norm(self.terminal_residual(x_T, sensordata_T), axis=-1)

    # ------------------------------------------------------ unwrapped goals
    def goal_copies(self, x0: np.ndarray) -> list[dict[str, float]]:
        """The ways to reach the wrapped joint targets from x0 without an extra turn.

        A hinge target theta* is reached at every theta* + 2 pi k. For each hinge
        term with a position weight: the nearest copy at or below the start angle
        and the nearest at or above it (one copy if the start is on one). Returns
        every combination, as {joint name: unwrapped target}, for
        :meth:`with_targets` ([{}] when no term wraps), nearest first (the sum over
        the hinges of |copy - start angle|; ties in the order below, then above):
        the race grows start 0 towards the first one (:mod:`d2c.starts`).
        """
        choices, start = [], {}
        for j in self.joints:
            if not (j.wrap and (j.running > 0 or j.terminal > 0)):
                continue
            theta = start[j.name] = float(x0[j.qpos_adr])
            below = j.target + 2.0 * np.pi * np.floor((theta - j.target) / (2.0 * np.pi))
            above = j.target + 2.0 * np.pi * np.ceil((theta - j.target) / (2.0 * np.pi))
            choices.append([(j.name, float(below))] + ([(j.name, float(above))] if above != below else []))
        combos = [dict(c) for c in itertools.product(*choices)]
        return sorted(combos, key=lambda c: sum(abs(t - start[n]) for n, t in c.items()))

    def with_targets(self, targets: dict[str, float]) -> "Cost":
        """This cost with the named hinge terms unwrapped: a plain squared difference to the given angle.

        Used as a first stage (:mod:`d2c.optimize.multistart`): a wrapped error has
        a copy of the goal at every turn, and a local optimiser from a poor start
        can end at a farther copy, paying running cost for an extra turn.
        """
        joints = [dataclasses.replace(j, wrap=False, target=targets[j.name]) if j.name in targets else j
                  for j in self.joints]
        return Cost(model=self.model, R=self.R, joints=joints, positions=list(self.positions), hold=self.hold)

    # ---------------------------------------------------------- derivatives
    def derivatives(
        self, x: np.ndarray, u: np.ndarray, sensordata: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Gradients and Gauss-Newton Hessians along one trajectory.

        Args:
            x: (T+1, nq+nv), u: (T, nu), sensordata: (T+1, nsensordata).

        Returns:
            lx (T+1, nx), lxx (T+1, nx, nx), lu (T, nu), luu (T, nu, nu), with
            nx = 2 nv; index T holds the terminal cost. The cross term lux is 0.
        """
        m = self.model
        nv, nq = m.nv, m.nq
        horizon = u.shape[0]
        lx = np.zeros((horizon + 1, 2 * nv))
        lxx = np.zeros((horizon + 1, 2 * nv, 2 * nv))
        lu = 2.0 * u @ self.R.T
        luu = np.broadcast_to(2.0 * self.R, (horizon, m.nu, m.nu)).copy()
        last = self._terminal_at(horizon + 1)
        for j in self.joints:
            w = np.where(last, j.terminal, j.running)
            wv = np.where(last, j.velocity_terminal, j.velocity_running)
            e = j.position_error(x)
            lx[:, j.dof_adr] += 2.0 * w * e
            lxx[:, j.dof_adr, j.dof_adr] += 2.0 * w
            v = x[:, nq + j.dof_adr]
            lx[:, nv + j.dof_adr] += 2.0 * wv * v
            lxx[:, nv + j.dof_adr, nv + j.dof_adr] += 2.0 * wv
        if self.positions:
            weights = np.array([np.where(last, p.terminal, p.running) for p in self.positions])  # (P, T+1)
            times = np.flatnonzero(np.any(weights != 0.0, axis=0))
            # MuJoCo's kinematic Jacobians at every such step, in one threaded
            # batch call per term (one simulation per time step; a Python loop
            # of mj_kinematics + mj_jac* was 10 % of a swimmer3 training).
            batch = self._batch(times.size)
            batch.bind("qpos")[:] = x[times, :nq]
            for k, p in enumerate(self.positions):
                if p.axis is not None:
                    # d(R a) = omega x (R a), omega = jacr dq (world frame): column by column of jacr
                    _, jacr = batch.jac(self._body_of(p.kind, p.obj_id), np.zeros((times.size, 3)))
                    v = p.world_axis(sensordata[times])  # (n, 3)
                    J = np.cross(jacr, v[:, :, None], axis=1)  # (n, 3, nv)
                else:
                    # the point: the framepos sensor's reading, the object's world position
                    jacp, _ = batch.jac(self._body_of(p.kind, p.obj_id),
                                        sensordata[times, p.sensor_adr : p.sensor_adr + 3])
                    J = jacp[:, : p.dims]  # (n, dims, nv)
                    if p.relative:
                        ref, _ = batch.jac(self._body_of(p.ref_kind, p.ref_id),
                                           sensordata[times, p.ref_sensor_adr : p.ref_sensor_adr + 3])
                        J = J - ref[:, : p.dims]
                e = p.error(sensordata[times])  # (n, dims)
                w = weights[k, times][:, None]
                lx[times, :nv] += 2.0 * w * np.einsum("tdv,td->tv", J, e)
                lxx[times, :nv, :nv] += 2.0 * w[:, :, None] * np.einsum("tdv,tdw->tvw", J, J)
        return lx, lxx, lu, luu
