"""A task: a model, a horizon, a start state, control limits, a cost and feedback weights.

Every task, built-in or from a user's file, is described by the same plain
dictionary (the TOML task-file format, see the README's "Your own model"):

    name, horizon, control_dt, [initial] qpos/qvel, [limits] low/high,
    [cost] control + [[cost.term]] (kind joint | site | body | geom),
    [feedback] Q/R/QT, init_noise

and :func:`build_task` turns that dictionary and an ``mujoco.MjSpec`` into a
:class:`Task`. The spec is compiled through its own standalone XML, so the
model that is trained on is exactly the ``model.xml`` a run directory holds.
"""

from __future__ import annotations

import difflib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from d2c.cost import Cost, JointTerm, PositionTerm
from d2c.system import MujocoSystem


class TaskError(ValueError):
    """A task definition that cannot be used; the message says what to change."""


@dataclass
class Task:
    """Everything the D2C pipeline needs to know about one control problem.

    Attributes:
        name: task name.
        xml: standalone MJCF text of the model (no includes).
        model: the model compiled from ``xml``.
        horizon: T, the number of control steps.
        substeps: physics steps per control step.
        x0: (nq+nv,) start state.
        control_low, control_high: (nu,) box limits on the controls.
        cost: the open-loop cost.
        Q, R, QT: (nx, nx), (nu, nu), (nx, nx) LQR weights of the feedback design.
        init_noise: std of the random initial controls as a fraction of the
            half-range of the limits (0: start from zero controls).
        config: the dictionary the task was built from (written to task.json).
    """

    name: str
    xml: str
    model: mujoco.MjModel
    horizon: int
    substeps: int
    x0: np.ndarray
    control_low: np.ndarray
    control_high: np.ndarray
    cost: Cost
    Q: np.ndarray
    R: np.ndarray
    QT: np.ndarray
    init_noise: float = 0.0
    description: str = ""
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def control_dt(self) -> float:
        return float(self.model.opt.timestep) * self.substeps

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def nx(self) -> int:
        return 2 * self.model.nv

    def system(self, nthread: int | None = None) -> MujocoSystem:
        return MujocoSystem(self.model, self.substeps, nthread=nthread)

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.control_low, self.control_high)

    def to_json(self, seed: int | None = None) -> dict[str, Any]:
        """The task.json record of a run."""
        return {
            "name": self.name,
            "description": self.description,
            "horizon": self.horizon,
            "substeps": self.substeps,
            "timestep": float(self.model.opt.timestep),
            "control_dt": self.control_dt,
            "nq": self.model.nq,
            "nv": self.model.nv,
            "nu": self.model.nu,
            "x0": self.x0.tolist(),
            "control_low": self.control_low.tolist(),
            "control_high": self.control_high.tolist(),
            "cost": self.config.get("cost", {}),
            "feedback": {"Q": self.Q.tolist(), "R": self.R.tolist(), "QT": self.QT.tolist()},
            "init_noise": self.init_noise,
            "seed": seed,
            "config": self.config,
        }


# ----------------------------------------------------------------- building
def _close(name: str, options: list[str]) -> str:
    near = difflib.get_close_matches(name, options, n=3, cutoff=0.4)
    if near:
        return "did you mean " + ", ".join(repr(n) for n in near) + "?"
    return "known: " + (", ".join(repr(o) for o in options[:12]) or "none") + ("" if len(options) <= 12 else ", ...")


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


_OBJ = {"site": mujoco.mjtObj.mjOBJ_SITE, "geom": mujoco.mjtObj.mjOBJ_GEOM, "body": mujoco.mjtObj.mjOBJ_XBODY}
_KNOWN_KEYS = {"name", "model", "horizon", "control_dt", "initial", "limits", "cost", "feedback", "init_noise", "description"}
# Keys of the sub-tables; a misspelt key (e.g. "teminal") must not be silently ignored.
_TABLE_KEYS = {
    "initial": {"qpos", "qvel"},
    "limits": {"low", "high"},
    "cost": {"control", "term"},
    "feedback": {"Q", "R", "QT"},
}
_TERM_KEYS = {
    "joint": {"kind", "name", "target", "running", "terminal", "velocity_running", "velocity_terminal"},
    "site": {"kind", "name", "target", "running", "terminal"},
}
_TERM_KEYS["body"] = _TERM_KEYS["geom"] = _TERM_KEYS["site"]
# Sensors with this prefix are the cost's own; build_task (re)adds them.
COST_SENSOR_PREFIX = "d2c_cost_"


