"""Compiled kernels of the Riccati recursion and its box-QP (see :mod:`d2c.lqr`).

Pure array code: arrays in, arrays filled in place, no Python objects. The
recursion over t is sequential and its blocks are nu x nu with nu a handful,
so a hand-written Cholesky beats a LAPACK call per step. numba does not check
bounds: the wrappers in :mod:`d2c.lqr` check every shape first.

All kernels live in this one file on purpose: numba's on-disk cache
(``cache=True``, in ``__pycache__``) is invalidated by a change of the file
that holds a kernel, not of the files of the kernels it calls and inlines, so
a kernel split over two files could run a stale copy of its callee.
"""

from __future__ import annotations

import numpy as np
from numba import types

from d2c._jit import decorator_for

# numba.njit here; the identity in this file's interpreted twin (d2c._jit: same code, run by Python
# while the compiled kernels are not in the cache yet).
njit = decorator_for(__name__)

# Explicit loops instead of slice assignment (``a[:] = b``) and array comparisons: numba
# compiles a broadcast check with its error-message formatting for each of those, which
# took two thirds of the first import (about 4 s of 13) for a copy of a few numbers.
@njit(cache=True, nogil=True)
def _copy_vec(src: np.ndarray, dst: np.ndarray) -> None:
    for i in range(src.shape[0]):
        dst[i] = src[i]


@njit(cache=True, nogil=True)
def _copy_mat(src: np.ndarray, dst: np.ndarray) -> None:
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@njit(cache=True, nogil=True)
def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return True
    return False


@njit(cache=True, nogil=True)
def _factor(H: np.ndarray, free: np.ndarray, idx: np.ndarray, L: np.ndarray) -> bool:
    """Lower Cholesky factor of H[free, free] into L[:nf, :nf] (idx: the free indices); False if not PD."""
    nf = 0
    for i in range(free.shape[0]):
        if free[i]:
            idx[nf] = i
            nf += 1
    for j in range(nf):
        d = H[idx[j], idx[j]]
        for c in range(j):
            d -= L[j, c] * L[j, c]
        if not d > 0.0:  # as LAPACK's potrf: a NaN pivot fails too
            return False
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, nf):
            s = H[idx[i], idx[j]]
            for c in range(j):
                s -= L[i, c] * L[j, c]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True, nogil=True)
