"""iLQR with box control limits, model-free or with model derivatives, as a state machine.

``init(problem, u0, options, rng) -> ILQRState`` rolls out u0 and linearises
around it; ``step(problem, state, options) -> ILQRState`` is one iteration
(``state.done`` once it has converged or stopped). Notation of :mod:`d2c.lqr`.
One iteration around the nominal (xbar, ubar), cost J:

1. linearise: A_t, B_t for every t at once. ``derivatives="rollouts"`` (the
   ``ilqr`` method, model-free): one-control-step rollouts at every t
   (:func:`d2c.identify.plan_perturbations`, forward differences by default)
   and the least squares of :func:`d2c.identify.identify_ltv`.
   ``derivatives="model"`` (``ilqr-model``): MuJoCo's finite differences
   (:mod:`d2c.model_derivatives`), the model-based yardstick.
2. cost derivatives: analytic Gauss-Newton, :meth:`d2c.cost.Cost.derivatives`.
3. backward pass: :func:`d2c.lqr.ilqr_backward` (box-QP for the limits,
   Levenberg-Marquardt regularisation mu on Vxx).
4. line search (:mod:`d2c.optimize.line_search`): closed-loop rollouts
   u_t = clip(ubar_t + alpha k_t + K_t (x_t (-) xbar_t)) over a schedule of step
   sizes (and longer ones when the full step beat its prediction). If none is
   accepted, mu grows and 3-4 repeat on the same linearisation.
   After an accepted step mu shrinks if the step was long (alpha >= alpha_trusted)
   and grows if it was short (alpha < alpha_distrusted): the step the line search
   had to take says how far the quadratic model can be trusted (growth and shrink
   factors as in Tassa et al. 2012).

A candidate is accepted only once it is linearised too (its perturbed rollouts
may diverge near a stability edge; then the next best is tried), so the A_t,
B_t of a state are always those of its nominal: the closed loop reuses the
final ones, and checkpoints carry them.

Termination (every loop is bounded): converged when the predicted decrease of a
full step without regularisation (mu = 0; a small prediction with mu > 0 first
lowers mu), or the decrease achieved by a previous full step taken at mu = 0, is
below ``tol`` times J, or when J fell by less than ``tol`` per iteration on
average over the last ``stall_window`` iterations. Otherwise it stops at
``max_iterations`` or at mu > ``mu_max`` (no descent found). The reasons behind
these rules, with measurements, are in docs/design-ilqr.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Generator

import numpy as np

from d2c.identify import plan_perturbations
from d2c.lqr import BackwardPass, ilqr_backward
from d2c.model_derivatives import transition_jacobians
from d2c.optimize.line_search import Candidate, search
from d2c.optimize.problem import OneStep, OpenLoop, Problem, serve
from d2c.optimize.state import Counts, copy_rng, stage_iterations
from d2c.system import SimulationDiverged

DERIVATIVES = ("rollouts", "model")
# Regularisation decreases allowed per iteration when the predicted decrease is
# small (each halves mu or more; from 1e10 to 0 takes fewer than 20).
_MAX_RELAXATIONS = 30


@dataclass
class ILQROptions:
    """Settings of the iLQR optimiser.

    derivatives: ``rollouts`` (model-free identification) or ``model``.
    max_iterations: iteration cap (an iteration = one accepted step), per problem: each
        stage of a race gets its own (:func:`d2c.optimize.state.stage_iterations`).
    id_samples: perturbations per time step (default nx + nu, the fewest that
        determine A_t, B_t, less the model's ignorable coordinates; orthogonal directions
        make that exact).
    id_sigma: perturbation size (states; controls: times the half-range).
        Forward differences at 1e-7 are as accurate as central ones at 1e-6
        against ``mjd_transitionFD`` on the built-in tasks, for half the rollouts.
    id_central: central (True) or forward differences.
    id_structure: let the identification use what the model says about its dynamics
        (:func:`d2c.identify.plan_perturbations`' ``structure``): coordinates the dynamics cannot
        depend on are not perturbed, a base's rotation symmetry (a planar base's heading, a free base's
        turns in empty space) gives those columns from the others,
        and steps that provably restart exactly reuse the nominal's end state. False: the generic plan
        on every model (docs/design-ilqr.md).
    mu_init, mu_min, mu_max, mu_factor: the regularisation schedule.
    alphas: candidate step sizes, largest first.
    regularization: ``state`` (Vxx + mu I) or ``control`` (Quu + mu I).
    alpha_trusted, alpha_distrusted: accepted step sizes that shrink / grow mu.
    line_search_batch: step sizes rolled out together.
    line_search_bracket: roll out the next batch when the best accepted step is
        the batch's shortest (see :mod:`d2c.optimize.line_search`).
    accept_ratio: minimum ratio of actual to predicted decrease.
    expand_alphas, expand_ratio: step sizes beyond the full step, rolled out together when
        the full step won the line search and gained at least ``expand_ratio`` times its
        predicted decrease (() turns it off; see :mod:`d2c.optimize.line_search`).
    momentum: multiples of the two-iteration displacement ubar_k - ubar_{k-2}, rolled out
        with the line search's first batch after a step that was not a full step at mu = 0
        (() turns it off; see :mod:`d2c.optimize.line_search` and docs/design-ilqr.md,
        "Momentum along the zigzag").
    tol: relative decrease below which the optimiser has converged.
    stall_window: iterations over which an average relative decrease below
        ``tol`` also counts as converged (0: off).
    """

    derivatives: str = "rollouts"
    max_iterations: int = 200
    id_samples: int | None = None
    id_sigma: float = 1e-7
    id_central: bool = False
    id_structure: bool = True
    mu_init: float = 1e-3
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 2.0
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001)
    regularization: str = "state"
    alpha_trusted: float = 0.25
    alpha_distrusted: float = 0.2
    line_search_batch: int = 2
    line_search_bracket: bool = True
    accept_ratio: float = 0.1
    expand_alphas: tuple[float, ...] = (3.0, 10.0)
    expand_ratio: float = 1.5
    momentum: tuple[float, ...] = (2.0,)
    tol: float = 3e-4
    stall_window: int = 10


@dataclass
class ILQRState:
    """The complete state of an iLQR run after an iteration: its fields are the checkpoint.

    u (T, nu), x (T+1, nq+nv), full (T+1, nstate), sensordata (T+1, nsensordata):
    the current nominal, of cost ``cost``; A (T, nx, nx), B (T, nx, nu): its
    linearisation; mu, mu_delta: the regularisation and its growth factor;
    k_warm (T, nu): the last feedforward step (warm start of the box-QPs);
    history: cost after every iteration (history[0]: the initial nominal);
    last_decrease, last_alpha, last_mu: the last accepted step; predicted,
    clamped: the last backward pass; rollouts, physics_steps, diverged: work
    spent; u_back (k, T, nu), k <= 2: the controls of the last nominals before this one,
    oldest first (the momentum's memory; empty after init and rebase); rng: the generator
    of the perturbations; done, converged, message: whether and why it stopped.
    """

    iteration: int
    u: np.ndarray
    x: np.ndarray
    full: np.ndarray
    sensordata: np.ndarray
    cost: float
    A: np.ndarray
    B: np.ndarray
    mu: float
    mu_delta: float
    k_warm: np.ndarray
    history: list[float]
    last_decrease: float
    last_alpha: float
    last_mu: float
    predicted: float
    clamped: int
    rollouts: int
    physics_steps: int
    diverged: int
    u_back: np.ndarray
    rng: np.random.Generator
    done: bool = False
    converged: bool = False
    message: str = ""

    def counts(self) -> Counts:
        return Counts(self.rollouts, self.physics_steps, self.diverged)


State = ILQRState  # the protocol's name for it


def info(problem: Problem, state: ILQRState) -> dict[str, Any]:
    """What a progress callback reports about the last iteration."""
    return {"alpha": state.last_alpha, "mu": state.mu, "predicted": state.predicted, "clamped": state.clamped,
            "terminal_error": float(problem.cost.terminal_error(state.x[-1], state.sensordata[-1]))}


# ------------------------------------------------------------ linearisation
def linearise(problem: Problem, full: np.ndarray, u: np.ndarray, options: ILQROptions, rng: np.random.Generator,
              counts: Counts) -> Generator[Any, Any, tuple[np.ndarray, np.ndarray] | None]:
    """A_t, B_t of the nominal (full, u); None if its perturbed rollouts diverged. A generator (see problem.py)."""
    system = problem.system
    horizon, nu = u.shape
    if options.derivatives == "model":
        # counted as physics steps: the centred differences step every state
        # and control coordinate both ways, plus the nominal
        counts.physics_steps += horizon * system.substeps * (2 * (system.nx + nu) + 1)
        return transition_jacobians(system, full, u)
    plan = plan_perturbations(
        system, full, u, rng=rng, samples=options.id_samples, sigma_x=options.id_sigma,
        sigma_u=options.id_sigma * problem.half_range, control_low=problem.control_low,
        control_high=problem.control_high, central=options.id_central, structure=options.id_structure,
    )
    answer = yield OneStep(plan.starts, plan.controls)
    if answer.x_end is None:
        counts.diverged += answer.diverged
        return None
    counts.add(plan.rollouts, 1, system.substeps, sensors=False)
    return plan.identify(system, answer.x_end)


# ---------------------------------------------------------------- init/step
def init_steps(problem: Problem, u0: np.ndarray, options: ILQROptions,
               rng: np.random.Generator) -> Generator[Any, Any, ILQRState]:
    """The generator behind :func:`init`."""
    if options.derivatives not in DERIVATIVES:
        raise ValueError(f"unknown derivatives {options.derivatives!r}; use one of {DERIVATIVES}")
    rng = copy_rng(rng)
    counts = Counts()
    u = problem.clip(u0)
    out = yield OpenLoop(problem.x0, u[None])
    counts.add(1, problem.horizon, problem.system.substeps)
    if out.diverged[0]:
        raise ValueError("the initial controls make the simulation diverge; lower init_noise or the control limits")
    x, full, sens = out.x[0], out.full[0], out.sensordata[0]
    cost = float(problem.cost.total(x, u, sens))
    AB = yield from linearise(problem, full, u, options, rng, counts)
    if AB is None:
        raise SimulationDiverged("the perturbed rollouts around the initial controls diverge; lower init_noise or "
                                 "the control limits, or reduce the model timestep", count=counts.diverged)
    # No step yet: last_alpha = 0 keeps the full-step convergence test off, so
    # last_decrease is never read; it is finite so that a state that never
    # steps can still be checkpointed (a race checkpoints every start).
    return ILQRState(
        iteration=0, u=u, x=x, full=full, sensordata=sens, cost=cost, A=AB[0], B=AB[1], mu=options.mu_init,
        mu_delta=1.0, k_warm=np.zeros_like(u), history=[cost], last_decrease=0.0, last_alpha=0.0, last_mu=0.0,
        predicted=0.0, clamped=0, rollouts=counts.rollouts, physics_steps=counts.physics_steps,
        diverged=counts.diverged, u_back=np.zeros((0,) + u.shape), rng=rng,
    )


def init(problem: Problem, u0: np.ndarray, options: ILQROptions, rng: np.random.Generator) -> ILQRState:
    """The state at iteration 0: u0 (clipped) rolled out and linearised."""
    return serve(problem.system, init_steps(problem, u0, options, rng))


def _newton_step(state: ILQRState) -> bool:
    """Whether the last accepted step was a full step without regularisation (alpha >= 1 at mu = 0)."""
    return state.last_alpha >= 1.0 and state.last_mu == 0.0


def _stopped(state: ILQRState, options: ILQROptions) -> tuple[bool, str] | None:
    """(converged, message) if the run ends before another iteration, else None."""
    if stage_iterations(state) >= options.max_iterations:
        return False, "iteration cap reached"
    cost = state.cost
    # A full, unregularised step that gained less than tol: converged. With
    # mu > 0 a small gain only says the regularisation shortened the step;
    # the predicted-decrease test of the step then lowers mu first.
    if state.last_decrease < options.tol * abs(cost) and _newton_step(state):
        return True, f"relative cost decrease below {options.tol:g}"
    w, history = options.stall_window, state.history
    if w and len(history) > w and history[-1 - w] - cost < w * options.tol * abs(cost):
        return True, f"cost decrease below {options.tol:g} per iteration over {w} iterations"
    return None


def _grow(mu: float, delta: float, options: ILQROptions) -> tuple[float, float]:
    delta = max(options.mu_factor, delta * options.mu_factor)
    return max(options.mu_min, mu * delta), delta


def _shrink(mu: float, delta: float, options: ILQROptions) -> tuple[float, float]:
    delta = min(1.0 / options.mu_factor, delta / options.mu_factor)
    mu = mu * delta
    return (mu if mu >= options.mu_min else 0.0), delta


def _momentum(state: ILQRState, options: ILQROptions) -> np.ndarray | None:
    """The direction ubar_k - ubar_{k-2} of the momentum candidates, or None when there are none to roll out.

    Only after a step that was not a full step at mu = 0: there the line search's steps zigzag (consecutive
    steps point against each other, every other one the same way), and their two-step sum is the progress
    a longer step along it can take at once. A full step at mu = 0 is the Newton step, which the expansion
    extends instead.
    """
    if not options.momentum or state.u_back.shape[0] < 2 or _newton_step(state):
        return None
    return state.u - state.u_back[0]


def step_steps(problem: Problem, state: ILQRState, options: ILQROptions) -> Generator[Any, Any, ILQRState]:
    """The generator behind :func:`step`."""
    if state.done:
        return state
    stop = _stopped(state, options)
    if stop is not None:
        return dataclasses.replace(state, done=True, converged=stop[0], message=stop[1])
    rng, counts = copy_rng(state.rng), state.counts()
    cost, u = state.cost, state.u
    derivatives = problem.cost.derivatives(state.x, u, state.sensordata)
    du_low, du_high = problem.control_low - u, problem.control_high - u
    mu, delta = state.mu, state.mu_delta
    step: Candidate | None = None
    bp: BackwardPass | None = None
    predicted, relaxations = 0.0, 0
    # Bounded: every pass either grows mu (until mu_max) or, at most
    # _MAX_RELAXATIONS times, shrinks it (geometrically, to 0).
    while step is None:
        bp = ilqr_backward(state.A, state.B, *derivatives, None, mu, du_low, du_high, state.k_warm,
                           options.regularization)
        if bp.failed_at >= 0:
            mu, delta = _grow(mu, delta, options)
            if mu > options.mu_max:
                break
            continue
        predicted = -float(bp.expected.sum())
        if predicted < options.tol * abs(cost):
            # A small predicted decrease is convergence only without
            # regularisation: mu (B'B) can dwarf the cost curvature and
            # shrink the step to nothing (e.g. a motor with a huge gear).
            if mu > 0 and relaxations < _MAX_RELAXATIONS:
                relaxations += 1
                mu, delta = _shrink(mu, delta, options)
                continue
            break
        step = yield from search(problem, state, bp, options, counts,
                                 lambda f, v: linearise(problem, f, v, options, rng, counts),
                                 momentum=_momentum(state, options))
        if step is None:
            mu, delta = _grow(mu, delta, options)
            if mu > options.mu_max:
                break
    done = dict(rng=rng, rollouts=counts.rollouts, physics_steps=counts.physics_steps, diverged=counts.diverged)
    if step is None:
        if bp is not None and bp.failed_at < 0 and predicted < options.tol * abs(cost):
            return dataclasses.replace(state, **done, mu=mu, mu_delta=delta, done=True, converged=True,
                                       message=f"predicted decrease below {options.tol:g} of the cost")
        return dataclasses.replace(state, **done, mu=mu, mu_delta=delta, done=True,
                                   message=f"no descent step found with regularisation up to {options.mu_max:g}")
    last_mu = mu
    if step.alpha >= options.alpha_trusted:
        mu, delta = _shrink(mu, delta, options)
    elif step.alpha < options.alpha_distrusted:
        mu, delta = _grow(mu, delta, options)
    return dataclasses.replace(
        state, **done, iteration=state.iteration + 1, u=step.u, x=step.x, full=step.full, sensordata=step.sensordata,
        cost=step.cost, A=step.A, B=step.B, mu=mu, mu_delta=delta, k_warm=bp.k, history=state.history + [step.cost],
        u_back=np.concatenate([state.u_back, state.u[None]])[-2:],
        last_decrease=cost - step.cost, last_alpha=step.alpha, last_mu=last_mu, predicted=predicted,
        clamped=bp.clamped,
    )


def rebase(problem: Problem, state: ILQRState, options: ILQROptions) -> ILQRState:
    """``state``'s nominal as the start of a run on ``problem`` (the same dynamics and start, another cost).

    The trajectory and its linearisation carry over (they do not depend on the
    cost); the cost, the history and the convergence tests start afresh, and the
    regularisation starts again from mu_init. No rollouts.
    """
    cost = float(problem.cost.total(state.x, state.u, state.sensordata))
    return dataclasses.replace(
        state, cost=cost, history=[cost], mu=options.mu_init, mu_delta=1.0, last_decrease=0.0, last_alpha=0.0,
        last_mu=0.0, predicted=0.0, u_back=state.u_back[:0], done=False, converged=False, message="",
    )


def step(problem: Problem, state: ILQRState, options: ILQROptions) -> ILQRState:
    """One iteration from ``state`` (a new state; ``state`` is left as it was)."""
    return serve(problem.system, step_steps(problem, state, options))



