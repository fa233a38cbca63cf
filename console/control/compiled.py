"""Compiled building blocks of the tick: exact small products, shared memory, clock, sleep.

The 1 kHz tick runs as one compiled ``nogil`` call (``console/loop/tick_kernel.py``,
docs/architecture.md, threads and timing). What it needs beyond plain arithmetic is here, as
numba intrinsics that compile to a few machine instructions and keep the kernels cacheable
(no Python object, no ctypes pointer: external symbols are libc's, resolved at load):

* **Products with numpy's rounding.** The numpy code this kernel replaced multiplied 3×3
  matrices by vectors with ``@``, which OpenBLAS evaluates with fused multiply-adds: a
  matrix-vector product (``dgemv``) as ``fma(a2, x2, fma(a0, x0, a1 x1))`` per row, a
  matrix-matrix product of two or more rows (``dgemm``) as ``fma(a2, x2, fma(a1, x1, a0
  x0))``. :func:`gemv3` and :func:`gemm3` evaluate exactly those (``llvm.fma``: one rounding
  per fused step on every machine), so a ``--fast`` trial gives the same bits as before;
  a 3-vector's squared norm (numpy's ``dot``) is plain ``(x0² + x1²) + x2²``
  (:func:`dot3`).
* **Memory shared with other threads.** The tick reads flags that other threads write (the
  operator's enable and e-stop, wake-up and stop requests) and publishes counters that they
  read (the record ring's tick count). A compiler may keep a plain array element in a
  register for a whole loop of ticks; :func:`load_acquire`, :func:`store_release` and
  :func:`exchange` are atomic accesses (on x86-64 plain moves, and ``xchg``) that it must
  perform where they are written, in order; :func:`atomic_add` is a counter that several
  Python threads may change at once.
* **The clock and a sleep.** :func:`monotonic_s` is ``clock_gettime(CLOCK_MONOTONIC)``, the
  clock of Python's ``time.monotonic`` and ``time.perf_counter`` on Linux, in seconds;
  :func:`sleep_until` is ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``, an absolute
  sleep that a thread holding the GIL cannot delay.

* **A cache that knows what it inlined.** numba's on-disk cache (``cache=True``) is stale
  only when the file that *defines* a function changes; the compiled tick inlines the code
  of a dozen modules (the field query of ``console/anatomy/sdf.py`` among them), so after a
  change of one of those a cached tick would run the old code on the new data.
  :func:`track_dependencies` makes the cache stamp of a module's functions cover the files
  they inline as well.

Linux only (the console's platform); the numpy-rounding claims hold for the OpenBLAS x86-64
FMA kernels numpy ships with (``bench/loop.py`` checks the trial's bits against the code
these replaced).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["all_finite", "atomic_add", "dependency_stamp", "dot3", "exchange", "fma", "gemm3",
           "gemv3", "load_acquire", "monotonic_s", "sleep_until", "store_release",
           "track_dependencies"]

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1


@intrinsic
def fma(typingctx, a, b, c):
    """``a·b + c`` rounded once (``llvm.fma.f64``), float64."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


def _item_pointer(context, builder, aryty, ary_value, index):
    ary = context.make_array(aryty)(context, builder, ary_value)
    return cgutils.get_item_pointer(context, builder, aryty, ary, [index])


@intrinsic
def load_acquire(typingctx, arr, index):
    """``arr[index]`` of an int64 array, read atomically (acquire): never cached in a
    register, later reads not moved before it."""
    sig = types.int64(arr, types.intp)

    def codegen(context, builder, signature, args):
        ptr = _item_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.load_atomic(ptr, "acquire", 8)

    return sig, codegen


