"""The black-box system: a MuJoCo model driven one control step at a time.

Notation used throughout d2c
----------------------------
- ``T``: horizon, the number of control steps. States are indexed ``t = 0..T``,
  controls ``t = 0..T-1``; ``x_{t+1} = f(x_t, u_t)``.
- A *state* ``x = [qpos; qvel]`` has ``nq + nv`` entries. A *state difference*
  ``dx`` lives in the tangent space and has ``nx = 2 * nv`` entries:
  ``dx = [mj_differentiatePos(qpos_ref, qpos); qvel - qvel_ref]``. For models
  with only hinge and slide joints ``nq == nv`` and ``dx`` is a plain subtraction.
- A *control step* holds ``u_t`` for ``substeps`` physics steps of the model.
- Batched arrays put the batch first: states ``(N, T+1, nq+nv)``, controls
  ``(N, T, nu)``, sensor data ``(N, T+1, nsensordata)``.

The D2C algorithms touch the simulator only through :meth:`MujocoSystem.rollout`
(and :meth:`MujocoSystem.closed_loop` for rollouts under linear feedback): no
analytic derivatives of the dynamics are used anywhere except in
``--method ilqr-model``.
"""

from __future__ import annotations

import copy
import functools
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from d2c import tangent
from d2c.rollout_threads import ThreadedRollout

if TYPE_CHECKING:
    from d2c.feedback_rollout import FeedbackRollout

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class SimulationDiverged(RuntimeError):
    """A rollout produced NaN/Inf or triggered a MuJoCo instability warning.

    ``count``: how many rollouts of the batch diverged.
    """

    def __init__(self, message: str, count: int = 0) -> None:
        super().__init__(message)
        self.count = count


class MujocoError(SimulationDiverged):
    """MuJoCo raised an *error* (``mju_error``, e.g. its stack out of memory) in a rollout.

    Unlike a warning, MuJoCo cannot go on from one: that simulation is lost and
    no result of the batch is returned. ``mujoco_message``: MuJoCo's own words,
    on one line; ``step``: the control step it happened in, if known.
    """

    def __init__(self, what: str, mujoco_message: str, model: mujoco.MjModel, step: int | None = None) -> None:
        self.mujoco_message = " ".join(mujoco_message.split())
        self.step = step
        at = "" if step is None else f" at control step {step}"
        if "memory" in self.mujoco_message:
            fix = (f'raise <size memory="..."/> in the model (now {_memory_text(model.narena)}; MuJoCo\'s arena '
                   "and stack share it)")
        else:
            fix = "fix the model as MuJoCo's message says"
        super().__init__(f"MuJoCo error in {what}{at}: {self.mujoco_message}; {fix}", count=1)


def _memory_text(nbytes: int) -> str:
    """Bytes as <size memory> spells them: 6500, 64K, 2M."""
    for unit, size in (("M", 2**20), ("K", 2**10)):
        if nbytes >= size and nbytes % size == 0:
            return f"{nbytes // size}{unit}"
    return str(nbytes)


def _state_offset(model: mujoco.MjModel, component: mujoco.mjtState) -> int:
    """Offset of one state component inside a FULLPHYSICS state vector."""
    offset = 0
    bit = 1
    while bit < int(component):
        if int(FULL) & bit:
            offset += mujoco.mj_stateSize(model, bit)
        bit <<= 1
    return offset


@dataclass
class Rollouts:
    """Result of a batch of open-loop rollouts.

    x: (N, T+1, nq+nv) states, x[:, 0] the initial states.
    sensordata: (N, T+1, nsensordata) sensors evaluated *at* x[:, t].
    full: (N, T+1, nstate) full physics states (time, act, mocap, ...).
    diverged: (N,) True where the rollout blew up (NaN/Inf, or MuJoCo's
        instability reset, which shows as simulation time jumping back).
    """

    x: np.ndarray
    sensordata: np.ndarray
    full: np.ndarray
    diverged: np.ndarray


