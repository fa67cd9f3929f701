"""Holding the goal past the deadline: replanning with a receding window over episodes longer than T.

Trains each task once (default command, one thread), then runs the replanner's episodes of
``--horizons`` x T control steps with a window (``ReplanOptions(window=W, steps=...)``, each
variant as in ``replan_variants.py``: "defaults" or KEY=VALUE,...) under noise levels x u_max
(the same standard normal draws for every variant). Past T only the window's re-solves plan,
their states from T on scored with the task's terminal weights (docs/replanning.md, "Past the
deadline"). Per level and variant: the task's terminal error at every state after T (the
largest per run: median and max over the runs, and how many runs' largest exceeds ``--above``),
the terminal error at the end, re-solves per run and the median seconds per re-solve. The yardstick
row "to T, then LQR hold": the default replanner (shrinking horizon) up to T, then no re-solve, the
LQR law that holds the trained plan's last state (``Replanner._holding_law``) from each run's state
at T, under the same draws.
Prints a table and writes benchmarks/results/replan_hold.{json,md}.

    PYTHONPATH=src python benchmarks/replan_hold.py --tasks pendulum cartpole --variants window=10 window=30 \
        "window=10,mode=always" --levels 0 0.05 0.1 0.2 --runs 20
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from d2c import taskfile
from d2c.replan import Replanner, ReplanOptions, run_episodes
from d2c.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from replan_variants import parse_variant  # noqa: E402

RESULTS = Path(__file__).parent / "results"
HOLD = "to T, then LQR hold"


def held_errors(task, system, x: np.ndarray, sensordata_end: np.ndarray, start: int) -> np.ndarray:
    """(runs, L + 1 - start): the task's terminal error at every state from ``start`` on."""
    states = x[:, start:]
    if task.cost.positions:  # position terms read the sensors at each state
        sens = system.sensors(states.reshape(-1, states.shape[-1])).reshape(states.shape[:2] + (-1,))
    else:
        sens = np.zeros(states.shape[:2] + (system.nsensordata,))
    return task.cost.terminal_error(states, sens)


def lqr_hold(task, policy, system, w: np.ndarray, std: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The yardstick: (states (runs, L+1, nq+nv), sensordata at the end, replans) of the default replanner to T,
    then the trained plan's holding law under the rest of the draws ``w`` (already scaled)."""
    from d2c.optimize.problem import serve

    T = task.horizon
    rp = Replanner(task, policy, ReplanOptions(noise_std=std), system=system)
    ep = run_episodes(rp, w[:, :T])
    u_hold, K_hold = serve(system, rp._holding_law(rp.initial_plan))
    rest = w.shape[1] - T
    full = system.full_state(ep.x[:, T])
    full[:, 0] = T * system.control_dt
    out, _ = system.closed_loop(full, u_hold + w[:, T:], np.broadcast_to(K_hold, (rest,) + K_hold.shape),
                                np.broadcast_to(policy.x_nominal[-1], (rest, policy.x_nominal.shape[1])),
                                task.control_low, task.control_high)
    return np.concatenate([ep.x[:, :T], out.x], axis=1), out.sensordata[:, -1], ep.replans


def run(task_arg: str, variants: list[str], levels: list[float], runs: int, horizons: int, seed: int,
        above: float) -> list[dict]:
    task = taskfile.load_task(task_arg)
    policy = train(task, TrainConfig(task=task_arg, threads=1)).policy
    u_max = float(np.max(np.abs(policy.u_nominal)))  # as d2c.evaluate defines the noise levels
    T = task.horizon
    steps = horizons * T
    rows = []
    with task.system(1) as system:
        w = np.random.default_rng(seed).standard_normal((runs, steps, system.nu))
        for level in levels:
            std = level * u_max
            for variant in [HOLD] + variants:
                t0 = time.perf_counter()
                if variant == HOLD:
                    x, sens_end, replans = lqr_hold(task, policy, system, std * w, std)
                    diverged, seconds = 0, []
                else:
                    options = dataclasses.replace(parse_variant(variant), steps=steps, noise_std=std)
                    ep = run_episodes(Replanner(task, policy, options, system=system), std * w)
                    x, sens_end, replans = ep.x, ep.sensordata, ep.replans
                    diverged, seconds = int(ep.diverged.sum()), ep.replan_seconds
                wall = time.perf_counter() - t0
                held = held_errors(task, system, x, sens_end, T).max(axis=1)
                final = task.cost.terminal_error(x[:, -1], sens_end)
                row = {"task": task.name, "variant": variant, "level": level, "steps": steps,
                       "held_median": float(np.median(held)), "held_max": float(held.max()),
                       "above": int(np.sum(held > above)), "final_mean": float(final.mean()),
                       "diverged": diverged, "replans_per_run": float(np.mean(replans)),
                       "seconds_per_replan": float(np.median(seconds)) if seconds else 0.0, "wall_seconds": wall}
                rows.append(row)
                print(f"{task.name:9s} {100 * level:4g} %  {variant:28s} after T: median {row['held_median']:.4f}"
                      f" max {row['held_max']:.4f} above {above:g}: {row['above']}/{runs}  final {row['final_mean']:.4f}"
                      f"  re-solves {row['replans_per_run']:.1f}  {1e3 * row['seconds_per_replan']:.1f} ms", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["pendulum", "cartpole"])
    parser.add_argument("--variants", nargs="+", default=["window=10", "window=30", "window=10,mode=always"])
    parser.add_argument("--levels", nargs="+", type=float, default=[0.0, 0.05, 0.1, 0.2])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--horizons", type=int, default=3, help="episode length in multiples of T (>= 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--above", type=float, default=1.0, help="count the runs whose error after T exceeds this")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.horizons < 2 or args.runs < 1:
        parser.error("--horizons must be >= 2 and --runs >= 1")
    load = os.getloadavg()[0]
    rows = [r for t in args.tasks for r in run(t, args.variants, args.levels, args.runs, args.horizons, args.seed,
                                                 args.above)]
    command = "PYTHONPATH=src python benchmarks/replan_hold.py " + " ".join(sys.argv[1:] if argv is None else argv)
    meta = {"command": command, "machine": f"{os.cpu_count()} cores, {platform.platform()}",
            "load_start": load, "load_end": os.getloadavg()[0]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "replan_hold.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = ["| task | noise | variant | largest error after T: median / max over runs | runs above "
             f"{args.above:g} | final error (mean) | re-solves per run | ms per re-solve |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {100 * r['level']:g} % | {r['variant']} | {r['held_median']:.3g} / "
                     f"{r['held_max']:.3g} | {r['above']} of {args.runs} | {r['final_mean']:.3g} | "
                     f"{r['replans_per_run']:.1f} | {1e3 * r['seconds_per_replan']:.3g} |")
    lines += ["", f"Episodes of {args.horizons} x T steps, {args.runs} runs per row, the same draws in every row; "
              f"the error is the task's terminal error at each state after T. Machine: {meta['machine']}, load "
              f"average {meta['load_start']:.2f} at the start, {meta['load_end']:.2f} at the end. Command: "
              f"`{command}`."]
    (args.out / "replan_hold.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
