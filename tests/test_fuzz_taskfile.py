"""Mutated task files through the real CLI: a finished run, or one `d2c: error:` line and nothing written.

Hypothesis mutates the README's pendulum task file: values swapped for other
types, NaN/Inf, huge and negative numbers, lists of the wrong length, keys
deleted or misspelt, tables replaced, the text cut short. Each example runs
``d2c train`` in this process (``d2c.cli.main``; a subprocess per example would
spend 1.5 s importing) for 2 iterations on the real simulator, and checks the
outcome: exit 0 with a complete run directory, or exit 2 with exactly one
``d2c: error:`` line, no traceback, no "unexpected", and no folder left behind.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import pytest
from conftest import PENDULUM_TOML, PENDULUM_XML

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from d2c import cli  # noqa: E402

# Each example's task file sits in its own folder below the shared model.
BASE = {**tomllib.loads(PENDULUM_TOML), "model": "../pendulum.xml"}
RUN_FILES = ["model.xml", "policy.npz", "summary.json", "task.json"]

# Values a mutation puts in place of another: other types, edge and absurd numbers.
NUMBERS = [0, 1, 3, -1, -5, 2**31, 2**63 - 1, -(2**63), 10**30, 0.0, -0.0, 0.5, 1e-300, 1e-9, 0.02, 0.06, 7.0, 1e30,
           1e308, -1e308, math.inf, -math.inf, math.nan]
OTHERS = ["", "x", "joint", "site", "hinge", "nose", "pendulum.xml", True, False, [], [1.0], [1.0, 2.0],
          [0.0, 0.0, 0.5], [math.nan], [math.inf], ["a"], [[1.0]], [{}], {}, {"kind": "joint"}, ["joint"]]
# Copied at every draw: a later mutation must not edit the shared list or table in place.
VALUES = st.sampled_from(NUMBERS + OTHERS).map(copy.deepcopy)
KEYS = st.sampled_from(["horizon", "kind", "name", "target", "qpos", "low", "Q", "terminal", "running", "bogus",
                        "control", "term", "init_noise", "velocity_terminal"])


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in doc.items())


def paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key/index path into a parsed document."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for k, v in items:
        out.append(prefix + (k,))
        out += paths(v, prefix + (k,))
    return out


def parent_of(doc: Any, path: tuple) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


@st.composite
def mutated(draw) -> str:
    """The text of a mutated task file."""
    doc = json.loads(json.dumps(BASE))
    for _ in range(draw(st.integers(1, 3))):
        where = paths(doc)
        if not where:
            break
        path = draw(st.sampled_from(where))
        node = parent_of(doc, path)
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "resize"]))
        if op == "replace":
            node[path[-1]] = draw(VALUES)
        elif op == "delete":
            del node[path[-1]]
        elif op == "add" and isinstance(node, dict):
            node[draw(KEYS)] = draw(VALUES)
        elif op == "resize" and isinstance(node[path[-1]], list):
            lst = node[path[-1]]
            node[path[-1]] = lst[: draw(st.integers(0, len(lst)))] + draw(st.lists(VALUES, max_size=2))
    text = to_toml(doc)
    if draw(st.integers(0, 9)) == 0:  # a file cut short
        text = text[: draw(st.integers(0, len(text)))]
    return text


@pytest.fixture(scope="module")
def workdir():
    d = Path(tempfile.mkdtemp(prefix="d2c-fuzz-"))
    (d / "pendulum.xml").write_text(PENDULUM_XML)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def run_cli(args: list[str]) -> int:
    try:
        cli.main(args)
    except SystemExit as exc:
        return 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    return 0


@settings(max_examples=300, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(text=mutated())
def test_mutated_task_file_finishes_or_fails_in_one_line(text: str, workdir: Path, capsys) -> None:
    case = Path(tempfile.mkdtemp(dir=workdir))
    try:
        (case / "task.toml").write_text(text)
        out = case / "run"
        code = run_cli(["train", str(case / "task.toml"), "--out", str(out), "-q", "--max-iterations", "2"])
        err = capsys.readouterr().err
        assert "Traceback" not in err, (text, err)
        if code == 0:
            assert sorted(p.name for p in out.iterdir()) == RUN_FILES, text
            assert "d2c: error" not in err
        else:
            assert code == 2, (code, text, err)
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("d2c: error: "), (text, err)
            assert "unexpected" not in lines[0], (text, lines[0])
            # never a partial folder, nor a lock file left beside it
            assert sorted(p.name for p in case.iterdir()) == ["task.toml"], (text, lines[0])
    finally:
        shutil.rmtree(case, ignore_errors=True)


def test_the_unmutated_file_trains(workdir: Path, capsys) -> None:
    """The base the mutations start from is a valid task (so a mutation is what fails)."""
    case = Path(tempfile.mkdtemp(dir=workdir))
    (case / "task.toml").write_text(to_toml(BASE))
    assert run_cli(["train", str(case / "task.toml"), "--out", str(case / "run"), "-q", "--max-iterations", "2"]) == 0
    assert sorted(p.name for p in (case / "run").iterdir()) == RUN_FILES
