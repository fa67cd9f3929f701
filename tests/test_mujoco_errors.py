"""A MuJoCo *error* (not a warning) in a rollout: a MujocoError, one line in the CLI, the process alive.

The model: a cart pushed into a wall, with a small ``<size memory="..."/>``. Free,
it needs little memory; once it touches the wall, the constraint solver's stack
does not fit and MuJoCo raises "mj_stackAlloc: out of memory" (an error: with
somewhat less memory it would warn that the arena is full instead, with more it
is fine). Before d2c guarded its rollouts this ended the whole process (exit 1,
MuJoCo's lines on stderr, a fresh run's lock file and MUJOCO_LOG.TXT left behind).

Which sizes do that depends on the MuJoCo release (the probe finds 1400 bytes on
4.0.1, 1100 on 4.2.0, which also warns that the arena is full just before the
error; a fixed 6500 worked on 4.0.1 only), so they are found by probing the
installed one (:func:`memory_sizes`), not written down.
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import d2c
from test_bad_input import assert_one_line_error

from d2c import taskfile
from d2c.checkpoint import Checkpointer
from d2c.mjwarnings import MujocoWarnings
from d2c.rundir import CHECKPOINT_FILE
from d2c.system import MujocoError, MujocoSystem, SimulationDiverged
from d2c.train import TrainConfig, checkpoint_meta, train

WALLED_XML = """<mujoco model="walled">
  <size memory="{memory}"/>
  <option timestep="0.01"/>
  <worldbody>
    <geom name="wall" type="box" pos="{wall} 0 0" size="0.05 0.5 0.5"/>
    <body name="cart"><joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <geom name="cart" type="box" size="0.1 0.1 0.1" mass="1"/></body>
  </worldbody>
  <actuator><motor name="push" joint="x" gear="1" ctrlrange="-1 1"/></actuator>
</mujoco>
"""
STACK_MESSAGE = "mj_stackAlloc: out of memory"
ENOUGH = "64K"

# Reach x = 0.5 in 1.5 s. With the wall at 0.72 the free cart never touches it, but one of
# iLQR's closed-loop line-search candidates does (the open-loop rollouts before it do not).
WALLED_TOML = """model = "walled.xml"
horizon = 30
control_dt = 0.05
{initial}
[cost]
control = 0.01
[[cost.term]]
kind = "joint"
name = "x"
target = 0.5
terminal = 100.0
velocity_terminal = 10.0
"""
# Thrown at the wall: the very first open-loop rollout hits it.
THROWN = "[initial]\nqvel = [3.0]"


def _thrown_outcome(memory: int, wall: float) -> str:
    """What 300 plain mj_steps of the cart thrown at the wall (qvel 3, full push) give:
    ``error`` (the stack message, mid-trajectory), ``warning``, ``ok``, or ``other``."""
    try:
        model = mujoco.MjModel.from_xml_string(WALLED_XML.format(memory=memory, wall=wall))
    except ValueError:
        return "other"  # too small to load at all
    d = mujoco.MjData(model)
    d.qvel[0], d.ctrl[0] = 3.0, 1.0
    for t in range(300):
        try:
            mujoco.mj_step(model, d)
        except mujoco.FatalError as exc:
            return "error" if STACK_MESSAGE in str(exc) and t >= 15 else "other"
        if any(w.number for w in d.warning):
            return "warning"
    return "ok"


@functools.cache
def memory_sizes() -> tuple[str, str]:
    """(too small, warns): the smallest ``<size memory>`` (bytes, in steps of 100) with which the free cart runs
    clean but the cart at the wall raises the stack error, and one with which it only warns that the arena is
    full. Probed on the installed MuJoCo; the far wall (x = 100) is never reached."""
    with MujocoWarnings():  # collected, not printed (nor written to MUJOCO_LOG.TXT)
        return _probe_sizes()


def _probe_sizes() -> tuple[str, str]:
    too_small = warns = None
    for memory in range(100, 20001, 100):
        if _thrown_outcome(memory, wall=100.0) != "ok":
            continue
        hit = _thrown_outcome(memory, wall=0.72)
        if hit == "warning" and warns is None:
            warns = memory
        if hit == "error" and too_small is None:
            too_small = memory
        if too_small is not None and warns is not None:
            return str(too_small), str(warns)
    raise AssertionError(f"no memory size makes this MuJoCo raise the stack error on contact only "
                         f"(too small: {too_small}, warns: {warns})")


def walled_model(memory: str | None = None, wall: float = 0.72) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(WALLED_XML.format(memory=memory or memory_sizes()[0], wall=wall))


def write_task(folder: Path, memory: str | None = None, initial: str = "") -> Path:
    (folder / "walled.xml").write_text(WALLED_XML.format(memory=memory or memory_sizes()[0], wall=0.72))
    (folder / "walled.toml").write_text(WALLED_TOML.format(initial=initial))
    return folder / "walled.toml"


def python_error_step(model: mujoco.MjModel, qvel: float, u: float, substeps: int) -> int:
    """The control step at which plain mj_step (the bindings) raises MuJoCo's error."""
    d = mujoco.MjData(model)
    d.qvel[0], d.ctrl[0] = qvel, u
    for t in range(1000):  # (an arena warning may come first: collected by the module's fixture)
        for _ in range(substeps):
            try:
                mujoco.mj_step(model, d)
            except mujoco.FatalError as exc:
                assert STACK_MESSAGE in str(exc)
                return t
    raise AssertionError("no MuJoCo error")


