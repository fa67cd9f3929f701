"""The D2C pipeline (the paper's Algorithm 1), and training into a run directory.

1. open loop: optimise ubar for the noiseless system (``d2c.optimize``);
2. identification: fit A_t, B_t around the nominal (``d2c.identify``). The
   iLQR methods linearise around every nominal they visit; when they return the
   linearisation of the final nominal, it *is* this step's data (the paper's
   Sec. IV-B around the final nominal) and is reused instead of repeated;
3. closed loop: time-varying LQR gains K_t on (A_t, B_t) (``d2c.lqr``).

:func:`train` runs the three steps in memory. :func:`train_to_dir` is ``d2c
train --out DIR``: it checks DIR (:func:`d2c.rundir.check_out`), resumes from
its checkpoint if asked (refusing one of another task or other options),
checkpoints while the optimiser runs (:class:`d2c.checkpoint.Checkpointer`),
stops cleanly when asked to (``stop``, e.g. the CLI's Ctrl-C flag), and
publishes the finished run directory (:func:`d2c.rundir.write`), which drops
the checkpoint. It holds DIR's lock (:mod:`d2c.runlock`) throughout, refuses
first a run the memory cannot hold (:mod:`d2c.resources`), and on a refused
write (full disk, read-only) keeps the checkpoint and says how to resume. A
resume may change ``--max-iterations`` (to no less than the checkpoint's
iteration): the cap only says when to stop, so the run is the one with the new cap.

BLAS is limited to one thread for the whole pipeline: the numerics are many
small batched solves, and idle OpenBLAS threads spinning on the two cores the
rollout threads use would slow the rollouts down (oversubscription).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import _jit, checkpoint, fileio, resources, rundir, runlock, starts
from d2c import feedback_rollout  # noqa: F401 (registers the closed-loop kernel with d2c._jit before the first run)
from d2c.mjwarnings import MujocoWarnings
from d2c.identify import STRUCTURE_KINDS, collect_perturbations, identify_ltv
from d2c.lqr import tvlqr
from threadpoolctl import threadpool_limits

from d2c import optimize
from d2c.optimize import OpenLoopResult, Problem, gd, ilqr
from d2c.policy import Policy
from d2c.task import Task

METHODS = ("ilqr", "ilqr-model", "gd")
# Central-difference perturbation size of a separate final identification (see
# d2c.identify.collect_perturbations for the measurements behind it).
DEFAULT_ID_SIGMA = 1e-6


class TrainError(RuntimeError):
    """Training cannot go on; the message says why and what to change."""


class Interrupted(TrainError):
    """Training stopped on request (``stop``, Ctrl-C) after writing a checkpoint."""


@dataclass
class TrainConfig:
    """One training run; every field is a ``d2c train`` option of the same name.

    task: built-in task name or path to a task file.
    method: open-loop optimiser: ``ilqr`` (model-free iLQR, default),
        ``ilqr-model`` (iLQR on MuJoCo's derivatives), ``gd`` (the paper's).
    seed: seed of every random number the run draws.
    threads: rollout threads (default: all cores).
    max_iterations: open-loop iteration cap (default: the method's own); a race's
        stages get one each.
    learning_rate: gd's Adam step as a fraction of the control half-range
        (default 0.03); ignored by the iLQR methods.
    id_samples: perturbations per time step for the final identification
        (default nx + nu).
    id_sigma: perturbation size for the identification (states, and controls
        as a fraction of the half-range); default: the method's own (iLQR:
        forward differences at 1e-7, a separate final identification: central
        differences at 1e-6).
    starts: initial control sequences raced side by side (default: the rule
        of :func:`d2c.starts.default_starts`); 1 is the plain single start.
    warm_start: ``auto``, ``none``, ``unwrap``, ``cem`` or ``grow`` (see :mod:`d2c.starts`).
    momentum: iLQR only: the multiple of the two-iteration displacement rolled out as one more
        line-search candidate during a creep (``ILQROptions.momentum``; not in the warm stages:
        grow's shorter horizons, the race's unwrapped stage); default: ILQROptions' (2), 0 turns
        it off (docs/design-ilqr.md, "Momentum along the zigzag").
    """

    task: str
    method: str = "ilqr"
    seed: int = 0
    threads: int | None = None
    max_iterations: int | None = None
    id_samples: int | None = None
    id_sigma: float | None = None
    learning_rate: float | None = None
    starts: int | None = None
    warm_start: str = "auto"
    momentum: float | None = None

    def check(self) -> None:
        """TrainError naming the option, for values no run can use (the CLI checks the rest)."""
        if self.seed < 0:
            raise TrainError(f"--seed must be >= 0, got {self.seed}")
        if self.id_samples is not None and self.id_samples < 1:
            raise TrainError(f"--id-samples must be >= 1 (nx + nu or more identify A_t, B_t), got {self.id_samples}")
        if self.starts is not None and (isinstance(self.starts, bool) or not isinstance(self.starts, int)
                                        or self.starts < 1):
            raise TrainError(f"--starts must be a whole number >= 1, got {self.starts!r}")
        if self.warm_start not in starts.WARM_STARTS:
            raise TrainError(f"--warm-start must be one of {', '.join(starts.WARM_STARTS)}, got {self.warm_start!r}")
        if self.id_sigma is not None and not 0 < self.id_sigma <= 1:
            raise TrainError(f"--id-sigma must be in (0, 1] (e.g. 1e-6), got {self.id_sigma}")
        if self.momentum is not None:
            if not 0 <= self.momentum <= 100:
                raise TrainError(f"--momentum must be in [0, 100] (e.g. 2; 0 turns it off), got {self.momentum}")
            if self.method == "gd":
                raise TrainError("--momentum is an iLQR option; drop it or use --method ilqr / ilqr-model")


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


def method_options(config: TrainConfig) -> tuple[ModuleType, Any]:
    """The optimiser module and its options for ``config.method`` and the options given."""
    if config.method not in METHODS:
        raise TrainError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
    if config.method == "gd":
        opts: Any = gd.GDOptions()
        if config.learning_rate is not None:
            opts.learning_rate = config.learning_rate
    else:
        opts = ilqr.ILQROptions(derivatives="model" if config.method == "ilqr-model" else "rollouts")
        if config.id_samples is not None:
            opts.id_samples = config.id_samples
        if config.id_sigma is not None:
            opts.id_sigma = config.id_sigma
        if config.momentum is not None:
            opts.momentum = (float(config.momentum),) if config.momentum > 0 else ()
    if config.max_iterations is not None:
        opts.max_iterations = config.max_iterations
    return (gd if config.method == "gd" else ilqr), opts


def feedback_design(task: Task, system, result: OpenLoopResult, config: TrainConfig,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Steps 2 and 3 around the final nominal: (K, A, B, identification rollouts)."""
    if result.A is not None and result.B is not None:
        # The optimiser's linearisation of the final nominal: no second identification.
        A, B, id_rollouts = result.A, result.B, 0
    else:
        sigma = config.id_sigma if config.id_sigma is not None else DEFAULT_ID_SIGMA
        A, B = identify_around(task, system, result.full, result.u, rng, config.id_samples, sigma)
        id_rollouts = 2 * (config.id_samples or task.nx + task.nu) * task.horizon
    K, _ = tvlqr(A, B, task.feedback.Q, task.feedback.R, task.feedback.QT)
    return K, A, B, id_rollouts


