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
make it NaN, drop it out, or saturate it, stall every step (``overrun``), or make the robot
run away (``runaway``: the carriages drive the tip down, by default at
``RUNAWAY_SPEED_MM_S``, on top of what the law says, while ENABLED), for the safety tests.

State and the compiled step
---------------------------
Everything the robot is lives in preallocated arrays (:attr:`SimulatedREMS.kernel_args`),
and one compiled ``nogil`` function advances it (:func:`sim_advance`: the move or the
admittance motion, the hand, the sensor sample with its noise and faults, the clock). The
methods of the :class:`~console.robots.base.Backend` protocol read and write those arrays
under the simulator's lock (but for a virtual-hand target, posted without it:
:meth:`SimulatedREMS.set_hand_target`); the loop's compiled tick calls :func:`sim_advance` and
:func:`sim_state_command` itself, inside its own call (``console/loop/tick_kernel.py``),
holding the same lock. A thread that wants the lock while the loop's kernel holds it first
counts itself in ``si[SI_WAITERS]``: the kernel returns at the end of its current tick and
the loop lets it in before the next one (docs/architecture.md, what crosses between
threads). The sensor noise is drawn in Python (numpy's seeded generator, so trials repeat
exactly) into a ring of two blocks; the compiled step marks a block it has used up in
``si[SI_NOISE_REFILL]`` and :meth:`SimulatedREMS.refill_noise` draws it anew
(:func:`noise_starved`: the next sample's block is not drawn yet).
"""

from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..control import admittance as _admittance
from ..control import compiled as _compiled
from ..control.admittance import AdmittanceGains, admittance_step_into
from ..control.compiled import (
    all_finite,
    atomic_add,
    fence,
    gemv3,
    load_acquire,
    monotonic_s,
    sleep_until,
    store_release,
    track_dependencies,
)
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

# The compiled step inlines the kinematics and the admittance law (docs: control/compiled.py).
track_dependencies(__file__, [kin.__file__, _admittance.__file__, _compiled.__file__])

FAULT_KINDS = ("freeze", "nan", "dropout", "saturate", "overrun", "runaway")
OVERRUN_STALL_S = 0.002  # the "overrun" fault stalls every step this long (2 control periods)
#: The "runaway" fault's default: the carriages drive the tip straight down at this speed
#: (mm/s), beyond the 25 mm/s hard limit, on top of what the admittance law commands.
RUNAWAY_SPEED_MM_S = 40.0
#: Sensor samples per noise block (one numpy draw each: about a second at 1 kHz), and the
#: blocks in the ring (the compiled step runs three blocks ahead of a refill).
NOISE_BLOCK = 1024
NOISE_BLOCKS = 4

#: Operating states by their code in ``si[SI_STATE]``.
STATE_CODES = (OperatingState.DISABLED, OperatingState.ENABLED, OperatingState.PAUSED,
               OperatingState.FAULT)
S_DISABLED, S_ENABLED, S_PAUSED, S_FAULT = 0, 1, 2, 3
#: State commands by their code for :func:`sim_state_command`.
CMD_ENABLE, CMD_DISABLE, CMD_PAUSE, CMD_RESUME, CMD_HOME = 0, 1, 2, 3, 4
_COMMANDS = {"enable": CMD_ENABLE, "disable": CMD_DISABLE, "pause": CMD_PAUSE,
             "resume": CMD_RESUME, "home": CMD_HOME}

# Float64 scalars (sf): the robot's time (s), the damping μ, the move's duration and
# elapsed time (s), the sensor sample's time (s), the runaway fault's speed (mm/s).
# Then the hand target posted without the lock (robot frame, mm; :meth:`SimulatedREMS.
# set_hand_target`, taken up by the next step).
SF_T, SF_MU, SF_MOVE_DURATION, SF_MOVE_ELAPSED, SF_CF_T, SF_RUNAWAY = 0, 1, 2, 3, 4, 5
SF_HAND_POST, SF_SIZE = 6, 9
# Int64 scalars (si): operating state, homed, fault (1 + index in FAULT_KINDS, 0 none), a
# hand target set, a servo_cv twist in force, a move in progress, the sensor sample's valid
# and saturated flags, the step count (seq) and the count the last measured_cf saw, the
# noise rows used (mod the ring) and the blocks to refill (bit b: block b), the hand track's
# length and position, threads waiting for the lock, teleports so far (``pose_epoch``), the
# posted hand target's count (odd while it is written) and the count the steps took up.
SI_STATE, SI_HOMED, SI_FAULT, SI_HAS_TARGET, SI_TWIST, SI_MOVE = 0, 1, 2, 3, 4, 5
SI_CF_VALID, SI_CF_SATURATED, SI_SEQ, SI_SEEN, SI_NOISE_POS, SI_NOISE_REFILL = 6, 7, 8, 9, 10, 11
SI_TRACK_LEN, SI_TRACK_POS, SI_WAITERS, SI_EPOCH, SI_HAND_POSTS, SI_HAND_TAKEN = (
    12, 13, 14, 15, 16, 17)
SI_SIZE = 18
_F_FREEZE, _F_NAN, _F_DROPOUT, _F_SATURATE, _F_OVERRUN, _F_RUNAWAY = 1, 2, 3, 4, 5, 6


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
        self.sf = np.zeros(SF_SIZE)
        self.si = np.zeros(SI_SIZE, np.int64)
        self.sf[SF_T] = 1.0  # s; 0 would read as "invalid" to CRTK clients
        self.sf[SF_MU] = cfg.gains.damping
        self.sf[SF_RUNAWAY] = RUNAWAY_SPEED_MM_S
        self.si[SI_STATE] = S_DISABLED
        self.si[SI_HOMED] = 1
        self._q = np.array(cfg.q_home if cfg.q_home is not None else np.zeros(5),
                           dtype=np.float64)
        q_min, q_max = (np.array(v, dtype=np.float64) for v in g.limits())
        self._T_ee_tip = g.T_ee_tip()
        h, ld = cfg.hand, cfg.load
        sensor = cfg.sensor
        self._noise = np.empty((NOISE_BLOCKS, NOISE_BLOCK, 6))
        for b in range(NOISE_BLOCKS):
            sensor.fill_noise(self._noise[b])
        self._T_tip = np.eye(4)
        self._T_ee = np.eye(4)
        self._J = np.zeros((6, 5))
        self._f_hand = np.zeros(3)
        self._f_c = np.zeros(6)  # compliance wrench (robot frame, about the tip)
        self._twist = np.zeros(6)  # servo_cv command (while si[SI_TWIST])
        self._target = np.zeros(3)  # the hand target, robot frame, mm (while si[SI_HAS_TARGET])
        self._cf = np.full(6, np.nan)  # the last sensor sample (ee frame)
        self._track = np.zeros((1, 3))  # a scripted hand: one target per step
        self._G = cfg.gains.diagonal()
        self._qdot = np.zeros(5)
        self._move_q = np.zeros((2, 5))  # a move's start and goal
        self._load = np.array([ld.mass_kg, *ld.com_ee_mm, *ld.cable_anchor_robot_mm,
                               *ld.cable_attach_ee_mm, ld.cable_k_n_per_mm, ld.cable_slack_mm])
        self._fixed = (kin.kernel_params(g), np.array(g.qdot_max, dtype=np.float64), q_min,
                       q_max, np.array([h.k_n_per_mm, h.c_n_s_per_mm, h.max_force_n]))
        self._scratch = (np.empty(5), np.empty(5), np.zeros(6), np.zeros(6), np.eye(4))
        self._sensor = (self._T_ee_tip[:3, 3].copy(), sensor.bias.copy(), sensor.range)
        self._zero3 = np.zeros(3)
        self._pack()
        self._lock = threading.Lock()
        self._data = threading.Condition(self._lock)
        self._posting = threading.Lock()  # writers of the hand post (see set_hand_target)
        sim_refresh(*self.kernel_args)  # pose and the sensor's true load at the initial q

    def _pack(self) -> None:
        """:attr:`kernel_args`: every array :func:`sim_advance` works on, in its order."""
        q_new, qdot_new, true_ee, w, T_scratch = self._scratch
        kp, qdot_max, q_min, q_max, hand_k = self._fixed
        p_ee_tip, bias, srange = self._sensor
        #: Everything :func:`sim_advance` works on (the loop's compiled tick takes it too).
        self.kernel_args = (
            self.sf, self.si, self._q, self._qdot, q_new, qdot_new, kp, self._G, qdot_max,
            q_min, q_max, self._target, hand_k, self._load, self._T_tip, self._J,
            self._f_hand, true_ee, w, self._f_c, self._twist, self._T_ee, p_ee_tip, bias,
            srange, self._noise, self._cf, self._move_q, self._track, T_scratch)

    # ------------------------------------------------------------------ the lock
    @contextlib.contextmanager
    def _access(self):
        """The simulator's lock, announced first (``si[SI_WAITERS]``): the loop's compiled
        tick, which holds it, returns at the end of its tick and lets this thread in."""
        atomic_add(self.si, SI_WAITERS, 1)
        try:
            self._lock.acquire()
        finally:
            atomic_add(self.si, SI_WAITERS, -1)
        try:
            yield
        finally:
            self._lock.release()

    @property
    def lock(self) -> threading.Lock:
        """The simulator's lock (the loop holds it around its compiled tick)."""
        return self._lock

    def refill_noise(self) -> None:
        """Draw the noise blocks the compiled step used up, oldest first (the generator's
        stream stays in the order the samples are used; lock held, or from the thread that
        runs the steps)."""
        used = int(self.si[SI_NOISE_REFILL])
        if not used:
            return
        nb = self._noise.shape[0]
        # Used in ring order from the block of the next sample (used up itself only when
        # the step stopped, starved, at its start: then it is the oldest).
        current = int(self.si[SI_NOISE_POS]) // self._noise.shape[1]
        for j in range(nb):
            b = (current + j) % nb
            if used & (1 << b):
                self.config.sensor.fill_noise(self._noise[b])
        self.si[SI_NOISE_REFILL] = 0

    # ------------------------------------------------------------------ simulation
    def advance(self, dt_s: float) -> None:
        """Advance the physics by ``dt_s`` seconds (one robot control period)."""
        with self._access():
            sim_advance(*self.kernel_args, float(dt_s))
            self.refill_noise()
            self._data.notify_all()

    # ------------------------------------------------------------------ the hand
    def set_hand_target(self, p_robot: np.ndarray | None) -> None:
        """Where the virtual hand pulls the burr to (robot frame, mm); None lets go. Ends
        a hand track.

        A target is *posted*, not written under the lock: the next step takes it up
        (:func:`_take_hand_post`), so a hand dragged on the page (tens of targets a second)
        never makes the loop's compiled tick return to Python for the lock, and wait for the
        GIL there (docs/architecture.md, what crosses between threads)."""
        if p_robot is None:
            with self._access(), self._posting:
                self._drop_hand_post()
                self.si[SI_TRACK_LEN] = 0
                self.si[SI_HAS_TARGET] = 0
            return
        p = np.asarray(p_robot, dtype=np.float64).reshape(3)
        with self._posting:  # one writer at a time (the API's and the UI's threads)
            post_hand_target(self.sf, self.si, float(p[0]), float(p[1]), float(p[2]))

    def _drop_hand_post(self) -> None:
        """A target posted and not yet taken up is dropped (the simulator's lock and
        :attr:`_posting` held): the locked change that follows comes later, and wins."""
        self.si[SI_HAND_TAKEN] = self.si[SI_HAND_POSTS]

    def set_hand_track(self, targets_robot: np.ndarray) -> None:
        """A scripted hand: the target of each of the next steps, (N, 3) robot frame mm
        (step ``i`` from now pulls to ``targets_robot[i]``; the last one stays after)."""
        track = np.ascontiguousarray(targets_robot, dtype=np.float64)
        if track.ndim != 2 or track.shape[1] != 3 or len(track) == 0 or \
                not np.all(np.isfinite(track)):
            raise ValueError("set_hand_track: a finite (N, 3) array of targets, N ≥ 1")
        with self._access(), self._posting:
            self._drop_hand_post()
            self._track = track
            self._pack()
            self.si[SI_TRACK_LEN] = len(track)
            self.si[SI_TRACK_POS] = 0

    def reset_hand(self) -> None:
        """Put the hand target on the burr (no pull)."""
        with self._access(), self._posting:
            self._drop_hand_post()
            self.si[SI_TRACK_LEN] = 0
            self._target[:] = self._T_tip[:3, 3]
            self.si[SI_HAS_TARGET] = 1

    def ground_truth_hand_force(self) -> np.ndarray:
        """The true hand force at the tip (robot frame, N) of the last step."""
        with self._access():
            return self._f_hand.copy()

    def ground_truth_load(self, T_robot_ee: np.ndarray) -> np.ndarray:
        """The drill load wrench (6,) the sensor reads at pose ``T_robot_ee``, ee frame.

        (Compiled: the trial's load compensation calls it every tick.)"""
        out = np.empty(6)
        load_wrench_ee(np.ascontiguousarray(T_robot_ee, dtype=np.float64), self._load,
                       self._zero3, out)
        return out

    def load_compensation(self):
        """The loop's gravity hook ``(T_robot_ee, w_ee) -> w_ee`` of this simulator's own
        model: its exact drill load and sensor bias (the simulator until a calibration is
        applied; never for a real robot). The bias is constant: read once here. The hook
        carries its model (``compiled_load``: the packed load and the bias), so the loop's
        compiled tick runs the same arithmetic itself."""
        bias = self.sensor_bias()
        load = self._load.copy()

        def compensate(T_robot_ee, w_ee):
            return w_ee - self.ground_truth_load(T_robot_ee) - bias

        compensate.compiled_load = (load, bias)
        return compensate

    @property
    def T_ee_tip(self) -> np.ndarray:
        """The true burr centre in the ee frame (what pivot calibration estimates)."""
        return self._T_ee_tip.copy()

    def tip_robot(self) -> np.ndarray:
        """True burr centre (3,), robot frame, mm."""
        with self._access():
            return self._T_tip[:3, 3].copy()

    def set_admittance_gains(self, gains: AdmittanceGains) -> None:
        """Change the robot's own admittance gains (takes effect at the next step)."""
        with self._access():
            self.config.gains = gains
            self._G[:] = gains.diagonal()
            self.sf[SF_MU] = gains.damping

    def sensor_bias(self) -> np.ndarray:
        return self.config.sensor.bias.copy()

    def inject(self, fault: str | None, runaway_speed_mm_s: float = RUNAWAY_SPEED_MM_S) -> None:
        """Fault injection: 'freeze', 'nan', 'dropout', 'saturate' (sensor), 'overrun' (each
        step stalls ``OVERRUN_STALL_S``), 'runaway' (the tip driven down at
        ``runaway_speed_mm_s`` on top of the law while ENABLED), or None to clear."""
        if fault is not None and fault not in FAULT_KINDS:
            raise ValueError(f"unknown fault {fault!r}; valid: {', '.join(FAULT_KINDS)}")
        v = float(runaway_speed_mm_s)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"runaway_speed_mm_s {runaway_speed_mm_s!r}: a finite speed > 0")
        with self._access():
            self.si[SI_FAULT] = 0 if fault is None else 1 + FAULT_KINDS.index(fault)
            self.sf[SF_RUNAWAY] = v

    @property
    def fault(self) -> str | None:
        """The injected fault (None: none)."""
        f = int(self.si[SI_FAULT])
        return FAULT_KINDS[f - 1] if f else None

    # ------------------------------------------------------------------ Backend protocol
    def measured_js(self) -> JointState:
        with self._access():
            return JointState(float(self.sf[SF_T]), self._q.copy(), self._qdot.copy(),
                              self.info.joint_names)

    def measured_cp(self) -> Pose:
        with self._access():
            t = float(self.sf[SF_T])
            return Pose(t, self._T_ee, sample_t_s=t)  # (sampled as it is read)

    def setpoint_cp(self) -> Pose:
        return self.measured_cp()

    def measured_cf(self) -> Wrench:
        with self._access():
            self.si[SI_SEEN] = self.si[SI_SEQ]
            t = float(self.sf[SF_CF_T])
            if t == 0.0 and not self.si[SI_CF_VALID]:
                return INVALID_WRENCH
            return Wrench(t, self._cf, valid=bool(self.si[SI_CF_VALID]),
                          saturated=bool(self.si[SI_CF_SATURATED]))

    def operating_state(self) -> StateReport:
        with self._access():
            return StateReport(STATE_CODES[int(self.si[SI_STATE])], bool(self.si[SI_HOMED]),
                               bool(self.si[SI_MOVE]), float(self.sf[SF_T]))

    def state_command(self, command: str) -> None:
        check_state_command(command)
        with self._access():
            sim_state_command(self.si, self._f_c, _COMMANDS[command])

    def servo_cf(self, wrench_robot: np.ndarray) -> None:
        """Compliance wrench (robot frame, N and N·mm, about the tip) added to the hand's."""
        w = np.asarray(wrench_robot, dtype=np.float64).reshape(6)
        with self._access():
            sim_servo_cf(self.si, self._f_c, w)

    def servo_cv(self, twist_robot: np.ndarray) -> None:
        """Tip twist command (robot frame, mm/s and rad/s), for console-side admittance."""
        v = np.asarray(twist_robot, dtype=np.float64).reshape(6)
        with self._access():
            sim_servo_cv(self.si, self._twist, v)

    def move_cp(self, T_robot_ee: np.ndarray, speed_mm_s: float = 5.0) -> None:
        """Move the flange to ``T_robot_ee`` (reachable by roll/tilt; ValueError otherwise)
        along a joint-space straight line whose tip travels at about ``speed_mm_s``, no joint
        faster than its velocity limit (a wrist turn about a still tip takes its time)."""
        q = kin.inverse(np.asarray(T_robot_ee, dtype=np.float64), self.config.geometry)
        with self._access():
            p_now = self._T_tip[:3, 3].copy()
            q_now = self._q.copy()
        p_goal = kin.forward_tip(q, self.config.geometry)[:3, 3]
        qdot_max = np.array(self.config.geometry.qdot_max)
        duration = max(float(np.linalg.norm(p_goal - p_now)) / max(float(speed_mm_s), 1e-6),
                       float(np.max(np.abs(q - q_now) / qdot_max)))
        self._start_move(q, duration)

    def move_jp(self, q: np.ndarray, speed: float = 0.1) -> None:
        """Move to joint position ``q`` (mm, rad) in a joint-space straight line, the
        slowest joint at ``speed`` × its velocity limit. Moves only while ENABLED."""
        q = np.asarray(q, dtype=np.float64).reshape(5)
        if not kin.within_limits(q, self.config.geometry):
            raise ValueError(f"move_jp: {q.tolist()} is outside the joint limits")
        if not 0.0 < float(speed) <= 1.0:
            raise ValueError(f"move_jp: speed {speed} must be a fraction in (0, 1]")
        qdot_max = np.array(self.config.geometry.qdot_max)
        with self._access():
            duration = float(np.max(np.abs(q - self._q) / (qdot_max * speed)))
        self._start_move(q, duration)

    def _start_move(self, q_goal: np.ndarray, duration_s: float) -> None:
        with self._access():
            self._move_q[0] = self._q
            self._move_q[1] = q_goal
            self.sf[SF_MOVE_DURATION] = max(duration_s, 1e-9)
            self.sf[SF_MOVE_ELAPSED] = 0.0
            self.si[SI_MOVE] = 1
            self._f_c[:] = 0.0
            self.si[SI_TWIST] = 0

    @property
    def is_busy(self) -> bool:
        """A move_cp/move_jp is in progress."""
        return bool(self.si[SI_MOVE])

    def teleport(self, q: np.ndarray) -> None:
        """Put the robot at ``q`` at once (simulation convenience: setting up a trial)."""
        q = np.asarray(q, dtype=np.float64).reshape(5)
        if not kin.within_limits(q, self.config.geometry):
            raise ValueError(f"teleport: {q.tolist()} is outside the joint limits")
        with self._access():
            self._q[:] = q
            self._qdot[:] = 0.0
            self.si[SI_EPOCH] += 1
            sim_refresh(*self.kernel_args)
            self.refill_noise()

    @property
    def pose_epoch(self) -> int:
        """Teleports so far: a jump of the pose that is no motion (the loop's measured tip
        speed starts anew at each)."""
        return int(self.si[SI_EPOCH])

    def wait_for_data(self, timeout_s: float) -> bool:
        with self._data:
            return self._data.wait_for(lambda: self.si[SI_SEQ] != self.si[SI_SEEN], timeout_s)

    def close(self) -> None:
        with self._access():
            self.si[SI_STATE] = S_DISABLED


