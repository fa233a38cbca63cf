"""The control loop: one tick reads the robot, computes the fixture, commands, publishes.

Per tick (docs/architecture.md, docs/safety.md):

1. apply queued parameter changes (atomically, recorded as events);
2. advance a simulated backend by one period (a real robot runs by itself);
3. read ``measured_cp``/``measured_cf``/``operating_state``; compensate the drill load
   (the gravity hook, identity until calibration lands);
4. burr centre in the image frame through the calibration transforms
   (``p_image_tip = T_image_robot @ T_robot_ee @ p_ee_tip``);
5. query every anatomy's distance field; the force law (``vf_force_into``) in the robot frame;
6. the tip speed measured from the pose; the safety layer (``safety.py``: enable, e-stop,
   invalid/stale/saturated sensor, pose, distances, overspeed, overruns, command limits;
   faults latched until acknowledged and re-enabled) decides HOLD or GO; command
   ``servo_cf`` (compliance, the REMS path) — zero on HOLD (or, in *calibration motion*,
   no command at all: see below);
7. drilling and trial metrics; publish the tick's record (single writer; a
   :class:`Snapshot` is built from it for whoever reads, never from a half-written state).

Steps 2–7 are one compiled ``nogil`` call (``tick_kernel.py``); Python runs only at the
tick's edges: before it the queued parameters, calibration and calibration-motion requests
and, for a backend other than the in-process simulator, reading the robot (and a gravity
hook or a reference marker the kernel cannot run); after it the robot's commands (other
backends), the events and faults the kernel recorded, and the ``sink``. On the simulator the
loop thread runs many ticks per call, each at its deadline (:meth:`ControlLoop.run`), and
comes back to Python only when something needs it (see ``tick_kernel.run_ticks``), so a
busy Python thread neither delays the wake-up nor takes the GIL from the tick. The
operator's enable and e-stop are flags the kernel reads every tick; acknowledge is one it
takes (an atomic exchange). ``--fast`` trials call :meth:`ControlLoop.tick` or
:meth:`ControlLoop.run_ticks`, which run the same ticks back to back with identical
results.

Calibration motion (the wizard's robot-driven sweeps). Normally a hold pauses the
robot, which also cancels any ``move_jp``: the gravity and hand-eye sweeps could never
move, since the operator keeps hands off and does not press Enable.
:meth:`ControlLoop.begin_calibration_motion` (only the console's calibration manager
calls it, on the operator's Start of a robot-driven step) asks for a mode in which the loop,
from its next tick:

* evaluates the safety layer exactly as always (every condition, every event; the measured
  tip speed is not supervised: the sweeps' wrist turns move the tip faster than a hand
  guides it, at speeds the wizard planned);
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
from numba import njit

from ..anatomy.sdf import SDFSet
from ..control.admittance import AdmittanceGains
from ..control.compiled import monotonic_s, sleep_until
from ..control.params import ParamStore
from ..control.safety import (
    CONDITIONS,
    ST_CONDS,
    ST_EVENTS,
    ST_FAULT_SERIAL,
    ST_STATE,
    STATES,
    CompiledSafety,
    Fault,
    SafetyConfig,
    SafetyDecision,
    SafetyEvent,
    SafetyMonitor,
)
from ..control.timing import TK_LAST, TK_NEXT, TM_PERIOD, TM_T0
from ..control.virtual_fixture import MODES
from ..robots import sim as rsim
from ..robots.base import Backend, Steppable
from . import tick_kernel as tk
from .reference import ReferenceTracking

GravityHook = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (T_robot_ee, w_ee) -> w_ee


#: How long after the loop's own ``resume`` a robot may still report PAUSED (s): a robot
#: over ROS publishes its new operating state some ticks later.
RESUME_GRACE_S = 0.5
#: Time constant of the measured tip speed's low-pass filter (s): a runaway at 40 mm/s
#: crosses the 25 mm/s hard limit within ≈10 ms; a 1 µm pose jitter at 200 Hz reads as
#: ≈0.1 mm/s.
SPEED_FILTER_S = 0.01
#: Time constant of the measured-speed regulation (s): above the soft limit the motion is
#: scaled down to it within ≈3× this (``tick_kernel._speed_scale``).
SPEED_SCALE_S = 0.02
#: Ticks one compiled call of the loop thread runs at most before Python looks in (1 s at
#: 1 kHz: a thread holding the GIL for less delays no tick); anything that needs Python
#: earlier wakes it (``tick_kernel.run_ticks``).
TICKS_PER_CALL = 1000
#: Ticks the record ring holds (8 s at 1 kHz): what a reader (the recorder) may lag behind.
RING_TICKS = 8192


def no_compensation(T_robot_ee: np.ndarray, w_ee: np.ndarray) -> np.ndarray:
    """The default gravity hook: the raw sensor wrench (until calibration lands)."""
    return w_ee


_NAN6 = np.full(6, np.nan)
_NAN6.setflags(write=False)

_STATE_CODE = {s: i for i, s in enumerate(rsim.STATE_CODES)}
_STATE_NAMES = tuple(s.value for s in rsim.STATE_CODES)
_CMD_NAMES = {rsim.CMD_ENABLE: "enable", rsim.CMD_DISABLE: "disable", rsim.CMD_PAUSE: "pause",
              rsim.CMD_RESUME: "resume", rsim.CMD_HOME: "home"}
#: Methods whose override (a subclass, or an attribute set on the instance) makes the loop
#: call the simulator through them instead of fusing its step into the compiled tick.
_SIM_METHODS = ("advance", "measured_cp", "measured_cf", "operating_state", "state_command",
                "servo_cf", "servo_cv")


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
    #: the tip speed measured from the pose, filtered (mm/s, rad/s; NaN: no usable pose).
    speed_mm_s: float = float("nan")
    angular_speed_rad_s: float = float("nan")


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


def _readonly(a):
    """A read-only view of an array (one compiled signature whether the field was built or
    loaded); anything else in the fields' ``kernel_args`` as it is."""
    if not isinstance(a, np.ndarray):
        return a
    v = a.view()
    v.setflags(write=False)
    return v


