"""The simulated REMS: a backend like any other, with its own 1 kHz admittance controller.

What it models (docs/backends.md): the 5-DOF kinematics of ``kinematics.py`` (delta stage + roll +
tilt); the robot's own admittance law ``q̇ = argmin |G (F_H + F_C) − J q̇|`` (damped least
squares, ``control/admittance.py``), where ``F_H`` is the surgeon's hand force and ``F_C``
the compliance wrench the console sends on ``servo_cf``; a drill with weight and a cable, so
the force sensor reads ``F_H`` plus a pose-dependent load plus bias and noise; a virtual hand
(a spring from a hand-target point to the burr) that turns a target moved by a person or a
script into a realistic hand force.

Assumption, stated: like the real REMS (whose GUI does its own load compensation), the
simulated robot's internal admittance uses the *true* hand force; the console sees only the
raw sensor reading (``measured_cf``) and must compensate the load itself (``ground_truth_load``
gives the exact model until calibration lands).

Time: the simulator advances only when told (``advance(dt)``), so a trial runs the same in
real time and as fast as it computes. Fault injection hooks (``inject``) freeze the sensor,
make it NaN, drop it out, or saturate it, for the safety tests.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..control.admittance import AdmittanceGains, admittance_step_into
from . import kinematics as kin
from .base import (
    INVALID_WRENCH,
    BackendInfo,
    JointState,
    OperatingState,
    Pose,
    StateReport,
    Wrench,
    check_state_command,
)
from .sim_physics import DrillLoad, ForceSensor, HandSpring

FAULT_KINDS = ("freeze", "nan", "dropout", "saturate", "overrun")
OVERRUN_STALL_S = 0.002  # the "overrun" fault stalls every step this long (2 control periods)


@dataclass
class SimConfig:
    """Everything that defines one simulated robot (defaults: a plausible REMS on a bench)."""

    geometry: kin.RemsGeometry = field(default_factory=kin.RemsGeometry)
    load: DrillLoad = field(default_factory=DrillLoad)
    sensor: ForceSensor = field(default_factory=ForceSensor)
    hand: HandSpring = field(default_factory=HandSpring)
    gains: AdmittanceGains = field(default_factory=AdmittanceGains)
    rate_hz: float = 1000.0
    q_home: np.ndarray | None = None  # default: the geometry's home pose


class SimulatedREMS:
    """The simulated REMS behind the :class:`~console.robots.base.Backend` protocol."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = cfg = config or SimConfig()
        self.info = BackendInfo(name="sim", rate_hz=cfg.rate_hz, has_compliance=True,
                                joint_names=("carriage1", "carriage2", "carriage3", "roll",
                                             "tilt"))
        g = cfg.geometry
        self._q = np.array(cfg.q_home if cfg.q_home is not None else np.zeros(5),
                           dtype=np.float64)
        self._q_min, self._q_max = (np.array(v, dtype=np.float64) for v in g.limits())
        self._qdot_max = np.array(g.qdot_max, dtype=np.float64)
        self._T_ee_tip = g.T_ee_tip()
        self._qdot = np.zeros(5)
        self._q_new = np.empty(5)
        self._qdot_new = np.empty(5)
        self._t = 1.0  # s; 0 would read as "invalid" to CRTK clients
        self._state = OperatingState.DISABLED
        self._homed = True
        self._f_c = np.zeros(6)  # compliance wrench (robot frame, about the tip)
        self._twist_cmd: np.ndarray | None = None  # servo_cv command, when used
        self._hand_target: np.ndarray | None = None  # robot frame, mm
        self._fault: str | None = None
        self._move: tuple | None = None  # (q_start, q_goal, duration_s, elapsed_s)
        self._last_cf = INVALID_WRENCH
        self._lock = threading.Lock()
        self._data = threading.Condition(self._lock)
        self._seq = 0
        self._seen = 0
        self._G = cfg.gains.diagonal()
        self._kp = kin.kernel_params(g)
        self._no_target = np.zeros(3)
        self._zero3 = np.zeros(3)
        h = cfg.hand
        self._hand_k = np.array([h.k_n_per_mm, h.c_n_s_per_mm, h.max_force_n])
        ld = cfg.load
        self._load = np.array([ld.mass_kg, *ld.com_ee_mm, *ld.cable_anchor_robot_mm,
                               *ld.cable_attach_ee_mm, ld.cable_k_n_per_mm, ld.cable_slack_mm])
        self._T_tip = np.eye(4)
        self._T_ee = np.eye(4)
        self._J = np.zeros((6, 5))
        self._f_hand = np.zeros(3)
        self._true_ee = np.zeros(6)
        self._w = np.zeros(6)
        self._physics(0.0, moving=False)  # pose and the sensor's true load at the initial q
        self._update_readings()

    # ------------------------------------------------------------------ simulation
    def advance(self, dt_s: float) -> None:
        """Advance the physics by ``dt_s`` seconds (one robot control period)."""
        if self._fault == "overrun":
            time.sleep(OVERRUN_STALL_S)  # makes a real-time loop late, like a stalled tick
        with self._lock:
            enabled = self._state is OperatingState.ENABLED
            if self._move is not None:
                self._step_move(dt_s, enabled)
                return
            if self._twist_cmd is not None:
                # servo_cv: the console ran the admittance law; follow its twist (G w = twist).
                w = self._twist_cmd / np.where(self._G > 0, self._G, 1.0)
                status = self._physics(dt_s, enabled, hand_in_law=False, w=w)
            else:
                status = self._physics(dt_s, enabled)
            if status != 0:
                self._state = OperatingState.FAULT  # kinematics failed: stop, say so
            self._finish_step(dt_s)

    def _physics(self, dt_s: float, moving: bool, hand_in_law: bool = True, w=None) -> int:
        """One compiled physics step (lock held): admittance motion when ``moving``, then
        pose, Jacobian, hand force and the sensor's true wrench. ``w``: the command wrench
        (default the compliance wrench). Returns the kinematics status (0 = ok)."""
        target = self._hand_target if self._hand_target is not None else self._no_target
        return _sim_step(
            self._q, self._qdot, self._kp, self._G, self.config.gains.damping, self._qdot_max,
            self._q_min, self._q_max, dt_s, target, self._hand_target is not None,
            self._hand_k, moving, hand_in_law, self._f_c if w is None else w, self._load,
            self._T_tip, self._J, self._f_hand, self._true_ee, self._q_new, self._qdot_new,
            self._w)

    def _finish_step(self, dt_s: float) -> None:
        """Advance the clock, take the sensor sample, wake ``wait_for_data`` (lock held)."""
        self._t += dt_s
        self._update_readings()
        self._seq += 1
        self._data.notify_all()

    def _step_move(self, dt_s: float, enabled: bool) -> None:
        """One step of a move (lock held): interpolate the joints; the hand is not in the law."""
        q0, q1, duration, t = self._move
        if enabled:
            t = min(t + dt_s, duration)
            self._qdot[:] = (q1 - q0) / duration
            self._q[:] = q0 + (q1 - q0) * (t / duration)
            self._move = None if t >= duration else (q0, q1, duration, t)
        else:
            self._qdot[:] = 0.0
        self._physics(0.0, moving=False)  # pose and readings at the interpolated q
        self._finish_step(dt_s)

    def _update_readings(self) -> None:
        """Sensor sample at the current state (called with the lock held)."""
        self._T_ee[:] = self._T_tip
        self._T_ee[:3, 3] -= self._T_tip[:3, :3] @ self._T_ee_tip[:3, 3]
        reading, saturated = self.config.sensor.read(self._true_ee)
        if self._fault == "freeze":
            return  # the last sample (and its timestamp) stays: the reading goes stale
        if self._fault == "dropout":
            self._last_cf = INVALID_WRENCH
        elif self._fault == "nan":
            self._last_cf = Wrench(self._t, np.full(6, np.nan), valid=True)
        else:
            if self._fault == "saturate":  # a channel pinned at its range, as a real one reads
                reading = reading.copy()
                reading[2] = -self.config.sensor.range[2]
                saturated = True
            self._last_cf = Wrench(self._t, reading, saturated=saturated)

    # ------------------------------------------------------------------ the hand
    def set_hand_target(self, p_robot: np.ndarray | None) -> None:
        """Where the virtual hand pulls the burr to (robot frame, mm); None lets go."""
        with self._lock:
            self._hand_target = None if p_robot is None else np.array(p_robot, dtype=float)

    def reset_hand(self) -> None:
        """Put the hand target on the burr (no pull)."""
        with self._lock:
            self._hand_target = self._T_tip[:3, 3].copy()

    def ground_truth_hand_force(self) -> np.ndarray:
        """The true hand force at the tip (robot frame, N) of the last step."""
        with self._lock:
            return self._f_hand.copy()

    def ground_truth_load(self, T_robot_ee: np.ndarray) -> np.ndarray:
        """The drill load wrench (6,) the sensor reads at pose ``T_robot_ee``, ee frame.

        (Compiled: the trial's load compensation calls it every tick.)"""
        out = np.empty(6)
        _load_wrench_ee(np.ascontiguousarray(T_robot_ee, dtype=np.float64), self._load,
                        self._zero3, out)
        return out

    @property
    def T_ee_tip(self) -> np.ndarray:
        """The true burr centre in the ee frame (what pivot calibration estimates)."""
        return self._T_ee_tip.copy()

    def tip_robot(self) -> np.ndarray:
        """True burr centre (3,), robot frame, mm."""
        with self._lock:
            return self._T_tip[:3, 3].copy()

    def set_admittance_gains(self, gains: AdmittanceGains) -> None:
        """Change the robot's own admittance gains (takes effect at the next step)."""
        with self._lock:
            self.config.gains = gains
            self._G = gains.diagonal()

    def sensor_bias(self) -> np.ndarray:
        return self.config.sensor.bias.copy()

    def inject(self, fault: str | None) -> None:
        """Fault injection: 'freeze', 'nan', 'dropout', 'saturate' (sensor), 'overrun' (each
        step stalls ``OVERRUN_STALL_S``), or None to clear."""
        if fault is not None and fault not in FAULT_KINDS:
            raise ValueError(f"unknown fault {fault!r}; valid: {', '.join(FAULT_KINDS)}")
        with self._lock:
            self._fault = fault

    # ------------------------------------------------------------------ Backend protocol
    def measured_js(self) -> JointState:
        with self._lock:
            return JointState(self._t, self._q.copy(), self._qdot.copy(), self.info.joint_names)

    def measured_cp(self) -> Pose:
        with self._lock:
            return Pose(self._t, self._T_ee)

    def setpoint_cp(self) -> Pose:
        return self.measured_cp()

    def measured_cf(self) -> Wrench:
        with self._lock:
            self._seen = self._seq
            return self._last_cf

    def operating_state(self) -> StateReport:
        with self._lock:
            return StateReport(self._state, self._homed, self._move is not None, self._t)

    def state_command(self, command: str) -> None:
        check_state_command(command)
        with self._lock:
            if command == "enable" and self._state is not OperatingState.FAULT:
                self._state = OperatingState.ENABLED
            elif command == "disable":
                self._state = OperatingState.DISABLED
            elif command == "pause" and self._state is OperatingState.ENABLED:
                self._state = OperatingState.PAUSED
            elif command == "resume" and self._state is OperatingState.PAUSED:
                self._state = OperatingState.ENABLED
            self._f_c[:] = 0.0  # a state change never keeps an old command
            self._twist_cmd = None
            if command in ("disable", "pause"):
                self._move = None

    def servo_cf(self, wrench_robot: np.ndarray) -> None:
        """Compliance wrench (robot frame, N and N·mm, about the tip) added to the hand's."""
        w = np.asarray(wrench_robot, dtype=np.float64).reshape(6)
        with self._lock:
            if self._state is OperatingState.ENABLED and np.all(np.isfinite(w)):
                self._f_c[:] = w
                self._twist_cmd = None
            else:
                self._f_c[:] = 0.0

    def servo_cv(self, twist_robot: np.ndarray) -> None:
        """Tip twist command (robot frame, mm/s and rad/s), for console-side admittance."""
        v = np.asarray(twist_robot, dtype=np.float64).reshape(6)
        with self._lock:
            self._twist_cmd = v.copy() if (self._state is OperatingState.ENABLED
                                           and np.all(np.isfinite(v))) else None

    def move_cp(self, T_robot_ee: np.ndarray, speed_mm_s: float = 5.0) -> None:
        """Move the flange to ``T_robot_ee`` (reachable by roll/tilt; ValueError otherwise)
        along a joint-space straight line whose tip travels at about ``speed_mm_s``, no joint
        faster than its velocity limit (a wrist turn about a still tip takes its time)."""
        q = kin.inverse(np.asarray(T_robot_ee, dtype=np.float64), self.config.geometry)
        with self._lock:
            p_now = self._T_tip[:3, 3].copy()
            q_now = self._q.copy()
        p_goal = kin.forward_tip(q, self.config.geometry)[:3, 3]
        duration = max(float(np.linalg.norm(p_goal - p_now)) / max(float(speed_mm_s), 1e-6),
                       float(np.max(np.abs(q - q_now) / self._qdot_max)))
        self._start_move(q, duration)

    def move_jp(self, q: np.ndarray, speed: float = 0.1) -> None:
        """Move to joint position ``q`` (mm, rad) in a joint-space straight line, the
        slowest joint at ``speed`` × its velocity limit. Moves only while ENABLED."""
        q = np.asarray(q, dtype=np.float64).reshape(5)
        if not kin.within_limits(q, self.config.geometry):
            raise ValueError(f"move_jp: {q.tolist()} is outside the joint limits")
        if not 0.0 < float(speed) <= 1.0:
            raise ValueError(f"move_jp: speed {speed} must be a fraction in (0, 1]")
        with self._lock:
            duration = float(np.max(np.abs(q - self._q) / (self._qdot_max * speed)))
        self._start_move(q, duration)

    def _start_move(self, q_goal: np.ndarray, duration_s: float) -> None:
        with self._lock:
            self._move = (self._q.copy(), q_goal.copy(), max(duration_s, 1e-9), 0.0)
            self._f_c[:] = 0.0
            self._twist_cmd = None

    @property
    def is_busy(self) -> bool:
        """A move_cp/move_jp is in progress."""
        return self._move is not None

    def teleport(self, q: np.ndarray) -> None:
        """Put the robot at ``q`` at once (simulation convenience: setting up a trial)."""
        q = np.asarray(q, dtype=np.float64).reshape(5)
        if not kin.within_limits(q, self.config.geometry):
            raise ValueError(f"teleport: {q.tolist()} is outside the joint limits")
        with self._lock:
            self._q[:] = q
            self._qdot[:] = 0.0
            self._physics(0.0, moving=False)
            self._update_readings()

    def wait_for_data(self, timeout_s: float) -> bool:
        with self._data:
            return self._data.wait_for(lambda: self._seq != self._seen, timeout_s)

    def close(self) -> None:
        with self._lock:
            self._state = OperatingState.DISABLED


