"""Kinematics of the REMS (Galen Robotics) 5-DOF robot: forward, inverse, geometric Jacobian.

A plausible model, not the manufacturer's geometry
--------------------------------------------------
docs/backends.md describes the REMS only as "a linear delta stage (three prismatic carriages
at 120°) +
roll + tilt" with approximate joint limits. This module models exactly that structure; every
dimension is a parameter of :class:`RemsGeometry` whose defaults are plausible numbers, not
Galen's. Replace them (``dataclasses.replace``) when real numbers exist; nothing else changes.

The model
---------
* **Linear delta stage.** Three vertical rails at angles ``θ_i`` (default ``90° + 120°·i``)
  around the robot z axis. Carriage ``i`` slides on rail ``i``; ``c_i`` (mm) is the height of
  its arm pivots. Each carriage is joined to a *platform* by a parallelogram arm of length
  ``L``: the parallelogram keeps the platform's orientation fixed, so the platform only
  translates. Its top pivots lie at ``rail_radius`` from the z axis, its bottom pivots at
  ``platform_radius`` from the platform centre along the same direction ``u_i``; so the
  platform centre ``p`` lies on the sphere of radius ``L`` about ::

      s_i = (rail_radius − platform_radius) · u_i + c_i · e_z,   u_i = (cos θ_i, sin θ_i, 0)
      |p − s_i| = L    (i = 1, 2, 3)

  Forward: the intersection of the three spheres (closed form; two mirror solutions across
  the plane of the ``s_i``: the one **below** the carriages is the mechanism's assembly
  mode). Inverse: ``c_i = p_z + sqrt(L² − |p_xy − s_i,xy|²)``.
* **Roll** (``q[3]``, rad) about the robot x axis through the point ``p_platform_roll`` of
  the platform, then **tilt** (``q[4]``, rad) about the rolled y axis through
  ``p_roll_tilt``; the force-sensor flange ``ee`` sits at ``p_tilt_ee`` after the tilt, and
  the burr centre ``tip`` at ``p_ee_tip`` in ``ee`` (default 150 mm along −z: the drill points
  along −z of ``ee``). The flange orientation is ``R_robot_ee = Rx(roll) · Ry(tilt)``:

  - ``roll = tilt = 0``: ``ee`` axes = robot axes, the drill points straight down (−z);
  - ``roll = +π/2``: the drill points along robot **+y** (``Rx(π/2)`` takes −z to +y);
  - ``tilt > 0`` (at roll 0): the drill swings toward robot **−x** (``Ry`` takes −z to
    ``(−sin tilt, 0, −cos tilt)``).

Frames (``T_<to>_<from>``, docs/architecture.md)
-------------------------------------
``robot``     base; z up along the rails, origin on the rails' axis at carriage height 0.
``platform``  the translating platform: origin at its centre ``p``, axes parallel to ``robot``.
``roll``      after the roll joint: origin on the roll axis, x = roll axis = robot x.
``tilt``      after the tilt joint: origin on the tilt axis, y = tilt axis.
``ee``        the flange / force sensor (axes = ``tilt`` axes).
``tip``       the burr centre (axes kept parallel to ``ee`` here; the drill marker frame
              of the calibration is not part of this model).

Joint vector ``q`` (5,) = ``[c1, c2, c3 (mm), roll (rad), tilt (rad)]``. Units mm, rad, s.

Geometric Jacobian
------------------
``J(q)`` (6, 5) maps ``q̇`` to the twist of a point of the tool (``tip`` or ``ee`` origin)::

    [v_robot_point (mm/s); ω_robot (rad/s)] = J(q) · q̇

both expressed in ``robot`` axes (ω is the body's angular velocity, ``Ṙ Rᵀ = [ω]×``). Delta
columns: differentiating the constraints gives ``(p − s_i) · ṗ = (p − s_i)_z ċ_i``, i.e.
``A ṗ = B ċ`` with rows ``A_i = (p − s_i)ᵀ`` and ``B = diag((p − s_i)_z)``, so
``ṗ = A⁻¹ B ċ`` (the platform does not rotate: ω = 0). Roll column: ``[e_x × (x − o_roll);
e_x]``; tilt column: ``[a × (x − o_tilt); a]`` with ``a = Rx(roll) e_y``.

Singularities
-------------
``A`` is singular exactly when the platform lies in the plane of the three ``s_i`` (the two
sphere-intersection solutions merge: the parallel singularity between the assembly modes);
``B`` is singular when an arm is horizontal (a serial singularity). Forward kinematics refuses
arms that do not point down from their carriage; the Jacobian refuses (numerically) coplanar
arms. Tilt limits inside ``±π/2`` keep roll and tilt independent (``ω`` columns ``e_x`` and
``Rx(roll) e_y`` are always orthogonal), so the full Jacobian has rank 5 wherever the delta
is regular.

Hot path
--------
The numpy functions validate their inputs (API boundary; they raise ValueError naming the
value that is wrong). :func:`forward_tip_into`, :func:`jacobian_into` and
:func:`forward_tip_jacobian_into` are the same math as ``nogil`` numba kernels for the 1 kHz
simulator: parameters packed once by :func:`kernel_params`, results written into
caller-owned arrays, nothing allocated, nothing raised: they return a status code
(:data:`KIN_OK` …) and fill the outputs with NaN on failure (invalid, never a plausible
number).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
from numba import njit

from console.frames import (
    axis_angle_to_matrix,
    compose,
    is_rigid,
    make_transform,
    rotation_angle_between,
)

__all__ = [
    "JOINT_NAMES",
    "KIN_ARM_UP",
    "KIN_OK",
    "KIN_SINGULAR",
    "KIN_UNREACHABLE",
    "N_JOINTS",
    "POINT_EE",
    "POINT_TIP",
    "RemsGeometry",
    "arm_pivots",
    "clamp_to_limits",
    "delta_forward",
    "delta_inverse",
    "delta_jacobian",
    "forward",
    "forward_tip",
    "forward_tip_into",
    "forward_tip_jacobian_into",
    "frame_transforms",
    "inverse",
    "inverse_tip",
    "jacobian",
    "jacobian_into",
    "kernel_params",
    "kin_status_message",
    "limit_violations",
    "roll_tilt_from_tool_axis",
    "scale_to_velocity_limits",
    "tool_axis_from_roll_tilt",
    "within_limits",
]

N_JOINTS = 5
JOINT_NAMES = ("carriage1", "carriage2", "carriage3", "roll", "tilt")
_JOINT_UNITS = ("mm", "mm", "mm", "rad", "rad")

_DEFAULT_RAIL_ANGLES = (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)

# The delta is treated as singular when |det A| / (|A_1| |A_2| |A_3|) — the volume spanned by
# the three unit arm directions, 1 for orthogonal arms, 0 for coplanar ones — is below this.
_SINGULAR_VOLUME = 1e-9
# A tool axis whose y/z part is shorter than this has no defined roll (tilt = ±π/2).
_AXIS_EPS = 1e-9

_EX = np.array([1.0, 0.0, 0.0])
_EY = np.array([0.0, 1.0, 0.0])

# --------------------------------------------------------------------------- geometry


def _real(owner: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return float(value)


def _real_tuple(owner: str, name: str, value, n: int) -> tuple[float, ...]:
    try:
        items = tuple(value)
    except TypeError:
        raise ValueError(
            f"{owner}.{name} must be a sequence of {n} numbers, got {value!r}"
        ) from None
    if len(items) != n:
        raise ValueError(f"{owner}.{name} must have {n} entries, got {len(items)}")
    return tuple(_real(owner, f"{name}[{i}]", v) for i, v in enumerate(items))


@dataclass(frozen=True)
class RemsGeometry:
    """Dimensions and joint limits of the REMS model (plausible defaults, not Galen's numbers).

    Lengths in mm, angles in rad; points are ``p_<frame>_<point>`` (mm, in ``<frame>`` axes).

    ``rail_radius`` (175): horizontal distance of a carriage's arm pivots from the robot z
    axis. ``platform_radius`` (50): of the platform's arm pivots from its centre. Their
    difference, ``effective_radius`` (125), is all the kinematics sees. ``arm_length`` (300):
    parallelogram arm length, pivot to pivot; with equal carriages the platform hangs
    ``home_depth = sqrt(300² − 125²) ≈ 272.7`` mm below them. ``rail_angles_rad``: rail
    directions ``θ_i`` about robot z (default 90°, 210°, 330°).
    ``p_platform_roll`` (0, 0, −40): a point of the roll axis (robot x direction) in
    ``platform``. ``p_roll_tilt`` (0, 0, −60): a point of the tilt axis (``roll`` y) in
    ``roll``. ``p_tilt_ee`` (0, 0, −30): the flange in ``tilt``. ``p_ee_tip`` (0, 0, −150): the
    burr centre in ``ee`` (tool length 150 mm along −z; set it from the pivot and hand-eye
    calibration). At home the burr is 280 mm below the platform centre.
    ``q_min``, ``q_max`` (5,): joint limits (docs/backends.md: carriages −270…+260 mm, roll ±1.57
    rad, tilt −1.04…0.96 rad). ``qdot_max`` (5,): joint speed limits (50 mm/s, 1 rad/s).

    Validated on construction (ValueError naming the field): finite numbers, positive
    lengths, ``platform_radius < rail_radius``, an arm longer than the effective radius (the
    platform reaches the axis), rails that are not (nearly) collinear, ``q_min < q_max``,
    roll limits within ±π, tilt limits strictly within ±π/2 (so that roll/tilt are unique
    for a tool axis), ``qdot_max > 0``.
    """

    rail_radius: float = 175.0
    platform_radius: float = 50.0
    arm_length: float = 300.0
    rail_angles_rad: tuple[float, float, float] = _DEFAULT_RAIL_ANGLES
    p_platform_roll: tuple[float, float, float] = (0.0, 0.0, -40.0)
    p_roll_tilt: tuple[float, float, float] = (0.0, 0.0, -60.0)
    p_tilt_ee: tuple[float, float, float] = (0.0, 0.0, -30.0)
    p_ee_tip: tuple[float, float, float] = (0.0, 0.0, -150.0)
    q_min: tuple[float, float, float, float, float] = (-270.0, -270.0, -270.0, -1.57, -1.04)
    q_max: tuple[float, float, float, float, float] = (260.0, 260.0, 260.0, 1.57, 0.96)
    qdot_max: tuple[float, float, float, float, float] = (50.0, 50.0, 50.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        own = "RemsGeometry"
        for name in ("rail_radius", "platform_radius", "arm_length"):
            object.__setattr__(self, name, _real(own, name, getattr(self, name)))
        for name, n in (("rail_angles_rad", 3), ("p_platform_roll", 3), ("p_roll_tilt", 3),
                        ("p_tilt_ee", 3), ("p_ee_tip", 3), ("q_min", 5), ("q_max", 5),
                        ("qdot_max", 5)):
            object.__setattr__(self, name, _real_tuple(own, name, getattr(self, name), n))
        for name in ("rail_radius", "platform_radius", "arm_length"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{own}.{name} must be > 0 mm, got {getattr(self, name)}")
        if not self.platform_radius < self.rail_radius:
            raise ValueError(
                f"{own}.platform_radius ({self.platform_radius}) must be < rail_radius "
                f"({self.rail_radius}): the arms need a horizontal lever"
            )
        if not self.arm_length > self.effective_radius:
            raise ValueError(
                f"{own}.arm_length ({self.arm_length} mm) must exceed rail_radius − "
                f"platform_radius ({self.effective_radius} mm) for the platform to reach the axis"
            )
        b = self.sphere_centres_xy()
        d1, d2 = b[1] - b[0], b[2] - b[0]
        area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])
        # An equilateral layout has area 1.299 R²; a tenth of R² is already badly conditioned.
        if area < 0.1 * self.effective_radius**2:
            raise ValueError(
                f"{own}.rail_angles_rad {self.rail_angles_rad} put the rails (nearly) in a line"
            )
        lo, hi = np.array(self.q_min), np.array(self.q_max)
        for i in range(N_JOINTS):
            if not lo[i] < hi[i]:
                raise ValueError(
                    f"{own}: q_min[{i}] ({lo[i]}) must be < q_max[{i}] ({hi[i]}) "
                    f"({JOINT_NAMES[i]})"
                )
        if lo[3] < -math.pi or hi[3] > math.pi:
            raise ValueError(f"{own}: roll limits ({lo[3]}, {hi[3]}) must lie within ±π")
        if lo[4] <= -math.pi / 2 or hi[4] >= math.pi / 2:
            raise ValueError(
                f"{own}: tilt limits ({lo[4]}, {hi[4]}) must lie strictly within ±π/2"
            )
        for i, v in enumerate(self.qdot_max):
            if not v > 0.0:
                raise ValueError(f"{own}.qdot_max[{i}] must be > 0, got {v}")

    @property
    def effective_radius(self) -> float:
        """``rail_radius − platform_radius`` (mm): horizontal radius of the sphere centres."""
        return self.rail_radius - self.platform_radius

    @property
    def home_depth(self) -> float:
        """Height (mm) of the carriages above the platform when all three are equal."""
        return math.sqrt(self.arm_length**2 - self.effective_radius**2)

    def rail_directions(self) -> np.ndarray:
        """Unit horizontal directions ``u_i`` of the rails, (3, 3), robot frame (row i)."""
        a = np.array(self.rail_angles_rad)
        return np.column_stack([np.cos(a), np.sin(a), np.zeros(3)])

    def sphere_centres_xy(self) -> np.ndarray:
        """Horizontal part of the sphere centres ``s_i`` (3, 2), robot frame, mm (row i)."""
        return self.effective_radius * self.rail_directions()[:, :2]

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q_min, q_max)`` as (5,) arrays (mm, mm, mm, rad, rad)."""
        return np.array(self.q_min), np.array(self.q_max)

    def T_ee_tip(self) -> np.ndarray:
        """``T_ee_tip`` (4, 4): the burr centre at ``p_ee_tip``, axes parallel to ``ee``."""
        return make_transform(np.eye(3), self.p_ee_tip)


# --------------------------------------------------------------------------- validation


def _as_vector(x, name: str, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a!r}")
    return a


def _check_geom(geom) -> RemsGeometry:
    if not isinstance(geom, RemsGeometry):
        raise ValueError(f"geom must be a RemsGeometry, got {type(geom).__name__}")
    return geom


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in np.asarray(v).ravel()) + "]"


