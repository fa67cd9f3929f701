"""MujocoSystem against plain MuJoCo stepping."""

from pathlib import Path

import mujoco
import numpy as np
import pytest

from d2c import taskfile, tasks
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


# ------------------------------------------------------------ closed loop
def _python_closed_loop(system, task, full0, u_ff, K, x_ref):
    """Reference: u_t computed in Python, one plain mj_step loop per trajectory."""
    m = system.model
    xs = []
    for i in range(u_ff.shape[0]):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, full0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        x = [np.concatenate([d.qpos, d.qvel])]
        for t in range(u_ff.shape[1]):
            dx = system.diff(x[-1], x_ref[t])
            d.ctrl[:] = np.clip(u_ff[i, t] + K[t] @ dx, task.control_low, task.control_high)
            for _ in range(system.substeps):
                mujoco.mj_step(m, d)
            x.append(np.concatenate([d.qpos, d.qvel]))
        xs.append(x)
    return np.array(xs)


def _free_body_task():
    return taskfile.load(Path(__file__).parent.parent / "examples" / "free_body.toml")


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer3", "free_body"])
def test_closed_loop_equals_python_feedback_loop(name):
    # Quaternion joints (free body) take the tangent-space difference; the
    # swimmers' joint limits make the result depend on the constraint warmstart.
    task = _free_body_task() if name == "free_body" else tasks.load(name)
    rng = np.random.default_rng(1)
    T = min(task.horizon, 200)
    with task.system(nthread=2) as system:
        full0 = system.full_state(task.x0)
        u_nom = task.clip(0.3 * task.control_high * rng.standard_normal((T, task.nu)))
        x_ref = system.rollout_full(full0, u_nom[None]).x[0, :T]
        K = 0.3 * rng.standard_normal((T, task.nu, system.nx))
        u_ff = u_nom[None] + 0.2 * task.control_high * rng.standard_normal((3, T, task.nu))
        out, U = system.closed_loop(full0, u_ff, K, x_ref, task.control_low, task.control_high)
        assert not out.diverged.any()
        assert np.all(U >= task.control_low) and np.all(U <= task.control_high)
        np.testing.assert_allclose(out.x, _python_closed_loop(system, task, full0, u_ff, K, x_ref), rtol=0, atol=1e-9)
        # Driven open loop with the controls it applied, the same simulation results bit for bit.
        np.testing.assert_array_equal(system.rollout_full(full0, U).full, out.full)


def test_closed_loop_on_threads_equals_one_thread_bit_for_bit():
    # A batch split over two threads gives what one thread gives: every trajectory is its own simulation.
    task = tasks.load("swimmer3")
    rng = np.random.default_rng(4)
    T, n = task.horizon, 13
    u_ff = task.clip(0.3 * task.control_high * rng.standard_normal((n, T, task.nu)))
    K = 0.1 * rng.standard_normal((T, task.nu, 2 * 5))
    results = []
    for nthread in (1, 2):
        with task.system(nthread=nthread) as system:
            full0 = system.full_state(task.x0)
            x_ref = system.rollout_full(full0, u_ff[:1]).x[0, :T]
            out, U = system.closed_loop(full0, u_ff, K, x_ref, task.control_low, task.control_high)
            results.append((out.full, U, out.sensordata))
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["cartpole", "free_body"])
def test_closed_loop_with_several_laws_equals_one_call_per_law(name):
    # group: trajectory i follows K[group[i]], x_ref[group[i]] (the line searches
    # of several optimiser states in one call); the same numbers as separate calls.
    task = _free_body_task() if name == "free_body" else tasks.load(name)
    rng = np.random.default_rng(2)
    T = task.horizon
    with task.system(nthread=2) as system:
        full0 = system.full_state(task.x0)
        laws = []
        for _ in range(3):
            u_nom = task.clip(0.3 * task.control_high * rng.standard_normal((T, task.nu)))
            laws.append((u_nom, system.rollout_full(full0, u_nom[None]).x[0, :T],
                         0.3 * rng.standard_normal((T, task.nu, system.nx))))
        group = np.array([2, 0, 1, 0, 2])
        u_ff = np.stack([laws[g][0] for g in group]) + 0.1 * rng.standard_normal((5, T, task.nu))
        out, U = system.closed_loop(full0, u_ff, np.stack([k for _, _, k in laws]), np.stack([x for _, x, _ in laws]),
                                    task.control_low, task.control_high, group=group)
        for i, g in enumerate(group):
            one, U1 = system.closed_loop(full0, u_ff[i : i + 1], laws[g][2], laws[g][1], task.control_low,
                                         task.control_high)
            np.testing.assert_array_equal(out.full[i], one.full[0])
            np.testing.assert_array_equal(U[i], U1[0])


def test_closed_loop_flags_divergence_per_trajectory():
    xml = """<mujoco><option timestep="0.5"/><worldbody><body><joint name="j" type="hinge" stiffness="1e6"/>
    <geom size="0.1" mass="0.01"/></body></worldbody>
    <actuator><motor joint="j" ctrllimited="true" ctrlrange="-1e9 1e9"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    with MujocoSystem(model, 1, nthread=2) as system:
        u_ff = np.zeros((3, 40, 1))
        u_ff[1] = 1e8
        out, _ = system.closed_loop(system.full_state(np.zeros(2)), u_ff, None, np.zeros((40, 2)), [-1e9], [1e9])
        assert out.diverged.tolist() == [False, True, False]


def test_closed_loop_stops_on_a_mujoco_warning_as_rollout_does():
    # 60 balls dropped on a plane with a tiny arena: MuJoCo warns that the
    # constraints do not fit and carries on without them. mujoco.rollout stops
    # such a simulation (rollout_full flags it); the compiled loop must too.
    balls = "".join(f'<body pos="{0.05 * (i % 5)} {0.05 * (i // 5 % 5)} {0.1 + 0.05 * (i // 25)}"><freejoint/>'
                    '<geom size="0.03"/></body>' for i in range(60))
    model = mujoco.MjModel.from_xml_string(
        f'<mujoco><size memory="200K"/><worldbody><geom type="plane" size="1 1 0.1"/>{balls}</worldbody></mujoco>')
    with MujocoSystem(model, 1, nthread=2) as system:
        full0 = system.full_state(np.concatenate([model.qpos0, np.zeros(model.nv)]))
        assert system.rollout_full(full0, np.zeros((1, 100, 0)), check=False).diverged.all()
        out, _ = system.closed_loop(full0, np.zeros((2, 100, 0)), None, np.zeros((100, model.nq + model.nv)), [], [])
        assert out.diverged.all()
        assert np.all(np.isfinite(out.full))  # the stopped simulation's last state repeats
