"""A task: a model, a horizon, a start state, control limits, a cost and feedback weights.

:func:`build_task` turns a task dictionary (the format: :mod:`d2c.taskspec`)
and an ``mujoco.MjSpec`` into a :class:`Task`. The spec is compiled through its
own standalone XML, so the model that is trained on is exactly the ``model.xml``
a run directory holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from d2c.cost import Cost, PositionTerm
from d2c.system import MujocoSystem
from d2c.taskspec import (
    OBJECT_TYPES,
    FeedbackWeights,
    PositionSpec,
    TaskError,
    TaskSettings,
    check_keys,
    read_settings,
)

__all__ = ["COST_SENSOR_PREFIX", "FeedbackWeights", "Task", "TaskError", "build_task", "strip_cost_sensors"]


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
        cost: the open-loop cost (its ``R`` weighs the controls of the trajectory optimisation).
        feedback: the LQR weights of the closed-loop design.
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
    feedback: FeedbackWeights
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
            "feedback": self.feedback.to_json(),
            "init_noise": self.init_noise,
            "seed": seed,
            "config": self.config,
        }


# ----------------------------------------------------------------- building
# Sensors with this prefix are the cost's own; build_task (re)adds them.
COST_SENSOR_PREFIX = "d2c_cost_"
# A body's position is its frame's origin (xpos, mjOBJ_XBODY), not its centre of mass (xipos).
_SENSOR_OBJ = {"site": mujoco.mjtObj.mjOBJ_SITE, "geom": mujoco.mjtObj.mjOBJ_GEOM, "body": mujoco.mjtObj.mjOBJ_XBODY}


def strip_cost_sensors(spec: mujoco.MjSpec) -> None:
    """Remove d2c's own cost sensors (e.g. from a run directory's model.xml)."""
    for s in list(spec.sensors):
        if s.name.startswith(COST_SENSOR_PREFIX):
            spec.delete(s)


def build_task(spec: mujoco.MjSpec, config: dict[str, Any], name: str | None = None, where: str = "task") -> Task:
    """Build a Task from an (edited) model spec and a task dictionary.

    Args:
        spec: the model; not changed (the cost sensors go into a copy).
        config: the task dictionary (see :mod:`d2c.taskspec`).
        name: task name if ``config`` has none.
        where: how to name the source in error messages (e.g. a file path).

    Raises:
        TaskError: with a message that names the offending key and the fix.
    """
    check_keys(config, where)
    work = _working_copy(spec, where)
    # Compile once to learn names and the timestep; sensors come after.
    probe = _compile(work, where)
    settings = read_settings(config, probe, name, where)
    sensor_names = add_cost_sensors(work, settings.positions)
    xml = work.to_xml()
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except Exception as exc:
        raise TaskError(f"{where}: the edited model does not compile: {exc}".replace("\n", " ")) from None
    return Task(
        name=settings.name,
        xml=xml,
        model=model,
        horizon=settings.horizon,
        substeps=settings.substeps,
        x0=settings.x0,
        control_low=settings.control_low,
        control_high=settings.control_high,
        cost=build_cost(model, settings, sensor_names),
        feedback=settings.feedback,
        init_noise=settings.init_noise,
        description=settings.description,
        config=json.loads(json.dumps(config, default=_jsonable)),
    )


# The element lists of a spec that MjSpec.copy() must carry over whole.
_ELEMENTS = ("bodies", "joints", "geoms", "sites", "cameras", "lights", "frames", "actuators", "sensors", "tendons",
             "equalities", "excludes", "pairs", "keys", "numerics", "texts", "tuples", "materials", "meshes",
             "textures", "hfields", "skins", "flexes", "plugins")


def _element_counts(spec: mujoco.MjSpec) -> dict[str, int]:
    counts = {kind: len(getattr(spec, kind)) for kind in _ELEMENTS}
    counts["sensors"] = sum(not s.name.startswith(COST_SENSOR_PREFIX) for s in spec.sensors)
    return counts


def _working_copy(spec: mujoco.MjSpec, where: str) -> mujoco.MjSpec:
    """A copy of ``spec`` without d2c's cost sensors, for build_task to edit."""
    work = spec.copy()
    # A model saved by d2c (run directory, export) already has cost sensors.
    strip_cost_sensors(work)
    before, after = _element_counts(spec), _element_counts(work)
    if before != after:
        # copy() silently drops elements whose references do not resolve (e.g. an
        # actuator on a missing joint), where compiling fails: report MuJoCo's error.
        _compile(spec, where)
        lost = ", ".join(k for k in _ELEMENTS if before[k] != after[k])
        raise TaskError(f"{where}: the model does not compile: MuJoCo could not copy its {lost}")
    return work


def _compile(spec: mujoco.MjSpec, where: str) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:  # mujoco raises ValueError with its own message
        raise TaskError(f"{where}: the model does not compile: {exc}".replace("\n", " ")) from None


def add_cost_sensors(spec: mujoco.MjSpec, positions: list[PositionSpec]) -> list[tuple[str, str | None]]:
    """Add a ``framepos`` sensor per position term (batched rollouts record sensors; an axis term: a
    ``framequat``), and one for the object a relative term is measured from; their names (the reference's:
    None for a world position)."""

    def add(name: str, stype: mujoco.mjtSensor, kind: str, objname: str) -> str:
        spec.add_sensor(name=name, type=stype, objtype=_SENSOR_OBJ[kind], objname=objname)
        return name

    names = []
    for k, term in enumerate(positions):
        # an orientation term reads the object's frame quaternion
        stype, tag = ((mujoco.mjtSensor.mjSENS_FRAMEQUAT, "quat_") if term.axis is not None
                      else (mujoco.mjtSensor.mjSENS_FRAMEPOS, ""))
        sname = add(f"{COST_SENSOR_PREFIX}{k}_{tag}{term.kind}_{term.name}", stype, term.kind, term.name)
        rname = None if term.relative_to is None else add(
            f"{COST_SENSOR_PREFIX}{k}_ref_{term.relative_kind}_{term.relative_to}", mujoco.mjtSensor.mjSENS_FRAMEPOS,
            term.relative_kind, term.relative_to)
        names.append((sname, rname))
    return names


def build_cost(model: mujoco.MjModel, settings: TaskSettings, sensor_names: list[tuple[str, str | None]]) -> Cost:
    """The open-loop cost on ``model``, whose sensors ``sensor_names`` (of :func:`add_cost_sensors`) serve
    the position terms."""
    positions = []
    for term, (sname, rname) in zip(settings.positions, sensor_names):
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, sname)
        relative = {}
        if rname is not None:
            rid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, rname)
            relative = {"ref_kind": term.relative_kind, "ref_name": term.relative_to,
                        "ref_id": mujoco.mj_name2id(model, OBJECT_TYPES[term.relative_kind], term.relative_to),
                        "ref_sensor_adr": int(model.sensor_adr[rid])}
        positions.append(
            PositionTerm(
                name=term.name,
                kind=term.kind,
                obj_id=mujoco.mj_name2id(model, OBJECT_TYPES[term.kind], term.name),
                sensor_adr=int(model.sensor_adr[sid]),
                target=term.target,
                running=term.running,
                terminal=term.terminal,
                axis=term.axis,
                **relative,
            )
        )
    return Cost(model=model, R=settings.control_weight, joints=settings.joints, positions=positions)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
