"""Which plan a replan's judgement keeps, by steps left to the deadline (docs/replanning.md).

A judged replan (noise, ``select_samples`` > 0) has up to four candidates: the re-solve's plan
after ``iterations`` iterations (``first``), the same solve after ``extra_iterations`` more
(``extra``), the second re-solve that arrives ``second_settle`` steps early (``early``) and the
current plan (``current``). This trains the task once (default command, one thread), runs noisy
episodes under the default replanner at each level and counts, per band of steps left, which one
the judgement kept: where a candidate is rarely kept, its re-solve is time spent for nothing. Next to
it, what a replan simulates, per part (control steps per replan: the initial rollout and identification
both re-solves start from, the re-solve's iterations, the second re-solve's, the judgement's rollouts),
which is where its time goes (the replan's Python is a few % of it, docs/replanning.md).

    PYTHONPATH=src python benchmarks/replan_candidates.py --tasks cartpole --levels 0.2 0.5 --runs 40

Prints a table and writes benchmarks/results/replan_candidates.{json,md}.
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import sys
from pathlib import Path

import numpy as np

from d2c import fileio, taskfile
from d2c.optimize.problem import ClosedLoop, OpenLoop, counted
from d2c.replan import Replanner, ReplanOptions, run_episodes
from d2c.train import TrainConfig, train

RESULTS = Path(__file__).parent / "results"
KINDS = ("first", "extra", "early", "current")
PARTS = ("start", "re-solve", "second re-solve", "judgement")


def _control_steps(request) -> int:
    """Control steps a simulator request runs: rollouts x horizon, or one per start of a OneStep."""
    if isinstance(request, ClosedLoop):
        return request.u_ff.shape[0] * request.u_ff.shape[1]
    if isinstance(request, OpenLoop):
        return request.controls.shape[0] * request.controls.shape[1]
    return request.starts.shape[0]


class CountingReplanner(Replanner):
    """The default replanner, recording which candidate each judged replan kept and how many steps were left."""

    def reset(self) -> None:
        super().reset()
        # (plan, kind) of every re-solve's plans, matched by identity: serve_many interleaves the replans of a step
        self.made: list[tuple[object, str]] = []
        self.choices: list[tuple[int, str]] = []  # (steps left, kind kept)
        self.work: collections.Counter = collections.Counter()  # control steps simulated, by part

    def _work_of(self, part: str):
        """What :func:`d2c.optimize.problem.counted` calls per request: its control steps added to work[part]."""
        return lambda request: self.work.update({part: _control_steps(request)})

    def _start_steps(self, plan, t, full, end, rng):
        self.work["starts"] += 1
        return (yield from counted(super()._start_steps(plan, t, full, end, rng), self._work_of("start")))

    def noisy_costs_steps(self, *args, **kwargs):
        steps = super().noisy_costs_steps(*args, **kwargs)
        if not hasattr(self, "work"):  # the construction's choice of the gains: before any replan
            return (yield from steps)
        return (yield from counted(steps, self._work_of("judgement")))

    def _resolve(self, plan, t, full, end, rng, settle=None, start=None):
        part = "re-solve" if settle is None else "second re-solve"
        plans = yield from counted(super()._resolve(plan, t, full, end, rng, settle, start), self._work_of(part))
        for i, p in enumerate(plans):
            self.made.append((p, "early" if settle is not None else KINDS[min(i, 1)]))
        return plans

    def replan_steps(self, plan, t, full, run=0):
        out = yield from super().replan_steps(plan, t, full, run)
        self.choices.append((self.steps - t, next((k for p, k in self.made if p is out), "current")))
        return out


def count(task_name: str, levels: list[float], runs: int, band: int, seed: int) -> tuple[list[dict], list[dict]]:
    """(rows of the candidates kept per band of steps left, one row per level of the control steps per replan by part)."""
    task = taskfile.load_task(task_name)
    policy = train(task, TrainConfig(task=task_name, threads=1)).policy
    u_max = float(np.max(np.abs(policy.u_nominal)))
    rows, work = [], []
    for level in levels:
        with task.system(1) as system:
            rp = CountingReplanner(task, policy, ReplanOptions(noise_std=level * u_max), system=system, seed=seed)
            w = np.random.default_rng([seed, 7]).standard_normal((runs, rp.steps, task.nu)) * level * u_max
            run_episodes(rp, w)
        n = len(rp.choices)
        work.append({"task": task.name, "level": level, "replans": n, "substeps": task.substeps,
                     "starts_per_replan": rp.work["starts"] / n, **{part: rp.work[part] / n for part in PARTS}})
        print(f"{task.name:9s} {100 * level:4g} %  control steps per replan: "
              + "  ".join(f"{part} {rp.work[part] / n:.0f}" for part in PARTS), flush=True)
        by: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
        for left, kind in rp.choices:
            by[(left - 1) // band][kind] += 1
        for b in sorted(by):
            n = sum(by[b].values())
            row = {"task": task.name, "level": level, "gains": rp.gains, "steps_left": [b * band + 1, (b + 1) * band],
                   "replans": n, **{k: by[b][k] / n for k in KINDS}}
            rows.append(row)
            print(f"{task.name:9s} {100 * level:4g} %  steps left {row['steps_left'][0]:3d}-{row['steps_left'][1]:<3d}"
                  f" replans {n:4d}  " + "  ".join(f"{k} {row[k]:.2f}" for k in KINDS), flush=True)
    return rows, work


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["cartpole"], help="built-in task names or task files")
    parser.add_argument("--levels", nargs="+", type=float, default=[0.2, 0.5])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--band", type=int, default=5, help="steps left per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.runs < 1 or args.band < 1 or not all(0 < v <= 1 for v in args.levels):
        parser.error("--runs and --band must be >= 1, the levels in (0, 1]")
    load = os.getloadavg()[0]
    rows, work = [], []
    for t in args.tasks:
        r, w = count(t, args.levels, args.runs, args.band, args.seed)
        rows += r
        work += w
    command = "PYTHONPATH=src python benchmarks/replan_candidates.py " + " ".join(sys.argv[1:] if argv is None else argv)
    meta = {"command": command, "machine": f"{os.cpu_count()} cores, {platform.platform()}",
            "load_start": load, "load_end": os.getloadavg()[0], "options": ReplanOptions().__dict__}
    lines = ["| task | noise | gains | steps left | judged replans | " + " | ".join(KINDS) + " |",
             "|---|---|---|---|---|" + "---|" * len(KINDS)]
    for r in rows:
        lines.append(f"| {r['task']} | {100 * r['level']:g} % | {r['gains']} | {r['steps_left'][0]}-{r['steps_left'][1]} "
                     f"| {r['replans']} | " + " | ".join(f"{r[k]:.2f}" for k in KINDS) + " |")
    lines += ["", "The fraction of judged replans that kept each candidate: the re-solve's plan after `iterations` "
              "(first), after `extra_iterations` more (extra), the second re-solve arriving `second_settle` steps "
              f"early (early), or the current plan (current); default options, {args.runs} runs per level. Machine: "
              f"{meta['machine']}, load average {load:.2f} at the start, {meta['load_end']:.2f} at the end. "
              f"Command: `{command}`.", "",
              "| task | noise | replans | " + " | ".join(PARTS) + " | physics steps per replan |",
              "|---|---|---|" + "---|" * len(PARTS) + "---|"]
    for w in work:
        total = sum(w[p] for p in PARTS)
        lines.append(f"| {w['task']} | {100 * w['level']:g} % | {w['replans']} | "
                     + " | ".join(f"{w[p]:.0f} ({100 * w[p] / total:.0f} %)" for p in PARTS)
                     + f" | {total * w['substeps']:,.0f} |")
    lines += ["", "Control steps simulated per replan, by part (share of the replan's): start, the initial rollout "
              "and identification of the warm start both re-solves start from; re-solve and second re-solve, their "
              "iterations (line searches and identifications); judgement, the candidates' rollouts under the "
              "sampled noise. Physics steps: control steps x the task's substeps."]
    args.out.mkdir(parents=True, exist_ok=True)
    fileio.write_json(args.out / "replan_candidates.json", {"meta": meta, "rows": rows, "work": work})
    fileio.write_text(args.out / "replan_candidates.md", "\n".join(lines) + "\n")
    print(f"-> {args.out / 'replan_candidates.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
