"""Time-varying LQR by the backward Riccati recursion (paper Sec. IV-C).

Problem: minimise sum_{t=0}^{T-1} (dx_t' Q_t dx_t + du_t' R_t du_t) + dx_T' Q_T dx_T
subject to dx_{t+1} = A_t dx_t + B_t du_t.

Convention: the optimal law is du_t = K_t dx_t, i.e. u_t = ubar_t + K_t (x_t - xbar_t),
so K_t is the *negative* of the textbook gain.
Shapes: A (T, nx, nx), B (T, nx, nu), K (T, nu, nx), P (T+1, nx, nx).
"""

from __future__ import annotations

import numpy as np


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