def check_memory(task: Task, config: TrainConfig) -> None:
    """Refuse (ResourceError) a training that would need more memory than is available."""
    resources.require_training(task, config.method, method_options(config)[1], config.threads)


def streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """The random streams of a training with ``seed``: initial controls, open loop, identification.
    Separate streams, so changing one stage's sample count leaves the others alone."""
    return tuple(np.random.default_rng(s) for s in np.random.default_rng(seed).bit_generator.seed_seq.spawn(3))


def train(
    task: Task,
    config: TrainConfig,
    callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> TrainResult:
    """Run D2C on ``task``: open loop, identification, LQR. Deterministic given config.seed.

    ``checkpoint`` and ``resume`` are handed to the open-loop optimiser (see
    :func:`d2c.optimize.solve`); the stages after it draw from their own seeded
    streams, so a resumed run ends with the same policy bit for bit.

    Raises:
        ResourceError: the run would not fit in the available memory (checked first).
    """
    config.check()
    method, opts = method_options(config)
    n, warm = _starts_and_warm(task, config)
    check_memory(task, config)
    rng_init, rng_open, rng_id = streams(config.seed)
    # A kernel load or compile is not training time; and before the BLAS limit, which holds only for the
    # libraries loaded when it is set (numba's load brings one more).
    _jit.prepare(_jit.problem_size(task.horizon, task.nx, task.nu))
    # MuJoCo prints a warning for every rejected candidate that went unstable (hundreds in a run); counted
    # into the summary instead, for library callers as for the CLI.
    with MujocoWarnings() as warnings, task.system(config.threads) as system, \
            threadpool_limits(limits=1, user_api="blas"):
        u0 = initial_controls(task, rng_init)
        problem = Problem.from_task(task, system)
        t0 = time.perf_counter()
        result, race, n, warm, plateau = _open_loop(method, problem, task, opts, config, n, warm, u0, rng_open,
                                                    callback, checkpoint, resume)
        t1 = time.perf_counter()
        K, A, B, id_rollouts = feedback_design(task, system, result, config, rng_id)
        t2 = time.perf_counter()
        threads = system.nthread
    policy = Policy(
        u_nominal=result.u, x_nominal=result.x, K=K, A=A, B=B,
        control_low=task.control_low, control_high=task.control_high, substeps=task.substeps, model=task.model,
    )
    structured = getattr(opts, "id_structure", False) and opts.derivatives == "rollouts"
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
        "physics_steps": result.physics_steps + id_rollouts * task.substeps,
        "identification_reused": id_rollouts == 0,
        "initial_cost": _initial_cost(result, race),
        "final_cost": result.cost,
        "terminal_error": float(task.cost.terminal_error(result.x[-1], result.sensordata[-1])),
        "cost_history": result.history,
        "threads": threads,
        "mujoco_version": mujoco.__version__,
        "config": asdict(config),
        "starts": n,
        "warm_start": warm,
        # the multiples the final stage used (config.momentum None is the library default, which can change)
        "momentum": list(opts.momentum) if config.method != "gd" else None,
        # state coordinates the model-free identification did not perturb (their columns of A_t are known),
        # and those whose columns the base's rotation symmetry gives (a planar base's hinge, a free base's turns)
        "ignorable_coordinates": list(system.ignorable_coordinates) if structured else [],
        "rotation_coordinates": (list(system.rotation_symmetry.coordinates)
                                 if structured and system.rotation_symmetry is not None else []),
        "plateau_fallback": plateau is not None,
        "plateau_cost": None if plateau is None else plateau["cost"],
        "race": race,
        "mujoco_warnings": warnings.count,
        "first_mujoco_warning": warnings.first,
    }
    return TrainResult(policy=policy, open_loop=result, summary=summary)


