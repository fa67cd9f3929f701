"""What a sweep's results say: ``DIR/sweep.md`` and ``DIR/noise-<task>.png``, made from sweep.json alone.

- sweep.md: per task x method, mean ± std over the finished seeds of the
  training time (open + closed loop), iterations, final cost and terminal
  error; with ``[evaluate]``, the closed-loop terminal error at a few noise
  levels; the failed jobs with their errors; wall time against the sum of the
  job times (how much running jobs side by side saved).
- noise-<task>.png: terminal error vs noise, one closed-loop and one open-loop
  curve per method, each the mean over seeds of the per-seed mean, the band
  ± the std over seeds (:func:`d2c.plots.plot_noise`).

Std is the population std (ddof 0), so one seed shows ± 0.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from d2c import fileio

MAX_LEVEL_COLUMNS = 6


def write_report(doc: dict[str, Any], out: Path) -> list[Path]:
    """Write sweep.md and the noise figures; returns the paths written."""
    written = [out / "sweep.md"]
    fileio.write_text(written[0], markdown(doc))
    written += plot_noise_curves(doc, out)
    return written


def _groups(doc: dict[str, Any]) -> dict[tuple[str, str], list[dict]]:
    """(task, method) -> its jobs, in grid order."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for j in doc["jobs"]:
        groups.setdefault((j["task"], j["method"]), []).append(j)
    return groups


def _pm(values: list[float], fmt: str = ".4g") -> str:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return "-"
    return f"{v.mean():{fmt}} ± {v.std():.2g}"


def markdown(doc: dict[str, Any]) -> str:
    c = doc["counts"]
    lines = [f"# Sweep {doc['sweep_file']}", ""]
    lines.append(f"{len(doc['jobs'])} jobs: {c['finished']} finished ({c['reused']} by an earlier invocation), "
                 f"{c['failed']} failed, {c['pending']} pending.")
    lines += ["", "| invocation started | on | jobs run | wall time s | job times summed s | summed / wall |",
              "|---|---|---|---|---|---|"]
    for inv in doc.get("invocations", []):
        cpus = f" ({inv['cluster_cpus']:g} CPUs)" if inv.get("cluster_cpus") else ""
        ratio = f"{inv['job_seconds'] / inv['wall_seconds']:.2f}" if inv["jobs_run"] and inv["wall_seconds"] else "-"
        lines.append(f"| {inv['started'][:19]} | {inv['address']}{cpus} | {inv['jobs_run']} | "
                     f"{inv['wall_seconds']:.1f} | {inv['job_seconds']:.1f} | {ratio} |")
    lines += ["", "Mean ± std over the finished seeds. Time: open + closed loop of `d2c train` (the job's threads: "
              f"{doc['train']['threads']}).", "",
              "| task | method | seeds finished | time s | iterations | final cost | terminal error |",
              "|---|---|---|---|---|---|---|"]
    groups = _groups(doc)
    for (task, method), jobs in groups.items():
        done = [j["summary"] for j in jobs if j["status"] == "finished"]
        lines.append(f"| {task} | {method} | {len(done)}/{len(jobs)} | "
                     f"{_pm([s.get('open_loop_seconds', 0) + s.get('closed_loop_seconds', 0) for s in done], '.3g')} | "
                     f"{_pm([s.get('iterations') for s in done], '.4g')} | "
                     f"{_pm([s.get('final_cost') for s in done])} | "
                     f"{_pm([s.get('terminal_error') for s in done])} |")
    if doc.get("evaluate"):
        lines += _noise_table(doc, groups)
    failed = [j for j in doc["jobs"] if j["status"] == "failed"]
    if failed:
        lines += ["", "## Failed jobs", ""] + [f"- `{j['name']}`: {j['error']}" for j in failed]
    lines += ["", "Per-job records, the `d2c train` / `d2c evaluate` command each job equals, and timings: "
              "`sweep.json`; the run directories: `runs/`.", ""]
    return "\n".join(lines)


def seed_curves(jobs: list[dict], loop: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(levels, mean, std) over the seeds' per-level means of one loop (None: nothing evaluated)."""
    rows, levels = [], None
    for j in jobs:
        ev = j.get("evaluation") if j["status"] == "finished" else None
        if not ev:
            continue
        levels = np.asarray([e["noise"] for e in ev["levels"]], dtype=float)
        rows.append([np.nan if e[loop]["mean"] is None else e[loop]["mean"] for e in ev["levels"]])
    if not rows:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a level where every seed diverged stays NaN
        arr = np.asarray(rows, dtype=float)
        return levels, np.nanmean(arr, axis=0), np.nanstd(arr, axis=0)


def _noise_table(doc: dict[str, Any], groups: dict[tuple[str, str], list[dict]]) -> list[str]:
    levels = doc["evaluate"]["levels"]
    step = max(1, -(-(len(levels) - 1) // (MAX_LEVEL_COLUMNS - 1))) if len(levels) > MAX_LEVEL_COLUMNS else 1
    idx = sorted(set(range(0, len(levels), step)) | {len(levels) - 1})
    ev = doc["evaluate"]
    out = ["", f"## Closed-loop terminal error vs noise ({ev['runs']} runs per level, noise seed {ev['seed']})", "",
           "Mean ± std over seeds of each seed's mean terminal error; noise in % of the largest nominal control.", "",
           "| task | method | " + " | ".join(f"{100 * levels[i]:g} %" for i in idx) + " |",
           "|---|---|" + "---|" * len(idx)]
    for (task, method), jobs in groups.items():
        curve = seed_curves(jobs, "closed_loop")
        if curve is None:
            continue
        _, mean, std = curve
        cells = ["diverged" if np.isnan(mean[i]) else f"{mean[i]:.3g} ± {std[i]:.2g}" for i in idx]
        out.append(f"| {task} | {method} | " + " | ".join(cells) + " |")
    return out


def figure_path(out: Path, task: str) -> Path:
    return out / f"noise-{re.sub(r'[^A-Za-z0-9._-]+', '_', task)}.png"


def plot_noise_curves(doc: dict[str, Any], out: Path) -> list[Path]:
    """One figure per task: every method's closed- and open-loop curves, mean ± std over seeds."""
    if not doc.get("evaluate"):
        return []
    from d2c.plots import plot_noise

    by_task: dict[str, dict[str, tuple]] = {}
    seeds: dict[str, int] = {}
    for (task, method), jobs in _groups(doc).items():
        for loop, label in (("closed_loop", "closed loop"), ("open_loop", "open loop")):
            curve = seed_curves(jobs, loop)
            if curve is not None:
                by_task.setdefault(task, {})[f"{method} {label}"] = curve
        seeds[task] = max(seeds.get(task, 0), sum(bool(j.get("evaluation")) for j in jobs))
    paths = []
    for task, curves in by_task.items():
        paths.append(plot_noise(curves, figure_path(out, task), runs=doc["evaluate"]["runs"],
                                title=f"{task}: terminal error vs noise (mean ± std over {seeds[task]} seeds)"))
    return paths
