"""The tracker protocol: what the console needs from an optical tracker.

A tracker reports, per named marker, its latest pose ``T_tracker_marker`` (4×4, mm; the
marker's frame in the tracker's camera frame, ``p_tracker = T_tracker_marker @ p_marker``),
the time it was measured and whether it is valid. Implementations: the simulator's tracker
(:mod:`.sim_tracker`) and the OpenIGTLink client for PLUS-served trackers (:mod:`.igtl`).

Validity (the robot readings' convention, ``console/robots/base.py``): ``t_s`` is seconds on
the tracker's clock (:meth:`Tracker.now_s`: the console's monotonic clock for a real device,
the simulator's clock for the simulated one). **``t_s == 0`` or ``valid == False`` means
invalid**; an invalid pose carries an all-NaN matrix, never zeros or the last good value, and
``status`` says why. A pose older than ``stale_after_s`` (default 0.1 s, docs/safety.md) is
returned invalid with status ``"STALE"`` — the safety layer decides what to do (hold, latch).

Statuses: ``OK``; ``NEVER_SEEN`` (no sample yet); ``MISSING`` (the device reported the marker
not found in its frame: occluded fiducials, a dropout); ``OUT_OF_VIEW`` (outside the field
of view or facing away); ``BLOCKED`` (line of sight cut); ``INVALID`` (the device said so,
e.g. a PLUS ``TransformStatus`` other than OK); ``NOT_RIGID`` (a matrix that is not a rigid
transform); ``STALE``; ``FUTURE`` (a timestamp ahead of the clock: a clock mismatch);
``DISCONNECTED`` (no connection to the device).

Pure module: no threads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "DEFAULT_STALE_AFTER_S",
    "STATUSES",
    "MarkerPose",
    "Tracker",
    "invalid_pose",
    "mark_stale",
]

#: docs/safety.md: a tracker pose older than this is stale (seconds).
DEFAULT_STALE_AFTER_S = 0.1

STATUSES = ("OK", "NEVER_SEEN", "MISSING", "OUT_OF_VIEW", "BLOCKED", "INVALID", "NOT_RIGID",
            "STALE", "FUTURE", "DISCONNECTED")

_NAN_T = np.full((4, 4), np.nan)
_NAN_T.setflags(write=False)


@dataclass(frozen=True)
class MarkerPose:
    """The latest pose of one marker.

    ``T_tracker_marker`` (4, 4), mm (all NaN when invalid). ``t_s``: when it was measured, on
    the tracker's clock (0 = never). ``valid``: the device's and the staleness verdict.
    ``visible``: the device saw the marker in the frame this sample comes from.
    ``fit_error_mm``: the device's per-marker fit error (RMS distance of the measured
    fiducials from the marker geometry after the rigid fit, mm), ``None`` when the device
    gives none. ``status``: one of :data:`STATUSES`. ``device_time_s``: the device's own
    timestamp (its clock, e.g. UNIX seconds for OpenIGTLink), ``None`` when there is none.
    """

    name: str
    t_s: float
    T_tracker_marker: np.ndarray
    valid: bool = True
    visible: bool = True
    fit_error_mm: float | None = None
    status: str = "OK"
    device_time_s: float | None = None

    def __post_init__(self) -> None:
        T = np.array(self.T_tracker_marker, dtype=np.float64).reshape(4, 4)
        T.setflags(write=False)
        object.__setattr__(self, "T_tracker_marker", T)
        if self.status not in STATUSES:
            raise ValueError(f"MarkerPose.status {self.status!r}: one of {STATUSES}")

    @property
    def T(self) -> np.ndarray:
        """Alias of ``T_tracker_marker`` (the robot ``Pose`` calls its matrix ``T``)."""
        return self.T_tracker_marker

    @property
    def ok(self) -> bool:
        """Usable: valid, timestamped and finite."""
        return bool(self.valid and self.t_s > 0 and np.isfinite(self.T_tracker_marker).all())

    def age_s(self, now_s: float) -> float:
        """Seconds since the measurement (``inf`` if never measured)."""
        return float(now_s - self.t_s) if self.t_s > 0 else float("inf")

    def as_dict(self) -> dict:
        """JSON-ready (``null`` for an invalid matrix and absent numbers, never 0)."""
        return {"name": self.name, "t_s": self.t_s if self.t_s > 0 else None,
                "T_tracker_marker": self.T_tracker_marker.tolist() if self.ok else None,
                "valid": self.ok, "visible": self.visible, "fit_error_mm": self.fit_error_mm,
                "status": self.status, "device_time_s": self.device_time_s}


def invalid_pose(name: str, status: str, t_s: float = 0.0, *, visible: bool = False,
                 device_time_s: float | None = None) -> MarkerPose:
    """An invalid pose of ``name`` (NaN matrix) with the reason ``status``; ``t_s`` is kept
    (when the device reported it, 0 if never) for display, it does not make it valid."""
    return MarkerPose(name, float(t_s), _NAN_T, valid=False, visible=visible, status=status,
                      device_time_s=device_time_s)


def mark_stale(pose: MarkerPose, now_s: float, max_age_s: float) -> MarkerPose:
    """``pose`` itself when it is fresh; otherwise an invalid copy saying why.

    Older than ``max_age_s`` → ``STALE``; a timestamp more than ``max_age_s`` ahead of
    ``now_s`` → ``FUTURE`` (the sample is on another clock: not trusted either). Already
    invalid poses are returned unchanged.
    """
    if not pose.ok:
        return pose
    age = now_s - pose.t_s
    if age > max_age_s:
        return invalid_pose(pose.name, "STALE", pose.t_s, visible=False,
                            device_time_s=pose.device_time_s)
    if age < -max_age_s:
        return invalid_pose(pose.name, "FUTURE", pose.t_s, visible=False,
                            device_time_s=pose.device_time_s)
    return pose


@runtime_checkable
class Tracker(Protocol):
    """What the console needs from an optical tracker.

    Reads never block and return the latest sample, already judged: a missing, invalid or
    stale (older than ``stale_after_s`` on :meth:`now_s`'s clock) pose comes back invalid with
    its reason. ``pose`` of a name not in :meth:`markers` raises ``KeyError`` naming the
    known ones (a typo in a marker name is a configuration error, not an invalid sample).
    """

    stale_after_s: float

    def markers(self) -> tuple[str, ...]: ...
    def pose(self, name: str) -> MarkerPose: ...
    def poses(self) -> dict[str, MarkerPose]: ...
    def now_s(self) -> float: ...
    def close(self) -> None: ...
