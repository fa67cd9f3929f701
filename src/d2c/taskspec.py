"""The task dictionary: its format, and checking it into a plain validated record.

Every task, built-in or from a user's file, is described by the same plain
dictionary (the TOML task-file format, see the README's "Your own model"):

    name, horizon, control_dt, [initial] qpos/qvel, [limits] low/high,
    [cost] control + [[cost.term]] (kind joint | site | body | geom),
    [feedback] Q/R/QT, init_noise

Checking happens in two steps, because most values can only be judged against
the model (vector lengths, joint names, the timestep): :func:`check_keys` needs
no model, :func:`read_settings` takes the compiled model and returns a
:class:`TaskSettings`. Every failure is a :class:`TaskError` whose message names
the offending key and the fix. :mod:`d2c.task` turns the record into a Task.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from d2c.cost import JointTerm


class TaskError(ValueError):
    """A task definition that cannot be used; the message says what to change."""


@dataclass(frozen=True, eq=False)
class FeedbackWeights:
    """LQR weights of the closed-loop (feedback) design, ``[feedback]`` in a task file.

    Not the open-loop cost: that is ``Task.cost``, whose ``R`` weighs the controls
    of the trajectory optimisation.

    Attributes:
        Q: (nx, nx) running state weight.
        R: (nu, nu) control weight, positive definite (the Riccati recursion inverts it).
        QT: (nx, nx) terminal state weight.
    """

    Q: np.ndarray
    R: np.ndarray
    QT: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {"Q": self.Q.tolist(), "R": self.R.tolist(), "QT": self.QT.tolist()}


@dataclass(frozen=True)
class PositionSpec:
    """A checked site/body/geom cost term, before it has a sensor to read."""

    kind: str  # "site" | "body" | "geom"
    name: str
    target: tuple[float, ...]
    running: float
    terminal: float
    # the object the position is measured from (None: the world origin), and its kind
    relative_to: str | None = None
    relative_kind: str | None = None
    # an orientation term: the object's own axis (unit), to point along the (unit) world direction target
    axis: tuple[float, float, float] | None = None


@dataclass(eq=False)
class TaskSettings:
    """Everything a task dictionary says, checked against the model it names."""

    name: str
    horizon: int
    substeps: int
    x0: np.ndarray
    control_low: np.ndarray
    control_high: np.ndarray
    control_weight: np.ndarray  # (nu, nu) R of the open-loop cost
    joints: list[JointTerm]
    positions: list[PositionSpec]
    feedback: FeedbackWeights
    init_noise: float
    description: str


# ------------------------------------------------------------- keys (no model)
KNOWN_KEYS = {"name", "model", "horizon", "control_dt", "initial", "limits", "cost", "feedback", "init_noise", "description"}
# Keys of the sub-tables; a misspelt key (e.g. "teminal") must not be silently ignored.
TABLE_KEYS = {
    "initial": {"qpos", "qvel"},
    "limits": {"low", "high"},
    "cost": {"control", "term"},
    "feedback": {"Q", "R", "QT"},
}
TERM_KEYS = {
    "joint": {"kind", "name", "target", "running", "terminal", "velocity_running", "velocity_terminal"},
    "site": {"kind", "name", "target", "running", "terminal", "relative_to", "relative_kind", "axis"},
}
TERM_KEYS["body"] = TERM_KEYS["geom"] = TERM_KEYS["site"]


def close_matches(name: str, options: list[str]) -> str:
    """The end of an "unknown name" message: near misses, else the known names."""
    near = difflib.get_close_matches(name, options, n=3, cutoff=0.4)
    if near:
        return "did you mean " + ", ".join(repr(n) for n in near) + "?"
    return "known: " + (", ".join(repr(o) for o in options[:12]) or "none") + ("" if len(options) <= 12 else ", ...")


def _table(config: dict, key: str, where: str) -> dict:
    value = config.get(key, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TaskError(f"{where}: {key} must be a table ([{key}] with keys {', '.join(sorted(TABLE_KEYS[key]))}), got {value!r}")
    unknown = sorted(set(value) - TABLE_KEYS[key])
    if unknown:
        raise TaskError(f"{where}: unknown key {key}.{unknown[0]}; {close_matches(unknown[0], sorted(TABLE_KEYS[key]))}")
    return value


def check_keys(config: dict[str, Any], where: str) -> None:
    """Check what needs no model: the keys of the dictionary and its tables, and the horizon."""
    unknown = sorted(set(config) - KNOWN_KEYS)
    if unknown:
        raise TaskError(f"{where}: unknown key {unknown[0]!r}; {close_matches(unknown[0], sorted(KNOWN_KEYS))}")
    horizon = config.get("horizon")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0:
        raise TaskError(f"{where}: horizon must be a whole number > 0, got {horizon!r}")
    for key in ("name", "description"):
        if key in config and not isinstance(config[key], str):
            raise TaskError(f"{where}: {key} must be a string (in quotes), got {config[key]!r}")
    for key in TABLE_KEYS:
        _table(config, key, where)


# ------------------------------------------------------------------- values
def _vector(value: Any, length: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise TaskError(f"{where} must be a list of {length} numbers, got {value!r}") from None
    if arr.size != length:
        raise TaskError(f"{where} has {arr.size} entries but needs {length}; give exactly {length} numbers")
    if not np.all(np.isfinite(arr)):
        raise TaskError(f"{where} holds NaN or Inf; give finite numbers")
    return arr


def _weight_matrix(value: Any, n: int, where: str, positive: bool) -> np.ndarray:
    """A scalar (times identity) or a diagonal list -> (n, n)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        diag = np.full(n, float(value))
    else:
        diag = _vector(value, n, where)
    if positive and np.any(diag <= 0):
        raise TaskError(f"{where} must be positive (it is inverted by the Riccati recursion), got {value!r}")
    if np.any(diag < 0) or not np.all(np.isfinite(diag)):
        raise TaskError(f"{where} must be finite and non-negative, got {value!r}")
    return np.diag(diag)


