"""The ``d2c`` command line: ``d2c tasks``, ``d2c train``, ``d2c evaluate``.

Every failure the user can fix ends in one line ``d2c: error: ...`` on stderr
and exit code 2 (no traceback); set D2C_DEBUG=1 to see the traceback.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable, Optional

# No BLAS thread variables (OPENBLAS_NUM_THREADS, ...) here: OpenBLAS reads them
# once, when numpy first loads it, so setting them would work only if nothing
# had imported numpy before this module. The BLAS work that fights the rollouts
# for the cores (identification and LQR: a 240 x 240 QR 27x slower with 2
# threads on 2 shared cores) runs in d2c.train under threadpool_limits(1), which
# acts on the loaded library; the rest of the CLI does no BLAS work worth a
# thread (evaluation and the line search run in a numba kernel, DDPG sets
# torch's threads itself).

import typer

from d2c import cli_guard

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Decoupled Data-based Control (D2C) for MuJoCo models.")
cli_guard.add_version_option(app)


def _fail(message: str, code: int = 2) -> "typer.Exit":
    typer.echo(f"d2c: error: {message}", err=True)
    return typer.Exit(code)


def _user_errors() -> tuple[type[BaseException], ...]:
    from d2c.checkpoint import CheckpointError
    from d2c.identify import identify_ltv  # noqa: F401  (import errors surface here, not later)
    from d2c.rundir import RunDirError
    from d2c.system import SimulationDiverged
    from d2c.task import TaskError
    from d2c.train import TrainError
    from d2c.baselines.common import MissingBaselines
    from d2c.render import RenderError
    from d2c._mjcapi import MujocoABIError

    return (MujocoABIError, TaskError, RunDirError, CheckpointError, TrainError, SimulationDiverged, ValueError, FileNotFoundError,
            PermissionError, MissingBaselines, RenderError, *cli_guard.user_errors())


def _run(fn, *args, **kwargs):
    """Call fn, turning user-facing errors into one-line messages."""
    try:
        return fn(*args, **kwargs)
    except typer.Exit:
        raise
    except KeyboardInterrupt:
        raise _fail("interrupted", code=130)
    except Exception as exc:
        if os.environ.get("D2C_DEBUG"):
            raise
        from d2c.train import Interrupted

        if isinstance(exc, Interrupted):
            raise _fail(str(exc), code=130)
        exc = cli_guard.as_write_error(exc)  # a refused write outside d2c.fileio, named by its file
        known = isinstance(exc, _user_errors())
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if not known:
            msg = f"{type(exc).__name__}: {msg} (unexpected; rerun with D2C_DEBUG=1 for the traceback and report it)"
        raise _fail(msg)


def _replan(mode: str | None, **options):
    """Checked ReplanOptions for ``--replan MODE`` (and its other options), or None without it."""
    if mode is None:
        if options.get("window") is not None:
            raise ValueError("--replan-window needs --replan MODE (it is a setting of the replanning controller)")
        if options.get("steps") is not None:
            raise ValueError("--steps needs --replan MODE (the trained policy covers the task's horizon only)")
        return None
    from d2c.replan import ReplanOptions

    window = options.get("window")
    if isinstance(window, str):  # the CLI's W|auto
        try:
            options["window"] = "auto" if window.strip().lower() == "auto" else int(window)
        except ValueError:
            raise ValueError(f"--replan-window must be a whole number >= 1 or auto, got {window!r}") from None
    replan = ReplanOptions(mode=mode, **options)
    replan.check()
    return replan


def _or_off(text: str, flag: str, parse: Callable[[str], Any], what: str) -> Any:
    """The value of an option that takes a number or 'off' (None)."""
    if text.strip().lower() == "off":
        return None
    try:
        return parse(text)
    except ValueError:
        raise ValueError(f"{flag} must be {what} or 'off', got {text!r}") from None


def _second_settle(text: str) -> int | None:
    return _or_off(text, "--replan-second-settle", int, "a whole number >= 0")


def _stop_z(text: str) -> float | None:
    return _or_off(text, "--replan-select-stop-z", float, "a number >= 0")


def _tolerance(text: str) -> float | None:
    return _or_off(text, "--replan-select-tolerance", float, "a number >= 0")


@app.command("tasks")
def tasks_cmd(
    toml: Optional[str] = typer.Option(None, "--toml", metavar="NAME", help="Print the built-in task NAME as a task file."),
    export: Optional[Path] = typer.Option(
        None, "--export", metavar="DIR", help="With --toml: write DIR/NAME.toml and its standalone model DIR/NAME.xml."
    ),
) -> None:
    """List the built-in tasks and their settings, or print one as a TOML task file."""

    def body():
        from d2c import tasks

        if export is not None and toml is None:
            raise ValueError("--export DIR needs --toml NAME (the built-in task to export)")
        if toml is not None:
            from d2c.taskfile import export_task

            text, xml = export_task(tasks.load(toml), f"{toml}.xml")
            if export is None:
                typer.echo(text, nl=False)
                return
            from d2c import fileio

            fileio.write_files(export, {f"{toml}.xml": xml, f"{toml}.toml": text})
            typer.echo(f"-> {export / f'{toml}.toml'} (model {export / f'{toml}.xml'}); train it with "
                       f"'d2c train {export / f'{toml}.toml'} --out DIR'")
            return
        for line in tasks.listing():
            typer.echo(line)

    _run(body)


@app.command("train")
def train_cmd(
    task: str = typer.Argument(..., help="Built-in task name (see 'd2c tasks') or path to a .toml task file."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write."),
    resume: bool = typer.Option(False, "--resume", help="Continue the interrupted run in --out from its checkpoint."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a finished (or unfinished) run in --out."),
    method: str = typer.Option(
        "ilqr",
        help="Open-loop optimiser: ilqr (model-free iLQR, A_t, B_t from rollouts), "
        "ilqr-model (iLQR on MuJoCo's finite-difference derivatives), gd (the paper's gradient descent).",
    ),
    seed: int = typer.Option(0, help="Seed of every random number the run draws."),
    threads: Optional[int] = typer.Option(None, help="Rollout threads (default: all cores)."),
    max_iterations: Optional[int] = typer.Option(
        None, help="Open-loop iteration cap (default: the method's own); in a race, per stage (the unwrapped stage 5x, at most 80; grow's shorter horizons keep 200)."),
    learning_rate: Optional[float] = typer.Option(None, help="gd only: Adam step, fraction of the control half-range (default 0.03)."),
    id_samples: Optional[int] = typer.Option(None, help="Perturbations per step for identification (default nx + nu)."),
    id_sigma: Optional[float] = typer.Option(
        None, help="Identification perturbation size (default: the method's own; see d2c.train.TrainConfig)."
    ),
    checkpoint_seconds: float = typer.Option(
        1.0, help="Rewrite DIR/checkpoint.npz after an iteration at most this often (0: after every iteration)."
    ),
    starts: Optional[int] = typer.Option(None, help="Initial control sequences raced side by side (default: a rule by task, docs/multistart.md; 1: one start)."),
    warm_start: str = typer.Option(
        "auto", help="Stage before the race: auto, none, unwrap (angle goals without the wrap first), cem (sampling), "
                     "grow (ever longer prefixes of the horizon first: unstable systems). "
                     "auto: unwrap on angle goals when racing, grow a single start whose iterations are cheap "
                     "(not with --starts 1), and cem when no start can take a step (a plateau)."),
    momentum: Optional[float] = typer.Option(
        None, help="iLQR only: also try this multiple of the last two iterations' control change as a "
                   "line-search candidate while the descent creeps, not in the warm stages (grow, unwrap) "
                   "(default 2; 0 turns it off; docs/design-ilqr.md)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    plot: bool = typer.Option(False, "--plot", help="Also draw the cost per iteration to DIR/cost.png."),
) -> None:
    """Train a D2C policy: open loop, identification, LQR; write the run directory."""

    def body():
        from d2c import rundir
        from d2c import starts as starts_mod  # the option `starts` holds the name
        from d2c.train import TrainConfig, train_to_dir

        if threads is not None and threads < 1:
            raise ValueError(f"--threads must be >= 1, got {threads}")
        if max_iterations is not None and max_iterations < 1:
            raise ValueError(f"--max-iterations must be >= 1, got {max_iterations}")
        if learning_rate is not None and not 0 < learning_rate <= 1:
            raise ValueError(f"--learning-rate must be in (0, 1], got {learning_rate}")
        if not checkpoint_seconds >= 0:
            raise ValueError(f"--checkpoint-seconds must be >= 0, got {checkpoint_seconds}")
        if learning_rate is not None and method != "gd":
            raise ValueError(f"--learning-rate is a gd option; add --method gd or drop it (method is {method})")
        config = TrainConfig(task=task, method=method, seed=seed, threads=threads, max_iterations=max_iterations, learning_rate=learning_rate,
                             id_samples=id_samples, id_sigma=id_sigma, starts=starts, warm_start=warm_start,
                             momentum=momentum)
        from d2c import taskfile

        t = taskfile.load_task(task)
        from tqdm import tqdm

        bars = []  # made at the first iteration, so a refused command prints its error line only

        def progress(it, cost, info):
            if not bars:
                bars.append(tqdm(desc=f"{t.name} [{method}]", unit="it", disable=quiet, file=sys.stderr,
                                 dynamic_ncols=True, initial=it - 1))
            bars[0].update(1)
            bars[0].set_postfix(cost=f"{cost:.6g}", refresh=False)

        try:
            with cli_guard.StopOnSigint() as sigint:
                result = train_to_dir(t, config, out, resume=resume, overwrite=overwrite, callback=progress,
                                      checkpoint_seconds=checkpoint_seconds, stop=lambda: sigint.requested)
        finally:
            if bars:
                bars[0].close()
        s = result.summary
        if plot:
            from d2c.plots import plot_cost_history

            plot_cost_history(s["cost_history"], rundir.cost_plot_path(out),
                              title=f"{t.name}: D2C open-loop cost ({method})")
            typer.echo(f"-> {rundir.cost_plot_path(out)}")
        race = f", best of {s['starts']} starts" if s.get("starts", 1) > 1 else ""
        warm = (s.get("race") or {}).get("warm_start") or {}
        if starts_mod.grew_start_0(warm) and s["race"]["winner"] == 0:  # the prefixes did most of the work
            race += f", after {warm['iterations']} on {len(warm['horizons'])} shorter horizons"
        typer.echo(
            f"{t.name}: cost {s['initial_cost']:.6g} -> {s['final_cost']:.6g}, terminal error {s['terminal_error']:.4g}, "
            f"open loop {s['open_loop_seconds']:.2f} s ({s['iterations']} it{race}), closed loop {s['closed_loop_seconds']:.2f} s, "
            f"{s['rollouts']} rollouts -> {out}"
        )
        if s.get("plateau_fallback"):
            was = "" if s.get("plateau_cost") is None else f" (cost {s['plateau_cost']:.6g})"
            typer.echo(f"note: the initial controls were a plateau{was}: no iLQR step lowered the cost, so a sampled "
                       f"warm start (--warm-start cem, {s['starts']} starts) took over", err=True)
        elif s.get("iterations") == 0 and s.get("converged"):
            typer.echo("note: the open loop did not move from its initial controls: along them the controls barely "
                       "change the cost; try --warm-start cem, a larger init_noise, or a cost term that leads there",
                       err=True)
        if s.get("diverged_rollouts") or s.get("mujoco_warnings"):
            typer.echo(
                f"note: {s.get('diverged_rollouts', 0)} rollouts diverged and were rejected "
                f"({s.get('mujoco_warnings', 0)} MuJoCo warnings, first: {s.get('first_mujoco_warning')})",
                err=True,
            )

    _run(cli_guard.locked(out, "wait for it or choose another --out", body))


@app.command("evaluate")
def evaluate_cmd(
    run_dir: Path = typer.Argument(..., help="A run directory written by 'd2c train'."),
    noise: str = typer.Option("0:1:0.05", help="Noise levels START:STOP:STEP or a comma list (fractions of max |ubar|)."),
    runs: int = typer.Option(100, help="Monte-Carlo runs per level."),
    seed: int = typer.Option(0, help="Seed of the noise."),
    threads: Optional[int] = typer.Option(None, help="Rollout threads (default: all cores)."),
    plot: bool = typer.Option(False, "--plot", help="Also draw the noise curves to DIR/noise.png."),
    replan: Optional[str] = typer.Option(None, "--replan", metavar="MODE",
                                         help="Add a replanning curve: threshold (replan when the state drifts) or always."),
    replan_threshold: float = typer.Option(1.0, help="--replan threshold: the LQR-weighted deviation sqrt(dx'P dx) that triggers a replan."),
    replan_iterations: int = typer.Option(3, help="Model-free iLQR iterations per replan."),
    replan_min_interval: int = typer.Option(1, help="Control steps at least between two replans of a run."),
    replan_select_samples: int = typer.Option(16, help="Keep a replan only if its mean cost over this many sampled noise sequences is below the current plan's (0: keep every replan)."),
    replan_select_stop_z: str = typer.Option("2", help="Judge a replan on the first half of those sequences when their paired cost difference is this many standard errors from zero, else on all ('off': always all)."),
    replan_select_tolerance: str = typer.Option("0.01", help="Also judge on the first half when every other plan is within this fraction of the cheapest's mean cost at that many standard errors: a choice between near-equal plans ('off': only a clear difference stops)."),
    replan_gains: str = typer.Option("auto", help="Feedback of a replanned plan: auto (per noise level, whichever of the two others gives the trained plan's closed loop the lower mean cost under the known noise), feedback (the LQR of the task's feedback weights, as the trained policy's) or cost (of the task cost's own expansion around it: stiffer)."),
    replan_window: Optional[str] = typer.Option(None, metavar="W|auto", help="Re-solve over the next W steps (a receding window, the task's terminal cost at its end) instead of the rest of the horizon; auto: per noise level, whichever of the rest of the horizon and a window of half of it re-solved every step does better in simulated noisy episodes."),
    replan_settle: int = typer.Option(1, help="With noise, re-solves that end at the deadline score the last N states before it with the terminal weights too: plans arrive N steps early and stay (0: the task's cost as it is)."),
    replan_extra_iterations: int = typer.Option(3, help="With noise, each re-solve also goes on for N more iterations, and the judgement keeps whichever of the two plans and the current one has the lowest sampled cost."),
    replan_second_settle: str = typer.Option("3", help="With noise, each replan also re-solves for a plan that arrives N steps before the deadline and stays, one more candidate of the judgement ('off': none; it costs a re-solve per replan)."),
    replan_candidates: str = typer.Option("all", help="Which of those plans (the extra iterations', the second re-solve's) a replan makes: all, or auto (per noise level, from the judgements of 8 simulated episodes: the ones whose absence would have cost more than 1 % of the judged cost)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (shown while replanning runs)."),
) -> None:
    """Terminal error vs process noise, closed loop, open loop (and replanning); writes DIR/evaluation.json."""

    def body():
        from d2c import fileio, rundir
        from d2c.evaluate import evaluate, parse_levels, table_lines
        from d2c.system import MujocoSystem

        if runs < 1:
            raise ValueError(f"--runs must be >= 1, got {runs}")
        levels = parse_levels(noise)
        options = _replan(replan, threshold=replan_threshold, iterations=replan_iterations,
                          min_interval=replan_min_interval, select_samples=replan_select_samples,
                          select_stop_z=_stop_z(replan_select_stop_z),
                          select_tolerance=_tolerance(replan_select_tolerance), gains=replan_gains, window=replan_window,
                          settle=replan_settle, extra_iterations=replan_extra_iterations,
                          second_settle=_second_settle(replan_second_settle), candidates=replan_candidates)
        policy, task, _ = rundir.load(run_dir)
        from tqdm import tqdm

        bars = []  # made at the first replanned step: the closed and open loops take a moment, replanning minutes

        def progress(done: int, total: int) -> None:
            if not bars:
                bars.append(tqdm(desc=f"{task.name} replanning", unit="step", total=total, disable=quiet,
                                 file=sys.stderr, dynamic_ncols=True, leave=False))
            bars[0].update(done - bars[0].n)

        try:
            with MujocoSystem(policy.model, policy.substeps, nthread=threads) as system:
                res = evaluate(system, policy, task.cost, task.x0, levels, runs, seed,
                               replan=None if options is None else (task, options), progress=progress)
        finally:
            if bars:
                bars[0].close()
        fileio.write_json(rundir.evaluation_path(run_dir), res)
        for line in table_lines(res):
            typer.echo(line)
        typer.echo(f"-> {rundir.evaluation_path(run_dir)}")
        if plot:
            from d2c.plots import noise_curve, plot_noise

            curves = {"D2C closed loop": noise_curve(res, "closed_loop"), "D2C open loop": noise_curve(res, "open_loop")}
            if options is not None:
                curves["D2C replanning"] = noise_curve(res, "replanning")
            plot_noise(curves, rundir.noise_plot_path(run_dir), title=f"{task.name}: terminal error vs process noise",
                       runs=runs)
            typer.echo(f"-> {rundir.noise_plot_path(run_dir)}")

    _run(cli_guard.locked(run_dir, "wait for it and run again", body))


@app.command("compare")
def compare_cmd(
    task: str = typer.Argument(..., help="Built-in task name (see 'd2c tasks') or path to a .toml task file."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for the comparison (created; RL runs are kept there)."),
    algos: str = typer.Option("ddpg,td3,sac", help="RL algorithms, a comma list of ddpg, td3, sac."),
    preset: str = typer.Option("tuned", help="RL settings: paper (the paper's DDPG) or tuned (rl-baselines3-zoo's)."),
    rl_steps: int = typer.Option(50_000, help="Env-step budget of every RL run (a rerun with more continues the runs)."),
    rl_steps_for: list[str] = typer.Option([], "--rl-steps-for", metavar="ALGO=N", help="Another env-step budget for one algorithm (repeatable), e.g. sac=100000."),
    rl_seeds: int = typer.Option(1, help="RL seeds per algorithm (0 .. N-1)."),
    rl_seconds: Optional[float] = typer.Option(None, help="Optional wall-clock cap per RL run (training seconds)."),
    rl_set: list[str] = typer.Option([], "--rl-set", metavar="KEY=VALUE", help="Change one RL setting of the preset (repeatable), e.g. gamma=0.99."),
    rl_jobs: Optional[int] = typer.Option(None, help="RL runs trained at once (default: one per core)."),
    retrain_rl: bool = typer.Option(False, "--retrain-rl", help="Discard saved RL runs and train them again."),
    retrain_d2c: bool = typer.Option(False, "--retrain-d2c", help="Train D2C again even if DIR holds its run with the same task and settings."),
    noise_runs: int = typer.Option(100, help="Monte-Carlo runs per noise level."),
    noise: str = typer.Option("0:1:0.05", help="Noise levels START:STOP:STEP or a comma list (fractions of max |ubar|)."),
    seed: int = typer.Option(0, help="Seed of D2C's training and of the noise."),
    threads: Optional[int] = typer.Option(None, help="Rollout threads for D2C and its noise runs (default: all cores)."),
    max_iterations: Optional[int] = typer.Option(None, help="D2C open-loop iteration cap (default: the method's own)."),
    replan: Optional[str] = typer.Option(None, "--replan", metavar="MODE", help="Add D2C's replanning curve (threshold or always)."),
    replan_window: Optional[str] = typer.Option(None, metavar="W|auto", help="With --replan: re-solve over the next W steps (a receding window), or auto, as in 'd2c evaluate'."),
) -> None:
    """Train D2C and RL baselines on TASK; write comparison.json, Fig. 1 and 2 (PNG) and table.md to DIR."""

    def body():
        from d2c.baselines.common import require_baselines
        from d2c.baselines.presets import parse_algo_steps, parse_algos, parse_setting
        from d2c.compare import CompareConfig, compare
        from d2c.evaluate import parse_levels

        require_baselines()
        if threads is not None and threads < 1:
            raise ValueError(f"--threads must be >= 1, got {threads}")
        config = CompareConfig(task=task, algos=parse_algos(algos), preset=preset, rl_steps=rl_steps,
                               rl_steps_for=dict(map(parse_algo_steps, rl_steps_for)),
                               rl_seconds=rl_seconds, rl_seeds=rl_seeds, rl_settings=dict(map(parse_setting, rl_set)),
                               rl_jobs=rl_jobs, retrain_rl=retrain_rl, retrain_d2c=retrain_d2c, levels=[float(v) for v in parse_levels(noise)],
                               noise_runs=noise_runs, seed=seed, threads=threads, d2c_max_iterations=max_iterations,
                               replan=_replan(replan, window=replan_window))
        rec = compare(config, out, log=lambda m: typer.echo(m, err=True))
        d = rec["d2c"]
        typer.echo(f"{rec['task']}: D2C {d['train_seconds']:.3g} s, terminal error {d['terminal_error']:.3g}; "
                   f"best RL: {rec['best_rl']} -> {out}")
        typer.echo((out / "table.md").read_text().rstrip())

    _run(cli_guard.locked(out, "wait for it or choose another --out", body))


@app.command("render")
def render_cmd(
    run_dir: Path = typer.Argument(..., help="A run directory written by 'd2c train' (or a 'd2c compare' directory)."),
    out: Path = typer.Option(..., "--out", "-o", help="Video file to write: FILE.gif or FILE.mp4."),
    noise: float = typer.Option(0.0, help="Process noise level (fraction of max |ubar|), as in 'd2c evaluate'."),
    seed: int = typer.Option(0, help="Seed of the noise."),
    camera: Optional[str] = typer.Option(None, help="Model camera name (default 'free': a free camera framing the whole motion, from above for position targets)."),
    width: int = typer.Option(480, help="Frame width in pixels."),
    height: int = typer.Option(360, help="Frame height in pixels."),
    nominal: Optional[bool] = typer.Option(None, "--nominal/--no-nominal", help="Draw the nominal trajectory as a ghost (default: when noise > 0)."),
    replan: Optional[str] = typer.Option(None, "--replan", metavar="MODE", help="Run the replanning controller (threshold or always), as in 'd2c evaluate --replan'."),
    replan_window: Optional[str] = typer.Option(None, metavar="W|auto", help="With --replan: re-solve over the next W steps (a receding window), or auto, as in 'd2c evaluate'."),
    steps: Optional[int] = typer.Option(None, metavar="N", help="Control steps to run (default: the task's horizon); past it needs --replan with --replan-window, whose plans then hold the task's goal."),
) -> None:
    """Render the policy's closed-loop rollout headless (MUJOCO_GL=egl) to a GIF or MP4."""

    def body():
        from d2c import rundir
        from d2c.compare import D2C_RUN
        from d2c.render import FORMATS, render_run

        if out.suffix.lower() not in FORMATS:
            raise ValueError(f"--out {out}: give a .gif or .mp4 file name")
        src = run_dir
        if not rundir.is_finished(run_dir) and rundir.is_finished(run_dir / D2C_RUN):
            src = run_dir / D2C_RUN  # a 'd2c compare' directory
        options = _replan(replan, window=replan_window, steps=steps)
        policy, t, _ = rundir.load(src)
        res = render_run(t, policy, out, noise=noise, seed=seed, camera=camera, width=width, height=height,
                         nominal=nominal, replan=options)
        typer.echo(f"{res['frames']} frames at {res['fps']:.3g} fps ({res['seconds']:.2f} s) -> {out}")

    _run(cli_guard.locked(run_dir, "wait for it and run again", body, shared=True))