def _compiled_compensation(hook) -> tuple[int, object]:
    """``(kind, model)`` of a gravity hook the compiled tick runs itself: the identity, a
    simulator's exact load (``SimulatedREMS.load_compensation``), a fitted
    :class:`~console.calibration.gravity.GravityModel`'s ``compensate``; else Python."""
    if hook is no_compensation:
        return tk.COMP_NONE, None
    if getattr(hook, "compiled_load", None) is not None:
        return tk.COMP_LOAD, hook.compiled_load
    model = getattr(hook, "__self__", None)
    if model is not None and getattr(hook, "__func__", None) is getattr(
            type(model), "compensate", None) and hasattr(model, "_P") and \
            hasattr(model, "coefficients"):
        return tk.COMP_MODEL, model
    return tk.COMP_PYTHON, None


class Records:
    """The loop's record ring as other threads read it (the session recorder).

    ``published``: the number of ticks recorded (the last one's tick index);
    :meth:`read` copies the records of ticks ``first..`` (at most ``max_n``), telling which
    were already overwritten. ``consumed``: the last tick a lossless reader took (the loop
    waits before it would overwrite an unread record); None: nobody asks for that.
    """

    def __init__(self, loop: ControlLoop) -> None:
        self._loop = loop
        self.size = loop._k.rec_f.shape[0]
        self.consumed: int | None = None
        self.state_names = _STATE_NAMES
        self.safety_names = STATES
        self.conditions = CONDITIONS

    @property
    def published(self) -> int:
        return int(self._loop._k.shared[tk.SH_PUBLISHED])

    def read(self, first: int, max_n: int) -> tuple[int, np.ndarray, np.ndarray] | None:
        """``(first tick read, float rows, int rows)`` for ticks ``first …`` (at most
        ``max_n``, none beyond ``published``): copies, ``first`` moved up past the records
        the loop overwrote before or while they were copied; None when nothing is new."""
        k = self._loop._k
        R = self.size
        published = self.published
        last = min(published, first + max_n - 1)
        first = max(first, published + 2 - R)  # (the loop may be writing tick published+1)
        if last < first:
            return None
        slots = (np.arange(first, last + 1) - 1) % R
        rf, ri = k.rec_f[slots], k.rec_i[slots]
        whole = max(first, self.published + 2 - R)  # overwritten meanwhile: dropped
        drop = min(whole - first, len(slots))
        return whole, rf[drop:], ri[drop:]

    # What the columns mean, for the reader.
    @property
    def names(self) -> tuple[str, ...]:
        return self._loop.fields.names

    def params(self, version: int):
        return self._loop._param_versions[version]

    def fault_message(self, serial: int) -> str:
        f = self._loop._faults_by_serial.get(int(serial))
        return f.message if f is not None else ""


