"""``mj_step`` for compiled code that survives a MuJoCo *error* (``mju_error``).

MuJoCo reports an error (e.g. "mj_stackAlloc: out of memory") through the
thread's log handler, and its callers assume the handler does not return: in
mujoco 4.0.1 ``mju_error`` simply returns if the handler does, and the function
that raised it (``mj_stackAlloc``, ...) carries on with the bad state, so a
returning handler is no fix. With no handler of its own on a thread (numba's
worker threads have none), MuJoCo's default handler prints the message and
calls ``exit(1)``: the whole process ends mid-training, no message of d2c's,
no cleanup. The Python bindings avoid both by ``setjmp`` before every call and
a thread-local handler that ``longjmp``-s back (their ``InterceptMjErrors``);
a numba kernel cannot do that itself (LLVM must treat a ``setjmp`` caller
specially, and numba's code keeps values in registers across calls).

So this module does what the bindings do, in a few lines of LLVM IR compiled
with llvmlite (already numba's dependency; no C compiler needed):
``d2c_mj_step_guarded(m, d, nstep, message)`` installs a thread-local handler,
``setjmp``-s, runs ``mj_step`` nstep times and returns 0; on an error the
handler writes MuJoCo's message ("func: subject", as the bindings word it) into
``message`` (``MESSAGE_BYTES``) and ``longjmp``-s back, and the call returns 1.
The jump skips only MuJoCo's own C frames (as the bindings' does), never a
numba frame. The mjData is then mid-step: the caller must not step it again
before ``mj_resetData``. Warnings and other messages go on to the handler that
would have had them (the thread's previous one or the global one), so
:class:`d2c.mjwarnings.MujocoWarnings` still counts them. The handler finds its
``jmp_buf`` through a pthread key (one per process), not an LLVM thread-local,
which llvmlite's JIT does not support everywhere.

The thread-local handler slot (``_mjPRIVATE_setTlsLogHandler``,
``_mjPRIVATE_getGlobalLogHandler``) is MuJoCo's private interface for its
bindings; :func:`d2c._mjcapi.load` checks both exist. Without pthreads
(Windows), or with an llvmlite whose LLVM predates opaque pointers (LLVM 14,
numba 0.60), the same symbol is an unguarded loop of ``mj_step`` (an error
still ends the process there; ``guarded`` says which one was built).
"""

from __future__ import annotations

import ctypes
import sys

from llvmlite import binding as _llvm
from numba import types

SYMBOL = "d2c_mj_step_guarded"
MESSAGE_BYTES = 1024  # MuJoCo's own subject buffer (mjLogMessage.subject) is 1024
# (m, d, nstep, message buffer) -> 0 done, 1 MuJoCo raised an error (message written)
mj_step_guarded = types.ExternalFunction(SYMBOL, types.intc(types.uintp, types.uintp, types.int64, types.voidptr))
PRIVATE = ("_mjPRIVATE_setTlsLogHandler", "_mjPRIVATE_getGlobalLogHandler")


class _LogMessage(ctypes.Structure):
    """mjLogMessage of mujoco/mjtype.h (4.0.1): only its layout is used, for the offsets below."""

    _fields_ = [("level", ctypes.c_int), ("topic", ctypes.c_int), ("subject", ctypes.c_char * 1024),
                ("body", ctypes.c_char_p), ("func", ctypes.c_char_p), ("file", ctypes.c_char_p),
                ("line", ctypes.c_int), ("timestamp", ctypes.c_bool)]


_MJLOG_ERROR = 3  # mjtLogLevel.mjLOG_ERROR

_HEADER = """
declare void @mj_step(ptr, ptr)
declare ptr @_mjPRIVATE_setTlsLogHandler(ptr)
declare ptr @_mjPRIVATE_getGlobalLogHandler()
declare ptr @pthread_getspecific({key})
declare i32 @pthread_setspecific({key}, ptr)
declare i32 @_setjmp(ptr) returns_twice
declare void @_longjmp(ptr, i32) noreturn
declare i32 @snprintf(ptr, i64, ptr, ...)
@with_func = private unnamed_addr constant [7 x i8] c"%s: %s\\00"
@plain = private unnamed_addr constant [3 x i8] c"%s\\00"
; jmp_buf (512 bytes: glibc x86-64 needs 200, aarch64 312, macOS 196), message, forward-to handler
%ctx = type {{ [64 x i64], ptr, ptr }}
"""

