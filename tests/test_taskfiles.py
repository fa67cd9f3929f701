"""Task files on the real simulator: the issue's format, built-ins as files, free bodies."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import EXAMPLES, PENDULUM_TOML, d2c

from d2c import taskfile, tasks
from d2c.identify import collect_perturbations, identify_ltv
from d2c.policy import Policy
from d2c.train import TrainConfig, train


def test_issue_format_trains_from_the_cli(pendulum_dir: Path) -> None:
    out = pendulum_dir / "run"
    r = d2c("train", pendulum_dir / "task.toml", "--out", out, "--max-iterations", "15", "-q")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["model.xml", "policy.npz", "summary.json", "task.json"]
    info = json.loads((out / "task.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert info["name"] == "my-pendulum" and info["horizon"] == 30 and info["substeps"] == 5
    assert summary["final_cost"] < summary["initial_cost"]
    policy = Policy.load(out)
    assert policy.K.shape == (30, 1, 2)
    assert all(np.all(np.isfinite(a)) for a in policy.arrays().values())


def test_name_defaults_to_the_file_name_and_paths_are_relative_to_the_task_file(tmp_path: Path) -> None:
    # Model in a subfolder, with an <include> relative to the model file.
    (tmp_path / "models" / "parts").mkdir(parents=True)
    (tmp_path / "models" / "parts" / "opt.xml").write_text('<mujoco><option timestep="0.02"/></mujoco>')
    xml = (Path(__file__).parent / "conftest.py").read_text()  # reuse the pendulum XML text
    pend = xml.split('PENDULUM_XML = """')[1].split('"""')[0].replace('<option timestep="0.02"/>', '<include file="parts/opt.xml"/>')
    (tmp_path / "models" / "p.xml").write_text(pend)
    toml = PENDULUM_TOML.replace('name = "my-pendulum"', "").replace('model = "pendulum.xml"', 'model = "models/p.xml"')
    (tmp_path / "swing.toml").write_text(toml)
    task = taskfile.load(tmp_path / "swing.toml")
    assert task.name == "swing" and task.substeps == 5 and task.horizon == 30


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer3", "swimmer6-fine"])
def test_every_builtin_is_a_task_file(name: str, tmp_path: Path) -> None:
    """``d2c tasks --toml NAME --export DIR`` writes a task file that rebuilds the same task."""
    builtin = tasks.load(name)
    text, xml = taskfile.export_task(builtin, f"{name}.xml")
    (tmp_path / f"{name}.xml").write_text(xml)
    (tmp_path / f"{name}.toml").write_text(text)
    assert taskfile.read_config(tmp_path / f"{name}.toml") == {"model": f"{name}.xml", **builtin.config}
    loaded = taskfile.load(tmp_path / f"{name}.toml")
    assert loaded.xml == builtin.xml  # same compiled model, cost sensors included
    for attr in ("name", "horizon", "substeps", "init_noise", "description"):
        assert getattr(loaded, attr) == getattr(builtin, attr)
    for attr in ("x0", "control_low", "control_high"):
        assert np.array_equal(getattr(loaded, attr), getattr(builtin, attr))
    for attr in ("Q", "R", "QT"):
        assert np.array_equal(getattr(loaded.feedback, attr), getattr(builtin.feedback, attr))
    assert loaded.cost.joints == builtin.cost.joints and loaded.cost.positions == builtin.cost.positions
    assert np.array_equal(loaded.cost.R, builtin.cost.R)


def test_builtin_and_its_exported_file_train_to_the_same_policy(tmp_path: Path) -> None:
    r = d2c("tasks", "--toml", "pendulum", "--export", tmp_path)
    assert r.returncode == 0, r.stderr
    config = TrainConfig(task="pendulum", max_iterations=10)
    a = train(tasks.load("pendulum"), config).policy.arrays()
    b = train(taskfile.load(tmp_path / "pendulum.toml"), config).policy.arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_run_model_xml_can_be_reused_as_a_task_model(pendulum_dir: Path) -> None:
    """A run's model.xml already holds d2c's cost sensors; loading it again must not add a second set."""
    task = taskfile.load(pendulum_dir / "task.toml")
    (pendulum_dir / "saved.xml").write_text(task.xml)
    (pendulum_dir / "again.toml").write_text(PENDULUM_TOML.replace('"pendulum.xml"', '"saved.xml"'))
    again = taskfile.load(pendulum_dir / "again.toml")
    assert again.model.nsensor == task.model.nsensor == 1 and again.xml == task.xml


def test_limits_beyond_ctrlrange_are_fine_when_the_model_does_not_clamp(pendulum_dir: Path) -> None:
    xml = (pendulum_dir / "pendulum.xml").read_text().replace(
        '<option timestep="0.02"/>', '<option timestep="0.02"><flag clampctrl="disable"/></option>')
    (pendulum_dir / "pendulum.xml").write_text(xml)
    (pendulum_dir / "task.toml").write_text(PENDULUM_TOML.replace("low = [-10.0]", "low = [-20.0]"))
    assert taskfile.load(pendulum_dir / "task.toml").control_low[0] == -20.0


# ------------------------------------------------------------- free bodies
def free_body(tmp_path: Path, **changes: str) -> "taskfile.Task":
    text = (EXAMPLES / "free_body.toml").read_text()
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    (tmp_path / "free_body.xml").write_text((EXAMPLES / "free_body.xml").read_text())
    (tmp_path / "fb.toml").write_text(text)
    return taskfile.load(tmp_path / "fb.toml")


def test_free_body_states_use_the_tangent_space(tmp_path: Path) -> None:
    task = free_body(tmp_path)
    m = task.model
    assert (m.nq, m.nv, task.nx) == (7, 6, 12)
    # The start quaternion in the file is rounded (norm 1 - 3e-8); it is stored unit length.
    assert abs(np.linalg.norm(task.x0[3:7]) - 1.0) < 1e-15
    rng = np.random.default_rng(1)
    with task.system(nthread=1) as system:
        u = rng.uniform(-1, 1, (1, task.horizon, task.nu))
        x = system.rollout(task.x0, u).x[0]  # (T+1, 13): a tumbling, drifting box
        assert np.allclose(np.linalg.norm(x[:, 3:7], axis=1), 1.0, atol=1e-12)
        dx = rng.standard_normal((task.horizon + 1, 12)) * 0.5
        y = system.add(x, dx)
        assert y.shape == x.shape
        assert np.allclose(np.linalg.norm(y[:, 3:7], axis=1), 1.0, atol=1e-12)
        assert np.allclose(system.diff(y, x), dx, atol=1e-10)  # round trip
        assert np.allclose(system.diff(x, x), 0.0)
        # The position part is a plain difference, the rotation part a rotation vector.
        assert np.allclose(system.diff(y, x)[:, :3], y[:, :3] - x[:, :3])


def test_identified_free_body_dynamics_match_mujocos_finite_differences(tmp_path: Path) -> None:
    # One physics step per control step, so mjd_transitionFD is the exact oracle.
    task = free_body(tmp_path, **{"control_dt = 0.1 ": "control_dt = 0.02 "})
    assert task.substeps == 1
    m = task.model
    rng = np.random.default_rng(2)
    with task.system(nthread=1) as system:
        u = 0.5 * rng.uniform(-1, 1, (task.horizon, task.nu))
        full = system.rollout(task.x0, u).full[0]
        dX, dU, dXn = collect_perturbations(system, full, u, rng=rng, sigma_x=1e-6, sigma_u=1e-6)
        A, B = identify_ltv(dX, dU, dXn)
        d = mujoco.MjData(m)
        for t in range(task.horizon):
            mujoco.mj_setState(m, d, full[t], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            d.ctrl[:] = u[t]
            Afd, Bfd = np.zeros((12, 12)), np.zeros((12, 6))
            mujoco.mjd_transitionFD(m, d, 1e-7, True, Afd, Bfd, None, None)
            assert np.allclose(A[t], Afd, atol=1e-5), t
            assert np.allclose(B[t], Bfd, atol=1e-5), t


def test_free_body_example_trains_toward_its_goal() -> None:
    """The shipped example, capped at 80 iterations (the full run: see the README, "Your own model")."""
    task = taskfile.load(EXAMPLES / "free_body.toml")
    result = train(task, TrainConfig(task="free_body", max_iterations=80))
    policy, s = result.policy, result.summary
    assert policy.K.shape == (20, 6, 12) and policy.A.shape == (20, 12, 12)
    assert np.allclose(np.linalg.norm(policy.x_nominal[:, 3:7], axis=1), 1.0, atol=1e-12)
    # The dock site starts 0.62 m from the goal.
    assert s["terminal_error"] < 0.05, s["terminal_error"]
    assert s["final_cost"] < 0.05 * s["initial_cost"]


def test_mesh_files_resolve_relative_to_the_model(pendulum_dir: Path, tmp_path_factory) -> None:
    (pendulum_dir / "meshes").mkdir()
    (pendulum_dir / "meshes" / "tet.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.5\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    xml = (pendulum_dir / "pendulum.xml").read_text()
    xml = xml.replace('<geom name="pole" type="capsule" fromto="0 0 0 0 0 0.5" size="0.045" mass="1"/>',
                      '<geom name="pole" type="mesh" mesh="tet" mass="1"/>')
    xml = xml.replace("<worldbody>", '<compiler meshdir="meshes"/><asset><mesh name="tet" file="tet.obj"/></asset><worldbody>')
    (pendulum_dir / "pendulum.xml").write_text(xml)
    elsewhere = tmp_path_factory.mktemp("cwd")  # not the task file's folder
    r = d2c("train", pendulum_dir / "task.toml", "--out", "run", "--max-iterations", "2", "-q", cwd=elsewhere)
    assert r.returncode == 0, r.stderr
    r = d2c("evaluate", "run", "--runs", "2", "--noise", "0", cwd=elsewhere)
    assert r.returncode == 0, r.stderr
