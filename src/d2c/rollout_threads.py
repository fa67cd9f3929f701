"""``mujoco.rollout`` on threads of d2c's own, where a MuJoCo error raises.

``mujoco.rollout.Rollout(nthread=n)`` with n > 0 steps in C++ threads of the
bindings that install no MuJoCo error handler: a MuJoCo *error* there (e.g.
"mj_stackAlloc: out of memory" of a model whose ``<size memory>`` is too small
for its contacts) reaches MuJoCo's default handler, which prints the message,
appends it to MUJOCO_LOG.TXT in the working directory and calls ``exit(1)``.
The process ends mid-training, with no message of d2c's and no cleanup (a
fresh run's folder and lock file stay behind). With ``nthread=0`` a rollout
runs on the calling thread inside the bindings' own guard (``setjmp`` and a
thread-local handler) and raises ``mujoco.FatalError`` instead.

So :class:`ThreadedRollout` spreads a batch over Python threads, each running
``nthread=0`` rollouts on chunks of it into views of one output array. The
bindings release the GIL while they step, so the threads run in parallel as the
bindings' pool does (measured: the same time on swimmer6, 2 threads). Every
trajectory starts from its own initial state with a zero warmstart, as in the
bindings' pool, so how the batch is chunked does not change a bit of the result.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import mujoco
import mujoco.rollout
import numpy as np

CHUNKS_PER_THREAD = 4  # a few chunks per thread even out uneven trajectories


class ThreadedRollout:
    """A pool of ``nthread`` threads for :meth:`rollout` (started on first use; :meth:`close` ends it)."""

    def __init__(self, nthread: int) -> None:
        self.nthread = int(nthread)
        self._executor: ThreadPoolExecutor | None = None
        self._rollouts = [mujoco.rollout.Rollout(nthread=0) for _ in range(self.nthread)]

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def rollout(self, model: mujoco.MjModel, datas: list[mujoco.MjData], initial_state: np.ndarray,
                control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As ``mujoco.rollout.Rollout.rollout(model, datas, initial_state, control)``: (state, sensordata),
        (n, nstep, nstate) and (n, nstep, nsensordata); ``datas`` holds one MjData per thread.

        Raises:
            mujoco.FatalError: MuJoCo raised an error in one of the trajectories
                (the first one seen; the threads take no new chunk after it).
        """
        initial_state = np.ascontiguousarray(initial_state, dtype=float)
        control = np.ascontiguousarray(control, dtype=float)
        n, nstep = control.shape[:2]
        state = np.empty((n, nstep, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
        sensordata = np.empty((n, nstep, model.nsensordata))
        workers = max(1, min(self.nthread, len(datas), n))
        bounds = np.linspace(0, n, min(n, workers * CHUNKS_PER_THREAD) + 1).astype(int)
        chunks = iter(zip(bounds[:-1], bounds[1:]))
        lock, failed = threading.Lock(), threading.Event()

        def work(k: int) -> None:
            while not failed.is_set():
                with lock:
                    chunk = next(chunks, None)
                if chunk is None:
                    return
                a, b = chunk
                try:
                    self._rollouts[k].rollout(model, datas[k], initial_state[a:b], control[a:b],
                                              state=state[a:b], sensordata=sensordata[a:b], skip_checks=False)
                except BaseException:
                    failed.set()
                    raise

        if n == 0:
            return state, sensordata
        if workers == 1:
            work(0)
            return state, sensordata
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.nthread, thread_name_prefix="d2c-rollout")
        futures = [self._executor.submit(work, k) for k in range(workers)]
        for f in futures:  # every thread done before the arrays (or an error) are handed on
            f.exception()
        for f in futures:
            f.result()
        return state, sensordata