# ============================================================================ compiled


@njit(cache=True, nogil=True)
def sim_state_command(si, f_c, cmd):
    """A CRTK state command (``CMD_*``) on the state arrays: enable (unless FAULT), disable,
    pause (when ENABLED), resume (when PAUSED), home (nothing to do); a state change never
    keeps an old command, and disable or pause cancels a move."""
    state = si[SI_STATE]
    if cmd == CMD_ENABLE and state != S_FAULT:
        si[SI_STATE] = S_ENABLED
    elif cmd == CMD_DISABLE:
        si[SI_STATE] = S_DISABLED
    elif cmd == CMD_PAUSE and state == S_ENABLED:
        si[SI_STATE] = S_PAUSED
    elif cmd == CMD_RESUME and state == S_PAUSED:
        si[SI_STATE] = S_ENABLED
    for a in range(6):
        f_c[a] = 0.0
    si[SI_TWIST] = 0
    if cmd == CMD_DISABLE or cmd == CMD_PAUSE:
        si[SI_MOVE] = 0


@njit(cache=True, nogil=True)
def sim_servo_cf(si, f_c, w):
    """``servo_cf``: the compliance wrench ``w`` (6,) while ENABLED and finite, else 0."""
    if si[SI_STATE] == S_ENABLED and all_finite(w, 6):
        for a in range(6):
            f_c[a] = w[a]
        si[SI_TWIST] = 0
    else:
        for a in range(6):
            f_c[a] = 0.0


