"""Where the time of a default (ilqr) training goes, per part, on the built-in tasks.

Each part is timed by wrapping its function with a wall-clock timer (a few
microseconds per call, unlike cProfile, which slows every small numpy call and
distorts the shares):

- identification, one-step rollouts: ``MujocoSystem.step_flagged`` (the
  physics of the perturbed one-step rollouts at every t, of every start);
- identification, the rest: directions, tangent-space maps and the least
  squares (``plan_perturbations``, ``PerturbationPlan.finish``, ``identify_ltv``);
- line search: the compiled closed-loop rollouts of the candidate steps
  (``MujocoSystem.closed_loop``; their costs count as "other");
- backward pass: ``ilqr_backward`` (compiled);
- cost derivatives: ``Cost.derivatives``;
- other: everything else (Python glue, the candidates' costs, the closed-loop
  LQR, bookkeeping).

    PYTHONPATH=src python benchmarks/profile_ilqr.py            # swimmer3 swimmer6
    PYTHONPATH=src python benchmarks/profile_ilqr.py --tasks pendulum cartpole swimmer3 swimmer6

Writes benchmarks/results/profile_ilqr.json and profile_ilqr.md.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

from d2c import cost, identify, tasks
from d2c.optimize import ilqr
from d2c.system import MujocoSystem
from d2c.train import TrainConfig, train

PARTS = {
    "step": "identification: one-step rollouts",
    "collect": "identification: the rest",
    "forward": "line search (closed-loop rollouts)",
    "backward": "backward pass",
    "cost": "cost derivatives",
}


def _timed(seconds: dict, key: str, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            seconds[key] += time.perf_counter() - t0

    return wrapper


def profile(name: str, seed: int) -> dict:
    keys = ["step", "plan", "finish", "identify", "forward", "backward", "cost"]
    seconds = dict.fromkeys(keys, 0.0)
    patches = [
        (MujocoSystem, "step_flagged"), (ilqr, "plan_perturbations"), (identify.PerturbationPlan, "finish"),
        (identify, "identify_ltv"), (MujocoSystem, "closed_loop"), (ilqr, "ilqr_backward"), (cost.Cost, "derivatives"),
    ]
    originals = [getattr(owner, attr) for owner, attr in patches]
    for (owner, attr), key, fn in zip(patches, keys, originals):
        setattr(owner, attr, _timed(seconds, key, fn))
    try:
        task = tasks.load(name)
        t0 = time.perf_counter()
        result = train(task, TrainConfig(task=name, seed=seed))
        total = time.perf_counter() - t0
    finally:
        for (owner, attr), fn in zip(patches, originals):
            setattr(owner, attr, fn)
    parts = {
        "step": seconds["step"],
        "collect": seconds["plan"] + seconds["finish"] + seconds["identify"],
        "forward": seconds["forward"],
        "backward": seconds["backward"],
        "cost": seconds["cost"],
    }
    parts["other"] = total - sum(parts.values())
    return {
        "task": name, "seed": seed, "total_seconds": total, "iterations": result.open_loop.iterations,
        "parts_seconds": parts, "parts_share": {k: v / total for k, v in parts.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["swimmer3", "swimmer6"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    rows = []
    # Kernel loads, thread pools and first calls happen once per process: not in the first task's parts.
    for name in args.tasks:
        train(tasks.load(name), TrainConfig(task=name, seed=args.seed, max_iterations=1))
    for name in args.tasks:
        row = profile(name, args.seed)
        rows.append(row)
        print(f"{name}: {row['total_seconds']:.2f} s, {row['iterations']} iterations", flush=True)
    labels = {**PARTS, "other": "other (glue, candidate costs, closed-loop LQR, bookkeeping)"}
    lines = ["| part | " + " | ".join(f"{r['task']} ({r['total_seconds']:.2f} s, {r['iterations']} it)" for r in rows) + " |",
             "|---|" + "---|" * len(rows)]
    for key, label in labels.items():
        cells = [f"{r['parts_seconds'][key]:.2f} s ({100 * r['parts_share'][key]:.0f} %)" for r in rows]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    load = os.getloadavg()[0]
    lines += ["", f"Load average {load:.2f} at the end. Command: `PYTHONPATH=src python benchmarks/profile_ilqr.py "
              f"--tasks {' '.join(args.tasks)}`."]
    table = "\n".join(lines) + "\n"
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "profile_ilqr.json").write_text(json.dumps(rows, indent=2) + "\n")
    (args.out / "profile_ilqr.md").write_text(table)


if __name__ == "__main__":
    main()
