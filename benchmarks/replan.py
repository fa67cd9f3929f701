"""Replanning against the LQR closed loop and RL: terminal error vs process noise, and replan speed.

For each task: train D2C (default command), then on the same noise draws
(common random numbers, :func:`d2c.evaluate.evaluate`) the LQR closed loop, the
open loop and the replanning controller (mode ``--mode``), at noise 0-100 % in
steps of 5 %, ``--runs`` runs per level; the RL algorithms' curves are read
from the committed comparison (benchmarks/results/compare-TASK/comparison.json,
the same u_max and noise definition). Speed: the median wall time of one replan in mode
``always`` (batched over ``--speed-runs`` runs, each batch's time divided by
its size) against the control step, and the wall time of the whole
evaluation.

    PYTHONPATH=src python benchmarks/replan.py                       # pendulum, cartpole, swimmer3
    PYTHONPATH=src python benchmarks/replan.py --tasks cartpole --runs 20

Writes benchmarks/results/replan.json and replan.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np

from d2c import fileio, tasks
from d2c.compare_report import pooled_noise
from d2c.evaluate import evaluate, parse_levels
from d2c.replan import ReplanOptions
from d2c.train import TrainConfig, train

RESULTS = Path(__file__).parent / "results"
# swimmer3 is measured at one level (its target), the others over the whole range.
LEVELS = {"pendulum": "0:1:0.05", "cartpole": "0:1:0.05", "swimmer3": "0.5"}
# a swimmer replan re-solves up to 800 steps: replan at most every 25 steps (0.25 s), the LQR in between
MIN_INTERVAL = {"swimmer3": 25}
# Relative difference below which two mean terminal errors are the same number (see not_worse).
ROUNDING = 1e-12


def rl_curves(name: str) -> dict | None:
    """Every RL algorithm's noise curve in the committed comparison, pooled over its seeds as the comparison's
    own Fig. 2 pools them (:func:`d2c.compare_report.pooled_noise`), and the D2C u_max it was scaled with."""
    path = RESULTS / f"compare-{name}" / "comparison.json"
    if not path.is_file():
        return None
    comp = json.loads(path.read_text())
    curves = {}
    for algo, rec in comp.get("rl", {}).items():
        levels, mean, _ = pooled_noise(rec["runs"])
        curves[algo] = {round(float(lv), 9): float(m) for lv, m in zip(levels, mean) if np.isfinite(m)}
    return {"u_max": comp["noise"]["u_max"], "curves": curves,
            "steps": {a: [r["env_steps"] for r in rec["runs"]] for a, rec in comp.get("rl", {}).items()}}


def run_task(name: str, mode: str, runs: int, speed_runs: int, threads: int, iterations: int, threshold: float,
             gains: str = ReplanOptions.gains, settle: int = ReplanOptions.settle,
             extra_iterations: int = ReplanOptions.extra_iterations,
             second_settle: int | None = ReplanOptions.second_settle,
             select_tolerance: float | None = ReplanOptions.select_tolerance,
             candidates: str = ReplanOptions.candidates) -> dict:
    task = tasks.load(name)
    result = train(task, TrainConfig(task=name, threads=threads))
    policy = result.policy
    levels = parse_levels(LEVELS[name])
    options = ReplanOptions(mode=mode, threshold=threshold, iterations=iterations, min_interval=MIN_INTERVAL.get(name, 1),
                            gains=gains, settle=settle, extra_iterations=extra_iterations, second_settle=second_settle,
                            select_tolerance=select_tolerance, candidates=candidates)
    with task.system(threads) as system:
        t0 = time.perf_counter()
        ev = evaluate(system, policy, task.cost, task.x0, levels, runs, seed=0, replan=(task, options))
        seconds = time.perf_counter() - t0
        speed_level = np.array([0.5])
        sp = evaluate(system, policy, task.cost, task.x0, speed_level, speed_runs, seed=1,
                      replan=(task, ReplanOptions(mode="always", iterations=iterations,
                                                  min_interval=MIN_INTERVAL.get(name, 1), gains=gains,
                                                  settle=settle, extra_iterations=extra_iterations,
                                                  second_settle=second_settle, select_tolerance=select_tolerance,
                                                  candidates=candidates)),
                      loops=())
    rl = rl_curves(name)
    algos = sorted(rl["curves"]) if rl else []
    rows = []
    for e in ev["levels"]:
        lv = round(e["noise"], 9)
        row = {"noise": e["noise"], "lqr": e["closed_loop"]["mean"], "open_loop": e["open_loop"]["mean"],
               "replanning": e["replanning"]["mean"], "replanning_std": e["replanning"]["std"],
               "replans_per_run": e["replanning"]["replans_per_run"], "kept_per_run": e["replanning"]["kept_per_run"],
               "diverged": e["replanning"]["diverged"], "gains": e["replanning"].get("gains"),
               "candidates": e["replanning"].get("candidates"),
               "physics_steps_per_replan": e["replanning"].get("physics_steps_per_replan"),
               "rl": {a: rl["curves"][a].get(lv) for a in algos}}
        known = [v for v in row["rl"].values() if v is not None]
        row["best_rl"] = min(known) if known else None
        rows.append(row)
    per_replan = sp["replanning_seconds_per_step"]
    return {
        "task": name, "horizon": task.horizon, "control_dt": task.control_dt, "u_max": ev["u_max"],
        "rl_u_max": rl["u_max"] if rl else None, "rl_env_steps": rl["steps"] if rl else None,
        "train_seconds": result.summary["open_loop_seconds"],
        "options": ev["replanning_options"], "runs": runs, "levels": rows, "evaluation_seconds": seconds,
        "replan_seconds_threshold_mode": ev["replanning_seconds_per_step"],
        "replan_seconds_always": per_replan,
        "replan_physics_steps_always": sp["levels"][0]["replanning"].get("physics_steps_per_replan"),
        "replan_fraction_of_control_step": per_replan["median"] / task.control_dt if per_replan else None,
        **wins(rows, algos),
    }


def not_worse(value: float | None, reference: float | None) -> bool:
    """Replanning's mean ``value`` is at or below ``reference``'s.

    Equal to within ROUNDING (relative) counts: at a level where no run replans, the replanner runs the
    LQR's feedback law itself, computed with numpy rather than in the compiled kernel of the LQR's
    evaluation, and the two means can differ in their last bits (pendulum at 5 %, 2026-12-20:
    0.04614823138453446 against 0.04614823138453444, no replans).
    """
    return reference is None or (value is not None and value <= reference * (1 + ROUNDING))


def wins(rows: list[dict], algos: list[str]) -> dict:
    """The wins_vs_* fields of a task's record from its level rows."""
    return {"wins_vs_lqr": all(not_worse(r["replanning"], r["lqr"]) for r in rows),
            "wins_vs_rl": {a: all(not_worse(r["replanning"], r["rl"][a]) for r in rows) for a in algos},
            "wins_vs_best_rl": all(not_worse(r["replanning"], r["best_rl"]) for r in rows)}


