"""MuJoCo's C API for compiled (numba) code: the one module that knows it.

The Python bindings expose, for interoperation, the raw addresses of an
``mjModel`` / ``mjData`` (``MjModel._address``, ``MjData._address``) and numpy
views onto an ``mjData``'s own memory (``sensordata``, ``warning.number``).
Compiled code calls MuJoCo's public C functions (declared below) of the very
``libmujoco`` the bindings loaded, on those addresses, and reads the memory
behind those views. This relies on a few facts about the installed mujoco that
its Python API does not promise; :func:`load` checks them on a real ``MjData``
the first time compiled code is about to run, and raises :class:`MujocoABIError`
(one line: the mujoco version and what to do) if one does not hold.

Nothing here runs at import: importing this module only declares the C
functions' types (numba objects, no library loaded). :func:`load` loads the
library's symbols for numba and returns the version-dependent values compiled
code takes as arguments, never as globals (numba freezes a global's value into
its on-disk cache).
"""

from __future__ import annotations

import ctypes
import functools
import os
from dataclasses import dataclass

import mujoco
import numpy as np
from llvmlite import binding as _llvm
from numba import types

from d2c import _mjguard

TESTED_MUJOCO = "4.0.1"  # the mujoco d2c's compiled code was written against; the fix offered on a mismatch

_ptr = types.uintp
# (mj_step itself is called only through d2c._mjguard's trampoline, which survives a MuJoCo error)
mj_resetData = types.ExternalFunction("mj_resetData", types.void(_ptr, _ptr))
mj_setState = types.ExternalFunction("mj_setState", types.void(_ptr, _ptr, types.voidptr, types.intc))
mj_getState = types.ExternalFunction("mj_getState", types.void(_ptr, _ptr, types.voidptr, types.intc))
# (destination, source address, n): the source is an MjData's sensordata, known by address
mju_copy = types.ExternalFunction("mju_copy", types.void(types.voidptr, _ptr, types.intc))
# (destination, source address, bytes): reads an MjData's warning counters
memcpy = types.ExternalFunction("memcpy", types.voidptr(types.voidptr, _ptr, types.uintp))
mj_differentiatePos = types.ExternalFunction(
    "mj_differentiatePos", types.void(_ptr, types.voidptr, types.double, types.voidptr, types.voidptr)
)
mj_integratePos = types.ExternalFunction("mj_integratePos", types.void(_ptr, types.voidptr, types.voidptr, types.double))


class MujocoABIError(RuntimeError):
    """The installed mujoco does not have the layout d2c's compiled rollouts read."""


@dataclass(frozen=True)
class CApi:
    """What compiled code needs to know about the installed mujoco.

    version: the bindings' and the library's version, the key of the compiled
        kernels' on-disk cache (see :func:`d2c.feedback_rollout`).
    full, ctrl: the ``mjtState`` specs of a full physics state and of the controls.
    warning_bytes: size of ``mjData.warning`` (mjNWARNING x {int lastinfo, int number}).
    """

    version: str
    full: int
    ctrl: int
    warning_bytes: int


def _fail(problem: str) -> MujocoABIError:
    return MujocoABIError(
        f"d2c's compiled rollouts do not fit the installed mujoco {mujoco.__version__}: {problem}; "
        f"pin mujoco=={TESTED_MUJOCO} (the version d2c was written against) or update d2c"
    )


def library_path() -> str:
    """The bindings' own libmujoco, so compiled code runs on the very mjModel/mjData
    objects (passed by their raw addresses) the Python side holds."""
    folder = os.path.dirname(mujoco.__file__)
    names = [f for f in os.listdir(folder) if f.startswith("libmujoco.") or f == "mujoco.dll"]
    if not names:
        raise _fail(f"no libmujoco shared library next to the bindings in {folder} (reinstall mujoco)")
    return os.path.join(folder, sorted(names)[0])


def _probe_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="j"/><geom size="0.1"/></body></worldbody>'
        '<sensor><jointpos joint="j"/></sensor></mujoco>'
    )


