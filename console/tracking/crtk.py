"""Trackers over CRTK/ROS 1: ``<prefix>/<marker>/measured_cp`` topics (e.g. ``/atracsys``).

ROS is reached only through ``console/robots/ros1.py`` (imported lazily there); the message
conversions (units, quaternion x, y, z, w at the edge) are the REMS backend's
(``console/robots/rems.py``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..robots import ros1
from ..robots.rems import (
    UNITS,
    TopicStats,
    UnitsError,
    pose_from_msg,
    quat_norm,
    stamp_ok,
)
from .base import DEFAULT_STALE_AFTER_S, MarkerPose, invalid_pose, mark_stale


@dataclass(frozen=True)
class TrackerConfig:
    """Optical tracker markers republished as CRTK topics ``<prefix>/<marker>/measured_cp``
    (geometry_msgs/PoseStamped, ``T_tracker_<marker>``), as the authors' setup republishes
    the Atracsys fusionTrack: ``/atracsys/<marker>/measured_cp``.

    ``markers``: the console's marker names, which are the topic names (configurable: the
    drill and the anatomy reference marker by default). ``units``: the topics' length unit,
    ``"mm"`` or ``"m"`` (SI), never guessed: :meth:`TrackerTopics.check_units` checks it
    against ``plausible_mm``, the marker's distance from the camera (100…5000 mm).
    ``stale_s``: a pose older than this is stale (docs/safety.md: 0.1 s). ``quat_norm_tol``: a
    wire quaternion whose norm is further than this from 1 is not a rotation (``NOT_RIGID``;
    within it, it is normalised)."""

    markers: tuple[str, ...] = ("drill", "ref")
    prefix: str = "/atracsys"
    units: str = "mm"
    stale_s: float = DEFAULT_STALE_AFTER_S
    plausible_mm: tuple[float, float] = (100.0, 5000.0)
    quat_norm_tol: float = 1e-3
    node_name: str = "vfconsole"

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"TrackerConfig.units {self.units!r}: one of {', '.join(UNITS)}")
        if (not self.markers or len(set(self.markers)) != len(self.markers)
                or not all(isinstance(m, str) and m.strip("/") for m in self.markers)):
            raise ValueError(f"TrackerConfig.markers {self.markers!r}: distinct names needed")
        if not (math.isfinite(self.stale_s) and self.stale_s > 0):
            raise ValueError(f"TrackerConfig.stale_s {self.stale_s}: must be > 0")
        lo, hi = self.plausible_mm
        if not 0 <= lo < hi:
            raise ValueError(f"TrackerConfig.plausible_mm {self.plausible_mm}: need 0 <= lo < hi")
        if not (math.isfinite(self.quat_norm_tol) and 0 < self.quat_norm_tol < 1):
            raise ValueError(f"TrackerConfig.quat_norm_tol {self.quat_norm_tol}: within (0, 1)")


class TrackerTopics:
    """A :class:`~console.tracking.base.Tracker` fed by CRTK ``measured_cp`` topics, one per
    marker (:class:`TrackerConfig`).

    Each message becomes a :class:`~console.tracking.base.MarkerPose`: ``T_tracker_marker``
    (4×4, mm: translation × the units' factor; quaternion x, y, z, w on the wire, converted
    here), ``t_s`` = its **arrival time** on ``clock`` (the console's monotonic clock, the one
    staleness is judged on; :meth:`now_s`), ``device_time_s`` = its header stamp (the
    publisher's ROS clock, for display). Reads never block and judge the latest sample:

    * no message yet — a configured name nobody publishes, a publisher not started:
      ``NEVER_SEEN`` (NaN matrix, never zeros);
    * header stamp 0 (CRTK: invalid data): ``INVALID``; a non-finite pose or a quaternion
      whose norm is not 1 (± ``quat_norm_tol``): ``NOT_RIGID``;
    * a message repeating the previous stamp (a republisher re-sending an old frame) does not
      refresh ``t_s``, so a frozen source goes stale;
    * older than ``stale_after_s`` (``TrackerConfig.stale_s``): ``STALE``;
    * every publisher of the topic gone after one was seen (the republisher died; rospy drops
      the connection): ``DISCONNECTED``, at once, even if the last sample is still young.
      When data flows again the pose is ``OK`` again (the safety layer decides whether to
      resume). After :meth:`close` every marker reads ``DISCONNECTED``.

    ``pose`` of a name not configured raises ``KeyError`` naming the configured ones.
    """

    def __init__(self, config: TrackerConfig | None = None, clock=time.monotonic) -> None:
        self.config = cfg = config or TrackerConfig()
        self.clock = clock
        self.stale_after_s = float(cfg.stale_s)
        r = ros1.ros()
        ros1.ensure_node(cfg.node_name)
        self._scale = UNITS[cfg.units]
        self._latest: dict[str, MarkerPose] = {m: invalid_pose(m, "NEVER_SEEN")
                                               for m in cfg.markers}
        self._last_stamp: dict[str, tuple[int, int] | None] = {m: None for m in cfg.markers}
        self._stats = {m: TopicStats(clock) for m in cfg.markers}
        self._repeats = {m: 0 for m in cfg.markers}
        self._closed = False
        self._subs = {
            m: r.rospy.Subscriber(self.topic(m), r.geometry_msgs.PoseStamped, self._cb,
                                  callback_args=m, queue_size=1, tcp_nodelay=True)
            for m in cfg.markers}

    def topic(self, marker: str) -> str:
        return ros1.join_ns(self.config.prefix, f"{marker}/measured_cp")

    # ------------------------------------------------------------------ callback (rospy)
    def _cb(self, msg, marker: str) -> None:
        now = float(self.clock())
        if self._closed:
            return
        self._stats[marker].hit(now)
        st = msg.header.stamp
        stamp = (int(st.secs), int(st.nsecs))
        device_t = st.to_sec() if stamp_ok(msg.header) else None
        if not stamp_ok(msg.header):
            self._latest[marker] = invalid_pose(marker, "INVALID", now)
            self._last_stamp[marker] = None
            return
        if stamp == self._last_stamp[marker]:  # a re-sent old frame: not fresh
            self._repeats[marker] += 1
            return
        self._last_stamp[marker] = stamp
        n = quat_norm(msg.pose.orientation)
        T = pose_from_msg(msg, self._scale)
        if not (abs(n - 1.0) <= self.config.quat_norm_tol and np.isfinite(T).all()):
            self._latest[marker] = invalid_pose(marker, "NOT_RIGID", now, visible=True,
                                                device_time_s=device_t)
            return
        self._latest[marker] = MarkerPose(marker, now, T, valid=True, visible=True,
                                          device_time_s=device_t)

    # ------------------------------------------------------------------ Tracker protocol
    def markers(self) -> tuple[str, ...]:
        return tuple(self.config.markers)

    def now_s(self) -> float:
        return float(self.clock())

    def pose(self, name: str) -> MarkerPose:
        """The latest ``T_tracker_<name>`` (mm), judged (see the class docstring)."""
        try:
            p = self._latest[name]
        except KeyError:
            raise KeyError(f"unknown marker {name!r}; this tracker has "
                           f"{', '.join(self.config.markers)}") from None
        return self._judge(name, p, self.now_s())

    def poses(self) -> dict[str, MarkerPose]:
        now = self.now_s()
        return {m: self._judge(m, self._latest[m], now) for m in self.config.markers}

    def _judge(self, name: str, p: MarkerPose, now: float) -> MarkerPose:
        if self._closed or (p.t_s > 0 and self._subs[name].get_num_connections() == 0):
            return invalid_pose(name, "DISCONNECTED", p.t_s, device_time_s=p.device_time_s)
        return mark_stale(p, now, self.stale_after_s)

    def wait_for_pose(self, name: str, timeout_s: float) -> MarkerPose:
        """Poll until ``name`` has a usable pose or ``timeout_s`` passes; the last judged
        pose either way (start-up and tests; the loop never waits)."""
        deadline = time.monotonic() + timeout_s
        while True:
            p = self.pose(name)
            if p.ok or time.monotonic() >= deadline:
                return p
            time.sleep(0.002)

    def check_units(self) -> None:
        """Every marker with a usable pose lies at a plausible distance from the camera
        (:class:`UnitsError` otherwise, naming the setting that would fit)."""
        lo, hi = self.config.plausible_mm
        for m, p in self.poses().items():
            if not p.ok:
                continue
            d = float(np.linalg.norm(p.T_tracker_marker[:3, 3]))
            if not lo <= d <= hi:
                fits = [u for u, k in UNITS.items()
                        if u != self.config.units and lo <= d / self._scale * k <= hi]
                hint = f"; units={fits[0]!r} would fit" if fits else ""
                raise UnitsError(f"{self.topic(m)}: marker {d:.4g} mm from the camera with "
                                 f"units={self.config.units!r}, outside {lo:g}..{hi:g} mm"
                                 f"{hint}. Set the tracker's units explicitly.")

    def topic_status(self) -> dict:
        """Per topic ``{"count", "age_ms", "rate_hz", "stale", "publishers", "repeats",
        "status"}`` (what the console shows)."""
        now = self.now_s()
        out = {}
        for m, s in self._stats.items():
            d = s.status(now, self.stale_after_s)
            d.update(publishers=0 if self._closed else self._subs[m].get_num_connections(),
                     repeats=self._repeats[m], status=self._judge(m, self._latest[m], now).status)
            out[self.topic(m)] = d
        return out

    def close(self) -> None:
        """Unregister every topic; every marker then reads ``DISCONNECTED``."""
        if self._closed:
            return
        self._closed = True
        for s in self._subs.values():
            s.unregister()


# ----------------------------------------------------------------------------- loop pacing
