"""A model that blows up for large controls: rejected candidates, a clear error, no NaN written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import d2c

from d2c import taskfile
from d2c.checkpoint import Checkpointer, decode
from d2c.fileio import write_npz
from d2c.train import TrainConfig, checkpoint_meta, train

# |u| > 0.5 drives qacc past 1e10, where MuJoCo declares the simulation unstable
# and resets it; |u| < 0.5 is a well-behaved (if very fast) sliding mass.
BLOWUP_XML = """<mujoco model="blowup">
  <option timestep="0.01"/>
  <worldbody>
    <body name="cart"><joint name="x" type="slide" axis="1 0 0"/><geom name="cart" size="0.1" mass="1"/></body>
  </worldbody>
  <actuator><motor name="push" joint="x" gear="2e10" ctrlrange="-1 1"/></actuator>
</mujoco>
"""
# Reaching x = 4e7 in 0.1 s needs u of about 0.4, near the edge; larger steps diverge.
BLOWUP_TOML = """model = "blowup.xml"
horizon = 10
control_dt = 0.01
[cost]
control = 1.0
[[cost.term]]
kind = "joint"
name = "x"
target = 4e7
terminal = 1e-12
"""


@pytest.fixture
def blowup(tmp_path: Path) -> Path:
    (tmp_path / "blowup.xml").write_text(BLOWUP_XML)
    (tmp_path / "blowup.toml").write_text(BLOWUP_TOML)
    return tmp_path


def test_the_model_really_diverges_for_large_controls(blowup: Path) -> None:
    task = taskfile.load(blowup / "blowup.toml")
    with task.system(nthread=1) as system:
        out = system.rollout(task.x0, np.array([0.4, 0.6])[:, None, None] * np.ones((2, 10, 1)), check=False)
    assert out.diverged.tolist() == [False, True]


def test_diverging_candidates_are_rejected_and_training_carries_on(blowup: Path) -> None:
    # gd's default rate creeps up to the edge without crossing it; a large one jumps over.
    r = d2c("train", "blowup.toml", "--out", "run", "--max-iterations", "30", "--method", "gd",
            "--learning-rate", "0.6", cwd=blowup)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    # MuJoCo's per-rollout warnings are counted, not printed; one note line says what happened.
    assert "WARNING" not in r.stderr + r.stdout
    notes = [ln for ln in r.stderr.splitlines() if ln.startswith("note: ")]
    assert len(notes) == 1 and "diverged and were rejected" in notes[0] and "unstable" in notes[0]
    s = json.loads((blowup / "run" / "summary.json").read_text())
    assert s["diverged_rollouts"] > 0 and s["mujoco_warnings"] > 0
    assert s["final_cost"] < 0.1 * s["initial_cost"]
    assert all(b <= a for a, b in zip(s["cost_history"], s["cost_history"][1:]))  # never accepted a blow-up
    with np.load(blowup / "run" / "policy.npz") as z:
        for k in z.files:
            assert np.all(np.isfinite(z[k])), k
        assert np.max(np.abs(z["u_nominal"])) < 0.5  # the nominal stays where the model is stable


def test_the_library_call_counts_mujocos_warnings_instead_of_printing_them(blowup: Path, capfd) -> None:
    from d2c.train import TrainConfig, train

    task = taskfile.load(blowup / "blowup.toml")
    s = train(task, TrainConfig(task="blowup", method="gd", max_iterations=30, learning_rate=0.6)).summary
    out, err = capfd.readouterr()
    assert s["diverged_rollouts"] > 0 and s["mujoco_warnings"] > 0 and "unstable" in s["first_mujoco_warning"]
    assert "unstable" not in out + err


def test_ilqr_rejects_diverging_candidates_and_their_linearisations(blowup: Path) -> None:
    # iLQR drives the late controls to the stability edge |u| = 0.5; closed-loop
    # candidates and identification rollouts beyond it diverge and are rejected.
    r = d2c("train", "blowup.toml", "--out", "run", "--max-iterations", "30", cwd=blowup)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "WARNING" not in r.stderr + r.stdout
    s = json.loads((blowup / "run" / "summary.json").read_text())
    assert s["method"] == "ilqr" and s["diverged_rollouts"] > 0
    assert s["final_cost"] < 0.5 * s["initial_cost"]
    assert all(b < a for a, b in zip(s["cost_history"], s["cost_history"][1:]))
    with np.load(blowup / "run" / "policy.npz") as z:
        for k in z.files:
            assert np.all(np.isfinite(z[k])), k
        assert np.max(np.abs(z["u_nominal"])) < 0.5


def test_checkpoints_hold_no_nan(blowup: Path) -> None:
    task = taskfile.load(blowup / "blowup.toml")
    config = TrainConfig(task="blowup", max_iterations=15)
    ckpt = Checkpointer(blowup / "ck", checkpoint_meta(task, config), min_seconds=0)  # every iteration
    seen = []

    def check(state: dict) -> None:
        ckpt(state)
        _, saved = decode(ckpt.path)
        for k, v in saved.items():
            if isinstance(v, np.ndarray):
                assert np.all(np.isfinite(v)), k
        seen.append(saved["iteration"])

    result = train(task, config, checkpoint=check)
    assert seen == list(range(1, result.open_loop.iterations + 1)) and result.open_loop.diverged_rollouts > 0


def test_unrecoverable_divergence_is_a_clear_error_and_leaves_nothing(blowup: Path) -> None:
    # Random initial controls at the full limit diverge from the start: nothing to improve on.
    (blowup / "blowup.toml").write_text(BLOWUP_TOML.replace("horizon = 10", "horizon = 10\ninit_noise = 1.0"))
    r = d2c("train", "blowup.toml", "--out", "run", cwd=blowup)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("d2c: error: the initial controls make the simulation diverge")
    assert "lower init_noise" in lines[0]
    assert not (blowup / "run").exists()


def test_no_array_with_nan_is_ever_written(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="holds NaN or Inf"):
        write_npz(tmp_path / "p.npz", {"K": np.array([1.0, np.nan])})
    assert list(tmp_path.iterdir()) == []  # not even a temporary file


def test_gd_undoes_a_diverged_step_and_slows_down(blowup: Path) -> None:
    # A learning rate so large that Adam's first steps leave the stable region.
    from d2c.optimize import Problem, gd, solve

    task = taskfile.load(blowup / "blowup.toml")
    with task.system(nthread=1) as system:
        res = solve(gd, Problem.from_task(task, system), np.zeros((task.horizon, 1)),
                    gd.GDOptions(learning_rate=0.6, max_iterations=40), np.random.default_rng(0))
    assert res.diverged_rollouts > 0
    assert all(b <= a for a, b in zip(res.history, res.history[1:]))
    assert np.all(np.isfinite(res.u)) and np.max(np.abs(res.u)) < 0.5
    assert res.cost < res.history[0]
