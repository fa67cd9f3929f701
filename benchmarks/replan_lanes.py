"""Replanning levels one at a time against two lanes, A/B in one process (docs/replanning.md, "Two levels").

Trains the task (default command), then evaluates the LQR closed loop and replanning (threshold mode,
the defaults) over the levels, alternately with ``d2c.evaluate.replanning_lanes`` forced to 1 and as it
is, ``--pairs`` times. Prints the wall seconds and the mean replanning error per level of each; the
errors must agree bit for bit.

    PYTHONPATH=src python benchmarks/replan_lanes.py cartpole --levels 0:1:0.1 --runs 30 --pairs 2
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import d2c.evaluate as ev
from d2c import tasks
from d2c.replan import ReplanOptions
from d2c.train import TrainConfig, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--levels", default="0:1:0.1")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--pairs", type=int, default=2)
    args = parser.parse_args()
    task = tasks.load(args.task)
    policy = train(task, TrainConfig(task=args.task)).policy
    levels = ev.parse_levels(args.levels)
    lanes = ev.replanning_lanes
    print(f"{args.task}, {len(levels)} levels x {args.runs} runs, load {os.getloadavg()[0]:.2f} at the start")
    with task.system() as system:
        try:
            for _ in range(args.pairs):
                for name, rule in (("one lane", lambda s, n: 1), ("lanes", lanes)):
                    ev.replanning_lanes = rule
                    start = time.perf_counter()
                    r = ev.evaluate(system, policy, task.cost, task.x0, levels, args.runs, seed=0,
                                    replan=(task, ReplanOptions()), loops=("closed_loop",))
                    seconds = time.perf_counter() - start
                    means = np.round([e["replanning"]["mean"] for e in r["levels"]], 4).tolist()
                    print(f"{name:8s} ({rule(system, len(levels))}) {seconds:7.1f} s  mean errors {means}", flush=True)
        finally:
            ev.replanning_lanes = lanes


if __name__ == "__main__":
    main()
