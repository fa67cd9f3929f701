"""Monte-Carlo evaluation of a policy under process noise (the paper's Fig. 2).

At noise level eps every control gets i.i.d. noise before clipping:
u_t = clip(ubar_t + K_t dx_t + eps * u_max * w_t), w_t ~ N(0, I), u_max = max |ubar|.
The open loop is the same with K = 0. All runs of all levels run together, in
one compiled batch (see :meth:`d2c.system.MujocoSystem.closed_loop`).
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from typing import Any, Callable

import numpy as np

from d2c import resources
from d2c.cost import Cost
from d2c.policy import Policy
from d2c.system import MujocoSystem


# More levels than this would need at least a GB per run of each, far beyond any use (and
# their array alone is allocated before the memory check of evaluate() can refuse them).
MAX_LEVELS = 10**6


def parse_levels(spec: str) -> np.ndarray:
    """'0:1:0.05' -> 0, 0.05, ..., 1 (inclusive); '0.1' or '0,0.1,0.5' also work."""
    try:
        if ":" in spec:
            a, b, step = (float(v) for v in spec.split(":"))
            count = (b - a) / step + 1e-9
            if not (step > 0 and b >= a and np.isfinite(count)):
                raise ValueError
        else:
            levels = np.array([float(v) for v in spec.split(",")])
    except ValueError:
        raise ValueError(f"--noise {spec!r} is not START:STOP:STEP (e.g. 0:1:0.05) or a comma list of levels") from None
    if ":" in spec:
        if count >= MAX_LEVELS:
            raise ValueError(f"--noise {spec!r} makes {int(count) + 1:,} levels, more than {MAX_LEVELS:,}; "
                             "give a larger STEP")
        levels = a + step * np.arange(int(np.floor(count)) + 1)
    if np.any(levels < 0) or not np.all(np.isfinite(levels)):
        raise ValueError(f"--noise {spec!r}: levels must be finite and >= 0")
    return np.round(levels, 12)


def simulate(
    system: MujocoSystem, policy, x0: np.ndarray, noise: np.ndarray, feedback: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop (or open-loop) rollouts with given scaled noise.

    A D2C :class:`Policy` runs compiled (:meth:`MujocoSystem.closed_loop`, every
    run one continuous simulation); any other policy with ``act(t, x, noise)``
    (e.g. a DDPG actor) is stepped one control step at a time.

    Args:
        noise: (N, T, nu) noise added to every control before clipping.

    Returns:
        x (N, T+1, nq+nv), sensordata at x_T (N, nsensordata), diverged (N,).
    """
    n, horizon, _ = noise.shape
    full = np.repeat(system.full_state(x0)[None], n, axis=0)
    low, high = policy.control_low, policy.control_high
    if isinstance(policy, Policy) or not feedback:
        K = policy.K if feedback else None
        out, _ = system.closed_loop(full, policy.u_nominal[None] + noise, K, policy.x_nominal[:horizon], low, high)
        return out.x, out.sensordata[:, -1], out.diverged
    xs = np.empty((n, horizon + 1, system.nq + system.nv))
    xs[:, 0] = system.state_of(full)
    diverged = np.zeros(n, dtype=bool)
    sens = None
    for t in range(horizon):
        u = policy.act(t, xs[:, t], noise[:, t])
        out = system.rollout_full(full, u[:, None, :], check=False)
        full = out.full[:, 1]
        xs[:, t + 1] = out.x[:, 1]
        sens = out.sensordata[:, 1]
        diverged |= out.diverged
    return xs, sens, diverged


