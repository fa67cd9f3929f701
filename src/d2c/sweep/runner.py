"""The sweep's driver (``d2c sweep``): plan, run the jobs on Ray, record them in ``DIR/sweep.json``.

1. Check the sweep file (:func:`d2c.sweep.spec.load_sweep`) and ``--out``, and
   plan: a job whose run directory is finished (and evaluated with the same
   settings, if ``[evaluate]``) is skipped; one holding a checkpoint resumes;
   the rest start. A finished run trained with other options or on a changed
   task is refused, not reused. All of this before Ray starts.
2. Ray: a running cluster (``--address`` or ``RAY_ADDRESS``) or a local
   instance. One Ray task per job with ``num_cpus`` = the job's threads and
   ``max_retries``, so the job of a lost worker runs again (and resumes from
   its checkpoint where the new worker sees ``DIR``).
3. After every finished job ``DIR/sweep.json`` is rewritten (atomically), so a
   killed driver leaves a true record; at the end ``DIR/sweep.md`` and the noise
   figures (:mod:`d2c.sweep.report`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import sys
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from d2c import fileio, rundir
from d2c.sweep.job import RUNS_DIR, SWEEP_ID_FILE, evaluation_matches, one_line, publish_files, run_job
from d2c.sweep.spec import Job, Sweep, SweepError, load_sweep

FORMAT = 1
SWEEP_JSON = "sweep.json"
# Ray runs the job of a worker that died this many more times (the job itself never raises).
RETRIES = 3
_FREE = {"task", "threads"}  # config fields that do not change a result (as in d2c.train)


def main(sweep_file: str | Path, out: str | Path, address: str | None = None, cpus: int | None = None,
         quiet: bool = False) -> int:
    """``d2c sweep``: run the sweep; print a summary; exit code 1 if a job failed (0 otherwise)."""
    sweep = load_sweep(sweep_file)
    data = run_sweep(sweep, out, address=address, cpus=cpus, quiet=quiet)
    out = Path(out)
    c = data["counts"]
    print(f"{len(data['jobs'])} jobs: {c['finished']} finished ({c['reused']} already were), {c['failed']} failed; "
          f"wall {data['wall_seconds']:.1f} s, job times sum to {data['job_seconds']:.1f} s -> {out / 'sweep.md'}")
    if c["failed"]:
        first = next(j for j in data["jobs"] if j["status"] == "failed")
        print(f"d2c: error: {c['failed']} of {len(data['jobs'])} jobs failed "
              f"(first: {first['name']}: {first['error']}); "
              f"see {out / SWEEP_JSON}, fix the cause and rerun the same command (finished jobs are kept)",
              file=sys.stderr)
        return 1
    return 0


def require_ray():
    try:
        import ray
    except ImportError:
        raise SweepError('d2c sweep runs its jobs on Ray, which is not installed; '
                         'pip install "d2c[distributed]"') from None
    return ray


# ------------------------------------------------------------------- planning
def check_out_dir(out: Path) -> None:
    """``--out`` must be new, empty, or a sweep folder (holding ``.sweep-id``); nothing is written here."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file; give a directory path")
    if out.is_dir() and any(out.iterdir()) and not (out / SWEEP_ID_FILE).is_file():
        raise SweepError(f"--out {out} exists and is not a d2c sweep folder; choose a new or empty folder")


def _config_dict(job: Job, sweep: Sweep) -> dict[str, Any]:
    return {k: v for k, v in asdict(job.config(sweep.train)).items() if k not in _FREE}


def plan(sweep: Sweep, out: Path) -> dict[str, str]:
    """Job name -> "finished", "evaluate" (trained, evaluation missing or other settings), "resume" or "train"."""
    states = {}
    for job in sweep.jobs:
        run = out / RUNS_DIR / job.name
        if rundir.is_finished(run):
            _check_reusable(run, job, sweep)
            ok = sweep.evaluate is None or evaluation_matches(run, asdict(sweep.evaluate))
            states[job.name] = "finished" if ok else "evaluate"
        else:
            states[job.name] = "resume" if rundir.checkpoint_path(run).is_file() else "train"
    return states


