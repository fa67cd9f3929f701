"""Registry of built-in tasks, loaded by name (``d2c.tasks.load("pendulum")``).

One module per domain (``pendulum``, ``cartpole``, ``swimmer``); each registers
its named tasks with :func:`register`. A task is built fresh on every ``load``,
so callers may edit what they get.
"""

from __future__ import annotations

from typing import Callable

from d2c.task import Task, TaskError

_REGISTRY: dict[str, Callable[[], Task]] = {}


def register(name: str) -> Callable[[Callable[[], Task]], Callable[[], Task]]:
    def deco(fn: Callable[[], Task]) -> Callable[[], Task]:
        if name in _REGISTRY:
            raise RuntimeError(f"task {name!r} registered twice")
        _REGISTRY[name] = fn
        return fn

    return deco


def names() -> list[str]:
    """Names of the built-in tasks, in registration order."""
    return list(_REGISTRY)


def listing() -> list[str]:
    """The table ``d2c tasks`` prints: every built-in task's sizes, horizon, substeps, limits and goal."""
    rows = []
    for name in names():
        t = load(name)
        rows.append((name, f"{t.model.nq + t.model.nv}/{t.nx}/{t.nu}", f"{t.horizon} x {t.control_dt:g} s",
                     str(t.substeps), f"[{t.control_low.min():g}, {t.control_high.max():g}]", t.description))
    head = ("task", "nx/dx/nu", "horizon", "substeps", "limits", "goal")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [head] + rows]


def load(name: str) -> Task:
    """Build the built-in task ``name``."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise TaskError(f"unknown task {name!r}; built-in tasks: {', '.join(_REGISTRY)} (or give a path to a .toml task file)") from None
    return factory()


# Importing a domain module registers its tasks; this order is the listing order.
from d2c.tasks import pendulum  # noqa: E402,F401,I001
from d2c.tasks import cartpole  # noqa: E402,F401
from d2c.tasks import swimmer  # noqa: E402,F401
from d2c.tasks import acrobot  # noqa: E402,F401
from d2c.tasks import fish  # noqa: E402,F401