@njit(cache=True, nogil=True)
def sim_servo_cv(si, twist, v):
    """``servo_cv``: the tip twist ``v`` (6,) while ENABLED and finite, else none."""
    if si[SI_STATE] == S_ENABLED and all_finite(v, 6):
        for a in range(6):
            twist[a] = v[a]
        si[SI_TWIST] = 1
    else:
        si[SI_TWIST] = 0


@njit(cache=True)
def post_hand_target(sf, si, x, y, z):
    """Post the hand target (x, y, z) robot frame mm for the next step, without the lock: a
    seqlock's writer (the count odd while the three values are written, even again after).
    One writer at a time (the caller's lock)."""
    n = si[SI_HAND_POSTS] + 1
    store_release(si, SI_HAND_POSTS, n)
    fence()
    sf[SF_HAND_POST] = x
    sf[SF_HAND_POST + 1] = y
    sf[SF_HAND_POST + 2] = z
    store_release(si, SI_HAND_POSTS, n + 1)


@njit(cache=True, nogil=True)
def _take_hand_post(sf, si, target):
    """At a step's start: a hand target posted since the last one taken becomes the target
    (and ends a hand track). One being written, or rewritten while read, is taken up by a
    later step instead (a seqlock's reader)."""
    n = load_acquire(si, SI_HAND_POSTS)
    if n == si[SI_HAND_TAKEN] or n & 1:
        return
    x = sf[SF_HAND_POST]
    y = sf[SF_HAND_POST + 1]
    z = sf[SF_HAND_POST + 2]
    fence()
    if load_acquire(si, SI_HAND_POSTS) != n:
        return
    target[0] = x
    target[1] = y
    target[2] = z
    si[SI_HAS_TARGET] = 1
    si[SI_TRACK_LEN] = 0
    si[SI_HAND_TAKEN] = n


