"""D2C against every RL algorithm, per task, from the committed comparisons (no training here).

Reads benchmarks/results/compare-<task>/comparison.json (written by benchmarks/rl_compare.sh),
prints one table and writes benchmarks/results/rl_summary.{json,md}:

    python benchmarks/rl_summary.py [pendulum cartpole ...]

Per algorithm: seeds, env steps, median and best final terminal error, mean training wall and
CPU seconds, how many seeds reached D2C's noiseless terminal error (and terminal error 0.1) and
when, how long D2C's open loop took to get its nominal to that algorithm's median final terminal
error, and the ratios to D2C: time (RL mean wall seconds / D2C seconds, and the same with RL's CPU
seconds) and simulator steps (RL physics steps / D2C physics steps).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from d2c.compare_report import d2c_time_to

RESULTS = Path(__file__).resolve().parent / "results"


def _first(runs: list[dict], key: str) -> dict | None:
    hits = [r[key] for r in runs if r[key] is not None]
    if not hits:
        return None
    return {"seeds": len(hits), "min_env_steps": min(h["env_steps"] for h in hits),
            "min_seconds": min(h["seconds"] for h in hits)}


def summarize(task: str) -> dict:
    rec = json.loads((RESULTS / f"compare-{task}" / "comparison.json").read_text())
    d2c = rec["d2c"]
    rows = []
    for algo, entry in rec["rl"].items():
        runs = entry["runs"]
        wall = float(np.mean([r["train_seconds"] for r in runs]))
        cpu = float(np.mean([r["cpu_seconds"] for r in runs]))
        steps = float(np.mean([r["physics_steps"] for r in runs]))
        rows.append({
            "algo": algo, "preset": entry["preset"], "seeds": len(runs),
            "env_steps": int(np.mean([r["env_steps"] for r in runs])),
            "median_terminal_error": entry["median_terminal_error"], "best_terminal_error": entry["best_terminal_error"],
            "mean_train_seconds": wall, "mean_cpu_seconds": cpu,
            "first_solved": _first(runs, "first_solved"), "first_below_0.1": _first(runs, "first_below_0.1"),
            "time_ratio": wall / d2c["train_seconds"], "cpu_time_ratio": cpu / d2c["train_seconds"],
            "step_ratio": steps / d2c["physics_steps"],
            "d2c_seconds_to_median_error": d2c_time_to(d2c, entry["median_terminal_error"]),
        })
    return {"task": task, "d2c": {k: d2c[k] for k in ("method", "train_seconds", "physics_steps", "final_cost",
                                                      "terminal_error")},
            "best_rl": rec["best_rl"], "rl": rows, "versions": rec["versions"]}


def _hit(h: dict | None) -> str:
    return "never" if h is None else f"{h['seeds']} seeds, from {h['min_env_steps']} steps / {h['min_seconds']:.0f} s"


def _secs(v: float | None) -> str:
    return "–" if v is None else f"{v:.3g}"


def markdown(summaries: list[dict]) -> str:
    lines = ["| task | method | seeds | env steps | terminal error (median / best) | train s (wall / CPU) "
             "| reached D2C's error | reached 0.1 | time ratio (wall / CPU) | sim-step ratio | D2C s to that error |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        d = s["d2c"]
        lines.append(f"| {s['task']} | D2C ({d['method']}) | 1 | – | {d['terminal_error']:.3g} | "
                     f"{d['train_seconds']:.3g} | – | – | 1 | 1 ({d['physics_steps']} physics steps) | – |")
        for r in s["rl"]:
            best = " (best RL)" if r["algo"] == s["best_rl"] else ""
            lines.append(f"| {s['task']} | {r['algo']} ({r['preset']}){best} | {r['seeds']} | {r['env_steps']} | "
                         f"{r['median_terminal_error']:.3g} / {r['best_terminal_error']:.3g} | "
                         f"{r['mean_train_seconds']:.0f} / {r['mean_cpu_seconds']:.0f} | {_hit(r['first_solved'])} | "
                         f"{_hit(r['first_below_0.1'])} | {r['time_ratio']:.0f}x / {r['cpu_time_ratio']:.0f}x | "
                         f"{r['step_ratio']:.2g}x | {_secs(r['d2c_seconds_to_median_error'])} |")
    return "\n".join(lines) + "\n"


def main(tasks: list[str]) -> None:
    summaries = [summarize(t) for t in tasks if (RESULTS / f"compare-{t}" / "comparison.json").is_file()]
    text = markdown(summaries)
    print(text)
    (RESULTS / "rl_summary.md").write_text("# D2C vs RL (from benchmarks/results/compare-*/comparison.json)\n\n"
                                           "`python benchmarks/rl_summary.py`\n\n" + text)
    (RESULTS / "rl_summary.json").write_text(json.dumps(summaries, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:] or ["pendulum", "cartpole", "swimmer3"])
