"""What replanning costs the simulator, and the floor that puts under the replanning speed targets.

Replanning's time is rollouts of the real simulator plus Python. The rollouts cannot go faster than
this machine's physics rate (the compiled closed loop or MuJoCo's batched ``rollout`` on all threads,
whichever is faster), so ``physics steps x seconds per physics step`` is a floor under any replanner
that asks for those physics steps, however its Python is written. For each task and each replanner
configuration (a comma list of ``ReplanOptions`` fields, as in ``benchmarks/replan_variants.py``):

- mode ``always`` at 50 % noise, ``--speed-runs`` runs (as ``benchmarks/replan.py`` measures speed):
  the median wall time of one replan, the physics steps per replan and their floor;
- the whole 21-level evaluation in the configuration's own mode (``threshold`` unless given) with
  ``--runs`` runs per level: its mean terminal errors, its physics steps scaled to 100 runs per level
  and their floor, against the 2-minute target for 21 x 100 runs.

    PYTHONPATH=src python benchmarks/replan_floor.py --tasks pendulum cartpole --runs 10

Writes benchmarks/results/replan_floor.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from d2c import fileio, tasks
from d2c.evaluate import evaluate, parse_levels
from d2c.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from hostspeed import physics_rate  # noqa: E402
from replan_variants import parse_variant  # noqa: E402

RESULTS = Path(__file__).parent / "results"
CONFIGS = ["defaults", "candidates=auto", "second_settle=off,extra_iterations=0"]
TARGET_REPLAN_SECONDS = 0.010  # issue 11: median replan <= 10 % of the 0.1 s control step
TARGET_EVALUATION_SECONDS = 120.0  # issue 11: 21 levels x 100 runs (cart-pole, threshold)


def measure(name: str, configs: list[str], runs: int, speed_runs: int, threads: int) -> dict:
    task = tasks.load(name)
    policy = train(task, TrainConfig(task=name, threads=threads)).policy
    rows = []
    with task.system(threads) as system:
        rate = physics_rate(system, task)
        print(f"{name}: {1e6 * rate['closed_loop']:.2f} us per physics step in the closed loop, "
              f"{1e6 * rate['one_step']:.2f} us in one-step rollouts ({threads} threads)", flush=True)
        for config in configs:
            options = parse_variant(config)
            sp = evaluate(system, policy, task.cost, task.x0, np.array([0.5]), speed_runs, seed=1,
                          replan=(task, dataclasses.replace(options, mode="always")), loops=())
            lv = sp["levels"][0]["replanning"]
            speed_physics = lv["physics_steps_per_replan"]
            t0 = time.perf_counter()
            ev = evaluate(system, policy, task.cost, task.x0, parse_levels("0:1:0.05"), runs, seed=0,
                          replan=(task, options))
            seconds = time.perf_counter() - t0
            total = sum(e["replanning"]["physics_steps_per_replan"] * e["replanning"]["replans_per_run"] * 100
                        for e in ev["levels"] if e["replanning"]["physics_steps_per_replan"] is not None)
            row = {
                "config": config, "options": ev["replanning_options"],
                "replan_seconds_median": sp["replanning_seconds_per_step"]["median"],
                "physics_steps_per_replan": speed_physics,
                "replan_floor_seconds": speed_physics * rate["floor"],
                "evaluation_runs": runs, "evaluation_seconds": seconds,
                "evaluation_seconds_per_100_runs": seconds * 100 / runs,
                "evaluation_physics_steps_per_100_runs": total,
                "evaluation_floor_seconds": total * rate["floor"],
                "replans_per_run": [e["replanning"]["replans_per_run"] for e in ev["levels"]],
                "levels": [e["noise"] for e in ev["levels"]],
                "replanning_mean": [e["replanning"]["mean"] for e in ev["levels"]],
                "lqr_mean": [e["closed_loop"]["mean"] for e in ev["levels"]],
            }
            rows.append(row)
            print(f"  {config:40s} replan {1e3 * row['replan_seconds_median']:.1f} ms, {speed_physics:.0f} physics "
                  f"steps, floor {1e3 * row['replan_floor_seconds']:.1f} ms; evaluation {seconds:.0f} s for {runs} runs, "
                  f"floor at 100 runs {row['evaluation_floor_seconds']:.0f} s", flush=True)
    return {"task": name, "control_dt": task.control_dt, "seconds_per_physics_step": rate, "rows": rows}


def markdown(records: list[dict], meta: dict) -> str:
    lines = ["# What replanning costs the simulator, and the floor under its speed targets", "",
             "Floor = physics steps x this machine's fastest seconds per physics step on all threads (the compiled "
             "closed loop or batched one-step rollouts): no replanner that asks for those physics steps can be faster. "
             f"Targets (issue 11): one replan (mode always) <= {1e3 * TARGET_REPLAN_SECONDS:g} ms; the 21-level x "
             f"100-run evaluation (threshold) <= {TARGET_EVALUATION_SECONDS:g} s.", ""]
    for rec in records:
        rate = rec["seconds_per_physics_step"]
        lines += [f"## {rec['task']} ({1e6 * rate['closed_loop']:.2f} us per physics step in the closed loop, "
                  f"{1e6 * rate['one_step']:.2f} us in one-step rollouts)", "",
                  "| replanner | one replan: median ms | physics steps | floor ms | evaluation s at "
                  f"{rec['rows'][0]['evaluation_runs']} runs (x {100 / rec['rows'][0]['evaluation_runs']:g}) | "
                  "physics steps at 100 runs | floor s at 100 runs | replanning mean at 20 / 50 / 100 % |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in rec["rows"]:
            means = {round(lv, 9): m for lv, m in zip(r["levels"], r["replanning_mean"])}
            lines.append(f"| {r['config']} | {1e3 * r['replan_seconds_median']:.1f} | {r['physics_steps_per_replan']:.0f} | "
                         f"{1e3 * r['replan_floor_seconds']:.1f} | {r['evaluation_seconds']:.0f} "
                         f"({r['evaluation_seconds_per_100_runs']:.0f}) | {r['evaluation_physics_steps_per_100_runs']:.3g} | "
                         f"{r['evaluation_floor_seconds']:.0f} | "
                         + " / ".join(f"{means.get(lv, float('nan')):.3g}" for lv in (0.2, 0.5, 1.0)) + " |")
        lines.append("")
    lines.append(f"Machine: {meta['machine']}, load average {meta['load_start']:.2f} at the start, "
                 f"{meta['load_end']:.2f} at the end. Command: `{meta['command']}`.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=["pendulum", "cartpole"])
    parser.add_argument("--configs", nargs="*", default=CONFIGS)
    parser.add_argument("--runs", type=int, default=10, help="runs per level of the 21-level evaluation")
    parser.add_argument("--speed-runs", type=int, default=20)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_start = os.getloadavg()[0]
    records = [measure(name, args.configs, args.runs, args.speed_runs, args.threads) for name in args.tasks]
    meta = {"machine": f"{os.cpu_count()} cores, {platform.platform()}, mujoco {mujoco.__version__}",
            "load_start": load_start, "load_end": os.getloadavg()[0],
            "command": "PYTHONPATH=src python benchmarks/replan_floor.py --tasks " + " ".join(args.tasks)
            + " --configs " + " ".join(args.configs) + f" --runs {args.runs} --speed-runs {args.speed_runs}"}
    args.out.mkdir(parents=True, exist_ok=True)
    fileio.write_json(args.out / "replan_floor.json", {"meta": meta, "tasks": records})
    fileio.write_text(args.out / "replan_floor.md", markdown(records, meta))
    print(f"-> {args.out / 'replan_floor.md'}")


if __name__ == "__main__":
    main()
