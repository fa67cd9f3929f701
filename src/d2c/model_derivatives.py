"""Model-based linearisation along a nominal: the yardstick for identification.

``--method ilqr-model`` uses these derivatives instead of the perturbation data
of :mod:`d2c.identify`; tests use them to check the identified A_t, B_t. They
share no code with the identification on purpose: an oracle must not repeat the
errors of what it checks.

- Integrators that ``mujoco.mjd_transitionFD`` accepts (Euler, implicit): the
  per-physics-step Jacobians along the nominal, chained over the ``substeps`` of
  a control step (the control is held, so B accumulates through the chain):
  A = a_s ... a_1, B = sum_k a_s ... a_{k+1} b_k.
- RK4, which ``mjd_transitionFD`` refuses: central finite differences of a whole
  control step, stepped with ``mj_step`` from the nominal's full state, one
  tangent-space coordinate at a time.

Shapes as in :mod:`d2c.identify`: A (T, nx, nx), B (T, nx, nu), nx = 2 nv.
"""

from __future__ import annotations

import mujoco
import numpy as np

from d2c.system import FULL, MujocoSystem


def transition_jacobians(
    system: MujocoSystem,
    full_nominal: np.ndarray,
    u_nominal: np.ndarray,
    eps: float = 1e-6,
    centered: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """A_t, B_t of one control step at every t of a nominal.

    Args:
        system: the simulator (its model is read, not modified).
        full_nominal: (T+1, nstate) full physics states of the nominal.
        u_nominal: (T, nu) nominal controls.
        eps: finite-difference step.
        centered: central (True) or forward differences.

    Returns:
        A (T, nx, nx), B (T, nx, nu).
    """
    m = system.model
    if m.na:
        raise ValueError("models with activation states (na > 0) are not supported by ilqr-model")
    if int(m.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4):
        return _rk4_jacobians(system, full_nominal, u_nominal, eps)
    horizon = u_nominal.shape[0]
    nx, nu, s = system.nx, system.nu, system.substeps
    d = mujoco.MjData(m)
    A = np.empty((horizon, nx, nx))
    B = np.empty((horizon, nx, nu))
    a = np.empty((nx, nx))
    b = np.empty((nx, nu))
    for t in range(horizon):
        mujoco.mj_setState(m, d, full_nominal[t], FULL)
        d.ctrl[:] = u_nominal[t]
        At, Bt = np.eye(nx), np.zeros((nx, nu))
        for _ in range(s):
            mujoco.mjd_transitionFD(m, d, eps, centered, a, b, None, None)
            At, Bt = a @ At, a @ Bt + b
            mujoco.mj_step(m, d)
        A[t], B[t] = At, Bt
    return A, B


def _rk4_jacobians(system: MujocoSystem, full_nominal: np.ndarray, u_nominal: np.ndarray, eps: float):
    m = system.model
    horizon = u_nominal.shape[0]
    nx, nu, s = system.nx, system.nu, system.substeps
    d = mujoco.MjData(m)
    A = np.empty((horizon, nx, nx))
    B = np.empty((horizon, nx, nu))
    low, high = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    limited = m.actuator_ctrllimited.astype(bool)

    def step(full, u):
        mujoco.mj_setState(m, d, full, FULL)
        d.ctrl[:] = u
        for _ in range(s):
            mujoco.mj_step(m, d)
        return np.concatenate([d.qpos, d.qvel])

    for t in range(horizon):
        x_t = system.state_of(full_nominal[t])
        u_t = np.asarray(u_nominal[t], dtype=float)
        # Keep both sides of a control difference inside the range MuJoCo clamps to.
        u_c = np.where(limited, np.clip(u_t, low + 2 * eps, high - 2 * eps), u_t)
        for i in range(nx):
            ends = []
            for sign in (1.0, -1.0):
                dx = np.zeros(nx)
                dx[i] = sign * eps
                ends.append(step(system.with_x(full_nominal[t], system.add(x_t, dx)), u_c))
            A[t, :, i] = system.diff(ends[0], ends[1]) / (2 * eps)
        for j in range(nu):
            ends = []
            for sign in (1.0, -1.0):
                u = u_c.copy()
                u[j] += sign * eps
                ends.append(step(full_nominal[t], u))
            B[t, :, j] = system.diff(ends[0], ends[1]) / (2 * eps)
    return A, B
