"""The RL side of ``d2c compare``: every (algorithm, seed) run trained, continued or reused, with its noise curve.

Runs live in ``DIR/rl/<algo>-<preset>-s<seed>/`` (:mod:`d2c.baselines.rl`), so a rerun with
the same settings reuses finished runs and continues shorter ones to the new budget. The runs
are spread over worker processes (one torch thread each; ``jobs``, default one per core).
Each worker also measures its run's noise curve (same draws as D2C's, u_max of the D2C
nominal), kept in the run's ``noise.json`` and recomputed only when the run or the noise
settings changed.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import queue as queue_module
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from d2c import fileio
from d2c.baselines.presets import RLConfig

RL_DIR = "rl"


@dataclass
class NoiseSettings:
    """What a noise curve depends on besides the policy."""

    u_max: float
    levels: list[float]
    runs: int
    seed: int


def run_name(config: RLConfig) -> str:
    return f"{config.algo}-{config.preset}-s{config.seed}"


_QUEUE = None  # in a worker process: where its log lines go (the parent prints them)


def _log(message: str) -> None:
    if _QUEUE is not None:
        _QUEUE.put(message)
    else:
        sys.stderr.write(message + "\n")
        sys.stderr.flush()


def _init_worker(queue) -> None:
    global _QUEUE
    _QUEUE = queue
    # Ctrl-C reaches the whole process group. The parent turns it into the one-line message and
    # terminates the pool; a worker raising KeyboardInterrupt itself (e.g. while idle between two
    # jobs) would print multiprocessing's traceback. A checkpoint is published whole or not at all.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _noise_curve(task, run, noise: NoiseSettings) -> list[dict]:
    """Terminal error per noise level of the run's greedy actor (cached in noise.json)."""
    from d2c.baselines.common import ActorPolicy
    from d2c.baselines.rl import load_agent
    from d2c.evaluate import evaluate

    path = run.run_dir / "noise.json"
    settings = {**noise.__dict__, "env_steps": run.env_steps, "train_seconds": run.train_seconds}
    saved = fileio.read_json_or_none(path)
    if isinstance(saved, dict) and saved.get("settings") == settings and "levels" in saved:
        return saved["levels"]
    model, env = load_agent(run.run_dir, task)
    with task.system(1) as system:
        evaluation = evaluate(system, ActorPolicy(model, env), task.cost, task.x0, np.asarray(noise.levels, dtype=float),
                              noise.runs, noise.seed, u_max=noise.u_max, loops=("closed_loop",))
    levels = [{"noise": e["noise"], **e["closed_loop"]} for e in evaluation["levels"]]
    fileio.write_json(path, {"settings": settings, "levels": levels})
    return levels


def run_job(task_source: str, config: RLConfig, run_dir: str, noise: NoiseSettings | None,
            log: Callable[[str], Any] = _log) -> dict:
    """Train (or continue, or reuse) one run and measure its noise curve; returns its record."""
    from d2c import taskfile
    from d2c.baselines.rl import train_rl

    task = taskfile.load_task(task_source)
    run = train_rl(task, config, run_dir, log=log)
    record = {
        "seed": config.seed,
        "run_dir": str(Path(RL_DIR) / Path(run_dir).name),
        "env_steps": run.env_steps,
        "physics_steps": run.env_steps * int(task.substeps),
        "train_seconds": run.train_seconds,
        "cpu_seconds": run.cpu_seconds,
        "final_cost": run.final["cost"],
        "terminal_error": run.final["terminal_error"],
        "diverged": bool(run.final["diverged"]),
        "episodes": len(run.episodes),
        "reward_scale": run.reward_scale,
        "stop_reason": run.stop_reason,
        "trained_now": run.env_steps - run.started_at,
        "curve": run.curve,
    }
    if noise is not None:
        record["noise"] = _noise_curve(task, run, noise)
    return record


def _job_star(args: tuple) -> dict:
    return run_job(*args)


def run_all(task_source: str, configs: list[RLConfig], out: Path, noise: NoiseSettings | None,
            jobs: int | None = None, retrain: bool = False, log: Callable[[str], Any] = _log) -> list[dict]:
    """All runs, in parallel over ``jobs`` worker processes (default: one per core, at most one per run)."""
    base = Path(out) / RL_DIR
    fileio.make_dirs(base)
    work = []
    for config in configs:
        run_dir = base / run_name(config)
        if retrain and run_dir.exists():
            import shutil

            log(f"{config.algo} seed {config.seed}: --retrain-rl, discarding {run_dir}")
            shutil.rmtree(run_dir)
        work.append((task_source, config, str(run_dir), noise))
    jobs = min(len(work), jobs or os.cpu_count() or 1)
    try:
        return _run_work(work, jobs, log)
    except KeyboardInterrupt:
        from d2c.train import Interrupted

        raise Interrupted("interrupted; finished RL runs are kept, the others go on from their last checkpoint "
                          f"(every {configs[0].chunk_steps} env steps) when you run the same command again") from None


def _run_work(work: list[tuple], jobs: int, log: Callable[[str], Any]) -> list[dict]:
    if jobs <= 1:
        return [run_job(*w, log=log) for w in work]
    # spawn: a fresh interpreter per worker (no forked torch or MuJoCo state); one torch thread each.
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    with ctx.Pool(processes=jobs, maxtasksperchild=1, initializer=_init_worker, initargs=(queue,)) as pool:
        result = pool.map_async(_job_star, work, chunksize=1)
        while True:
            try:
                log(queue.get(timeout=0.2))
            except queue_module.Empty:
                if result.ready():
                    break
        while not queue.empty():
            log(queue.get())
        return result.get()


def first_reaching(curve: list[dict], threshold: float) -> dict | None:
    """The first greedy evaluation with terminal error <= threshold: {env_steps, seconds}, or None."""
    for point in curve:
        if not point.get("diverged") and point["terminal_error"] <= threshold:
            return {"env_steps": point["env_steps"], "seconds": point["seconds"]}
    return None


def summarize(configs: list[RLConfig], records: list[dict], d2c_terminal_error: float) -> dict:
    """comparison.json's "rl": {ALGO: {"preset", "runs": [...], aggregates}}."""
    out: dict[str, dict] = {}
    for config, rec in zip(configs, records):
        rec = dict(rec)
        rec["first_solved"] = first_reaching(rec["curve"], d2c_terminal_error)
        rec["first_below_0.1"] = first_reaching(rec["curve"], 0.1)
        entry = out.setdefault(config.algo, {"preset": config.preset, "config": config.training_settings(),
                                             "runs": []})
        entry["runs"].append(rec)
    for entry in out.values():
        errs = [r["terminal_error"] for r in entry["runs"]]
        entry["median_terminal_error"] = float(np.median(errs))
        entry["best_terminal_error"] = float(np.min(errs))
        entry["mean_train_seconds"] = float(np.mean([r["train_seconds"] for r in entry["runs"]]))
        entry["mean_env_steps"] = float(np.mean([r["env_steps"] for r in entry["runs"]]))
    return out


def best_algo(rl: dict) -> str | None:
    """The algorithm with the lowest median final terminal error over its seeds."""
    return min(rl, key=lambda a: rl[a]["median_terminal_error"]) if rl else None
