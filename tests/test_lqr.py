"""tvlqr against analytic solutions."""

import numpy as np
import pytest
import scipy.linalg

from d2c import tvlqr


def test_long_horizon_matches_discrete_are():
    # A time-invariant system over a long horizon: the first gain is the
    # stationary one from scipy's discrete-time algebraic Riccati equation.
    rng = np.random.default_rng(0)
    nx, nu, T = 4, 2, 400
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = rng.standard_normal((nx, nu))
    Q = np.diag([1.0, 2.0, 0.5, 0.1])
    R = np.diag([0.3, 1.5])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_ref = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)  # du = K dx convention
    K, Ps = tvlqr(np.tile(A, (T, 1, 1)), np.tile(B, (T, 1, 1)), Q, R, np.zeros((nx, nx)))
    assert K.shape == (T, nu, nx) and Ps.shape == (T + 1, nx, nx)
    np.testing.assert_allclose(K[0], K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(Ps[0], P, rtol=1e-9, atol=1e-9)


def test_time_varying_gains_are_optimal_against_batch_least_squares():
    # Solve the same finite-horizon LQ problem as one big quadratic program in
    # the controls; the tvlqr feedback from dx_0 must give the same controls and cost.
    rng = np.random.default_rng(1)
    nx, nu, T = 3, 2, 6
    A = rng.standard_normal((T, nx, nx)) * 0.7
    B = rng.standard_normal((T, nx, nu))
    Q = np.stack([np.diag(rng.uniform(0.1, 2.0, nx)) for _ in range(T)])
    R = np.stack([np.diag(rng.uniform(0.1, 2.0, nu)) for _ in range(T)])
    QT = np.diag(rng.uniform(1.0, 5.0, nx))
    x0 = rng.standard_normal(nx)
    K, P = tvlqr(A, B, Q, R, QT)
    # Closed-loop rollout.
    x, J, us = x0, 0.0, []
    for t in range(T):
        u = K[t] @ x
        us.append(u)
        J += x @ Q[t] @ x + u @ R[t] @ u
        x = A[t] @ x + B[t] @ u
    J += x @ QT @ x
    # Batch: x_t = F_t x0 + G_t U.
    F = [np.eye(nx)]
    G = [np.zeros((nx, T * nu))]
    for t in range(T):
        F.append(A[t] @ F[-1])
        Gn = A[t] @ G[-1]
        Gn[:, t * nu : (t + 1) * nu] += B[t]
        G.append(Gn)
    H = np.zeros((T * nu, T * nu))
    g = np.zeros(T * nu)
    for t in range(T + 1):
        W = QT if t == T else Q[t]
        H += G[t].T @ W @ G[t]
        g += G[t].T @ W @ F[t] @ x0
    for t in range(T):
        H[t * nu : (t + 1) * nu, t * nu : (t + 1) * nu] += R[t]
    U = np.linalg.solve(H, -g)
    np.testing.assert_allclose(np.concatenate(us), U, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(J, x0 @ P[0] @ x0, rtol=1e-9)


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="A must be"):
        tvlqr(np.zeros((3, 2, 3)), np.zeros((3, 2, 1)), 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="Q must be"):
        tvlqr(np.zeros((3, 2, 2)), np.zeros((3, 2, 1)), np.eye(3), 1.0, 1.0)
