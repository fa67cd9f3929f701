"""Importing d2c changes nothing and loads nothing heavy; rendering and BLAS threads
are set up where they take effect (each check in a fresh process: the test process
has imported everything and set MUJOCO_GL and the BLAS variables already)."""

import os
import subprocess
import sys

import pytest

from conftest import SRC
from PIL import Image

from d2c import tasks
from d2c import rundir
from d2c.train import TrainConfig, train

_BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _env(*unset: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in unset and k != "D2C_DEBUG"}
    env["PYTHONPATH"] = str(SRC)
    return env


def _python(code: str, env: dict[str, str], timeout: float = 120) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return out


def test_import_d2c_leaves_the_environment_alone_and_compiles_nothing():
    _python(
        "import os, sys\n"
        "import d2c\n"
        "assert 'MUJOCO_GL' not in os.environ\n"
        "assert not {'numpy', 'mujoco'} & set(sys.modules), sorted(sys.modules)\n"
        "import d2c.system\n"
        "assert 'MUJOCO_GL' not in os.environ\n"
        "heavy = {'numba', 'llvmlite', 'd2c.feedback_rollout', 'd2c._mjcapi', 'd2c.lqr'} & set(sys.modules)\n"
        "assert not heavy, heavy\n"
        "from d2c import Policy, identify_ltv, tvlqr\n"  # the package's names still resolve, on access
        "assert Policy.__module__ == 'd2c.policy' and callable(identify_ltv) and callable(tvlqr)\n",
        _env("MUJOCO_GL"),
    )


def test_closed_loop_compiles_on_first_use():
    _python(
        "import sys\n"
        "import numpy as np\n"
        "from d2c import tasks\n"
        "task = tasks.load('pendulum')\n"
        "system = task.system(1)\n"
        "assert 'd2c.feedback_rollout' not in sys.modules\n"
        "x_ref = np.repeat(task.x0[None], 3, axis=0)\n"
        "out, _ = system.closed_loop(system.full_state(task.x0), np.zeros((2, 3, task.nu)), None, x_ref,\n"
        "                            task.control_low, task.control_high)\n"
        "assert 'd2c.feedback_rollout' in sys.modules and out.x.shape == (2, 4, 2)\n",
        _env("MUJOCO_GL"),
    )


def test_train_runs_blas_on_one_thread_without_the_environment_variables():
    out = _python(
        "import os\n"
        "import threadpoolctl\n"
        "from d2c import tasks\n"
        "from d2c.train import TrainConfig, train\n"
        "def blas_threads():\n"
        "    return max(i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas')\n"
        "seen = []\n"
        "train(tasks.load('pendulum'), TrainConfig(task='pendulum', max_iterations=2),\n"
        "      callback=lambda it, cost, info: seen.append(blas_threads()))\n"
        "assert seen and set(seen) == {1}, seen\n"
        "print(blas_threads())\n",
        _env(*_BLAS_VARIABLES),
    )
    if len(os.sched_getaffinity(0)) > 1:  # otherwise one thread is all OpenBLAS would take anyway
        assert int(out.stdout.split()[-1]) > 1  # outside the pipeline, OpenBLAS's default: the limit did it


def test_render_without_mujoco_gl(tmp_path):
    task = tasks.load("pendulum")
    result = train(task, TrainConfig(task="pendulum", max_iterations=3))
    rundir.write(tmp_path / "run", task, result.policy, result.summary, seed=0)
    gif = tmp_path / "v.gif"
    out = subprocess.run(
        [sys.executable, "-m", "d2c.cli", "render", str(tmp_path / "run"), "--out", str(gif), "--width", "64",
         "--height", "48"],
        env=_env("MUJOCO_GL"), capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "GLFW" not in out.stderr
    with Image.open(gif) as im:
        assert im.size == (64, 48) and im.n_frames == 76


_FIRST_CLOSED_LOOP = (
    "import os\n"
    "import numpy as np\n"
    "import numba\n"
    "from d2c import tasks\n"
    "before = dict(os.environ)\n"
    "task = tasks.load('pendulum')\n"
    "with task.system(2) as system:\n"
    "    x_ref = np.repeat(task.x0[None], 3, axis=0)\n"
    "    system.closed_loop(system.full_state(task.x0), np.zeros((2, 3, task.nu)), None, x_ref,\n"
    "                       task.control_low, task.control_high)\n"
    "assert dict(os.environ) == before\n"
    "print('layer', numba.threading_layer())\n"
)


def test_numba_threads_start_passive_unless_the_user_chose_and_the_environment_stays():
    # libgomp prints the settings it read at load (OMP_DISPLAY_ENV): the compiled closed loop's pool must come up
    # with threads that do not spin (they took the one-step rollouts' core, docs/design-ilqr.md), a user's own
    # choice must win, and the process's environment must be as it was.
    env = _env("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
    env.update(OMP_DISPLAY_ENV="VERBOSE", D2C_JIT="compile")
    ours = _python(_FIRST_CLOSED_LOOP, env)
    if "layer omp" not in ours.stdout or "GOMP_SPINCOUNT" not in ours.stderr:
        pytest.skip("numba's threading layer here is not libgomp's OpenMP")
    assert "GOMP_SPINCOUNT = '0'" in ours.stderr
    theirs = _python(_FIRST_CLOSED_LOOP, dict(env, OMP_WAIT_POLICY="ACTIVE"))
    assert "OMP_WAIT_POLICY = 'ACTIVE'" in theirs.stderr and "GOMP_SPINCOUNT = '0'" not in theirs.stderr
