"""One RL run (DDPG, TD3 or SAC from Stable-Baselines3) on a d2c task: budgeted in env steps,
checkpointed in chunks, continued across invocations.

The run directory (one per task, algorithm, preset and seed)::

    settings.json        what must match to continue: task fingerprint, training settings, versions
    checkpoint/          published whole after every chunk (a kill leaves the previous one)
        model.zip        SB3's save (networks, optimisers, counters)
        state.npz        replay buffer, random generators, the episode in progress (rl_state)
        progress.json    env_steps, train_seconds, cpu_seconds, curve, episodes, stop_reason

Training runs in chunks of ``chunk_steps`` env steps, each one ``model.learn`` call,
with a checkpoint after each. Chunk ends are multiples of ``chunk_steps`` (and the
budget), so a run trained to 50k and later continued to 100k takes the very same
steps as one trained to 100k at once, and so does a run killed mid-chunk and
continued. The clock (``train_seconds``) counts learning only: env steps and
updates, not the greedy evaluations; ``cpu_seconds`` is the process's CPU time over
the same spans (it does not grow when other processes load the machine).

The *curve* is a greedy (noiseless) episode every ``evaluation_interval`` env steps
(of the policy before that step's update) and at every checkpoint (of the policy as
saved): {env_steps, seconds, cpu_seconds, cost, terminal_error, diverged}.
"""

from __future__ import annotations

import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from d2c import fileio, rundir
from d2c.baselines import rl_state
from d2c.baselines.common import default_reward_scale, greedy_episode, model_bytes, require_baselines
from d2c.baselines.presets import RLConfig
from d2c.task import Task

CHECKPOINT = "checkpoint"


@dataclass
class RLRun:
    """The outcome of :func:`train_rl`: where the run is and what it has learned so far."""

    run_dir: Path
    config: RLConfig
    env_steps: int
    train_seconds: float
    cpu_seconds: float
    curve: list[dict]
    episodes: list[dict] = field(default_factory=list)
    reward_scale: float = 1.0
    stop_reason: str = ""
    started_at: int = 0  # env steps already in the checkpoint when this call began

    @property
    def final(self) -> dict:
        """The last greedy evaluation (at env_steps)."""
        return self.curve[-1]


def _versions() -> dict:
    import stable_baselines3
    import torch

    return {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__}


def run_settings(task: Task, config: RLConfig) -> dict:
    return {"task": task.name, "task_digest": rundir.task_fingerprint(task), "format": 1,
            "training": config.training_settings(), "versions": _versions()}


def _algorithm(algo: str):
    from stable_baselines3 import DDPG, SAC, TD3

    return {"ddpg": DDPG, "td3": TD3, "sac": SAC}[algo]


def _build(task: Task, config: RLConfig, venv):
    import torch
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    zeros, sigma = np.zeros(task.nu), config.noise_sigma * np.ones(task.nu)
    noise = {"ou": lambda: OrnsteinUhlenbeckActionNoise(mean=zeros, sigma=sigma, theta=config.noise_theta,
                                                        dt=task.control_dt),
             "normal": lambda: NormalActionNoise(mean=zeros, sigma=sigma),
             "none": lambda: None}[config.action_noise]()
    arch = [int(n) for n in config.net_arch]
    return _algorithm(config.algo)(
        "MlpPolicy", venv, learning_rate=config.learning_rate, buffer_size=int(config.buffer_size),
        learning_starts=int(config.learning_starts), batch_size=int(config.batch_size), tau=config.tau,
        gamma=config.discount(task.horizon), train_freq=int(config.train_freq),
        gradient_steps=int(config.gradient_steps), action_noise=noise,
        policy_kwargs={"net_arch": {"pi": arch, "qf": arch}, "activation_fn": torch.nn.ReLU},
        seed=int(config.seed), device="cpu", verbose=0)


def saved_progress(run_dir: str | Path, task: Task, config: RLConfig) -> dict | None:
    """progress.json of a checkpoint with the same settings, or None."""
    run_dir = Path(run_dir)
    if fileio.read_json_or_none(run_dir / "settings.json") != run_settings(task, config):
        return None
    ck = run_dir / CHECKPOINT
    if not ((ck / "model.zip").is_file() and (ck / "state.npz").is_file()):
        return None
    return fileio.read_json_or_none(ck / "progress.json")


