"""One sweep job, as it runs inside a Ray worker: ``d2c train`` and ``d2c evaluate`` with the sweep's options.

:func:`run_job` calls what the two commands call (:func:`d2c.train.train_to_dir`,
:func:`d2c.rundir.load`, :func:`d2c.evaluate.evaluate`) with the same
arguments, so the run directory is the one those commands write.

- **Threads.** The job has ``threads`` CPUs (its Ray ``num_cpus``): MuJoCo's
  rollout threads, numba's thread pool and BLAS are all capped to that, so jobs
  side by side do not oversubscribe the node. Results do not depend on it.
- **The task** arrives as text (standalone XML + task dictionary, see
  :class:`d2c.sweep.spec.TaskRef`) and is rebuilt here; its fingerprint must
  match the driver's, so a node with another MuJoCo cannot silently train
  another model. No MjModel is ever pickled.
- **Where it writes.** If this node sees the sweep folder (same machine, or a
  shared file system: ``DIR/.sweep-id`` holds the sweep's token), straight into
  ``DIR/runs/<job>/``, checkpoints included, so a retry or a rerun resumes. If
  not, into a node-local folder, and the finished files travel back in the
  result for the driver to publish (a retry on another node starts over).
- **One writer.** ``DIR/runs/.<job>.job.lock`` (flock) keeps a worker of an earlier,
  killed driver from training the same job twice; the lock dies with its process. It is not
  the run directory's own lock (``.<job>.lock``), which train_to_dir takes inside it.
- **Log.** ``DIR/runs/<job>.log`` gets one JSON line per event (start with pid,
  node and the checkpoint it resumes from; trained; evaluated; failed; end).

A failure of the job itself (bad option for this task, diverging simulation...)
is returned as a one-line ``error``, never raised, so Ray does not retry it; a
dying worker process is retried by Ray (``max_retries``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

from d2c import rundir
from d2c.sweep.spec import SweepError

SWEEP_ID_FILE = ".sweep-id"
RUNS_DIR = "runs"
# How long a job waits for the lock of a worker that outlives its killed driver.
LOCK_WAIT_SECONDS = 120.0


def run_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one job (``spec``: see :func:`d2c.sweep.runner.job_spec`) and return its record."""
    t0 = time.perf_counter()
    name = spec["name"]
    record: dict[str, Any] = {"name": name, "status": "failed", "error": None, "node": socket.gethostname(),
                              "pid": os.getpid(), "train_seconds": 0.0, "evaluate_seconds": 0.0}
    log: JobLog | None = None
    try:
        shared = sees_sweep_dir(spec["out"], spec["token"])
        runs = Path(spec["out"]) / RUNS_DIR if shared else Path(tempfile.gettempdir()) / f"d2c-sweep-{spec['token']}"
        run = runs / name
        record["shared"] = shared
        runs.mkdir(parents=True, exist_ok=True)
        log = JobLog(runs / f"{name}.log")
        with _capped(spec["threads"]), job_lock(runs / f".{name}.job.lock", run) as waited:
            t0 += waited  # a job's time is its own work, not the wait for an earlier worker
            record["lock_wait_seconds"] = waited
            record["threads_used"] = _threads_now()
            if not shared and spec.get("files"):
                publish_files(spec["files"], run)  # a finished run to evaluate again, sent by the driver
            ckpt = rundir.checkpoint_path(run)
            log.event("start", resume=ckpt.is_file(), finished=rundir.is_finished(run))
            if not rundir.is_finished(run):
                record["train_seconds"] = _train(spec, run)
                log.event("trained", seconds=record["train_seconds"])
            if spec["evaluate"] is not None and not evaluation_matches(run, spec["evaluate"]):
                record["evaluate_seconds"] = _evaluate(spec, run)
                log.event("evaluated", seconds=record["evaluate_seconds"])
        if not shared:
            record["files"] = {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}
            _remove_local(runs, name)
        record["status"] = "finished"
    except Exception as exc:
        record["error"] = one_line(exc)
        if log is not None:
            log.event("failed", error=record["error"])
    record["seconds"] = time.perf_counter() - t0
    record["numba"] = numba_cache_stats()
    record["ray_node"] = _ray_node()
    if log is not None and (record.get("shared") or record["status"] != "finished"):
        log.event("end", status=record["status"], seconds=record["seconds"])
    return record


