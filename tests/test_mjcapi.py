"""The compiled rollouts' view of MuJoCo's C API: the layout check on the installed
mujoco, the addresses the kernel reads, and a kernel cache keyed on the mujoco version."""

import ctypes
import os
import subprocess
import sys

import mujoco
import numpy as np
from conftest import SRC

from d2c import _mjcapi, tasks


def test_layout_check_passes_on_the_installed_mujoco():
    api = _mjcapi.load()
    assert api.version.startswith(mujoco.__version__ + "/")
    assert api.full == int(mujoco.mjtState.mjSTATE_FULLPHYSICS) and api.ctrl == int(mujoco.mjtState.mjSTATE_CTRL)
    assert api.warning_bytes == 8 * int(mujoco.mjtWarning.mjNWARNING)
    for name in ("cartpole", "swimmer3"):  # without and with sensors
        model = tasks.load(name).model
        assert _mjcapi.layout_problems(model, mujoco.MjData(model)) == []


def test_warning_address_is_where_mujoco_counts_a_real_warning():
    model = tasks.load("pendulum").model
    data = mujoco.MjData(model)
    data.qvel[:] = np.inf  # mj_step warns (bad qvel), resets the state and counts the warning
    mujoco.mj_step(model, data)
    _, _, warnings = _mjcapi.data_addresses([data])
    n = int(mujoco.mjtWarning.mjNWARNING)
    raw = np.ctypeslib.as_array((ctypes.c_int32 * (2 * n)).from_address(int(warnings[0]))).reshape(n, 2)
    bad = int(mujoco.mjtWarning.mjWARN_BADQVEL)
    assert raw[bad, 1] == data.warning[bad].number == 1
    assert np.count_nonzero(raw[:, 1]) == 1


def test_sensordata_address_is_the_live_buffer():
    model = tasks.load("swimmer3").model
    data = mujoco.MjData(model)
    assert model.nsensordata > 0
    mujoco.mj_forward(model, data)
    _, sensors, _ = _mjcapi.data_addresses([data])
    raw = np.ctypeslib.as_array((ctypes.c_double * model.nsensordata).from_address(int(sensors[0])))
    data.qpos[:] = 0.3
    mujoco.mj_forward(model, data)  # new sensor values, written where the kernel reads them
    assert np.array_equal(raw, data.sensordata) and np.any(raw != 0)


def test_mismatch_message_is_one_line_with_the_version_and_the_fix():
    message = str(_mjcapi._fail("mjData.warning is not 7 x {int lastinfo, int number}"))
    assert "\n" not in message
    assert f"mujoco {mujoco.__version__}" in message and f"pin mujoco=={_mjcapi.TESTED_MUJOCO}" in message


_CACHE_PROBE = """
import sys
from d2c import _mjcapi
from d2c.feedback_rollout import compile_kernel
_mjcapi.load()
for key in sys.argv[1:]:
    stats = compile_kernel(key).stats
    print(key, sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
"""


def test_kernel_cache_is_keyed_on_the_mujoco_version(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), PYTHONPATH=str(SRC))

    def run(*keys):
        out = subprocess.run([sys.executable, "-c", _CACHE_PROBE, *keys], env=env, capture_output=True, text=True,
                             timeout=300)
        assert out.returncode == 0, out.stderr
        return [line.split() for line in out.stdout.splitlines()]

    # (key, cache hits, cache misses): compiled once per key, loaded by a later process
    assert run("mujoco-a") == [["mujoco-a", "0", "1"]]
    assert run("mujoco-a", "mujoco-b") == [["mujoco-a", "1", "0"], ["mujoco-b", "0", "1"]]
