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

So :class:`ThreadedRollout` spreads a batch over threads, the calling thread
one of them, each running ``nthread=0`` rollouts on chunks of it into views of
one output array. The bindings release the GIL while they step, so the threads
run in parallel as the bindings' pool does. Every trajectory starts from its own
initial state with a zero warmstart, as in the bindings' pool, so how the batch
is chunked does not change a bit of the result.

What a call costs beyond the physics matters on the short tasks, whose
identifications are batches of a few hundred physics steps: so the calling
thread works instead of waiting (one thread fewer to wake), a chunk holds at
least ``MIN_CHUNK_STEPS`` physics steps, and the bindings' per-call checks are
skipped (the arrays are built here with the shapes those calls need).
Measurements: docs/design-ilqr.md, "The rollout threads' own cost".
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import mujoco
import mujoco.rollout
import numpy as np

CHUNKS_PER_THREAD = 4  # a few chunks per thread even out uneven trajectories
MIN_CHUNK_STEPS = 512  # physics steps per chunk at least: each chunk costs tens of microseconds of Python


class ThreadedRollout:
    """``nthread`` threads for :meth:`rollout`: the calling one and a pool of ``nthread - 1`` (started on first
    use; :meth:`close` ends it)."""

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
        (n, nstep, nstate) and (n, nstep, nsensordata); ``datas`` holds one MjData of ``model`` per thread.

        Raises:
            ValueError: initial_state is not (n, nstate) or control not (n, nstep, nu).
            mujoco.FatalError: MuJoCo raised an error in one of the trajectories
                (the first one seen; the threads take no new chunk after it).
        """
        nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        initial_state = np.ascontiguousarray(initial_state, dtype=float)
        control = np.ascontiguousarray(control, dtype=float)
        if control.ndim != 3 or control.shape[2] != model.nu or initial_state.shape != (control.shape[0], nstate):
            # (checked here: the bindings' own checks are skipped below)
            raise ValueError(f"rollout needs initial states (n, {nstate}) and controls (n, nstep, {model.nu}); "
                             f"got {initial_state.shape} and {control.shape}")
        n, nstep = control.shape[:2]
        state = np.empty((n, nstep, nstate))
        sensordata = np.empty((n, nstep, model.nsensordata))
        if n == 0 or nstep == 0:
            return state, sensordata
        workers = max(1, min(self.nthread, len(datas), n))
        nchunks = min(n, workers * CHUNKS_PER_THREAD, max(workers, n * nstep // MIN_CHUNK_STEPS))
        bounds = np.linspace(0, n, nchunks + 1).astype(int).tolist()
        chunks = iter(zip(bounds[:-1], bounds[1:]))
        models = [model] * max(b - a for a, b in zip(bounds[:-1], bounds[1:]))  # the bindings want one per trajectory
        lock, failed = threading.Lock(), threading.Event()

        def work(k: int) -> None:
            try:
                while not failed.is_set():
                    with lock:
                        chunk = next(chunks, None)
                    if chunk is None:
                        return
                    a, b = chunk
                    self._rollouts[k].rollout(models[:b - a], [datas[k]], initial_state[a:b], control[a:b],
                                              nstep=nstep, initial_warmstart=None, state=state[a:b],
                                              sensordata=sensordata[a:b], chunk_size=None, skip_checks=True)
            except BaseException:
                failed.set()
                raise

        if workers == 1:
            work(0)
            return state, sensordata
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.nthread - 1, thread_name_prefix="d2c-rollout")
        futures = [self._executor.submit(work, k) for k in range(1, workers)]
        try:
            work(0)
        finally:  # every thread done before the arrays (or an error) are handed on
            for f in futures:
                f.exception()
        for f in futures:
            f.result()
        return state, sensordata