def _check_reusable(run: Path, job: Job, sweep: Sweep) -> None:
    fix = f"give a new --out, or delete {run} to train it again"
    task = rundir.load_task(run)
    if rundir.task_fingerprint(task) != job.task.fingerprint:
        raise SweepError(f"{run} was trained on another version of task {job.task.given!r} (the task or its model "
                         f"changed); {fix}")
    summary = json.loads((run / rundir.SUMMARY_FILE).read_text())
    saved = {k: v for k, v in summary.get("config", {}).items() if k not in _FREE}
    now = _config_dict(job, sweep)
    for k in sorted(set(saved) | set(now)):
        if saved.get(k) != now.get(k):
            raise SweepError(f"{run} was trained with {k} = {saved.get(k)!r}, the sweep file now says "
                             f"{now.get(k)!r}; {fix}")


def job_spec(job: Job, sweep: Sweep, out: Path, token: str, state: str) -> dict[str, Any]:
    """What one Ray task gets (plain data; see :func:`d2c.sweep.job.run_job`)."""
    ev = sweep.evaluate
    files = None
    if state == "evaluate":  # for a node that does not see DIR: the run to evaluate travels along
        run = out / RUNS_DIR / job.name
        files = {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}
    return {"name": job.name, "task": job.task.payload(), "config": asdict(job.config(sweep.train)),
            "threads": sweep.train.threads, "checkpoint_seconds": sweep.train.checkpoint_seconds,
            "train_plot": sweep.train.plot, "out": str(out), "token": token, "files": files,
            "evaluate": None if ev is None else {"levels": ev.levels, "runs": ev.runs, "seed": ev.seed,
                                                 "plot": ev.plot}}


def _prepare_out(out: Path) -> str:
    """Create DIR, DIR/runs and the sweep's token (kept across reruns)."""
    (out / RUNS_DIR).mkdir(parents=True, exist_ok=True)
    ident = out / SWEEP_ID_FILE
    if not ident.is_file():
        fileio.write_text(ident, secrets.token_hex(8) + "\n")
    return ident.read_text().strip()


# ------------------------------------------------------------------- records
def _record(job: Job, sweep: Sweep, out: Path, status: str, result: dict[str, Any] | None = None,
            previous: dict[str, Any] | None = None) -> dict[str, Any]:
    run = out / RUNS_DIR / job.name
    rec: dict[str, Any] = {"name": job.name, "task": job.task.name, "method": job.method, "seed": job.seed,
                           "status": status, "error": None, "run_dir": f"{RUNS_DIR}/{job.name}",
                           "commands": job.commands(sweep.train, sweep.evaluate, run), "reused": False}
    timing = ("seconds", "train_seconds", "evaluate_seconds", "node", "ray_node", "pid", "shared", "numba",
              "lock_wait_seconds", "threads_used")
    if result is not None:
        rec["error"] = result.get("error")
        rec.update({k: result.get(k) for k in timing})
    elif status == "finished":  # finished by an earlier invocation: its timing, if that one recorded it
        rec["reused"] = True
        rec.update({k: (previous or {}).get(k) for k in timing})
    if status == "finished":
        summary = fileio.read_json_or_none(run / rundir.SUMMARY_FILE) or {}
        summary.pop("cost_history", None)  # it stays in the run's summary.json
        rec["summary"] = summary
        rec["evaluation"] = fileio.read_json_or_none(rundir.evaluation_path(run)) if sweep.evaluate is not None else None
    return rec


