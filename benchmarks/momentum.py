"""iLQR's momentum candidates on single starts (docs/design-ilqr.md, "Momentum along the zigzag").

For each task and seed: the plain solve (one start from the task's own initial controls, as
``d2c train TASK --starts 1 --seed S``, one rollout thread), the cosines between its consecutive
control changes (the zigzag: consecutive ones negative, every other one positive), then each
momentum variant: iterations, final cost, physics steps, and the physics steps at which it first
reaches the plain run's final cost. Everything printed is deterministic (no times), so the table
does not depend on the machine's load. Writes OUT.json and OUT.md.

    PYTHONPATH=src python benchmarks/momentum.py --tasks swimmer3 --seeds 0 1 2 --variants 2 1,3 \
        --out benchmarks/results/momentum
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from d2c import fileio, taskfile
from d2c.optimize import Problem, ilqr
from d2c.train import initial_controls, streams


def solve(task, seed: int, momentum: tuple[float, ...]) -> dict:
    options = ilqr.ILQROptions(momentum=momentum)
    rng_init, rng_open, _ = streams(seed)  # those of d2c train --seed SEED
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        state = ilqr.init(problem, initial_controls(task, rng_init), options, rng_open)
        trace, controls = [(state.physics_steps, state.cost)], [state.u]
        while not state.done:
            state = ilqr.step(problem, state, options)
            if state.iteration > len(trace) - 1:
                trace.append((state.physics_steps, state.cost))
                controls.append(state.u)
    return {"iterations": state.iteration, "cost": state.cost, "physics_steps": state.physics_steps,
            "trace": trace, "controls": controls, "message": state.message}


def cosines(controls: list[np.ndarray], lag: int) -> list[float]:
    d = [(b - a).ravel() for a, b in zip(controls[:-1], controls[1:])]
    return [float(d[i] @ d[i - lag] / (np.linalg.norm(d[i]) * np.linalg.norm(d[i - lag]) + 1e-300))
            for i in range(lag, len(d))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["swimmer3"], help="built-in names or task files")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", default=["2", "1,3"], help="momentum multiples, comma-separated")
    parser.add_argument("--horizon", type=int, default=None, help="shorten every task to this horizon")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/momentum"))
    args = parser.parse_args()
    rows = []
    for name in args.tasks:
        task = taskfile.load_task(name)
        if args.horizon:
            task = dataclasses.replace(task, horizon=args.horizon)
        for seed in args.seeds:
            plain = solve(task, seed, ())
            late = len(plain["controls"]) // 5  # past the first fifth: the creep
            c1, c2 = cosines(plain["controls"], 1)[late:], cosines(plain["controls"], 2)[late:]
            rows.append({"task": name, "seed": seed, "momentum": [], "iterations": plain["iterations"],
                         "cost": plain["cost"], "physics_steps": plain["physics_steps"],
                         "to_plain_answer": plain["physics_steps"],
                         "cosine_consecutive_median": float(np.median(c1)) if c1 else None,
                         "cosine_every_other_median": float(np.median(c2)) if c2 else None})
            for v in args.variants:
                betas = tuple(float(b) for b in v.split(","))
                run = solve(task, seed, betas)
                reached = next((p for p, j in run["trace"] if j <= plain["cost"]), None)
                rows.append({"task": name, "seed": seed, "momentum": list(betas), "iterations": run["iterations"],
                             "cost": run["cost"], "physics_steps": run["physics_steps"], "to_plain_answer": reached})
            print(json.dumps(rows[-1 - len(args.variants)]), flush=True)
    lines = ["| task | seed | momentum | iterations | final cost | physics steps | to the plain answer | "
             "cosine of consecutive / every other step (median, after the first fifth) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        plain = next(p for p in rows if p["task"] == r["task"] and p["seed"] == r["seed"] and not p["momentum"])
        to = "never" if r["to_plain_answer"] is None else \
            f"{r['to_plain_answer']:,} ({r['to_plain_answer'] / plain['physics_steps']:.2f}x)"
        cos = (f"{r['cosine_consecutive_median']:.2f} / {r['cosine_every_other_median']:.2f}"
               if r.get("cosine_consecutive_median") is not None else "")
        lines.append(f"| {r['task']} | {r['seed']} | {r['momentum'] or 'off'} | {r['iterations']} | {r['cost']:.6g} | "
                     f"{r['physics_steps']:,} | {to} | {cos} |")
    table = "\n".join(lines)
    print(table)
    command = "PYTHONPATH=src python benchmarks/momentum.py " + " ".join(
        ["--tasks", *args.tasks, "--seeds", *map(str, args.seeds), "--variants", *args.variants]
        + (["--horizon", str(args.horizon)] if args.horizon else []) + ["--out", str(args.out)])
    fileio.write_files(args.out.parent, {
        args.out.name + ".json": json.dumps({"command": command, "rows": rows}, indent=1) + "\n",
        args.out.name + ".md": f"# iLQR momentum on single starts\n\n{table}\n\nCommand: `{command}`\n",
    })


if __name__ == "__main__":
    main()
