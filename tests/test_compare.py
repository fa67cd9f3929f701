"""'d2c compare' (D2C against DDPG, TD3, SAC), with tiny budgets on the real simulator and SB3."""

import json

import numpy as np
import pytest
from conftest import d2c_foreground, png_size

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from typer.testing import CliRunner  # noqa: E402

from d2c.cli import app  # noqa: E402
from d2c.compare import CompareConfig, compare  # noqa: E402
from d2c.starts import warm_stage_cap  # noqa: E402


SMALL = {"learning_starts": 60, "chunk_steps": 120, "eval_every": 60, "buffer_size": 5000}


def test_compare_writes_the_schema_and_reuses_rl_runs(tmp_path):
    out = tmp_path / "cmp"
    config = CompareConfig(task="pendulum", algos=["td3", "sac"], rl_steps=120, rl_seeds=2, rl_settings=SMALL,
                           levels=[0.0, 0.5, 1.0], noise_runs=6, d2c_max_iterations=40)
    logs = []
    rec = compare(config, out, log=logs.append)
    saved = json.loads((out / "comparison.json").read_text())
    assert saved == json.loads(json.dumps(rec))
    d2c = saved["d2c"]
    for key in ("train_seconds", "final_cost", "terminal_error"):
        assert isinstance(d2c[key], float) and d2c[key] >= 0
    assert isinstance(d2c["physics_steps"], int) and d2c["physics_steps"] > 0
    assert d2c["open_loop_seconds"] + d2c["closed_loop_seconds"] == pytest.approx(d2c["train_seconds"])
    tr = d2c["training"]
    assert len(tr["terminal_error"]) == len(tr["seconds"]) == len(tr["cost"]) > 1
    assert tr["terminal_error"][-1] == pytest.approx(d2c["terminal_error"], rel=1e-6, abs=1e-9)
    assert set(saved["rl"]) == {"td3", "sac"} and saved["best_rl"] in ("td3", "sac")
    for algo, entry in saved["rl"].items():
        assert entry["preset"] == "tuned" and [r["seed"] for r in entry["runs"]] == [0, 1]
        for r in entry["runs"]:
            assert r["env_steps"] == 120 and r["physics_steps"] == 120 * 5 and r["train_seconds"] > 0
            assert r["final_cost"] == r["curve"][-1]["cost"] and r["terminal_error"] == r["curve"][-1]["terminal_error"]
            assert [p["env_steps"] for p in r["curve"]] == [0, 60, 120]
            assert set(r["curve"][0]) >= {"env_steps", "seconds", "cost", "terminal_error"}
            # nothing random reaches D2C's swing-up in 120 steps: first_solved is null, not a made-up number
            assert r["first_solved"] is None
            assert [e["noise"] for e in r["noise"]] == [0.0, 0.5, 1.0]
            # noise 0 is the greedy episode itself
            assert r["noise"][0]["mean"] == pytest.approx(r["terminal_error"], rel=1e-6)
    noise = saved["noise"]
    assert noise["levels"] == [0.0, 0.5, 1.0] and noise["runs"] == 6
    assert noise["d2c_closed_loop"]["mean"][0] == pytest.approx(d2c["terminal_error"], rel=1e-6, abs=1e-9)
    assert noise["u_max"] == pytest.approx(float(np.max(np.abs(np.load(out / "d2c" / "policy.npz")["u_nominal"]))))
    for fig in ("fig1_training.png", "fig2_noise.png", "d2c/cost.png"):
        w, h = png_size(out / fig)
        assert w >= 400 and h >= 300
    table = (out / "table.md").read_text()
    assert "| td3 (tuned) | 1 | 120 | 600 |" in table and "Paper, Table I (inverted pendulum)" in table
    assert "simulator-step ratio" in table and "| sac (2 seeds) |" in table
    assert sorted(p.name for p in (out / "rl").iterdir()) == ["sac-tuned-s0", "sac-tuned-s1", "td3-tuned-s0",
                                                             "td3-tuned-s1"]

    # A rerun reuses the finished runs (same settings): same numbers, nothing trained; D2C's run too,
    # with the time measured when it was trained (not re-timed on a machine busy with RL).
    logs.clear()
    rec2 = compare(config, out, log=logs.append)
    assert sum("reusing" in m for m in logs) == 5 and any("D2C (ilqr): reusing" in m for m in logs)
    assert rec2["d2c"] == rec["d2c"] and rec2["noise"] == rec["noise"]
    for algo in ("td3", "sac"):
        assert [r["trained_now"] for r in rec2["rl"][algo]["runs"]] == [0, 0]
        assert [r["train_seconds"] for r in rec2["rl"][algo]["runs"]] == [r["train_seconds"] for r in rec["rl"][algo]["runs"]]
    # A larger budget for one algorithm continues its saved runs only.
    config.rl_steps_for = {"sac": 180}
    rec3 = compare(config, out, log=logs.append)
    assert [r["trained_now"] for r in rec3["rl"]["sac"]["runs"]] == [60, 60]
    assert [r["env_steps"] for r in rec3["rl"]["sac"]["runs"]] == [180, 180]
    assert [r["trained_now"] for r in rec3["rl"]["td3"]["runs"]] == [0, 0]
    # A larger budget continues the saved runs; --retrain-rl starts them over.
    config.rl_steps, config.rl_steps_for, config.algos, config.rl_seeds = 180, {}, ["td3"], 1
    rec3 = compare(config, out, log=logs.append)
    assert rec3["rl"]["td3"]["runs"][0]["trained_now"] == 60 and rec3["rl"]["td3"]["runs"][0]["env_steps"] == 180
    config.retrain_rl = True
    rec4 = compare(config, out, log=logs.append)
    assert rec4["rl"]["td3"]["runs"][0]["trained_now"] == 180
    # Other D2C settings (or --retrain-d2c) train D2C again.
    logs.clear()
    config.d2c_max_iterations, config.retrain_rl = 30, False
    rec5 = compare(config, out, log=logs.append)
    assert not any("D2C (ilqr): reusing" in m for m in logs)
    retrained = json.loads((out / "d2c" / "summary.json").read_text())
    # the new cap holds in every stage of the race (the unwrapped stage has its own, 5x)
    assert retrained["config"]["max_iterations"] == 30 and len(retrained["cost_history"]) - 1 <= 30
    assert all(len(h) - 1 <= warm_stage_cap(30) for h in retrained["race"]["winner_stage_history"])
    assert rec5["d2c"]["iterations"] == retrained["iterations"]
    logs.clear()
    rec6 = compare(config, out, log=logs.append)
    assert any("D2C (ilqr): reusing" in m for m in logs)
    config.retrain_d2c = True
    logs.clear()
    rec7 = compare(config, out, log=logs.append)
    assert not any("D2C (ilqr): reusing" in m for m in logs)
    assert rec7["d2c"]["final_cost"] == rec6["d2c"]["final_cost"] == rec5["d2c"]["final_cost"]  # same seed, same result


