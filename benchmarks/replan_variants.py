"""Replanning variants side by side on the same noise draws: a quick A/B for tuning (docs/replanning.md).

Trains the task once (default command, one thread), then evaluates the LQR closed loop and each
variant of :class:`d2c.replan.ReplanOptions` at a few noise levels on the same draws (common
random numbers). A variant is a comma list of KEY=VALUE options, or "defaults".

    PYTHONPATH=src python benchmarks/replan_variants.py cartpole --runs 30 defaults "iterations=5" "mode=always"

Prints one line per variant (mean terminal error per level, the evaluation's wall seconds; "(cost)": the
replans ran the cost's gains, "(wW)": a window of W steps, "[...]": the kinds of candidate ``candidates=auto``
chose).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from d2c import taskfile
from d2c.evaluate import evaluate
from d2c.replan import ReplanOptions
from d2c.train import TrainConfig, train


def parse_variant(text: str) -> ReplanOptions:
    types = {f.name: f.type for f in dataclasses.fields(ReplanOptions)}
    kwargs = {}
    for item in filter(None, "" if text == "defaults" else text.split(",")):
        key, value = item.split("=", 1)
        kind = types[key]
        kwargs[key] = (value.lower() in ("1", "true", "yes") if "bool" in str(kind)
                       else value if value == "auto" else None if value in ("none", "off") and "None" in str(kind)
                       else int(value) if "int" in str(kind)
                       else float(value) if "float" in str(kind) else value)
    return ReplanOptions(**kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", help="a built-in task name or a task file")
    parser.add_argument("variants", nargs="*", default=["defaults"])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--levels", default="0.1,0.25,0.5,1.0")
    args = parser.parse_intermixed_args()
    task = taskfile.load_task(args.task)
    policy = train(task, TrainConfig(task=args.task, threads=1)).policy
    levels = np.array([float(v) for v in args.levels.split(",")])
    print(f"{args.task}, {args.runs} runs per level, noise {', '.join(f'{100 * v:g} %' for v in levels)}")
    with task.system(1) as system:
        for variant in args.variants:
            start = time.perf_counter()
            options = parse_variant(variant)
            ev = evaluate(system, policy, task.cost, task.x0, levels, args.runs, seed=0, replan=(task, options))
            lqr = " / ".join(f"{e['closed_loop']['mean']:.3g}" for e in ev["levels"])
            rp = " / ".join(f"{e['replanning']['mean']:.3g}" + ("" if e["replanning"]["gains"] == "feedback" else " (cost)")
                            + ("" if e["replanning"]["window"] is None else f" (w{e['replanning']['window']})")
                            + ("" if options.candidates != "auto" else f" [{'+'.join(e['replanning']['candidates'])}]")
                            for e in ev["levels"])
            print(f"{variant:40s} LQR {lqr}   replanning {rp}   {time.perf_counter() - start:.0f} s",
                  flush=True)


if __name__ == "__main__":
    main()