@njit(cache=True)  # holds the GIL: see the note in console/loop/control_loop.py
def _sim_step(q, qdot, kp, G, mu, qdot_max, q_min, q_max, dt, target, has_target, hand_k,
              enabled, hand_in_law, w_cmd, load, T_tip, J, f_hand, true_ee, q_new, qdot_new,
              w):
    """One physics step, allocation-free: hand force, admittance motion, sensor's true wrench.

    Inputs: joint state ``q``/``qdot`` (updated in place), kinematics params ``kp``, gains
    ``G`` (6,), damping ``mu``, limits, ``dt`` s, hand ``target`` (3,) robot mm, hand spring
    ``[k, c, f_max]``, ``w_cmd`` (6,) the compliance wrench (or the servo_cv twist / G),
    ``load`` packed :class:`DrillLoad`. Outputs: ``T_tip`` (4,4) and ``J`` (6,5) at the new
    pose, ``f_hand`` (3,) N, ``true_ee`` (6,) the noiseless sensor wrench in the ee frame;
    ``w`` (6,) scratch. Returns the kinematics status (0 = ok).
    """
    status = kin.forward_tip_jacobian_into(q, kp, T_tip, J)
    if status != 0:
        return status
    # Hand spring-damper at the tip (robot frame).
    for a in range(3):
        v = 0.0
        for j in range(5):
            v += J[a, j] * qdot[j]
        f_hand[a] = (hand_k[0] * (target[a] - T_tip[a, 3]) - hand_k[1] * v) if has_target \
            else 0.0
    n = math.sqrt(f_hand[0] ** 2 + f_hand[1] ** 2 + f_hand[2] ** 2)
    if n > hand_k[2]:
        for a in range(3):
            f_hand[a] *= hand_k[2] / n
    if enabled and dt > 0.0:
        for a in range(6):
            w[a] = w_cmd[a]
        if hand_in_law:
            for a in range(3):
                w[a] += f_hand[a]
        admittance_step_into(J, w, G, mu, qdot_max, q, q_min, q_max, dt, q_new, qdot_new)
        for j in range(5):
            q[j] = q_new[j]
            qdot[j] = qdot_new[j]
        status = kin.forward_tip_jacobian_into(q, kp, T_tip, J)
    else:
        for j in range(5):
            qdot[j] = 0.0
    _true_sensor_wrench(T_tip, kp, f_hand, load, true_ee)
    return status


