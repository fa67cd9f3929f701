"""The ``d2c`` command line: ``d2c tasks``, ``d2c train``, ``d2c evaluate``.

Every failure the user can fix ends in one line ``d2c: error: ...`` on stderr
and exit code 2 (no traceback); set D2C_DEBUG=1 to see the traceback.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

# One BLAS thread: the rollouts already use every core, and a multi-threaded
# OpenBLAS fighting them for 2 shared cores made a 240 x 240 QR 27x slower
# (0.14 s instead of 5 ms, measured). Set before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Decoupled Data-based Control (D2C) for MuJoCo models.")


def _fail(message: str, code: int = 2) -> "typer.Exit":
    typer.echo(f"d2c: error: {message}", err=True)
    return typer.Exit(code)


def _user_errors() -> tuple[type[BaseException], ...]:
    from d2c.identify import identify_ltv  # noqa: F401  (import errors surface here, not later)
    from d2c.policy import RunDirError
    from d2c.system import SimulationDiverged
    from d2c.task import TaskError
    from d2c.train import TrainError

    return (TaskError, RunDirError, TrainError, SimulationDiverged, ValueError, FileNotFoundError, PermissionError)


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
        from d2c.checkpoint import Interrupted

        if isinstance(exc, Interrupted):
            raise _fail(str(exc), code=130)
        known = isinstance(exc, _user_errors())
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if not known:
            msg = f"{type(exc).__name__}: {msg} (unexpected; rerun with D2C_DEBUG=1 for the traceback and report it)"
        raise _fail(msg)


def load_task(name_or_path: str):
    """A built-in task by name, or a TOML task file by path."""
    from d2c import taskfile, tasks

    if looks_like_task_file(name_or_path):
        return taskfile.load(name_or_path)
    return tasks.load(name_or_path)


def looks_like_task_file(arg: str) -> bool:
    from d2c import taskfile

    return taskfile.looks_like_path(arg)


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

            export.mkdir(parents=True, exist_ok=True)
            fileio.write_text(export / f"{toml}.xml", xml)
            fileio.write_text(export / f"{toml}.toml", text)
            typer.echo(f"-> {export / f'{toml}.toml'} (model {export / f'{toml}.xml'}); train it with "
                       f"'d2c train {export / f'{toml}.toml'} --out DIR'")
            return
        rows = []
        for name in tasks.names():
            t = tasks.load(name)
            rows.append((name, f"{t.model.nq + t.model.nv}/{t.nx}/{t.nu}", f"{t.horizon} x {t.control_dt:g} s",
                         str(t.substeps), f"[{t.control_low.min():g}, {t.control_high.max():g}]", t.description))
        head = ("task", "nx/dx/nu", "horizon", "substeps", "limits", "goal")
        widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
        for r in [head] + rows:
            typer.echo("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())

    _run(body)


@app.command("train")
def train_cmd(
    task: str = typer.Argument(..., help="Built-in task name (see 'd2c tasks') or path to a .toml task file."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write."),
    resume: bool = typer.Option(False, "--resume", help="Continue the interrupted run in --out from its checkpoint."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a finished (or unfinished) run in --out."),
    method: str = typer.Option("gd", help="Open-loop optimiser: gd (the paper's gradient descent)."),
    seed: int = typer.Option(0, help="Seed of every random number the run draws."),
    threads: Optional[int] = typer.Option(None, help="Rollout threads (default: all cores)."),
    max_iterations: Optional[int] = typer.Option(None, help="Open-loop iteration cap (default: the method's own)."),
    id_samples: Optional[int] = typer.Option(None, help="Perturbations per step for identification (default nx + nu)."),
    id_sigma: float = typer.Option(1e-6, help="Identification perturbation size."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Train a D2C policy: open loop, identification, LQR; write the run directory."""

    def body():
        from d2c.checkpoint import run
        from d2c.train import TrainConfig

        if threads is not None and threads < 1:
            raise ValueError(f"--threads must be >= 1, got {threads}")
        if max_iterations is not None and max_iterations < 1:
            raise ValueError(f"--max-iterations must be >= 1, got {max_iterations}")
        config = TrainConfig(task=task, method=method, seed=seed, threads=threads, max_iterations=max_iterations,
                             id_samples=id_samples, id_sigma=id_sigma)
        t = load_task(task)
        from tqdm import tqdm

        bars = []  # made at the first iteration, so a refused command prints its error line only

        def progress(it, cost, info):
            if not bars:
                bars.append(tqdm(desc=f"{t.name} [{method}]", unit="it", disable=quiet, file=sys.stderr,
                                 dynamic_ncols=True, initial=it - 1))
            bars[0].update(1)
            bars[0].set_postfix(cost=f"{cost:.6g}", refresh=False)

        try:
            result = run(t, config, out, resume=resume, overwrite=overwrite, callback=progress)
        finally:
            if bars:
                bars[0].close()
        s = result.summary
        typer.echo(
            f"{t.name}: cost {s['initial_cost']:.6g} -> {s['final_cost']:.6g}, terminal error {s['terminal_error']:.4g}, "
            f"open loop {s['open_loop_seconds']:.2f} s ({s['iterations']} it), closed loop {s['closed_loop_seconds']:.2f} s, "
            f"{s['rollouts']} rollouts -> {out}"
        )
        if s.get("diverged_rollouts") or s.get("mujoco_warnings"):
            typer.echo(
                f"note: {s.get('diverged_rollouts', 0)} rollouts diverged and were rejected "
                f"({s.get('mujoco_warnings', 0)} MuJoCo warnings, first: {s.get('first_mujoco_warning')})",
                err=True,
            )

    _run(body)


