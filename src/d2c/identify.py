"""Linear time-varying system identification from perturbation data (paper Sec. IV-B).

Around a nominal trajectory (xbar_t, ubar_t), t = 0..T-1, the deviations obey

    dx_{t+1} = A_t dx_t + B_t du_t      A_t: (nx, nx), B_t: (nx, nu)

:func:`identify_ltv` is the pure least-squares fit of eqs. 20-22 for all t at
once. :func:`collect_perturbations` produces its data from the simulator with
one-control-step rollouts started on the nominal at every t (all T time steps in
one batched ``mujoco.rollout`` call), so the data at step t do not depend on how
errors grew before t.

Shapes: N samples, T steps; dX (N, T, nx), dU (N, T, nu), dX_next (N, T, nx).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2c.system import FreeRotation, MujocoSystem, PlanarRotation


# What plan_perturbations(structure=True) reads off the model; a checkpoint records it, since a d2c that
# knows more of it identifies, and so optimises, along another path.
STRUCTURE_KINDS = ("ignorable translations", "planar rotation", "free rotation", "per-step restart")


def identify_ltv(dX: np.ndarray, dU: np.ndarray, dX_next: np.ndarray, ignorable: tuple[int, ...] = (),
                 known_directions: tuple[int | tuple[int, ...], np.ndarray, np.ndarray] | None = None,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares [A_t | B_t] = argmin sum_n ||dx_{t+1}^n - A_t dx_t^n - B_t du_t^n||^2.

    Solves every t at once with a batched QR factorisation of the (column-scaled)
    regressors, so the error grows with their condition number, not with its
    square as with normal equations; no assumption that X X' = sigma I (the
    paper's eq. 22 shortcut) is made. When the regressors are the same at every
    t (as :func:`collect_perturbations` makes them), they are factorised once.

    Args:
        dX: (N, T, nx) state deviations at t.
        dU: (N, T, nu) control deviations at t.
        dX_next: (N, T, nx) resulting state deviations at t+1.
        ignorable: state coordinates j the dynamics do not depend on (see
            ``MujocoSystem.ignorable_coordinates``): A_t e_j = e_j is known, so those
            columns are not fitted and the data need not perturb them (N >= nx + nu
            - len(ignorable) samples suffice).
        known_directions: (J, W, Y) with J k state coordinates and W, Y (T, nx, k): A_t W_t = Y_t is known
            for every t (a symmetry of the dynamics, ``MujocoSystem.rotation_symmetry``), W_t's rows J are
            the identity and its other entries lie on fitted or ignorable coordinates. The columns J are then
            not fitted (the data must not perturb those coordinates) but follow from the others:
            A_t E_J = Y_t - A_t (W_t - E_J). A single coordinate j with W, Y (T, nx) is the case k = 1.

    Returns:
        A (T, nx, nx), B (T, nx, nu).

    Raises:
        ValueError: on inconsistent shapes, too few samples (N < nx + nu), or
            data that do not determine A_t, B_t (degenerate perturbations).
    """
    dX, dU, dX_next = (np.asarray(a, dtype=float) for a in (dX, dU, dX_next))
    if dX.ndim != 3 or dU.ndim != 3 or dX_next.ndim != 3:
        raise ValueError("dX, dU, dX_next must be 3-D arrays (N, T, n)")
    n, horizon, nx = dX.shape
    nu = dU.shape[2]
    if dU.shape[:2] != (n, horizon) or dX_next.shape != (n, horizon, nx):
        raise ValueError(f"shapes disagree: dX {dX.shape}, dU {dU.shape}, dX_next {dX_next.shape}; want (N, T, nx), (N, T, nu), (N, T, nx)")
    known = np.asarray(sorted(set(int(j) for j in ignorable)), dtype=int)
    if known.size and (known[0] < 0 or known[-1] >= nx):
        raise ValueError(f"ignorable state coordinates {known.tolist()} are not all in 0..{nx - 1}")
    unfitted = known
    if known_directions is not None:
        cols, W, Y_known = known_directions
        J = np.atleast_1d(np.asarray(cols, dtype=int))
        W, Y_known = np.asarray(W, float), np.asarray(Y_known, float)
        if J.size == 1 and W.ndim == 2:
            W = W[:, :, None]
        if J.size == 1 and Y_known.ndim == 2:
            Y_known = Y_known[:, :, None]
        k = J.size
        if np.unique(J).size != k or np.any(J < 0) or np.any(J >= nx) or np.intersect1d(J, known).size:
            raise ValueError(f"the known directions' coordinates {J.tolist()} must be distinct state coordinates in "
                             f"0..{nx - 1} and not ignorable")
        if W.shape != (horizon, nx, k) or Y_known.shape != (horizon, nx, k) or not np.all(W[:, J, :] == np.eye(k)):
            raise ValueError(f"the known directions need W, Y of shape ({horizon}, {nx}, {k}) with W[:, {J.tolist()}] "
                             "the identity")
        if np.any(dX[:, :, J] != 0):
            raise ValueError(f"the data perturb coordinates {J.tolist()}, whose columns the known directions give; "
                             "leave them unperturbed")
        unfitted = np.union1d(known, J)
    fitted = np.setdiff1d(np.arange(nx + nu), unfitted)
    m = fitted.size
    if n < m:
        raise ValueError(f"{n} samples cannot determine A_t, B_t with {m} unknowns per row; use at least {m}")
    Z = np.concatenate([dX, dU], axis=2).transpose(1, 0, 2)  # (T, N, nx + nu)
    Y = dX_next.transpose(1, 0, 2)  # (T, N, nx)
    if known.size:
        Y = Y.copy()
        Y[:, :, known] -= Z[:, :, known]  # the known part A_t e_j dx_j = e_j dx_j
        Z = Z[:, :, fitted]
    # The same regressors at every t (collect_perturbations' orthogonal
    # directions): one factorisation serves all steps.
    if horizon > 1 and np.array_equal(Z, np.broadcast_to(Z[:1], Z.shape)):
        Z = Z[:1]
    scale = np.sqrt(np.mean(Z**2, axis=1, keepdims=True))  # (T or 1, 1, m)
    if np.any(scale == 0):
        raise ValueError("a state or control component was never perturbed; the data cannot determine A_t, B_t")
    q, r = np.linalg.qr(Z / scale)  # (T or 1, N, m), (T or 1, m, m)
    diag = np.abs(np.diagonal(r, axis1=1, axis2=2))
    if not np.all(np.isfinite(diag)) or np.any(diag.min(axis=1) <= 1e-12 * diag.max(axis=1)):
        raise ValueError("perturbation data are degenerate (regressors linearly dependent); use more or independent samples")
    pinv = np.linalg.solve(r, q.transpose(0, 2, 1)) / scale.transpose(0, 2, 1)  # (T or 1, m, N): R^-1 Q'
    theta = pinv @ Y  # (T, m, nx)
    if not unfitted.size:
        AB = theta.transpose(0, 2, 1)  # (T, nx, nx + nu)
        return AB[:, :, :nx].copy(), AB[:, :, nx:].copy()
    AB = np.zeros((horizon, nx, nx + nu))
    AB[:, :, fitted] = theta.transpose(0, 2, 1)
    AB[:, known, known] = 1.0
    A, B = AB[:, :, :nx].copy(), AB[:, :, nx:].copy()
    if known_directions is not None:
        rest = W.copy()
        rest[:, J, :] = 0.0
        for c, j in enumerate(J):  # (the columns J of A are still zero here; rest is zero on them)
            A[:, :, j] = Y_known[:, :, c] - np.einsum("tij,tj->ti", A, rest[:, :, c])
    return A, B