def _number(table: dict, key: str, where: str, default: float = 0.0) -> float:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TaskError(f"{where}.{key} must be a finite number, got {value!r}")
    if value < 0:
        raise TaskError(f"{where}.{key} must be >= 0 (it weighs a squared error), got {value!r}")
    return float(value)


# --------------------------------------------------------- against the model
def read_settings(config: dict[str, Any], probe: mujoco.MjModel, name: str | None, where: str) -> TaskSettings:
    """The checked contents of ``config`` (which has passed :func:`check_keys`).

    Args:
        config: the task dictionary.
        probe: the model compiled without d2c's cost sensors, for names, sizes
            and the timestep.
        name: task name if ``config`` has none.
        where: how to name the source in error messages (e.g. a file path).
    """
    substeps = _substeps(config, probe, where)
    if probe.nu == 0:
        raise TaskError(f"{where}: the model has no actuators; add an <actuator> for each control input")
    x0 = _start_state(_table(config, "initial", where), probe, where)
    low, high = _control_limits(_table(config, "limits", where), probe, where)
    cost = _table(config, "cost", where)
    control_weight = _weight_matrix(cost.get("control", 0.0), probe.nu, f"{where}: cost.control", positive=False)
    joints, positions = _cost_terms(cost, probe, where)
    feedback = _feedback_weights(_table(config, "feedback", where), probe, where)
    init_noise = config.get("init_noise", 0.0)
    if isinstance(init_noise, bool) or not isinstance(init_noise, (int, float)) or not 0 <= init_noise <= 1:
        raise TaskError(f"{where}: init_noise must be a number in [0, 1], got {init_noise!r}")
    return TaskSettings(
        name=str(config.get("name") or name or "task"),
        horizon=int(config["horizon"]),
        substeps=substeps,
        x0=x0,
        control_low=np.asarray(low, dtype=float),
        control_high=np.asarray(high, dtype=float),
        control_weight=control_weight,
        joints=joints,
        positions=positions,
        feedback=feedback,
        init_noise=float(init_noise),
        description=str(config.get("description", "")),
    )


