"""Access to the DeepMind Control Suite model files, without importing the suite's
environments (which would pull in rendering back-ends)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import mujoco


def suite_dir() -> Path:
    spec = importlib.util.find_spec("dm_control")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("dm_control is not installed; pip install dm_control")
    return Path(spec.submodule_search_locations[0]) / "suite"


def load_spec(filename: str) -> mujoco.MjSpec:
    """MjSpec of a Control Suite XML (its ./common includes resolve from the suite dir)."""
    return mujoco.MjSpec.from_file(os.fspath(suite_dir() / filename))


def set_ctrlrange(spec: mujoco.MjSpec, low: float, high: float, gear: float | None = None) -> None:
    for act in spec.actuators:
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [low, high]
        if gear is not None:
            act.gear[0] = gear
