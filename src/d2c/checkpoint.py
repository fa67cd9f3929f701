"""Checkpoints, resuming, Ctrl-C and the rules for an existing ``--out`` folder.

While ``d2c train ... --out DIR`` runs, DIR holds only ``checkpoint.npz``: the
optimiser's complete state after a finished iteration (whatever method: the
state is the opaque dict of the optimiser contract, see :mod:`d2c.optimize`),
the TrainConfig and a fingerprint of the task. It is rewritten atomically
(temporary file, fsync, rename), so a ``kill -9`` leaves the previous or the
new checkpoint, never a torn one. It is rewritten after an iteration when the
last write is at least ``checkpoint_seconds`` old (default 1 s; 0: after every
iteration): a write costs about 10 ms on swimmer6 (the iLQR state holds A_t,
B_t, 2.6 MB), 10 % of its training when done after each of its 0.1 s
iterations. A kill loses at most that much work; Ctrl-C loses none (the last
iteration is written before stopping).

``--resume`` loads it, refuses if the task or the options differ, and the
optimiser continues bit for bit. The final files are published together at the
end (:func:`d2c.train.write_run`), and the checkpoint is then deleted: a finished
run directory holds policy.npz, model.xml, task.json and summary.json only.

Ctrl-C sets a flag; training stops after the iteration in progress has been
checkpointed and the CLI prints how to resume (a second Ctrl-C aborts at once).
"""

from __future__ import annotations

import hashlib
import json
import signal
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import fileio
from d2c.policy import POLICY_FILE, SUMMARY_FILE, TASK_FILE
from d2c.task import Task
from d2c.train import TrainConfig, TrainError, TrainResult, train, write_run

CHECKPOINT_FILE = "checkpoint.npz"
FORMAT = 1
# Options that do not change a single number of the result (rollouts are
# identical on any number of threads), or that name the task by path (the
# fingerprint compares the task itself).
_FREE_OPTIONS = {"threads", "task"}
_RUN_FILES = {POLICY_FILE, SUMMARY_FILE, TASK_FILE, CHECKPOINT_FILE}


class Interrupted(TrainError):
    """Training stopped on request (Ctrl-C) after writing a checkpoint."""


# ------------------------------------------------------------------ encoding
def task_fingerprint(task: Task) -> str:
    """sha256 of everything that defines the task: the compiled model and the task record."""
    h = hashlib.sha256()
    h.update(task.xml.encode())
    h.update(json.dumps(task.to_json(), sort_keys=True).encode())
    return h.hexdigest()


def _plain(v: Any, key: str) -> Any:
    """A JSON value for a non-array state entry (numbers round-trip exactly via repr)."""
    if isinstance(v, dict):
        return {str(k): _plain(x, key) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x, key) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        raise TrainError(f"refusing to checkpoint: state entry {key!r} holds NaN or Inf")
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise TypeError(f"checkpoint state entry {key!r} has unsupported type {type(v).__name__}")


def encode(meta: dict[str, Any], state: dict[str, Any]) -> dict[str, np.ndarray]:
    """One npz payload: arrays as ``state/<key>``, everything else as JSON in ``meta``."""
    arrays: dict[str, np.ndarray] = {}
    plain: dict[str, Any] = {}
    for k, v in state.items():
        if isinstance(v, np.ndarray):
            arrays[f"state/{k}"] = v
        else:
            plain[k] = _plain(v, k)
    doc = {**meta, "state": plain, "arrays": sorted(k[6:] for k in arrays)}
    arrays["meta"] = np.frombuffer(json.dumps(doc, allow_nan=False).encode(), dtype=np.uint8)
    return arrays


