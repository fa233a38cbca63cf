"""The simulator's optical tracker: a FusionTrack-like camera watching the simulated REMS.

Scene (ground truth, all rigid, mm; names cancel, ``console/frames.py``)::

    T_tracker_drill = T_tracker_robot @ T_robot_ee(q) @ T_ee_marker     (drill marker)
    T_tracker_ref   = T_tracker_robot @ T_robot_ref                     (anatomy holder)
    T_image_robot   = T_image_ref @ T_ref_tracker @ T_tracker_robot     (the registration)
    p_marker_tip    = T_marker_ee @ p_ee_tip                            (the pivot answer)

``T_robot_ee(q)`` is read from the :class:`~console.robots.sim.SimulatedREMS` it is given
(``measured_cp``, its public method); ``p_ee_tip`` is the simulator's ``T_ee_tip``. The
robot's frame ``ee`` is the flange; the drill marker's frame is called ``drill`` in the
console and ``marker`` in the calibration formulas (``T_ee_marker``, ``p_marker_tip``).

Measurement model (per frame, per marker): the marker's fiducials (4 by default, in an
asymmetric planar layout about the marker origin, as on Atracsys passive markers) are placed
at their true tracker-frame positions and each gets independent Gaussian noise of
``fiducial_sigma_mm`` per axis (0.02 mm: a FusionTrack-class fiducial error; the noise along
the camera's depth axis ``z`` may be scaled by ``depth_sigma_factor``, 1 by default). The pose
is the least-squares rigid fit (Umeyama, no scale) of the marker geometry onto the noisy
fiducials, so rotation noise follows from the geometry exactly as on the device; the fit's
RMS fiducial residual is reported as ``fit_error_mm`` (FusionTrack's "registration error").
First-order statistics of such a pose, used by the tests: the marker-origin (= fiducial
centroid) position has σ/√N per axis, the fit error has ``E[fit_error²] = σ² (3N − 6) / N``
(1.5 σ² for N = 4), and the rotation error δθ has covariance
``σ² (Σ_i [g_i]×ᵀ [g_i]×)⁻¹`` (``g_i`` the fiducials about their centroid).

Failures: **dropouts** (per marker, Poisson starts at ``dropout_rate_hz``, each lasting
``dropout_duration_s``, from a seeded generator separate from the noise: the marker is
reported ``MISSING`` for that time); **field of view** (a marker whose normal — its ``z`` axis
— is more than ``max_view_angle_deg`` from the line to the camera, or that is behind the
camera, is ``OUT_OF_VIEW``); **line of sight** (:meth:`SimTracker.set_line_of_sight` blocks a
marker: ``BLOCKED``); **freeze** (:meth:`SimTracker.set_frozen`: no more frames, the poses go
``STALE`` after ``stale_after_s``).

Time: the tracker runs on the robot's clock (``measured_cp().t_s``, the simulator's time),
at ``frame_rate_hz``: :meth:`SimTracker.pose` takes a new frame when one is due (missed
frames are skipped, not caught up), :meth:`SimTracker.capture` takes one at once. Pure
module, no threads: the loop thread owns it (it is not locked; others read the loop's
snapshot).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from ..calibration.registration import rigid_fit_batch
from ..frames import apply, compose, invert_rigid, make_transform
from ..robots import kinematics as kin
from .base import (
    DEFAULT_STALE_AFTER_S,
    MarkerPose,
    invalid_pose,
    mark_stale,
)

__all__ = [
    "DEFAULT_DRILL_GEOMETRY_MM",
    "DEFAULT_REF_GEOMETRY_MM",
    "FUSIONTRACK_FIDUCIAL_SIGMA_MM",
    "SimTracker",
    "SimTrackerConfig",
    "look_at",
]

#: Per-axis fiducial noise of the model (mm), FusionTrack-class.
FUSIONTRACK_FIDUCIAL_SIGMA_MM = 0.02


def _centred(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    out = p - p.mean(axis=0)
    out.setflags(write=False)
    return out


#: Drill marker fiducials (4, 3) in its frame (mm): asymmetric, planar (z = 0), centroid at
#: the origin, ≈ 50 mm across.
DEFAULT_DRILL_GEOMETRY_MM = _centred([[0.0, 0.0, 0.0], [45.0, 0.0, 0.0], [20.0, 50.0, 0.0],
                                      [-25.0, 35.0, 0.0]])
#: Reference (anatomy holder) marker fiducials (4, 3), mm: another asymmetric layout.
DEFAULT_REF_GEOMETRY_MM = _centred([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, 40.0, 0.0],
                                    [50.0, 55.0, 0.0]])

#: Direction (robot frame) from the workspace to the camera in the default scene.
_CAMERA_DIRECTION_ROBOT = np.array([1.0, 0.35, 0.6]) / np.linalg.norm([1.0, 0.35, 0.6])
_CAMERA_DISTANCE_MM = 1200.0


def look_at(p_robot_target, direction_to_camera_robot, distance_mm: float) -> np.ndarray:
    """``T_robot_tracker`` (4, 4) of a camera ``distance_mm`` from ``p_robot_target`` along
    ``direction_to_camera_robot`` (3,), looking at the target: tracker ``z`` is the viewing
    direction (camera → scene), ``y`` points down (robot −z projected), ``x = y × z``."""
    d = np.asarray(direction_to_camera_robot, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = -d
    up = np.array([0.0, 0.0, 1.0])
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_transform(np.column_stack([x, y, z]),
                          np.asarray(p_robot_target, dtype=np.float64) + distance_mm * d)


def _facing(normal_robot, spin_rad: float) -> np.ndarray:
    """A rotation (3, 3) whose ``z`` column is ``normal_robot``, spun by ``spin_rad``."""
    z = np.asarray(normal_robot, dtype=np.float64)
    z = z / np.linalg.norm(z)
    a = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(spin_rad), math.sin(spin_rad)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


@dataclass
class SimTrackerConfig:
    """Everything that defines the simulated tracker and its scene.

    Transforms left ``None`` take defaults built from the robot's home pose (q = 0): the
    camera 1200 mm from the home burr centre, up and to the robot's +x side, looking at it;
    the drill marker on the drill body (≈ 60 mm off the tool axis, 90 mm above the flange's
    tip side), facing the camera at home; the reference marker on the anatomy holder 80 mm
    from the home burr, facing the camera; ``T_image_robot`` identity (give the world's
    registration, e.g. ``invert(rig.T_robot_image)``, to make the scene agree with the
    anatomy). ``T_ref_image`` is derived from ``T_image_robot`` unless given, in which case it
    wins and ``T_image_robot`` follows from it.
    """

    fiducial_sigma_mm: float = FUSIONTRACK_FIDUCIAL_SIGMA_MM
    depth_sigma_factor: float = 1.0
    frame_rate_hz: float = 335.0
    stale_after_s: float = DEFAULT_STALE_AFTER_S
    dropout_rate_hz: float = 0.0
    dropout_duration_s: float = 0.05
    max_view_angle_deg: float = 80.0
    seed: int = 0
    drill_name: str = "drill"
    ref_name: str = "ref"
    drill_geometry_mm: np.ndarray = field(default_factory=lambda: DEFAULT_DRILL_GEOMETRY_MM)
    ref_geometry_mm: np.ndarray = field(default_factory=lambda: DEFAULT_REF_GEOMETRY_MM)
    T_ee_marker: np.ndarray | None = None
    T_tracker_robot: np.ndarray | None = None
    T_robot_ref: np.ndarray | None = None
    T_image_robot: np.ndarray | None = None
    T_ref_image: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("fiducial_sigma_mm", "depth_sigma_factor", "dropout_rate_hz",
                     "dropout_duration_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"SimTrackerConfig.{name} must be finite and ≥ 0, got {v!r}")
        for name in ("frame_rate_hz", "stale_after_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"SimTrackerConfig.{name} must be finite and > 0, got {v!r}")
        if not 0.0 < self.max_view_angle_deg <= 180.0:
            raise ValueError(f"SimTrackerConfig.max_view_angle_deg {self.max_view_angle_deg}"
                             ": in (0, 180]")
        if self.drill_name == self.ref_name:
            raise ValueError("SimTrackerConfig: drill_name and ref_name must differ")
        for name in ("drill_geometry_mm", "ref_geometry_mm"):
            g = np.asarray(getattr(self, name), dtype=np.float64)
            if g.ndim != 2 or g.shape[1] != 3 or len(g) < 3 or not np.isfinite(g).all():
                raise ValueError(f"SimTrackerConfig.{name} must be finite (N ≥ 3, 3) mm")
            s = np.linalg.svd(g - g.mean(axis=0), compute_uv=False)
            if s[1] < 1e-3 * max(s[0], 1e-12):
                raise ValueError(f"SimTrackerConfig.{name}: fiducials are collinear")
            setattr(self, name, g)


@dataclass
class _MarkerState:
    geometry: np.ndarray
    latest: MarkerPose
    blocked: bool = False
    dropout_until_s: float = -math.inf


class SimTracker:
    """The simulated optical tracker (a :class:`~console.tracking.base.Tracker`).

    ``robot``: the :class:`~console.robots.sim.SimulatedREMS` carrying the drill (read only
    through ``measured_cp``, ``T_ee_tip`` and its geometry). See the module docstring.
    """

    def __init__(self, robot, config: SimTrackerConfig | None = None) -> None:
        self.robot = robot
        self.config = cfg = config or SimTrackerConfig()
        self.stale_after_s = float(cfg.stale_after_s)
        self._period_s = 1.0 / float(cfg.frame_rate_hz)
        self._build_scene(cfg)
        noise_seq, drop_seq = np.random.SeedSequence(cfg.seed).spawn(2)
        self._rng_noise = np.random.default_rng(noise_seq)
        self._rng_drop = np.random.default_rng(drop_seq)
        self._sigma_axes = cfg.fiducial_sigma_mm * np.array([1.0, 1.0, cfg.depth_sigma_factor])
        self._cos_view = math.cos(math.radians(cfg.max_view_angle_deg))
        self._markers = {
            cfg.drill_name: _MarkerState(np.asarray(cfg.drill_geometry_mm, dtype=np.float64),
                                         invalid_pose(cfg.drill_name, "NEVER_SEEN")),
            cfg.ref_name: _MarkerState(np.asarray(cfg.ref_geometry_mm, dtype=np.float64),
                                       invalid_pose(cfg.ref_name, "NEVER_SEEN")),
        }
        self._frozen = False
        self._frame_lock = threading.Lock()
        self._last_frame_s: float | None = None
        self._next_frame_s = -math.inf
        self.frames = 0

    # ------------------------------------------------------------------ scene
    def _build_scene(self, cfg: SimTrackerConfig) -> None:
        geom = self.robot.config.geometry
        T_robot_tip_home = kin.forward_tip(np.zeros(5), geom)
        p_home = T_robot_tip_home[:3, 3]
        d = _CAMERA_DIRECTION_ROBOT
        if cfg.T_tracker_robot is None:
            T_tracker_robot = invert_rigid(look_at(p_home, d, _CAMERA_DISTANCE_MM))
        else:
            T_tracker_robot = np.asarray(cfg.T_tracker_robot, dtype=np.float64)
        if cfg.T_ee_marker is None:
            # At home R_robot_ee = I, so "facing the camera" in ee axes is d itself.
            T_ee_marker = make_transform(_facing(d, 0.4), [55.0, 20.0, -90.0])
        else:
            T_ee_marker = np.asarray(cfg.T_ee_marker, dtype=np.float64)
        if cfg.T_robot_ref is None:
            T_robot_ref = make_transform(_facing(d, -0.7), p_home + [0.0, -80.0, -40.0])
        else:
            T_robot_ref = np.asarray(cfg.T_robot_ref, dtype=np.float64)
        for name, T in (("T_tracker_robot", T_tracker_robot), ("T_ee_marker", T_ee_marker),
                        ("T_robot_ref", T_robot_ref)):
            invert_rigid(T)  # raises ValueError if not rigid
            setattr(self, "_" + name, T.copy())
        T_tracker_ref = T_tracker_robot @ T_robot_ref
        if cfg.T_ref_image is not None:
            self._T_ref_image = np.asarray(cfg.T_ref_image, dtype=np.float64).copy()
            invert_rigid(self._T_ref_image)
        else:
            T_image_robot = (np.eye(4) if cfg.T_image_robot is None
                             else np.asarray(cfg.T_image_robot, dtype=np.float64))
            # T_ref_image = T_ref_tracker @ T_tracker_robot @ T_robot_image
            self._T_ref_image = compose(invert_rigid(T_tracker_ref), T_tracker_robot,
                                        invert_rigid(T_image_robot))
        self._T_tracker_ref = T_tracker_ref

    # ------------------------------------------------------------------ ground truth
    @property
    def T_ee_marker(self) -> np.ndarray:
        """True hand-eye: the drill marker in the flange frame (4, 4), mm."""
        return self._T_ee_marker.copy()

    @property
    def T_tracker_robot(self) -> np.ndarray:
        """True pose of the robot base in the tracker frame (4, 4), mm."""
        return self._T_tracker_robot.copy()

    @property
    def T_robot_tracker(self) -> np.ndarray:
        """True robot-world transform (what hand-eye calibration estimates as ``Y``)."""
        return invert_rigid(self._T_tracker_robot)

    @property
    def T_robot_ref(self) -> np.ndarray:
        """True pose of the reference marker (anatomy holder) in the robot frame."""
        return self._T_robot_ref.copy()

    @property
    def T_tracker_ref(self) -> np.ndarray:
        """True pose of the reference marker in the tracker frame (moves only by
        :meth:`move_reference`)."""
        return self._T_tracker_ref.copy()

    def move_reference(self, T_robot_ref: np.ndarray) -> None:
        """The anatomy holder (reference marker and the anatomy on it) moved to
        ``T_robot_ref`` (4, 4, mm, robot frame): patient motion. ``T_ref_image`` is kept, so
        the true ``T_image_robot`` changes with it."""
        T = np.asarray(T_robot_ref, dtype=np.float64).reshape(4, 4)
        invert_rigid(T)  # raises ValueError if not rigid
        self._T_robot_ref = T.copy()
        self._T_tracker_ref = self._T_tracker_robot @ self._T_robot_ref

    @property
    def T_ref_image(self) -> np.ndarray:
        """True image → reference-marker transform (CT registered to the holder)."""
        return self._T_ref_image.copy()

    @property
    def T_image_robot(self) -> np.ndarray:
        """True ``T_image_robot = T_image_ref @ T_ref_tracker @ T_tracker_robot``."""
        return compose(invert_rigid(self._T_ref_image), invert_rigid(self._T_tracker_ref),
                       self._T_tracker_robot)

    @property
    def p_ee_tip(self) -> np.ndarray:
        """True burr centre in the flange frame (3,), mm (the simulator's ``T_ee_tip``)."""
        return self.robot.T_ee_tip[:3, 3].copy()

    @property
    def p_marker_tip(self) -> np.ndarray:
        """True burr centre in the drill-marker frame (3,), mm: ``T_marker_ee @ p_ee_tip``
        (what pivot calibration estimates)."""
        return apply(invert_rigid(self._T_ee_marker), self.p_ee_tip)

    def geometry(self, name: str) -> np.ndarray:
        """The fiducials (N, 3) of marker ``name`` in its own frame, mm."""
        return self._state(name).geometry.copy()

    def true_pose(self, name: str, T_robot_ee: np.ndarray | None = None) -> np.ndarray:
        """Noise-free ``T_tracker_marker`` (4, 4) of ``name`` at ``T_robot_ee`` (default: the
        robot's current ``measured_cp``)."""
        self._state(name)
        if name == self.config.ref_name:
            return self._T_tracker_ref.copy()
        if T_robot_ee is None:
            T_robot_ee = self.robot.measured_cp().T
        return compose(self._T_tracker_robot, T_robot_ee, self._T_ee_marker)

    # ------------------------------------------------------------------ faults
    def set_line_of_sight(self, name: str, clear: bool) -> None:
        """Block (``clear=False``) or restore the line of sight to marker ``name``."""
        self._state(name).blocked = not clear

    def set_frozen(self, frozen: bool) -> None:
        """Stop (True) or restart taking frames; frozen poses go stale after the age limit."""
        self._frozen = bool(frozen)

    # ------------------------------------------------------------------ Tracker protocol
    def markers(self) -> tuple[str, ...]:
        return tuple(self._markers)

    def now_s(self) -> float:
        """The simulator's clock (s): the robot's latest ``measured_cp().t_s``."""
        return float(self.robot.measured_cp().t_s)

    def pose(self, name: str) -> MarkerPose:
        """Latest pose of ``name`` (a new frame first when one is due), judged for age."""
        state = self._state(name)
        now = self._tick()
        return mark_stale(state.latest, now, self.stale_after_s)

    def poses(self) -> dict[str, MarkerPose]:
        now = self._tick()
        return {n: mark_stale(s.latest, now, self.stale_after_s)
                for n, s in self._markers.items()}

    def close(self) -> None:
        self._frozen = True

    # ------------------------------------------------------------------ frames
    def _state(self, name: str) -> _MarkerState:
        try:
            return self._markers[name]
        except KeyError:
            raise KeyError(f"unknown marker {name!r}; this tracker has "
                           f"{', '.join(self._markers)}") from None

    def _tick(self) -> float:
        # The loop thread (a followed reference marker) and the UI thread (the wizard) both
        # read: one frame per period, taken by whichever comes first.
        with self._frame_lock:
            now = self.now_s()
            if not self._frozen and now >= self._next_frame_s:
                self._capture_at(now)
        return now

    def capture(self) -> dict[str, MarkerPose]:
        """Take one frame now (even if none is due, unless frozen) and return its poses."""
        with self._frame_lock:
            now = self.now_s()
            if not self._frozen:
                self._capture_at(now)
            return {n: s.latest for n, s in self._markers.items()}

    def _capture_at(self, now: float) -> None:
        cfg = self.config
        dt = self._period_s if self._last_frame_s is None else max(now - self._last_frame_s, 0)
        self._last_frame_s = now
        nxt = self._next_frame_s + self._period_s
        self._next_frame_s = nxt if nxt > now else now + self._period_s
        self.frames += 1
        cp = self.robot.measured_cp()
        T_cam_robot = self._T_tracker_robot
        for name, state in self._markers.items():
            if name == cfg.ref_name:
                T_true = self._T_tracker_ref
            elif cp.ok:
                T_true = T_cam_robot @ cp.T @ self._T_ee_marker
            else:
                state.latest = invalid_pose(name, "MISSING", now)
                continue
            state.latest = self._measure(name, state, T_true, now, dt)

    def _in_dropout(self, state: _MarkerState, now: float, dt: float) -> bool:
        cfg = self.config
        if now < state.dropout_until_s:
            return True
        if cfg.dropout_rate_hz > 0.0:
            if self._rng_drop.random() < -math.expm1(-cfg.dropout_rate_hz * dt):
                state.dropout_until_s = now + cfg.dropout_duration_s
                return True
        return False

    def _out_of_view(self, T_true: np.ndarray) -> bool:
        p = T_true[:3, 3]
        dist = float(np.linalg.norm(p))
        if p[2] <= 0.0 or dist == 0.0:
            return True  # behind the camera
        # Marker normal vs the direction from the marker to the camera (−p).
        return float(T_true[:3, 2] @ (-p)) / dist < self._cos_view

    def _measure(self, name: str, state: _MarkerState, T_true: np.ndarray, now: float,
                 dt: float) -> MarkerPose:
        if state.blocked:
            return invalid_pose(name, "BLOCKED", now)
        if self._out_of_view(T_true):
            return invalid_pose(name, "OUT_OF_VIEW", now)
        if self._in_dropout(state, now, dt):
            return invalid_pose(name, "MISSING", now)
        g = state.geometry
        fid = g @ T_true[:3, :3].T + T_true[:3, 3]
        fid = fid + self._rng_noise.standard_normal(fid.shape) * self._sigma_axes
        T_fit = rigid_fit_batch(g, fid)
        r = g @ T_fit[:3, :3].T + T_fit[:3, 3] - fid
        fit_err = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
        return MarkerPose(name, now, T_fit, valid=True, visible=True, fit_error_mm=fit_err)
