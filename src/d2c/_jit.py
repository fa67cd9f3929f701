"""Compiled kernels, or their interpreted twins while a background process compiles them.

d2c's kernels (the Riccati recursion and its box-QP in :mod:`d2c._lqr_kernels`,
the closed loop in :mod:`d2c.feedback_rollout`, the tangent-space arithmetic in
:mod:`d2c._tangent_kernels`) are compiled by numba and cached
on disk. Compiling them takes about 9 s, once per installation, which used to be
most of a newcomer's first ``d2c train pendulum``. Now, when the cache does not
hold them yet:

- a small problem (T (nx + nu)^2 <= ``SMALL``: pendulum, cart-pole) runs the
  *same* kernels interpreted: :mod:`d2c._lqr_kernels` executed a second time
  with ``njit`` as the identity, and a Python copy of the closed-loop kernel on
  MuJoCo's bindings. Same operations in the same order, so the results are
  bit-identical to the compiled ones (tested); only slower;
- one background process (``python -m d2c._jit MODULE...``, one at a time per
  user and cache) compiles them into the cache for the next runs;
- a larger problem compiles them in the foreground as before (interpreted,
  the swimmers would be slower than the compile).

``D2C_JIT=compile`` always compiles in the foreground (no background process);
``D2C_JIT=interpret`` always interprets (for tests of the twins).

The modules that own kernels register them (:func:`register`: how to probe, how
to load); this module knows none of them. The cache is probed through numba's
own cache object (``FunctionCache``); if that probe fails for any reason
(another numba), the cache counts as warm, i.e. the behaviour is the old one:
compile or load in the foreground.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from types import ModuleType
from typing import Any, Callable

SMALL = 2000  # T (nx + nu)^2 at most for an interpreted run (pendulum 270, cart-pole 750, acrobot 25,000)
TWIN_SUFFIX = "_interpreted"
_REPROBE_SECONDS = 2.0

_kernels: list[tuple[str, Callable[[], bool], Callable[[], Any]]] = []  # (module, is_cached, load), see register
_compiled_in_use = False  # once a compiled kernel is loaded, this process keeps using them
_last_probe = (-1e9, False)
_background: subprocess.Popen | None = None


def decorator_for(module_name: str) -> Callable[..., Any]:
    """``numba.njit`` for a kernel module, the identity (in both of njit's forms) for its interpreted twin."""
    if module_name.endswith(TWIN_SUFFIX):
        def identity(*args: Any, **kwargs: Any) -> Any:
            if len(args) == 1 and callable(args[0]) and not kwargs:
                return args[0]
            return lambda f: f
        return identity
    from numba import njit

    return njit


@functools.cache
def twin(module_name: str) -> ModuleType:
    """The interpreted twin of a kernel module: its file executed again under another name (njit: identity)."""
    spec = importlib.util.find_spec(module_name)
    assert spec is not None and spec.origin is not None
    twin_spec = importlib.util.spec_from_file_location(module_name + TWIN_SUFFIX, spec.origin)
    assert twin_spec is not None and twin_spec.loader is not None
    module = importlib.util.module_from_spec(twin_spec)
    twin_spec.loader.exec_module(module)
    return module


def _mode() -> str:
    return os.environ.get("D2C_JIT", "auto").strip().lower()


def is_cached(func: Callable, signature: Any) -> bool:
    """Whether numba's on-disk cache holds ``func`` (a plain function, the twin's) compiled for ``signature``."""
    from numba.core.caching import FunctionCache
    from numba.core.registry import cpu_target

    # The index only (what numba's own lookup reads first), not the compiled code: loading that here
    # and again in the dispatcher would double the cost of a warm start.
    cache = FunctionCache(func)
    key = cache._index_key(signature, cpu_target.target_context.codegen())
    return key in cache._cache_file._load_index()


def register(module: str, is_cached: Callable[[], bool], load: Callable[[], Any]) -> None:
    """A module that owns compiled kernels says how to tell whether numba's cache holds them and how to load
    (or compile) them; ``module`` is what the background process imports to compile them."""
    if all(m != module for m, _, _ in _kernels):
        _kernels.append((module, is_cached, load))


def cache_is_warm() -> bool:
    """Whether every registered kernel loads from numba's cache (True too if that cannot be told)."""
    global _last_probe
    now = time.monotonic()
    if now - _last_probe[0] < _REPROBE_SECONDS:
        return _last_probe[1]
    try:
        warm = all(probe() for _, probe, _ in _kernels)
    except Exception:  # noqa: BLE001 (numba internals changed: behave as before, compile in the foreground)
        warm = True
    _last_probe = (now, warm)
    return warm


def problem_size(horizon: int, nx: int, nu: int) -> int:
    """The size :func:`use_compiled` decides on: T (nx + nu)^2, what a backward pass's work grows with."""
    return horizon * (nx + nu) ** 2


def use_compiled(size: int) -> bool:
    """Whether a problem of this size (T (nx + nu)^2) runs the compiled kernels; starts the background compile
    when it does not."""
    global _compiled_in_use
    mode = _mode()  # read on every call: tests switch it
    if mode == "interpret":
        return False
    if _compiled_in_use:
        return True
    if mode == "compile" or size > SMALL or cache_is_warm():
        _compiled_in_use = True
        return True
    start_background_compile()
    return False


def prepare(size: int) -> bool:
    """Load (or compile) the registered kernels now if a problem of this size runs compiled, so that a timed
    stage does not include it; whether it does."""
    if not use_compiled(size):
        return False
    for _, _, load in list(_kernels):
        load()
    return True


def start_background_compile() -> None:
    """Start ``python -m d2c._jit`` (compile every kernel into the cache), unless this process already did."""
    global _background
    if _background is not None:
        return
    try:
        _background = subprocess.Popen(
            [sys.executable, "-m", "d2c._jit", *(m for m, _, _ in _kernels)], stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True,
            env=dict(os.environ, D2C_JIT="compile"))
    except OSError:
        _background = None  # no process to spare: the next large problem compiles in the foreground


def _lock_path() -> str:
    """The lock of the background compile into the cache this process uses: numba's ``NUMBA_CACHE_DIR`` if
    set, else the ``__pycache__`` next to this installation's kernels. One lock per user would let a compile
    into one cache (another installation, another ``NUMBA_CACHE_DIR``) turn away the compile into another,
    whose cache then stays cold for as long as the first runs."""
    cache = os.environ.get("NUMBA_CACHE_DIR") or os.path.dirname(os.path.abspath(__file__))
    key = hashlib.sha256(os.path.abspath(cache).encode()).hexdigest()[:16]
    user = os.getuid() if hasattr(os, "getuid") else 0
    return os.path.join(tempfile.gettempdir(), f"d2c-jit-{user}-{key}.lock")


def _compile_all(modules: list[str]) -> int:
    """The background process: compile (or load) the kernels of these modules, one such process at a time."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): compile anyway, numba's cache writes are atomic
        fcntl = None
    with open(_lock_path(), "a") as lock:
        if fcntl is not None:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return 0  # another process is compiling them
        for name in modules:
            importlib.import_module(name)  # it registers its kernels (the parent's own list)
        for _, _, load in list(_kernels):
            load()
    return 0


if __name__ == "__main__":
    # run as a script this module is __main__; the kernel modules register with the package's d2c._jit
    from d2c import _jit

    raise SystemExit(_jit._compile_all(sys.argv[1:]))
