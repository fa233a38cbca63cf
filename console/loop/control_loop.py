"""The control loop: one tick reads the robot, computes the fixture, commands, publishes.

Per tick (docs/architecture.md, docs/safety.md):

1. apply queued parameter changes (atomically, recorded as events);
2. advance a simulated backend by one period (a real robot runs by itself);
3. read ``measured_cp``/``measured_cf``/``operating_state``; compensate the drill load
   (the gravity hook, identity until calibration lands);
4. burr centre in the image frame through the calibration transforms
   (``p_image_tip = T_image_robot @ T_robot_ee @ p_ee_tip``);
5. query every anatomy's distance field; the force law (``vf_force_into``) in the robot frame;
6. the safety layer (``safety.py``: enable, e-stop, invalid/stale/saturated sensor, pose,
   overruns, command limits; faults latched until acknowledged and re-enabled) decides HOLD
   or GO; command ``servo_cf`` (compliance, the REMS path) — zero on HOLD (or, in
   *calibration motion*, no command at all: see below);
7. drilling and trial metrics; publish one :class:`Snapshot` (single writer; readers take
   the reference, never a half-written state).

The tick's arithmetic is in compiled kernels (SDF query, force law, drilling); the Python
around it touches preallocated arrays. The kernels the tick calls from Python are compiled
*without* ``nogil``: each takes microseconds, and releasing the GIL around it only hands the
GIL to any busy thread (the web server), which then keeps it for up to a switch interval
before the loop can re-acquire it — several such waits per tick. Measured with a busy
thread beside the loop (``bench/loop.py``, 30 s): p99 lateness 0.58 → 0.53 ms and missed
ticks 0.67 → 0.31 %. The thread wrapper (:class:`LoopThread`) runs ticks
on the absolute-deadline timer; :meth:`ControlLoop.tick` is also called directly by
``--fast`` trials, which then run as fast as they compute with identical results.

Calibration motion (the wizard's robot-driven sweeps). Normally a hold pauses the
robot (:meth:`ControlLoop._gate_robot`), which also cancels any ``move_jp``: the gravity and
hand-eye sweeps could never move, since the operator keeps hands off and does not press
Enable. :meth:`ControlLoop.begin_calibration_motion` (only the console's calibration manager
calls it, on the operator's Start of a robot-driven step) asks for a mode in which the loop,
from its next tick:

* evaluates the safety layer exactly as always (every condition, every event);
* sends **no** fixture/compliance command (no ``servo_cf``/``servo_cv``: the wizard's
  ``move_jp`` is the only motion), keeps ``hold`` true (no fixture acts) and does not pause
  the robot; a robot the loop had paused is resumed;
* **aborts** the mode at the first tick where anything is wrong — a condition present (e-stop,
  invalid/stale/saturated force, invalid/stale pose, overruns, …), the safety state leaving
  ``idle`` (a fault, or the operator pressing Enable: hands on the drill), the robot
  DISABLED/FAULT or paused by someone else, or no usable pose/force sample — and then
  pauses the robot in that same tick (the move is stopped at once), records a
  ``calibration_motion`` event with the reason and leaves the reason in
  :attr:`ControlLoop.calibration_motion_aborted` (the manager refuses the step with it);
* ends on :meth:`ControlLoop.end_calibration_motion` (the step ended or was refused): normal
  gating resumes, so an idle loop pauses the robot again.

While in the mode the load compensation is not applied (nothing uses the hand force; a
fitted gravity model refusing poses outside its range would otherwise abort a re-run sweep).

Calibration swap: :meth:`ControlLoop.request_calibration` queues new ``T_image_robot`` /
``p_ee_tip`` / gravity hook; the next tick installs all three together before it reads the
robot and records a ``calibration_applied`` event (``loop.events``, so a recording has it).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..anatomy.sdf import SDFSet, query_point
from ..control.admittance import AdmittanceGains, cartesian_velocity
from ..control.params import ParamStore
from ..control.safety import SafetyConfig, SafetyEvent, SafetyInputs, SafetyMonitor
from ..control.virtual_fixture import MODES, TAU_F_MAX_MM, vf_force_into
from ..robots.base import Backend, OperatingState, Steppable
from .reference import ReferenceTracking

GravityHook = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (T_robot_ee, w_ee) -> w_ee


#: How long after the loop's own ``resume`` a robot may still report PAUSED (s): a robot
#: over ROS publishes its new operating state some ticks later.
RESUME_GRACE_S = 0.5


def no_compensation(T_robot_ee: np.ndarray, w_ee: np.ndarray) -> np.ndarray:
    """The default gravity hook: the raw sensor wrench (until calibration lands)."""
    return w_ee


_NAN6 = np.full(6, np.nan)
_NAN6.setflags(write=False)


@dataclass(frozen=True)
class Snapshot:
    """What the loop publishes each tick (arrays are copies: safe to keep and read).

    Frames/units: ``p_image_tip`` mm (image), forces N in the robot frame, distances mm from
    the burr surface, directions unit vectors in the image frame. ``pose_age_ms`` and
    ``force_age_ms``: age of the pose and force samples at the robot's state time (ms; NaN
    when the sample is invalid).
    """

    t_s: float
    tick: int
    lateness_ms: float
    state: str
    hold: bool
    T_robot_ee: np.ndarray
    p_image_tip: np.ndarray
    f_hand: np.ndarray
    f_sdf: np.ndarray
    f_c: np.ndarray
    distances_mm: np.ndarray
    directions_image: np.ndarray
    far: np.ndarray
    nearest: str | None
    faults: tuple[str, ...]
    safety: str = ""
    conditions: tuple[str, ...] = ()
    pose_age_ms: float = float("nan")
    force_age_ms: float = float("nan")
    # For the session record (``console/session``); defaults keep older producers working.
    #: raw sensor wrench ``[f (N), m (N·mm)]`` in the ee frame (read-only; NaN: no sample).
    w_raw_ee: np.ndarray = field(default_factory=lambda: _NAN6)
    #: the wrench after load compensation (ee frame; NaN where it was refused or unusable).
    w_comp_ee: np.ndarray = field(default_factory=lambda: _NAN6)
    #: drill switched on, and the voxels removed this tick: (A+1,) int64 ``[bone, damage
    #: per anatomy]`` (None: nothing removed / drill off).
    drill_on: bool = False
    removed: np.ndarray | None = None
    #: operator inputs this tick, and the parameters in force (immutable, not a copy).
    enable: bool = False
    estop: bool = False
    params: object = None


@dataclass
class LoopConfig:
    """Loop wiring: calibration transforms, load compensation, command path, rate."""

    T_image_robot: np.ndarray = field(default_factory=lambda: np.eye(4))
    p_ee_tip: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gravity: GravityHook = no_compensation
    command: str = "compliance"  # or "velocity" (servo_cv with the console's admittance)
    gains: AdmittanceGains = field(default_factory=AdmittanceGains)  # velocity path only
    rate_hz: float = 1000.0
    force_stale_s: float = 0.1
    #: False until a calibration is applied (``vfconsole run --backend rems --calibrate``):
    #: where the burr is in the image is then unknown, so the loop computes no distance, no
    #: fixture and no drilling (F_C = 0: the robot's own compliance only);
    #: :meth:`ControlLoop.request_calibration` sets it.
    geometry_known: bool = True
    #: A registration to the reference marker, followed live (None: ``T_image_robot`` is
    #: fixed).
    reference: ReferenceTracking | None = None

    def __post_init__(self) -> None:
        self.T_image_robot = np.asarray(self.T_image_robot, dtype=np.float64)
        self.p_ee_tip = np.asarray(self.p_ee_tip, dtype=np.float64).reshape(3)
        if self.command not in ("compliance", "velocity"):
            raise ValueError(f"LoopConfig.command {self.command!r}: compliance or velocity")
        if not (np.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10000.0):
            raise ValueError(f"LoopConfig.rate_hz {self.rate_hz}: must be within 1..10000")


class ControlLoop:
    """The tick of the console's control loop (no thread here; see :class:`LoopThread`)."""

    def __init__(self, backend: Backend, fields: SDFSet, params: ParamStore,
                 config: LoopConfig | None = None, drill=None, metrics=None,
                 clock: Callable[[], float] = time.monotonic,
                 safety: SafetyMonitor | None = None) -> None:
        self.backend = backend
        self.fields = fields
        self.params = params
        self.config = cfg = config or LoopConfig()
        self.drill = drill
        self.metrics = metrics
        self.clock = clock
        self.dt = 1.0 / cfg.rate_hz
        A = len(fields.names)
        if tuple(params.current.names) != tuple(fields.names):
            raise ValueError("parameter names must be the distance fields' names, in order")
        params.validator = self._check_margin
        self._check_margin(params.current)
        # Preallocated per-tick buffers.
        self._dist = np.empty(A)
        self._dirs_image = np.empty((A, 3))
        self._dirs_robot = np.empty((A, 3))
        self._far = np.empty(A, np.bool_)
        self._f_hand = np.zeros(3)
        self._f_sdf = np.zeros(3)
        self._f_c = np.zeros(3)
        self._cmd = np.zeros(6)
        self._w = np.zeros(6)
        self._cmd_speed = (0.0, 0.0)  # commanded |v| (mm/s), |ω| (rad/s), velocity path
        self._p_image = np.zeros(3)
        self._R_robot_image = cfg.T_image_robot[:3, :3].T.copy()
        self._steppable = isinstance(backend, Steppable)  # (a protocol check is slow per tick)
        self._arrays = params.current.arrays()
        self._param_obj = params.current
        self._set_gains(params.current.gains)
        self.safety = safety or SafetyMonitor(SafetyConfig(stale_s=cfg.force_stale_s))
        self.events: list = []  # ParamEvent and SafetyEvent records, in order
        self.faults: list[str] = []  # every fault message latched during the run
        self.hold = True
        self._compensated_ok = True  # this tick's load compensation gave a finite wrench
        self.decision = None
        # Operator inputs (the UI's enable/deadman, e-stop and acknowledge buttons); a
        # scripted operator in trials. Written by other threads, read once per tick.
        self.operator_enable = False
        self.operator_estop = False
        self._ack_requested = False
        self._paused_by_loop = False
        # Until when a PAUSED reading is the loop's own resume still on its way (a robot over
        # ROS reports the new state some ticks later): not "paused by someone else".
        self._resume_pending_until = -math.inf
        #: This tick's reference-marker problem ("" when none; read by the status).
        self.tracker_problem = ""
        # Calibration motion (module docstring): requested by another thread, entered and
        # aborted by the tick; the queued calibration swap (applied between ticks).
        self._calib_request: bool | None = None
        self.calibration_motion = False
        self.calibration_motion_aborted: str | None = None
        self._calib_lock = threading.Lock()
        self._pending_calibration: tuple | None = None
        self.tick_index = 0
        self.snapshot: Snapshot | None = None
        # Called with the tick index before each tick (a scripted hand in trials).
        self.pre_tick: Callable[[int], None] | None = None
        #: Called with each tick's snapshot once it is published (the session recorder).
        #: It must return at once (queue, never block); an exception it raises is counted in
        #: ``sink_errors`` and never reaches the loop.
        self.sink: Callable[[Snapshot], None] | None = None
        self.sink_errors = 0

    def _check_margin(self, p) -> None:
        """Refuse parameters whose τf + burr radius the distance fields do not cover."""
        for f in p.fixture:
            self.fields.check_covers(f.tauf_mm, p.burr_radius_mm)

    # ------------------------------------------------------------------ one tick
    def tick(self, lateness_s: float = 0.0, missed: int = 0) -> Snapshot:
        """Run one control tick and return (and publish) its snapshot.

        ``lateness_s``/``missed``: this tick's wake-up lateness and the slots skipped before
        it (from the loop timer), for the safety layer's overrun checks.
        """
        if self.pre_tick is not None:
            self.pre_tick(self.tick_index)
        self._apply_params()
        if self._pending_calibration is not None:
            self._apply_calibration()
        if self._calib_request is not None:
            self._enter_calibration_motion()
        P = self._param_obj
        if self._steppable:
            self.backend.advance(self.dt)
        cp = self.backend.measured_cp()
        cf = self.backend.measured_cf()
        st = self.backend.operating_state()
        T = cp.T
        usable = cp.ok and cf.ok
        nearest = -1
        self._compensated_ok = True
        w_comp = _NAN6
        removed = None
        if usable and self.calibration_motion:
            w_ee = cf.wrench  # (calibration motion: no hand force is used; see the docstring)
            w_comp = np.array(w_ee, dtype=np.float64)
        elif usable:
            # Load compensation may refuse (a gravity model outside its fitted range answers
            # NaN): then the hand force is unknown — an invalid force sample, never a guess.
            w_ee = self.config.gravity(T, cf.wrench)
            w_comp = np.array(w_ee, dtype=np.float64)  # (a hook may reuse its buffer)
            if not _finite6(w_ee):
                self._compensated_ok = usable = False
        located = usable and self.config.geometry_known
        self.tracker_problem = ""
        if located and self.config.reference is not None:
            located = self._follow_reference()
        if usable and not located:
            # No calibration yet: no burr position in the image, so no distance, no fixture.
            self._f_hand[:] = T[:3, :3] @ w_ee[:3]
            self._f_c[:] = 0.0
            for buf in (self._f_sdf, self._dist, self._dirs_image, self._p_image):
                buf[...] = np.nan
        elif located:
            R = T[:3, :3]
            self._f_hand[:] = R @ w_ee[:3]
            p_robot_tip = T[:3, :3] @ self.config.p_ee_tip + T[:3, 3]
            Ti = self.config.T_image_robot
            self._p_image[:] = Ti[:3, :3] @ p_robot_tip + Ti[:3, 3]
            nearest = query_point(self._p_image, P.burr_radius_mm, *self.fields.kernel_args,
                                  self._dist, self._dirs_image, self._far, TAU_F_MAX_MM)
            np.matmul(self._dirs_image, self._R_robot_image.T, out=self._dirs_robot)
            tau0, tauf, lam = self._arrays
            vf_force_into(self._f_hand, self._dist, self._dirs_robot, tau0, tauf, lam,
                          MODES[P.mode], self._f_sdf, self._f_c)
            if not P.vf_on:
                self._f_c[:] = 0.0
        else:
            # Nothing this tick can be trusted: mark it (NaN), never show stale values.
            self._f_c[:] = 0.0
            for buf in (self._f_hand, self._f_sdf, self._dist, self._dirs_image):
                buf[...] = np.nan
        self._plan_command(usable)
        decision = self._evaluate_safety(cp, cf, st, lateness_s, missed)
        if self.calibration_motion:
            why = self._calibration_motion_problem(decision, st.state, usable)
            if why:
                self._abort_calibration_motion(why, st.state)
        if self.calibration_motion:
            # The wizard's move_jp moves the robot: no command, no pause, no fixture.
            if st.state is OperatingState.PAUSED and self._paused_by_loop:
                self.backend.state_command("resume")
                self._paused_by_loop = False
                self._resume_pending_until = self.clock() + RESUME_GRACE_S
            elif st.state is not OperatingState.PAUSED:
                self._resume_pending_until = -math.inf
            self.hold = True
        else:
            self._gate_robot(decision.hold, st.state)
            # Also hold whenever this tick could not compute the fixture (belt and braces:
            # the safety layer has latched a fault for every such input already).
            self.hold = (decision.hold or not usable or bool(self.tracker_problem)
                         or st.state is not OperatingState.ENABLED)
            self._command(self.hold, decision)
        if self.drill is not None and P.drill_on and located:
            counts = self.drill.remove_sphere_counts(self._p_image, P.burr_radius_mm)
            removed = counts.copy()  # the drill's buffer is overwritten next tick
            if self.metrics is not None:
                self.metrics.update(self.dt, self._dist, counts)
        elif self.metrics is not None and located:
            self.metrics.update(self.dt, self._dist, None)
        self.tick_index += 1
        faults = (decision.fault.message,) if decision.fault is not None else ()
        snap = Snapshot(
            t_s=self.clock(), tick=self.tick_index, lateness_ms=lateness_s * 1e3,
            state=st.state.value, hold=self.hold, T_robot_ee=np.array(T),
            p_image_tip=self._p_image.copy(), f_hand=self._f_hand.copy(),
            f_sdf=self._f_sdf.copy(), f_c=self._f_c.copy(), distances_mm=self._dist.copy(),
            directions_image=self._dirs_image.copy(), far=self._far.copy(),
            nearest=self.fields.names[nearest] if nearest >= 0 else None,
            faults=faults, safety=decision.state, conditions=decision.conditions,
            pose_age_ms=(st.t_s - cp.t_s) * 1e3 if cp.ok else float("nan"),
            force_age_ms=(st.t_s - cf.t_s) * 1e3 if cf.ok else float("nan"),
            w_raw_ee=cf.wrench if cf.t_s > 0 else _NAN6, w_comp_ee=w_comp,
            drill_on=P.drill_on, removed=removed, enable=self.operator_enable,
            estop=self.operator_estop, params=P)
        self.snapshot = snap
        sink = self.sink
        if sink is not None:
            try:
                sink(snap)
            except Exception:  # the record must never stop the loop
                self.sink_errors += 1
        return snap

    def _follow_reference(self) -> bool:
        """This tick's ``T_image_robot`` from the live reference marker; False (and the
        reason in :attr:`tracker_problem`) when its pose is not usable."""
        T, why = self.config.reference.T_image_robot()
        if T is None:
            self.tracker_problem = why
            return False
        self.config.T_image_robot = T
        self._R_robot_image[:] = T[:3, :3].T
        return True

    def _gate_robot(self, hold: bool, state: OperatingState) -> None:
        """Stop the robot itself on hold: on the compliance path a zero wrench is not zero
        motion (the robot's own admittance still follows the hand), so pause it; resume
        only what this loop paused, and only once the safety layer is active again (which
        takes an acknowledged, cleared fault and a fresh enable)."""
        if hold and state is OperatingState.ENABLED:
            self.backend.state_command("pause")
            self._paused_by_loop = True
        elif not hold and state is OperatingState.PAUSED and self._paused_by_loop:
            self.backend.state_command("resume")
            self._paused_by_loop = False

    # ------------------------------------------------------------------ calibration
    def begin_calibration_motion(self) -> None:
        """Ask for calibration motion from the next tick (module docstring). Entering is
        checked by the tick like every other tick of the mode: anything wrong aborts it at
        once (then :attr:`calibration_motion_aborted` says why)."""
        self.calibration_motion_aborted = None
        self._calib_request = True

    def end_calibration_motion(self) -> None:
        """Leave calibration motion at the next tick (normal gating: idle pauses the robot)."""
        self._calib_request = False

    def _enter_calibration_motion(self) -> None:
        want, self._calib_request = self._calib_request, None
        if bool(want) == self.calibration_motion:
            return
        self.calibration_motion = bool(want)
        self._resume_pending_until = -math.inf  # a grace belongs to one mode's own resume
        self._event("calibration_motion", not want, bool(want),
                    "calibration motion: the wizard moves the robot (no fixture command)"
                    if want else "calibration motion ended")

    def _calibration_motion_problem(self, decision, state: OperatingState,
                                    usable: bool) -> str:
        """Why calibration motion must stop this tick ('' when nothing is wrong)."""
        if decision.conditions:
            return "safety condition: " + ", ".join(decision.conditions)
        if decision.state != "idle":
            return (f"safety state {decision.state}" + (" (operator enabled: hands on the "
                                                        "drill)" if decision.state == "active"
                                                        else ""))
        if self.operator_enable:
            return "operator enabled: hands on the drill"
        if state in (OperatingState.DISABLED, OperatingState.FAULT):
            return f"robot {state.value}"
        if state is OperatingState.PAUSED and not self._paused_by_loop:
            if self.clock() <= self._resume_pending_until:
                return ""  # our resume is on its way
            if self._resume_pending_until > -math.inf:
                return f"robot still paused {RESUME_GRACE_S:g} s after the console's resume"
            return "robot paused (not by the console)"
        if not usable:
            return "no usable pose/force sample"
        return ""

    def _abort_calibration_motion(self, why: str, state: OperatingState) -> None:
        """Stop the sweep now: leave the mode, pause the robot (cancels its move), say why."""
        self.calibration_motion = False
        self._calib_request = None
        self._resume_pending_until = -math.inf
        self.calibration_motion_aborted = why
        if state is OperatingState.ENABLED:
            self.backend.state_command("pause")
            self._paused_by_loop = True
        self._event("calibration_motion", True, False, f"calibration motion aborted: {why}")

    def request_calibration(self, T_image_robot, p_ee_tip, gravity: GravityHook,
                            info: dict | None = None,
                            reference: ReferenceTracking | None = None) -> None:
        """Queue a calibration swap (installed atomically before the next tick reads the
        robot; a ``calibration_applied`` event records it). ``reference``: follow the
        anatomy's reference marker live from then on (``T_image_robot`` is then its value
        at the request, replaced every tick); None: a fixed ``T_image_robot``."""
        T = np.asarray(T_image_robot, dtype=np.float64).reshape(4, 4).copy()
        p = np.asarray(p_ee_tip, dtype=np.float64).reshape(3).copy()
        if not (np.isfinite(T).all() and np.isfinite(p).all()) or not callable(gravity):
            raise ValueError("request_calibration: finite T_image_robot (4, 4), p_ee_tip (3,) "
                             "and a callable gravity hook")
        with self._calib_lock:
            self._pending_calibration = (T, p, gravity, dict(info or {}), reference)

    def _apply_calibration(self) -> None:
        with self._calib_lock:
            pending, self._pending_calibration = self._pending_calibration, None
        if pending is None:
            return
        T, p, gravity, info, reference = pending
        cfg = self.config
        old = {"T_image_robot": cfg.T_image_robot.tolist(), "p_ee_tip_mm": cfg.p_ee_tip.tolist(),
               "gravity": getattr(cfg.gravity, "__qualname__", str(cfg.gravity)),
               "reference_marker": cfg.reference.marker if cfg.reference else None}
        cfg.T_image_robot = T
        cfg.p_ee_tip = p
        cfg.gravity = gravity
        cfg.reference = reference
        cfg.geometry_known = True
        self._R_robot_image = T[:3, :3].T.copy()
        new = {"T_image_robot": T.tolist(), "p_ee_tip_mm": p.tolist(),
               "gravity": getattr(gravity, "__qualname__", str(gravity)),
               "reference_marker": reference.marker if reference else None, **info}
        self._event("calibration_applied", old, new,
                    "calibration applied: T_image_robot, p_ee_tip and load compensation")

    def _event(self, kind: str, old, new, message: str) -> None:
        self.events.append(SafetyEvent(self.clock(), kind, old, new, message))

    # ------------------------------------------------------------------ operator
    def acknowledge(self) -> None:
        """The operator acknowledges the latched fault (applied at the next tick)."""
        self._ack_requested = True

    def _at_range(self, wrench: np.ndarray) -> bool:
        """Whether a force or moment channel is at the safety layer's saturation level."""
        c = self.safety.config
        return bool(np.any(np.abs(wrench[:3]) >= c.force_saturation_n)
                    or np.any(np.abs(wrench[3:]) >= c.torque_saturation_nmm))

    def _evaluate_safety(self, cp, cf, st, lateness_s: float, missed: int):
        """One safety evaluation with this tick's inputs; records events and faults."""
        ack, self._ack_requested = self._ack_requested, False
        inputs = SafetyInputs(
            enable=self.operator_enable, estop=self.operator_estop,
            # Saturation is judged from the values (a channel at the sensor's range: the
            # safety layer's force_saturated); a driver's saturation flag without such values
            # makes the sample invalid (force_invalid) — never a usable reading.
            force=cf.wrench if cf.t_s > 0 else None, force_age_s=st.t_s - cf.t_s,
            force_valid=cf.valid and (not cf.saturated or self._at_range(cf.wrench))
            and self._compensated_ok,
            pose_valid=cp.ok,
            pose_age_s=st.t_s - cp.t_s, loop_late_s=lateness_s, loop_missed=missed,
            cmd_linear_speed=self._cmd_speed[0], cmd_angular_speed=self._cmd_speed[1],
            cmd_force=float(np.sqrt(self._f_c @ self._f_c)), acknowledge=ack,
            tracker_ok=not self.tracker_problem, tracker_problem=self.tracker_problem)
        decision = self.safety.evaluate(self.clock(), inputs)
        if decision.fault is not None and (self.decision is None
                                           or self.decision.fault is not decision.fault):
            self.faults.append(decision.fault.message)
        self.decision = decision
        events = self.safety.drain_events()
        if events:
            self.events.extend(events)
        return decision

    def _apply_params(self) -> None:
        events = self.params.apply()
        if events:
            self.events.extend(events)
            old, self._param_obj = self._param_obj, self.params.current
            self._arrays = self._param_obj.arrays()
            if self._param_obj.gains != old.gains:
                self._set_gains(self._param_obj.gains)
            if self._param_obj.fixture != old.fixture and self.metrics is not None:
                # Time within τ0/τf is counted against the thresholds in force.
                self.metrics.set_thresholds([f.tau0_mm for f in self._param_obj.fixture],
                                            [f.tauf_mm for f in self._param_obj.fixture])

    def _set_gains(self, gains: AdmittanceGains) -> None:
        """Admittance gains: the console's own law (velocity path) and, where the backend
        runs its own admittance and lets us set it (the simulator), the robot's."""
        self.config.gains = gains
        setter = getattr(self.backend, "set_admittance_gains", None)
        if setter is not None:
            setter(gains)

    def _plan_command(self, usable: bool) -> None:
        """This tick's command before the safety check (which sees its magnitudes).

        Compliance path (the REMS): ``F_C``, which the robot adds to the hand's force.
        Velocity path (robots without their own admittance): the console runs the law,
        ``G (F_H + F_C)`` clamped (``admittance.cartesian_velocity``).
        """
        if not usable:
            self._cmd[:] = 0.0
        elif self.config.command == "compliance":
            self._cmd[:3] = self._f_c
            self._cmd[3:] = 0.0
        else:
            self._w[:3] = self._f_hand + self._f_c
            self._w[3:] = 0.0
            self._cmd[:] = cartesian_velocity(self._w, self.config.gains)
        if self.config.command == "velocity":
            self._cmd_speed = (float(np.linalg.norm(self._cmd[:3])),
                               float(np.linalg.norm(self._cmd[3:])))

    def _command(self, hold: bool, decision) -> None:
        """Send this tick's command, scaled by the safety layer's soft clamps; on hold a
        zero command (never the last one)."""
        if hold:
            self._cmd[:] = 0.0
        elif self.config.command == "compliance":
            self._cmd *= decision.force_scale
        else:
            self._cmd *= decision.velocity_scale
        if self.config.command == "compliance":
            self.backend.servo_cf(self._cmd)
        else:
            self.backend.servo_cv(self._cmd)


def _finite6(w) -> bool:
    """All six wrench components finite (no temporary array: called every tick)."""
    return len(w) == 6 and all(math.isfinite(x) for x in w)


