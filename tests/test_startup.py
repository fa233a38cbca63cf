"""``vfconsole run``'s start-up: per-step durations and progress, the URL only once ready, no
viser banner, the warm-up child reaped and stopped, Ctrl-C / SIGTERM honoured at every point
(console/app/startup.py, console/app/server.py:run_console)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from console import __version__
from console.app.launch import ConsoleProcess
from console.app.startup import BackgroundTask, Steps, WarmupChild


def test_steps_print_their_own_duration_and_progress():
    out = io.StringIO()
    now = [0.0]
    steps = Steps(2, out=out, clock=lambda: now[0], heartbeat_s=0.05)
    with steps.step("first"):
        now[0] += 3.0
    with steps.step("second"):
        now[0] += 1.5
        time.sleep(0.2)  # heartbeats come every 0.05 s of real time
    lines = out.getvalue().splitlines()
    assert lines[0] == "[1/2] first ..." and lines[1] == "      done in 3.0 s"
    assert lines[2] == "[2/2] second ..."
    assert lines[-1] == "      done in 1.5 s"  # its own time, not the 4.5 s since start
    beats = [ln for ln in lines if "second: still running" in ln]
    assert len(beats) >= 2
    assert steps.elapsed_s == pytest.approx(4.5)


def test_a_failing_step_says_so_and_raises():
    out = io.StringIO()
    steps = Steps(1, out=out, heartbeat_s=10.0)
    with pytest.raises(KeyboardInterrupt), steps.step("slow"):
        raise KeyboardInterrupt
    assert "slow: failed after" in out.getvalue()


def test_warmup_child_is_reaped_and_stopped():
    done = WarmupChild(subprocess.Popen([sys.executable, "-c", "pass"]))
    deadline = time.monotonic() + 30
    while done.running and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not done.running and done.proc.returncode == 0  # reaped: no zombie
    busy = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    child = WarmupChild(busy)
    assert child.running
    child.stop()
    assert busy.returncode is not None and not _alive(busy.pid)
    child.stop()  # idempotent
    WarmupChild(None).stop()


def test_a_background_task_is_waited_for_and_says_how_it_ended():
    """finish() joins the task (it ran to its end) and returns what it raised, None when it
    returned; running says whether it still runs."""
    import threading

    go, ran = threading.Event(), []
    task = BackgroundTask("test-ok", lambda: (go.wait(30), ran.append(1)))
    assert task.running and not ran
    go.set()
    assert task.finish() is None and ran == [1] and not task.running

    def fails():
        raise OSError(28, "No space left on device")

    error = BackgroundTask("test-fails", fails).finish()
    assert isinstance(error, OSError) and error.errno == 28


def _alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _all_gone(pids, timeout_s: float = 15.0) -> bool:
    """Whether every process of ``pids`` has ended within ``timeout_s`` (a child may take a
    moment after its parent: multiprocessing's resource tracker exits on its pipe's EOF)."""
    deadline = time.monotonic() + timeout_s
    while any(_alive(p) for p in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def _fresh(tmp_path: Path) -> dict:
    """A cache of its own: the warm-up child starts and the fields are built (a slow start)."""
    return {"VFCONSOLE_CACHE": str(tmp_path / "cache"),
            "VFCONSOLE_SESSIONS": str(tmp_path / "sessions")}


def test_ready_output_has_steps_no_viser_banner_and_the_url_last(tmp_path):
    proc = ConsoleProcess(env=_fresh(tmp_path), ready_timeout_s=300)
    marker = tmp_path / "cache" / f"warm-{__version__}"
    with proc:
        out = proc.output
        kids = _children(proc.pid())
        # The warm-up child goes on compiling while the console serves, and marks the
        # kernels warm when done; a stop before then kills it, and the next start is again
        # a first start. On a busy machine that takes a while after "ready": wait for it.
        deadline = time.monotonic() + 300
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert marker.exists(), "the warm-up child did not mark the kernels warm in 300 s"
    assert proc.proc.returncode == 0, out[-3000:]
    before_ready = out.split("vfconsole ready")[0]
    assert "Websocket" not in out and "╭" not in out  # viser's URL box is not printed
    assert proc.viewer_url not in before_ready  # the URL only once the console serves
    for k in range(1, 5):
        assert f"[{k}/4]" in before_ready
    assert before_ready.count("done in") == 4
    assert "built (cached once the console serves)" in before_ready
    assert "loaded from the cache" not in before_ready
    assert "first start of this installation" in before_ready
    sched = [ln for ln in before_ready.splitlines() if ln.startswith("loop scheduling:")]
    assert len(sched) == 1 and ("SCHED_FIFO" in sched[0] or "CAP_SYS_NICE" in sched[0])
    assert _all_gone(kids), "a child process outlived the console"
    # A second start of the same input says where its fields come from.
    again = ConsoleProcess(env=_fresh(tmp_path), ready_timeout_s=300)
    with again:
        out2 = again.output
    assert "loaded from the cache" in out2 and "first start" not in out2


@pytest.mark.parametrize("at, sig, after_s", [
    ("[1/4]", signal.SIGTERM, 0.0), ("[2/4]", signal.SIGTERM, 0.0),
    ("[3/4]", signal.SIGTERM, 0.0), ("[4/4]", signal.SIGTERM, 0.0),
    # Inside the servers' start (their modules import, exec() defining models): CPython
    # once turned an interrupt caught there into an exit by SIGINT (-2).
    ("[4/4]", signal.SIGTERM, 0.3), ("vfconsole ready", signal.SIGTERM, 0.0),
    ("[2/4]", signal.SIGINT, 0.0), ("[4/4]", signal.SIGINT, 0.0)])
def test_a_signal_at_any_point_stops_cleanly(tmp_path, at, sig, after_s):
    proc = ConsoleProcess(env={**_fresh(tmp_path), "PYTHONFAULTHANDLER": "1"}).spawn()
    try:
        assert proc.wait_for_line(at, timeout_s=300), proc.output[-3000:]
        kids = _children(proc.pid())
        time.sleep(after_s)
        os.kill(proc.pid(), sig)
        code = _wait_or_dump(proc, 180)  # a signal during a step waits for the step
    finally:
        proc.kill()
    out = proc.output
    assert "Traceback" not in out, out[-3000:]
    if at == "vfconsole ready":
        assert code == 0 and "vfconsole stopped." in out
    else:
        # Interrupted during start-up (or, when the signal raced the last step, stopped).
        assert code in (130, 0), out[-3000:]
        assert "start-up interrupted" in out or "vfconsole stopped." in out
    assert _all_gone(kids), "a child process outlived the console"


def _wait_or_dump(proc: ConsoleProcess, timeout_s: float) -> int:
    """The exit code of ``proc`` within ``timeout_s``; else a failure with its output and
    every thread's stack (faulthandler, ``PYTHONFAULTHANDLER``, dumps them on SIGABRT)."""
    try:
        return proc.proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid(), signal.SIGABRT)
        try:
            proc.proc.wait(30)
        except subprocess.TimeoutExpired:
            pass
        deadline = time.monotonic() + 10  # the reader thread takes the last lines
        while "Current thread" not in proc.output and time.monotonic() < deadline:
            time.sleep(0.1)
        pytest.fail(f"no exit {timeout_s} s after the signal:\n{proc.output[-12000:]}")


