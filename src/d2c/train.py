"""The D2C pipeline (the paper's Algorithm 1) and the run directory it writes.

1. open loop: optimise ubar for the noiseless system (``d2c.optimize``);
2. identification: fit A_t, B_t around the nominal (``d2c.identify``). The
   iLQR methods linearise around every nominal they visit; when they return the
   linearisation of the final nominal, it *is* this step's data (the paper's
   Sec. IV-B around the final nominal) and is reused instead of repeated;
3. closed loop: time-varying LQR gains K_t on (A_t, B_t) (``d2c.lqr``).

BLAS is limited to one thread for the whole pipeline: the numerics are many
small batched solves, and idle OpenBLAS threads spinning on the two cores the
rollout threads use would slow the rollouts down (oversubscription).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import fileio
from d2c.identify import collect_perturbations, identify_ltv
from d2c.lqr import tvlqr
from threadpoolctl import threadpool_limits

from d2c.optimize import OpenLoopResult, gd, ilqr
from d2c.policy import MODEL_FILE, POLICY_FILE, SUMMARY_FILE, TASK_FILE, Policy
from d2c.task import Task

METHODS = ("ilqr", "ilqr-model", "gd")
# Central-difference perturbation size of a separate final identification (see
# d2c.identify.collect_perturbations for the measurements behind it).
DEFAULT_ID_SIGMA = 1e-6


class TrainError(RuntimeError):
    """Training cannot go on; the message says why and what to change."""


@dataclass
class TrainConfig:
    """One training run; every field is a ``d2c train`` option of the same name.

    task: built-in task name or path to a task file.
    method: open-loop optimiser: ``ilqr`` (model-free iLQR, default),
        ``ilqr-model`` (iLQR on MuJoCo's derivatives), ``gd`` (the paper's).
    seed: seed of every random number the run draws.
    threads: rollout threads (default: all cores).
    max_iterations: open-loop iteration cap (default: the method's own).
    learning_rate: gd's Adam step as a fraction of the control half-range
        (default 0.03); ignored by the iLQR methods.
    id_samples: perturbations per time step for the final identification
        (default nx + nu).
    id_sigma: perturbation size for the identification (states, and controls
        as a fraction of the half-range); default: the method's own (iLQR:
        forward differences at 1e-7, a separate final identification: central
        differences at 1e-6).
    """

    task: str
    method: str = "ilqr"
    seed: int = 0
    threads: int | None = None
    max_iterations: int | None = None
    id_samples: int | None = None
    id_sigma: float | None = None
    learning_rate: float | None = None


@dataclass
class TrainResult:
    policy: Policy
    open_loop: OpenLoopResult
    summary: dict[str, Any] = field(default_factory=dict)


def initial_controls(task: Task, rng: np.random.Generator) -> np.ndarray:
    """Zero controls, or Gaussian ones of ``init_noise`` times the half-range (clipped)."""
    mid = 0.5 * (task.control_high + task.control_low)
    half = 0.5 * (task.control_high - task.control_low)
    u = np.broadcast_to(mid, (task.horizon, task.nu)).copy()
    if task.init_noise > 0:
        u += task.init_noise * half * rng.standard_normal((task.horizon, task.nu))
    return task.clip(u)


def identify_around(task: Task, system, full: np.ndarray, u: np.ndarray, rng: np.random.Generator,
                    samples: int | None, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """A_t, B_t around a nominal (full states (T+1, nstate), controls (T, nu))."""
    half = 0.5 * (task.control_high - task.control_low)
    dX, dU, dXn = collect_perturbations(
        system, full, u, rng=rng, samples=samples, sigma_x=sigma, sigma_u=sigma * half,
        control_low=task.control_low, control_high=task.control_high,
    )
    return identify_ltv(dX, dU, dXn)


def train(
    task: Task,
    config: TrainConfig,
    callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> TrainResult:
    """Run D2C on ``task``: open loop, identification, LQR. Deterministic given config.seed.

    ``checkpoint`` and ``resume`` are handed to the open-loop optimiser (see the
    contract in :mod:`d2c.optimize`); the stages after it draw from their own
    seeded streams, so a resumed run ends with the same policy bit for bit.
    """
    if config.method not in METHODS:
        raise TrainError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
    rng = np.random.default_rng(config.seed)
    # Separate streams, so changing one stage's sample count leaves the others alone.
    rng_init, rng_open, rng_id = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(3))
    with task.system(config.threads) as system, threadpool_limits(limits=1, user_api="blas"):
        u0 = initial_controls(task, rng_init)
        t0 = time.perf_counter()
        if config.method == "gd":
            opts = gd.GDOptions()
            if config.max_iterations is not None:
                opts.max_iterations = config.max_iterations
            if config.learning_rate is not None:
                opts.learning_rate = config.learning_rate
            result = gd.optimize(task, system, u0, opts, rng_open, callback, checkpoint=checkpoint, resume=resume)
        else:
            opts = ilqr.ILQROptions(derivatives="model" if config.method == "ilqr-model" else "rollouts")
            if config.max_iterations is not None:
                opts.max_iterations = config.max_iterations
            if config.id_samples is not None:
                opts.id_samples = config.id_samples
            if config.id_sigma is not None:
                opts.id_sigma = config.id_sigma
            result = ilqr.optimize(task, system, u0, opts, rng_open, callback, checkpoint=checkpoint, resume=resume)
        t1 = time.perf_counter()
        if result.A is not None and result.B is not None:
            # The optimiser's linearisation of the final nominal: no second identification.
            A, B = result.A, result.B
            id_rollouts = id_steps = 0
        else:
            sigma = config.id_sigma if config.id_sigma is not None else DEFAULT_ID_SIGMA
            A, B = identify_around(task, system, result.full, result.u, rng_id, config.id_samples, sigma)
            samples = config.id_samples or task.nx + task.nu
            id_rollouts = 2 * samples * task.horizon
            id_steps = id_rollouts * task.substeps
        K, _ = tvlqr(A, B, task.feedback.Q, task.feedback.R, task.feedback.QT)
        t2 = time.perf_counter()
    policy = Policy(
        u_nominal=result.u, x_nominal=result.x, K=K, A=A, B=B,
        control_low=task.control_low, control_high=task.control_high, substeps=task.substeps, model=task.model,
    )
    terminal_error = float(task.cost.terminal_error(result.x[-1], result.sensordata[-1]))
    summary = {
        "task": task.name,
        "method": config.method,
        "seed": config.seed,
        "open_loop_seconds": t1 - t0,
        "closed_loop_seconds": t2 - t1,
        "iterations": result.iterations,
        "converged": result.converged,
        "stop_reason": result.message,
        "rollouts": result.rollouts + id_rollouts,
        "open_loop_rollouts": result.rollouts,
        "diverged_rollouts": result.diverged_rollouts,
        "identification_rollouts": id_rollouts,
        "physics_steps": result.physics_steps + id_steps,
        "identification_reused": id_rollouts == 0,
        "initial_cost": result.history[0],
        "final_cost": result.cost,
        "terminal_error": terminal_error,
        "cost_history": result.history,
        "threads": system.nthread,
        "mujoco_version": mujoco.__version__,
        "config": asdict(config),
    }
    return TrainResult(policy=policy, open_loop=result, summary=summary)


def write_run(out: str | Path, task: Task, result: TrainResult, seed: int) -> Path:
    """Write a complete run directory atomically: it appears whole or not at all."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = fileio.make_staging_dir(out)
    try:
        fileio.write_npz(staging / POLICY_FILE, result.policy.arrays())
        fileio.write_text(staging / MODEL_FILE, task.xml)
        fileio.write_json(staging / TASK_FILE, task.to_json(seed))
        fileio.write_json(staging / SUMMARY_FILE, result.summary)
        # The new folder replaces the old one whole: the training checkpoint and
        # any files of a run being overwritten (e.g. a stale evaluation.json) go
        # with it, in the same rename that publishes the finished run.
        fileio.publish_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out
