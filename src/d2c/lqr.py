"""Backward Riccati recursions: time-varying LQR (paper Sec. IV-C) and the iLQR
backward pass with box control limits (below).

Problem: minimise sum_{t=0}^{T-1} (dx_t' Q_t dx_t + du_t' R_t du_t) + dx_T' Q_T dx_T
subject to dx_{t+1} = A_t dx_t + B_t du_t.

Convention: the optimal law is du_t = K_t dx_t, i.e. u_t = ubar_t + K_t (x_t - xbar_t),
so K_t is the *negative* of the textbook gain.
Shapes: A (T, nx, nx), B (T, nx, nu), K (T, nu, nx), P (T+1, nx, nx).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, types


def _per_step(M: np.ndarray, horizon: int, n: int, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim == 0:
        M = M * np.eye(n)
    if M.shape == (n, n):
        return np.broadcast_to(M, (horizon, n, n))
    if M.shape == (horizon, n, n):
        return M
    raise ValueError(f"{name} must be a scalar, ({n}, {n}) or ({horizon}, {n}, {n}); got {M.shape}")


def tvlqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon discrete-time LQR gains.

    Args:
        A: (T, nx, nx), B: (T, nx, nu) the LTV system.
        Q: state weight, scalar, (nx, nx) or (T, nx, nx).
        R: control weight, scalar, (nu, nu) or (T, nu, nu); positive definite.
        QT: (nx, nx) terminal weight (or a scalar).

    Returns:
        K (T, nu, nx) with du_t = K_t dx_t, and P (T+1, nx, nx) the cost-to-go
        matrices (P_T = QT).
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or B.ndim != 3 or A.shape[1] != A.shape[2] or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"A must be (T, nx, nx) and B (T, nx, nu); got {A.shape} and {B.shape}")
    horizon, nx, _ = A.shape
    nu = B.shape[2]
    Qs = _per_step(Q, horizon, nx, "Q")
    Rs = _per_step(R, horizon, nu, "R")
    QT = np.asarray(QT, dtype=float)
    QT = QT * np.eye(nx) if QT.ndim == 0 else QT
    if QT.shape != (nx, nx):
        raise ValueError(f"QT must be a scalar or ({nx}, {nx}); got {QT.shape}")
    K = np.empty((horizon, nu, nx))
    P = np.empty((horizon + 1, nx, nx))
    P[horizon] = QT
    for t in range(horizon - 1, -1, -1):
        At, Bt, Pn = A[t], B[t], P[t + 1]
        PB = Pn @ Bt
        S = Rs[t] + Bt.T @ PB
        try:
            K[t] = -np.linalg.solve(S, PB.T @ At)
        except np.linalg.LinAlgError:
            raise ValueError(f"R + B'PB is singular at t = {t}; R must be positive definite") from None
        Acl = At + Bt @ K[t]
        # Joseph form: stays symmetric positive semidefinite under rounding.
        Pt = Qs[t] + Acl.T @ Pn @ Acl + K[t].T @ Rs[t] @ K[t]
        P[t] = 0.5 * (Pt + Pt.T)
    return K, P


# ---------------------------------------------------------------------------
# iLQR backward pass with box control limits (Tassa, Mansard, Todorov 2014)
#
# Pure functions, arrays in and arrays out. Shapes: T steps, nx state-difference
# dimension, nu controls; A (T, nx, nx), B (T, nx, nu), cost derivatives
# lx (T+1, nx), lxx (T+1, nx, nx), lu (T, nu), luu (T, nu, nu), lux (T, nu, nx),
# index T of lx/lxx being the terminal cost. Outputs: feedforward k (T, nu),
# feedback K (T, nu, nx), with du_t = alpha k_t + K_t dx_t (the same sign
# convention as tvlqr).
#
# The recursion over t is sequential, so it runs in numba kernels (compiled on
# the first call, cached in __pycache__ next to this file). The blocks are
# nu x nu with nu a handful: a hand-written Cholesky beats a LAPACK call per
# step. numba does not check bounds, hence the shape checks in the wrappers.
# ---------------------------------------------------------------------------


@dataclass
class BoxQPResult:
    """Solution of min 0.5 x'Hx + g'x s.t. lower <= x <= upper.

    x: (n,) minimiser; free: (n,) bool, the components not held at a bound;
    chol: Cholesky factor of H restricted to the free set (None if none free);
    ok: False if H restricted to the free set is not positive definite.
    """

    x: np.ndarray
    free: np.ndarray
    chol: np.ndarray | None
    ok: bool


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
@njit(types.Tuple((types.boolean, types.int64, types.boolean))(_m, _v, _v, _v, _v,
      types.int64, types.float64, _bv, _m, _iv, _bv, _m), cache=True, nogil=True)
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
        if not have_previous or np.any(free != previous):
            if not _factor(H, free, idx, L):
                return False, nf, False
            previous[:] = free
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
        x[:] = cand
        value = cand_value
        if improvement < tol * (1.0 + abs(value)):
            # the free set and its factor at the final point
            nf = _free_set(H, g, lower, upper, x, grad, free)
            if nf > 0 and np.any(free != previous):
                if not _factor(H, free, idx, L):
                    return False, nf, False
            elif nf == 0:
                factored = False
            break
    return True, nf, factored


def _kernel_array(a: np.ndarray) -> np.ndarray:
    # One array type per argument: a read-only or strided array would make
    # numba compile (and cache) another specialisation of the kernel.
    return np.require(a, dtype=float, requirements=("C", "W"))


def box_qp(
    H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray, x0: np.ndarray | None = None,
    max_iterations: int = 100, tol: float = 1e-10,
) -> BoxQPResult:
    """Projected-Newton solver for a small box-constrained QP (Tassa et al. 2014, Alg. 3).

    Each iteration fixes the components at a bound whose gradient pushes
    outward (the clamped set), takes the Newton step on the others, and does an
    Armijo line search along the projection onto the box. Converges in a few
    iterations from a warm start; terminates after ``max_iterations`` at most.

    Args:
        H: (n, n) symmetric Hessian; g: (n,) gradient at 0.
        lower, upper: (n,) bounds with lower <= 0 <= upper not required.
        x0: warm start (clamped into the box); default 0 clamped.
        max_iterations: iteration cap; tol: stop when the free gradient norm
            or the relative improvement is below it.
    """
    H, g = _kernel_array(H), _kernel_array(g)
    n = g.shape[0] if g.ndim == 1 else -1
    if H.shape != (n, n):
        raise ValueError(f"g must be (n,) and H (n, n); got {g.shape} and {H.shape}")
    lower, upper = (_kernel_array(np.broadcast_to(np.asarray(b, dtype=float), (n,))) for b in (lower, upper))
    x = np.zeros(n) if x0 is None else np.array(np.broadcast_to(np.asarray(x0, dtype=float), (n,)))
    free, L = np.ones(n, dtype=bool), np.zeros((n, n))
    ok, nf, factored = _box_qp(H, g, lower, upper, x, int(max_iterations), float(tol), free, L,
                               np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.empty((3, n)))
    return BoxQPResult(x=x, free=free, chol=L[:nf, :nf].copy() if ok and factored else None, ok=bool(ok))


@dataclass
class BackwardPass:
    """Result of :func:`ilqr_backward`.

    k (T, nu), K (T, nu, nx): the step du_t = alpha k_t + K_t dx_t.
    expected: (2,) terms of the predicted cost change for a step alpha,
        dJ(alpha) = alpha expected[0] + alpha^2 expected[1] (negative: a decrease).
    failed_at: -1, or the step t where the regularised Q_uu was not positive
        definite (the caller raises the regularisation and retries).
    clamped: number of (t, control) pairs held at a limit.
    """

    k: np.ndarray
    K: np.ndarray
    expected: np.ndarray
    failed_at: int = -1
    clamped: int = 0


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


@njit(types.Tuple((types.int64, types.int64, types.float64, types.float64))(
      _a3, _a3, _m, _a3, _m, _a3, _a3, types.float64, types.boolean, _m, _m, _m, _m, _a3), cache=True, nogil=True)
def _backward(A: np.ndarray, B: np.ndarray, lx: np.ndarray, lxx: np.ndarray, lu: np.ndarray, luu: np.ndarray,
              lux: np.ndarray, mu: float, state: bool, du_low: np.ndarray, du_high: np.ndarray, k_warm: np.ndarray,
              k: np.ndarray, K: np.ndarray) -> tuple[int, int, float, float]:
    """Kernel of :func:`ilqr_backward`: fills k, K from t = T-1 down; returns (failed_at, clamped, *expected)."""
    T, nx, nu = B.shape
    Vxx, Vx = lxx[T].copy(), lx[T].copy()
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
        b[:] = Qu
        _chol_solve(L, nu, b)
        inside = True
        for i in range(nu):
            kt[i] = -b[i]
            inside = inside and du_low[t, i] <= kt[i] <= du_high[t, i]
        nf = nu
        if not inside:
            kt[:] = k_warm[t]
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
        k[t], K[t] = kt, Kt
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
    return -1, clamped, e1, 0.5 * e2


def _as(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} must be {shape}; got {a.shape}")
    return _kernel_array(a)


def ilqr_backward(
    A: np.ndarray, B: np.ndarray,
    lx: np.ndarray, lxx: np.ndarray, lu: np.ndarray, luu: np.ndarray, lux: np.ndarray | None,
    mu: float, du_low: np.ndarray, du_high: np.ndarray, k_warm: np.ndarray | None = None,
    regularization: str = "state",
) -> BackwardPass:
    """One iLQR backward pass with box limits on the control steps.

    The Q function of step t (Gauss-Newton: the dynamics' second derivatives are
    dropped) is built from the cost-to-go (Vx, Vxx) of t+1; Levenberg-Marquardt
    regularisation is on the *state* of the next step, Vxx + mu I, as in Tassa,
    Erez, Todorov 2012: it keeps the step close to the nominal in state space and
    is what the regularised Q_uu, Q_ux below use. The feedforward step solves
    the box-QP min_du 0.5 du'Quu du + Qu'du s.t. du_low_t <= du <= du_high_t
    (projected Newton, warm-started from k_warm); the feedback gains are those
    of the free controls (zero rows for controls held at a limit), so a
    feedback correction never pushes a clamped control through its limit. The
    value update uses the unregularised Q blocks (Tassa 2012, eq. 11).

    Args:
        A, B, lx, lxx, lu, luu, lux: see the section comment (lux None: zero).
        mu: regularisation, >= 0.
        du_low, du_high: (T, nu) limits of du_t (low - ubar_t, high - ubar_t).
        k_warm: (T, nu) warm start of the box-QPs (the previous k).
        regularization: ``state`` (Vxx + mu I, the default) or ``control``
            (Quu + mu I, the classic Levenberg-Marquardt form).

    Returns:
        BackwardPass (``failed_at`` >= 0 when mu was too small).
    """
    if regularization not in ("state", "control"):
        raise ValueError(f"regularization must be 'state' or 'control', got {regularization!r}")
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or B.ndim != 3 or A.shape[1] != A.shape[2] or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"A must be (T, nx, nx) and B (T, nx, nu); got {A.shape} and {B.shape}")
    horizon, nx, nu = B.shape
    A, B = _kernel_array(A), _kernel_array(B)
    lx, lxx = _as("lx", lx, (horizon + 1, nx)), _as("lxx", lxx, (horizon + 1, nx, nx))
    lu, luu = _as("lu", lu, (horizon, nu)), _as("luu", luu, (horizon, nu, nu))
    lux = np.zeros((horizon, nu, nx)) if lux is None else _as("lux", lux, (horizon, nu, nx))
    # the box-QP's default start, 0 clamped, is a zero warm start
    du_low, du_high, k_warm = (_kernel_array(np.broadcast_to(np.asarray(a, dtype=float), (horizon, nu)))
                               for a in (du_low, du_high, 0.0 if k_warm is None else k_warm))
    k, K = np.zeros((horizon, nu)), np.zeros((horizon, nu, nx))
    failed_at, clamped, e1, e2 = _backward(A, B, lx, lxx, lu, luu, lux, float(mu), regularization == "state",
                                           du_low, du_high, k_warm, k, K)
    return BackwardPass(k=k, K=K, expected=np.array([e1, e2]), failed_at=int(failed_at), clamped=int(clamped))