def test_a_stop_signal_is_only_recorded_until_checked():
    """The handler raises nothing into the running code (StopSignals says what that broke);
    check() raises at the caller's point, wait() returns as soon as a signal came."""
    from console.app.startup import StopSignals

    signals = StopSignals().install()
    try:
        assert not signals.wait(0.05) and signals.received is None
        signals.check()  # nothing came: no raise
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(100):  # the handler has run by now (main thread, bytecodes)
            time.sleep(0.001)
        assert signals.received == signal.SIGTERM  # recorded, and the loop above finished
        t0 = time.monotonic()
        assert signals.wait(30.0) and time.monotonic() - t0 < 1.0
        with pytest.raises(KeyboardInterrupt):
            signals.check()
        assert signals.caused(RuntimeError("from a step that ended badly"))
    finally:
        signals.restore()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_stop_inside_exec_code_leaves_a_clean_exit_status():
    """CPython 3.11 ends a process by SIGINT, after a clean exit, when a KeyboardInterrupt
    passed through code run by exec() even though it was caught (the servers' imports define
    dataclasses that way). With StopSignals nothing is raised there: exit 130, as returned."""
    script = (
        "import os, signal, sys\n"
        "from console.app.startup import StopSignals\n"
        "s = StopSignals().install()\n"
        "exec('import os, signal, time\\nos.kill(os.getpid(), signal.SIGTERM)\\n'\n"
        "     'for _ in range(50): time.sleep(0.002)')\n"
        "try:\n"
        "    s.check()\n"
        "except KeyboardInterrupt:\n"
        "    sys.exit(130)\n"
        "sys.exit(1)\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=str(Path(__file__).parents[1]),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 130, (done.returncode, done.stderr)


def test_a_running_step_says_at_once_that_a_stop_came():
    out = io.StringIO()
    requested = []
    steps = Steps(1, out=out, heartbeat_s=30.0, stop_requested=lambda: "" if requested else None)
    with steps.step("distance fields"):
        requested.append(signal.SIGINT)
        deadline = time.monotonic() + 30
        while "stop requested" not in out.getvalue() and time.monotonic() < deadline:
            time.sleep(0.01)
    lines = out.getvalue().splitlines()
    assert lines[1] == "      ... stop requested: stopping when distance fields ends"
    assert lines.count(lines[1]) == 1 and lines[-1].startswith("      done in")


def test_a_second_stop_signal_quits_at_once_while_allowed():
    """During start-up before the loop (quit_on_second) a second signal ends the process at
    once with EXIT_INTERRUPTED (130); without quit_on_second the second is only recorded."""
    script = (
        "import os, signal, sys, time\n"
        "from console.app.startup import StopSignals\n"
        "s = StopSignals().install()\n"
        "s.quit_on_second = sys.argv[1] == 'quit'\n"
        "os.kill(os.getpid(), signal.SIGINT)\n"
        "for _ in range(50): time.sleep(0.002)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "for _ in range(50): time.sleep(0.002)\n"
        "print('still here', s.received, flush=True)\n"
        "sys.exit(3)\n")
    cwd = str(Path(__file__).parents[1])
    quit_ = subprocess.run([sys.executable, "-c", script, "quit"], cwd=cwd,
                           capture_output=True, text=True, timeout=60)
    assert quit_.returncode == 130 and "still here" not in quit_.stdout, quit_
    assert "second stop signal: quitting at once" in quit_.stderr
    held = subprocess.run([sys.executable, "-c", script, "hold"], cwd=cwd,
                          capture_output=True, text=True, timeout=60)
    assert held.returncode == 3 and f"still here {int(signal.SIGTERM)}" in held.stdout, held


def test_two_ctrl_c_during_the_field_build_end_the_start_up(tmp_path):
    """The impatient operator's second Ctrl-C: exit 130 at once (or, if the step ended
    between the two, the clean interrupted start-up), and no child left behind."""
    proc = ConsoleProcess(env={**_fresh(tmp_path), "PYTHONFAULTHANDLER": "1"}).spawn()
    try:
        assert proc.wait_for_line("[2/4]", timeout_s=300), proc.output[-3000:]
        kids = _children(proc.pid())
        os.kill(proc.pid(), signal.SIGINT)
        time.sleep(0.02)
        os.kill(proc.pid(), signal.SIGINT)
        code = _wait_or_dump(proc, 180)
    finally:
        proc.kill()
    out = proc.output
    assert code == 130 and "Traceback" not in out, out[-3000:]
    assert "second stop signal" in out or "start-up interrupted" in out, out[-3000:]
    assert _all_gone(kids), "a child process outlived the console"
