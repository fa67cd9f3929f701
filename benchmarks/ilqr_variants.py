"""iLQR option variants on single starts: iterations, physics steps and final cost (docs/design-ilqr.md).

Each variant is a JSON object of :class:`d2c.optimize.ilqr.ILQROptions` fields ("{}" for the
defaults); each run is one start from the task's own initial controls (as a single-start
``d2c train --starts 1 --seed S``), on one thread. Iterations, costs and physics steps are
deterministic, so they can be compared across loaded machines; the seconds cannot.

    PYTHONPATH=src python benchmarks/ilqr_variants.py '{}' '{"alpha_trusted": 0.1, "alpha_distrusted": 0.05}' \
        '{"mu_factor": 4}' --tasks swimmer3 swimmer6 --seeds 0 1 2    # variants first
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from d2c import optimize, tasks
from d2c.optimize import Problem, ilqr
from d2c.train import initial_controls, streams


def run(name: str, seed: int, changes: dict) -> dict:
    task = tasks.load(name)
    options = dataclasses.replace(ilqr.ILQROptions(), **{k: tuple(v) if isinstance(v, list) else v
                                                        for k, v in changes.items()})
    rng_init, rng_open, _ = streams(seed)  # those of d2c train --seed SEED
    with task.system(1) as system:
        start = time.perf_counter()
        result = optimize.solve(ilqr, Problem.from_task(task, system), initial_controls(task, rng_init), options,
                                rng_open)
        seconds = time.perf_counter() - start
    final = result.history[-1]
    within = next(i for i, c in enumerate(result.history) if c <= 1.01 * final)
    return {"task": name, "seed": seed, "variant": changes, "iterations": result.iterations, "cost": result.cost,
            "physics_steps": result.physics_steps, "within_1pc_iteration": within, "seconds": seconds,
            "stop": result.message}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="*", default=["{}"])
    parser.add_argument("--tasks", nargs="+", default=["swimmer3", "swimmer6"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    args = parser.parse_intermixed_args()
    print("| variant | task | seed | iterations | physics steps | final cost | iteration within 1 % | s |")
    print("|---|---|---|---|---|---|---|---|")
    for variant in args.variants:
        for name in args.tasks:
            for seed in args.seeds:
                r = run(name, seed, json.loads(variant))
                print(f"| `{variant}` | {name} | {seed} | {r['iterations']} | {r['physics_steps'] / 1e6:.2f} M | "
                      f"{r['cost']:.6g} | {r['within_1pc_iteration']} | {r['seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