def _write_checkpoint(run_dir: Path, model, venv, progress: dict) -> None:
    arrays = {**rl_state.buffer_arrays(model.replay_buffer), **rl_state.rng_arrays(model.action_space),
              **rl_state.env_arrays(venv.envs[0], model)}
    staging = fileio.make_staging_dir(run_dir / CHECKPOINT)
    try:
        fileio.write_bytes(staging / "model.zip", model_bytes(model))
        fileio.write_npz(staging / "state.npz", arrays)
        fileio.write_json(staging / "progress.json", progress)
        fileio.publish_dir(staging, run_dir / CHECKPOINT)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _open(task: Task, config: RLConfig, run_dir: Path, scale: float, log: Callable[[str], Any]):
    """(model, venv, progress): the saved run continued, or a new one."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from d2c.envs import D2CEnv

    # A VecEnv handed to SB3 is used as it is: no Monitor wrapper, whose episode
    # bookkeeping would refuse to continue an episode restored mid-way.
    venv = DummyVecEnv([lambda: D2CEnv(task, reward_scale=scale)])
    progress = saved_progress(run_dir, task, config)
    if progress is not None:
        try:
            model = _algorithm(config.algo).load(run_dir / CHECKPOINT / "model.zip", env=venv, device="cpu")
            with np.load(run_dir / CHECKPOINT / "state.npz") as z:
                arrays = {k: z[k] for k in z.files}
            rl_state.restore_buffer(model.replay_buffer, arrays)
            rl_state.restore_rng(model.action_space, arrays)
            rl_state.restore_env(venv.envs[0], model, arrays)
            return model, venv, progress
        except Exception as e:  # an unreadable checkpoint is trained again, not trusted
            log(f"{run_dir}: cannot continue the saved run ({type(e).__name__}: {e}); training afresh")
    elif (run_dir / "settings.json").exists():
        log(f"{run_dir}: saved with other settings; training afresh")
    if run_dir.exists():
        shutil.rmtree(run_dir)
    fileio.make_dirs(run_dir)
    fileio.write_json(run_dir / "settings.json", run_settings(task, config))
    progress = {"env_steps": 0, "train_seconds": 0.0, "cpu_seconds": 0.0, "curve": [], "episodes": [],
                "stop_reason": ""}
    return _build(task, config, venv), venv, progress


def train_rl(task: Task, config: RLConfig, run_dir: str | Path, log: Callable[[str], Any] = lambda m: None) -> RLRun:
    """Train ``config.algo`` on ``task`` up to ``config.steps`` env steps, continuing a saved run in ``run_dir``.

    A run that already holds the budget (or more) is returned as it is, without training.
    """
    require_baselines()
    config.check()
    import torch

    from d2c.envs import D2CEnv

    torch.set_num_threads(int(config.threads))
    run_dir = Path(run_dir)
    scale = config.reward_scale if config.reward_scale is not None else default_reward_scale(task)
    model, venv, progress = _open(task, config, run_dir, scale, log)
    started = int(progress["env_steps"])
    progress["stop_reason"] = ""
    who = f"{config.algo} seed {config.seed}"
    if started >= config.steps:
        log(f"{who}: reusing {run_dir} ({started} env steps)")
    elif started:
        log(f"{who}: continuing {run_dir} from {started} to {config.steps} env steps")
    else:
        log(f"{who}: training for {config.steps} env steps -> {run_dir}")
    eval_env = D2CEnv(task)
    interval = config.evaluation_interval(task.horizon)
    clock = _Clock(progress)

    def evaluate() -> None:
        with clock.paused():
            g = greedy_episode(model, eval_env)
        progress["curve"].append({"env_steps": int(model.num_timesteps), "seconds": clock.wall(),
                                  "cpu_seconds": clock.cpu(), "cost": float(g["cost"]),
                                  "terminal_error": float(g["terminal_error"]), "diverged": g["diverged"]})

    if not progress["curve"]:
        evaluate()  # the untrained policy: the curve's first point
    callback = _callback(progress, clock, config, interval, evaluate)
    chunk = int(config.chunk_steps)
    while model.num_timesteps < config.steps and not progress["stop_reason"]:
        target = min((model.num_timesteps // chunk + 1) * chunk, int(config.steps))
        with clock.running():
            model.learn(total_timesteps=target - model.num_timesteps, callback=callback,
                        reset_num_timesteps=False, progress_bar=False)
        progress["env_steps"] = int(model.num_timesteps)
        # The callback's evaluation at this step saw the policy before the step's update: the
        # checkpoint's point is the policy as saved.
        if progress["curve"][-1]["env_steps"] == model.num_timesteps:
            progress["curve"].pop()
        evaluate()
        _write_checkpoint(run_dir, model, venv, progress)
        last = progress["curve"][-1]
        log(f"{who}: {model.num_timesteps}/{config.steps} env steps, "
            f"{progress['train_seconds']:.0f} s, greedy cost {last['cost']:.4g}, "
            f"terminal error {last['terminal_error']:.3g}")
    if not progress["stop_reason"]:
        progress["stop_reason"] = (f"step budget of {config.steps} env steps reached" if started < config.steps
                                   else f"reused: {started} env steps already trained")
    eval_env.close()
    venv.close()
    return RLRun(run_dir=run_dir, config=config, env_steps=int(progress["env_steps"]),
                 train_seconds=float(progress["train_seconds"]), cpu_seconds=float(progress["cpu_seconds"]),
                 curve=progress["curve"], episodes=progress["episodes"], reward_scale=float(scale),
                 stop_reason=progress["stop_reason"], started_at=started)


class _Clock:
    """Training wall and CPU seconds, carried over in ``progress``, with the evaluations paused out."""

    def __init__(self, progress: dict):
        self.progress = progress
        self._since: tuple[float, float] | None = None

    @contextmanager
    def running(self) -> Iterator[None]:
        self._since = (time.perf_counter(), time.process_time())
        try:
            yield
        finally:
            self._bank()
            self._since = None

    @contextmanager
    def paused(self) -> Iterator[None]:
        if self._since is None:
            yield
            return
        self._bank()
        try:
            yield
        finally:
            self._since = (time.perf_counter(), time.process_time())

    def _bank(self) -> None:
        wall, cpu = self._since
        self.progress["train_seconds"] += time.perf_counter() - wall
        self.progress["cpu_seconds"] += time.process_time() - cpu
        self._since = (time.perf_counter(), time.process_time())

    def wall(self) -> float:
        return self.progress["train_seconds"] + (time.perf_counter() - self._since[0] if self._since else 0.0)

    def cpu(self) -> float:
        return self.progress["cpu_seconds"] + (time.process_time() - self._since[1] if self._since else 0.0)


def _callback(progress: dict, clock: _Clock, config: RLConfig, interval: int, evaluate: Callable[[], None]):
    from stable_baselines3.common.callbacks import BaseCallback

    class Budget(BaseCallback):
        def _on_step(self) -> bool:
            steps = self.num_timesteps
            for info in self.locals.get("infos", []):
                if "episode_cost" in info:
                    progress["episodes"].append({"env_steps": steps, "seconds": clock.wall(),
                                                 "cost": float(info["episode_cost"]),
                                                 "terminal_error": float(info["terminal_error"]),
                                                 "diverged": bool(info["diverged"])})
            if steps % interval == 0:
                evaluate()
            if config.seconds is not None and clock.wall() >= config.seconds:
                progress["stop_reason"] = f"time cap of {config.seconds:g} s reached"
                return False
            return True

    return Budget()


def load_agent(run_dir: str | Path, task: Task, threads: int = 1):
    """(model, env) of a saved run's checkpoint, for greedy use (e.g. :class:`ActorPolicy`)."""
    require_baselines()
    import torch

    from d2c.envs import D2CEnv

    torch.set_num_threads(int(threads))
    settings = fileio.read_json_or_none(Path(run_dir) / "settings.json")
    if settings is None:
        raise FileNotFoundError(f"{run_dir} holds no RL run (settings.json missing or unreadable)")
    env = D2CEnv(task)
    model = _algorithm(settings["training"]["algo"]).load(Path(run_dir) / CHECKPOINT / "model.zip", env=env,
                                                         device="cpu")
    return model, env
