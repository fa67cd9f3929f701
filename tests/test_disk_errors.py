"""Refused writes on real file systems: a full tmpfs, a read-only one, a folder without write
permission, a file-size limit. Each is one line naming the file and the fix, the last checkpoint
intact, no temporary file left, and --resume finishes the run once the cause is gone."""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import PENDULUM_TOML, PENDULUM_XML, cli_env, d2c, d2c_popen
from test_bad_input import assert_one_line_error
from test_reliability import RUN_FILES, policy_arrays, stop_at_checkpoint

from d2c.rundir import CHECKPOINT_FILE


def _run(cmd: list[str]) -> bool:
    return subprocess.run(cmd, capture_output=True).returncode == 0


@pytest.fixture
def small_disk(tmp_path: Path):
    """A real 8 MB tmpfs (root only; skipped where mounting is not allowed)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or not _run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)]):
        pytest.skip("cannot mount a tmpfs here (needs root); the file-size-limit test covers refused writes")
    try:
        yield disk
    finally:
        _run(["umount", "-l", str(disk)])


def fill(disk: Path) -> Path:
    """Write a file until the disk is full."""
    filler = disk / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    # what fitted in the page cache's last partial block
    try:
        with open(disk / "filler2", "wb") as f:
            while True:
                f.write(b"\0" * 512)
                f.flush()
    except OSError:
        pass
    return filler


def test_full_disk_keeps_the_checkpoint_and_resume_finishes(small_disk: Path, straight20: Path) -> None:
    run = small_disk / "run"
    proc = d2c_popen("train", "swimmer3", "--out", run, "-q", "--max-iterations", "20", "--checkpoint-seconds", "0")
    at = stop_at_checkpoint(proc, run, 3)
    before = (run / CHECKPOINT_FILE).read_bytes()
    fill(small_disk)
    r = d2c("train", "swimmer3", "--out", run, "-q", "--max-iterations", "20", "--resume")
    assert_one_line_error(r, f"cannot write {run / CHECKPOINT_FILE}: no space left on device",
                          f"free space and resume with: d2c train swimmer3 --out {run} --resume --max-iterations 20",
                          "the checkpoint is intact")
    assert (run / CHECKPOINT_FILE).read_bytes() == before  # the previous checkpoint, byte for byte
    assert sorted(p.name for p in run.iterdir()) == [CHECKPOINT_FILE]  # no temporary file, no policy
    for f in small_disk.glob("filler*"):
        f.unlink()
    r = d2c("train", "swimmer3", "--out", run, "-q", "--max-iterations", "20", "--resume")
    assert r.returncode == 0, r.stderr
    ref, got = policy_arrays(straight20), policy_arrays(run)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)
    assert json.loads((run / "summary.json").read_text())["resumed_from_iteration"] == at
    # evaluate on the full disk: its output is refused whole, the run untouched
    fill(small_disk)
    r = d2c("evaluate", run, "--runs", "2", "--noise", "0")
    assert_one_line_error(r, f"cannot write {run / 'evaluation.json'}: no space left on device",
                          "free space and run again")
    assert sorted(p.name for p in run.iterdir()) == RUN_FILES


def test_read_only_disk_refuses_writers_and_serves_readers(small_disk: Path, tmp_path: Path) -> None:
    r = d2c("train", "pendulum", "--out", small_disk / "run", "-q", "--max-iterations", "3")
    assert r.returncode == 0, r.stderr
    assert _run(["mount", "-o", "remount,ro", str(small_disk)])
    r = d2c("evaluate", small_disk / "run", "--runs", "2", "--noise", "0")
    assert_one_line_error(r, f"cannot write {small_disk}/.run.lock: read-only file system",
                          f"make {small_disk} writable and run again")
    r = d2c("train", "pendulum", "--out", small_disk / "new", "-q", "--max-iterations", "3")
    assert_one_line_error(r, "read-only file system", f"make {small_disk} writable")
    # reading is fine: render takes no lock it cannot write, its video goes elsewhere
    r = d2c("render", small_disk / "run", "--out", tmp_path / "v.gif", "--width", "64", "--height", "48")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "v.gif").stat().st_size > 0
    assert sorted(p.name for p in (small_disk / "run").iterdir()) == RUN_FILES


def _without_root_powers() -> list[str] | None:
    """A command prefix under which file permissions apply (root ignores them)."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv and _run([setpriv, "--bounding-set", "-dac_override,-dac_read_search", "true"]):
        return [setpriv, "--bounding-set", "-dac_override,-dac_read_search", "--"]
    return None


def test_permission_denied_names_the_folder(tmp_path: Path) -> None:
    prefix = _without_root_powers()
    if prefix is None:
        pytest.skip("root without setpriv: permissions cannot be enforced")
    locked = tmp_path / "locked"
    locked.mkdir()
    (tmp_path / "pendulum.xml").write_text(PENDULUM_XML)
    (tmp_path / "task.toml").write_text(PENDULUM_TOML)
    locked.chmod(0o555)
    try:
        r = subprocess.run(prefix + [sys.executable, "-m", "d2c.cli", "train", "task.toml", "--out",
                                     str(locked / "run"), "-q"], cwd=tmp_path, env=cli_env(), capture_output=True,
                           text=True, timeout=120)
        assert_one_line_error(r, f"cannot write {locked}/.run.lock: permission denied", f"make {locked} writable")
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o755)


def test_file_size_limit_is_one_line_and_leaves_nothing(pendulum_dir: Path) -> None:
    """A real file-size limit (ulimit -f): the write fails with EFBIG (Python ignores SIGXFSZ)."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # the first checkpoint is 6 kB

    r = subprocess.run([sys.executable, "-m", "d2c.cli", "train", "task.toml", "--out", "run", "-q"],
                       cwd=pendulum_dir, env=cli_env(), capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert_one_line_error(r, f"cannot write run/{CHECKPOINT_FILE}: file too large",
                          "raise the file-size limit (ulimit -f) (or choose another --out) and run again")
    assert sorted(p.name for p in pendulum_dir.iterdir()) == ["pendulum.xml", "task.toml"]
