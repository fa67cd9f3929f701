"""Tangent-space arithmetic of many states at once, compiled, for models with quaternions.

Notation of :mod:`d2c.system`: a state x = (qpos, qvel) has nq + nv numbers, a
difference dx = x (-) x_ref has 2 nv (free and ball joints: 4 quaternion
numbers, 3 tangent ones). MuJoCo's ``mj_differentiatePos`` / ``mj_integratePos``
do the position part one state at a time; called from Python that is about 1 us
a state, and an identification of the fish (32 x 600 states differenced, 31 x
600 perturbed) spent 40 ms an iteration, 12 % of its training, in these loops.
The kernels (:mod:`d2c._tangent_kernels`) call the same C functions from a
numba loop: the same arithmetic in the same order, so the results are
bit-identical to the loops (tested). Until numba's cache holds them, small
batches run the loops (:mod:`d2c._jit`).

Models without quaternions never come here: their differences are plain
subtractions (:meth:`d2c.system.MujocoSystem.diff`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from d2c import _jit


def _cached() -> bool:
    from d2c import _tangent_kernels

    return _tangent_kernels.kernels_are_cached()


def _kernels():
    from d2c import _tangent_kernels

    return _tangent_kernels.compiled_kernels()


def _address(model: mujoco.MjModel) -> np.uintp:
    from d2c._mjcapi import address  # loaded with the kernels

    return address(model)


# numba is imported only when a kernel is probed, loaded or run (importing d2c.system stays light)
_jit.register(__name__, _cached, _kernels)


def _rows(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` broadcast to ``shape`` as C-contiguous rows (the kernels' signature takes writable arrays)."""
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    a = np.ascontiguousarray(a)
    return (a if a.flags.writeable else a.copy()).reshape(-1, shape[-1])


def diff(model: mujoco.MjModel, x: np.ndarray, x_ref: np.ndarray, size: int) -> np.ndarray:
    """x (-) x_ref, (..., 2 nv), for states x (..., nq+nv) and x_ref broadcastable to them.

    ``size`` is what :func:`d2c._jit.use_compiled` decides on (the batch's share of a problem size).
    """
    x = np.asarray(x, dtype=float)
    nq, nv = model.nq, model.nv
    rows, ref = _rows(x, x.shape), _rows(x_ref, x.shape)
    out = np.empty((rows.shape[0], 2 * nv))
    if _jit.use_compiled(size):
        _kernels()[0](_address(model), rows, ref, nq, nv, out)
    else:
        for i in range(rows.shape[0]):
            mujoco.mj_differentiatePos(model, out[i, :nv], 1.0, ref[i, :nq], rows[i, :nq])
        out[:, nv:] = rows[:, nq:] - ref[:, nq:]
    return out.reshape(x.shape[:-1] + (2 * nv,))


def add(model: mujoco.MjModel, x_ref: np.ndarray, dx: np.ndarray, size: int) -> np.ndarray:
    """x_ref (+) dx, (..., nq+nv) (quaternions stay unit), for differences dx (..., 2 nv) and x_ref
    broadcastable to them; ``size`` as in :func:`diff`."""
    dx = np.asarray(dx, dtype=float)
    nq, nv = model.nq, model.nv
    shape = dx.shape[:-1] + (nq + nv,)
    rows, ref = _rows(dx, dx.shape), _rows(x_ref, shape)
    out = np.empty((rows.shape[0], nq + nv))
    if _jit.use_compiled(size):
        _kernels()[1](_address(model), ref, rows, nq, nv, out)
    else:
        out[:, :nq] = ref[:, :nq]
        for i in range(rows.shape[0]):
            mujoco.mj_integratePos(model, out[i, :nq], rows[i, :nv], 1.0)
        out[:, nq:] = ref[:, nq:] + rows[:, nv:]
    return out.reshape(shape)