def _chol_solve(L: np.ndarray, n: int, b: np.ndarray) -> None:
    """b[:n] <- (L L')^-1 b[:n], L from :func:`_factor`."""
    for i in range(n):
        s = b[i]
        for c in range(i):
            s -= L[i, c] * b[c]
        b[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for c in range(i + 1, n):
            s -= L[c, i] * b[c]
        b[i] = s / L[i, i]


@njit(cache=True, nogil=True)
def _qp_value(H: np.ndarray, g: np.ndarray, x: np.ndarray) -> float:
    n = g.shape[0]
    lin, quad = 0.0, 0.0
    for i in range(n):
        lin += x[i] * g[i]
        s = 0.0
        for j in range(n):
            s += H[i, j] * x[j]
        quad += x[i] * s
    return lin + 0.5 * quad


@njit(cache=True, nogil=True)
def _free_set(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray,
              grad: np.ndarray, free: np.ndarray) -> int:
    """grad <- g + H x; free <- not held at a bound by an outward gradient; returns the free count."""
    n, nf = g.shape[0], 0
    for i in range(n):
        s = g[i]
        for j in range(n):
            s += H[i, j] * x[j]
        grad[i] = s
        free[i] = not ((x[i] <= lower[i] and s > 0.0) or (x[i] >= upper[i] and s < 0.0))
        nf += free[i]
    return nf


_v, _m, _a3 = types.float64[::1], types.float64[:, ::1], types.float64[:, :, ::1]
_bv, _iv = types.boolean[::1], types.int64[::1]


# Explicit signatures for the kernels Python calls: compiled (or loaded from
# numba's cache) when this module is imported, not inside the first timed call.
BOX_QP_SIGNATURE = types.Tuple((types.boolean, types.int64, types.boolean))(_m, _v, _v, _v, _v, types.int64,
                                                                            types.float64, _bv, _m, _iv, _bv, _m)


@njit(BOX_QP_SIGNATURE, cache=True, nogil=True)
def _box_qp(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray,
            max_iterations: int, tol: float, free: np.ndarray, L: np.ndarray, idx: np.ndarray,
            previous: np.ndarray, work: np.ndarray) -> tuple[bool, int, bool]:
    """Kernel of :func:`box_qp`: the minimiser into x (which holds the warm start), the free set into free
    and, if factored, the factor of H[idx[:nf], idx[:nf]] into L[:nf, :nf]. Buffers: previous (n,) bool,
    work (3, n). Returns (ok, nf, factored)."""
    n = g.shape[0]
    grad, search, cand = work[0], work[1], work[2]
    for i in range(n):
        x[i] = min(max(x[i], lower[i]), upper[i])
        free[i] = True
    value = _qp_value(H, g, x)
    nf, factored, have_previous = n, False, False
    for _ in range(max_iterations):
        nf = _free_set(H, g, lower, upper, x, grad, free)
        if nf == 0:
            factored = False
            break
        if not have_previous or _differs(free, previous):
            if not _factor(H, free, idx, L):
                return False, nf, False
            _copy_vec(free, previous)
            have_previous, factored = True, True
        norm2 = 0.0
        for i in range(n):
            if free[i]:
                norm2 += grad[i] * grad[i]
        if np.sqrt(norm2) < tol:
            break
        # Newton step on the free set, with the clamped components held.
        for a in range(nf):
            s = g[idx[a]]
            for j in range(n):
                if not free[j]:
                    s += H[idx[a], j] * x[j]
            cand[a] = -s
        _chol_solve(L, nf, cand)
        search[:] = 0.0
        for a in range(nf):
            search[idx[a]] = cand[a] - x[idx[a]]
        slope = 0.0
        for i in range(n):
            slope += search[i] * grad[i]
        if slope >= 0.0:  # no descent left (rounding level)
            break
        step = 1.0
        while True:
            for i in range(n):
                cand[i] = min(max(x[i] + step * search[i], lower[i]), upper[i])
            cand_value = _qp_value(H, g, cand)
            if cand_value - value <= 0.1 * step * slope or step < 1e-12:
                break
            step *= 0.6
        if step < 1e-12:
            break
        improvement = value - cand_value
        _copy_vec(cand, x)
        value = cand_value
        if improvement < tol * (1.0 + abs(value)):
            # the free set and its factor at the final point
            nf = _free_set(H, g, lower, upper, x, grad, free)
            if nf > 0 and _differs(free, previous):
                if not _factor(H, free, idx, L):
                    return False, nf, False
            elif nf == 0:
                factored = False
            break
    return True, nf, factored



@njit(cache=True, nogil=True)
def _mul(X: np.ndarray, Y: np.ndarray, out: np.ndarray) -> None:
    """out = X Y."""
    for i in range(X.shape[0]):
        for j in range(Y.shape[1]):
            s = 0.0
            for c in range(X.shape[1]):
                s += X[i, c] * Y[c, j]
            out[i, j] = s


@njit(cache=True, nogil=True)
def _add_tmul(C: np.ndarray, X: np.ndarray, Y: np.ndarray, out: np.ndarray) -> None:
    """out = C + X' Y."""
    for i in range(X.shape[1]):
        for j in range(Y.shape[1]):
            s = C[i, j]
            for c in range(X.shape[0]):
                s += X[c, i] * Y[c, j]
            out[i, j] = s


@njit(cache=True, nogil=True)
def _add_tmul_vec(c: np.ndarray, X: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """out = c + X' v."""
    for i in range(X.shape[1]):
        s = c[i]
        for r in range(X.shape[0]):
            s += X[r, i] * v[r]
        out[i] = s


# One compiled loop over t, longer than d2c's other functions on purpose: the Q blocks and the
# box-QP are helper kernels already; what is left is the value update, kept inline so the loop
# over t stays one function without array round trips per step.
BACKWARD_SIGNATURE = types.Tuple((types.int64, types.int64, types.float64, types.float64))(
    _a3, _a3, _m, _a3, _m, _a3, _a3, types.float64, types.boolean, _m, _m, _m, _m, _a3, _a3)


@njit(BACKWARD_SIGNATURE, cache=True, nogil=True)
def _backward(A: np.ndarray, B: np.ndarray, lx: np.ndarray, lxx: np.ndarray, lu: np.ndarray, luu: np.ndarray,
              lux: np.ndarray, mu: float, state: bool, du_low: np.ndarray, du_high: np.ndarray, k_warm: np.ndarray,
              k: np.ndarray, K: np.ndarray, P: np.ndarray) -> tuple[int, int, float, float]:
    """Kernel of :func:`d2c.lqr.riccati`: fills k, K (and P, the Hessians of the cost-to-go, when P has T+1
    rows; otherwise P is (0, nx, nx) and untouched) from t = T-1 down; returns (failed_at, clamped, *expected)."""
    T, nx, nu = B.shape
    Vxx, Vx = np.empty((nx, nx)), np.empty(nx)
    _copy_mat(lxx[T], Vxx)
    _copy_vec(lx[T], Vx)
    keep = P.shape[0] == T + 1
    if keep:
        _copy_mat(Vxx, P[T])
    VA, VB = np.empty((nx, nx)), np.empty((nx, nu))
    Qxx, Qx = np.empty((nx, nx)), np.empty(nx)
    Qux, Qu, Quu = np.empty((nu, nx)), np.empty(nu), np.empty((nu, nu))
    Hreg, Greg = np.empty((nu, nu)), np.empty((nu, nx))  # regularised Quu, Qux
    L, b, kt, Kt = np.zeros((nu, nu)), np.empty(nu), np.empty(nu), np.empty((nu, nx))
    W, w, Vn = np.empty((nu, nx)), np.empty(nu), np.empty((nx, nx))
    free, previous, idx = np.ones(nu, dtype=np.bool_), np.zeros(nu, dtype=np.bool_), np.empty(nu, dtype=np.int64)
    work = np.empty((3, nu))
    BA, BB, zero_ux, zero_uu = np.empty((nu, nx)), np.empty((nu, nu)), np.zeros((nu, nx)), np.zeros((nu, nu))
    clamped, e1, e2 = 0, 0.0, 0.0
    qp_iterations = np.int64(100)  # box_qp's default; a literal 100 would compile a second _box_qp
    for t in range(T - 1, -1, -1):
        At, Bt = A[t], B[t]
        # Q = L_t + F_t' V F_t (Gauss-Newton), block by block
        _mul(Vxx, At, VA)
        _mul(Vxx, Bt, VB)
        _add_tmul_vec(lx[t], At, Vx, Qx)
        _add_tmul(lxx[t], At, VA, Qxx)
        _add_tmul_vec(lu[t], Bt, Vx, Qu)
        _add_tmul(lux[t], Bt, VA, Qux)
        _add_tmul(luu[t], Bt, VB, Quu)
        if state:  # mu on Vxx: mu B'A on Qux and mu B'B on Quu
            _add_tmul(zero_ux, Bt, At, BA)
            _add_tmul(zero_uu, Bt, Bt, BB)
            for i in range(nu):
                for j in range(nx):
                    Greg[i, j] = Qux[i, j] + mu * BA[i, j]
                for j in range(nu):
                    Hreg[i, j] = Quu[i, j] + mu * BB[i, j]
        else:  # mu on Quu
            for i in range(nu):
                for j in range(nx):
                    Greg[i, j] = Qux[i, j]
                for j in range(nu):
                    Hreg[i, j] = Quu[i, j] + (mu if i == j else 0.0)
        # Fast path: the unconstrained step, kept if k stays inside the box
        # (the factorisation is also the positive-definiteness test).
        free[:] = True
        if not _factor(Hreg, free, idx, L):
            return t, clamped, 0.0, 0.0
        _copy_vec(Qu, b)
        _chol_solve(L, nu, b)
        inside = True
        for i in range(nu):
            kt[i] = -b[i]
            inside = inside and du_low[t, i] <= kt[i] <= du_high[t, i]
        nf = nu
        if not inside:
            _copy_vec(k_warm[t], kt)
            ok, nf, factored = _box_qp(Hreg, Qu, du_low[t], du_high[t], kt, qp_iterations, 1e-10,
                                       free, L, idx, previous, work)
            if not ok:
                return t, clamped, 0.0, 0.0
            clamped += nu - nf
            if not factored:
                nf = 0
        # Feedback of the free controls only: a correction must not push a
        # clamped control through its limit.
        Kt[:] = 0.0
        for j in range(nx):
            for a in range(nf):
                b[a] = Greg[idx[a], j]
            _chol_solve(L, nf, b)
            for a in range(nf):
                Kt[idx[a], j] = -b[a]
        _copy_vec(kt, k[t])
        _copy_mat(Kt, K[t])
        # Value update with the unregularised blocks (Tassa 2012, eq. 11):
        # V = [I; K k]' Q [I; K k], then symmetrised, as rounding would
        # otherwise break the symmetry over T steps.
        for a in range(nu):
            s = 0.0
            for c in range(nu):
                s += Quu[a, c] * kt[c]
            w[a] = Qu[a] + s
            e1 += kt[a] * Qu[a]
            e2 += kt[a] * s
            for j in range(nx):
                s = Qux[a, j]
                for c in range(nu):
                    s += Quu[a, c] * Kt[c, j]
                W[a, j] = s
        for i in range(nx):
            s = Qx[i]
            for a in range(nu):
                s += Kt[a, i] * w[a] + Qux[a, i] * kt[a]
            Vx[i] = s
            for j in range(nx):
                s = Qxx[i, j]
                for a in range(nu):
                    s += Kt[a, i] * W[a, j] + Qux[a, i] * Kt[a, j]
                Vn[i, j] = s
        for i in range(nx):
            for j in range(i + 1):
                Vxx[i, j] = Vxx[j, i] = 0.5 * (Vn[i, j] + Vn[j, i])
        if keep:
            _copy_mat(Vxx, P[t])
    return -1, clamped, e1, 0.5 * e2

