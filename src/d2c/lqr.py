"""The Riccati recursion of D2C's closed loop (paper Sec. IV-C) and of the iLQR backward pass.

Notation (shared with :mod:`d2c.optimize.ilqr`): T steps, nx the dimension of a
state *difference* (tangent space, 2 nv), nu controls. Along a nominal, the
deviations obey dx_{t+1} = A_t dx_t + B_t du_t, A (T, nx, nx), B (T, nx, nu),
and the cost has the second-order expansion (every quadratic form carries 1/2)

    l_t(dx, du) = lx_t' dx + lu_t' du + 1/2 dx' lxx_t dx + 1/2 du' luu_t du + du' lux_t dx,  t < T,
    l_T(dx)     = lx_T' dx + 1/2 dx' lxx_T dx,

with lx (T+1, nx), lxx (T+1, nx, nx), lu (T, nu), luu (T, nu, nu), lux (T, nu, nx).
:func:`riccati` is the one backward recursion: it returns the step
du_t = alpha k_t + K_t dx_t, k (T, nu), K (T, nu, nx), and the Hessians of the
cost-to-go V_t(dx) = ... + 1/2 dx' P_t dx, P (T+1, nx, nx), under optional box
limits on du_t. Two views of it:

- :func:`tvlqr`: time-varying LQR, the pure quadratic case (lx = lu = 0, no limits);
- :func:`ilqr_backward`: one iLQR backward pass with box limits and
  Levenberg-Marquardt regularisation.

Sign convention: the optimal law is du_t = K_t dx_t, i.e. u_t = ubar_t + K_t (x_t (-) xbar_t),
so K_t is the *negative* of the textbook gain. The compiled kernels are in
:mod:`d2c._lqr_kernels` (interpreted on small problems until numba's cache holds them, see
:mod:`d2c._jit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2c import _jit


def _kernels_cached() -> bool:
    twin = _jit.twin("d2c._lqr_kernels")  # the plain functions: importing the module itself would compile
    return (_jit.is_cached(twin._box_qp, twin.BOX_QP_SIGNATURE)
            and _jit.is_cached(twin._backward, twin.BACKWARD_SIGNATURE))


def _load_kernels() -> None:
    from d2c import _lqr_kernels  # noqa: F401 (explicit signatures: compiled or loaded on import)


_jit.register(__name__, _kernels_cached, _load_kernels)


def _kernels(size: int):
    """The kernel module for a problem of this size (:func:`d2c._jit.problem_size`): compiled, or its
    interpreted twin."""
    if _jit.use_compiled(size):
        from d2c import _lqr_kernels

        return _lqr_kernels
    return _jit.twin("d2c._lqr_kernels")


def _per_step(M: np.ndarray, horizon: int, n: int, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim == 0:
        M = M * np.eye(n)
    if M.shape == (n, n):
        return np.broadcast_to(M, (horizon, n, n))
    if M.shape == (horizon, n, n):
        return M
    raise ValueError(f"{name} must be a scalar, ({n}, {n}) or ({horizon}, {n}, {n}); got {M.shape}")


def _kernel_array(a: np.ndarray) -> np.ndarray:
    # One array type per argument: a read-only or strided array would make
    # numba compile (and cache) another specialisation of the kernel.
    return np.require(a, dtype=float, requirements=("C", "W"))


def _as(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} must be {shape}; got {a.shape}")
    return _kernel_array(a)


def _check_ab(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or B.ndim != 3 or A.shape[1] != A.shape[2] or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"A must be (T, nx, nx) and B (T, nx, nu); got {A.shape} and {B.shape}")
    return _kernel_array(A), _kernel_array(B)


# ------------------------------------------------------------------ box-QP
@dataclass
class BoxQPResult:
    """Solution of min 1/2 x'Hx + g'x s.t. lower <= x <= upper.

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
    H, g = _kernel_array(H), _kernel_array(g)
    n = g.shape[0] if g.ndim == 1 else -1
    if H.shape != (n, n):
        raise ValueError(f"g must be (n,) and H (n, n); got {g.shape} and {H.shape}")
    lower, upper = (_kernel_array(np.broadcast_to(np.asarray(b, dtype=float), (n,))) for b in (lower, upper))
    x = np.zeros(n) if x0 is None else np.array(np.broadcast_to(np.asarray(x0, dtype=float), (n,)))
    free, L = np.ones(n, dtype=bool), np.zeros((n, n))
    ok, nf, factored = _kernels(n * n)._box_qp(H, g, lower, upper, x, int(max_iterations), float(tol), free, L,
                               np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.empty((3, n)))
    return BoxQPResult(x=x, free=free, chol=L[:nf, :nf].copy() if ok and factored else None, ok=bool(ok))



# --------------------------------------------------------------- Riccati
@dataclass
class BackwardPass:
    """Result of :func:`riccati` (and :func:`ilqr_backward`).

    k (T, nu), K (T, nu, nx): the step du_t = alpha k_t + K_t dx_t.
    expected: (2,) terms of the predicted cost change for a step alpha,
        dJ(alpha) = alpha expected[0] + alpha^2 expected[1] (negative: a decrease).
    failed_at: -1, or the step t where the regularised Q_uu was not positive
        definite (the caller raises the regularisation and retries).
    clamped: number of (t, control) pairs held at a limit.
    P: (T+1, nx, nx) cost-to-go Hessians, when asked for (else None).
    """

    k: np.ndarray
    K: np.ndarray
    expected: np.ndarray
    failed_at: int = -1
    clamped: int = 0
    P: np.ndarray | None = None


