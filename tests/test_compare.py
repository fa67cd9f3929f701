"""DDPG with Stable-Baselines3 and 'd2c compare', with tiny budgets on the real simulator."""

import json

import numpy as np
import pytest
from conftest import png_size

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from typer.testing import CliRunner  # noqa: E402

from d2c import tasks  # noqa: E402
from d2c.baselines.ddpg import ActorPolicy, DDPGConfig, train_ddpg  # noqa: E402
from d2c.cli import app  # noqa: E402
from d2c.compare import CompareConfig, compare  # noqa: E402
from d2c.evaluate import evaluate  # noqa: E402


def test_ddpg_step_budget_and_noise_curve():
    task = tasks.load("pendulum")
    res = train_ddpg(task, DDPGConfig(steps=200, learning_starts=50, eval_every=2))
    assert res.env_steps == 200
    assert res.stop_reason.startswith("step budget")
    assert len(res.episodes) == 200 // task.horizon
    assert all(e["cost"] > 0 for e in res.episodes)
    assert [e["steps"] for e in res.episodes] == [30 * (i + 1) for i in range(len(res.episodes))]
    assert len(res.evaluations) == 3 + 1  # every 2nd episode, and the final policy
    assert res.final_cost == res.evaluations[-1]["cost"] > 0
    # The actor behind the evaluation interface: noise 0 reproduces the greedy episode.
    with task.system(nthread=1) as system:
        ev = evaluate(system, ActorPolicy(res.model, res.env), task.cost, task.x0, np.array([0.0, 0.5]), 4, seed=0,
                      u_max=3.0, loops=("closed_loop",))
    assert ev["u_max"] == 3.0 and "open_loop" not in ev["levels"][0]
    zero = ev["levels"][0]["closed_loop"]
    assert zero["mean"] == pytest.approx(res.terminal_error, rel=1e-6) and zero["std"] < 1e-9
    assert ev["levels"][1]["closed_loop"]["std"] > 0


def test_ddpg_time_budget():
    res = train_ddpg(tasks.load("pendulum"), DDPGConfig(seconds=2.0, learning_starts=30))
    assert 2.0 <= res.train_seconds < 3.0
    assert res.stop_reason.startswith("time budget")
    assert res.env_steps > 30  # it really stepped and trained


def test_compare_writes_everything_and_reuses_ddpg(tmp_path):
    out = tmp_path / "cmp"
    config = CompareConfig(task="pendulum", ddpg=DDPGConfig(steps=120, learning_starts=30), levels=[0.0, 0.5, 1.0],
                           noise_runs=6, d2c_max_iterations=40)
    logs = []
    rec = compare(config, out, log=logs.append)
    saved = json.loads((out / "comparison.json").read_text())
    assert saved == json.loads(json.dumps(rec))
    for key in ("train_seconds", "final_cost", "terminal_error"):
        assert isinstance(saved["d2c"][key], float) and saved["d2c"][key] >= 0
        assert isinstance(saved["ddpg"][key], float) and saved["ddpg"][key] >= 0
    assert saved["ddpg"]["env_steps"] == 120
    assert saved["d2c"]["open_loop_seconds"] + saved["d2c"]["closed_loop_seconds"] == pytest.approx(saved["d2c"]["train_seconds"])
    noise = saved["noise"]
    assert noise["levels"] == [0.0, 0.5, 1.0] and noise["runs"] == 6
    for loop in ("d2c_closed_loop", "d2c_open_loop", "ddpg"):
        assert len(noise[loop]["mean"]) == 3 and len(noise[loop]["std"]) == 3
    assert noise["d2c_closed_loop"]["mean"][0] == pytest.approx(saved["d2c"]["terminal_error"], rel=1e-6, abs=1e-9)
    assert noise["ddpg"]["mean"][0] == pytest.approx(saved["ddpg"]["terminal_error"], rel=1e-6)
    assert noise["u_max"] == pytest.approx(float(np.max(np.abs(np.load(out / "d2c" / "policy.npz")["u_nominal"]))))
    tr = saved["d2c"]["training"]
    assert len(tr["seconds"]) == len(tr["fraction"]) > 1 and tr["fraction"][-1] == pytest.approx(1.0)
    assert len(saved["ddpg"]["training"]["fraction"]) == 120 // 30
    for fig in ("fig1_training.png", "fig2_noise.png", "d2c/cost.png"):
        w, h = png_size(out / fig)
        assert w >= 400 and h >= 300
    table = (out / "table.md").read_text()
    assert "| inverted pendulum (measured) | 30 | 0.1 |" in table and "paper, Table I" in table
    assert {p.name for p in (out / "ddpg").iterdir()} == {"model.zip", "log.json", "summary.json", "noise.json"}
    assert not rec["ddpg"]["reused"]

    # A rerun reuses the finished DDPG training (same settings), recomputes D2C.
    logs.clear()
    rec2 = compare(config, out, log=logs.append)
    assert rec2["ddpg"]["reused"] and any("reusing" in m for m in logs)
    assert rec2["ddpg"]["train_seconds"] == rec["ddpg"]["train_seconds"]
    assert rec2["noise"]["ddpg"] == rec["noise"]["ddpg"]
    # Forced retraining trains again.
    config.retrain_ddpg = True
    rec3 = compare(config, out, log=logs.append)
    assert not rec3["ddpg"]["reused"] and rec3["ddpg"]["train_seconds"] != rec["ddpg"]["train_seconds"]


