"""What the pilot of ``--replan-candidates auto`` sees: the judged cost a kind of candidate saves (docs/replanning.md).

For each task and noise level, pilots of ``PILOT_RUNS`` simulated episodes with all the candidates (the
pilot of replanner seeds 0 and 1, :meth:`d2c.replan.Replanner.pilot_judgements`) record
every judgement; the table gives, per pilot, the share of the judged cost that choosing without the second
re-solve, without the extra iterations' plan, or without both would have added, and what
:func:`d2c.replan.leave_out` leaves out. Deterministic (no timing).

    PYTHONPATH=src python benchmarks/replan_pilot.py --tasks pendulum cartpole --levels 0.2 0.5 0.8

Writes benchmarks/results/replan_pilot.{json,md} (``--name`` changes the file name).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from d2c import fileio, taskfile
from d2c.replan import (CANDIDATE_TOLERANCE, PILOT_JUDGEMENTS, PILOT_RUNS, Replanner, ReplanOptions, judged_loss,
                        leave_out)
from d2c.train import TrainConfig, train

RESULTS = Path(__file__).resolve().parent / "results"


def pilot(task, policy, system, std: float, seed: int) -> list[tuple[list[str], list[float]]]:
    """The judgements of the pilot a replanner of this seed runs at noise std ``std``."""
    return Replanner(task, policy, ReplanOptions(noise_std=std), system=system, seed=seed).pilot_judgements()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["pendulum", "cartpole"])
    parser.add_argument("--levels", nargs="+", type=float, default=[0.2, 0.5, 0.8])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--name", default="replan_pilot")
    args = parser.parse_args()
    rows = []
    for name in args.tasks:
        task = taskfile.load_task(name)
        policy = train(task, TrainConfig(task=name, threads=1)).policy
        u_max = float(np.max(np.abs(policy.u_nominal)))
        with task.system(1) as system:
            for level in args.levels:
                for seed in args.seeds:
                    J = pilot(task, policy, system, level * u_max, seed)
                    row = {"task": Path(name).stem if name.endswith(".toml") else name, "noise": level, "seed": seed,
                           "judgements": len(J),
                           "without_second": judged_loss(J, {"second"}), "without_extra": judged_loss(J, {"extra"}),
                           "without_both": judged_loss(J, {"second", "extra"}),
                           "left_out": sorted(leave_out(J, ("second", "extra"), CANDIDATE_TOLERANCE,
                                                        PILOT_JUDGEMENTS))}
                    rows.append(row)
                    print(row, flush=True)
    lines = ["# What the pilot of `--replan-candidates auto` sees", "",
             f"Pilots of {PILOT_RUNS} episodes with all candidates; the share of the judged cost that choosing "
             f"without a kind would have added; left out at {CANDIDATE_TOLERANCE:g} with at least "
             f"{PILOT_JUDGEMENTS} judgements.", "",
             "| task | noise | pilot seed | judgements | without second | without extra | without both | left out |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {100 * r['noise']:g} % | {r['seed']} | {r['judgements']} | "
                     f"{100 * r['without_second']:.2f} % | {100 * r['without_extra']:.2f} % | "
                     f"{100 * r['without_both']:.2f} % | {', '.join(r['left_out']) or '–'} |")
    lines += ["", "Command: `PYTHONPATH=src python benchmarks/replan_pilot.py " + " ".join(
        f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items()) + "`."]
    fileio.write_json(RESULTS / f"{args.name}.json", {"rows": rows})
    fileio.write_text(RESULTS / f"{args.name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
