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
#: How often a step's progress thread and :meth:`StopSignals.wait` look for a stop signal (s).
STOP_POLL_S = 0.1
#: Exit status of a start-up interrupted by Ctrl-C or SIGTERM (128 + SIGINT, as shells do).
EXIT_INTERRUPTED = 130


class Steps:
    """Numbered start-up steps printed to ``out`` (default stdout).

    ``total``: how many steps there will be (for ``[k/total]``). ``clock``: seconds
    (monotonic). ``stop_requested``: a callable, None until a stop signal came, then the text
    to add to the line a running step prints at once, that the console stops when the step
    ends (:meth:`StopSignals.stop_note`). Use::

        steps = Steps(4)
        with steps.step("loading anatomy phantom"):
            ...
        steps.elapsed_s   # since the Steps were made
    """

    def __init__(self, total: int, out=None, clock=time.perf_counter,
                 heartbeat_s: float = HEARTBEAT_S, t_start: float | None = None,
                 stop_requested=None) -> None:
        self.total = int(total)
        self.stop_requested = stop_requested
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
        ``... what: still running (n s)`` line each :attr:`heartbeat_s` (of real time); at
        the end ``... done in x s`` (the step's own time), or ``... failed after x s`` when
        it raises (the exception goes on)."""
        self.k += 1
        self.say(f"[{self.k}/{self.total}] {what} ...")
        t0 = self.clock()
        stop = threading.Event()

        def beat() -> None:
            told = False
            next_beat = time.monotonic() + self.heartbeat_s
            while not stop.wait(min(self.heartbeat_s, STOP_POLL_S)):
                note = None if told or self.stop_requested is None else self.stop_requested()
                if note is not None:
                    told = True
                    self.say(f"      ... stop requested: stopping when {what} ends{note}")
                if time.monotonic() >= next_beat:
                    next_beat = time.monotonic() + self.heartbeat_s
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


class BackgroundTask:
    """One function run in a thread of its own while the console goes on (the cache write
    of fields built at start-up, once the console serves); :meth:`finish` waits for it and
    returns the exception it raised, None when it returned. Not a daemon: the interpreter
    waits for it at exit too, so a cache entry is never cut short by a normal stop."""

    def __init__(self, name: str, fn) -> None:
        self.error: BaseException | None = None

        def run() -> None:
            try:
                fn()
            except BaseException as exc:  # reported by finish()
                self.error = exc

        self._thread = threading.Thread(target=run, name=name)
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def finish(self) -> BaseException | None:
        self._thread.join()
        return self.error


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

    While installed, either signal is only recorded (:attr:`received`); the main thread acts
    on it where it chooses: :meth:`check` between steps, :meth:`wait` while serving. The
    handler never raises into whatever the main thread runs at that instant, because such an
    interrupt broke what it landed in:

    - inside the threaded numba build of the distance fields it ended the process with
      SIGSEGV instead of a clean stop;
    - inside a numba compile (llvmlite's object-cache callback) it left the kernel half
      made: "no compiled object yet", reported as a backend error (exit 2);
    - inside code run by ``exec`` (dataclasses and models being defined while the servers'
      modules import) CPython 3.11 marks the interrupt unhandled even when it is caught, and
      ends the process by SIGINT after a clean stop (exit -2);
    - one SIGTERM during the loop step left the start-up hung (a CI run, 180 s).

    So a stop waits for the step that runs (tens of seconds at most: a real CT's field build,
    or the kernels' compile when the installation skipped ``vfconsole prepare``);
    :class:`Steps` says at once that the stop was seen (:meth:`stop_note`). While
    :attr:`quit_on_second` is true (start-up before the loop can command anything) a second
    signal ends the process at once, with :data:`EXIT_INTERRUPTED`: nothing is held open
    that a stop would close (the warm-up child dies with its parent; a half-written cache
    entry is a temporary folder the next start removes).
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self.quit_on_second = False
        self._previous: dict = {}

    def install(self) -> StopSignals:
        import os
        import signal

        def handler(signum, frame):
            if self.received is not None and self.quit_on_second:
                os.write(2, b"\nsecond stop signal: quitting at once\n")
                os._exit(EXIT_INTERRUPTED)
            self.received = signum

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, handler)
        return self

    def restore(self) -> None:
        import signal

        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    def stop_note(self) -> str | None:
        """None while no stop signal came; then what a second one would do, as text for
        :class:`Steps`' stop line ("" when it would only be recorded)."""
        if self.received is None:
            return None
        return " (a second Ctrl-C quits at once)" if self.quit_on_second else ""

    def check(self) -> None:
        """Raise KeyboardInterrupt if a stop signal came (a point where stopping is safe)."""
        if self.received is not None:
            raise KeyboardInterrupt

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` s, less once a stop signal came; whether one came."""
        deadline = time.monotonic() + timeout_s
        while self.received is None:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(left, STOP_POLL_S))
        return True

    def caused(self, exc: BaseException) -> bool:
        """Whether ``exc`` is (or came from) a stop signal."""
        return isinstance(exc, KeyboardInterrupt) or self.received is not None