def test_the_model_really_raises_a_mujoco_error_only_on_contact():
    assert python_error_step(walled_model(), qvel=3.0, u=1.0, substeps=5) >= 3  # mid-trajectory, not at once
    model = walled_model(memory=ENOUGH)  # enough memory: the same push just bounces off the wall
    d = mujoco.MjData(model)
    d.qvel[0] = 3.0
    for _ in range(300):
        mujoco.mj_step(model, d)
    assert not any(w.number for w in d.warning)


def thrown(system: MujocoSystem, n: int, which: int) -> np.ndarray:
    """Initial full states of n carts at rest but number ``which``, thrown at the wall."""
    x0 = np.zeros((n, 2))
    x0[which, 1] = 3.0
    return system.full_state(x0)


def pushed(n: int, horizon: int, which: int) -> np.ndarray:
    """(n, horizon, 1) controls: full push for cart ``which``, none for the others (which stay clear of the wall)."""
    u = np.zeros((n, horizon, 1))
    u[which] = 1.0
    return u


@pytest.fixture(autouse=True)
def collected_warnings():
    """MuJoCo 4.2.0 warns that the arena is full just before the stack error: collected, so that the
    rollouts called here without d2c's CLI around them neither print it nor write MUJOCO_LOG.TXT."""
    with MujocoWarnings() as warnings:
        yield warnings


@pytest.fixture(params=["compile", "interpret"])
def jit(request, monkeypatch):
    """The compiled closed-loop kernel, and its interpreted twin (d2c._jit), which must fail the same way."""
    monkeypatch.setenv("D2C_JIT", request.param)
    return request.param


@pytest.mark.parametrize("nthread", [1, 2])
def test_closed_loop_raises_mujoco_error_at_the_step_plain_mujoco_fails(nthread, jit):
    model = walled_model()
    horizon, x_ref = 40, np.zeros((40, 2))
    with MujocoSystem(model, substeps=5, nthread=nthread) as system:
        with pytest.raises(MujocoError) as caught:
            system.closed_loop(thrown(system, 4, which=2), pushed(4, horizon, 2), None, x_ref, [-1.0], [1.0])
    exc = caught.value
    assert isinstance(exc, SimulationDiverged)  # whoever handles a failed simulation handles this one
    assert exc.step == python_error_step(model, qvel=3.0, u=1.0, substeps=5)
    assert STACK_MESSAGE in exc.mujoco_message and "\n" not in str(exc)
    assert str(exc).startswith(f"MuJoCo error in a closed-loop rollout at control step {exc.step}: {STACK_MESSAGE}")
    assert str(exc).endswith(f'raise <size memory="..."/> in the model (now {memory_sizes()[0]}; MuJoCo\'s arena and '
                             "stack share it)")


