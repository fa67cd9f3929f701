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
from scipy.linalg.lapack import dposv as _posv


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
    n = g.shape[0]
    x = np.clip(np.zeros(n) if x0 is None else x0, lower, upper)
    value = x @ g + 0.5 * x @ H @ x
    free = np.ones(n, dtype=bool)
    chol = None
    ok = True
    previous_free = None
    for _ in range(max_iterations):
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        if not free.any():
            chol = None
            break
        if previous_free is None or np.any(free != previous_free):
            try:
                chol = np.linalg.cholesky(H[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                return BoxQPResult(x=x, free=free, chol=None, ok=False)
            previous_free = free
        if np.linalg.norm(grad[free]) < tol:
            break
        # Newton step on the free set, with the clamped components held.
        grad_held = g[free] + H[np.ix_(free, clamped)] @ x[clamped]
        search = np.zeros(n)
        y = np.linalg.solve(chol, -grad_held)
        search[free] = np.linalg.solve(chol.T, y) - x[free]
        slope = search @ grad
        if slope >= 0:  # no descent left (rounding level)
            break
        step = 1.0
        while True:
            candidate = np.clip(x + step * search, lower, upper)
            cand_value = candidate @ g + 0.5 * candidate @ H @ candidate
            if cand_value - value <= 0.1 * step * slope or step < 1e-12:
                break
            step *= 0.6
        if step < 1e-12:
            break
        improvement = value - cand_value
        x, value = candidate, cand_value
        if improvement < tol * (1.0 + abs(value)):
            # recompute the free set and its factor at the final point
            grad = g + H @ x
            clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
            free = ~clamped
            if free.any() and np.any(free != previous_free):
                try:
                    chol = np.linalg.cholesky(H[np.ix_(free, free)])
                except np.linalg.LinAlgError:
                    return BoxQPResult(x=x, free=free, chol=None, ok=False)
            elif not free.any():
                chol = None
            break
    return BoxQPResult(x=x, free=free, chol=chol, ok=ok)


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
    horizon, nx, _ = A.shape
    nu = B.shape[2]
    # Augmented coordinates z = [dx; 1; du]: the gradients become the last
    # column of the augmented Hessians, so the whole step t is a handful of
    # small matrix products (the loop over t is sequential and runs in Python,
    # so the number of numpy calls per step is what costs time).
    # The quadratic model of step t is 0.5 z' Q z with Q = L_t + F_t' V F_t.
    na = nx + 1  # augmented state [dx; 1]
    m = na + nu
    F = np.zeros((horizon, na, m))
    F[:, :nx, :nx] = A
    F[:, :nx, na:] = B
    F[:, nx, nx] = 1.0
    L = np.zeros((horizon, m, m))
    L[:, :nx, :nx] = lxx[:horizon]
    L[:, na:, na:] = luu
    L[:, :nx, nx] = L[:, nx, :nx] = lx[:horizon]
    L[:, na:, nx] = L[:, nx, na:] = lu
    if lux is not None:
        L[:, na:, :nx] = lux
        L[:, :nx, na:] = lux.transpose(0, 2, 1)
    Ft = F.transpose(0, 2, 1).copy()
    if not mu:
        Lreg = None
    elif regularization == "state":
        # mu on Vxx: mu F' [I 0; 0 0] F, whose u rows are mu [B'A, 0, B'B].
        Lreg = np.zeros((horizon, nu, m))
        Lreg[:, :, :nx] = B.transpose(0, 2, 1) @ A
        Lreg[:, :, na:] = B.transpose(0, 2, 1) @ B
        Lreg *= mu
    elif regularization == "control":
        Lreg = np.zeros((horizon, nu, m))
        Lreg[:, :, na:] = mu * np.eye(nu)
    if regularization not in ("state", "control"):
        raise ValueError(f"regularization must be 'state' or 'control', got {regularization!r}")
    KK = np.zeros((horizon, nu, na))  # [K_t | k_t]
    Qu_rows = np.empty((horizon, nu, m))  # unregularised u rows of Q, for the predicted decrease
    clamped_total = 0
    V = np.zeros((na, na))
    V[:nx, :nx] = lxx[horizon]
    V[:nx, nx] = V[nx, :nx] = lx[horizon]
    Mt = np.zeros((m, na))  # [I; K k]
    Mt[:na] = np.eye(na)
    for t in range(horizon - 1, -1, -1):
        Q = L[t] + Ft[t] @ (V @ F[t])
        Qu = Q[na:]  # (nu, m): [Qux | Qu | Quu]
        Qu_rows[t] = Qu
        Qreg = Qu + Lreg[t] if Lreg is not None else Qu
        Quu_reg = Qreg[:, na:]
        # Fast path: factor Quu (the positive-definiteness test) and solve for
        # [K | k] in one LAPACK call; keep it if k stays inside the box.
        _, sol, info = _posv(Quu_reg, Qreg[:, :na])
        if info != 0:
            return _failed(KK, nx, t, clamped_total)
        kt = -sol[:, nx]
        lo, hi = du_low[t], du_high[t]
        if (kt >= lo).all() and (kt <= hi).all():
            Mt[na:] = -sol
        else:
            res = box_qp(Quu_reg, Qu[:, nx], lo, hi, None if k_warm is None else k_warm[t])
            if not res.ok:
                return _failed(KK, nx, t, clamped_total)
            Mt[na:] = 0.0
            Mt[na:, nx] = res.x
            if res.chol is not None:
                free = res.free
                Mt[na:, :nx][free] = -np.linalg.solve(res.chol.T, np.linalg.solve(res.chol, Qreg[free, :nx]))
            clamped_total += int(nu - res.free.sum())
        KK[t] = Mt[na:]
        # V = [I; K k]' Q [I; K k] (unregularised): Vxx, Vx and the constant at once.
        V = Mt.T @ (Q @ Mt)
        V = 0.5 * (V + V.T)  # rounding would otherwise break the symmetry over T steps
    k = KK[:, :, nx].copy()
    K = KK[:, :, :nx].copy()
    Qu_vec = Qu_rows[:, :, nx]
    Quu = Qu_rows[:, :, na:]
    expected = np.array([np.einsum("ti,ti->", k, Qu_vec), 0.5 * np.einsum("ti,tij,tj->", k, Quu, k)])
    return BackwardPass(k=k, K=K, expected=expected, failed_at=-1, clamped=clamped_total)


def _failed(KK: np.ndarray, nx: int, t: int, clamped: int) -> BackwardPass:
    return BackwardPass(k=KK[:, :, nx].copy(), K=KK[:, :, :nx].copy(), expected=np.zeros(2), failed_at=t, clamped=clamped)
