"""RL runs (DDPG, TD3, SAC from Stable-Baselines3) on the real simulator: budgets, checkpoints, continuation, presets."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from d2c import tasks  # noqa: E402
from d2c.baselines.common import ActorPolicy  # noqa: E402
from d2c.baselines.presets import ALGOS, PRESETS, parse_algos, parse_setting, rl_config  # noqa: E402
from d2c.baselines.rl import load_agent, train_rl  # noqa: E402
from d2c.evaluate import evaluate  # noqa: E402

SMALL = dict(learning_starts=60, chunk_steps=120, eval_every=60, buffer_size=5000)


def _params(run_dir, task):
    model, _ = load_agent(run_dir, task)
    return [p.detach().numpy().copy() for p in model.policy.parameters()]


@pytest.mark.parametrize("algo", ALGOS)
def test_continued_run_takes_the_same_steps_as_an_uninterrupted_one(tmp_path, algo):
    """150 then 300 env steps (continued from disk, mid-episode and mid-chunk) == 300 at once, bit for bit."""
    task = tasks.load("pendulum")
    whole = train_rl(task, rl_config(algo, "tuned", steps=300, **SMALL), tmp_path / "a")
    first = train_rl(task, rl_config(algo, "tuned", steps=150, **SMALL), tmp_path / "b")
    assert first.env_steps == 150 and first.curve[-1]["env_steps"] == 150
    cont = train_rl(task, rl_config(algo, "tuned", steps=300, **SMALL), tmp_path / "b")
    assert cont.started_at == 150 and cont.env_steps == whole.env_steps == 300
    assert whole.stop_reason == cont.stop_reason == "step budget of 300 env steps reached"
    for a, b in zip(_params(tmp_path / "a", task), _params(tmp_path / "b", task)):
        np.testing.assert_array_equal(a, b)
    # the curves agree except at the extra evaluation the shorter run made at its end (150)
    costs = {p["env_steps"]: p["cost"] for p in whole.curve}
    assert [p["env_steps"] for p in whole.curve] == [0, 60, 120, 180, 240, 300]
    assert [p["env_steps"] for p in cont.curve] == [0, 60, 120, 150, 180, 240, 300]
    assert all(costs[p["env_steps"]] == p["cost"] for p in cont.curve if p["env_steps"] != 150)
    assert [e["env_steps"] for e in cont.episodes] == [30 * (i + 1) for i in range(10)]
    assert cont.train_seconds > first.train_seconds > 0 and cont.cpu_seconds > 0


def test_a_finished_run_is_reused_and_other_settings_train_afresh(tmp_path):
    task = tasks.load("pendulum")
    logs = []
    run = train_rl(task, rl_config("td3", "tuned", steps=120, **SMALL), tmp_path / "r", log=logs.append)
    again = train_rl(task, rl_config("td3", "tuned", steps=120, **SMALL), tmp_path / "r", log=logs.append)
    assert again.stop_reason.startswith("reused") and again.train_seconds == run.train_seconds
    assert again.curve == run.curve
    other = train_rl(task, rl_config("td3", "tuned", steps=120, **{**SMALL, "gamma": 0.9}), tmp_path / "r",
                     log=logs.append)
    assert other.started_at == 0 and any("other settings" in m for m in logs)
    assert json.loads((tmp_path / "r" / "settings.json").read_text())["training"]["gamma"] == 0.9


def test_time_cap_stops_training_and_the_greedy_actor_is_the_evaluated_policy(tmp_path):
    task = tasks.load("pendulum")
    run = train_rl(task, rl_config("ddpg", "paper", steps=100_000, seconds=1.5, **SMALL), tmp_path / "r")
    assert run.stop_reason.startswith("time cap") and 60 < run.env_steps < 100_000
    assert 1.5 <= run.train_seconds < 2.5
    # The saved actor, under noise 0, reproduces the final greedy episode.
    model, env = load_agent(tmp_path / "r", task)
    with task.system(nthread=1) as system:
        ev = evaluate(system, ActorPolicy(model, env), task.cost, task.x0, np.array([0.0, 0.5]), 4, seed=0,
                      u_max=3.0, loops=("closed_loop",))
    zero = ev["levels"][0]["closed_loop"]
    assert zero["mean"] == pytest.approx(run.final["terminal_error"], rel=1e-6) and zero["std"] < 1e-9
    assert ev["levels"][1]["closed_loop"]["std"] > 0


def test_presets_follow_their_sources():
    paper = rl_config("ddpg", "paper")
    assert (paper.net_arch, paper.learning_rate, paper.gamma, paper.action_noise, paper.noise_sigma) == \
        ([400, 300], 1e-3, 0.99, "ou", 0.3)
    tuned = rl_config("td3", "tuned")
    assert (tuned.learning_starts, tuned.buffer_size, tuned.action_noise, tuned.noise_sigma) == \
        (10_000, 200_000, "normal", 0.1)
    assert tuned.discount(30) == 0.98 and tuned.discount(800) == pytest.approx(1 - 1 / 800)
    assert rl_config("sac", "tuned").net_arch == [256, 256] and rl_config("sac", "tuned").action_noise == "none"
    assert set(PRESETS) == {"paper", "tuned"}
    assert rl_config("td3", "tuned", gamma=0.9).discount(800) == 0.9


@pytest.mark.parametrize("call, message", [
    (lambda: rl_config("ppo"), "unknown RL algorithm 'ppo'"),
    (lambda: rl_config("td3", "zoo"), "unknown RL preset 'zoo'"),
    (lambda: rl_config("td3", steps=0), "--rl-steps"),
    (lambda: rl_config("td3", gamma=1.5), "gamma"),
    (lambda: rl_config("td3", action_noise="pink"), "action_noise"),
    (lambda: rl_config("td3", net_arch=[]), "net_arch"),
    (lambda: rl_config("td3", nosuch=1), "unknown RL setting 'nosuch'"),
    (lambda: parse_algos("td3,ppo"), "unknown RL algorithm 'ppo'"),
    (lambda: parse_setting("gamma"), "KEY=VALUE"),
    (lambda: parse_setting("gamma=abc"), "not a valid value for gamma"),
    (lambda: parse_setting("seed=3"), "--rl-seeds"),
])
def test_bad_settings_name_the_problem(call, message):
    with pytest.raises(ValueError, match=".*") as e:
        call()
    assert message in str(e.value)


def test_settings_parse_to_their_types():
    assert parse_setting("net_arch=64,64") == ("net_arch", [64, 64])
    assert parse_setting("gamma=none") == ("gamma", None)
    assert parse_setting("learning_starts=100") == ("learning_starts", 100)
    assert parse_algos("SAC, td3,sac") == ["sac", "td3"]
