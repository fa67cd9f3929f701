"""How long the paper's gradient descent (``--method gd``) takes to bring a swimmer's nose
within 0.1 m of the target, on this machine.

    PYTHONPATH=src python benchmarks/gd_swimmers.py [--tasks swimmer3 swimmer6] [--cap 1200] [--threads 1]

Runs gd from the task's initial guess (seed 0) until the nose-to-target distance of the
best nominal is below --goal (0.1 m) or --cap seconds pass, and records the seconds, iterations,
rollouts and physics steps at which each distance milestone was first reached. Prints a table
and writes benchmarks/results/gd_swimmers.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np

from d2c import fileio, tasks
from d2c.optimize import Problem, gd, solve
from d2c.train import initial_controls, streams

MILESTONES = (0.3, 0.2, 0.15, 0.1)


def run(name: str, cap: float, goal: float, threads: int, seed: int) -> dict:
    task = tasks.load(name)
    # The same random streams as `d2c train NAME --method gd --seed SEED` (d2c.train.train).
    rng_init, rng, _ = streams(seed)
    u0 = initial_controls(task, rng_init)
    reached: dict[str, dict] = {}
    t0 = time.perf_counter()
    last = {}

    def checkpoint(state: dict) -> None:
        err = float(task.cost.terminal_error(state["x"][-1], state["sensordata"][-1]))
        last.update(error=err, iteration=state["iteration"], cost=state["cost"], rollouts=state["rollouts"],
                    physics_steps=state["physics_steps"], seconds=time.perf_counter() - t0)
        for m in MILESTONES:
            if err < m and str(m) not in reached:
                reached[str(m)] = dict(last)

    def callback(it, cost, info) -> bool:
        return last.get("error", np.inf) < goal or time.perf_counter() - t0 > cap

    with task.system(threads) as system:
        res = solve(gd, Problem.from_task(task, system), u0, gd.GDOptions(max_iterations=10**7), rng, callback,
                    checkpoint=checkpoint)
    return {"task": name, "horizon": task.horizon, "control_dt": task.control_dt, "cap_seconds": cap, "goal": goal,
            "solved": last["error"] < goal, "final": last, "milestones": reached, "stop_reason": res.message}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["swimmer3", "swimmer6"])
    ap.add_argument("--cap", type=float, default=1200.0, help="seconds per task")
    ap.add_argument("--goal", type=float, default=0.1, help="nose-to-target distance that counts as reached (m)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "gd_swimmers")
    args = ap.parse_args()
    load0 = os.getloadavg()
    rows = [run(n, args.cap, args.goal, args.threads, args.seed) for n in args.tasks]
    meta = {"machine": f"{os.cpu_count()} cores, {platform.platform()}", "mujoco": mujoco.__version__,
            "threads": args.threads, "load_average_start": load0, "load_average_end": os.getloadavg(),
            "command": "PYTHONPATH=src python benchmarks/gd_swimmers.py " + " ".join(
                f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items() if k != "out")}
    lines = ["| task | T x dt | reached < 0.3 m | < 0.2 m | < 0.15 m | < 0.1 m | final distance | iterations | rollouts | physics steps | paper gd open loop |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    paper = {"swimmer3": "4001 s", "swimmer6": "3585 s"}
    for r in rows:
        ms = [f"{r['milestones'][str(m)]['seconds']:.0f} s" if str(m) in r["milestones"] else "-" for m in MILESTONES]
        f = r["final"]
        lines.append(f"| {r['task']} | {r['horizon']} x {r['control_dt']:g} | " + " | ".join(ms)
                     + f" | {f['error']:.3f} m | {f['iteration']} | {f['rollouts']} | {f['physics_steps']} | {paper.get(r['task'], '-')} |")
    table = "\n".join(lines)
    note = (f"\n\nMachine: {meta['machine']}, mujoco {meta['mujoco']}, {args.threads} rollout thread(s), load average "
            f"{load0[0]:.2f} at start, {meta['load_average_end'][0]:.2f} at end. Command: `{meta['command']}`.\n")
    print(table + note)
    fileio.write_json(args.out.with_suffix(".json"), {"meta": meta, "runs": rows})
    fileio.write_text(args.out.with_suffix(".md"), table + note)


if __name__ == "__main__":
    main()
