"""The run directory module on a real trained pendulum: round trip, format field, refusals."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import d2c

from d2c import Policy, rundir, tasks
from d2c.train import TrainConfig, train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    task = tasks.load("pendulum")
    result = train(task, TrainConfig(task="pendulum", seed=2, max_iterations=10))
    out = rundir.write(tmp_path_factory.mktemp("rundir") / "run", task, result.policy, result.summary, seed=2)
    return task, result, out


@pytest.fixture
def run_copy(trained, tmp_path: Path) -> Path:
    shutil.copytree(trained[2], tmp_path / "run")
    return tmp_path / "run"


def set_format(run: Path, fmt) -> None:
    info = json.loads((run / rundir.TASK_FILE).read_text())
    if fmt is None:
        del info["format"]
    else:
        info["format"] = fmt
    (run / rundir.TASK_FILE).write_text(json.dumps(info))


def test_write_then_load_gives_back_policy_task_and_summary(trained) -> None:
    task, result, out = trained
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [rundir.POLICY_FILE, rundir.MODEL_FILE, rundir.TASK_FILE, rundir.SUMMARY_FILE])
    assert rundir.is_finished(out)
    policy, loaded_task, summary = rundir.load(out)
    a, b = result.policy.arrays(), policy.arrays()
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert policy.model is not None and policy.model.nq == task.model.nq
    x = policy.x_nominal[4] + np.array([0.03, -0.1])
    assert np.array_equal(policy.act(4, x), result.policy.act(4, x))
    # The Task rebuilt from task.json + model.xml is the one trained on, to the last bit.
    assert rundir.task_fingerprint(loaded_task) == rundir.task_fingerprint(task)
    assert loaded_task.name == task.name and np.array_equal(loaded_task.x0, task.x0)
    assert summary == result.summary
    assert np.array_equal(Policy.load(out).K, result.policy.K)  # the README's one-liner


def test_task_json_says_format_1(trained) -> None:
    info = json.loads((trained[2] / rundir.TASK_FILE).read_text())
    assert info["format"] == rundir.FORMAT == 1
    assert info["seed"] == 2 and info["name"] == "pendulum"


def test_task_json_without_format_is_format_1(trained, run_copy: Path) -> None:
    set_format(run_copy, None)
    _, task, _ = rundir.load(run_copy)
    assert rundir.task_fingerprint(task) == rundir.task_fingerprint(trained[0])


def test_a_newer_format_is_a_one_line_error_saying_to_upgrade(run_copy: Path) -> None:
    set_format(run_copy, 2)
    r = d2c("evaluate", run_copy, "--runs", "2", "--noise", "0")
    assert r.returncode == 2 and "Traceback" not in r.stderr + r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("d2c: error: "), r.stderr
    assert "format 2" in lines[0] and "upgrade d2c" in lines[0] and rundir.TASK_FILE in lines[0]
    assert not rundir.evaluation_path(run_copy).exists()
    with pytest.raises(rundir.RunDirError, match="upgrade d2c"):
        Policy.load(run_copy)


@pytest.mark.parametrize("fmt", ["1", 0, True])
def test_a_format_that_is_no_version_number_is_refused(run_copy: Path, fmt) -> None:
    set_format(run_copy, fmt)
    with pytest.raises(rundir.RunDirError, match="unknown run-directory format"):
        rundir.load(run_copy)


def test_the_fingerprint_changes_with_the_task(trained) -> None:
    task = trained[0]
    assert rundir.task_fingerprint(task) == rundir.task_fingerprint(tasks.load("pendulum"))
    longer = dataclasses.replace(task, horizon=task.horizon + 1)
    assert rundir.task_fingerprint(longer) != rundir.task_fingerprint(task)


def test_a_failed_write_leaves_nothing(trained, tmp_path: Path) -> None:
    task, result, _ = trained
    bad = dataclasses.replace(result.policy, K=np.full_like(result.policy.K, np.nan))
    with pytest.raises(ValueError, match="NaN or Inf"):
        rundir.write(tmp_path / "run", task, bad, result.summary, seed=2)
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its staging copy


def test_check_out_reads_only_and_names_the_checkpoint_to_resume(run_copy: Path, tmp_path: Path) -> None:
    assert rundir.check_out(tmp_path / "new") is None and not (tmp_path / "new").exists()
    with pytest.raises(rundir.RunDirError, match="holds a finished run"):
        rundir.check_out(run_copy)
    assert rundir.check_out(run_copy, overwrite=True) is None
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    rundir.checkpoint_path(unfinished).write_bytes(b"")
    assert rundir.check_out(unfinished, resume=True) == rundir.checkpoint_path(unfinished)
    with pytest.raises(rundir.RunDirError, match=r"unfinished run \(checkpoint at iteration 7\)"):
        rundir.check_out(unfinished, iteration_of=lambda path: 7)
    assert sorted(p.name for p in unfinished.iterdir()) == [rundir.CHECKPOINT_FILE]