def _initial_cost(result: OpenLoopResult, race: dict | None) -> float:
    """The cost of the winner's initial controls: the task's own or drawn ones, before any warm stage that
    changed them (grow's prefixes start from start 0's; cem's samples are their own starts)."""
    if race is None:
        return result.history[0]
    warm = race["warm_start"]
    if starts.grew_start_0(warm) and race["winner"] == 0:
        return warm["initial_cost"]
    return race["per_start"][race["winner"]]["initial_cost"]


def _open_loop(method: ModuleType, problem: Problem, task: Task, opts: Any, config: TrainConfig, n: int, warm: str,
               u0: np.ndarray, rng_open: np.random.Generator, callback: Callable | None,
               checkpoint: Callable[[dict], None] | None,
               resume: dict | None) -> tuple[OpenLoopResult, dict | None, int, str, dict | None]:
    """The open-loop solve: one start, or a race of n. Where no start took a single step (a plateau: along
    the initial controls the controls barely change the cost, e.g. a finger that does not yet touch what it
    must turn, so no local step exists) and the user left both ``--starts`` and ``--warm-start`` to d2c,
    the race again from the sampled warm start (cem) with at least PLATEAU_STARTS starts.

    Returns (result, race record or None, starts, warm start, the plateau's cost, rollouts and physics
    steps or None). The sampled race's checkpoints carry the plateau's record, so they resume that race.
    """
    plateau = None if resume is None else resume.get("plateau")
    if plateau is None:
        race = None
        if n == 1 and warm == "none":
            result = optimize.solve(method, problem, u0, opts, rng_open, callback, checkpoint=checkpoint, resume=resume)
        else:
            result, race = starts.solve(method, problem, task, opts, n, warm, config.seed, u0, rng_open, callback,
                                        checkpoint, resume)
        if not (config.starts is None and config.warm_start == "auto" and starts.on_plateau(result, race, config.method)):
            return result, race, n, warm, None
        plateau, resume = {"cost": result.cost, "rollouts": result.rollouts, "physics_steps": result.physics_steps}, None
    n, warm = max(n, starts.PLATEAU_STARTS), "cem"

    def save(d: dict) -> None:
        checkpoint({**d, "plateau": plateau})

    result, race = starts.solve(method, problem, task, opts, n, warm, config.seed, u0, rng_open, callback,
                                save if checkpoint is not None else None, resume)
    result = replace(result, rollouts=result.rollouts + plateau["rollouts"],
                     physics_steps=result.physics_steps + plateau["physics_steps"])
    return result, race, n, warm, plateau


