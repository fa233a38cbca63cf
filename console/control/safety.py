"""The safety layer (docs/safety.md): a state machine evaluated once per control tick.

Pure: no threads, no clock of its own (time is an input), no robot. The loop evaluates it
once per tick with what it measured and what it is about to command, and applies the
returned :class:`SafetyDecision`: on ``hold`` it commands **zero motion**; otherwise it
multiplies its velocity command by ``velocity_scale`` and its force command by
``force_scale`` (soft clamps, ≤ 1, direction kept), and scales the motion it commands by
``speed_scale`` when the *measured* tip speed is above the soft limit. The decision is
computed from this tick's inputs, so every trigger acts in the tick its input arrives
(within 2 ticks of the physical event overall).

Two implementations of one state machine: :class:`SafetyMonitor` (plain Python, the
reference) and :func:`safety_step` (compiled, allocation-free, the one the loop's compiled
tick calls; :class:`CompiledSafety` gives it the monitor's interface). A property test
(``tests/test_tick_kernel.py``) feeds both the same random input sequences and requires the
same decisions and events, messages included; the messages of both come from one formatter
(:func:`condition_messages`).

States
------
``idle``    no motion; waiting for the operator to press enable (a rising edge).
``active``  motion allowed (clamped to the soft limits).
``fault``   latched fault, not yet acknowledged; no motion.
``fault_acked``  acknowledged, waiting for every condition to clear; no motion.

Transitions::

    idle --enable pressed (rising edge) and no condition--> active
    idle --enable pressed while a condition is present--> idle   (event "enable_refused")
    active --enable released--> idle                     (hold at once, no fault)
    active --any condition--> fault                      (latched: code, message, time)
    idle, fault_acked --e-stop--> fault
    fault --acknowledge--> fault_acked
    fault_acked --a new condition--> fault               (acknowledge again)
    fault_acked --every condition cleared--> idle        (then enable must be pressed anew)

So a fault ends only after the operator acknowledges it **and** its condition has cleared
**and** the operator presses enable again; nothing recovers automatically and the last
command is never resumed (the monitor keeps no command: after a hold the loop's *current*
command is what runs, and only after a fresh enable edge). A button held through a hold
does not count: the edge must come while ``idle``. An enable held at start-up does not
count either.

Conditions (checked every tick, in every state; priority order)
---------------------------------------------------------------
``estop``              e-stop engaged.
``force_invalid``      no sample, the driver marked it invalid (CRTK timestamp 0), a NaN/inf
                       component, wrong length, or older than ``stale_s``. Invalid data is
                       **never treated as zero**: it is a condition, whatever its value.
``force_saturated``    a force component ``≥ force_saturation_n`` or a moment component
                       ``≥ torque_saturation_nmm`` (at the rails the sensor no longer
                       measures the hand).
``pose_invalid``       tracker/pose missing or older than ``stale_s`` (the fixture would be
                       computed at a wrong place: "fixture off is unsafe").
``tracker_invalid``    the live reference-marker pose the loop follows (a registration to
                       the anatomy's marker) is missing, invalid or stale (docs/safety.md: the
                       anatomy's place is unknown, so the fixture is too).
``distance_invalid``   a distance or direction of an enabled anatomy came out non-finite:
                       the loop never acts on a distance it does not have.
``overspeed``          the measured (filtered) tip speed, linear or angular, is above its
                       hard limit — on every command path, the robot's own compliance
                       included.
``overrun_stall``      this tick is later than ``overrun_stall_s``: the previous command ran
                       unsupervised for longer than data may be stale.
``overrun_sustained``  ``overrun_consecutive`` overrun ticks in a row (a tick is an overrun
                       when it is later than ``overrun_budget_s`` or slots were missed
                       before it). Isolated overruns are only counted.
``command_invalid``    a commanded magnitude is NaN/inf.
``velocity_hard``      commanded linear or angular speed above its hard limit.
``force_hard``         commanded force above its hard limit.

While ``active`` any condition latches a fault. While ``idle`` only the e-stop latches; the
others keep the monitor "not ready" (listed in ``SafetyDecision.conditions``, shown as
alarms) and refuse enabling — nothing moves, so there is nothing to latch, and a tracker
that has not yet seen its marker at start-up does not demand an acknowledgement. Commands
above the soft limits are scaled down to them (one factor for linear and angular speed, so
the twist keeps its direction); a measured speed above the soft limit gives
``speed_scale`` < 1 (one factor for both: ``soft / measured``), a measured speed that is
unknown (NaN: no usable pose) scales nothing and is no condition (``pose_invalid`` is).

Events
------
Every change — state, latched fault, acknowledgement, refused enable, the set of present
conditions, clamping on/off — appends a :class:`SafetyEvent` ``(t_s, kind, old, new,
message)`` for the session recorder (:meth:`SafetyMonitor.drain_events`). The queue is
bounded (``event_capacity``); events dropped because nobody drained are counted.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from numba import njit

from .bounds import check_bounds

__all__ = [
    "CONDITIONS",
    "FAULT",
    "FAULT_ACKED",
    "IDLE",
    "ACTIVE",
    "STATES",
    "CompiledSafety",
    "Fault",
    "SafetyConfig",
    "SafetyDecision",
    "SafetyEvent",
    "SafetyInputs",
    "SafetyMonitor",
    "condition_messages",
    "safety_step",
]

IDLE = "idle"
ACTIVE = "active"
FAULT = "fault"
FAULT_ACKED = "fault_acked"
#: The states by their code in the compiled step (0 … 3).
STATES = (IDLE, ACTIVE, FAULT, FAULT_ACKED)

#: Condition codes in priority order (the first present one names a latched fault).
CONDITIONS = (
    "estop",
    "force_invalid",
    "force_saturated",
    "pose_invalid",
    "tracker_invalid",
    "distance_invalid",
    "overspeed",
    "overrun_stall",
    "overrun_sustained",
    "command_invalid",
    "velocity_hard",
    "force_hard",
)


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety layer, validated (ValueError naming the field).

    ``stale_s`` = 0.1: a force or pose sample older than this (s) is invalid (docs/safety.md).
    ``force_saturation_n`` = 50.0: the ATI Nano handle sensor's force range (SI-50, ±50 N
    on x/y); ``torque_saturation_nmm`` = 500.0: its moment range (N·mm).
    ``overrun_budget_s`` = 0.5e-3: a tick later than this (half a 1 kHz period, ≈4× the
    measured p99 of 0.12 ms) is an overrun. ``overrun_consecutive`` = 20: that many overruns
    in a row latch (20 ms at 1 kHz, 100 ms at the REMS's 200 Hz: the stale bound); a
    GC pause of a few ms is only counted. ``overrun_stall_s`` = 0.1: one tick this late
    latches at once (the robot ran on its last command for longer than ``stale_s``).
    Soft (clamp) / hard (fault) limits of the commands and of the measured tip speed:
    linear speed 10 / 25 mm/s (the admittance clamp, and 2.5× it: only a bug upstream gets
    there), angular speed 0.35 / 1.0 rad/s (20°/s / 57°/s), force 30 / 60 N (a firm
    surgeon's push / above what the handle sensor can measure: not from a hand).
    ``event_capacity`` = 10000 events kept between drains.

    Hard bounds (:attr:`BOUNDS`): no limit may be set beyond what the REMS can do or a hand
    can need — linear speeds within [0.1, 50] mm/s (the carriages' 50 mm/s), angular within
    [0.01, 2] rad/s, forces within [1, 100] N; a value beyond its bound is refused naming it.
    """

    stale_s: float = 0.1
    force_saturation_n: float = 50.0
    torque_saturation_nmm: float = 500.0
    overrun_budget_s: float = 0.5e-3
    overrun_consecutive: int = 20
    overrun_stall_s: float = 0.1
    linear_speed_soft: float = 10.0
    linear_speed_hard: float = 25.0
    angular_speed_soft: float = 0.35
    angular_speed_hard: float = 1.0
    force_soft_n: float = 30.0
    force_hard_n: float = 60.0
    event_capacity: int = 10_000

    #: ``field: (lowest, highest)`` accepted (inclusive).
    BOUNDS = {
        "linear_speed_soft": (0.1, 50.0),
        "linear_speed_hard": (0.1, 50.0),
        "angular_speed_soft": (0.01, 2.0),
        "angular_speed_hard": (0.01, 2.0),
        "force_soft_n": (1.0, 100.0),
        "force_hard_n": (1.0, 100.0),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"SafetyConfig.{f.name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SafetyConfig.{f.name} must be finite and > 0, got {value!r}")
            if f.type == "int":
                if value != int(value) or value < 1:
                    raise ValueError(f"SafetyConfig.{f.name} must be an integer ≥ 1, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                object.__setattr__(self, f.name, float(value))
        check_bounds(self, "SafetyConfig", self.BOUNDS)
        for soft, hard in (
            ("linear_speed_soft", "linear_speed_hard"),
            ("angular_speed_soft", "angular_speed_hard"),
            ("force_soft_n", "force_hard_n"),
        ):
            if not getattr(self, soft) < getattr(self, hard):
                raise ValueError(
                    f"SafetyConfig.{soft} ({getattr(self, soft)}) must be < {hard} "
                    f"({getattr(self, hard)})"
                )
        if not self.overrun_budget_s < self.overrun_stall_s:
            raise ValueError("SafetyConfig.overrun_budget_s must be < overrun_stall_s")

    def array(self) -> np.ndarray:
        """The limits packed for :func:`safety_step` (float64, ``_C_*`` order)."""
        return np.array([self.stale_s, self.force_saturation_n, self.torque_saturation_nmm,
                         self.overrun_budget_s, float(self.overrun_consecutive),
                         self.overrun_stall_s, self.linear_speed_soft, self.linear_speed_hard,
                         self.angular_speed_soft, self.angular_speed_hard, self.force_soft_n,
                         self.force_hard_n])


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class SafetyInputs:
    """What the loop measured and is about to command, this tick.

    ``enable``: the operator's enable/deadman button is pressed. ``estop``: e-stop engaged.
    ``force``: the force-sensor sample ``[f (N) ×3, m (N·mm) ×3]`` (or just the 3 forces),
    any sequence of floats, ``None`` if there is none; ``force_age_s``: its age on the
    loop's clock (s); ``force_valid``: the driver's own flag (False for a CRTK timestamp 0).
    ``pose_valid``: the tracker (or robot) pose exists; ``pose_age_s``: its age (s).
    ``loop_late_s``: this tick's lateness (s, from the loop timer); ``loop_missed``: slots
    missed just before this tick. ``cmd_linear_speed`` (mm/s), ``cmd_angular_speed``
    (rad/s), ``cmd_force`` (N): magnitudes of the command the loop is about to send.
    ``acknowledge``: the operator acknowledges the latched fault this tick.
    ``tracker_ok``: the reference-marker pose the loop follows is usable (True when it
    follows none); ``tracker_problem``: why not (status, age), for the message.
    ``distance_ok``: every enabled anatomy's distance and direction are finite (True when
    none was computed); ``distance_problem``: which one is not, for the message.
    ``measured_linear_speed`` (mm/s), ``measured_angular_speed`` (rad/s): the filtered tip
    speed from the measured pose (NaN: unknown).

    Not validated (per tick): a value that cannot be trusted (NaN age, negative age, wrong
    length) is a condition, never an exception.
    """

    enable: bool
    estop: bool
    force: object
    force_age_s: float
    pose_valid: bool
    pose_age_s: float
    force_valid: bool = True
    loop_late_s: float = 0.0
    loop_missed: int = 0
    cmd_linear_speed: float = 0.0
    cmd_angular_speed: float = 0.0
    cmd_force: float = 0.0
    acknowledge: bool = False
    tracker_ok: bool = True
    tracker_problem: str = ""
    distance_ok: bool = True
    distance_problem: str = ""
    measured_linear_speed: float = math.nan
    measured_angular_speed: float = math.nan


@dataclass(frozen=True, slots=True)
class Fault:
    """A latched fault: ``code`` (one of :data:`CONDITIONS`), ``message``, ``t_s`` (latch time)."""

    code: str
    message: str
    t_s: float


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """A change for the session record: ``t_s``, ``kind`` (``state``, ``fault``, ``ack``,
    ``enable_refused``, ``conditions``, ``clamp``), ``old`` and ``new`` values, ``message``."""

    t_s: float
    kind: str
    old: object
    new: object
    message: str


@dataclass(frozen=True, slots=True)
class SafetyDecision:
    """What the loop must do this tick.

    ``hold``: command zero motion (then every scale is 0). ``velocity_scale``,
    ``force_scale`` in [0, 1]: multiply the velocity / force command by these (soft clamps).
    ``state``: the state after this tick. ``fault``: the latched :class:`Fault` or ``None``.
    ``conditions``: the codes present this tick (priority order). ``ready``: no condition
    (enable would be accepted). ``clamped``: a soft clamp is active. ``overruns``: overrun
    ticks counted since start. ``speed_scale`` in [0, 1]: ``soft / measured`` for a
    measured tip speed above the soft limit (1 below it, 0 on hold) — the loop regulates the
    scale of the motion it commands with it until the measured speed is the soft limit
    (docs/safety.md; the measured speed is the scaled motion's, so not a plain clamp).
    """

    t_s: float
    hold: bool
    velocity_scale: float
    force_scale: float
    state: str
    fault: Fault | None
    conditions: tuple[str, ...]
    ready: bool
    clamped: bool
    overruns: int
    speed_scale: float = 1.0


# --------------------------------------------------------------------------- messages

# Why a force or pose sample is invalid (the detail codes of the compiled step).
_F_NONE, _F_DRIVER, _F_AGE, _F_STALE, _F_COUNT, _F_NONFINITE = 1, 2, 3, 4, 5, 6
_P_MISSING, _P_AGE, _P_STALE = 1, 2, 3


@dataclass(frozen=True, slots=True)
class _Details:
    """The numbers the condition messages quote (both implementations fill one)."""

    force_reason: int = 0
    force_age_s: float = math.nan
    force_count: int = 0
    f_max: float = 0.0
    m_max: float = 0.0
    pose_reason: int = 0
    pose_age_s: float = math.nan
    late_s: float = 0.0
    streak: int = 0
    cmd_v: float = 0.0
    cmd_w: float = 0.0
    cmd_f: float = 0.0
    meas_v: float = math.nan
    meas_w: float = math.nan


def condition_messages(codes, d: _Details, config: SafetyConfig, tracker_problem: str = "",
                       distance_problem: str = "") -> dict[str, str]:
    """``{code: message}`` for the present ``codes`` from the tick's numbers ``d``."""
    c = config
    out: dict[str, str] = {}
    for code in codes:
        if code == "estop":
            msg = "e-stop engaged"
        elif code == "force_invalid":
            msg = {_F_NONE: "no force sample",
                   _F_DRIVER: "force sample marked invalid by the driver",
                   _F_AGE: f"force sample age unusable ({d.force_age_s!r})",
                   _F_STALE: f"force sample stale ({d.force_age_s * 1e3:.1f} ms)",
                   _F_COUNT: f"force sample has {d.force_count} values, not 3 or 6",
                   _F_NONFINITE: "force sample is not finite (NaN/inf)"}[d.force_reason]
        elif code == "force_saturated":
            msg = f"force sensor saturated (|f| {d.f_max:.1f} N, |m| {d.m_max:.0f} N·mm)"
        elif code == "pose_invalid":
            msg = {_P_MISSING: "pose missing",
                   _P_AGE: f"pose age unusable ({d.pose_age_s!r})",
                   _P_STALE: f"pose stale ({d.pose_age_s * 1e3:.1f} ms)"}[d.pose_reason]
        elif code == "tracker_invalid":
            msg = f"reference marker pose {tracker_problem or 'unusable'}"
        elif code == "distance_invalid":
            msg = f"distance or direction not finite ({distance_problem or 'unknown anatomy'})"
        elif code == "overspeed":
            msg = (f"measured tip speed {d.meas_v:.3g} mm/s, {d.meas_w:.3g} rad/s above the "
                   f"hard limit ({c.linear_speed_hard} mm/s, {c.angular_speed_hard} rad/s)")
        elif code == "overrun_stall":
            msg = f"loop tick late by {d.late_s!r} s"
        elif code == "overrun_sustained":
            msg = f"{d.streak} late ticks in a row"
        elif code == "command_invalid":
            msg = f"command not finite (v={d.cmd_v!r}, ω={d.cmd_w!r}, f={d.cmd_f!r})"
        elif code == "velocity_hard":
            msg = (f"commanded speed {abs(d.cmd_v):.3g} mm/s, {abs(d.cmd_w):.3g} rad/s above "
                   f"the hard limit ({c.linear_speed_hard} mm/s, {c.angular_speed_hard} rad/s)")
        else:  # force_hard
            msg = f"commanded force {abs(d.cmd_f):.3g} N above the hard limit {c.force_hard_n} N"
        out[code] = msg
    return out


def _fault_message(codes, messages: dict[str, str]) -> str:
    return "; ".join(f"{c}: {messages[c]}" for c in codes)


# --------------------------------------------------------------------------- monitor


def _as_float(x) -> float:
    """``x`` as a float; NaN when it is not a real number (a bool counts as one)."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _finite_nonneg(x) -> bool:
    """A usable age or magnitude: a real number, finite, ≥ 0."""
    x = _as_float(x)
    return math.isfinite(x) and x >= 0.0


class SafetyMonitor:
    """The safety state machine of docs/safety.md (see the module docstring).

    ``config``: :class:`SafetyConfig` (default: the documented defaults). Starts ``idle``.
    Single-threaded: the loop owns it; others read its decisions and drained events.
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        if config is None:
            config = SafetyConfig()
        if not isinstance(config, SafetyConfig):
            raise ValueError(f"config must be SafetyConfig, got {config!r}")
        self.config = config
        self._state = IDLE
        self._fault: Fault | None = None
        self._acked_codes: frozenset[str] = frozenset()
        # An enable held when the monitor starts is not an edge: it must be released first.
        self._prev_enable = True
        self._streak = 0
        self._overruns = 0
        self._conditions: tuple[str, ...] = ()
        self._clamped = False
        self._events: deque[SafetyEvent] = deque(maxlen=config.event_capacity)
        self._dropped = 0

    @property
    def state(self) -> str:
        """Current state: ``idle``, ``active``, ``fault`` or ``fault_acked``."""
        return self._state

    @property
    def fault(self) -> Fault | None:
        """The latched fault, or ``None``."""
        return self._fault

    @property
    def overruns(self) -> int:
        """Overrun ticks counted since start."""
        return self._overruns

    @property
    def dropped_events(self) -> int:
        """Events lost because the queue was full (nobody drained)."""
        return self._dropped

    def drain_events(self) -> list[SafetyEvent]:
        """All events since the last drain, oldest first; the queue is emptied."""
        out = list(self._events)
        self._events.clear()
        return out

    # ------------------------------------------------------------------ internals

    def _emit(self, t_s, kind, old, new, message) -> None:
        if len(self._events) == self._events.maxlen:
            self._dropped += 1
        self._events.append(SafetyEvent(t_s, kind, old, new, message))

    def _set_state(self, t_s, new, message) -> None:
        if new != self._state:
            self._emit(t_s, "state", self._state, new, message)
            self._state = new

    def _latch(self, t_s, codes, conds: dict[str, str]) -> None:
        message = _fault_message(codes, conds)
        old = self._fault.code if self._fault else None
        self._fault = Fault(codes[0], message, t_s)
        self._acked_codes = frozenset()
        self._emit(t_s, "fault", old, codes[0], message)
        self._set_state(t_s, FAULT, f"fault latched: {message}")

    def _check(self, x: SafetyInputs) -> tuple[tuple[str, ...], dict[str, str]]:
        """Present conditions (priority order) and their messages; updates the overrun
        counters."""
        c = self.config
        present: set[str] = set()
        kw: dict = {}
        if x.estop:
            present.add("estop")

        force_age = _as_float(x.force_age_s)
        if x.force is None:
            kw["force_reason"] = _F_NONE
        elif not x.force_valid:
            kw["force_reason"] = _F_DRIVER
        elif not _finite_nonneg(force_age):
            kw["force_reason"] = _F_AGE
        elif force_age > c.stale_s:
            kw["force_reason"] = _F_STALE
        else:
            try:
                values = [float(v) for v in x.force]
            except (TypeError, ValueError):
                values = []
            if len(values) not in (3, 6):
                kw.update(force_reason=_F_COUNT, force_count=len(values))
            elif not all(math.isfinite(v) for v in values):
                kw["force_reason"] = _F_NONFINITE
            else:
                f_max = max(abs(v) for v in values[:3])
                m_max = max((abs(v) for v in values[3:]), default=0.0)
                if f_max >= c.force_saturation_n or m_max >= c.torque_saturation_nmm:
                    present.add("force_saturated")
                    kw.update(f_max=f_max, m_max=m_max)
        kw["force_age_s"] = force_age
        if kw.get("force_reason"):
            present.add("force_invalid")

        pose_age = _as_float(x.pose_age_s)
        kw["pose_age_s"] = pose_age
        if not x.pose_valid:
            kw["pose_reason"] = _P_MISSING
        elif not _finite_nonneg(pose_age):
            kw["pose_reason"] = _P_AGE
        elif pose_age > c.stale_s:
            kw["pose_reason"] = _P_STALE
        if kw.get("pose_reason"):
            present.add("pose_invalid")

        if not x.tracker_ok:
            present.add("tracker_invalid")
        if not x.distance_ok:
            present.add("distance_invalid")

        mv = _as_float(x.measured_linear_speed)
        mw = _as_float(x.measured_angular_speed)
        kw.update(meas_v=mv, meas_w=mw)
        if abs(mv) > c.linear_speed_hard or abs(mw) > c.angular_speed_hard:
            present.add("overspeed")

        late = _as_float(x.loop_late_s)
        late_ok = _finite_nonneg(late)
        missed = x.loop_missed if isinstance(x.loop_missed, numbers.Integral) else 1
        overrun = not late_ok or late > c.overrun_budget_s or missed > 0
        if overrun:
            self._overruns += 1
            self._streak += 1
        else:
            self._streak = 0
        kw.update(late_s=late, streak=self._streak)
        if not late_ok or late > c.overrun_stall_s:
            present.add("overrun_stall")
        if self._streak >= c.overrun_consecutive:
            present.add("overrun_sustained")

        v, w, f = (_as_float(q) if _is_real(q) else math.nan
                   for q in (x.cmd_linear_speed, x.cmd_angular_speed, x.cmd_force))
        kw.update(cmd_v=v, cmd_w=w, cmd_f=f)
        if not all(math.isfinite(q) for q in (v, w, f)):
            present.add("command_invalid")
        else:
            if abs(v) > c.linear_speed_hard or abs(w) > c.angular_speed_hard:
                present.add("velocity_hard")
            if abs(f) > c.force_hard_n:
                present.add("force_hard")
        codes = tuple(code for code in CONDITIONS if code in present)
        return codes, condition_messages(codes, _Details(**kw), c, x.tracker_problem,
                                         x.distance_problem)

    def _scales(self, x: SafetyInputs) -> tuple[float, float, float]:
        """Soft-clamp factors (velocity, force, measured speed); the commands are finite."""
        c = self.config
        v = abs(float(x.cmd_linear_speed))
        w = abs(float(x.cmd_angular_speed))
        f = abs(float(x.cmd_force))
        # One factor for linear and angular speed: the twist keeps its direction.
        vs = 1.0
        if v > c.linear_speed_soft:
            vs = c.linear_speed_soft / v
        if w > c.angular_speed_soft:
            vs = min(vs, c.angular_speed_soft / w)
        fs = c.force_soft_n / f if f > c.force_soft_n else 1.0
        # Measured speed (NaN, unknown: compares false, scales nothing).
        mv = abs(_as_float(x.measured_linear_speed))
        mw = abs(_as_float(x.measured_angular_speed))
        ss = 1.0
        if mv > c.linear_speed_soft:
            ss = c.linear_speed_soft / mv
        if mw > c.angular_speed_soft:
            ss = min(ss, c.angular_speed_soft / mw)
        return vs, fs, ss

    # ------------------------------------------------------------------ the tick

    def evaluate(self, t_s: float, inputs: SafetyInputs) -> SafetyDecision:
        """Evaluate one tick at time ``t_s`` (s, the loop's clock) → :class:`SafetyDecision`.

        The decision reflects this tick's ``inputs`` (same-tick reaction).
        """
        x = inputs
        codes, conds = self._check(x)
        if codes != self._conditions:
            self._emit(t_s, "conditions", self._conditions, codes,
                       "; ".join(conds[c] for c in codes) or "all clear")
            self._conditions = codes
        enable = bool(x.enable)
        edge = enable and not self._prev_enable
        self._prev_enable = enable

        if x.acknowledge and self._state == FAULT:
            self._acked_codes = frozenset(codes)
            self._emit(t_s, "ack", self._fault.code, codes, "fault acknowledged by the operator")
            self._set_state(t_s, FAULT_ACKED, "acknowledged; waiting for the conditions to clear")

        if self._state == ACTIVE:
            if codes:
                self._latch(t_s, codes, conds)
            elif not enable:
                self._set_state(t_s, IDLE, "enable released: hold")
        elif self._state == IDLE:
            if "estop" in conds:
                self._latch(t_s, codes, conds)
            elif edge:
                if codes:
                    self._emit(t_s, "enable_refused", IDLE, codes,
                               "enable refused: " + "; ".join(conds[c] for c in codes))
                else:
                    self._set_state(t_s, ACTIVE, "enabled by the operator")
        elif self._state == FAULT_ACKED:
            if set(codes) - self._acked_codes:
                self._latch(t_s, codes, conds)  # something new went wrong: acknowledge again
            elif not codes:
                old = self._fault.code if self._fault else None
                self._fault = None
                self._emit(t_s, "fault", old, None, "fault cleared (acknowledged, conditions gone)")
                self._set_state(t_s, IDLE, "fault cleared: press enable to resume")

        if self._state == ACTIVE:
            vs, fs, ss = self._scales(x)
            hold = False
        else:
            vs = fs = ss = 0.0
            hold = True
        clamped = (not hold) and (vs < 1.0 or fs < 1.0 or ss < 1.0)
        if clamped != self._clamped:
            self._emit(t_s, "clamp", self._clamped, clamped,
                       "command clamped to the soft limits" if clamped else "clamp released")
            self._clamped = clamped
        return SafetyDecision(
            t_s=t_s,
            hold=hold,
            velocity_scale=vs,
            force_scale=fs,
            state=self._state,
            fault=self._fault,
            conditions=codes,
            ready=not codes,
            clamped=clamped,
            overruns=self._overruns,
            speed_scale=ss,
        )


def _is_real(x) -> bool:
    """A real number (numpy scalars included), not a bool."""
    return not isinstance(x, bool) and isinstance(x, numbers.Real)


# --------------------------------------------------------------------------- compiled step
#
# The same state machine as SafetyMonitor, for the compiled tick (console/loop/tick_kernel.py):
# state in int64/float64 arrays, conditions as a bit mask (bit i = CONDITIONS[i]), events
# appended to a preallocated ring whose rows carry the tick's numbers for their messages
# (formatted in Python by CompiledSafety.convert_events). Allocation-free.

# Config (SafetyConfig.array).
_C_STALE, _C_FSAT, _C_MSAT, _C_BUDGET, _C_CONSEC, _C_STALL = 0, 1, 2, 3, 4, 5
_C_VSOFT, _C_VHARD, _C_WSOFT, _C_WHARD, _C_FSOFT, _C_FHARD = 6, 7, 8, 9, 10, 11
#: The soft speed limits' slots in :meth:`SafetyConfig.array` (linear, angular).
C_VSOFT, C_WSOFT = _C_VSOFT, _C_WSOFT

#: Inputs, float64 (SX_*): force values (6), ages, lateness, commanded and measured speeds.
SX_FORCE, SX_FORCE_AGE, SX_POSE_AGE, SX_LATE = 0, 6, 7, 8
SX_CMD_V, SX_CMD_W, SX_CMD_F, SX_MEAS_V, SX_MEAS_W, SX_SIZE = 9, 10, 11, 12, 13, 14
#: Inputs, int64 (SI_*): flags, the force sample's value count, missed slots (−1: not an
#: integer), acknowledge.
SI_ENABLE, SI_ESTOP, SI_FORCE_PRESENT, SI_FORCE_VALID, SI_FORCE_COUNT = 0, 1, 2, 3, 4
SI_POSE_VALID, SI_TRACKER_OK, SI_DISTANCE_OK, SI_MISSED, SI_ACK, SI_SIZE = 5, 6, 7, 8, 9, 10

#: State, int64 (ST_*).
ST_STATE, ST_PREV_ENABLE, ST_STREAK, ST_OVERRUNS, ST_CONDS, ST_CLAMPED = 0, 1, 2, 3, 4, 5
ST_FAULT, ST_ACKED, ST_FAULT_SERIAL, ST_EVENTS, ST_DROPPED, ST_SIZE = 6, 7, 8, 9, 10, 11
#: State, float64: the latch time of the fault, and the decision's scales.
SF_FAULT_T, SF_VS, SF_FS, SF_SS, SF_SIZE = 0, 1, 2, 3, 4

#: Event rows, int64: kind, old, new, message code (a latch: the tick's conditions mask);
#: float64: t, then the tick's numbers.
EV_KIND, EV_OLD, EV_NEW, EV_MSG, EV_ISIZE = 0, 1, 2, 3, 4
EVK_STATE, EVK_CONDITIONS, EVK_FAULT, EVK_ACK, EVK_REFUSED, EVK_CLAMP = 0, 1, 2, 3, 4, 5
# Details (per event row, float64, after t): the _Details fields in order.
_D_FREASON, _D_FAGE, _D_FCOUNT, _D_FMAX, _D_MMAX, _D_PREASON, _D_PAGE = 1, 2, 3, 4, 5, 6, 7
_D_LATE, _D_STREAK, _D_V, _D_W, _D_F, _D_MV, _D_MW, EV_FSIZE = 8, 9, 10, 11, 12, 13, 14, 15
# State-change messages (EV_MSG of EVK_STATE rows).
_M_ENABLED, _M_RELEASED, _M_LATCHED, _M_ACKED, _M_CLEARED = 0, 1, 2, 3, 4
_STATE_MESSAGES = {_M_ENABLED: "enabled by the operator", _M_RELEASED: "enable released: hold",
                   _M_ACKED: "acknowledged; waiting for the conditions to clear",
                   _M_CLEARED: "fault cleared: press enable to resume"}

_B_ESTOP, _B_FORCE, _B_FSAT, _B_POSE, _B_TRACKER, _B_DIST, _B_OVERSPEED = 0, 1, 2, 3, 4, 5, 6
_B_STALL, _B_SUSTAINED, _B_CMD, _B_VHARD, _B_FHARD = 7, 8, 9, 10, 11
_S_IDLE, _S_ACTIVE, _S_FAULT, _S_ACKED = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _emit(ev_i, ev_f, st, t_s, kind, old, new, msg, det):
    n = st[ST_EVENTS]
    if n >= ev_i.shape[0]:
        st[ST_DROPPED] += 1
        return
    ev_i[n, EV_KIND] = kind
    ev_i[n, EV_OLD] = old
    ev_i[n, EV_NEW] = new
    ev_i[n, EV_MSG] = msg
    ev_f[n, 0] = t_s
    for k in range(1, EV_FSIZE):
        ev_f[n, k] = det[k]
    st[ST_EVENTS] = n + 1


@njit(cache=True, nogil=True)
def _set_state(ev_i, ev_f, st, t_s, new, msg, det):
    if new != st[ST_STATE]:
        _emit(ev_i, ev_f, st, t_s, EVK_STATE, st[ST_STATE], new, msg, det)
        st[ST_STATE] = new


@njit(cache=True, nogil=True)
def _latch(ev_i, ev_f, st, sf, t_s, mask, det):
    code = 0
    while not (mask >> code) & 1:
        code += 1
    old = st[ST_FAULT]
    st[ST_FAULT] = code
    st[ST_FAULT_SERIAL] += 1
    sf[SF_FAULT_T] = t_s
    st[ST_ACKED] = 0
    _emit(ev_i, ev_f, st, t_s, EVK_FAULT, old, code, mask, det)  # (msg: the tick's mask)
    _set_state(ev_i, ev_f, st, t_s, _S_FAULT, _M_LATCHED, det)


@njit(cache=True, nogil=True)
def _usable(x):
    return math.isfinite(x) and x >= 0.0


@njit(cache=True, nogil=True)
def _conditions(c, st, x, xi, det):
    """The present conditions' mask; the tick's numbers into ``det``; overrun counters."""
    for k in range(EV_FSIZE):
        det[k] = 0.0
    mask = 0
    if xi[SI_ESTOP]:
        mask |= 1 << _B_ESTOP
    age = x[SX_FORCE_AGE]
    det[_D_FAGE] = age
    reason = 0
    if not xi[SI_FORCE_PRESENT]:
        reason = _F_NONE
    elif not xi[SI_FORCE_VALID]:
        reason = _F_DRIVER
    elif not _usable(age):
        reason = _F_AGE
    elif age > c[_C_STALE]:
        reason = _F_STALE
    else:
        n = xi[SI_FORCE_COUNT]
        if n != 3 and n != 6:
            reason = _F_COUNT
            det[_D_FCOUNT] = n
        else:
            finite = True
            for k in range(n):
                if not math.isfinite(x[SX_FORCE + k]):
                    finite = False
            if not finite:
                reason = _F_NONFINITE
            else:
                f_max = 0.0
                for k in range(3):
                    f_max = max(f_max, abs(x[SX_FORCE + k]))
                m_max = 0.0
                for k in range(3, n):
                    m_max = max(m_max, abs(x[SX_FORCE + k]))
                if f_max >= c[_C_FSAT] or m_max >= c[_C_MSAT]:
                    mask |= 1 << _B_FSAT
                    det[_D_FMAX] = f_max
                    det[_D_MMAX] = m_max
    det[_D_FREASON] = reason
    if reason:
        mask |= 1 << _B_FORCE

    age = x[SX_POSE_AGE]
    det[_D_PAGE] = age
    reason = 0
    if not xi[SI_POSE_VALID]:
        reason = _P_MISSING
    elif not _usable(age):
        reason = _P_AGE
    elif age > c[_C_STALE]:
        reason = _P_STALE
    det[_D_PREASON] = reason
    if reason:
        mask |= 1 << _B_POSE

    if not xi[SI_TRACKER_OK]:
        mask |= 1 << _B_TRACKER
    if not xi[SI_DISTANCE_OK]:
        mask |= 1 << _B_DIST

    mv = x[SX_MEAS_V]
    mw = x[SX_MEAS_W]
    det[_D_MV] = mv
    det[_D_MW] = mw
    if abs(mv) > c[_C_VHARD] or abs(mw) > c[_C_WHARD]:
        mask |= 1 << _B_OVERSPEED

    late = x[SX_LATE]
    late_ok = _usable(late)
    missed = xi[SI_MISSED]
    if not late_ok or late > c[_C_BUDGET] or missed != 0:
        st[ST_OVERRUNS] += 1
        st[ST_STREAK] += 1
    else:
        st[ST_STREAK] = 0
    det[_D_LATE] = late
    det[_D_STREAK] = st[ST_STREAK]
    if not late_ok or late > c[_C_STALL]:
        mask |= 1 << _B_STALL
    if st[ST_STREAK] >= c[_C_CONSEC]:
        mask |= 1 << _B_SUSTAINED

    v = x[SX_CMD_V]
    w = x[SX_CMD_W]
    f = x[SX_CMD_F]
    det[_D_V] = v
    det[_D_W] = w
    det[_D_F] = f
    if not (math.isfinite(v) and math.isfinite(w) and math.isfinite(f)):
        mask |= 1 << _B_CMD
    else:
        if abs(v) > c[_C_VHARD] or abs(w) > c[_C_WHARD]:
            mask |= 1 << _B_VHARD
        if abs(f) > c[_C_FHARD]:
            mask |= 1 << _B_FHARD
    return mask


@njit(cache=True, nogil=True)
def safety_step(c, st, sf, x, xi, det, ev_i, ev_f, t_s):
    """One evaluation of the safety state machine (:meth:`SafetyMonitor.evaluate`).

    ``c``: :meth:`SafetyConfig.array`; ``st`` (ST_SIZE,) int64 and ``sf`` (SF_SIZE,)
    float64: the state (zeros, ``st[ST_PREV_ENABLE] = 1``, ``st[ST_FAULT] = −1`` at start);
    ``x`` (SX_SIZE,) float64 and ``xi`` (SI_SIZE,) int64: this tick's inputs; ``det``
    (EV_FSIZE,) scratch; ``ev_i`` (cap, EV_ISIZE), ``ev_f`` (cap, EV_FSIZE): the event ring,
    appended at ``st[ST_EVENTS]`` (the caller empties it); ``t_s`` the tick's time (s).
    Returns ``hold``; the scales are in ``sf``, state, fault and conditions in ``st``.
    """
    mask = _conditions(c, st, x, xi, det)
    det[0] = t_s
    if mask != st[ST_CONDS]:
        _emit(ev_i, ev_f, st, t_s, EVK_CONDITIONS, st[ST_CONDS], mask, 0, det)
        st[ST_CONDS] = mask
    enable = xi[SI_ENABLE] != 0
    edge = enable and st[ST_PREV_ENABLE] == 0
    st[ST_PREV_ENABLE] = 1 if enable else 0

    state = st[ST_STATE]
    if xi[SI_ACK] and state == _S_FAULT:
        st[ST_ACKED] = mask
        _emit(ev_i, ev_f, st, t_s, EVK_ACK, st[ST_FAULT], mask, 0, det)
        _set_state(ev_i, ev_f, st, t_s, _S_ACKED, _M_ACKED, det)

    state = st[ST_STATE]
    if state == _S_ACTIVE:
        if mask:
            _latch(ev_i, ev_f, st, sf, t_s, mask, det)
        elif not enable:
            _set_state(ev_i, ev_f, st, t_s, _S_IDLE, _M_RELEASED, det)
    elif state == _S_IDLE:
        if mask & (1 << _B_ESTOP):
            _latch(ev_i, ev_f, st, sf, t_s, mask, det)
        elif edge:
            if mask:
                _emit(ev_i, ev_f, st, t_s, EVK_REFUSED, _S_IDLE, mask, 0, det)
            else:
                _set_state(ev_i, ev_f, st, t_s, _S_ACTIVE, _M_ENABLED, det)
    elif state == _S_ACKED:
        if mask & ~st[ST_ACKED]:
            _latch(ev_i, ev_f, st, sf, t_s, mask, det)
        elif mask == 0:
            old = st[ST_FAULT]
            st[ST_FAULT] = -1
            _emit(ev_i, ev_f, st, t_s, EVK_FAULT, old, -1, 0, det)
            _set_state(ev_i, ev_f, st, t_s, _S_IDLE, _M_CLEARED, det)

    if st[ST_STATE] == _S_ACTIVE:
        v = abs(x[SX_CMD_V])
        w = abs(x[SX_CMD_W])
        f = abs(x[SX_CMD_F])
        vs = 1.0
        if v > c[_C_VSOFT]:
            vs = c[_C_VSOFT] / v
        if w > c[_C_WSOFT]:
            vs = min(vs, c[_C_WSOFT] / w)
        fs = c[_C_FSOFT] / f if f > c[_C_FSOFT] else 1.0
        mv = abs(x[SX_MEAS_V])
        mw = abs(x[SX_MEAS_W])
        ss = 1.0
        if mv > c[_C_VSOFT]:
            ss = c[_C_VSOFT] / mv
        if mw > c[_C_WSOFT]:
            ss = min(ss, c[_C_WSOFT] / mw)
        hold = False
    else:
        vs = 0.0
        fs = 0.0
        ss = 0.0
        hold = True
    sf[SF_VS] = vs
    sf[SF_FS] = fs
    sf[SF_SS] = ss
    clamped = 1 if (not hold) and (vs < 1.0 or fs < 1.0 or ss < 1.0) else 0
    if clamped != st[ST_CLAMPED]:
        _emit(ev_i, ev_f, st, t_s, EVK_CLAMP, st[ST_CLAMPED], clamped, 0, det)
        st[ST_CLAMPED] = clamped
    return hold


def _codes(mask: int) -> tuple[str, ...]:
    return tuple(c for i, c in enumerate(CONDITIONS) if (mask >> i) & 1)


class CompiledSafety:
    """:func:`safety_step` with its state, behind :class:`SafetyMonitor`'s interface.

    The loop's compiled tick calls :func:`safety_step` on :attr:`st`, :attr:`sf` and the
    event ring itself and hands the rows to :meth:`convert_events`; :meth:`evaluate` runs
    one step from a :class:`SafetyInputs` (tests compare it with :class:`SafetyMonitor`).
    ``config``: :class:`SafetyConfig`. ``event_rows``: the ring's size (rows a step may
    append before the caller empties it; a step appends at most 8).
    """

    def __init__(self, config: SafetyConfig | None = None, event_rows: int = 64) -> None:
        config = SafetyConfig() if config is None else config
        if not isinstance(config, SafetyConfig):
            raise ValueError(f"config must be SafetyConfig, got {config!r}")
        self.config = config
        self.c = config.array()
        self.st = np.zeros(ST_SIZE, np.int64)
        self.st[ST_PREV_ENABLE] = 1  # an enable held at start is not an edge
        self.st[ST_FAULT] = -1
        self.sf = np.zeros(SF_SIZE)
        self.x = np.zeros(SX_SIZE)
        self.xi = np.zeros(SI_SIZE, np.int64)
        self.det = np.zeros(EV_FSIZE)
        self.ev_i = np.zeros((event_rows, EV_ISIZE), np.int64)
        self.ev_f = np.zeros((event_rows, EV_FSIZE))
        self._events: deque[SafetyEvent] = deque(maxlen=config.event_capacity)
        self._dropped = 0
        self._fault: Fault | None = None
        self._fault_serial = 0
        self._messages: dict[str, str] = {}

    # ------------------------------------------------------------------ reads
    @property
    def state(self) -> str:
        return STATES[int(self.st[ST_STATE])]

    @property
    def fault(self) -> Fault | None:
        return self._fault if int(self.st[ST_FAULT]) >= 0 else None

    @property
    def overruns(self) -> int:
        return int(self.st[ST_OVERRUNS])

    @property
    def conditions(self) -> tuple[str, ...]:
        return _codes(int(self.st[ST_CONDS]))

    @property
    def dropped_events(self) -> int:
        return self._dropped + int(self.st[ST_DROPPED])

    def drain_events(self) -> list[SafetyEvent]:
        out = list(self._events)
        self._events.clear()
        return out

    def decision(self, t_s: float) -> SafetyDecision:
        """The decision of the last step (evaluated at ``t_s``)."""
        st, sf = self.st, self.sf
        codes = _codes(int(st[ST_CONDS]))
        state = STATES[int(st[ST_STATE])]
        return SafetyDecision(t_s=t_s, hold=state != ACTIVE, velocity_scale=float(sf[SF_VS]),
                              force_scale=float(sf[SF_FS]), state=state, fault=self.fault,
                              conditions=codes, ready=not codes,
                              clamped=bool(st[ST_CLAMPED]), overruns=int(st[ST_OVERRUNS]),
                              speed_scale=float(sf[SF_SS]))

    # ------------------------------------------------------------------ events
    def convert_events(self, tracker_problem: str = "", distance_problem: str = ""
                       ) -> list[SafetyEvent]:
        """The rows the last steps appended, as :class:`SafetyEvent` (oldest first, with
        :class:`SafetyMonitor`'s kinds, values and messages); empties the ring. A latch
        also sets :attr:`fault`. ``tracker_problem``/``distance_problem``: the texts of
        this tick's tracker and distance conditions."""
        n = int(self.st[ST_EVENTS])
        out: list[SafetyEvent] = []
        for r in range(n):
            kind, old, new, msg = (int(v) for v in self.ev_i[r])
            t = float(self.ev_f[r, 0])
            if kind == EVK_STATE:
                text = (f"fault latched: {self._fault.message}" if msg == _M_LATCHED
                        else _STATE_MESSAGES[msg])
                out.append(SafetyEvent(t, "state", STATES[old], STATES[new], text))
                continue
            if kind == EVK_CLAMP:
                out.append(SafetyEvent(t, "clamp", bool(old), bool(new),
                                       "command clamped to the soft limits" if new
                                       else "clamp released"))
                continue
            if kind == EVK_ACK:
                out.append(SafetyEvent(t, "ack", CONDITIONS[old], _codes(new),
                                       "fault acknowledged by the operator"))
                continue
            codes = _codes(msg if kind == EVK_FAULT else new)
            msgs = condition_messages(codes, self._details(r), self.config, tracker_problem,
                                      distance_problem)
            if kind == EVK_CONDITIONS:
                out.append(SafetyEvent(t, "conditions", _codes(old), codes,
                                       "; ".join(msgs[c] for c in codes) or "all clear"))
            elif kind == EVK_REFUSED:
                out.append(SafetyEvent(t, "enable_refused", IDLE, codes,
                                       "enable refused: " + "; ".join(msgs[c] for c in codes)))
            elif new >= 0:  # a latch
                message = _fault_message(codes, msgs)
                self._fault = Fault(CONDITIONS[new], message, t)
                out.append(SafetyEvent(t, "fault", CONDITIONS[old] if old >= 0 else None,
                                       CONDITIONS[new], message))
            else:
                out.append(SafetyEvent(t, "fault", CONDITIONS[old] if old >= 0 else None,
                                       None, "fault cleared (acknowledged, conditions gone)"))
        self.st[ST_EVENTS] = 0
        return out

    def _details(self, r: int) -> _Details:
        f = self.ev_f[r]
        return _Details(force_reason=int(f[_D_FREASON]), force_age_s=float(f[_D_FAGE]),
                        force_count=int(f[_D_FCOUNT]), f_max=float(f[_D_FMAX]),
                        m_max=float(f[_D_MMAX]), pose_reason=int(f[_D_PREASON]),
                        pose_age_s=float(f[_D_PAGE]), late_s=float(f[_D_LATE]),
                        streak=int(f[_D_STREAK]), cmd_v=float(f[_D_V]), cmd_w=float(f[_D_W]),
                        cmd_f=float(f[_D_F]), meas_v=float(f[_D_MV]), meas_w=float(f[_D_MW]))

    # ------------------------------------------------------------------ one step
    def set_inputs(self, x: SafetyInputs) -> None:
        """Pack :class:`SafetyInputs` into :attr:`x` and :attr:`xi` the way the monitor
        reads them (a value that is not a number is NaN)."""
        xf, xi = self.x, self.xi
        xi[SI_ENABLE] = bool(x.enable)
        xi[SI_ESTOP] = bool(x.estop)
        xi[SI_FORCE_PRESENT] = x.force is not None
        xi[SI_FORCE_VALID] = bool(x.force_valid)
        xf[SX_FORCE:SX_FORCE + 6] = 0.0
        count = 0
        if x.force is not None:
            try:
                values = [float(v) for v in x.force]
            except (TypeError, ValueError):
                values = []
            count = len(values)
            if count in (3, 6):
                xf[SX_FORCE:SX_FORCE + count] = values
        xi[SI_FORCE_COUNT] = count
        xf[SX_FORCE_AGE] = _as_float(x.force_age_s)
        xi[SI_POSE_VALID] = bool(x.pose_valid)
        xf[SX_POSE_AGE] = _as_float(x.pose_age_s)
        xi[SI_TRACKER_OK] = bool(x.tracker_ok)
        xi[SI_DISTANCE_OK] = bool(x.distance_ok)
        xf[SX_LATE] = _as_float(x.loop_late_s)
        m = x.loop_missed
        xi[SI_MISSED] = int(m) if isinstance(m, numbers.Integral) else -1
        xi[SI_ACK] = bool(x.acknowledge)
        for k, q in ((SX_CMD_V, x.cmd_linear_speed), (SX_CMD_W, x.cmd_angular_speed),
                     (SX_CMD_F, x.cmd_force)):
            xf[k] = _as_float(q) if _is_real(q) else math.nan
        xf[SX_MEAS_V] = _as_float(x.measured_linear_speed)
        xf[SX_MEAS_W] = _as_float(x.measured_angular_speed)

    def evaluate(self, t_s: float, inputs: SafetyInputs) -> SafetyDecision:
        """One step from ``inputs`` at ``t_s`` (s); :meth:`SafetyMonitor.evaluate`'s result."""
        self.set_inputs(inputs)
        safety_step(self.c, self.st, self.sf, self.x, self.xi, self.det, self.ev_i,
                    self.ev_f, float(t_s))
        for e in self.convert_events(inputs.tracker_problem, inputs.distance_problem):
            if len(self._events) == self._events.maxlen:
                self._dropped += 1
            self._events.append(e)
        return self.decision(float(t_s))
