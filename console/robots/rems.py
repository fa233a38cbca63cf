"""The REMS (or any CRTK robot) over ROS 1 topics, behind the :class:`~.base.Backend` protocol.

Topics, relative to the namespace (default ``/REMS/Research``, docs/backends.md):

==========================  ===========================  ======================================
``measured_cp``             geometry_msgs/PoseStamped    in: ``T_robot_ee``
``measured_cf``             geometry_msgs/WrenchStamped  in: handle sensor wrench, ``ee`` frame
``operating_state``         crtk_msgs/OperatingState     in: DISABLED/ENABLED/PAUSED/FAULT
``measured_js``             sensor_msgs/JointState       in, optional
``setpoint_cp``             geometry_msgs/PoseStamped    in, optional (else ``measured_cp``)
``compliance/servo_cf``     geometry_msgs/WrenchStamped  out: F_C, robot frame, about the tip
``servo_cv``                geometry_msgs/TwistStamped   out: console-side admittance
``move_cp``                 geometry_msgs/PoseStamped    out: calibration sweeps
``move_jp``                 sensor_msgs/JointState       out
``state_command``           crtk_msgs/StringStamped      out: pause/resume/disable/home (enable
                                                         only where ``remote_enable``)
==========================  ===========================  ======================================

Units at the boundary (:class:`RemsConfig.units`): the REMS speaks **mm** in Cartesian space
(positions mm, linear velocities mm/s, moments N·mm — assumed to follow its length unit);
other CRTK robots speak SI (m, m/s, N·m). Inside the console everything is mm, N, N·mm. The
setting is per robot and checked at start-up (:meth:`RemsBackend.check_units`): the first
``measured_cp`` must put the flange at a plausible distance from the base
(``plausible_mm``, 10…3000 mm); a robot speaking m read as mm (0.5 mm) or mm read as m
(500 m) is refused with a message naming the setting — never guessed. Joint positions
(``measured_js``) of prismatic joints scale likewise; revolute ones are rad. Quaternions are
x, y, z, w on the wire and converted here.

Timestamps: every reading carries the console's monotonic time at which it *arrived*
(``t_s``; the robot's own clock may differ from ours); a header stamp of 0 marks the sample
invalid (CRTK), as do NaNs. ``operating_state().t_s`` is *now*, so the loop's
``st.t_s - cp.t_s`` is the sample's age, and a stopped publisher goes stale — and the safety
layer holds and latches — within ``SafetyConfig.stale_s`` (100 ms), exactly like the
simulator's frozen sensor. Readings are never replaced by zeros or kept fresh artificially.
A pose also carries its header stamp as its sample time (``Pose.sample_t_s``, the robot's
clock): the speed estimate differences poses over the longer of their arrival and sample
intervals, so a burst of poses that a stalled link delivers at once is no false overspeed.

Connection: the robot counts as connected while ``measured_cp`` arrives within ``stale_s``.
Once lost, ``operating_state`` reports FAULT; when data flows again the state stays DISABLED
until a *new* ``operating_state`` message arrives (the one from before the loss is not
trusted). The backend never sends ``enable`` by itself; re-enabling after a loss takes the
operator (in the REMS GUI) and the console's own acknowledge/enable sequence.

Commands: nothing is published while the reported state is not ENABLED (counted as
``suppressed`` in :meth:`topic_status`). ``servo_cf``'s header stamp is the stamp of the
``measured_cf`` sample the command was computed from (latency monitoring on the robot side,
``bench/ros_loop.py``). ``state_command("enable")`` on a robot that enables in its own GUI
(the REMS, ``remote_enable=False``) is not sent: :attr:`RemsBackend.notice` says to enable
in the REMS GUI instead of failing.

Open point for the real REMS (to confirm on the robot): on hold the loop sends a zero F_C
*and* ``state_command pause``; on the compliance path a zero F_C is still plain compliance,
so stopping the robot relies on the REMS honouring ``pause`` over CRTK.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..control.timing import TickHistory
from . import ros1
from .base import (
    INVALID_POSE,
    INVALID_WRENCH,
    BackendInfo,
    JointState,
    OperatingState,
    Pose,
    StateReport,
    Wrench,
    check_state_command,
)

UNITS = {"mm": 1.0, "m": 1000.0}  # robot length unit → mm factor
REMS_JOINTS = ("carriage1", "carriage2", "carriage3", "roll", "tilt")
REMS_PRISMATIC = (True, True, True, False, False)
_STATES = {s.value: s for s in OperatingState}
RATE_WINDOW_S = 1.0  # per-topic rates are counted over the last second


@dataclass(frozen=True)
class RemsConfig:
    """One CRTK robot. ``units``: its Cartesian length unit, ``"mm"`` (the REMS) or ``"m"``
    (SI CRTK robots). ``rate_hz``: its stream rate (200 Hz REMS examples, 500 Hz possible),
    the loop's rate. ``stale_s``: a topic older than this is stale (the safety layer's
    ``stale_s``). ``remote_enable``: the robot accepts ``state_command enable`` (the REMS
    enables in its own GUI: False). ``plausible_mm``: the start-up units check's range for
    the flange's distance from the base. ``connect_timeout_s``: how long start-up waits for
    the first samples. ``quat_norm_tol``: a pose whose wire quaternion's norm is further than
    this from 1 is not a rotation: an invalid sample (the loop holds), never normalised into
    one."""

    ns: str = "/REMS/Research"
    rate_hz: float = 200.0
    units: str = "mm"
    stale_s: float = 0.1
    remote_enable: bool = False
    plausible_mm: tuple[float, float] = (10.0, 3000.0)
    connect_timeout_s: float = 5.0
    quat_norm_tol: float = 1e-3
    node_name: str = "vfconsole"
    name: str = "rems"
    joint_names: tuple[str, ...] = REMS_JOINTS
    prismatic: tuple[bool, ...] = REMS_PRISMATIC

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"RemsConfig.units {self.units!r}: one of {', '.join(UNITS)} "
                             "(the robot's Cartesian length unit; the REMS speaks mm)")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 2000.0):
            raise ValueError(f"RemsConfig.rate_hz {self.rate_hz}: must be within 1..2000")
        if not (math.isfinite(self.stale_s) and self.stale_s > 0):
            raise ValueError(f"RemsConfig.stale_s {self.stale_s}: must be > 0")
        if not (math.isfinite(self.quat_norm_tol) and 0 < self.quat_norm_tol < 1):
            raise ValueError(f"RemsConfig.quat_norm_tol {self.quat_norm_tol}: within (0, 1)")
        lo, hi = self.plausible_mm
        if not 0 <= lo < hi:
            raise ValueError(f"RemsConfig.plausible_mm {self.plausible_mm}: need 0 <= lo < hi")

    @property
    def scale(self) -> float:
        """Robot length unit → mm."""
        return UNITS[self.units]


# ----------------------------------------------------------------------------- conversions


def quat_xyzw_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """ROS quaternion (x, y, z, w) → 3×3 rotation (normalised); NaN matrix if degenerate.

    (The same as ``frames.quat_to_matrix(frames.quat_xyzw_to_wxyz(q))`` without its
    validation, which raises: a bad sample here must become an invalid reading.)"""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (n > 1e-9 and math.isfinite(n)):
        return np.full((3, 3), np.nan)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """3×3 rotation → ROS quaternion (x, y, z, w) (``frames.matrix_to_quat``, reordered)."""
    from ..frames import matrix_to_quat, quat_wxyz_to_xyzw

    q = quat_wxyz_to_xyzw(matrix_to_quat(R))
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def quat_norm(o) -> float:
    """Norm of a wire quaternion (any message with x, y, z, w): 1 for a rotation."""
    return math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)


def pose_from_msg(msg, scale: float) -> np.ndarray:
    """PoseStamped → ``T`` 4×4 with the translation in mm (``scale``: robot unit → mm)."""
    p, o = msg.pose.position, msg.pose.orientation
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(o.x, o.y, o.z, o.w)
    T[0, 3], T[1, 3], T[2, 3] = p.x * scale, p.y * scale, p.z * scale
    return T


def pose_to_msg(msg, T: np.ndarray, scale: float) -> None:
    """Fill a PoseStamped from ``T`` (mm); ``scale``: robot unit → mm."""
    qx, qy, qz, qw = matrix_to_quat_xyzw(np.asarray(T)[:3, :3])
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) / scale for v in np.asarray(T)[:3, 3])
    o.x, o.y, o.z, o.w = qx, qy, qz, qw


def wrench_from_msg(msg, scale: float) -> np.ndarray:
    """WrenchStamped → ``[f (N), m (N·mm)]`` (moments scale with the length unit)."""
    f, m = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, m.x * scale, m.y * scale, m.z * scale])


def wrench_to_msg(msg, w, scale: float) -> None:
    f, m = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z = float(w[0]), float(w[1]), float(w[2])
    m.x, m.y, m.z = float(w[3]) / scale, float(w[4]) / scale, float(w[5]) / scale


def twist_to_msg(msg, v, scale: float) -> None:
    lin, ang = msg.twist.linear, msg.twist.angular
    lin.x, lin.y, lin.z = float(v[0]) / scale, float(v[1]) / scale, float(v[2]) / scale
    ang.x, ang.y, ang.z = float(v[3]), float(v[4]), float(v[5])


def twist_from_msg(msg, scale: float) -> np.ndarray:
    lin, ang = msg.twist.linear, msg.twist.angular
    return np.array([lin.x * scale, lin.y * scale, lin.z * scale, ang.x, ang.y, ang.z])


def stamp_ok(header) -> bool:
    return header.stamp.secs != 0 or header.stamp.nsecs != 0


# ----------------------------------------------------------------------------- topic stats


class TopicStats:
    """Arrival bookkeeping of one topic: count, last arrival, rate over the last second."""

    def __init__(self, clock=time.monotonic) -> None:
        self.clock = clock
        self.count = 0
        self.last = 0.0
        self._times: deque[float] = deque(maxlen=4096)

    def hit(self, t: float) -> None:
        self.count += 1
        self.last = t
        self._times.append(t)

    def status(self, now: float, stale_s: float) -> dict:
        recent = [t for t in list(self._times) if now - t <= RATE_WINDOW_S]
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and \
            recent[-1] > recent[0] else 0.0
        last = self.last
        # A sample that arrived (on a receiving thread) after the caller read ``now`` is
        # fresh: age 0, not a negative age.
        age = max(0.0, now - last) * 1e3 if self.count else float("nan")
        return {"count": self.count, "age_ms": age, "rate_hz": rate,
                "stale": not self.count or now - last > stale_s}


# ----------------------------------------------------------------------------- the backend


class UnitsError(RuntimeError):
    """The robot's poses are implausible in the configured units."""


