"""Horizon continuation (``--warm-start grow``): the prefix schedule, and on the real simulator a balance task
that one plain start fails and the continuation solves; deterministic, its work counted in the totals."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from d2c import optimize, taskfile, tasks
from d2c.optimize import Problem, continuation, ilqr
from d2c.optimize.continuation import GrowOptions, horizons
from d2c.train import TrainConfig, initial_controls, streams, train

from conftest import d2c, file_checkpoints

# Two poles on a cart, balanced from a tilt. The upper pole falls within a few tenths of a second, so the zero
# initial controls end with both poles swinging far from upright.
DOUBLE_POLE = """
<mujoco model="double pole on a cart">
  <option timestep="0.01" integrator="RK4"/>
  <default><joint damping="0.05"/></default>
  <worldbody>
    <geom name="rail" type="capsule" fromto="-1.2 0 0 1.2 0 0" size="0.02" contype="0" conaffinity="0"/>
    <body name="cart">
      <joint name="slider" type="slide" axis="1 0 0" range="-1 1"/>
      <geom name="cart" type="box" size="0.15 0.1 0.05" mass="10" contype="0" conaffinity="0"/>
      <body name="lower">
        <joint name="lower" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.6" size="0.045" mass="4" contype="0" conaffinity="0"/>
        <body name="upper" pos="0 0 0.6">
          <joint name="upper" type="hinge" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.6" size="0.045" mass="4" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="slider" gear="500" ctrlrange="-1 1"/></actuator>
