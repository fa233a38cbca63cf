"""The loop timer of the admittance thread, and the interpreter settings it needs
(docs/architecture.md, threads and timing).

What held ≈990 Hz with p99 lateness ≈0.12 ms on 2 cores with a CPU-bound neighbour thread:

* **Absolute deadlines** ``t0 + k · period``: each deadline is computed from the start, never
  from the previous wake-up, so sleep jitter and work time never accumulate into drift.
* **Sleep, then spin**: ``time.sleep`` wakes up late by up to a scheduler quantum, so the
  timer sleeps until ``spin_s`` (≈0.3 ms; the loop thread's compiled wait under SCHED_FIFO
  0.1 ms, :data:`REALTIME_SPIN_S`) before the deadline and then polls the clock.
* **Skip missed slots, never catch up**: a tick that arrives after the *next* deadline has
  also passed is served at once, late; the slots that passed meanwhile are counted as
  missed, and the next deadline is the first slot in the future. Catching up would run
  ticks back to back on stale data and hide the overrun.
* **No allocation per tick**: lateness and tick times go to preallocated ring buffers.
* ``sys.setswitchinterval(2e-4 … 5e-4)`` (the default 5 ms let a CPU-bound thread hold the
  GIL for 5 ms: 166 Hz measured) and ``gc.freeze()`` after start-up
  (:func:`configure_realtime`).

The clock and the sleep are injectable, so the timer is tested deterministically with a fake
clock; nothing here starts a thread.
"""

from __future__ import annotations

import gc
import math
import numbers
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from .compiled import monotonic_s, sleep_until

__all__ = [
    "DEFAULT_HISTORY",
    "DEFAULT_SPIN_S",
    "REALTIME_SPIN_S",
    "LoopStats",
    "LoopTimer",
    "RealtimeSettings",
    "configure_realtime",
    "restore_realtime",
    "raise_process_threads",
    "set_thread_realtime_priority",
    "timer_wait",
]

#: Spin this long (s) before each deadline: covers the usual wake-up latency of
#: ``time.sleep`` on Linux (≈0.05–0.2 ms) and costs ≤ 30 % of one core at 1 kHz.
DEFAULT_SPIN_S = 0.3e-3
#: The spin of the loop thread's compiled wait once it runs SCHED_FIFO: an absolute
#: ``clock_nanosleep`` of a real-time thread wakes 0.01–0.04 ms late here (p50–p99 with no
#: spin at all), so 0.1 ms covers it and the thread takes ≈10 % of a core instead of ≈30 %
#: (the wait is most of what the thread does; docs/architecture.md, threads and timing).
REALTIME_SPIN_S = 0.1e-3
#: Ticks kept for the statistics: 10 s at 1 kHz (two float64 ring buffers, 160 kB).
DEFAULT_HISTORY = 10_000