def test_after_a_mujoco_error_the_same_system_gives_the_same_results_as_a_fresh_one(jit):
    model = walled_model()
    u_ff, x_ref = np.ones((3, 20, 1)), np.zeros((20, 2))
    K = np.full((20, 1, 2), -0.5)
    with MujocoSystem(model, substeps=5, nthread=2) as system:
        calm = system.full_state(np.zeros((3, 2)))
        before, _ = system.closed_loop(calm, 0.2 * u_ff, K, x_ref, [-1.0], [1.0])
        for _ in range(3):  # the failed MjData are reset, the threads keep no handler behind
            with pytest.raises(MujocoError):
                system.closed_loop(thrown(system, 3, which=0), u_ff, K, x_ref, [-1.0], [1.0])
        after, _ = system.closed_loop(calm, 0.2 * u_ff, K, x_ref, [-1.0], [1.0])
    with MujocoSystem(model, substeps=5, nthread=2) as fresh:
        ref, _ = fresh.closed_loop(calm, 0.2 * u_ff, K, x_ref, [-1.0], [1.0])
    np.testing.assert_array_equal(before.full, ref.full)
    np.testing.assert_array_equal(after.full, ref.full)
    with pytest.raises(mujoco.FatalError):  # the bindings' own guard on this thread still works
        d = mujoco.MjData(model)
        d.qvel[0] = 3.0
        for _ in range(300):
            mujoco.mj_step(model, d)


@pytest.mark.parametrize("nthread", [1, 2])
def test_open_loop_and_one_step_rollouts_raise_mujoco_error(nthread):
    model = walled_model()
    with MujocoSystem(model, substeps=5, nthread=nthread) as system:
        full0 = thrown(system, 5, which=3)
        with pytest.raises(MujocoError, match=f"^MuJoCo error in an open-loop rollout: {STACK_MESSAGE}"):
            system.rollout_full(full0, pushed(5, 40, 3), check=False)
        # one step from a state at the wall, flying at it
        at_wall = system.full_state(np.array([[0.0, 0.0], [0.56, 3.0]]))
        with pytest.raises(MujocoError, match=r"^MuJoCo error in a one-step rollout \(identification\)"):
            system.step_flagged(at_wall, np.ones((2, 1)))
        # and the pool goes on working: the same batch without the thrown cart
        calm = system.full_state(np.zeros((5, 2)))
        out = system.rollout_full(calm, pushed(5, 20, 3))
        assert not out.diverged.any() and np.all(out.x[:, :, 0] < 0.56)


def test_warnings_of_guarded_rollouts_still_reach_the_warning_hook(jit):
    # Less memory: the contacts do not fit the arena, which MuJoCo only warns about. The
    # guard's handler passes warnings on to the handler they went to before.
    model = walled_model(memory=memory_sizes()[1])
    with MujocoSystem(model, substeps=5, nthread=2) as system, MujocoWarnings() as warnings:
        out, _ = system.closed_loop(thrown(system, 2, which=1), pushed(2, 40, 1), None, np.zeros((40, 2)),
                                    [-1.0], [1.0])
    assert out.diverged.tolist() == [False, True]
    assert warnings.count >= 1 and "arena memory" in warnings.first


# ------------------------------------------------------------------ the CLI
def assert_left_as_it_was(folder: Path, names: list[str]) -> None:
    # no run folder, no lock file, no MUJOCO_LOG.TXT from MuJoCo's default handler
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def test_train_stops_with_one_line_when_mujoco_errors_in_an_open_loop_rollout(tmp_path: Path) -> None:
    write_task(tmp_path, initial=THROWN)
    r = d2c("train", "walled.toml", "--out", "run", cwd=tmp_path)
    too_small = memory_sizes()[0]
    assert_one_line_error(r, "MuJoCo error in an open-loop rollout", STACK_MESSAGE, f"narena = {too_small}",
                          f'raise <size memory="..."/> in the model (now {too_small}')
    assert_left_as_it_was(tmp_path, ["walled.toml", "walled.xml"])


