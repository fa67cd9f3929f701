"""End to end: train, save, replay with plain MuJoCo, evaluate, determinism."""

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from d2c import Policy, rundir, tasks
from d2c.evaluate import evaluate, parse_levels
from d2c.train import TrainConfig, train


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    task = tasks.load("pendulum")
    result = train(task, TrainConfig(task="pendulum", seed=0, threads=2))
    out = rundir.write(tmp_path_factory.mktemp("runs") / "pendulum", task, result.policy, result.summary, seed=0)
    return task, result, out


def test_pendulum_is_solved(pendulum_run):
    task, result, out = pendulum_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["terminal_error"] < 0.1
    for key in ("method", "open_loop_seconds", "closed_loop_seconds", "rollouts", "physics_steps",
                "final_cost", "terminal_error", "mujoco_version"):
        assert key in summary
    assert summary["final_cost"] < summary["initial_cost"]
    info = json.loads((out / "task.json").read_text())
    for key in ("name", "horizon", "substeps", "control_dt", "x0", "control_low", "control_high", "cost", "seed"):
        assert key in info


def test_run_directory_replays_with_plain_mujoco(pendulum_run):
    # Only mujoco and numpy, as the README describes.
    _, _, out = pendulum_run
    model = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    info = json.loads((out / "task.json").read_text())
    z = np.load(out / "policy.npz")
    ubar, xbar, K = z["u_nominal"], z["x_nominal"], z["K"]
    assert ubar.shape == (30, 1) and xbar.shape == (31, 2) and K.shape == (30, 1, 2)
    assert z["A"].shape == (30, 2, 2) and z["B"].shape == (30, 2, 1)
    d = mujoco.MjData(model)
    mujoco.mj_resetData(model, d)
    x0 = np.array(info["x0"])
    d.qpos[:], d.qvel[:] = x0[: model.nq], x0[model.nq :]
    for t in range(len(ubar)):
        x = np.concatenate([d.qpos, d.qvel])
        d.ctrl[:] = np.clip(ubar[t] + K[t] @ (x - xbar[t]), info["control_low"], info["control_high"])
        for _ in range(info["substeps"]):
            mujoco.mj_step(model, d)
    np.testing.assert_array_equal(np.concatenate([d.qpos, d.qvel]), xbar[-1])


def test_policy_load_and_act(pendulum_run):
    _, result, out = pendulum_run
    policy = Policy.load(out)
    np.testing.assert_array_equal(policy.K, result.policy.K)
    x = policy.x_nominal[5] + np.array([0.01, -0.02])
    expected = np.clip(policy.u_nominal[5] + policy.K[5] @ np.array([0.01, -0.02]), -10, 10)
    np.testing.assert_allclose(policy.act(5, x), expected)
    np.testing.assert_array_equal(policy.act(5, policy.x_nominal[5]), policy.u_nominal[5])


def test_feedback_beats_open_loop_under_10_percent_noise(pendulum_run):
    task, result, _ = pendulum_run
    with task.system(nthread=2) as system:
        res = evaluate(system, result.policy, task.cost, task.x0, np.array([0.0, 0.1]), runs=200, seed=1)
    zero, ten = res["levels"]
    assert zero["closed_loop"]["mean"] == pytest.approx(result.summary["terminal_error"])
    assert ten["closed_loop"]["mean"] < 0.5 * ten["open_loop"]["mean"]


def test_same_seed_same_policy():
    task = tasks.load("pendulum")
    a = train(task, TrainConfig(task="pendulum", seed=3, threads=2)).policy.arrays()
    b = train(tasks.load("pendulum"), TrainConfig(task="pendulum", seed=3, threads=1)).policy.arrays()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_parse_levels():
    np.testing.assert_allclose(parse_levels("0:1:0.25"), [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(parse_levels("0,0.1"), [0, 0.1])
    assert len(parse_levels("0:1:0.05")) == 21
    with pytest.raises(ValueError, match="START:STOP:STEP"):
        parse_levels("0:1")


def test_cli_train_and_evaluate(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "d2c.cli"]
    r = subprocess.run(cmd + ["train", "pendulum", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "terminal error" in r.stdout
    r = subprocess.run(cmd + ["evaluate", str(out), "--noise", "0:0.2:0.1", "--runs", "20"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ev = json.loads((out / "evaluation.json").read_text())
    assert [lv["noise"] for lv in ev["levels"]] == [0.0, 0.1, 0.2]
    for lv in ev["levels"]:
        for kind in ("closed_loop", "open_loop"):
            assert set(lv[kind]) >= {"mean", "std"}
    r = subprocess.run(cmd + ["tasks"], capture_output=True, text=True)
    assert r.returncode == 0 and "swimmer6-fine" in r.stdout


def test_cli_bad_task_is_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "d2c.cli", "train", "nope", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "unknown task 'nope'" in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("args", [["train", "pendulum", "--out", "x", "--bogus"], ["train"], ["train", "pendulum", "--out", "x", "--threads", "two"]])
def test_cli_usage_errors_are_one_line(tmp_path, args):
    r = subprocess.run([sys.executable, "-m", "d2c.cli"] + args, capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.startswith("d2c: error: ") and r.stderr.strip().count("\n") == 0, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x").exists()


def test_noiseless_closed_loop_reproduces_the_nominal_bit_for_bit_on_a_swimmer():
    # The swimmer's joint limits make MuJoCo's constraint solver depend on its
    # warmstart; an evaluation that restarted every control step drifted 1e-5
    # from the nominal after 800 steps. The compiled loop is one simulation.
    from d2c.evaluate import simulate

    task = tasks.load("swimmer3")
    rng = np.random.default_rng(0)
    with task.system(nthread=2) as system:
        u = task.clip(0.5 * task.control_high * rng.standard_normal((task.horizon, task.nu)))
        nominal = system.rollout(task.x0, u[None])
        policy = Policy(u_nominal=u, x_nominal=nominal.x[0], K=rng.standard_normal((task.horizon, task.nu, system.nx)),
                        A=np.zeros((task.horizon, system.nx, system.nx)), B=np.zeros((task.horizon, system.nx, task.nu)),
                        control_low=task.control_low, control_high=task.control_high, substeps=task.substeps,
                        model=task.model)
        xs, sens, diverged = simulate(system, policy, task.x0, np.zeros((2, task.horizon, task.nu)))
        assert not diverged.any()
        np.testing.assert_array_equal(xs[0], nominal.x[0])
        np.testing.assert_array_equal(sens[1], nominal.sensordata[0, -1])
