"""Bad input through the real CLI: one line, the fix, non-zero exit, no traceback, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import PENDULUM_TOML, d2c

from d2c.policy import Policy
from d2c.starts import warm_stage_cap


def assert_one_line_error(r, *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith("d2c: error: "), line
    assert "unexpected" not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


# (replace this, with that) in the pendulum task file -> words the message must hold
TOML_CASES = {
    "toml-syntax": (("horizon = 30", "horizon = = 30"), ["task.toml", "TOML syntax error", "line 3"]),
    "missing-model": (('"pendulum.xml"', '"nothere.xml"'), ["nothere.xml", "not found", "model path"]),
    "no-model-key": (('model = "pendulum.xml"', ""), ['no "model" key', "model = "]),
    "qpos-length": (("qpos = [3.14159]", "qpos = [3.14159, 0.0]"), ["initial.qpos", "has 2 entries but needs 1"]),
    "limits-length": (("high = [10.0]", "high = [10.0, 1.0]"), ["limits.high", "needs 1"]),
    "target-length": (("target = [0.0, 0.0, 0.5]", "target = [0.0]"), ["cost.term[1]", "2 (x, y) or 3 (x, y, z)"]),
    "unknown-joint": (('name = "hinge"', 'name = "hinje"'), ["no joint named 'hinje'", "did you mean 'hinge'"]),
    "unknown-site": (('name = "nose"', 'name = "noze"'), ["no site named 'noze'", "did you mean 'nose'"]),
    "unknown-body": (('kind = "site"                   # or', 'kind = "body"                   # or'),
                     ["no body named 'nose'", "'pole'"]),
    "unknown-key": (("terminal = 900.0", "teminal = 900.0"), ["unknown key 'teminal'", "did you mean 'terminal'"]),
    "unknown-kind": (('kind = "joint"', 'kind = "joints"'), ["kind must be one of joint, site, body, geom"]),
    "horizon-zero": (("horizon = 30", "horizon = 0"), ["horizon must be a whole number > 0, got 0"]),
    "horizon-negative": (("horizon = 30", "horizon = -5"), ["horizon", "> 0", "-5"]),
    "control-dt": (("control_dt = 0.1", "control_dt = 0.05"), ["control_dt = 0.05", "whole multiple", "0.02", "use e.g. 0.04"]),
    "limits-too-wide": (("low = [-10.0]", "low = [-12.0]"), ["actuator 'torque'", "wider than its ctrlrange [-10.0, 10.0]", "narrow [limits]"]),
    "feedback-R-zero": (("R = 2.0", "R = 0.0"), ["feedback.R must be positive"]),
    "feedback-Q-negative": (("Q = 10.0", "Q = -1.0"), ["feedback.Q", "non-negative"]),
    "control-negative": (("control = 0.01", "control = -0.01"), ["cost.control", "non-negative"]),
    "weight-negative": (("terminal = 900.0", "terminal = -900.0"), ["cost.term[0].terminal must be >= 0"]),
    "all-weights-zero": (("terminal = 10.0", "terminal = 0.0"), ["cost.term[1]", "every weight", "is 0"]),
}


@pytest.mark.parametrize("case", list(TOML_CASES))
def test_bad_task_file(case: str, pendulum_dir: Path) -> None:
    (old, new), needles = TOML_CASES[case]
    assert old in PENDULUM_TOML
    (pendulum_dir / "task.toml").write_text(PENDULUM_TOML.replace(old, new, 1))
    r = d2c("train", "task.toml", "--out", "run", cwd=pendulum_dir)
    assert_one_line_error(r, *needles)
    assert not (pendulum_dir / "run").exists()
    assert sorted(p.name for p in pendulum_dir.iterdir()) == ["pendulum.xml", "task.toml"]


def test_unknown_geom_lists_close_matches(pendulum_dir: Path) -> None:
    text = PENDULUM_TOML.replace('kind = "site"                   # or', 'kind = "geom"                   # or')
    (pendulum_dir / "task.toml").write_text(text.replace('name = "nose"', 'name = "pol"'))
    r = d2c("train", "task.toml", "--out", "run", cwd=pendulum_dir)
    assert_one_line_error(r, "no geom named 'pol'", "did you mean 'pole'")
    assert not (pendulum_dir / "run").exists()


def test_malformed_xml_passes_on_mujocos_message(pendulum_dir: Path) -> None:
    (pendulum_dir / "pendulum.xml").write_text("<mujoco><worldbody><body></worldbody></mujoco>")
    r = d2c("train", "task.toml", "--out", "run", cwd=pendulum_dir)
    line = assert_one_line_error(r, "task.toml", "pendulum.xml does not load", "XML")
    assert "Error" in line  # MuJoCo's own words (tinyxml's error name, line number)
    assert not (pendulum_dir / "run").exists()


def test_actuator_on_a_missing_joint_passes_on_mujocos_message(pendulum_dir: Path) -> None:
    xml = (pendulum_dir / "pendulum.xml").read_text().replace('joint="hinge" gear', 'joint="hinje" gear')
    (pendulum_dir / "pendulum.xml").write_text(xml)
    r = d2c("train", "task.toml", "--out", "run", cwd=pendulum_dir)
    line = assert_one_line_error(r, "task.toml", "the model does not compile", "'hinje'")
    assert "no actuators" not in line
    assert not (pendulum_dir / "run").exists()


def test_schema_error_in_xml(pendulum_dir: Path) -> None:
    xml = (pendulum_dir / "pendulum.xml").read_text().replace('type="hinge"', 'type="hinge" bogus="1"')
    (pendulum_dir / "pendulum.xml").write_text(xml)
    r = d2c("train", "task.toml", "--out", "run", cwd=pendulum_dir)
    assert_one_line_error(r, "pendulum.xml does not load", "bogus")


def test_unknown_task_name_lists_the_known_ones(tmp_path: Path) -> None:
    r = d2c("train", "pendulm", "--out", tmp_path / "run")
    assert_one_line_error(r, "unknown task 'pendulm'", "pendulum", "cartpole", "swimmer3", ".toml")
    assert not (tmp_path / "run").exists()


def test_missing_task_file(tmp_path: Path) -> None:
    r = d2c("train", tmp_path / "nope.toml", "--out", tmp_path / "run")
    assert_one_line_error(r, "nope.toml not found")
    assert not (tmp_path / "run").exists()


def test_non_unit_quaternion(tmp_path: Path) -> None:
    from conftest import EXAMPLES

    (tmp_path / "free_body.xml").write_text((EXAMPLES / "free_body.xml").read_text())
    text = (EXAMPLES / "free_body.toml").read_text().replace("0.7071068, 0.0, 0.0, 0.7071068]", "0.0, 0.0, 0.0, 0.5]")
    (tmp_path / "fb.toml").write_text(text)
    r = d2c("train", "fb.toml", "--out", "run", cwd=tmp_path)
    assert_one_line_error(r, "initial.qpos[3:7]", "quaternion", "joint 'float'", "norm 0.5", "unit quaternion")
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------ run folders
@pytest.fixture
def finished_run(pendulum_dir: Path) -> Path:
    r = d2c("train", "task.toml", "--out", "run", "-q", "--max-iterations", "3", cwd=pendulum_dir)
    assert r.returncode == 0, r.stderr
    return pendulum_dir / "run"


def test_out_on_a_finished_run_refuses_without_overwrite(finished_run: Path) -> None:
    before = {p.name: p.read_bytes() for p in finished_run.iterdir()}
    r = d2c("train", "task.toml", "--out", "run", "-q", "--max-iterations", "3", cwd=finished_run.parent)
    assert_one_line_error(r, "holds a finished run", "--overwrite")
    assert {p.name: p.read_bytes() for p in finished_run.iterdir()} == before
    r = d2c("train", "task.toml", "--out", "run", "-q", "--max-iterations", "3", "--resume", cwd=finished_run.parent)
    assert_one_line_error(r, "finished run with nothing to resume", "--overwrite")
    # --overwrite replaces the whole folder: a stale evaluation.json of the old policy goes too.
    (finished_run / "evaluation.json").write_text("{}")
    r = d2c("train", "task.toml", "--out", "run", "-q", "--max-iterations", "4", "--overwrite", cwd=finished_run.parent)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in finished_run.iterdir()) == ["model.xml", "policy.npz", "summary.json", "task.json"]
    summary = json.loads((finished_run / "summary.json").read_text())
    # the new run, with its cap in every stage of its race (the unwrapped stage has its own, 5x)
    assert summary["config"]["max_iterations"] == 4 and len(summary["cost_history"]) - 1 <= 4
    assert all(len(h) - 1 <= warm_stage_cap(4) for h in summary["race"]["winner_stage_history"])


def test_out_on_a_folder_that_is_not_a_run_refuses_even_with_overwrite(pendulum_dir: Path) -> None:
    # pendulum_dir holds the user's task and model: --overwrite must never replace it.
    r = d2c("train", "task.toml", "--out", ".", "-q", "--overwrite", cwd=pendulum_dir)
    assert_one_line_error(r, "is not a d2c run directory", "new or empty")
    assert sorted(p.name for p in pendulum_dir.iterdir()) == ["pendulum.xml", "task.toml"]


def test_resume_without_a_checkpoint(pendulum_dir: Path) -> None:
    r = d2c("train", "task.toml", "--out", "run", "-q", "--resume", cwd=pendulum_dir)
    assert_one_line_error(r, "no checkpoint.npz to resume from", "without --resume")
    assert not (pendulum_dir / "run").exists()


@pytest.mark.parametrize("folder", ["missing", "empty", "unfinished"])
def test_evaluate_on_a_folder_without_a_policy(folder: str, tmp_path: Path) -> None:
    run = tmp_path / "run"
    if folder != "missing":
        run.mkdir()
    if folder == "unfinished":
        (run / "checkpoint.npz").write_bytes(b"")
    r = d2c("evaluate", run, "--runs", "2", "--noise", "0")
    line = assert_one_line_error(r, str(run))
    assert ("not a directory" in line) if folder == "missing" else ("holds no policy.npz" in line and "d2c train" in line)
    if folder == "unfinished":
        assert "--resume" in line
    assert not (run / "evaluation.json").exists()


def test_evaluate_works_on_a_finished_run(finished_run: Path) -> None:
    r = d2c("evaluate", finished_run, "--runs", "3", "--noise", "0,0.1")
    assert r.returncode == 0, r.stderr
    assert Policy.load(finished_run).K.shape == (30, 1, 2)
    ev = json.loads((finished_run / "evaluation.json").read_text())
    assert len(ev["levels"]) == 2 and np.isfinite(ev["levels"][1]["closed_loop"]["mean"])


@pytest.mark.parametrize("folder", ["missing", "empty"])
def test_render_on_a_folder_without_a_policy(folder: str, tmp_path: Path) -> None:
    run = tmp_path / "run"
    if folder != "missing":
        run.mkdir()
    r = d2c("render", run, "--out", tmp_path / "video.gif")
    line = assert_one_line_error(r, str(run))
    assert ("not a directory" in line) if folder == "missing" else ("holds no policy.npz" in line and "d2c train" in line)
    assert not (tmp_path / "video.gif").exists()