def _positive(value, name: str, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value < 0.0 or (value == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be {'≥' if allow_zero else '>'} 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LoopStats:
    """Statistics of the last ``min(ticks, history)`` ticks of a :class:`LoopTimer`.

    ``rate_hz``: ticks per second over that window (NaN with fewer than 2 ticks).
    ``late_p50_ms``, ``late_p99_ms``, ``late_max_ms``: lateness of the wake-up after each
    deadline (ms; NaN with no ticks). ``missed``: slots skipped since start (all time).
    ``ticks``: ticks served since start (all time).
    """

    rate_hz: float
    late_p50_ms: float
    late_p99_ms: float
    late_max_ms: float
    missed: int
    ticks: int


class TickHistory:
    """Ring buffers of the last ``history`` ticks' lateness (s) and wake-up time (s), and
    their :class:`LoopStats` (shared by every loop timer; no allocation per tick). The tick
    count is ``count[0]`` (an array, so that the compiled wait :func:`timer_wait` records
    into the same history)."""

    def __init__(self, history: int = DEFAULT_HISTORY) -> None:
        if isinstance(history, bool) or not isinstance(history, numbers.Integral) or history < 1:
            raise ValueError(f"history must be an integer ≥ 1, got {history!r}")
        self.size = int(history)
        self._late = np.zeros(self.size)
        self._time = np.zeros(self.size)
        self.count = np.zeros(1, np.int64)

    @property
    def ticks(self) -> int:
        return int(self.count[0])

    def reset(self) -> None:
        self.count[0] = 0

    def record(self, late_s: float, now_s: float) -> None:
        """One tick: its lateness and wake-up time."""
        n = int(self.count[0])
        i = n % self.size
        self._late[i] = late_s
        self._time[i] = now_s
        self.count[0] = n + 1

    def stats(self, missed: int) -> LoopStats:
        """:class:`LoopStats` of the last ``min(ticks, size)`` ticks (allocates: call it from
        the UI at ≈30 Hz, not per tick); ``missed``: the timer's all-time count."""
        ticks = int(self.count[0])
        m = min(ticks, self.size)
        if m == 0:
            nan = math.nan
            return LoopStats(nan, nan, nan, nan, missed, 0)
        late = self._late[:m] if m < self.size else self._late
        p50, p99 = np.percentile(late, [50.0, 99.0])
        rate = math.nan
        if m >= 2:
            first = self._time[(ticks - m) % self.size]
            last = self._time[(ticks - 1) % self.size]
            if last > first:
                rate = (m - 1) / (last - first)
        return LoopStats(rate_hz=float(rate), late_p50_ms=float(p50) * 1e3,
                         late_p99_ms=float(p99) * 1e3, late_max_ms=float(np.max(late)) * 1e3,
                         missed=missed, ticks=ticks)


# LoopTimer state shared with the compiled wait: float64 [t0, period, spin], int64 [index
# of the next deadline, missed slots, the last slot served (for the missed count a tick
# sees), started].
TM_T0, TM_PERIOD, TM_SPIN, TM_SIZE = 0, 1, 2, 3
TK_NEXT, TK_MISSED, TK_LAST, TK_STARTED, TK_SIZE = 0, 1, 2, 3, 4


class LoopTimer:
    """Paces a loop on absolute deadlines ``t0 + k · period_s``; see the module docstring.

    ``period_s`` (s, > 0). ``clock()`` → seconds (monotonic; default ``time.perf_counter``).
    ``sleep(s)`` (default ``time.sleep``). ``spin_s`` (s, ≥ 0): how long before a deadline
    sleeping stops and spinning on the clock starts. ``history`` (≥ 1): ticks kept for
    :meth:`stats`.

    Use::

        timer = LoopTimer(1e-3)
        timer.start()
        while running:
            k, late_s = timer.wait()     # returns at (or after) deadline k
            ...tick...

    With the default clock and sleep the same wait also runs compiled, outside the GIL
    (:meth:`wait_nogil`, and inside the loop's compiled tick: :func:`timer_wait` on
    :attr:`tm`, :attr:`tk` and the history); both keep one state.
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], object] = time.sleep,
        spin_s: float = DEFAULT_SPIN_S,
        history: int = DEFAULT_HISTORY,
    ) -> None:
        period = _positive(period_s, "period_s")
        spin = _positive(spin_s, "spin_s", allow_zero=True)
        if not callable(clock) or not callable(sleep):
            raise ValueError("clock and sleep must be callables")
        self._clock = clock
        self._sleep = sleep
        self._hist = TickHistory(history)
        self.tm = np.array([math.nan, period, spin])
        self.tk = np.zeros(TK_SIZE, np.int64)
        self.tk[TK_NEXT] = 1

    # ------------------------------------------------------------------ state

    @property
    def compiled(self) -> bool:
        """Whether the compiled wait keeps this timer's semantics (default clock and
        sleep: ``time.perf_counter`` is ``CLOCK_MONOTONIC`` on Linux)."""
        return self._clock is time.perf_counter and self._sleep is time.sleep

    @property
    def spin_s(self) -> float:
        """How long before a deadline sleeping stops and spinning starts (s)."""
        return float(self.tm[TM_SPIN])

    @spin_s.setter
    def spin_s(self, value: float) -> None:
        self.tm[TM_SPIN] = _positive(value, "spin_s", allow_zero=True)

    @property
    def history(self) -> TickHistory:
        return self._hist

    @property
    def period_s(self) -> float:
        """The period (s)."""
        return float(self.tm[TM_PERIOD])

    @property
    def t0(self) -> float | None:
        """Start time on the clock (s); ``None`` before :meth:`start`."""
        return float(self.tm[TM_T0]) if self.tk[TK_STARTED] else None

    @property
    def next_index(self) -> int:
        """Index ``k`` of the next deadline ``t0 + k · period``."""
        return int(self.tk[TK_NEXT])

    @property
    def ticks(self) -> int:
        """Ticks served since start."""
        return self._hist.ticks

    @property
    def missed(self) -> int:
        """Slots skipped since start."""
        return int(self.tk[TK_MISSED])

    def deadline(self, k: int) -> float:
        """Deadline of slot ``k``: ``t0 + k · period`` (s). Requires :meth:`start`."""
        if not self.tk[TK_STARTED]:
            raise RuntimeError("LoopTimer.deadline: call start() first")
        return float(self.tm[TM_T0]) + k * float(self.tm[TM_PERIOD])

    def start(self, t0: float | None = None) -> None:
        """(Re)start: slot 0 at ``t0`` (default: now), first deadline ``t0 + period``.

        Resets the counters and the statistics.
        """
        if t0 is None:
            t0 = self._clock()
        if isinstance(t0, bool) or not isinstance(t0, numbers.Real) or not math.isfinite(t0):
            raise ValueError(f"t0 must be a finite time on the clock (s), got {t0!r}")
        self.tm[TM_T0] = float(t0)
        self.tk[TK_NEXT] = 1
        self.tk[TK_MISSED] = 0
        self.tk[TK_LAST] = 0
        self.tk[TK_STARTED] = 1
        self._hist.reset()

    # ------------------------------------------------------------------ the tick

    def wait(self) -> tuple[int, float]:
        """Block until the next deadline; return ``(k, late_s)``.

        ``k``: index of the slot served (deadline ``t0 + k · period``); it jumps by more than
        one after missed slots. ``late_s`` (≥ 0): how late the wake-up was after that
        deadline (it exceeds the period when slots were missed). Starts the timer if
        :meth:`start` was not called.
        """
        if not self.tk[TK_STARTED]:
            self.start()
        t0, period, clock = float(self.tm[TM_T0]), float(self.tm[TM_PERIOD]), self._clock
        k = int(self.tk[TK_NEXT])
        deadline = t0 + k * period  # absolute: never accumulates jitter
        now = clock()
        if now < deadline:
            rest = deadline - now - float(self.tm[TM_SPIN])
            if rest > 0.0:
                self._sleep(rest)
                now = clock()
            while now < deadline:  # spin: sleep wakes up too late to trust it closer in
                now = clock()
        late = now - deadline
        nxt = _next_slot(t0, period, k, now)
        self.tk[TK_MISSED] += nxt - k - 1
        self.tk[TK_NEXT] = nxt
        self._hist.record(late, now)
        return k, late

    def wait_nogil(self) -> tuple[int, float]:
        """:meth:`wait`, compiled: the sleep and the spin hold no GIL, so a busy Python
        thread cannot delay the wake-up (:attr:`compiled` timers only)."""
        if not self.compiled:
            raise RuntimeError("LoopTimer.wait_nogil: only with the default clock and sleep")
        if not self.tk[TK_STARTED]:
            self.start()
        h = self._hist
        return _timer_wait_entry(self.tm, self.tk, h._late, h._time, h.count)

    # ------------------------------------------------------------------ statistics

    def stats(self) -> LoopStats:
        """:class:`LoopStats` of the last ``min(ticks, history)`` ticks (allocates: call it
        from the UI at ≈30 Hz, not per tick)."""
        return self._hist.stats(self.missed)


def _next_slot(t0: float, period: float, k: int, now: float) -> int:
    """The next deadline's index after serving slot ``k`` at ``now``: ``k + 1``, unless it
    has passed too; then the first slot in the future (the skipped ones are missed)."""
    nxt = k + 1
    if now >= t0 + nxt * period:
        nxt = max(k + 1, int((now - t0) // period) + 1)
        while t0 + nxt * period <= now:  # guard the division against rounding
            nxt += 1
        while nxt - 1 > k and t0 + (nxt - 1) * period > now:
            nxt -= 1
    return nxt


_next_slot_kernel = njit(cache=True, nogil=True)(_next_slot)


@njit(cache=True, nogil=True)
def timer_wait(tm, tk, late_hist, time_hist, count):
    """:meth:`LoopTimer.wait` compiled on its state (``tm``, ``tk``, the history's arrays):
    sleep (absolute, ``clock_nanosleep``) until ``spin`` before the deadline, spin on the
    monotonic clock, count missed slots, record the tick. Returns ``(k, late_s)``."""
    t0 = tm[TM_T0]
    period = tm[TM_PERIOD]
    k = tk[TK_NEXT]
    deadline = t0 + k * period
    now = monotonic_s()
    if now < deadline:
        wake = deadline - tm[TM_SPIN]
        if wake > now:
            sleep_until(wake)
            now = monotonic_s()
        while now < deadline:
            now = monotonic_s()
    late = now - deadline
    nxt = _next_slot_kernel(t0, period, k, now)
    tk[TK_MISSED] += nxt - k - 1
    tk[TK_NEXT] = nxt
    n = count[0]
    i = n % late_hist.shape[0]
    late_hist[i] = late
    time_hist[i] = now
    count[0] = n + 1
    return k, late


@njit(cache=True, nogil=True)
def _timer_wait_entry(tm, tk, late_hist, time_hist, count):
    return timer_wait(tm, tk, late_hist, time_hist, count)


# --------------------------------------------------------------------------- interpreter


@dataclass(frozen=True)
class RealtimeSettings:
    """Interpreter settings before :func:`configure_realtime`, for :func:`restore_realtime`.

    ``switch_interval_s``: the previous ``sys.getswitchinterval()`` (s). ``gc_froze``: whether
    the call froze the garbage collector. ``gc_freeze_count``: ``gc.get_freeze_count()``
    before the call (objects already frozen by someone else).
    """

    switch_interval_s: float
    gc_froze: bool
    gc_freeze_count: int


def configure_realtime(
    switch_interval_s: float = 2e-4, freeze_gc: bool = True
) -> RealtimeSettings:
    """Apply the interpreter settings of docs/architecture.md; return the previous ones.

    ``sys.setswitchinterval(switch_interval_s)`` (s, > 0; 2e-4 … 5e-4 measured good): a
    thread holding the GIL is asked to release it after this long instead of 5 ms.
    ``freeze_gc``: ``gc.collect()`` then ``gc.freeze()``: what start-up left alive moves
    to the permanent generation, so later collections (which stop every thread) only scan
    what the running console allocates. Call once, after start-up, before the loop starts.
    """
    interval = _positive(switch_interval_s, "switch_interval_s")
    previous = RealtimeSettings(
        switch_interval_s=sys.getswitchinterval(),
        gc_froze=bool(freeze_gc),
        gc_freeze_count=gc.get_freeze_count(),
    )
    sys.setswitchinterval(interval)
    if freeze_gc:
        gc.collect()  # free start-up garbage first instead of freezing it forever
        gc.freeze()
    return previous


def restore_realtime(previous: RealtimeSettings) -> None:
    """Undo :func:`configure_realtime` (tests, shutdown): restore the switch interval and
    unfreeze the collector if that call froze it and nothing was frozen before."""
    if not isinstance(previous, RealtimeSettings):
        raise ValueError(f"previous must be RealtimeSettings, got {previous!r}")
    sys.setswitchinterval(previous.switch_interval_s)
    # gc.unfreeze() releases everything; if another part froze objects before, keep them.
    if previous.gc_froze and previous.gc_freeze_count == 0:
        gc.unfreeze()


def set_thread_realtime_priority(priority: int = 10, tid: int = 0) -> str:
    """Ask the OS to schedule thread ``tid`` (0: the **calling thread**; else a Linux thread
    id, ``threading.get_native_id()``) SCHED_FIFO at ``priority`` (1..99).

    Other processes (a browser rendering the console in software WebGL on the same two
    cores) otherwise preempt the loop thread for whole scheduler slices. Linux applies
    ``sched_setscheduler(0, ...)`` to the calling thread only. The thread sleeps most of
    each period and spins ≤ ``DEFAULT_SPIN_S``, so it cannot starve the machine.

    Returns ``"SCHED_FIFO <priority>"`` when granted, else the reason it was not (no
    permission, unsupported OS); never raises for those.
    """
    import os

    if isinstance(priority, bool) or not isinstance(priority, numbers.Integral) or \
            not 1 <= priority <= 99:
        raise ValueError(f"priority must be an integer in 1..99, got {priority!r}")
    if not hasattr(os, "sched_setscheduler"):
        return "not supported on this OS"
    try:
        os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(int(priority)))
    except PermissionError:
        return "not permitted (needs CAP_SYS_NICE or an rtprio limit)"
    except OSError as exc:
        return f"refused: {exc.strerror}"
    return f"SCHED_FIFO {int(priority)}"


def raise_process_threads(priority: int = 1, exclude: tuple[int, ...] = (),
                          only: tuple[int, ...] | None = None) -> dict[int, str]:
    """SCHED_FIFO ``priority`` for every thread of this process (or those of ``only``) except
    ``exclude`` (Linux thread ids) and threads already real-time; {tid: outcome}.

    Why: with the loop thread alone real-time, a normal thread holding the GIL can be
    preempted by another process (a browser rendering in software) and the loop then waits
    for the GIL for a whole scheduler slice (priority inversion). Raised a little above
    normal (below the loop), the console's other threads, idle most of the time, finish
    their GIL turn first. Threads created later by a raised thread inherit the policy.
    """
    import os

    out: dict[int, str] = {}
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return out
    for tid in tids:
        if tid in exclude or (only is not None and tid not in only):
            continue
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
        except OSError:
            continue  # the thread ended meanwhile
        out[tid] = set_thread_realtime_priority(priority, tid)
    return out
