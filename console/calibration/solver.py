"""The calibration wizard's solver process (docs/calibration.md).

The wizard's solves (hand-eye ≈ 1.6 s with its held-out refits, pivot with its bootstrap,
gravity, registration) are pure numpy and hold the GIL while they run; on the console's UI
thread they starve the 1 kHz loop thread of the same process. :func:`make_process_solver`
gives a one-worker ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` that the
console-side manager owns and hands to :class:`~.wizard.CalibrationWizard` as its
``solver``: the solve runs in that process, the step polls the future.

Only module-level solver functions and picklable values cross: pose stacks (numpy arrays),
the thresholds dataclasses, method names, and back the result dataclasses or the
:class:`~.errors.CalibrationError` (a ``ValueError`` with one message: it pickles).
``spawn`` (not ``fork``): the console process has threads (loop, servers) whose locks a
forked child would inherit held.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

__all__ = ["make_process_solver", "warm_up"]


def warm_up() -> int:
    """Import the solvers in the worker (submitted once ahead of the first solve, so that
    solve does not also pay the process start and the imports); returns the worker's pid."""
    import os

    from . import gravity, handeye, pivot, registration  # noqa: F401

    return os.getpid()


def make_process_solver() -> ProcessPoolExecutor:
    """A one-worker ``spawn`` process pool for the wizard's solves (the worker starts on the
    first submit)."""
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