@app.command("sweep")
def sweep_cmd(
    sweep_file: Path = typer.Argument(..., help="Sweep file (TOML): grid table (task, method, seed lists), train and evaluate tables."),
    out: Path = typer.Option(..., "--out", "-o", help="Sweep folder: runs/, sweep.json, sweep.md, noise figures."),
    address: Optional[str] = typer.Option(None, help="Ray cluster to run on (default: RAY_ADDRESS, else a local Ray)."),
    cpus: Optional[int] = typer.Option(None, help="CPUs of the local Ray instance (default: all cores)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Train (and evaluate) every task x method x seed as Ray jobs; rerun to resume (needs Ray: the distributed extra)."""
    from d2c.sweep.runner import main as sweep_main

    code = _run(sweep_main, sweep_file, out, address=address, cpus=cpus, quiet=quiet)
    if code:
        raise typer.Exit(code)


# Typer (0.29) vendors its own click; find its UsageError through a public subclass.
_UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")


def main(argv: list[str] | None = None) -> None:
    """Entry point. Usage errors (unknown option, missing argument) are one line too."""
    cli_guard.set_command(sys.argv[1:] if argv is None else list(argv))
    try:
        code = app(args=argv, standalone_mode=False)  # returns the code of a typer.Exit
    except _UsageError as exc:
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
            typer.echo(ctx.get_help())
            sys.exit(0)
        command = ctx.command_path if ctx is not None else "d2c"
        typer.echo(f"d2c: error: {exc.format_message()} (see '{command} --help')", err=True)
        sys.exit(2)
    except typer.Abort:
        typer.echo("d2c: error: aborted", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    if isinstance(code, int) and code:
        sys.exit(code)


if __name__ == "__main__":
    main()
