"""The loop's thread: ticks on absolute deadlines at the loop rate (``docs/architecture.md``)."""

from __future__ import annotations

import threading

import numpy as np

from ..control.timing import LoopTimer, set_thread_realtime_priority
from .control_loop import ControlLoop


class LoopThread:
    """Runs :meth:`ControlLoop.tick` at the loop rate on absolute deadlines, in a thread."""

    def __init__(self, loop: ControlLoop, timer=None, realtime_priority: int | None = None
                 ) -> None:
        self.loop = loop
        self.timer = timer or LoopTimer(loop.dt)
        #: SCHED_FIFO priority asked for the loop thread (None: normal scheduling), and
        #: what the OS granted (``timing.set_thread_realtime_priority``'s answer).
        self.realtime_priority = realtime_priority
        self.scheduling = "normal"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vfconsole-loop", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def native_id(self) -> int | None:
        """The OS thread id (None before start)."""
        return self._thread.native_id

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            if self.realtime_priority is not None:
                self.scheduling = set_thread_realtime_priority(self.realtime_priority)
            self.timer.start()
            last = 0
            while not self._stop.is_set():
                k, late_s = self.timer.wait()
                self.loop.tick(late_s, max(0, k - last - 1))
                last = k
        except BaseException as exc:  # surfaced to the owner; the robot is left held
            self.error = exc
            self.loop.hold = True
            # On the compliance path a zero wrench is not zero motion (the robot's own
            # admittance follows the hand): pause it as well, whatever else fails.
            for stop in (lambda: self.loop.backend.servo_cf(np.zeros(6)),
                         lambda: self.loop.backend.state_command("pause")):
                try:
                    stop()
                except Exception:
                    pass
            raise