def perturbation_directions(rng: np.random.Generator, n: int, dim: int, kind: str = "orthogonal") -> np.ndarray:
    """(n, dim) unit-RMS perturbation directions.

    ``orthogonal``: blocks of a random orthogonal basis (times sqrt(dim)), so
    that with n = dim the regressors are exactly orthogonal and the least
    squares is perfectly conditioned. ``gaussian``: i.i.d. standard normal, as
    in the paper.
    """
    if kind == "gaussian":
        return rng.standard_normal((n, dim))
    if kind != "orthogonal":
        raise ValueError(f"unknown perturbation kind {kind!r}; use 'orthogonal' or 'gaussian'")
    blocks = []
    remaining = n
    while remaining > 0:
        k = min(remaining, dim)
        # Reduced QR of a (dim, k) Gaussian: k orthonormal columns, uniformly
        # distributed, at O(dim k^2) cost instead of a full dim x dim basis.
        q, r = np.linalg.qr(rng.standard_normal((dim, k)))
        q = q * np.sign(np.diag(r))
        blocks.append(q.T)
        remaining -= k
    return np.concatenate(blocks, axis=0) * np.sqrt(dim)


def collect_perturbations(system: MujocoSystem, full_nominal: np.ndarray, u_nominal: np.ndarray,
                          **options) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Perturbation data around a nominal trajectory, by central or forward differences.

    Central (default): for every sample n and step t, the simulator is started at
    xbar_t (+) dx and at xbar_t (-) dx, driven for one control step with
    ubar_t + du and ubar_t - du, and dx_{t+1} is half the difference of the two
    end states. Central differences cancel the second-order terms, so the only
    error left is O(sigma^2) curvature, except where the physics is not smooth:
    the swimmers' quadratic fluid drag |v| v at rest gives an O(sigma) error.
    sigma = 1e-6 was the most accurate size against ``mjd_transitionFD`` on the
    built-in tasks (max error 5e-6 in A_t on swimmer3 at rest, 1e-4: 7e-4, 1e-7:
    4e-5 from rounding). Forward (``central=False``): one unperturbed rollout per
    step and one per sample, dx_{t+1} the difference; N + 1 instead of 2 N
    rollouts, with an O(sigma) curvature error that a smaller sigma makes
    negligible for smooth dynamics (see ``d2c.optimize.ilqr.ILQROptions`` for
    the measurements). Near a control limit the perturbation centre is moved
    inside the box by 4 sigma (and du clipped to 4 sigma), so MuJoCo's control
    clamping never halves the identified B_t.

    Args (the keyword ones are :func:`plan_perturbations`'s):
        system: the simulator.
        full_nominal: (T+1, nstate) full physics states of the nominal.
        u_nominal: (T, nu) nominal controls.
        rng: random generator (the data depend on nothing else).
        samples: N, perturbations per step; default nx + nu.
        sigma_x, sigma_u: perturbation sizes (scalars or per-component).
        control_low, control_high: the box the controls must stay in.
        kind: ``orthogonal`` or ``gaussian`` directions (see perturbation_directions).
        central: central (True) or forward (False) differences.

    Returns:
        dX (N, T, nx), dU (N, T, nu), dX_next (N, T, nx) for :func:`identify_ltv`.
        Uses 2 N T (central) or (N + 1) T (forward) one-step rollouts, each of
        ``substeps`` physics steps (no sensors are evaluated).
    """
    plan = plan_perturbations(system, full_nominal, u_nominal, **options)
    return plan.finish(system, system.step(plan.starts, plan.controls))


@dataclass
class PerturbationPlan:
    """The one-step rollouts of an identification, before they are run.

    dX (N, T, nx), dU (N, T, nu): the perturbations; starts (M, nstate) and
    controls (M, nu): the M one-step rollouts that measure their effect
    (M = 2 N T central, (N + 1) T forward); :meth:`finish` turns the end states
    of those rollouts into the data of :func:`identify_ltv`.
    """

    dX: np.ndarray
    dU: np.ndarray
    starts: np.ndarray
    controls: np.ndarray
    central: bool
    # forward differences: the unperturbed end states (T, nq+nv), of which the rows
    # ``rerun`` are rolled out (the first rows of the plan) and the others are the nominal's own
    baseline: np.ndarray | None = None
    rerun: np.ndarray | None = None
    # state coordinates left unperturbed because A_t e_j = e_j is known (identify_ltv's ``ignorable``)
    ignorable: tuple[int, ...] = ()
    # the model's rotation symmetry, whose coordinates are left unperturbed too, and the nominal's
    # states (T, nq+nv) it needs (identify_ltv's ``known_directions``)
    rotation: PlanarRotation | FreeRotation | None = None
    x_nominal: np.ndarray | None = None

    @property
    def rollouts(self) -> int:
        return self.starts.shape[0]

    def finish(self, system: MujocoSystem, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dX, dU, dX_next) from the end states (M, nq+nv) of the planned rollouts."""
        n, horizon = self.dX.shape[:2]
        if self.central:
            x_end = x_end.reshape(2, n, horizon, -1)
            dX_next = 0.5 * system.diff(x_end[0], x_end[1])
        else:
            dX_next = system.diff(x_end[self.rerun.size:].reshape(n, horizon, -1), self._baseline(x_end)[None])
        return self.dX, self.dU, dX_next

    def _baseline(self, x_end: np.ndarray) -> np.ndarray:
        """Forward differences: the unperturbed end state of every step (T, nq+nv), the rolled-out ones
        (the first rows of ``x_end``) in place of the nominal's own."""
        assert self.baseline is not None and self.rerun is not None
        baseline = self.baseline.copy()
        baseline[self.rerun] = x_end[:self.rerun.size]
        return baseline

    def identify(self, system: MujocoSystem, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A (T, nx, nx), B (T, nx, nu) from the end states (M, nq+nv) of the planned rollouts, with what the
        plan left unperturbed (:func:`identify_ltv`'s ``ignorable`` and ``known_directions``)."""
        data = self.finish(system, x_end)
        known = None
        if self.rotation is not None:
            assert self.x_nominal is not None
            n, horizon = self.dX.shape[:2]
            if self.central:  # the nominal's end states, to second order (only the base's entries are read)
                x_next = x_end.reshape(2, n, horizon, -1).mean(axis=(0, 1))
            else:
                x_next = self._baseline(x_end)
            known = (self.rotation.coordinates, *self.rotation.known_directions(self.x_nominal, x_next))
        return identify_ltv(*data, ignorable=self.ignorable, known_directions=known)


def _embed(Z: np.ndarray, columns: np.ndarray, width: int) -> np.ndarray:
    """Z (..., k) as the given k columns of a zero array (..., width). (Without ignorable coordinates the
    plan keeps the directions' own array: the fit's summation order, and so its last bits, follow their
    memory layout.)"""
    out = np.zeros(Z.shape[:-1] + (width,))
    out[..., columns] = Z
    return out


def plan_perturbations(
    system: MujocoSystem,
    full_nominal: np.ndarray,
    u_nominal: np.ndarray,
    *,
    rng: np.random.Generator,
    samples: int | None = None,
    sigma_x: float = 1e-6,
    sigma_u: float | np.ndarray = 1e-6,
    control_low: np.ndarray | None = None,
    control_high: np.ndarray | None = None,
    kind: str = "orthogonal",
    central: bool = True,
    reuse_nominal: bool | None = None,
    structure: bool = False,
) -> PerturbationPlan:
    """The perturbations and one-step rollouts of :func:`collect_perturbations` (same arguments), not yet run.

    ``reuse_nominal`` (forward differences; None: ``system.restarts_exactly``):
    the unperturbed end state of step t is the nominal's own x_{t+1} wherever its
    control is the perturbation centre, instead of a one-step rollout from
    xbar_t. Bit for bit the same data when the model restarts exactly (no
    constraint can be active, so the solver's warmstart, which a full physics
    state does not hold, is never read): 1 of the N + 1 rollouts per step fewer.

    ``structure``: also use what the model says about its dynamics (docs/design-ilqr.md,
    "What the model says about its dynamics"): the coordinates of
    ``system.ignorable_coordinates`` are not perturbed (``plan.ignorable``, for
    :func:`identify_ltv`; N defaults to nx + nu minus their number), nor the coordinates of
    ``system.rotation_symmetry`` (a planar base's hinge, a free base's rotation: their columns follow from the
    others, :meth:`PerturbationPlan.identify`), and with forward
    differences the nominal's own x_{t+1} is the baseline at every step whose state
    ``system.restarts_exactly_at`` (not only on models that always restart exactly).
    Without it the plan is the generic one, whatever the model.
    """
    horizon, nu = u_nominal.shape
    nx = system.nx
    ignorable = tuple(system.ignorable_coordinates) if structure else ()
    rotation = system.rotation_symmetry if structure else None
    unperturbed = ignorable + (rotation.coordinates if rotation is not None else ())
    free = np.setdiff1d(np.arange(nx + nu), unperturbed)
    n = samples or free.size
    sig = np.concatenate([np.broadcast_to(np.asarray(sigma_x, float), (nx,)), np.broadcast_to(np.asarray(sigma_u, float), (nu,))])
    if kind == "orthogonal":
        # One random orthogonal set for every t: the simulator is deterministic,
        # so independent sets per t buy nothing, and shared regressors are
        # factorised once by identify_ltv (a batched QR per t was 12 % of a
        # swimmer3 training).
        Z = perturbation_directions(rng, n, free.size, kind)
        if unperturbed:
            Z = _embed(Z, free, nx + nu)
        Z = np.broadcast_to(Z[:, None], (n, horizon, nx + nu))
    else:  # the paper's estimator: i.i.d. Gaussian samples at every t
        Z = perturbation_directions(rng, horizon * n, free.size, kind).reshape(horizon, n, free.size).transpose(1, 0, 2)
        Z = np.clip(_embed(Z, free, nx + nu) if unperturbed else Z, -4.0, 4.0)
    Z = Z * sig
    dX, dU = Z[..., :nx], Z[..., nx:]
    u_centre = np.asarray(u_nominal, float)
    if control_low is not None and control_high is not None:
        margin = 4.0 * np.max(np.abs(dU), axis=(0, 1)) if kind == "orthogonal" else 4.0 * sig[nx:]
        u_centre = np.clip(u_centre, control_low + margin, control_high - margin)
    full_trajectory, full_nominal = full_nominal, full_nominal[:horizon]  # (T+1 or T rows), (T rows)
    x_nominal = system.state_of(full_nominal)  # (T, nq+nv)
    # Initial full states: the nominal's (time, act, mocap...) with x replaced.
    if central:
        starts = np.stack([system.with_x(full_nominal, system.add(x_nominal[None], s * dX)) for s in (1.0, -1.0)])
        controls = np.stack([u_centre[None] + s * dU for s in (1.0, -1.0)])  # (2, n, T, nu)
        return PerturbationPlan(dX=dX, dU=dU, starts=starts.reshape(-1, system.nstate),
                                controls=controls.reshape(-1, nu), central=True, ignorable=ignorable,
                                rotation=rotation, x_nominal=x_nominal)
    # Forward: the unperturbed step (the same for every sample: rolled out once, or the
    # nominal's own next state), then the perturbed ones.
    if reuse_nominal is None:  # the model's word, per step with ``structure``
        exact = system.restarts_exactly_at(x_nominal) if structure else np.full(horizon, system.restarts_exactly)
    else:
        exact = np.full(horizon, bool(reuse_nominal))
    baseline = np.zeros_like(x_nominal)
    rerun = np.arange(horizon)
    if exact.any() and full_trajectory.shape[0] == horizon + 1:
        baseline = system.state_of(full_trajectory[1:])
        rerun = np.flatnonzero(~exact | np.any(u_centre != np.asarray(u_nominal, float), axis=1))
    starts = np.concatenate([full_nominal[rerun], system.with_x(full_nominal, system.add(x_nominal[None], dX))
                            .reshape(-1, system.nstate)])
    controls = np.concatenate([u_centre[rerun], (u_centre[None] + dU).reshape(-1, nu)])
    return PerturbationPlan(dX=dX, dU=dU, starts=starts, controls=controls, central=False, baseline=baseline,
                            rerun=rerun, ignorable=ignorable, rotation=rotation, x_nominal=x_nominal)
