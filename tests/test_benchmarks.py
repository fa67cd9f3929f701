"""The benchmark scripts still measure what they say (they import d2c's internals by name)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from d2c import tasks

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_profile_times_every_part(tmp_path, monkeypatch):
    # A timer wrapped around a function training no longer calls would read 0 s: every part must see time.
    profile_ilqr = _load("profile_ilqr")
    monkeypatch.setattr(sys, "argv", ["profile_ilqr.py", "--tasks", "pendulum", "--out", str(tmp_path)])
    profile_ilqr.main()
    (row,) = json.loads((tmp_path / "profile_ilqr.json").read_text())
    parts = row["parts_seconds"]
    assert set(parts) == {"step", "collect", "forward", "backward", "cost", "other"}
    for key in ("step", "collect", "forward", "backward", "cost"):
        assert parts[key] > 0, key
    assert sum(parts.values()) == pytest.approx(row["total_seconds"])
    assert parts["other"] >= 0
    assert (tmp_path / "profile_ilqr.md").read_text().startswith("| part | pendulum")


def test_variants_counts_are_those_of_a_single_start():
    ilqr_variants = _load("ilqr_variants")
    row = ilqr_variants.run("pendulum", 0, {})
    assert row["iterations"] > 0 and row["physics_steps"] > 0
    assert row["within_1pc_iteration"] <= row["iterations"]
    again = ilqr_variants.run("pendulum", 0, {})
    assert (again["cost"], again["physics_steps"]) == (row["cost"], row["physics_steps"])


def test_variants_train_mode_runs_the_default_command_with_the_variant():
    from d2c import train
    ilqr_variants = _load("ilqr_variants")
    method_options = train.method_options
    plain = ilqr_variants.run_train("pendulum", 0, {"expand_alphas": []})
    default = ilqr_variants.run_train("pendulum", 0, {})
    assert train.method_options is method_options
    # the default command's race (5 starts), with the variant's options in it: expansion off takes longer
    assert plain["iterations"] > default["iterations"] and plain["cost"] > default["cost"]
    assert default["cost"] == train.train(tasks.load("pendulum"), train.TrainConfig(task="pendulum")).summary[
        "final_cost"]


def test_table1_time_to_within_one_percent_counts_a_grown_start_from_the_beginning(tmp_path):
    # The acrobot is grown: its prefixes report their own (shorter-horizon, lower) costs to the progress
    # callback, and its whole horizon takes one iteration after them; the first whole-horizon cost within
    # 1 % comes after all the prefixes, not at the first report.
    table1 = _load("table1")
    row = table1.run_one("acrobot", "ilqr", 0, 2, 30.0, tmp_path)
    assert row["solved"]
    assert 0.5 * row["open_loop_seconds"] <= row["seconds_to_within_1pct"] <= row["open_loop_seconds"]


def test_replan_not_worse_is_at_or_below_up_to_rounding_only():
    replan = _load("replan")
    assert replan.not_worse(0.04614823138453446, 0.04614823138453444)  # the last bits, no replans
    assert not replan.not_worse(0.04614823138453446 * (1 + 1e-9), 0.04614823138453444)
    assert replan.not_worse(0.4, 0.5) and not replan.not_worse(0.5, 0.4)
    assert replan.not_worse(0.5, None) and not replan.not_worse(None, 0.4)


def test_creep_grid_sees_the_pendulum_model_right_locally_and_at_full_steps():
    # iLQR's own quadratic model predicts small steps: actual / predicted -> 1 at the smallest step size;
    # unlike the swimmer's, the pendulum's model reaches to the full step at mu = 0 (gains grow with alpha).
    creep_grid = _load("creep_grid")
    (rec,) = creep_grid.grid("pendulum", [3])
    assert rec["iteration"] == 3
    rows = {row["mu"]: row for row in rec["rows"]}
    assert set(rows) == set(creep_grid.MUS) and all(row["ratio"] is not None for row in rec["rows"])
    assert rows[0.0]["ratio"] == pytest.approx(1.0, abs=0.02)
    assert all(0.75 < row["ratio"] < 1.25 for row in rec["rows"])
    gains = rows[0.0]["gains"]  # over ALPHAS, largest first
    assert all(g > 0 for g in gains) and gains == sorted(gains, reverse=True)


def test_heldout_writes_loadable_task_files_and_solves_the_small_ones(tmp_path):
    # Every held-out task is a task file d2c loads as a user's would; the two single-start ones are
    # solved on a replay of the saved policy (the cart-pole variants race for 7-14 s: the benchmark's job).
    from d2c import taskfile

    heldout = _load("heldout")
    for name in heldout.TASKS:
        path, solved_below = heldout.write_task(name, tmp_path)
        task = taskfile.load(path)
        assert task.name == name and solved_below > 0
    heldout.main(["--tasks", "reacher", "point_mass", "--seeds", "0", "--out", str(tmp_path), "--name", "h"])
    written = json.loads((tmp_path / "h.json").read_text())
    summary = written["summary"]
    assert [s["task"] for s in summary] == ["reacher", "point_mass"]
    assert all(s["solved"] == s["seeds"] == 1 for s in summary)
    assert "| reacher | 1 of 1" in (tmp_path / "h.md").read_text()
    # The host's speed at both ends of the run (benchmarks/hostspeed.py), so that its seconds can be read later.
    for end in ("host_speed_start", "host_speed_end"):
        speed = written["meta"][end]
        assert speed["task"] == "cartpole" and speed["closed_loop_us"] > 0 and speed["one_step_us"] > 0
    assert f"{written['meta']['host_speed_start']['closed_loop_us']:.2f} / " in (tmp_path / "h.md").read_text()


def test_cem_variants_trains_with_the_variant_and_restores_the_defaults(tmp_path):
    # The finger starts on a plateau, so the default command runs the sampled warm start: a variant of
    # its settings must change the answer, '{}' must be the default command's, and nothing may leak.
    from d2c import starts, taskfile, train
    from d2c.optimize import sampling

    heldout, cem_variants = _load("heldout"), _load("cem_variants")
    path, solved_below = heldout.write_task("finger", tmp_path)
    plain = cem_variants.run(str(path), {}, [0], solved_below)
    other = cem_variants.run(str(path), {"knots": 10, "plateau_starts": 6}, [0], solved_below)
    assert sampling.CEMOptions().knots == 6 and starts.PLATEAU_STARTS == 5
    assert plain["seeds"][0]["final_cost"] == train.train(taskfile.load(path), train.TrainConfig(
        task=str(path))).summary["final_cost"]
    assert other["seeds"][0]["final_cost"] != plain["seeds"][0]["final_cost"]
    with pytest.raises(SystemExit, match="unknown setting"):
        cem_variants.run(str(path), {"knot": 10}, [0], solved_below)


def test_creep_grid_probes_a_race_start_on_its_unwrapped_goal():
    # --race-start K: start K of the default race, on the first stage's problem (cart-pole: its unwrapped
    # goal copy), so its iterations are those of the race's stage, not the single start's 12-step solve.
    creep_grid = _load("creep_grid")
    (rec,) = creep_grid.grid("cartpole", [20], race_start=4, mus=(0.0, 1000.0))
    assert rec["iteration"] == 20 and [row["mu"] for row in rec["rows"]] == [0.0, 1000.0]
    assert all(row["ratio"] is not None and 0.5 < row["ratio"] < 2.0 for row in rec["rows"])
    with pytest.raises(SystemExit, match="race-start"):
        creep_grid.grid("cartpole", [1], race_start=5)


def test_merge_variants_trains_with_the_tolerance_and_restores_the_default():
    # Pendulum seed 0: its two starts aimed at 2 pi stay 1.1-6 % apart for 20 rounds, so the 1 % rule
    # runs both to the end (docs/multistart.md, "Merging at 5 %"); the default merges them at once.
    from d2c import starts, train

    merge_variants = _load("merge_variants")
    default = merge_variants.run("pendulum", 0, starts.MERGE, None)
    tight = merge_variants.run("pendulum", 0, 0.01, None)
    assert starts.MERGE == 0.05
    plain = train.train(tasks.load("pendulum"), train.TrainConfig(task="pendulum")).summary
    assert (default["final_cost"], default["physics_steps"]) == (plain["final_cost"], plain["physics_steps"])
    assert tight["physics_steps"] > 1.2 * default["physics_steps"]
    # Without the mirror rule seed 0's swings to the left and to the right both run to the end (docs/multistart.md,
    # "Mirrored starts"): the same winner and cost, more physics; the default is restored.
    no_mirror = merge_variants.run("pendulum", 0, starts.MERGE, None, 0.0)
    assert starts.MIRROR == 0.05 and default["mirror"] == 0.05 and no_mirror["mirror"] == 0.0
    assert no_mirror["final_cost"] == default["final_cost"]
    assert no_mirror["physics_steps"] > 1.3 * default["physics_steps"]


def test_replan_noise_steps_confines_the_noise_to_its_steps():
    # No noise inside the window's complement: the window 0:0 is the noiseless nominal (no re-solve, the
    # trained plan's terminal error); noise in the last step only cannot be corrected, so it shows.
    noise_steps = _load("replan_noise_steps")
    quiet, = noise_steps.run("pendulum", ["defaults"], "0:0", 0.3, 4, 0)
    last, = noise_steps.run("pendulum", ["defaults"], "29:30", 0.3, 4, 0)
    assert quiet["replans"] == 0 and np.all(quiet["errors"] < 1e-3)
    assert last["replans"] == 0 and np.all(last["errors"] > quiet["errors"])


def test_replan_hold_runs_past_the_horizon_and_writes_its_table(tmp_path):
    # Without noise the yardstick and a window both hold the swung-up pendulum; the table names every row.
    replan_hold = _load("replan_hold")
    assert replan_hold.main(["--tasks", "pendulum", "--variants", "window=10", "--levels", "0", "--runs", "2",
                             "--horizons", "2", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "replan_hold.json").read_text())["rows"]
    assert [r["variant"] for r in rows] == [replan_hold.HOLD, "window=10"]
    assert all(r["steps"] == 60 and r["held_max"] < 1e-2 and r["above"] == 0 for r in rows)
    assert rows[1]["replans_per_run"] >= 3  # a 10-step plan past T runs out every 10 steps
    assert "| pendulum | 0 % | window=10 |" in (tmp_path / "replan_hold.md").read_text()


def test_replan_candidates_counts_every_judged_replan_and_leaves_the_episodes_as_they_are():
    # The counting replanner only records: its episodes make the plain replanner's re-solves, every row's
    # fractions add up to 1, and on the cart-pole at 50 % each kind of candidate is kept somewhere.
    from d2c.replan import Replanner, ReplanOptions, run_episodes
    from d2c.train import TrainConfig, train

    rc = _load("replan_candidates")
    rows, (work,) = rc.count("cartpole", [0.5], 3, 5, 0)
    assert all(abs(sum(r[k] for k in rc.KINDS) - 1) < 1e-12 for r in rows)
    assert all(any(r[k] > 0 for r in rows) for k in rc.KINDS)
    # Every part simulates something, and the two re-solves of a replan share one initial rollout and identification.
    assert all(work[part] > 0 for part in rc.PARTS) and work["starts_per_replan"] == 1
    assert work["replans"] == sum(r["replans"] for r in rows)
    task = tasks.load("cartpole")
    policy = train(task, TrainConfig(task="cartpole", threads=1)).policy
    std = 0.5 * float(np.max(np.abs(policy.u_nominal)))
    with task.system(1) as system:
        plain = Replanner(task, policy, ReplanOptions(noise_std=std), system=system, seed=0)
        w = np.random.default_rng([0, 7]).standard_normal((3, task.horizon, task.nu)) * std
        ep = run_episodes(plain, w)
    assert sum(r["replans"] for r in rows) == int(ep.replans.sum()) > 0


def test_replan_floor_stays_below_what_replanning_takes_and_counts_what_the_replans_ask_for():
    # The floor is physics steps x the fastest measured rate: the real replans must take longer (a count that
    # double-counted, or a rate measured wrong, would put it above them), and the physics steps per replan must
    # be what evaluation.json reports for the same options, draws and level.
    from d2c.evaluate import evaluate
    from d2c.train import TrainConfig, train

    floor = _load("replan_floor")
    rec = floor.measure("pendulum", ["defaults"], runs=1, speed_runs=2, threads=1)
    rate = rec["seconds_per_physics_step"]
    assert 0 < rate["floor"] == min(rate["closed_loop"], rate["one_step"])
    row, = rec["rows"]
    assert row["physics_steps_per_replan"] > 0
    assert row["replan_floor_seconds"] < row["replan_seconds_median"]
    assert 0 < row["evaluation_floor_seconds"] < row["evaluation_seconds_per_100_runs"]
    task = tasks.load("pendulum")
    policy = train(task, TrainConfig(task="pendulum", threads=1)).policy
    with task.system(1) as system:
        again = evaluate(system, policy, task.cost, task.x0, np.array([0.5]), 2, seed=1,
                         replan=(task, floor.parse_variant("mode=always")), loops=())
    assert again["levels"][0]["replanning"]["physics_steps_per_replan"] == row["physics_steps_per_replan"]
