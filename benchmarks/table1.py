"""Reproduce the paper's Table I on this machine: every built-in task, methods
ilqr (model-free, the default), ilqr-model and gd (time-capped), side by side with
the paper's and the authors' D2C 2.0 numbers (shared/reference/facts.md).

For every run: open- and closed-loop seconds, iterations, rollouts, physics
steps, final cost, the terminal error on a replay of the *saved* policy (the
run directory is written, loaded back and simulated closed loop without
noise), the rollout floor (the time ``mujoco.rollout`` alone takes for the
same number of physics steps, measured here on full-length open-loop
trajectories with the run's thread count) and the ratio total / floor; the
time to within 1 % of the final cost (from the progress callback: what a user
waits for a usable answer); and the physics steps of D2C 2.0's identification
alone, 2 n T x iterations (central differences with n perturbations per step,
one physics step per control step, facts.md section 2), a lower bound of its
physics per solve.

    PYTHONPATH=src python benchmarks/table1.py            # all tasks, writes benchmarks/results/
    PYTHONPATH=src python benchmarks/table1.py --tasks pendulum cartpole --gd-cap 30
    PYTHONPATH=src python benchmarks/table1.py --gd-cap 30 --momentum 0 2   # iLQR rows without and with
        # its momentum (d2c train --momentum), interleaved per task: before / after on one machine in one run

Writes benchmarks/results/table1.json and table1.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostspeed  # noqa: E402

from d2c import rundir, tasks  # noqa: E402
from d2c.evaluate import simulate  # noqa: E402
from d2c.policy import Policy  # noqa: E402
from d2c.system import MujocoSystem  # noqa: E402
from d2c.train import TrainConfig, train  # noqa: E402

# Table I of the paper (training seconds, D2C open / closed loop) and the
# authors' D2C 2.0 logs (facts.md sections 1 and 2); None: not reported.
PAPER = {
    "pendulum": (12.9, 0.1),
    "cartpole": (15.0, 1.33),
    "swimmer3": (4001.0, 4.6),
    "swimmer3-fine": (7861.0, 13.1),
    "swimmer6": (3585.4, 16.4),
    "swimmer6-fine": (9489.3, 26.5),
}
D2C2 = {"pendulum": "0.17-0.23", "cartpole": "1.1-1.6", "swimmer3": "169-197", "swimmer6": "108-136",
        "acrobot": "47-58", "fish": "53-57"}
# The issues' targets for the default method (open + closed loop, seconds;
# acrobot and fish: the median over seeds, benchmarks/seeds.py).
TARGETS = {"pendulum": 0.2, "cartpole": 0.5, "swimmer3": 10.0, "swimmer6": 15.0, "acrobot": 3.0, "fish": 10.0}
SOLVED = {"pendulum": 0.1, "cartpole": 0.1, "acrobot": 0.1}  # swimmers, fish: 0.05 m
METHODS = ("ilqr", "ilqr-model", "gd")
# D2C 2.0 (facts.md section 2): perturbations n per step and iterations (low, high) per task.
D2C2_ID = {"pendulum": (10, 30, 10, 10), "cartpole": (25, 30, 35, 65), "swimmer3": (40, 800, 100, 150),
           "swimmer6": (25, 900, 100, 250)}


def d2c2_physics(name: str) -> str | None:
    """D2C 2.0's identification physics steps per solve, 2 n T x iterations, as "low-high" (None: not logged)."""
    if name not in D2C2_ID:
        return None
    n, horizon, lo, hi = D2C2_ID[name]
    lo, hi = 2 * n * horizon * lo, 2 * n * horizon * hi
    return f"{lo:.3g}" if lo == hi else f"{lo:.3g}-{hi:.3g}"


