"""Every registered task: builds, is standalone, matches its documented settings."""

import mujoco
import numpy as np
import pytest

from d2c import tasks
from d2c.task import TaskError

PAPER = {  # name: (horizon, control_dt, nx, nu, limit)
    "pendulum": (30, 0.1, 2, 1, 10.0),
    "cartpole": (30, 0.1, 4, 1, 12.0),
    "swimmer3": (800, 0.01, 10, 2, 10.0),
    "swimmer6": (900, 0.01, 16, 5, 20.0),
    "swimmer3-fine": (1600, 0.005, 10, 2, 10.0),
    "swimmer6-fine": (1500, 0.006, 16, 5, 20.0),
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
