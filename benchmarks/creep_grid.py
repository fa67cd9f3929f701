"""How far iLQR's quadratic model reaches during a slow descent (docs/design-ilqr.md, "How far ...").

Runs the default model-free iLQR on one task from its own initial controls (a single start, as
``d2c train TASK --starts 1 --seed S``) and, at the given iterations, rolls out closed-loop candidates
over a grid of regularisation mu and step size alpha: one backward pass per mu on the state's own
A_t, B_t and cost derivatives, the line search's own rollouts. It prints, per iteration, the actual
cost decrease of every (mu, alpha) and the ratio actual / predicted at the smallest alpha. The rollouts
are deterministic, so the table does not depend on the machine's load.

    PYTHONPATH=src python benchmarks/creep_grid.py swimmer3 --at 30 60 100
"""

from __future__ import annotations

import argparse

import numpy as np

from d2c import tasks
from d2c.lqr import ilqr_backward
from d2c.optimize import Problem, ilqr
from d2c.optimize.line_search import forward, predicted_decrease
from d2c.optimize.problem import serve
from d2c.optimize.state import Counts
from d2c.train import initial_controls

MUS = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--at", nargs="+", type=int, default=[30, 60, 100], help="iterations to probe at")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    task = tasks.load(args.task)
    # the streams of d2c.train.train: initial controls, open loop, identification
    rng_init, rng_open, _ = (np.random.default_rng(s)
                             for s in np.random.default_rng(args.seed).bit_generator.seed_seq.spawn(3))
    options = ilqr.ILQROptions()
    alphas = np.array(ALPHAS)
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        state = ilqr.init(problem, initial_controls(task, rng_init), options, rng_open)
        for at in sorted(args.at):
            while state.iteration < at and not state.done:
                state = ilqr.step(problem, state, options)
            derivatives = problem.cost.derivatives(state.x, state.u, state.sensordata)
            print(f"\n{args.task} seed {args.seed}, iteration {state.iteration}: cost {state.cost:.6g}, mu {state.mu:.3g}, "
                  f"last step alpha {state.last_alpha:g} gained {state.last_decrease:.3g}")
            print("| mu | " + " | ".join(f"alpha {a:g}" for a in ALPHAS) + " | actual / predicted at the smallest alpha |")
            print("|---" * (len(ALPHAS) + 2) + "|")
            for mu in MUS:
                bp = ilqr_backward(state.A, state.B, *derivatives, None, mu, problem.control_low - state.u,
                                   problem.control_high - state.u, state.k_warm, options.regularization)
                if bp.failed_at >= 0:
                    print(f"| {mu:g} | " + " | ".join("-" for _ in ALPHAS) + " | backward pass failed |")
                    continue
                J = serve(system, forward(problem, state, bp, alphas, Counts()))[0]
                gain = state.cost - J
                ratio = gain[-1] / predicted_decrease(bp, alphas)[-1]
                print(f"| {mu:g} | " + " | ".join(f"{g:.3g}" for g in gain) + f" | {ratio:.3f} |")


if __name__ == "__main__":
    main()
