"""The run directory of ``d2c train --out DIR``: the one module that knows its files.

A finished run directory holds

- ``policy.npz``: the arrays of the :class:`~d2c.policy.Policy` (shapes there);
- ``model.xml``: the exact model trained on, standalone;
- ``task.json``: the task record (:meth:`d2c.task.Task.to_json`), the seed, and
  ``format``, the version of this layout (:data:`FORMAT`);
- ``summary.json``: what training did (:func:`d2c.train.train`).

``d2c evaluate`` adds ``evaluation.json``, the ``--plot`` flags ``cost.png`` and
``noise.png``. While training runs, DIR holds only ``checkpoint.npz`` (its
contents: :mod:`d2c.checkpoint`); the finished files are published together
(staging folder and one rename), so DIR appears complete or not at all.

A task.json without ``format`` is format 1 (the field came later, the layout
did not change). A newer format than :data:`FORMAT` is refused with a message
to upgrade d2c, rather than read wrongly.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from d2c import fileio
from d2c.policy import ARRAY_NAMES, Policy
from d2c.task import Task, build_task

FORMAT = 1

POLICY_FILE = "policy.npz"
MODEL_FILE = "model.xml"
TASK_FILE = "task.json"
SUMMARY_FILE = "summary.json"
EVALUATION_FILE = "evaluation.json"
CHECKPOINT_FILE = "checkpoint.npz"
COST_PLOT = "cost.png"
NOISE_PLOT = "noise.png"
# Only d2c writes these: a folder holding one of them is a run directory,
# which --overwrite may replace; any other non-empty folder is never replaced.
_RUN_FILES = {POLICY_FILE, SUMMARY_FILE, TASK_FILE, CHECKPOINT_FILE}


class RunDirError(ValueError):
    """A run directory is missing, unfinished, unreadable, or in the way of ``--out``."""


def checkpoint_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_FILE


def evaluation_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / EVALUATION_FILE


def cost_plot_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / COST_PLOT


def noise_plot_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / NOISE_PLOT


def is_finished(run_dir: str | Path) -> bool:
    return (Path(run_dir) / POLICY_FILE).is_file()


def task_fingerprint(task: Task) -> str:
    """sha256 of everything that defines a task: the compiled model and the task record.

    Two tasks with the same fingerprint train to the same policy; a checkpoint
    resumes, and ``d2c compare`` reuses a DDPG training, only for the same one.
    """
    h = hashlib.sha256()
    h.update(task.xml.encode())
    h.update(json.dumps(task.to_json(), sort_keys=True).encode())
    return h.hexdigest()


# ------------------------------------------------------------------- writing
def write(out: str | Path, task: Task, policy: Policy, summary: dict[str, Any], seed: int) -> Path:
    """Write a complete run directory atomically: it appears whole or not at all."""
    out = Path(out)
    fileio.make_dirs(out.parent)
    staging = fileio.make_staging_dir(out)
    try:
        fileio.write_npz(staging / POLICY_FILE, policy.arrays())
        fileio.write_text(staging / MODEL_FILE, task.xml)
        fileio.write_json(staging / TASK_FILE, {"format": FORMAT, **task.to_json(seed)})
        fileio.write_json(staging / SUMMARY_FILE, summary)
        # The new folder replaces the old one whole: the training checkpoint and
        # any files of a run being overwritten (e.g. a stale evaluation.json) go
        # with it, in the same rename that publishes the finished run.
        fileio.publish_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


# ------------------------------------------------------------------- reading
def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path} is missing; the run directory is incomplete, retrain with --overwrite") from None
    except json.JSONDecodeError as exc:
        raise RunDirError(f"{path} is not valid JSON ({exc}); retrain with --overwrite") from None


def _check_format(info: dict, path: Path) -> None:
    fmt = info.get("format", 1)
    if type(fmt) is int and fmt > FORMAT:
        raise RunDirError(
            f"{path} has run-directory format {fmt}, newer than this d2c reads (format {FORMAT}); "
            "upgrade d2c (pip install --upgrade d2c) to use this run"
        )
    if type(fmt) is not int or fmt < 1:
        raise RunDirError(f"{path} has an unknown run-directory format {fmt!r}; retrain with --overwrite")


def _require_run(run_dir: Path) -> None:
    """A readable finished run of a format this d2c knows, or a RunDirError saying what to do."""
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is not a directory; give the --out directory of a finished 'd2c train'")
    if (run_dir / TASK_FILE).is_file():
        # Before anything else: a newer layout may not even have the other files.
        _check_format(_read_json(run_dir / TASK_FILE), run_dir / TASK_FILE)
    if not is_finished(run_dir):
        if checkpoint_path(run_dir).is_file():
            raise RunDirError(
                f"{run_dir} holds no {POLICY_FILE}: its training was interrupted; finish it with "
                f"'d2c train TASK --out {run_dir} --resume'"
            )
        raise RunDirError(f"{run_dir} holds no {POLICY_FILE}; train first with 'd2c train TASK --out {run_dir}'")


def load_policy(run_dir: str | Path) -> Policy:
    """The policy of a finished run (with its model, for tangent-space differences)."""
    run_dir = Path(run_dir)
    _require_run(run_dir)
    path = run_dir / POLICY_FILE
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:
        raise RunDirError(
            f"{path} cannot be read ({exc}); retrain with 'd2c train ... --out {run_dir} --overwrite'"
        ) from None
    missing = set(ARRAY_NAMES) - set(arrays)
    if missing:
        raise RunDirError(f"{path} lacks {', '.join(sorted(missing))}; retrain with --overwrite")
    model = None
    if (run_dir / MODEL_FILE).is_file():
        try:
            model = mujoco.MjModel.from_xml_path(str(run_dir / MODEL_FILE))
        except Exception as exc:
            raise RunDirError(f"{run_dir / MODEL_FILE} does not load: {exc}".replace("\n", " ")) from None
    return Policy.from_arrays(arrays, model)


def load_task(run_dir: str | Path) -> Task:
    """The Task of a finished run, rebuilt from its task.json and model.xml."""
    run_dir = Path(run_dir)
    _require_run(run_dir)
    path = run_dir / TASK_FILE
    info = _read_json(path)
    if not isinstance(info.get("config"), dict):
        raise RunDirError(f"{path} holds no task definition ('config'); retrain with --overwrite")
    try:
        spec = mujoco.MjSpec.from_file(str(run_dir / MODEL_FILE))
    except Exception as exc:
        raise RunDirError(f"{run_dir / MODEL_FILE} does not load: {exc}".replace("\n", " ")) from None
    # The cost sensors already in model.xml are stripped by build_task, which adds them once.
    return build_task(spec, dict(info["config"]), name=info.get("name"), where=str(path))


def load(run_dir: str | Path) -> tuple[Policy, Task, dict[str, Any]]:
    """(policy, task, summary) of a finished run directory."""
    run_dir = Path(run_dir)
    policy = load_policy(run_dir)
    task = load_task(run_dir)
    return policy, task, _read_json(run_dir / SUMMARY_FILE)


# ------------------------------------------------------- the --out folder rules
def check_out(
    out: str | Path, *, resume: bool = False, overwrite: bool = False,
    iteration_of: Callable[[Path], Any] | None = None,
) -> Path | None:
    """Check the ``--out`` folder of ``d2c train`` against --resume/--overwrite.

    Returns the checkpoint to resume from with ``resume``, else None. Only
    reads: nothing is created or deleted here, so a refused command leaves the
    folder as it was. ``iteration_of(path)`` names the iteration of a checkpoint
    in the message about an unfinished run (the checkpoint codec is a layer up).
    Whether the checkpoint belongs to the same task and options is the caller's
    check (:func:`d2c.train.train_to_dir`).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunDirError(f"--out {out} is a file; give a directory path")
    contents = {p.name for p in out.iterdir()} if out.is_dir() else set()
    ckpt = checkpoint_path(out)
    if contents and not contents & _RUN_FILES:
        raise RunDirError(f"--out {out} exists and is not a d2c run directory; choose a new or empty --out folder")
    if resume:
        if ckpt.is_file():
            return ckpt
        if is_finished(out):
            raise RunDirError(f"{out} holds a finished run with nothing to resume; pass --overwrite to train it again")
        raise RunDirError(f"{out} holds no {CHECKPOINT_FILE} to resume from; run without --resume")
    if is_finished(out) and not overwrite:
        raise RunDirError(f"{out} holds a finished run; pass --overwrite to replace it or choose another --out")
    if ckpt.is_file() and not overwrite:
        it = iteration_of(ckpt) if iteration_of is not None else "?"
        raise RunDirError(
            f"{out} holds an unfinished run (checkpoint at iteration {it}); pass --resume to continue it "
            "or --overwrite to start over"
        )
    return None