def _substeps(config: dict, probe: mujoco.MjModel, where: str) -> int:
    """Physics steps per control step: control_dt must be a whole multiple of the timestep."""
    dt = float(probe.opt.timestep)
    control_dt = config.get("control_dt", dt)
    if isinstance(control_dt, bool) or not isinstance(control_dt, (int, float)) or not control_dt > 0:
        raise TaskError(f"{where}: control_dt must be a positive number of seconds, got {control_dt!r}")
    ratio = control_dt / dt
    if not ratio < 2**53:  # beyond (or inf, nan): not a count of timesteps a float can hold
        raise TaskError(f"{where}: control_dt = {control_dt} is {ratio:.3g} model timesteps of {dt:g} s per control "
                        "step; give a control_dt of a few timesteps")
    substeps = round(ratio)
    if substeps < 1 or abs(substeps * dt - control_dt) > 1e-9 * max(1.0, control_dt):
        raise TaskError(
            f"{where}: control_dt = {control_dt} is not a whole multiple of the model timestep {dt}; "
            f"use e.g. {max(1, substeps) * dt:g} or change <option timestep>"
        )
    return int(substeps)


def _start_state(initial: dict, probe: mujoco.MjModel, where: str) -> np.ndarray:
    """(nq + nv,) start state; qpos defaults to the model's qpos0, qvel to rest."""
    qpos = _vector(initial["qpos"], probe.nq, f"{where}: initial.qpos") if "qpos" in initial else probe.qpos0.copy()
    _normalise_quaternions(probe, qpos, f"{where}: initial.qpos")
    qvel = _vector(initial["qvel"], probe.nv, f"{where}: initial.qvel") if "qvel" in initial else np.zeros(probe.nv)
    return np.concatenate([qpos, qvel])


def _normalise_quaternions(model: mujoco.MjModel, qpos: np.ndarray, where: str) -> None:
    """Make the free/ball joint quaternions in qpos unit length, in place.

    Rounded user input (e.g. 0.7071) is normalised; a quaternion far from unit
    length is almost certainly a mistake (e.g. a position in its place).
    """
    for j in range(model.njnt):
        jtype = int(model.jnt_type[j])
        if jtype == int(mujoco.mjtJoint.mjJNT_FREE):
            adr = int(model.jnt_qposadr[j]) + 3
        elif jtype == int(mujoco.mjtJoint.mjJNT_BALL):
            adr = int(model.jnt_qposadr[j])
        else:
            continue
        q = qpos[adr : adr + 4]
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-2:
            name = model.joint(j).name or str(j)
            raise TaskError(
                f"{where}[{adr}:{adr + 4}] is the quaternion (w, x, y, z) of joint {name!r} but has norm {norm:.4g}; "
                "give a unit quaternion, e.g. [1, 0, 0, 0]"
            )
        qpos[adr : adr + 4] = q / norm


def _control_limits(limits: dict, probe: mujoco.MjModel, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) box limits: [limits], else the actuators' ctrlrange."""
    nu = probe.nu
    ctrlrange = probe.actuator_ctrlrange
    limited = probe.actuator_ctrllimited.astype(bool)
    if "low" in limits or "high" in limits:
        low = _vector(limits.get("low"), nu, f"{where}: limits.low")
        high = _vector(limits.get("high"), nu, f"{where}: limits.high")
    else:
        if not limited.all():
            i = int(np.argmin(limited))
            raise TaskError(
                f"{where}: actuator {probe.actuator(i).name or i!r} has no ctrlrange; give [limits] low/high"
            )
        low, high = ctrlrange[:, 0].copy(), ctrlrange[:, 1].copy()
    if np.any(low >= high):
        raise TaskError(f"{where}: limits.low must be below limits.high for every control, got {low} and {high}")
    # MuJoCo clamps ctrl to ctrlrange unless the model disables it (<flag clampctrl="disable"/>).
    clamps = not (int(probe.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL))
    wider = clamps & limited & ((low < ctrlrange[:, 0] - 1e-12) | (high > ctrlrange[:, 1] + 1e-12))
    if wider.any():
        i = int(np.argmax(wider))
        raise TaskError(
            f"{where}: limits for actuator {probe.actuator(i).name or i!r} [{low[i]}, {high[i]}] are wider than its "
            f"ctrlrange [{ctrlrange[i, 0]}, {ctrlrange[i, 1]}], which MuJoCo clamps to; narrow [limits] or widen ctrlrange"
        )
    return low, high


