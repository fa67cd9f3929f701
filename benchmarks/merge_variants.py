"""The race's merge and mirror tolerances (:data:`d2c.starts.MERGE`, :data:`d2c.starts.MIRROR`) side by side.

Final cost, physics steps and open-loop seconds of the default command per task and seed, the
variants (every merge tolerance with every mirror tolerance) interleaved seed by seed.

    PYTHONPATH=src python benchmarks/merge_variants.py --tasks pendulum --seeds $(seq 0 19) --merges 0.01 0.05
    PYTHONPATH=src python benchmarks/heldout.py --keep /tmp/ho --tasks pendulum_pump --seeds 0  # writes the task file
    PYTHONPATH=src python benchmarks/merge_variants.py --tasks /tmp/ho/pendulum_pump.toml --name merge_variants-pump
    PYTHONPATH=src python benchmarks/merge_variants.py --tasks pendulum cartpole --merges 0.05 --mirrors 0 0.05

Costs and physics steps are deterministic; the seconds are one run each, interleaved, so compare them
within one file. Writes ``--out/--name.{json,md}`` (docs/multistart.md, "Merging at 5 %",
"Mirrored starts").
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from d2c import starts, taskfile
from d2c.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from seeds import machine_line, start_meta, write_results  # noqa: E402


def run(task_arg: str, seed: int, merge: float, n_starts: int | None, mirror: float | None = None) -> dict:
    task = taskfile.load_task(task_arg)
    mirror = starts.MIRROR if mirror is None else mirror
    saved = starts.MERGE, starts.MIRROR
    starts.MERGE, starts.MIRROR = merge, mirror
    try:
        s = train(task, TrainConfig(task=task_arg, seed=seed, starts=n_starts)).summary
    finally:
        starts.MERGE, starts.MIRROR = saved
    return {"task": task_arg, "seed": seed, "merge": merge, "mirror": mirror, "final_cost": s["final_cost"],
            "terminal_error": s["terminal_error"], "physics_steps": s["physics_steps"],
            "open_loop_seconds": s["open_loop_seconds"]}


def label(merge: float, mirror: float) -> str:
    return f"merge {merge:g}, mirror {mirror:g}"


def markdown(rows: list[dict], variants: list[tuple[float, float]], meta: dict) -> str:
    names = [label(*v) for v in variants]
    head = " | ".join(f"cost / physics / s, {n}" for n in names)
    out = [f"| task | seed | {head} |", "|---|---|" + "---|" * len(names)]
    by = {(r["task"], r["seed"], label(r["merge"], r["mirror"])): r for r in rows}
    keys = sorted({(r["task"], r["seed"]) for r in rows})
    for t, s in keys:
        cells = [f"{by[t, s, n]['final_cost']:.6g} / {by[t, s, n]['physics_steps']} / "
                 f"{by[t, s, n]['open_loop_seconds']:.3g}" for n in names]
        out.append(f"| {t} | {s} | " + " | ".join(cells) + " |")
    out += ["", "| task | variant | cost min - max (spread) | physics median / max | open-loop s median / max |",
            "|---|---|---|---|---|"]
    for t in sorted({k[0] for k in keys}):
        for n in names:
            rs = [r for r in rows if r["task"] == t and label(r["merge"], r["mirror"]) == n]
            c, p, sec = ([r[k] for r in rs] for k in ("final_cost", "physics_steps", "open_loop_seconds"))
            out.append(f"| {t} | {n} | {min(c):.6g} - {max(c):.6g} ({max(c) / min(c):.4f}) | "
                       f"{statistics.median(p):.0f} / {max(p)} | {statistics.median(sec):.3g} / {max(sec):.3g} |")
    out += ["", machine_line(meta)]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=["pendulum"], help="built-in names or task files")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--merges", nargs="*", type=float, default=[0.01, starts.MERGE])
    ap.add_argument("--mirrors", nargs="*", type=float, default=[starts.MIRROR],
                    help="mirror tolerances (d2c.starts.MIRROR), each run with every merge tolerance")
    ap.add_argument("--starts", type=int, default=None, help="override the default number of starts")
    ap.add_argument("--name", default="merge_variants", help="output file names: NAME.json, NAME.md")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    meta = start_meta("merge_variants.py", argv)
    variants = [(m, r) for m in args.merges for r in args.mirrors]
    run(args.tasks[0], args.seeds[0], variants[0][0], args.starts, variants[0][1])  # not recorded: loads the kernels
    rows = []
    for t in args.tasks:
        for seed in args.seeds:
            for m, mirror in variants:
                r = run(t, seed, m, args.starts, mirror)
                rows.append(r)
                print(f"{t:14s} seed {seed:2d} {label(m, mirror):22s} cost {r['final_cost']:10.6g} physics "
                      f"{r['physics_steps']:8d} {r['open_loop_seconds']:6.3f} s", flush=True)
    write_results(args.out, args.name, rows, [], meta, lambda rows, _, meta: markdown(rows, variants, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
