"""The simulated REMS as a ROS 1 node speaking exactly the REMS's CRTK topics.

``vfconsole sim-node [--ns /REMS/Research] [--rate 200] [--units mm|m] [--remote-enable]``
(or ``python -m console.robots.sim_node``). The physics runs at 1 kHz (the simulator's own
admittance law, as in-process); the node publishes ``measured_cp``/``measured_cf`` at
``--rate``, ``measured_js``/``setpoint_cp``/tracker at ≤ 100 Hz, ``operating_state`` on
every change and at 10 Hz; it follows ``compliance/servo_cf``, ``servo_cv``, ``move_cp``,
``move_jp`` (sensor_msgs/JointState positions; CRTK's move_jp carries no speed, so the node
moves at ``MOVE_JP_SPEED`` of each joint's velocity limit, as the calibration sweeps ask),
``state_command``
(see ``console/robots/rems.py`` for types and units). Its tracker (an ideal one: no noise,
no dropouts) publishes geometry_msgs/PoseStamped at ≤ 100 Hz (``SLOW_HZ``), frame_id
``tracker``, in ``--tracker-units`` (quaternion x, y, z, w), with the header stamp of the
same tick's ``measured_cp``:
``<prefix>/<drill>/measured_cp`` = ``T_TRACKER_ROBOT @ T_robot_ee @ T_EE_MARKER`` (the drill
marker, rigidly on the flange) and ``<prefix>/<ref>/measured_cp`` =
``T_TRACKER_ROBOT @ T_ROBOT_REF`` (the anatomy reference marker, fixed in the robot frame);
``--tracker-prefix`` (default ``/atracsys``), ``--markers DRILL REF`` (default
``drill ref``). The three transforms are this module's constants (the ground truth).

Like the REMS, it enables only from "its GUI" unless ``--remote-enable``: the GUI is the
``<ns>/sim/control`` topic (std_msgs/String, JSON): ``{"gui": "enable"|"disable"}``,
``{"hand_target": [x, y, z] | null}`` (robot frame, mm: the virtual surgeon's hand),
``{"reset_hand": true}``, ``{"fault": "freeze"|...|null}``, ``{"reset_stats": true}``.
A watchdog drops F_C to zero when no ``servo_cf`` arrives for 50 ms (a console that died
must not leave its last wrench applied). ``<ns>/sim/stats`` (String, JSON, 5 Hz): servo_cf
count, rate and latency since the last reset (latency = arrival − the answered
``measured_cf``'s stamp, both on this machine's wall clock), commands received while not
ENABLED, the state, the true tip position (mm) and hand force (N); and the node's own pace
since the last reset — ``measured_cf`` samples published and the longest gap between two of
its ticks (ms) — so that a client can tell its own pace from what the machine let the robot
do (a host that stalls this VM stalls the simulated robot too; the real REMS runs on its
own controller).

The simulator's configuration comes from :func:`make_sim` (``--seed``), so a client can build
the same model in-process for load compensation (the exact load and bias, until calibration).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np

from ..frames import axis_angle_to_matrix, make_transform
from . import ros1
from .base import OperatingState
from .rems import (
    UNITS,
    pose_from_msg,
    pose_to_msg,
    twist_from_msg,
    wrench_from_msg,
    wrench_to_msg,
)
from .sim import SimConfig, SimulatedREMS
from .sim_physics import ForceSensor

PHYSICS_HZ = 1000.0
#: move_jp speed (fraction of each joint's velocity limit): the wizard's sweep speed.
MOVE_JP_SPEED = 0.3
#: move_cp tip speed, mm/s (CRTK's move_cp carries none: the robot's own; ``--move-speed``).
MOVE_CP_SPEED_MM_S = 20.0
WATCHDOG_S = 0.05
#: measured_js, setpoint_cp and the tracker publish at most this often (Python publishing
#: every topic at 500 Hz saturates 2 cores; the loop needs only measured_cp/measured_cf).
SLOW_HZ = 100.0
#: Where the simulated tracker sits: T_tracker_robot (mm), camera 1.2 m in front of the base.
T_TRACKER_ROBOT = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -200.0],
                            [1.0, 0.0, 0.0, 1200.0], [0.0, 0.0, 0.0, 1.0]])
#: The reference marker, fixed in the robot frame (mm).
T_ROBOT_REF = np.array([[1.0, 0.0, 0.0, 80.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -600.0],
                        [0.0, 0.0, 0.0, 1.0]])
#: The drill marker on the flange: T_ee_marker (mm), 40° about (1, 2, 3), offset from the
#: flange like a real marker mount (what hand-eye calibration estimates).
T_EE_MARKER = make_transform(axis_angle_to_matrix([1.0, 2.0, 3.0], np.deg2rad(40.0)),
                             [55.0, 20.0, -90.0])


def make_sim(seed: int = 0, rate_hz: float = PHYSICS_HZ) -> SimulatedREMS:
    """The simulated REMS the node runs (the same as ``trial.sim_rig`` builds)."""
    return SimulatedREMS(SimConfig(sensor=ForceSensor(seed=seed), rate_hz=rate_hz))


class SimNode:
    """The node's state; :meth:`run` publishes until :meth:`stop` (or ROS shutdown)."""

    def __init__(self, ns: str = "/REMS/Research", rate_hz: float = 200.0, units: str = "mm",
                 remote_enable: bool = False, seed: int = 0, tracker_prefix: str = "/atracsys",
                 tracker_units: str = "mm", markers: tuple[str, str] = ("drill", "ref"),
                 move_speed_mm_s: float = MOVE_CP_SPEED_MM_S) -> None:
        if not (np.isfinite(move_speed_mm_s) and move_speed_mm_s > 0):
            raise ValueError(f"move speed {move_speed_mm_s!r} mm/s: must be > 0")
        self.move_speed_mm_s = float(move_speed_mm_s)
        if units not in UNITS or tracker_units not in UNITS:
            raise ValueError(f"units must be one of {', '.join(UNITS)}")
        if len(markers) != 2 or markers[0] == markers[1]:
            raise ValueError(f"markers {markers!r}: two distinct names (drill, ref)")
        self.r = r = ros1.ros()
        ros1.ensure_node("rems_sim")
        self.ns, self.rate_hz, self.scale = ns, float(rate_hz), UNITS[units]
        self.tscale = UNITS[tracker_units]
        self.remote_enable = remote_enable
        self._slow_every = max(1, int(round(self.rate_hz / SLOW_HZ)))
        self.sim = make_sim(seed)
        self.sim.reset_hand()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._last_cf_cmd = 0.0
        self._lat: list[float] = []
        self._cmd_times: list[float] = []
        self._not_enabled_cmds = 0
        self._cf_published = 0  # valid measured_cf samples since the last reset_stats
        self._max_gap_s = 0.0  # longest interval between two ticks since then
        rospy, gm, sm, std, crtk = r.rospy, r.geometry_msgs, r.sensor_msgs, r.std_msgs, \
            r.crtk_msgs
        t = lambda name: ros1.join_ns(ns, name)  # noqa: E731
        self.pub_cp = rospy.Publisher(t("measured_cp"), gm.PoseStamped, queue_size=1,
                                      tcp_nodelay=True)
        self.pub_sp = rospy.Publisher(t("setpoint_cp"), gm.PoseStamped, queue_size=1)
        self.pub_cf = rospy.Publisher(t("measured_cf"), gm.WrenchStamped, queue_size=1,
                                      tcp_nodelay=True)
        self.pub_js = rospy.Publisher(t("measured_js"), sm.JointState, queue_size=1)
        self.pub_state = rospy.Publisher(t("operating_state"), crtk.OperatingState,
                                         queue_size=10, latch=True)
        self.pub_stats = rospy.Publisher(t("sim/stats"), std.String, queue_size=1, latch=True)
        self.pub_trk = [rospy.Publisher(ros1.join_ns(tracker_prefix, f"{m}/measured_cp"),
                                        gm.PoseStamped, queue_size=1) for m in markers]
        kw = {"queue_size": 1, "tcp_nodelay": True}
        self.subs = [
            rospy.Subscriber(t("compliance/servo_cf"), gm.WrenchStamped, self._on_servo_cf, **kw),
            rospy.Subscriber(t("servo_cv"), gm.TwistStamped, self._on_servo_cv, **kw),
            rospy.Subscriber(t("move_cp"), gm.PoseStamped, self._on_move_cp, queue_size=1),
            rospy.Subscriber(t("move_jp"), sm.JointState, self._on_move_jp, queue_size=1),
            rospy.Subscriber(t("state_command"), crtk.StringStamped, self._on_state_command,
                             queue_size=10),
            rospy.Subscriber(t("sim/control"), std.String, self._on_control, queue_size=50),
        ]
        self._msgs = (gm.PoseStamped(), gm.WrenchStamped(), sm.JointState(), gm.PoseStamped())

    # ------------------------------------------------------------------ inputs
    def _enabled(self) -> bool:
        return self.sim.operating_state().state is OperatingState.ENABLED

    def _on_servo_cf(self, msg) -> None:
        now_wall = time.time()
        with self._lock:
            self._cmd_times.append(time.monotonic())
            s = msg.header.stamp
            if s.secs or s.nsecs:
                self._lat.append(now_wall - s.to_sec())
            if not self._enabled():
                self._not_enabled_cmds += 1
            self._last_cf_cmd = time.monotonic()
            self.sim.servo_cf(wrench_from_msg(msg, self.scale))

    def _on_servo_cv(self, msg) -> None:
        with self._lock:
            if not self._enabled():
                self._not_enabled_cmds += 1
            self.sim.servo_cv(twist_from_msg(msg, self.scale))

    def _on_move_cp(self, msg) -> None:
        with self._lock:
            if not self._enabled():
                self._not_enabled_cmds += 1
                return
            try:
                self.sim.move_cp(pose_from_msg(msg, self.scale), self.move_speed_mm_s)
            except ValueError as exc:
                self.r.rospy.logwarn(f"move_cp refused: {exc}")

    def _on_move_jp(self, msg) -> None:
        with self._lock:
            if not self._enabled():
                self._not_enabled_cmds += 1
                return
            q = np.asarray(msg.position, dtype=np.float64)
            if q.shape != (5,):
                self.r.rospy.logwarn(f"move_jp refused: {q.size} positions, the REMS has 5")
                return
            try:
                self.sim.move_jp(q * np.array([self.scale] * 3 + [1.0, 1.0]),
                                 speed=MOVE_JP_SPEED)
            except ValueError as exc:
                self.r.rospy.logwarn(f"move_jp refused: {exc}")

    def _on_state_command(self, msg) -> None:
        cmd = msg.string.strip().lower()
        if cmd == "enable" and not self.remote_enable:
            self.r.rospy.logwarn("state_command enable ignored: enable in the GUI (sim/control)")
            return
        with self._lock:
            try:
                self.sim.state_command(cmd)
            except ValueError as exc:
                self.r.rospy.logwarn(str(exc))

    def _on_control(self, msg) -> None:
        try:
            doc = json.loads(msg.data)
        except ValueError:
            self.r.rospy.logwarn(f"sim/control: not JSON: {msg.data!r}")
            return
        with self._lock:
            if "gui" in doc:
                self.sim.state_command(doc["gui"])
            if "hand_target" in doc:
                v = doc["hand_target"]
                self.sim.set_hand_target(None if v is None else np.asarray(v, dtype=float))
            if doc.get("reset_hand"):
                self.sim.reset_hand()
            if "fault" in doc:
                self.sim.inject(doc["fault"])
            if doc.get("reset_stats"):
                self._lat.clear()
                self._cmd_times.clear()
                self._not_enabled_cmds = 0
                self._cf_published = 0
                self._max_gap_s = 0.0

    # ------------------------------------------------------------------ outputs
    def _publish(self, last_state) -> tuple:
        rospy = self.r.rospy
        stamp = rospy.Time.now()
        cp_msg, cf_msg, js_msg, sp_msg = self._msgs
        cp = self.sim.measured_cp()
        cf = self.sim.measured_cf()
        js = self.sim.measured_js()
        for m in (cp_msg, sp_msg):
            m.header.stamp = stamp
            m.header.frame_id = "robot"
            pose_to_msg(m, cp.T, self.scale)
        self.pub_cp.publish(cp_msg)
        if cf.t_s > 0 and cf.valid:
            if cf.t_s != getattr(self, "_cf_t", None):  # a frozen sensor publishes nothing
                self._cf_t = cf.t_s
                cf_msg.header.stamp = stamp
                cf_msg.header.frame_id = "ee"
                wrench_to_msg(cf_msg, cf.wrench, self.scale)
                self.pub_cf.publish(cf_msg)
                self._cf_published += 1
        else:  # dropout: an invalid sample (stamp 0), as a CRTK driver reports it
            cf_msg.header.stamp = rospy.Time(0)
            wrench_to_msg(cf_msg, np.zeros(6), self.scale)
            self.pub_cf.publish(cf_msg)
        self._n_pub = getattr(self, "_n_pub", -1) + 1
        st = self.sim.operating_state()
        key = (st.state, st.is_homed, st.is_busy)
        if self._n_pub % self._slow_every:  # the secondary topics at <= SLOW_HZ
            return key, key != last_state
        js_msg.header.stamp = stamp
        self.pub_sp.publish(sp_msg)
        js_msg.name = list(self.sim.info.joint_names)
        s = np.array([1.0 / self.scale] * 3 + [1.0, 1.0])
        js_msg.position = list(js.position * s)
        js_msg.velocity = list(js.velocity * s)
        self.pub_js.publish(js_msg)
        T_trk_drill = T_TRACKER_ROBOT @ cp.T @ T_EE_MARKER
        for pub, T in zip(self.pub_trk, (T_trk_drill, T_TRACKER_ROBOT @ T_ROBOT_REF),
                          strict=True):
            m = self.r.geometry_msgs.PoseStamped()
            m.header.stamp = stamp
            m.header.frame_id = "tracker"
            pose_to_msg(m, T, self.tscale)
            pub.publish(m)
        return key, key != last_state

    def _publish_state(self) -> None:
        st = self.sim.operating_state()
        m = self.r.crtk_msgs.OperatingState(state=st.state.value, is_homed=st.is_homed,
                                            is_busy=st.is_busy)
        m.header.stamp = self.r.rospy.Time.now()
        self.pub_state.publish(m)

    def stats(self) -> dict:
        with self._lock:
            lat = np.array(self._lat) * 1e3
            times = list(self._cmd_times)
            bad = self._not_enabled_cmds
            cf_published, max_gap_s = self._cf_published, self._max_gap_s
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and \
            times[-1] > times[0] else 0.0
        st = self.sim.operating_state()
        ls = self.timer.stats() if getattr(self, "timer", None) else None
        return {
            "t": time.monotonic(), "servo_cf_count": len(times), "servo_cf_rate_hz": rate,
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "latency_n": int(lat.size), "cmds_while_not_enabled": bad,
            "state": st.state.value, "tip_robot_mm": self.sim.tip_robot().tolist(),
            "f_hand_n": self.sim.ground_truth_hand_force().tolist(),
            "node_late_max_ms": ls.late_max_ms if ls else None,
            "node_missed": ls.missed if ls else None,
            "measured_cf_count": cf_published, "node_max_gap_ms": max_gap_s * 1e3,
        }

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        from ..control.timing import LoopTimer, configure_realtime

        configure_realtime(switch_interval_s=5e-4)  # gc.freeze: no 100 ms collection stalls
        rospy = self.r.rospy
        sub = max(1, int(round(PHYSICS_HZ / self.rate_hz)))
        dt = 1.0 / (self.rate_hz * sub)
        self.timer = timer = LoopTimer(1.0 / self.rate_hz)
        timer.start()
        last_state = None
        n = 0
        state_every = max(1, int(self.rate_hz / 10))
        stats_every = max(1, int(self.rate_hz / 5))
        t_prev = None
        while not self._stop.is_set() and not rospy.is_shutdown():
            timer.wait()
            t_tick = time.monotonic()
            with self._lock:
                if t_prev is not None:
                    self._max_gap_s = max(self._max_gap_s, t_tick - t_prev)
                t_prev = t_tick
                if t_tick - self._last_cf_cmd > WATCHDOG_S:
                    self.sim.servo_cf(np.zeros(6))  # watchdog: no stale F_C
                for _ in range(sub):
                    self.sim.advance(dt)
                last_state, changed = self._publish(last_state)
            if changed or n % state_every == 0:
                self._publish_state()
            if n % stats_every == 0:
                self.pub_stats.publish(self.r.std_msgs.String(data=json.dumps(self.stats())))
            n += 1

    def stop(self) -> None:
        self._stop.set()