def _feedback_weights(fb: dict, probe: mujoco.MjModel, where: str) -> FeedbackWeights:
    nx, nu = 2 * probe.nv, probe.nu
    return FeedbackWeights(
        Q=_weight_matrix(fb.get("Q", 10.0), nx, f"{where}: feedback.Q", positive=False),
        R=_weight_matrix(fb.get("R", 2.0), nu, f"{where}: feedback.R", positive=True),
        QT=_weight_matrix(fb.get("QT", 100.0), nx, f"{where}: feedback.QT", positive=False),
    )


# ---------------------------------------------------------------- cost terms
# The object types a position term names, for name look-ups.
OBJECT_TYPES = {"site": mujoco.mjtObj.mjOBJ_SITE, "geom": mujoco.mjtObj.mjOBJ_GEOM, "body": mujoco.mjtObj.mjOBJ_BODY}


def _cost_terms(cost: dict, probe: mujoco.MjModel, where: str) -> tuple[list[JointTerm], list[PositionSpec]]:
    """The [[cost.term]] tables, each checked and then looked up in the model, in order."""
    terms = cost.get("term", []) or []
    if isinstance(terms, dict):
        terms = [terms]
    if not isinstance(terms, list):
        raise TaskError(f"{where}: cost.term must be an array of tables ([[cost.term]] ...), got {terms!r}")
    joints: list[JointTerm] = []
    positions: list[PositionSpec] = []
    for k, term in enumerate(terms):
        at = f"{where}: cost.term[{k}]"
        kind = _check_term(term, at)
        if kind == "joint":
            joints.append(_joint_term(term, probe, at))
        else:
            positions.append(_position_spec(term, probe, at))
    return joints, positions


def _check_term(term: Any, at: str) -> str:
    """The term's kind, after checking its keys, name and weights (no model needed)."""
    if not isinstance(term, dict):
        raise TaskError(f"{at} must be a table with kind, name, target and weights, got {term!r}")
    kind = term.get("kind")
    if not isinstance(kind, str) or kind not in TERM_KEYS:
        raise TaskError(f"{at}: kind must be one of joint, site, body, geom; got {kind!r}")
    unknown = sorted(set(term) - TERM_KEYS[kind])
    if unknown:
        raise TaskError(f"{at}: unknown key {unknown[0]!r} for a {kind} term; {close_matches(unknown[0], sorted(TERM_KEYS[kind]))}")
    tname = term.get("name")
    if not isinstance(tname, str) or not tname:
        raise TaskError(f"{at}: a {kind} term needs name = \"<{kind} name in the model>\"")
    weights = [_number(term, w, at) for w in sorted(TERM_KEYS[kind]) if w.endswith(("running", "terminal"))]
    if not any(w > 0 for w in weights):
        raise TaskError(f"{at}: every weight of the {kind} term {tname!r} is 0; give running or terminal > 0 (or drop the term)")
    return kind


def _joint_term(term: dict, probe: mujoco.MjModel, at: str) -> JointTerm:
    tname = term["name"]
    jid = mujoco.mj_name2id(probe, mujoco.mjtObj.mjOBJ_JOINT, tname)
    if jid < 0:
        raise TaskError(f"{at}: no joint named {tname!r}; {close_matches(tname, [probe.joint(i).name for i in range(probe.njnt)])}")
    jtype = int(probe.jnt_type[jid])
    if jtype not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
        raise TaskError(f"{at}: joint {tname!r} is a free or ball joint; joint terms take hinge or slide joints")
    target = term.get("target", 0.0)
    if isinstance(target, bool) or not isinstance(target, (int, float)) or not math.isfinite(target):
        raise TaskError(f"{at}: target must be a finite number for a joint, got {target!r}")
    return JointTerm(
        name=tname,
        qpos_adr=int(probe.jnt_qposadr[jid]),
        dof_adr=int(probe.jnt_dofadr[jid]),
        wrap=jtype == int(mujoco.mjtJoint.mjJNT_HINGE),
        target=float(target),
        running=_number(term, "running", at),
        terminal=_number(term, "terminal", at),
        velocity_running=_number(term, "velocity_running", at),
        velocity_terminal=_number(term, "velocity_terminal", at),
    )