def markdown(records: list[dict], meta: dict) -> str:
    out = [f"# Replanning vs LQR vs RL ({meta['mode']} mode, {meta['iterations']} iLQR iterations per replan (+{meta.get('extra_iterations', 0)} for a second candidate), settle {meta.get('settle', 0)}"
           + ("" if meta.get("second_settle") is None else f", second settle {meta['second_settle']}")
           + ("" if meta.get("select_tolerance") is None else f", select tolerance {meta['select_tolerance']:g}")
           + ("" if meta.get("candidates", "all") == "all" else f", candidates {meta['candidates']}") + ")", "",
           "RL: the committed comparison's runs (benchmarks/results/compare-TASK, tuned preset), per level the mean over "
           "seeds of each seed's mean terminal error; the same noise definition and u_max. \"<=\" counts means equal "
           f"to within {ROUNDING:g} relative (rounding) as not worse.", ""]
    fmt = lambda v: "–" if v is None else f"{v:.3g}"  # noqa: E731
    for r in records:
        algos = sorted(r["wins_vs_rl"])
        steps = "; ".join(f"{a.upper()} {', '.join(f'{s:,}' for s in r['rl_env_steps'][a])} env steps"
                          for a in algos) if algos else "no comparison committed"
        out += [f"## {r['task']} ({r['runs']} runs per level, u_max {r['u_max']:.4g}; RL u_max "
                f"{fmt(r['rl_u_max'])}; {steps})", "",
                "| noise | LQR | open loop | replanning | " + " | ".join(a.upper() for a in algos)
                + " | replans (kept) per run | replans' gains | candidates |", "|---" * (7 + len(algos)) + "|"]
        for row in r["levels"]:
            out.append(f"| {100 * row['noise']:g} % | {fmt(row['lqr'])} | {fmt(row['open_loop'])} | "
                       f"**{fmt(row['replanning'])}** | " + "".join(f"{fmt(row['rl'][a])} | " for a in algos)
                       + f"{row['replans_per_run']:.1f} ({row['kept_per_run']:.1f}) | {row.get('gains') or '–'} | "
                       + ("+".join(row["candidates"]) if row.get("candidates") else "–") + " |")
        a = r["replan_seconds_always"]
        wins = "; ".join(f"<= {k.upper()} at every level: {v}" for k, v in r["wins_vs_rl"].items())
        out += ["", f"Evaluation wall time {r['evaluation_seconds']:.1f} s; one replan (mode always, batched): median "
                f"{1e3 * a['median']:.3g} ms, p95 {1e3 * a['p95']:.3g} ms = {100 * r['replan_fraction_of_control_step']:.3g} % "
                f"of the {r['control_dt']:g} s control step"
                + ("" if r.get("replan_physics_steps_always") is None
                   else f", {r['replan_physics_steps_always']:,.0f} physics steps per replan") + f". Replanning <= LQR at every level: {r['wins_vs_lqr']}; "
                f"{wins}; <= the best RL algorithm at every level: {r['wins_vs_best_rl']}.", ""]
    out.append(f"Machine: {meta['machine']}; load average at start {meta['load_start']:.2f}, at end {meta['load_end']:.2f}. "
               f"Command: `{meta['command']}`.")
    if meta.get("note"):
        out += ["", meta["note"]]
    return "\n".join(out) + "\n"


