"""Replanning (d2c.replan) on the real simulator: exact without noise, the nominal from a state on it,
better than the LQR under heavy noise, and its CLI options."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import d2c, d2c_foreground

from d2c import tasks
from d2c.evaluate import evaluate, replanning_lanes
from d2c.optimize.problem import serve
from d2c.replan import Replanner, ReplanOptions, clear_difference, judged_loss, leave_out, run_episodes, settled
from d2c.train import TrainConfig, train


@pytest.fixture(scope="module")
def trained():
    out = {}
    for name in ("pendulum", "cartpole"):
        task = tasks.load(name)
        out[name] = (task, train(task, TrainConfig(task=name, threads=2)).policy)
    return out


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_without_noise_nothing_is_replanned_and_the_nominal_is_reproduced_bit_for_bit(trained, name):
    task, policy = trained[name]
    with task.system(2) as system:
        ep = run_episodes(Replanner(task, policy, ReplanOptions(mode="threshold", threshold=0.0), system=system),
                          np.zeros((3, task.horizon, task.nu)))
    assert ep.replans.sum() == 0 and not ep.diverged.any()
    for i in range(3):
        np.testing.assert_array_equal(ep.x[i], policy.x_nominal)
        np.testing.assert_array_equal(ep.u[i], np.clip(policy.u_nominal, task.control_low, task.control_high))


def test_a_replan_from_a_state_on_the_nominal_returns_the_nominal(trained):
    task, policy = trained["cartpole"]
    with task.system(2) as system:
        rp = Replanner(task, policy, ReplanOptions(mode="always", iterations=5), system=system)
        t = 8
        rp.act(t, policy.x_nominal[t])
        plan = rp.plan
    assert rp.replans == 1 and plan.start == t
    tail_cost = float(task.cost.total(policy.x_nominal[t:], policy.u_nominal[t:],
                                      system.sensors(policy.x_nominal[t:])))
    new_cost = float(task.cost.total(plan.x, plan.u, system.sensors(plan.x)))
    assert new_cost <= tail_cost * (1 + 1e-9)  # iLQR never accepts an increase
    assert new_cost >= 0.98 * tail_cost  # and the tail of an optimum is (nearly) optimal already
    # iLQR at its tolerance polishes the tail a little, it does not move to another trajectory
    np.testing.assert_allclose(plan.x, policy.x_nominal[t:], atol=0.1 * np.abs(policy.x_nominal).max())


def test_replanning_beats_the_lqr_at_high_noise_with_the_same_draws(trained):
    task, policy = trained["cartpole"]
    levels = np.array([0.5])
    with task.system(2) as system:
        res = evaluate(system, policy, task.cost, task.x0, levels, 8, seed=3,
                       replan=(task, ReplanOptions(mode="always", iterations=3)))
    e = res["levels"][0]
    assert e["replanning"]["mean"] < 0.8 * e["closed_loop"]["mean"], e
    assert e["replanning"]["replans_per_run"] == task.horizon - 1
    assert res["replanning_seconds_per_step"]["median"] > 0


def test_act_gives_the_episode_of_run_episodes(trained):
    task, policy = trained["pendulum"]
    noise = 0.5 * float(np.max(np.abs(policy.u_nominal))) * np.random.default_rng(0).standard_normal((1, task.horizon, 1))
    with task.system(1) as system:
        opts = ReplanOptions(mode="threshold", threshold=0.5, iterations=2)
        ep = run_episodes(Replanner(task, policy, opts, system=system), noise)
        rp = Replanner(task, policy, opts, system=system)
        full = system.full_state(task.x0)
        for t in range(task.horizon):
            u = np.clip(rp.act(t, system.state_of(full)) - rp.control(rp.plan, t, system.state_of(full))
                        + rp.control(rp.plan, t, system.state_of(full), noise[0, t]), task.control_low, task.control_high)
            full = system.rollout_full(full, u[None, None]).full[0, 1]
    assert rp.replans == ep.replans[0] > 0
    np.testing.assert_array_equal(system.state_of(full), ep.x[0, -1])


def test_the_sampled_cost_a_replan_is_judged_by_is_the_cost_the_episodes_realise(trained):
    """noisy_cost_steps of the trained plan from x0 = mean task cost of evaluate's closed loop on the same noise."""
    from d2c.evaluate import simulate
    from d2c.optimize.problem import serve

    task, policy = trained["cartpole"]
    noise = 0.3 * 12.0 * np.random.default_rng(1).standard_normal((6, task.horizon, task.nu))
    with task.system(1) as system:
        rp = Replanner(task, policy, ReplanOptions(), system=system)
        judged = serve(system, rp.noisy_cost_steps(rp.initial_plan, 0, system.full_state(task.x0), noise))
        xs, sens, _ = simulate(system, policy, task.x0, noise)
        us = np.stack([np.clip(policy.u_nominal[t] + noise[:, t] + np.einsum("ij,nj->ni", policy.K[t],
                                                                                   system.diff(xs[:, t], policy.x_nominal[t])),
                               task.control_low, task.control_high) for t in range(task.horizon)], axis=1)
        realised = task.cost.total(xs, us, system.sensors(xs.reshape(-1, xs.shape[-1])).reshape(*xs.shape[:2], -1))
    assert judged == pytest.approx(float(np.mean(realised)), rel=1e-9)


def drifted_full(system, policy, t: int, seed: int, std: float) -> np.ndarray:
    """A full state at step t off the nominal by normal noise of this std, at the simulation time of step t."""
    x = policy.x_nominal[t] + np.random.default_rng(seed).normal(0, std, policy.x_nominal.shape[1])
    full = system.full_state(x)
    full[0] = t * system.control_dt
    return full


def unselected_replan(task, policy, opts: ReplanOptions, system, seed: int, t: int, full: np.ndarray):
    """The re-solve a replan at t judges (the same replan with the judgement off)."""
    from d2c.optimize.problem import serve

    rp = Replanner(task, policy, dataclasses.replace(opts, select_samples=0), system=system, seed=seed)
    return serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))


def judgement_draws(seed: int, t: int, samples: int, task, opts: ReplanOptions) -> np.ndarray:
    """The noise a replan of run 0 at step t judges on (the replanner's own stream, scaled)."""
    return np.random.default_rng([seed, 0, t, 1]).standard_normal((samples, task.horizon - t, task.nu)) * opts.noise_std