def _document(sweep: Sweep, out: Path, records: dict[str, dict], session: dict[str, Any]) -> dict[str, Any]:
    jobs = list(records.values())
    counts = {s: sum(j["status"] == s for j in jobs) for s in ("finished", "failed", "pending")}
    counts["reused"] = sum(bool(j.get("reused")) for j in jobs)
    run_now = [j for j in jobs if not j.get("reused") and j.get("seconds") is not None]
    job_seconds = float(sum(j["seconds"] for j in run_now))
    wall = time.perf_counter() - session["t0"]
    now = {"started": session["started"], "wall_seconds": wall, "job_seconds": job_seconds, "jobs_run": len(run_now),
           "address": session["address"], "cluster_cpus": session.get("cluster_cpus")}
    return {"format": FORMAT, **sweep.to_json(), "out": str(out), **now,
            "speedup": job_seconds / wall if wall > 0 and run_now else None, "counts": counts,
            "invocations": session["history"] + [now], "jobs": jobs}


# ------------------------------------------------------------------- running
def run_sweep(sweep: Sweep, out: str | Path, *, address: str | None = None, cpus: int | None = None,
              quiet: bool = False) -> dict[str, Any]:
    """Run every unfinished job of ``sweep`` into ``out``; returns the sweep.json document."""
    out = Path(out).absolute()
    check_out_dir(out)
    address = address or os.environ.get("RAY_ADDRESS") or None
    if cpus is not None and cpus < 1:
        raise SweepError(f"--cpus must be >= 1, got {cpus}")
    if cpus is not None and address is not None:
        raise SweepError("--cpus sizes a local Ray instance; a cluster has the CPUs its nodes were started with")
    if cpus is not None and cpus < sweep.train.threads:
        raise SweepError(f"--cpus {cpus} is fewer than [train] threads = {sweep.train.threads}, the CPUs of one job")
    states = plan(sweep, out)
    todo = [j for j in sweep.jobs if states[j.name] != "finished"]
    if address is None:
        # A local instance stays on loopback: without this (read when ray is imported)
        # Ray binds its ports on the machine's network address.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        # Ray's memory monitor kills workers when the whole machine is at 95 % memory, whoever
        # uses it: on a shared machine it killed these ~100 MB jobs over and over (measured)
        # while another user's process held 21 GB. The kernel's OOM killer still guards.
        os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")
    ray = require_ray() if todo else None
    old = fileio.read_json_or_none(out / SWEEP_JSON) or {}
    previous = {j.get("name"): j for j in old.get("jobs", []) if isinstance(j, dict)}
    session: dict[str, Any] = {"t0": time.perf_counter(), "started": datetime.now(timezone.utc).isoformat(),
                               "address": address or "local", "history": list(old.get("invocations", []))}
    records = {j.name: _record(j, sweep, out, "finished" if states[j.name] == "finished" else "pending",
                               previous=previous.get(j.name)) for j in sweep.jobs}

    def save() -> dict[str, Any]:
        doc = _document(sweep, out, records, session)
        fileio.write_json(out / SWEEP_JSON, doc)
        return doc

    if todo:
        with ray_session(ray, address, cpus, sweep.train.threads) as cluster_cpus:
            session["cluster_cpus"] = cluster_cpus
            token = _prepare_out(out)  # only now: a refused start leaves no folder behind
            specs = {j.name: job_spec(j, sweep, out, token, states[j.name]) for j in todo}
            _execute(ray, sweep, out, todo, specs, records, save, quiet)
    doc = save()
    from d2c.sweep.report import write_report

    write_report(doc, out)
    return doc


