"""Tests of the loop timer with a fake clock and a fake sleep (deterministic), plus one smoke
test on the real clock that asserts nothing about real timing."""

from __future__ import annotations

import gc
import math
import sys
import tracemalloc

import numpy as np
import pytest

from console.control.timing import (
    LoopStats,
    LoopTimer,
    RealtimeSettings,
    configure_realtime,
    restore_realtime,
)


class FakeTime:
    """A clock that advances ``poll_s`` per read, and a sleep that advances it by the request
    plus ``extra()`` (how late the OS wakes the thread)."""

    def __init__(self, t=100.0, poll_s=0.0, extra=None, record=True):
        self.t = t
        self.record = record
        self.poll_s = poll_s
        self.extra = extra or (lambda: 0.0)
        self.sleeps: list[float] = []
        self.clock_calls = 0

    def clock(self) -> float:
        self.clock_calls += 1
        t = self.t
        self.t += self.poll_s
        return t

    def sleep(self, s: float) -> None:
        assert s > 0.0, "never asked to sleep a non-positive time"
        if self.record:
            self.sleeps.append(s)
        self.t += s + self.extra()

    def work(self, s: float) -> None:
        self.t += s


def make(period=1e-3, spin=0.3e-3, history=1000, **kw):
    ft = FakeTime(**kw)
    timer = LoopTimer(period, clock=ft.clock, sleep=ft.sleep, spin_s=spin, history=history)
    timer.start()
    return ft, timer


def test_first_deadline_one_period_after_start():
    ft, timer = make(period=0.25, spin=0.0)
    assert timer.t0 == 100.0 and timer.next_index == 1
    k, late = timer.wait()
    assert (k, late) == (1, 0.0)
    assert ft.t == 100.25 and ft.sleeps == [0.25]
    assert timer.deadline(3) == 100.75


def test_wait_starts_the_timer_if_needed():
    ft = FakeTime(poll_s=0.0)
    timer = LoopTimer(0.5, clock=ft.clock, sleep=ft.sleep, spin_s=0.0)
    assert timer.t0 is None
    with pytest.raises(RuntimeError):
        timer.deadline(1)
    assert timer.wait() == (1, 0.0) and ft.t == 100.5


@pytest.mark.parametrize("max_extra_s", [0.25e-3, 0.9e-3])  # below, above the spin time
def test_deadlines_are_absolute_no_drift_over_1e5_ticks(max_extra_s):
    rng = np.random.default_rng(7)
    n = 100_000
    extras = iter(rng.uniform(0.0, max_extra_s, n + 1))
    works = rng.uniform(0.0, 0.05e-3, n)
    ft, timer = make(poll_s=25e-6, extra=lambda: next(extras))
    t0 = timer.t0
    late_sum = 0.0
    for i in range(n):
        k, late = timer.wait()
        assert k == i + 1  # no slot skipped: every wake-up is less than a period late
        assert 0.0 <= late <= max(max_extra_s - 0.3e-3, 0.0) + 25e-6 + 1e-9
        late_sum += late
        ft.work(works[i])
    # Relative deadlines would have drifted by the summed lateness (seconds here); absolute
    # ones end within one wake-up of t0 + n·period.
    end = ft.t - float(works[-1])
    assert end - (t0 + n * 1e-3) <= max_extra_s + 30e-6
    assert end >= t0 + n * 1e-3
    assert timer.missed == 0 and timer.ticks == n
    if max_extra_s > 0.3e-3:
        assert late_sum > 1.0  # the jitter was real, and absorbed


def test_missed_slots_are_skipped_and_counted():
    p = 0.25  # binary-exact period: the arithmetic below is exact
    ft, timer = make(period=p, spin=0.0)
    t0 = timer.t0
    assert timer.wait() == (1, 0.0)
    ft.work(3.5 * p)  # the tick overran: slots 2, 3 and 4 pass
    k, late = timer.wait()
    assert (k, late) == (2, 2.5 * p)  # served at once, late, not skipped
    assert timer.next_index == 5 and timer.missed == 2  # 3 and 4 skipped: no catch-up
    n_sleeps = len(ft.sleeps)
    assert timer.wait() == (5, 0.0)  # next tick waits for the first slot in the future
    assert len(ft.sleeps) == n_sleeps + 1 and ft.t == t0 + 5 * p
    assert timer.stats().missed == 2


def test_exactly_one_period_late_skips_the_slot_now_due():
    p = 0.25
    ft, timer = make(period=p, spin=0.0)
    timer.wait()  # at t0 + p
    ft.work(p)  # arrives exactly at deadline 2
    assert timer.wait() == (2, 0.0) and timer.missed == 0
    ft.work(2 * p)  # arrives at deadline 4 for slot 3: slot 4 is "now", not the future
    assert timer.wait() == (3, p)
    assert timer.next_index == 5 and timer.missed == 1