# --------------------------------------------------------------------------- delta stage


def delta_forward(c, geom: RemsGeometry) -> np.ndarray:
    """Platform centre ``p_robot_platform`` (3,) mm of carriage positions ``c`` (3,) mm.

    Closed-form intersection of the three arm spheres ``|p − s_i| = L``: subtracting sphere 1
    from spheres 2 and 3 leaves two linear equations, which give ``p_xy`` as a linear
    function of ``p_z``; sphere 1 then gives a quadratic in ``p_z`` whose lower root is the
    platform below the carriages (solved in heights relative to ``c_1``, with the
    cancellation-free form of the quadratic formula). Raises ValueError naming ``c`` if the
    spheres do not meet (carriage differences too large for the arms) or if an arm would not
    point down from its carriage.
    """
    geom = _check_geom(geom)
    c = _as_vector(c, "c", 3)
    L = geom.arm_length
    b = geom.sphere_centres_xy()
    cs = c - c[0]
    M = 2.0 * np.array([b[1] - b[0], b[2] - b[0]])
    k = np.array([b[j] @ b[j] - b[0] @ b[0] + cs[j] ** 2 for j in (1, 2)])
    M_inv = np.linalg.inv(M)
    e = M_inv @ k  # p_xy = e + f · z'   (z' = p_z − c_1)
    f = -2.0 * (M_inv @ cs[1:])
    g = e - b[0]
    a = f @ f + 1.0
    hb = g @ f
    cq = g @ g - L * L
    disc = hb * hb - a * cq
    if disc < 0.0:
        raise ValueError(
            f"delta_forward: carriages c = {_fmt(c)} mm are not reachable: the arms "
            f"(L = {L} mm) cannot meet at one platform (carriage differences too large)"
        )
    root = math.sqrt(disc)
    z = (-hb - root) / a if hb >= 0.0 else cq / (root - hb)
    p = np.array([e[0] + f[0] * z, e[1] + f[1] * z, z + c[0]])
    up = np.nonzero(p[2] >= c)[0]
    if up.size:
        raise ValueError(
            f"delta_forward: carriages c = {_fmt(c)} mm put the platform at z = {p[2]:.6g} "
            f"mm, not below carriage(s) {[int(i) + 1 for i in up]}: arm outside its range"
        )
    return p


