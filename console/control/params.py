"""Live fixture parameters: validated, swapped atomically between ticks, every change an event.

The loop owns one immutable :class:`LiveParams`; the UI, the API or a script request changes
through :class:`ParamStore.request`, which validates at once (a bad value is refused with a
message, never half-applied) and queues the change; the loop calls :meth:`ParamStore.apply`
at the start of a tick, which swaps in the new object and returns the events
``(time, name, old, new, source)`` for the session record.

A change names only the fields it changes (``fixture={name: {"tau0_mm": 2.0}}``,
``gains={"translation_gain": 0.5}``), and is merged into the parameters in force when it is
applied, so two clients changing different fields a millisecond apart both keep their
change (``docs/architecture.md``, what crosses between threads). It is validated against
the parameters as they will be after every change queued before it (:attr:`ParamStore.pending`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import queue
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..anatomy.sdf import BURR_RADIUS_MAX_MM
from .admittance import AdmittanceGains
from .bounds import check_bounds
from .virtual_fixture import MODES, FixtureParams, params_arrays, preset_params


@dataclass(frozen=True)
class LiveParams:
    """Everything a trial can tune while it runs.

    Attributes:
        names: anatomy names, in the distance fields' order.
        fixture: per-anatomy τ0/τf/λ.
        enabled: per-anatomy fixture on/off.
        vf_on: the whole fixture on/off (off: F_C = 0).
        mode: compliance rule, ``paper`` or ``passive``.
        burr_radius_mm: burr radius (distance is measured from the burr surface).
        drill_on: whether the burr removes material.
        gains: admittance gains (the robot's own law on the compliance path, the console's
            on the velocity path).

    Hard bounds (:attr:`BOUNDS`, the console's sliders and API share them): the burr
    radius within [0.1, ``BURR_RADIUS_MAX_MM``] mm; the gains' and the fixture's are their
    validators'.
    """

    names: tuple[str, ...]
    fixture: tuple[FixtureParams, ...]
    enabled: tuple[bool, ...]
    vf_on: bool = True
    mode: str = "paper"
    burr_radius_mm: float = 1.0
    drill_on: bool = False
    gains: AdmittanceGains = field(default_factory=AdmittanceGains)

    #: ``field: (lowest, highest)`` accepted (inclusive).
    BOUNDS = {"burr_radius_mm": (0.1, BURR_RADIUS_MAX_MM)}

    def __post_init__(self) -> None:
        A = len(self.names)
        if len(self.fixture) != A or len(self.enabled) != A:
            raise ValueError(f"LiveParams: {A} anatomies but {len(self.fixture)} fixture "
                             f"parameter sets and {len(self.enabled)} enabled flags")
        if self.mode not in MODES:
            raise ValueError(f"LiveParams.mode {self.mode!r}: valid {', '.join(MODES)}")
        r = self.burr_radius_mm
        if isinstance(r, bool) or not isinstance(r, numbers.Real) or not math.isfinite(r):
            raise ValueError(f"LiveParams.burr_radius_mm must be a finite number, got {r!r}")
        check_bounds(self, "LiveParams", self.BOUNDS)
        if not isinstance(self.gains, AdmittanceGains):
            raise ValueError("LiveParams.gains must be AdmittanceGains")

    @classmethod
    def from_preset(cls, names, preset_name: str = "dental_stone", **kw) -> LiveParams:
        fixture = preset_params(preset_name, tuple(names))  # built-in or a preset file
        enabled = tuple(kw.pop("enabled", (True,) * len(names)))
        return cls(tuple(names), fixture, enabled, **kw)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(τ0, τf, λ) arrays for the kernel; disabled anatomies get τf = 0 → never active."""
        tau0, tauf, lam = params_arrays(list(self.fixture), len(self.names))
        off = ~np.asarray(self.enabled, dtype=bool)
        tau0[off], tauf[off] = -2.0, -1.0  # d ≥ τf for every real distance: no force
        return tau0, tauf, lam


#: The keys :meth:`ParamStore.request` accepts.
PARAM_KEYS = ("vf_on", "mode", "burr_radius_mm", "drill_on", "gains", "fixture", "enabled")


@dataclass(frozen=True)
class ParamEvent:
    """One applied change: what, from what to what, who asked, when (console clock, s)."""

    t_s: float
    name: str
    old: object
    new: object
    source: str


@dataclass
class ParamStore:
    """Thread-safe request queue in front of the loop's current :class:`LiveParams`."""

    current: LiveParams
    clock: object = time.monotonic
    #: Extra check of a candidate (raises ValueError), e.g. the loop's SDF margin check.
    validator: object = None
    #: Called after a change is queued (the loop's wake-up: its compiled ticks come back to
    #: apply it at the next tick).
    notify: object = None
    _queue: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    #: The parameters after every queued change (None: nothing queued since ``current``).
    _pending: LiveParams | None = None
    _requested: int = 0
    _applied: int = 0

    @property
    def pending(self) -> LiveParams:
        """The parameters as they will be once every queued change is applied."""
        p = self._pending
        return p if p is not None and self._applied < self._requested else self.current

    def request(self, source: str, **changes) -> LiveParams:
        """Validate ``changes`` against :attr:`pending` and queue them; the parameters as they
        will be.

        Keys: ``vf_on``, ``mode``, ``burr_radius_mm``, ``drill_on``, ``gains``
        (:class:`AdmittanceGains`, or a dict of the gains that change), ``fixture`` (a
        ``{name: FixtureParams}`` dict, or ``{name: {field: value}}`` with only the fields
        that change) and ``enabled`` (a ``{name: bool}`` dict). Raises ValueError naming
        the bad field. Requests are validated and queued one at a time (a lock), so what
        was validated is what the loop applies.
        """
        with self._lock:
            candidate = self._merge(self.pending, changes)
            self._pending = candidate
            self._requested += 1
            self._queue.put((source, changes))
        if self.notify is not None:
            self.notify()  # outside the lock: the wake-up never waits on another request
        return candidate

    def apply(self) -> list[ParamEvent]:
        """Apply every queued change (call at the start of a tick); the events, in order."""
        events: list[ParamEvent] = []
        while True:
            try:
                source, changes = self._queue.get_nowait()
            except queue.Empty:
                return events
            try:
                new = self._merge(self.current, changes)
            except ValueError:
                self._applied += 1
                continue  # became invalid after an earlier change: refused, not half-applied
            t = self.clock()
            for key in changes:
                events.append(ParamEvent(t, key, _describe(self.current, key),
                                         _describe(new, key), source))
            self.current = new
            self._applied += 1  # after current: pending never misses a change in flight

    def _merge(self, base: LiveParams, changes: dict) -> LiveParams:
        unknown = set(changes) - set(PARAM_KEYS)
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)}")
        kw = {k: v for k, v in changes.items() if k not in ("fixture", "enabled")}
        if isinstance(changes.get("gains"), dict):
            kw["gains"] = _with_fields(base.gains, changes["gains"], "gains")
        if "fixture" in changes:
            fixture = list(base.fixture)
            for name, p in changes["fixture"].items():
                k = _index(base, name)
                if isinstance(p, dict):  # only the named fields, over the ones in force
                    p = _with_fields(fixture[k], p, f"fixture[{name!r}]")
                if not isinstance(p, FixtureParams):
                    raise ValueError(f"fixture[{name!r}] must be FixtureParams or a dict "
                                     "of its fields")
                fixture[k] = p
            kw["fixture"] = tuple(fixture)
        if "enabled" in changes:
            enabled = list(base.enabled)
            for name, on in changes["enabled"].items():
                enabled[_index(base, name)] = bool(on)
            kw["enabled"] = tuple(enabled)
        candidate = replace(base, **kw)
        if self.validator is not None:
            self.validator(candidate)
        return candidate


def _with_fields(obj, fields: dict, what: str):
    """``obj`` (a frozen dataclass) with ``fields`` replaced; ValueError naming ``what`` and
    the field when one is unknown or refused by the dataclass's own checks."""
    known = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {unknown}; known: {sorted(known)}")
    return replace(obj, **fields)


def _index(p: LiveParams, name: str) -> int:
    try:
        return p.names.index(name)
    except ValueError:
        raise ValueError(f"no anatomy {name!r}; anatomies: {', '.join(p.names)}") from None


def _describe(p: LiveParams, key: str):
    value = getattr(p, key)
    if key == "fixture":
        return {n: (f.tau0_mm, f.tauf_mm, f.lam) for n, f in zip(p.names, value, strict=True)}
    if key == "enabled":
        return dict(zip(p.names, value, strict=True))
    if key == "gains":
        return dataclasses.asdict(value)
    return value
