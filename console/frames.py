"""Coordinate-frame, unit and quaternion conventions of vfconsole, and the helpers that keep them.

This docstring is the one place the conventions are written down (docs/architecture.md).
Every module
follows them; a name that breaks them is a bug.

Transforms
----------
* A transform is a 4×4 homogeneous matrix named ``T_<to>_<from>``: it maps coordinates of a
  point expressed in frame ``<from>`` to the same point expressed in frame ``<to>``::

      p_to = T_to_from @ p_from            (p as homogeneous [x, y, z, 1])

* Names cancel when chained, inner frames must match::

      T_image_tip = T_image_robot @ T_robot_tip        # == compose(T_image_robot, T_robot_tip)
      T_robot_image = invert(T_image_robot)

  If the inner names of a product do not match (``T_a_b @ T_c_d`` with ``b != c``) the code is
  wrong, whatever the numbers say.
* Most transforms are rigid (rotation + translation). ``T_image_ijk`` is a general affine
  (voxel axes × spacing, never assumed diagonal); the helpers accept both and
  :func:`invert` picks the exact rigid inverse when it can.

Frames
------
``image``   the CT, **LPS**, mm (Left, Posterior, Superior: the frame of DICOM/ITK/3D Slicer).
``ijk``     voxel index of a volume (continuous; voxel centres at integers).
``robot``   the robot base.
``ee``      the end-effector / force-sensor flange.
``drill``   the tracked marker on the drill.
``tip``     the burr centre (origin of ``tip``; its axes follow ``drill``).
``tracker`` the optical tracker's camera frame.
``ref``     the reference marker fixed to the anatomy.

Vectors and points
------------------
Named ``<quantity>_<frame>`` (or ``p_<frame>_<point>`` for a point): ``p_image_tip`` (the burr
centre in the image frame), ``f_robot_hand`` (the hand force in robot-base axes), ``n_image``
(a unit direction in image axes). Points move with :func:`apply` (rotation and translation);
free vectors — forces, velocities, directions — move with :func:`apply_vector` (rotation /
linear part only).

Units
-----
Inside the console: **mm, N, N·mm, s, rad**. Convert only at a boundary (file, message, UI)
and say so in the name there: ``p_m`` (metres), ``angle_deg``, ``rate_hz``. A bare name is in
internal units.

Quaternions
-----------
Inside the console a unit quaternion is **w-first** ``(w, x, y, z)`` (Hamilton convention,
``quat_to_matrix(q1 ⊗ q2) = quat_to_matrix(q1) @ quat_to_matrix(q2)``). CRTK / ROS messages
are ``(x, y, z, w)``: the backend converts with :func:`quat_xyzw_to_wxyz` /
:func:`quat_wxyz_to_xyzw` at the edge, nowhere else. ``q`` and ``−q`` are the same rotation;
:func:`matrix_to_quat` returns the canonical one with ``w ≥ 0``.

LPS and RAS
-----------
The ``image`` frame is LPS. 3D Slicer writes either LPS or RAS (the file's ``space`` field; an
unknown space is refused). RAS differs by the sign of x and y::

      T_LPS_RAS = diag(-1, -1, 1, 1)       (its own inverse)
      T_LPS_ijk = T_LPS_RAS @ T_RAS_ijk;   p_LPS = ras_to_lps_points(p_RAS)

Validation
----------
The helpers validate their inputs (shape, finiteness) and raise ``ValueError`` naming the
argument and what is wrong. They are for set-up, calibration and UI code; the 1 kHz loop does
its math in its own allocation-free kernel and does not call them per tick.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "T_LPS_RAS",
    "apply",
    "apply_vector",
    "axis_angle_to_matrix",
    "compose",
    "invert",
    "invert_rigid",
    "is_rigid",
    "lps_to_ras_points",
    "make_transform",
    "matrix_to_quat",
    "quat_multiply",
    "quat_to_matrix",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "ras_to_lps_points",
    "relative_rotation_angle",
    "rotation_angle_between",
]

#: LPS ← RAS (and RAS ← LPS: it is its own inverse). Read-only so nobody edits the convention.
T_LPS_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
T_LPS_RAS.setflags(write=False)

# Below this norm a quaternion or axis has no direction worth trusting.
_MIN_NORM = 1e-12
# invert() uses the exact rigid inverse only for rotations orthonormal to about float
# precision; anything looser goes through the general inverse, which is exact for it.
_RIGID_INVERT_TOL = 1e-9
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- validation


def _as_array(x, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``x`` as a finite float64 array of exactly ``shape``, else raise ValueError."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a!r}")
    return a


def _as_points(x, name: str) -> np.ndarray:
    """Return ``x`` as a finite float64 array of shape (3,) or (N, 3), else raise ValueError."""
    a = np.asarray(x, dtype=np.float64)
    if not (a.shape == (3,) or (a.ndim == 2 and a.shape[1] == 3)):
        raise ValueError(f"{name} must have shape (3,) or (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _as_quats(x, name: str) -> np.ndarray:
    """Return ``x`` as a finite float64 array of shape (..., 4), else raise ValueError."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (4,) or (..., 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _as_transform(T, name: str = "T") -> np.ndarray:
    """Return ``T`` as a finite 4×4 float64 homogeneous transform (last row 0 0 0 1)."""
    a = _as_array(T, name, (4, 4))
    if not np.allclose(a[3], _LAST_ROW, rtol=0.0, atol=1e-12):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {a[3]}")
    return a


