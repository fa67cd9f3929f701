"""Where in the episode the noise hurts: replanning variants under noise confined to a window of steps.

Trains the task once (default command, one thread), draws one set of standard normal sequences
(N, T, nu) and, for each variant of :class:`d2c.replan.ReplanOptions` (as in
``replan_variants.py``: "defaults" or KEY=VALUE,...), runs the replanner's episodes with the
noise scaled to LEVEL x u_max and zeroed outside steps A:B (the replanner is told the level's
noise std either way, as the evaluation does). Prints the mean, median and 90th percentile of
the terminal error and the re-solves (kept) per run.

    PYTHONPATH=src python benchmarks/replan_noise_steps.py cartpole --steps 0:10 --level 0.1 defaults iterations=10
    PYTHONPATH=src python benchmarks/replan_noise_steps.py cartpole --steps 0:30 --level 0.3 defaults iterations=6

(docs/replanning.md, "When the noise hurts, and more iterations per replan".)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from d2c import taskfile
from d2c.replan import Replanner, run_episodes
from d2c.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from replan_variants import parse_variant  # noqa: E402


def run(task_arg: str, variants: list[str], steps: str | None, level: float, runs: int, seed: int) -> list[dict]:
    """One row per variant: the terminal errors (runs,) and the mean re-solves (kept) per run."""
    task = taskfile.load_task(task_arg)
    policy = train(task, TrainConfig(task=task_arg, threads=1)).policy
    u_max = float(np.max(np.abs(policy.u_nominal)))  # as d2c.evaluate defines the noise levels
    a, b = (0, task.horizon) if steps is None else (int(v) for v in steps.split(":"))
    rows = []
    with task.system(1) as system:
        w = np.random.default_rng(seed).standard_normal((runs, task.horizon, system.nu))
        window = np.zeros_like(w)
        window[:, a:b] = w[:, a:b]
        std = level * u_max
        for variant in variants:
            options = dataclasses.replace(parse_variant(variant), noise_std=std)
            ep = run_episodes(Replanner(task, policy, options, system=system), std * window)
            e = task.cost.terminal_error(ep.x[:, -1], ep.sensordata)
            rows.append({"variant": variant, "steps": (a, b), "errors": e, "replans": float(ep.replans.mean()),
                         "kept": float(ep.kept.mean())})
            print(f"noise {100 * level:g} % in steps {a}:{b}  {variant:40s} terminal error mean {np.mean(e):.3f}"
                  f" median {np.median(e):.3f} p90 {np.quantile(e, 0.9):.3f}  re-solves {ep.replans.mean():.1f}"
                  f" (kept {ep.kept.mean():.1f})", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", help="a built-in task name or a task file")
    parser.add_argument("variants", nargs="*", default=["defaults"])
    parser.add_argument("--steps", default=None, help="A:B, the control steps with noise (default: all)")
    parser.add_argument("--level", type=float, default=0.1, help="noise std as a fraction of u_max")
    parser.add_argument("--runs", type=int, default=60)
    parser.add_argument("--seed", type=int, default=5, help="seed of the noise draws")
    args = parser.parse_intermixed_args(argv)
    run(args.task, args.variants, args.steps, args.level, args.runs, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