def evaluate(
    system: MujocoSystem, policy: Policy, cost: Cost, x0: np.ndarray, levels: np.ndarray, runs: int, seed: int = 0,
    u_max: float | None = None, loops: tuple[str, ...] = ("closed_loop", "open_loop"),
    replan: tuple[Any, Any] | None = None, progress: Callable[[int, int], Any] | None = None,
) -> dict:
    """Terminal error statistics per noise level, closed and open loop.

    ``policy`` is anything with ``horizon``, ``control_low``, ``control_high`` and
    ``act(t, x, noise)`` (and ``u_nominal`` for the open loop), e.g. a DDPG actor
    (:class:`d2c.baselines.common.ActorPolicy`). ``u_max`` (default max |ubar|)
    sets the noise scale, so curves of different policies can share a D2C
    nominal's; ``loops`` picks "closed_loop" and/or "open_loop". The same seed
    draws the same noise for every policy. ``replan``: (task, ReplanOptions)
    adds a third loop, "replanning" (:mod:`d2c.replan`, told the noise model of
    each level), on the same draws (common random numbers), and the wall time
    per replan, "replanning_seconds_per_step" (median, p95 over the batches of
    replans, each batch's time divided by its size). ``progress(done, total)`` is
    called after every control step of the replanning (total: levels x horizon
    steps, each of all runs of a level; from the lanes' threads), for a display.

    Raises:
        ResourceError: the runs would not fit in the available memory (checked first).
    """
    horizon, nu = policy.horizon, len(policy.control_low)
    need = resources.evaluation(resources.Sizes.of_model(system.model, horizon, system.substeps), len(levels), runs)
    resources.require(need, f"evaluating {len(levels)} noise levels x {runs} runs of {horizon} steps",
                      "--runs or the number of --noise levels")
    rng = np.random.default_rng(seed)
    if u_max is None:
        u_max = float(np.max(np.abs(policy.u_nominal)))
    u_max = float(u_max)
    w = rng.standard_normal((len(levels), runs, horizon, nu))
    noise = (levels[:, None, None, None] * u_max * w).reshape(-1, horizon, nu)
    result = {"u_max": u_max, "runs": runs, "seed": seed, "levels": []}
    stats = {}
    for name, fb in (("closed_loop", True), ("open_loop", False)):
        if name not in loops:
            continue
        xs, sens, div = simulate(system, policy, x0, noise, feedback=fb)
        err = cost.terminal_error(xs[:, -1], sens).reshape(len(levels), runs)
        stats[name] = (err, div.reshape(len(levels), runs))
    replans = kept = None
    if replan is not None:
        err, div, replans, kept, seconds, gains, windows, kinds, physics = _replanning(system, policy, replan, x0, levels, w,
                                                                                      u_max, progress)
        stats["replanning"] = (err, div)
        result["replanning_options"] = dataclasses.asdict(replan[1])
        result["replanning_seconds_per_step"] = (
            {"median": float(np.median(seconds)), "p95": float(np.percentile(seconds, 95))} if seconds else None)
    for i, eps in enumerate(levels):
        entry = {"noise": float(eps)}
        for name, (err, div) in stats.items():
            ok = err[i][~div[i]]
            entry[name] = {
                "mean": float(ok.mean()) if ok.size else None,
                "std": float(ok.std()) if ok.size else None,
                "median": float(np.median(ok)) if ok.size else None,
                "diverged": int(div[i].sum()),
            }
        if replans is not None:
            entry["replanning"]["replans_per_run"] = float(replans[i].mean())
            entry["replanning"]["kept_per_run"] = float(kept[i].mean())
            entry["replanning"]["gains"] = gains[i]  # what --replan-gains auto chose at this level
            entry["replanning"]["window"] = windows[i]  # and --replan-window auto (None: the rest of the horizon)
            entry["replanning"]["candidates"] = list(kinds[i])  # and --replan-candidates auto
            # The simulator's work per replan, machine-independent (divide by the machine's physics steps per second).
            entry["replanning"]["physics_steps_per_replan"] = (float(physics[i] / replans[i].sum()) if replans[i].sum()
                                                               else None)
        result["levels"].append(entry)
    return result