def test_with_noise_a_replan_arrives_settle_steps_early_and_is_judged_on_the_task_cost(trained):
    """settle = 1: the re-solve also scores x_{T-1} with the terminal weights, so its plan is at the goal a
    step before the deadline where the plain re-solve is still braking onto it; the judgement's cost is the
    task's, and without noise the re-solves minimise the task's cost as it is."""
    task, policy = trained["cartpole"]
    T, t = task.horizon, 20
    u_max = float(np.max(np.abs(policy.u_nominal)))
    with task.system(1) as system:
        full = drifted_full(system, policy, t, 0, 0.1)
        plans = {}
        for settle in (0, 1):
            opts = ReplanOptions(mode="always", noise_std=0.1 * u_max, select_samples=0, settle=settle)
            rp = Replanner(task, policy, opts, system=system)
            assert rp._cost(t, T) is task.cost  # the judgement
            plans[settle] = serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))
        assert rp._plan_cost(t, T).hold == T - 1 - t and rp._plan_cost(t, T).hold is not None
        quiet = Replanner(task, policy, ReplanOptions(settle=1), system=system)
        assert quiet._plan_cost(t, T) is task.cost
        # an episode that goes on past the deadline holds the goal from T on, as without settle
        held = Replanner(task, policy, ReplanOptions(window=10, steps=T + 10, noise_std=0.1 * u_max, settle=1),
                         system=system)
        assert held._plan_cost(25, 35).hold == T - 25 and held._plan_cost(t, T).hold is None
        error = {k: task.cost.terminal_error(p.x, system.sensors(p.x)) for k, p in plans.items()}
    # one step before the deadline the settled plan is at the goal, the plain one is not
    assert error[1][-2] < 0.1 and error[0][-2] > 3 * error[1][-2], (error[0][-2:], error[1][-2:])
    assert error[1][-1] < 0.1  # and it still ends there


@pytest.mark.parametrize("seed, kept", [(0, False), (4, True)])  # one drifted state of each outcome
def test_a_replan_is_kept_only_if_its_sampled_cost_is_lower(trained, seed, kept):
    from d2c.optimize.problem import serve

    task, policy = trained["pendulum"]
    u_max = float(np.max(np.abs(policy.u_nominal)))
    t = 10
    with task.system(1) as system:
        # the feedback gains: the drifted states were picked for one outcome each under them
        opts = ReplanOptions(mode="always", noise_std=0.5 * u_max, select_samples=8, select_stop_z=None, gains="feedback",
                             extra_iterations=0, second_settle=None)  # one candidate (more: the extra_iterations test)
        rp = Replanner(task, policy, opts, system=system, seed=seed)
        full = drifted_full(system, policy, t, seed, 0.3)
        chosen = serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))
        new = unselected_replan(task, policy, opts, system, seed, t, full)
        w = judgement_draws(seed, t, 8, task, opts)
        cost_new = serve(system, rp.noisy_cost_steps(new, t, full, w))
        cost_old = serve(system, rp.noisy_cost_steps(rp.initial_plan, t, full, w))
    assert (cost_new <= cost_old) == kept
    if kept:
        assert chosen.start == t and chosen.kept_at is None
        np.testing.assert_array_equal(chosen.u, new.u)
    else:
        assert chosen.start == 0 and chosen.kept_at == t and chosen.u is rp.initial_plan.u


def test_extra_iterations_add_the_longer_solve_as_a_candidate_and_the_judgement_keeps_the_cheapest(trained):
    """extra_iterations = 3: the re-solve's plan after ``iterations`` is the plain replan's bit for bit, the
    same solve 3 iterations on is a second candidate (no worse on the noiseless cost it minimises), and the
    replan is whichever of the two and the current plan has the lowest mean cost on the judgement's draws."""
    task, policy = trained["cartpole"]
    u_max = float(np.max(np.abs(policy.u_nominal)))
    T, t = task.horizon, 6
    with task.system(1) as system:
        opts = ReplanOptions(mode="always", noise_std=0.1 * u_max, select_samples=16, extra_iterations=3,
                             second_settle=None)  # the two plans of one solve (a second re-solve: its own test)
        outcomes = set()
        for seed in range(4):
            full = drifted_full(system, policy, t, seed, 0.15)
            rp = Replanner(task, policy, opts, system=system, seed=seed)
            short, long = serve(system, rp._resolve(rp.initial_plan, t, full.copy(), T,
                                                    np.random.default_rng([seed, 0, t])))
            plain = unselected_replan(task, policy, dataclasses.replace(opts, extra_iterations=0), system, seed, t, full)
            np.testing.assert_array_equal(short.u, plain.u)
            np.testing.assert_array_equal(short.K, plain.K)
            cost = rp._plan_cost(t, T)
            J_short, J_long = (float(cost.total(p.x, p.u, system.sensors(p.x))) for p in (short, long))
            assert J_long <= J_short and not np.array_equal(long.u, short.u)
            w = judgement_draws(seed, t, 16, task, opts)
            candidates = (short, long, rp.initial_plan)
            J = np.array([serve(system, rp.noisy_costs_steps(p, t, full, w)) for p in candidates])  # (3, 16)
            # on all 16 draws (select_stop_z None), and sequentially: the first 8 decide when every paired
            # difference to their cheapest is clear
            first = int(np.argmin(J[:, :8].mean(1)))
            clear = all(settled(J[i, :8] - J[first, :8], float(J[first, :8].mean()), 2.0, opts.select_tolerance)
                        for i in range(3) if i != first)
            for z, best in ((None, int(np.argmin(J.mean(1)))), (2.0, first if clear else int(np.argmin(J.mean(1))))):
                rz = Replanner(task, policy, dataclasses.replace(opts, select_stop_z=z), system=system, seed=seed)
                chosen = serve(system, rz.replan_steps(rz.initial_plan, t, full.copy()))
                outcomes.add(best)
                if best == 2:
                    assert chosen.start == 0 and chosen.kept_at == t
                else:
                    assert chosen.start == t
                    np.testing.assert_array_equal(chosen.u, candidates[best].u)
        # without noise or without draws there is no judgement, and no extra solve
        quiet = Replanner(task, policy, dataclasses.replace(opts, noise_std=0.0), system=system)
        unjudged = Replanner(task, policy, dataclasses.replace(opts, select_samples=0), system=system)
        assert quiet.ilqr_options.max_iterations == unjudged.ilqr_options.max_iterations == opts.iterations
    assert len(outcomes) >= 2, outcomes  # the drifted states were not all decided the same way


