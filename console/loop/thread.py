"""The loop's thread: ticks on absolute deadlines at the loop rate (``docs/architecture.md``)."""

from __future__ import annotations

import threading

import numpy as np

from ..control.timing import REALTIME_SPIN_S, LoopTimer, set_thread_realtime_priority
from .control_loop import TICKS_PER_CALL, ControlLoop


class LoopThread:
    """Runs :meth:`ControlLoop.run` (ticks at the loop rate on absolute deadlines) in a
    thread.

    ``realtime_priority``: SCHED_FIFO priority asked for the loop thread (None: normal
    scheduling); what the OS granted is :attr:`scheduling` once :attr:`scheduled` is set
    (the console's start-up prints it in one line, ``console/app/server.py``
    ``scheduling_line``; the thread itself prints nothing). ``max_ticks``: stop by itself
    after the loop's tick index reaches this (None: run until :meth:`stop`).
    """

    def __init__(self, loop: ControlLoop, timer=None, realtime_priority: int | None = None,
                 max_ticks: int | None = None) -> None:
        self.loop = loop
        self._own_timer = timer is None
        self.timer = timer or LoopTimer(loop.dt)
        #: SCHED_FIFO priority asked for the loop thread (None: normal scheduling), and
        #: what the OS granted (``timing.set_thread_realtime_priority``'s answer).
        self.realtime_priority = realtime_priority
        self.scheduling = "normal"
        #: Set once :attr:`scheduling` is what the loop thread runs with.
        self.scheduled = threading.Event()
        self.max_ticks = max_ticks
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vfconsole-loop", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> None:
        self._thread.join(timeout_s)

    @property
    def native_id(self) -> int | None:
        """The OS thread id (None before start)."""
        return self._thread.native_id

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self.loop.wake()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            try:
                if self.realtime_priority is not None:
                    self.scheduling = set_thread_realtime_priority(self.realtime_priority)
            finally:
                self.scheduled.set()
            if self._own_timer and self.timer.compiled and \
                    self.scheduling.startswith("SCHED_FIFO"):
                # A real-time thread's absolute sleep wakes within ≈0.04 ms: a shorter spin
                # keeps the lateness and frees two thirds of the wait's CPU (timing.py).
                self.timer.spin_s = min(self.timer.spin_s, REALTIME_SPIN_S)
            self.timer.start()
            loop, stop = self.loop, self._stop
            while not stop.is_set():
                n = TICKS_PER_CALL
                if self.max_ticks is not None:
                    n = self.max_ticks - loop.tick_index
                    if n <= 0:
                        break
                    n = min(n, TICKS_PER_CALL)
                loop.run(self.timer, n)
        except BaseException as exc:  # surfaced to the owner; the robot is left held
            self.error = exc
            self.loop.hold = True
            # On the compliance path a zero wrench is not zero motion (the robot's own
            # admittance follows the hand): pause it as well, whatever else fails.
            for stop_robot in (lambda: self.loop.backend.servo_cf(np.zeros(6)),
                               lambda: self.loop.backend.state_command("pause")):
                try:
                    stop_robot()
                except Exception:
                    pass
            raise