@njit(cache=True, nogil=True)
def sim_advance(sf, si, q, qdot, q_new, qdot_new, kp, G, qdot_max, q_min, q_max, target,
                hand_k, load, T_tip, J, f_hand, true_ee, w, f_c, twist, T_ee, p_ee_tip, bias,
                srange, noise, cf, move_q, track, T_scratch, dt):
    """One robot control period of ``dt`` s on the simulator's arrays
    (:attr:`SimulatedREMS.kernel_args`): the move in progress, or the admittance motion of
    the hand (plus the compliance wrench, or following the servo_cv twist), then the
    pose, the sensor sample and the clock. Allocation-free; nothing raised (kinematics that
    fail put the robot in FAULT)."""
    if si[SI_FAULT] == _F_OVERRUN:
        sleep_until(monotonic_s() + OVERRUN_STALL_S)  # makes a real-time loop late
    _take_hand_post(sf, si, target)
    n = si[SI_TRACK_LEN]
    if n > 0:
        k = min(si[SI_TRACK_POS], n - 1)
        for a in range(3):
            target[a] = track[k, a]
        si[SI_HAS_TARGET] = 1
        si[SI_TRACK_POS] = k + 1
    enabled = si[SI_STATE] == S_ENABLED
    if si[SI_MOVE]:
        _step_move(sf, si, q, qdot, move_q, dt, enabled)
        _sim_step(q, qdot, kp, G, sf[SF_MU], qdot_max, q_min, q_max, 0.0, target,
                  si[SI_HAS_TARGET] != 0, hand_k, False, True, f_c, load, T_tip, J, f_hand,
                  true_ee, q_new, qdot_new, w, T_scratch, 0.0)
    else:
        if si[SI_TWIST]:
            # servo_cv: the console ran the admittance law; follow its twist (G w = twist).
            for a in range(6):
                w[a] = twist[a] / (G[a] if G[a] > 0 else 1.0)
            cmd = w
            in_law = False
        else:
            cmd = f_c
            in_law = True
        drift = sf[SF_RUNAWAY] if si[SI_FAULT] == _F_RUNAWAY else 0.0
        status = _sim_step(q, qdot, kp, G, sf[SF_MU], qdot_max, q_min, q_max, dt, target,
                           si[SI_HAS_TARGET] != 0, hand_k, enabled, in_law, cmd, load, T_tip,
                           J, f_hand, true_ee, q_new, qdot_new, w, T_scratch, drift)
        if status != 0:
            si[SI_STATE] = S_FAULT  # kinematics failed: stop, say so
    sf[SF_T] += dt
    _readings(sf, si, T_tip, T_ee, p_ee_tip, true_ee, bias, srange, noise, cf)
    si[SI_SEQ] += 1


