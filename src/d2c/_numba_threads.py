"""Numba's thread pool, started with OpenMP threads that sleep when a parallel region ends.

d2c's one parallel kernel is the compiled closed loop (:mod:`d2c.feedback_rollout`). With numba's
``omp`` threading layer, libgomp lets a pool thread spin for 300,000 rounds (milliseconds) after
every parallel region before it sleeps. d2c's one-step rollouts run on Python threads
(:mod:`d2c.rollout_threads`) right after a closed loop (an identification after the line search),
so on a small machine the spinning threads took their cores: on 2 cores the cart-pole's one-step
rollouts ran at 6.7 us per physics step instead of 3.5 (docs/design-ilqr.md, "Numba's threads
that spin"). The OpenMP runtime reads its variables once, when it loads, i.e. when numba starts
its threading layer: :func:`launch` starts it with ``OMP_WAIT_POLICY=PASSIVE`` in the environment
and then puts the environment back as it was. A user's own choice (any of :data:`CHOSEN` set)
is left alone, as is a pool that something else started first.
"""

from __future__ import annotations

import os
import threading

ENVIRONMENT = {"OMP_WAIT_POLICY": "PASSIVE"}
CHOSEN = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")

_lock = threading.Lock()
_launched = False


def launch() -> None:
    """Start numba's threading layer, once per process (later calls return at once)."""
    global _launched
    if _launched:
        return
    with _lock:
        if _launched:
            return
        added = {} if any(k in os.environ for k in CHOSEN) else dict(ENVIRONMENT)
        os.environ.update(added)
        try:
            import numba

            numba.get_num_threads()  # starts the threading layer (and loads the OpenMP runtime)
        finally:
            for key in added:
                os.environ.pop(key, None)
            _launched = True
