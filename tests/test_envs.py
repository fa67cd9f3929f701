"""The Gymnasium wrapper is the same control problem as the d2c task."""

import warnings

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from d2c import tasks  # noqa: E402
from d2c.envs import D2CEnv  # noqa: E402


def _episode(env, actions):
    obs, _ = env.reset(seed=0)
    xs, rewards, infos = [env._x.copy()], [], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        xs.append(env._x.copy())
        rewards.append(r)
        infos.append(info)
    return np.array(xs), np.array(rewards), infos, terminated, truncated


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_same_trajectory_and_total_cost(name):
    task = tasks.load(name)
    env = D2CEnv(task)
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1.2, 1.2, (task.horizon, task.nu)).astype(np.float32)  # some beyond the limits
    xs, rewards, infos, terminated, truncated = _episode(env, actions)
    assert terminated and not truncated
    assert len(rewards) == task.horizon

    u = env.control(actions)
    assert np.all(u >= task.control_low) and np.all(u <= task.control_high)
    np.testing.assert_array_equal(np.stack([i["u"] for i in infos]), u)
    with task.system(nthread=1) as system:
        ro = system.rollout(task.x0, u)
    np.testing.assert_allclose(xs, ro.x[0], rtol=0, atol=1e-12)
    stage = task.cost.stage_costs(ro.x[0], u, ro.sensordata[0])
    total = float(stage.sum())
    assert rewards.sum() == pytest.approx(-total, rel=1e-12)
    # Step by step: the running cost, the terminal cost added on the last step.
    np.testing.assert_allclose(-rewards[:-1], stage[:-2], rtol=1e-12)
    assert -rewards[-1] == pytest.approx(stage[-2] + stage[-1], rel=1e-12)
    assert infos[-1]["episode_cost"] == pytest.approx(total, rel=1e-12)
    assert infos[-1]["terminal_error"] == pytest.approx(float(task.cost.terminal_error(ro.x[0, -1], ro.sensordata[0, -1])))


def test_reward_scale_and_episode_end():
    task = tasks.load("pendulum")
    env1, env2 = D2CEnv(task), D2CEnv(task, reward_scale=0.25)
    actions = np.full((task.horizon, 1), 0.3, dtype=np.float32)
    _, r1, _, _, _ = _episode(env1, actions)
    _, r2, _, _, _ = _episode(env2, actions)
    np.testing.assert_allclose(r2, 0.25 * r1, rtol=1e-12)
    with pytest.raises(RuntimeError, match="episode is over"):
        env1.step(actions[0])
    with pytest.raises(ValueError, match="reward_scale"):
        D2CEnv(task, reward_scale=0.0)


def test_observation_features_batch_matches_single():
    task = tasks.load("swimmer3")
    env = D2CEnv(task)
    obs, _ = env.reset()
    assert env.needs_sensors
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    assert obs[-1] == 0.0  # time fraction
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
    x = np.stack([env._x, task.x0])
    batch = env.features(x, None, 3)
    np.testing.assert_allclose(batch[0], obs, rtol=1e-6, atol=1e-6)
    # The position error of the nose is in the observation.
    nose = task.cost.positions[0]
    err = nose.error(env._sens)
    np.testing.assert_allclose(obs[-1 - nose.dims : -1], err, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer3"])
def test_sb3_env_checker_passes(name):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any complaint of the checker fails the test
        check_env(D2CEnv(name), warn=True, skip_render_check=True)
