"""numpy's huge-page advice, switched off while short-lived large buffers are written.

Start-up writes ≈ 2 GB of arrays once each (the label layers, the distance fields' build,
the drill volume's start grids); :func:`small_pages` (why: its docstring) goes round those
passes. Process-wide (one switch, a lock round it).
"""

from __future__ import annotations

import contextlib
import threading

_PAGES_LOCK = threading.Lock()
_pages_users = 0  # callers inside small_pages now
_pages_saved: bool | None = None  # numpy's setting before the first of them


def _numpy_hugepage_setter():
    """numpy's (private) switch of its huge-page advice, or None where this numpy has none."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # numpy < 2
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return None
    return _set_madvise_hugepage


def _set_hugepage_advice(enabled: bool) -> bool | None:
    """Set numpy's huge-page advice; the previous setting, or None if it cannot be set."""
    setter = _numpy_hugepage_setter()
    if setter is None:
        return None
    try:
        return bool(setter(bool(enabled)))
    except Exception:  # a private API that changed: allocate as numpy pleases
        return None


@contextlib.contextmanager
def small_pages():
    """Allocate without numpy's transparent-huge-page advice while any caller is inside.

    Why: numpy advises ``MADV_HUGEPAGE`` on every array of ≥ 4 MB, and with the common kernel
    setting ``transparent_hugepage/defrag = madvise`` each first write to such an array may stall
    in synchronous memory compaction. A build writes ≈ 1 GB of short-lived buffers once each; on
    the 2-core VM the stalls took a fresh process's ear3_512 build from 2.6 s to 3.2–3.5 s, while
    4 KB pages cost ≈ 0.3 ms per MB to fault. The stored arrays get 4 KB pages too, as they do
    when a cached field is memory-mapped (the usual case), so queries see no difference. It only
    changes how numpy's own allocations are backed (numba's kernels allocate their scratch
    apart), and it is process-wide: concurrent builds share one switch (the last one out
    restores the setting the first one in found).
    """
    global _pages_users, _pages_saved
    with _PAGES_LOCK:
        if _pages_users == 0:
            _pages_saved = _set_hugepage_advice(False)
        _pages_users += 1
    try:
        yield
    finally:
        with _PAGES_LOCK:
            _pages_users -= 1
            if _pages_users == 0 and _pages_saved is not None:
                _set_hugepage_advice(_pages_saved)
