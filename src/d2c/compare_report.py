"""What ``d2c compare`` writes from its record: table.md, Fig. 1 (learning curves), Fig. 2 (noise curves).

Ratios in the table are against the *best RL algorithm*: the one with the lowest median final
terminal error over its seeds. Time ratio = its mean training seconds / D2C's training seconds;
simulator-step ratio = its mean physics steps (env steps x substeps) / D2C's physics steps
(every rollout and identification step D2C simulated).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from d2c.compare_rl import best_algo

# Table I of the paper (training seconds), for the built-in tasks it covers.
PAPER_TABLE = {
    "pendulum": {"system": "inverted pendulum", "open_loop": 12.9, "closed_loop": "<0.1", "ddpg": 2261.15},
    "cartpole": {"system": "cart-pole", "open_loop": 15.0, "closed_loop": 1.33, "ddpg": 6306.7},
    "swimmer3-fine": {"system": "3-link swimmer", "open_loop": 7861.0, "closed_loop": 13.1, "ddpg": 38833.64},
    "swimmer3": {"system": "3-link swimmer", "open_loop": 4001.0, "closed_loop": 4.6, "ddpg": "13280.7 (failed)"},
    "swimmer6-fine": {"system": "6-link swimmer", "open_loop": 9489.3, "closed_loop": 26.5, "ddpg": 88160.0},
    "swimmer6": {"system": "6-link swimmer", "open_loop": 3585.4, "closed_loop": 16.4, "ddpg": "15797.2 (failed)"},
}
D2C_LOOPS = {"d2c_closed_loop": "D2C closed loop", "d2c_open_loop": "D2C open loop", "d2c_replanning": "D2C replanning"}


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    return f"{v:.{digits}g}"


def _when(hit: dict | None) -> str:
    return "never" if hit is None else f"{hit['env_steps']} steps / {hit['seconds']:.0f} s"


def pooled_noise(runs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(levels, mean, std) over every noise run of every seed (seeds weighted equally)."""
    levels = np.array([e["noise"] for e in runs[0]["noise"]])
    means = np.array([[np.nan if e["mean"] is None else e["mean"] for e in r["noise"]] for r in runs])
    stds = np.array([[np.nan if e["std"] is None else e["std"] for e in r["noise"]] for r in runs])
    mean = np.nanmean(means, axis=0) if np.isfinite(means).any() else np.full(len(levels), np.nan)
    second = np.nanmean(stds**2 + means**2, axis=0) if np.isfinite(means).any() else mean
    return levels, mean, np.sqrt(np.maximum(second - mean**2, 0.0))


def _rl_rows(record: dict) -> list[str]:
    d2c, rl = record["d2c"], record["rl"]
    lines = ["| algorithm (preset) | seed | env steps | physics steps | train s | CPU s | final cost | terminal error "
             "| first ≤ D2C's error | first ≤ 0.1 |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines.append(f"| D2C ({d2c['method']}) | {record['seed']} | – | {d2c['physics_steps']} | "
                 f"{_fmt(d2c['train_seconds'], 3)} | – | {_fmt(d2c['final_cost'], 5)} | {_fmt(d2c['terminal_error'], 3)} "
                 "| – | – |")
    for algo, entry in rl.items():
        for r in entry["runs"]:
            lines.append(f"| {algo} ({entry['preset']}) | {r['seed']} | {r['env_steps']} | {r['physics_steps']} | "
                         f"{_fmt(r['train_seconds'], 4)} | {_fmt(r['cpu_seconds'], 4)} | {_fmt(r['final_cost'], 5)} | "
                         f"{_fmt(r['terminal_error'], 3)} | {_when(r['first_solved'])} | {_when(r['first_below_0.1'])} |")
    return lines


def d2c_time_to(d2c: dict, error: float) -> float | None:
    """Seconds into D2C's open loop at which its nominal first had terminal error <= error (None: never/unknown)."""
    tr = d2c["training"]
    for t, e in zip(tr["seconds"], tr.get("terminal_error", [])):
        if e is not None and e <= error:
            return float(t)
    return None


def _ratio_lines(record: dict) -> list[str]:
    d2c, rl = record["d2c"], record["rl"]
    best = best_algo(rl)
    if best is None:
        return []
    b = rl[best]
    steps = np.mean([r["physics_steps"] for r in b["runs"]])
    hits = [r["first_solved"] for r in b["runs"] if r["first_solved"] is not None]
    lines = ["", f"Best RL algorithm (lowest median final terminal error): **{best}** ({b['preset']}), median terminal "
             f"error {_fmt(b['median_terminal_error'], 3)} (best seed {_fmt(b['best_terminal_error'], 3)}) against "
             f"D2C's {_fmt(d2c['terminal_error'], 3)}.",
             f"Time ratio {best} / D2C: {_fmt(b['mean_train_seconds'] / d2c['train_seconds'], 4)}x "
             f"({_fmt(b['mean_train_seconds'], 4)} s vs {_fmt(d2c['train_seconds'], 3)} s); simulator-step ratio: "
             f"{_fmt(steps / d2c['physics_steps'], 4)}x ({steps:.0f} vs {d2c['physics_steps']} physics steps)."]
    reach = d2c_time_to(d2c, b["median_terminal_error"])
    if reach is not None:
        lines.append(f"D2C's open loop first had a terminal error at or below {best}'s median final one "
                     f"({_fmt(b['median_terminal_error'], 3)}) after {_fmt(reach, 3)} s.")
    if hits:
        fastest = min(hits, key=lambda h: h["seconds"])
        lines.append(f"{best} first reached D2C's noiseless terminal error after {fastest['env_steps']} env steps, "
                     f"{fastest['seconds']:.0f} s ({len(hits)} of {len(b['runs'])} seeds).")
    else:
        lines.append(f"No {best} run reached D2C's noiseless terminal error within its budget.")
    return lines