def riccati(
    A: np.ndarray, B: np.ndarray,
    lx: np.ndarray, lxx: np.ndarray, lu: np.ndarray, luu: np.ndarray, lux: np.ndarray | None = None,
    mu: float = 0.0, du_low: np.ndarray | float = -np.inf, du_high: np.ndarray | float = np.inf,
    k_warm: np.ndarray | None = None, regularization: str = "state", cost_to_go: bool = False,
) -> BackwardPass:
    """The backward Riccati recursion of the module docstring, with box limits on du_t.

    The Q function of step t (Gauss-Newton: the dynamics' second derivatives are
    dropped) is built from the cost-to-go (Vx, Vxx) of t+1. Levenberg-Marquardt
    regularisation mu >= 0 is on the *state* of the next step, Vxx + mu I
    (Tassa, Erez, Todorov 2012), which keeps the step close to the nominal in
    state space, or with ``regularization="control"`` on Quu + mu I. The
    feedforward step solves the box-QP min_du 1/2 du'Quu du + Qu'du s.t.
    du_low_t <= du <= du_high_t (projected Newton, warm-started from k_warm);
    the feedback gains are those of the free controls (zero rows for controls
    held at a limit), so a feedback correction never pushes a clamped control
    through its limit. The value update uses the unregularised Q blocks
    (Tassa 2012, eq. 11).

    Args:
        A, B, lx, lxx, lu, luu, lux: see the module docstring (lux None: zero).
        mu: regularisation, >= 0.
        du_low, du_high: (T, nu) limits of du_t (or broadcastable; default none).
        k_warm: (T, nu) warm start of the box-QPs (the previous k).
        regularization: ``state`` or ``control``.
        cost_to_go: also return P (T+1, nx, nx).

    Returns:
        BackwardPass (``failed_at`` >= 0 when Quu + regularisation was not
        positive definite at that step).
    """
    if regularization not in ("state", "control"):
        raise ValueError(f"regularization must be 'state' or 'control', got {regularization!r}")
    A, B = _check_ab(A, B)
    horizon, nx, nu = B.shape
    lx, lxx = _as("lx", lx, (horizon + 1, nx)), _as("lxx", lxx, (horizon + 1, nx, nx))
    lu, luu = _as("lu", lu, (horizon, nu)), _as("luu", luu, (horizon, nu, nu))
    lux = np.zeros((horizon, nu, nx)) if lux is None else _as("lux", lux, (horizon, nu, nx))
    # the box-QP's default start, 0 clamped, is a zero warm start
    du_low, du_high, k_warm = (_kernel_array(np.broadcast_to(np.asarray(a, dtype=float), (horizon, nu)))
                               for a in (du_low, du_high, 0.0 if k_warm is None else k_warm))
    k, K = np.zeros((horizon, nu)), np.zeros((horizon, nu, nx))
    P = np.empty((horizon + 1 if cost_to_go else 0, nx, nx))
    failed_at, clamped, e1, e2 = _kernels(_jit.problem_size(horizon, nx, nu))._backward(
        A, B, lx, lxx, lu, luu, lux, float(mu), regularization == "state", du_low, du_high, k_warm, k, K, P)
    return BackwardPass(k=k, K=K, expected=np.array([e1, e2]), failed_at=int(failed_at), clamped=int(clamped),
                        P=P if cost_to_go else None)


def ilqr_backward(
    A: np.ndarray, B: np.ndarray,
    lx: np.ndarray, lxx: np.ndarray, lu: np.ndarray, luu: np.ndarray, lux: np.ndarray | None,
    mu: float, du_low: np.ndarray, du_high: np.ndarray, k_warm: np.ndarray | None = None,
    regularization: str = "state",
) -> BackwardPass:
    """One iLQR backward pass: :func:`riccati` on the cost expansion of the current nominal.

    du_low, du_high: (T, nu) limits of du_t (control_low - ubar_t, control_high - ubar_t).
    """
    return riccati(A, B, lx, lxx, lu, luu, lux, mu, du_low, du_high, k_warm, regularization)


def tvlqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon discrete-time LQR gains for the cost
    sum_{t<T} 1/2 (dx_t' Q_t dx_t + du_t' R_t du_t) + 1/2 dx_T' QT dx_T.

    (The factor 1/2 scales the whole cost and changes neither K nor P.)

    Args:
        A: (T, nx, nx), B: (T, nx, nu) the LTV system.
        Q: state weight, scalar, (nx, nx) or (T, nx, nx).
        R: control weight, scalar, (nu, nu) or (T, nu, nu); positive definite.
        QT: (nx, nx) terminal weight (or a scalar).

    Returns:
        K (T, nu, nx) with du_t = K_t dx_t, and P (T+1, nx, nx) the cost-to-go
        Hessians (P_T = QT).
    """
    A, B = _check_ab(A, B)
    horizon, nx, _ = A.shape
    nu = B.shape[2]
    lxx = np.empty((horizon + 1, nx, nx))
    lxx[:horizon] = _per_step(Q, horizon, nx, "Q")
    QT = np.asarray(QT, dtype=float)
    QT = QT * np.eye(nx) if QT.ndim == 0 else QT
    if QT.shape != (nx, nx):
        raise ValueError(f"QT must be a scalar or ({nx}, {nx}); got {QT.shape}")
    lxx[horizon] = QT
    luu = _per_step(R, horizon, nu, "R")
    bp = riccati(A, B, np.zeros((horizon + 1, nx)), lxx, np.zeros((horizon, nu)), luu, cost_to_go=True)
    if bp.failed_at >= 0:
        raise ValueError(f"R + B'PB is not positive definite at t = {bp.failed_at}; R must be positive definite")
    return bp.K, bp.P