class SimNodeHand:
    """The virtual surgeon's hand of a ``vfconsole sim-node`` on ``ns``, driven by a client
    (the console with ``--sim-ground-truth``) over ``<ns>/sim/control``.

    Connecting waits up to ``timeout_s`` for the node to subscribe: no subscriber means no
    sim node on the namespace (a real robot?), where the simulator's ground truth would be
    wrong geometry, so :class:`RuntimeError` refuses it.
    """

    def __init__(self, ns: str, timeout_s: float) -> None:
        r = ros1.ros()
        self._String = r.std_msgs.String
        topic = ros1.join_ns(ns, "sim/control")
        self._pub = r.rospy.Publisher(topic, r.std_msgs.String, queue_size=10)
        deadline = time.monotonic() + timeout_s
        while self._pub.get_num_connections() < 1:
            if time.monotonic() > deadline:
                self._pub.unregister()
                raise RuntimeError(
                    f"--sim-ground-truth: nothing subscribes {topic}, so {ns} is not "
                    "`vfconsole sim-node`. The simulator's ground truth is only for the sim "
                    "node; a real robot needs --calibration FILE.")
            time.sleep(0.01)

    def _send(self, **doc) -> None:
        self._pub.publish(self._String(data=json.dumps(doc)))

    def pull(self, p_robot) -> None:
        """Pull the burr toward ``p_robot`` (3,) robot mm through the node's hand spring."""
        self._send(hand_target=[float(v) for v in p_robot])

    def reset(self) -> None:
        """Put the hand on the burr (no pull)."""
        self._send(reset_hand=True)

    def close(self) -> None:
        self._pub.unregister()


