"""Multi-start on the real simulator: racing, basins, stages, failed starts, determinism, resume.

A race advances every start's optimiser in lockstep and batches their
rollouts, so each start's trajectory must be exactly what a single solve from
it gives; racing only decides who goes on.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import file_checkpoints

from d2c import optimize, tasks
from d2c.checkpoint import FORMAT, encode
from d2c.fileio import write_npz
from d2c.optimize import Problem, ilqr
from d2c.optimize import multistart as ms
from d2c.starts import BEHIND_AFTER, BEHIND_FACTOR, default_starts
from d2c.task import build_task
from d2c.mjwarnings import MujocoWarnings
from d2c.train import TrainConfig, train


def _same_policy(a, b) -> bool:
    pa, pb = a.policy.arrays(), b.policy.arrays()
    return pa.keys() == pb.keys() and all(np.array_equal(pa[k], pb[k]) for k in pa)


@pytest.fixture(scope="module")
def pendulum():
    task = tasks.load("pendulum")
    with task.system(1) as system:
        yield task, Problem.from_task(task, system)


# ------------------------------------------------------------------ racing
def test_survivors_keep_the_lowest_costs_ties_to_the_lower_index():
    assert ms.survivors({0: 5.0, 1: 1.0, 2: 3.0, 3: 1.0}, 0.5) == [1, 3]
    assert ms.survivors({0: 1.0, 1: 2.0, 2: 3.0}, 0.5) == [0, 1]  # ceil(1.5)
    assert ms.survivors({4: 2.0, 7: 1.0}, 0.0) == [7]  # never nobody
    assert ms.survivors({2: 1.0, 0: 1.0, 1: 1.0}, 0.34) == [0, 1]
    assert ms.survivors({0: 3.0, 1: 2.0, 2: 1.0}, 1.0) == [0, 1, 2]


def test_race_keeps_the_eventual_winner_when_costs_are_well_separated(pendulum):
    """One start near the optimum among poor ones: rung 1 halves them each round; the winner's
    trajectory is exactly a single solve from its start (racing decides who goes on, nothing else)."""
    task, prob = pendulum
    opts = ilqr.ILQROptions()
    best = optimize.solve(ilqr, prob, np.zeros((task.horizon, 1)), opts, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    u0s = [np.clip(8.0 * rng.standard_normal((task.horizon, 1)), -10, 10) for _ in range(3)]
    u0s.insert(2, best.u + 0.01)  # start 2: within 0.1 % of the range of the optimum
    rngs = [np.random.default_rng(10 + i) for i in range(4)]
    race = ms.solve(ilqr, [ms.Stage([prob] * 4)], u0s, opts, rngs, ms.RaceOptions(rung=1, keep=0.5))
    assert race.best == 2 and race.alive == [2]
    assert sorted(race.eliminated_at.values()) == [1, 1, 2]
    alone = optimize.solve(ilqr, prob, u0s[2], opts, np.random.default_rng(12))
    winner = race.starts[2]
    assert np.array_equal(winner.u, alone.u) and winner.history == alone.history
    assert winner.cost <= best.cost * (1 + 1e-3)
    # a dropped start left with a cost above the winner's at that round (its last, if it had converged)
    assert all(race.starts[i].cost > winner.history[min(r, len(winner.history) - 1)]
               for i, r in race.eliminated_at.items())


def test_starts_that_meet_merge_into_the_better_one(pendulum):
    """Controls within ``merge`` of the half-range at every step on the same problem: one basin."""
    import dataclasses

    task, prob = pendulum
    u = np.clip(3.0 * np.random.default_rng(3).standard_normal((task.horizon, 1)), -10, 10)
    twin = dataclasses.replace(prob)  # equal, but another problem object
    u0s = [u, u + 0.05, u + 0.05, np.clip(-u, -10, 10)]  # 0.5 % of the half-range apart
    rngs = [np.random.default_rng(i) for i in range(4)]
    stage = ms.Stage([prob, prob, twin, prob])
    race = ms.init(ilqr, [stage], u0s, ilqr.ILQROptions(), rngs)
    nxt = ms.step(ilqr, [stage], race, ilqr.ILQROptions(), ms.RaceOptions(rung=100, merge=0.01))
    gone = [i for i in (0, 1) if i not in nxt.alive]
    assert len(gone) == 1 and nxt.eliminated_at == {gone[0]: 1}  # the worse of 0 and 1
    assert 2 in nxt.alive and 3 in nxt.alive  # another problem object; far away
    keep = 1 - gone[0]
    assert nxt.starts[keep].cost <= nxt.starts[gone[0]].cost
    off = ms.step(ilqr, [stage], race, ilqr.ILQROptions(), ms.RaceOptions(rung=100, merge=0.0))
    assert off.alive == [0, 1, 2, 3]


def test_mirrored_needs_reflected_controls_close_costs_and_controls_away_from_the_middle():
    """Pure logic of the mirror rule (stand-in states: only u and cost are read)."""
    State = dataclasses.make_dataclass("State", ["u", "cost"])
    prob = type("P", (), {"control_low": np.array([0.0, -1.0]), "control_high": np.array([2.0, 1.0]),
                          "half_range": np.array([1.0, 1.0])})()
    u = np.array([[1.8, 0.9], [0.3, -0.6], [1.0, 0.0]])  # middle (1, 0)
    reflected = 2 * np.array([1.0, 0.0]) - u
    assert ms.mirrored(State(u, 10.0), State(reflected + 0.04, 10.4), prob, 0.05)
    assert not ms.mirrored(State(u, 10.0), State(reflected + 0.06, 10.0), prob, 0.05)  # one step 6 % off
    assert not ms.mirrored(State(u, 10.0), State(reflected, 10.6), prob, 0.05)  # 6 % dearer
    assert not ms.mirrored(State(u, 0.0), State(reflected, 0.0), prob, 0.05)  # no cost scale
    near = np.array([[1.02, 0.01], [0.99, -0.02], [1.0, 0.0]])  # barely off the middle: mirrors itself
    assert not ms.mirrored(State(near, 10.0), State(2 * np.array([1.0, 0.0]) - near, 10.0), prob, 0.05)
    assert not ms.mirrored(State(u, 10.0), State(u, 10.0), prob, 0.05)  # the same swing is no mirror


def test_mirrored_starts_on_the_real_pendulum_merge_into_the_better_one(pendulum):
    """The suite's pendulum is symmetric about hanging: a start and its reflection take mirrored steps at
    nearly equal costs (each start's identification draws its own perturbations), on the task's problem
    and on the two mirrored goal copies of the unwrapped stage alike; the worse one leaves at once."""
    from d2c.starts import unwrapped_problems

    task, prob = pendulum
    u = np.clip(3.0 * np.random.default_rng(3).standard_normal((task.horizon, 1)), -10, 10)
    rngs = [np.random.default_rng(i) for i in range(3)]
    up, down = unwrapped_problems(task, prob, 2)
    assert up is not down
    for stage in (ms.Stage([prob, prob, prob]), ms.Stage([up, down, up])):
        race = ms.init(ilqr, [stage], [u, -u, np.clip(u + 4.0, -10, 10)], ilqr.ILQROptions(), rngs)
        nxt = ms.step(ilqr, [stage], race, ilqr.ILQROptions(), ms.RaceOptions(rung=100, mirror=0.05))
        a, b = nxt.starts[0], nxt.starts[1]
        assert np.max(np.abs(a.u + b.u)) <= 0.05 * prob.half_range[0] and abs(a.cost / b.cost - 1) <= 0.05
        gone = 0 if (a.cost, 0) > (b.cost, 1) else 1
        assert nxt.alive == sorted({0, 1, 2} - {gone}) and nxt.eliminated_at == {gone: 1}
        off = ms.step(ilqr, [stage], race, ilqr.ILQROptions(), ms.RaceOptions(rung=100, mirror=0.0))
        assert off.alive == [0, 1, 2]


def test_a_race_of_one_is_the_single_solve_bit_for_bit(pendulum):
    task, prob = pendulum
    u0 = np.clip(3.0 * np.random.default_rng(4).standard_normal((task.horizon, 1)), -10, 10)
    alone = optimize.solve(ilqr, prob, u0, ilqr.ILQROptions(), np.random.default_rng(5))
    race = ms.solve(ilqr, [ms.Stage([prob])], [u0], ilqr.ILQROptions(), [np.random.default_rng(5)])
    got = optimize.result(race.starts[0])
    assert np.array_equal(got.u, alone.u) and np.array_equal(got.A, alone.A) and got.history == alone.history
    assert got.rollouts == alone.rollouts and got.physics_steps == alone.physics_steps


# ---------------------------------------------- stages that stop waiting
class _Scripted:
    """A pure stand-in for an optimiser module (the race's control flow only, no simulator): start i's cost
    after k iterations of stage s is script[s][i][k]; it has converged at the script's last entry."""

    def __init__(self, script: list[list[list[float]]]):
        self.script = script

    @dataclasses.dataclass
    class State:
        start: int
        stage: int
        history: list
        cost: float = 0.0
        done: bool = False
        converged: bool = False
        x: None = None
        u: None = None
        sensordata: None = None

        @property
        def iteration(self) -> int:  # counts on over the stages, as an optimiser's does
            return 1000 * self.stage + len(self.history) - 1

    def _at(self, start: int, stage: int, k: int) -> "_Scripted.State":
        costs = self.script[stage][start]
        last = k >= len(costs) - 1
        return self.State(start, stage, costs[:k + 1], cost=costs[min(k, len(costs) - 1)], done=last, converged=last)

    def init_steps(self, problem, u0, options, rng):
        return self._at(int(u0), 0, 0)
        yield  # a generator that asks for no rollouts

    def step_steps(self, problem, state, options):
        return self._at(state.start, state.stage, len(state.history))
        yield

    def rebase(self, problem, state, options):
        return self._at(state.start, state.stage + 1, 0)

    def info(self, problem, state):
        return {}


class _Problem:
    system = None  # no rollouts are asked for

    class cost:  # noqa: N801 (what init reads: the last stage's cost of the initial controls)
        @staticmethod
        def total(x, u, sensordata):
            return 0.0


def _start(cost: float, iterations: int, converged: bool = False) -> "_Scripted.State":
    """What the rule reads of an optimiser state: its cost, iterations in the stage and convergence."""
    return _Scripted.State(0, 0, [0.0] * (iterations + 1), cost=cost, done=converged, converged=converged)


def test_a_stage_need_not_wait_for_a_start_far_behind_a_converged_one_after_its_grace_iterations():
    starts = [_start(10.0, 2, converged=True), _start(31.0, 20), _start(29.0, 20), _start(99.0, 19), _start(50.0, 25)]
    assert ms.behind(starts, [0, 1, 2, 3, 4], 20, 3.0) == [1, 4]  # 3 is still in its grace iterations
    assert ms.behind(starts, [1, 2, 3, 4], 20, 3.0) == []  # no converged start: nobody to be behind
    assert ms.behind(starts, [0, 1, 2, 3, 4], None, 3.0) == []  # the rule off
    starts[2] = _start(5.0, 30, converged=True)  # the best converged start sets the bar (15)
    assert ms.behind(starts, [0, 1, 2, 3, 4], 20, 3.0) == [1, 4]
    assert ms.behind(starts, [0, 1, 2, 3, 4], 20, 10.0) == []
    assert ms.behind([_start(0.0, 1, converged=True), _start(1.0, 30)], [0, 1], 20, 3.0) == []  # no ratio to 0


def test_a_stage_moves_on_without_the_starts_far_behind_and_one_of_them_can_still_win():
    """Start 0 converges at once on stage 0; start 1 is 10x behind it and still descending at iteration 20.
    The stage moves on then (not at start 1's convergence, 60 iterations in), and start 1, carried over
    rather than dropped, wins on stage 1's cost (as on the acrobot, docs/multistart.md)."""
    slow = [1000.0 - k for k in range(61)]  # converges at iteration 60
    script = [[[10.0, 5.0], slow], [[5.0, 4.0], [900.0, 2.0, 1.0]]]
    opts = ilqr.ILQROptions()
    problems = [_Problem(), _Problem()]
    for after, switch in ((20, 20), (None, 60)):
        stages = [ms.Stage(problems, eliminate=False, behind_after=after, behind_factor=3.0),
                  ms.Stage([_Problem()] * 2, eliminate=False)]
        race = ms.solve(_Scripted(script), stages, [0, 1], opts, [None, None], ms.RaceOptions(rung=100))
        assert race.alive == [0, 1] and race.eliminated_at == {}
        assert len(race.stage_history[1][0]) - 1 == switch  # start 1's iterations on stage 0
        assert race.best == 1 and race.starts[1].cost == 1.0


# ------------------------------------------------------------------ basins
def test_multistart_finds_the_better_basin_where_one_start_does_not():
    """Cart-pole from zero controls ends a turn too far (5462); the default race (five starts,
    the unwrapped first stage, start 0 grown on its unwrapped goal) finds the 3093 basin, and its
    policy replays to the goal."""
    task = tasks.load("cartpole")
    single = train(task, TrainConfig(task="cartpole", starts=1))
    assert single.summary["race"] is None and single.summary["starts"] == 1
    assert single.summary["final_cost"] > 5000
    assert default_starts(task, "ilqr") == 5
    multi = train(task, TrainConfig(task="cartpole"))
    s = multi.summary
    assert s["starts"] == 5 and s["warm_start"] == "unwrap"
    assert s["final_cost"] < 3500 and s["terminal_error"] < 0.01
    race = s["race"]
    rows = race["per_start"]
    assert [r["draw"] for r in rows] == ["task, grown", "noise 0.1", "noise 0.1", "noise 0.1", "noise 0.1"]
    assert {tuple(r["goal"].values()) for r in rows} == {(0.0,), (2 * np.pi,)}
    assert sum(r["winner"] for r in rows) == 1 and rows[race["winner"]]["final_cost"] == s["final_cost"]
    assert all(r["final_cost"] >= s["final_cost"] for r in rows)
    # the grown start wins; the others, still far behind it after BEHIND_AFTER iterations of the unwrapped
    # stage, do not hold that stage up to its cap (nor for their ~150-iteration descents uncapped)
    warm = race["warm_start"]
    assert race["winner"] == 0 and warm["kind"] == "unwrap" and warm["iterations"] > 0 and len(warm["horizons"]) >= 3
    unwrapped_stage, = race["winner_stage_history"]
    assert len(unwrapped_stage) - 1 <= 10
    # the stage ended when the others had spent BEHIND_AFTER iterations there far behind the grown start;
    # they went on to the task's cost from there, and its racing dropped them
    assert all(len(r["stage_final_costs"]) == 1 for r in rows)
    assert all(r["stage_final_costs"][0] > BEHIND_FACTOR * unwrapped_stage[-1] for r in rows[1:])
    assert race["rounds"] < BEHIND_AFTER + 15 and all(r["eliminated_at_round"] > BEHIND_AFTER for r in rows[1:])
    # the initial cost is the task's own controls' (zeros) on the task's cost, before the prefixes changed them
    assert s["initial_cost"] == pytest.approx(single.summary["initial_cost"])
    # totals over every start and the prefixes, not the winner's alone
    assert s["rollouts"] == race["rollouts"] == sum(r["rollouts"] for r in rows) + warm["rollouts"]
    assert race["physics_steps"] == sum(r["physics_steps"] for r in rows) + warm["physics_steps"]
    assert s["physics_steps"] >= race["physics_steps"] > 4 * single.summary["physics_steps"]
    # the others' unwrapped descents (~150 iterations each, 370-480k physics steps in all; 250k at the cap of 80)
    assert race["physics_steps"] < 120_000
    x, u = multi.policy.x_nominal, multi.policy.u_nominal
    assert task.cost.total(x, u, multi.open_loop.sensordata) == pytest.approx(s["final_cost"])


def test_a_start_0_that_cannot_be_grown_races_as_drawn(monkeypatch: pytest.MonkeyPatch):
    """Growing start 0 is part of the unwrapped race, not a precondition: where its prefixes diverge (injected
    here) it races with its own controls, the record says why, and the race finds the pendulum's basin."""
    from d2c.optimize import continuation
    from d2c.system import SimulationDiverged

    def diverges(*args, **kwargs):
        raise SimulationDiverged("the perturbed rollouts around the initial controls diverge")

    monkeypatch.setattr(continuation, "grow", diverges)
    task = tasks.load("pendulum")
    s = train(task, TrainConfig(task="pendulum", starts=3, warm_start="unwrap", threads=1)).summary
    warm = s["race"]["warm_start"]
    assert s["race"]["per_start"][0]["draw"] == "task" and "diverge" in warm["grow_failed"]
    assert "horizons" not in warm and s["initial_cost"] == s["race"]["per_start"][s["race"]["winner"]]["initial_cost"]
    assert s["final_cost"] < 0.7


# ------------------------------------------------------------ failed starts
SLIDER = """<mujoco><option timestep="0.01"/>
  <worldbody><body><joint name="x" type="slide" axis="1 0 0"/><geom type="sphere" size="0.1" mass="1"/></body></worldbody>
  <actuator><motor joint="x" gear="1e12" ctrlrange="-1 1"/></actuator></mujoco>"""


def test_a_start_that_diverges_is_set_aside_and_the_race_goes_on():
    config = {"horizon": 5, "control_dt": 0.01, "cost": {"control": 1.0, "term": [
        {"kind": "joint", "name": "x", "target": 0.0, "terminal": 1.0}]}}
    task = build_task(mujoco.MjSpec.from_string(SLIDER), config, name="slider")
    with task.system(1) as system, MujocoWarnings() as warnings:
        prob = Problem.from_task(task, system)
        u0s = [np.zeros((5, 1)), np.ones((5, 1))]
        race = ms.solve(ilqr, [ms.Stage([prob] * 2)], u0s, ilqr.ILQROptions(), [np.random.default_rng(i) for i in range(2)])
        assert race.failed.keys() == {1} and "diverge" in race.failed[1]
        assert race.starts[1] is None and race.best == 0
        back = ms.RaceState.from_dict(race.to_dict(), ilqr.State)
        assert back.failed == race.failed and back.starts[1] is None
        with pytest.raises(ValueError, match="diverge"):
            ms.solve(ilqr, [ms.Stage([prob])], [np.ones((5, 1))], ilqr.ILQROptions(), [np.random.default_rng(0)])
    assert warnings.count >= 1  # MuJoCo's own instability warning: the divergence was real


# ------------------------------------------------------- determinism, resume
def test_same_seed_same_race_on_any_thread_count():
    task = tasks.load("pendulum")
    a = train(task, TrainConfig(task="pendulum", starts=3, warm_start="none", seed=7, threads=1))
    b = train(task, TrainConfig(task="pendulum", starts=3, warm_start="none", seed=7, threads=2))
    assert _same_policy(a, b)
    assert json.dumps(a.summary["race"], sort_keys=True) == json.dumps(b.summary["race"], sort_keys=True)
    c = train(task, TrainConfig(task="pendulum", starts=3, warm_start="none", seed=8, threads=1))
    assert c.summary["race"]["per_start"][1]["initial_cost"] != a.summary["race"]["per_start"][1]["initial_cost"]


@pytest.mark.parametrize("warm,starts", [("unwrap", 3), ("none", 4)])
def test_resume_a_race_from_any_round_is_bit_for_bit(tmp_path: Path, warm: str, starts: int):
    """Checkpoints through the file format resume to the uninterrupted policy and race record:
    in the unwrapped stage and at its end (unwrap), before and after eliminations (none)."""
    task = tasks.load("pendulum")
    config = TrainConfig(task="pendulum", starts=starts, warm_start=warm, seed=2, threads=1)
    states, keep = file_checkpoints(tmp_path)

    ref = train(task, config, checkpoint=keep)
    assert ref.summary["warm_start"] == warm
    if warm == "unwrap":
        switch = [int(s["race_stage"]) for s in states].index(1)
        picks = [0, switch // 2, switch - 1, switch]
    else:
        alive = [len(s["race_alive"]) for s in states]
        assert alive[0] == 4 and alive[-1] == 1
        picks = [0, alive.index(2) - 1, alive.index(2), alive.index(1), len(states) - 1]
    for k in picks:
        got = train(task, config, resume=states[k])
        assert _same_policy(ref, got), k
        assert got.summary["cost_history"] == ref.summary["cost_history"]
        assert json.dumps(got.summary["race"], sort_keys=True) == json.dumps(ref.summary["race"], sort_keys=True)


def test_each_stage_has_its_own_iteration_cap(tmp_path: Path):
    """The unwrapped stage has its own cap: warm_stage_cap(cap) iterations (5x, at most 80), the task's own
    stage the cap; a checkpoint in the unwrapped stage past the cap resumes (the CLI's check counts per stage)."""
    from d2c.starts import warm_stage_cap
    from d2c.train import TrainError, _resume_state, checkpoint_meta

    task = tasks.load("pendulum")
    config = TrainConfig(task="pendulum", starts=3, warm_start="unwrap", seed=2, threads=1, max_iterations=4)
    states = []
    result = train(task, config, checkpoint=states.append)
    warm_history, = result.summary["race"]["winner_stage_history"]
    assert 4 < len(warm_history) - 1 <= warm_stage_cap(4) == 20  # past the cap, within its own
    assert len(result.summary["cost_history"]) - 1 == 4 and result.summary["stop_reason"] == "iteration cap reached"
    def stage_iterations(s: dict) -> int:  # of the furthest start in the unwrapped stage (start 0, grown, stops early)
        return max(len(s[f"s{i}/history"]) - 1 for i in s["race_alive"])

    late = next(s for s in states if s["race_stage"] == 0 and stage_iterations(s) > 4)
    path = tmp_path / "checkpoint.npz"
    write_npz(path, encode({"format": FORMAT, **checkpoint_meta(task, config)}, late))
    assert _resume_state(path, task, config, tmp_path)["race_round"] == late["race_round"]
    # below it the refusal names the cap the user must give (the unwrapped stage's is 5x it): 12 iterations
    # in it need --max-iterations 3 (a cap of 15 there), 2 (10) is refused
    twelve = next(s for s in states if s["race_stage"] == 0 and stage_iterations(s) == 12)
    write_npz(path, encode({"format": FORMAT, **checkpoint_meta(task, config)}, twelve))
    assert _resume_state(path, task, dataclasses.replace(config, max_iterations=3), tmp_path) is not None
    with pytest.raises(TrainError, match="is at iteration 12 of its unwrapped stage .*past --max-iterations 2; "
                                         "resume with --max-iterations 3 or more"):
        _resume_state(path, task, dataclasses.replace(config, max_iterations=2), tmp_path)
    got = train(task, config, resume=late)
    assert _same_policy(result, got)


def _finger_turn(horizon: int = 80):
    """The suite's finger, spinner a quarter turn: its initial controls never touch the spinner, so
    the controls do not change the cost locally (a plateau)."""
    from d2c.tasks._suite import load_spec

    config = {"horizon": horizon, "control_dt": 0.01, "init_noise": 0.1,
              "cost": {"control": 0.01, "term": [{"kind": "joint", "name": "hinge", "target": np.pi / 2,
                                                  "running": 1.0, "terminal": 1000.0, "velocity_terminal": 100.0}]}}
    return build_task(load_spec("finger.xml"), config, name="finger")


def test_a_plateau_falls_back_to_the_sampled_warm_start_and_resumes_bit_for_bit(tmp_path: Path):
    task = _finger_turn()
    stuck = train(task, TrainConfig(task="finger", warm_start="none", threads=1))
    assert stuck.summary["iterations"] == 0 and stuck.summary["converged"]
    assert stuck.summary["final_cost"] == stuck.summary["initial_cost"] and not stuck.summary["plateau_fallback"]
    # an explicit --starts 1 is the plain single solve, plateau or not
    one = train(task, TrainConfig(task="finger", starts=1, threads=1))
    assert one.summary["iterations"] == 0 and not one.summary["plateau_fallback"] and one.summary["race"] is None
    config = TrainConfig(task="finger", threads=1)
    states = []
    moved = train(task, config, checkpoint=states.append)
    s = moved.summary
    assert s["plateau_fallback"] and s["warm_start"] == "cem" and s["starts"] == 5
    assert s["plateau_cost"] == stuck.summary["final_cost"] and s["final_cost"] < 0.2 * s["plateau_cost"]
    assert s["rollouts"] > s["race"]["rollouts"]  # the plateau's solve counts too
    # checkpoints of the first race (it reached its last stage without a step) and of the sampled one
    first = [st for st in states if st["ms_warm"]["kind"] == "unwrap"]
    sampled = [st for st in states if st["ms_warm"]["kind"] == "cem"]
    assert first and sampled and len(first) + len(sampled) == len(states)
    assert all("plateau" not in st for st in first) and all(st["plateau"]["cost"] == s["plateau_cost"] for st in sampled)
    # the sampled race is one stage with the plain cap: resuming below its iterations is refused
    from d2c.train import TrainError, _resume_state, checkpoint_meta

    late = sampled[-1]
    at = max(len(late[f"s{i}/history"]) - 1 for i in late["race_alive"])
    path = tmp_path / "checkpoint.npz"
    write_npz(path, encode({"format": FORMAT, **checkpoint_meta(task, config)}, late))
    lower = TrainConfig(task="finger", threads=1, max_iterations=at - 1)
    with pytest.raises(TrainError, match=f"is at iteration {at} of its current stage, past --max-iterations {at - 1}"):
        _resume_state(path, task, lower, tmp_path)
    for state in (first[-1], sampled[len(sampled) // 2]):
        got = train(task, config, resume=state)
        assert _same_policy(moved, got)
        same = ("plateau_fallback", "plateau_cost", "rollouts", "physics_steps", "final_cost", "race")
        assert {k: got.summary[k] for k in same} == {k: s[k] for k in same}


# ------------------------------------------------------------------ the CLI
def test_cli_race_survives_sigkill_and_resumes_to_the_uninterrupted_policy(tmp_path: Path):
    import signal

    from conftest import d2c, d2c_popen
    from test_resume import policy_arrays, wait_for_checkpoint

    args = ["train", "cartpole", "--starts", "3", "--seed", "1", "-q"]
    r = d2c(*args, "--out", "ref", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    ref_out = r.stdout
    proc = d2c_popen(*args, "--out", "killed", "--checkpoint-seconds", "0", cwd=tmp_path)
    killed_at = wait_for_checkpoint(proc, tmp_path / "killed", 20)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (tmp_path / "killed" / "policy.npz").exists()
    # the options of a race are part of the run: another --starts is refused
    r = d2c("train", "cartpole", "--starts", "4", "--seed", "1", "--out", "killed", "--resume", cwd=tmp_path)
    assert r.returncode == 2 and "--starts 3, not 4" in r.stderr
    r = d2c(*args, "--out", "killed", "--resume", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    ref, got = policy_arrays(tmp_path / "ref"), policy_arrays(tmp_path / "killed")
    assert ref.keys() == got.keys() and all(np.array_equal(ref[k], got[k]) for k in ref)
    s_ref = json.loads((tmp_path / "ref" / "summary.json").read_text())
    s_got = json.loads((tmp_path / "killed" / "summary.json").read_text())
    assert s_got["resumed_from_iteration"] >= killed_at
    assert s_got["race"] == s_ref["race"] and s_ref["race"]["starts"] == 3 and s_ref["final_cost"] < 3500
    # the grown start 0 won: the line says where its iterations went (the prefixes), next to the final count
    warm = s_ref["race"]["warm_start"]
    assert s_ref["race"]["winner"] == 0 and f"after {warm['iterations']} on {len(warm['horizons'])} shorter horizons" in ref_out


@pytest.mark.parametrize("flag,value,message", [
    ("--starts", "0", "--starts must be a whole number >= 1, got 0"),
    ("--warm-start", "sample", "--warm-start must be one of auto, none, unwrap, cem, grow, got 'sample'"),
])
def test_cli_refuses_bad_race_options_in_one_line(tmp_path: Path, flag: str, value: str, message: str):
    from conftest import d2c

    r = d2c("train", "pendulum", "--out", "run", flag, value, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip() == f"d2c: error: {message}" and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()


def test_cli_says_when_a_plateau_was_left_and_what_to_try_when_not(tmp_path: Path):
    from conftest import d2c

    from d2c.taskfile import to_toml
    from d2c.tasks._suite import suite_dir

    config = {"horizon": 80, "control_dt": 0.01, "init_noise": 0.1,
              "cost": {"control": 0.01, "term": [{"kind": "joint", "name": "hinge", "target": float(np.pi / 2),
                                                  "running": 1.0, "terminal": 1000.0, "velocity_terminal": 100.0}]}}
    (tmp_path / "finger.toml").write_text(to_toml(config, model=str(suite_dir() / "finger.xml")))
    r = d2c("train", "finger.toml", "--out", "auto", "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "note: the initial controls were a plateau (cost " in r.stderr and "--warm-start cem, 5 starts" in r.stderr
    assert json.loads((tmp_path / "auto" / "summary.json").read_text())["plateau_fallback"]
    r = d2c("train", "finger.toml", "--out", "none", "-q", "--warm-start", "none", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "note: the open loop did not move from its initial controls" in r.stderr and "--warm-start cem" in r.stderr
    assert json.loads((tmp_path / "none" / "summary.json").read_text())["iterations"] == 0


def test_the_race_warm_stage_runs_without_the_momentum():
    # The pendulum's race: the unwrapped stage's steps are short ones, where the momentum would act
    # (measured: 75,069 physics steps against 72,499 before this rule); its last stage is Newton steps
    # at mu = 0, where it never does. So with the warm stage left alone the run is the plain one.
    task = tasks.load("pendulum")
    plain = train(task, TrainConfig(task="pendulum", momentum=0)).summary
    fast = train(task, TrainConfig(task="pendulum")).summary  # the default, momentum 2
    assert fast["starts"] == plain["starts"] == 5
    assert (fast["final_cost"], fast["physics_steps"], fast["rollouts"]) == \
        (plain["final_cost"], plain["physics_steps"], plain["rollouts"])
