"""Concurrency, interrupted runs, absurd sizes and --version, through the real CLI in subprocesses."""

from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path

import mujoco
import numba
import numpy as np
import pytest
from conftest import PENDULUM_TOML, d2c, d2c_popen
from test_bad_input import assert_one_line_error

from d2c.checkpoint import decode
from d2c.policy import Policy
from d2c.rundir import CHECKPOINT_FILE

RUN_FILES = ["model.xml", "policy.npz", "summary.json", "task.json"]


def lock_record(run: Path) -> dict | None:
    try:
        return json.loads((run.parent / f".{run.name}.lock").read_text())
    except (OSError, ValueError):
        return None


def wait_until(predicate, proc, what: str, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        assert proc.poll() is None, f"the run ended before {what}: {proc.communicate()}"
        time.sleep(0.003)
    raise AssertionError(f"timed out waiting for {what}")


def checkpoint_iteration(run: Path) -> int:
    try:
        return int(decode(run / CHECKPOINT_FILE)[0]["iteration"])
    except Exception:
        return -1


def policy_arrays(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "policy.npz") as z:
        return {k: z[k] for k in z.files}


def stop_at_checkpoint(proc, run: Path, iteration: int) -> int:
    """SIGSTOP the training once its checkpoint reaches ``iteration``, then SIGKILL it; the iteration on disk."""
    wait_until(lambda: checkpoint_iteration(run) >= iteration, proc, f"checkpoint {iteration}")
    proc.send_signal(signal.SIGSTOP)
    at = checkpoint_iteration(run)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    return at


# ----------------------------------------------------------------- the lock
def test_a_second_training_into_the_same_folder_is_refused_naming_the_first(pendulum_dir: Path) -> None:
    first = d2c_popen("train", "task.toml", "--out", "same", "-q", "--max-iterations", "40", cwd=pendulum_dir)
    run = pendulum_dir / "same"
    try:
        wait_until(lambda: (lock_record(run) or {}).get("pid") == first.pid, first, "the first run's lock")
        # Stopped while it holds the lock, so the others surely meet it (however fast it would train).
        first.send_signal(signal.SIGSTOP)
        r = d2c("train", "task.toml", "--out", "same", "-q", "--max-iterations", "40", "--seed", "1", cwd=pendulum_dir)
        line = assert_one_line_error(r, f"same is in use by pid {first.pid} (d2c train task.toml --out same -q",
                                     "wait for it or choose another --out")
        assert re.search(r"since \d\d:\d\d:\d\d\)", line), line
        # Readers of the folder are refused too while it is being written.
        r = d2c("evaluate", "same", "--runs", "2", "--noise", "0", cwd=pendulum_dir)
        assert_one_line_error(r, f"in use by pid {first.pid}", "wait for it and run again")
        r = d2c("render", "same", "--out", "v.gif", cwd=pendulum_dir)
        assert_one_line_error(r, f"in use by pid {first.pid}")
        assert not (pendulum_dir / "v.gif").exists()
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    # The refused one, pointed elsewhere, trains too; both runs are whole and their own.
    r = d2c("train", "task.toml", "--out", "other", "-q", "--max-iterations", "40", "--seed", "1", cwd=pendulum_dir)
    assert r.returncode == 0, r.stderr
    for name, seed in (("same", 0), ("other", 1)):
        assert sorted(p.name for p in (pendulum_dir / name).iterdir()) == RUN_FILES
        assert json.loads((pendulum_dir / name / "summary.json").read_text())["seed"] == seed
        assert Policy.load(pendulum_dir / name).K.shape == (30, 1, 2)
    # Locks are gone with their holders.
    assert sorted(p.name for p in pendulum_dir.iterdir()) == ["other", "pendulum.xml", "same", "task.toml"]


def test_kill_9_then_resume_with_a_raised_cap_equals_a_straight_run(tmp_path: Path, straight20: Path) -> None:
    run = tmp_path / "run"
    proc = d2c_popen("train", "swimmer3", "--out", run, "-q", "--max-iterations", "10", "--checkpoint-seconds", "0")
    killed_at = stop_at_checkpoint(proc, run, 4)
    assert 4 <= killed_at < 10
    # kill -9 left its lock file, naming a process that is gone: a stale lock.
    stale = lock_record(run)
    assert stale is not None and stale["pid"] == proc.pid
    # Lowering the cap below the checkpoint is refused; the rest must match as before.
    r = d2c("train", "swimmer3", "--out", run, "-q", "--resume", "--max-iterations", "2")
    # swimmer3 grows its start by default (a race of one): the cap counts the iterations of the current stage
    assert_one_line_error(r, f"is at iteration {killed_at} of its current stage, past --max-iterations 2",
                          f"--max-iterations {killed_at} or more")
    r = d2c("train", "swimmer3", "--out", run, "-q", "--resume", "--max-iterations", "20", "--seed", "1")
    assert_one_line_error(r, "--seed 0, not 1", "--max-iterations 20")
    # No clean-up: the stale lock is taken over, and the raised cap continues the same run.
    r = d2c("train", "swimmer3", "--out", run, "-q", "--resume", "--max-iterations", "20")
    assert r.returncode == 0, r.stderr
    ref, got = policy_arrays(straight20), policy_arrays(run)
    assert ref.keys() == got.keys() and all(np.array_equal(ref[k], got[k]) for k in ref)
    s_ref, s_got = (json.loads((d / "summary.json").read_text()) for d in (straight20, run))
    assert s_got["cost_history"] == s_ref["cost_history"] and s_got["iterations"] == s_ref["iterations"] == 20
    assert s_got["resumed_from_iteration"] == killed_at and s_got["config"]["max_iterations"] == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # the lock file went with the run


# ---------------------------------------------------------- absurd requests
def test_a_horizon_of_1e8_is_refused_at_once_with_the_memory_it_needs(pendulum_dir: Path) -> None:
    from d2c import resources, taskfile

    (pendulum_dir / "zero.toml").write_text(PENDULUM_TOML.replace("horizon = 30", "horizon = 0"))
    (pendulum_dir / "big.toml").write_text(PENDULUM_TOML.replace("horizon = 30", "horizon = 100000000"))
    need = resources.training(taskfile.load(pendulum_dir / "big.toml"), "ilqr").total  # loading allocates nothing
    available = resources.available_bytes()
    if available is not None and available > need:
        pytest.skip(f"this machine has {available / 1e9:.0f} GB available: a horizon of 1e8 fits")
    t0 = time.perf_counter()
    r = d2c("train", "zero.toml", "--out", "run", cwd=pendulum_dir)  # the time any bad input takes
    baseline = time.perf_counter() - t0
    assert_one_line_error(r, "horizon must be a whole number > 0")
    t0 = time.perf_counter()
    r = d2c("train", "big.toml", "--out", "run", cwd=pendulum_dir, timeout=60)
    elapsed = time.perf_counter() - t0
    line = assert_one_line_error(r, "horizon 100000000", "needs about", "GB of memory", "available",
                                 "lower the horizon")
    assert elapsed < baseline + 2.0, (elapsed, baseline)  # refused before anything is allocated
    # the estimate in the message is the whole one, in GB
    gb = float(re.search(r"needs about ([\d,.e+]+) GB", line).group(1).replace(",", ""))
    assert 0.5 < gb * 1e9 / need < 2, (gb, need)
    assert sorted(p.name for p in pendulum_dir.iterdir()) == ["big.toml", "pendulum.xml", "task.toml", "zero.toml"]


def test_the_check_itself_takes_well_under_a_second(pendulum_dir: Path) -> None:
    from d2c import resources, taskfile
    from d2c.train import TrainConfig, check_memory

    (pendulum_dir / "big.toml").write_text(PENDULUM_TOML.replace("horizon = 30", "horizon = 100000000"))
    task = taskfile.load(pendulum_dir / "big.toml")
    t0 = time.perf_counter()
    with pytest.raises(resources.ResourceError, match="needs about"):
        resources.require(resources.training(task, "ilqr"), "it", "the horizon", available=10**9)
    check_memory(taskfile.load(pendulum_dir / "task.toml"), TrainConfig(task="task.toml"))  # a small one passes
    assert time.perf_counter() - t0 < 0.5


def test_evaluate_with_absurdly_many_runs_is_refused_before_simulating(pendulum_dir: Path) -> None:
    r = d2c("train", "task.toml", "--out", "run", "-q", "--max-iterations", "3", cwd=pendulum_dir)
    assert r.returncode == 0, r.stderr
    t0 = time.perf_counter()
    r = d2c("evaluate", "run", "--runs", "100000000", "--noise", "0:1:0.05", cwd=pendulum_dir)
    assert_one_line_error(r, "evaluating 21 noise levels x 100000000 runs of 30 steps needs about", "GB",
                          "lower --runs or the number of --noise levels")
    assert time.perf_counter() - t0 < 30
    # a level count whose array alone would not fit (np.arange(10^18) was a MemoryError)
    r = d2c("evaluate", "run", "--runs", "1", "--noise", "0:1e9:1e-9", cwd=pendulum_dir)
    assert_one_line_error(r, "makes 1,000,000,000,000,000,001 levels, more than 1,000,000", "larger STEP")
    assert sorted(p.name for p in (pendulum_dir / "run").iterdir()) == RUN_FILES


@pytest.mark.parametrize("option, words", [
    (["--seed", "-1"], "--seed must be >= 0, got -1"),  # was numpy's "expected non-negative integer"
    (["--id-samples", "-3"], "--id-samples must be >= 1"),  # was "need at least one array to concatenate"
    (["--id-sigma", "nan"], "--id-sigma must be in (0, 1]"),  # was "the perturbed rollouts ... diverge"
    (["--threads", "1000000"], "lower --threads"),  # two MjData per thread: a TB
    (["--momentum", "-1"], "--momentum must be in [0, 100]"),
    (["--momentum", "nan"], "--momentum must be in [0, 100]"),
    (["--momentum", "2", "--method", "gd"], "--momentum is an iLQR option"),
])
def test_extreme_option_values_are_one_line_naming_the_option(option: list[str], words: str, tmp_path: Path) -> None:
    r = d2c("train", "pendulum", "--out", tmp_path / "run", "-q", *option)
    assert_one_line_error(r, words)
    assert list(tmp_path.iterdir()) == []


def test_the_estimate_is_near_the_memory_a_training_uses(pendulum_dir: Path) -> None:
    """Peak resident memory of a long-horizon training against resources.training (measured 0.96 of it)."""
    (pendulum_dir / "long.toml").write_text(PENDULUM_TOML.replace("horizon = 30", "horizon = 30000"))
    # VmHWM, not ru_maxrss: that one starts at the forking parent's (pytest's) resident size.
    script = (
        "import json, os\n"
        "from d2c import taskfile, resources\n"
        "from d2c.train import TrainConfig, train\n"
        "task = taskfile.load('long.toml')\n"
        "from d2c import _jit\n"
        "_jit.prepare(10**9)\n"  # the kernels' code (before d2c._jit loaded on import) is not training memory
        "rss = lambda: int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE')\n"
        "hwm = lambda: 1024 * int(next(l for l in open('/proc/self/status') if l.startswith('VmHWM')).split()[1])\n"
        "base = rss()\n"
        "train(task, TrainConfig(task='long.toml', max_iterations=1))\n"
        "print(json.dumps({'used': hwm() - base, 'estimate': resources.training(task, 'ilqr').total}))\n"
    )
    import subprocess
    import sys

    from conftest import cli_env

    r = subprocess.run([sys.executable, "-c", script], cwd=pendulum_dir, env=cli_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert 0.5 < m["used"] / m["estimate"] < 1.5, m


# ----------------------------------------------------------------- --version
def test_version_names_what_a_bug_report_needs() -> None:
    import platform

    import d2c as pkg

    r = d2c("--version")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0] == f"d2c {pkg.__version__}"
    assert f"mujoco {mujoco.__version__}" in lines and f"numba {numba.__version__}" in lines
    assert f"numpy {np.__version__}" in lines
    assert any(line.startswith(f"python {platform.python_version()}") for line in lines)
    assert r.stderr == ""
