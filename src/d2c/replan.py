"""Replanning: D2C as model predictive control, for noise the linear feedback cannot absorb.

The LQR feedback of a D2C policy is valid near its nominal. A :class:`Replanner`
watches the measured state x_t; when its deviation from the current plan is
large (mode ``threshold``: sqrt(dx' P_t dx) > threshold, with P_t the LQR
cost-to-go of the plan, i.e. the deviation measured by what the feedback
design says it costs) or at every step (mode ``always``), it re-solves the rest
of the horizon from x_t: a new :class:`d2c.optimize.Problem` with x0 = the
measured full state and horizon T - t, warm-started from the plan's tail, with
``iterations`` model-free iLQR steps on the simulator, and new LQR gains around
the new nominal (its last identification, as in training; of the feedback
weights or of the task cost's own expansion there, ``gains``). Knowing the noise
model (``noise_std``), it keeps the new plan only if its LQR closed loop has a
lower mean cost than the current plan's over ``select_samples`` noise sequences
it draws itself; the same solve continued for ``extra_iterations`` more is a
second candidate there. Between replans the plan's LQR feedback runs. The replanner
only ever sees x_t, never future noise. With noise, a re-solve that ends at the
deadline aims to arrive ``settle`` steps before it and stay (its cost scores those
states with the terminal weights too); the judgement and the episodes' score stay
on the task's own cost.

``window`` (optional) replans over a fixed number of steps W instead of the
shrinking rest of the episode (``auto``: chosen per noise level from simulated
episodes): each re-solve covers min(W, steps - t) steps with
the task's running cost on every one and its terminal cost on the plan's last
state (the receding-horizon form; MuJoCo MPC does the same). With a window an
episode may run past the task's horizon T (``steps``, e.g. holding a pendulum up
after its swing-up): the trained plan covers steps 0..T-1, a run whose plan has
run out replans whatever the mode, and a plan that runs past T scores its states
from T on with the task's terminal weights (:meth:`d2c.cost.Cost.held_from`): the
task's goal, to be stayed at, where its own running weights may not hold anything
(the pendulum's are zero).

:func:`run_episodes` runs many noisy episodes in lockstep: the controls of all
runs at step t in one vector operation, one batched simulator call per step,
and the replans of all runs that need one at step t advanced together
(:func:`d2c.optimize.batch.serve_many`: their rollouts share batched calls).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Generator

import numpy as np

from d2c.lqr import riccati, tvlqr
from d2c.optimize import Problem, ilqr
from d2c.optimize.batch import serve_many
from d2c.optimize.problem import ClosedLoop, OneStep, counted, physics_steps, serve
from d2c.policy import Policy
from d2c.system import MujocoSystem

MODES = ("threshold", "always")
GAINS = ("cost", "feedback", "auto")
# Noise draws of the ``auto`` gains' choice (paired: the same draws for both gains).
GAIN_SAMPLES = 64
# The sequential judgement splits the draws in halves only from this many per half on.
_MIN_FIRST = 4
# Simulated episodes per candidate of the ``auto`` window's choice (paired: the same draws for both).
WINDOW_SAMPLES = 16
CANDIDATES = ("all", "auto")
# ``auto`` candidates: simulated episodes of the pilot, and the share of the judged costs a kind of candidate may
# save at most and still be left out (docs/replanning.md, "Candidates chosen per noise level").
PILOT_RUNS = 8
CANDIDATE_TOLERANCE = 0.01
# Fewer judgements than this in the pilot (replans are rare, so the candidates cost little): all of them stay.
PILOT_JUDGEMENTS = 40
# The pilot's judgement draws come from its own seed, never the episodes' (which use seed, run, t).
_PILOT_SEED = 2**40
# Steps of the constant linearisation whose LQR gain holds a plan's last state past its end (Replanner._holding_law).
HOLD_STEPS = 100


def clear_difference(d: np.ndarray, z: float) -> bool:
    """Whether paired cost differences d (n,) have a mean more than z standard errors from zero (all finite)."""
    if d.size < 2 or not np.all(np.isfinite(d)):
        return False
    se = float(np.std(d, ddof=1)) / np.sqrt(d.size)
    return abs(float(np.mean(d))) > z * se


def settled(d: np.ndarray, reference: float, z: float, tolerance: float | None) -> bool:
    """Whether paired cost differences d (n,) of a candidate to the cheapest decide the judgement: clearly non-zero
    (:func:`clear_difference`), or, with ``tolerance``, within tolerance x |reference| of zero at z standard
    errors (an indifference zone: either choice costs at most that fraction of the cheapest's mean cost)."""
    if clear_difference(d, z):
        return True
    if tolerance is None or d.size < 2 or not np.all(np.isfinite(d)):
        return False
    se = float(np.std(d, ddof=1)) / np.sqrt(d.size)
    return abs(float(np.mean(d))) + z * se < tolerance * abs(reference)


def judged_loss(judgements: list[tuple[list[str], list[float]]], without: set[str]) -> float:
    """The share of the chosen plans' judged cost that choosing without the kinds ``without`` would have added:
    sum (cheapest without them - cheapest) / sum cheapest over the judgements, each (kinds, mean costs) of its
    candidates; one without a finite cheapest is skipped, so inf where only the kinds left out were finite
    (0 with nothing to go by)."""
    added = total = 0.0
    for names, costs in judgements:
        best = min(costs)
        if np.isfinite(best):
            total += best
            added += min(c for n, c in zip(names, costs) if n not in without) - best
    return added / total if total > 0 else 0.0


def leave_out(judgements: list[tuple[list[str], list[float]]], kinds: tuple[str, ...], tolerance: float,
              minimum: int = 0) -> set[str]:
    """The kinds of candidate (tried in the order given, each given those already left out) whose absence from
    the recorded judgements costs at most ``tolerance`` (:func:`judged_loss`). Fewer than ``minimum``
    judgements, or none with a finite cost: none."""
    out: set[str] = set()
    if len(judgements) < minimum or not any(np.isfinite(min(c)) for _, c in judgements):
        return out
    for kind in kinds:
        if judged_loss(judgements, out | {kind}) <= tolerance:
            out = out | {kind}
    return out


@dataclass
class ReplanOptions:
    """When and how to replan.

    mode: ``threshold`` (replan when sqrt(dx' P_t dx) > threshold) or ``always``.
    threshold: the deviation that triggers a replan (mode threshold), >= 0.
    iterations: model-free iLQR iterations per replan, >= 1.
    window: plan length in steps (None: the rest of the episode). ``auto``: per
        noise level, whichever of two replanners has the lower mean task cost over
        WINDOW_SAMPLES simulated episodes under the known noise model (twice as many
        when the paired difference is within 2 standard errors; the
        replanner's own draws, once per replanner): these options with the rest of
        the episode, or a receding window of half the task's horizon re-solved at
        every step (mode ``always``); the first without noise, the window (in the
        given mode) for episodes past T (docs/replanning.md, "A window chosen per
        noise level"; not the default: it costs 1.5-6x an evaluation's time). The
        choice: :attr:`Replanner.window`.
    steps: the episode's length in control steps (None: the task's horizon T).
        Longer than T only with a window (the trained plan covers T steps).
    noise_std: the known process noise, std of what is added to every control
        (0: none). With noise, replans keep their nominal controls ``margin``
        noise stds inside the limits: the feedback keeps room to act, and the
        clipping of the noise no longer biases the applied control (a nominal
        at +limit gets E[clip(limit + n)] < limit).
    margin: see noise_std.
    min_interval: control steps at least between two re-solves of a run, kept or
        not (the long-horizon swimmers: a replan costs about as much as a training).
    select_samples: with noise (noise_std > 0), a replan is kept only if its
        LQR closed loop has a lower mean cost than carrying on with the current
        plan's, both over this many sampled noise sequences of the known noise
        model (the same draws for both, from the replanner's own stream: never
        the episode's noise), over the replan's steps (with a window the current
        plan continued past its end by the law that holds its last state).
        0: always keep it.
    settle: with noise, in an episode that ends at the task's deadline T (``steps``
        = T), a re-solve over the rest of it scores the ``settle`` states before it
        (x_{T-settle}..x_{T-1}) with the task's terminal weights as well as x_T: the
        plan arrives at the goal that many control steps early and stays there, so the
        last steps' noise meets a system at rest near the goal rather than one still
        braking onto it (docs/replanning.md, "Arriving a step early"). Only the plans
        change: a replan is judged (select_samples) and the episode scored on the
        task's own cost. 0: the task's cost.
    select_stop_z: the judgement rolls out the first half of the draws, and the
        second half only if the mean paired cost difference of the first is within
        this many standard errors of zero (None: always all of them).
    gains: the feedback of a replanned plan. ``feedback``: the LQR of the task's
        feedback weights, as the trained policy's; ``cost``: the LQR of the task
        cost's own quadratic expansion around the new nominal (the gains of iLQR's
        backward pass there, without the control limits), stiffer where the cost's
        control weight is small (when it pays: docs/replanning.md, "The cost's own
        gains"); ``auto``: whichever of the two gives the trained plan's LQR closed
        loop the lower mean task cost over GAIN_SAMPLES noise sequences of the known
        noise model (the replanner's own draws, once per replanner, i.e. per noise
        level; ``feedback`` without noise; the default: docs/replanning.md, "Gains chosen
        per noise level"). The trained plan keeps its own gains until the first replan.
    extra_iterations: with noise and a judgement (select_samples > 0), the re-solve
        goes on for this many more iterations after ``iterations``, and the plans
        after both (one if the solve stopped before) are candidates: the judgement
        keeps whichever of them and the current plan has the lowest mean sampled
        cost (with select_stop_z the first half of the draws decides when every
        paired difference to the cheapest is clear). A re-solve from a state the
        early noise moved is under-converged after a few iterations, a converged one
        brittle under the noise still to come; the judgement picks per replan
        (docs/replanning.md, "A longer re-solve as a second candidate"). 0: one
        plan, as without the option.
    second_settle: with noise and a judgement, in an episode that ends at the
        deadline, each replan also re-solves from the same state for a plan that
        arrives this many steps early (``settle`` = second_settle, ``iterations``
        iterations, warm-started from the same tail), and its plan is one more
        candidate of the judgement. Long settles hold the goal against the late
        noise but cost the early steps; the judgement picks per replan which
        pays (docs/replanning.md, "A second re-solve that arrives earlier"). It
        costs a re-solve more per replan. None: no second re-solve.
    select_tolerance: with select_stop_z, the first half of the draws also decides
        when every other candidate's paired difference to the cheapest is within
        this fraction of the cheapest's mean cost at select_stop_z standard errors
        (:func:`settled`): the plans are that close to equal, and the second half
        would only pick between them. None: only clear differences stop early.
    candidates: which plans a judged replan makes. ``all``: the re-solve, its
        extra iterations' plan and the second re-solve, as the options say;
        ``auto``: before any episode, PILOT_RUNS simulated episodes with all of
        them (the known noise model, the replanner's own draws) record every
        judgement, and a kind of candidate is left out where choosing without it
        would have raised the judged cost by at most CANDIDATE_TOLERANCE of the
        judged cost in all (the second re-solve first, then the extra iterations;
        all stay when the pilot judged fewer than PILOT_JUDGEMENTS replans; once per
        replanner, i.e. per noise level: docs/replanning.md, "Candidates chosen per
        noise level"). The choice: :attr:`Replanner.candidates`.
    """

    mode: str = "threshold"
    threshold: float = 1.0
    iterations: int = 3
    window: int | str | None = None
    steps: int | None = None
    noise_std: float = 0.0
    margin: float = 0.5
    min_interval: int = 1
    select_samples: int = 16
    select_stop_z: float | None = 2.0
    gains: str = "auto"
    settle: int = 1
    extra_iterations: int = 3
    second_settle: int | None = 3
    select_tolerance: float | None = 0.01
    candidates: str = "all"

    def check(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--replan {self.mode!r} is not a replanning mode; use one of {', '.join(MODES)}")
        if self.candidates not in CANDIDATES:
            raise ValueError(f"--replan-candidates {self.candidates!r} is not a choice of candidates; use one of "
                             f"{', '.join(CANDIDATES)}")
        if self.gains not in GAINS:
            raise ValueError(f"--replan-gains {self.gains!r} is not a kind of gains; use one of {', '.join(GAINS)}")
        if not (isinstance(self.threshold, (int, float)) and np.isfinite(self.threshold) and self.threshold >= 0):
            raise ValueError(f"--replan-threshold must be a finite number >= 0, got {self.threshold}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"--replan-iterations must be a whole number >= 1, got {self.iterations}")
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0 and np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError("noise_std and margin must be finite and >= 0")
        if not (isinstance(self.min_interval, int) and self.min_interval >= 1):
            raise ValueError(f"--replan-min-interval must be a whole number >= 1, got {self.min_interval}")
        if not (isinstance(self.select_samples, int) and self.select_samples >= 0):
            raise ValueError(f"--replan-select-samples must be a whole number >= 0, got {self.select_samples}")
        z = self.select_stop_z
        if z is not None and not (isinstance(z, (int, float)) and np.isfinite(z) and z >= 0):
            raise ValueError(f"--replan-select-stop-z must be a finite number >= 0 (or off), got {z}")
        if not (isinstance(self.settle, int) and self.settle >= 0):
            raise ValueError(f"--replan-settle must be a whole number >= 0, got {self.settle}")
        if not (isinstance(self.extra_iterations, int) and self.extra_iterations >= 0):
            raise ValueError(f"--replan-extra-iterations must be a whole number >= 0, got {self.extra_iterations}")
        if self.second_settle is not None and not (isinstance(self.second_settle, int) and self.second_settle >= 0):
            raise ValueError(f"--replan-second-settle must be a whole number >= 0, got {self.second_settle}")
        tol = self.select_tolerance
        if tol is not None and not (isinstance(tol, (int, float)) and np.isfinite(tol) and tol >= 0):
            raise ValueError(f"--replan-select-tolerance must be a finite number >= 0 (or off), got {tol}")
        if self.window not in (None, "auto") and not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"--replan-window must be a whole number >= 1 or auto, got {self.window}")
        if self.steps is not None and not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"--steps must be a whole number >= 1, got {self.steps}")


@dataclass
class Plan:
    """A nominal from step ``start`` on: u (L, nu), x (L+1, nq+nv), K (L, nu, nx), P (L+1, nx, nx),
    and its linearisation A (L, nx, nx), B (L, nx, nu). ``kept_at``: the last step at which a replan was judged
    worse than carrying on with this plan (None: never). ``hold``: the law (u, K) that continues it past its
    end around its last state, once made (:meth:`Replanner.law_steps`)."""

    start: int
    u: np.ndarray
    x: np.ndarray
    K: np.ndarray
    P: np.ndarray
    A: np.ndarray
    B: np.ndarray
    kept_at: int | None = None
    hold: tuple[np.ndarray, np.ndarray] | None = None

    def at(self, t: int) -> int:
        return t - self.start

    def covers(self, t: int) -> bool:
        return 0 <= t - self.start < self.u.shape[0]


def cost_gains(cost: Any, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
               sensordata: np.ndarray) -> np.ndarray | None:
    """K (T, nu, nx): the LQR gains of ``cost``'s quadratic expansion around the nominal (x (T+1, nq+nv),
    u (T, nu), sensordata (T+1, ...)) of the LTV system (A, B): iLQR's backward-pass gains there at mu = 0 and
    without control limits (the gains depend on the expansion's Hessians, not on its gradients). None where
    the expansion has no minimum (a control Hessian of the Q function that is not positive definite)."""
    _, lxx, _, luu = cost.derivatives(x, u, sensordata)
    horizon, nx, nu = B.shape
    bp = riccati(A, B, np.zeros((horizon + 1, nx)), lxx, np.zeros((horizon, nu)), luu)
    return None if bp.failed_at >= 0 else bp.K


def policy_plan(policy: Policy, feedback: Any) -> Plan:
    """The trained policy as the plan at t = 0 (its gains, and the cost-to-go of its LQR design)."""
    _, P = tvlqr(policy.A, policy.B, feedback.Q, feedback.R, feedback.QT)
    return Plan(start=0, u=policy.u_nominal, x=policy.x_nominal, K=policy.K, P=P, A=policy.A, B=policy.B)


class Replanner:
    """Replanning controller over a trained policy; see the module docstring.

    Args:
        task: the task the policy was trained on (cost, limits, feedback weights, horizon).
        policy: the trained policy (its plan at t = 0).
        options: :class:`ReplanOptions`.
        system: the simulator to plan on (default: a new one of the task).
        seed: seed of the replans' perturbations (each replan draws from its own
            stream, keyed on (seed, run, t), so results do not depend on batching).
        ilqr_options: the re-solves' iLQR options (``max_iterations`` is always the replan
            iterations'); default: iLQR's defaults without the momentum (docs/replanning.md).
    """

    def __init__(self, task: Any, policy: Policy, options: ReplanOptions | None = None,
                 system: MujocoSystem | None = None, seed: int = 0, ilqr_options: ilqr.ILQROptions | None = None):
        self.task, self.policy = task, policy
        self.options = options or ReplanOptions()
        self.options.check()
        self._given = self.options  # (the auto choices below replace self.options)
        self.system = system if system is not None else task.system(1)
        self.seed = seed
        self._base_ilqr = ilqr_options
        self._judgements: list[tuple[list[str], list[float]]] | None = None  # a pilot's record (pilot_judgements)
        self.steps = task.horizon if self.options.steps is None else self.options.steps
        if self.steps > task.horizon and self.options.window is None:
            raise ValueError(f"--steps {self.steps} runs past the task's horizon of {task.horizon} steps: replanning "
                             "there needs a receding window (--replan-window W), the trained plan ends at it")
        self._configure()
        self._held: dict[int, Any] = {}  # costs of plans past the deadline, by the step it falls on
        self.initial_plan = policy_plan(policy, task.feedback)
        self.gains = self.options.gains if self.options.gains != "auto" else self._choose_gains()
        if self.options.candidates == "auto":
            self.options = self._choose_candidates()
            self._configure()
        if self.options.window == "auto":
            self.options = self._choose_window()
        self.reset()

    def _configure(self) -> None:
        """What the options make of a replan: whether it is judged, its iterations and its second re-solve."""
        # A replan is judged under sampled noise only with noise and draws; the extra iterations only offer
        # the judgement a second candidate.
        self._judged = self.options.noise_std > 0 and self.options.select_samples > 0
        self._extra_iterations = self.options.extra_iterations if self._judged else 0
        # Without the momentum: a re-solve's few iterations are no creep, and with it the cart-pole's
        # replanning ended worse at high noise (docs/replanning.md, measured 2026-12-22).
        self.ilqr_options = dataclasses.replace(self._base_ilqr or ilqr.ILQROptions(momentum=()),
                                                max_iterations=self.options.iterations + self._extra_iterations)
        # The second re-solve only where settling applies (judged, ending at the deadline) and differs from the first.
        second = self.options.second_settle
        self._second_settle = second if (self._judged and self.steps == self.task.horizon and second is not None
                                         and second != self.options.settle) else None

    @property
    def candidates(self) -> tuple[str, ...]:
        """The kinds of plan a judged replan makes: ``re-solve``, ``extra`` (its extra iterations' plan) and
        ``second`` (the second re-solve); with ``auto``, the ones chosen."""
        if not self._judged:
            return ("re-solve",)
        return (("re-solve",) + (("extra",) if self._extra_iterations else ())
                + (("second",) if self._second_settle is not None else ()))

    def _choose_candidates(self) -> ReplanOptions:
        """``auto`` candidates: the options without the kinds of candidate whose absence the pilot's judgements
        say costs at most CANDIDATE_TOLERANCE of their judged cost (see :class:`ReplanOptions`)."""
        chosen = dataclasses.replace(self.options, candidates="all")  # (an auto window's replanners run no pilot)
        if not self._judged or self.candidates == ("re-solve",):
            return chosen
        dropped = leave_out(self.pilot_judgements(), ("second", "extra"), CANDIDATE_TOLERANCE, PILOT_JUDGEMENTS)
        return dataclasses.replace(chosen, second_settle=None if "second" in dropped else chosen.second_settle,
                                   extra_iterations=0 if "extra" in dropped else chosen.extra_iterations)

    def _all_candidates(self) -> ReplanOptions:
        """The options as given, with every candidate (the chosen gains; the rest of the horizon for an auto window)."""
        given = self._given
        return dataclasses.replace(given, candidates="all", gains=self.gains,
                                   window=None if given.window == "auto" else given.window)

    def pilot_judgements(self) -> list[tuple[list[str], list[float]]]:
        """The judgements (kinds, mean sampled costs of the candidates) of the ``auto`` candidates' pilot:
        PILOT_RUNS simulated episodes of a replanner with all the candidates, under the known noise model on
        draws of its own (its seed and noise are not the episodes')."""
        pilot = Replanner(self.task, self.policy, self._all_candidates(), system=self.system,
                          seed=_PILOT_SEED + self.seed, ilqr_options=self._base_ilqr)
        pilot._judgements = []
        w = np.random.default_rng([self.seed, 4]).standard_normal((PILOT_RUNS, self.steps, self.system.nu))
        run_episodes(pilot, w * self.options.noise_std)
        return pilot._judgements

    @property
    def window(self) -> int | None:
        """The replans' window (None: the rest of the episode); with ``auto``, the one chosen."""
        return self.options.window  # type: ignore[return-value]  # never "auto" once constructed

    def _choose_window(self) -> ReplanOptions:
        """``auto`` window: the options (of two, see :class:`ReplanOptions`) whose simulated replanning episodes
        have the lower mean task cost under the known noise model (the same WINDOW_SAMPLES draws for both)."""
        receding = dataclasses.replace(self.options, window=max(1, self.task.horizon // 2), mode="always",
                                       gains=self.gains)
        if self.steps > self.task.horizon:  # past the deadline only a window replans
            return dataclasses.replace(receding, mode=self.options.mode)
        shrinking = dataclasses.replace(self.options, window=None, gains=self.gains)
        if self.options.noise_std == 0:
            return shrinking
        w = np.random.default_rng([self.seed, 3]).standard_normal(
            (2 * WINDOW_SAMPLES, self.steps, self.system.nu)) * self.options.noise_std
        candidates = [Replanner(self.task, self.policy, options, system=self.system, seed=self.seed,
                                ilqr_options=self.ilqr_options) for options in (shrinking, receding)]

        def costs(rp: Replanner, noise: np.ndarray) -> np.ndarray:
            ep = run_episodes(rp, noise)
            x = np.nan_to_num(ep.x)  # a stopped run's states are judged inf below
            cost = np.asarray(self.task.cost.total(x, ep.u, self.system.sensors(x)), dtype=float)
            return np.where(ep.diverged, np.inf, cost)

        # As a replan's judgement: a close call on the first draws (within 2 standard errors) rolls out as many more.
        J = [costs(rp, w[:WINDOW_SAMPLES]) for rp in candidates]
        if not clear_difference(J[1] - J[0], 2.0):
            J = [np.concatenate([j, costs(rp, w[WINDOW_SAMPLES:])]) for j, rp in zip(J, candidates)]
        return receding if np.mean(J[1]) < np.mean(J[0]) else shrinking

    def _choose_gains(self) -> str:
        """``auto``: the gains (feedback or cost) whose closed loop of the trained plan has the lower mean task
        cost under the known noise model (the same GAIN_SAMPLES draws for both)."""
        if self.options.noise_std == 0:
            return "feedback"
        plan, task = self.initial_plan, self.task
        sensordata = self.system.rollout(task.x0[None], plan.u[None], check=False).sensordata[0]
        stiff = cost_gains(task.cost, plan.A, plan.B, plan.x, plan.u, sensordata)
        if stiff is None:
            return "feedback"
        w = np.random.default_rng([self.seed, 2]).standard_normal((GAIN_SAMPLES,) + plan.u.shape) * self.options.noise_std
        full = self.system.full_state(task.x0)
        J_feedback = serve(self.system, self.noisy_costs_steps(plan, 0, full, w))
        J_cost = serve(self.system, self.noisy_costs_steps(dataclasses.replace(plan, K=stiff), 0, full, w))
        return "cost" if np.mean(J_cost) < np.mean(J_feedback) else "feedback"

    def reset(self) -> None:
        """Start a new episode from the trained plan."""
        self.plan = self.initial_plan
        self.replans = 0  # re-solves
        self.kept = 0  # of them, the ones that replaced the plan

    # ------------------------------------------------------------ decisions
    def deviation(self, plan: Plan, t: int, x: np.ndarray) -> np.ndarray:
        """sqrt(dx' P_t dx) of states x (..., nq+nv) from the plan at t."""
        k = plan.at(t)
        dx = self.system.diff(x, plan.x[k])
        return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", dx, plan.P[k], dx), 0.0))

    def wants_replan(self, plan: Plan, t: int, x: np.ndarray) -> np.ndarray:
        """(...,) True where a replan at step t is due (never at t = 0: the trained plan starts there)."""
        if t == 0 or t >= self.steps:
            return np.zeros(np.shape(x)[:-1], dtype=bool)
        if not plan.covers(t):
            return np.ones(np.shape(x)[:-1], dtype=bool)
        last = plan.start if plan.kept_at is None else plan.kept_at  # a re-solve not kept counts too
        if t - last < self.options.min_interval:
            return np.zeros(np.shape(x)[:-1], dtype=bool)
        if self.options.mode == "always":
            return np.ones(np.shape(x)[:-1], dtype=bool)
        return self.deviation(plan, t, x) > self.options.threshold

    def control(self, plan: Plan, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """u_t = clip(plan u + K (x (-) plan x) + noise); past the plan's end (a windowed plan whose re-solve
        failed) the law that holds its last state if made (:meth:`law_steps`), else its last control."""
        k = plan.at(t)
        if not plan.covers(t):
            u_hold, K_hold = plan.hold if plan.hold is not None else (plan.u[-1], np.zeros_like(plan.K[-1]))
            u = u_hold + np.einsum("ij,...j->...i", K_hold, self.system.diff(x, plan.x[-1]))
        else:
            u = plan.u[k] + np.einsum("ij,...j->...i", plan.K[k], self.system.diff(x, plan.x[k]))
        if noise is not None:
            u = u + noise
        return np.clip(u, self.task.control_low, self.task.control_high)

    # -------------------------------------------------------------- replans
    def _problem(self, t: int, full: np.ndarray, end: int, settle: int | None = None) -> Problem:
        low, high = self.task.control_low, self.task.control_high
        m = np.minimum(self.options.margin * self.options.noise_std, 0.45 * (high - low))
        return Problem(system=self.system, cost=self._plan_cost(t, end, settle), x0=full, horizon=end - t, control_low=low + m,
                       control_high=high - m)

    def _cost(self, t: int, end: int, settle: int = 0) -> Any:
        """The cost of a plan over steps t..end: the task's, with the states from ``settle`` steps before its
        deadline T on scored by the terminal weights where the plan reaches T (the goal, to be at and stay at)."""
        T = self.task.horizon
        first = T - settle  # the first state scored as the goal
        if end < T or first >= end:  # ends before the deadline, or scores only its last state so
            return self.task.cost
        hold = max(first - t, 0)
        if hold not in self._held:
            self._held[hold] = self.task.cost.held_from(hold)
        return self._held[hold]

    def _plan_cost(self, t: int, end: int, settle: int | None = None) -> Any:
        """The cost a re-solve over steps t..end minimises: :meth:`_cost` with the ``settle`` steps (the options',
        or ``settle``; with noise, in an episode that ends at the deadline; one that goes on past it holds the goal
        from T on instead)."""
        settles = self.options.noise_std > 0 and self.steps == self.task.horizon
        return self._cost(t, end, (self.options.settle if settle is None else settle) if settles else 0)

    def _warm_start(self, plan: Plan, t: int, horizon: int) -> np.ndarray:
        """The plan's controls from t on, held at its last control where it ends before t + horizon."""
        k = plan.at(t)
        tail = plan.u[max(0, k):]
        if tail.shape[0] >= horizon:
            return tail[:horizon].copy()
        last = plan.u[-1] if tail.shape[0] == 0 else tail[-1]
        return np.concatenate([tail, np.broadcast_to(last, (horizon - tail.shape[0], plan.u.shape[1]))])

    def law_steps(self, plan: Plan, t: int, horizon: int) -> Generator[Any, Any, tuple[np.ndarray, ...]]:
        """(u_ff (horizon, nu), K (horizon, nu, nx), x_ref (horizon, nq+nv)): the plan's LQR law from step t on,
        continued past its end (a window past a plan) by a law that holds its last state (:meth:`_holding_law`,
        made once per plan)."""
        k, L = plan.at(t), plan.u.shape[0]
        if k + horizon <= L:
            return plan.u[k:k + horizon], plan.K[k:k + horizon], plan.x[k:k + horizon]
        if plan.hold is None:
            plan.hold = yield from self._holding_law(plan)
        u_hold, K_hold = plan.hold
        steps = np.arange(k, k + horizon)
        inside, idx = steps < L, np.minimum(steps, L - 1)
        u_ff = np.where(inside[:, None], plan.u[idx], u_hold)
        K = np.where(inside[:, None, None], plan.K[idx], K_hold)
        return u_ff, K, plan.x[np.minimum(steps, L)]  # past the end: the plan's last state

    def _extended_warm_start(self, plan: Plan, t: int, full: np.ndarray, horizon: int,
                             held: np.ndarray) -> Generator[Any, Any, np.ndarray]:
        """Controls (horizon, nu) for a re-solve that runs past the plan's end: the controls a closed-loop
        rollout from ``full`` applies under :meth:`law_steps`. The plan's last control held open loop
        (``held``) lets an unstable system fall during the extension, and the law of the plan's last step does
        not hold it either (a finite-horizon gain at its end, with the control of a final push); a re-solve of
        a few iterations does not undo a fall. ``held`` is kept if the rollout diverges."""
        u_ff, K, x_ref = yield from self.law_steps(plan, t, horizon)
        out, U = yield ClosedLoop(full, u_ff[None], K, x_ref, self.task.control_low, self.task.control_high)
        return held if out.diverged[0] else U[0]

    def _holding_law(self, plan: Plan) -> Generator[Any, Any, tuple[np.ndarray, np.ndarray]]:
        """(u, K): a law u + K (x (-) x_L) that holds the plan's last state x_L. K: the LQR gain of the feedback
        weights for the plan's last linearisation held constant (HOLD_STEPS steps of it: a horizon over which
        the gain settles, and defined where an infinite-horizon LQR is not, e.g. a swimmer's position, which
        no control moves at rest); u: the plan's last control corrected by least squares on that step's B so
        that one step from x_L ends where it started (one one-step rollout), within the limits."""
        fb, L = self.task.feedback, plan.u.shape[0]
        A = np.broadcast_to(plan.A[-1], (HOLD_STEPS,) + plan.A.shape[1:])
        B = np.broadcast_to(plan.B[-1], (HOLD_STEPS,) + plan.B.shape[1:])
        K = tvlqr(A, B, fb.Q, fb.R, fb.QT)[0][0]
        start = self.system.full_state(plan.x[-1])
        start[0] = (plan.start + L) * self.system.control_dt
        end = yield OneStep(start[None], plan.u[-1][None])
        u = plan.u[-1]
        if end.x_end is not None:
            drift = self.system.diff(end.x_end[0], plan.x[-1])
            u = u - np.linalg.lstsq(plan.B[-1], drift, rcond=None)[0]
        return np.clip(u, self.task.control_low, self.task.control_high), K

    def replan_steps(self, plan: Plan, t: int, full: np.ndarray, run: int = 0) -> Generator[Any, Any, Plan]:
        """The generator of one replan from full state ``full`` at step t (a new plan)."""
        end = self.steps if self.options.window is None else min(self.steps, t + self.options.window)
        rng = np.random.default_rng([self.seed, run, t])
        start = yield from self._start_steps(plan, t, full, end, rng)
        new = yield from self._resolve(plan, t, full, end, rng, start=start)
        if not self._judged:
            return new[-1]
        kinds = ["re-solve", "extra"][:len(new)]
        if self._second_settle is not None and end == self.steps:
            # Its initial rollout and identification would be the first re-solve's bit for bit (same state,
            # warm start and draws; they do not depend on the cost): rebased, not repeated.
            new += yield from self._resolve(plan, t, full, end, rng, settle=self._second_settle, start=start)
            kinds.append("second")
        # The certainty-equivalent re-solve ignores the noise; judged under sampled noise it is often
        # worse than the plan it replaces (docs/replanning.md, "Keeping a replan only if it is better").
        S = self.options.select_samples
        w = np.random.default_rng([self.seed, run, t, 1]).standard_normal(
            (S, end - t, self.system.nu)) * self.options.noise_std
        # Sequential: the first half of the draws decides when the paired differences are clear; only close
        # calls roll out the second half (then the decision is the one over all S, as without this rule).
        first = S // 2 if S >= 2 * _MIN_FIRST and self.options.select_stop_z is not None else S
        cost = self._cost(t, end)  # (with a window: the old plan, continued past its end, is judged over the new one's steps)
        candidates = new + [plan]  # the old plan last: a tie keeps a new one
        J = []
        for c in candidates:
            J.append((yield from self.noisy_costs_steps(c, t, full, w[:first], cost)))
        best = int(np.argmin([np.mean(j) for j in J]))
        ref = float(np.mean(J[best]))
        if first < S and not all(settled(J[i] - J[best], ref, self.options.select_stop_z, self.options.select_tolerance)
                                 for i in range(len(J)) if i != best):
            for i, c in enumerate(candidates):
                J[i] = np.concatenate([J[i], (yield from self.noisy_costs_steps(c, t, full, w[first:], cost))])
            best = int(np.argmin([np.mean(j) for j in J]))
        if self._judgements is not None:
            self._judgements.append((kinds + ["current"], [float(np.mean(j)) for j in J]))
        return candidates[best] if best < len(new) else dataclasses.replace(plan, kept_at=t)

    def _start_steps(self, plan: Plan, t: int, full: np.ndarray, end: int,
                     rng: np.random.Generator) -> Generator[Any, Any, ilqr.ILQRState]:
        """The iLQR state at iteration 0 of a re-solve over steps t..end from full state ``full``: the warm start
        from ``plan`` rolled out and identified (with the options' cost; :func:`ilqr.rebase` moves it to another)."""
        problem = self._problem(t, full, end)
        # Identified afresh around the warm start: starting from the plan's own A_t, B_t (one identification
        # fewer) made the first step poor (cart-pole, 15 runs: 1.35 / 2.13 vs 0.94 / 1.17 at 10 / 25 % noise).
        u0 = self._warm_start(plan, t, problem.horizon)
        if plan.at(t) + problem.horizon > plan.u.shape[0]:  # a window past the plan's end
            u0 = yield from self._extended_warm_start(plan, t, full, problem.horizon, u0)
        return (yield from ilqr.init_steps(problem, u0, self.ilqr_options, rng))

    def _resolve(self, plan: Plan, t: int, full: np.ndarray, end: int, rng: np.random.Generator,
                 settle: int | None = None, start: ilqr.ILQRState | None = None) -> Generator[Any, Any, list[Plan]]:
        """Re-solves over steps t..end from full state ``full``, warm-started from ``plan``, with their LQR gains:
        the plan after ``iterations`` iLQR iterations and, with ``extra_iterations``, the one the same solve
        reaches after that many more (one plan if it stopped before). ``settle``: a second re-solve's (see
        :attr:`ReplanOptions.second_settle`): its own settle, ``iterations`` iterations only. ``start``: the
        :meth:`_start_steps` of the same arguments, if made already."""
        problem = self._problem(t, full, end, settle)
        options, extra = self.ilqr_options, self._extra_iterations
        if settle is not None:
            options, extra = dataclasses.replace(options, max_iterations=self.options.iterations), 0
        if start is None:
            start = yield from self._start_steps(plan, t, full, end, rng)
        state = ilqr.rebase(problem, start, options)
        plans = []
        while not state.done:
            state = yield from ilqr.step_steps(problem, state, options)
            if state.iteration == self.options.iterations and not state.done and extra:
                plans.append(self._plan_of(problem, t, state))
        if not plans or state.iteration > self.options.iterations:
            plans.append(self._plan_of(problem, t, state))
        return plans

    def _plan_of(self, problem: Problem, t: int, state: ilqr.ILQRState) -> Plan:
        """The plan of a re-solve's iLQR state, with its LQR gains."""
        fb = self.task.feedback
        # P (the deviation a threshold is measured in) is the feedback design's in either case, as the trained plan's.
        K, P = tvlqr(state.A, state.B, fb.Q, fb.R, fb.QT)
        if self.gains == "cost":
            # The re-solved nominal is (nearly) optimal for the task's cost, so that cost's own second-order
            # expansion says how to correct a drift from it; the feedback weights (cart-pole R = 2 against the
            # cost's 0.005) correct far more softly. Not always better: on swimmer3 these gains quadruple the
            # error, which is why ``auto`` judges them per noise level (docs/replanning.md).
            stiff = cost_gains(problem.cost, state.A, state.B, state.x, state.u, state.sensordata)
            K = K if stiff is None else stiff
        return Plan(start=t, u=state.u, x=state.x, K=K, P=P, A=state.A, B=state.B)

    def noisy_costs_steps(self, plan: Plan, t: int, full: np.ndarray, noise: np.ndarray,
                          cost: Any = None) -> Generator[Any, Any, np.ndarray]:
        """Costs (S,) (``cost``, default the task's) of the L steps from full state ``full`` at step t under
        the plan's LQR law (:meth:`law_steps`) with the scaled noise (S, L, nu) added to every control before
        clipping (a diverged rollout: inf)."""
        u_ff, K, x_ref = yield from self.law_steps(plan, t, noise.shape[1])
        out, U = yield ClosedLoop(full, u_ff[None] + noise, K, x_ref, self.task.control_low, self.task.control_high)
        J = np.asarray((self.task.cost if cost is None else cost).total(out.x, U, out.sensordata), dtype=float)
        return np.where(out.diverged, np.inf, J)

    def noisy_cost_steps(self, plan: Plan, t: int, full: np.ndarray, noise: np.ndarray) -> Generator[Any, Any, float]:
        """The mean of :meth:`noisy_costs_steps` under the task's cost (inf if a rollout diverged)."""
        J = yield from self.noisy_costs_steps(plan, t, full, noise)
        return float(np.mean(J))

    def act(self, t: int, x: np.ndarray) -> np.ndarray:
        """The control at step t for the measured state x (nq+nv,) of one episode (replans if due)."""
        x = np.asarray(x, dtype=float)
        if not 0 <= t < self.steps:
            raise ValueError(f"step {t} is outside the episode's {self.steps} control steps (ReplanOptions.steps)")
        if bool(self.wants_replan(self.plan, t, x)):
            full = self.system.full_state(x)
            full[0] = t * self.system.control_dt  # the simulation time of step t
            self.plan = serve(self.system, self.replan_steps(self.plan, t, full))
            self.replans += 1
            self.kept += self.plan.start == t
        return self.control(self.plan, t, x)


@dataclass
class Episodes:
    """Outcome of :func:`run_episodes`: x (N, T+1, nq+nv), the controls applied u (N, T, nu), sensordata at x_T (N, nsensordata),
    diverged (N,), replans (N,) re-solves per run, kept (N,) of them those that replaced the plan, replan_seconds: wall time per replan, one entry per batch of replans
    (the batch's time divided by its size), gains: the replans' gains (:attr:`Replanner.gains`), window: their window
    (:attr:`Replanner.window`), candidates: the kinds of plan its judged replans made (:attr:`Replanner.candidates`),
    replan_physics_steps: the physics steps all the replans asked the simulator for (re-solves, identifications,
    judging; the machine-independent cost of replanning)."""

    x: np.ndarray
    u: np.ndarray
    sensordata: np.ndarray
    diverged: np.ndarray
    replans: np.ndarray
    kept: np.ndarray
    replan_seconds: list[float]
    gains: str = "feedback"
    window: int | None = None
    candidates: tuple[str, ...] = ("re-solve",)
    replan_physics_steps: int = 0


class _Simulations:
    """N continuous simulations stepped one control step at a time (one MjData each).

    As the compiled closed loop (:mod:`d2c.feedback_rollout`) runs them: reset,
    the start state set, the solver's warmstart carried from step to step, a
    MuJoCo warning stops a run (flagged diverged). Restarting every step from a
    saved full state instead would drop the warmstart, which changes the result
    wherever constraints are active (cart-pole at its rail limit, the swimmers'
    joint limits), so the noiseless episode would not be the nominal.
    """

    def __init__(self, system: MujocoSystem, full0: np.ndarray, n: int) -> None:
        import mujoco

        self._mj, self.system, self.model = mujoco, system, system.model
        self.datas = [mujoco.MjData(self.model) for _ in range(n)]
        self.full = np.repeat(np.asarray(full0, dtype=float)[None], n, axis=0)
        self.stopped = np.zeros(n, dtype=bool)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._spec = spec
        for d, f in zip(self.datas, self.full):
            mujoco.mj_resetData(self.model, d)
            mujoco.mj_setState(self.model, d, f, spec)

    def step(self, u: np.ndarray) -> None:
        """One control step of every run under controls u (N, nu)."""
        mj, m = self._mj, self.model
        for i, d in enumerate(self.datas):
            if self.stopped[i]:
                continue
            d.ctrl[:] = u[i]
            for _ in range(self.system.substeps):
                mj.mj_step(m, d)
            mj.mj_getState(m, d, self.full[i], self._spec)
            self.stopped[i] = bool(np.any(d.warning.number)) or not np.all(np.isfinite(self.full[i]))

    def sensors(self, u: np.ndarray) -> np.ndarray:
        """Sensors at the current states (N, nsensordata): as the compiled closed loop, from one more
        physics step under the last controls (MuJoCo evaluates sensors before integrating)."""
        out = np.empty((len(self.datas), self.model.nsensordata))
        for i, d in enumerate(self.datas):
            d.ctrl[:] = u[i]
            self._mj.mj_step(self.model, d)
            out[i] = d.sensordata
        return out


class Stopped(Exception):
    """:func:`run_episodes` was asked to stop (its ``stop`` event was set)."""


def run_episodes(replanner: Replanner, noise: np.ndarray, x0: np.ndarray | None = None,
                 stop: Any = None, on_step: Callable[[], Any] | None = None) -> Episodes:
    """Noisy episodes under the replanner, all runs in lockstep.

    ``stop``: a ``threading.Event``; when it is set, the episodes end at the next control
    step with :class:`Stopped` (another thread's way to interrupt them). ``on_step``: called
    after every control step of all runs (a progress display; it cannot change the episodes).

    noise: (N, steps, nu) already scaled (steps: the replanner's episode length, the task's horizon T
    unless ``ReplanOptions.steps``), added to every control before clipping
    (as in :func:`d2c.evaluate.evaluate`, so the same draws give the LQR's and
    the replanner's curves common random numbers). Each run is one continuous
    simulation, as in the LQR's evaluation: with no replan the episode is the
    LQR closed loop's, and with no noise the nominal, bit for bit.
    """
    rp, system = replanner, replanner.system
    n, horizon, _ = noise.shape
    if horizon != rp.steps:
        raise ValueError(f"the noise covers {horizon} control steps, the replanner's episodes {rp.steps} "
                         "(ReplanOptions.steps)")
    sims = _Simulations(system, system.full_state(rp.task.x0 if x0 is None else x0), n)
    xs = np.empty((n, horizon + 1, system.nq + system.nv))
    xs[:, 0] = system.state_of(sims.full)
    plans = [rp.initial_plan] * n
    replans = np.zeros(n, dtype=int)
    kept = np.zeros(n, dtype=int)
    seconds: list[float] = []
    physics = 0

    def add_physics(request: Any) -> None:
        nonlocal physics
        physics += physics_steps(request, system.substeps)

    us = np.empty((n, horizon, system.nu))
    for t in range(horizon):
        if stop is not None and stop.is_set():
            raise Stopped(f"stopped at control step {t}")
        x = xs[:, t]
        due = [i for i in range(n) if not sims.stopped[i] and rp.wants_replan(plans[i], t, x[i])]
        if due:
            t0 = time.perf_counter()
            new = serve_many(system, [counted(rp.replan_steps(plans[i], t, sims.full[i].copy(), run=i), add_physics)
                                      for i in due], errors="return")
            seconds.append((time.perf_counter() - t0) / len(due))
            for i, plan in zip(due, new):
                if isinstance(plan, Exception):  # a replan from a diverging state: keep the old plan
                    continue
                replans[i] += 1
                kept[i] += plan.start == t  # else the old plan, judged better
                plans[i] = plan
        u = us[:, t] = np.stack([rp.control(plans[i], t, x[i], noise[i, t]) for i in range(n)])
        sims.step(u)
        xs[:, t + 1] = system.state_of(sims.full)
        if on_step is not None:
            on_step()
    sens = sims.sensors(us[:, -1]) if horizon else np.empty((n, system.nsensordata))
    return Episodes(x=xs, u=us, sensordata=sens, diverged=sims.stopped.copy(), replans=replans,
                    kept=kept, replan_seconds=seconds, gains=rp.gains, window=rp.window,
                    candidates=rp.candidates, replan_physics_steps=physics)
