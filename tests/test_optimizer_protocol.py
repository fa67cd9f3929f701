"""The optimiser state machines: one protocol for ilqr and gd, pure steps, solves from any state.

On the real simulator. The protocol is what multi-start and replanning build on:
a step must not change the state it is given (so several states can be kept and
raced), a state must round-trip through its checkpoint dict, and a problem may
start anywhere on a trajectory with any horizon.
"""

import dataclasses

import numpy as np
import pytest

from d2c import optimize, tasks
from d2c.optimize import Problem, gd, ilqr, problem as problem_mod
from d2c.optimize.state import from_dict, to_dict
from d2c.train import initial_controls

METHODS = {"ilqr": (ilqr, ilqr.ILQROptions()), "gd": (gd, gd.GDOptions())}


def _snapshot(state):
    """A deep copy of every field (the generator as its state)."""
    return {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in to_dict(state).items()}


def _equal(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k] for k in a)


@pytest.fixture(scope="module")
def pendulum():
    task = tasks.load("pendulum")
    with task.system(1) as system:
        yield task, Problem.from_task(task, system)


@pytest.mark.parametrize("name", list(METHODS))
def test_step_leaves_its_input_state_unchanged_and_is_repeatable(pendulum, name):
    task, prob = pendulum
    method, options = METHODS[name]
    s0 = method.init(prob, initial_controls(task, np.random.default_rng(0)), options, np.random.default_rng(1))
    s1 = method.step(prob, s0, options)
    before = _snapshot(s0)
    s1_again = method.step(prob, s0, options)  # the same step from the same (untouched) state
    assert _equal(_snapshot(s0), before)
    assert _equal(_snapshot(s1), _snapshot(s1_again))
    assert s1.iteration == s0.iteration + 1 and s1.cost <= s0.cost
    assert s1.rollouts > s0.rollouts


@pytest.mark.parametrize("name", list(METHODS))
def test_state_round_trips_through_its_checkpoint_dict(pendulum, name):
    task, prob = pendulum
    method, options = METHODS[name]
    s = method.init(prob, initial_controls(task, np.random.default_rng(0)), options, np.random.default_rng(1))
    for _ in range(3):
        s = method.step(prob, s, options)
    back = from_dict(type(s), to_dict(s))
    assert _equal(_snapshot(back), _snapshot(s))
    # and the next step from the rebuilt state is the next step of the original
    assert _equal(_snapshot(method.step(prob, back, options)), _snapshot(method.step(prob, s, options)))


def test_solve_from_a_state_on_the_nominal_returns_the_nominal_tail(pendulum):
    # Bellman: the tail of an optimal trajectory is optimal for the sub-problem
    # that starts on it, so a solve from x_t over T - t steps, warm-started
    # from the tail, finds (almost) nothing to improve.
    task, prob = pendulum
    opts = ilqr.ILQROptions()
    res = optimize.solve(ilqr, prob, initial_controls(task, np.random.default_rng(0)), opts, np.random.default_rng(1))
    t = 10
    sub = dataclasses.replace(prob, x0=res.full[t], horizon=task.horizon - t)
    tail_cost = float(task.cost.total(res.x[t:], res.u[t:], res.sensordata[t:]))
    s = ilqr.init(sub, res.u[t:], opts, np.random.default_rng(2))
    assert s.cost == pytest.approx(tail_cost, rel=1e-9)  # the same trajectory, re-simulated from full[t]
    np.testing.assert_allclose(s.x, res.x[t:], atol=1e-9)
    out = optimize.solve(ilqr, sub, res.u[t:], opts, np.random.default_rng(2))
    assert out.cost <= tail_cost and out.cost >= tail_cost * (1 - 1e-2)
    np.testing.assert_allclose(out.u, res.u[t:], atol=0.05 * 10)