runner = CliRunner()


@pytest.mark.parametrize(
    "args, message",
    [
        (["compare", "pendulum", "--algos", "td3,ppo", "--out", "{out}"], "unknown RL algorithm 'ppo'"),
        (["compare", "pendulum", "--preset", "zoo", "--out", "{out}"], "unknown RL preset 'zoo'"),
        (["compare", "pendulum", "--rl-steps", "0", "--out", "{out}"], "--rl-steps"),
        (["compare", "pendulum", "--rl-seconds", "-1", "--out", "{out}"], "--rl-seconds"),
        (["compare", "pendulum", "--rl-seeds", "0", "--out", "{out}"], "--rl-seeds"),
        (["compare", "pendulum", "--rl-steps-for", "ppo=10", "--out", "{out}"], "--rl-steps-for"),
        (["compare", "pendulum", "--rl-steps-for", "sac=x", "--out", "{out}"], "not a whole number"),
        (["compare", "pendulum", "--algos", "td3", "--rl-steps-for", "sac=100", "--out", "{out}"], "not among --algos"),
        (["compare", "pendulum", "--rl-set", "gamma", "--out", "{out}"], "KEY=VALUE"),
        (["compare", "pendulum", "--rl-set", "net_arch=400,x", "--out", "{out}"], "net_arch"),
        (["compare", "pendulum", "--rl-set", "warp=9", "--out", "{out}"], "unknown RL setting 'warp'"),
        (["compare", "nosuch", "--out", "{out}"], "unknown task 'nosuch'"),
        (["compare", "pendulum", "--noise-runs", "0", "--out", "{out}"], "--noise-runs"),
        (["compare", "pendulum", "--noise", "1:0:0.1", "--out", "{out}"], "--noise"),
        (["compare", "pendulum", "--max-iterations", "0", "--out", "{out}"], "--max-iterations"),
        (["compare", "{out}/nosuch.toml", "--out", "{out}"], "nosuch.toml"),
        (["compare", "pendulum", "--replan-window", "5", "--out", "{out}"], "--replan-window needs --replan MODE"),
        (["compare", "pendulum", "--replan", "always", "--replan-window", "0", "--out", "{out}"], "--replan-window must"),
    ],
)
def test_compare_bad_input_is_one_line_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "cmp"
    result = runner.invoke(app, [a.format(out=out) for a in args])
    assert result.exit_code == 2
    err = result.stderr.strip()
    assert err.startswith("d2c: error:") and message in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_compare_cli_td3_writes_the_issue_schema(tmp_path):
    """The issue's own check: d2c compare pendulum --algos td3 --rl-steps 2000 --rl-seeds 1 (parallel workers off)."""
    out = tmp_path / "c"
    result = runner.invoke(app, ["compare", "pendulum", "--algos", "td3", "--rl-steps", "2000", "--rl-seeds", "1",
                                 "--rl-set", "learning_starts=1000", "--noise", "0,1", "--noise-runs", "3",
                                 "--max-iterations", "20", "--out", str(out)])
    assert result.exit_code == 0, result.stderr
    assert "| td3 (tuned) | 0 | 2000 |" in result.stdout
    rec = json.loads((out / "comparison.json").read_text())
    run = rec["rl"]["td3"]["runs"][0]
    assert set(run) >= {"seed", "env_steps", "train_seconds", "final_cost", "terminal_error", "first_solved", "curve",
                        "noise"}
    assert run["env_steps"] == 2000 and rec["rl"]["td3"]["config"]["learning_starts"] == 1000
    # the curve improves on the untrained policy once TD3 learns (1000 updates on the real pendulum)
    assert min(p["cost"] for p in run["curve"][1:]) < run["curve"][0]["cost"]