class ControlLoop:
    """The tick of the console's control loop (no thread here; see :class:`LoopThread`)."""

    def __init__(self, backend: Backend, fields: SDFSet, params: ParamStore,
                 config: LoopConfig | None = None, drill=None, metrics=None,
                 clock: Callable[[], float] = time.monotonic,
                 safety: SafetyMonitor | CompiledSafety | None = None) -> None:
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
        params.notify = self.wake
        self._check_margin(params.current)
        self._k = k = tk.TickArrays(A, RING_TICKS)
        self._cmd = k.cmd
        scfg = safety.config if safety is not None else SafetyConfig(stale_s=cfg.force_stale_s)
        #: The safety state machine the compiled tick runs (``loop.safety.state``,
        #: ``.config``, ``.fault`` as :class:`~console.control.safety.SafetyMonitor`'s).
        self.safety = CompiledSafety(scfg)
        self._saf = (self.safety.c, self.safety.st, self.safety.sf, self.safety.x,
                     self.safety.xi, self.safety.det, self.safety.ev_i, self.safety.ev_f)
        self._sdf = tuple(_readonly(a) for a in fields.kernel_args)
        self._bind_parts()
        k.lf[tk.LF_DT] = self.dt
        k.lf[tk.LF_SPEED_TAU] = SPEED_FILTER_S
        k.lf[tk.LF_SPEED_BETA] = self.dt / SPEED_SCALE_S
        k.lf[tk.LF_FSAT] = scfg.force_saturation_n
        k.lf[tk.LF_MSAT] = scfg.torque_saturation_nmm
        k.lf[tk.LF_GRACE] = RESUME_GRACE_S
        k.li[tk.LI_CLOCK] = clock is time.monotonic
        self._steppable = isinstance(backend, Steppable)  # (a protocol check is slow per tick)
        self._param_versions: list = []
        self._param_obj = params.current
        self._bind_params(params.current)
        self._set_gains(params.current.gains)
        self._bound_gravity = None
        self._comp_kind = tk.COMP_NONE
        self._comp_model = None
        #: Injected faults of the loop itself (:meth:`inject`), for tests and drills.
        self.injected: str | None = None
        self._sync_config()
        self.events: list = []  # ParamEvent and SafetyEvent records, in order
        self._event_ticks: list[int] = []  # the tick of each event (appended after it)
        self.faults: list[str] = []  # every fault message latched during the run
        self._faults_by_serial: dict[int, Fault] = {}
        self._ack_requested = False  # (kept for readers; the kernel takes the flag)
        #: This tick's reference-marker problem ("" when none; read by the status).
        self.tracker_problem = ""
        # Calibration motion (module docstring): requested by another thread, entered at
        # the next tick, aborted by the tick; the queued calibration swap.
        self._calib_request: bool | None = None
        self.calibration_motion_aborted: str | None = None
        self._calib_lock = threading.Lock()
        self._pending_calibration: tuple | None = None
        self._snapshot: Snapshot | None = None
        self._pre_tick: Callable[[int], None] | None = None
        self._sink: Callable[[Snapshot], None] | None = None
        self.sink_errors = 0
        #: The record ring, for readers in other threads (the session recorder).
        self.records = Records(self)
        self._last_slot = 0  # the loop timer's last slot served (for the missed count)
        self._load_kernels()

    def _load_kernels(self) -> None:
        """Load (the first time: compile, then cache) the compiled tick for this loop's
        arrays now, not at the first tick of the loop thread (no tick runs; one entry point
        serves every way the loop ticks)."""
        k = self._k
        tk.run_ticks(self._sim_args(), k.L, self._comp, self._sdf, self._drill, self._met,
                     self._saf, k.ring, self._no_timer, True, 0, self._fused())

    def _sim_args(self) -> tuple:
        """The simulator's arrays for :func:`~console.loop.tick_kernel.run_ticks`: this
        backend's when it is the in-process simulator, else a stand-in's (never touched)."""
        if type(self.backend) is rsim.SimulatedREMS:
            return self.backend.kernel_args
        global _STAND_IN
        if _STAND_IN is None:
            _STAND_IN = rsim.SimulatedREMS()
        return _STAND_IN.kernel_args

    def _check_margin(self, p) -> None:
        """Refuse parameters whose τf + burr radius the distance fields do not cover."""
        for f in p.fixture:
            self.fields.check_covers(f.tauf_mm, p.burr_radius_mm)

    # ------------------------------------------------------------------ binding
    def _bind_parts(self) -> None:
        """The drill's and the metrics' arrays for the kernel (dummies when absent)."""
        k, A = self._k, len(self.fields.names)
        d = self.drill
        if d is not None:
            self._drill = (d._state, d._crit, d._dirty, d._marks, d._geom, d._last, d._counts,
                           d._totals, d._bbox, d._scratch)
            k.li[tk.LI_CHUNK_SHIFT] = d.chunk_shift
        else:
            z3 = np.zeros((1, 1, 1), np.uint8)
            self._drill = (z3, z3, np.zeros((1, 1, 1), np.int64), np.zeros(2, np.int64),
                           np.zeros((8, 4)), np.zeros(5), np.zeros(A + 1, np.int64),
                           np.zeros(A + 1, np.int64), np.zeros(6, np.int64), np.zeros((4, 1)))
        k.li[tk.LI_HAS_DRILL] = d is not None
        m = self.metrics
        if m is not None:
            self._met = m.kernel_args + (m._none,)
            vv = m.voxel_volume_mm3
            k.lf[tk.LF_VOXEL] = vv if vv is not None else math.nan
        else:
            self._met = (np.zeros(A), np.zeros(A), np.zeros(A), np.zeros(A), np.zeros(A),
                         np.zeros(A + 1), np.zeros(1), np.zeros(1, np.int64),
                         np.zeros(0, np.int64))
        k.li[tk.LI_HAS_METRICS] = m is not None

    def _bind_params(self, P) -> None:
        """The parameters in force into the kernel's arrays."""
        k = self._k
        tau0, tauf, lam = P.arrays()
        k.tau0[:] = tau0
        k.tauf[:] = tauf
        k.lam[:] = lam
        k.enabled[:] = P.enabled
        k.li[tk.LI_MODE] = MODES[P.mode]
        k.li[tk.LI_VF_ON] = P.vf_on
        k.li[tk.LI_DRILL_ON] = P.drill_on
        k.lf[tk.LF_BURR] = P.burr_radius_mm
        self._param_versions.append(P)
        k.li[tk.LI_PARAMS_ID] = len(self._param_versions) - 1

    def _bind_gravity(self, hook) -> None:
        """The gravity hook in force: run by the kernel (its kind and arrays) or Python."""
        kind, model = _compiled_compensation(hook)
        load, bias = np.zeros(12), np.zeros(6)
        P, C, scratch = np.zeros(1), np.zeros((1, 6)), np.zeros(2)
        if kind == tk.COMP_LOAD:
            load, bias = (np.asarray(a, np.float64) for a in model)
        elif kind == tk.COMP_MODEL:
            P, C, scratch = model._P, model.coefficients, model._scratch
        self._comp = (np.array([kind]), load, bias, np.zeros(3), _readonly(P), _readonly(C),
                      scratch)
        self._comp_kind = kind
        self._comp_model = model if kind == tk.COMP_MODEL else None
        self._bound_gravity = hook

    def _sync_config(self) -> None:
        """The config in force into the kernel (it may have been changed in place)."""
        cfg, k = self.config, self._k
        if cfg.gravity is not self._bound_gravity:
            self._bind_gravity(cfg.gravity)
        np.copyto(k.T_image_robot, cfg.T_image_robot)
        np.copyto(k.p_ee_tip, cfg.p_ee_tip)
        k.li[tk.LI_GEOMETRY] = bool(cfg.geometry_known)
        k.li[tk.LI_COMMAND] = cfg.command == "velocity"
        inj = {None: 0, "distance_nan": tk.INJECT_DISTANCE_NAN,
               "direction_nan": tk.INJECT_DIRECTION_NAN}[self.injected]
        k.li[tk.LI_INJECT] = inj
        if self.drill is not None:
            k.li[tk.LI_INCREMENTAL] = bool(self.drill.incremental)

    def _fused(self) -> bool:
        """Whether the backend is the in-process simulator as it is (its step then runs
        inside the compiled tick) and nothing of this tick needs Python between its step
        and the command (a Python gravity hook, a followed reference marker)."""
        b = self.backend
        return (type(b) is rsim.SimulatedREMS and not any(m in b.__dict__ for m in _SIM_METHODS)
                and self._comp_kind != tk.COMP_PYTHON and self.config.reference is None)

    # ------------------------------------------------------------------ shared flags
    @property
    def operator_enable(self) -> bool:
        """The operator's enable/deadman (written by other threads; read every tick)."""
        return bool(self._k.shared[tk.SH_ENABLE])

    @operator_enable.setter
    def operator_enable(self, on: bool) -> None:
        self._k.shared[tk.SH_ENABLE] = bool(on)

    @property
    def operator_estop(self) -> bool:
        """The e-stop button (written by other threads; read every tick)."""
        return bool(self._k.shared[tk.SH_ESTOP])

    @operator_estop.setter
    def operator_estop(self, on: bool) -> None:
        self._k.shared[tk.SH_ESTOP] = bool(on)

    def acknowledge(self) -> None:
        """The operator acknowledges the latched fault (applied at the next tick)."""
        self._k.shared[tk.SH_ACK] = 1

    @property
    def pre_tick(self) -> Callable[[int], None] | None:
        """Called with the tick index before each tick (a scripted hand); while set, every
        tick comes back to Python."""
        return self._pre_tick

    @pre_tick.setter
    def pre_tick(self, hook) -> None:
        self._pre_tick = hook
        self.wake()

    @property
    def sink(self) -> Callable[[Snapshot], None] | None:
        """Called with each tick's snapshot once it is published. It must return at once
        (queue, never block); an exception it raises is counted in ``sink_errors`` and never
        reaches the loop. While set, every tick comes back to Python (the session recorder
        reads :attr:`records` instead)."""
        return self._sink

    @sink.setter
    def sink(self, hook) -> None:
        self._sink = hook
        self.wake()

    def wake(self) -> None:
        """Make the loop thread's compiled call come back to Python after its current tick
        (something queued for the tick's edge)."""
        self._k.shared[tk.SH_WAKE] = 1

    @property
    def tick_index(self) -> int:
        """Ticks run so far (the last published record's tick)."""
        return int(self._k.shared[tk.SH_PUBLISHED])

    @property
    def hold(self) -> bool:
        """Whether the last tick held the robot (True before the first)."""
        return bool(self._k.li[tk.LI_HOLD])

    @hold.setter
    def hold(self, on: bool) -> None:
        self._k.li[tk.LI_HOLD] = bool(on)

    @property
    def speed_scale(self) -> float:
        """The factor the measured-speed regulation scales the commanded motion by now (1:
        the tip is within the soft limit; docs/safety.md)."""
        return float(self._k.lf[tk.LF_SPEED_S])

    @property
    def calibration_motion(self) -> bool:
        """Whether the loop is in calibration motion (module docstring)."""
        return bool(self._k.li[tk.LI_CM])

    def inject(self, fault: str | None) -> None:
        """Fault injection in the loop itself, from the next tick: ``"distance_nan"`` (every
        enabled anatomy's distance reads NaN, as a damaged field would give) or
        ``"direction_nan"`` (its direction), None to clear (docs/safety.md)."""
        if fault not in (None, "distance_nan", "direction_nan"):
            raise ValueError(f"unknown loop fault {fault!r}; valid: distance_nan, "
                             "direction_nan")
        self.injected = fault
        self.wake()

    # ------------------------------------------------------------------ reads
    @property
    def snapshot(self) -> Snapshot | None:
        """The latest tick's :class:`Snapshot` (None before the first tick); built from its
        record on the first read, then kept."""
        n = self.tick_index
        snap = self._snapshot
        if n == 0 or (snap is not None and snap.tick == n):
            return snap
        snap = self._build_snapshot(n)
        if snap is not None:
            self._snapshot = snap
        return self._snapshot

    @property
    def decision(self) -> SafetyDecision | None:
        """The safety layer's decision of the latest tick (None before the first)."""
        n = self.tick_index
        if n == 0:
            return None
        k = self._k
        slot = (n - 1) % k.rec_f.shape[0]
        rf, ri = k.rec_f[slot], k.rec_i[slot]
        fault = self._fault_of(ri)
        codes = _codes(int(ri[tk.RI_CONDS]))
        state = STATES[int(ri[tk.RI_SAFETY])]
        return SafetyDecision(t_s=float(rf[tk.RF_T]), hold=state != "active",
                              velocity_scale=float(rf[tk.RF_VS]), force_scale=float(rf[tk.RF_FS]),
                              state=state, fault=fault, conditions=codes, ready=not codes,
                              clamped=bool(ri[tk.RI_CLAMPED]), overruns=int(ri[tk.RI_OVERRUNS]),
                              speed_scale=float(rf[tk.RF_SS]))

    def _fault_of(self, ri) -> Fault | None:
        code = int(ri[tk.RI_FAULT])
        if code < 0:
            return None
        f = self._faults_by_serial.get(int(ri[tk.RI_SERIAL]))
        if f is None:  # latched this tick, its message not converted yet
            f = Fault(CONDITIONS[code], f"{CONDITIONS[code]} (just latched)", math.nan)
        return f

    def _build_snapshot(self, n: int) -> Snapshot | None:
        """The snapshot of tick ``n`` from its record (None if it was overwritten)."""
        k = self._k
        R = k.rec_f.shape[0]
        slot = (n - 1) % R
        rf, ri = k.rec_f[slot].copy(), k.rec_i[slot].copy()
        if int(ri[tk.RI_TICK]) != n or self.tick_index - n >= R - 1:
            return None
        A = len(self.fields.names)
        fault = self._fault_of(ri)
        nearest = int(ri[tk.RI_NEAREST])
        w_raw = rf[tk.RF_W_RAW:tk.RF_W_RAW + 6]
        w_raw.setflags(write=False)
        return Snapshot(
            t_s=float(rf[tk.RF_T]), tick=n, lateness_ms=float(rf[tk.RF_LATE_MS]),
            state=_STATE_NAMES[int(ri[tk.RI_ROBOT])], hold=bool(ri[tk.RI_HOLD]),
            T_robot_ee=rf[tk.RF_T_EE:tk.RF_T_EE + 16].reshape(4, 4),
            p_image_tip=rf[tk.RF_P_IMAGE:tk.RF_P_IMAGE + 3],
            f_hand=rf[tk.RF_F_HAND:tk.RF_F_HAND + 3], f_sdf=rf[tk.RF_F_SDF:tk.RF_F_SDF + 3],
            f_c=rf[tk.RF_F_C:tk.RF_F_C + 3],
            distances_mm=rf[tk.RF_FIXED:tk.RF_FIXED + A],
            directions_image=rf[tk.RF_FIXED + A:tk.RF_FIXED + 4 * A].reshape(A, 3),
            far=ri[tk.RI_FIXED:tk.RI_FIXED + A].astype(np.bool_),
            nearest=self.fields.names[nearest] if nearest >= 0 else None,
            faults=(fault.message,) if fault is not None else (),
            safety=STATES[int(ri[tk.RI_SAFETY])], conditions=_codes(int(ri[tk.RI_CONDS])),
            pose_age_ms=float(rf[tk.RF_POSE_AGE]), force_age_ms=float(rf[tk.RF_FORCE_AGE]),
            w_raw_ee=w_raw, w_comp_ee=rf[tk.RF_W_COMP:tk.RF_W_COMP + 6],
            drill_on=bool(ri[tk.RI_DRILL_ON]),
            removed=ri[tk.RI_FIXED + A:tk.RI_FIXED + 2 * A + 1] if ri[tk.RI_REMOVED] else None,
            enable=bool(ri[tk.RI_ENABLE]), estop=bool(ri[tk.RI_ESTOP]),
            params=self._param_versions[int(ri[tk.RI_PARAMS])],
            speed_mm_s=float(rf[tk.RF_SPEED]), angular_speed_rad_s=float(rf[tk.RF_ANG_SPEED]))

    # ------------------------------------------------------------------ one tick
    def tick(self, lateness_s: float = 0.0, missed: int = 0) -> Snapshot:
        """Run one control tick and return (and publish) its snapshot.

        ``lateness_s``/``missed``: this tick's wake-up lateness and the slots skipped before
        it (from the loop timer), for the safety layer's overrun checks.
        """
        if self.pre_tick is not None:
            self.pre_tick(self.tick_index)
        self._before()
        k = self._k
        k.lf[tk.LF_LATE] = lateness_s
        k.li[tk.LI_MISSED] = missed if isinstance(missed, int | np.integer) else -1
        k.lf[tk.LF_NOW] = self.clock()
        if self._fused():
            sim = self.backend
            with sim._data:
                tk.run_ticks(sim.kernel_args, k.L, self._comp, self._sdf, self._drill,
                             self._met, self._saf, k.ring, self._no_timer, False, 1, True)
                sim.refill_noise()
                sim._data.notify_all()
        else:
            self._generic_tick()
        self._after(int(k.li[tk.LI_LEV]) + int(self.safety.st[ST_EVENTS]))
        snap = self._build_snapshot(self.tick_index)
        self._snapshot = snap
        sink = self.sink
        if sink is not None:
            try:
                sink(snap)
            except Exception:  # the record must never stop the loop
                self.sink_errors += 1
        return snap

    def run_ticks(self, n: int) -> int:
        """Run ``n`` ticks back to back (``--fast``: as fast as they compute, lateness 0),
        in as few compiled calls as the ticks allow; the same ticks as ``n`` calls of
        :meth:`tick`. Returns the tick index after them."""
        end = self.tick_index + int(n)
        while self.tick_index < end:
            if not self._run_in_kernel():
                self.tick()
                continue
            self._before()
            _, why = self._call_fused(False, end - self.tick_index)
            if why == tk.RET_LIMIT:
                time.sleep(0.001)  # a lossless reader is behind: wait for it
        return self.tick_index

    def run(self, timer, n_max: int = TICKS_PER_CALL) -> int:
        """The loop thread's step: up to ``n_max`` ticks, each at its deadline on ``timer``
        (a :class:`~console.control.timing.LoopTimer`), in one compiled call where the
        ticks allow it (:func:`~console.loop.tick_kernel.run_ticks`), else one Python tick
        after the (compiled, where possible) wait. Returns the ticks run."""
        if timer.ticks == 0:
            self._last_slot = 0  # a timer just (re)started: slot 0 was its start
        compiled = getattr(timer, "compiled", False)
        if not (compiled and self._run_in_kernel()):
            slot, late = timer.wait_nogil() if compiled else timer.wait()
            self.tick(late, max(0, slot - self._last_slot - 1))
            self._last_slot = slot
            return 1
        timer.tk[TK_LAST] = self._last_slot
        self._before()
        run, why = self._call_fused(True, n_max, timer)
        self._last_slot = int(timer.tk[TK_LAST])
        if why == tk.RET_WAITER:
            self._let_waiters_in(timer)
        return run

    def _run_in_kernel(self) -> bool:
        """Whether ticks may run back to back in one compiled call: the fused simulator,
        the loop's clock the compiled one, and nothing Python must do every tick."""
        return (self._fused() and self.pre_tick is None and self.sink is None
                and self.clock is time.monotonic)

    def _call_fused(self, timed: bool, n_max: int, timer=None) -> tuple[int, int]:
        k = self._k
        limit = self._ring_limit()
        if limit is not None and self.tick_index >= limit:
            return 0, tk.RET_LIMIT
        k.shared[tk.SH_LIMIT] = limit if limit is not None else np.iinfo(np.int64).max
        if not timed:
            k.lf[tk.LF_LATE] = 0.0
            k.li[tk.LI_MISSED] = 0
        sim = self.backend
        t = (timer.tm, timer.tk, timer.history._late, timer.history._time,
             timer.history.count) if timer is not None else self._no_timer
        with sim._data:
            run, why = tk.run_ticks(sim.kernel_args, k.L, self._comp, self._sdf, self._drill,
                                    self._met, self._saf, k.ring, t, timed, n_max, True)
            sim.refill_noise()
            sim._data.notify_all()
        self._after(int(k.li[tk.LI_LEV]) + int(self.safety.st[ST_EVENTS]))
        return int(run), int(why)

    _no_timer = (np.zeros(3), np.zeros(4, np.int64), np.zeros(1), np.zeros(1),
                 np.zeros(1, np.int64))

    def _ring_limit(self) -> int | None:
        """The last tick the loop may record without overwriting an unread record of a
        lossless reader (None: no such reader)."""
        c = self.records.consumed
        if c is None:
            return None
        return c + self.records.size - 2

    def _let_waiters_in(self, timer) -> None:
        """A thread waits for the simulator's lock: let it take it before the next tick
        (bounded by that tick's deadline)."""
        deadline = float(timer.tm[TM_T0]) + int(timer.tk[TK_NEXT]) * float(timer.tm[TM_PERIOD])
        _wait_for_waiters(self.backend.si, deadline - 2e-4)

    # ------------------------------------------------------------------ the edges
    def _before(self) -> None:
        """Python's part before a tick: parameters, calibration, calibration motion, the
        config in force. The wake-up flag is cleared first: what another thread queues
        from now on is either taken here or wakes the next compiled call again."""
        self._k.shared[tk.SH_WAKE] = 0
        if self.records.consumed is not None:
            limit = self._ring_limit()
            while self.tick_index >= limit:  # a lossless reader is behind: wait for it
                time.sleep(0.001)
                limit = self._ring_limit()
                if self.records.consumed is None:
                    break
        self._apply_params()
        if self._pending_calibration is not None:
            self._apply_calibration()
        if self._calib_request is not None:
            self._enter_calibration_motion()
        self._sync_config()

    def _generic_tick(self) -> None:
        """One tick on a backend read and commanded through Python (the REMS over ROS, a
        simulator whose methods are overridden, a Python gravity hook or a followed
        reference marker): read, the compiled core, command."""
        k = self._k
        if self._steppable:
            self.backend.advance(self.dt)
        cp = self.backend.measured_cp()
        cf = self.backend.measured_cf()
        st = self.backend.operating_state()
        k.rd_T[:] = cp.T
        k.rd[tk.RD_CP_T] = cp.t_s
        k.rd[tk.RD_CP_ST] = cp.sample_t_s
        k.rdi[tk.RDI_CP_VALID] = cp.valid
        k.rd[tk.RD_CF_T] = cf.t_s
        k.rd[tk.RD_CF_W:tk.RD_CF_W + 6] = cf.wrench
        k.rdi[tk.RDI_CF_VALID] = cf.valid
        k.rdi[tk.RDI_CF_SAT] = cf.saturated
        k.rd[tk.RD_ST_T] = st.t_s
        k.rdi[tk.RDI_STATE] = _STATE_CODE[st.state]
        k.rdi[tk.RDI_EPOCH] = getattr(self.backend, "pose_epoch", 0)
        usable = cp.ok and cf.ok
        if usable and self._comp_kind == tk.COMP_PYTHON and not self.calibration_motion:
            w = self.config.gravity(cp.T, cf.wrench)
            ok = len(w) == 6 and all(math.isfinite(v) for v in w)
            k.rd[tk.RD_PRE_W:tk.RD_PRE_W + 6] = w if len(w) == 6 else math.nan
            k.rdi[tk.RDI_PRE_OK] = ok
            usable = ok
        self.tracker_problem = ""
        k.li[tk.LI_TRACKER_OK] = 1
        ref = self.config.reference
        if usable and self.config.geometry_known and ref is not None:
            T, why = ref.T_image_robot()
            if T is None:
                self.tracker_problem = why
                k.li[tk.LI_TRACKER_OK] = 0
            else:
                self.config.T_image_robot = T
                np.copyto(k.T_image_robot, T)
        k.li[tk.LI_CLOCK] = 0  # (this tick's time is the edge's clock reading)
        tk.run_ticks(self._sim_args(), k.L, self._comp, self._sdf, self._drill, self._met,
                     self._saf, k.ring, self._no_timer, False, 1, False)
        k.li[tk.LI_CLOCK] = self.clock is time.monotonic
        for i in range(int(k.act[tk.ACT_N])):
            self.backend.state_command(_CMD_NAMES[int(k.act[tk.ACT_CMD + i])])
        servo = int(k.act[tk.ACT_SERVO])
        if servo == tk.SERVO_CF:
            self.backend.servo_cf(k.cmd)
        elif servo == tk.SERVO_CV:
            self.backend.servo_cv(k.cmd)

    def _after(self, n_events: int) -> None:
        """Python's part after a tick (or a run of ticks that ended with the one needing
        it): the events and faults it recorded, the gravity model's counters."""
        k = self._k
        if self._comp_model is not None:
            m = self._comp_model
            m.out_of_range_count += int(k.li[tk.LI_COMP_OUT])
            k.li[tk.LI_COMP_OUT] = 0
            m.last_in_range = bool(k.li[tk.LI_COMP_LAST_OK])
        if not n_events:
            return
        bad = int(k.li[tk.LI_DIST_BAD])
        distance_problem = ""
        if bad >= 0:
            what = "distance" if k.li[tk.LI_DIST_WHAT] == 1 else "direction"
            value = (f"{k.dist[bad]}" if what == "distance"
                     else str(k.dirs_image[bad].tolist()))
            distance_problem = f"{self.fields.names[bad]}: {what} {value}"
        safety_events = self.safety.convert_events(self.tracker_problem, distance_problem)
        loop_rows = [(int(k.lev_i[i, 2]), i) for i in range(int(k.li[tk.LI_LEV]))]
        k.li[tk.LI_LEV] = 0
        merged: list = []
        rows = iter(sorted(loop_rows))
        nxt = next(rows, None)
        for pos, e in enumerate(safety_events):
            while nxt is not None and nxt[0] <= pos:
                merged.append(self._loop_event(nxt[1]))
                nxt = next(rows, None)
            merged.append(e)
            if e.kind == "fault" and e.new is not None:  # a latch: its Fault object
                fault = self.safety.fault
                self._faults_by_serial[int(self.safety.st[ST_FAULT_SERIAL])] = fault
                self.faults.append(fault.message)
        while nxt is not None:
            merged.append(self._loop_event(nxt[1]))
            nxt = next(rows, None)
        tick = self.tick_index
        self.events.extend(merged)
        self._event_ticks.extend([tick] * len(merged))

    def _loop_event(self, row: int) -> SafetyEvent:
        """A calibration-motion abort row as its event (and the reason for the manager)."""
        k = self._k
        reason = int(k.lev_i[row, 1])
        why = self._abort_reason(reason)
        self.calibration_motion_aborted = why
        self._calib_request = None
        return SafetyEvent(float(k.lev_f[row]), "calibration_motion", True, False,
                           f"calibration motion aborted: {why}")

    def _abort_reason(self, code: int) -> str:
        st = self.safety.st
        if code == tk.CM_CONDITIONS:
            return "safety condition: " + ", ".join(_codes(int(st[ST_CONDS])))
        if code == tk.CM_STATE:
            state = STATES[int(st[ST_STATE])]
            return f"safety state {state}" + (" (operator enabled: hands on the drill)"
                                              if state == "active" else "")
        if code == tk.CM_ENABLED:
            return "operator enabled: hands on the drill"
        if code == tk.CM_ROBOT:
            return f"robot {_STATE_NAMES[int(self._k.rdi[tk.RDI_STATE])]}"
        if code == tk.CM_STILL_PAUSED:
            return f"robot still paused {RESUME_GRACE_S:g} s after the console's resume"
        if code == tk.CM_PAUSED:
            return "robot paused (not by the console)"
        return "no usable pose/force sample"

    # ------------------------------------------------------------------ calibration
    def begin_calibration_motion(self) -> None:
        """Ask for calibration motion from the next tick (module docstring). Entering is
        checked by the tick like every other tick of the mode: anything wrong aborts it at
        once (then :attr:`calibration_motion_aborted` says why)."""
        self.calibration_motion_aborted = None
        self._calib_request = True
        self.wake()

    def end_calibration_motion(self) -> None:
        """Leave calibration motion at the next tick (normal gating: idle pauses the robot)."""
        self._calib_request = False
        self.wake()

    def _enter_calibration_motion(self) -> None:
        want, self._calib_request = self._calib_request, None
        if bool(want) == self.calibration_motion:
            return
        k = self._k
        k.li[tk.LI_CM] = bool(want)
        k.lf[tk.LF_RESUME_UNTIL] = -math.inf  # a grace belongs to one mode's own resume
        self._event("calibration_motion", not want, bool(want),
                    "calibration motion: the wizard moves the robot (no fixture command)"
                    if want else "calibration motion ended")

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
        self.wake()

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
        new = {"T_image_robot": T.tolist(), "p_ee_tip_mm": p.tolist(),
               "gravity": getattr(gravity, "__qualname__", str(gravity)),
               "reference_marker": reference.marker if reference else None, **info}
        self._event("calibration_applied", old, new,
                    "calibration applied: T_image_robot, p_ee_tip and load compensation")

    def _event(self, kind: str, old, new, message: str) -> None:
        self.events.append(SafetyEvent(self.clock(), kind, old, new, message))
        self._event_ticks.append(self.tick_index)

    # ------------------------------------------------------------------ parameters
    def _apply_params(self) -> None:
        events = self.params.apply()
        if events:
            self.events.extend(events)
            self._event_ticks.extend([self.tick_index] * len(events))
            old, self._param_obj = self._param_obj, self.params.current
            self._bind_params(self._param_obj)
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
        k = self._k
        k.G[:] = gains.diagonal()
        k.lf[tk.LF_MAXV] = gains.max_linear_speed
        k.lf[tk.LF_MAXW] = gains.max_angular_speed
        setter = getattr(self.backend, "set_admittance_gains", None)
        if setter is not None:
            setter(gains)


_STAND_IN: rsim.SimulatedREMS | None = None  # (see ControlLoop._sim_args)


def _codes(mask: int) -> tuple[str, ...]:
    return tuple(c for i, c in enumerate(CONDITIONS) if (mask >> i) & 1)


def _wait_for_waiters(si: np.ndarray, until_s: float) -> None:
    """Wait, without the GIL, until no thread waits for the simulator's lock (or until
    ``until_s`` on the monotonic clock)."""
    _wait_for_waiters_kernel(si, until_s)



@njit(cache=True, nogil=True)
def _wait_for_waiters_kernel(si, until_s):
    while rsim.waiters(si) > 0:
        now = monotonic_s()
        if now >= until_s:
            return
        sleep_until(min(now + 2e-5, until_s))
