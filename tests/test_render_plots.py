"""Figures and videos are real image files; the --plot flags and 'd2c render' on a real run."""


import numpy as np
import pytest
from conftest import png_size
from PIL import Image
from typer.testing import CliRunner

from d2c import rundir, tasks
from d2c.cli import app
from d2c.plots import plot_cost_history, plot_learning, plot_noise
from d2c.train import TrainConfig, train

runner = CliRunner()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "pendulum"
    task = tasks.load("pendulum")
    result = train(task, TrainConfig(task="pendulum", max_iterations=15))
    rundir.write(out, task, result.policy, result.summary, seed=0)
    return out


def test_plot_functions_write_png(tmp_path):
    lv = np.linspace(0, 1, 5)
    plot_cost_history([100.0, 10.0, 1.0], tmp_path / "a.png")
    plot_noise({"D2C closed loop": (lv, lv, 0.1 * lv), "DDPG": (lv, 2 * lv, np.full(5, np.nan))}, tmp_path / "b.png", runs=3)
    plot_learning({"D2C": (np.array([0.0, 0.1, 1.0]), np.array([100.0, 10.0, 1.0]), None, None),
                   "TD3": (np.array([1.0, 10.0]), np.array([50.0, 5.0]), np.array([40.0, 4.0]), np.array([60.0, 6.0]))},
                  tmp_path / "c.png")
    for name in "abc":
        w, h = png_size(tmp_path / f"{name}.png")
        assert (w, h) == (768, 528)
    with pytest.raises(ValueError):
        plot_cost_history([], tmp_path / "d.png")
    assert not (tmp_path / "d.png").exists()


def test_train_and_evaluate_plot_flags(tmp_path):
    out = tmp_path / "r"
    result = runner.invoke(app, ["train", "pendulum", "--out", str(out), "--max-iterations", "5", "--plot", "-q"])
    assert result.exit_code == 0, result.stderr
    png_size(out / "cost.png")
    result = runner.invoke(app, ["evaluate", str(out), "--noise", "0,0.5", "--runs", "3", "--plot"])
    assert result.exit_code == 0, result.stderr
    png_size(out / "noise.png")


def test_render_gif_has_frames(run_dir, tmp_path):
    out = tmp_path / "v.gif"
    result = runner.invoke(app, ["render", str(run_dir), "--out", str(out), "--noise", "0.2", "--width", "160", "--height", "120"])
    assert result.exit_code == 0, result.stderr
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == (160, 120)
        assert im.n_frames == 76  # 3 s at 25 fps, plus the start
        frames = []
        for i in (0, im.n_frames - 1):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), dtype=float))
    assert np.abs(frames[0] - frames[1]).mean() > 1.0  # the pendulum moved


def test_render_mp4(run_dir, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "v.mp4"
    result = runner.invoke(app, ["render", str(run_dir), "--out", str(out), "--width", "160", "--height", "120"])
    assert result.exit_code == 0, result.stderr
    assert out.read_bytes()[4:8] == b"ftyp"
    reader = imageio.get_reader(str(out), format="FFMPEG")
    n = sum(1 for _ in reader)
    reader.close()
    assert n == 151  # 3 s at 50 fps, plus the start


@pytest.mark.parametrize(
    "args, message",
    [
        (["--out", "{tmp}/v.avi"], ".gif or .mp4"),
        (["--out", "{tmp}/v.gif", "--camera", "nosuch"], "--camera 'nosuch'"),
        (["--out", "{tmp}/v.gif", "--noise", "-1"], "--noise"),
    ],
)
def test_render_bad_input(run_dir, tmp_path, args, message):
    result = runner.invoke(app, ["render", str(run_dir)] + [a.format(tmp=tmp_path) for a in args])
    assert result.exit_code == 2
    err = result.stderr.strip()
    assert err.startswith("d2c: error:") and message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_render_not_a_run(tmp_path):
    result = runner.invoke(app, ["render", str(tmp_path), "--out", str(tmp_path / "v.gif")])
    assert result.exit_code == 2 and "policy.npz" in result.stderr


def test_compare_without_the_extra_says_what_to_install(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys\n"
        "for m in ('torch', 'stable_baselines3', 'gymnasium'): sys.modules[m] = None\n"
        "from d2c.cli import main\n"
        f"main(['compare', 'pendulum', '--rl-steps', '500', '--out', {str(tmp_path / 'c')!r}])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = r.stderr.strip()
    assert err.startswith("d2c: error: the RL baselines need torch") and "pip install torch==2.13.0" in err and "\n" not in err
    assert not (tmp_path / "c").exists()