def _noise_table(record: dict) -> list[str]:
    noise = record["noise"]
    levels = noise["levels"]
    picks = [i for i, eps in enumerate(levels) if any(abs(eps - p) < 1e-9 for p in (0.0, 0.1, 0.25, 0.5, 1.0))]
    if not picks:
        return []
    cols = [(D2C_LOOPS[k], noise[k]["mean"], noise[k]["std"]) for k in D2C_LOOPS if k in noise]
    for algo, entry in record["rl"].items():
        if entry["runs"] and "noise" in entry["runs"][0]:
            _, m, s = pooled_noise(entry["runs"])
            cols.append((f"{algo} ({len(entry['runs'])} seeds)", list(m), list(s)))
    lines = ["", f"Terminal error, mean ± std over {noise['runs']} runs (RL: over runs of every seed), noise in % of "
             f"u_max = {noise['u_max']:.4g}:", "", "| noise | " + " | ".join(c[0] for c in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for i in picks:
        cells = []
        for _, means, stds in cols:
            m, sd = means[i], stds[i]
            if m is None or not np.isfinite(m):
                cells.append("diverged")
                continue
            sd = 0.0 if sd is None or sd <= 1e-12 * max(1.0, abs(m)) else sd
            cells.append(f"{m:.3g} ± {sd:.2g}")
        lines.append(f"| {100 * levels[i]:g} % | " + " | ".join(cells) + " |")
    return lines


def table_markdown(task, record: dict) -> str:
    """Table I of the paper for this task, every RL run, the ratios to the best RL algorithm, the noise table."""
    name = PAPER_TABLE.get(task.name, {}).get("system", task.name)
    d2c = record["d2c"]
    lines = [f"# D2C vs RL: {task.name}", "", f"{task.description}. {task.horizon} steps x {task.control_dt:g} s, "
             f"{task.substeps} physics steps per control step.", "",
             f"D2C ({d2c['method']}): open loop {_fmt(d2c['open_loop_seconds'], 3)} s, closed loop "
             f"{_fmt(d2c['closed_loop_seconds'], 3)} s, {d2c['iterations']} iterations."]
    paper = PAPER_TABLE.get(task.name)
    if paper:
        lines.append(f"Paper, Table I ({name}): D2C open loop {_fmt(paper['open_loop'])} s, closed loop "
                     f"{_fmt(paper['closed_loop'])} s, DDPG {_fmt(paper['ddpg'])} s.")
    lines += [""] + _rl_rows(record) + _ratio_lines(record) + _noise_table(record)
    return "\n".join(lines) + "\n"


def figures(task, record: dict, out: Path) -> None:
    """fig1_training.png and fig2_noise.png."""
    from d2c.plots import plot_learning, plot_noise

    noise = record["noise"]
    lv = np.asarray(noise["levels"])
    curves = {label: (lv, np.array([np.nan if v is None else v for v in noise[k]["mean"]]),
                      np.array([np.nan if v is None else v for v in noise[k]["std"]]))
              for k, label in D2C_LOOPS.items() if k in noise}
    for algo, entry in record["rl"].items():
        if entry["runs"] and "noise" in entry["runs"][0]:
            curves[algo.upper()] = pooled_noise(entry["runs"])
    plot_noise(curves, out / "fig2_noise.png", title=f"{task.name}: terminal error vs process noise",
               runs=noise["runs"])
    d2c = record["d2c"]
    final = d2c["final_cost"]
    learning = {"D2C": (np.asarray(d2c["training"]["seconds"]), np.asarray(d2c["training"]["cost"]) / final, None, None)}
    for algo, entry in record["rl"].items():
        n = min(len(r["curve"]) for r in entry["runs"])
        t = np.mean([[p["seconds"] for p in r["curve"][:n]] for r in entry["runs"]], axis=0)
        c = np.array([[p["cost"] for p in r["curve"][:n]] for r in entry["runs"]]) / final
        learning[algo.upper()] = (t, np.median(c, axis=0), c.min(axis=0), c.max(axis=0))
    plot_learning(learning, out / "fig1_training.png", title=f"{task.name}: noiseless cost during training",
                  legend_title="RL: median over seeds, band min-max" if record["rl"] else None)
