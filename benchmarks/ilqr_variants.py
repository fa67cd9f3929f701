"""iLQR option variants on single starts: iterations, physics steps and final cost (docs/design-ilqr.md).

Each variant is a JSON object of :class:`d2c.optimize.ilqr.ILQROptions` fields ("{}" for the
defaults); each run is one start from the task's own initial controls (as a single-start
``d2c train --starts 1 --seed S``), on one thread. Iterations, costs and physics steps are
deterministic, so they can be compared across loaded machines; the seconds cannot. With ``--train`` the
terminal error is the trained open loop's (summary.json's ``terminal_error``).

``--train`` runs the default command instead (``d2c train TASK --seed S``: the default starts, warm
start and threads, the variant's options in every iLQR of it), the variants interleaved per task and
seed so that their seconds are comparable within one run. ``--tasks`` takes built-in names or task
files (the held-out ones: ``benchmarks/heldout.py --keep DIR`` writes them).

    PYTHONPATH=src python benchmarks/ilqr_variants.py '{}' '{"alpha_trusted": 0.1, "alpha_distrusted": 0.05}' \
        '{"mu_factor": 4}' --tasks swimmer3 swimmer6 --seeds 0 1 2    # variants first
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from d2c import optimize, taskfile
from d2c import train as train_module
from d2c.optimize import Problem, ilqr
from d2c.train import initial_controls, streams


def run(name: str, seed: int, changes: dict) -> dict:
    task = taskfile.load_task(name)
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
            "physics_steps": result.physics_steps, "within_1pc_iteration": within, "terminal_error": None,
            "seconds": seconds, "stop": result.message}


def run_train(name: str, seed: int, changes: dict) -> dict:
    method_options = train_module.method_options

    def with_changes(config):
        method, options = method_options(config)
        return method, dataclasses.replace(options, **{k: tuple(v) if isinstance(v, list) else v
                                                       for k, v in changes.items()})

    train_module.method_options = with_changes
    try:
        result = train_module.train(taskfile.load_task(name), train_module.TrainConfig(task=name, seed=seed))
    finally:
        train_module.method_options = method_options
    s = result.summary
    return {"task": name, "seed": seed, "variant": changes, "iterations": s["iterations"], "cost": s["final_cost"],
            "physics_steps": s["physics_steps"], "within_1pc_iteration": "-", "terminal_error": s["terminal_error"],
            "seconds": s["open_loop_seconds"], "stop": s["stop_reason"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="*", default=["{}"])
    parser.add_argument("--tasks", nargs="+", default=["swimmer3", "swimmer6"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--train", action="store_true", help="the default command, variants interleaved")
    args = parser.parse_intermixed_args()
    print("| variant | task | seed | iterations | physics steps | final cost | iteration within 1 % | terminal error | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    order = ([(v, n, s) for n in args.tasks for s in args.seeds for v in args.variants] if args.train else
             [(v, n, s) for v in args.variants for n in args.tasks for s in args.seeds])
    for variant, name, seed in order:
        r = (run_train if args.train else run)(name, seed, json.loads(variant))
        error = "-" if r["terminal_error"] is None else f"{r['terminal_error']:.3g}"
        print(f"| `{variant}` | {name} | {seed} | {r['iterations']} | {r['physics_steps']:,} | "
              f"{r['cost']:.6g} | {r['within_1pc_iteration']} | {error} | {r['seconds']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