# ------------------------------------------------------- into a run directory
# Options that do not change a single number of the result (rollouts are
# identical on any number of threads), or that name the task by path (the
# fingerprint compares the task itself).
_FREE_OPTIONS = {"threads", "task"}


def _comparable(config: TrainConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(config).items() if k not in _FREE_OPTIONS}


# Optimiser options whose library default changes the path of a run: a d2c with other defaults would resume
# a checkpoint into another run than the one it continues.
_PATH_DEFAULTS = ("momentum", "id_structure")


def _path_defaults(config: TrainConfig) -> dict[str, Any]:
    """The resolved values of _PATH_DEFAULTS for ``config`` (tuples as lists, as the checkpoint stores them)."""
    opts, out = method_options(config)[1], {}
    for k in _PATH_DEFAULTS:
        if hasattr(opts, k):
            v = getattr(opts, k)
            if k == "id_structure" and v:  # which structure: each kind added changes the path
                v = list(STRUCTURE_KINDS)
            out[k] = list(v) if isinstance(v, tuple) else v
    return out


def checkpoint_meta(task: Task, config: TrainConfig) -> dict[str, Any]:
    """What a checkpoint stores besides the optimiser state: enough to refuse a resume
    that would not continue the same run."""
    return {"method": config.method, "config": _comparable(config), "fingerprint": rundir.task_fingerprint(task),
            "task": task.name, "defaults": _path_defaults(config)}


def resume_command(config: TrainConfig, out: Path) -> str:
    """The ``d2c train`` command line that resumes a run with the same options."""
    parts = ["d2c", "train", config.task, "--out", str(out), "--resume"]
    defaults = TrainConfig(task=config.task)
    for k, v in asdict(config).items():
        if k in ("task", "threads") or v == getattr(defaults, k):
            continue
        parts += [f"--{k.replace('_', '-')}", str(v)]
    return " ".join(parts)