def _remove_local(runs: Path, name: str) -> None:
    """Drop a node-local job (its files travel in the result); a failed one stays, to resume on a retry here."""
    shutil.rmtree(runs / name, ignore_errors=True)
    for leftover in (runs / f"{name}.log", runs / f".{name}.job.lock"):
        leftover.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        runs.rmdir()  # the last job of this sweep on this node


def _train(spec: dict[str, Any], run: Path) -> float:
    """``d2c train TASK --out RUN [--resume] ...`` (resume if RUN holds a checkpoint)."""
    from d2c.train import TrainConfig, train_to_dir

    t0 = time.perf_counter()
    task = rebuild_task(spec["task"])
    config = TrainConfig(**spec["config"])
    resume = rundir.checkpoint_path(run).is_file()
    result = train_to_dir(task, config, run, resume=resume, checkpoint_seconds=spec["checkpoint_seconds"])
    if spec["train_plot"]:
        from d2c.plots import plot_cost_history

        plot_cost_history(result.summary["cost_history"], rundir.cost_plot_path(run),
                          title=f"{task.name}: D2C open-loop cost ({config.method})")
    return time.perf_counter() - t0


def _evaluate(spec: dict[str, Any], run: Path) -> float:
    """``d2c evaluate RUN --noise ... --runs ... --seed ... --threads ...`` (and ``--plot``)."""
    import numpy as np

    from d2c import fileio
    from d2c.evaluate import evaluate
    from d2c.system import MujocoSystem

    t0 = time.perf_counter()
    ev = spec["evaluate"]
    policy, task, _ = rundir.load(run)
    with MujocoSystem(policy.model, policy.substeps, nthread=spec["threads"]) as system:
        res = evaluate(system, policy, task.cost, task.x0, np.asarray(ev["levels"], dtype=float), ev["runs"],
                       ev["seed"])
    fileio.write_json(rundir.evaluation_path(run), res)
    if ev["plot"]:
        from d2c.plots import noise_curve, plot_noise

        curves = {"D2C closed loop": noise_curve(res, "closed_loop"), "D2C open loop": noise_curve(res, "open_loop")}
        plot_noise(curves, rundir.noise_plot_path(run), title=f"{task.name}: terminal error vs process noise",
                   runs=ev["runs"])
    return time.perf_counter() - t0


def rebuild_task(payload: dict[str, Any]):
    """The Task of a :meth:`TaskRef.payload`, checked against the driver's fingerprint."""
    import mujoco

    from d2c.task import build_task

    task = build_task(mujoco.MjSpec.from_string(payload["xml"]), dict(payload["config"]), name=payload["name"],
                      where=payload["arg"])
    if rundir.task_fingerprint(task) != payload["fingerprint"]:
        raise SweepError(f"{payload['arg']}: the task rebuilt on this node differs from the driver's "
                         f"(mujoco {mujoco.__version__} here); install the same d2c and mujoco on every node")
    return task


def evaluation_matches(run: Path, ev: dict[str, Any]) -> bool:
    """True if RUN's evaluation.json was made with these noise levels, runs and seed."""
    try:
        res = json.loads(rundir.evaluation_path(run).read_text())
        return (res["runs"] == ev["runs"] and res["seed"] == ev["seed"]
                and [e["noise"] for e in res["levels"]] == list(ev["levels"]))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def sees_sweep_dir(out: str, token: str) -> bool:
    try:
        return (Path(out) / SWEEP_ID_FILE).read_text().strip() == token
    except OSError:
        return False