def _execute(ray, sweep: Sweep, out: Path, todo: list[Job], specs: dict[str, dict], records: dict[str, dict],
             save, quiet: bool) -> None:
    """Submit one Ray task per job and record each as it ends (any order)."""
    from tqdm import tqdm

    from d2c.train import Interrupted

    remote = ray.remote(run_job).options(num_cpus=sweep.train.threads, max_retries=RETRIES, retry_exceptions=False)
    pending = {remote.remote(specs[j.name]): j for j in todo}
    total = len(records)
    bar = tqdm(total=total, initial=total - len(todo), unit="job", desc="sweep", disable=quiet, file=sys.stderr,
               dynamic_ncols=True)
    failed = 0
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                job = pending.pop(ref)
                result = _result(ray, ref, job)
                if result["status"] == "finished" and result.get("files"):
                    publish_files(result.pop("files"), out / RUNS_DIR / job.name)
                records[job.name] = _record(job, sweep, out, result["status"], result=result)
                failed += result["status"] == "failed"
                save()
                bar.set_postfix_str(f"{failed} failed, last {job.name}", refresh=False)
                bar.update(1)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        save()
        raise Interrupted(f"interrupted; finished jobs are kept in {out}, rerun the same command to go on "
                          "(interrupted jobs resume from their checkpoints)") from None
    finally:
        bar.close()


def _result(ray, ref, job: Job) -> dict[str, Any]:
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:  # raised outside run_job's guard, e.g. d2c missing on the node
        cause = getattr(exc, "cause", None)
        msg = one_line(cause) if isinstance(cause, BaseException) else _first_line(exc)
        return {"name": job.name, "status": "failed", "error": f"the Ray task failed: {msg}"}
    except ray.exceptions.RayError as exc:  # the worker or its node died RETRIES + 1 times
        return {"name": job.name, "status": "failed",
                "error": f"its worker was lost {RETRIES + 1} times ({_first_line(exc)}); rerun the sweep to retry it"}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _preflight(address: str, where: str) -> None:
    """Fail fast when nothing listens at the address: ray.init retries a dead one for many minutes."""
    import socket

    try:  # the host:port ray.init will dial (Ray rewrites "auto", RAY_ADDRESS and localhost)
        from ray._private.services import canonicalize_bootstrap_address

        target = canonicalize_bootstrap_address(address) or address
    except Exception as exc:  # noqa: BLE001 - e.g. "auto" with no cluster running here
        raise SweepError(f"cannot {where}: {_first_line(exc)}; start it with 'ray start --head' "
                         "or give its address") from None
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        return  # not host:port (e.g. ray://...): leave it to ray.init
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as exc:
        raise SweepError(f"cannot {where}: nothing answers at {target} ({exc.strerror or exc}); start the cluster "
                         "('ray start --head' on its head node) or check the address") from None


@contextlib.contextmanager
def ray_session(ray, address: str | None, cpus: int | None, threads: int) -> Iterator[float]:
    """ray.init (a local instance, or the cluster at ``address``), checked to fit a job; yields the cluster's CPUs."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network at run time
    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    # numba's cache: the kernels cache next to the installed package by default, which
    # every worker of a node shares; a NUMBA_CACHE_DIR of the driver goes to the workers too.
    env = {k: os.environ[k] for k in ("NUMBA_CACHE_DIR",) if k in os.environ}
    if env:
        kwargs["runtime_env"] = {"env_vars": env}
    if address is None:
        kwargs.update(address="local", num_cpus=cpus or os.cpu_count() or 1, include_dashboard=False)
        where = "start a local Ray instance"
        hint = "see the Ray message above the traceback with D2C_DEBUG=1"
    else:
        kwargs["address"] = address
        where = f"connect to the Ray cluster at {address}"
        hint = ("check the address ('ray status' on the head node) and that this machine has the cluster's "
                "token (~/.ray/auth_token, or RAY_AUTH_TOKEN_PATH)")
        _preflight(address, where)
    try:
        ray.init(**kwargs)
    except Exception as exc:
        raise SweepError(f"cannot {where}: {_first_line(exc)}; {hint}") from None
    try:
        alive = [n for n in ray.nodes() if n.get("Alive")]
        largest = max((n.get("Resources", {}).get("CPU", 0.0) for n in alive), default=0.0)
        if largest < threads:
            raise SweepError(f"[train] threads = {threads}, but the largest Ray node has {largest:g} CPUs; "
                             "lower threads or add a bigger node")
        yield float(sum(n.get("Resources", {}).get("CPU", 0.0) for n in alive))
    finally:
        ray.shutdown()
