"""The sweep file, checked whole before anything runs, and the jobs it defines.

A sweep file is TOML::

    [grid]                  # every combination is one job
    task = ["pendulum", "my_task.toml"]   # built-in names or task files (relative to this file)
    method = ["ilqr", "gd"]               # default ["ilqr"]
    seed = [0, 1, 2]                      # default [0]
    [train]                 # `d2c train` options for every job
    threads = 1             # the job's CPUs (Ray num_cpus); default 1
    max_iterations = 200
    [evaluate]              # optional: `d2c evaluate` after each training
    noise = "0:1:0.25"
    runs = 50

The grid's keys are the job's identity (its run directory is
``runs/<task>-<method>-s<seed>``); a later grid key (e.g. the RL baselines'
``algo``) adds an axis and its own job kind without changing these. Every
mistake is one :class:`SweepError` line naming the file, the table and the key,
raised before Ray starts or any job runs.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from d2c import rundir, taskfile, tasks
from d2c.taskspec import close_matches
from d2c.train import METHODS, TrainConfig

GRID_KEYS = ("task", "method", "seed")
TABLES = ("grid", "train", "evaluate")
TRAIN_KEYS = ("threads", "max_iterations", "learning_rate", "id_samples", "id_sigma", "starts", "warm_start", "momentum",
              "checkpoint_seconds", "plot")
EVALUATE_KEYS = ("noise", "runs", "seed", "plot")
# `d2c train` flags that a sweep sets itself, with why.
_NOT_SWEEP_OPTIONS = {
    "resume": "the sweep resumes interrupted jobs by itself",
    "overwrite": "the sweep never replaces a finished job; use a new --out",
    "out": "run directories are DIR/runs/<task>-<method>-s<seed>",
    "quiet": "the sweep shows one progress bar over its jobs",
}


class SweepError(ValueError):
    """A sweep file or --out folder that cannot be used; the message says what to change."""


@dataclass(frozen=True)
class TaskRef:
    """One task of the grid, loaded once on the driver.

    ``arg`` is what ``d2c train`` takes (a built-in name or the task file's
    absolute path); ``xml``, ``config`` and ``name`` rebuild the task anywhere
    (:func:`d2c.task.build_task` of the standalone XML), and ``fingerprint``
    proves it is the same one (:func:`d2c.rundir.task_fingerprint`).
    """

    given: str
    arg: str
    name: str
    label: str
    xml: str
    config: dict[str, Any]
    fingerprint: str

    def payload(self) -> dict[str, Any]:
        """What travels to a worker: text only, never a compiled MjModel."""
        return {"arg": self.arg, "name": self.name, "xml": self.xml, "config": self.config,
                "fingerprint": self.fingerprint}


@dataclass
class TrainOptions:
    """The ``[train]`` table: ``d2c train`` options shared by every job."""

    threads: int = 1
    max_iterations: int | None = None
    learning_rate: float | None = None
    id_samples: int | None = None
    id_sigma: float | None = None
    starts: int | None = None
    warm_start: str = "auto"
    momentum: float | None = None
    checkpoint_seconds: float = 1.0
    plot: bool = False


@dataclass
class EvaluateOptions:
    """The ``[evaluate]`` table: ``d2c evaluate`` options (``noise`` as given, ``levels`` parsed)."""

    noise: str = "0:1:0.05"
    levels: list[float] = field(default_factory=list)
    runs: int = 100
    seed: int = 0
    plot: bool = False


@dataclass(frozen=True)
class Job:
    """One grid point: a task, a method, a seed."""

    task: TaskRef
    method: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task.label}-{self.method}-s{self.seed}"

    def config(self, train: TrainOptions) -> TrainConfig:
        # learning_rate is a gd option: `d2c train --method ilqr` refuses it, so the
        # other methods' jobs are those commands without it.
        # So is momentum an iLQR one: the gd jobs run without it.
        return TrainConfig(task=self.task.arg, method=self.method, seed=self.seed, threads=train.threads,
                           max_iterations=train.max_iterations, id_samples=train.id_samples,
                           id_sigma=train.id_sigma, learning_rate=train.learning_rate if self.method == "gd" else None,
                           starts=train.starts, warm_start=train.warm_start,
                           momentum=train.momentum if self.method != "gd" else None)

    def commands(self, train: TrainOptions, evaluate: EvaluateOptions | None, run: Path) -> list[str]:
        """The ``d2c train`` (and ``d2c evaluate``) command lines this job equals."""
        cfg = self.config(train)
        parts = ["d2c", "train", cfg.task, "--out", str(run), "--method", cfg.method, "--seed", str(cfg.seed),
                 "--threads", str(train.threads)]
        for key in ("max_iterations", "learning_rate", "id_samples", "id_sigma", "starts", "momentum"):
            if getattr(cfg, key) is not None:
                parts += ["--" + key.replace("_", "-"), str(getattr(cfg, key))]
        if cfg.warm_start != "auto":
            parts += ["--warm-start", cfg.warm_start]
        if train.checkpoint_seconds != 1.0:
            parts += ["--checkpoint-seconds", str(train.checkpoint_seconds)]
        out = [" ".join(parts + (["--plot"] if train.plot else []))]
        if evaluate is not None:
            out.append(f"d2c evaluate {run} --noise {evaluate.noise} --runs {evaluate.runs} --seed {evaluate.seed} "
                       f"--threads {train.threads}" + (" --plot" if evaluate.plot else ""))
        return out


@dataclass
class Sweep:
    path: Path
    tasks: list[TaskRef]
    methods: list[str]
    seeds: list[int]
    train: TrainOptions
    evaluate: EvaluateOptions | None

    @property
    def jobs(self) -> list[Job]:
        return [Job(t, m, s) for t, m, s in itertools.product(self.tasks, self.methods, self.seeds)]

    def to_json(self) -> dict[str, Any]:
        return {"sweep_file": str(self.path), "grid": {"task": [t.given for t in self.tasks], "method": self.methods,
                "seed": self.seeds}, "train": asdict(self.train),
                "evaluate": asdict(self.evaluate) if self.evaluate is not None else None}


# ------------------------------------------------------------------- reading
def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file; every task is loaded (so a bad one fails here)."""
    path = Path(path)
    raw = _read(path)
    where = str(path)
    for key in raw:
        if key in TABLES:
            if not isinstance(raw[key], dict):
                raise SweepError(f"{where}: {key} must be a table; write [{key}] on a line of its own")
        elif key in GRID_KEYS:
            raise SweepError(f"{where}: {key} belongs in the [grid] table; add a line [grid] above it")
        else:
            raise SweepError(f"{where}: unknown table {key!r}; {close_matches(key, list(TABLES))}")
    if "grid" not in raw:
        raise SweepError(f'{where}: no [grid] table; add [grid] with task = ["pendulum", ...]')
    grid = raw["grid"]
    _check_keys(grid, GRID_KEYS, f"{where}: [grid]")
    if "task" not in grid:
        raise SweepError(f'{where}: [grid] has no task list; add task = ["pendulum", ...]')
    methods = [_method(m, where) for m in _axis(grid, "method", ["ilqr"], str, where)]
    seeds = [_whole(s, f"{where}: [grid] seed", 0) for s in _axis(grid, "seed", [0], int, where)]
    train = _train(raw.get("train", {}), where)
    if train.learning_rate is not None and "gd" not in methods:
        raise SweepError(f'{where}: [train] learning_rate is a gd option; add "gd" to [grid] method or drop it')
    if train.momentum is not None and all(m == "gd" for m in methods):
        raise SweepError(f'{where}: [train] momentum is an iLQR option; add "ilqr" to [grid] method or drop it')
    evaluate = _evaluate(raw["evaluate"], where) if "evaluate" in raw else None
    refs = [_task(t, path.parent, where) for t in _axis(grid, "task", None, str, where)]
    seen: dict[str, TaskRef] = {}
    for ref in refs:
        other = seen.setdefault(ref.label, ref)
        if other is not ref:
            same = "the same task" if other.fingerprint == ref.fingerprint else "two different tasks"
            raise SweepError(f"{where}: [grid] task {other.given!r} and {ref.given!r} are {same} named "
                             f"{ref.label!r}; list it once, or give one of them another name "
                             "(name = ... in its task file)")
    sweep = Sweep(path=path, tasks=refs, methods=methods, seeds=seeds, train=train, evaluate=evaluate)
    from d2c.train import TrainError

    for job in sweep.jobs:  # what d2c train itself refuses (its own words), before any job runs
        try:
            job.config(train).check()
        except TrainError as exc:
            raise SweepError(f"{where}: job {job.name}: {exc}") from None
    return sweep