def test_a_long_stall_counts_every_missed_slot():
    ft, timer = make(period=1e-3, spin=0.0)
    timer.wait()
    ft.work(1.0005)  # a 1 s stall
    k, late = timer.wait()
    assert k == 2 and math.isclose(late, 0.9995, rel_tol=1e-9)
    assert timer.missed == 999 and timer.next_index == 1002
    assert timer.deadline(timer.next_index) > ft.t
    assert timer.deadline(timer.next_index - 1) <= ft.t


def test_spin_phase_used():
    ft, timer = make(period=1e-3, spin=0.3e-3, poll_s=10e-6)
    start_calls = ft.clock_calls
    k, late = timer.wait()
    assert k == 1
    assert len(ft.sleeps) == 1 and math.isclose(ft.sleeps[0], 0.7e-3 - 10e-6, rel_tol=1e-9)
    # after waking 0.3 ms early it polls the clock until the deadline: ~30 reads
    assert ft.clock_calls - start_calls >= 30
    assert 0.0 <= late < 10e-6 + 1e-12


def test_a_changed_spin_is_the_next_waits_spin():
    ft, timer = make(period=1e-3, spin=0.3e-3, poll_s=10e-6)
    timer.spin_s = 0.1e-3
    assert timer.spin_s == 0.1e-3
    timer.wait()
    assert len(ft.sleeps) == 1 and math.isclose(ft.sleeps[0], 0.9e-3 - 10e-6, rel_tol=1e-9)
    for bad in (-1e-4, math.nan, "0.1"):
        with pytest.raises(ValueError, match="spin_s"):
            timer.spin_s = bad
    assert timer.spin_s == 0.1e-3


def test_no_spin_when_the_sleep_overshoots():
    ft, timer = make(period=1e-3, spin=0.3e-3, extra=lambda: 0.5e-3)
    calls = ft.clock_calls
    k, late = timer.wait()
    assert ft.clock_calls - calls == 2  # before and after the sleep; no spinning
    assert math.isclose(late, 0.2e-3, rel_tol=1e-9)


def test_no_sleep_when_inside_the_spin_window_or_late():
    ft, timer = make(period=1e-3, spin=0.3e-3, poll_s=50e-6)
    ft.work(0.8e-3)  # 0.2 ms before the deadline: spin only
    timer.wait()
    assert ft.sleeps == []
    ft.work(1.5e-3)  # already late: return at once
    calls = ft.clock_calls
    k, late = timer.wait()
    assert ft.sleeps == [] and ft.clock_calls - calls == 1 and late > 0


def test_lateness_statistics_on_a_known_sequence():
    rng = np.random.default_rng(3)
    extras = rng.permutation(np.arange(200) * 4e-6)  # 0 … 0.796 ms, each once
    it = iter(extras)
    ft, timer = make(period=1e-3, spin=0.0, history=1000, extra=lambda: next(it))
    times = []
    for _ in range(200):
        timer.wait()
        times.append(ft.t)
    s = timer.stats()
    assert isinstance(s, LoopStats) and s.ticks == 200 and s.missed == 0
    assert math.isclose(s.late_p50_ms, np.percentile(extras, 50) * 1e3, rel_tol=1e-6)
    assert math.isclose(s.late_p99_ms, np.percentile(extras, 99) * 1e3, rel_tol=1e-6)
    assert math.isclose(s.late_max_ms, 0.796, rel_tol=1e-6)
    assert math.isclose(s.rate_hz, 199 / (times[-1] - times[0]), rel_tol=1e-9)


def test_statistics_cover_the_last_history_ticks_only():
    lates = [0.5e-3] * 100 + [0.1e-3] * 50
    it = iter(lates)
    ft, timer = make(period=1e-3, spin=0.0, history=50, extra=lambda: next(it))
    for _ in range(150):
        timer.wait()
    s = timer.stats()
    assert s.ticks == 150
    assert math.isclose(s.late_max_ms, 0.1, rel_tol=1e-6)  # the 0.5 ms ones left the window
    assert math.isclose(s.rate_hz, 1000.0, rel_tol=1e-6)


def test_stats_before_any_tick():
    _, timer = make()
    s = timer.stats()
    assert s.ticks == 0 and s.missed == 0
    assert all(math.isnan(x) for x in (s.rate_hz, s.late_p50_ms, s.late_p99_ms, s.late_max_ms))


def test_start_resets():
    ft, timer = make(period=0.25, spin=0.0)
    timer.wait()
    ft.work(1.0)
    timer.wait()
    timer.start()
    assert timer.ticks == 0 and timer.missed == 0 and timer.next_index == 1
    assert timer.t0 == ft.t and timer.stats().ticks == 0