def _resume_state(path: Path, task: Task, config: TrainConfig, out: Path) -> dict[str, Any]:
    """The optimiser state of checkpoint ``path``, if it was written for this task and these options."""
    meta, state = checkpoint.decode(path)
    if meta.get("fingerprint") != rundir.task_fingerprint(task):
        raise TrainError(
            f"{path} was written for a different task or model than {config.task!r}; resume with the same task "
            "(and unchanged model file), or start over with --overwrite"
        )
    saved, now = meta.get("config", {}), _comparable(config)
    for k in sorted((set(saved) | set(now)) - {"max_iterations"}):
        if saved.get(k) != now.get(k):
            flag = "--" + k.replace("_", "-")
            same = TrainConfig(**{**asdict(config), **saved, "max_iterations": config.max_iterations})
            raise TrainError(
                f"{path} was written with {flag} {saved.get(k)}, not {now.get(k)}; resume with the same options "
                f"({resume_command(same, out)}) or start over with --overwrite"
            )
    # (Checkpoints of a d2c from before this record have none; they resume as before.)
    defaults = _path_defaults(config)
    if "defaults" in meta and meta["defaults"] != defaults:
        raise TrainError(
            f"{path} was written by a d2c whose optimiser defaults were {meta['defaults']}, this one's are "
            f"{defaults}: resuming would not continue the same run; start over with --overwrite "
            "(or resume with the d2c that wrote it)"
        )
    # The cap only says when to stop: any cap the checkpoint has not passed continues the same run.
    cap, at = method_options(config)[1].max_iterations, _stage_iterations(state)
    # In the unwrapped stage, which has its own cap (not the sampled race after a plateau: one stage).
    warm_stage = (state.get("race_stage") == 0 and "plateau" not in state
                  and starts.has_warm_stage(task, _starts_and_warm(task, config)[1]))
    limit = starts.warm_stage_cap(cap) if warm_stage else cap
    if warm_stage and at > starts.UNWRAPPED_STAGE_CAP:  # a checkpoint of a d2c from before the stage's own cap
        raise TrainError(
            f"{path} is at iteration {at} of its unwrapped stage, past that stage's cap of "
            f"{starts.UNWRAPPED_STAGE_CAP} iterations (an older d2c wrote it); start over with --overwrite"
        )
    if limit < at:
        need = -(-at // starts.WARM_STAGE_ITERATIONS) if warm_stage else at
        where = (f" of its unwrapped stage (cap: {starts.WARM_STAGE_ITERATIONS}x --max-iterations, at most "
                 f"{starts.UNWRAPPED_STAGE_CAP})") if warm_stage else (
            " of its current stage" if "race_alive" in state else "")
        raise TrainError(
            f"{path} is at iteration {at}{where}, past --max-iterations {cap}; resume with --max-iterations "
            f"{need} or more (or start over with --overwrite)"
        )
    return state


def _starts_and_warm(task: Task, config: TrainConfig) -> tuple[int, str]:
    """The number of starts and the resolved warm start of a run (before any plateau)."""
    n = config.starts if config.starts is not None else starts.default_starts(task, config.method)
    return n, starts.resolve_warm_start(config.warm_start, task, n, config.method, config.starts is not None)


def _stage_iterations(state: dict) -> int:
    """The most iterations any live start of a checkpoint has taken on its current stage's problem (the count
    an iteration cap applies to; a single solve: its iteration)."""
    if "race_alive" not in state:
        return int(state.get("iteration", 0))
    return max((len(state[f"s{i}/history"]) - 1 for i in state["race_alive"]), default=0)


def _checkpoint_iteration(path: Path) -> Any:
    try:
        return checkpoint.decode(path)[1].get("iteration", "?")
    except checkpoint.CheckpointError:
        return "?"


def train_to_dir(
    task: Task,
    config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint_seconds: float = 1.0,
    stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train into the run directory ``out`` with checkpoints; see the module docstring.

    ``stop()`` is asked after every iteration; once it is true, training stops
    after that iteration is checkpointed. A KeyboardInterrupt (a second Ctrl-C)
    stops at once, keeping the last checkpoint written.

    Raises:
        ResourceError: the run would not fit in the available memory.
        LockError: another process holds ``out`` (:mod:`d2c.runlock`).
        RunDirError: ``out`` conflicts with --resume/--overwrite.
        TrainError: the checkpoint is of another task or other options, a write
            was refused (full disk, read-only), or training failed.
        Interrupted: ``stop()`` or KeyboardInterrupt; the message says how to resume.
    """
    out = Path(out)
    if resume and overwrite:
        raise TrainError("--resume and --overwrite contradict each other; give one of them")
    config.check()
    check_memory(task, config)
    with runlock.hold(out, fix="wait for it or choose another --out"):
        found = rundir.check_out(out, resume=resume, overwrite=overwrite, iteration_of=_checkpoint_iteration)
        state = _resume_state(found, task, config, out) if found is not None else None
        ckpt = checkpoint.Checkpointer(out, checkpoint_meta(task, config), checkpoint_seconds)
        ckpt.remove_leftovers(stale=overwrite)
        if state is not None:
            ckpt.iteration = int(state["iteration"])
        try:
            return _train_into(task, config, out, ckpt, state, callback, stop)
        except fileio.WriteError as exc:
            raise _refused_write(exc, ckpt.iteration is not None, config, out) from None


def _refused_write(exc: fileio.WriteError, resumable: bool, config: TrainConfig, out: Path) -> TrainError:
    """The one-line error of a write the OS refused: which file, why, and how to go on."""
    if resumable:
        return TrainError(f"{exc.what()}; {exc.cure()} and resume with: {resume_command(config, out)} "
                          "(the checkpoint is intact)")
    return TrainError(f"{exc.what()}; {exc.cure()} (or choose another --out) and run again")


def _train_into(task: Task, config: TrainConfig, out: Path, ckpt: checkpoint.Checkpointer, state: dict | None,
                callback: Callable[[int, float, dict], Any] | None, stop: Callable[[], bool] | None) -> TrainResult:
    """The body of :func:`train_to_dir`, with ``out`` locked and checked."""
    requested = stop if stop is not None else (lambda: False)

    def resume_hint() -> str:
        return f"checkpoint at iteration {ckpt.iteration} in {ckpt.path}; resume with: {resume_command(config, out)}"

    def step(it: int, cost: float, info: dict) -> Any:
        # Raised from the callback, i.e. after the optimiser handed over this iteration's state.
        if requested():
            ckpt.flush()
            raise Interrupted(f"interrupted; {resume_hint()}")
        return callback(it, cost, info) if callback is not None else None

    try:
        result = train(task, config, callback=step, checkpoint=ckpt, resume=state)
        if requested():
            ckpt.flush()
            raise Interrupted(f"interrupted after the open loop; {resume_hint()}")
        result.summary["resumed_from_iteration"] = int(state["iteration"]) if state is not None else None
        rundir.write(out, task, result.policy, result.summary, config.seed)  # replaces the checkpoint too
    except Interrupted:
        if ckpt.writes == 0 and state is None:
            raise Interrupted("interrupted before the first checkpoint; nothing to resume, start again") from None
        raise
    except KeyboardInterrupt:
        ckpt.flush()  # the last finished iteration (the one in progress is lost)
        if ckpt.iteration is None and state is None:
            raise
        raise Interrupted(f"interrupted; {resume_hint()}") from None
    except fileio.WriteError:
        # The disk, not the run: a checkpoint stays, to resume once there is space.
        if ckpt.writes == 0 and state is None:
            ckpt.discard()
        raise
    except BaseException:
        # A failure that is not an interruption would recur on resume.
        if state is None:
            ckpt.discard()
        raise
    return result
