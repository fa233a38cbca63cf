"""The safety layer (docs/safety.md): a state machine evaluated once per control tick.

Pure: no threads, no clock of its own (time is an input), no robot. The loop calls
:meth:`SafetyMonitor.evaluate` at the start of every tick with what it measured and what it
is about to command, and applies the returned :class:`SafetyDecision`: on ``hold`` it
commands **zero motion**; otherwise it multiplies its velocity command by
``velocity_scale`` and its force command by ``force_scale`` (soft clamps, ≤ 1, direction
kept). The decision is computed from this tick's inputs, so every trigger acts in the tick
its input arrives (within 2 ticks of the physical event overall).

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
the twist keeps its direction).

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

__all__ = [
    "CONDITIONS",
    "FAULT",
    "FAULT_ACKED",
    "IDLE",
    "ACTIVE",
    "Fault",
    "SafetyConfig",
    "SafetyDecision",
    "SafetyEvent",
    "SafetyInputs",
    "SafetyMonitor",
]

IDLE = "idle"
ACTIVE = "active"
FAULT = "fault"
FAULT_ACKED = "fault_acked"

#: Condition codes in priority order (the first present one names a latched fault).
CONDITIONS = (
    "estop",
    "force_invalid",
    "force_saturated",
    "pose_invalid",
    "tracker_invalid",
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
    Soft (clamp) / hard (fault) limits of the commands: linear speed 10 / 25 mm/s (the
    admittance clamp, and 2.5× it: only a bug upstream gets there), angular speed
    0.35 / 1.0 rad/s (20°/s / 57°/s), force 30 / 60 N (a firm surgeon's push / above what
    the handle sensor can measure: not from a hand). ``event_capacity`` = 10000 events
    kept between drains.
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

    ``hold``: command zero motion (then both scales are 0). ``velocity_scale``,
    ``force_scale`` in [0, 1]: multiply the velocity / force command by these (soft clamps).
    ``state``: the state after this tick. ``fault``: the latched :class:`Fault` or ``None``.
    ``conditions``: the codes present this tick (priority order). ``ready``: no condition
    (enable would be accepted). ``clamped``: a soft clamp is active. ``overruns``: overrun
    ticks counted since start.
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


# --------------------------------------------------------------------------- monitor


def _finite_nonneg(x) -> bool:
    """A usable age or magnitude: a real number, finite, ≥ 0."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return False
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

    def _latch(self, t_s, conds: dict[str, str]) -> None:
        code = next(c for c in CONDITIONS if c in conds)
        message = "; ".join(f"{c}: {conds[c]}" for c in CONDITIONS if c in conds)
        old = self._fault.code if self._fault else None
        self._fault = Fault(code, message, t_s)
        self._acked_codes = frozenset()
        self._emit(t_s, "fault", old, code, message)
        self._set_state(t_s, FAULT, f"fault latched: {message}")

    def _check(self, x: SafetyInputs) -> dict[str, str]:
        """Present conditions → message; also updates the overrun counters."""
        c = self.config
        conds: dict[str, str] = {}
        if x.estop:
            conds["estop"] = "e-stop engaged"

        force = x.force
        if force is None:
            conds["force_invalid"] = "no force sample"
        elif not x.force_valid:
            conds["force_invalid"] = "force sample marked invalid by the driver"
        elif not _finite_nonneg(x.force_age_s):
            conds["force_invalid"] = f"force sample age unusable ({x.force_age_s!r})"
        elif x.force_age_s > c.stale_s:
            conds["force_invalid"] = f"force sample stale ({x.force_age_s * 1e3:.1f} ms)"
        else:
            try:
                values = [float(v) for v in force]
            except (TypeError, ValueError):
                values = []
            if len(values) not in (3, 6):
                conds["force_invalid"] = f"force sample has {len(values)} values, not 3 or 6"
            elif not all(math.isfinite(v) for v in values):
                conds["force_invalid"] = "force sample is not finite (NaN/inf)"
            else:
                f_max = max(abs(v) for v in values[:3])
                m_max = max((abs(v) for v in values[3:]), default=0.0)
                if f_max >= c.force_saturation_n or m_max >= c.torque_saturation_nmm:
                    conds["force_saturated"] = (
                        f"force sensor saturated (|f| {f_max:.1f} N, |m| {m_max:.0f} N·mm)"
                    )

        if not x.pose_valid:
            conds["pose_invalid"] = "pose missing"
        elif not _finite_nonneg(x.pose_age_s):
            conds["pose_invalid"] = f"pose age unusable ({x.pose_age_s!r})"
        elif x.pose_age_s > c.stale_s:
            conds["pose_invalid"] = f"pose stale ({x.pose_age_s * 1e3:.1f} ms)"

        if not x.tracker_ok:
            conds["tracker_invalid"] = ("reference marker pose "
                                        f"{x.tracker_problem or 'unusable'}")

        late_ok = _finite_nonneg(x.loop_late_s)
        missed = x.loop_missed if isinstance(x.loop_missed, numbers.Integral) else 1
        overrun = not late_ok or x.loop_late_s > c.overrun_budget_s or missed > 0
        if overrun:
            self._overruns += 1
            self._streak += 1
        else:
            self._streak = 0
        if not late_ok or x.loop_late_s > c.overrun_stall_s:
            conds["overrun_stall"] = f"loop tick late by {x.loop_late_s!r} s"
        if self._streak >= c.overrun_consecutive:
            conds["overrun_sustained"] = f"{self._streak} late ticks in a row"

        v, w, f = x.cmd_linear_speed, x.cmd_angular_speed, x.cmd_force
        if not all(_is_real(q) and math.isfinite(q) for q in (v, w, f)):
            conds["command_invalid"] = f"command not finite (v={v!r}, ω={w!r}, f={f!r})"
        else:
            v, w, f = abs(float(v)), abs(float(w)), abs(float(f))
            if v > c.linear_speed_hard or w > c.angular_speed_hard:
                conds["velocity_hard"] = (
                    f"commanded speed {v:.3g} mm/s, {w:.3g} rad/s above the hard limit "
                    f"({c.linear_speed_hard} mm/s, {c.angular_speed_hard} rad/s)"
                )
            if f > c.force_hard_n:
                conds["force_hard"] = (
                    f"commanded force {f:.3g} N above the hard limit {c.force_hard_n} N"
                )
        return conds

    def _scales(self, x: SafetyInputs) -> tuple[float, float]:
        """Soft-clamp factors (velocity, force); the commands are finite here."""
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
        return vs, fs

    # ------------------------------------------------------------------ the tick

    def evaluate(self, t_s: float, inputs: SafetyInputs) -> SafetyDecision:
        """Evaluate one tick at time ``t_s`` (s, the loop's clock) → :class:`SafetyDecision`.

        The decision reflects this tick's ``inputs`` (same-tick reaction).
        """
        x = inputs
        conds = self._check(x)
        codes = tuple(c for c in CONDITIONS if c in conds)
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
                self._latch(t_s, conds)
            elif not enable:
                self._set_state(t_s, IDLE, "enable released: hold")
        elif self._state == IDLE:
            if "estop" in conds:
                self._latch(t_s, conds)
            elif edge:
                if codes:
                    self._emit(t_s, "enable_refused", IDLE, codes,
                               "enable refused: " + "; ".join(conds[c] for c in codes))
                else:
                    self._set_state(t_s, ACTIVE, "enabled by the operator")
        elif self._state == FAULT_ACKED:
            if set(codes) - self._acked_codes:
                self._latch(t_s, conds)  # something new went wrong: acknowledge again
            elif not codes:
                old = self._fault.code if self._fault else None
                self._fault = None
                self._emit(t_s, "fault", old, None, "fault cleared (acknowledged, conditions gone)")
                self._set_state(t_s, IDLE, "fault cleared: press enable to resume")

        if self._state == ACTIVE:
            vs, fs = self._scales(x)
            hold = False
        else:
            vs = fs = 0.0
            hold = True
        clamped = (not hold) and (vs < 1.0 or fs < 1.0)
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
        )


def _is_real(x) -> bool:
    """A real number (numpy scalars included), not a bool."""
    return not isinstance(x, bool) and isinstance(x, numbers.Real)