def test_no_allocation_growth_per_tick():
    ft, timer = make(period=1e-3, spin=0.0, history=100, record=False)
    for _ in range(200):
        timer.wait()  # warm up
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(10_000):
            timer.wait()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 4096, grown  # a list of lateness would grow by ≥ 80 kB here


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": math.inf}, "period_s"),
        ({"period_s": 1e-3, "spin_s": -1e-4}, "spin_s"),
        ({"period_s": 1e-3, "history": 0}, "history"),
        ({"period_s": 1e-3, "history": 2.5}, "history"),
        ({"period_s": 1e-3, "clock": 3.0}, "callable"),
    ],
)
def test_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LoopTimer(**kwargs)
    with pytest.raises(ValueError, match="t0"):
        LoopTimer(1e-3).start(math.nan)


def test_real_clock_smoke():
    # No assertion on real rates or lateness: those depend on the machine and would flake.
    timer = LoopTimer(1e-3)
    timer.start()
    ks = [timer.wait()[0] for _ in range(20)]
    assert all(b > a for a, b in zip(ks, ks[1:], strict=False))
    s = timer.stats()
    assert s.ticks == 20 and s.late_max_ms >= 0.0 and s.rate_hz > 0.0


# --------------------------------------------------------------------------- interpreter


def test_configure_realtime_applies_and_restores():
    interval, frozen = sys.getswitchinterval(), gc.get_freeze_count()
    prev = configure_realtime(switch_interval_s=3e-4)
    try:
        assert isinstance(prev, RealtimeSettings)
        assert prev.switch_interval_s == interval and prev.gc_freeze_count == frozen
        assert math.isclose(sys.getswitchinterval(), 3e-4, rel_tol=1e-6)
        assert gc.get_freeze_count() > 0
    finally:
        restore_realtime(prev)
    assert sys.getswitchinterval() == interval
    if frozen == 0:
        assert gc.get_freeze_count() == 0


def test_configure_realtime_without_freezing():
    frozen = gc.get_freeze_count()
    prev = configure_realtime(freeze_gc=False)
    try:
        assert gc.get_freeze_count() == frozen and not prev.gc_froze
        assert math.isclose(sys.getswitchinterval(), 2e-4, rel_tol=1e-6)
    finally:
        restore_realtime(prev)
    with pytest.raises(ValueError, match="switch_interval_s"):
        configure_realtime(switch_interval_s=0.0)
    with pytest.raises(ValueError, match="previous"):
        restore_realtime(None)


# ---------------------------------------------------------------------- OS scheduling
def _in_thread(fn):
    """Run ``fn`` in a fresh thread (scheduling changes die with it); its result."""
    import threading

    out = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


@pytest.mark.parametrize("bad", [0, 100, -1, 1.5, True, "10"])
def test_realtime_priority_is_validated(bad):
    from console.control.timing import set_thread_realtime_priority

    with pytest.raises(ValueError, match="priority"):
        set_thread_realtime_priority(bad)


def test_realtime_priority_is_granted_or_says_why():
    import os

    from console.control.timing import set_thread_realtime_priority

    def attempt():
        outcome = set_thread_realtime_priority(7)
        return outcome, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    outcome, policy, prio = _in_thread(attempt)
    if outcome.startswith("SCHED_FIFO"):
        assert outcome == "SCHED_FIFO 7" and policy == os.SCHED_FIFO and prio == 7
    else:  # an unprivileged machine: the thread is left as it was, and the reason is given
        assert policy == os.SCHED_OTHER and ("permitted" in outcome or "refused" in outcome)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the calling thread is untouched


def test_raise_process_threads_skips_excluded_and_realtime_threads():
    import os
    import threading

    from console.control.timing import raise_process_threads, set_thread_realtime_priority

    stop = threading.Event()
    ids = {}

    def worker(name, rt):
        ids[name] = threading.get_native_id()
        if rt:
            set_thread_realtime_priority(9)
        stop.wait()

    threads = [threading.Thread(target=worker, args=(n, n == "rt")) for n in ("a", "b", "rt")]
    for t in threads:
        t.start()
    while len(ids) < 3:
        stop.wait(0.01)
    me = threading.get_native_id()
    try:
        outcomes = _in_thread(lambda: raise_process_threads(2, exclude=(ids["b"], me),
                                                            only=tuple(ids.values())))
        assert ids["b"] not in outcomes and me not in outcomes
        granted = outcomes.get(ids["a"], "")
        if granted.startswith("SCHED_FIFO"):
            assert os.sched_getparam(ids["a"]).sched_priority == 2
            assert ids["rt"] not in outcomes  # already real-time: left at its priority
            assert os.sched_getparam(ids["rt"]).sched_priority == 9
        assert os.sched_getscheduler(ids["b"]) == os.SCHED_OTHER
    finally:
        stop.set()
        for t in threads:
            t.join()