def publish_files(files: dict[str, bytes], run: Path) -> None:
    """Write a run directory from its files' bytes, atomically (as :func:`d2c.rundir.write` does)."""
    from d2c import fileio

    run.parent.mkdir(parents=True, exist_ok=True)
    staging = fileio.make_staging_dir(run)
    try:
        for fname, data in files.items():
            fileio.write_bytes(staging / fname, data)
        fileio.publish_dir(staging, run)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


class JobLog:
    """Append-only JSON lines, one per event; small appends, so lines never interleave."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def event(self, event: str, **fields: Any) -> None:
        line = json.dumps({"event": event, "time": time.time(), "pid": os.getpid(), "node": socket.gethostname(),
                           **fields})
        with open(self.path, "a") as f:
            f.write(line + "\n")


def read_log(path: Path) -> list[dict[str, Any]]:
    """The events of a job log (a torn last line, from a killed process, is skipped)."""
    events = []
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return []
    for line in lines:
        try:
            events.append(json.loads(line))
        except ValueError:
            continue
    return events


@contextlib.contextmanager
def job_lock(path: Path, run: Path, wait: float = LOCK_WAIT_SECONDS) -> Iterator[float]:
    """Hold an exclusive flock on ``path``, waiting up to ``wait`` s for another holder; yields the seconds waited."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: no flock; one driver at a time is the rule there
        yield 0.0
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        start = time.monotonic()
        end = start + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    raise SweepError(f"another process has been working on {run} for over {wait:.0f} s "
                                     "(a worker of an earlier sweep?); stop it, then rerun the sweep") from None
                time.sleep(0.2)
        yield time.monotonic() - start
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def _capped(threads: int) -> Iterator[None]:
    """numba's thread pool and BLAS capped to the job's CPUs (MuJoCo's threads are the config's)."""
    import numba
    from threadpoolctl import threadpool_limits

    from d2c import _numba_threads

    _numba_threads.launch()
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        with threadpool_limits(limits=int(threads)):
            yield
    finally:
        numba.set_num_threads(previous)


def _threads_now() -> dict[str, int]:
    """numba's and BLAS's thread caps as the job sees them (a record that the caps hold)."""
    import numba
    from threadpoolctl import threadpool_info

    blas = [p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"]
    return {"numba": numba.get_num_threads(), "blas": max(blas, default=0)}


def numba_cache_stats() -> dict[str, Any]:
    """How d2c's numba kernels got into this process so far: loaded from the on-disk cache, or compiled."""
    from numba.core.registry import CPUDispatcher

    hits = misses = 0
    where = None
    # only what the job loaded: importing the kernels here would compile them after a job that ran
    # them interpreted (d2c._jit)
    for mod in filter(None, (sys.modules.get("d2c._lqr_kernels"), sys.modules.get("d2c.feedback_rollout"))):
        for obj in vars(mod).values():
            if isinstance(obj, CPUDispatcher):
                hits += sum(obj.stats.cache_hits.values())
                misses += sum(obj.stats.cache_misses.values())
                where = where or obj.stats.cache_path
    return {"cache_hits": hits, "compiled": misses, "cache_dir": where}


def _ray_node() -> str | None:
    """The Ray node id this job ran on (None outside Ray); hostnames can repeat, node ids do not."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # noqa: BLE001 - any Ray trouble only costs this field
        return None


def one_line(exc: BaseException) -> str:
    """The one-line message ``d2c train`` would print for ``exc`` (without the ``d2c: error:`` prefix)."""
    from d2c.system import SimulationDiverged
    from d2c.train import TrainError

    text = str(exc).strip()
    msg = text.splitlines()[0] if text else type(exc).__name__
    if not isinstance(exc, (ValueError, OSError, TrainError, SimulationDiverged)):
        msg = f"{type(exc).__name__}: {msg} (unexpected; rerun the job's command with D2C_DEBUG=1 and report it)"
    return msg