class RemsBackend:
    """The REMS over CRTK/ROS 1 (see the module docstring). Not :class:`~.base.Steppable`:
    the robot runs by itself; the loop follows its rate (:class:`RobotPacedTimer`)."""

    def __init__(self, config: RemsConfig | None = None, clock=time.monotonic) -> None:
        self.config = cfg = config or RemsConfig()
        self.clock = clock
        r = ros1.ros()
        ros1.ensure_node(cfg.node_name)
        self._r = r
        rospy, gm, sm, crtk = r.rospy, r.geometry_msgs, r.sensor_msgs, r.crtk_msgs
        self.info = BackendInfo(name=cfg.name, rate_hz=cfg.rate_hz, has_compliance=True,
                                joint_names=cfg.joint_names)
        self._scale = cfg.scale
        self._cp = INVALID_POSE
        self._sp: Pose | None = None
        self._cf = INVALID_WRENCH
        self._cf_stamp = None  # header stamp of the latest measured_cf (rospy.Time)
        self._js: JointState | None = None
        self._state_msg: tuple[OperatingState, bool, bool, float] | None = None
        self._ever_connected = False
        self._lost_at: float | None = None  # when the connection was lost (None: not lost)
        self.notice = ""  # what the operator must know (enable in the GUI, connection lost)
        self._data = threading.Condition()
        self._cf_seq = 0
        self._cf_seen = 0
        names = ("measured_cp", "measured_cf", "operating_state", "measured_js", "setpoint_cp")
        self._stats = {n: TopicStats(clock) for n in names}
        self._sent = {n: 0 for n in ("compliance/servo_cf", "servo_cv", "move_cp", "move_jp",
                                     "state_command")}
        self._suppressed = 0
        self._nonfinite = 0  # commands not finite, sent as zeros (servo_cf, servo_cv)
        self._closed = False
        t = lambda name: ros1.join_ns(cfg.ns, name)  # noqa: E731
        kw = {"queue_size": 1, "tcp_nodelay": True}
        self._subs = [
            rospy.Subscriber(t("measured_cp"), gm.PoseStamped, self._on_cp, **kw),
            rospy.Subscriber(t("measured_cf"), gm.WrenchStamped, self._on_cf, **kw),
            rospy.Subscriber(t("operating_state"), crtk.OperatingState, self._on_state,
                             queue_size=10, tcp_nodelay=True),
            rospy.Subscriber(t("measured_js"), sm.JointState, self._on_js, **kw),
            rospy.Subscriber(t("setpoint_cp"), gm.PoseStamped, self._on_sp, **kw),
        ]
        self._pub_cf = rospy.Publisher(t("compliance/servo_cf"), gm.WrenchStamped,
                                       queue_size=1, tcp_nodelay=True)
        self._pub_cv = rospy.Publisher(t("servo_cv"), gm.TwistStamped, queue_size=1,
                                       tcp_nodelay=True)
        self._pub_move = rospy.Publisher(t("move_cp"), gm.PoseStamped, queue_size=1)
        self._pub_jp = rospy.Publisher(t("move_jp"), sm.JointState, queue_size=1)
        self._pub_state = rospy.Publisher(t("state_command"), crtk.StringStamped,
                                          queue_size=10)
        self._msg_cf = gm.WrenchStamped()  # reused: publishing serialises at once
        self._msg_cf.header.frame_id = "robot"
        self._msg_cv = gm.TwistStamped()
        self._msg_cv.header.frame_id = "robot"

    # ------------------------------------------------------------------ callbacks (rospy)
    def _on_cp(self, msg) -> None:
        now = self.clock()
        self._stats["measured_cp"].hit(now)
        T = pose_from_msg(msg, self._scale)
        self._cp = Pose(now, T, valid=self._sample_ok(msg),
                        sample_t_s=msg.header.stamp.to_sec())
        if not self._ever_connected:
            self._ever_connected = True

    def _on_sp(self, msg) -> None:
        now = self.clock()
        self._stats["setpoint_cp"].hit(now)
        self._sp = Pose(now, pose_from_msg(msg, self._scale), valid=self._sample_ok(msg))

    def _sample_ok(self, msg) -> bool:
        """A pose sample is valid when it is stamped and its quaternion is a rotation (norm 1
        within ``quat_norm_tol``): a drifting or mis-ordered orientation is refused, not
        normalised into a rotation the robot does not have."""
        n = quat_norm(msg.pose.orientation)
        return stamp_ok(msg.header) and abs(n - 1.0) <= self.config.quat_norm_tol

    def _on_cf(self, msg) -> None:
        now = self.clock()
        self._stats["measured_cf"].hit(now)
        self._cf = Wrench(now, wrench_from_msg(msg, self._scale), valid=stamp_ok(msg.header))
        self._cf_stamp = msg.header.stamp
        with self._data:
            self._cf_seq += 1
            self._data.notify_all()

    def _on_state(self, msg) -> None:
        now = self.clock()
        self._stats["operating_state"].hit(now)
        state = _STATES.get(msg.state.strip().upper(), OperatingState.FAULT)  # unknown: FAULT
        self._state_msg = (state, bool(msg.is_homed), bool(msg.is_busy), now)

    def _on_js(self, msg) -> None:
        now = self.clock()
        self._stats["measured_js"].hit(now)
        n = len(msg.position)
        pos = np.array(msg.position, dtype=np.float64)
        vel = np.array(msg.velocity, dtype=np.float64) if len(msg.velocity) == n \
            else np.full(n, np.nan)
        names, valid = tuple(msg.name), stamp_ok(msg.header)
        known = self.config.joint_names
        if names and names != known[:n]:
            # Joints are read by name where the robot names them: the units (prismatic ×
            # scale) and the kinematics go by the configured order.
            if len(names) == n == len(known) and set(names) == set(known):
                order = [names.index(j) for j in known]
                pos, vel, names = pos[order], vel[order], known
            else:  # joints this console does not know: never read by position
                pos, vel, valid = np.full(n, np.nan), np.full(n, np.nan), False
        s = np.array([self._scale if (i < len(self.config.prismatic)
                                      and self.config.prismatic[i]) else 1.0
                      for i in range(n)])
        self._js = JointState(now, pos * s, vel * s, names or known[:n], valid=valid)

    # ------------------------------------------------------------------ connection
    def connected(self, now: float | None = None) -> bool:
        """``measured_cp`` arrived within ``stale_s``."""
        now = self.clock() if now is None else now
        st = self._stats["measured_cp"]
        return st.count > 0 and now - st.last <= self.config.stale_s

    def _state_now(self, now: float) -> tuple[OperatingState, bool, bool]:
        if not self.connected(now):
            if self._ever_connected:
                if self._lost_at is None:
                    self._lost_at = now
                    self.notice = "connection to the robot lost (no measured_cp)"
                return OperatingState.FAULT, False, False
            return OperatingState.DISABLED, False, False
        sm = self._state_msg
        if self._lost_at is not None:
            # Back after a loss: trust only a state message that arrived after it.
            if sm is None or sm[3] <= self._lost_at:
                return OperatingState.DISABLED, False, False
            self._lost_at = None
            self.notice = "robot reconnected (not re-enabled by the console)"
            if not self.config.remote_enable:  # what the operator must do stays said
                self.notice += f"; enable {self.config.name} in its own GUI (Research mode)"
        if sm is None:
            return OperatingState.DISABLED, False, False
        return sm[0], sm[1], sm[2]

    def wait_connected(self, timeout_s: float | None = None) -> None:
        """Block until ``measured_cp`` and ``measured_cf`` arrive (RuntimeError naming the
        missing topics after ``timeout_s``, default ``connect_timeout_s``)."""
        timeout = self.config.connect_timeout_s if timeout_s is None else timeout_s
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self._stats["measured_cp"].count and self._stats["measured_cf"].count:
                return
            time.sleep(0.01)
        missing = [n for n in ("measured_cp", "measured_cf") if not self._stats[n].count]
        raise RuntimeError(f"no {', '.join(missing)} from {self.config.ns} within {timeout} s "
                           f"(is the robot running and ROS_MASTER_URI right?)")

    def check_units(self) -> float:
        """The start-up plausibility test of the units setting: the flange's distance from
        the base, in mm, must lie in ``plausible_mm``. Returns it; :class:`UnitsError`
        otherwise, saying which setting would fit."""
        cp = self._cp
        if not cp.ok:
            raise UnitsError("no valid measured_cp to check the units with")
        d = float(np.linalg.norm(cp.T[:3, 3]))
        lo, hi = self.config.plausible_mm
        if not lo <= d <= hi:
            fits = [u for u, k in UNITS.items()
                    if lo <= d / self._scale * k <= hi and u != self.config.units]
            hint = f"; units={fits[0]!r} would put it at {d / self._scale * UNITS[fits[0]]:.4g}" \
                " mm" if fits else ""
            raise UnitsError(
                f"{self.config.ns}/measured_cp puts the flange {d:.4g} mm from the base with "
                f"units={self.config.units!r}: outside the plausible {lo:g}..{hi:g} mm{hint}. "
                "Set the robot's units explicitly (the REMS speaks mm, SI CRTK robots m).")
        return d

    def start(self) -> None:
        """Wait for the robot's streams, check the units, and wait until the robot
        subscribes ``compliance/servo_cf`` (and, briefly, ``state_command``: a command
        published before its connection exists is lost). Call before the loop."""
        self.wait_connected()
        self.check_units()
        end = time.monotonic() + self.config.connect_timeout_s
        while self._pub_cf.get_num_connections() < 1:
            if time.monotonic() > end:
                raise RuntimeError(f"{self.config.ns}: the robot does not subscribe "
                                   "compliance/servo_cf")
            time.sleep(0.01)
        end = time.monotonic() + 1.0
        while self._pub_state.get_num_connections() < 1 and time.monotonic() < end:
            time.sleep(0.01)
        if self._pub_state.get_num_connections() < 1:
            self.notice = f"{self.config.ns}: the robot does not subscribe state_command"

    # ------------------------------------------------------------------ Backend protocol
    def measured_js(self) -> JointState:
        js = self._js
        if js is None:
            n = len(self.config.joint_names)
            return JointState(0.0, np.full(n, np.nan), np.full(n, np.nan),
                              self.config.joint_names, valid=False)
        return js

    def measured_cp(self) -> Pose:
        return self._cp

    def setpoint_cp(self) -> Pose:
        return self._sp if self._sp is not None else self._cp

    def measured_cf(self) -> Wrench:
        with self._data:
            self._cf_seen = self._cf_seq
        return self._cf

    def operating_state(self) -> StateReport:
        now = self.clock()
        state, homed, busy = self._state_now(now)
        return StateReport(state, homed, busy, now)

    def _enabled(self) -> bool:
        ok = self._state_now(self.clock())[0] is OperatingState.ENABLED and not self._closed
        if not ok:
            self._suppressed += 1
        return ok

    def state_command(self, command: str) -> None:
        check_state_command(command)
        if command == "enable" and not self.config.remote_enable:
            self.notice = (f"{self.config.name}: enable the robot in its own GUI (Research "
                           "mode); the console does not enable it")
            return
        msg = self._r.crtk_msgs.StringStamped(string=command)
        msg.header.stamp = self._r.rospy.Time.now()
        self._pub_state.publish(msg)
        self._sent["state_command"] += 1

    def servo_cf(self, wrench_robot: np.ndarray) -> None:
        """F_C (robot frame, N and N·mm about the tip) on ``compliance/servo_cf``; only while
        ENABLED. The header stamp is the answered ``measured_cf``'s stamp."""
        if not self._enabled():
            return
        w = wrench_robot
        if not (math.isfinite(w[0]) and math.isfinite(w[1]) and math.isfinite(w[2])
                and math.isfinite(w[3]) and math.isfinite(w[4]) and math.isfinite(w[5])):
            w = (0.0,) * 6  # never put a NaN on the wire (zero: plain compliance), and
            self._nonfinite += 1  # say so (the loop holds before it would send one)
        m = self._msg_cf
        stamp = self._cf_stamp
        m.header.stamp = stamp if stamp is not None else self._r.rospy.Time.now()
        wrench_to_msg(m, w, self._scale)
        self._pub_cf.publish(m)
        self._sent["compliance/servo_cf"] += 1

    def servo_cv(self, twist_robot: np.ndarray) -> None:
        """Tip twist (robot frame, mm/s and rad/s) on ``servo_cv``; only while ENABLED."""
        if not self._enabled():
            return
        v = np.asarray(twist_robot, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(v)):
            v = np.zeros(6)  # (zero: stop)
            self._nonfinite += 1
        m = self._msg_cv
        m.header.stamp = self._r.rospy.Time.now()
        twist_to_msg(m, v, self._scale)
        self._pub_cv.publish(m)
        self._sent["servo_cv"] += 1

    def move_cp(self, T_robot_ee: np.ndarray, speed_mm_s: float = 5.0) -> None:
        """Goal ``T_robot_ee`` (mm) on ``move_cp`` (the robot's own speed applies; CRTK's
        move_cp has no speed field). Only while ENABLED; ValueError for a non-finite goal."""
        T = np.asarray(T_robot_ee, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("move_cp: T_robot_ee must be a finite 4x4 transform")
        if not self._enabled():
            return
        m = self._r.geometry_msgs.PoseStamped()
        m.header.stamp = self._r.rospy.Time.now()
        m.header.frame_id = "robot"
        pose_to_msg(m, T, self._scale)
        self._pub_move.publish(m)
        self._sent["move_cp"] += 1

    def move_jp(self, q: np.ndarray, speed: float = 0.1) -> None:
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(q)):
            raise ValueError("move_jp: q must be finite")
        if not self._enabled():
            return
        s = np.array([1.0 / self._scale if i < len(self.config.prismatic)
                      and self.config.prismatic[i] else 1.0 for i in range(len(q))])
        m = self._r.sensor_msgs.JointState()
        m.header.stamp = self._r.rospy.Time.now()
        m.name = list(self.config.joint_names[:len(q)])
        m.position = list(q * s)
        self._pub_jp.publish(m)
        self._sent["move_jp"] += 1

    def wait_for_data(self, timeout_s: float) -> bool:
        with self._data:
            return self._data.wait_for(lambda: self._cf_seq != self._cf_seen, timeout_s)

    def topic_status(self) -> dict:
        """Per topic: ``{"count", "age_ms", "rate_hz", "stale"}`` for what arrives;
        ``{"sent"}`` for what the console publishes; plus ``connected``, ``state``,
        ``suppressed`` (commands not sent because the robot was not ENABLED),
        ``nonfinite_commands`` (servo commands that were not finite, sent as zeros), ``notice``,
        ``units``, ``ns`` — what the console shows."""
        now = self.clock()
        # operating_state is published on change (plus a heartbeat on some robots) and the
        # optional topics may be absent: only the streams the loop needs go stale at stale_s.
        slow = max(1.0, self.config.stale_s)
        out: dict = {n: s.status(now, self.config.stale_s if n in ("measured_cp", "measured_cf")
                                 else slow) for n, s in self._stats.items()}
        for n, c in self._sent.items():
            out[n] = {"sent": c}
        out.update(connected=self.connected(now), state=self._state_now(now)[0].value,
                   suppressed=self._suppressed, nonfinite_commands=self._nonfinite,
                   notice=self.notice, units=self.config.units,
                   ns=self.config.ns)
        return out

    def close(self) -> None:
        """Stop commanding (a last zero F_C while ENABLED) and unregister every topic."""
        if self._closed:
            return
        try:
            if self._state_now(self.clock())[0] is OperatingState.ENABLED:
                self.servo_cf(np.zeros(6))
        finally:
            self._closed = True
            for s in self._subs:
                s.unregister()
            for p in (self._pub_cf, self._pub_cv, self._pub_move, self._pub_jp,
                      self._pub_state):
                p.unregister()