def _or_off(kind):
    """An argparse type: ``kind`` of the text, or None for 'off' / 'none'."""
    return lambda text: None if text.lower() in ("off", "none") else kind(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=list(LEVELS))
    parser.add_argument("--mode", default="threshold")
    parser.add_argument("--threshold", type=float, default=ReplanOptions.threshold)
    parser.add_argument("--iterations", type=int, default=ReplanOptions.iterations)
    parser.add_argument("--gains", default=ReplanOptions.gains, help="ReplanOptions.gains: feedback or cost")
    parser.add_argument("--settle", type=int, default=ReplanOptions.settle, help="ReplanOptions.settle")
    parser.add_argument("--extra-iterations", type=int, default=ReplanOptions.extra_iterations,
                        help="ReplanOptions.extra_iterations")
    parser.add_argument("--second-settle", type=_or_off(int), default=ReplanOptions.second_settle,
                        help="ReplanOptions.second_settle ('off': none)")
    parser.add_argument("--select-tolerance", type=_or_off(float), default=ReplanOptions.select_tolerance,
                        help="ReplanOptions.select_tolerance ('off': none)")
    parser.add_argument("--candidates", default=ReplanOptions.candidates, help="ReplanOptions.candidates: all or auto")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--speed-runs", type=int, default=20)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--render", action="store_true",
                        help="rewrite OUT/replan.md (and the wins in replan.json) from OUT/replan.json, no runs")
    args = parser.parse_args()
    if args.render:
        stored = json.loads((args.out / "replan.json").read_text())
        for rec in stored["tasks"]:
            rec.update(wins(rec["levels"], sorted(rec["wins_vs_rl"])))
        fileio.write_json(args.out / "replan.json", stored)
        fileio.write_text(args.out / "replan.md", markdown(stored["tasks"], stored["meta"]))
        print(f"-> {args.out / 'replan.md'}")
        return
    load_start = os.getloadavg()[0]
    records = []
    for name in args.tasks:
        rec = run_task(name, args.mode, args.runs, args.speed_runs, args.threads, args.iterations, args.threshold,
                       args.gains, args.settle, args.extra_iterations, args.second_settle, args.select_tolerance,
                       args.candidates)
        records.append(rec)
        print(f"{name}: evaluation {rec['evaluation_seconds']:.1f} s, replan median "
              f"{1e3 * rec['replan_seconds_always']['median']:.3g} ms; <= LQR everywhere: {rec['wins_vs_lqr']}, "
              f"<= each RL algorithm everywhere: {rec['wins_vs_rl']}", flush=True)
    meta = {"mode": args.mode, "iterations": args.iterations, "threshold": args.threshold, "settle": args.settle,
            "extra_iterations": args.extra_iterations, "second_settle": args.second_settle,
            "select_tolerance": args.select_tolerance, "candidates": args.candidates,
            "machine": f"{os.cpu_count()} cores, {platform.platform()}, mujoco {mujoco.__version__}",
            "load_start": load_start, "load_end": os.getloadavg()[0],
            "command": "PYTHONPATH=src python benchmarks/replan.py " + " ".join(
                f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}" for k, v in vars(args).items()
                if k not in ("out", "render"))}
    args.out.mkdir(parents=True, exist_ok=True)
    fileio.write_json(args.out / "replan.json", {"meta": meta, "tasks": records})
    fileio.write_text(args.out / "replan.md", markdown(records, meta))
    print(f"-> {args.out / 'replan.md'}")


if __name__ == "__main__":
    main()