def layout_problems(model: mujoco.MjModel, data: mujoco.MjData) -> list[str]:
    """What differs, on these real objects, from the layout compiled code relies on (empty: all holds)."""
    problems = []
    for name, obj in (("MjModel", model), ("MjData", data)):
        address = getattr(obj, "_address", None)
        if not isinstance(address, int) or address == 0:
            problems.append(f"{name}._address is {address!r}, not the struct's address")
    nwarning = int(mujoco.mjtWarning.mjNWARNING)
    number, lastinfo = data.warning.number, data.warning.lastinfo
    if (len(data.warning), number.dtype, number.strides, number.flags.owndata) != (nwarning, np.int32, (8,), False) \
            or number.ctypes.data - lastinfo.ctypes.data != 4:
        problems.append(f"mjData.warning is not {nwarning} x {{int lastinfo, int number}} in mjData's memory")
    else:
        # Read the counters the way compiled code does (2 * mjNWARNING ints from the
        # first lastinfo) after writing distinct values through the bindings.
        written = np.arange(2 * nwarning, dtype=np.int32) + 100
        lastinfo[:], number[:] = written[0::2], written[1::2]
        raw = np.ctypeslib.as_array((ctypes.c_int32 * (2 * nwarning)).from_address(lastinfo.ctypes.data))
        if not np.array_equal(raw, written):
            problems.append("mjData.warning's {lastinfo, number} pairs are not where the bindings' views say")
        mujoco.mj_resetData(model, data)
    sensordata = data.sensordata
    # (checked only where there are sensors: the kernel reads no empty sensordata)
    if model.nsensordata and (sensordata.dtype != np.float64 or not sensordata.flags.c_contiguous
                              or sensordata.flags.owndata or sensordata.ctypes.data != data.sensordata.ctypes.data):
        problems.append("mjData.sensordata is not a fixed view of mjtNum = double in mjData's memory")
    return problems


def cache_key() -> str:
    """The installed mujoco as compiled code is keyed on: the bindings' version / the library's (``CApi.version``)."""
    return f"{mujoco.__version__}/{mujoco.mj_versionString()}"


@functools.cache
def load() -> CApi:
    """Check the layout on a real MjData, make libmujoco's symbols (and the guarded
    ``mj_step`` of :mod:`d2c._mjguard`) known to numba (once per process) and
    return the values compiled code takes as arguments.

    Raises:
        MujocoABIError: the installed mujoco differs from what compiled code reads.
    """
    path = library_path()
    library = ctypes.CDLL(path)  # the bindings loaded it already: the same handle
    library.mj_versionString.restype = ctypes.c_char_p
    core = library.mj_versionString().decode()
    if core != mujoco.mj_versionString():
        raise _fail(f"{path} is mujoco {core}, the bindings' core is {mujoco.mj_versionString()} (reinstall mujoco)")
    model = _probe_model()
    problems = layout_problems(model, mujoco.MjData(model))
    missing = _mjguard.missing_symbols(library)
    if missing:
        problems.append(f"libmujoco lacks {', '.join(missing)} (the error hook of d2c's guarded mj_step)")
    if problems:
        raise _fail("; ".join(problems))
    _llvm.load_library_permanently(path)
    _mjguard.install()  # needs libmujoco's symbols loaded for LLVM (just above)
    return CApi(
        version=cache_key(),
        full=int(mujoco.mjtState.mjSTATE_FULLPHYSICS),
        ctrl=int(mujoco.mjtState.mjSTATE_CTRL),
        warning_bytes=8 * int(mujoco.mjtWarning.mjNWARNING),
    )


def address(obj: mujoco.MjModel | mujoco.MjData) -> np.uintp:
    """The raw address of an mjModel or mjData, for compiled code."""
    return np.uintp(obj._address)


def data_addresses(datas: list[mujoco.MjData]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n,) uintp addresses of each MjData, of its sensordata and of its warning
    counters (fixed for an MjData's lifetime).

    The counters' address is that of the first ``lastinfo``: the kernel copies
    the whole {lastinfo, number} array (a warning raised sets both ints of its
    pair, so any nonzero int means one was).
    """
    return (
        np.array([d._address for d in datas], dtype=np.uintp),
        np.array([d.sensordata.ctypes.data for d in datas], dtype=np.uintp),
        np.array([d.warning.lastinfo.ctypes.data for d in datas], dtype=np.uintp),
    )
