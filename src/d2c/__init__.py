"""d2c: Decoupled Data-based Control for MuJoCo models.

The pieces, each a small module:
- ``d2c.system``: the black-box simulator (batched rollouts, tangent-space states);
- ``d2c.task`` / ``d2c.tasks``: task definitions and the built-in registry;
- ``d2c.cost``: quadratic task costs;
- ``d2c.optimize``: open-loop optimisers (step 1);
- ``d2c.identify``: LTV identification, ``identify_ltv`` (step 2);
- ``d2c.lqr``: time-varying LQR, ``tvlqr`` (step 3);
- ``d2c.policy``: the closed-loop ``Policy`` and run-directory format;
- ``d2c.train`` / ``d2c.evaluate``: the pipeline and the noise evaluation.
"""

import importlib as _importlib

# Loaded on first access (PEP 562), so that importing d2c loads no simulator,
# compiles no kernel and leaves the process environment alone: each module
# brings in mujoco, numba, ... when it is itself imported.
_LAZY = {"identify_ltv": "d2c.identify", "tvlqr": "d2c.lqr", "Policy": "d2c.policy"}

__version__ = "0.1.0"
__all__ = ["identify_ltv", "tvlqr", "Policy", "__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(_importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'd2c' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
