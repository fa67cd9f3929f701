"""The interpreted twins of the compiled kernels (d2c._jit): bit-identical results, and a first run on an
empty numba cache that runs them while a background process fills the cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import cli_env

from d2c import _jit, tasks
from d2c.lqr import box_qp, ilqr_backward


@pytest.fixture
def jit(monkeypatch):
    def use(mode: str) -> None:
        monkeypatch.setenv("D2C_JIT", mode)
    return use


def both(jit, f):
    jit("compile")
    a = f()
    jit("interpret")
    b = f()
    return a, b


@pytest.mark.parametrize("regularization", ["state", "control"])
@pytest.mark.parametrize("seed", range(4))
def test_the_interpreted_backward_pass_is_bit_identical(jit, regularization, seed):
    rng = np.random.default_rng(seed)
    T, nx, nu = 12, 4, 2
    A = np.eye(nx) + 0.1 * rng.standard_normal((T, nx, nx))
    B = rng.standard_normal((T, nx, nu))
    M = rng.standard_normal((T + 1, nx, nx))
    lxx = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(nx)
    lx, lu = rng.standard_normal((T + 1, nx)), rng.standard_normal((T, nu))
    luu = np.broadcast_to(0.5 * np.eye(nu), (T, nu, nu)).copy()
    lux = 0.1 * rng.standard_normal((T, nu, nx))
    lim = rng.uniform(0.05, 0.5, (T, nu))  # tight: many clamped steps, the box-QP's every branch

    def run():
        bp = ilqr_backward(A, B, lx, lxx, lu, luu, lux, 0.01 * seed, -lim, lim, None, regularization)
        return bp.k, bp.K, bp.expected, bp.failed_at, bp.clamped

    a, b = both(jit, run)
    assert a[4] > 0  # limits active
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p, q)


def test_the_interpreted_box_qp_is_bit_identical(jit):
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = int(rng.integers(1, 6))
        M = rng.standard_normal((n, n))
        H, g = M @ M.T + 0.01 * np.eye(n), 3 * rng.standard_normal(n)
        lo, hi = -rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)
        x0 = rng.uniform(lo, hi)
        a, b = both(jit, lambda: box_qp(H, g, lo, hi, x0=x0))
        np.testing.assert_array_equal(a.x, b.x)
        assert a.ok == b.ok and (a.free == b.free).all()


@pytest.mark.parametrize("name", tasks.names())
def test_the_interpreted_closed_loop_is_bit_identical_on_every_task(jit, name):
    task = tasks.load(name)
    rng = np.random.default_rng(1)
    with task.system(2) as system:
        T, n = min(task.horizon, 40), 5
        full0 = system.full_state(task.x0)
        u = rng.uniform(task.control_low, task.control_high, (n, T, system.nu))
        # two laws (the line search's stack of optimiser states), around a jittered reference
        x_ref = np.repeat(system.state_of(full0)[None, None], 2, 0).repeat(T, 1)
        x_ref = x_ref + 0.01 * rng.standard_normal(x_ref.shape)
        K = 0.3 * rng.standard_normal((2, T, system.nu, system.nx))
        group = np.array([0, 1, 0, 1, 1])
        a, b = both(jit, lambda: system.closed_loop(full0, u, K, x_ref, task.control_low, task.control_high,
                                                    group=group))
    for field in ("x", "full", "sensordata", "diverged"):
        np.testing.assert_array_equal(getattr(a[0], field), getattr(b[0], field))
    np.testing.assert_array_equal(a[1], b[1])


def test_training_gives_the_same_policy_interpreted_and_compiled(jit):
    from d2c.train import TrainConfig, train

    task = tasks.load("pendulum")
    a, b = both(jit, lambda: train(task, TrainConfig(task="pendulum", threads=2)))
    for field in ("u_nominal", "x_nominal", "K", "A", "B"):
        np.testing.assert_array_equal(getattr(a.policy, field), getattr(b.policy, field))
    assert a.summary["final_cost"] == b.summary["final_cost"]


def test_size_decides_and_a_warm_cache_means_compiled(monkeypatch):
    monkeypatch.delenv("D2C_JIT", raising=False)
    monkeypatch.setattr(_jit, "_compiled_in_use", False)
    monkeypatch.setattr(_jit, "cache_is_warm", lambda: False)
    started = []
    monkeypatch.setattr(_jit, "start_background_compile", lambda: started.append(1))
    assert not _jit.use_compiled(_jit.SMALL) and started  # small, cold: interpreted, compile in the background
    assert _jit.use_compiled(_jit.SMALL + 1)  # large: compiled in the foreground, and from then on
    assert _jit.use_compiled(1)


_PROBE = "import d2c.feedback_rollout, d2c.lqr\nfrom d2c import _jit\nprint(_jit.cache_is_warm())"


def test_a_first_run_on_an_empty_cache_interprets_and_fills_the_cache_in_the_background(tmp_path):
    env = dict(cli_env(), NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    env.pop("D2C_JIT", None)

    def warm() -> bool:
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip() == "True"

    assert not warm()
    r = subprocess.run([sys.executable, "-m", "d2c.cli", "train", "pendulum", "--out", str(tmp_path / "run"), "-q"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    deadline = time.monotonic() + 240  # the background compile: about 10 s of CPU on an idle core
    while not warm():
        assert time.monotonic() < deadline, "the background compile did not fill the cache"
        time.sleep(2)
    r2 = subprocess.run([sys.executable, "-m", "d2c.cli", "train", "pendulum", "--out", str(tmp_path / "run2"), "-q"],
                        env=env, capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0, r2.stderr
    assert json.loads((tmp_path / "run2" / "summary.json").read_text())["final_cost"] == summary["final_cost"]
    assert (tmp_path / "run" / "policy.npz").read_bytes() == (tmp_path / "run2" / "policy.npz").read_bytes()
    assert os.listdir(tmp_path / "numba")


def test_a_compile_into_one_cache_does_not_turn_away_a_compile_into_another(tmp_path, monkeypatch):
    import fcntl

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "a"))
    lock_a = _jit._lock_path()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "b"))
    lock_b = _jit._lock_path()
    assert lock_a != lock_b
    loaded = []
    monkeypatch.setattr(_jit, "_kernels", [("m", lambda: False, lambda: loaded.append(1))])
    with open(lock_a, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a compile into cache a is running
        assert _jit._compile_all([]) == 0 and loaded == [1]  # the one into cache b still runs
        monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "a"))
        assert _jit._compile_all([]) == 0 and loaded == [1]  # a second one into cache a is turned away
    os.unlink(lock_a)
    os.unlink(lock_b)
