"""Task files: a TOML file that names a MuJoCo XML and says what to do with it.

The file holds exactly the task dictionary that :func:`d2c.task.build_task`
takes (the built-in tasks' ``CONFIG`` dicts are the same format), plus one key,
``model``: the path of the MuJoCo XML, relative to the task file. This module is
the thin layer around ``build_task``: parse the TOML, resolve and load the
model, and turn every failure into a one-line :class:`~d2c.task.TaskError`.

:func:`to_toml` writes a task dictionary back as TOML (used by
``d2c tasks --export``), so every built-in is also an example task file.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any

import mujoco

from d2c import tasks
from d2c.task import Task, TaskError, build_task, strip_cost_sensors

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def looks_like_path(arg: str) -> bool:
    """True if a task argument means a file rather than a built-in name."""
    return arg.endswith(".toml") or os.sep in arg or "/" in arg or Path(arg).is_file()


def read_config(path: str | Path) -> dict[str, Any]:
    """The parsed TOML of a task file (TaskError on a missing file or a syntax error)."""
    return read_toml(Path(path), "task file", TaskError, "check the path (or run 'd2c tasks' for the built-in names)")


def read_toml(path: Path, what: str, error: type[Exception], missing: str = "check the path") -> dict[str, Any]:
    """The parsed TOML of a d2c input file (task or sweep file); every failure is one ``error`` line."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{what} {path} not found; {missing}") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a directory; give the path of a .toml file") from None
    except OSError as exc:
        raise error(f"{what} {path} cannot be read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start}); save the {what} as UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # tomllib's message ends with "(at line L, column C)".
        raise error(f"{path}: TOML syntax error: {exc}; fix that line (see https://toml.io)") from None


def load_spec(path: Path, config: dict[str, Any]) -> mujoco.MjSpec:
    """The model spec a task file names (its includes resolve relative to the XML)."""
    model = config.get("model")
    if model is None:
        raise TaskError(f'{path}: no "model" key; add model = "your_model.xml" (a path relative to the task file)')
    if not isinstance(model, str) or not model:
        raise TaskError(f"{path}: model must be a file path string, got {model!r}")
    xml = (path.parent / Path(model).expanduser()).resolve()
    if not xml.is_file():
        raise TaskError(
            f"{path}: model file {xml} not found (model = {model!r} is relative to the task file); fix the model path"
        )
    try:
        spec = mujoco.MjSpec.from_file(os.fspath(xml))
    except Exception as exc:  # MuJoCo reports XML and schema errors as ValueError
        msg = " ".join(str(exc).split())
        raise TaskError(f"{path}: model {xml.name} does not load: {msg}; fix the model XML") from None
    # build_task compiles the spec's standalone XML text, which has no file of its
    # own to resolve mesh/texture/height-field files against: anchor their folders
    # at the XML's folder (absolute paths), as MuJoCo does when it loads the file.
    # Only when there are such files, so a file-free model's XML stays unchanged.
    if _uses_files(spec):
        spec.meshdir = os.fspath(xml.parent / spec.meshdir)
        spec.texturedir = os.fspath(xml.parent / spec.texturedir)
    return spec


def _uses_files(spec: mujoco.MjSpec) -> bool:
    for group in ("meshes", "hfields", "skins"):
        if any(getattr(a, "file", "") for a in getattr(spec, group, [])):
            return True
    return any(t.file or any(t.cubefiles) for t in spec.textures)


def load(path: str | Path) -> Task:
    """Build the Task a TOML task file describes."""
    path = Path(path)
    config = read_config(path)
    spec = load_spec(path, config)
    config = {k: v for k, v in config.items() if k != "model"}
    # The name defaults to the file name without its extension.
    return build_task(spec, config, name=path.stem, where=str(path))


def load_task(name_or_path: str) -> Task:
    """A built-in task by name (:func:`d2c.tasks.load`), or a TOML task file by path (:func:`load`)."""
    return load(name_or_path) if looks_like_path(name_or_path) else tasks.load(name_or_path)


# ------------------------------------------------------------------- writing
def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML task files hold finite numbers only, got {v}")
        return repr(v)  # shortest round-tripping form
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a task file")


def to_toml(config: dict[str, Any], model: str | None = None) -> str:
    """A task dictionary as TOML text (with ``model = ...`` first if given).

    Handles what task dictionaries hold: scalars, lists of scalars, tables, and
    ``cost.term`` as an array of tables. ``read_config(to_toml(c))`` equals c.
    """
    lines: list[str] = []
    top = dict(config)
    if model is not None:
        top = {"model": model, **{k: v for k, v in top.items() if k != "model"}}

    def emit(table: dict[str, Any], prefix: str) -> None:
        subs = []
        for k, v in table.items():
            if isinstance(v, dict) or (isinstance(v, list) and v and all(isinstance(x, dict) for x in v)):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {_value(v)}")
        for k, v in subs:
            name = f"{prefix}{k}"
            if isinstance(v, dict):
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name + ".")
            else:
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(item, name + ".")

    emit(top, "")
    return "\n".join(lines) + "\n"


def export_task(task: Task, model_file: str) -> tuple[str, str]:
    """(TOML text, standalone XML) of a task, e.g. a built-in one.

    The XML is the task's compiled model without d2c's cost sensors (loading the
    TOML adds them again), so ``load`` of the pair rebuilds the same Task. The
    TOML is the task's own dictionary (a built-in's ``CONFIG``), not a copy.
    """
    spec = mujoco.MjSpec.from_string(task.xml)
    strip_cost_sensors(spec)
    header = (
        f"# The built-in task {task.name!r} as a task file (written by 'd2c tasks --toml {task.name}').\n"
        f"# {model_file} is its model, edited and saved as one standalone MuJoCo XML.\n"
    )
    return header + to_toml(task.config, model=model_file), spec.to_xml()
