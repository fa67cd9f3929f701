"""D2C against RL (DDPG, TD3, SAC) on one task: the paper's Section V on your machine (``d2c compare``).

Writes to the output directory DIR:

- ``d2c/``: the D2C run directory (``d2c train``'s format, plus ``evaluation.json``
  and ``cost.png``). A rerun reuses it, with the time and training curve measured
  when it was trained, if the task, D2C's settings and MuJoCo are the same
  (``--retrain-d2c`` trains it again): continuing RL runs on a busy machine must
  not re-time D2C there;
- ``rl/<algo>-<preset>-s<seed>/``: one folder per RL run (:mod:`d2c.baselines.rl`:
  checkpoint, settings, ``noise.json``). Runs are budgeted in env steps; a rerun
  with the same settings reuses finished runs and continues shorter ones to a
  larger budget (:mod:`d2c.compare_rl`);
- ``comparison.json``: D2C's training time, physics steps, cost, terminal error,
  training curve and noise curves; ``"rl"``: per algorithm its preset and runs
  (env steps, physics steps, seconds, final cost and terminal error, the greedy
  learning curve, when it first reached D2C's noiseless terminal error, its noise
  curve);
- ``fig1_training.png``: noiseless cost vs training time, every method (the paper's Fig. 1);
- ``fig2_noise.png``: terminal error vs noise level, every method (the paper's Fig. 2);
- ``table.md``: the paper's Table I for this task, every RL run, the time and
  simulator-step ratios to the best RL algorithm, terminal errors at a few noise levels.

Definitions. *Noise*: at level eps every control gets eps * u_max * w, w ~ N(0, I),
before clipping, with u_max = max |ubar| of the D2C nominal for every curve and the
same draws (:func:`d2c.evaluate.evaluate`). *Terminal error*: the task's terminal
error (``Cost.terminal_error``). An RL policy's cost and terminal error are those of
its greedy (noiseless, deterministic) episode.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import fileio, rundir
from d2c.baselines.presets import RLConfig, rl_config
from d2c.task import Task

# The D2C run directory inside a comparison directory ('d2c render DIR' looks there too).
D2C_RUN = "d2c"


@dataclass
class CompareConfig:
    """One comparison; see the module docstring.

    task: a built-in task name or the path of a TOML task file.
    algos / preset / rl_steps / rl_seconds / rl_seeds / rl_settings: the RL runs: every algorithm
        with seeds 0 .. rl_seeds-1, the preset's settings with rl_settings on top, rl_steps env
        steps each (rl_steps_for: another budget for some algorithms, e.g. {"sac": 100_000}, to
        continue only the runs whose curves still improve; rl_seconds: optional wall cap per run).
    rl_jobs: RL runs trained at once (worker processes, one torch thread each; default one per core).
    seed: seed of D2C's training and of the noise draws.
    d2c_max_iterations: D2C's open-loop iteration cap (default: the method's own).
    threads: rollout threads for D2C and its noise evaluation.
    """

    task: str
    algos: list[str] = field(default_factory=lambda: ["ddpg", "td3", "sac"])
    preset: str = "tuned"
    rl_steps: int = 50_000
    rl_steps_for: dict[str, int] = field(default_factory=dict)
    rl_seconds: float | None = None
    rl_seeds: int = 1
    rl_settings: dict[str, Any] = field(default_factory=dict)
    rl_jobs: int | None = None
    retrain_rl: bool = False
    retrain_d2c: bool = False
    levels: list[float] = field(default_factory=lambda: [round(0.05 * i, 12) for i in range(21)])
    noise_runs: int = 100
    seed: int = 0
    threads: int | None = None
    d2c_max_iterations: int | None = None
    replan: Any = None  # d2c.replan.ReplanOptions: add D2C's replanning curve

    def rl_configs(self) -> list[RLConfig]:
        """One checked RLConfig per (algorithm, seed)."""
        if self.rl_seeds < 1:
            raise ValueError(f"--rl-seeds must be >= 1, got {self.rl_seeds}")
        if self.rl_jobs is not None and self.rl_jobs < 1:
            raise ValueError(f"--rl-jobs must be >= 1, got {self.rl_jobs}")
        for algo in self.rl_steps_for:
            if algo not in self.algos:
                raise ValueError(f"--rl-steps-for {algo}: {algo!r} is not among --algos ({', '.join(self.algos)})")
        return [rl_config(a, self.preset, **{**self.rl_settings, "steps": self.rl_steps_for.get(a, self.rl_steps),
                                             "seconds": self.rl_seconds, "seed": s})
                for a in self.algos for s in range(self.rl_seeds)]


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


# ------------------------------------------------------------------- D2C side
def _previous_d2c(task: Task, train_config: Any, out: Path) -> tuple[Any, dict] | None:
    """(policy, record) of DIR's earlier D2C run if it was trained on this very task with these settings
    and this MuJoCo (its comparison.json record holds the time and curve measured then), else None."""
    previous = fileio.read_json_or_none(out / "comparison.json")
    run = out / D2C_RUN
    if not isinstance(previous, dict) or not isinstance(previous.get("d2c"), dict) or not rundir.is_finished(run):
        return None
    try:
        policy, saved, summary = rundir.load(run)
    except (OSError, ValueError):
        return None
    record = previous["d2c"]
    same = (rundir.task_fingerprint(saved) == rundir.task_fingerprint(task)
            and summary.get("config") == dataclasses.asdict(train_config)
            and summary.get("mujoco_version") == mujoco.__version__
            and record.get("final_cost") == summary.get("final_cost"))
    return (policy, dict(record)) if same else None


def run_d2c(task: Task, config: CompareConfig, out: Path, log: Callable[[str], Any]) -> dict:
    """Train D2C (default method; or reuse DIR's earlier run, see the module docstring), write DIR/d2c,
    evaluate its noise curves."""
    from d2c.evaluate import evaluate
    from d2c.train import TrainConfig

    train_config = TrainConfig(task=config.task, seed=config.seed, threads=config.threads,
                               max_iterations=config.d2c_max_iterations)
    previous = None if config.retrain_d2c else _previous_d2c(task, train_config, out)
    if previous is not None:
        policy, record = previous
        log(f"D2C ({record['method']}): reusing {out / D2C_RUN} (trained in {record['open_loop_seconds']:.3g} s, "
            f"cost {record['final_cost']:.6g}; --retrain-d2c trains it again)")
    else:
        policy, record = _train_d2c(task, train_config, out, log)
    levels = np.asarray(config.levels, dtype=float)
    t0, quarters = time.perf_counter(), [0]

    def progress(done: int, total: int) -> None:  # the replanning takes minutes: say how far it is
        while quarters[0] < 4 and 4 * done >= (quarters[0] + 1) * total:
            quarters[0] += 1
            log(f"D2C: replanning {25 * quarters[0]} % of the control steps done ({time.perf_counter() - t0:.0f} s)")

    log(f"D2C: noise evaluation, {len(levels)} levels x {config.noise_runs} runs"
        + ("" if config.replan is None else f", replanning ({config.replan.mode})"))
    with task.system(config.threads) as system:
        evaluation = evaluate(system, policy, task.cost, task.x0, levels, config.noise_runs, config.seed,
                              replan=None if config.replan is None else (task, config.replan), progress=progress)
    log(f"D2C: noise evaluation done in {time.perf_counter() - t0:.3g} s")
    fileio.write_json(rundir.evaluation_path(out / D2C_RUN), evaluation)
    return {**record, "_evaluation": evaluation, "_policy": policy}


def _train_d2c(task: Task, train_config: Any, out: Path, log: Callable[[str], Any]) -> tuple[Any, dict]:
    """Train D2C into DIR/d2c; (policy, the comparison record of the training)."""
    from d2c.plots import plot_cost_history
    from d2c.train import train

    load_start = os.getloadavg()[0]
    stamps: list[tuple[int, float, float]] = []
    errors: list[float | None] = []
    t_start = time.perf_counter()

    def callback(it, cost, info):
        stamps.append((int(it), time.perf_counter() - t_start, float(cost)))
        e = info.get("terminal_error") if isinstance(info, dict) else None
        errors.append(float(e) if e is not None else None)

    result = train(task, train_config, callback=callback)
    s = result.summary
    run_dir = rundir.write(out / D2C_RUN, task, result.policy, s, train_config.seed)
    plot_cost_history(s["cost_history"], rundir.cost_plot_path(run_dir),
                      title=f"{task.name}: D2C open-loop cost ({s['method']})")
    log(f"D2C ({s['method']}): open loop {s['open_loop_seconds']:.3g} s ({s['iterations']} it), "
        f"closed loop {s['closed_loop_seconds']:.3g} s, cost {s['final_cost']:.6g}, "
        f"terminal error {s['terminal_error']:.4g} -> {run_dir}")
    final = float(s["final_cost"])
    times = [t for _, t, _ in stamps]
    costs = [c for _, _, c in stamps]
    return result.policy, {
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
        "load_average": {"start": load_start, "end": os.getloadavg()[0]},
        "training": {
            "iteration": [i for i, _, _ in stamps],
            "terminal_error": errors,
            "seconds": times,
            "cost": costs,
            "fraction": [c / final if final > 0 else None for c in costs],
        },
    }


# ------------------------------------------------------------------ the comparison
def _check(config: CompareConfig, out: Path) -> list[RLConfig]:
    if config.noise_runs < 1:
        raise ValueError(f"--noise-runs must be >= 1, got {config.noise_runs}")
    if not config.levels or any(not np.isfinite(v) or v < 0 for v in config.levels):
        raise ValueError("noise levels must be finite and >= 0")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if config.d2c_max_iterations is not None and config.d2c_max_iterations < 1:
        raise ValueError(f"--max-iterations must be >= 1, got {config.d2c_max_iterations}")
    return config.rl_configs()


def compare(config: CompareConfig, out: str | Path, log: Callable[[str], Any] = print) -> dict:
    """Run the comparison and write DIR; returns the comparison.json record."""
    from d2c import compare_report, compare_rl, taskfile
    from d2c.baselines.common import require_baselines

    require_baselines()
    out = Path(out)
    rl_configs = _check(config, out)
    task = taskfile.load_task(config.task)
    fileio.make_dirs(out)

    d2c = run_d2c(task, config, out, log)
    d2c_eval = d2c.pop("_evaluation")
    d2c.pop("_policy")
    u_max = float(d2c_eval["u_max"])
    noise_settings = compare_rl.NoiseSettings(u_max=u_max, levels=[float(v) for v in config.levels],
                                              runs=config.noise_runs, seed=config.seed)
    records = compare_rl.run_all(config.task, rl_configs, out, noise_settings, jobs=config.rl_jobs,
                                 retrain=config.retrain_rl, log=log)
    rl = compare_rl.summarize(rl_configs, records, float(d2c["terminal_error"]))

    noise = {
        "definition": "u_t = clip(policy_t(x_t) + eps * u_max * w_t), w_t ~ N(0, I); u_max = max |ubar| of the D2C nominal",
        "metric": "terminal error (Cost.terminal_error), mean/std/median over runs that did not diverge",
        "levels": [e["noise"] for e in d2c_eval["levels"]],
        "runs": config.noise_runs,
        "seed": config.seed,
        "u_max": u_max,
        "d2c_closed_loop": _curve(d2c_eval, "closed_loop"),
        "d2c_open_loop": _curve(d2c_eval, "open_loop"),
    }
    if "replanning" in d2c_eval["levels"][0]:
        noise["d2c_replanning"] = _curve(d2c_eval, "replanning")
        noise["replanning_seconds_per_step"] = d2c_eval.get("replanning_seconds_per_step")
    best = compare_rl.best_algo(rl)
    record = {
        "task": task.name,
        "description": task.description,
        "horizon": task.horizon,
        "control_dt": task.control_dt,
        "substeps": task.substeps,
        "seed": config.seed,
        "d2c": d2c,
        "rl": rl,
        "best_rl": best,
        "noise": noise,
        "speedup": rl[best]["mean_train_seconds"] / d2c["train_seconds"] if best and d2c["train_seconds"] > 0 else None,
        "figures": {"training": "fig1_training.png", "noise": "fig2_noise.png"},
        "table": "table.md",
        "versions": _versions(),
    }
    compare_report.figures(task, record, out)
    fileio.write_text(out / "table.md", compare_report.table_markdown(task, record))
    fileio.write_json(out / "comparison.json", record)
    return record
