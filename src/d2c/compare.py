"""D2C against DDPG on one task: the paper's Section V on your machine (``d2c compare``).

Writes to the output directory DIR:

- ``d2c/``: the D2C run directory (``d2c train``'s format, plus ``evaluation.json``
  and ``cost.png``), trained afresh on every call (it takes seconds);
- ``ddpg/``: ``model.zip`` (SB3), ``log.json`` (training and greedy episodes),
  ``summary.json`` (settings and outcome), ``noise.json`` (its noise curve).
  A finished DDPG training with the same task and DDPG settings is reused
  (``retrain_ddpg`` forces a new one); its noise curve is recomputed only when
  the noise settings or the D2C nominal's u_max changed;
- ``comparison.json``: both methods' training time, final cost, terminal error
  (DDPG also env steps), training curves and the three noise curves;
- ``fig1_training.png``: episodic cost fraction vs training time (the paper's Fig. 1);
- ``fig2_noise.png``: terminal error vs noise level (the paper's Fig. 2);
- ``table.md``: the paper's Table I for this task, and terminal errors at a few noise levels.

Definitions. *Episodic cost fraction* (paper, Section V-A): the cost of an
episode during training divided by the converged episodic cost. For D2C an
"episode" is an open-loop iteration (its cost after the update) and the
converged cost is the final one. For DDPG an episode is a training episode, run
with exploration noise, and the converged cost is the median episode cost over
the last 10 % of training (DDPG's episode costs keep jumping, so its last one
is no plateau); ``final_cost`` is separately the cost of DDPG's final policy
without noise, the policy that the noise curve and the table evaluate. *Noise*: at
level eps every control gets eps * u_max * w, w ~ N(0, I), before clipping, with
u_max = max |ubar| of the D2C nominal for all three curves and the same draws
(:func:`d2c.evaluate.evaluate`). *Terminal error*: the task's terminal error
(``Cost.terminal_error``).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import fileio, rundir
from d2c.baselines.ddpg import DDPGConfig
from d2c.task import Task

# Table I of the paper (training seconds), for the built-in tasks it covers.
PAPER_TABLE = {
    "pendulum": {"system": "inverted pendulum", "open_loop": 12.9, "closed_loop": "<0.1", "ddpg": 2261.15},
    "cartpole": {"system": "cart-pole", "open_loop": 15.0, "closed_loop": 1.33, "ddpg": 6306.7},
    "swimmer3-fine": {"system": "3-link swimmer", "open_loop": 7861.0, "closed_loop": 13.1, "ddpg": 38833.64},
    "swimmer3": {"system": "3-link swimmer", "open_loop": 4001.0, "closed_loop": 4.6, "ddpg": "13280.7 (failed)"},
    "swimmer6-fine": {"system": "6-link swimmer", "open_loop": 9489.3, "closed_loop": 26.5, "ddpg": 88160.0},
    "swimmer6": {"system": "6-link swimmer", "open_loop": 3585.4, "closed_loop": 16.4, "ddpg": "15797.2 (failed)"},
}

# The D2C run directory inside a comparison directory ('d2c render DIR' looks there too).
D2C_RUN = "d2c"
LOOPS = {"d2c_closed_loop": "D2C closed loop", "d2c_open_loop": "D2C open loop", "d2c_replanning": "D2C replanning",
         "ddpg": "DDPG"}


@dataclass
class CompareConfig:
    """One comparison; see the module docstring.

    task: a built-in task name or the path of a TOML task file.
    seed: seed of D2C's training and of the noise draws (DDPG has its own, ddpg.seed).
    d2c_max_iterations: D2C's open-loop iteration cap (default: the method's own).
    threads: rollout threads for D2C and the noise evaluations (DDPG: ddpg.threads).
    """

    task: str
    ddpg: DDPGConfig
    levels: list[float] = field(default_factory=lambda: [round(0.05 * i, 12) for i in range(21)])
    noise_runs: int = 100
    seed: int = 0
    threads: int | None = None
    retrain_ddpg: bool = False
    d2c_max_iterations: int | None = None
    replan: Any = None  # d2c.replan.ReplanOptions: add D2C's replanning curve


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _curve(evaluation: dict, loop: str) -> dict:
    out: dict[str, list] = {"mean": [], "std": [], "median": [], "diverged": []}
    for e in evaluation["levels"]:
        for k in out:
            out[k].append(e[loop][k])
    return out


def _versions() -> dict:
    v = {"mujoco": mujoco.__version__, "numpy": np.__version__}
    try:
        import stable_baselines3
        import torch

        v["stable_baselines3"] = stable_baselines3.__version__
        v["torch"] = torch.__version__
    except ImportError:
        pass
    return v


def converged_cost(costs: list[float]) -> float | None:
    """DDPG's converged episodic cost: the median over the last 10 % of its training episodes."""
    if not costs:
        return None
    tail = costs[-max(1, len(costs) // 10):]
    return float(np.median(tail))


# ------------------------------------------------------------------- D2C side
def run_d2c(task: Task, config: CompareConfig, out: Path, log: Callable[[str], Any]) -> dict:
    """Train D2C (default method), write DIR/d2c, evaluate its noise curves."""
    from d2c.evaluate import evaluate
    from d2c.plots import plot_cost_history
    from d2c.train import TrainConfig, train

    train_config = TrainConfig(task=config.task, seed=config.seed, threads=config.threads,
                               max_iterations=config.d2c_max_iterations)
    stamps: list[tuple[int, float, float]] = []
    t_start = time.perf_counter()

    def callback(it, cost, info):
        stamps.append((int(it), time.perf_counter() - t_start, float(cost)))

    result = train(task, train_config, callback=callback)
    s = result.summary
    run_dir = rundir.write(out / D2C_RUN, task, result.policy, s, config.seed)
    plot_cost_history(s["cost_history"], rundir.cost_plot_path(run_dir),
                      title=f"{task.name}: D2C open-loop cost ({s['method']})")
    log(f"D2C ({s['method']}): open loop {s['open_loop_seconds']:.3g} s ({s['iterations']} it), "
        f"closed loop {s['closed_loop_seconds']:.3g} s, cost {s['final_cost']:.6g}, "
        f"terminal error {s['terminal_error']:.4g} -> {run_dir}")
    levels = np.asarray(config.levels, dtype=float)
    with task.system(config.threads) as system:
        evaluation = evaluate(system, result.policy, task.cost, task.x0, levels, config.noise_runs, config.seed,
                              replan=None if config.replan is None else (task, config.replan))
    fileio.write_json(rundir.evaluation_path(run_dir), evaluation)
    final = float(s["final_cost"])
    times = [t for _, t, _ in stamps]
    costs = [c for _, _, c in stamps]
    return {
        "method": s["method"],
        "train_seconds": s["open_loop_seconds"] + s["closed_loop_seconds"],
        "open_loop_seconds": s["open_loop_seconds"],
        "closed_loop_seconds": s["closed_loop_seconds"],
        "iterations": s["iterations"],
        "rollouts": s["rollouts"],
        "physics_steps": s["physics_steps"],
        "initial_cost": s["initial_cost"],
        "final_cost": final,
        "converged_cost": final,
        "terminal_error": s["terminal_error"],
        "run_dir": D2C_RUN,
        "training": {
            "iteration": [i for i, _, _ in stamps],
            "seconds": times,
            "cost": costs,
            "fraction": [c / final if final > 0 else None for c in costs],
        },
        "_evaluation": evaluation,
        "_policy": result.policy,
    }


# ------------------------------------------------------------------ DDPG side
def run_ddpg(task: Task, config: CompareConfig, out: Path, u_max: float, log: Callable[[str], Any],
             progress: Callable[[dict], Any] | None = None) -> dict:
    """Train DDPG (or reuse a finished training of the same settings) and its noise curve."""
    from d2c.baselines.ddpg import ActorPolicy, load_model, model_bytes, train_ddpg
    from d2c.evaluate import evaluate

    ddir = out / "ddpg"
    settings = {"task": task.name, "task_digest": rundir.task_fingerprint(task), "ddpg": asdict(config.ddpg)}
    old = _read_json(ddir / "summary.json")
    reusable = (
        old is not None and old.get("settings") == settings and (ddir / "model.zip").is_file()
        and _read_json(ddir / "log.json") is not None
    )
    model = env = None
    if reusable and not config.retrain_ddpg:
        summary = old
        training_log = _read_json(ddir / "log.json")
        log(f"DDPG: reusing the finished training in {ddir} ({summary['train_seconds']:.0f} s, "
            f"{summary['env_steps']} env steps, same settings); pass --retrain-ddpg to train again")
        reused = True
    else:
        if reusable:
            log(f"DDPG: retraining (--retrain-ddpg), replacing {ddir}")
        budget = " and ".join(
            b for b in (f"{config.ddpg.seconds:g} s" if config.ddpg.seconds is not None else "",
                        f"{config.ddpg.steps} env steps" if config.ddpg.steps is not None else "") if b
        )
        log(f"DDPG: training for {budget} (torch threads: {config.ddpg.threads}) ...")
        result = train_ddpg(task, config.ddpg, progress=progress)
        summary = {"settings": settings, **result.summary(), "versions": _versions()}
        training_log = {"episodes": result.episodes, "evaluations": result.evaluations}
        staging = fileio.make_staging_dir(ddir)
        try:
            fileio.write_bytes(staging / "model.zip", model_bytes(result.model))
            fileio.write_json(staging / "log.json", training_log)
            fileio.write_json(staging / "summary.json", summary)
            fileio.publish_dir(staging, ddir)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        model, env = result.model, result.env
        reused = False
        log(f"DDPG: {summary['train_seconds']:.1f} s, {summary['env_steps']} env steps ({summary['episodes']} episodes), "
            f"cost {summary['final_cost']:.6g}, terminal error {summary['terminal_error']:.4g} -> {ddir}")

    noise_settings = {"u_max": u_max, "levels": list(config.levels), "runs": config.noise_runs, "seed": config.seed,
                      "model_train_seconds": summary["train_seconds"]}
    noise = _read_json(ddir / "noise.json")
    if noise is None or noise.get("settings") != noise_settings or not reused:
        if model is None:
            model, env = load_model(ddir / "model.zip", task, threads=config.ddpg.threads)
        with task.system(config.threads) as system:
            evaluation = evaluate(system, ActorPolicy(model, env), task.cost, task.x0,
                                  np.asarray(config.levels, dtype=float), config.noise_runs, config.seed,
                                  u_max=u_max, loops=("closed_loop",))
        noise = {"settings": noise_settings, "evaluation": evaluation}
        fileio.write_json(ddir / "noise.json", noise)
    final = float(summary["final_cost"])
    eps = training_log["episodes"]
    converged = converged_cost([e["cost"] for e in eps])
    return {
        "train_seconds": summary["train_seconds"],
        "env_steps": summary["env_steps"],
        "episodes": summary["episodes"],
        "final_cost": final,
        "terminal_error": summary["terminal_error"],
        "best_greedy_cost": summary.get("best_greedy_cost"),
        "steps_per_second": summary.get("steps_per_second"),
        "reward_scale": summary.get("reward_scale"),
        "stop_reason": summary.get("stop_reason"),
        "converged_cost": converged,
        "reused": reused,
        "config": summary["settings"]["ddpg"],
        "run_dir": "ddpg",
        "training": {
            "seconds": [e["seconds"] for e in eps],
            "steps": [e["steps"] for e in eps],
            "cost": [e["cost"] for e in eps],
            "fraction": [e["cost"] / converged if converged and converged > 0 else None for e in eps],
        },
        "greedy": training_log["evaluations"],
        "_evaluation": noise["evaluation"],
    }


# ------------------------------------------------------------------- outputs
def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    return f"{v:.{digits}g}"


def table_markdown(task: Task, d2c: dict, ddpg: dict, noise: dict) -> str:
    """Table I of the paper for this task (plus terminal errors), as markdown."""
    name = PAPER_TABLE.get(task.name, {}).get("system", task.name)
    lines = [
        f"# D2C vs DDPG: {task.name}",
        "",
        f"{task.description}. D2C method: {d2c['method']}. DDPG: {ddpg['env_steps']} env steps "
        f"({ddpg['stop_reason']}).",
        "",
        "| system | steps per episode | time step (s) | D2C open loop (s) | D2C closed loop (s) | DDPG (s) "
        "| DDPG env steps | terminal error D2C | terminal error DDPG |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {name} (measured) | {task.horizon} | {task.control_dt:g} | {_fmt(d2c['open_loop_seconds'], 3)} "
        f"| {_fmt(d2c['closed_loop_seconds'], 3)} | {_fmt(ddpg['train_seconds'], 5)} | {ddpg['env_steps']} "
        f"| {_fmt(d2c['terminal_error'], 3)} | {_fmt(ddpg['terminal_error'], 3)} |",
    ]
    paper = PAPER_TABLE.get(task.name)
    if paper:
        lines.append(f"| {name} (paper, Table I) | {task.horizon} | {task.control_dt:g} | {_fmt(paper['open_loop'])} "
                     f"| {_fmt(paper['closed_loop'])} | {_fmt(paper['ddpg'])} | – | – | – |")
    greedy = [e for e in ddpg.get("greedy", []) if not e.get("diverged")]
    best = min(greedy, key=lambda e: e["cost"]) if greedy else None
    lines += [
        "",
        f"Costs: D2C {_fmt(d2c['final_cost'], 5)} after {d2c['iterations']} iterations; DDPG's final policy (no "
        f"exploration noise) {_fmt(ddpg['final_cost'], 5)}"
        + (f", its best noiseless evaluation during training {_fmt(best['cost'], 5)} (terminal error "
           f"{_fmt(best['terminal_error'], 3)}) at {best['seconds']:.0f} s" if best else "")
        + f". DDPG ran {_fmt(ddpg.get('steps_per_second'), 3)} env steps/s.",
    ]
    levels = noise["levels"]
    loops = [k for k in LOOPS if k in noise]
    picks = [i for i, eps in enumerate(levels) if any(abs(eps - p) < 1e-9 for p in (0.0, 0.1, 0.25, 0.5, 1.0))]
    if picks:
        lines += ["", f"Terminal error, mean ± std over {noise['runs']} runs, noise in % of u_max = {noise['u_max']:.4g}:",
                  "", "| noise | " + " | ".join(LOOPS[k] for k in loops) + " |", "|---" * (len(loops) + 1) + "|"]
        for i in picks:
            cells = []
            for key in loops:
                m, sd = noise[key]["mean"][i], noise[key]["std"][i]
                sd = 0.0 if sd is not None and sd <= 1e-12 * max(1.0, abs(m or 0.0)) else sd
                cells.append("diverged" if m is None else f"{m:.3g} ± {sd:.2g}")
            lines.append(f"| {100 * levels[i]:g} % | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def compare(config: CompareConfig, out: str | Path, log: Callable[[str], Any] = print,
            progress: Callable[[dict], Any] | None = None) -> dict:
    """Run the comparison and write DIR; returns the comparison.json record."""
    from d2c import taskfile, tasks
    from d2c.baselines.ddpg import require_baselines
    from d2c.plots import plot_noise, plot_training

    require_baselines()
    config.ddpg.check()
    if config.noise_runs < 1:
        raise ValueError(f"--noise-runs must be >= 1, got {config.noise_runs}")
    if not config.levels or any(not np.isfinite(v) or v < 0 for v in config.levels):
        raise ValueError("noise levels must be finite and >= 0")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if config.d2c_max_iterations is not None and config.d2c_max_iterations < 1:
        raise ValueError(f"--max-iterations must be >= 1, got {config.d2c_max_iterations}")
    task = taskfile.load(config.task) if taskfile.looks_like_path(config.task) else tasks.load(config.task)
    fileio.make_dirs(out)

    d2c = run_d2c(task, config, out, log)
    d2c_eval = d2c.pop("_evaluation")
    policy = d2c.pop("_policy")
    u_max = float(d2c_eval["u_max"])
    ddpg = run_ddpg(task, config, out, u_max, log, progress)
    ddpg_eval = ddpg.pop("_evaluation")
    del policy

    noise = {
        "definition": "u_t = clip(policy_t(x_t) + eps * u_max * w_t), w_t ~ N(0, I); u_max = max |ubar| of the D2C nominal",
        "metric": "terminal error (Cost.terminal_error), mean/std/median over runs that did not diverge",
        "levels": [e["noise"] for e in d2c_eval["levels"]],
        "runs": config.noise_runs,
        "seed": config.seed,
        "u_max": u_max,
        "d2c_closed_loop": _curve(d2c_eval, "closed_loop"),
        "d2c_open_loop": _curve(d2c_eval, "open_loop"),
        "ddpg": _curve(ddpg_eval, "closed_loop"),
    }
    if "replanning" in d2c_eval["levels"][0]:
        noise["d2c_replanning"] = _curve(d2c_eval, "replanning")
        noise["replanning_seconds_per_step"] = d2c_eval.get("replanning_seconds_per_step")
    record = {
        "task": task.name,
        "description": task.description,
        "horizon": task.horizon,
        "control_dt": task.control_dt,
        "d2c": d2c,
        "ddpg": ddpg,
        "noise": noise,
        "speedup": ddpg["train_seconds"] / d2c["train_seconds"] if d2c["train_seconds"] > 0 else None,
        "figures": {"training": "fig1_training.png", "noise": "fig2_noise.png"},
        "table": "table.md",
        "versions": _versions(),
    }
    lv = np.asarray(noise["levels"])
    curves = {
        LOOPS[k]: (lv, np.array([np.nan if v is None else v for v in noise[k]["mean"]]),
                   np.array([np.nan if v is None else v for v in noise[k]["std"]]))
        for k in LOOPS if k in noise
    }
    plot_noise(curves, out / "fig2_noise.png", title=f"{task.name}: terminal error vs process noise",
               runs=config.noise_runs)
    train_curves = {
        "D2C": (np.asarray(d2c["training"]["seconds"]), np.array([np.nan if f is None else f for f in d2c["training"]["fraction"]])),
        "DDPG": (np.asarray(ddpg["training"]["seconds"]), np.array([np.nan if f is None else f for f in ddpg["training"]["fraction"]])),
    }
    plot_training(train_curves, out / "fig1_training.png", title=f"{task.name}: episodic cost fraction during training",
                  ends={"D2C": d2c["train_seconds"], "DDPG": ddpg["train_seconds"]}, smooth=("DDPG",))
    fileio.write_text(out / "table.md", table_markdown(task, d2c, ddpg, noise))
    fileio.write_json(out / "comparison.json", record)
    return record
