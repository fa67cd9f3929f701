"""A Gymnasium environment wrapping a d2c task, for reinforcement-learning baselines.

``D2CEnv(task)`` is the very same control problem D2C solves: the task's model,
control step (``substeps`` physics steps per action, control held), horizon
(one episode = ``task.horizon`` steps), start state ``task.x0`` (every reset) and
control limits. The reward of a step is minus the d2c cost of that step
(``Cost.stage_costs``: running cost of (x_t, u_t), and on the last step also the
terminal cost of x_T), times ``reward_scale``; so with ``reward_scale = 1`` the
return of an episode is exactly minus the d2c cost of its trajectory.

Stepping goes through :meth:`d2c.system.MujocoSystem.rollout_full`, one control
step at a time from the full physics state, as :func:`d2c.evaluate.simulate`
does, so the same controls give the same trajectory bit for bit.

Actions are normalised to [-1, 1] per control (SB3's convention) and mapped
affinely onto [low, high]: ``u = mid + half * a`` (clipped). The observation
(float32) is a function of the state, its sensors and the time:

- per joint: hinge ``(cos q, sin q)``, slide ``q``, ball / free: their raw qpos;
- ``qvel``;
- per position cost term: the position error (sensor minus target), (x, y[, z]);
- the time fraction ``t / T``, since the reward depends on time (finite horizon).

An episode *terminates* at the horizon (``terminated=True``: nothing comes after
it, so no bootstrapping past it). If the simulation diverges (NaN/Inf or MuJoCo
instability) the episode terminates early with the last finite state treated as
the terminal state, and ``info["diverged"] = True``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from d2c.task import Task


class D2CEnv(gym.Env):
    """A d2c task as a Gymnasium environment; see the module docstring.

    Args:
        task: a Task, or the name of a built-in task.
        reward_scale: the reward is ``-reward_scale * step cost`` (> 0).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: Task | str, reward_scale: float = 1.0):
        super().__init__()
        if isinstance(task, str):
            from d2c import tasks

            task = tasks.load(task)
        if not (np.isfinite(reward_scale) and reward_scale > 0):
            raise ValueError(f"reward_scale must be a positive number, got {reward_scale!r}")
        self.task = task
        self.reward_scale = float(reward_scale)
        self.system = task.system(nthread=1)
        m = task.model
        self._mid = 0.5 * (task.control_high + task.control_low)
        self._half = 0.5 * (task.control_high - task.control_low)
        self._hinges = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        self._plain = []  # qpos entries used as they are (slide, ball, free)
        for j in range(m.njnt):
            jt = m.jnt_type[j]
            adr = int(m.jnt_qposadr[j])
            if jt == mujoco.mjtJoint.mjJNT_SLIDE:
                self._plain.append(adr)
            elif jt == mujoco.mjtJoint.mjJNT_BALL:
                self._plain.extend(range(adr, adr + 4))
            elif jt == mujoco.mjtJoint.mjJNT_FREE:
                self._plain.extend(range(adr, adr + 7))
        self._npos = sum(p.dims for p in task.cost.positions)
        nobs = 2 * len(self._hinges) + len(self._plain) + m.nv + self._npos + 1
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(nobs,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(task.nu,), dtype=np.float32)
        self._t = 0
        self._full: np.ndarray | None = None
        self._x: np.ndarray | None = None
        self._sens: np.ndarray | None = None
        self._episode_cost = 0.0

    # --------------------------------------------------------------- mapping
    @property
    def needs_sensors(self) -> bool:
        """Whether observations use sensor data (position cost terms)."""
        return self._npos > 0

    def control(self, action: np.ndarray) -> np.ndarray:
        """Controls (..., nu) in the task's units for normalised actions (..., nu)."""
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        return self.task.clip(self._mid + self._half * a)

    def action_of(self, u: np.ndarray) -> np.ndarray:
        """Normalised actions for controls u (the inverse of :meth:`control` inside the limits)."""
        return ((np.asarray(u, dtype=float) - self._mid) / self._half).astype(np.float32)

    def features(self, x: np.ndarray, sensordata: np.ndarray | None, t: int) -> np.ndarray:
        """Observations (..., nobs) as float64 for states x (..., nq+nv) at step t."""
        x = np.asarray(x, dtype=float)
        nq = self.task.model.nq
        parts = []
        if self._hinges:
            q = x[..., self._hinges]
            parts += [np.cos(q), np.sin(q)]
        if self._plain:
            parts.append(x[..., self._plain])
        parts.append(x[..., nq:])
        if self._npos:
            if sensordata is None:
                sensordata = self.system.sensors(x)
            parts += [p.error(sensordata) for p in self.task.cost.positions]
        parts.append(np.full(x.shape[:-1] + (1,), t / self.task.horizon))
        return np.concatenate(parts, axis=-1)

    def _obs(self) -> np.ndarray:
        return self.features(self._x, self._sens, self._t).astype(np.float32)

    # ------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        x0 = np.asarray(self.task.x0, dtype=float)
        self._full = self.system.full_state(x0)
        self._x = x0.copy()
        self._sens = self.system.sensors(x0)
        self._t = 0
        self._episode_cost = 0.0
        return self._obs(), {"t": 0}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._full is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.task.horizon:
            raise RuntimeError("the episode is over (horizon reached); call reset()")
        u = self.control(action)
        out = self.system.rollout_full(self._full, u[None, None, :], check=False)
        cost = self.task.cost
        diverged = bool(out.diverged[0])
        info: dict[str, Any] = {"u": u}
        if diverged:
            # The last finite state ends the episode as if it were terminal.
            xs = np.stack([self._x, self._x])
            ss = np.stack([self._sens, self._sens])
            c = cost.stage_costs(xs, u[None], ss)
            step_cost = float(c[0] + c[1])
            terminated = True
            x_T, s_T = self._x, self._sens
            self._full = None  # no stepping on from a diverged state
            info["diverged"] = True
        else:
            x1, s1 = out.x[0, 1], out.sensordata[0, 1]
            c = cost.stage_costs(np.stack([self._x, x1]), u[None], np.stack([self._sens, s1]))
            last = self._t + 1 == self.task.horizon
            step_cost = float(c[0] + (c[1] if last else 0.0))
            terminated = last
            self._full = out.full[0, 1]
            self._x, self._sens = x1, s1
            x_T, s_T = x1, s1
            info["diverged"] = False
        self._t += 1
        self._episode_cost += step_cost
        info["t"] = self._t
        info["cost"] = step_cost
        if terminated:
            info["episode_cost"] = self._episode_cost
            info["terminal_error"] = float(cost.terminal_error(x_T, s_T))
        return self._obs(), -self.reward_scale * step_cost, terminated, False, info

    def get_state(self) -> dict[str, np.ndarray]:
        """The episode in progress (full physics state, time, cost so far), to save mid-episode."""
        empty = np.zeros(0)
        return {"full": empty if self._full is None else self._full.copy(),
                "x": empty if self._x is None else self._x.copy(),
                "sens": empty if self._sens is None else self._sens.copy(),
                "has_sens": np.array(self._sens is not None),
                "t": np.array(self._t), "episode_cost": np.array(self._episode_cost)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Continue the episode saved by :meth:`get_state`."""
        arr = {k: np.asarray(v) for k, v in state.items()}
        self._full = arr["full"].copy() if arr["full"].size else None
        self._x = arr["x"].copy() if arr["x"].size else None
        self._sens = arr["sens"].copy() if bool(arr["has_sens"]) else None
        self._t = int(arr["t"])
        self._episode_cost = float(arr["episode_cost"])

    def close(self) -> None:
        self.system.close()
        super().close()
