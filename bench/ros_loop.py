"""Benchmark: the console's loop on the REMS backend over real ROS 1, against the sim node.

Starts a ``rosmaster`` on a free loopback port, the sim node (a subprocess speaking the REMS
topics) and, in this process, the REMS backend with the real control loop on the phantom
(paced by the robot's ``measured_cf``, as ``vfconsole run --backend rems`` runs it), the
robot enabled and the virtual hand pulling gently. At 200 and 500 Hz it prints the rate at
which ``compliance/servo_cf`` arrives at the node and the end-to-end latency from the node
publishing ``measured_cf`` to its receiving the ``servo_cf`` that answers it (p50/p99, both
on this machine's wall clock), beside the configured rate and the robot's period as ratios.
Target: ≥ 95 % of the rate; p99 latency well under one period.

    python bench/ros_loop.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.robots import ros1  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_rate(rate_hz: float, seconds: float, seg, fields, env) -> dict:
    from console.control.params import LiveParams, ParamStore
    from console.frames import invert
    from console.loop import ControlLoop, LoopConfig, LoopThread
    from console.rigs import place_anatomy
    from console.robots import scenarios
    from console.robots.rems import RobotPacedTimer, make_rems_backend
    from console.robots.sim_node import make_sim

    r = ros1.ros()
    ns = f"/REMS/Bench{int(rate_hz)}"
    node = subprocess.Popen([sys.executable, "-m", "console.robots.sim_node", "--ns", ns,
                             "--rate", str(rate_hz)], env=env, cwd=HERE.parent,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stats: dict = {}
    sub = r.rospy.Subscriber(f"{ns}/sim/stats", r.std_msgs.String,
                             lambda m: stats.update(json.loads(m.data)), queue_size=1)
    ctl = r.rospy.Publisher(f"{ns}/sim/control", r.std_msgs.String, queue_size=10)
    try:
        deadline = time.monotonic() + 30
        while not stats or ctl.get_num_connections() < 1:
            if time.monotonic() > deadline or node.poll() is not None:
                raise RuntimeError("the sim node did not start")
            time.sleep(0.05)
        backend = make_rems_backend(ns, rate_hz, "mm")
        model = make_sim()
        target = "Bony Labyrinth"
        u = scenarios.clear_approach(seg, fields, target)
        start = scenarios.structure_entry(seg, target, u) - 8.0 * u
        T_robot_image = place_anatomy(model, start)
        bias = model.sensor_bias()
        cfg = LoopConfig(T_image_robot=invert(T_robot_image), p_ee_tip=model.T_ee_tip[:3, 3],
                         gravity=lambda T, w: w - model.ground_truth_load(T) - bias,
                         rate_hz=rate_hz)
        loop = ControlLoop(backend, fields, ParamStore(LiveParams.from_preset(fields.names)),
                           cfg)

        def send(**doc):
            ctl.publish(r.std_msgs.String(data=json.dumps(doc)))

        for _ in range(5):  # load every compiled kernel before the timed thread runs
            backend.wait_for_data(0.1)
            loop.tick()
        gil = time_python_and_compiled(loop)
        send(gui="enable", reset_hand=True)
        th = LoopThread(loop, timer=RobotPacedTimer(backend, 1.0 / rate_hz))
        th.start()
        time.sleep(0.1)
        loop.operator_enable = True
        time.sleep(0.2)
        hand = T_robot_image[:3, :3] @ (start + 2.0 * u) + T_robot_image[:3, 3]
        send(reset_stats=True, hand_target=hand.tolist())
        time.sleep(seconds)
        t = stats["t"]
        while stats["t"] == t:
            time.sleep(0.01)
        out = dict(stats)
        out["loop"] = th.timer.stats()
        out["faults"] = list(loop.faults)
        th.stop()
        out["gil"] = gil.result()
        send(gui="disable")
        backend.close()
        return out
    finally:
        sub.unregister()
        ctl.unregister()
        node.send_signal(signal.SIGINT)
        try:
            node.wait(5)
        except subprocess.TimeoutExpired:
            node.kill()


class time_python_and_compiled:  # noqa: N801 (a context of two patches)
    """Per tick of ``loop``: its wall time in ``ControlLoop.tick`` (Python: reading the
    backend's latest messages, publishing the command; it holds the GIL or waits for it)
    and within it the compiled core (``tick_kernel.run_ticks``, without the GIL)."""

    def __init__(self, loop) -> None:
        from console.loop import tick_kernel as tk

        self.tk, self.loop = tk, loop
        self.acc = {"tick": 0.0, "core": 0.0, "n": 0}
        self._core, self._tick = tk.run_ticks, loop.tick
        acc = self.acc

        def core(*a):
            t = time.perf_counter()
            out = self._core(*a)
            acc["core"] += time.perf_counter() - t
            return out

        def tick(*a, **k):
            t = time.perf_counter()
            snap = self._tick(*a, **k)
            acc["tick"] += time.perf_counter() - t
            acc["n"] += 1
            return snap

        tk.run_ticks = core
        loop.tick = tick

    def result(self) -> dict:
        self.tk.run_ticks = self._core
        del self.loop.tick
        n = max(1, self.acc["n"])
        return {"python_us": 1e6 * (self.acc["tick"] - self.acc["core"]) / n,
                "compiled_us": 1e6 * self.acc["core"] / n, "ticks": self.acc["n"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    ok, why = ros1.available()
    if not ok:
        print(why, file=sys.stderr)
        return 2
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import load_or_build
    from console.control.timing import configure_realtime

    port = free_port()
    home = tempfile.mkdtemp(prefix="vfconsole-ros-")
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}",
               ROS_HOSTNAME="127.0.0.1", ROS_HOME=home, ROS_LOG_DIR=home)
    os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME",
                                           "ROS_LOG_DIR")})
    master = subprocess.Popen(["rosmaster", "--core", "-p", str(port)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        r = ros1.ros()
        while not r.rosgraph.is_master_online(env["ROS_MASTER_URI"]):
            time.sleep(0.05)
        ros1.ensure_node("vfconsole_bench")
        seg = make_phantom()
        fields, _ = load_or_build(seg, progress=False)
        configure_realtime(switch_interval_s=5e-4)  # as the console: gc.freeze, switch interval
        print(f"{args.seconds:g} s per rate, sim node subprocess <-> REMS backend + loop, "
              f"loopback, {os.cpu_count()} cores")
        for rate in (200.0, 500.0):
            s = run_rate(rate, args.seconds, seg, fields, env)
            period_ms = 1e3 / rate
            print(f"{rate:5.0f} Hz: servo_cf received {s['servo_cf_rate_hz']:7.1f} Hz "
                  f"({s['servo_cf_rate_hz'] / rate:.3f}x the configured rate, "
                  f"{s['servo_cf_count']} msgs); measured_cf -> servo_cf latency "
                  f"p50 {s['latency_ms_p50']:.2f} ms, p99 {s['latency_ms_p99']:.2f} ms "
                  f"({s['latency_ms_p50'] / period_ms:.2f}x / "
                  f"{s['latency_ms_p99'] / period_ms:.2f}x the {period_ms:.1f} ms period); "
                  f"loop {s['loop'].rate_hz:.1f} Hz, "
                  f"missed {s['loop'].missed}; node late max {s['node_late_max_ms']:.1f} ms, "
                  f"missed {s['node_missed']}; faults {s['faults'] or 'none'}")
            g = s["gil"]
            print(f"       loop thread per tick: Python (ROS reads and publish, holding the "
                  f"GIL or waiting for it) {g['python_us']:.0f} µs, compiled core without "
                  f"the GIL {g['compiled_us']:.0f} µs ({g['ticks']} ticks)")
        print("target: >= 0.95x the rate; p99 latency < 1x the period")
    finally:
        master.send_signal(signal.SIGINT)
        master.wait(5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