def delta_inverse(p_robot_platform, geom: RemsGeometry) -> np.ndarray:
    """Carriage positions ``c`` (3,) mm that put the platform centre at ``p`` (3,) mm, robot.

    ``c_i = p_z + sqrt(L² − |p_xy − s_i,xy|²)`` (each carriage above the platform). Raises
    ValueError naming ``p`` if an arm cannot reach it horizontally. The result is the
    configuration :func:`delta_forward` returns: with all arms pointing down the platform is
    below the plane of the sphere centres (lower root). No reachable point of the default
    geometry, nor of randomly drawn rail layouts, was found on the other side; the round-trip
    tests check it. Joint limits are not checked here (see :func:`inverse`).
    """
    geom = _check_geom(geom)
    p = _as_vector(p_robot_platform, "p_robot_platform", 3)
    b = geom.sphere_centres_xy()
    L = geom.arm_length
    h2 = L * L - np.sum((p[:2] - b) ** 2, axis=1)
    short = np.nonzero(h2 <= 0.0)[0]
    if short.size:
        raise ValueError(
            f"delta_inverse: platform p = {_fmt(p)} mm is out of reach of arm(s) "
            f"{[int(i) + 1 for i in short]} (horizontal distance ≥ L = {L} mm)"
        )
    return p[2] + np.sqrt(h2)


