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

from console.app.launch import ConsoleProcess
from console.app.startup import Steps, WarmupChild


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
    with proc:
        out = proc.output
        kids = _children(proc.pid())
    assert proc.proc.returncode == 0, out[-3000:]
    before_ready = out.split("vfconsole ready")[0]
    assert "Websocket" not in out and "╭" not in out  # viser's URL box is not printed
    assert proc.viewer_url not in before_ready  # the URL only once the console serves
    for k in range(1, 5):
        assert f"[{k}/4]" in before_ready
    assert before_ready.count("done in") == 4
    assert "built and cached" in before_ready and "loaded from the cache" not in before_ready
    assert "first start of this installation" in before_ready
    sched = [ln for ln in before_ready.splitlines() if ln.startswith("loop scheduling:")]
    assert len(sched) == 1 and ("SCHED_FIFO" in sched[0] or "CAP_SYS_NICE" in sched[0])
    assert _all_gone(kids), "a child process outlived the console"
    # A second start of the same input says where its fields come from.
    again = ConsoleProcess(env=_fresh(tmp_path), ready_timeout_s=300)
    with again:
        out2 = again.output
    assert "loaded from the cache" in out2 and "first start" not in out2


@pytest.mark.parametrize("at, sig", [
    ("[1/4]", signal.SIGTERM), ("[2/4]", signal.SIGTERM), ("[3/4]", signal.SIGTERM),
    ("[4/4]", signal.SIGTERM), ("vfconsole ready", signal.SIGTERM),
    ("[2/4]", signal.SIGINT), ("[4/4]", signal.SIGINT)])
def test_a_signal_at_any_point_stops_cleanly(tmp_path, at, sig):
    proc = ConsoleProcess(env=_fresh(tmp_path)).spawn()
    try:
        assert proc.wait_for_line(at, timeout_s=300), proc.output[-3000:]
        kids = _children(proc.pid())
        os.kill(proc.pid(), sig)
        code = proc.proc.wait(180)  # a signal during [1/4] or [2/4] waits for the step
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


def test_a_stop_signal_inside_deferred_work_is_raised_when_the_work_ends():
    from console.app.startup import StopSignals

    signals = StopSignals().install()
    finished = False
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals.deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(100):  # the handler has run by now (main thread, bytecodes)
                    time.sleep(0.001)
                finished = True  # the work was not interrupted
        assert finished and signals.received == signal.SIGTERM
    finally:
        signals.restore()