@njit(cache=True, nogil=True)
def sim_refresh(sf, si, q, qdot, q_new, qdot_new, kp, G, qdot_max, q_min, q_max, target,
                hand_k, load, T_tip, J, f_hand, true_ee, w, f_c, twist, T_ee, p_ee_tip, bias,
                srange, noise, cf, move_q, track, T_scratch):
    """Pose, Jacobian, hand force and a sensor sample at the current ``q`` (no motion, the
    clock kept): construction and ``teleport``."""
    _take_hand_post(sf, si, target)
    _sim_step(q, qdot, kp, G, sf[SF_MU], qdot_max, q_min, q_max, 0.0, target,
              si[SI_HAS_TARGET] != 0, hand_k, False, True, f_c, load, T_tip, J, f_hand,
              true_ee, q_new, qdot_new, w, T_scratch, 0.0)
    _readings(sf, si, T_tip, T_ee, p_ee_tip, true_ee, bias, srange, noise, cf)


@njit(cache=True, nogil=True)
def _step_move(sf, si, q, qdot, move_q, dt, enabled):
    """One step of a move from ``move_q[0]`` to ``move_q[1]``: interpolate the joints (the
    hand is not in the law)."""
    q0 = move_q[0]
    q1 = move_q[1]
    duration = sf[SF_MOVE_DURATION]
    if enabled:
        t = min(sf[SF_MOVE_ELAPSED] + dt, duration)
        for i in range(5):
            qdot[i] = (q1[i] - q0[i]) / duration
            q[i] = q0[i] + (q1[i] - q0[i]) * (t / duration)
        sf[SF_MOVE_ELAPSED] = t
        if t >= duration:
            si[SI_MOVE] = 0
    else:
        for i in range(5):
            qdot[i] = 0.0