def _delta_jacobian(p: np.ndarray, c: np.ndarray, geom: RemsGeometry) -> np.ndarray:
    b = geom.sphere_centres_xy()
    A = np.column_stack([p[0] - b[:, 0], p[1] - b[:, 1], p[2] - c])
    volume = np.linalg.det(A) / np.prod(np.linalg.norm(A, axis=1))
    if abs(volume) < _SINGULAR_VOLUME:
        raise ValueError(
            f"delta_jacobian: carriages c = {_fmt(c)} mm are at a parallel singularity "
            "(the three arms are coplanar)"
        )
    return np.linalg.solve(A, np.diag(A[:, 2]))


def delta_jacobian(c, geom: RemsGeometry) -> np.ndarray:
    """``∂p_robot_platform / ∂c`` (3, 3), mm/mm: platform velocity per carriage velocity.

    ``A⁻¹ B`` with ``A_i = (p − s_i)ᵀ`` and ``B = diag((p − s_i)_z)`` (module docstring).
    Raises ValueError where :func:`delta_forward` does, or at a parallel singularity.
    """
    geom = _check_geom(geom)
    c = _as_vector(c, "c", 3)
    return _delta_jacobian(delta_forward(c, geom), c, geom)


def arm_pivots(c, geom: RemsGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The arms' end points for drawing: ``(top (3, 3), bottom (3, 3))``, robot frame, mm.

    Row ``i``: the pivot on carriage ``i`` (``rail_radius · u_i + c_i e_z``) and the pivot on
    the platform (``p + platform_radius · u_i``); each pair is ``arm_length`` apart.
    """
    geom = _check_geom(geom)
    c = _as_vector(c, "c", 3)
    p = delta_forward(c, geom)
    u = geom.rail_directions()
    top = geom.rail_radius * u + np.outer(c, [0.0, 0.0, 1.0])
    return top, p + geom.platform_radius * u


# --------------------------------------------------------------------------- forward


def _wrist(p: np.ndarray, roll: float, tilt: float, geom: RemsGeometry) -> dict[str, np.ndarray]:
    """``T_robot_<frame>`` for platform, roll, tilt, ee, tip given the platform centre ``p``."""
    T_robot_platform = make_transform(np.eye(3), p)
    T_platform_roll = make_transform(axis_angle_to_matrix(_EX, roll), geom.p_platform_roll)
    T_roll_tilt = make_transform(axis_angle_to_matrix(_EY, tilt), geom.p_roll_tilt)
    T_tilt_ee = make_transform(np.eye(3), geom.p_tilt_ee)
    T_robot_roll = compose(T_robot_platform, T_platform_roll)
    T_robot_tilt = compose(T_robot_roll, T_roll_tilt)
    T_robot_ee = compose(T_robot_tilt, T_tilt_ee)
    return {
        "platform": T_robot_platform,
        "roll": T_robot_roll,
        "tilt": T_robot_tilt,
        "ee": T_robot_ee,
        "tip": compose(T_robot_ee, geom.T_ee_tip()),
    }


def frame_transforms(q, geom: RemsGeometry) -> dict[str, np.ndarray]:
    """Every frame of the chain: ``{"platform", "roll", "tilt", "ee", "tip"}`` → ``T_robot_<f>``.

    ``q`` (5,) ``[c1, c2, c3 mm, roll, tilt rad]``; each value (4, 4), robot frame, mm. For a
    scene tree that mirrors the frames (docs/architecture.md). Raises ValueError like
    :func:`delta_forward`. Joint limits are not checked.
    """
    geom = _check_geom(geom)
    q = _as_vector(q, "q", N_JOINTS)
    return _wrist(delta_forward(q[:3], geom), q[3], q[4], geom)


def forward(q, geom: RemsGeometry) -> np.ndarray:
    """``T_robot_ee`` (4, 4), mm: the flange pose for joints ``q`` (5,); see frame_transforms."""
    return frame_transforms(q, geom)["ee"]


def forward_tip(q, geom: RemsGeometry) -> np.ndarray:
    """``T_robot_tip`` (4, 4), mm: the burr-centre pose for joints ``q`` (5,)."""
    return frame_transforms(q, geom)["tip"]


def tool_axis_from_roll_tilt(roll: float, tilt: float) -> np.ndarray:
    """Unit drill direction (3,), robot frame: ``−z`` of ``ee`` = ``−Rx(roll) Ry(tilt) e_z``.

    ``(0, 0, −1)`` at zero; ``(0, 1, 0)`` at roll = π/2; ``(−sin t, 0, −cos t)`` at roll 0.
    """
    roll, tilt = float(roll), float(tilt)
    if not (math.isfinite(roll) and math.isfinite(tilt)):
        raise ValueError(f"roll, tilt must be finite, got {roll!r}, {tilt!r}")
    sr, cr, st, ct = math.sin(roll), math.cos(roll), math.sin(tilt), math.cos(tilt)
    return np.array([-st, sr * ct, -cr * ct])


def roll_tilt_from_tool_axis(tool_axis_robot) -> tuple[float, float]:
    """``(roll, tilt)`` (rad) whose drill direction (``−z`` of ``ee``) is ``tool_axis_robot``.

    ``tool_axis_robot`` (3,), robot frame, normalised here. The unique solution with
    ``tilt ∈ [−π/2, π/2]``, ``roll ∈ (−π, π]``: ``tilt = atan2(−d_x, |d_yz|)``, ``roll =
    atan2(d_y, −d_z)``. Raises ValueError for a zero axis or one along ±x (roll undefined).
    Limits are not checked.
    """
    d = _as_vector(tool_axis_robot, "tool_axis_robot", 3)
    norm = np.linalg.norm(d)
    if norm < _AXIS_EPS:
        raise ValueError("tool_axis_robot has (near) zero length")
    d = d / norm
    yz = math.hypot(d[1], d[2])
    if yz < _AXIS_EPS:
        raise ValueError(
            f"tool_axis_robot {_fmt(d)} is along robot ±x: tilt = ±π/2, roll undefined"
        )
    return math.atan2(d[1], -d[2]), math.atan2(-d[0], yz)


# --------------------------------------------------------------------------- inverse


def limit_violations(q, geom: RemsGeometry, tol: float = 0.0) -> list[str]:
    """Human-readable list of the joints of ``q`` (5,) outside ``[q_min − tol, q_max + tol]``."""
    geom = _check_geom(geom)
    q = _as_vector(q, "q", N_JOINTS)
    lo, hi = geom.limits()
    return [
        f"{JOINT_NAMES[i]} = {q[i]:.6g} {_JOINT_UNITS[i]} not in [{lo[i]:g}, {hi[i]:g}]"
        for i in range(N_JOINTS)
        if not (lo[i] - tol <= q[i] <= hi[i] + tol)
    ]


def _finish_inverse(p: np.ndarray, roll: float, tilt: float, geom: RemsGeometry,
                    check_limits: bool) -> np.ndarray:
    q = np.concatenate([delta_inverse(p, geom), [roll, tilt]])
    if check_limits:
        bad = limit_violations(q, geom)
        if bad:
            raise ValueError("inverse: target needs joints outside their limits: " + "; ".join(bad))
    return q


def inverse_tip(p_robot_tip, roll: float, tilt: float, geom: RemsGeometry, *,
                check_limits: bool = True) -> np.ndarray:
    """Joints ``q`` (5,) placing the burr centre at ``p_robot_tip`` (3,) mm with ``roll, tilt``.

    The wrist offsets are removed (``p = p_tip − T_platform_tip(roll, tilt) translation``) and
    :func:`delta_inverse` gives the carriages. Use :func:`roll_tilt_from_tool_axis` for a
    drill direction. Raises ValueError if unreachable or, with ``check_limits``, if a joint is
    outside its limits (each one named).
    """
    geom = _check_geom(geom)
    p_tip = _as_vector(p_robot_tip, "p_robot_tip", 3)
    roll, tilt = float(roll), float(tilt)
    if not (math.isfinite(roll) and math.isfinite(tilt)):
        raise ValueError(f"roll, tilt must be finite, got {roll!r}, {tilt!r}")
    p_platform_tip = _wrist(np.zeros(3), roll, tilt, geom)["tip"][:3, 3]
    return _finish_inverse(p_tip - p_platform_tip, roll, tilt, geom, check_limits)


def inverse(T_robot_ee, geom: RemsGeometry, *, tol_rad: float = 1e-6,
            check_limits: bool = True) -> np.ndarray:
    """Joints ``q`` (5,) reaching the flange pose ``T_robot_ee`` (4, 4, rigid, mm).

    With 5 joints only orientations ``Rx(roll) Ry(tilt)`` are reachable — the flange y axis
    must stay perpendicular to robot x. ``roll = atan2(R21, R11)``, ``tilt = atan2(R02, R00)``;
    if the target rotation differs from ``Rx(roll) Ry(tilt)`` by more than ``tol_rad`` it
    raises ValueError with that angle (use :func:`inverse_tip` with the tool axis instead
    when the spin about the drill does not matter). Raises ValueError as
    :func:`inverse_tip` otherwise.
    """
    geom = _check_geom(geom)
    T = np.asarray(T_robot_ee, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_robot_ee must be a finite (4, 4) array, got shape {T.shape}")
    if not is_rigid(T):
        raise ValueError("T_robot_ee must be a rigid transform (orthonormal R, det R > 0)")
    R = T[:3, :3]
    roll = math.atan2(R[2, 1], R[1, 1])
    tilt = math.atan2(R[0, 2], R[0, 0])
    R_fit = axis_angle_to_matrix(_EX, roll) @ axis_angle_to_matrix(_EY, tilt)
    err = rotation_angle_between(R_fit, R)
    if err > tol_rad:
        raise ValueError(
            f"inverse: target orientation is not reachable by roll/tilt alone: it is "
            f"{err:.3g} rad from the nearest Rx(roll)·Ry(tilt) (roll {roll:.4g}, tilt "
            f"{tilt:.4g}); the flange y axis {_fmt(R[:, 1])} must be ⟂ robot x"
        )
    p_platform_ee = _wrist(np.zeros(3), roll, tilt, geom)["ee"][:3, 3]
    return _finish_inverse(T[:3, 3] - p_platform_ee, roll, tilt, geom, check_limits)


# --------------------------------------------------------------------------- Jacobian


def jacobian(q, geom: RemsGeometry, point: str = "tip") -> np.ndarray:
    """Geometric Jacobian ``J`` (6, 5): ``[v_robot_point; ω_robot] = J q̇``.

    ``q`` (5,) mm/rad; ``point``: ``"tip"`` (burr centre) or ``"ee"`` (flange origin). Rows
    0–2: velocity of that point (mm/s per mm/s or per rad/s), robot axes; rows 3–5: angular
    velocity (rad/s), robot axes. Raises ValueError where :func:`delta_forward` does, at a
    parallel singularity, or for an unknown ``point``.
    """
    geom = _check_geom(geom)
    if point not in ("tip", "ee"):
        raise ValueError(f"point must be 'tip' or 'ee', got {point!r}")
    q = _as_vector(q, "q", N_JOINTS)
    T = frame_transforms(q, geom)
    x = T[point][:3, 3]
    J = np.zeros((6, N_JOINTS))
    J[:3, :3] = _delta_jacobian(T["platform"][:3, 3], q[:3], geom)
    for col, frame, axis in ((3, "roll", 0), (4, "tilt", 1)):
        a = T[frame][:3, axis]  # roll: robot x; tilt: the rolled y
        J[:3, col] = np.cross(a, x - T[frame][:3, 3])
        J[3:, col] = a
    return J


# --------------------------------------------------------------------------- limits


def within_limits(q, geom: RemsGeometry, tol: float = 0.0) -> bool:
    """True if every joint of ``q`` (5,) lies in ``[q_min − tol, q_max + tol]``."""
    return not limit_violations(q, geom, tol)


def clamp_to_limits(q, geom: RemsGeometry) -> np.ndarray:
    """``q`` (5,) with each joint clipped to ``[q_min, q_max]`` (a new array)."""
    geom = _check_geom(geom)
    q = _as_vector(q, "q", N_JOINTS)
    lo, hi = geom.limits()
    return np.clip(q, lo, hi)


def scale_to_velocity_limits(qdot, geom: RemsGeometry) -> tuple[np.ndarray, float]:
    """``(s · qdot, s)``: joint velocities (5,) scaled uniformly so ``|q̇_i| ≤ qdot_max_i``.

    ``s = min(1, min_i qdot_max_i / |q̇_i|)``: the direction of motion (and so the Cartesian
    direction) is kept, unlike clipping each joint.
    """
    geom = _check_geom(geom)
    qdot = _as_vector(qdot, "qdot", N_JOINTS)
    vmax = np.array(geom.qdot_max)
    mag = np.abs(qdot)
    s = float(min(1.0, np.min(np.where(mag > vmax, vmax / np.maximum(mag, 1e-300), 1.0))))
    return qdot * s, s


# --------------------------------------------------------------------------- numba kernels

#: Kernel status codes (returned by the ``*_into`` kernels).
KIN_OK = 0
KIN_UNREACHABLE = 1  # the arm spheres do not meet
KIN_ARM_UP = 2  # an arm would not point down from its carriage
KIN_SINGULAR = 3  # parallel singularity: the Jacobian is undefined

_KIN_MESSAGES = {
    KIN_OK: "ok",
    KIN_UNREACHABLE: "carriages not reachable: the arms cannot meet at one platform",
    KIN_ARM_UP: "an arm would not point down from its carriage",
    KIN_SINGULAR: "parallel singularity: the three arms are coplanar",
}

#: Jacobian point codes for :func:`jacobian_into`.
POINT_TIP = 0
POINT_EE = 1

# kernel_params layout.
_P_L, _P_B, _P_ROLL, _P_TILT, _P_EE, _P_TIP, _P_SIZE = 0, 1, 7, 10, 13, 16, 19


def kin_status_message(status: int) -> str:
    """What a kernel status code means."""
    return _KIN_MESSAGES.get(int(status), f"unknown status {status}")


def kernel_params(geom: RemsGeometry) -> np.ndarray:
    """The geometry packed for the kernels, (19,) float64 (prepare once, not per tick).

    ``[L, s1x, s1y, s2x, s2y, s3x, s3y, p_platform_roll (3), p_roll_tilt (3), p_tilt_ee (3),
    p_ee_tip (3)]``, mm.
    """
    geom = _check_geom(geom)
    out = np.empty(_P_SIZE)
    out[_P_L] = geom.arm_length
    out[_P_B:_P_ROLL] = geom.sphere_centres_xy().ravel()
    out[_P_ROLL:_P_TILT] = geom.p_platform_roll
    out[_P_TILT:_P_EE] = geom.p_roll_tilt
    out[_P_EE:_P_TIP] = geom.p_tilt_ee
    out[_P_TIP:_P_SIZE] = geom.p_ee_tip
    return out


@njit(cache=True, nogil=True)
def _kin_kernel(q, P, point, T_out, J_out, want_T, want_J):
    """Shared kernel: tip pose into ``T_out`` and/or the Jacobian of ``point`` into ``J_out``."""
    L = P[0]
    b0x, b0y, b1x, b1y, b2x, b2y = P[1], P[2], P[3], P[4], P[5], P[6]
    c0, c1, c2 = q[0], q[1], q[2]
    status = 0
    # ---- delta forward (as delta_forward, in heights relative to c0)
    s1 = c1 - c0
    s2 = c2 - c0
    m00 = 2.0 * (b1x - b0x)
    m01 = 2.0 * (b1y - b0y)
    m10 = 2.0 * (b2x - b0x)
    m11 = 2.0 * (b2y - b0y)
    det_m = m00 * m11 - m01 * m10
    i00 = m11 / det_m
    i01 = -m01 / det_m
    i10 = -m10 / det_m
    i11 = m00 / det_m
    bb0 = b0x * b0x + b0y * b0y
    k1 = b1x * b1x + b1y * b1y - bb0 + s1 * s1
    k2 = b2x * b2x + b2y * b2y - bb0 + s2 * s2
    ex = i00 * k1 + i01 * k2
    ey = i10 * k1 + i11 * k2
    fx = -2.0 * (i00 * s1 + i01 * s2)
    fy = -2.0 * (i10 * s1 + i11 * s2)
    gx = ex - b0x
    gy = ey - b0y
    a = fx * fx + fy * fy + 1.0
    hb = gx * fx + gy * fy
    cq = gx * gx + gy * gy - L * L
    disc = hb * hb - a * cq
    px = 0.0
    py = 0.0
    pz = 0.0
    if disc < 0.0:
        status = 1
    else:
        root = math.sqrt(disc)
        if hb >= 0.0:
            z = (-hb - root) / a
        else:
            z = cq / (root - hb)
        px = ex + fx * z
        py = ey + fy * z
        pz = z + c0
        if pz >= c0 or pz >= c1 or pz >= c2:
            status = 2
    # ---- wrist: R = Rx(roll) Ry(tilt)
    cr = math.cos(q[3])
    sr = math.sin(q[3])
    ct = math.cos(q[4])
    st = math.sin(q[4])
    r00, r01, r02 = ct, 0.0, st
    r10, r11, r12 = sr * st, cr, -sr * ct
    r20, r21, r22 = -cr * st, sr, cr * ct
    # roll-axis point: p + p_platform_roll (platform axes = robot axes)
    orx = px + P[7]
    ory = py + P[8]
    orz = pz + P[9]
    # tilt-axis point: + Rx(roll) p_roll_tilt
    otx = orx + P[10]
    oty = ory + cr * P[11] - sr * P[12]
    otz = orz + sr * P[11] + cr * P[12]
    # flange: + R p_tilt_ee; tip: + R p_ee_tip
    eex = otx + r00 * P[13] + r01 * P[14] + r02 * P[15]
    eey = oty + r10 * P[13] + r11 * P[14] + r12 * P[15]
    eez = otz + r20 * P[13] + r21 * P[14] + r22 * P[15]
    tx = eex + r00 * P[16] + r01 * P[17] + r02 * P[18]
    ty = eey + r10 * P[16] + r11 * P[17] + r12 * P[18]
    tz = eez + r20 * P[16] + r21 * P[17] + r22 * P[18]
    if want_T:
        if status != 0:
            for i in range(4):
                for j in range(4):
                    T_out[i, j] = np.nan
        else:
            T_out[0, 0] = r00
            T_out[0, 1] = r01
            T_out[0, 2] = r02
            T_out[0, 3] = tx
            T_out[1, 0] = r10
            T_out[1, 1] = r11
            T_out[1, 2] = r12
            T_out[1, 3] = ty
            T_out[2, 0] = r20
            T_out[2, 1] = r21
            T_out[2, 2] = r22
            T_out[2, 3] = tz
            T_out[3, 0] = 0.0
            T_out[3, 1] = 0.0
            T_out[3, 2] = 0.0
            T_out[3, 3] = 1.0
    if not want_J:
        return status
    # ---- delta Jacobian: A p' = diag(A_iz) c', A_i = p − s_i
    a00, a01, a02 = px - b0x, py - b0y, pz - c0
    a10, a11, a12 = px - b1x, py - b1y, pz - c1
    a20, a21, a22 = px - b2x, py - b2y, pz - c2
    det_a = 0.0
    if status == 0:
        det_a = (a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20)
                 + a02 * (a10 * a21 - a11 * a20))
        n0 = math.sqrt(a00 * a00 + a01 * a01 + a02 * a02)
        n1 = math.sqrt(a10 * a10 + a11 * a11 + a12 * a12)
        n2 = math.sqrt(a20 * a20 + a21 * a21 + a22 * a22)
        if abs(det_a) < 1e-9 * n0 * n1 * n2:  # _SINGULAR_VOLUME
            status = 3
    if status != 0:
        for i in range(6):
            for j in range(5):
                J_out[i, j] = np.nan
        return status
    # A⁻¹ = adj(A) / det(A); column j of A⁻¹ B is A⁻¹[:, j] · A_jz.
    inv_d = 1.0 / det_a
    adj00 = a11 * a22 - a12 * a21
    adj01 = a02 * a21 - a01 * a22
    adj02 = a01 * a12 - a02 * a11
    adj10 = a12 * a20 - a10 * a22
    adj11 = a00 * a22 - a02 * a20
    adj12 = a02 * a10 - a00 * a12
    adj20 = a10 * a21 - a11 * a20
    adj21 = a01 * a20 - a00 * a21
    adj22 = a00 * a11 - a01 * a10
    J_out[0, 0] = adj00 * inv_d * a02
    J_out[1, 0] = adj10 * inv_d * a02
    J_out[2, 0] = adj20 * inv_d * a02
    J_out[0, 1] = adj01 * inv_d * a12
    J_out[1, 1] = adj11 * inv_d * a12
    J_out[2, 1] = adj21 * inv_d * a12
    J_out[0, 2] = adj02 * inv_d * a22
    J_out[1, 2] = adj12 * inv_d * a22
    J_out[2, 2] = adj22 * inv_d * a22
    for i in range(3, 6):
        for j in range(3):
            J_out[i, j] = 0.0
    if point == 1:  # POINT_EE
        xx, xy, xz = eex, eey, eez
    else:
        xx, xy, xz = tx, ty, tz
    # roll: axis e_x through o_roll; v = e_x × d = (0, −d_z, d_y)
    dx, dy, dz = xx - orx, xy - ory, xz - orz
    J_out[0, 3] = 0.0
    J_out[1, 3] = -dz
    J_out[2, 3] = dy
    J_out[3, 3] = 1.0
    J_out[4, 3] = 0.0
    J_out[5, 3] = 0.0
    # tilt: axis (0, cr, sr) through o_tilt
    dx, dy, dz = xx - otx, xy - oty, xz - otz
    J_out[0, 4] = cr * dz - sr * dy
    J_out[1, 4] = sr * dx
    J_out[2, 4] = -cr * dx
    J_out[3, 4] = 0.0
    J_out[4, 4] = cr
    J_out[5, 4] = sr
    return status


@njit(cache=True, nogil=True)
def forward_tip_into(q, params, T_out):
    """:func:`forward_tip` for the 1 kHz loop: writes ``T_robot_tip`` into ``T_out`` (4, 4).

    ``q`` (5,), ``params`` from :func:`kernel_params`, float64. Returns :data:`KIN_OK`, or a
    failure code (``T_out`` filled with NaN). Inputs are not validated; nothing allocated.
    """
    return _kin_kernel(q, params, 0, T_out, T_out, True, False)


@njit(cache=True, nogil=True)
def jacobian_into(q, params, point, J_out):
    """:func:`jacobian` for the 1 kHz loop: writes ``J`` (6, 5) of ``point`` into ``J_out``.

    ``point``: :data:`POINT_TIP` or :data:`POINT_EE`. Returns :data:`KIN_OK` or a failure
    code (``J_out`` filled with NaN, :data:`KIN_SINGULAR` at a parallel singularity).
    """
    return _kin_kernel(q, params, point, J_out, J_out, False, True)


@njit(cache=True, nogil=True)
def forward_tip_jacobian_into(q, params, T_out, J_out):
    """Both at once (one delta solve): ``T_robot_tip`` into ``T_out``, tip ``J`` into ``J_out``.

    Returns :data:`KIN_OK` or a failure code (the outputs that failed are NaN).
    """
    return _kin_kernel(q, params, 0, T_out, J_out, True, True)
