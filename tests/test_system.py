"""MujocoSystem against plain MuJoCo stepping."""

import mujoco
import numpy as np
import pytest

from d2c import tasks
from d2c.system import MujocoSystem, SimulationDiverged


def _python_rollout(model, substeps, x0, U):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = x0[: model.nq], x0[model.nq :]
    xs = [x0.copy()]
    for u in U:
        d.ctrl[:] = u
        for _ in range(substeps):
            mujoco.mj_step(model, d)
        xs.append(np.concatenate([d.qpos, d.qvel]))
    return np.array(xs)


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer6"])
def test_batched_rollout_equals_python_mj_step_loop(name):
    task = tasks.load(name)
    rng = np.random.default_rng(0)
    U = task.clip(task.control_high * rng.standard_normal((3, task.horizon, task.nu)))
    with task.system(nthread=2) as system:
        out = system.rollout(task.x0, U)
        assert out.x.shape == (3, task.horizon + 1, task.model.nq + task.model.nv)
        assert not out.diverged.any()
        for i in range(3):
            ref = _python_rollout(task.model, task.substeps, task.x0, U[i])
            np.testing.assert_array_equal(out.x[i], ref)
        # Sensors are recorded at the states themselves, including x_T.
        np.testing.assert_array_equal(system.sensors(out.x[1, [0, 7, -1]]), out.sensordata[1, [0, 7, -1]])


def test_full_state_round_trip_and_time():
    task = tasks.load("cartpole")
    with task.system(nthread=1) as system:
        x = np.array([0.1, 0.2, 0.3, 0.4])
        np.testing.assert_array_equal(system.state_of(system.full_state(x)), x)
        out = system.rollout(x, np.zeros((4, 1)))
        # Simulation time advances one control step per step.
        np.testing.assert_allclose(out.full[0, :, 0], task.control_dt * np.arange(5), atol=1e-12)


UNSTABLE = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body><joint name="j" type="slide" axis="1 0 0"/><geom size=".1" mass="1e-6"/></body>
  </worldbody>
  <actuator><motor joint="j" gear="1e12"/></actuator>
</mujoco>
"""


def test_divergence_is_flagged_per_rollout():
    model = mujoco.MjModel.from_xml_string(UNSTABLE)
    with MujocoSystem(model, substeps=2, nthread=2) as system:
        U = np.zeros((3, 20, 1))
        U[1] = 1e300  # blows up; MuJoCo resets it to qpos0 and carries on
        out = system.rollout(np.zeros(2), U, check=False)
        assert out.diverged.tolist() == [False, True, False]
        with pytest.raises(SimulationDiverged, match="1 of 3"):
            system.rollout(np.zeros(2), U)


def test_control_shape_is_checked():
    task = tasks.load("pendulum")
    with task.system(nthread=1) as system, pytest.raises(ValueError, match=r"\(N, T, 1\)"):
        system.rollout(task.x0, np.zeros((2, 5, 3)))