def test_requests_of_several_states_can_be_answered_in_one_batch(pendulum):
    # Two states advanced in lockstep, their requests answered together in one
    # batched call, give exactly the states of two separate steps.
    task, prob = pendulum
    opts = ilqr.ILQROptions()
    starts = [ilqr.init(prob, initial_controls(task, np.random.default_rng(s)) + 0.5 * s, opts,
                        np.random.default_rng(s)) for s in (0, 1)]
    alone = [ilqr.step(prob, s, opts) for s in starts]
    gens = [ilqr.step_steps(prob, s, opts) for s in starts]
    answers: list = [None, None]
    results: list = [None, None]
    batched_calls = 0
    while any(r is None for r in results):
        reqs = {}
        for i, g in enumerate(gens):
            if results[i] is not None:
                continue
            try:
                reqs[i] = g.send(answers[i])
            except StopIteration as stop:
                results[i] = stop.value
        same = [i for i in reqs if isinstance(reqs[i], problem_mod.OneStep)]
        if len(same) == 2:  # both identify: one call for both
            n0 = reqs[0].starts.shape[0]
            both = problem_mod.OneStep(np.concatenate([reqs[0].starts, reqs[1].starts]),
                                       np.concatenate([reqs[0].controls, reqs[1].controls]))
            x = both.run(prob.system).x_end
            answers[0], answers[1] = problem_mod.StepResult(x[:n0], 0), problem_mod.StepResult(x[n0:], 0)
            batched_calls += 1
            reqs = {i: r for i, r in reqs.items() if i not in same}
        for i, r in reqs.items():
            answers[i] = r.run(prob.system)
    assert batched_calls >= 1
    for a, b in zip(alone, results):
        assert _equal(_snapshot(a), _snapshot(b))


def test_serve_many_advances_several_states_exactly_as_separate_steps(pendulum):
    from d2c.optimize.batch import serve_many

    task, prob = pendulum
    opts = ilqr.ILQROptions()
    starts = [ilqr.init(prob, initial_controls(task, np.random.default_rng(s)) + 0.5 * s, opts,
                        np.random.default_rng(s)) for s in range(3)]
    alone = [ilqr.step(prob, s, opts) for s in starts]
    together = serve_many(prob.system, [ilqr.step_steps(prob, s, opts) for s in starts])
    for a, b in zip(alone, together):
        assert _equal(_snapshot(a), _snapshot(b))
    inits = serve_many(prob.system, [ilqr.init_steps(prob, initial_controls(task, np.random.default_rng(s)) + 0.5 * s,
                                                     opts, np.random.default_rng(s)) for s in range(3)])
    for a, b in zip(starts, inits):
        assert _equal(_snapshot(a), _snapshot(b))


def test_structured_identification_is_repeatable_resumable_and_cheaper_on_a_swimmer():
    # The swimmer's ignorable root translation and its per-step baseline reuse: the same protocol
    # guarantees as the generic plan (a step from a state restored from its dict repeats exactly),
    # with fewer one-step rollouts per identification.
    task = tasks.load("swimmer3")
    with task.system(1) as system:
        assert system.ignorable_coordinates == (0, 1)
        prob = dataclasses.replace(Problem.from_task(task, system), horizon=60)
        u0 = initial_controls(task, np.random.default_rng(0))[:60]
        opts = ilqr.ILQROptions()
        s = ilqr.init(prob, u0, opts, np.random.default_rng(1))
        generic = ilqr.init(prob, u0, dataclasses.replace(opts, id_structure=False), np.random.default_rng(1))
        assert s.cost == generic.cost and s.rollouts < generic.rollouts - 2 * 60 + 1
        for _ in range(2):
            s = ilqr.step(prob, s, opts)
        back = from_dict(type(s), to_dict(s))
        assert _equal(_snapshot(ilqr.step(prob, back, opts)), _snapshot(ilqr.step(prob, s, opts)))
        assert np.array_equal(s.A[:, :, :2], np.broadcast_to(np.eye(system.nx)[:, :2], s.A[:, :, :2].shape))


@pytest.mark.parametrize("name", list(METHODS))
def test_counted_requests_add_up_to_the_optimisers_own_physics_steps(pendulum, name):
    # problem.counted is how replanning measures its simulator work; it must agree with the optimisers' tally
    # (Counts) and leave the answers, hence the states, untouched.
    method, opts = METHODS[name]
    task, prob = pendulum
    u0 = initial_controls(task, np.random.default_rng(0))
    tally = []

    def add(request):
        tally.append(problem_mod.physics_steps(request, prob.system.substeps))

    state = problem_mod.serve(prob.system, problem_mod.counted(method.init_steps(prob, u0, opts, np.random.default_rng(0)),
                                                               add))
    alone = method.init(prob, u0, opts, np.random.default_rng(0))
    for _ in range(3):
        state = problem_mod.serve(prob.system, problem_mod.counted(method.step_steps(prob, state, opts), add))
        alone = method.step(prob, alone, opts)
    assert state.physics_steps > 0 and sum(tally) == state.physics_steps
    assert _equal(_snapshot(state), _snapshot(alone))