def _read(path: Path) -> dict[str, Any]:
    return taskfile.read_toml(path, "sweep file", SweepError)


def _check_keys(table: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in known:
            raise SweepError(f"{where}: unknown key {key!r}; {close_matches(key, list(known))}")


def _axis(grid: dict[str, Any], key: str, default: list | None, kind: type, where: str) -> list:
    values = grid.get(key, default)
    if not isinstance(values, list):
        values = [values]  # one value is a one-point axis
    if not values:
        raise SweepError(f"{where}: [grid] {key} is an empty list, so the grid has no jobs; list at least one {key}")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, kind):
            raise SweepError(f"{where}: [grid] {key} holds {v!r}; every {key} must be a "
                             + ("string" if kind is str else "whole number"))
    dup = next((v for i, v in enumerate(values) if v in values[:i]), None)
    if dup is not None:
        raise SweepError(f"{where}: [grid] {key} lists {dup!r} twice; list each once")
    return values


def _method(name: str, where: str) -> str:
    if name not in METHODS:
        raise SweepError(f"{where}: [grid] unknown method {name!r}; {close_matches(name, list(METHODS))}")
    return name


def _task(given: str, base: Path, where: str) -> TaskRef:
    if given.endswith(".toml") or "/" in given or os.sep in given:
        arg = os.path.abspath(base / Path(given).expanduser())
        task = taskfile.load(arg)  # a TaskError names the file and the fix
    else:
        names = tasks.names()
        if given not in names:
            raise SweepError(f"{where}: [grid] unknown task {given!r}; {close_matches(given, names)} "
                             "(or give a .toml task file, relative to the sweep file)")
        arg, task = given, tasks.load(given)
    label = re.sub(r"[^A-Za-z0-9._-]+", "_", task.name).strip("._") or "task"
    return TaskRef(given=given, arg=arg, name=task.name, label=label, xml=task.xml, config=task.config,
                   fingerprint=rundir.task_fingerprint(task))


