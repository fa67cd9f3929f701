"""RL algorithms, their two documented presets, and the flat config of one RL run.

Algorithms (all Stable-Baselines3, on the same :class:`d2c.envs.D2CEnv`): ``ddpg``,
``td3``, ``sac``. Presets:

- ``paper``: the D2C paper's DDPG (Section V): actor and critic 400-300 ReLU, Adam
  1e-3, Ornstein-Uhlenbeck exploration (sigma 0.3 of the half-range, theta 0.15,
  dt = the control step), gamma 0.99, replay 1e6, batch 256, tau 0.005, 100
  warm-up steps. TD3 gets the same settings (plus its own target smoothing and
  delayed actor); SAC the same network, rate and discount with its own entropy
  exploration.
- ``tuned``: rl-baselines3-zoo's Pendulum-v1 settings, which solve that task in
  20k steps with all three (gamma 0.98, replay 2e5, 10k random warm-up steps,
  Gaussian action noise 0.1 for DDPG / TD3, lr 1e-3, 400-300 for DDPG / TD3 and
  SAC's own 256-256), adapted to our finite horizons in one way: gamma is
  ``max(0.98, 1 - 1/T)``, so that the discount still reaches the terminal cost on
  long episodes (the zoo's Swimmer presets use 0.9999 for the same reason); on
  the 30-step pendulum and cart-pole it is the zoo's 0.98.

Every field can be overridden (``d2c compare --rl-set KEY=VALUE``). The budget
``steps`` is in env steps (control steps); ``seconds`` is an optional wall cap.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ALGOS = ("ddpg", "td3", "sac")
PRESETS = ("paper", "tuned")

_PAPER = dict(net_arch=[400, 300], learning_rate=1e-3, buffer_size=1_000_000, batch_size=256, tau=0.005, gamma=0.99,
              learning_starts=100, action_noise="ou", noise_sigma=0.3, noise_theta=0.15)
_TUNED = dict(net_arch=[400, 300], learning_rate=1e-3, buffer_size=200_000, batch_size=256, tau=0.005, gamma=None,
              learning_starts=10_000, action_noise="normal", noise_sigma=0.1)
_SETTINGS = {
    ("paper", "ddpg"): _PAPER,
    ("paper", "td3"): _PAPER,
    ("paper", "sac"): {**_PAPER, "action_noise": "none"},
    ("tuned", "ddpg"): _TUNED,
    ("tuned", "td3"): _TUNED,
    ("tuned", "sac"): {**_TUNED, "net_arch": [256, 256], "learning_starts": 100, "action_noise": "none"},
}


@dataclass
class RLConfig:
    """One RL run: algorithm, preset and every setting (a preset fills them; any can be changed).

    steps: env-step budget (control steps; required). seconds: optional wall-clock cap (training
        only, greedy evaluations excluded); a run stopped by it can be continued later.
    gamma: None for the horizon rule max(0.98, 1 - 1/T).
    action_noise: "ou" (Ornstein-Uhlenbeck, dt = the control step), "normal" or "none", on the
        normalised action, sigma in units of the half-range.
    eval_every: greedy (noiseless) evaluation every this many env steps (None: about 1000,
        rounded to whole episodes). chunk_steps: a checkpoint every this many env steps.
    reward_scale: None for 1 / (cost of the mid-range-control episode).
    """

    algo: str
    preset: str = "tuned"
    steps: int = 50_000
    seconds: float | None = None
    seed: int = 0
    net_arch: list[int] = field(default_factory=lambda: [400, 300])
    learning_rate: float = 1e-3
    buffer_size: int = 200_000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float | None = None
    learning_starts: int = 10_000
    train_freq: int = 1
    gradient_steps: int = 1
    action_noise: str = "normal"
    noise_sigma: float = 0.1
    noise_theta: float = 0.15
    reward_scale: float | None = None
    eval_every: int | None = None
    chunk_steps: int = 10_000
    threads: int = 1

    def check(self) -> None:
        """Raise ValueError (one line naming the setting) for impossible settings."""
        if self.algo not in ALGOS:
            raise ValueError(f"unknown RL algorithm {self.algo!r}; choose from {', '.join(ALGOS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown RL preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        if int(self.steps) < 1:
            raise ValueError(f"the RL step budget --rl-steps must be >= 1, got {self.steps!r}")
        if self.seconds is not None and not (np.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"--rl-seconds must be a positive number of seconds, got {self.seconds!r}")
        if not self.net_arch or any(int(n) < 1 for n in self.net_arch):
            raise ValueError(f"net_arch must be a list of positive layer sizes, got {self.net_arch!r}")
        for name in ("learning_rate", "tau", "noise_theta"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        if self.tau > 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau!r}")
        if self.gamma is not None and not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma!r}")
        if self.action_noise not in ("ou", "normal", "none"):
            raise ValueError(f"action_noise must be ou, normal or none, got {self.action_noise!r}")
        if not (np.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma!r}")
        if self.reward_scale is not None and not (np.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ValueError(f"reward_scale must be positive, got {self.reward_scale!r}")
        for name in ("buffer_size", "batch_size", "train_freq", "gradient_steps", "chunk_steps", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.eval_every is not None and int(self.eval_every) < 1:
            raise ValueError(f"eval_every must be >= 1 env steps, got {self.eval_every!r}")
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts!r}")

    def discount(self, horizon: int) -> float:
        """gamma, or the horizon rule max(0.98, 1 - 1/T) when it is None."""
        return float(self.gamma) if self.gamma is not None else max(0.98, 1.0 - 1.0 / horizon)

    def evaluation_interval(self, horizon: int) -> int:
        """Env steps between greedy evaluations: eval_every, or about 1000 in whole episodes."""
        if self.eval_every is not None:
            return int(self.eval_every)
        return horizon * max(1, round(1000 / horizon))

    def training_settings(self) -> dict:
        """The settings that decide what is learned: all but the budget and the thread count.

        A saved run with the same training settings can be continued to a larger budget.
        """
        d = dataclasses.asdict(self)
        for k in ("steps", "seconds", "threads"):
            d.pop(k)
        return d


_FIELDS = {f.name: f for f in dataclasses.fields(RLConfig)}


def rl_config(algo: str, preset: str = "tuned", **overrides: Any) -> RLConfig:
    """The preset's settings for ``algo`` with ``overrides`` on top, checked."""
    if algo not in ALGOS:
        raise ValueError(f"unknown RL algorithm {algo!r}; choose from {', '.join(ALGOS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown RL preset {preset!r}; choose from {', '.join(PRESETS)}")
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown RL setting {unknown[0]!r}; settings: {', '.join(sorted(_FIELDS))}")
    values = {**_SETTINGS[(preset, algo)], **overrides}
    config = RLConfig(algo=algo, preset=preset, **{k: v for k, v in values.items() if k not in ("algo", "preset")})
    config.check()
    return config