def add_sim_node_parser(sub) -> argparse.ArgumentParser:
    """Add the ``sim-node`` command to an argparse subparsers object (the CLI calls this;
    dispatch with ``args.func(args)``)."""
    p = sub.add_parser("sim-node", help="run the simulated REMS as a ROS 1 CRTK node",
                       description=__doc__.splitlines()[0])
    _add_args(p)
    p.set_defaults(func=run_from_args)
    return p


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ns", default="/REMS/Research", help="CRTK namespace (default %(default)s)")
    p.add_argument("--rate", type=float, default=200.0,
                   help="publish rate, Hz (the REMS streams at 200; default %(default)s)")
    p.add_argument("--units", choices=sorted(UNITS), default="mm",
                   help="Cartesian length unit on the wire (REMS: mm; SI robots: m)")
    p.add_argument("--remote-enable", action="store_true",
                   help="accept state_command enable (the REMS enables in its GUI only)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--tracker-units", choices=sorted(UNITS), default="mm",
                   help="the tracker topics' length unit (default %(default)s)")
    p.add_argument("--tracker-prefix", default="/atracsys",
                   help="tracker topics: <prefix>/<marker>/measured_cp (default %(default)s)")
    p.add_argument("--markers", nargs=2, default=("drill", "ref"), metavar=("DRILL", "REF"),
                   help="the drill and reference marker names (default: drill ref)")
    p.add_argument("--move-speed", type=float, default=MOVE_CP_SPEED_MM_S, metavar="MM_S",
                   help="move_cp tip speed, mm/s (the robot's own: CRTK move_cp has no "
                        "speed; default %(default)s)")


def run_from_args(args) -> int:
    try:
        node = SimNode(ns=args.ns, rate_hz=args.rate, units=args.units,
                       remote_enable=args.remote_enable, seed=args.seed,
                       tracker_units=args.tracker_units, tracker_prefix=args.tracker_prefix,
                       markers=tuple(args.markers), move_speed_mm_s=args.move_speed)
    except ros1.RosUnavailable as exc:
        print(f"vfconsole sim-node: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ValueError) as exc:
        print(f"vfconsole sim-node: {exc}", file=sys.stderr)
        return 2
    print(f"sim node on {args.ns} at {args.rate:g} Hz ({args.units}); "
          f"ROS_MASTER_URI={node.r.rosgraph.get_master_uri()}", flush=True)
    try:
        node.run()
    except KeyboardInterrupt:
        pass
    finally:
        node.r.rospy.signal_shutdown("sim node stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m console.robots.sim_node [--ns ...] [--rate ...] [--units ...]``."""
    p = argparse.ArgumentParser(prog="vfconsole sim-node", description=__doc__.splitlines()[0])
    _add_args(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