def decode(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(meta, state) of a checkpoint file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            doc = json.loads(z["meta"].tobytes().decode())
            state = dict(doc.pop("state"))
            for k in doc.pop("arrays"):
                state[k] = z[f"state/{k}"]
    except Exception as exc:
        raise TrainError(
            f"{path} cannot be read ({type(exc).__name__}: {exc}); start over with --overwrite"
        ) from None
    if doc.get("format") != FORMAT:
        raise TrainError(f"{path} has checkpoint format {doc.get('format')!r}, this d2c writes {FORMAT}; start over with --overwrite")
    return doc, state


def _comparable(config: TrainConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(config).items() if k not in _FREE_OPTIONS}


def resume_command(config: TrainConfig, out: Path) -> str:
    """The command line that resumes a run with the same options."""
    parts = ["d2c", "train", config.task, "--out", str(out), "--resume"]
    defaults = TrainConfig(task=config.task)
    for k, v in asdict(config).items():
        if k in ("task", "threads") or v == getattr(defaults, k):
            continue
        parts += [f"--{k.replace('_', '-')}", str(v)]
    return " ".join(parts)


# ------------------------------------------------------------------- the folder
def is_finished(out: Path) -> bool:
    return (Path(out) / POLICY_FILE).is_file()


def prepare(out: str | Path, task: Task, config: TrainConfig, resume: bool = False, overwrite: bool = False) -> dict | None:
    """Check ``--out`` against --resume/--overwrite; return the state to resume from (or None).

    Reads only: nothing is created or deleted here, so a refused command leaves
    the folder as it was.
    """
    out = Path(out)
    if resume and overwrite:
        raise TrainError("--resume and --overwrite contradict each other; give one of them")
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} is a file; give a directory path")
    contents = {p.name for p in out.iterdir()} if out.is_dir() else set()
    ckpt = out / CHECKPOINT_FILE
    if contents and not contents & _RUN_FILES:
        raise TrainError(f"--out {out} exists and is not a d2c run directory; choose a new or empty --out folder")
    if resume:
        if not ckpt.is_file():
            if is_finished(out):
                raise TrainError(f"{out} holds a finished run with nothing to resume; pass --overwrite to train it again")
            raise TrainError(f"{out} holds no {CHECKPOINT_FILE} to resume from; run without --resume")
        meta, state = decode(ckpt)
        if meta.get("fingerprint") != task_fingerprint(task):
            raise TrainError(
                f"{ckpt} was written for a different task or model than {config.task!r}; resume with the same task "
                "(and unchanged model file), or start over with --overwrite"
            )
        saved, now = meta.get("config", {}), _comparable(config)
        for k in sorted(set(saved) | set(now)):
            if saved.get(k) != now.get(k):
                flag = "--" + k.replace("_", "-")
                raise TrainError(
                    f"{ckpt} was written with {flag} {saved.get(k)}, not {now.get(k)}; resume with the same options "
                    f"({resume_command(TrainConfig(**{**asdict(config), **saved}), out)}) or start over with --overwrite"
                )
        return state
    if is_finished(out) and not overwrite:
        raise TrainError(f"{out} holds a finished run; pass --overwrite to replace it or choose another --out")
    if ckpt.is_file() and not overwrite:
        it = "?"
        try:
            it = decode(ckpt)[1].get("iteration", "?")
        except TrainError:
            pass
        raise TrainError(
            f"{out} holds an unfinished run (checkpoint at iteration {it}); pass --resume to continue it "
            "or --overwrite to start over"
        )
    return None


class Checkpointer:
    """``checkpoint(state)`` for an optimiser: atomically rewrites DIR/checkpoint.npz.

    The folder is created on the first checkpoint, so a run that fails before
    its first iteration leaves nothing behind.
    """

    def __init__(self, out: str | Path, task: Task, config: TrainConfig, min_seconds: float = 1.0) -> None:
        self.out = Path(out)
        self.path = self.out / CHECKPOINT_FILE
        self.created_dir = False
        self.writes = 0
        self.iteration: int | None = None  # of the checkpoint on disk
        self.min_seconds = float(min_seconds)
        self._pending: dict[str, Any] | None = None
        self._last_write = -np.inf
        self._meta = {
            "format": FORMAT,
            "method": config.method,
            "config": _comparable(config),
            "fingerprint": task_fingerprint(task),
            "task": task.name,
        }

    def __call__(self, state: dict[str, Any]) -> None:
        # The optimiser hands over fresh arrays every iteration, so holding on
        # to the state until it is written needs no copy.
        self._pending = state
        if time.monotonic() - self._last_write >= self.min_seconds:
            self.flush()

    def flush(self) -> None:
        """Write the latest state handed over, if it is not on disk yet."""
        state, self._pending = self._pending, None
        if state is None:
            return
        if not self.out.exists():
            self.out.mkdir(parents=True)
            self.created_dir = True
        payload = encode({**self._meta, "iteration": state.get("iteration")}, state)
        fileio.write_npz(self.path, payload)  # refuses NaN/Inf arrays
        self.writes += 1
        self.iteration = state.get("iteration")
        self._last_write = time.monotonic()

    def discard(self) -> None:
        """Remove what this run wrote (after a failure that a resume would only repeat)."""
        self._pending = None
        self.path.unlink(missing_ok=True)
        if self.created_dir and self.out.is_dir() and not any(self.out.iterdir()):
            self.out.rmdir()


