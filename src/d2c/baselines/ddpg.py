"""DDPG on a d2c task with Stable-Baselines3 (the paper's baseline, Section V).

Needs the optional extra: ``pip install torch==2.13.0`` (the CPU build) *first*,
then ``pip install 'd2c[baselines]'`` (stable-baselines3, gymnasium).

Defaults as the authors ran it (the D2C paper's Section V): actor and critic 400-300
ReLU, Adam with learning rate 1e-3, Ornstein-Uhlenbeck exploration noise
(theta 0.15, sigma 0.3 of the half-range, dt = the control step); the rest are
SB3's DDPG defaults (replay buffer 1e6, batch 256, tau 0.005, gamma 0.99, one
gradient step per env step, 100 warm-up steps). The environment is
:class:`d2c.envs.D2CEnv`: the same model, control step, horizon, start and
limits as D2C, reward = minus the d2c step cost times ``reward_scale``. The
scale only conditions the critic's regression (the optimal policy does not
depend on it); by default it is 1 / (cost of the all-mid-range-control episode),
so episode returns are of order 1. Costs are always logged unscaled.

Training stops at a wall-clock budget (``seconds``) or a step budget (``steps``),
whichever comes first, checked after every env step. The clock counts learning
(env steps and gradient updates) and excludes the periodic greedy evaluations
that measure the policy's noiseless cost. torch runs on ``threads`` (1) threads.
"""

from __future__ import annotations

import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from d2c.task import Task

if TYPE_CHECKING:  # gymnasium is optional: d2c.envs is imported where it is used
    from d2c.envs import D2CEnv


class MissingBaselines(ImportError):
    """The optional DDPG dependencies (torch, stable-baselines3, gymnasium) are not installed."""


