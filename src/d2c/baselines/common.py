"""What every RL baseline shares: the dependency check, the reward scale, greedy episodes, the actor as a policy.

Needs the optional extra: ``pip install torch==2.13.0`` (the CPU build) *first*,
then ``pip install 'd2c[baselines]'`` (stable-baselines3, gymnasium).

The environment is :class:`d2c.envs.D2CEnv`: the same model, control step,
horizon, start and limits as D2C, reward = minus the d2c step cost times
``reward_scale``. The scale only conditions the critic's regression (the
optimal policy does not depend on it); by default it is 1 / (cost of the
all-mid-range-control episode), so episode returns are of order 1. Costs are
always logged unscaled.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import numpy as np

from d2c.task import Task

if TYPE_CHECKING:  # gymnasium is optional: d2c.envs is imported where it is used
    from d2c.envs import D2CEnv


class MissingBaselines(ImportError):
    """The optional RL dependencies (torch, stable-baselines3, gymnasium) are not installed."""


def require_baselines() -> None:
    """Raise MissingBaselines (one line: what to install) if the optional RL dependencies are missing."""
    missing = []
    for mod in ("torch", "stable_baselines3", "gymnasium"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise MissingBaselines(
            f"the RL baselines need {', '.join(missing)}: pip install torch==2.13.0 (the CPU build, first), "
            "then pip install 'd2c[baselines]'"
        )


def default_reward_scale(task: Task) -> float:
    """1 / (cost of the episode with every control at mid-range), or 1 if that cost is 0."""
    mid = 0.5 * (task.control_high + task.control_low)
    u = np.broadcast_to(mid, (task.horizon, task.nu))
    with task.system(nthread=1) as system:
        r = system.rollout(task.x0, u, check=False)
    if r.diverged[0]:
        return 1.0
    c = float(task.cost.total(r.x[0], u, r.sensordata[0]))
    return 1.0 / c if c > 0 and np.isfinite(c) else 1.0


def greedy_episode(model, env: D2CEnv) -> dict:
    """One noiseless episode of the agent: cost, terminal error, controls."""
    obs, _ = env.reset()
    us = []
    while True:
        a, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(a)
        us.append(info["u"])
        if terminated or truncated:
            return {"cost": info["episode_cost"], "terminal_error": info["terminal_error"],
                    "diverged": bool(info["diverged"]), "u": np.asarray(us)}


class ActorPolicy:
    """A trained agent behind the interface of :func:`d2c.evaluate.simulate`.

    ``act(t, x, noise)`` = clip(control(actor(obs(x, t))) + noise, low, high):
    the noise is added to the agent's control before clipping, exactly as for
    the D2C policy.
    """

    def __init__(self, model, env: D2CEnv):
        self.model = model
        self.env = env
        self.control_low = env.task.control_low
        self.control_high = env.task.control_high

    @property
    def horizon(self) -> int:
        return self.env.task.horizon

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        obs = self.env.features(x, None, t).astype(np.float32)
        a, _ = self.model.predict(obs, deterministic=True)
        u = self.env.control(a)
        if noise is not None:
            u = u + noise
        return np.clip(u, self.control_low, self.control_high)


def model_bytes(model) -> bytes:
    """The SB3 zip of a model, in memory (to write it atomically)."""
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