def parse_algos(text: str) -> list[str]:
    """``"ddpg,td3"`` -> ["ddpg", "td3"] (checked, order kept, no repeats)."""
    algos = [a.strip().lower() for a in text.split(",") if a.strip()]
    if not algos:
        raise ValueError(f"--algos {text!r} names no algorithm; choose from {', '.join(ALGOS)}")
    for a in algos:
        if a not in ALGOS:
            raise ValueError(f"--algos: unknown RL algorithm {a!r}; choose from {', '.join(ALGOS)}")
    return list(dict.fromkeys(algos))


def parse_algo_steps(text: str) -> tuple[str, int]:
    """``"sac=100000"`` -> ("sac", 100000) (``--rl-steps-for``)."""
    algo, sep, raw = (part.strip() for part in text.partition("="))
    if not sep or algo.lower() not in ALGOS:
        raise ValueError(f"--rl-steps-for {text!r} is not ALGO=N with ALGO one of {', '.join(ALGOS)}, e.g. sac=100000")
    try:
        steps = int(raw)
    except ValueError:
        raise ValueError(f"--rl-steps-for {text!r}: {raw!r} is not a whole number of env steps") from None
    if steps < 1:
        raise ValueError(f"--rl-steps-for {text!r}: the budget must be >= 1 env step")
    return algo.lower(), steps


def parse_setting(text: str) -> tuple[str, Any]:
    """``"gamma=0.99"`` -> ("gamma", 0.99), typed by the setting (``--rl-set``)."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ValueError(f"--rl-set {text!r} is not KEY=VALUE, e.g. --rl-set gamma=0.99")
    own = {"algo": "--algos", "preset": "--preset", "steps": "--rl-steps", "seconds": "--rl-seconds",
           "seed": "--rl-seeds"}
    if key in own:
        raise ValueError(f"--rl-set {key}: use {own[key]} for that")
    if key not in _FIELDS:
        raise ValueError(f"--rl-set: unknown RL setting {key!r}; settings: "
                         f"{', '.join(sorted(set(_FIELDS) - set(own)))}")
    try:
        if key == "net_arch":
            return key, [int(v) for v in raw.split(",")]
        if key == "action_noise":
            return key, raw
        if raw.lower() == "none" and key in ("gamma", "seconds", "reward_scale", "eval_every"):
            return key, None
        kind = int if key in ("steps", "seed", "buffer_size", "batch_size", "learning_starts", "train_freq",
                              "gradient_steps", "eval_every", "chunk_steps", "threads") else float
        return key, kind(raw)
    except ValueError:
        raise ValueError(f"--rl-set {text!r}: {raw!r} is not a valid value for {key}") from None
