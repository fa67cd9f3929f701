"""MuJoCo's warnings collected instead of printed (a process-wide hook)."""

from __future__ import annotations

from typing import Any

import mujoco


class MujocoWarnings:
    """Collect MuJoCo's warnings (e.g. "simulation is unstable") instead of printing them.

    A candidate step that diverges is expected and rejected; MuJoCo would print
    one warning per diverged rollout, hundreds over a run. They are counted into
    the summary instead, and the CLI prints one line about them. MuJoCo's
    warning callback is process-wide state: while this is entered, warnings of
    every thread in the process land here, and leaving restores the previous
    callback (so it nests, but two trainings in parallel threads share one count).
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