def test_train_stops_with_one_line_when_mujoco_errors_in_the_compiled_closed_loop(tmp_path: Path) -> None:
    write_task(tmp_path)
    # One plain start: its line search drives the cart into the wall (grown by default, the short prefixes
    # never get there and the run trains).
    r = d2c("train", "walled.toml", "--out", "run", "--warm-start", "none", cwd=tmp_path)
    line = assert_one_line_error(r, "MuJoCo error in a closed-loop rollout at control step ", STACK_MESSAGE,
                                 f'raise <size memory="..."/> in the model (now {memory_sizes()[0]}')
    assert "ERROR" not in r.stderr.replace(line, "") and not r.stdout.strip()
    assert_left_as_it_was(tmp_path, ["walled.toml", "walled.xml"])
    # the same task with enough memory trains
    write_task(tmp_path, memory=ENOUGH)
    r = d2c("train", "walled.toml", "--out", "run", "-q", "--warm-start", "none", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "run" / "policy.npz").is_file()


def test_a_resume_that_meets_a_mujoco_error_keeps_the_checkpoint_byte_for_byte(tmp_path: Path) -> None:
    # A real checkpoint of this task: the optimiser state of a run of its twin with enough
    # memory (same sizes, same arrays), written with this task's own record.
    twin = tmp_path / "twin"
    twin.mkdir()
    config = TrainConfig(task="walled.toml", max_iterations=3, warm_start="none")  # one plain start, as above
    states = []
    train(taskfile.load(write_task(twin, memory=ENOUGH, initial=THROWN)), config, checkpoint=states.append)
    task = taskfile.load(write_task(tmp_path, initial=THROWN))
    ckpt = Checkpointer(tmp_path / "run", checkpoint_meta(task, config), min_seconds=0)
    ckpt(states[0])
    before = (tmp_path / "run" / CHECKPOINT_FILE).read_bytes()
    r = d2c("train", "walled.toml", "--out", "run", "--resume", "--max-iterations", "3", "--warm-start", "none",
            cwd=tmp_path)
    assert_one_line_error(r, "MuJoCo error in a ", STACK_MESSAGE)
    assert (tmp_path / "run" / CHECKPOINT_FILE).read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [CHECKPOINT_FILE]
    assert_left_as_it_was(tmp_path, ["run", "twin", "walled.toml", "walled.xml"])


def test_the_guard_is_built_here_and_its_unguarded_fallback_steps_as_mj_step():
    import ctypes

    from llvmlite import binding as llvm

    from d2c import _mjcapi, _mjguard

    _mjcapi.load()
    assert _mjguard.guarded == _mjguard.GUARDED  # no silent fallback where the guard can work
    # The fallback (no pthreads, or an LLVM without opaque pointers), compiled on its own.
    engine = llvm.create_mcjit_compiler(llvm.parse_assembly(_mjguard.ir(guard=False)),
                                        llvm.Target.from_default_triple().create_target_machine())
    engine.finalize_object()
    step = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_uint64, ctypes.c_uint64, ctypes.c_int64, ctypes.c_uint64)(
        engine.get_function_address(_mjguard.SYMBOL))
    model = walled_model(memory=ENOUGH)
    mine, ref = mujoco.MjData(model), mujoco.MjData(model)
    mine.qvel[0] = ref.qvel[0] = 3.0
    assert step(model._address, mine._address, 70, 0) == 0
    for _ in range(70):
        mujoco.mj_step(model, ref)
    assert mine.time == ref.time and np.array_equal(mine.qpos, ref.qpos) and np.array_equal(mine.qvel, ref.qvel)