def rollout_floor(task, physics_steps: int, threads: int) -> float:
    """Seconds ``mujoco.rollout`` alone takes for ``physics_steps`` steps of this task.

    Full-length open-loop trajectories (random controls within 30 % of the
    limits), batched across ``threads`` threads; the time of a batch that covers
    at least min(physics_steps, 2e6) steps is scaled to physics_steps.
    """
    m = task.model
    steps_per_traj = task.horizon * task.substeps + 1
    n = int(np.clip(min(physics_steps, 2_000_000) // steps_per_traj, 2 * threads, 4096))
    rng = np.random.default_rng(0)
    half = 0.5 * (task.control_high - task.control_low)
    ctrl = np.clip(0.3 * half * rng.standard_normal((n, steps_per_traj, task.nu)), task.control_low, task.control_high)
    with MujocoSystem(m, task.substeps, nthread=threads) as system:
        x0 = np.repeat(system.full_state(task.x0)[None], n, axis=0)
    data = [mujoco.MjData(m) for _ in range(threads)]
    with mujoco.rollout.Rollout(nthread=threads) as pool:
        pool.rollout(m, data, x0[:1], ctrl[:1])  # warm-up
        best = np.inf
        for _ in range(3):  # best of 3: the floor is what the hardware can do
            t0 = time.perf_counter()
            pool.rollout(m, data, x0, ctrl)
            best = min(best, time.perf_counter() - t0)
    return best * physics_steps / (n * steps_per_traj)


def replay_error(run_dir: Path, task) -> float:
    """Terminal error of the saved policy, replayed closed loop without noise."""
    policy = Policy.load(run_dir)
    with MujocoSystem(policy.model, policy.substeps, nthread=1) as system:
        xs, sens, diverged = simulate(system, policy, task.x0, np.zeros((1, policy.horizon, task.nu)))
    if diverged[0]:
        return float("inf")
    return float(task.cost.terminal_error(xs[0, -1], sens[0]))


def run_one(name: str, method: str, seed: int, threads: int, gd_cap: float, workdir: Path,
            momentum: float | None = None) -> dict:
    task = tasks.load(name)
    start = time.perf_counter()

    stamps: list[tuple[float, float]] = []

    def cap(it, cost, info):  # every iteration: (seconds, cost); gd only: stop at the time cap
        if "prefix" not in info:  # a grown start's shorter horizons have costs of their own, not comparable
            stamps.append((time.perf_counter() - start, float(cost)))
        return method == "gd" and time.perf_counter() - start > gd_cap

    load_before = os.getloadavg()
    result = train(task, TrainConfig(task=name, method=method, seed=seed, threads=threads, momentum=momentum),
                   callback=cap)
    load_after = os.getloadavg()
    out = rundir.write(workdir / f"{name}-{method}-{momentum}", task, result.policy, result.summary, seed)
    s = result.summary
    total = s["open_loop_seconds"] + s["closed_loop_seconds"]
    floor = rollout_floor(task, s["physics_steps"], s["threads"])
    error = replay_error(out, task)
    solved_below = SOLVED.get(name, 0.05)
    within = next((t for t, c in stamps if c <= s["final_cost"] + 0.01 * abs(s["final_cost"])), None)
    if within is not None and stamps:
        # on the clock of open_loop_seconds, which starts after the kernel loads and the simulator's set-up
        # (the first task of a process loads numba: 0.3 s that "total" does not count either); the last
        # stamp is the end of the open loop
        within = max(0.0, within - (stamps[-1][0] - s["open_loop_seconds"]))
    row = {
        "task": name,
        "method": method,
        "momentum": momentum,
        "horizon": task.horizon,
        "control_dt": task.control_dt,
        "open_loop_seconds": s["open_loop_seconds"],
        "closed_loop_seconds": s["closed_loop_seconds"],
        "total_seconds": total,
        "iterations": s["iterations"],
        "converged": s["converged"],
        "stop_reason": s["stop_reason"],
        "rollouts": s["rollouts"],
        "physics_steps": s["physics_steps"],
        "d2c2_physics_steps": d2c2_physics(name),
        "seconds_to_within_1pct": within,
        "initial_cost": s["initial_cost"],
        "final_cost": s["final_cost"],
        "terminal_error_replay": error,
        "solved": bool(error < solved_below),
        "solved_below": solved_below,
        "rollout_floor_seconds": floor,
        "total_over_floor": total / floor if floor > 0 else None,
        "gd_time_cap_seconds": gd_cap if method == "gd" else None,
        "loadavg_before": list(load_before),
        "loadavg_after": list(load_after),
        "paper_open_loop_seconds": PAPER.get(name, (None, None))[0],
        "paper_closed_loop_seconds": PAPER.get(name, (None, None))[1],
        "d2c2_seconds": D2C2.get(name),
        "target_seconds": TARGETS.get(name) if method == "ilqr" else None,
    }
    label = method if momentum is None else f"{method} m{momentum:g}"
    print(f"{name:14s} {label:14s} total {total:8.2f} s  it {s['iterations']:4d}  cost {s['final_cost']:10.5g}  "
          f"err {error:.4f}  floor {floor:6.2f} s  x{row['total_over_floor']:.2f}  load {load_after[0]:.2f}", flush=True)
    return row


def fmt(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}g}"


def markdown(rows: list[dict], meta: dict) -> str:
    head = ("task", "T x dt", "method", "open loop s", "closed loop s", "total s", "target s", "paper D2C open / closed s",
            "D2C 2.0 s", "s to within 1 % of final cost", "iterations", "rollouts", "physics steps",
            "D2C 2.0 identification physics steps", "final cost", "terminal error (replay)", "solved",
            "rollout floor s", "total / floor")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        paper = f"{fmt(r['paper_open_loop_seconds'])} / {fmt(r['paper_closed_loop_seconds'])}"
        method = r["method"] + (f" (cap {r['gd_time_cap_seconds']:g} s)" if r["gd_time_cap_seconds"] else "")
        if r.get("momentum") is not None:
            method += f" (momentum {r['momentum']:g})"
        cells = (r["task"], f"{r['horizon']} x {r['control_dt']:g}", method,
                 fmt(r["open_loop_seconds"]), fmt(r["closed_loop_seconds"]), fmt(r["total_seconds"]), fmt(r["target_seconds"]),
                 paper, fmt(r["d2c2_seconds"]), fmt(r["seconds_to_within_1pct"]), fmt(r["iterations"]), fmt(r["rollouts"]),
                 fmt(r["physics_steps"]), fmt(r["d2c2_physics_steps"]),
                 fmt(r["final_cost"], 6), fmt(r["terminal_error_replay"]), fmt(r["solved"]),
                 fmt(r["rollout_floor_seconds"]), fmt(r["total_over_floor"]))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Machine: {meta['cpu_count']} cores, {meta['platform']}, mujoco {meta['mujoco']}, "
                 f"load average at start {fmt(meta['loadavg_start'][0])}, at end {fmt(meta['loadavg_end'][0])} "
                 f"(the benchmark's own threads count in it). "
                 + (hostspeed.describe(meta.get("host_speed_start"), meta.get("host_speed_end")) + " "
                    if meta.get("host_speed_start") else "") + f"Command: `{meta['command']}`.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=tasks.names())
    parser.add_argument("--methods", nargs="*", default=list(METHODS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--gd-cap", type=float, default=60.0, help="gd wall-clock cap per task, seconds")
    parser.add_argument("--momentum", nargs="*", type=float, default=None,
                        help="d2c train's --momentum for the iLQR rows, one row per value (default: its own, 2)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    meta = {
        "command": "PYTHONPATH=src python benchmarks/table1.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "loadavg_start": list(os.getloadavg()),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host_speed_start": hostspeed.speed(args.threads),
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.tasks:
            for method in args.methods:
                for momentum in args.momentum if args.momentum and method != "gd" else [None]:
                    rows.append(run_one(name, method, args.seed, args.threads, args.gd_cap, Path(tmp), momentum))
    meta["loadavg_end"] = list(os.getloadavg())
    meta["host_speed_end"] = hostspeed.speed(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    (args.out / "table1.md").write_text(markdown(rows, meta))
    print(markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
