"""What an RL run's checkpoint holds beyond SB3's model.zip, as plain arrays.

SB3's ``model.save`` keeps the networks, optimisers and counters but not the
replay buffer, the global random generators (numpy's, torch's, Python's, the
action space's) or the environment's mid-episode state. Restoring all of them
is what makes a run continued from disk take the very same steps as one that
never stopped (checked by a test). Everything here is a flat ``name -> array``
dict, written as one ``.npz``; no pickle.
"""

from __future__ import annotations

import random

import numpy as np

_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def buffer_arrays(buffer) -> dict[str, np.ndarray]:
    """The filled part of an SB3 ReplayBuffer (n = pos, or the size once it is full)."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    out = {f"buffer_{k}": np.asarray(getattr(buffer, k)[:n]) for k in _BUFFER_FIELDS}
    out["buffer_pos"] = np.array(buffer.pos)
    out["buffer_full"] = np.array(bool(buffer.full))
    return out


def restore_buffer(buffer, arrays: dict[str, np.ndarray]) -> None:
    for k in _BUFFER_FIELDS:
        a = arrays[f"buffer_{k}"]
        getattr(buffer, k)[: len(a)] = a
    buffer.pos = int(arrays["buffer_pos"])
    buffer.full = bool(arrays["buffer_full"])


def rng_arrays(action_space) -> dict[str, np.ndarray]:
    """numpy's legacy global generator, torch's CPU generator, Python's, and the action space's PCG64."""
    import torch

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    bg = action_space.np_random.bit_generator.state
    return {
        "rng_numpy_keys": np.asarray(keys, dtype=np.uint32),
        "rng_numpy_rest": np.array([pos, has_gauss], dtype=np.int64),
        "rng_numpy_gauss": np.array(cached, dtype=float),
        "rng_torch": torch.get_rng_state().numpy().copy(),
        "rng_python": np.asarray(internal, dtype=np.uint64),
        "rng_python_version": np.array(version),
        "rng_python_gauss": np.zeros(0) if gauss is None else np.array([gauss], dtype=float),
        # PCG64's 128-bit state and increment, as decimal strings (numpy has no 128-bit int).
        "rng_space": np.array([bg["bit_generator"], str(bg["state"]["state"]), str(bg["state"]["inc"]),
                               str(bg["has_uint32"]), str(bg["uinteger"])]),
    }


def restore_rng(action_space, arrays: dict[str, np.ndarray]) -> None:
    import torch

    pos, has_gauss = (int(v) for v in arrays["rng_numpy_rest"])
    np.random.set_state(("MT19937", arrays["rng_numpy_keys"], pos, has_gauss, float(arrays["rng_numpy_gauss"])))
    torch.set_rng_state(torch.from_numpy(np.ascontiguousarray(arrays["rng_torch"])))
    gauss = arrays["rng_python_gauss"]
    random.setstate((int(arrays["rng_python_version"]), tuple(int(v) for v in arrays["rng_python"]),
                     float(gauss[0]) if gauss.size else None))
    name, state, inc, has_uint32, uinteger = (str(v) for v in arrays["rng_space"])
    action_space.np_random.bit_generator.state = {
        "bit_generator": name, "state": {"state": int(state), "inc": int(inc)},
        "has_uint32": int(has_uint32), "uinteger": int(uinteger)}


def env_arrays(env, model) -> dict[str, np.ndarray]:
    """The D2CEnv's episode in progress and the algorithm's last observation (which SB3 does not save)."""
    out = {f"env_{k}": v for k, v in env.get_state().items()}
    out["last_obs"] = np.asarray(model._last_obs)
    out["last_episode_starts"] = np.asarray(model._last_episode_starts)
    noise = getattr(model.action_noise, "noise_prev", None)
    if noise is not None:
        out["ou_noise_prev"] = np.asarray(noise)
    return out


def restore_env(env, model, arrays: dict[str, np.ndarray]) -> None:
    env.set_state({k[len("env_"):]: v for k, v in arrays.items() if k.startswith("env_")})
    model._last_obs = arrays["last_obs"]
    model._last_episode_starts = arrays["last_episode_starts"]
    if "ou_noise_prev" in arrays and model.action_noise is not None:
        model.action_noise.noise_prev = arrays["ou_noise_prev"]
