"""Shared ROS 1 test fixtures: one real ``rosmaster`` on loopback per test process, and the
sim node as a subprocess (``tests/test_ros.py``, ``tests/test_ros_console.py``).

rospy allows one node per process and binds it to the master it first registered with, so
every ROS test module of a pytest run shares one master: :func:`master_env` starts it on
the first call and stops it when the process exits.
Without ROS, :func:`require_ros` skips the test with the reason, or fails when ``CI`` is set.
A test module wraps :func:`master_env` in its own ``rosmaster`` fixture.
"""

from __future__ import annotations

import atexit
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from console.robots import ros1

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 200.0
ROS_ENV = ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR")
#: A gap this long (ms) between two of the sim node's own ticks is a stall of the machine: it
#: stopped the simulated robot too (docs/architecture.md); with delivery, past stale_s (100 ms).
STALL_MS = 80.0

_master: dict = {}


def require_ros() -> None:
    """Skip (fail under ``CI``) when ROS 1 is not importable here."""
    ok, why = ros1.available()
    if not ok:
        if os.environ.get("CI"):
            pytest.fail(f"ROS 1 is required in CI: {why}", pytrace=False)
        pytest.skip(f"ROS 1 not importable: {why}")


def robot_stalled(fault_messages: list[str], node_stats: dict) -> bool:
    """Whether the console latched only stale-stream or overrun faults (``fault_messages``)
    over a window in which the sim node's own ticks stalled (``node_stats``, since its last
    ``reset_stats``; :data:`STALL_MS`): the machine's doing, not the console's."""
    return (bool(fault_messages) and node_stats["node_max_gap_ms"] >= STALL_MS
            and all("stale" in m or m.startswith("overrun") for m in fault_messages))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def master_env() -> dict:
    """The environment of this process's rosmaster (started once; ROS_* set here too)."""
    if _master:
        return _master["env"]
    port = _free_port()
    home = tempfile.mkdtemp(prefix="vfconsole-ros-")
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}",
               ROS_HOSTNAME="127.0.0.1", ROS_HOME=home, ROS_LOG_DIR=home)
    saved = {k: os.environ.get(k) for k in ROS_ENV}
    exe = "/usr/bin/rosmaster" if Path("/usr/bin/rosmaster").exists() else "rosmaster"
    proc = subprocess.Popen([exe, "--core", "-p", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.environ.update({k: env[k] for k in ROS_ENV})
    r = ros1.ros()
    deadline = time.monotonic() + 10
    while not r.rosgraph.is_master_online(env["ROS_MASTER_URI"]):
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail("rosmaster did not come up")
        time.sleep(0.05)
    ros1.ensure_node("vfconsole_test")
    _master.update(env=env, proc=proc, saved=saved)
    atexit.register(_stop_master)
    return env


def _stop_master() -> None:
    proc = _master.get("proc")
    if proc is None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
    for k, v in _master["saved"].items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


class Node:
    """A sim node subprocess, its stats and its control topic.

    ``command``: how it is started (default ``python -m console.robots.sim_node``; the
    console tests start ``vfconsole sim-node``, i.e. ``python -m console.cli sim-node``)."""

    def __init__(self, env, ns: str, *args: str, command: tuple[str, ...] | None = None,
                 rate_hz: float = RATE_HZ) -> None:
        r = ros1.ros()
        self.ns = ns
        cmd = command or ("-m", "console.robots.sim_node")
        self.proc = subprocess.Popen(
            [sys.executable, *cmd, "--ns", ns, "--rate", str(rate_hz), *args], env=env,
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.stats: dict = {}
        self._sub = r.rospy.Subscriber(ros1.join_ns(ns, "sim/stats"), r.std_msgs.String,
                                       self._on_stats, queue_size=1)
        self._pub = r.rospy.Publisher(ros1.join_ns(ns, "sim/control"), r.std_msgs.String,
                                      queue_size=10, latch=False)
        self.wait_for(lambda s: True, 30, "the sim node's first stats")
        deadline = time.monotonic() + 5  # our publisher connected to the node
        while self._pub.get_num_connections() < 1 and time.monotonic() < deadline:
            time.sleep(0.01)

    def _on_stats(self, msg) -> None:
        self.stats = json.loads(msg.data)

    def control(self, **doc) -> None:
        self._pub.publish(ros1.ros().std_msgs.String(data=json.dumps(doc)))

    def wait_for(self, pred, timeout_s: float, what: str) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"sim node exited: {self.proc.stdout.read()}")
            s = self.stats
            if s and pred(s):
                return s
            time.sleep(0.01)
        pytest.fail(f"timed out waiting for {what}; last stats {self.stats}")

    def fresh_stats(self) -> dict:
        t = self.stats.get("t", 0)
        return self.wait_for(lambda s: s["t"] > t, 2, "fresh stats")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(5)

    def close(self) -> None:
        self._sub.unregister()
        self._pub.unregister()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
