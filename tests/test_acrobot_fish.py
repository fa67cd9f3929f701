"""The acrobot and fish tasks: their settings, terminal errors, and solved on a replay of the saved policy."""

from __future__ import annotations

import copy
from pathlib import Path

import mujoco
import numpy as np
import pytest

from d2c import rundir, tasks
from d2c.evaluate import simulate
from d2c.policy import Policy
from d2c.system import MujocoSystem
from d2c.task import build_task
from d2c.tasks import fish
from d2c.tasks._suite import load_spec
from d2c.train import TrainConfig, train


def replay_error(run: Path, task) -> float:
    """Terminal error of the saved policy, replayed closed loop without noise."""
    policy = Policy.load(run)
    with MujocoSystem(policy.model, policy.substeps, nthread=1) as system:
        xs, sens, diverged = simulate(system, policy, task.x0, np.zeros((1, policy.horizon, task.nu)))
    assert not diverged[0]
    return float(task.cost.terminal_error(xs[0, -1], sens[0]))


def train_and_replay(task, folder: Path, seed: int = 0) -> tuple[float, float, dict]:
    """The task's terminal error at x0, the saved policy's on a replay (default command, ``seed``), and
    the training summary."""
    with task.system(1) as system:
        start = float(task.cost.terminal_error(task.x0, system.sensors(task.x0)))
    result = train(task, TrainConfig(task=task.name, seed=seed))
    run = rundir.write(folder, task, result.policy, result.summary, 0)
    return start, replay_error(run, task), result.summary


def test_acrobot_is_the_suites_model_as_shipped():
    task = tasks.load("acrobot")
    m = task.model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 0.01 and task.substeps == 1
    assert m.actuator_gear[0, 0] == 2.0 and np.array_equal(m.actuator_ctrlrange[0], [-1.0, 1.0])
    np.testing.assert_array_equal(task.x0, 0.0)
    # hanging is pi away on the shoulder; the error wraps both angles
    assert task.cost.terminal_error(task.x0, np.zeros(0)) == pytest.approx(np.pi)
    x = np.array([np.pi + 0.1 - 2 * np.pi, 2 * np.pi - 0.2, 0.3, -0.4])
    assert task.cost.terminal_error(x, np.zeros(0)) == pytest.approx(np.linalg.norm([0.1, 0.2, 0.3, 0.4]))


def test_fish_measures_the_torso_to_target_distance():
    task = tasks.load("fish")
    m = task.model
    assert (m.nq, m.nv, m.nu, task.substeps, m.opt.timestep) == (14, 13, 5, 5, 0.004)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.geom("target").xpos, fish.TARGET)
    with task.system(nthread=1) as system:
        sens = system.sensors(task.x0)
    torso = d.site("torso").xpos
    assert task.cost.terminal_error(task.x0, sens) == pytest.approx(np.linalg.norm(torso - fish.TARGET))


def test_acrobot_swings_up_on_a_replay_of_the_saved_policy(tmp_path: Path):
    task = tasks.load("acrobot")
    result = train(task, TrainConfig(task="acrobot", seed=0))
    run = rundir.write(tmp_path / "acrobot", task, result.policy, result.summary, 0)
    error = replay_error(run, task)
    assert error < 0.1 and error == pytest.approx(result.summary["terminal_error"], abs=1e-6)


def test_fish_swims_to_a_target_on_a_replay_of_the_saved_policy(tmp_path: Path):
    """Short settings for CI: 120 control steps (2.4 s) to a target 0.1 m ahead, with a terminal
    weight raised to match the shorter horizon; the built-in's 600 steps take about a minute."""
    config = copy.deepcopy(fish.CONFIG)
    config["horizon"] = 120
    config["cost"]["term"][0].update(target=[0.0, 0.1, 0.1], terminal=15000.0)
    task = build_task(load_spec("fish.xml"), config, name="fish-short")
    with task.system(1) as system:
        start = float(task.cost.terminal_error(task.x0, system.sensors(task.x0)))
    result = train(task, TrainConfig(task="fish-short", seed=0, max_iterations=30))
    run = rundir.write(tmp_path / "fish", task, result.policy, result.summary, 0)
    error = replay_error(run, task)
    assert start == pytest.approx(0.1, abs=1e-3)
    assert error < 0.05 and error == pytest.approx(result.summary["terminal_error"], abs=1e-6)
