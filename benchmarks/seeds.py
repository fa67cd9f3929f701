"""How much the answer depends on the seed: every built-in task, the default command, seeds 0-4.

For every (task, seed): ``d2c train TASK --seed S`` (through :func:`d2c.train.train`
and the run directory it writes), then the terminal error of the *saved*
policy replayed closed loop without noise, the final cost, the wall time, and
the race (starts, warm start, winner). Per task: the spread of the final cost
over the seeds (max / min) and the issue's targets:

- cart-pole: final cost <= 3500 on every seed (the best basin known before: 3384);
- acrobot: terminal error < 0.1 on every seed, median training <= 3 s;
- fish: torso within 0.05 m of the target on every seed, median training <= 10 s;
- spread <= 1.02 on pendulum, cart-pole and acrobot, <= 1.05 on the swimmers and fish;
- the Table I times (pendulum <= 0.2 s, cart-pole <= 0.5 s, swimmer3 <= 10 s,
  swimmer6 <= 15 s), each solved on replay.

    PYTHONPATH=src python benchmarks/seeds.py                       # all tasks, writes results/seeds.{json,md}
    PYTHONPATH=src python benchmarks/seeds.py --tasks cartpole --starts 1 --name seeds-single

``--starts`` and ``--warm-start`` override the default (to compare strategies);
``--name`` names the output files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import mujoco

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostspeed  # noqa: E402
from table1 import SOLVED, TARGETS, replay_error  # noqa: E402

from d2c import rundir, tasks  # noqa: E402
from d2c.train import TrainConfig, train  # noqa: E402

SPREAD = {"pendulum": 1.02, "cartpole": 1.02, "acrobot": 1.02}  # others (swimmers, fish): 1.05
COST_BELOW = {"cartpole": 3500.0}
MEDIAN_SECONDS = {"acrobot": 3.0, "fish": 10.0}


def run_one(name: str, seed: int, threads: int, starts: int | None, warm: str, workdir: Path,
            momentum: float | None = None) -> dict:
    return train_and_replay(tasks.load(name), name, seed, threads, starts, warm, workdir, momentum)


def train_and_replay(task, task_arg: str, seed: int, threads: int, starts: int | None, warm: str,
                     workdir: Path, momentum: float | None = None) -> dict:
    """``d2c train TASK_ARG --seed SEED`` (the task already built), its run directory, the replay: one row."""
    name = task.name
    config = TrainConfig(task=task_arg, seed=seed, threads=threads, starts=starts, warm_start=warm,
                         momentum=momentum)
    t0 = time.perf_counter()
    result = train(task, config)
    seconds = time.perf_counter() - t0
    s = result.summary
    run = rundir.write(workdir / f"{name}-{seed}", task, result.policy, s, seed)
    race = s["race"] or {}
    row = {
        "task": name, "seed": seed, "seconds": seconds,
        "train_seconds": s["open_loop_seconds"] + s["closed_loop_seconds"],
        "final_cost": s["final_cost"], "terminal_error_replay": replay_error(run, task),
        "iterations": s["iterations"], "rollouts": s["rollouts"], "physics_steps": s["physics_steps"],
        "starts": s["starts"], "warm_start": s["warm_start"], "winner": race.get("winner"),
        "winner_draw": race["per_start"][race["winner"]]["draw"] if race else "task",
        "converged": s["converged"], "plateau_fallback": s["plateau_fallback"], "loadavg": os.getloadavg()[0],
    }
    print(f"{name:14s} seed {seed}: cost {row['final_cost']:10.6g}  err {row['terminal_error_replay']:.4f}  "
          f"{row['train_seconds']:7.2f} s  it {row['iterations']:4d}  N={row['starts']} {row['warm_start']}  "
          f"load {row['loadavg']:.2f}", flush=True)
    return row


def summarise(name: str, rows: list[dict]) -> dict:
    costs = [r["final_cost"] for r in rows]
    errors = [r["terminal_error_replay"] for r in rows]
    secs = [r["train_seconds"] for r in rows]
    solved_below = SOLVED.get(name, 0.05)
    checks = {"solved on every seed": all(e < solved_below for e in errors),
              f"spread <= {SPREAD.get(name, 1.05):g}": max(costs) / min(costs) <= SPREAD.get(name, 1.05)}
    if name in COST_BELOW:
        checks[f"cost <= {COST_BELOW[name]:g} on every seed"] = max(costs) <= COST_BELOW[name]
    if name in MEDIAN_SECONDS:
        checks[f"median <= {MEDIAN_SECONDS[name]:g} s"] = statistics.median(secs) <= MEDIAN_SECONDS[name]
    if name in TARGETS and name not in MEDIAN_SECONDS:
        checks[f"every seed <= {TARGETS[name]:g} s (Table I)"] = max(secs) <= TARGETS[name]
    return {"task": name, "min_cost": min(costs), "max_cost": max(costs), "spread": max(costs) / min(costs),
            "max_error": max(errors), "solved_below": solved_below, "median_seconds": statistics.median(secs),
            "max_seconds": max(secs), "starts": rows[0]["starts"], "warm_start": rows[0]["warm_start"],
            "checks": checks}


def row_lines(rows: list[dict]) -> list[str]:
    """The per-(task, seed) table."""
    out = ["| task | N / warm start | seed | final cost | terminal error (replay) | train s | iterations | physics steps | winner |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['task']} | {r['starts']} / {r['warm_start']} | {r['seed']} | {r['final_cost']:.6g} | "
                   f"{r['terminal_error_replay']:.3g} | {r['train_seconds']:.3g} | {r['iterations']} | "
                   f"{r['physics_steps']} | {r['winner_draw']}{' (after a plateau)' if r['plateau_fallback'] else ''} |")
    return out


def machine_line(meta: dict) -> str:
    speed = hostspeed.describe(meta.get("host_speed_start"), meta.get("host_speed_end"))
    return (f"Machine: {meta['cpu_count']} cores, {meta['platform']}, mujoco {meta['mujoco']}, load average "
            f"{meta['loadavg_start'][0]:.2f} at the start, {meta['loadavg_end'][0]:.2f} at the end. "
            + (speed + " " if speed else "") + f"Command: `{meta['command']}`.")


def markdown(rows: list[dict], summary: list[dict], meta: dict) -> str:
    out = row_lines(rows)
    out += ["", "| task | cost min - max | spread (max / min) | max terminal error | median / max train s | targets |",
            "|---|---|---|---|---|---|"]
    for s in summary:
        checks = "; ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in s["checks"].items())
        out.append(f"| {s['task']} | {s['min_cost']:.6g} - {s['max_cost']:.6g} | {s['spread']:.4f} | "
                   f"{s['max_error']:.3g} (< {s['solved_below']:g}) | {s['median_seconds']:.3g} / {s['max_seconds']:.3g} | {checks} |")
    out += ["", machine_line(meta)]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=tasks.names())
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--starts", type=int, default=None, help="override the default number of starts")
    ap.add_argument("--warm-start", default="auto")
    ap.add_argument("--momentum", type=float, default=None, help="d2c train's --momentum (default: its own, 2; 0 turns it off)")
    ap.add_argument("--name", default="seeds", help="output file names: NAME.json, NAME.md")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    meta = start_meta("seeds.py", argv)
    rows, summary = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.tasks:
            mine = [run_one(name, seed, args.threads, args.starts, args.warm_start, Path(tmp), args.momentum)
                    for seed in args.seeds]
            rows += mine
            summary.append(summarise(name, mine))
    write_results(args.out, args.name, rows, summary, meta, markdown)
    return 0


def start_meta(script: str, argv: list[str] | None) -> dict:
    """The machine and command of a run of benchmarks/SCRIPT, and the load at its start."""
    return {"command": f"PYTHONPATH=src python benchmarks/{script} " + " ".join(argv if argv is not None else sys.argv[1:]),
            "cpu_count": os.cpu_count(), "platform": platform.platform(), "mujoco": mujoco.__version__,
            "loadavg_start": list(os.getloadavg()), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "host_speed_start": hostspeed.speed()}


def write_results(out: Path, name: str, rows: list[dict], summary: list[dict], meta: dict, markdown) -> None:
    """OUT/NAME.json (meta, rows, summary) and OUT/NAME.md (``markdown(rows, summary, meta)``, also printed)."""
    meta["loadavg_end"] = list(os.getloadavg())
    meta["host_speed_end"] = hostspeed.speed()
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps({"meta": meta, "rows": rows, "summary": summary}, indent=2) + "\n")
    text = markdown(rows, summary, meta)
    (out / f"{name}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    sys.exit(main())
