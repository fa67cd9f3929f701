"""What the commands of :mod:`d2c.cli` share around their bodies: run-directory
locks, the one-line form of a refused write, and ``d2c --version``."""

from __future__ import annotations

import platform
import shlex
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable

from d2c import fileio, runlock


def user_errors() -> tuple[type[BaseException], ...]:
    """The errors of this module's concerns that are the user's to fix (one line, exit code 2)."""
    from d2c.resources import ResourceError

    return fileio.WriteError, ResourceError, runlock.LockError


def set_command(argv: list[str]) -> None:
    """Record "d2c ARGV" as the command a run-directory lock names its holder by."""
    runlock.COMMAND = "d2c " + shlex.join(argv)


def locked(run_dir: Path, fix: str, fn: Callable[[], Any], shared: bool = False) -> Callable[[], Any]:
    """``fn`` run while holding the lock of ``run_dir`` (shared: only reading it).

    ``fix`` ends the message when another process holds it (:class:`d2c.runlock.LockError`).
    """

    def run() -> Any:
        with runlock.hold(run_dir, fix=fix, shared=shared):
            return fn()

    return run


def as_write_error(exc: BaseException) -> BaseException:
    """A refused write that did not go through :mod:`d2c.fileio` (a library's own
    file output), as the :class:`~d2c.fileio.WriteError` naming its file; else ``exc``."""
    if isinstance(exc, OSError) and not isinstance(exc, fileio.WriteError) and exc.filename \
            and exc.errno in fileio.WRITE_ONLY_ERRNOS:
        return fileio.WriteError(exc.filename, exc.errno)
    return exc


def add_version_option(app: Any) -> None:
    """Give the typer ``app`` the option ``--version``: print :func:`version_text` and exit 0."""
    import typer

    def print_version(value: bool) -> None:
        if value:
            typer.echo(version_text())
            raise typer.Exit()

    @app.callback()
    def options(version: bool = typer.Option(False, "--version", callback=print_version, is_eager=True,
                                             help="Print the versions of d2c, mujoco, numba, numpy and Python.")) -> None:
        """Decoupled Data-based Control (D2C) for MuJoCo models."""


def version_text() -> str:
    """d2c's version and those of what a bug report needs: mujoco, numba, numpy, Python."""
    from importlib import metadata

    def version(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "not installed"

    import d2c

    lines = [f"d2c {d2c.__version__}"]
    lines += [f"{dist} {version(dist)}" for dist in ("mujoco", "numba", "numpy")]
    lines.append(f"python {platform.python_version()} ({platform.platform()})")
    return "\n".join(lines)


class StopOnSigint:
    """Turn the first Ctrl-C into a request (``requested``) to stop after the next checkpoint.

    A second Ctrl-C raises KeyboardInterrupt at once (the last checkpoint stays
    valid). Signal handlers belong to the main thread; elsewhere this does nothing.
    """

    def __init__(self) -> None:
        self.requested = False
        self._old = None

    def _handler(self, signum, frame) -> None:
        if self.requested:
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
