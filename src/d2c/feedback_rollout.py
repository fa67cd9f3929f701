"""Closed-loop rollouts of a time-varying linear feedback law, compiled.

For every trajectory i of a batch (notation of :mod:`d2c.system`):

    u_t = clip(u_ff[i, t] + K_t (x_t (-) x_ref_t), low, high),   t = 0..T-1,

each u_t held for ``substeps`` physics steps. The iLQR line search
(u_ff = ubar + alpha k) and the noisy evaluation of a D2C policy
(u_ff = ubar + noise) are such rollouts. The feedback needs x_t before u_t, so
they cannot be one open-loop ``mujoco.rollout`` call; stepped from Python, the
per-step overhead (a ``mujoco.rollout`` call and a few numpy operations per
control step) cost 3-4x the physics on the swimmers. Here the loop runs in a
numba kernel that calls MuJoCo's C API (``mj_step``, ``mj_getState``, ...) of
the very ``libmujoco`` the Python bindings loaded, one MjData per trajectory,
trajectories spread over threads. Each trajectory is one continuous
simulation, as in ``mujoco.rollout`` (warmstart carried from step to step), so
with K = 0 the result is bit-identical to :meth:`MujocoSystem.rollout_full`.

The kernel is compiled when this module is first imported and cached on disk
by numba (about 3 s, once per installation; later imports load it). It relies
on the bindings' ``MjModel._address`` / ``MjData._address`` (the raw pointers
they expose for interoperation) and on MuJoCo's public C functions only.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import mujoco
import numba
import numpy as np
from llvmlite import binding as _llvm
from numba import types

if TYPE_CHECKING:
    from d2c.system import MujocoSystem

_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)  # the full states of d2c.system
_CTRL = int(mujoco.mjtState.mjSTATE_CTRL)


def _libmujoco() -> str:
    """The bindings' own libmujoco, so the kernel runs on the very mjModel/mjData
    objects (passed by their raw addresses) the Python side holds."""
    folder = os.path.dirname(mujoco.__file__)
    names = [f for f in os.listdir(folder) if f.startswith("libmujoco.") or f == "mujoco.dll"]
    if not names:
        raise ImportError(f"no libmujoco shared library next to the mujoco bindings in {folder}; reinstall mujoco")
    return os.path.join(folder, sorted(names)[0])


_llvm.load_library_permanently(_libmujoco())
_ptr = types.uintp
_mj_step = types.ExternalFunction("mj_step", types.void(_ptr, _ptr))
_mj_resetData = types.ExternalFunction("mj_resetData", types.void(_ptr, _ptr))
_mj_setState = types.ExternalFunction("mj_setState", types.void(_ptr, _ptr, types.voidptr, types.intc))
_mj_getState = types.ExternalFunction("mj_getState", types.void(_ptr, _ptr, types.voidptr, types.intc))
# (destination, source address, n): the source is an MjData's sensordata, known by address
_mju_copy = types.ExternalFunction("mju_copy", types.void(types.voidptr, _ptr, types.intc))
# (destination, source address, bytes): reads an MjData's warning counters
_memcpy = types.ExternalFunction("memcpy", types.voidptr(types.voidptr, _ptr, types.uintp))
_mj_differentiatePos = types.ExternalFunction(
    "mj_differentiatePos", types.void(_ptr, types.voidptr, types.double, types.voidptr, types.voidptr)
)


_vec, _mat, _arr3 = types.float64[::1], types.float64[:, ::1], types.float64[:, :, ::1]
_int = types.int64
# An explicit signature: compiled (or loaded from the cache) when this module is
# imported, not inside the first timed call.
_SIGNATURE = types.void(
    _ptr, types.uintp[::1], types.uintp[::1], types.uintp[::1], _int, _int, _int, _int, _int, _int,
    types.boolean, _mat, _arr3, _arr3, _mat, _vec, _vec, _arr3, _arr3, _arr3, types.boolean[::1],
)
_WARNING_BYTES = 8 * int(mujoco.mjtWarning.mjNWARNING)  # mjData.warning: mjNWARNING x {int lastinfo, number}


@numba.njit(_SIGNATURE, cache=True, nogil=True, parallel=True)
def _kernel(model, datas, sensors, warnings, spec, substeps, qpos_at, qvel_at, nq, nv, quaternions,
            full0, u_ff, K, x_ref, low, high, full_out, u_out, sens_out, warned):
    n, horizon, nu = u_ff.shape
    for p in numba.prange(n):
        i = np.int64(p)
        d = datas[i]
        nsens = sens_out.shape[2]
        dx = np.empty(2 * nv)  # per trajectory: rows of one shared array would share cache lines
        counters = np.zeros(_WARNING_BYTES // 4, dtype=np.int32)
        stopped = False
        _mj_resetData(model, d)  # zero warmstart and warning counters: no memory of an earlier call
        _mj_setState(model, d, full0[i].ctypes.data, spec)
        full_out[i, 0, :] = full0[i]
        for t in range(horizon + 1):
            row = full_out[i, t]
            if t < horizon:
                if quaternions:
                    _mj_differentiatePos(model, dx.ctypes.data, 1.0, x_ref[t].ctypes.data, row[qpos_at:].ctypes.data)
                else:
                    for j in range(nq):
                        dx[j] = row[qpos_at + j] - x_ref[t, j]
                for j in range(nv):
                    dx[nv + j] = row[qvel_at + j] - x_ref[t, nq + j]
                for a in range(nu):
                    v = u_ff[i, t, a]
                    for j in range(2 * nv):
                        v += K[t, a, j] * dx[j]
                    u_out[i, t, a] = min(max(v, low[a]), high[a])
                _mj_setState(model, d, u_out[i, t].ctypes.data, _CTRL)
            if stopped:
                # As mujoco.rollout: a simulation that raised a MuJoCo warning
                # (instability, arena full, ...) stops; its last records repeat.
                sens_out[i, t, :] = sens_out[i, t - 1]  # t >= 1: set after a step
                if t < horizon:
                    full_out[i, t + 1, :] = row
                continue
            # (at t = T, u_{T-1} held: the extra physics step that yields the
            # sensors at x_T, as rollout_full takes)
            _mj_step(model, d)
            # mj_step evaluates the sensors before integrating: these are at x_t.
            if nsens:
                _mju_copy(sens_out[i, t].ctypes.data, sensors[i], nsens)
            if t == horizon:
                break
            for _ in range(substeps - 1):
                _mj_step(model, d)
            _mj_getState(model, d, full_out[i, t + 1].ctypes.data, spec)
            _memcpy(counters.ctypes.data, warnings[i], _WARNING_BYTES)
            for c in counters:
                if c != 0:
                    stopped = True
        warned[i] = stopped


class FeedbackRollout:
    """Reusable closed-loop rollouts on ``system`` (its model, substeps, threads).

    Holds one MjData per trajectory of the largest batch seen so far.
    """

    def __init__(self, system: MujocoSystem) -> None:
        self.system = system
        self._datas: list[mujoco.MjData] = []
        self._addresses = self._sensors = self._warnings = np.empty(0, dtype=np.uintp)

    def _ensure(self, n: int) -> None:
        if len(self._datas) >= n:
            return
        model = self.system.model
        self._datas += [mujoco.MjData(model) for _ in range(n - len(self._datas))]
        self._addresses = np.array([d._address for d in self._datas], dtype=np.uintp)
        # where each MjData keeps its sensor values and its warning counters (fixed for its lifetime)
        self._sensors = np.array([d.sensordata.ctypes.data for d in self._datas], dtype=np.uintp)
        # the counters' view starts at the first .number, 4 bytes into the {lastinfo, number} array
        self._warnings = np.array([d.warning.number.ctypes.data - 4 for d in self._datas], dtype=np.uintp)

    def __call__(
        self, full0: np.ndarray, u_ff: np.ndarray, K: np.ndarray | None, x_ref: np.ndarray,
        low: np.ndarray, high: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Run the law of the module docstring.

        Args:
            full0: (n, nstate) or (nstate,) initial full physics states.
            u_ff: (n, T, nu) feedforward controls (before clipping).
            K: (T, nu, 2 nv) gains, or None (open loop, still clipped).
            x_ref: (T, nq+nv) states the feedback is relative to.
            low, high: (nu,) control limits.

        Returns:
            full (n, T+1, nstate), the controls applied u (n, T, nu), the
            sensors at every x_t (n, T+1, nsensordata), and (n,) True where
            MuJoCo raised a warning (that trajectory stopped there, as in
            ``mujoco.rollout``).
        """
        system = self.system
        u_ff = np.ascontiguousarray(u_ff, dtype=float)
        n, horizon, nu = u_ff.shape
        if nu != system.nu:
            raise ValueError(f"u_ff must have shape (n, T, {system.nu}), got {u_ff.shape}")
        nx = system.nx
        K = np.zeros((horizon, nu, nx)) if K is None else np.ascontiguousarray(K, dtype=float)
        x_ref = np.ascontiguousarray(x_ref, dtype=float)
        if K.shape != (horizon, nu, nx) or x_ref.shape != (horizon, system.nq + system.nv):
            raise ValueError(f"K must be ({horizon}, {nu}, {nx}) and x_ref ({horizon}, {system.nq + system.nv}); "
                             f"got {K.shape} and {x_ref.shape}")
        full0 = np.array(np.broadcast_to(np.asarray(full0, dtype=float), (n, system.nstate)), order="C")
        self._ensure(n)
        full = np.empty((n, horizon + 1, system.nstate))
        u = np.empty((n, horizon, nu))
        sens = np.empty((n, horizon + 1, system.nsensordata))
        warned = np.zeros(n, dtype=bool)
        previous = numba.get_num_threads()
        numba.set_num_threads(max(1, min(system.nthread, n, numba.config.NUMBA_NUM_THREADS)))
        try:
            _kernel(np.uintp(system.model._address), self._addresses, self._sensors, self._warnings, _FULL,
                    system.substeps, system._qpos_at, system._qvel_at, system.nq, system.nv, system.has_quaternions,
                    full0, u_ff, K, x_ref, np.ascontiguousarray(low, dtype=float), np.ascontiguousarray(high, dtype=float),
                    full, u, sens, warned)
        finally:
            numba.set_num_threads(previous)
        return full, u, sens, warned
