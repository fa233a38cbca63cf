"""What ``vfconsole run`` prints while it starts: numbered steps, each with its own duration,
and a progress line every :data:`HEARTBEAT_S` while a step runs longer than that.

The operator watches a terminal that may sit for tens of seconds on a busy machine; a silent
gap reads as a hang. So every step says when it starts, how long it took (its own time, not
the time since start-up), and, while it runs, that it still runs. Nothing here knows what a
step does: callers wrap their work in :meth:`Steps.step`.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time

#: A step running longer than this prints a progress line, and again every this (s).
HEARTBEAT_S = 2.0


class Steps:
    """Numbered start-up steps printed to ``out`` (default stdout).

    ``total``: how many steps there will be (for ``[k/total]``). ``clock``: seconds
    (monotonic). Use::

        steps = Steps(4)
        with steps.step("loading anatomy phantom"):
            ...
        steps.elapsed_s   # since the Steps were made
    """

    def __init__(self, total: int, out=None, clock=time.perf_counter,
                 heartbeat_s: float = HEARTBEAT_S, t_start: float | None = None) -> None:
        self.total = int(total)
        self.out = out if out is not None else sys.stdout
        self.clock = clock
        self.heartbeat_s = float(heartbeat_s)
        self.t0 = clock() if t_start is None else float(t_start)
        self.k = 0
        self._lock = threading.Lock()

    @property
    def elapsed_s(self) -> float:
        return self.clock() - self.t0

    def say(self, text: str) -> None:
        """One line (flushed), never interleaved with a heartbeat."""
        with self._lock:
            print(text, file=self.out, flush=True)

    @contextlib.contextmanager
    def step(self, what: str):
        """Print ``[k/N] what ...``; while the body runs past :attr:`heartbeat_s`, a
        ``... what: still running (n s)`` line each :attr:`heartbeat_s`; at the end
        ``... done in x s`` (the step's own time), or ``... failed after x s`` when it
        raises (the exception goes on)."""
        self.k += 1
        self.say(f"[{self.k}/{self.total}] {what} ...")
        t0 = self.clock()
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.heartbeat_s):
                self.say(f"      ... {what}: still running ({self.clock() - t0:.0f} s)")

        ticker = threading.Thread(target=beat, name="vfconsole-startup-progress", daemon=True)
        ticker.start()
        try:
            yield self
        except BaseException:
            stop.set()
            ticker.join()
            self.say(f"      {what}: failed after {self.clock() - t0:.1f} s")
            raise
        stop.set()
        ticker.join()
        self.say(f"      done in {self.clock() - t0:.1f} s")


class WarmupChild:
    """The kernel-compiling child process of a first start (``console/warmup.py``), or none.

    :attr:`running` reaps it when it has ended (no zombie); :meth:`stop` ends it if it still
    runs (SIGTERM, then SIGKILL after ``timeout_s``) and reaps it; idempotent. The child also
    dies with the console if the console is killed outright (``warmup.start_if_cold`` asks
    the kernel for that).
    """

    def __init__(self, proc) -> None:
        self.proc = proc

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except Exception:  # TimeoutExpired: make sure it goes
                proc.kill()
                proc.wait()
        else:
            proc.wait()


class StopSignals:
    """Ctrl-C (SIGINT) and SIGTERM stop the console the same way, at any point.

    While installed, either signal raises KeyboardInterrupt in the main thread and is
    remembered in :attr:`received`. An interrupt raised inside compiled code does not always
    surface as KeyboardInterrupt (numba turns it into a SystemError chain), so callers ask
    :meth:`caused` whether an exception is the interrupt's doing rather than a fault.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict = {}
        self._deferring = 0

    def install(self) -> StopSignals:
        import signal

        def handler(signum, frame):
            self.received = signum
            if not self._deferring:
                raise KeyboardInterrupt

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, handler)
        return self

    def restore(self) -> None:
        import signal

        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    @contextlib.contextmanager
    def deferred(self):
        """Inside the block a stop signal is only remembered; it is raised (KeyboardInterrupt)
        as the block ends. For native work that an exception raised into it at a random point
        can crash: a SIGTERM during the distance-field build (numba kernels on several
        threads) once ended the process with SIGSEGV instead of a clean stop."""
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1
        if self.received is not None and not self._deferring:
            raise KeyboardInterrupt

    def caused(self, exc: BaseException) -> bool:
        """Whether ``exc`` is (or came from) a stop signal."""
        return isinstance(exc, KeyboardInterrupt) or self.received is not None
