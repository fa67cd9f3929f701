"""The cross-entropy warm start on the real simulator: batched, monotone, deterministic, honest costs."""

from __future__ import annotations

import numpy as np

from d2c import tasks
from d2c.optimize import Problem, sampling
from d2c.optimize.problem import OpenLoop
from d2c.train import TrainConfig, train


def _run_counting(problem, rng, options, keep):
    """cem, answering its requests here: (result, the sizes of the open-loop requests)."""
    steps, sizes, answer = sampling.cem_steps(problem, rng, options, keep), [], None
    while True:
        try:
            request = steps.send(answer)
        except StopIteration as stop:
            return stop.value, sizes
        assert isinstance(request, OpenLoop)
        sizes.append(request.controls.shape[0])
        answer = request.run(problem.system)


def test_cem_rolls_each_iteration_out_in_one_batch_and_never_gets_worse():
    task = tasks.load("cartpole")
    options = sampling.CEMOptions(knots=5, population=32, elite=6, iterations=4)
    with task.system(1) as system:
        problem = Problem.from_task(task, system)
        found, sizes = _run_counting(problem, np.random.default_rng(0), options, keep=3)
        again = sampling.cem(problem, np.random.default_rng(0), options, keep=3)
        # the returned controls have the costs reported, on a fresh rollout
        out = system.rollout_full(problem.x0, np.array(found.controls), check=False)
        J = task.cost.total(out.x, np.array(found.controls), out.sensordata)
        zero = np.zeros((1, task.horizon, 1))
        out0 = system.rollout_full(problem.x0, zero, check=False)
        J0 = float(task.cost.total(out0.x, zero, out0.sensordata)[0])
    assert sizes == [32] * 4 and found.rollouts == 128
    assert all(b <= a for a, b in zip(found.history, found.history[1:]))
    assert found.costs == sorted(found.costs) and found.costs[0] == found.history[-1]
    assert len(found.controls) == 3 and all(np.all(np.abs(u) <= 12.0) for u in found.controls)
    np.testing.assert_allclose(J, found.costs, rtol=1e-12)
    assert again.costs == found.costs and all(np.array_equal(a, b) for a, b in zip(again.controls, found.controls))
    assert found.costs[0] < J0  # better than the all-middle candidate it starts from


def test_train_with_the_cem_warm_start_counts_its_rollouts():
    task = tasks.load("pendulum")
    res = train(task, TrainConfig(task="pendulum", starts=3, warm_start="cem", seed=1))
    race = res.summary["race"]
    assert res.summary["warm_start"] == "cem" and race["warm_start"]["kind"] == "cem"
    assert [r["draw"] for r in race["per_start"]] == ["task", "cem 0", "cem 1"]
    cem_rollouts = race["warm_start"]["rollouts"]
    assert cem_rollouts == sampling.CEMOptions().population * sampling.CEMOptions().iterations
    assert race["rollouts"] == cem_rollouts + sum(r["rollouts"] for r in race["per_start"])
    assert race["per_start"][1]["initial_cost"] == race["warm_start"]["best_cost"]
    assert res.summary["terminal_error"] < 0.01