def _replanning(system: MujocoSystem, policy: Policy, replan: tuple[Any, Any], x0: np.ndarray, levels: np.ndarray,
                w: np.ndarray, u_max: float, progress: Callable[[int, int], Any] | None = None):
    """Terminal errors, diverged, re-solves and kept re-solves, each (L, runs), seconds per replan, and the
    gains, windows and kinds of candidate of each level's replans, and the physics steps they asked for in all.

    The levels run in :func:`replanning_lanes` lanes side by side, each on its own one-thread
    simulator and its own copy of the cost, taking the next level when done: a replan is mostly
    Python between small batched simulator calls, so one lane's Python runs while the other's
    physics does (measured in docs/replanning.md). Each level's result does not depend on the lane
    or the order (the replanner's streams are keyed on run and step), so it is bit for bit the
    one-lane result. Ctrl-C or an error in one lane stops the others at their next control step.
    The seconds per replan are wall times: with two lanes they include waiting for the other's Python.
    """
    from d2c.replan import Replanner, run_episodes

    task, options = replan

    stop = threading.Event()
    total, steps, count = len(levels) * policy.horizon, [0], threading.Lock()

    def step_done() -> None:
        with count:  # called from the lanes' threads
            steps[0] += 1
            progress(steps[0], total)

    def level(i: int, lane_system: MujocoSystem, lane_task: Any):
        opts = dataclasses.replace(options, noise_std=float(levels[i]) * u_max)
        return run_episodes(Replanner(lane_task, policy, opts, system=lane_system), float(levels[i]) * u_max * w[i],
                            x0=x0, stop=stop, on_step=None if progress is None else step_done)

    lanes = replanning_lanes(system, len(levels))
    if lanes == 1:
        episodes = [level(i, system, task) for i in range(len(levels))]
    else:
        # one simulator and one cost (its batched Jacobians hold MjData) per lane, handed to whichever level runs
        made = [MujocoSystem(system.model, system.substeps, nthread=1) for _ in range(lanes)]
        free: queue.SimpleQueue = queue.SimpleQueue()
        for lane_system in made:
            free.put((lane_system, dataclasses.replace(task, cost=dataclasses.replace(task.cost))))

        def in_lane(i: int):
            lane = free.get()
            try:
                return level(i, *lane)
            finally:
                free.put(lane)

        pool = ThreadPoolExecutor(max_workers=lanes)
        try:
            futures = [pool.submit(in_lane, i) for i in range(len(levels))]
            pending = set(futures)
            while pending:  # waits that time out, so that Ctrl-C reaches this thread at once
                done, pending = wait(pending, timeout=0.1, return_when=FIRST_EXCEPTION)
                failed = [f for f in done if f.exception() is not None]
                if failed:
                    raise failed[0].exception()
            episodes = [f.result() for f in futures]
        except BaseException:
            stop.set()  # the running levels stop at their next control step
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            for lane_system in made:
                lane_system.close()
    err = [task.cost.terminal_error(ep.x[:, -1], ep.sensordata) for ep in episodes]
    seconds = [s for ep in episodes for s in ep.replan_seconds]
    return (np.array(err), np.array([ep.diverged for ep in episodes]), np.array([ep.replans for ep in episodes]),
            np.array([ep.kept for ep in episodes]), seconds, [ep.gains for ep in episodes],
            [ep.window for ep in episodes], [ep.candidates for ep in episodes],
            [ep.replan_physics_steps for ep in episodes])


def replanning_lanes(system: MujocoSystem, levels: int) -> int:
    """Lanes for the replanning levels: one per rollout thread of ``system`` (at most one per level), where
    numba's threading layer lets two threads launch the compiled closed loop at once (``omp``, ``tbb``; not
    ``workqueue``, and not before a compiled kernel has run: then one lane)."""
    lanes = min(int(system.nthread), int(levels))
    if lanes < 2:
        return 1
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet (the cache was cold): one lane
        return 1
    return lanes if layer in ("omp", "tbb") else 1


def table_lines(result: dict) -> list[str]:
    """The per-level table ``d2c evaluate`` prints (mean and std of each loop)."""
    loops = [k for k in ("closed_loop", "open_loop", "replanning") if k in result["levels"][0]]
    names = {"closed_loop": "closed loop", "open_loop": "open loop", "replanning": "replanning"}
    fmt = lambda v: "diverged" if v is None else f"{v:.4g}"  # noqa: E731
    lines = [f"{'noise':>6}" + "".join(f"  {names[k] + ' mean':>16}  {'std':>9}" for k in loops)]
    for e in result["levels"]:
        lines.append(f"{e['noise']:>6.3g}" + "".join(f"  {fmt(e[k]['mean']):>16}  {fmt(e[k]['std']):>9}" for k in loops))
    seconds = result.get("replanning_seconds_per_step")
    if seconds:
        physics = [e["replanning"].get("physics_steps_per_replan") for e in result["levels"]]
        physics = [v for v in physics if v is not None]
        span = (f"{min(physics):,.0f}" if round(min(physics)) == round(max(physics))
                else f"{min(physics):,.0f}-{max(physics):,.0f}") if physics else ""
        work = f", {span} physics steps per replan" if physics else ""
        lines.append(f"replanning: median {1e3 * seconds['median']:.3g} ms per replan (p95 {1e3 * seconds['p95']:.3g} ms)"
                     + work)
    return lines
