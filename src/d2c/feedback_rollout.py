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
trajectories spread over numba's threads (``parallel=True``: its compile costs about 2.7 s
more than a serial kernel's, once, but numba's pool hands out small batches faster than Python
threads do: a serial kernel on a pool of Python threads made the swimmers' two-candidate line
searches 15-40 % and cart-pole's 30-90 % slower). Each trajectory is one continuous
simulation, as in ``mujoco.rollout`` (warmstart carried from step to step), so
with K = 0 the result is bit-identical to :meth:`MujocoSystem.rollout_full`.

The kernel is compiled on the first call that runs compiled and cached on disk
by numba (about 3 s, once per installation and mujoco version; later processes
load it). Until the cache holds it, small problems run :func:`interpreted_kernel`,
the same steps on MuJoCo's bindings (bit-identical; :mod:`d2c._jit` decides).
What it needs of MuJoCo's C API (the functions, the raw addresses, the layout
of the memory it reads) comes from :mod:`d2c._mjcapi`, which checks it against
the installed mujoco first.
"""

from __future__ import annotations

import functools

import mujoco
import numba
import numpy as np
from numba import types

from d2c import _jit, _mjcapi, _numba_threads
from d2c._mjcapi import memcpy, mj_differentiatePos, mj_getState, mj_resetData, mj_setState, mju_copy
from d2c._mjguard import MESSAGE_BYTES, mj_step_guarded

_vec, _mat, _arr3 = types.float64[::1], types.float64[:, ::1], types.float64[:, :, ::1]
_int = types.int64
# An explicit signature: compiled (or loaded from the cache) when the kernel is
# made, on the first FeedbackRollout, not inside its first timed call.
_SIGNATURE = types.void(
    types.uintp, types.uintp[::1], types.uintp[::1], types.uintp[::1], _int, _int, _int, _int, _int, _int, _int,
    _int, types.boolean, _mat, _arr3, types.float64[:, :, :, ::1], _arr3, types.int64[::1], _vec, _vec, _arr3, _arr3,
    _arr3, types.boolean[::1], types.uint8[:, ::1], types.int64[::1],
)


@functools.cache
def compiled_kernel():
    """The kernel for the installed mujoco (its layout checked first, see :mod:`d2c._mjcapi`)."""
    return compile_kernel(_mjcapi.load().version)


def kernel_is_cached() -> bool:
    """Whether numba's on-disk cache holds the kernel for the installed mujoco (see :mod:`d2c._jit`)."""
    return _jit.is_cached(kernel_source(_mjcapi.cache_key()), _SIGNATURE)


_jit.register(__name__, kernel_is_cached, compiled_kernel)


def compile_kernel(cache_key: str):
    """The closed-loop kernel, compiled, or loaded from numba's on-disk cache if
    one was compiled from this source under the same ``cache_key``."""
    _numba_threads.launch()  # before numba's parallel machinery loads the OpenMP runtime
    return numba.njit(_SIGNATURE, cache=True, nogil=True, parallel=True)(kernel_source(cache_key))


