"""Shared helpers: run the real CLI in a subprocess, write small real task files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Callable

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# Headless rendering for any test that draws; set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# One BLAS thread (as the CLI sets): the 2 shared cores belong to the rollouts.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def png_size(path: Path) -> tuple[int, int]:
    """Decode a PNG fully (PIL) and return (width, height); fails for anything that is not a
    real, non-blank image."""
    import struct

    import numpy as np
    from PIL import Image

    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    with Image.open(path) as im:
        im.load()
        arr = np.asarray(im)
    assert arr.shape[:2] == (height, width)
    assert arr.std() > 1.0  # not a blank canvas
    return width, height


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("D2C_DEBUG", None)
    env["MUJOCO_GL"] = "egl"
    return env


def d2c(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``d2c ARGS`` (this checkout's source) and capture its output."""
    return subprocess.run(
        [sys.executable, "-m", "d2c.cli", *map(str, args)],
        cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=timeout,
    )


def d2c_popen(*args: str, cwd: Path | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "d2c.cli", *map(str, args)],
        cwd=cwd, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def random_rollout(task, steps: int, seed: int):
    """States (steps+1, nq+nv) and sensors of one rollout of the task from x0 under uniform random controls
    over [-1, 1] (clipped to the limits), and an MjData to look at any of its states with mj_forward."""
    import mujoco
    import numpy as np

    u = task.clip(np.random.default_rng(seed).uniform(-1, 1, (steps, task.nu)))
    with task.system(nthread=1) as system:
        out = system.rollout_full(system.full_state(task.x0), u[None])
    return out.x[0], out.sensordata[0], mujoco.MjData(task.model)


def data_at(task, d, x) -> None:
    """Put state x (nq+nv,) into MjData d and run mj_forward (world positions and frames of x)."""
    import mujoco

    d.qpos[:], d.qvel[:] = x[:task.model.nq], x[task.model.nq:]
    mujoco.mj_forward(task.model, d)


def file_checkpoints(folder: Path) -> tuple[list[dict], Callable[[dict], None]]:
    """A checkpoint hook for :func:`d2c.train.train` that writes every state through the checkpoint file
    format into ``folder`` and keeps what reads back: (the states so far, the hook)."""
    from d2c.checkpoint import decode, encode
    from d2c.fileio import write_npz

    states: list[dict] = []

    def keep(state: dict) -> None:
        path = Path(folder) / f"c{len(states)}.npz"
        write_npz(path, encode({"format": 1}, state))
        states.append(decode(path)[1])

    return states, keep


# Ctrl-C in a terminal reaches a foreground job, whose SIGINT is not ignored. A test run started in the
# background of a non-interactive shell (how CI may start it) hands SIGINT down ignored, and a process
# that starts with it ignored never sees the signal: the child restores Python's handler first.
_AS_IN_A_TERMINAL = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                     "sys.argv[0] = 'd2c'; runpy.run_module('d2c.cli', run_name='__main__')")


def d2c_foreground(*args: str, cwd: Path | None = None) -> subprocess.Popen:
    """``d2c ARGS`` as a terminal's foreground job: SIGINT handled, its own process group (send Ctrl-C to
    the whole group with ``os.killpg(proc.pid, signal.SIGINT)``, as a terminal does)."""
    return subprocess.Popen(
        [sys.executable, "-c", _AS_IN_A_TERMINAL, *map(str, args)], cwd=cwd, env=cli_env(),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )


PENDULUM_XML = """<mujoco model="pendulum">
  <option timestep="0.02"/>
  <worldbody>
    <body name="pole">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom name="pole" type="capsule" fromto="0 0 0 0 0 0.5" size="0.045" mass="1"/>
      <site name="nose" pos="0 0 0.5"/>
    </body>
  </worldbody>
  <actuator><motor name="torque" joint="hinge" gear="1" ctrlrange="-10 10"/></actuator>
</mujoco>
"""

# The example task file, key for key (weights as the built-in pendulum).
PENDULUM_TOML = """name = "my-pendulum"            # optional, default: file name
model = "pendulum.xml"          # MuJoCo XML (its includes resolve relative to the XML)
horizon = 30                    # control steps T (> 0)
control_dt = 0.1                # seconds; a whole multiple of the model timestep
[initial]                       # optional; default: the model's qpos0 and zero velocity
qpos = [3.14159]                # length nq
qvel = [0.0]                    # length nv
[limits]                        # optional; default: the actuators' ctrlrange
low = [-10.0]
high = [10.0]
[cost]
control = 0.01                  # R: a scalar (times identity) or a list (diagonal)
[[cost.term]]                   # any number of terms, each a weighted squared error
kind = "joint"                  # position (angle difference wrapped for hinges) and velocity of a joint
name = "hinge"
target = 0.0
running = 0.0                   # weight per step on the position error (default 0)
terminal = 900.0                # weight at T on the position error (default 0)
velocity_running = 0.0          # same for the joint velocity (target 0)
velocity_terminal = 90.0
[[cost.term]]
kind = "site"                   # or "body" or "geom": world position of the named object
name = "nose"
target = [0.0, 0.0, 0.5]        # 2 (x, y) or 3 (x, y, z) coordinates
running = 0.0
terminal = 10.0
[feedback]                      # closed-loop LQR weights: scalar (times identity) or diagonal list
Q = 10.0
R = 2.0
QT = 100.0
"""


@pytest.fixture
def pendulum_dir(tmp_path: Path) -> Path:
    """A folder with pendulum.xml and task.toml (the issue's format)."""
    (tmp_path / "pendulum.xml").write_text(PENDULUM_XML)
    (tmp_path / "task.toml").write_text(PENDULUM_TOML)
    return tmp_path


@pytest.fixture(scope="module")
def straight20(tmp_path_factory) -> Path:
    """An uninterrupted swimmer3 training with cap 20 (a few seconds), once per test module that asks."""
    d = tmp_path_factory.mktemp("straight")
    r = d2c("train", "swimmer3", "--out", d / "run", "-q", "--max-iterations", "20")
    assert r.returncode == 0, r.stderr
    return d / "run"