@dataclass(frozen=True)
class PlanarRotation:
    """The rotation symmetry of a planar floating base (:attr:`MujocoSystem.planar_rotation`).

    The base's first joints are two slides (tangent position indices ``slides``, velocities at ``nv + slides``,
    qpos addresses ``slide_qpos``) and a hinge (tangent index ``hinge``) about the axis n normal to both.
    Turning the whole system by d about n through the hinge's anchor at step t leaves the slides' positions
    where they are, adds d to the hinge and turns the slides' velocity; turning the state at t + 1 about the
    same line adds d to its hinge and turns its slide velocity and its slide displacement since t. The
    dynamics commute with the turn, so for every t

        A_t W_t = Y_t,   W_t = e_h + [G v_t on the slide velocities],
                         Y_t = e_h + [G (s_{t+1} - s_t) on the slide positions] + [G v_{t+1} on the slide velocities],

    with G (2, 2) the turn's generator in slide coordinates (``generator[i, k] = a_i . (n x a_k)``), s the
    slides' positions and v their velocities. Since W_t - e_h lies on coordinates identified anyway, this gives
    the hinge's column (:func:`d2c.identify.identify_ltv`'s ``known_directions``).
    """

    slides: tuple[int, int]
    slide_qpos: tuple[int, int]
    hinge: int
    generator: np.ndarray
    nq: int
    nv: int

    @property
    def coordinates(self) -> tuple[int, ...]:
        """The tangent coordinates whose columns of A_t the symmetry gives (left unperturbed)."""
        return (self.hinge,)

    def known_directions(self, x: np.ndarray, x_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W, Y), each (T, nx, 1), from the nominal's states x (T, nq+nv) and x_next (T, nq+nv) (only the
        slides' entries are read)."""
        x, x_next = np.asarray(x, float), np.asarray(x_next, float)
        qp, vel = list(self.slide_qpos), [self.nq + d for d in self.slides]
        G = self.generator
        W = np.zeros((x.shape[0], 2 * self.nv))
        Y = np.zeros_like(W)
        W[:, self.hinge] = Y[:, self.hinge] = 1.0
        W[:, [self.nv + d for d in self.slides]] = x[:, vel] @ G.T
        Y[:, list(self.slides)] = (x_next[:, qp] - x[:, qp]) @ G.T
        Y[:, [self.nv + d for d in self.slides]] = x_next[:, vel] @ G.T
        return W[:, :, None], Y[:, :, None]


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices of unit quaternions q (T, 4), (w, x, y, z) as MuJoCo stores them."""
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


@dataclass(frozen=True)
class FreeRotation:
    """The rotation symmetry of a free-floating base in empty space (:attr:`MujocoSystem.free_rotation`).

    The base's free joint has its translation at tangent indices ``dof..dof+2`` (world frame; velocities at
    ``nv + dof..``) and its rotation at ``dof+3..dof+5`` (body frame, MuJoCo's convention: q' = q exp(d)),
    qpos address ``qpos`` (position, then the quaternion). Turning the whole system by a small angle about a
    world axis w through the base's position p_t, at step t, leaves p_t where it is, adds R_t' w to the
    rotation coordinates (R_t: the base's orientation) and w x v_t to the translation's velocity v_t; at
    t + 1 the same turn moves the position by w x (p_{t+1} - p_t), adds R_{t+1}' w to the rotation and
    w x v_{t+1} to the velocity, and leaves every joint below the base as it is (their coordinates are
    relative). With w = R_t e_k, k = 0, 1, 2 (the base's own axes), the dynamics' commuting with the turn
    gives for every t

        A_t W_t^k = Y_t^k,   W_t^k = e_{dof+3+k} + [w x v_t on the translation's velocities],

    so the three rotation columns follow from the others (:func:`d2c.identify.identify_ltv`'s
    ``known_directions``).
    """

    dof: int
    qpos: int
    nq: int
    nv: int

    @property
    def coordinates(self) -> tuple[int, ...]:
        """The tangent coordinates whose columns of A_t the symmetry gives (left unperturbed)."""
        return tuple(range(self.dof + 3, self.dof + 6))

    def known_directions(self, x: np.ndarray, x_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W, Y), each (T, nx, 3), from the nominal's states x (T, nq+nv) and x_next (T, nq+nv) (only the
        free joint's entries are read)."""
        x, x_next = np.asarray(x, float), np.asarray(x_next, float)
        p, quat = slice(self.qpos, self.qpos + 3), slice(self.qpos + 3, self.qpos + 7)
        v = slice(self.nq + self.dof, self.nq + self.dof + 3)
        R, R_next = _quat_to_mat(x[:, quat]), _quat_to_mat(x_next[:, quat])
        axes = R.transpose(0, 2, 1)  # axes[t, k] = R_t e_k, the turn's world axis w for direction k
        T, nv, d = x.shape[0], self.nv, self.dof
        W = np.zeros((T, 2 * nv, 3))
        Y = np.zeros_like(W)
        W[:, d + 3:d + 6, :] = np.eye(3)
        W[:, nv + d:nv + d + 3, :] = np.cross(axes, x[:, None, v]).transpose(0, 2, 1)
        Y[:, d:d + 3, :] = np.cross(axes, (x_next[:, p] - x[:, p])[:, None]).transpose(0, 2, 1)
        Y[:, d + 3:d + 6, :] = R_next.transpose(0, 2, 1) @ R  # R_{t+1}' w_k, as columns k
        Y[:, nv + d:nv + d + 3, :] = np.cross(axes, x_next[:, None, v]).transpose(0, 2, 1)
        return W, Y


class MujocoSystem:
    """A MuJoCo model stepped with a zero-order-hold control.

    Args:
        model: the compiled model. Its ``opt.timestep`` is the physics step.
        substeps: physics steps per control step (the control is held).
        nthread: rollout threads; default: all cores.
    """

    def __init__(self, model: mujoco.MjModel, substeps: int = 1, nthread: int | None = None):
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.model = model
        self.substeps = int(substeps)
        self.nthread = int(nthread or os.cpu_count() or 1)
        self.nq, self.nv, self.nu = model.nq, model.nv, model.nu
        self.nsensordata = model.nsensordata
        self.nstate = mujoco.mj_stateSize(model, FULL)
        self._qpos_at = _state_offset(model, mujoco.mjtState.mjSTATE_QPOS)
        self._qvel_at = _state_offset(model, mujoco.mjtState.mjSTATE_QVEL)
        # Tangent-space arithmetic is needed only with quaternion joints.
        self.has_quaternions = bool(
            np.any(np.isin(model.jnt_type, [int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)]))
        )
        self._data = mujoco.MjData(model)
        self._thread_data = [mujoco.MjData(model) for _ in range(self.nthread)]
        # A copy with sensors switched off, for rollouts that only need states
        # (identification): the suite models evaluate dozens of sensors per step.
        # Without sensors the model itself does (a copy costs 3-17 ms: the suite's
        # models carry 12 MB of textures); the identification keeps MjData of its own
        # either way, so that nothing an open-loop rollout leaves in one reaches it.
        if model.nsensor:
            self._model_nosensor = copy.copy(model)
            self._model_nosensor.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        else:
            self._model_nosensor = model
        self._nosensor_data = [mujoco.MjData(self._model_nosensor) for _ in range(self.nthread)]
        self._pool: ThreadedRollout | None = None
        self._feedback: FeedbackRollout | None = None  # made on first use
        mujoco.mj_resetData(model, self._data)
        self._template = np.empty(self.nstate)
        mujoco.mj_getState(model, self._data, self._template, FULL)

    # ------------------------------------------------------------------ sizes
    @property
    def control_dt(self) -> float:
        return float(self.model.opt.timestep) * self.substeps

    @property
    def nx(self) -> int:
        """Dimension of a state difference (tangent space)."""
        return 2 * self.nv

    @functools.cached_property
    def restarts_exactly(self) -> bool:
        """Whether a rollout restarted from a recorded full state continues the recorded simulation bit
        for bit, because no constraint can ever be active (constraints disabled, or no limits, equality,
        friction loss, flex, and no contact possible: contacts off, or no two geoms that could collide) or
        the solver's warmstart is off: the warmstart is the one thing a step reads that a full physics state
        does not hold. A conservative test of the model alone."""
        m, flags = self.model, int(self.model.opt.disableflags)
        if self._sleeps:
            return False
        if flags & int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT) or flags & int(mujoco.mjtDisableBit.mjDSBL_WARMSTART):
            return True
        return bool(self._only_limits_and_contacts and not np.any(m.jnt_limited) and not self._may_touch)

    @functools.cached_property
    def _sleeps(self) -> bool:
        """Whether trees may sleep: which trees sleep, and since when, is not part of a full physics state."""
        sleep = getattr(mujoco.mjtEnableBit, "mjENBL_SLEEP", None)
        return sleep is not None and bool(int(self.model.opt.enableflags) & int(sleep))

    @functools.cached_property
    def _only_limits_and_contacts(self) -> bool:
        """Whether joint limits and contacts are the only constraints the model can have (no equality, flex,
        tendon limit or friction loss)."""
        m = self.model
        return bool(m.neq == 0 and getattr(m, "nflex", 0) == 0 and not np.any(m.tendon_limited)
                    and not np.any(m.dof_frictionloss) and not np.any(m.tendon_frictionloss))

    @functools.cached_property
    def _limit_only(self) -> bool:
        """Whether joint limits of hinge and slide joints are the only constraints that can ever be active,
        and one physics step per control step: then which constraints a control step has is fixed by its
        start state (see :meth:`restarts_exactly_at`)."""
        m = self.model
        if self.substeps != 1 or self._sleeps:
            return False
        hinge_slide = np.isin(m.jnt_type, [int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)])
        return bool(self._only_limits_and_contacts and not self._may_touch
                    and np.all(hinge_slide[m.jnt_limited.astype(bool)]))

    def restarts_exactly_at(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool for states x (N, nq+nv): whether one control step restarted from x (a full physics state
        without the solver's warmstart) ends bit for bit where the recorded simulation did. True everywhere
        when :attr:`restarts_exactly`; for a model whose only constraints are hinge / slide joint limits, with
        one physics step per control step, True where no limit is active at x (MuJoCo activates a limit when
        its distance is below the joint's margin): a step without constraint rows never reads the warmstart.
        False elsewhere."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if self.restarts_exactly:
            return np.ones(x.shape[0], bool)
        if not self._limit_only:
            return np.zeros(x.shape[0], bool)
        m = self.model
        if int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_LIMIT):  # (constraints off: restarts_exactly)
            return np.ones(x.shape[0], bool)
        inside = np.ones(x.shape[0], bool)
        for j in np.flatnonzero(m.jnt_limited):
            q = x[:, m.jnt_qposadr[j]]
            low, high = m.jnt_range[j]
            inside &= (q - low > m.jnt_margin[j]) & (high - q > m.jnt_margin[j])
        return inside

    @functools.cached_property
    def _may_touch(self) -> bool:
        """Whether any contact can happen: contacts enabled, and an explicit pair, or two geoms whose contype /
        conaffinity match on different rigid bodies that MuJoCo does not filter (a body and its parent, unless
        the parent is the world or parent filtering is off). Conservative: exclusions are not read."""
        m = self.model
        flags = int(m.opt.disableflags)
        if flags & (int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)):
            return False  # (without the constraint solver a contact exerts no force)
        if m.npair > 0:
            return True
        match = (m.geom_contype[:, None] & m.geom_conaffinity[None, :]) | (m.geom_conaffinity[:, None] & m.geom_contype[None, :])
        weld = m.body_weldid[m.geom_bodyid]
        parent = m.body_weldid[m.body_parentid[weld]]
        filtered = weld[:, None] == weld[None, :]
        if not flags & int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT):
            family = (weld[:, None] == parent[None, :]) | (parent[:, None] == weld[None, :])
            filtered |= family & (weld[:, None] != 0) & (weld[None, :] != 0)
        return bool(np.any(match.astype(bool) & ~filtered))

    @functools.cached_property
    def _uniform_world(self) -> bool:
        """Whether nothing in the model can see where a floating base is or which way it faces, except through
        its joints: no contact can happen, no equality, flex, plugin or spatial tendon, no site / body /
        slider-crank transmission."""
        m = self.model
        site_like = [int(mujoco.mjtTrn.mjTRN_SITE), int(mujoco.mjtTrn.mjTRN_BODY), int(mujoco.mjtTrn.mjTRN_SLIDERCRANK)]
        spatial = bool(np.any(m.wrap_type[:m.nwrap] != int(mujoco.mjtWrap.mjWRAP_JOINT))) if m.nwrap else False
        return not (self._may_touch or m.neq or getattr(m, "nflex", 0) or getattr(m, "nplugin", 0) or spatial
                    or np.any(np.isin(m.actuator_trntype, site_like)))

    @functools.cached_property
    def _actuated_joints(self) -> tuple[frozenset[int], frozenset[int]]:
        """(joints some actuator drives, those of them driven by an actuator whose gain or bias has a length
        term: a position servo, a muscle). A motor's force does not depend on where the joint is."""
        m = self.model
        fixed, affine = int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE)
        no_bias, affine_bias = int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE)
        driven, by_length = set(), set()
        for a in range(m.nu):
            if m.actuator_trntype[a] in (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT)):
                j = int(m.actuator_trnid[a, 0])
                driven.add(j)
                gain, bias = int(m.actuator_gaintype[a]), int(m.actuator_biastype[a])
                gain_ok = gain == fixed or (gain == affine and m.actuator_gainprm[a, 1] == 0)
                bias_ok = bias == no_bias or (bias == affine_bias and m.actuator_biasprm[a, 1] == 0)
                if not (gain_ok and bias_ok):
                    by_length.add(j)
        return frozenset(driven), frozenset(by_length)

    def _free_to_move(self, j: int) -> bool:
        """Whether joint j is unlimited, without stiffness or friction loss, in no tendon and driven by no
        actuator whose force depends on its length (in a uniform world, these are all that could tie the
        dynamics to its position; a free joint's friction loss counts on its translation only)."""
        m = self.model
        dof = int(m.jnt_dofadr[j])
        ndof = 3 if int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)) else 1
        in_tendon = {int(m.wrap_objid[w]) for w in range(m.nwrap)}  # every wrap is a joint in a uniform world
        return not (m.jnt_limited[j] or m.jnt_stiffness[j] != 0 or np.any(m.dof_frictionloss[dof:dof + ndof])
                    or j in in_tendon or j in self._actuated_joints[1])

    @functools.cached_property
    def ignorable_coordinates(self) -> tuple[int, ...]:
        """Tangent indices of position coordinates the dynamics provably do not depend on (cyclic coordinates):
        the translations of a free-floating base in a uniform world, i.e. slide joints of a body attached to
        the world and preceded on it only by slides, and a free joint's translation, when nothing can see
        where the body is: no contacts (disabled, or no geom pair can collide), no equality constraints,
        flex, spatial tendons, plugins or site / body / slider-crank transmissions, and the joint itself
        unlimited, without stiffness or friction loss, not in a tendon and driven by no actuator whose force
        depends on its length (motors may drive it).
        Gravity, wind and the fluid model are the same everywhere. Perturbing such a coordinate by d shifts
        the next state by d in that coordinate only, so its column of A_t is the unit vector up to rounding
        (docs/design-ilqr.md): identification need not perturb it. A conservative test of the model alone;
        () when in doubt."""
        m = self.model
        if not self._uniform_world:
            return ()
        out = []
        for j in range(m.njnt):
            body, kind = int(m.jnt_bodyid[j]), int(m.jnt_type[j])
            if m.body_parentid[body] != 0 or not self._free_to_move(j):
                continue
            if any(int(m.jnt_type[k]) != int(mujoco.mjtJoint.mjJNT_SLIDE) for k in range(m.body_jntadr[body], j)):
                continue
            dof = int(m.jnt_dofadr[j])
            if kind == int(mujoco.mjtJoint.mjJNT_SLIDE):
                out.append(dof)
            elif kind == int(mujoco.mjtJoint.mjJNT_FREE):
                out.extend(range(dof, dof + 3))
        return tuple(out)

    @functools.cached_property
    def planar_rotation(self) -> "PlanarRotation | None":
        """The rotation symmetry of a planar floating base, if the model provably has one: a body attached to
        the world whose first joints are two ignorable slides along orthogonal axes and a hinge about the axis
        normal to both, free to move (as the slides), with every joint of the model in that body's subtree,
        gravity and wind along the hinge axis (or zero), no actuator on the slides and the same damping and
        armature on both (an isotropic base). Then turning the whole system about the hinge axis turns its
        motion with it, which gives the hinge's column of A_t from the others (:class:`PlanarRotation`).
        None when in doubt."""
        m = self.model
        ignorable = set(self.ignorable_coordinates)
        slide, hinge = int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)
        for body in range(1, m.nbody):
            first, count = int(m.body_jntadr[body]), int(m.body_jntnum[body])
            if m.body_parentid[body] != 0 or count < 3:
                continue
            s1, s2, h = first, first + 1, first + 2
            if [int(m.jnt_type[j]) for j in (s1, s2, h)] != [slide, slide, hinge]:
                continue
            d1, d2, dh = (int(m.jnt_dofadr[j]) for j in (s1, s2, h))
            if not {d1, d2} <= ignorable or not self._free_to_move(h):
                continue
            if not np.all(m.body_rootid[m.jnt_bodyid] == body):
                continue  # a joint outside the base's subtree would not turn with it
            if {s1, s2} & self._actuated_joints[0]:
                continue  # a force along a world axis does not turn with the base
            if m.dof_damping[d1] != m.dof_damping[d2] or m.dof_armature[d1] != m.dof_armature[d2]:
                continue
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, m.body_quat[body])
            rot = rot.reshape(3, 3)
            a1, a2, n = (rot @ (m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])) for j in (s1, s2, h))
            if max(abs(a1 @ a2), abs(n @ a1), abs(n @ a2)) > 1e-9:
                continue
            if any(np.linalg.norm(np.cross(v, n)) > 1e-9 * max(1.0, float(np.linalg.norm(v)))
                   for v in (self._gravity, m.opt.wind)):
                continue
            axes = (a1, a2)
            generator = np.array([[axes[i] @ np.cross(n, axes[k]) for k in range(2)] for i in range(2)])
            return PlanarRotation(slides=(d1, d2), slide_qpos=(int(m.jnt_qposadr[s1]), int(m.jnt_qposadr[s2])),
                                  hinge=dh, generator=generator, nq=m.nq, nv=m.nv)
        return None

    @functools.cached_property
    def _gravity(self) -> np.ndarray:
        """The gravity the simulation applies (zero when the model disables it)."""
        if int(self.model.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
            return np.zeros(3)
        return np.array(self.model.opt.gravity, dtype=float)

    @functools.cached_property
    def free_rotation(self) -> "FreeRotation | None":
        """The rotation symmetry of a free-floating base in empty space, if the model provably has one: a body
        attached to the world by a free joint whose translation is ignorable, with every joint of the model in
        that body's subtree, no gravity and no wind, no actuator on the free joint (its forces act along world
        axes) and the same damping and armature on its three translations. Then turning the whole system
        about any axis turns its motion with it, which gives the three rotation columns of A_t from the
        others (:class:`FreeRotation`). None when in doubt."""
        m = self.model
        ignorable = set(self.ignorable_coordinates)
        if np.any(self._gravity != 0) or np.any(m.opt.wind != 0):
            return None
        for j in range(m.njnt):
            body, dof = int(m.jnt_bodyid[j]), int(m.jnt_dofadr[j])
            if int(m.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_FREE) or m.body_parentid[body] != 0:
                continue
            if not set(range(dof, dof + 3)) <= ignorable or int(m.body_jntnum[body]) != 1:
                continue
            if not np.all(m.body_rootid[m.jnt_bodyid] == body) or j in self._actuated_joints[0]:
                continue
            if np.ptp(m.dof_damping[dof:dof + 3]) != 0 or np.ptp(m.dof_armature[dof:dof + 3]) != 0:
                continue
            return FreeRotation(dof=dof, qpos=int(m.jnt_qposadr[j]), nq=m.nq, nv=m.nv)
        return None

    @property
    def rotation_symmetry(self) -> "PlanarRotation | FreeRotation | None":
        """The model's rotation symmetry that the identification uses: a planar base's turn, or a free base's
        three turns in empty space; None if it has neither."""
        return self.planar_rotation or self.free_rotation

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> "MujocoSystem":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    def _open_loop(self, what: str, model: mujoco.MjModel, datas: list[mujoco.MjData], initial_full: np.ndarray,
                   ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(state, sensordata) of ``mujoco.rollout`` on threads where a MuJoCo error raises
        (:mod:`d2c.rollout_threads`), the error as :class:`MujocoError` about ``what``."""
        if self._pool is None:
            self._pool = ThreadedRollout(self.nthread)
        try:
            return self._pool.rollout(model, datas, initial_full, ctrl)
        except mujoco.FatalError as exc:
            raise MujocoError(what, str(exc), self.model) from None

    # ---------------------------------------------------------------- states
    def full_state(self, x: np.ndarray) -> np.ndarray:
        """Full physics states (..., nstate) for states x (..., nq+nv) at time 0."""
        x = np.asarray(x, dtype=float)
        return self.with_x(np.broadcast_to(self._template, x.shape[:-1] + (self.nstate,)), x)

    def with_x(self, full: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Copies of full states (..., nstate) with qpos and qvel replaced by x (..., nq+nv).

        Everything else (time, actuator activations, mocap, ...) is kept, so a
        rollout can restart mid-trajectory from a perturbed state.
        """
        x = np.asarray(x, dtype=float)
        out = np.broadcast_to(full, x.shape[:-1] + (self.nstate,)).copy()
        out[..., self._qpos_at : self._qpos_at + self.nq] = x[..., : self.nq]
        out[..., self._qvel_at : self._qvel_at + self.nv] = x[..., self.nq :]
        return out

    def state_of(self, full: np.ndarray) -> np.ndarray:
        """States x (..., nq+nv) of full physics states (..., nstate)."""
        return np.concatenate(
            [full[..., self._qpos_at : self._qpos_at + self.nq], full[..., self._qvel_at : self._qvel_at + self.nv]],
            axis=-1,
        )

    def diff(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """Tangent-space difference dx = x (-) x_ref, shape (..., 2 nv)."""
        x = np.asarray(x, dtype=float)
        x_ref = np.broadcast_to(np.asarray(x_ref, dtype=float), x.shape)
        nq = self.nq
        if self.has_quaternions:
            return tangent.diff(self.model, x, x_ref, self._tangent_size(x.shape))
        return np.concatenate([x[..., :nq] - x_ref[..., :nq], x[..., nq:] - x_ref[..., nq:]], axis=-1)

    def add(self, x_ref: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """Tangent-space sum x = x_ref (+) dx (quaternions stay unit)."""
        dx = np.asarray(dx, dtype=float)
        x_ref = np.broadcast_to(np.asarray(x_ref, dtype=float), dx.shape[:-1] + (self.nq + self.nv,))
        nq, nv = self.nq, self.nv
        if self.has_quaternions:
            return tangent.add(self.model, x_ref, dx, self._tangent_size(dx.shape))
        return np.concatenate([x_ref[..., :nq] + dx[..., :nv], x_ref[..., nq:] + dx[..., nv:]], axis=-1)

    def _tangent_size(self, shape: tuple[int, ...]) -> int:
        # what d2c._jit decides compiled-or-interpreted on: an identification's states
        # (about T (nx + nu) of them) times nx + nu make a problem size T (nx + nu)^2
        return int(np.prod(shape[:-1], dtype=np.int64)) * (self.nx + self.nu)

    # -------------------------------------------------------------- rollouts
    def _diverged(self, t0: np.ndarray, times: np.ndarray, dt: float, *arrays: np.ndarray) -> np.ndarray:
        """(N,) True where a rollout blew up: NaN/Inf in any of ``arrays`` (N, ...),
        or a clock ``times`` (N, steps) that does not advance from ``t0`` (N,)
        by exactly ``dt`` per step (MuJoCo resets an unstable simulation to
        qpos0 with time 0 and carries on)."""
        expected = t0[:, None] + dt * np.arange(1, times.shape[1] + 1)
        diverged = np.any(np.abs(times - expected) > 1e-6 * (1.0 + np.abs(expected)), axis=1)
        for a in arrays:
            diverged |= ~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
        return diverged

    def rollout_full(self, initial_full: np.ndarray, controls: np.ndarray, check: bool = True) -> Rollouts:
        """Open-loop rollouts from full physics states.

        Args:
            initial_full: (N, nstate) or (nstate,) initial full states.
            controls: (N, T, nu) or (T, nu) controls, one per control step.
            check: raise if any rollout diverged; with False, callers read
                ``Rollouts.diverged`` and decide (e.g. reject a line-search step).

        Returns:
            Rollouts with x, sensordata and full of shape (N, T+1, ...).

        Raises:
            SimulationDiverged: a state became NaN/Inf or MuJoCo flagged instability.
            MujocoError: MuJoCo raised an error (also with ``check=False``).
        """
        controls = np.asarray(controls, dtype=float)
        if controls.ndim == 2:
            controls = controls[None]
        if controls.ndim != 3 or controls.shape[2] != self.nu:
            raise ValueError(f"controls must have shape (N, T, {self.nu}), got {controls.shape}")
        n, horizon, _ = controls.shape
        initial_full = np.asarray(initial_full, dtype=float)
        if initial_full.ndim == 1:
            initial_full = initial_full[None]
        initial_full = np.ascontiguousarray(np.broadcast_to(initial_full, (n, self.nstate)))
        s = self.substeps
        # One extra physics step at the end: sensors are computed before each
        # step's integration, so that step's sensor data is the one *at* x_T.
        ctrl = np.empty((n, horizon * s + 1, self.nu))
        ctrl[:, : horizon * s] = np.repeat(controls, s, axis=1)
        ctrl[:, -1] = controls[:, -1] if horizon else 0.0
        state, sensordata = self._open_loop("an open-loop rollout", self.model, self._thread_data, initial_full, ctrl)
        full = np.empty((n, horizon + 1, self.nstate))
        full[:, 0] = initial_full
        full[:, 1:] = state[:, s - 1 : horizon * s : s]
        sens = sensordata[:, 0 : horizon * s + 1 : s]
        diverged = self._diverged(initial_full[:, 0], state[:, :, 0], self.model.opt.timestep, full, sens)
        if check and diverged.any():
            raise SimulationDiverged(
                f"simulation diverged in {int(diverged.sum())} of {n} rollouts (NaN/Inf or MuJoCo instability); "
                "reduce the timestep, the control limits or the initial controls",
                count=int(diverged.sum()),
            )
        return Rollouts(x=self.state_of(full), sensordata=sens, full=full, diverged=diverged)

    def step(self, initial_full: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States x (N, nq+nv) one control step after full states (N, nstate) under controls u (N, nu).

        The one-step rollouts of identification: only the end states are
        kept, and sensors are off (a copy of the model), which halves the
        physics on the suite models.

        Raises:
            SimulationDiverged: as :meth:`rollout_full`.
        """
        x, diverged = self.step_flagged(initial_full, u)
        if diverged.any():
            raise SimulationDiverged(
                f"simulation diverged in {int(diverged.sum())} of {len(diverged)} one-step rollouts (NaN/Inf or "
                "MuJoCo instability); reduce the timestep or the control limits", count=int(diverged.sum()),
            )
        return x

    def step_flagged(self, initial_full: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`step`, but diverged rollouts are flagged ((N,) bool), not raised (a
        :class:`MujocoError` still is)."""
        initial_full = np.ascontiguousarray(initial_full, dtype=float)
        u = np.asarray(u, dtype=float)
        n, s = u.shape[0], self.substeps
        ctrl = np.ascontiguousarray(np.broadcast_to(u[:, None, :], (n, s, self.nu)))
        state, _ = self._open_loop("a one-step rollout (identification)", self._model_nosensor, self._nosensor_data,
                                   initial_full, ctrl)
        end = state[:, -1]
        diverged = self._diverged(initial_full[:, 0], state[:, :, 0], self.model.opt.timestep, end)
        return self.state_of(end), diverged

    def closed_loop(
        self, initial_full: np.ndarray, u_ff: np.ndarray, K: np.ndarray | None, x_ref: np.ndarray,
        low: np.ndarray, high: np.ndarray, group: np.ndarray | None = None,
    ) -> tuple[Rollouts, np.ndarray]:
        """Rollouts under u_t = clip(u_ff[i, t] + K_t (x_t (-) x_ref_t), low, high).

        Args:
            initial_full: (N, nstate) or (nstate,) initial full states.
            u_ff: (N, T, nu) feedforward controls; K: (T, nu, nx) gains or None
                (open loop); x_ref: (T, nq+nv); low, high: (nu,) limits.
            group: (N,) law indices; then K (G, T, nu, nx) and x_ref (G, T, nq+nv)
                are stacks and rollout i follows K[group[i]], x_ref[group[i]].

        Returns:
            The rollouts (as :meth:`rollout_full` with ``check=False``) and the
            controls applied, (N, T, nu). Runs compiled, see
            :mod:`d2c.feedback_rollout`.

        Raises:
            MujocoError: MuJoCo raised an error in one of the rollouts.
        """
        if self._feedback is None:
            # Imported here: numba, libmujoco's C symbols and the compiled kernel
            # load on the first closed loop, not with this module.
            from d2c.feedback_rollout import FeedbackRollout

            self._feedback = FeedbackRollout(self.model, self.substeps, self.nthread, self.nq, self.nv, self.nstate,
                                             self._qpos_at, self._qvel_at, self.has_quaternions)
        full, u, sens, warned, error = self._feedback(initial_full, u_ff, K, x_ref, low, high, group)
        if error is not None:
            raise MujocoError("a closed-loop rollout", error[1], self.model, step=error[0])
        diverged = self._diverged(full[:, 0, 0], full[:, 1:, 0], self.control_dt, full, sens) | warned
        return Rollouts(x=self.state_of(full), sensordata=sens, full=full, diverged=diverged), u

    def rollout(self, x0: np.ndarray, controls: np.ndarray, check: bool = True) -> Rollouts:
        """Open-loop rollouts from states x0 ((N or 1, nq+nv)) at time 0."""
        return self.rollout_full(self.full_state(np.atleast_2d(x0)), controls, check=check)

    def sensors(self, x: np.ndarray) -> np.ndarray:
        """Sensor data at states x (..., nq+nv), computed the same way as in rollouts."""
        x = np.asarray(x, dtype=float)
        flat = x.reshape(-1, x.shape[-1])
        out = np.empty((flat.shape[0], self.nsensordata))
        d = self._data
        for i, xi in enumerate(flat):
            mujoco.mj_setState(self.model, d, self.full_state(xi), FULL)
            mujoco.mj_forward(self.model, d)
            out[i] = d.sensordata
        return out.reshape(x.shape[:-1] + (self.nsensordata,))