@njit(cache=True, nogil=True)
def _true_sensor_wrench(T_tip, kp, f_hand, load, out):
    """Hand force at the tip + drill weight + cable pull, about the ee origin, in ee axes."""
    tip_ee = kp[kp.shape[0] - 3:]  # p_ee_tip, mm (the last three kernel parameters)
    T_ee = T_tip.copy()
    for a in range(3):
        T_ee[a, 3] = T_tip[a, 3] - (T_tip[a, 0] * tip_ee[0] + T_tip[a, 1] * tip_ee[1]
                                    + T_tip[a, 2] * tip_ee[2])
    _wrench_ee(T_ee, load, f_hand, tip_ee, out)


@njit(cache=True)  # holds the GIL: see the note in console/loop/control_loop.py
def _load_wrench_ee(T_ee, load, zero3, out):
    """The drill load alone (weight + cable), about the ee origin, in ee axes."""
    _wrench_ee(T_ee, load, zero3, zero3, out)


@njit(cache=True, nogil=True)
def _wrench_ee(T_ee, load, f_hand, hand_at_ee, out):
    """``f_hand`` applied at ``hand_at_ee`` (ee frame) + weight + cable, in ee axes."""
    R = T_ee[:3, :3]
    f = np.zeros(3)
    m = np.zeros(3)
    _add_force(f, m, R, hand_at_ee, f_hand)
    grav = np.array([0.0, 0.0, -load[0] * 9.80665])
    _add_force(f, m, R, load[1:4], grav)
    attach = np.empty(3)
    for a in range(3):
        attach[a] = T_ee[a, 3] + R[a, 0] * load[7] + R[a, 1] * load[8] + R[a, 2] * load[9]
    d = np.empty(3)
    for a in range(3):
        d[a] = load[4 + a] - attach[a]
    dist = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    stretch = max(0.0, dist - load[11])
    if dist > 0.0 and stretch > 0.0:
        pull = np.empty(3)
        for a in range(3):
            pull[a] = load[10] * stretch * d[a] / dist
        _add_force(f, m, R, load[7:10], pull)
    for a in range(3):  # robot axes -> ee axes
        out[a] = R[0, a] * f[0] + R[1, a] * f[1] + R[2, a] * f[2]
        out[3 + a] = R[0, a] * m[0] + R[1, a] * m[1] + R[2, a] * m[2]


@njit(cache=True, nogil=True, inline="always")
def _add_force(f, m, R, r_ee, force):
    """f += force; m += (R r_ee) × force (robot axes, about the ee origin)."""
    r0 = R[0, 0] * r_ee[0] + R[0, 1] * r_ee[1] + R[0, 2] * r_ee[2]
    r1 = R[1, 0] * r_ee[0] + R[1, 1] * r_ee[1] + R[1, 2] * r_ee[2]
    r2 = R[2, 0] * r_ee[0] + R[2, 1] * r_ee[1] + R[2, 2] * r_ee[2]
    f[0] += force[0]
    f[1] += force[1]
    f[2] += force[2]
    m[0] += r1 * force[2] - r2 * force[1]
    m[1] += r2 * force[0] - r0 * force[2]
    m[2] += r0 * force[1] - r1 * force[0]