@njit(cache=True, nogil=True)
def _readings(sf, si, T_tip, T_ee, p_ee_tip, true_ee, bias, srange, noise, cf):
    """The flange pose and the sensor sample at the current state: ``true + bias + noise``
    clipped to the range (saturated at or beyond it), or the injected sensor fault."""
    for i in range(4):
        for j in range(4):
            T_ee[i, j] = T_tip[i, j]
    for i in range(3):  # T_ee = T_tip minus the tool offset R p_ee_tip (numpy's rounding)
        T_ee[i, 3] = T_tip[i, 3] - gemv3(T_tip[i, 0], T_tip[i, 1], T_tip[i, 2],
                                         p_ee_tip[0], p_ee_tip[1], p_ee_tip[2])
    pos = si[SI_NOISE_POS]
    b = pos // noise.shape[1]
    r = pos % noise.shape[1]
    nxt = pos + 1
    if nxt == noise.shape[0] * noise.shape[1]:
        nxt = 0
    si[SI_NOISE_POS] = nxt
    if nxt % noise.shape[1] == 0:
        si[SI_NOISE_REFILL] |= 1 << b  # this block is used up: draw it anew
    fault = si[SI_FAULT]
    if fault == _F_FREEZE:
        return  # the last sample (and its time) stays: the reading goes stale
    if fault == _F_DROPOUT:
        sf[SF_CF_T] = 0.0
        si[SI_CF_VALID] = 0
        si[SI_CF_SATURATED] = 0
        for a in range(6):
            cf[a] = np.nan
        return
    sf[SF_CF_T] = sf[SF_T]
    si[SI_CF_VALID] = 1
    if fault == _F_NAN:
        si[SI_CF_SATURATED] = 0
        for a in range(6):
            cf[a] = np.nan
        return
    saturated = False
    for a in range(6):
        x = true_ee[a] + bias[a] + noise[b, r, a]
        lim = srange[a]
        if abs(x) >= lim:
            saturated = True
        if x > lim:
            x = lim
        elif x < -lim:
            x = -lim
        cf[a] = x
    if fault == _F_SATURATE:  # a channel pinned at its range, as a real one reads
        cf[2] = -srange[2]
        saturated = True
    si[SI_CF_SATURATED] = 1 if saturated else 0