# --------------------------------------------------------------------------- transforms


def make_transform(R, t) -> np.ndarray:
    """Build ``T_to_from`` (4, 4) from its linear part and translation.

    ``R`` (3, 3): rotation (rigid) or any linear map (e.g. voxel axes × spacing for
    ``T_image_ijk``), columns = the ``from`` axes expressed in ``to``. ``t`` (3,): the origin
    of ``from`` expressed in ``to`` (mm).
    """
    R = _as_array(R, "R", (3, 3))
    t = _as_array(t, "t", (3,))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def compose(*Ts) -> np.ndarray:
    """Product of transforms, left to right: ``compose(A, B, C) == A @ B @ C`` (4, 4).

    Write them so names cancel: ``compose(T_image_robot, T_robot_ee, T_ee_tip) -> T_image_tip``.
    At least one transform is required (an empty chain is almost always a bug).
    """
    if not Ts:
        raise ValueError("compose needs at least one transform")
    out = _as_transform(Ts[0], "Ts[0]").copy()
    for i, T in enumerate(Ts[1:], start=1):
        out = out @ _as_transform(T, f"Ts[{i}]")
    return out


def is_rigid(T, tol: float = 1e-6) -> bool:
    """True if ``T`` (4, 4) is proper rigid: ``RᵀR = I`` within ``tol`` and ``det R > 0``.

    Raises ValueError if ``T`` is not a finite 4×4 homogeneous transform.
    """
    T = _as_transform(T)
    R = T[:3, :3]
    orthonormal = np.max(np.abs(R.T @ R - np.eye(3))) <= tol
    return bool(orthonormal and np.linalg.det(R) > 0.0)


def invert_rigid(T, tol: float = 1e-6) -> np.ndarray:
    """Inverse of a rigid ``T_a_b`` → ``T_b_a`` (4, 4) as ``[Rᵀ, −Rᵀt]``.

    Raises ValueError if ``T`` is not rigid within ``tol`` (see :func:`is_rigid`): use
    :func:`invert` for general affines such as ``T_image_ijk``.
    """
    T = _as_transform(T)
    if not is_rigid(T, tol):
        raise ValueError("invert_rigid: T is not a rigid transform (R not orthonormal, det ≤ 0)")
    R_inv = T[:3, :3].T
    return make_transform(R_inv, -R_inv @ T[:3, 3])


def invert(T) -> np.ndarray:
    """Inverse ``T_b_a`` (4, 4) of any invertible homogeneous ``T_a_b``.

    Rigid transforms (orthonormal to ~1e-9) use the exact ``[Rᵀ, −Rᵀt]``; others (affines such
    as ``T_image_ijk``) the general inverse. Raises ValueError if ``T`` is singular.
    """
    T = _as_transform(T)
    if is_rigid(T, _RIGID_INVERT_TOL):
        return invert_rigid(T, _RIGID_INVERT_TOL)
    A = T[:3, :3]
    # Relative to its own scale: a voxel matrix of 0.1 mm spacing is fine, a rank-2 one is not.
    if np.linalg.cond(A) > 1e12:
        raise ValueError("invert: T is singular or ill-conditioned (cond(R) > 1e12)")
    A_inv = np.linalg.inv(A)
    return make_transform(A_inv, -A_inv @ T[:3, 3])


def apply(T, p) -> np.ndarray:
    """Map points ``p_from`` (3,) or (N, 3) through ``T_to_from`` → ``p_to``, same shape (mm)."""
    T = _as_transform(T)
    p = _as_points(p, "p")
    return p @ T[:3, :3].T + T[:3, 3]


def apply_vector(T, v) -> np.ndarray:
    """Map free vectors ``v_from`` (3,) or (N, 3) by the linear part of ``T_to_from`` → ``v_to``.

    For forces, velocities and directions (no translation). With a non-rigid ``T`` a surface
    normal needs the inverse transpose instead; directions are renormalised by the caller.
    """
    T = _as_transform(T)
    v = _as_points(v, "v")
    return v @ T[:3, :3].T


