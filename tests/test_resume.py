"""Checkpoints and resuming on the real simulator: SIGKILL, Ctrl-C, bit-for-bit policies."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLES, d2c, d2c_popen, file_checkpoints

from d2c import taskfile
from d2c.checkpoint import decode
from d2c.rundir import CHECKPOINT_FILE
from d2c.train import TrainConfig, checkpoint_meta, train

ITERATIONS = "40"
# These tests resume the single-start solver mid-descent; the example is grown by default, and then its final
# solve takes a single iteration (resuming a grown start, a race of one, is tested in tests/test_continuation.py).
PLAIN = ("--warm-start", "none")


def policy_arrays(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "policy.npz") as z:
        return {k: z[k] for k in z.files}


def checkpoint_iteration(run: Path) -> int:
    try:
        return int(decode(run / CHECKPOINT_FILE)[0]["iteration"])
    except Exception:
        return -1  # not written yet


def wait_for_checkpoint(proc, run: Path, iteration: int, timeout: float = 60.0) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        it = checkpoint_iteration(run)
        if it >= iteration:
            return it
        assert proc.poll() is None, "the run ended before it could be interrupted"
        time.sleep(0.005)
    raise AssertionError("no checkpoint appeared")


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """The free-body example (7 qpos, 12 tangent states) and its uninterrupted run."""
    d = tmp_path_factory.mktemp("resume")
    for f in ("free_body.toml", "free_body.xml"):
        (d / f).write_text((EXAMPLES / f).read_text())
    r = d2c("train", "free_body.toml", "--out", "ref", "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3", "-q", cwd=d)
    assert r.returncode == 0, r.stderr
    assert not (d / "ref" / CHECKPOINT_FILE).exists()  # removed once the run is published
    return d


def _killed_mid_run(work: Path, name: str, attempts: int = 3) -> tuple[Path, int]:
    """A run SIGKILLed after its 3rd checkpoint. The whole run takes about half a second, so on a busy
    machine it can finish between the poll that saw the checkpoint and the kill: then try again."""
    for attempt in range(attempts):
        run = work / f"{name}{attempt}"
        # checkpoints after every iteration, so the kill lands mid-run at a known one
        proc = d2c_popen("train", "free_body.toml", "--out", run.name, "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3",
                         "-q", "--checkpoint-seconds", "0", cwd=work)
        try:
            killed_at = wait_for_checkpoint(proc, run, 3)
        except AssertionError:
            if proc.poll() is None:  # no checkpoint in time: a real failure, not the race
                proc.kill()
                raise
            continue
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        if proc.returncode == -signal.SIGKILL:
            return run, killed_at
    raise AssertionError(f"the run finished before the kill in {attempts} attempts")


def test_sigkill_then_resume_gives_the_uninterrupted_policy(work: Path) -> None:
    run, killed_at = _killed_mid_run(work, "killed")
    # Only the checkpoint is there (plus, at worst, the temporary file of a write cut short).
    assert not (run / "policy.npz").exists()
    assert {p.name for p in run.iterdir() if not p.name.endswith(".tmp")} == {CHECKPOINT_FILE}
    assert checkpoint_iteration(run) >= killed_at
    # Without --resume the unfinished run is protected.
    r = d2c("train", "free_body.toml", "--out", run.name, "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3", cwd=work)
    assert r.returncode == 2 and "unfinished run" in r.stderr and "--resume" in r.stderr
    r = d2c("train", "free_body.toml", "--out", run.name, "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3", "--resume",
            "-q", cwd=work)
    assert r.returncode == 0, r.stderr
    ref, got = policy_arrays(work / "ref"), policy_arrays(run)
    assert ref.keys() == got.keys()
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from_iteration"] >= killed_at
    assert summary["cost_history"] == json.loads((work / "ref" / "summary.json").read_text())["cost_history"]
    assert sorted(p.name for p in run.iterdir()) == ["model.xml", "policy.npz", "summary.json", "task.json"]


def test_ctrl_c_checkpoints_says_how_to_resume_and_resumes_exactly(work: Path) -> None:
    run = work / "stopped"
    proc = d2c_popen("train", "free_body.toml", "--out", "stopped", "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3",
                     cwd=work)
    # Default --checkpoint-seconds 1: after the first write the next is due in a
    # second, longer than the whole run, so only Ctrl-C's own flush can put a
    # later iteration on disk.
    wait_for_checkpoint(proc, run, 1)
    # The file appears just before iteration 1's callback; a few more
    # iterations (about 10 ms each) make the stop land past it.
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("d2c: error: interrupted; checkpoint at iteration"), last
    stopped_at = int(last.split("checkpoint at iteration ")[1].split()[0])
    assert stopped_at >= 2 and checkpoint_iteration(run) == stopped_at
    assert "resume with: d2c train free_body.toml --out stopped --resume --seed 3 --max-iterations 40" in last
    assert not (run / "policy.npz").exists() and (run / CHECKPOINT_FILE).is_file()
    # Different options or a changed task are refused, naming what differs.
    r = d2c("train", "free_body.toml", "--out", "stopped", "--max-iterations", ITERATIONS, *PLAIN, "--seed", "4", "--resume",
            cwd=work)
    assert r.returncode == 2 and "--seed 3, not 4" in r.stderr and "Traceback" not in r.stderr
    changed = (work / "free_body.toml").read_text().replace("target = [0.5, 0.3, 0.2]", "target = [0.5, 0.3, 0.3]")
    (work / "changed.toml").write_text(changed)
    r = d2c("train", "changed.toml", "--out", "stopped", "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3", "--resume",
            cwd=work)
    assert r.returncode == 2 and "different task" in r.stderr
    # Threads do not change a number, so they may differ.
    r = d2c("train", "free_body.toml", "--out", "stopped", "--max-iterations", ITERATIONS, *PLAIN, "--seed", "3", "--resume",
            "--threads", "1", "-q", cwd=work)
    assert r.returncode == 0, r.stderr
    ref, got = policy_arrays(work / "ref"), policy_arrays(run)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_resume_from_any_iteration_is_bit_for_bit(tmp_path: Path) -> None:
    """Every checkpoint state, through the file format, resumes to the same policy (gd)."""
    for f in ("free_body.toml", "free_body.xml"):
        (tmp_path / f).write_text((EXAMPLES / f).read_text())
    task = taskfile.load(tmp_path / "free_body.toml")
    config = TrainConfig(task="fb", max_iterations=12, seed=5, warm_start="none")
    states, keep = file_checkpoints(tmp_path)

    ref = train(task, config, checkpoint=keep)
    assert len(states) == ref.open_loop.iterations == 12
    for state in (states[0], states[6], states[-1]):
        got = train(task, config, resume=state)
        assert got.open_loop.history == ref.open_loop.history
        a, b = ref.policy.arrays(), got.policy.arrays()
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_checkpoints_are_throttled_and_flushed(tmp_path: Path) -> None:
    from d2c.checkpoint import Checkpointer

    task = taskfile.load(EXAMPLES / "free_body.toml")
    ckpt = Checkpointer(tmp_path / "run", checkpoint_meta(task, TrainConfig(task="fb")), min_seconds=60.0)
    for it in (1, 2, 3):
        ckpt({"iteration": it, "u": np.full(3, float(it))})
    assert checkpoint_iteration(tmp_path / "run") == 1 and ckpt.writes == 1  # the first is written at once
    ckpt.flush()
    assert checkpoint_iteration(tmp_path / "run") == 3 and ckpt.writes == 2
    assert np.array_equal(decode(tmp_path / "run" / CHECKPOINT_FILE)[1]["u"], np.full(3, 3.0))
    ckpt.flush()  # nothing pending: no rewrite
    assert ckpt.writes == 2


def test_a_checkpoint_of_a_d2c_with_other_optimiser_defaults_is_refused(tmp_path: Path) -> None:
    """A new default that changes a run's path (iLQR's momentum, the structured identification) would
    resume an old checkpoint into another run; the checkpoint records them and a mismatch is refused."""
    from d2c import tasks
    from d2c.checkpoint import FORMAT, encode
    from d2c.fileio import write_npz
    from d2c.identify import STRUCTURE_KINDS
    from d2c.train import TrainError, _resume_state

    task = tasks.load("pendulum")
    config = TrainConfig(task="pendulum", starts=1, warm_start="none", max_iterations=3)
    states: list[dict] = []
    train(task, config, checkpoint=states.append)
    meta = checkpoint_meta(task, config)
    assert meta["defaults"] == {"momentum": [2.0], "id_structure": list(STRUCTURE_KINDS)}
    path = tmp_path / CHECKPOINT_FILE
    write_npz(path, encode({"format": FORMAT, **meta}, states[1]))
    assert _resume_state(path, task, config, tmp_path)["iteration"] == states[1]["iteration"]
    write_npz(path, encode({"format": FORMAT, **meta, "defaults": {"momentum": [], "id_structure": False}},
                           states[1]))
    with pytest.raises(TrainError, match=r"optimiser defaults were .*'id_structure': False.*start over with --overwrite"):
        _resume_state(path, task, config, tmp_path)
    # a d2c whose structured identification knew less of the model (before the planar rotation)
    write_npz(path, encode({"format": FORMAT, **meta, "defaults": {"momentum": [2.0], "id_structure": True}},
                           states[1]))
    with pytest.raises(TrainError, match=r"optimiser defaults were .*'id_structure': True"):
        _resume_state(path, task, config, tmp_path)
    before = [k for k in STRUCTURE_KINDS if k != "free rotation"]  # before the free base's turns
    write_npz(path, encode({"format": FORMAT, **meta, "defaults": {"momentum": [2.0], "id_structure": before}},
                           states[1]))
    with pytest.raises(TrainError, match=r"optimiser defaults were .*'planar rotation', 'per-step restart'"):
        _resume_state(path, task, config, tmp_path)
    old = {k: v for k, v in meta.items() if k != "defaults"}  # written before the record existed
    write_npz(path, encode({"format": FORMAT, **old}, states[1]))
    assert _resume_state(path, task, config, tmp_path) is not None