class MujocoWarnings:
    """Collect MuJoCo's warnings (e.g. "simulation is unstable") instead of printing them.

    A candidate step that diverges is expected and rejected; MuJoCo would print
    one warning per diverged rollout, hundreds over a run. They are counted into
    the summary instead, and the CLI prints one line about them.
    """

    def __init__(self) -> None:
        self.count = 0
        self.first: str | None = None
        self._old: Any = None

    def _handler(self, message: str) -> None:
        self.count += 1
        if self.first is None:
            self.first = " ".join(str(message).split())

    def __enter__(self) -> "MujocoWarnings":
        self._old = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(self._handler)
        return self

    def __exit__(self, *exc) -> None:
        mujoco.set_mju_user_warning(self._old)


class StopOnSigint:
    """Turn the first Ctrl-C into a request to stop after the next checkpoint."""

    def __init__(self) -> None:
        self.requested = False
        self._old: Any = None

    def _handler(self, signum, frame) -> None:
        if self.requested:  # second Ctrl-C: stop at once (the last checkpoint stays valid)
            raise KeyboardInterrupt
        self.requested = True
        sys.stderr.write("\nd2c: stopping after the current iteration is checkpointed (Ctrl-C again to abort now)\n")
        sys.stderr.flush()

    def __enter__(self) -> "StopOnSigint":
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def run(
    task: Task,
    config: TrainConfig,
    out: str | Path,
    resume: bool = False,
    overwrite: bool = False,
    callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint_seconds: float = 1.0,
) -> TrainResult:
    """Train into the run directory ``out`` with checkpoints; see the module docstring.

    Raises:
        TrainError: ``out`` conflicts with --resume/--overwrite, or training failed.
        Interrupted: Ctrl-C; the checkpoint is in place and the message says how to resume.
    """
    out = Path(out)
    state = prepare(out, task, config, resume=resume, overwrite=overwrite)
    if overwrite and (out / CHECKPOINT_FILE).is_file():
        # A stale checkpoint of the run being replaced must not be resumed later.
        (out / CHECKPOINT_FILE).unlink()
    ckpt = Checkpointer(out, task, config, checkpoint_seconds)
    if out.is_dir():
        # A kill during a checkpoint write leaves its temporary file (never a torn checkpoint).
        for tmp in out.glob(f".{CHECKPOINT_FILE}.*.tmp"):
            tmp.unlink(missing_ok=True)

    def resume_hint() -> str:
        return f"checkpoint at iteration {ckpt.iteration} in {ckpt.path}; resume with: {resume_command(config, out)}"

    with StopOnSigint() as stop, MujocoWarnings() as warnings:

        def step(it: int, cost: float, info: dict) -> Any:
            # Raised from the callback, i.e. after the optimiser handed over this iteration's state.
            if stop.requested:
                ckpt.flush()
                raise Interrupted(f"interrupted; {resume_hint()}")
            return callback(it, cost, info) if callback is not None else None

        try:
            result = train(task, config, callback=step, checkpoint=ckpt, resume=state)
        except Interrupted:
            if ckpt.writes == 0 and state is None:
                raise Interrupted("interrupted before the first checkpoint; nothing to resume, start again") from None
            raise
        except KeyboardInterrupt:
            ckpt.flush()  # the last finished iteration (the one in progress is lost)
            if ckpt.iteration is None and state is None:
                raise
            raise Interrupted(f"interrupted; {resume_hint()}") from None
        except BaseException:
            # A failure that is not an interruption would recur on resume.
            if state is None:
                ckpt.discard()
            raise
        if stop.requested:
            ckpt.flush()
            raise Interrupted(f"interrupted after the open loop; {resume_hint()}")
    result.summary["mujoco_warnings"] = warnings.count
    result.summary["first_mujoco_warning"] = warnings.first
    result.summary["resumed_from_iteration"] = int(state["iteration"]) if state is not None else None
    write_run(out, task, result, config.seed)
    (out / CHECKPOINT_FILE).unlink(missing_ok=True)
    return result
