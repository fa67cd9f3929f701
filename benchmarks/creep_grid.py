"""How far iLQR's quadratic model reaches during a slow descent (docs/design-ilqr.md, "How far ...").

Runs the default model-free iLQR (without its momentum) on one task from its own initial controls (a single start, as
``d2c train TASK --starts 1 --seed S``) and, at the given iterations, rolls out closed-loop candidates
over a grid of regularisation mu and step size alpha: one backward pass per mu on the state's own
A_t, B_t and cost derivatives, the line search's own rollouts. It prints, per iteration, the actual
cost decrease of every (mu, alpha) and the ratio actual / predicted at the smallest alpha. The rollouts
are deterministic, so the table does not depend on the machine's load.

    PYTHONPATH=src python benchmarks/creep_grid.py swimmer3 --at 30 60 100

``--race-start K`` probes start K of the default race's plan instead (its initial controls and stream,
on its own problem of the first stage: the unwrapped goal copy where the race unwraps, as
``d2c train TASK`` races it), e.g. the cart-pole's crawl through its unwrapped stage:

    PYTHONPATH=src python benchmarks/creep_grid.py cartpole --race-start 4 --at 30 60 100 \
        --mus 0 0.1 1 10 100 1000 10000
"""

from __future__ import annotations

import argparse

import numpy as np

from d2c import starts, tasks
from d2c.lqr import ilqr_backward
from d2c.optimize import Problem, ilqr
from d2c.optimize.line_search import forward, predicted_decrease
from d2c.optimize.problem import serve
from d2c.optimize.state import Counts
from d2c.train import initial_controls, streams

MUS = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003)


def grid(name: str, at: list[int], seed: int = 0, race_start: int | None = None,
         mus: tuple[float, ...] = MUS) -> list[dict]:
    """One record per probed iteration: cost, mu, the last step, and per mu the gains (actual cost
    decreases) over ALPHAS and actual / predicted at the smallest alpha (None where the pass failed).
    ``race_start``: probe that start of the default race (see the module docstring) instead of the single start."""
    task = tasks.load(name)
    rng_init, rng_open, _ = streams(seed)  # those of d2c train --seed SEED
    # without the momentum: the probes in docs/design-ilqr.md (2026-12-19/20) predate it, and the grid
    # asks what plain (mu, alpha) steps can do
    options = ilqr.ILQROptions(momentum=())
    alphas = np.array(ALPHAS)
    records = []
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        u0, rng = initial_controls(task, rng_init), rng_open
        if race_start is not None:
            n = starts.default_starts(task, "ilqr")
            if not 0 <= race_start < n:
                raise SystemExit(f"creep_grid: --race-start must be below the race's {n} starts on {name}")
            warm = starts.resolve_warm_start("auto", task, n, starts_given=False)
            plan = starts.plan(task, problem, n, warm, u0, rng_open, seed, ilqr, options)
            stages, _ = starts.stages(task, problem, n, warm, options.max_iterations)
            problem, u0, rng = stages[0].problems[race_start], plan.u0s[race_start], plan.rngs[race_start]
            options = ilqr.ILQROptions(max_iterations=stages[0].max_iterations or options.max_iterations, momentum=())
        state = ilqr.init(problem, u0, options, rng)
        for target in sorted(at):
            while state.iteration < target and not state.done:
                state = ilqr.step(problem, state, options)
            derivatives = problem.cost.derivatives(state.x, state.u, state.sensordata)
            rows = []
            for mu in mus:
                bp = ilqr_backward(state.A, state.B, *derivatives, None, mu, problem.control_low - state.u,
                                   problem.control_high - state.u, state.k_warm, options.regularization)
                if bp.failed_at >= 0:
                    rows.append({"mu": mu, "gains": None, "ratio": None})
                    continue
                J = serve(system, forward(problem, state, bp, alphas, Counts()))[0]
                gains = state.cost - J
                rows.append({"mu": mu, "gains": gains.tolist(),
                             "ratio": float(gains[-1] / predicted_decrease(bp, alphas)[-1])})
            records.append({"iteration": state.iteration, "cost": state.cost, "mu": state.mu,
                            "last_alpha": state.last_alpha, "last_decrease": state.last_decrease, "rows": rows})
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--at", nargs="+", type=int, default=[30, 60, 100], help="iterations to probe at")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--race-start", type=int, default=None, help="probe this start of the default race")
    parser.add_argument("--mus", nargs="+", type=float, default=list(MUS), help="regularisations of the grid")
    args = parser.parse_args()
    for rec in grid(args.task, args.at, args.seed, args.race_start, tuple(args.mus)):
        print(f"\n{args.task} seed {args.seed}, iteration {rec['iteration']}: cost {rec['cost']:.6g}, mu {rec['mu']:.3g}, "
              f"last step alpha {rec['last_alpha']:g} gained {rec['last_decrease']:.3g}")
        print("| mu | " + " | ".join(f"alpha {a:g}" for a in ALPHAS) + " | actual / predicted at the smallest alpha |")
        print("|---" * (len(ALPHAS) + 2) + "|")
        for row in rec["rows"]:
            if row["gains"] is None:
                print(f"| {row['mu']:g} | " + " | ".join("-" for _ in ALPHAS) + " | backward pass failed |")
            else:
                print(f"| {row['mu']:g} | " + " | ".join(f"{g:.3g}" for g in row["gains"]) + f" | {row['ratio']:.3f} |")


if __name__ == "__main__":
    main()
