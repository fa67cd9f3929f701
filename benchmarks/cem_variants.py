"""Settings of the sampled warm start (CEM) and of the plateau fallback, side by side on one task.

Each variant is a JSON object of :class:`d2c.optimize.sampling.CEMOptions`
fields and, optionally, ``plateau_starts`` (:data:`d2c.starts.PLATEAU_STARTS`);
for each one the default command trains the task on every seed with those
values in place of the defaults, and one line gives how many seeds were solved
(terminal error below ``--solved-below``) and every seed's final cost and
terminal error.

    PYTHONPATH=src python benchmarks/heldout.py --keep /tmp/ho --tasks finger --seeds 0
    PYTHONPATH=src python benchmarks/cem_variants.py /tmp/ho/finger.toml '{}' '{"knots": 10}' '{"plateau_starts": 9}'

(docs/multistart.md, "Held-out tasks", has the finger's table.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from contextlib import contextmanager

from d2c import starts, taskfile
from d2c.optimize import sampling
from d2c.train import TrainConfig, train


@contextmanager
def patched(variant: dict):
    """CEMOptions' defaults and PLATEAU_STARTS as the variant says, restored on exit."""
    fields = [f.name for f in dataclasses.fields(sampling.CEMOptions)]
    unknown = set(variant) - set(fields) - {"plateau_starts"}
    if unknown:
        raise SystemExit(f"cem_variants: unknown setting(s) {sorted(unknown)}; use CEMOptions fields or plateau_starts")
    defaults, plateau = sampling.CEMOptions.__init__.__defaults__, starts.PLATEAU_STARTS
    new = list(defaults)
    for k, v in variant.items():
        if k != "plateau_starts":
            new[fields.index(k)] = v
    sampling.CEMOptions.__init__.__defaults__ = tuple(new)
    starts.PLATEAU_STARTS = int(variant.get("plateau_starts", plateau))
    try:
        yield
    finally:
        sampling.CEMOptions.__init__.__defaults__, starts.PLATEAU_STARTS = defaults, plateau


def run(path: str, variant: dict, seeds: list[int], solved_below: float) -> dict:
    task = taskfile.load_task(path)
    t0 = time.perf_counter()
    with patched(variant):
        rows = [train(task, TrainConfig(task=path, seed=s)).summary for s in seeds]
    return {"variant": variant, "seconds": time.perf_counter() - t0,
            "solved": sum(r["terminal_error"] < solved_below for r in rows),
            "seeds": [{"seed": s, "final_cost": r["final_cost"], "terminal_error": r["terminal_error"]}
                      for s, r in zip(seeds, rows)]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", help="a .toml task file (or a built-in name)")
    ap.add_argument("variants", nargs="+", help="JSON objects, e.g. '{}' '{\"knots\": 10}'")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--solved-below", type=float, default=0.1)
    args = ap.parse_args(argv)
    for text in args.variants:
        rec = run(args.task, json.loads(text), args.seeds, args.solved_below)
        cells = " ".join(f"{r['final_cost']:.1f}/{r['terminal_error']:.3f}" for r in rec["seeds"])
        print(f"{json.dumps(rec['variant'])}: solved {rec['solved']} of {len(args.seeds)}; {cells} "
              f"({rec['seconds']:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
