"""Following a registration to the anatomy's reference marker, tick by tick.

:class:`ReferenceTracking` turns the reference marker's latest tracked pose into the
``T_image_robot`` the loop uses this tick, or into the reason it must hold (see
``docs/safety.md``, the tracker row). Pure: no thread, no backend.
"""

from __future__ import annotations

import math

import numpy as np

from ..frames import relative_rotation_angle


class ReferenceTracking:
    """A registration to the anatomy's reference marker (frame ``ref``), followed live.

    Each tick ``T_image_robot = T_image_ref @ inv(T_tracker_ref) @ T_tracker_robot`` with the
    marker's latest pose from ``tracker`` (a :class:`~console.tracking.base.Tracker`), so the
    fixture follows the anatomy when it moves against the robot. ``T_image_ref`` (4, 4):
    the registration (image ← reference marker); ``T_tracker_robot`` (4, 4): the hand-eye's
    robot-world part; mm. A pose that is not ok or older than ``stale_s`` (docs/safety.md: 0.1 s)
    makes the loop compute nothing and hold (safety condition ``tracker_invalid``). So does a
    pose that cannot be the anatomy's own motion — one that jumps more than ``max_step_mm`` /
    ``max_step_deg`` from the last accepted frame (a slipped clamp, a bad fit), that has moved
    more than ``max_drift_mm`` / ``max_drift_deg`` from where it was when the registration
    was applied (verify again), or whose device fit error exceeds ``max_fit_error_mm``: the
    fixture is never moved to a place nobody verified.
    """

    def __init__(self, tracker, marker: str, T_image_ref, T_tracker_robot,
                 stale_s: float = 0.1, *, max_step_mm: float = 0.5, max_step_deg: float = 0.5,
                 max_drift_mm: float = 2.0, max_drift_deg: float = 1.0,
                 max_fit_error_mm: float = 0.5) -> None:
        self.tracker = tracker
        self.marker = str(marker)
        self.T_image_ref = np.asarray(T_image_ref, dtype=np.float64).reshape(4, 4).copy()
        self.T_tracker_robot = np.asarray(T_tracker_robot, dtype=np.float64).reshape(4, 4).copy()
        if not (np.isfinite(self.T_image_ref).all() and np.isfinite(self.T_tracker_robot).all()):
            raise ValueError("ReferenceTracking: finite T_image_ref and T_tracker_robot")
        limits = dict(stale_s=stale_s, max_step_mm=max_step_mm, max_step_deg=max_step_deg,
                      max_drift_mm=max_drift_mm, max_drift_deg=max_drift_deg,
                      max_fit_error_mm=max_fit_error_mm)
        for k, v in limits.items():
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReferenceTracking.{k} {v!r}: a finite number > 0")
            setattr(self, k, float(v))
        self.T_tracker_ref_applied: np.ndarray | None = None  # at the first accepted pose
        self._last: np.ndarray | None = None  # the last accepted T_tracker_ref

    def T_image_robot(self) -> tuple[np.ndarray | None, str]:
        """``(T_image_robot, "")`` from the marker's latest pose, or ``(None, why)`` — also
        when the tracker raises (the loop must not stop; the hold is the answer)."""
        try:
            p = self.tracker.pose(self.marker)
            now = self.tracker.now_s()
        except Exception as exc:  # a tracker that fails is a missing pose, never a crash
            return None, f"{self.marker!r}: tracker error {exc!r}"
        if not p.ok:
            return None, f"{self.marker!r} {p.status}"
        age = now - p.t_s
        if not age <= self.stale_s:
            return None, f"{self.marker!r} stale ({age * 1e3:.0f} ms)"
        T = p.T_tracker_marker
        if p.fit_error_mm is not None and not p.fit_error_mm <= self.max_fit_error_mm:
            return None, (f"{self.marker!r} fit error {p.fit_error_mm:.2f} mm > "
                          f"{self.max_fit_error_mm:g} mm")
        if self._last is None:
            self._last = T.copy()
            self.T_tracker_ref_applied = T.copy()
        for ref_T, lim_mm, lim_deg, what in (
                (self._last, self.max_step_mm, self.max_step_deg, "jumped"),
                (self.T_tracker_ref_applied, self.max_drift_mm, self.max_drift_deg,
                 "moved since the registration was applied")):
            d_mm, d_deg = _pose_change(ref_T, T)
            if d_mm > lim_mm or d_deg > lim_deg:
                return None, (f"{self.marker!r} {what}: {d_mm:.2f} mm / {d_deg:.2f}° "
                              f"(limit {lim_mm:g} mm / {lim_deg:g}°)")
        self._last[...] = T
        # (The inverse by hand: the tracker checked the pose is rigid; no re-check per tick.)
        R_t = T[:3, :3].T
        T_ref_tracker = np.eye(4)
        T_ref_tracker[:3, :3] = R_t
        T_ref_tracker[:3, 3] = -R_t @ T[:3, 3]
        return self.T_image_ref @ T_ref_tracker @ self.T_tracker_robot, ""


def _pose_change(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation angle (deg) between two rigid 4×4 poses."""
    d = math.sqrt(float(np.sum((A[:3, 3] - B[:3, 3]) ** 2)))
    return d, math.degrees(relative_rotation_angle(A[:3, :3], B[:3, :3]))
