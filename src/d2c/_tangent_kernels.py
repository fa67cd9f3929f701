"""The compiled kernels of :mod:`d2c.tangent` (numba, on MuJoCo's C API; imported only when they run)."""

from __future__ import annotations

import functools

import numba
from numba import types

from d2c import _jit, _mjcapi
from d2c._mjcapi import mj_differentiatePos, mj_integratePos

_mat, _int = types.float64[:, ::1], types.int64
# (model, x or x_ref, x_ref or dx, nq, nv, out): rows of 2-D C-contiguous arrays
SIGNATURE = types.void(types.uintp, _mat, _mat, _int, _int, _mat)


def kernel_sources(cache_key: str):
    """(diff, add) as plain Python functions closing over ``cache_key`` (the mujoco they call; see
    :func:`d2c.feedback_rollout.kernel_source` for why the key is a closure variable)."""

    def diff(model, x, x_ref, nq, nv, out):
        cache_key  # noqa: B018 (a closure variable for numba's cache key)
        for i in range(x.shape[0]):
            mj_differentiatePos(model, out[i].ctypes.data, 1.0, x_ref[i].ctypes.data, x[i].ctypes.data)
            for j in range(nv):
                out[i, nv + j] = x[i, nq + j] - x_ref[i, nq + j]

    def add(model, x_ref, dx, nq, nv, out):
        cache_key  # noqa: B018
        for i in range(x_ref.shape[0]):
            for j in range(nq):
                out[i, j] = x_ref[i, j]
            mj_integratePos(model, out[i].ctypes.data, dx[i].ctypes.data, 1.0)
            for j in range(nv):
                out[i, nq + j] = x_ref[i, nq + j] + dx[i, nv + j]

    return diff, add


@functools.cache
def compiled_kernels():
    """(diff, add) for the installed mujoco, compiled or loaded from numba's cache (its layout checked first)."""
    return tuple(numba.njit(SIGNATURE, cache=True, nogil=True)(f) for f in kernel_sources(_mjcapi.load().version))


def kernels_are_cached() -> bool:
    return all(_jit.is_cached(f, SIGNATURE) for f in kernel_sources(_mjcapi.cache_key()))