@intrinsic
def store_release(typingctx, arr, index, value):
    """``arr[index] = value`` for an int64 array, atomically (release): earlier writes are
    visible to a thread that reads this value."""
    sig = types.void(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        ptr = _item_pointer(context, builder, signature.args[0], args[0], args[1])
        builder.store_atomic(args[2], ptr, "release", 8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def exchange(typingctx, arr, index, value):
    """``old = arr[index]; arr[index] = value`` atomically for an int64 array; ``old``."""
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        ptr = _item_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.atomic_rmw("xchg", ptr, args[2], "seq_cst")

    return sig, codegen


@intrinsic
def fence(typingctx):
    """A full memory fence (``seq_cst``): no load or store moves across it, in the compiler
    or the CPU (a seqlock's writer between its odd count and the data, its reader between
    the data and the second read of the count)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _fetch_add(typingctx, arr, index, value):
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        ptr = _item_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.atomic_rmw("add", ptr, args[2], "seq_cst")

    return sig, codegen


@njit(cache=True)
def atomic_add(arr, index, value):
    """``arr[index] += value`` atomically for an int64 array (callable from Python: a read
    and a write of a numpy element from two Python threads can interleave); the old value."""
    return _fetch_add(arr, index, value)


def _timespec_type():
    i64 = ir.IntType(64)
    return ir.LiteralStructType([i64, i64])


@intrinsic
def monotonic_s(typingctx):
    """``clock_gettime(CLOCK_MONOTONIC)`` in seconds (float64): ``time.monotonic()``."""
    sig = types.float64()

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        d = ir.DoubleType()
        ts_t = _timespec_type()
        fnty = ir.FunctionType(i32, [i32, ts_t.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        ts = cgutils.alloca_once(builder, ts_t)
        builder.call(fn, [ir.Constant(i32, _CLOCK_MONOTONIC), ts])
        zero = ir.Constant(i32, 0)
        sec = builder.load(builder.gep(ts, [zero, ir.Constant(i32, 0)]))
        nsec = builder.load(builder.gep(ts, [zero, ir.Constant(i32, 1)]))
        return builder.fadd(builder.sitofp(sec, d),
                            builder.fmul(builder.sitofp(nsec, d), ir.Constant(d, 1e-9)))

    return sig, codegen


@intrinsic
def _nanosleep_abs(typingctx, sec, nsec):
    sig = types.int32(types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        ts_t = _timespec_type()
        fnty = ir.FunctionType(i32, [i32, i32, ts_t.as_pointer(), ts_t.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_nanosleep")
        ts = cgutils.alloca_once(builder, ts_t)
        zero = ir.Constant(i32, 0)
        builder.store(args[0], builder.gep(ts, [zero, ir.Constant(i32, 0)]))
        builder.store(args[1], builder.gep(ts, [zero, ir.Constant(i32, 1)]))
        null = ir.Constant(ts_t.as_pointer(), None)
        return builder.call(fn, [ir.Constant(i32, _CLOCK_MONOTONIC),
                                 ir.Constant(i32, _TIMER_ABSTIME), ts, null])

    return sig, codegen


@njit(cache=True, nogil=True)
def sleep_until(t_s):
    """Sleep until ``t_s`` on the monotonic clock (s); at once when it has passed. A signal
    may end the sleep early (the caller re-checks the clock)."""
    if not t_s > 0.0:
        return
    sec = int(t_s)
    nsec = int((t_s - sec) * 1e9)
    if nsec > 999_999_999:
        nsec = 999_999_999
    _nanosleep_abs(sec, nsec)


@njit(cache=True, nogil=True)
def all_finite(a, n):
    """Whether the first ``n`` entries of the 1-D array ``a`` are finite."""
    for i in range(n):
        if not math.isfinite(a[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def gemv3(a00, a01, a02, x0, x1, x2):
    """One row of a 3×3 matrix-vector product, rounded as OpenBLAS's ``dgemv``."""
    return fma(a02, x2, fma(a00, x0, a01 * x1))


@njit(cache=True, nogil=True)
def gemm3(a0, a1, a2, b0, b1, b2):
    """One entry of a (≥ 2)-row matrix product with inner size 3, rounded as OpenBLAS's
    ``dgemm``: ``Σ a_j b_j``."""
    return fma(a2, b2, fma(a1, b1, a0 * b0))


@njit(cache=True, nogil=True)
def dot3(x0, x1, x2, y0, y1, y2):
    """``x · y`` of 3-vectors as numpy's ``dot`` rounds it: ``(x0 y0 + x1 y1) + x2 y2``."""
    return x0 * y0 + x1 * y1 + x2 * y2


# --------------------------------------------------------------------------- the cache


@functools.lru_cache(maxsize=256)
def _file_digest(path: str, mtime_ns: int, size: int) -> bytes:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).digest()


def dependency_stamp(files) -> bytes:
    """One digest of the contents of ``files`` (source paths, in order)."""
    h = hashlib.sha256()
    for path in files:
        st = os.stat(path)
        h.update(_file_digest(os.path.abspath(path), st.st_mtime_ns, st.st_size))
    return h.digest()


_DEPENDENCIES: dict[str, tuple[str, ...]] = {}


def _dependency_locators() -> bool:
    """Put cache locators first that stamp a tracked module with its dependencies too
    (numba's own locators, subclassed; False when this numba has none of the known names)."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    bases = [getattr(caching, n, None) for n in ("UserProvidedCacheLocator",
                                                  "_UserProvidedCacheLocator",
                                                  "InTreeCacheLocator", "_InTreeCacheLocator")]
    bases = [b for b in bases if b is not None]
    if impl is None or not bases or not hasattr(impl, "_locator_classes"):
        return False
    if any(getattr(c, "_vfconsole_dependencies", False) for c in impl._locator_classes):
        return True

    def make(base):
        class DependencyLocator(base):
            _vfconsole_dependencies = True

            @classmethod
            def from_function(cls, py_func, py_file):
                if os.path.abspath(py_file) not in _DEPENDENCIES:
                    return None
                return super().from_function(py_func, py_file)

            def get_source_stamp(self):
                path = os.path.abspath(self._py_file)
                return dependency_stamp((path,) + _DEPENDENCIES[path])

        DependencyLocator.__name__ = f"Dependency{base.__name__}"
        return DependencyLocator

    impl._locator_classes[:0] = [make(b) for b in bases]
    return True


def track_dependencies(module_file: str, dependencies) -> bool:
    """From now on, numba's cache of the functions decorated in ``module_file`` (call this
    before they are) is stale whenever ``module_file`` or one of ``dependencies`` (the
    source files whose functions they call and so inline) changes. True when installed;
    False when this numba's cache internals are not the known ones (then only the
    defining file counts, numba's default)."""
    if not _dependency_locators():
        return False
    _DEPENDENCIES[os.path.abspath(module_file)] = tuple(
        os.path.abspath(f) for f in dependencies)
    return True
