"""How fast this host simulates right now: seconds per physics step of a fixed reference workload.

The host's speed drifts by 1.5-2x between hours (docs/benchmarks.md), so a benchmark's seconds mean little
without it. The benchmarks record it at their start and end (``speed()``): the built-in cart-pole's compiled
closed loop (256 trajectories over its horizon) and batched one-step rollouts (4096 states), on all cores.
The same figures make the floor of ``benchmarks/replan_floor.py``.

    PYTHONPATH=src python benchmarks/hostspeed.py
"""

from __future__ import annotations

import os
import time

import numpy as np

from d2c import tasks

REFERENCE = "cartpole"


def physics_rate(system, task, seconds: float = 0.5) -> dict:
    """Seconds per physics step on all of ``system``'s threads: the compiled closed loop (K = 0) of 256 trajectories
    over the horizon and batched one-step rollouts of 4096 states, each repeated for about ``seconds``, and the
    faster of the two (``floor``)."""
    rng = np.random.default_rng(0)
    T, n = task.horizon, 256
    full0 = system.full_state(task.x0)
    u = np.clip(rng.standard_normal((n, T, system.nu)) * 0.1 * task.control_high, task.control_low, task.control_high)
    x_ref = np.repeat(system.state_of(full0)[None], T, axis=0)
    out = {}

    def timed(f, steps):
        f()
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            f()
            reps += 1
        return (time.perf_counter() - t0) / (reps * steps)

    out["closed_loop"] = timed(lambda: system.closed_loop(full0, u, None, x_ref, task.control_low, task.control_high),
                               n * (T * system.substeps + 1))
    rollout = system.rollout_full(full0, u[:16], check=False).full.reshape(-1, system.nstate)
    starts = rollout[rng.integers(0, rollout.shape[0], 4096)]
    controls = u.reshape(-1, system.nu)[rng.integers(0, n * T, 4096)]
    out["one_step"] = timed(lambda: system.step_flagged(starts, controls), 4096 * system.substeps)
    out["floor"] = min(out.values())
    return out


def speed(threads: int | None = None) -> dict:
    """The reference workload's microseconds per physics step now (closed loop, one step), and the load average."""
    task = tasks.load(REFERENCE)
    with task.system(threads or os.cpu_count() or 1) as system:
        rate = physics_rate(system, task)
    return {"task": REFERENCE, "closed_loop_us": 1e6 * rate["closed_loop"], "one_step_us": 1e6 * rate["one_step"],
            "loadavg": os.getloadavg()[0]}


def describe(start: dict | None, end: dict | None) -> str:
    """A sentence for a results file: the host's speed at the start and end of the run."""
    if not start or not end:
        return ""
    return (f"Host speed (benchmarks/hostspeed.py, {start['task']} on all cores): {start['closed_loop_us']:.2f} / "
            f"{start['one_step_us']:.2f} us per physics step (closed loop / one step) at the start, "
            f"{end['closed_loop_us']:.2f} / {end['one_step_us']:.2f} at the end.")


if __name__ == "__main__":
    s = speed()
    print(f"{s['task']}: {s['closed_loop_us']:.2f} us per physics step in the closed loop, {s['one_step_us']:.2f} in "
          f"one-step rollouts (all cores, load {s['loadavg']:.2f})")