def perpendiculars(u) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) perpendicular to the non-zero vector ``u`` (3,) and to each
    other, right-handed with it (``u`` × e1 = e2 for unit ``u``); the same ``u`` always
    gives the same pair."""
    u = _as_array(u, "u", (3,))
    n = float(np.linalg.norm(u))
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"perpendiculars: {u.tolist()} must be a non-zero finite vector")
    u = u / n
    e1 = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def ras_to_lps_points(p_ras) -> np.ndarray:
    """Points (3,) or (N, 3) in RAS → the same points in LPS (negate x and y), mm."""
    p = _as_points(p_ras, "p_ras")
    return p * np.array([-1.0, -1.0, 1.0])


def lps_to_ras_points(p_lps) -> np.ndarray:
    """Points (3,) or (N, 3) in LPS → RAS (the same flip: ``T_LPS_RAS`` is its own inverse)."""
    p = _as_points(p_lps, "p_lps")
    return p * np.array([-1.0, -1.0, 1.0])


# --------------------------------------------------------------------------- rotations


def quat_xyzw_to_wxyz(q_xyzw) -> np.ndarray:
    """CRTK/ROS order ``(x, y, z, w)`` → internal ``(w, x, y, z)``; shape (4,) or (..., 4)."""
    q = _as_quats(q_xyzw, "q_xyzw")
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_wxyz_to_xyzw(q_wxyz) -> np.ndarray:
    """Internal ``(w, x, y, z)`` → CRTK/ROS ``(x, y, z, w)``; shape (4,) or (..., 4)."""
    q = _as_quats(q_wxyz, "q_wxyz")
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_multiply(q1_wxyz, q2_wxyz) -> np.ndarray:
    """Hamilton product ``q1 ⊗ q2`` (w-first, (4,) or broadcastable (..., 4)).

    Matches the matrix product: ``quat_to_matrix(q1 ⊗ q2) == quat_to_matrix(q1) @
    quat_to_matrix(q2)``, so ``q_a_c = quat_multiply(q_a_b, q_b_c)``. Not normalised.
    """
    q1 = _as_quats(q1_wxyz, "q1_wxyz")
    q2 = _as_quats(q2_wxyz, "q2_wxyz")
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_to_matrix(q_wxyz) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(w, x, y, z)`` (4,); normalised first.

    Raises ValueError if ``q`` is not finite or its norm is (near) zero.
    """
    q = _as_array(q_wxyz, "q_wxyz", (4,))
    norm = np.linalg.norm(q)
    if norm < _MIN_NORM:
        raise ValueError(f"q_wxyz has (near) zero norm {norm:.3g}: not a rotation")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _check_rotation(R, name: str, tol: float) -> np.ndarray:
    """Return ``R`` as a (3, 3) proper rotation (orthonormal within ``tol``, det > 0)."""
    R = _as_array(R, name, (3, 3))
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > tol:
        raise ValueError(f"{name} is not orthonormal (max |RᵀR − I| = {err:.3g} > {tol:g})")
    if np.linalg.det(R) <= 0.0:
        raise ValueError(f"{name} has det ≤ 0: a reflection, not a rotation")
    return R


def matrix_to_quat(R, tol: float = 1e-6) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` (4,), unit, canonical ``w ≥ 0``, of a rotation ``R`` (3, 3).

    Shepperd/Markley: build the quaternion from whichever of ``trace, R00, R11, R22`` is
    largest, so the divisor is never small (no loss of precision near 180°). Raises ValueError
    if ``R`` is not a rotation within ``tol``. At exactly ``w = 0`` (180°) the sign is fixed by
    making the first non-zero of ``x, y, z`` positive.
    """
    R = _check_rotation(R, "R", tol)
    tr = np.trace(R)
    k = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if k == 0:
        q = np.array([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    elif k == 1:
        q = np.array(
            [R[2, 1] - R[1, 2], 1 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]
        )
    elif k == 2:
        q = np.array(
            [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]]
        )
    else:
        q = np.array(
            [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 + 2 * R[2, 2] - tr]
        )
    q /= np.linalg.norm(q)
    if q[0] < 0.0:
        q = -q
    elif q[0] == 0.0:
        first = q[1:][np.nonzero(q[1:])[0][0]]
        if first < 0.0:
            q = -q
    return q


def axis_angle_to_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle_rad`` (rad, right-handed) about ``axis`` (3,), normalised.

    Raises ValueError on a zero or non-finite axis or a non-finite angle.
    """
    axis = _as_array(axis, "axis", (3,))
    angle = float(angle_rad)
    if not np.isfinite(angle):
        raise ValueError(f"angle_rad must be finite, got {angle_rad!r}")
    norm = np.linalg.norm(axis)
    if norm < _MIN_NORM:
        raise ValueError(f"axis has (near) zero norm {norm:.3g}")
    k = axis / norm
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    # Rodrigues: R = I + sinθ K + (1 − cosθ) K².
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def rotation_angle_between(R1, R2, tol: float = 1e-6) -> float:
    """Angle (rad, in [0, π]) of the relative rotation ``R1ᵀ R2`` between two rotations (3, 3).

    Uses ``atan2(|vee(R − Rᵀ)|, trace R − 1)``, accurate near 0 and near π (``arccos`` of the
    trace loses half the digits near 0). Raises ValueError if either is not a rotation.
    """
    R1 = _check_rotation(R1, "R1", tol)
    R2 = _check_rotation(R2, "R2", tol)
    return relative_rotation_angle(R1, R2)


def relative_rotation_angle(R1, R2) -> float:
    """:func:`rotation_angle_between` without validating its inputs (rad): for per-tick and
    per-sample code whose rotations were checked where they entered (tracker, kinematics)."""
    R = R1.T @ R2
    vee = (R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    return math.atan2(math.sqrt(vee[0] ** 2 + vee[1] ** 2 + vee[2] ** 2),
                      R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
