"""Held-out tasks: models and goals the defaults were never tuned on, the default command, seeds 0-4.

Every built-in's settings were measured on the built-ins, so they say little
about a model a user brings. These tasks are written as a new user would write
them, as task files (``d2c train FILE.toml``) on Control Suite models that no
built-in uses, or uses differently, and were not used to choose any default:

- ``pendulum_pump``: the suite's pendulum with a torque limit of +-2 N m, under
  half of what holds it horizontal (4.9 N m), so that it must pump: hanging to
  upright in 80 x 0.1 s;
- ``cartpole_heavy``: the suite's cart-pole at its own timestep (0.01 s, 10
  physics steps per control) with a pole five times as heavy (0.5 kg) and
  +-15 N, swing-up in 40 x 0.1 s, the built-in's cost weights;
- ``cartpole2``: two poles on the suite's cart (the suite's own double-pole
  variant: the second pole on the tip of the first), swing both up from hanging
  and balance them over the rail centre in 100 x 0.05 s, force +-40 N;
- ``cheetah``: the suite's half-cheetah (contacts with the floor), dropped from
  its initial height, torso 1 m forward and upright after 150 x 0.01 s;
- ``finger``: the suite's finger (contacts, friction loss on the spinner),
  flick the spinner a quarter turn and stop it there in 150 x 0.01 s: the
  initial controls never touch the spinner, a plateau for a local method;
- ``reacher``: the suite's two-link reacher, fingertip from the stretched-out
  arm to a point on the other side of the shoulder in 60 x 0.02 s (its wrist is
  limited, so the identification reuses the nominal's steps only where no limit
  is active);
- ``point_mass``: the suite's point mass driven through its two tendons, from
  near one corner of its box to the middle in 150 x 0.02 s (joint limits at
  the walls; its +-0.1 N against a damping of 1 N s/m make it slow).
- ``ball_in_cup``: the suite's ball in cup, the ball from hanging on its string
  into the cup (a target relative to the moving cup, ``relative_to``) in
  100 x 0.02 s; solved when it ends within the cup's 5 cm radius of its centre.
- ``walker``: the suite's planar walker (feet on the floor, six motors at +-1),
  from standing, torso 0.5 m forward at its standing height and upright after
  150 x 0.01 s: a step, through contacts, that it cannot take by leaning alone
  (added 2026-12-22, after the defaults of that day were chosen).

For every (task, seed): ``d2c train FILE --seed S`` through :func:`d2c.train.train`
and the run directory it writes, then the saved policy replayed closed loop
without noise; per task the spread of the final cost over the seeds and
whether every seed solved it (terminal error below the task's threshold). The
task files and models are written to a temporary directory (the models are the
installed suite's, edited through MjSpec), so ``--keep DIR`` keeps them for a
look or for ``d2c train DIR/NAME.toml``.

    PYTHONPATH=src python benchmarks/heldout.py                 # writes results/heldout.{json,md}
    PYTHONPATH=src python benchmarks/heldout.py --tasks reacher --seeds 0 1

Nothing here feeds back into a default: the point is to see how the defaults
do where they were not chosen.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import sys
import tempfile
import warnings
from pathlib import Path

import mujoco

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seeds import machine_line, row_lines, start_meta, train_and_replay, write_results  # noqa: E402

from d2c import taskfile  # noqa: E402
from d2c.tasks import cartpole  # noqa: E402
from d2c.tasks._suite import load_spec  # noqa: E402

PI = math.pi


def _cartpole2() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("cartpole.xml")
    pole_1 = spec.body("pole_1")
    geom_1 = spec.geom("pole_1")
    # The suite's two-pole variant: the second pole at the tip of the first (its geom runs 0 -> 1 m).
    pole_2 = pole_1.add_body(name="pole_2", pos=[0.0, 0.0, 1.0])
    pole_2.add_joint(name="hinge_2", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 1.0, 0.0],
                     damping=spec.joint("hinge_1").damping)
    pole_2.add_geom(name="pole_2", type=geom_1.type, size=geom_1.size, fromto=geom_1.fromto, mass=geom_1.mass,
                    material=geom_1.material)
    spec.actuator("slide").ctrlrange = [-4.0, 4.0]  # gear 10: +-40 N
    config = {
        "name": "cartpole2", "description": "swing two poles up and balance them at rail centre",
        "horizon": 100, "control_dt": 0.05,
        "initial": {"qpos": [0.0, PI, 0.0], "qvel": [0.0, 0.0, 0.0]},
        "cost": {
            "control": 0.01,
            "term": [
                {"kind": "joint", "name": "slider", "target": 0.0, "running": 1.0, "terminal": 1000.0,
                 "velocity_terminal": 1000.0},
                {"kind": "joint", "name": "hinge_1", "target": 0.0, "running": 5.0, "terminal": 3000.0,
                 "velocity_terminal": 3000.0},
                {"kind": "joint", "name": "hinge_2", "target": 0.0, "running": 5.0, "terminal": 3000.0,
                 "velocity_terminal": 3000.0},
            ],
        },
    }
    return spec, config, 0.1


def _pendulum_pump() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("pendulum.xml")
    spec.actuator("torque").ctrlrange = [-2.0, 2.0]  # gear 1: +-2 N m
    config = {
        "name": "pendulum_pump", "description": "pump a weak pendulum up from hanging",
        "horizon": 80, "control_dt": 0.1,
        "initial": {"qpos": [PI], "qvel": [0.0]},
        "cost": {"control": 0.01,
                 "term": [{"kind": "joint", "name": "hinge", "target": 0.0, "terminal": 900.0,
                           "velocity_terminal": 90.0}]},
    }
    return spec, config, 0.1


def _cartpole_heavy() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("cartpole.xml")
    spec.geom("pole_1").mass = 0.5
    spec.actuator("slide").ctrlrange = [-1.5, 1.5]  # gear 10: +-15 N
    config = {
        "name": "cartpole_heavy", "description": "swing a heavy pole up at the suite's timestep",
        "horizon": 40, "control_dt": 0.1,
        "initial": {"qpos": [0.0, PI], "qvel": [0.0, 0.0]},
        "cost": copy.deepcopy(cartpole.CONFIG["cost"]),  # the built-in's weights, as a user copying them would
    }
    return spec, config, 0.1


def _cheetah() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("cheetah.xml")
    config = {
        "name": "cheetah", "description": "land from the drop and move the torso 1 m forward, upright",
        "horizon": 150, "control_dt": 0.01, "init_noise": 0.1,
        "cost": {
            "control": 0.1,
            "term": [{"kind": "body", "name": "torso", "target": [1.0, 0.0], "running": 1.0, "terminal": 1000.0},
                     {"kind": "joint", "name": "rooty", "target": 0.0, "running": 5.0, "terminal": 100.0}],
        },
    }
    return spec, config, 0.1


def _finger() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("finger.xml")
    config = {
        "name": "finger", "description": "flick the spinner a quarter turn and stop it there",
        "horizon": 150, "control_dt": 0.01, "init_noise": 0.1,
        "cost": {
            "control": 0.01,
            "term": [{"kind": "joint", "name": "hinge", "target": PI / 2, "running": 1.0, "terminal": 1000.0,
                      "velocity_terminal": 100.0}],
        },
    }
    return spec, config, 0.1


def _reacher() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("reacher.xml")
    config = {
        "name": "reacher", "description": "fingertip to a point behind the shoulder",
        "horizon": 60, "control_dt": 0.02,
        "initial": {"qpos": [0.0, 0.0], "qvel": [0.0, 0.0]},
        "cost": {
            "control": 0.01,
            "term": [{"kind": "body", "name": "finger", "target": [-0.1, 0.15], "running": 10.0,
                      "terminal": 5000.0}],
        },
        "init_noise": 0.1,
    }
    return spec, config, 0.01


def _point_mass() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("point_mass.xml")
    config = {
        "name": "point_mass", "description": "from a corner of the box to its middle",
        "horizon": 150, "control_dt": 0.02,
        "initial": {"qpos": [0.15, -0.15], "qvel": [0.0, 0.0]},
        "cost": {
            "control": 0.01,
            "term": [{"kind": "geom", "name": "pointmass", "target": [0.0, 0.0], "running": 10.0,
                      "terminal": 5000.0}],
        },
    }
    return spec, config, 0.01


def _ball_in_cup() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("ball_in_cup.xml")
    config = {
        "name": "ball_in_cup", "description": "swing the ball up into the cup",
        "horizon": 100, "control_dt": 0.02,
        "cost": {
            "control": 0.01,
            "term": [{"kind": "site", "name": "ball", "relative_to": "target", "target": [0.0, 0.0, 0.0],
                      "running": 1.0, "terminal": 1000.0}],
        },
    }
    return spec, config, 0.05  # inside the cup: its radius


def _walker() -> tuple[mujoco.MjSpec, dict, float]:
    spec = load_spec("walker.xml")
    config = {
        "name": "walker", "description": "from standing, step the torso 0.5 m forward, upright",
        "horizon": 150, "control_dt": 0.01,
        "cost": {
            "control": 0.01,
            "term": [{"kind": "body", "name": "torso", "target": [0.5, 0.0, 1.3], "running": 1.0, "terminal": 1000.0},
                     {"kind": "joint", "name": "rooty", "target": 0.0, "running": 5.0, "terminal": 500.0,
                      "velocity_terminal": 10.0}],
        },
    }
    return spec, config, 0.1


TASKS = {"pendulum_pump": _pendulum_pump, "cartpole_heavy": _cartpole_heavy, "cartpole2": _cartpole2, "cheetah": _cheetah, "finger": _finger, "reacher": _reacher, "point_mass": _point_mass,
         "ball_in_cup": _ball_in_cup, "walker": _walker}


def write_task(name: str, where: Path) -> tuple[Path, float]:
    """Write NAME.xml and NAME.toml into ``where``; (the task file, its solved-below threshold)."""
    spec, config, solved_below = TASKS[name]()
    with warnings.catch_warnings():
        # the suite's cheetah.xml uses settotalmass, which mujoco deprecates (the written XML keeps the masses)
        warnings.simplefilter("ignore", UserWarning)
        spec.compile()
        (where / f"{name}.xml").write_text(spec.to_xml())
    path = where / f"{name}.toml"
    path.write_text(taskfile.to_toml(config, model=f"{name}.xml"))
    return path, solved_below


def run_one(path: Path, seed: int, threads: int, starts: int | None, warm: str, workdir: Path,
            momentum: float | None = None) -> dict:
    return train_and_replay(taskfile.load(path), str(path), seed, threads, starts, warm, workdir, momentum)


def summarise(name: str, rows: list[dict], solved_below: float) -> dict:
    costs = [r["final_cost"] for r in rows]
    errors = [r["terminal_error_replay"] for r in rows]
    secs = [r["train_seconds"] for r in rows]
    return {"task": name, "min_cost": min(costs), "max_cost": max(costs), "spread": max(costs) / min(costs),
            "max_error": max(errors), "solved_below": solved_below,
            "solved": sum(e < solved_below for e in errors), "seeds": len(rows),
            "median_seconds": statistics.median(secs), "max_seconds": max(secs),
            "starts": rows[0]["starts"], "warm_start": rows[0]["warm_start"]}


def markdown(rows: list[dict], summary: list[dict], meta: dict) -> str:
    out = row_lines(rows)
    out += ["", "| task | solved (terminal error below) | cost min - max | spread (max / min) | median / max train s |",
            "|---|---|---|---|---|"]
    for s in summary:
        out.append(f"| {s['task']} | {s['solved']} of {s['seeds']} (< {s['solved_below']:g}) | "
                   f"{s['min_cost']:.6g} - {s['max_cost']:.6g} | {s['spread']:.4f} | "
                   f"{s['median_seconds']:.3g} / {s['max_seconds']:.3g} |")
    out += ["", machine_line(meta)]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--starts", type=int, default=None, help="override the default number of starts")
    ap.add_argument("--warm-start", default="auto")
    ap.add_argument("--momentum", type=float, default=None, help="d2c train's --momentum (default: its own, 2; 0 turns it off)")
    ap.add_argument("--name", default="heldout", help="output file names: NAME.json, NAME.md")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--keep", type=Path, default=None, help="write the task files and models here and keep them")
    args = ap.parse_args(argv)
    meta = start_meta("heldout.py", argv)
    rows, summary = [], []
    with tempfile.TemporaryDirectory() as tmp:
        files = args.keep or Path(tmp) / "tasks"
        files.mkdir(parents=True, exist_ok=True)
        for name in args.tasks:
            path, solved_below = write_task(name, files)
            mine = [run_one(path, seed, args.threads, args.starts, args.warm_start, Path(tmp), args.momentum)
                    for seed in args.seeds]
            rows += mine
            summary.append(summarise(name, mine, solved_below))
    write_results(args.out, args.name, rows, summary, meta, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
