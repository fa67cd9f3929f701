"""d2c.rollout_threads: mujoco.rollout spread over d2c's threads, the calling one among them."""

import mujoco
import mujoco.rollout
import numpy as np
import pytest

from d2c import tasks
from d2c.rollout_threads import ThreadedRollout

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _batch(model: mujoco.MjModel, n: int, nstep: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    s = np.empty(mujoco.mj_stateSize(model, FULL))
    mujoco.mj_getState(model, d, s, FULL)
    x0 = np.tile(s, (n, 1))
    x0[:, 1 + model.nq:1 + model.nq + model.nv] = rng.normal(0.0, 0.5, (n, model.nv))
    return x0, rng.uniform(-1.0, 1.0, (n, nstep, model.nu))


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer3"])
def test_every_chunking_gives_the_bindings_own_result_bit_for_bit(name):
    # The cart-pole hits its rail limits under these controls: the warmstart is read, and must start at zero
    # in every trajectory whatever chunk and thread it lands in.
    model = tasks.load(name).model
    reference = mujoco.rollout.Rollout(nthread=0)
    for n, nstep in [(1, 1), (3, 5), (90, 5), (1000, 2), (40, 60)]:
        x0, u = _batch(model, n, nstep, seed=n)
        want_state, want_sens = reference.rollout(model, mujoco.MjData(model), x0, u)
        for nthread in (1, 2, 3):
            pool = ThreadedRollout(nthread)
            try:
                for _ in range(2):  # a second call on the same (now started) pool too
                    state, sens = pool.rollout(model, [mujoco.MjData(model) for _ in range(nthread)], x0, u)
                    assert np.array_equal(state, want_state) and np.array_equal(sens, want_sens), (n, nstep, nthread)
            finally:
                pool.close()


def test_an_empty_batch_and_wrong_shapes():
    model = tasks.load("pendulum").model
    pool = ThreadedRollout(2)
    datas = [mujoco.MjData(model) for _ in range(2)]
    x0, u = _batch(model, 4, 3)
    try:
        state, sens = pool.rollout(model, datas, x0[:0], u[:0])
        assert state.shape == (0, 3, x0.shape[1]) and sens.shape == (0, 3, model.nsensordata)
        with pytest.raises(ValueError, match=r"initial states \(n, 3\) and controls \(n, nstep, 1\)"):
            pool.rollout(model, datas, x0[:3], u)  # one initial state short
        with pytest.raises(ValueError, match="controls"):
            pool.rollout(model, datas, x0, u[:, :, None])
    finally:
        pool.close()