# ----------------------------------------------------------------------------- trackers


class RobotPacedTimer:
    """A :class:`~console.control.timing.LoopTimer` stand-in that paces the loop on the
    robot's ``measured_cf`` arrivals (the loop rate follows the robot).

    ``wait()`` returns when a new sample arrives (``late_s`` = 0: the tick runs on fresh
    data), or after ``timeout_factor`` periods without one, counting the slots missed and
    reporting the lateness, so the loop keeps ticking — and the safety layer sees the data
    go stale and holds — when the robot stops. Same ``start``/``wait``/``stats`` interface.
    """

    def __init__(self, backend: RemsBackend, period_s: float, timeout_factor: float = 2.0,
                 history: int = 10_000) -> None:
        self.backend = backend
        self.period_s = float(period_s)
        self.timeout_s = timeout_factor * self.period_s
        self._k = 0
        self._missed = 0
        self._since = None
        self._hist = TickHistory(history)

    @property
    def ticks(self) -> int:
        return self._hist.ticks

    @property
    def missed(self) -> int:
        return self._missed

    def start(self, t0: float | None = None) -> None:
        self._k = 0
        self._hist.reset()
        self._missed = 0
        self._since = time.perf_counter() if t0 is None else t0

    def wait(self) -> tuple[int, float]:
        if self._since is None:
            self.start()
        if self.backend.wait_for_data(self.timeout_s):
            late, step = 0.0, 1
        else:
            now = time.perf_counter()
            late = now - self._since - self.period_s
            step = max(1, int(round(self.timeout_s / self.period_s)))
            self._missed += step - 1
        now = time.perf_counter()
        self._since = now
        self._k += step
        self._hist.record(late, now)
        return self._k, late

    def stats(self):
        """``LoopStats`` of the last ticks (the same computation as ``LoopTimer``'s)."""
        return self._hist.stats(self._missed)


def make_rems_backend(ns: str = "/REMS/Research", rate_hz: float = 200.0, units: str = "mm",
                      *, remote_enable: bool = False, start: bool = True,
                      **kw) -> RemsBackend:
    """The CLI's factory: a started (connected, units checked) :class:`RemsBackend`.
    Raises :class:`~.ros1.RosUnavailable` (how to install ROS), RuntimeError (no master /
    no robot), :class:`UnitsError`."""
    b = RemsBackend(RemsConfig(ns=ns, rate_hz=rate_hz, units=units,
                               remote_enable=remote_enable, **kw))
    if start:
        try:
            b.start()
        except BaseException:
            b.close()
            raise
    return b