def _whole(v: Any, where: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise SweepError(f"{where} must be a whole number >= {minimum}, got {v!r}")
    return v


def _number(v: Any, where: str, low: float, high: float = math.inf, low_open: bool = False) -> float:
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    if not ok or v > high or v < low or (low_open and v == low):
        rng = (f"in {'(' if low_open else '['}{low:g}, {high:g}]" if high < math.inf
               else (f"> {low:g}" if low_open else f">= {low:g}"))
        raise SweepError(f"{where} must be a number {rng}, got {v!r}")
    return float(v)


def _flag(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise SweepError(f"{where} must be true or false, got {v!r}")
    return v


def _train(table: dict[str, Any], where: str) -> TrainOptions:
    for key in table:
        if key in GRID_KEYS:
            raise SweepError(f"{where}: [train] {key} is a grid key; list it in [grid] ({key} = [...])")
        if key in _NOT_SWEEP_OPTIONS:
            raise SweepError(f"{where}: [train] {key} is not a sweep option ({_NOT_SWEEP_OPTIONS[key]}); drop it")
    _check_keys(table, TRAIN_KEYS, f"{where}: [train]")
    w = f"{where}: [train]"
    opts = TrainOptions()
    if "threads" in table:
        opts.threads = _whole(table["threads"], f"{w} threads", 1)
    for key in ("max_iterations", "id_samples"):
        if key in table:
            setattr(opts, key, _whole(table[key], f"{w} {key}", 1))
    if "learning_rate" in table:
        opts.learning_rate = _number(table["learning_rate"], f"{w} learning_rate", 0.0, 1.0, low_open=True)
    if "id_sigma" in table:
        opts.id_sigma = _number(table["id_sigma"], f"{w} id_sigma", 0.0, 1.0, low_open=True)
    if "starts" in table:
        opts.starts = _whole(table["starts"], f"{w} starts", 1)
    if "warm_start" in table:
        from d2c.starts import WARM_STARTS

        if table["warm_start"] not in WARM_STARTS:
            raise SweepError(f"{w} warm_start must be one of {', '.join(WARM_STARTS)}, got {table['warm_start']!r}")
        opts.warm_start = table["warm_start"]
    if "momentum" in table:
        opts.momentum = _number(table["momentum"], f"{w} momentum", 0.0, 100.0)
    if "checkpoint_seconds" in table:
        opts.checkpoint_seconds = _number(table["checkpoint_seconds"], f"{w} checkpoint_seconds", 0.0)
    if "plot" in table:
        opts.plot = _flag(table["plot"], f"{w} plot")
    return opts


def _evaluate(table: dict[str, Any], where: str) -> EvaluateOptions:
    from d2c.evaluate import parse_levels

    if "threads" in table:
        raise SweepError(f"{where}: [evaluate] threads: set threads once, in [train] (the job's CPUs for both)")
    _check_keys(table, EVALUATE_KEYS, f"{where}: [evaluate]")
    w = f"{where}: [evaluate]"
    opts = EvaluateOptions()
    noise = table.get("noise", opts.noise)
    if isinstance(noise, list) and noise:
        noise = ",".join(repr(_number(v, f"{w} noise level", 0.0)) for v in noise)
    if not isinstance(noise, str):
        raise SweepError(f'{w} noise must be "START:STOP:STEP" (e.g. "0:1:0.05") or a list of levels, got {noise!r}')
    try:
        opts.levels = [float(v) for v in parse_levels(noise)]
    except ValueError as exc:
        raise SweepError(f"{w} noise: {str(exc).replace('--noise ', '')}") from None
    opts.noise = noise
    if "runs" in table:
        opts.runs = _whole(table["runs"], f"{w} runs", 1)
    if "seed" in table:
        opts.seed = _whole(table["seed"], f"{w} seed", 0)
    if "plot" in table:
        opts.plot = _flag(table["plot"], f"{w} plot")
    return opts