def kernel_source(cache_key: str):
    """The kernel as a plain Python function (a closure over ``cache_key``), before numba compiles it."""
    # numba keys a cached kernel on its source file (timestamp), bytecode and
    # signature, and on the values of the closure variables it references; not
    # on the mujoco it was compiled against. The kernel references cache_key
    # (the mujoco version), so a kernel compiled for another mujoco is never
    # loaded: it is recompiled, next to the old one in the same cache index
    # (switching back loads that one again). A closure rather than a generated
    # module per version keeps the source here, where numba's staleness check
    # sees edits. The mujoco constants (state specs, the warning array's size)
    # are arguments, so the cached code holds no value of the mujoco it was
    # compiled with beyond the C functions' signatures, which the key covers.
    # (The kernel is this function's body, hence its length.)
    def kernel(model, datas, sensors, warnings, full_spec, ctrl_spec, warning_bytes, substeps, qpos_at, qvel_at,
               nq, nv, quaternions, full0, u_ff, K, x_ref, group, low, high, full_out, u_out, sens_out, warned,
               messages, failed_at):
        cache_key  # noqa: B018 (a closure variable for numba's cache key, see above)
        n, horizon, nu = u_ff.shape
        for p in numba.prange(n):
            i = np.int64(p)
            g = group[i]  # whose gains and reference trajectory i follows
            d = datas[i]
            nsens = sens_out.shape[2]
            dx = np.empty(2 * nv)  # per trajectory: rows of one shared array would share cache lines
            counters = np.zeros(warning_bytes // 4, dtype=np.int32)
            stopped = False
            mj_resetData(model, d)  # zero warmstart and warning counters: no memory of an earlier call
            mj_setState(model, d, full0[i].ctypes.data, full_spec)
            for j in range(full0.shape[1]):  # loops, not slice copies: see _copy_vec in _lqr_kernels
                full_out[i, 0, j] = full0[i, j]
            for t in range(horizon + 1):
                row = full_out[i, t]
                if t < horizon:
                    if quaternions:
                        mj_differentiatePos(model, dx.ctypes.data, 1.0, x_ref[g, t].ctypes.data,
                                            row[qpos_at:].ctypes.data)
                    else:
                        for j in range(nq):
                            dx[j] = row[qpos_at + j] - x_ref[g, t, j]
                    for j in range(nv):
                        dx[nv + j] = row[qvel_at + j] - x_ref[g, t, nq + j]
                    for a in range(nu):
                        v = u_ff[i, t, a]
                        for j in range(2 * nv):
                            v += K[g, t, a, j] * dx[j]
                        u_out[i, t, a] = min(max(v, low[a]), high[a])
                    mj_setState(model, d, u_out[i, t].ctypes.data, ctrl_spec)
                if stopped:
                    # As mujoco.rollout: a simulation that raised a MuJoCo warning
                    # (instability, arena full, ...) stops; its last records repeat.
                    for j in range(nsens):  # t >= 1: set after a step
                        sens_out[i, t, j] = sens_out[i, t - 1, j]
                    if t < horizon:
                        for j in range(row.shape[0]):
                            full_out[i, t + 1, j] = row[j]
                    continue
                # (at t = T, u_{T-1} held: the extra physics step that yields the
                # sensors at x_T, as rollout_full takes.) A MuJoCo error ends the
                # trajectory at once: d is mid-step, not to be read or stepped
                # again (the next call resets it); the caller raises.
                if mj_step_guarded(model, d, 1, messages[i].ctypes.data):
                    failed_at[i] = t
                    break
                # mj_step evaluates the sensors before integrating: these are at x_t.
                if nsens:
                    mju_copy(sens_out[i, t].ctypes.data, sensors[i], nsens)
                if t == horizon:
                    break
                if substeps > 1 and mj_step_guarded(model, d, substeps - 1, messages[i].ctypes.data):
                    failed_at[i] = t
                    break
                mj_getState(model, d, full_out[i, t + 1].ctypes.data, full_spec)
                memcpy(counters.ctypes.data, warnings[i], warning_bytes)
                for c in counters:
                    if c != 0:
                        stopped = True
            warned[i] = stopped
    return kernel


def interpreted_kernel(model, datas, substeps, qpos_at, qvel_at, nq, nv, quaternions, full0, u_ff, K, x_ref, group,
                       low, high, full_out, u_out, sens_out, warned, messages, failed_at) -> None:
    """The kernel of :func:`kernel_source` step for step on MuJoCo's Python bindings (the same C calls and
    arithmetic in the same order, so bit-identical results), for small problems while the compiled kernel is
    not in numba's cache (see :mod:`d2c._jit`). Fills the same outputs, MuJoCo's error message too (NUL-ended
    bytes in ``messages``, as the kernel's guard writes it)."""
    full_spec, ctrl_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS, mujoco.mjtState.mjSTATE_CTRL
    n, horizon, nu = u_ff.shape
    nsens = sens_out.shape[2]
    dx = np.empty(2 * nv)
    dq = dx[:nv]
    for i in range(n):
        g, d = int(group[i]), datas[i]
        stopped = False
        mujoco.mj_resetData(model, d)
        mujoco.mj_setState(model, d, full0[i], full_spec)
        full_out[i, 0] = full0[i]
        for t in range(horizon + 1):
            row = full_out[i, t]
            if t < horizon:
                if quaternions:
                    mujoco.mj_differentiatePos(model, dq, 1.0, x_ref[g, t, :nq], row[qpos_at:qpos_at + nq])
                else:
                    np.subtract(row[qpos_at:qpos_at + nq], x_ref[g, t, :nq], out=dx[:nq])
                np.subtract(row[qvel_at:qvel_at + nv], x_ref[g, t, nq:nq + nv], out=dx[nv:])
                d_list = dx.tolist()
                for a in range(nu):
                    v = float(u_ff[i, t, a])
                    for kj, dj in zip(K[g, t, a].tolist(), d_list):  # summed in the kernel's order
                        v += kj * dj
                    u_out[i, t, a] = min(max(v, low[a]), high[a])
                mujoco.mj_setState(model, d, u_out[i, t], ctrl_spec)
            if stopped:
                sens_out[i, t] = sens_out[i, t - 1]
                if t < horizon:
                    full_out[i, t + 1] = row
                continue
            try:
                mujoco.mj_step(model, d)
                if nsens:
                    sens_out[i, t] = d.sensordata
                if t == horizon:
                    break
                if substeps > 1:
                    mujoco.mj_step(model, d, substeps - 1)
            except mujoco.FatalError as exc:
                failed_at[i] = t
                text = str(exc).encode()[: messages.shape[1] - 1]
                messages[i, :len(text)] = np.frombuffer(text, dtype=np.uint8)
                break
            mujoco.mj_getState(model, d, full_out[i, t + 1], full_spec)
            stopped = bool(d.warning.number.any() or d.warning.lastinfo.any())
        warned[i] = stopped


class FeedbackRollout:
    """Reusable closed-loop rollouts on one model (plain values of a :class:`d2c.system.MujocoSystem`).

    Args:
        model: the model; substeps: physics steps per control step; nthread:
            threads at most; nq, nv: its sizes; nstate: size of a full physics
            state; qpos_at, qvel_at: offsets of qpos and qvel in one;
            has_quaternions: whether state differences need mj_differentiatePos.

    Holds one MjData per trajectory of the largest batch seen so far. The
    kernel is compiled (or loaded from the cache) on the first call that runs
    it compiled (see :mod:`d2c._jit`).
    """

    def __init__(self, model: mujoco.MjModel, substeps: int, nthread: int, nq: int, nv: int, nstate: int,
                 qpos_at: int, qvel_at: int, has_quaternions: bool) -> None:
        self._api: _mjcapi.CApi | None = None
        self._kernel = None  # compiled on the first call that runs compiled (d2c._jit decides)
        self.model = model
        self.substeps, self.nthread = int(substeps), int(nthread)
        self.nq, self.nv, self.nu, self.nstate = int(nq), int(nv), int(model.nu), int(nstate)
        self.qpos_at, self.qvel_at, self.has_quaternions = int(qpos_at), int(qvel_at), bool(has_quaternions)
        self._datas: list[mujoco.MjData] = []
        self._addresses = self._sensors = self._warnings = np.empty(0, dtype=np.uintp)

    def _ensure(self, n: int) -> None:
        if len(self._datas) >= n:
            return
        self._datas += [mujoco.MjData(self.model) for _ in range(n - len(self._datas))]
        self._addresses, self._sensors, self._warnings = _mjcapi.data_addresses(self._datas)

    def __call__(
        self, full0: np.ndarray, u_ff: np.ndarray, K: np.ndarray | None, x_ref: np.ndarray,
        low: np.ndarray, high: np.ndarray, group: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Run the law of the module docstring.

        Args:
            full0: (n, nstate) or (nstate,) initial full physics states.
            u_ff: (n, T, nu) feedforward controls (before clipping).
            K: (T, nu, 2 nv) gains, or None (open loop, still clipped).
            x_ref: (T, nq+nv) states the feedback is relative to.
            low, high: (nu,) control limits.
            group: (n,) indices into a stack of laws: then K is (G, T, nu, 2 nv)
                and x_ref (G, T, nq+nv), and trajectory i follows law group[i]
                (several optimiser states' line searches in one call).

        Returns:
            full (n, T+1, nstate), the controls applied u (n, T, nu), the
            sensors at every x_t (n, T+1, nsensordata), (n,) True where
            MuJoCo raised a warning (that trajectory stopped there, as in
            ``mujoco.rollout``), and None or, if MuJoCo raised an *error* in a
            trajectory, (control step, MuJoCo's message) of the first such one
            (the arrays are then partly unset: the caller raises).
        """
        u_ff = np.ascontiguousarray(u_ff, dtype=float)
        n, horizon, nu = u_ff.shape
        if nu != self.nu:
            raise ValueError(f"u_ff must have shape (n, T, {self.nu}), got {u_ff.shape}")
        nq, nv, nx = self.nq, self.nv, 2 * self.nv
        if group is None:
            K = None if K is None else np.asarray(K, dtype=float)[None]
            x_ref, group = np.asarray(x_ref, dtype=float)[None], np.zeros(n, dtype=np.int64)
        group = np.ascontiguousarray(group, dtype=np.int64)
        x_ref = np.ascontiguousarray(x_ref, dtype=float)
        laws = x_ref.shape[0]
        K = np.zeros((laws, horizon, nu, nx)) if K is None else np.ascontiguousarray(K, dtype=float)
        if K.shape != (laws, horizon, nu, nx) or x_ref.shape != (laws, horizon, nq + nv):
            raise ValueError(f"K must be ({horizon}, {nu}, {nx}) and x_ref ({horizon}, {nq + nv}) (or stacks of "
                             f"them with group); got {K.shape} and {x_ref.shape}")
        if group.shape != (n,) or (n and (group.min() < 0 or group.max() >= laws)):
            raise ValueError(f"group must be ({n},) indices below {laws}")
        full0 = np.array(np.broadcast_to(np.asarray(full0, dtype=float), (n, self.nstate)), order="C")
        self._ensure(n)
        full = np.empty((n, horizon + 1, self.nstate))
        u = np.empty((n, horizon, nu))
        sens = np.empty((n, horizon + 1, self.model.nsensordata))
        warned = np.zeros(n, dtype=bool)
        messages = np.zeros((n, MESSAGE_BYTES), dtype=np.uint8)
        failed_at = np.full(n, -1, dtype=np.int64)
        low, high = np.ascontiguousarray(low, dtype=float), np.ascontiguousarray(high, dtype=float)
        if _jit.use_compiled(_jit.problem_size(horizon, nx, nu)):
            if self._kernel is None:
                self._api, self._kernel = _mjcapi.load(), compiled_kernel()
            api = self._api
            previous = numba.get_num_threads()
            numba.set_num_threads(max(1, min(self.nthread, n, numba.config.NUMBA_NUM_THREADS)))
            try:
                self._kernel(_mjcapi.address(self.model), self._addresses, self._sensors, self._warnings, api.full,
                             api.ctrl, api.warning_bytes, self.substeps, self.qpos_at, self.qvel_at, nq, nv,
                             self.has_quaternions, full0, u_ff, K, x_ref, group, low, high, full, u, sens, warned,
                             messages, failed_at)
            finally:
                numba.set_num_threads(previous)
        else:
            interpreted_kernel(self.model, self._datas, self.substeps, self.qpos_at, self.qvel_at, nq, nv,
                               self.has_quaternions, full0, u_ff, K, x_ref, group, low, high, full, u, sens, warned,
                               messages, failed_at)
        failed = np.flatnonzero(failed_at >= 0)
        error = None
        if failed.size:
            i = int(failed[0])
            error = (int(failed_at[i]), bytes(messages[i]).split(b"\0", 1)[0].decode(errors="replace"))
        return full, u, sens, warned, error
