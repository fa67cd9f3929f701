"""The training checkpoint: its file codec and when to write it.

A run directory's checkpoint (:func:`d2c.rundir.checkpoint_path`) holds the
optimiser's complete state after a finished iteration, whatever the method:
the opaque dict of the optimiser contract (:mod:`d2c.optimize`), next to a
``meta`` dict the caller chooses (:func:`d2c.train.checkpoint_meta`: the options
and a task fingerprint, to refuse a resume that would not continue the same
run). Arrays are npz entries; every other value (numbers, strings, lists,
dicts such as a generator's bit_generator.state) is JSON, in which floats
round-trip exactly.

The file is rewritten atomically (temporary file, fsync, rename), so a
``kill -9`` leaves the previous or the new checkpoint, never a torn one. The
:class:`Checkpointer` rewrites it after an iteration when the last write is at
least ``min_seconds`` old (default 1 s; 0: after every iteration): a write
costs about 10 ms on swimmer6 (the iLQR state holds A_t, B_t, 2.6 MB), 10 % of
its training when done after each of its 0.1 s iterations. A kill loses at
most that much work; a requested stop loses none (:meth:`Checkpointer.flush`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from d2c import fileio
from d2c.rundir import checkpoint_path

FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint cannot be written or read; the message says what to do."""


def _plain(v: Any, key: str) -> Any:
    """A JSON value for a non-array state entry (numbers round-trip exactly via repr)."""
    if isinstance(v, dict):
        return {str(k): _plain(x, key) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x, key) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        raise CheckpointError(f"refusing to checkpoint: state entry {key!r} holds NaN or Inf")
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
        raise CheckpointError(
            f"{path} cannot be read ({type(exc).__name__}: {exc}); start over with --overwrite"
        ) from None
    if doc.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} has checkpoint format {doc.get('format')!r}, this d2c writes {FORMAT}; start over with --overwrite"
        )
    return doc, state


class Checkpointer:
    """``checkpoint(state)`` for an optimiser: atomically rewrites the checkpoint of run directory ``out``.

    ``meta`` (plain JSON values) is stored with every state, with the codec's
    ``format`` and the state's ``iteration``. The folder is created on the first
    checkpoint, so a run that fails before its first iteration leaves nothing behind.
    """

    def __init__(self, out: str | Path, meta: dict[str, Any], min_seconds: float = 1.0) -> None:
        self.out = Path(out)
        self.path = checkpoint_path(self.out)
        self.created_dir = False
        self.writes = 0
        self.iteration: int | None = None  # of the checkpoint on disk
        self.min_seconds = float(min_seconds)
        self._pending: dict[str, Any] | None = None
        self._last_write = -np.inf
        self._meta = {"format": FORMAT, **meta}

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
            self.created_dir = self.out in fileio.make_dirs(self.out)
        payload = encode({**self._meta, "iteration": state.get("iteration")}, state)
        fileio.write_npz(self.path, payload)  # refuses NaN/Inf arrays
        self.writes += 1
        self.iteration = state.get("iteration")
        self._last_write = time.monotonic()

    def remove_leftovers(self, stale: bool = False) -> None:
        """Before training: remove temporary files of a write cut short by a kill, and
        with ``stale`` the checkpoint of a run being replaced (so it is never resumed)."""
        if stale:
            self.path.unlink(missing_ok=True)
        if self.out.is_dir():
            for tmp in self.out.glob(f".{self.path.name}.*.tmp"):
                tmp.unlink(missing_ok=True)

    def discard(self) -> None:
        """Remove what this run wrote (after a failure that a resume would only repeat)."""
        self._pending = None
        self.path.unlink(missing_ok=True)
        if self.created_dir and self.out.is_dir() and not any(self.out.iterdir()):
            self.out.rmdir()