@njit(cache=True, nogil=True)
def _sim_step(q, qdot, kp, G, mu, qdot_max, q_min, q_max, dt, target, has_target, hand_k,
              enabled, hand_in_law, w_cmd, load, T_tip, J, f_hand, true_ee, q_new, qdot_new,
              w, T_scratch, drift):
    """One physics step, allocation-free: hand force, admittance motion, sensor's true wrench.

    Inputs: joint state ``q``/``qdot`` (updated in place), kinematics params ``kp``, gains
    ``G`` (6,), damping ``mu``, limits, ``dt`` s, hand ``target`` (3,) robot mm, hand spring
    ``[k, c, f_max]``, ``w_cmd`` (6,) the compliance wrench (or the servo_cv twist / G),
    ``load`` packed :class:`DrillLoad`. Outputs: ``T_tip`` (4,4) and ``J`` (6,5) at the new
    pose, ``f_hand`` (3,) N, ``true_ee`` (6,) the noiseless sensor wrench in the ee frame;
    ``w`` (6,) and ``T_scratch`` (4, 4) scratch (``w`` may be ``w_cmd``). ``drift`` (mm/s):
    the carriages' runaway, added to the admittance motion while it moves. Returns the
    kinematics status (0 = ok).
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
        if drift != 0.0:
            for j in range(3):  # every carriage down: the tip goes straight down
                q[j] -= drift * dt
                qdot[j] -= drift
        status = kin.forward_tip_jacobian_into(q, kp, T_tip, J)
    else:
        for j in range(5):
            qdot[j] = 0.0
    _true_sensor_wrench(T_tip, kp, f_hand, load, true_ee, T_scratch)
    return status


@njit(cache=True, nogil=True)
def _true_sensor_wrench(T_tip, kp, f_hand, load, out, T_ee):
    """Hand force at the tip + drill weight + cable pull, about the ee origin, in ee axes
    (``T_ee`` (4, 4): scratch for the flange pose)."""
    tip_ee = kp[kp.shape[0] - 3:]  # p_ee_tip, mm (the last three kernel parameters)
    for i in range(4):
        for j in range(4):
            T_ee[i, j] = T_tip[i, j]
    for a in range(3):
        T_ee[a, 3] = T_tip[a, 3] - (T_tip[a, 0] * tip_ee[0] + T_tip[a, 1] * tip_ee[1]
                                    + T_tip[a, 2] * tip_ee[2])
    _wrench_ee(T_ee, load, f_hand, tip_ee, out)


@njit(cache=True, nogil=True)
def load_wrench_ee(T_ee, load, zero3, out):
    """The drill load alone (weight + cable), about the ee origin, in ee axes: ``out``
    (6,) from the flange pose ``T_ee`` (4, 4) and ``load`` (:attr:`SimulatedREMS.load_params`);
    ``zero3`` (3,) zeros."""
    _wrench_ee(T_ee, load, zero3, zero3, out)


@njit(cache=True, nogil=True)
def _wrench_ee(T_ee, load, f_hand, hand_at_ee, out):
    """``f_hand`` applied at ``hand_at_ee`` (ee frame) + weight + cable, in ee axes."""
    f0 = f1 = f2 = 0.0
    m0 = m1 = m2 = 0.0
    a0, a1, a2, b0, b1, b2 = _force_at(T_ee, hand_at_ee[0], hand_at_ee[1], hand_at_ee[2],
                                       f_hand[0], f_hand[1], f_hand[2])
    f0 += a0
    f1 += a1
    f2 += a2
    m0 += b0
    m1 += b1
    m2 += b2
    a0, a1, a2, b0, b1, b2 = _force_at(T_ee, load[1], load[2], load[3], 0.0, 0.0,
                                       -load[0] * 9.80665)
    f0 += a0
    f1 += a1
    f2 += a2
    m0 += b0
    m1 += b1
    m2 += b2
    d0 = load[4] - (T_ee[0, 3] + T_ee[0, 0] * load[7] + T_ee[0, 1] * load[8]
                    + T_ee[0, 2] * load[9])
    d1 = load[5] - (T_ee[1, 3] + T_ee[1, 0] * load[7] + T_ee[1, 1] * load[8]
                    + T_ee[1, 2] * load[9])
    d2 = load[6] - (T_ee[2, 3] + T_ee[2, 0] * load[7] + T_ee[2, 1] * load[8]
                    + T_ee[2, 2] * load[9])
    dist = math.sqrt(d0 ** 2 + d1 ** 2 + d2 ** 2)
    stretch = max(0.0, dist - load[11])
    if dist > 0.0 and stretch > 0.0:
        a0, a1, a2, b0, b1, b2 = _force_at(T_ee, load[7], load[8], load[9],
                                           load[10] * stretch * d0 / dist,
                                           load[10] * stretch * d1 / dist,
                                           load[10] * stretch * d2 / dist)
        f0 += a0
        f1 += a1
        f2 += a2
        m0 += b0
        m1 += b1
        m2 += b2
    for a in range(3):  # robot axes -> ee axes
        out[a] = T_ee[0, a] * f0 + T_ee[1, a] * f1 + T_ee[2, a] * f2
        out[3 + a] = T_ee[0, a] * m0 + T_ee[1, a] * m1 + T_ee[2, a] * m2


@njit(cache=True, nogil=True)
def _force_at(R, x, y, z, F0, F1, F2):
    """A force ``F`` applied at ``(x, y, z)`` of the ee frame: ``(F, (R p) × F)`` (robot
    axes, about the ee origin; ``R`` the upper-left 3×3 of the pose)."""
    r0 = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
    r1 = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
    r2 = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z
    return F0, F1, F2, r1 * F2 - r2 * F1, r2 * F0 - r0 * F2, r0 * F1 - r1 * F0


@njit(cache=True, nogil=True)
def noise_starved(si, noise):
    """Whether the next sensor sample's noise block is used up and not drawn anew yet."""
    return (si[SI_NOISE_REFILL] >> (si[SI_NOISE_POS] // noise.shape[1])) & 1 != 0


@njit(cache=True, nogil=True)
def waiters(si):
    """Threads waiting for the simulator's lock (read by the loop's compiled tick)."""
    return load_acquire(si, SI_WAITERS)