def _unit(v: list, at: str) -> tuple[float, float, float]:
    """A direction of 3 finite numbers, scaled to unit length."""
    arr = _vector(v, 3, at)
    norm = float(np.linalg.norm(arr))
    if not norm > 0:
        raise TaskError(f"{at} is the zero vector; give a direction, e.g. [0, 0, 1]")
    return tuple(float(c) / norm for c in arr)


def _check_object(probe: mujoco.MjModel, kind: str, name: str, at: str, kind_key: str | None = None) -> None:
    """That the model has a ``kind`` named ``name``; else a one-line error with close names, or, given the
    key that sets the kind (``kind_key``), the key to change when an object of another kind has the name."""
    if mujoco.mj_name2id(probe, OBJECT_TYPES[kind], name) < 0:
        other = [k for k in OBJECT_TYPES if mujoco.mj_name2id(probe, OBJECT_TYPES[k], name) >= 0] if kind_key else []
        if other:
            raise TaskError(f"{at}: no {kind} named {name!r}, but a {other[0]} is; add {kind_key} = \"{other[0]}\"")
        count = {"site": probe.nsite, "geom": probe.ngeom, "body": probe.nbody}[kind]
        names = [mujoco.mj_id2name(probe, OBJECT_TYPES[kind], i) or "" for i in range(count)]
        raise TaskError(f"{at}: no {kind} named {name!r}; {close_matches(name, [n for n in names if n])}")


def _position_spec(term: dict, probe: mujoco.MjModel, at: str) -> PositionSpec:
    kind, tname = term["kind"], term["name"]
    _check_object(probe, kind, tname, at)
    ref, ref_kind = term.get("relative_to"), term.get("relative_kind")
    if ref_kind is not None and ref is None:
        raise TaskError(f"{at}: relative_kind without relative_to; add relative_to = \"<name>\" (or drop relative_kind)")
    if ref is not None:
        if not isinstance(ref, str) or not ref:
            raise TaskError(f"{at}: relative_to must be the name of a site, body or geom, got {ref!r}")
        ref_kind = kind if ref_kind is None else ref_kind
        if not isinstance(ref_kind, str) or ref_kind not in OBJECT_TYPES:
            raise TaskError(f"{at}: relative_kind must be one of site, body, geom, got {ref_kind!r}")
        _check_object(probe, ref_kind, ref, at, kind_key="relative_kind")
        if (ref_kind, ref) == (kind, tname):
            raise TaskError(f"{at}: the {kind} {tname!r} is relative_to itself; name another object")
    target = term.get("target")
    axis = term.get("axis")
    if axis is not None:
        if ref is not None:
            raise TaskError(f"{at}: axis and relative_to cannot be combined; an axis term points the object's "
                            "axis along a world direction (drop one)")
        if not isinstance(axis, (list, tuple)) or len(axis) != 3:
            raise TaskError(f"{at}: axis must be 3 numbers (a direction in the {kind}'s own frame), got {axis!r}")
        if not isinstance(target, (list, tuple)) or len(target) != 3:
            raise TaskError(f"{at}: with axis, target must be 3 numbers (the world direction), got {target!r}")
        axis, target = (_unit(v, f"{at}.{key}") for v, key in ((axis, "axis"), (target, "target")))
    if not isinstance(target, (list, tuple)) or len(target) not in (2, 3):
        raise TaskError(f"{at}: target must be 2 (x, y) or 3 (x, y, z) coordinates, got {target!r}")
    _vector(target, len(target), f"{at}.target")
    return PositionSpec(
        kind=kind,
        name=tname,
        target=tuple(float(v) for v in target),
        running=_number(term, "running", at),
        terminal=_number(term, "terminal", at),
        relative_to=ref,
        relative_kind=ref_kind,
        axis=axis,
    )