def test_compare_with_replanning_adds_the_third_d2c_curve(tmp_path):
    out = tmp_path / "c"
    result = runner.invoke(app, ["compare", "pendulum", "--algos", "td3", "--rl-steps", "90", "--rl-set",
                                 "learning_starts=30", "--noise", "0,0.5", "--noise-runs", "3",
                                 "--max-iterations", "20", "--replan", "threshold", "--out", str(out)])
    assert result.exit_code == 0, result.stderr
    rec = json.loads((out / "comparison.json").read_text())
    curve = rec["noise"]["d2c_replanning"]
    # without noise nothing is replanned: the closed loop exactly
    assert len(curve["mean"]) == 2 and curve["mean"][0] == rec["noise"]["d2c_closed_loop"]["mean"][0]
    assert "D2C replanning" in (out / "table.md").read_text()
    # the minutes of replanning are not silent: four progress lines, in order, then the end
    said = [line for line in result.stderr.splitlines() if line.startswith("D2C: ")]
    done = [line.split(" % ")[0].rsplit(" ", 1)[1] for line in said if "of the control steps done" in line]
    assert done == ["25", "50", "75", "100"], said
    assert said[-1].startswith("D2C: noise evaluation done in")


def test_ctrl_c_keeps_the_rl_checkpoints_and_a_rerun_goes_on_from_them(tmp_path):
    """SIGINT while two RL runs train in worker processes: exit 130, one line, checkpoints kept; a rerun continues."""
    import os
    import signal
    import time

    out = tmp_path / "c"
    proc = d2c_foreground("compare", "pendulum", "--algos", "td3", "--rl-seeds", "2", "--rl-steps", "100000",
                          "--rl-set", "learning_starts=60", "--rl-set", "chunk_steps=120", "--noise", "0",
                          "--noise-runs", "2", "--max-iterations", "10", "--out", str(out))
    progress = [out / "rl" / f"td3-tuned-s{s}" / "checkpoint" / "progress.json" for s in (0, 1)]
    deadline = time.time() + 240
    while not all(p.is_file() for p in progress) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert all(p.is_file() for p in progress), proc.stderr.read() if proc.poll() is not None else "no checkpoint"
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    last = [line for line in err.strip().splitlines() if line.startswith("d2c:")]
    assert last == [last[-1]] and "interrupted; finished RL runs are kept" in last[-1] and "Traceback" not in err
    saved = [json.loads(p.read_text())["env_steps"] for p in progress]
    assert all(s >= 120 and s % 120 == 0 for s in saved)
    # A rerun with a budget the checkpoints already hold reuses them without training.
    result = runner.invoke(app, ["compare", "pendulum", "--algos", "td3", "--rl-seeds", "2", "--rl-steps",
                                 str(min(saved)), "--rl-set", "learning_starts=60", "--rl-set", "chunk_steps=120",
                                 "--noise", "0", "--noise-runs", "2", "--max-iterations", "10", "--out", str(out)])
    assert result.exit_code == 0, result.stderr
    rec = json.loads((out / "comparison.json").read_text())
    assert [r["env_steps"] for r in rec["rl"]["td3"]["runs"]] == saved