def test_a_second_settle_adds_the_earlier_arriving_re_solve_as_a_candidate(trained):
    """second_settle = 3: next to the re-solve's plans (settle 1, after 3 and 6 iterations) the replan re-solves
    from the same state for a plan that arrives 3 steps early, bit for bit the plain settle-3 replan of 3
    iterations; the judgement keeps the cheapest of the four on its draws. No second re-solve without noise, with
    the settle it would repeat, or past the deadline."""
    task, policy = trained["cartpole"]
    u_max = float(np.max(np.abs(policy.u_nominal)))
    T, t = task.horizon, 6
    with task.system(1) as system:
        opts = ReplanOptions(mode="always", noise_std=0.2 * u_max, select_samples=16, select_stop_z=None,
                             second_settle=3)
        outcomes = set()
        for seed in range(4):
            full = drifted_full(system, policy, t, seed, 0.15)
            rp = Replanner(task, policy, opts, system=system, seed=seed)
            first = serve(system, rp._resolve(rp.initial_plan, t, full.copy(), T, np.random.default_rng([seed, 0, t])))
            (early,) = serve(system, rp._resolve(rp.initial_plan, t, full.copy(), T,
                                                 np.random.default_rng([seed, 0, t]), settle=3))
            plain = unselected_replan(task, policy, dataclasses.replace(opts, settle=3, second_settle=None), system,
                                      seed, t, full)
            np.testing.assert_array_equal(early.u, plain.u)
            np.testing.assert_array_equal(early.K, plain.K)
            assert len(first) == 2 and not np.array_equal(early.u, first[0].u)
            w = judgement_draws(seed, t, 16, task, opts)
            candidates = (*first, early, rp.initial_plan)
            J = np.array([serve(system, rp.noisy_costs_steps(p, t, full, w)) for p in candidates])
            best = int(np.argmin(J.mean(1)))
            outcomes.add(best)
            chosen = serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))
            if best == 3:
                assert chosen.start == 0 and chosen.kept_at == t
            else:
                np.testing.assert_array_equal(chosen.u, candidates[best].u)
        assert 2 in outcomes, outcomes  # the earlier-arriving plan was kept from some drifted state
        for other in (dataclasses.replace(opts, noise_std=0.0), dataclasses.replace(opts, second_settle=1),
                      dataclasses.replace(opts, select_samples=0),
                      dataclasses.replace(opts, window=10, steps=T + 10)):
            assert Replanner(task, policy, other, system=system)._second_settle is None
        assert Replanner(task, policy, opts, system=system)._second_settle == 3