</mujoco>
"""

TASK = """
model = "double_pole.xml"
horizon = 40
control_dt = 0.05
[initial]
qpos = [0.0, 0.2, -0.2]
[cost]
control = 0.1
[[cost.term]]
kind = "joint"
name = "slider"
running = 1.0
terminal = 100.0
velocity_terminal = 10.0
[[cost.term]]
kind = "joint"
name = "lower"
running = 10.0
terminal = 1000.0
velocity_terminal = 100.0
[[cost.term]]
kind = "joint"
name = "upper"
running = 10.0
terminal = 1000.0
velocity_terminal = 100.0
"""


@pytest.fixture(scope="module")
def double_pole(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("double_pole")
    (d / "double_pole.xml").write_text(DOUBLE_POLE)
    (d / "double_pole.toml").write_text(TASK)
    return d / "double_pole.toml"


def test_prefix_lengths_grow_by_the_factor_and_stay_below_the_horizon():
    assert horizons(40, GrowOptions()) == [5, 8, 12, 18, 27]
    assert horizons(6, GrowOptions()) == [5]
    assert horizons(5, GrowOptions()) == [] and horizons(3, GrowOptions()) == []
    assert horizons(10, GrowOptions(first=1, factor=1.01)) == list(range(1, 10))  # at least one step longer
    assert horizons(100, GrowOptions(first=10, factor=2.0)) == [10, 20, 40, 80]


@pytest.mark.parametrize("options, message", [
    (GrowOptions(first=0), "first prefix must be a whole number of steps >= 1"),
    (GrowOptions(factor=1.0), "growth factor must be > 1"),
    (GrowOptions(factor=float("nan")), "growth factor must be > 1"),
    (GrowOptions(max_iterations=0), "prefix iteration cap must be a whole number >= 1"),
])
def test_impossible_settings_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        horizons(40, options)


def test_grow_balances_what_one_plain_start_lets_fall(double_pole):
    task = taskfile.load(double_pole)
    opts = ilqr.ILQROptions()
    rng_init, rng_open, _ = streams(0)
    u0 = initial_controls(task, rng_init)
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        plain = optimize.solve(ilqr, problem, u0, opts, np.random.default_rng(1))
        grown = continuation.grow(ilqr, problem, u0, opts, np.random.default_rng(1))
        final = optimize.solve(ilqr, problem, grown.u, opts, np.random.default_rng(2))
    err = lambda s: float(task.cost.terminal_error(s.x[-1], s.sensordata[-1]))  # noqa: E731
    assert grown.horizons == [5, 8, 12, 18, 27] and len(grown.costs) == 5
    assert err(plain) > 1.0  # the poles are not up at the end
    assert err(final) < 0.05 and final.cost < 0.01 * plain.cost
    # the prefixes were solved: the controls beyond the last prefix are still the initial ones
    np.testing.assert_array_equal(grown.u[27:], u0[27:])
    assert grown.physics_steps > 0 and grown.iterations >= len(grown.horizons) - 1


def test_the_prefixes_run_without_the_momentum(double_pole):
    # the momentum acts on the final solve only (docs/design-ilqr.md): the prefixes' paths are the plain ones
    task = taskfile.load(double_pole)
    rng_init, _, _ = streams(0)
    u0 = initial_controls(task, rng_init)
    with_momentum = ilqr.ILQROptions(momentum=(2.0,))
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        plain = continuation.grow(ilqr, problem, u0, ilqr.ILQROptions(momentum=()), np.random.default_rng(1))
        grown = continuation.grow(ilqr, problem, u0, with_momentum, np.random.default_rng(1))
        # where it would have acted: the whole horizon solved from the same start
        a = optimize.solve(ilqr, problem, u0, ilqr.ILQROptions(momentum=()), np.random.default_rng(1))
        b = optimize.solve(ilqr, problem, u0, with_momentum, np.random.default_rng(1))
    np.testing.assert_array_equal(grown.u, plain.u)
    assert (grown.costs, grown.physics_steps) == (plain.costs, plain.physics_steps)
    assert b.rollouts != a.rollouts


def test_grow_reports_the_initial_cost_on_another_cost_from_the_same_rollout():
    """The unwrapped race grows start 0 on a goal copy but reports its initial cost on the task's cost: from
    the rollout grow makes anyway, so the report costs no rollout and changes nothing else."""
    task = tasks.load("cartpole")
    u0 = np.zeros((task.horizon, task.nu))
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        copy = dataclasses.replace(problem, cost=task.cost.with_targets(task.cost.goal_copies(task.x0)[1]))
        plain = continuation.grow(ilqr, copy, u0, ilqr.ILQROptions(), np.random.default_rng(3))
        told = continuation.grow(ilqr, copy, u0, ilqr.ILQROptions(), np.random.default_rng(3), report_cost=problem.cost)
        out = optimize.problem.OpenLoop(problem.x0, u0[None]).run(system)
    on_task = float(problem.cost.total(out.x, u0[None], out.sensordata)[0])
    assert told.initial_cost == on_task and plain.initial_cost != on_task
    assert (told.rollouts, told.physics_steps, told.costs) == (plain.rollouts, plain.physics_steps, plain.costs)
    np.testing.assert_array_equal(told.u, plain.u)


def test_train_with_grow_is_deterministic_and_counts_the_prefix_work(double_pole):
    task = taskfile.load(double_pole)
    config = TrainConfig(task=str(double_pole), starts=1, warm_start="grow", seed=3)
    a, b = train(task, config), train(task, config)
    np.testing.assert_array_equal(a.policy.u_nominal, b.policy.u_nominal)
    np.testing.assert_array_equal(a.policy.K, b.policy.K)
    s = a.summary
    race = s["race"]
    assert s["warm_start"] == "grow" and race["warm_start"]["kind"] == "grow"
    assert race["warm_start"]["horizons"] == [5, 8, 12, 18, 27]
    assert [r["draw"] for r in race["per_start"]] == ["grow"]
    assert race["physics_steps"] == race["warm_start"]["physics_steps"] + race["per_start"][0]["physics_steps"]
    assert s["terminal_error"] < 0.05


def test_cli_trains_with_grow_and_names_the_option_in_its_help(tmp_path):
    r = d2c("train", "--help")
    assert "grow" in r.stdout
    out = tmp_path / "run"
    r = d2c("train", "pendulum", "--warm-start", "grow", "--starts", "1", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["warm_start"] == "grow" and s["race"]["warm_start"]["horizons"] == [5, 8, 12, 18, 27]
    assert s["terminal_error"] < 0.1


def test_builtin_task_problems_accept_every_prefix():
    # a prefix problem is the task's problem with a shorter horizon: cost and rollouts follow the horizon
    task = tasks.load("pendulum")
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        for h in horizons(task.horizon, GrowOptions()):
            p = dataclasses.replace(problem, horizon=h)
            st = ilqr.init(p, np.zeros((h, task.nu)), ilqr.ILQROptions(), np.random.default_rng(0))
            assert st.u.shape == (h, task.nu) and st.x.shape[0] == h + 1 and np.isfinite(st.cost)


def test_prefix_tolerance_is_refused_when_not_positive():
    with pytest.raises(ValueError, match="prefix tolerance must be > 0"):
        horizons(40, GrowOptions(tol=0.0))


def test_resume_after_grow_from_any_checkpoint_is_bit_for_bit(tmp_path):
    """The prefixes run before the first checkpoint; a resumed run does not redo them and ends with the
    uninterrupted policy and race record (the record carries the prefix work)."""
    task = tasks.load("cartpole")  # its final solve after the prefixes takes several iterations (6 on seed 0)
    config = TrainConfig(task="cartpole", starts=1, warm_start="grow", seed=0, threads=1)
    states, keep = file_checkpoints(tmp_path)

    ref = train(task, config, checkpoint=keep)
    assert len(states) >= 2  # a race checkpoints once per round of iterations
    for k in range(len(states)):
        got = train(task, config, resume=states[k])
        np.testing.assert_array_equal(got.policy.u_nominal, ref.policy.u_nominal)
        np.testing.assert_array_equal(got.policy.K, ref.policy.K)
        assert got.summary["cost_history"] == ref.summary["cost_history"]
        assert json.dumps(got.summary["race"], sort_keys=True) == json.dumps(ref.summary["race"], sort_keys=True)


def test_the_callback_sees_every_prefix_iteration_and_can_end_the_growing(double_pole):
    task = taskfile.load(double_pole)
    opts = ilqr.ILQROptions()
    u0 = initial_controls(task, streams(0)[0])
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        seen = []
        full = continuation.grow(ilqr, problem, u0, opts, np.random.default_rng(1),
                                 callback=lambda it, cost, info: seen.append((it, info["prefix"])))
        assert [it for it, _ in seen] == list(range(1, full.iterations + 1))  # a running count over the prefixes
        assert {h for _, h in seen} <= set(full.horizons)
        stop_at = seen[2][0]
        cut = continuation.grow(ilqr, problem, u0, opts, np.random.default_rng(1),
                                callback=lambda it, cost, info: it >= stop_at)
    assert cut.iterations == stop_at and cut.horizons == full.horizons[:len(cut.costs)]
    assert len(cut.horizons) < len(full.horizons)


def test_ctrl_c_while_the_prefixes_run_stops_at_once_and_leaves_nothing(tmp_path):
    """Ctrl-C is seen after every prefix iteration (swimmer6's prefixes take seconds): exit 130 with the
    one line that says there is nothing to resume, and no run directory."""
    import os
    import signal
    import time

    from conftest import d2c_foreground

    out = tmp_path / "run"
    proc = d2c_foreground("train", "swimmer6", "--out", str(out))
    seen = b""
    while b"it [" not in seen:  # the progress bar appears at the first prefix iteration
        chunk = os.read(proc.stderr.fileno(), 4096)
        assert chunk, "d2c ended before its first iteration"
        seen += chunk
    sent = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and time.time() - sent < 10, err
    assert err.strip().splitlines()[-1] == ("d2c: error: interrupted before the first checkpoint; nothing to "
                                            "resume, start again")
    assert "Traceback" not in err and not out.exists()


def test_the_default_race_grows_start_0_towards_the_nearest_goal_copy_and_balances(double_pole):
    """Both hinges start tilted (0.2, -0.2) and their goals wrap: four goal copies, nearest first (0, 0); the
    default race of nine unwrapped starts grows start 0 towards it, and that start balances the poles
    (towards the product order's first copy, (0, -2 pi), it made the upper pole turn once and lost)."""
    task = taskfile.load(double_pole)
    copies = task.cost.goal_copies(task.x0)
    assert copies[0] == {"lower": 0.0, "upper": 0.0} and len(copies) == 4
    dist = [sum(abs(t - task.x0[i]) for i, t in zip((1, 2), (c["lower"], c["upper"]))) for c in copies]
    assert dist == sorted(dist)
    s = train(task, TrainConfig(task="double_pole")).summary
    race = s["race"]
    assert s["starts"] == 9 and s["warm_start"] == "unwrap"
    assert race["winner"] == 0 and race["per_start"][0]["draw"] == "task, grown"
    assert race["per_start"][0]["goal"] == {"lower": 0.0, "upper": 0.0}
    assert s["terminal_error"] < 0.05
