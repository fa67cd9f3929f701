"""Every registered task: builds, is standalone, matches its documented settings."""

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import EXAMPLES, PENDULUM_XML

from d2c import taskfile, tasks
from d2c.task import FeedbackWeights, TaskError, build_task
from d2c.tasks import pendulum, swimmer
from d2c.tasks._suite import load_spec, set_ctrlrange

PAPER = {  # name: (horizon, control_dt, nx, nu, limit)
    "pendulum": (30, 0.1, 2, 1, 10.0),
    "cartpole": (30, 0.1, 4, 1, 12.0),
    "swimmer3": (800, 0.01, 10, 2, 10.0),
    "swimmer6": (900, 0.01, 16, 5, 20.0),
    "swimmer3-fine": (1600, 0.005, 10, 2, 10.0),
    "swimmer6-fine": (1500, 0.006, 16, 5, 20.0),
    "acrobot": (1000, 0.01, 4, 1, 1.0),
    "fish": (600, 0.02, 26, 5, 1.0),
}


def test_registry_has_the_papers_tasks():
    assert set(PAPER) <= set(tasks.names())


@pytest.mark.parametrize("name", tasks.names())
def test_task_builds_and_model_xml_is_standalone(name):
    task = tasks.load(name)
    horizon, dt, nx, nu, limit = PAPER[name]
    assert (task.horizon, task.nx, task.nu) == (horizon, nx, nu)
    assert task.control_dt == pytest.approx(dt)
    np.testing.assert_array_equal(task.control_high, limit)
    np.testing.assert_array_equal(task.control_low, -limit)
    # model.xml loads with plain MuJoCo and is the same model.
    model = mujoco.MjModel.from_xml_string(task.xml)
    assert (model.nq, model.nv, model.nu, model.nsensordata) == (task.model.nq, task.model.nv, task.model.nu, task.model.nsensordata)
    assert model.opt.timestep == task.model.opt.timestep
    np.testing.assert_array_equal(model.actuator_ctrlrange, task.model.actuator_ctrlrange)
    assert "<include" not in task.xml
    # The cost is finite and positive from the start state.
    with task.system(nthread=1) as system:
        out = system.rollout(task.x0, np.zeros((task.horizon, task.nu)))
        assert np.isfinite(task.cost.total(out.x, np.zeros((1, task.horizon, task.nu)), out.sensordata)).all()


def test_pendulum_terminal_error_wraps_the_angle():
    task = tasks.load("pendulum")
    err = task.cost.terminal_error(np.array([[2 * np.pi - 0.3, 0.4], [np.pi, 0.0]]), np.zeros((2, 0)))
    np.testing.assert_allclose(err, [0.5, np.pi])


def test_cartpole_terminal_error_is_norm_of_x_theta_and_rates():
    task = tasks.load("cartpole")
    x = np.array([0.3, 2 * np.pi + 0.4, 0.0, 1.2])
    np.testing.assert_allclose(task.cost.terminal_error(x, np.zeros(0)), np.linalg.norm([0.3, 0.4, 0.0, 1.2]))


@pytest.mark.parametrize("name,target", [("swimmer3", (0.3, -0.4)), ("swimmer6", (0.6, -0.6))])
def test_swimmer_target_geom_sits_at_the_goal_and_error_is_nose_distance(name, target):
    task = tasks.load(name)
    m = task.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.geom("target").xpos[:2], target)
    with task.system(nthread=1) as system:
        sens = system.sensors(task.x0)
    nose = d.geom("nose").xpos[:2]
    assert task.cost.terminal_error(task.x0, sens) == pytest.approx(np.linalg.norm(nose - np.array(target)))


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(TaskError, match="pendulum, cartpole"):
        tasks.load("pendulm")


# ------------------------------------------------------------- build_task
def test_feedback_weights_are_the_lqr_record_of_task_json():
    task = tasks.load("cartpole")
    fb = task.feedback
    assert isinstance(fb, FeedbackWeights)
    np.testing.assert_array_equal(fb.Q, 10.0 * np.eye(4))
    np.testing.assert_array_equal(fb.R, 2.0 * np.eye(1))
    np.testing.assert_array_equal(fb.QT, 100.0 * np.eye(4))
    assert task.to_json()["feedback"] == {"Q": fb.Q.tolist(), "R": fb.R.tolist(), "QT": fb.QT.tolist()}
    # Not the open-loop control weight, which the task dictionary sets apart.
    np.testing.assert_array_equal(task.cost.R, 0.005 * np.eye(1))
    with pytest.raises(dataclasses.FrozenInstanceError):
        fb.Q = np.eye(4)


def _pendulum_spec() -> mujoco.MjSpec:
    spec = load_spec("pendulum.xml")
    set_ctrlrange(spec, -10.0, 10.0)
    return spec


def _spec_with_cost_sensors() -> mujoco.MjSpec:
    """A model as a run directory saves it: d2c's framepos cost sensor included."""
    return mujoco.MjSpec.from_string(tasks.load("swimmer3").xml)


@pytest.mark.parametrize("make,config", [
    (_pendulum_spec, pendulum.CONFIG),
    (lambda: swimmer.swimmer_spec(3, 0.01), swimmer.config(3, 800, 0.01, "swimmer3")),
    (_spec_with_cost_sensors, swimmer.config(3, 800, 0.01, "swimmer3")),
], ids=["suite-pendulum", "swimmer3", "saved-with-cost-sensors"])
def test_build_task_leaves_the_callers_spec_untouched(make, config):
    spec = make()
    before, nsensor = spec.to_xml(), len(spec.sensors)
    task = build_task(spec, config)
    assert spec.to_xml() == before and len(spec.sensors) == nsensor
    # The same spec builds the same task again (it used to gain and lose sensors in place).
    assert build_task(spec, config).xml == task.xml


def test_build_task_leaves_a_task_files_spec_untouched():
    path = EXAMPLES / "free_body.toml"
    config = taskfile.read_config(path)
    spec = taskfile.load_spec(path, config)
    before = spec.to_xml()
    task = build_task(spec, {k: v for k, v in config.items() if k != "model"}, where=str(path))
    assert spec.to_xml() == before
    assert task.xml == taskfile.load(path).xml and task.model.nsensor == 2


@pytest.mark.parametrize("name", tasks.names())
def test_every_builtin_exported_and_loaded_back_is_the_same_model(name, tmp_path: Path):
    """The built-in path (spec edited in Python) and the file path (XML read back) compile alike."""
    builtin = tasks.load(name)
    text, xml = taskfile.export_task(builtin, f"{name}.xml")
    (tmp_path / f"{name}.xml").write_text(xml)
    (tmp_path / f"{name}.toml").write_text(text)
    loaded = taskfile.load(tmp_path / f"{name}.toml")
    assert loaded.xml == builtin.xml
    assert loaded.to_json(seed=1) == builtin.to_json(seed=1)


def test_an_actuator_on_a_missing_joint_is_a_compile_error():
    # MjSpec.copy() drops such an actuator silently; the message must still be MuJoCo's.
    spec = mujoco.MjSpec.from_string(PENDULUM_XML.replace('joint="hinge" gear', 'joint="hinje" gear'))
    config = {"horizon": 10, "cost": {"control": 1.0}}
    with pytest.raises(TaskError, match="the model does not compile: .*'hinje'"):
        build_task(spec, config, where="W")