@pytest.mark.parametrize("gains", ["cost", "feedback"])
def test_a_replanned_plan_runs_the_gains_asked_for(trained, gains):
    """gains="cost": a replan's gains are those of iLQR's own backward pass on the task cost around the new nominal
    (mu = 0, no limits: K does not depend on the gradients), the Riccati solution of that expansion; "feedback":
    the LQR of the task's feedback weights, as the trained policy's. Either way the plan's P (the threshold's
    measure) is the feedback design's, and the nominal is the same."""
    from d2c.lqr import ilqr_backward, tvlqr
    from d2c.optimize.problem import serve
    from d2c.replan import cost_gains

    task, policy = trained["cartpole"]
    t = 8
    with task.system(1) as system:
        rp = Replanner(task, policy, ReplanOptions(mode="always", gains=gains, select_samples=0), system=system)
        full = drifted_full(system, policy, t, 3, 0.2)
        plan = serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))
        other = Replanner(task, policy, ReplanOptions(mode="always", gains={"cost": "feedback", "feedback": "cost"}[gains],
                                                      select_samples=0), system=system)
        twin = serve(system, other.replan_steps(other.initial_plan, t, full.copy()))
        sens = system.sensors(plan.x)
    fb = task.feedback
    K_fb, P_fb = tvlqr(plan.A, plan.B, fb.Q, fb.R, fb.QT)
    lx, lxx, lu, luu = task.cost.derivatives(plan.x, plan.u, sens)
    inf = np.full((plan.u.shape[0], task.nu), np.inf)
    K_cost = ilqr_backward(plan.A, plan.B, lx, lxx, lu, luu, None, 0.0, -inf, inf).K
    np.testing.assert_array_equal(plan.u, twin.u)  # the gains do not change the re-solve
    np.testing.assert_allclose(plan.P, P_fb, rtol=1e-12)
    np.testing.assert_allclose(twin.P, P_fb, rtol=1e-12)
    np.testing.assert_allclose(cost_gains(task.cost, plan.A, plan.B, plan.x, plan.u, sens), K_cost, rtol=1e-9, atol=1e-12)
    expect, otherwise = (K_cost, K_fb) if gains == "cost" else (K_fb, K_cost)
    np.testing.assert_allclose(plan.K, expect, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(twin.K, otherwise, rtol=1e-9, atol=1e-12)
    # the cost's gains are the stiffer ones on the cart-pole (its control weight 0.005 against the feedback's R = 2)
    assert np.abs(K_cost).max() > 3 * np.abs(K_fb).max()


def test_auto_gains_are_the_ones_whose_sampled_closed_loop_costs_less(trained):
    """gains="auto" chooses, per noise level, the gains (feedback or cost) under which the trained plan's LQR closed
    loop has the lower mean task cost over the known noise: on the cart-pole the soft feedback gains at 10 % noise
    and the cost's stiffer ones at 60 %, each the choice a far larger sample of other draws makes too; the feedback
    gains without noise. The replans then run the chosen gains."""
    from d2c.optimize.problem import serve
    from d2c.replan import cost_gains

    task, policy = trained["cartpole"]
    u_max = float(np.max(np.abs(policy.u_nominal)))
    with task.system(1) as system:
        assert Replanner(task, policy, ReplanOptions(gains="auto"), system=system).gains == "feedback"
        full = system.full_state(task.x0)
        for level, expect in ((0.1, "feedback"), (0.6, "cost")):
            std = level * u_max
            rp = Replanner(task, policy, ReplanOptions(mode="always", gains="auto", noise_std=std, select_samples=0),
                           system=system)
            assert rp.gains == expect, level
            plan = rp.initial_plan
            sens = system.rollout(task.x0[None], plan.u[None]).sensordata[0]
            stiff = cost_gains(task.cost, plan.A, plan.B, plan.x, plan.u, sens)
            w = np.random.default_rng(99).standard_normal((512,) + plan.u.shape) * std
            J_feedback = serve(system, rp.noisy_costs_steps(plan, 0, full, w)).mean()
            J_cost = serve(system, rp.noisy_costs_steps(dataclasses.replace(plan, K=stiff), 0, full, w)).mean()
            assert (J_cost < J_feedback) == (expect == "cost"), (level, J_cost, J_feedback)
            # a replan runs the chosen gains
            t = 5
            at = system.full_state(plan.x[t] + 0.05)
            new = serve(system, rp.replan_steps(plan, t, at))
            fixed = Replanner(task, policy, ReplanOptions(mode="always", gains=expect, noise_std=std, select_samples=0),
                              system=system)
            np.testing.assert_array_equal(new.K, serve(system, fixed.replan_steps(plan, t, at)).K)


def test_clear_difference_is_a_paired_z_test():
    d = np.array([1.0, 1.2, 0.9, 1.1])  # mean 1.05, standard error 0.065
    assert clear_difference(d, 2.0) and clear_difference(-d, 2.0) and not clear_difference(d, 20.0)
    assert not clear_difference(np.array([1.0, -1.0, 2.0, -2.0]), 0.1)  # mean 0
    assert not clear_difference(np.array([1.0, np.inf, 1.0, 1.0]), 0.0)  # a diverged draw: roll out the rest
    assert not clear_difference(np.array([1.0]), 0.0)


def test_settled_is_a_clear_difference_or_an_indifference_zone():
    close = np.array([0.01, -0.005, 0.02, 0.0])  # mean 0.00625, standard error 0.0055: not clear at z = 2
    assert not clear_difference(close, 2.0)
    assert not settled(close, 100.0, 2.0, None)
    assert settled(close, 100.0, 2.0, 0.01)  # 0.00625 + 2 x 0.0055 = 0.017 < 1 % of 100
    assert not settled(close, 1.0, 2.0, 0.01)  # but not within 1 % of a mean cost of 1
    assert settled(-close, 100.0, 2.0, 0.01)  # either sign
    assert settled(np.array([1.0, 1.2, 0.9, 1.1]), 1.0, 2.0, None)  # a clear difference, as before
    assert not settled(np.array([0.0, np.inf, 0.0, 0.0]), 100.0, 0.0, 1.0)  # a diverged draw: roll out the rest


@pytest.mark.parametrize("seed, tolerance", [(s, None) for s in range(6)] + [(s, 0.05) for s in range(6)])
def test_the_sequential_judgement_decides_on_the_first_half_only_when_it_is_clear(trained, seed, tolerance):
    """With the early stop, the decision is the first half's when its paired difference is clear (or, with a
    tolerance, within it of the cheaper's mean cost), else the one over all draws, which is exactly the decision
    without the early stop."""
    from d2c.optimize.problem import serve

    task, policy = trained["cartpole"]
    u_max = float(np.max(np.abs(policy.u_nominal)))
    t = 8
    with task.system(1) as system:
        opts = ReplanOptions(mode="always", noise_std=0.5 * u_max, select_samples=16, select_stop_z=2.0,
                             extra_iterations=0, second_settle=None,  # one candidate (more: the extra_iterations test)
                             select_tolerance=tolerance)
        rp = Replanner(task, policy, opts, system=system, seed=seed)
        full = drifted_full(system, policy, t, seed, 0.2)
        chosen = serve(system, rp.replan_steps(rp.initial_plan, t, full.copy()))
        every = Replanner(task, policy, dataclasses.replace(opts, select_stop_z=None), system=system, seed=seed)
        chosen_all = serve(system, every.replan_steps(rp.initial_plan, t, full.copy()))
        new = unselected_replan(task, policy, opts, system, seed, t, full)
        w = judgement_draws(seed, t, 16, task, opts)
        J_new, J_plan = (serve(system, rp.noisy_costs_steps(p, t, full, w)) for p in (new, rp.initial_plan))
        d = J_new - J_plan
    cheaper = J_new if d[:8].mean() <= 0 else J_plan
    early = settled(d[:8], float(np.mean(cheaper[:8])), 2.0, tolerance)
    if tolerance is None:
        assert early == clear_difference(d[:8], 2.0)
    expect_kept = (d[:8].mean() if early else d.mean()) <= 0
    assert (chosen.start == t) == expect_kept
    assert (chosen_all.start == t) == (d.mean() <= 0)
    if not early:
        assert chosen.start == chosen_all.start


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replan") / "run"
    r = d2c("train", "pendulum", "--out", str(out), "-q")
    assert r.returncode == 0, r.stderr
    return out


def test_evaluate_with_replanning_writes_the_schema(run_dir):
    r = d2c("evaluate", str(run_dir), "--noise", "0,0.5", "--runs", "4", "--replan", "threshold", "--plot")
    assert r.returncode == 0, r.stderr
    res = json.loads((run_dir / "evaluation.json").read_text())
    for e in res["levels"]:
        assert set(e["replanning"]) == {"mean", "std", "median", "diverged", "replans_per_run", "kept_per_run", "gains",
                                        "window", "candidates", "physics_steps_per_replan"}
        assert e["replanning"]["kept_per_run"] <= e["replanning"]["replans_per_run"]
    assert res["levels"][0]["replanning"]["replans_per_run"] == 0.0
    assert res["levels"][0]["replanning"]["physics_steps_per_replan"] is None  # nothing replanned
    assert res["levels"][1]["replanning"]["physics_steps_per_replan"] > 0
    assert f"{res['levels'][1]['replanning']['physics_steps_per_replan']:,.0f} physics steps per replan" in r.stdout
    # all three kinds of plan with noise (the default candidates), the re-solve alone without (nothing is judged)
    assert [e["replanning"]["candidates"] for e in res["levels"]] == [["re-solve"], ["re-solve", "extra", "second"]]
    assert set(res["replanning_seconds_per_step"]) == {"median", "p95"}
    assert "replanning mean" in r.stdout and (run_dir / "noise.png").is_file()
    assert res["replanning_options"]["gains"] == "auto"


def test_evaluate_shows_the_replanning_progress_unless_quiet_and_it_changes_nothing(run_dir):
    args = ["--noise", "0.3,0.5", "--runs", "3", "--replan", "always"]
    r = d2c("evaluate", str(run_dir), *args)
    assert r.returncode == 0, r.stderr
    shown = json.loads((run_dir / "evaluation.json").read_text())
    # one bar over both levels' 30 control steps (tqdm draws it at most every 0.1 s, and erases it when done)
    assert "pendulum replanning" in r.stderr and "/60 [" in r.stderr and "Traceback" not in r.stderr
    r = d2c("evaluate", str(run_dir), *args, "-q")
    assert r.returncode == 0 and r.stderr == ""
    assert json.loads((run_dir / "evaluation.json").read_text())["levels"] == shown["levels"]


def test_the_progress_counts_every_replanned_step_once_in_order(trained):
    task, policy = trained["pendulum"]
    seen = []
    with task.system(2) as system:
        evaluate(system, policy, task.cost, task.x0, np.array([0.2, 0.5]), 2, seed=0, loops=(),
                 replan=(task, ReplanOptions(mode="always")), progress=lambda done, total: seen.append((done, total)))
    total = 2 * task.horizon
    assert seen == [(k, total) for k in range(1, total + 1)]


def test_evaluate_with_the_costs_gains_records_them_and_replans_differently(run_dir):
    """--replan-gains cost reaches the replanner: the options record it, and the same draws give another curve
    where replans happen (the pendulum at 50 % noise)."""
    runs = ["--noise", "0.5", "--runs", "6", "--replan", "always"]
    assert d2c("evaluate", str(run_dir), *runs, "--replan-gains", "feedback").returncode == 0
    soft = json.loads((run_dir / "evaluation.json").read_text())
    r = d2c("evaluate", str(run_dir), *runs, "--replan-gains", "cost")
    assert r.returncode == 0, r.stderr
    stiff = json.loads((run_dir / "evaluation.json").read_text())
    assert soft["replanning_options"]["gains"] == "feedback" and stiff["replanning_options"]["gains"] == "cost"
    assert stiff["levels"][0]["closed_loop"] == soft["levels"][0]["closed_loop"]  # the same draws
    assert stiff["levels"][0]["replanning"]["replans_per_run"] > 0
    assert stiff["levels"][0]["replanning"]["mean"] != soft["levels"][0]["replanning"]["mean"]


def test_evaluate_second_settle_off_records_it_and_keeps_the_draws(run_dir):
    """--replan-second-settle off reaches the replanner (the options record None, the default 3) on the same
    draws; on the pendulum at 50 % its early-arriving plans are kept now and then, so the curves differ."""
    runs = ["--noise", "0.5", "--runs", "6", "--replan", "always"]
    r = d2c("evaluate", str(run_dir), *runs, "--replan-second-settle", "off")
    assert r.returncode == 0, r.stderr
    off = json.loads((run_dir / "evaluation.json").read_text())
    assert d2c("evaluate", str(run_dir), *runs).returncode == 0
    on = json.loads((run_dir / "evaluation.json").read_text())
    assert off["replanning_options"]["second_settle"] is None and on["replanning_options"]["second_settle"] == 3
    assert on["levels"][0]["closed_loop"] == off["levels"][0]["closed_loop"]  # the same draws
    assert on["levels"][0]["replanning"]["mean"] != off["levels"][0]["replanning"]["mean"]


def test_evaluate_with_auto_gains_records_each_levels_choice(run_dir):
    """--replan-gains auto: each level's entry says which gains its replans ran (none without noise: feedback;
    the pendulum at 50 %: the cost's, whose closed loop of the trained plan costs less there)."""
    r = d2c("evaluate", str(run_dir), "--noise", "0,0.5", "--runs", "4", "--replan", "threshold")  # auto: the default
    assert r.returncode == 0, r.stderr
    res = json.loads((run_dir / "evaluation.json").read_text())
    assert res["replanning_options"]["gains"] == "auto"
    assert [e["replanning"]["gains"] for e in res["levels"]] == ["feedback", "cost"]


@pytest.mark.parametrize("args, needle", [
    (["--replan", "sometimes"], "not a replanning mode"),
    (["--replan-window", "10"], "--replan-window needs --replan MODE"),
    (["--replan", "always", "--replan-window", "0"], "--replan-window must be"),
    (["--replan", "always", "--replan-window", "often"], "--replan-window must be a whole number >= 1 or auto"),
    (["--replan", "always", "--replan-iterations", "0"], "--replan-iterations"),
    (["--replan", "threshold", "--replan-threshold", "-0.5"], "--replan-threshold"),
    (["--replan", "threshold", "--replan-select-samples", "-1"], "--replan-select-samples"),
    (["--replan", "threshold", "--replan-select-stop-z", "-1"], "--replan-select-stop-z"),
    (["--replan", "threshold", "--replan-select-stop-z", "often"], "--replan-select-stop-z"),
    (["--replan", "threshold", "--replan-select-tolerance", "-0.1"], "--replan-select-tolerance must be a finite"),
    (["--replan", "threshold", "--replan-select-tolerance", "close"], "--replan-select-tolerance must be a number >= 0 or 'off'"),
    (["--replan", "threshold", "--replan-gains", "stiff"], "--replan-gains"),
    (["--replan", "threshold", "--replan-settle", "-1"], "--replan-settle must be a whole number >= 0"),
    (["--replan", "always", "--replan-extra-iterations", "-2"], "--replan-extra-iterations must be a whole number >= 0"),
    (["--replan", "always", "--replan-second-settle", "-1"], "--replan-second-settle must be a whole number >= 0"),
    (["--replan", "always", "--replan-second-settle", "early"], "--replan-second-settle must be a whole number >= 0 or 'off'"),
    (["--replan", "always", "--replan-candidates", "some"], "--replan-candidates 'some' is not a choice of candidates"),
])
def test_bad_replanning_options_are_one_line_errors_and_write_nothing(run_dir, args, needle):
    before = (run_dir / "evaluation.json").read_bytes() if (run_dir / "evaluation.json").exists() else None
    r = d2c("evaluate", str(run_dir), "--runs", "2", *args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("d2c: error: ") and needle in lines[0], r.stderr
    after = (run_dir / "evaluation.json").read_bytes() if (run_dir / "evaluation.json").exists() else None
    assert after == before


def test_render_with_replan_runs_the_replanner(trained, tmp_path, run_dir):
    from d2c.render import rollout_controls

    task, policy = trained["pendulum"]
    u_lqr, x_lqr = rollout_controls(task, policy, 0.5, 0)
    u_rp, x_rp = rollout_controls(task, policy, 0.5, 0, replan=ReplanOptions(mode="always"))
    np.testing.assert_array_equal(x_rp[0], x_lqr[0])
    assert not np.array_equal(x_rp, x_lqr) and u_rp.shape == u_lqr.shape
    r = d2c("render", str(run_dir), "--out", str(tmp_path / "rp.gif"), "--noise", "0.5", "--replan", "threshold",
            "--width", "64", "--height", "48")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rp.gif").stat().st_size > 0


def _wrapped_angle_error(task, x):
    return np.abs(np.angle(np.exp(1j * (x[..., 0] - task.cost.joints[0].target))))


def test_a_receding_window_holds_the_pendulum_up_past_its_deadline(trained):
    """Past T (three times the task's horizon) only the window's re-solves plan; their states from T on carry the
    terminal weights, so the pendulum, whose running weights are zero, is held up instead of let fall."""
    task, policy = trained["pendulum"]
    T, steps = task.horizon, 3 * task.horizon
    u_max = float(np.max(np.abs(policy.u_nominal)))
    with task.system(2) as system:
        quiet = run_episodes(Replanner(task, policy, ReplanOptions(mode="threshold", window=10, steps=steps),
                                       system=system), np.zeros((2, steps, task.nu)))
        w = np.random.default_rng(3).standard_normal((8, steps, task.nu)) * 0.1 * u_max
        noisy = run_episodes(Replanner(task, policy, ReplanOptions(mode="threshold", window=10, steps=steps,
                                                                   noise_std=0.1 * u_max), system=system), w)
    assert quiet.x.shape == (2, steps + 1, 2) and not quiet.diverged.any() and not noisy.diverged.any()
    assert _wrapped_angle_error(task, quiet.x[:, T:]).max() < 1e-3 and np.abs(quiet.x[:, T:, 1]).max() < 1e-2
    assert np.all(quiet.replans >= (steps - T) // 10)  # a plan that ran out is replaced whatever the mode
    held = _wrapped_angle_error(task, noisy.x[:, T:])
    assert np.median(held) < 0.1 and held.max() < 0.6, held.max(axis=1)  # never fallen over (pi away)
    # with the noise known, re-solves are judged against the current plan continued past its end: some lose
    assert np.all(noisy.kept <= noisy.replans) and noisy.kept.sum() < noisy.replans.sum()


def test_past_the_plans_end_the_re_solve_starts_from_its_feedback_not_its_held_control(trained, monkeypatch):
    """The extension's warm start: with the last control held open loop instead, the pendulum falls off the top
    during the window after T and three iterations do not bring it back."""
    task, policy = trained["pendulum"]
    T, steps = task.horizon, 3 * task.horizon

    def run():
        with task.system(2) as system:
            ep = run_episodes(Replanner(task, policy, ReplanOptions(mode="threshold", window=30, steps=steps),
                                        system=system), np.zeros((1, steps, task.nu)))
        return _wrapped_angle_error(task, ep.x[0, T:]).max()

    assert run() < 1e-3

    def held(self, plan, t, full, horizon, held):
        return held
        yield  # a generator, as the method it replaces

    monkeypatch.setattr(Replanner, "_extended_warm_start", held)
    assert run() > 1.0


@pytest.mark.parametrize("name", ["cartpole", "swimmer3"])  # joint terms; a position term
def test_the_held_cost_scores_the_states_from_its_step_on_as_terminal_ones(name):
    task = tasks.load(name)
    cost, T = task.cost, 30
    u = np.random.default_rng(0).uniform(0.5 * task.control_low, 0.5 * task.control_high, (T, task.nu))
    with task.system(1) as system:
        out = system.rollout(task.x0[None], u[None])
    x, sens = out.x[0], out.sensordata[0]
    h = 20
    held, plain = cost.held_from(h).stage_costs(x, u, sens), cost.stage_costs(x, u, sens)
    np.testing.assert_allclose(held[:h], plain[:h], rtol=1e-14)  # (summed in another order)
    control = np.einsum("ti,ij,tj->t", u, cost.R, u)

    def as_terminal(t):  # a one-step trajectory ending at x_t: its last entries are x_t's terminal terms
        return np.stack([x[t], x[t]]), u[t:t + 1], np.stack([sens[t], sens[t]])

    lx, lxx, lu, luu = cost.held_from(h).derivatives(x, u, sens)
    plx, plxx, plu, pluu = cost.derivatives(x, u, sens)
    for t in range(h, T):
        xt, ut, st = as_terminal(t)
        assert held[t] == pytest.approx(cost.stage_costs(xt, ut, st)[-1] + control[t], rel=1e-12)
        tlx, tlxx, _, _ = cost.derivatives(xt, ut, st)
        np.testing.assert_allclose(lx[t], tlx[-1], rtol=1e-12)
        np.testing.assert_allclose(lxx[t], tlxx[-1], rtol=1e-12)
    np.testing.assert_array_equal(lx[:h], plx[:h])
    np.testing.assert_array_equal(lxx[:h], plxx[:h])
    np.testing.assert_array_equal(lu, plu)
    np.testing.assert_array_equal(luu, pluu)


def test_past_a_plans_end_the_control_is_its_holding_law_once_made(trained):
    # (a windowed run whose re-solve failed: the plan ran out and no new one replaced it)
    task, policy = trained["pendulum"]
    T = task.horizon
    with task.system(1) as system:
        rp = Replanner(task, policy, ReplanOptions(window=10, steps=2 * T), system=system)
        plan = rp.initial_plan
        x = policy.x_nominal[-1] + np.array([0.05, -0.1])
        assert np.array_equal(rp.control(plan, T + 3, x), np.clip(policy.u_nominal[-1], task.control_low,
                                                                  task.control_high))
        u_ff, K, x_ref = serve(system, rp.law_steps(plan, T - 2, 5))  # makes the plan's holding law
        assert plan.hold is not None and np.array_equal(x_ref[2:], np.repeat(policy.x_nominal[-1][None], 3, 0))
        u_hold, K_hold = plan.hold
        assert np.array_equal(u_ff[:2], policy.u_nominal[-2:]) and np.array_equal(K[2:], np.repeat(K_hold[None], 3, 0))
        want = np.clip(u_hold + K_hold @ system.diff(x, policy.x_nominal[-1]), task.control_low, task.control_high)
        np.testing.assert_allclose(rp.control(plan, T + 3, x), want, rtol=1e-12)
        # the law holds the swung-up pendulum: its closed loop has every eigenvalue inside the unit circle
        assert np.max(np.abs(np.linalg.eigvals(policy.A[-1] + policy.B[-1] @ K_hold))) < 1.0


def test_episodes_past_the_horizon_need_a_window_and_noise_of_their_length(trained):
    task, policy = trained["pendulum"]
    with task.system(1) as system:
        with pytest.raises(ValueError, match="past the task's horizon of 30 steps.*--replan-window"):
            Replanner(task, policy, ReplanOptions(steps=90), system=system)
        rp = Replanner(task, policy, ReplanOptions(window=10, steps=40), system=system)
        with pytest.raises(ValueError, match="the noise covers 30 control steps, the replanner's episodes 40"):
            run_episodes(rp, np.zeros((1, 30, task.nu)))
        with pytest.raises(ValueError, match="step 40 is outside the episode's 40 control steps"):
            rp.act(40, policy.x_nominal[-1])
    with pytest.raises(ValueError, match="--steps must be a whole number >= 1"):
        ReplanOptions(steps=0).check()


def test_render_past_the_horizon_with_a_window_and_its_one_line_errors(run_dir, tmp_path):
    r = d2c("render", str(run_dir), "--out", str(tmp_path / "held.gif"), "--noise", "0.1", "--replan", "threshold",
            "--replan-window", "10", "--steps", "60", "--width", "64", "--height", "48")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("151 frames") and (tmp_path / "held.gif").stat().st_size > 0  # 60 x 5 steps / 2 + 1
    for args, needle in [(["--steps", "60"], "--steps needs --replan MODE"),
                         (["--replan-window", "10"], "--replan-window needs --replan MODE"),
                         (["--replan", "always", "--steps", "60"], "needs a receding window"),
                         (["--replan", "always", "--replan-window", "0"], "--replan-window must be")]:
        r = d2c("render", str(run_dir), "--out", str(tmp_path / "bad.gif"), *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr
        assert not (tmp_path / "bad.gif").exists()


def test_evaluate_with_a_window_records_it_and_replans_over_it(run_dir):
    r = d2c("evaluate", str(run_dir), "--noise", "0.3", "--runs", "3", "--replan", "always", "--replan-window", "8")
    assert r.returncode == 0, r.stderr
    res = json.loads((run_dir / "evaluation.json").read_text())
    assert res["replanning_options"]["window"] == 8 and res["replanning_options"]["steps"] is None
    assert res["levels"][0]["replanning"]["replans_per_run"] == task_horizon_minus_one(res)


def test_evaluate_with_the_auto_window_records_each_levels_choice(run_dir):
    r = d2c("evaluate", str(run_dir), "--noise", "0,0.3", "--runs", "2", "--replan", "threshold", "--replan-window", "auto")
    assert r.returncode == 0, r.stderr
    res = json.loads((run_dir / "evaluation.json").read_text())
    assert res["replanning_options"]["window"] == "auto"
    windows = [e["replanning"]["window"] for e in res["levels"]]
    assert windows[0] is None and windows[1] in (None, 15)  # no noise: the rest of the horizon


def task_horizon_minus_one(res):
    return 29.0  # mode always replans at every step but the first of the pendulum's 30


def test_without_replans_the_episodes_are_the_lqr_closed_loop(trained):
    # A threshold never reached: the replanner is the policy's LQR, stepped as one continuous
    # simulation per run like the compiled evaluation (cart-pole's nominal touches its rail limit,
    # where a restart from a saved state would drop the constraint solver's warmstart).
    task, policy = trained["cartpole"]
    noise = 0.2 * 12.0 * np.random.default_rng(5).standard_normal((4, task.horizon, 1))
    with task.system(2) as system:
        ep = run_episodes(Replanner(task, policy, ReplanOptions(mode="threshold", threshold=1e12), system=system),
                          noise)
        out, U = system.closed_loop(system.full_state(task.x0), policy.u_nominal[None] + noise, policy.K,
                                    policy.x_nominal[:task.horizon], task.control_low, task.control_high)
    assert ep.replans.sum() == 0
    np.testing.assert_allclose(ep.x, out.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ep.sensordata, out.sensordata[:, -1], rtol=0, atol=1e-9)


def _evaluations_one_lane_and_lanes(task, policy, levels, runs, monkeypatch):
    import d2c.evaluate as ev

    opts = ReplanOptions(mode="threshold", threshold=0.3, iterations=2)
    with task.system(2) as system:
        # the LQR loop first: it runs the compiled closed loop, which starts numba's threading layer
        lanes = evaluate(system, policy, task.cost, task.x0, levels, runs, seed=5, replan=(task, opts))
        if ev.replanning_lanes(system, len(levels)) < 2:
            pytest.skip("numba's threading layer here cannot run two lanes")
        with monkeypatch.context() as m:
            m.setattr(ev, "replanning_lanes", lambda system, levels: 1)
            one = evaluate(system, policy, task.cost, task.x0, levels, runs, seed=5, replan=(task, opts))
    for r in (lanes, one):
        r.pop("replanning_seconds_per_step")
    return one, lanes


def test_levels_replanned_in_two_lanes_give_the_one_lane_result_bit_for_bit(trained, monkeypatch):
    task, policy = trained["cartpole"]
    one, lanes = _evaluations_one_lane_and_lanes(task, policy, np.array([0.2, 0.6, 1.0]), 6, monkeypatch)
    assert lanes == one
    assert all(e["replanning"]["replans_per_run"] > 0 for e in one["levels"])


def test_lanes_with_a_position_term_in_the_cost_give_the_one_lane_result(pendulum_dir, monkeypatch):
    # a cost with a position term uses batched Jacobians (MjData inside), which each lane has its own copy of;
    # this checks the lanes' result with such a cost (the race a shared one risks is too rare to provoke)
    from d2c import taskfile

    task = taskfile.load(pendulum_dir / "task.toml")
    assert task.cost.positions
    policy = train(task, TrainConfig(task="task.toml", threads=2)).policy
    one, lanes = _evaluations_one_lane_and_lanes(task, policy, np.array([0.3, 0.6, 0.9, 1.2]), 8, monkeypatch)
    assert lanes == one
    assert sum(e["replanning"]["replans_per_run"] for e in one["levels"]) > 0


def test_a_set_stop_event_ends_the_episodes_at_the_next_step(trained):
    import threading

    from d2c.replan import Stopped

    task, policy = trained["pendulum"]
    stop = threading.Event()
    stop.set()
    with task.system(1) as system, pytest.raises(Stopped, match="control step 0"):
        run_episodes(Replanner(task, policy, ReplanOptions(), system=system), np.zeros((2, task.horizon, task.nu)),
                     stop=stop)


def test_an_error_in_one_lane_ends_the_evaluation_and_stops_the_other(trained, monkeypatch):
    import time

    import d2c.replan as rp

    task, policy = trained["cartpole"]
    u_max = float(np.max(np.abs(policy.u_nominal)))  # evaluate's noise scale
    ended_after, failed = [], []
    real = rp.run_episodes

    def flaky(replanner, noise, x0=None, stop=None, on_step=None):
        if replanner.options.noise_std > 0.8 * u_max:  # the 100 % level fails at once
            failed.append(time.perf_counter())
            raise RuntimeError("lane failure")
        while failed == [] and not stop.is_set():  # the other lane: still running when the error comes
            time.sleep(0.01)
        try:
            return real(replanner, noise, x0, stop, on_step)
        finally:
            ended_after.append(time.perf_counter() - failed[0])

    monkeypatch.setattr(rp, "run_episodes", flaky)
    with task.system(2) as system:
        evaluate(system, policy, task.cost, task.x0, np.array([0.0]), 2, seed=0, loops=("closed_loop",))  # the kernel
        if replanning_lanes(system, 2) < 2:
            pytest.skip("numba's threading layer here cannot run two lanes")
        with pytest.raises(RuntimeError, match="lane failure"):
            evaluate(system, policy, task.cost, task.x0, np.array([0.5, 1.0]), 200, seed=0,
                     replan=(task, ReplanOptions(mode="always")), loops=())
    # the 0.5 level of 200 runs in mode always takes many seconds: it was stopped, not finished
    assert len(ended_after) == 1 and ended_after[0] < 5.0, ended_after


def test_ctrl_c_during_replanning_lanes_exits_at_once_with_one_line_and_no_file(run_dir):
    import os
    import signal
    import time

    target = run_dir / "evaluation.json"
    target.unlink(missing_ok=True)
    proc = d2c_foreground("evaluate", str(run_dir), "--runs", "300", "--noise", "0:1:0.05", "--replan", "always")
    time.sleep(10)  # well into the replanning (21 levels x 300 runs: minutes)
    assert proc.poll() is None
    sent = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and time.time() - sent < 20, err
    assert err.strip().splitlines()[-1] == "d2c: error: interrupted" and "Traceback" not in err
    assert not target.exists()


def _episode_costs(task, system, ep) -> np.ndarray:
    return task.cost.total(ep.x, ep.u, system.sensors(ep.x))


def test_judged_loss_is_the_share_of_the_judged_cost_the_left_out_kinds_add():
    inf = float("inf")
    J = [(["re-solve", "extra", "current"], [2.0, 1.0, 3.0]), (["re-solve", "extra", "current"], [4.0, 5.0, 4.5]),
         (["re-solve", "extra", "current"], [inf, inf, inf])]  # a judgement with nothing finite says nothing
    assert judged_loss(J, {"extra"}) == (2.0 - 1.0) / (1.0 + 4.0)
    assert judged_loss(J, {"re-solve"}) == (4.5 - 4.0) / 5.0
    assert judged_loss(J, set()) == 0.0 and judged_loss([], {"extra"}) == 0.0
    assert judged_loss([(["re-solve", "current"], [1.0, inf])], {"re-solve"}) == inf


def test_leave_out_drops_the_kinds_whose_absence_costs_within_the_tolerance_one_at_a_time():
    J = [(["re-solve", "extra", "second", "current"], [10.0, 9.9, 12.0, 11.0]),
         (["re-solve", "extra", "second", "current"], [5.0, 5.2, 4.0, 6.0])]
    # without "second": 9.9 + 5.0 against the best 9.9 + 4.0, a loss of 1.0 in 13.9 (7.2 %); without "extra": 0.1
    # (0.7 %); without both 10 + 5, 1.1 (7.9 %)
    assert leave_out(J, ("second", "extra"), 0.05) == {"extra"}
    assert leave_out(J, ("second", "extra"), 0.075) == {"second"}  # then both: 7.9 % > 7.5 %
    assert leave_out(J, ("extra", "second"), 0.075) == {"extra"}  # the order decides between the two
    assert leave_out(J, ("second", "extra"), 0.1) == {"second", "extra"}
    assert leave_out(J, ("second",), 0.0) == set()
    # substitutes: each alone is free, both together are not; the first tried leaves, the second stays
    S = [(["re-solve", "extra", "second", "current"], [10.0, 8.0, 8.0, 10.0])]
    assert leave_out(S, ("second", "extra"), 0.01) == {"second"}
    # a judgement whose cheapest is infinite says nothing; one where only the left-out kind is finite keeps it
    inf = float("inf")
    assert leave_out([(["re-solve", "extra", "current"], [inf, inf, inf])] + J, ("extra",), 0.05) == {"extra"}
    assert leave_out([(["re-solve", "extra", "current"], [inf, 3.0, inf])], ("extra",), 0.5) == set()
    assert leave_out([], ("extra",), 0.5) == set()
    assert leave_out(J, ("extra",), 0.05, minimum=3) == set()  # too few judgements to leave anything out
    assert leave_out(J, ("extra",), 0.05, minimum=2) == {"extra"}


def test_auto_candidates_are_the_options_the_pilots_judgements_choose_and_run_as_those(trained):
    """--replan-candidates auto: the pilot's own episodes (8, the replanner's draws) record every judgement, and
    the replanner runs the options without the kinds leave_out drops, bit for bit as if they had been given.
    The pendulum at 50 % needs neither extra plan (the judged cost they save is tenths of a %), the cart-pole
    keeps the second re-solve (it saves 15-25 % there); without noise there is nothing to judge."""
    from d2c.replan import CANDIDATE_TOLERANCE, PILOT_JUDGEMENTS, PILOT_RUNS, _PILOT_SEED

    chosen = {}
    for name in ("pendulum", "cartpole"):
        task, policy = trained[name]
        std = 0.5 * float(np.max(np.abs(policy.u_nominal)))
        with task.system(1) as system:
            rp = Replanner(task, policy, ReplanOptions(mode="always", noise_std=std, candidates="auto"), system=system)
            full = dataclasses.replace(ReplanOptions(mode="always", noise_std=std), gains=rp.gains)
            # the pilot by hand: its own seed and draws, all the candidates
            pilot = Replanner(task, policy, full, system=system, seed=_PILOT_SEED)
            pilot._judgements = []
            w = np.random.default_rng([0, 4]).standard_normal((PILOT_RUNS, task.horizon, task.nu)) * std
            run_episodes(pilot, w)
            assert pilot._judgements == rp.pilot_judgements() and len(pilot._judgements) >= PILOT_JUDGEMENTS
            dropped = leave_out(pilot._judgements, ("second", "extra"), CANDIDATE_TOLERANCE, PILOT_JUDGEMENTS)
            assert set(pilot.candidates) - set(rp.candidates) == dropped
            given = Replanner(task, policy, dataclasses.replace(
                full, extra_iterations=0 if "extra" in dropped else 3,
                second_settle=None if "second" in dropped else 3), system=system)
            noise = np.random.default_rng(7).standard_normal((3, task.horizon, task.nu)) * std
            a, b = run_episodes(rp, noise), run_episodes(given, noise)
            np.testing.assert_array_equal(a.x, b.x)
            assert a.candidates == rp.candidates == given.candidates
            chosen[name] = rp.candidates
            quiet = Replanner(task, policy, ReplanOptions(candidates="auto"), system=system)
            assert quiet.candidates == ("re-solve",)
            if name == "cartpole":  # nothing to judge: the candidates' choice leaves an auto window's to it
                unjudged = dict(noise_std=0.1 * std / 0.5, select_samples=0, window="auto")
                alone = Replanner(task, policy, ReplanOptions(**unjudged), system=system)
                both = Replanner(task, policy, ReplanOptions(candidates="auto", **unjudged), system=system)
                assert both.window == alone.window == task.horizon // 2 and both.candidates == ("re-solve",)
    assert chosen["pendulum"] == ("re-solve",)
    assert "second" in chosen["cartpole"]


def test_evaluate_with_auto_candidates_records_each_levels_choice(run_dir):
    r = d2c("evaluate", str(run_dir), "--noise", "0,0.5", "--runs", "2", "--replan", "always",
            "--replan-candidates", "auto")
    assert r.returncode == 0, r.stderr
    res = json.loads((run_dir / "evaluation.json").read_text())
    assert res["replanning_options"]["candidates"] == "auto"
    assert [e["replanning"]["candidates"] for e in res["levels"]] == [["re-solve"], ["re-solve"]]


def test_the_auto_window_is_the_replanner_whose_simulated_episodes_cost_less(trained):
    """--replan-window auto at 10 % noise on the cart-pole: the receding window of half the horizon, re-solved every
    step, whose own simulated episodes (the replanner's draws, not the evaluation's) cost less than the rest of the
    horizon's; without noise the rest of the horizon, and the trained nominal bit for bit."""
    from d2c.replan import WINDOW_SAMPLES, clear_difference

    task, policy = trained["cartpole"]
    std = 0.1 * float(np.max(np.abs(policy.u_nominal)))
    with task.system(1) as system:
        rp = Replanner(task, policy, ReplanOptions(window="auto", noise_std=std), system=system)
        assert rp.window == task.horizon // 2 and rp.options.mode == "always"
        w = np.random.default_rng([0, 3]).standard_normal((2 * WINDOW_SAMPLES, task.horizon, task.nu)) * std
        J = [_episode_costs(task, system, run_episodes(Replanner(task, policy, ReplanOptions(
            window=window, mode=mode, noise_std=std, gains=rp.gains), system=system), w))
            for window, mode in ((None, "threshold"), (task.horizon // 2, "always"))]
        first = clear_difference(J[1][:WINDOW_SAMPLES] - J[0][:WINDOW_SAMPLES], 2.0)
        n = WINDOW_SAMPLES if first else 2 * WINDOW_SAMPLES
        assert J[1][:n].mean() < J[0][:n].mean()
        quiet = Replanner(task, policy, ReplanOptions(window="auto"), system=system)
        assert quiet.window is None and quiet.options.mode == "threshold"
        ep = run_episodes(quiet, np.zeros((2, task.horizon, task.nu)))
    np.testing.assert_array_equal(ep.x[0], policy.x_nominal)
    assert ep.replans.sum() == 0

