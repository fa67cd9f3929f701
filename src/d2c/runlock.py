"""One process at a time in a run directory: an advisory lock beside it.

``d2c train --out DIR`` holds an exclusive lock on DIR for the whole training,
``d2c evaluate`` while it writes into DIR, ``d2c compare`` on its folder; a
second such command is refused with a :class:`LockError` naming the holder (pid,
command line, since when). ``d2c render`` only reads DIR: it holds a shared
lock, which other readers share and writers are refused by.

The lock is ``flock`` on ``.DIR.lock`` in DIR's parent, not a file inside DIR:
publishing a finished run replaces DIR by a rename (:func:`d2c.fileio.publish_dir`),
which would carry a lock file inside it away with the old folder. The kernel
releases a flock when its process dies, however it dies, so the lock of a
``kill -9``-ed training is free at once: the next command takes it over (and
rewrites the holder record in the file) with no clean-up. The holder removes
the file when it lets go; a process that opened the file just before that
finds, after locking, that the path no longer names its file, and starts over
(so two processes never hold locks on two different files of the same name).
The descriptor is not inherited by child processes (Python's default), so a
subprocess cannot keep a dead training's lock alive.

Locks are per process and reentrant: ``train_to_dir`` takes the lock the CLI
already holds without deadlocking on itself.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import sys
import time
from pathlib import Path
from typing import Iterator

from d2c import fileio

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no locking
    fcntl = None  # type: ignore[assignment]

# Filesystems without flock (some network mounts) answer with these: run unlocked there.
_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


class LockError(RuntimeError):
    """Another process holds the run directory; the message names it and what to do."""


class _Held:
    def __init__(self, fd: int | None, path: Path, shared: bool, created: list[Path]) -> None:
        self.fd, self.path, self.shared, self.created, self.depth = fd, path, shared, created, 1


_HELD: dict[Path, _Held] = {}


def lock_path(run_dir: str | Path) -> Path:
    """The lock file of a run directory: ``.NAME.lock`` beside it."""
    # Resolved, so that every spelling of DIR (relative, absolute, via a symlink) meets at one lock.
    d = Path(run_dir).resolve()
    return d.parent / f".{d.name or 'root'}.lock"


# The command line the holder record shows; the CLI sets it to "d2c ARGS" (its own argv).
COMMAND: str | None = None


def command_line() -> str:
    """This process's command line, as the holder record shows it."""
    return COMMAND if COMMAND is not None else " ".join(sys.argv)


def _since(t: float) -> str:
    fmt = "%H:%M:%S" if time.strftime("%Y%m%d", time.localtime(t)) == time.strftime("%Y%m%d") else "%Y-%m-%d %H:%M:%S"
    return time.strftime(fmt, time.localtime(t))


def _holder(fd: int) -> str:
    """"pid P (COMMAND, since HH:MM:SS)" from the record in the lock file."""
    # The holder writes its record just after locking: give it a moment.
    for _ in range(20):
        try:
            rec = json.loads(os.pread(fd, 65536, 0).decode() or "null")
        except (OSError, ValueError):
            rec = None
        if isinstance(rec, dict) and "pid" in rec:
            return f"pid {rec['pid']} ({rec.get('command', '?')}, since {_since(float(rec.get('since', 0)))})"
        time.sleep(0.025)
    return "another process"


def _refuse(run_dir: Path, fd: int, fix: str) -> LockError:
    # An exclusive lock is not to be had; a shared one is if only readers hold it.
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        who = _holder(fd)
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        who = "another d2c command that reads it (e.g. d2c render)"
    return LockError(f"{run_dir} is in use by {who}; {fix}")


def _open(path: Path, shared: bool) -> int | None:
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        if shared and exc.errno in fileio.WRITE_ERRNOS:
            # A reader on a folder it may not write: nobody without write access
            # can hold it; read without a lock rather than refuse to read.
            try:
                return os.open(path, os.O_RDONLY)
            except OSError:
                return None
        if exc.errno in fileio.WRITE_ERRNOS:
            raise fileio.WriteError(path, exc.errno) from None
        raise


def _acquire(run_dir: Path, path: Path, shared: bool, fix: str) -> int | None:
    while True:
        fd = _open(path, shared)
        if fd is None:
            return None
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            err = _refuse(run_dir, fd, fix)
            os.close(fd)
            raise err from None
        except OSError as exc:
            os.close(fd)
            if exc.errno in _UNSUPPORTED:
                return None
            raise
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # the holder before us removed the file as we opened it: start over


def _record(fd: int) -> None:
    rec = json.dumps({"pid": os.getpid(), "command": command_line(), "since": time.time()}).encode()
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, rec, 0)
    except OSError:
        pass  # a full disk: the lock works without its record ("in use by another process")


def _release(held: _Held) -> None:
    if held.fd is not None:
        try:
            # Remove the file only when nobody else holds it (readers share it).
            fcntl.flock(held.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.path.samestat(os.fstat(held.fd), os.stat(held.path)):
                os.unlink(held.path)
        except OSError:
            pass
        os.close(held.fd)
    for d in reversed(held.created):  # folders made only to hold the lock, if still empty
        try:
            d.rmdir()
        except OSError:
            break


@contextlib.contextmanager
def hold(run_dir: str | Path, fix: str, shared: bool = False) -> Iterator[None]:
    """Hold the lock of ``run_dir`` for the block, or raise :class:`LockError` ending with ``fix``.

    ``shared``: a reader's lock (several readers at once, no writer). Creates
    DIR's missing parent folders for the lock file (removed again at the end if
    nothing else went into them). Raises :class:`d2c.fileio.WriteError` if the
    lock file cannot be created (a read-only or full file system).
    """
    path = lock_path(run_dir)
    held = _HELD.get(path)
    if held is not None:
        if held.shared and not shared:
            raise LockError(f"{run_dir} is already read by this process; it cannot also write it")
        held.depth += 1
        try:
            yield
        finally:
            held.depth -= 1
        return
    created = fileio.make_dirs(path.parent) if not shared else []
    if fcntl is None or not path.parent.is_dir():
        fd = None
    else:
        try:
            fd = _acquire(Path(run_dir), path, shared, fix)
        except BaseException:
            _release(_Held(None, path, shared, created))
            raise
    if fd is not None and not shared:
        _record(fd)
    held = _HELD[path] = _Held(fd, path, shared, created)
    try:
        yield
    finally:
        del _HELD[path]
        _release(held)
