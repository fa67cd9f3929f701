"""d2c sweep on a real two-node Ray cluster (tests/raycluster.py).

Identical policies to serial trainings, a killed driver, a killed worker.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_sweep import assert_same_policy, serial_train

from d2c.sweep.job import read_log

ray = pytest.importorskip("ray")
if not sys.platform.startswith("linux"):
    pytest.skip("the test cluster uses loopback addresses beyond 127.0.0.1 (Linux)", allow_module_level=True)

from raycluster import LocalCluster  # noqa: E402

# One pytest-xdist worker runs every test that starts Ray, one after another: two Ray instances at once
# would compete for the ports Ray picks for itself.
pytestmark = pytest.mark.xdist_group("ray")

# gd, so that a job lasts long enough to be killed in the middle (seconds, not 0.1 s)
SLOW = """[grid]
task = {tasks}
method = ["gd"]
seed = {seeds}
[train]
threads = 1
max_iterations = 80
checkpoint_seconds = 0
"""


@pytest.fixture(scope="module")
def cluster():
    c = LocalCluster()
    try:
        yield c.start()
    finally:
        c.stop()


@pytest.fixture(scope="module")
def refs(tmp_path_factory):
    """Serial `d2c train` of the gd jobs (all cores), made once: job name -> run directory."""
    d = tmp_path_factory.mktemp("refs")
    cache: dict[str, Path] = {}

    def get(task: str, seed: int) -> Path:
        name = f"{task}-gd-s{seed}"
        if name not in cache:
            cache[name] = serial_train(task, d / name, method="gd", seed=seed, max_iterations=80)
        return cache[name]

    return get


def sweep(cluster: LocalCluster, cwd: Path, out: str = "out") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "d2c.cli", "sweep", "sweep.toml", "--out", out, "--address",
                             cluster.address, "-q"], cwd=cwd, env=cluster.env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 240) -> tuple[str, str]:
    stdout, stderr = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, stderr
    return stdout, stderr


def wait_until(check, proc: subprocess.Popen, timeout: float = 120, what: str = "") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return
        assert proc.poll() is None, f"the sweep ended before {what}: {proc.communicate()[1]}"
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def starts(out: Path, name: str) -> list[dict]:
    return [e for e in read_log(out / "runs" / f"{name}.log") if e["event"] == "start"]


def test_a_cluster_sweep_gives_the_serial_policies(cluster: LocalCluster, tmp_path: Path) -> None:
    (tmp_path / "sweep.toml").write_text('[grid]\ntask = ["pendulum", "cartpole"]\nmethod = ["ilqr"]\n'
                                         'seed = [0, 1]\n[train]\nthreads = 1\n'
                                         '[evaluate]\nnoise = "0:0.5:0.25"\nruns = 5\n')
    stdout, _ = finish(sweep(cluster, tmp_path))
    assert "4 jobs: 4 finished (0 already were), 0 failed" in stdout
    doc = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert doc["address"] == cluster.address and doc["cluster_cpus"] == 2
    for job in doc["jobs"]:
        ref = serial_train(job["task"], tmp_path / "ref" / job["name"], seed=job["seed"])
        assert_same_policy(tmp_path / "out" / job["run_dir"], ref)
        assert job["evaluation"]["runs"] == 5 and len(job["evaluation"]["levels"]) == 3
    assert len({j["ray_node"] for j in doc["jobs"]}) == 2  # both nodes ran jobs
    assert (tmp_path / "out" / "noise-cartpole.png").is_file()


def test_a_killed_driver_leaves_finished_jobs_alone_on_rerun(cluster: LocalCluster, tmp_path: Path, refs) -> None:
    (tmp_path / "sweep.toml").write_text(SLOW.format(tasks='["pendulum", "cartpole"]', seeds="[0, 1]"))
    out = tmp_path / "out"
    names = [f"{t}-gd-s{s}" for t in ("pendulum", "cartpole") for s in (0, 1)]
    proc = sweep(cluster, tmp_path)

    def finished() -> list[str]:
        return [n for n in names if (out / "runs" / n / "policy.npz").is_file()]

    def recorded() -> bool:  # the driver writes sweep.json after each job it has received
        try:
            doc = json.loads((out / "sweep.json").read_text())
        except (OSError, ValueError):
            return False
        return bool(doc.get("invocations")) and doc["invocations"][-1].get("jobs_run", 0) >= 1

    # Kill once the driver has recorded a finished job (a worker's policy.npz appears before the
    # driver has received and recorded the job: killing then raced, seen once in CI).
    wait_until(lambda: finished() and recorded(), proc, what="the first job finished and recorded")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = finished()
    assert len(done) < len(names), "every job finished before the kill; nothing was tested"
    mtimes = {n: (out / "runs" / n / "policy.npz").stat().st_mtime_ns for n in done}

    stdout, _ = finish(sweep(cluster, tmp_path))
    assert "4 jobs: 4 finished (" in stdout and "), 0 failed" in stdout
    for n in done:  # not run again
        assert len(starts(out, n)) == 1
        assert (out / "runs" / n / "policy.npz").stat().st_mtime_ns == mtimes[n]
    doc = json.loads((out / "sweep.json").read_text())
    # the killed driver recorded what it finished (sweep.json after every job)...
    assert len(doc["invocations"]) == 2 and doc["invocations"][0]["jobs_run"] >= 1
    # ...and its finished jobs are reused. (Jobs a dead driver's workers were running may still finish
    # after the kill, on a loaded machine even all of them: those are reused too, so no "some ran again".)
    assert set(done) <= {j["name"] for j in doc["jobs"] if j["reused"]}
    for job in doc["jobs"]:
        assert_same_policy(out / job["run_dir"], refs(job["task"], job["seed"]))


def test_a_killed_worker_is_retried_and_resumes_from_its_checkpoint(cluster: LocalCluster, tmp_path: Path,
                                                                    refs) -> None:
    (tmp_path / "sweep.toml").write_text(SLOW.format(tasks='["cartpole"]', seeds="[0]"))
    out = tmp_path / "out"
    run = out / "runs" / "cartpole-gd-s0"
    proc = sweep(cluster, tmp_path)
    wait_until(lambda: (run / "checkpoint.npz").is_file() and starts(out, run.name), proc,
               what="the job's first checkpoint")
    pid = starts(out, run.name)[-1]["pid"]  # the Ray worker process running the job
    os.kill(pid, signal.SIGKILL)
    stdout, _ = finish(proc)
    assert "1 jobs: 1 finished (0 already were), 0 failed" in stdout
    first, second = starts(out, run.name)
    assert first["pid"] == pid and second["pid"] != pid and second["resume"] is True
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from_iteration"] >= 1
    assert_same_policy(run, refs("cartpole", 0))  # resumed, yet bit for bit the uninterrupted run