runner = CliRunner()


@pytest.mark.parametrize(
    "args, message",
    [
        (["compare", "pendulum", "--out", "{out}"], "give a DDPG budget"),
        (["compare", "pendulum", "--ddpg-seconds", "-1", "--out", "{out}"], "positive number of seconds"),
        (["compare", "nosuch", "--ddpg-seconds", "5", "--out", "{out}"], "unknown task 'nosuch'"),
        (["compare", "pendulum", "--ddpg-seconds", "5", "--noise-runs", "0", "--out", "{out}"], "--noise-runs"),
        (["compare", "pendulum", "--ddpg-seconds", "5", "--ddpg-net", "400,x", "--out", "{out}"], "--ddpg-net"),
        (["compare", "pendulum", "--ddpg-seconds", "5", "--noise", "1:0:0.1", "--out", "{out}"], "--noise"),
        (["compare", "pendulum", "--ddpg-seconds", "5", "--max-iterations", "0", "--out", "{out}"], "--max-iterations"),
        (["compare", "{out}/nosuch.toml", "--ddpg-seconds", "5", "--out", "{out}"], "nosuch.toml"),
    ],
)
def test_compare_bad_input_is_one_line_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "cmp"
    result = runner.invoke(app, [a.format(out=out) for a in args])
    assert result.exit_code == 2
    err = result.stderr.strip()
    assert err.startswith("d2c: error:") and message in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_compare_cli_small(tmp_path):
    out = tmp_path / "c"
    result = runner.invoke(app, ["compare", "pendulum", "--ddpg-steps", "90", "--ddpg-seconds", "60",
                                 "--noise", "0,1", "--noise-runs", "3", "--max-iterations", "20", "--out", str(out),
                                 "--quiet"])
    assert result.exit_code == 0, result.stderr
    assert "DDPG" in result.stdout and "| inverted pendulum (measured) |" in result.stdout
    rec = json.loads((out / "comparison.json").read_text())
    assert rec["ddpg"]["env_steps"] == 90 and rec["ddpg"]["config"]["seconds"] == 60


def test_compare_with_replanning_adds_the_third_d2c_curve(tmp_path):
    out = tmp_path / "c"
    result = runner.invoke(app, ["compare", "pendulum", "--ddpg-steps", "90", "--noise", "0,0.5", "--noise-runs", "3",
                                 "--max-iterations", "20", "--replan", "threshold", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.stderr
    rec = json.loads((out / "comparison.json").read_text())
    curve = rec["noise"]["d2c_replanning"]
    # without noise nothing is replanned: the closed loop exactly
    assert len(curve["mean"]) == 2 and curve["mean"][0] == rec["noise"]["d2c_closed_loop"]["mean"][0]
    assert "D2C replanning" in (out / "table.md").read_text()