_HANDLER = """
define void @d2c_guard_handler(ptr %msg) {{
entry:
  %ctx = call ptr @pthread_getspecific({key} {keyval})
  %level = load i32, ptr %msg
  %is_error = icmp eq i32 %level, {error}
  br i1 %is_error, label %error, label %forward
forward:
  %fwd_at = getelementptr %ctx, ptr %ctx, i32 0, i32 2
  %fwd = load ptr, ptr %fwd_at
  %has_fwd = icmp ne ptr %fwd, null
  br i1 %has_fwd, label %call_fwd, label %done
call_fwd:
  call void %fwd(ptr %msg)
  br label %done
done:
  ret void
error:
  %out_at = getelementptr %ctx, ptr %ctx, i32 0, i32 1
  %out = load ptr, ptr %out_at
  %subject = getelementptr i8, ptr %msg, i64 {subject}
  %func_at = getelementptr i8, ptr %msg, i64 {func}
  %func = load ptr, ptr %func_at
  %has_func = icmp ne ptr %func, null
  br i1 %has_func, label %named, label %unnamed
named:
  call i32 (ptr, i64, ptr, ...) @snprintf(ptr %out, i64 {size}, ptr @with_func, ptr %func, ptr %subject)
  br label %jump
unnamed:
  call i32 (ptr, i64, ptr, ...) @snprintf(ptr %out, i64 {size}, ptr @plain, ptr %subject)
  br label %jump
jump:
  call void @_longjmp(ptr %ctx, i32 1)
  unreachable
}}

define i32 @{symbol}(i64 %m, i64 %d, i64 %nstep, ptr %message) {{
entry:
  %ctx = alloca %ctx, align 16
  %mp = inttoptr i64 %m to ptr
  %dp = inttoptr i64 %d to ptr
  %out_at = getelementptr %ctx, ptr %ctx, i32 0, i32 1
  store ptr %message, ptr %out_at
  %prev = call ptr @_mjPRIVATE_setTlsLogHandler(ptr @d2c_guard_handler)
  %global = call ptr @_mjPRIVATE_getGlobalLogHandler()
  %has_prev = icmp ne ptr %prev, null
  %fwd = select i1 %has_prev, ptr %prev, ptr %global
  %fwd_at = getelementptr %ctx, ptr %ctx, i32 0, i32 2
  store ptr %fwd, ptr %fwd_at
  %prev_ctx = call ptr @pthread_getspecific({key} {keyval})
  call i32 @pthread_setspecific({key} {keyval}, ptr %ctx)
  %jumped = call i32 @_setjmp(ptr %ctx) returns_twice
  %first = icmp eq i32 %jumped, 0
  br i1 %first, label %head, label %finish
head:
  %i = phi i64 [ 0, %entry ], [ %next, %body ]
  %more = icmp slt i64 %i, %nstep
  br i1 %more, label %body, label %finish
body:
  call void @mj_step(ptr %mp, ptr %dp)
  %next = add i64 %i, 1
  br label %head
finish:
  %failed = phi i32 [ 1, %entry ], [ 0, %head ]
  call i32 @pthread_setspecific({key} {keyval}, ptr %prev_ctx)
  call ptr @_mjPRIVATE_setTlsLogHandler(ptr %prev)
  ret i32 %failed
}}
"""

# No pointer types at all (addresses as i64, as the guarded one passes them in the same
# registers): parses on any LLVM, also one whose IR still has typed pointers (before LLVM 15).
_UNGUARDED = """
declare void @mj_step(i64, i64)
define i32 @{symbol}(i64 %m, i64 %d, i64 %nstep, i64 %message) {{
entry:
  br label %head
head:
  %i = phi i64 [ 0, %entry ], [ %next, %body ]
  %more = icmp slt i64 %i, %nstep
  br i1 %more, label %body, label %done
body:
  call void @mj_step(i64 %m, i64 %d)
  %next = add i64 %i, 1
  br label %head
done:
  ret i32 0
}}
"""

_engine = None  # the compiled trampoline lives as long as the process
# Where the guard can work at all (pthreads, setjmp); ``guarded`` says whether it was built.
GUARDED = sys.platform.startswith("linux") or sys.platform == "darwin"
guarded = False


def _pthread_key() -> tuple[str, int]:
    """(LLVM type, value) of a new pthread key (pthread_key_t: unsigned int on Linux, unsigned long on macOS)."""
    ctype = ctypes.c_ulong if sys.platform == "darwin" else ctypes.c_uint
    key = ctype()
    libc = ctypes.CDLL(None)
    if libc.pthread_key_create(ctypes.byref(key), None) != 0:
        raise OSError("pthread_key_create failed (too many thread-specific keys in this process)")
    return f"i{8 * ctypes.sizeof(ctype)}", key.value


def ir(guard: bool = GUARDED) -> str:
    """The trampoline's LLVM IR, guarded (with a new pthread key) or not."""
    if not guard:
        return _UNGUARDED.format(symbol=SYMBOL)
    key, value = _pthread_key()
    return _HEADER.format(key=key) + _HANDLER.format(
        key=key, keyval=value, error=_MJLOG_ERROR, subject=_LogMessage.subject.offset,
        func=_LogMessage.func.offset, size=MESSAGE_BYTES, symbol=SYMBOL)


def missing_symbols(library: ctypes.CDLL) -> list[str]:
    """The private symbols the guard needs that ``library`` (libmujoco) lacks."""
    return [name for name in PRIVATE if GUARDED and not hasattr(library, name)]


def install() -> None:
    """Compile the trampoline (once per process) and make ``SYMBOL`` known to numba.

    libmujoco's symbols must be loaded for LLVM first (see :func:`d2c._mjcapi.load`).
    """
    global _engine, guarded
    if _engine is not None:
        return
    _llvm.initialize_native_target()
    _llvm.initialize_native_asmprinter()
    try:
        module = _llvm.parse_assembly(ir())
        guarded = GUARDED
    except RuntimeError:
        # An LLVM (llvmlite) that reads typed pointers only: the guard's IR does not parse.
        module, guarded = _llvm.parse_assembly(ir(guard=False)), False
    module.verify()
    machine = _llvm.Target.from_default_triple().create_target_machine()
    engine = _llvm.create_mcjit_compiler(module, machine)
    engine.finalize_object()
    _llvm.add_symbol(SYMBOL, engine.get_function_address(SYMBOL))
    _engine = engine
