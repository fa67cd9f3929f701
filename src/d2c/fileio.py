"""Atomic file output: a reader (or a crash) never sees a half-written file.

A write that the operating system refuses (a full disk, a read-only file
system, no permission) raises :class:`WriteError`, which names the file the
caller meant to write (not the temporary file it was going through) and why,
in words a user can act on. The temporary file is removed first, so what was
there before (e.g. the previous checkpoint) stays as it was.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

# The refusals a user can fix (free space, choose a writable place), in their words.
WRITE_ERRNOS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large (a file-size limit, ulimit -f)",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOTDIR: "a file is in the way of a folder of the path",
}
# The ones only a write can meet (a refused read can be EACCES too).
WRITE_ONLY_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}


class WriteError(OSError):
    """The OS refused to write ``path`` (errno in :data:`WRITE_ERRNOS`).

    str(): "cannot write PATH: REASON; CURE and run again"; callers that know
    better how to go on (a training with a checkpoint) word their own from
    :meth:`what` and :meth:`cure`.
    """

    def __init__(self, path: str | Path, code: int, reason: str | None = None) -> None:
        super().__init__(code, reason or WRITE_ERRNOS.get(code, os.strerror(code)), str(path))
        self.path = Path(path)

    def what(self) -> str:
        return f"cannot write {self.path}: {self.strerror}"

    def __str__(self) -> str:
        return f"{self.what()}; {self.cure()} and run again"

    def cure(self) -> str:
        """What lets the write succeed, e.g. "free space" or "make FOLDER writable"."""
        if self.errno in (errno.ENOSPC, errno.EDQUOT):
            return "free space"
        if self.errno == errno.EFBIG:
            return "raise the file-size limit (ulimit -f)"
        if self.errno == errno.ENOTDIR:
            return "choose another path"
        return f"make {self.path.parent} writable"


@contextlib.contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Turn a refused write inside the block into a :class:`WriteError` naming ``path``."""
    try:
        yield
    except WriteError:
        raise
    except OSError as exc:
        if exc.errno in WRITE_ERRNOS:
            raise WriteError(path, exc.errno) from exc
        raise


def make_dirs(path: str | Path) -> list[Path]:
    """``mkdir -p path``; the folders it created, outermost first (so a caller can remove them again)."""
    path = Path(path)
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise WriteError(path, errno.ENOTDIR, f"{p} is a file, not a folder")
    with writing(path):
        path.mkdir(parents=True, exist_ok=True)
    return missing[::-1]


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_files(folder: str | Path, files: dict[str, str]) -> None:
    """Write text files into ``folder`` (created if missing); on a failure, no folder it created is left."""
    folder = Path(folder)
    made = make_dirs(folder)
    try:
        for name, text in files.items():
            write_text(folder / name, text)
    except BaseException:
        if made:
            shutil.rmtree(made[0], ignore_errors=True)
        raise


def make_staging_dir(final: Path) -> Path:
    """A fresh hidden folder beside ``final`` with ordinary permissions."""
    final = Path(final)
    with writing(final):
        staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
        os.chmod(staging, 0o777 & ~_umask())
    return staging


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    with writing(path):
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                os.fchmod(f.fileno(), 0o666 & ~_umask())
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    _fsync_dir(path.parent)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode())


def read_json_or_none(path: str | Path) -> Any | None:
    """The JSON in ``path``, or None if it is missing, unreadable or not JSON (a cache or record to redo)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            raise ValueError(f"refusing to write {path}: array {name!r} holds NaN or Inf")
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def publish_dir(staging: Path, final: Path) -> None:
    """Move a fully written staging folder into place as ``final`` (replacing it)."""
    final = Path(final)
    with writing(final):
        if final.exists():
            trash = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, trash)
            try:
                os.replace(staging, final)
            except BaseException:
                os.replace(trash, final)  # the old folder goes back where it was
                raise
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(staging, final)
    _fsync_dir(final.parent)