def _table(config: dict, key: str, where: str) -> dict:
    value = config.get(key, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TaskError(f"{where}: {key} must be a table ([{key}] with keys {', '.join(sorted(_TABLE_KEYS[key]))}), got {value!r}")
    unknown = sorted(set(value) - _TABLE_KEYS[key])
    if unknown:
        raise TaskError(f"{where}: unknown key {key}.{unknown[0]}; {_close(unknown[0], sorted(_TABLE_KEYS[key]))}")
    return value


def strip_cost_sensors(spec: mujoco.MjSpec) -> None:
    """Remove d2c's own cost sensors (e.g. from a run directory's model.xml)."""
    for s in list(spec.sensors):
        if s.name.startswith(COST_SENSOR_PREFIX):
            spec.delete(s)


def build_task(spec: mujoco.MjSpec, config: dict[str, Any], name: str | None = None, where: str = "task") -> Task:
    """Build a Task from an (edited) model spec and a task dictionary.

    Args:
        spec: the model. Position cost terms add ``framepos`` sensors to it.
        config: the task dictionary (see the module docstring).
        name: task name if ``config`` has none.
        where: how to name the source in error messages (e.g. a file path).

    Raises:
        TaskError: with a message that names the offending key and the fix.
    """
    unknown = sorted(set(config) - _KNOWN_KEYS)
    if unknown:
        raise TaskError(f"{where}: unknown key {unknown[0]!r}; {_close(unknown[0], sorted(_KNOWN_KEYS))}")
    name = str(config.get("name") or name or "task")
    horizon = config.get("horizon")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0:
        raise TaskError(f"{where}: horizon must be a whole number > 0, got {horizon!r}")

    initial = _table(config, "initial", where)
    limits = _table(config, "limits", where)
    cost_cfg = _table(config, "cost", where)
    fb = _table(config, "feedback", where)
    # A model saved by d2c (run directory, export) already has cost sensors.
    strip_cost_sensors(spec)

    # Compile once to learn names and the timestep; sensors come after.
    try:
        probe = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with its own message
        raise TaskError(f"{where}: the model does not compile: {exc}".replace("\n", " ")) from None
    dt = float(probe.opt.timestep)
    control_dt = config.get("control_dt", dt)
    if isinstance(control_dt, bool) or not isinstance(control_dt, (int, float)) or not control_dt > 0:
        raise TaskError(f"{where}: control_dt must be a positive number of seconds, got {control_dt!r}")
    substeps = round(control_dt / dt)
    if substeps < 1 or abs(substeps * dt - control_dt) > 1e-9 * max(1.0, control_dt):
        raise TaskError(
            f"{where}: control_dt = {control_dt} is not a whole multiple of the model timestep {dt}; "
            f"use e.g. {max(1, substeps) * dt:g} or change <option timestep>"
        )

    nq, nv, nu = probe.nq, probe.nv, probe.nu
    if nu == 0:
        raise TaskError(f"{where}: the model has no actuators; add an <actuator> for each control input")
    qpos = _vector(initial["qpos"], nq, f"{where}: initial.qpos") if "qpos" in initial else probe.qpos0.copy()
    _normalise_quaternions(probe, qpos, f"{where}: initial.qpos")
    qvel = _vector(initial["qvel"], nv, f"{where}: initial.qvel") if "qvel" in initial else np.zeros(nv)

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

    R = _weight_matrix(cost_cfg.get("control", 0.0), nu, f"{where}: cost.control", positive=False)
    joints: list[JointTerm] = []
    positions: list[tuple[dict, str]] = []
    joint_names = [probe.joint(i).name for i in range(probe.njnt)]
    terms = cost_cfg.get("term", []) or []
    if isinstance(terms, dict):
        terms = [terms]
    if not isinstance(terms, list):
        raise TaskError(f"{where}: cost.term must be an array of tables ([[cost.term]] ...), got {terms!r}")
    for k, term in enumerate(terms):
        at = f"{where}: cost.term[{k}]"
        if not isinstance(term, dict):
            raise TaskError(f"{at} must be a table with kind, name, target and weights, got {term!r}")
        kind = term.get("kind")
        tname = term.get("name")
        if kind in _TERM_KEYS:
            unknown = sorted(set(term) - _TERM_KEYS[kind])
            if unknown:
                raise TaskError(f"{at}: unknown key {unknown[0]!r} for a {kind} term; {_close(unknown[0], sorted(_TERM_KEYS[kind]))}")
            if not isinstance(tname, str) or not tname:
                raise TaskError(f"{at}: a {kind} term needs name = \"<{kind} name in the model>\"")
            weights = [_number(term, w, at) for w in sorted(_TERM_KEYS[kind]) if w.endswith(("running", "terminal"))]
            if not any(w > 0 for w in weights):
                raise TaskError(f"{at}: every weight of the {kind} term {tname!r} is 0; give running or terminal > 0 (or drop the term)")
        if kind == "joint":
            jid = mujoco.mj_name2id(probe, mujoco.mjtObj.mjOBJ_JOINT, str(tname))
            if jid < 0:
                raise TaskError(f"{at}: no joint named {tname!r}; {_close(str(tname), joint_names)}")
            jtype = int(probe.jnt_type[jid])
            if jtype not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise TaskError(f"{at}: joint {tname!r} is a free or ball joint; joint terms take hinge or slide joints")
            target = term.get("target", 0.0)
            if isinstance(target, bool) or not isinstance(target, (int, float)):
                raise TaskError(f"{at}: target must be a number for a joint, got {target!r}")
            joints.append(
                JointTerm(
                    name=str(tname),
                    qpos_adr=int(probe.jnt_qposadr[jid]),
                    dof_adr=int(probe.jnt_dofadr[jid]),
                    wrap=jtype == int(mujoco.mjtJoint.mjJNT_HINGE),
                    target=float(target),
                    running=_number(term, "running", at),
                    terminal=_number(term, "terminal", at),
                    velocity_running=_number(term, "velocity_running", at),
                    velocity_terminal=_number(term, "velocity_terminal", at),
                )
            )
        elif kind in _OBJ:
            obj = mujoco.mjtObj.mjOBJ_BODY if kind == "body" else _OBJ[kind]
            if mujoco.mj_name2id(probe, obj, str(tname)) < 0:
                count = {"site": probe.nsite, "geom": probe.ngeom, "body": probe.nbody}[kind]
                names = [mujoco.mj_id2name(probe, obj, i) or "" for i in range(count)]
                raise TaskError(f"{at}: no {kind} named {tname!r}; {_close(str(tname), [n for n in names if n])}")
            target = term.get("target")
            if not isinstance(target, (list, tuple)) or len(target) not in (2, 3):
                raise TaskError(f"{at}: target must be 2 (x, y) or 3 (x, y, z) coordinates, got {target!r}")
            _vector(target, len(target), f"{at}.target")
            positions.append((term, at))
        else:
            raise TaskError(f"{at}: kind must be one of joint, site, body, geom; got {kind!r}")

    # Position terms read framepos sensors, which batched rollouts record.
    sensor_names = []
    for k, (term, _) in enumerate(positions):
        sname = f"d2c_cost_{k}_{term['kind']}_{term['name']}"
        spec.add_sensor(
            name=sname,
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=_OBJ[term["kind"]],
            objname=str(term["name"]),
        )
        sensor_names.append(sname)
    xml = spec.to_xml()
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except Exception as exc:
        raise TaskError(f"{where}: the edited model does not compile: {exc}".replace("\n", " ")) from None
    position_terms = []
    for (term, at), sname in zip(positions, sensor_names):
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, sname)
        obj = mujoco.mjtObj.mjOBJ_BODY if term["kind"] == "body" else _OBJ[term["kind"]]
        position_terms.append(
            PositionTerm(
                name=str(term["name"]),
                kind=term["kind"],
                obj_id=mujoco.mj_name2id(model, obj, str(term["name"])),
                sensor_adr=int(model.sensor_adr[sid]),
                target=tuple(float(v) for v in term["target"]),
                running=_number(term, "running", at),
                terminal=_number(term, "terminal", at),
            )
        )
    cost = Cost(model=model, R=R, joints=joints, positions=position_terms)

    nx = 2 * nv
    Q = _weight_matrix(fb.get("Q", 10.0), nx, f"{where}: feedback.Q", positive=False)
    Rf = _weight_matrix(fb.get("R", 2.0), nu, f"{where}: feedback.R", positive=True)
    QT = _weight_matrix(fb.get("QT", 100.0), nx, f"{where}: feedback.QT", positive=False)
    init_noise = config.get("init_noise", 0.0)
    if isinstance(init_noise, bool) or not isinstance(init_noise, (int, float)) or not 0 <= init_noise <= 1:
        raise TaskError(f"{where}: init_noise must be a number in [0, 1], got {init_noise!r}")

    return Task(
        name=name,
        xml=xml,
        model=model,
        horizon=int(horizon),
        substeps=int(substeps),
        x0=np.concatenate([qpos, qvel]),
        control_low=np.asarray(low, dtype=float),
        control_high=np.asarray(high, dtype=float),
        cost=cost,
        Q=Q,
        R=Rf,
        QT=QT,
        init_noise=float(init_noise),
        description=str(config.get("description", "")),
        config=json.loads(json.dumps(config, default=_jsonable)),
    )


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


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