def require_baselines() -> None:
    """Raise MissingBaselines (one line: what to install) if the optional DDPG dependencies are missing."""
    missing = []
    for mod in ("torch", "stable_baselines3", "gymnasium"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise MissingBaselines(
            f"DDPG needs {', '.join(missing)}: pip install torch==2.13.0 (the CPU build, first), "
            "then pip install 'd2c[baselines]'"
        )


@dataclass
class DDPGConfig:
    """DDPG settings; every field can be changed, the defaults follow the authors' settings.

    seconds / steps: wall-clock and env-step budgets (None: no such limit; one must be set).
    reward_scale: None for 1 / (cost of the mid-range-control episode).
    noise_sigma / noise_theta / noise_dt: OU exploration noise on the normalised
        action (sigma in units of the half-range; dt None: the control step).
    eval_every: greedy (noiseless) evaluation every this many training episodes.
    """

    seconds: float | None = None
    steps: int | None = None
    seed: int = 0
    net_arch: list[int] = field(default_factory=lambda: [400, 300])
    learning_rate: float = 1e-3
    buffer_size: int = 1_000_000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    learning_starts: int = 100
    train_freq: int = 1
    gradient_steps: int = 1
    noise_sigma: float = 0.3
    noise_theta: float = 0.15
    noise_dt: float | None = None
    reward_scale: float | None = None
    eval_every: int = 10
    threads: int = 1

    def check(self) -> None:
        if self.seconds is None and self.steps is None:
            raise ValueError("DDPG needs a budget: give seconds or steps")
        if self.seconds is not None and not (np.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"the DDPG time budget must be a positive number of seconds, got {self.seconds!r}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"the DDPG step budget must be >= 1, got {self.steps!r}")
        if not self.net_arch or any(int(n) < 1 for n in self.net_arch):
            raise ValueError(f"net_arch must be a list of positive layer sizes, got {self.net_arch!r}")
        for name in ("learning_rate", "tau", "noise_theta"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma!r}")
        if self.noise_sigma < 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma!r}")
        if self.reward_scale is not None and not (np.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ValueError(f"reward_scale must be positive, got {self.reward_scale!r}")
        for name in ("buffer_size", "batch_size", "train_freq", "gradient_steps", "eval_every", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts!r}")


@dataclass
class DDPGResult:
    """A trained DDPG agent and its training log.

    episodes: one dict per finished training episode (with exploration noise):
        seconds (training clock at its end), steps, cost, terminal_error.
    evaluations: greedy (noiseless) episodes: seconds, steps, cost, terminal_error.
    """

    model: Any
    env: "D2CEnv"
    config: DDPGConfig
    train_seconds: float
    env_steps: int
    episodes: list[dict] = field(default_factory=list)
    evaluations: list[dict] = field(default_factory=list)
    final_cost: float = float("nan")
    terminal_error: float = float("nan")
    reward_scale: float = 1.0
    stop_reason: str = ""

    def summary(self) -> dict:
        return {
            "train_seconds": self.train_seconds,
            "env_steps": self.env_steps,
            "episodes": len(self.episodes),
            "final_cost": self.final_cost,
            "terminal_error": self.terminal_error,
            "best_greedy_cost": min((e["cost"] for e in self.evaluations), default=None),
            "reward_scale": self.reward_scale,
            "stop_reason": self.stop_reason,
            "steps_per_second": self.env_steps / self.train_seconds if self.train_seconds > 0 else None,
            "config": asdict(self.config),
        }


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


def train_ddpg(task: Task, config: DDPGConfig, progress: Callable[[dict], Any] | None = None) -> DDPGResult:
    """Train DDPG on ``task`` until the budget runs out.

    Args:
        progress: called with each finished training episode's log entry.
    """
    require_baselines()
    config.check()
    import torch
    from stable_baselines3 import DDPG
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    from d2c.envs import D2CEnv

    torch.set_num_threads(int(config.threads))
    scale = config.reward_scale if config.reward_scale is not None else default_reward_scale(task)
    env = D2CEnv(task, reward_scale=scale)
    eval_env = D2CEnv(task)
    nu = task.nu
    noise = OrnsteinUhlenbeckActionNoise(
        mean=np.zeros(nu), sigma=config.noise_sigma * np.ones(nu), theta=config.noise_theta,
        dt=config.noise_dt if config.noise_dt is not None else task.control_dt,
    )
    arch = [int(n) for n in config.net_arch]
    model = DDPG(
        "MlpPolicy", env, learning_rate=config.learning_rate, buffer_size=int(config.buffer_size),
        learning_starts=int(config.learning_starts), batch_size=int(config.batch_size), tau=config.tau,
        gamma=config.gamma, train_freq=int(config.train_freq), gradient_steps=int(config.gradient_steps),
        action_noise=noise, policy_kwargs={"net_arch": {"pi": arch, "qf": arch}, "activation_fn": torch.nn.ReLU},
        seed=config.seed, device="cpu", verbose=0,
    )

    # Defined in here (which makes this function long): SB3 is an optional extra, imported only
    # when training, and its callback base class with it.
    class Budget(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.episodes: list[dict] = []
            self.evaluations: list[dict] = []
            self.paused = 0.0
            self.t0 = 0.0
            self.reason = ""

        def clock(self) -> float:
            return time.perf_counter() - self.t0 - self.paused

        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_step(self) -> bool:
            now = self.clock()
            steps = self.num_timesteps
            for info in self.locals.get("infos", []):
                if "episode_cost" in info:
                    entry = {"seconds": now, "steps": steps, "cost": info["episode_cost"],
                             "terminal_error": info["terminal_error"], "diverged": bool(info["diverged"])}
                    self.episodes.append(entry)
                    if progress is not None:
                        progress(entry)
                    if len(self.episodes) % int(config.eval_every) == 0:
                        self.evaluate(now, steps)
            if config.seconds is not None and now >= config.seconds:
                self.reason = f"time budget of {config.seconds:g} s reached"
                return False
            if config.steps is not None and steps >= config.steps:
                self.reason = f"step budget of {config.steps} env steps reached"
                return False
            return True

        def evaluate(self, now: float, steps: int) -> None:
            t = time.perf_counter()
            g = greedy_episode(self.model, eval_env)
            self.evaluations.append({"seconds": now, "steps": steps, "cost": g["cost"],
                                     "terminal_error": g["terminal_error"], "diverged": g["diverged"]})
            self.paused += time.perf_counter() - t

    cb = Budget()
    total = int(config.steps) if config.steps is not None else 2**62
    model.learn(total_timesteps=total, callback=cb, progress_bar=False)
    train_seconds = cb.clock()
    env_steps = int(model.num_timesteps)
    final = greedy_episode(model, eval_env)
    cb.evaluations.append({"seconds": train_seconds, "steps": env_steps, "cost": final["cost"],
                           "terminal_error": final["terminal_error"], "diverged": final["diverged"]})
    return DDPGResult(
        model=model, env=eval_env, config=config, train_seconds=train_seconds, env_steps=env_steps,
        episodes=cb.episodes, evaluations=cb.evaluations, final_cost=float(final["cost"]),
        terminal_error=float(final["terminal_error"]), reward_scale=float(scale),
        stop_reason=cb.reason or "total_timesteps reached",
    )


def model_bytes(model) -> bytes:
    """The SB3 zip of a model, in memory (to write it atomically)."""
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


def load_model(path: str | Path, task: Task, threads: int = 1):
    """Load a saved agent with its evaluation environment."""
    require_baselines()
    import torch
    from stable_baselines3 import DDPG

    from d2c.envs import D2CEnv

    torch.set_num_threads(int(threads))
    env = D2CEnv(task)
    model = DDPG.load(str(path), env=env, device="cpu")
    return model, env