@app.command("evaluate")
def evaluate_cmd(
    run_dir: Path = typer.Argument(..., help="A run directory written by 'd2c train'."),
    noise: str = typer.Option("0:1:0.05", help="Noise levels START:STOP:STEP or a comma list (fractions of max |ubar|)."),
    runs: int = typer.Option(100, help="Monte-Carlo runs per level."),
    seed: int = typer.Option(0, help="Seed of the noise."),
    threads: Optional[int] = typer.Option(None, help="Rollout threads (default: all cores)."),
) -> None:
    """Terminal error vs process noise, closed loop and open loop; writes DIR/evaluation.json."""

    def body():
        import mujoco
        import numpy as np

        from d2c import fileio
        from d2c.evaluate import evaluate, parse_levels
        from d2c.policy import TASK_FILE, Policy, read_json
        from d2c.task import build_task

        if runs < 1:
            raise ValueError(f"--runs must be >= 1, got {runs}")
        levels = parse_levels(noise)
        policy = Policy.load(run_dir)
        info = read_json(run_dir / TASK_FILE)
        spec = mujoco.MjSpec.from_file(str(run_dir / "model.xml"))
        # The saved model already has the cost sensors; rebuild the cost on it without adding more.
        task = _task_from_run(run_dir, info, spec)
        from d2c.system import MujocoSystem

        with MujocoSystem(policy.model, policy.substeps, nthread=threads) as system:
            res = evaluate(system, policy, task.cost, np.asarray(info["x0"]), levels, runs, seed)
        fileio.write_json(run_dir / "evaluation.json", res)
        typer.echo(f"{'noise':>6}  {'closed loop mean':>16}  {'std':>9}  {'open loop mean':>14}  {'std':>9}")
        for e in res["levels"]:
            c, o = e["closed_loop"], e["open_loop"]
            fmt = lambda v: "diverged" if v is None else f"{v:.4g}"  # noqa: E731
            typer.echo(f"{e['noise']:>6.3g}  {fmt(c['mean']):>16}  {fmt(c['std']):>9}  {fmt(o['mean']):>14}  {fmt(o['std']):>9}")
        typer.echo(f"-> {run_dir / 'evaluation.json'}")

    _run(body)


def _task_from_run(run_dir: Path, info: dict, spec):
    """Rebuild the Task of a run from its task.json and model.xml."""
    from d2c.task import build_task

    config = dict(info["config"])
    # The cost sensors already in model.xml are stripped by build_task, which adds them once.
    return build_task(spec, config, where=str(run_dir / "task.json"))


# Typer (0.29) vendors its own click; find its UsageError through a public subclass.
_UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")


def main(argv: list[str] | None = None) -> None:
    """Entry point. Usage errors (unknown option, missing argument) are one line too."""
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
