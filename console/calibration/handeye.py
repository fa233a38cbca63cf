"""Hand-eye and robot-world calibration: the drill marker on the end-effector and the tracker
in the robot base, from paired poses (docs/calibration.md).

Problem
-------
Pose ``i`` pairs the robot's forward kinematics ``A_i = T_robot_ee[i]`` with the tracker's
view of the drill marker ``B_i = T_tracker_marker[i]`` (both 4×4, mm). Two unknown rigid
transforms close the loop robot → ee → marker ← tracker ← robot::

    T_robot_ee[i] @ T_ee_marker = T_robot_tracker @ T_tracker_marker[i]       A_i X = Y B_i

``X = T_ee_marker`` is the hand-eye, ``Y = T_robot_tracker`` the robot-world transform.

Methods
-------
* **Shah 2013** (M. Shah, "Solving the robot-world/hand-eye calibration problem using the
  Kronecker product", J. Mechanisms Robotics 5(3) 031007): closed form for ``AX = YB``.
  ``R_A R_X R_Bᵀ = R_Y`` gives ``vec(R_Y) = (R_B ⊗ R_A) vec(R_X)`` (column-major vec); the
  leading singular vectors of ``K = Σ (R_B ⊗ R_A)`` are ``vec(R_X)`` and ``vec(R_Y)`` up to
  one scale, removed with ``det = 1`` and a projection onto SO(3); then the translations from
  the linear least squares ``R_A t_X − t_Y = R_Y t_B − t_A``.
* **Park & Martin 1994** (F. C. Park, B. J. Martin, "Robot sensor calibration: solving AX = XB
  on the Euclidean group", IEEE T-RA 10(5)) and **Horaud & Dornaika 1995** (R. Horaud,
  F. Dornaika, "Hand-eye calibration", IJRR 14(3)), as cross-checks on the *relative*
  motions of every pair ``(j, i)``: ``(A_j⁻¹ A_i) X = X (B_j⁻¹ B_i)``. Park: rotation from the
  log-axes ``α = log R_Ã``, ``β = log R_B̃``, ``R_X = (MᵀM)^{-1/2} Mᵀ`` with ``M = Σ β αᵀ``
  (the polar factor of ``Mᵀ``); Horaud: the unit quaternion minimising
  ``Σ |q_Ã ⊗ q_X − q_X ⊗ q_B̃|²`` (smallest eigenvector). Both: ``t_X`` from the stacked
  ``(R_Ã − I) t_X = R_X t_B̃ − t_Ã``; then ``Y`` as the chordal mean of ``A_i X B_i⁻¹``.
* **Joint refinement**: ``scipy.optimize.least_squares`` on both transforms (rotation as a
  rotation vector, a perturbation of the Shah solution) minimising, per pose, the position
  error (mm) and the rotation error (rad × ``rotation_scale_mm``, default 100 mm: a rotation
  error θ weighs as the θ·100 mm it moves a point 100 mm away — about the burr's distance
  from the marker) of the predicted marker pose ``B̂_i = Y⁻¹ A_i X`` against the measured
  ``B_i``, in the tracker frame.

Residuals
---------
Per pose: ``residual_mm[i] = |t(B̂_i) − t(B_i)|`` (the marker origin, mm) and
``residual_deg[i]`` = angle of ``R_B_iᵀ R_B̂_i``. ``rms_mm``/``rms_deg`` are their RMS. They
are the same in the robot frame (``|A_i X − Y B_i|`` differs by the rigid ``Y``). The held-out
residual refits without each pose (leave-one-out up to ``loo_max_poses`` poses, else k-fold)
and scores the left-out poses: ``heldout_rms_mm``/``heldout_rms_deg``, method in
``heldout_method``.

Refusals (:class:`~console.calibration.errors.CalibrationError`): fewer than ``min_poses``
pairs (docs/calibration.md: 20 settled poses), rotation spread below
``±min_rotation_spread_deg`` about
two axes (30°), mismatched counts, non-rigid or non-finite poses. Method disagreement above
its thresholds and a pairing mismatch (the rotation angle of a relative motion is the same
seen from either side: ``angle(A_j⁻¹A_i) = angle(B_j⁻¹B_i)``) are *flagged* in the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..frames import invert_rigid, is_rigid, make_transform
from .errors import CalibrationError

__all__ = [
    "HandEyeResult",
    "HandEyeThresholds",
    "MethodDisagreement",
    "PoseDiversity",
    "calibrate_hand_eye",
    "check_pose_diversity",
    "hand_eye_residuals",
    "solve_axxb_horaud",
    "solve_axxb_park",
    "solve_axyb_shah",
]

_RIGID_TOL = 1e-4  # recorded matrices carry ~8 digits; looser than that is not a rotation


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class HandEyeThresholds:
    """Acceptance thresholds and refinement settings (defaults: docs/calibration.md).

    Attributes:
        min_poses: fewest pose pairs accepted (docs/calibration.md: ≥ 20 settled poses).
        min_rotation_spread_deg: required half-range (±, degrees) of the robot's rotations
            about each of two principal axes (docs/calibration.md: ±30° about two axes).
        max_disagreement_mm: a closed-form method further than this from the refined
            solution (X translation, or Y at the tracked marker positions) is flagged, mm.
        max_disagreement_deg: the same for rotation (X or Y), degrees.
        max_pairing_mismatch_deg: RMS of ``angle(A_j⁻¹A_i) − angle(B_j⁻¹B_i)`` above which
            the pairing (order, or the files) is flagged as suspect, degrees.
        rotation_scale_mm: length that converts rotation residuals (rad) to mm in the joint
            refinement.
        loo_max_poses: leave-one-out up to this many poses, else ``kfold`` folds.
        kfold: folds of the held-out residual for larger sets.
    """

    min_poses: int = 20
    min_rotation_spread_deg: float = 30.0
    max_disagreement_mm: float = 1.0
    max_disagreement_deg: float = 0.5
    max_pairing_mismatch_deg: float = 1.0
    rotation_scale_mm: float = 100.0
    loo_max_poses: int = 30
    kfold: int = 10

    def __post_init__(self) -> None:
        if not (isinstance(self.min_poses, int) and self.min_poses >= 3):
            raise CalibrationError(f"HandEyeThresholds.min_poses {self.min_poses!r}: an int ≥ 3 "
                                   "(AX = YB needs at least 3 poses)")
        for name in ("min_rotation_spread_deg", "max_disagreement_mm", "max_disagreement_deg",
                     "max_pairing_mismatch_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise CalibrationError(f"HandEyeThresholds.{name} {v!r}: finite and ≥ 0")
        if not (math.isfinite(self.rotation_scale_mm) and self.rotation_scale_mm > 0.0):
            raise CalibrationError(f"HandEyeThresholds.rotation_scale_mm "
                                   f"{self.rotation_scale_mm!r}: finite and > 0")
        if not (self.loo_max_poses >= 3 and self.kfold >= 2):
            raise CalibrationError("HandEyeThresholds: loo_max_poses ≥ 3 and kfold ≥ 2")


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PoseDiversity:
    """How much the robot rotated over the set (docs/calibration.md check).

    ``rotation_spread_deg`` (3,): half-range (max − min)/2 in degrees of the robot's rotation
    vectors (relative to their chordal mean) along their principal axes, largest first; the
    set passes when the second one is ≥ the threshold. ``n_poses``: pose pairs.
    """

    n_poses: int
    rotation_spread_deg: tuple[float, float, float]
    min_poses: int
    min_rotation_spread_deg: float

    @property
    def ok(self) -> bool:
        return (self.n_poses >= self.min_poses
                and self.rotation_spread_deg[1] >= self.min_rotation_spread_deg)

    def problems(self) -> list[str]:
        """What fails, in words (empty when ``ok``)."""
        out = []
        if self.n_poses < self.min_poses:
            out.append(f"{self.n_poses} pose pairs, need ≥ {self.min_poses}")
        if self.rotation_spread_deg[1] < self.min_rotation_spread_deg:
            s = self.rotation_spread_deg
            out.append(f"rotation spread ±{s[0]:.1f}° / ±{s[1]:.1f}° / ±{s[2]:.1f}° about the "
                       f"principal axes, need ≥ ±{self.min_rotation_spread_deg:g}° about two")
        return out

    def as_dict(self) -> dict:
        return {"n_poses": self.n_poses,
                "rotation_spread_deg": [float(v) for v in self.rotation_spread_deg],
                "min_poses": self.min_poses,
                "min_rotation_spread_deg": float(self.min_rotation_spread_deg),
                "ok": self.ok}


@dataclass(frozen=True)
class MethodDisagreement:
    """One closed-form method against the refined solution.

    ``X_mm``: translation difference of ``T_ee_marker`` (mm); ``X_deg``: its rotation
    difference; ``Y_mm``: RMS over the poses of the difference the two ``T_robot_tracker``
    make at the tracked marker positions (mm, where it matters, not at the tracker origin);
    ``Y_deg``: rotation difference of ``T_robot_tracker``; ``rms_mm``/``rms_deg``: the
    method's own residuals; ``flagged``: above a threshold.
    """

    method: str
    X_mm: float
    X_deg: float
    Y_mm: float
    Y_deg: float
    rms_mm: float
    rms_deg: float
    flagged: bool

    def as_dict(self) -> dict:
        """JSON-ready (a method that failed has None for its numbers, never NaN)."""
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {"X_mm": num(self.X_mm), "X_deg": num(self.X_deg), "Y_mm": num(self.Y_mm),
                "Y_deg": num(self.Y_deg), "rms_mm": num(self.rms_mm),
                "rms_deg": num(self.rms_deg), "flagged": self.flagged}


@dataclass(frozen=True)
class HandEyeResult:
    """The refined hand-eye / robot-world calibration and its quality numbers.

    ``T_ee_marker``, ``T_robot_tracker``: (4, 4), mm. ``rms_mm``, ``rms_deg``: residual RMS
    over the poses; ``residuals_mm``/``residuals_deg`` (N,) per pose; ``max_mm``/``max_deg``;
    ``heldout_rms_mm``/``heldout_rms_deg`` and ``heldout_method`` (``"leave-one-out"`` or
    ``"k-fold (k=…)"``); ``methods``: each closed-form method against the refined solution;
    ``pairing_mismatch_deg``; ``diversity``; ``flags``: what a reviewer must look at (method
    disagreement, pairing); ``rotation_scale_mm``: the refinement's weighting.
    """

    T_ee_marker: np.ndarray
    T_robot_tracker: np.ndarray
    rms_mm: float
    rms_deg: float
    max_mm: float
    max_deg: float
    residuals_mm: np.ndarray
    residuals_deg: np.ndarray
    heldout_rms_mm: float
    heldout_rms_deg: float
    heldout_method: str
    methods: tuple[MethodDisagreement, ...]
    pairing_mismatch_deg: float
    diversity: PoseDiversity
    rotation_scale_mm: float
    flags: tuple[str, ...] = field(default=())

    @property
    def methods_disagree(self) -> bool:
        return any(m.flagged for m in self.methods)

    def as_dict(self) -> dict:
        """JSON-ready: every metric by its exact name, transforms as nested lists."""
        return {
            "T_ee_marker": self.T_ee_marker.tolist(),
            "T_robot_tracker": self.T_robot_tracker.tolist(),
            "rms_mm": self.rms_mm,
            "rms_deg": self.rms_deg,
            "max_mm": self.max_mm,
            "max_deg": self.max_deg,
            "residuals_mm": [float(v) for v in self.residuals_mm],
            "residuals_deg": [float(v) for v in self.residuals_deg],
            "heldout_rms_mm": self.heldout_rms_mm,
            "heldout_rms_deg": self.heldout_rms_deg,
            "heldout_method": self.heldout_method,
            "n_poses": self.diversity.n_poses,
            "rotation_spread_deg": [float(v) for v in self.diversity.rotation_spread_deg],
            "pairing_mismatch_deg": self.pairing_mismatch_deg,
            "methods": {m.method: m.as_dict() for m in self.methods},
            "methods_disagree": self.methods_disagree,
            "rotation_scale_mm": self.rotation_scale_mm,
            "flags": list(self.flags),
        }


# --------------------------------------------------------------------------- input checks


def _as_pose_stack(T, name: str) -> np.ndarray:
    """``T`` as a finite (N, 4, 4) stack of rigid transforms (rotations re-projected onto
    SO(3), which removes the rounding of recorded files); CalibrationError naming ``name``."""
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise CalibrationError(f"{name} must have shape (N, 4, 4), got {a.shape}")
    bad = np.nonzero(~np.isfinite(a).all(axis=(1, 2)))[0]
    if bad.size:
        raise CalibrationError(f"{name}[{bad[0]}] is not finite")
    out = a.copy()
    for i in range(len(a)):
        if not np.allclose(a[i, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise CalibrationError(f"{name}[{i}] last row must be [0, 0, 0, 1], got {a[i, 3]}")
        if not is_rigid(a[i], _RIGID_TOL):
            err = np.max(np.abs(a[i, :3, :3].T @ a[i, :3, :3] - np.eye(3)))
            raise CalibrationError(f"{name}[{i}] is not a rigid transform (max |RᵀR − I| = "
                                   f"{err:.2g}, det {np.linalg.det(a[i, :3, :3]):.4g})")
        out[i, :3, :3] = _nearest_rotation(a[i, :3, :3])
    return out


def _pairs(T_robot_ee, T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    A = _as_pose_stack(T_robot_ee, "T_robot_ee")
    B = _as_pose_stack(T_tracker_marker, "T_tracker_marker")
    if len(A) != len(B):
        raise CalibrationError(f"T_robot_ee has {len(A)} poses but T_tracker_marker has "
                               f"{len(B)}: pose i of one must pair with pose i of the other")
    if len(A) < 3:
        raise CalibrationError(f"{len(A)} pose pairs: AX = YB needs at least 3")
    return A, B


# --------------------------------------------------------------------------- rotation helpers


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest ``M`` in the Frobenius norm (SVD, det forced to +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), rad, of rotations (..., 3, 3)."""
    return Rotation.from_matrix(R).as_rotvec()


def _angle(R: np.ndarray) -> np.ndarray:
    """Rotation angles (rad, [0, π]) of rotations (..., 3, 3), accurate near 0 and π."""
    vee = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                    R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return np.arctan2(np.linalg.norm(vee, axis=-1), tr - 1.0)


def _chordal_mean(R: np.ndarray) -> np.ndarray:
    """Chordal L2 mean (3, 3) of rotations (N, 3, 3): the rotation nearest their sum."""
    return _nearest_rotation(R.sum(axis=0))


def _inv_stack(T: np.ndarray) -> np.ndarray:
    """Inverses (N, 4, 4) of rigid transforms (N, 4, 4)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4), w-first, canonical ``w ≥ 0``, of rotations (N, 3, 3)."""
    q = Rotation.from_matrix(R).as_quat()  # scipy: x, y, z, w
    q = np.concatenate([q[:, 3:4], q[:, :3]], axis=1)
    return q * np.where(q[:, :1] < 0.0, -1.0, 1.0)


# --------------------------------------------------------------------------- diversity


def check_pose_diversity(T_robot_ee, thresholds: HandEyeThresholds | None = None
                         ) -> PoseDiversity:
    """Pose count and rotation spread of the robot's poses (N, 4, 4) against the thresholds.

    Spread: rotation vectors of ``R_meanᵀ R_i`` (rad → deg), their principal axes (SVD of the
    centred vectors), and along each the half-range ``(max − min)/2``. Rotating ±30° about
    two axes gives ≈ (30, 30, small). Does not raise for a poor set (see ``.ok``/
    ``.problems()``): the wizard shows it as coverage while collecting.
    """
    th = thresholds or HandEyeThresholds()
    A = _as_pose_stack(T_robot_ee, "T_robot_ee")
    if len(A) < 2:
        spread = (0.0, 0.0, 0.0)
    else:
        R = A[:, :3, :3]
        rel = np.einsum("ji,njk->nik", _chordal_mean(R), R)
        v = np.degrees(_rotvec(rel))
        c = v - v.mean(axis=0)
        _, _, Vt = np.linalg.svd(c, full_matrices=False)
        proj = v @ Vt.T
        half = np.sort((proj.max(axis=0) - proj.min(axis=0)) / 2.0)[::-1]
        spread = tuple(float(x) for x in np.concatenate([half, np.zeros(3)])[:3])
    return PoseDiversity(len(A), spread, th.min_poses, th.min_rotation_spread_deg)


# --------------------------------------------------------------------------- closed forms


def _translations_axyb(A: np.ndarray, B: np.ndarray, R_X: np.ndarray, R_Y: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """``t_X``, ``t_Y`` (3,) mm from ``R_A t_X − t_Y = R_Y t_B − t_A`` (linear least squares)."""
    n = len(A)
    M = np.zeros((3 * n, 6))
    M[:, :3] = A[:, :3, :3].reshape(3 * n, 3)
    M[:, 3:] = -np.tile(np.eye(3), (n, 1))
    rhs = (np.einsum("ij,nj->ni", R_Y, B[:, :3, 3]) - A[:, :3, 3]).reshape(3 * n)
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return sol[:3], sol[3:]


def solve_axyb_shah(T_robot_ee, T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    """Shah 2013 closed form of ``A_i X = Y B_i`` → ``(T_ee_marker, T_robot_tracker)`` (4, 4).

    ``T_robot_ee`` (N, 4, 4) robot FK, ``T_tracker_marker`` (N, 4, 4) tracked marker, mm,
    N ≥ 3 with non-parallel rotation axes. Exact for noise-free poses. No diversity check
    (see :func:`calibrate_hand_eye`).
    """
    A, B = _pairs(T_robot_ee, T_tracker_marker)
    K = np.einsum("nij,nkl->nikjl", B[:, :3, :3], A[:, :3, :3]).reshape(len(A), 9, 9).sum(0)
    U, S, Vt = np.linalg.svd(K)
    if S[0] - S[1] < 1e-9 * S[0]:
        raise CalibrationError("Shah AX = YB: the rotations share one axis (no unique solution)")
    vx, vy = Vt[0], U[:, 0]
    Rx = vx.reshape(3, 3, order="F")
    Ry = vy.reshape(3, 3, order="F")
    if np.linalg.det(Rx) < 0.0:
        Rx, Ry = -Rx, -Ry
    Rx = _nearest_rotation(Rx / np.cbrt(abs(np.linalg.det(Rx))))
    Ry = _nearest_rotation(Ry / np.cbrt(abs(np.linalg.det(Ry))))
    tx, ty = _translations_axyb(A, B, Rx, Ry)
    return make_transform(Rx, tx), make_transform(Ry, ty)


def _relative_motions(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative motions ``A_j⁻¹ A_i`` and ``B_j⁻¹ B_i`` (P, 4, 4) for every pair j < i."""
    j, i = np.triu_indices(len(A), k=1)
    return _inv_stack(A[j]) @ A[i], _inv_stack(B[j]) @ B[i]


def _translation_axxb(Ar: np.ndarray, Br: np.ndarray, R_X: np.ndarray) -> np.ndarray:
    """``t_X`` (3,) from ``(R_Ã − I) t_X = R_X t_B̃ − t_Ã`` stacked over the motions."""
    n = len(Ar)
    M = (Ar[:, :3, :3] - np.eye(3)).reshape(3 * n, 3)
    rhs = (np.einsum("ij,nj->ni", R_X, Br[:, :3, 3]) - Ar[:, :3, 3]).reshape(3 * n)
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return sol


def _y_from_x(A: np.ndarray, B: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``T_robot_tracker`` (4, 4): the chordal/arithmetic mean of ``A_i X B_i⁻¹``."""
    Ys = A @ X @ _inv_stack(B)
    return make_transform(_chordal_mean(Ys[:, :3, :3]), Ys[:, :3, 3].mean(axis=0))


def solve_axxb_park(T_robot_ee, T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    """Park & Martin 1994 ``ÃX = XB̃`` on relative motions → ``(T_ee_marker, T_robot_tracker)``.

    Inputs as :func:`solve_axyb_shah`. ``R_X`` is the polar factor of ``Mᵀ``, ``M = Σ β αᵀ``
    (``α``, ``β`` rotation vectors of ``R_Ã``, ``R_B̃``), computed as ``U Vᵀ`` of the SVD of
    ``Mᵀ`` (equal to ``(MᵀM)^{-1/2} Mᵀ``); ``Y`` then from :func:`_y_from_x`.
    """
    A, B = _pairs(T_robot_ee, T_tracker_marker)
    Ar, Br = _relative_motions(A, B)
    alpha, beta = _rotvec(Ar[:, :3, :3]), _rotvec(Br[:, :3, :3])
    M = beta.T @ alpha
    U, S, Vt = np.linalg.svd(M.T)
    if S[1] < 1e-9 * max(S[0], 1e-300):
        raise CalibrationError("Park AX = XB: the relative rotations share one axis")
    R_X = U @ Vt
    if np.linalg.det(R_X) < 0.0:
        raise CalibrationError("Park AX = XB: degenerate rotation system (det R_X < 0)")
    X = make_transform(R_X, _translation_axxb(Ar, Br, R_X))
    return X, _y_from_x(A, B, X)


def _quat_left(q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) matrices ``L(q)`` with ``q ⊗ p = L(q) p`` (w-first)."""
    w, x, y, z = q.T
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, -z, y], -1),
                     np.stack([y, z, w, -x], -1), np.stack([z, -y, x, w], -1)], axis=1)


def _quat_right(q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) matrices ``R(q)`` with ``p ⊗ q = R(q) p`` (w-first)."""
    w, x, y, z = q.T
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, z, -y], -1),
                     np.stack([y, -z, w, x], -1), np.stack([z, y, -x, w], -1)], axis=1)


def solve_axxb_horaud(T_robot_ee, T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    """Horaud & Dornaika 1995 ``ÃX = XB̃`` (quaternion closed form) → ``(T_ee_marker,
    T_robot_tracker)``.

    ``q_Ã ⊗ q_X = q_X ⊗ q_B̃`` for every relative motion: ``(L(q_Ã) − R(q_B̃)) q_X = 0``;
    ``q_X`` is the eigenvector of the smallest eigenvalue of ``Σ (L − R)ᵀ(L − R)``. Both
    quaternions are taken with ``w ≥ 0`` (a motion and its conjugate share the scalar part).
    Translation and ``Y`` as :func:`solve_axxb_park`.
    """
    A, B = _pairs(T_robot_ee, T_tracker_marker)
    Ar, Br = _relative_motions(A, B)
    D = _quat_left(_quat_wxyz(Ar[:, :3, :3])) - _quat_right(_quat_wxyz(Br[:, :3, :3]))
    S = np.einsum("nki,nkj->ij", D, D)
    w, V = np.linalg.eigh(S)
    if w[1] - w[0] < 1e-12 * max(w[-1], 1e-300):
        raise CalibrationError("Horaud AX = XB: the relative rotations share one axis")
    q = V[:, 0]
    R_X = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    X = make_transform(R_X, _translation_axxb(Ar, Br, R_X))
    return X, _y_from_x(A, B, X)


# --------------------------------------------------------------------------- residuals


def hand_eye_residuals(T_robot_ee, T_tracker_marker, T_ee_marker, T_robot_tracker
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose residuals of a solution: ``(residual_mm (N,), residual_deg (N,))``.

    The predicted marker pose ``B̂_i = T_robot_tracker⁻¹ A_i T_ee_marker`` against the
    measured ``B_i``: distance between the marker origins (mm, tracker frame) and the angle
    of ``R_Bᵀ R_B̂`` (degrees).
    """
    A, B = _pairs(T_robot_ee, T_tracker_marker)
    Bhat = invert_rigid(np.asarray(T_robot_tracker, float)) @ A @ np.asarray(T_ee_marker, float)
    d = np.linalg.norm(Bhat[:, :3, 3] - B[:, :3, 3], axis=1)
    ang = _angle(np.swapaxes(B[:, :3, :3], 1, 2) @ Bhat[:, :3, :3])
    return d, np.degrees(ang)


def _residual_vector(p: np.ndarray, A: np.ndarray, B: np.ndarray, X0: np.ndarray,
                     Y0: np.ndarray, scale_mm: float) -> np.ndarray:
    """Stacked residuals (6N,) of the perturbation ``p`` = [ω_X, δt_X, ω_Y, δt_Y] of (X0, Y0):
    marker position error (mm) and rotation error (rad × ``scale_mm``), tracker frame."""
    R_X = Rotation.from_rotvec(p[0:3]).as_matrix() @ X0[:3, :3]
    t_X = X0[:3, 3] + p[3:6]
    R_Y = Rotation.from_rotvec(p[6:9]).as_matrix() @ Y0[:3, :3]
    t_Y = Y0[:3, 3] + p[9:12]
    R_pred = np.einsum("ji,njk,kl->nil", R_Y, A[:, :3, :3], R_X)
    t_pred = np.einsum("ji,nj->ni", R_Y,
                       np.einsum("nij,j->ni", A[:, :3, :3], t_X) + A[:, :3, 3] - t_Y)
    r_rot = _rotvec(np.swapaxes(B[:, :3, :3], 1, 2) @ R_pred) * scale_mm
    return np.concatenate([(t_pred - B[:, :3, 3]).ravel(), r_rot.ravel()])


def _apply_perturbation(p: np.ndarray, X0: np.ndarray, Y0: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    X = make_transform(Rotation.from_rotvec(p[0:3]).as_matrix() @ X0[:3, :3], X0[:3, 3] + p[3:6])
    Y = make_transform(Rotation.from_rotvec(p[6:9]).as_matrix() @ Y0[:3, :3], Y0[:3, 3] + p[9:12])
    return X, Y


def _refine(A: np.ndarray, B: np.ndarray, X0: np.ndarray, Y0: np.ndarray, scale_mm: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Joint nonlinear least squares of ``(X, Y)`` from ``(X0, Y0)`` (see the module doc)."""
    sol = least_squares(_residual_vector, np.zeros(12), args=(A, B, X0, Y0, scale_mm),
                        method="lm")
    if not np.all(np.isfinite(sol.x)):
        raise CalibrationError("hand-eye refinement diverged (non-finite parameters)")
    return _apply_perturbation(sol.x, X0, Y0)


# --------------------------------------------------------------------------- comparison


def _transform_difference(T1: np.ndarray, T2: np.ndarray) -> tuple[float, float]:
    """(translation difference mm, rotation difference deg) between two transforms."""
    d = float(np.linalg.norm(T1[:3, 3] - T2[:3, 3]))
    ang = float(np.degrees(_angle(T1[:3, :3].T @ T2[:3, :3])))
    return d, ang


def _y_difference_at_markers(Y1: np.ndarray, Y2: np.ndarray, B: np.ndarray) -> float:
    """RMS (mm) over the poses of ``|Y1 p − Y2 p|`` at the tracked marker origins ``p``."""
    p = B[:, :3, 3]
    d = p @ (Y1[:3, :3] - Y2[:3, :3]).T + (Y1[:3, 3] - Y2[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def _pairing_mismatch_deg(A: np.ndarray, B: np.ndarray) -> float:
    """RMS (deg) of ``angle(A_j⁻¹A_i) − angle(B_j⁻¹B_i)`` over consecutive pairs: near the
    tracker's rotation noise when pose i of each set is the same instant, large otherwise."""
    Ar = _inv_stack(A[:-1]) @ A[1:]
    Br = _inv_stack(B[:-1]) @ B[1:]
    return float(np.degrees(_rms(_angle(Ar[:, :3, :3]) - _angle(Br[:, :3, :3]))))


# --------------------------------------------------------------------------- held-out


def _folds(n: int, th: HandEyeThresholds) -> tuple[list[np.ndarray], str]:
    if n <= th.loo_max_poses:
        return [np.array([i]) for i in range(n)], "leave-one-out"
    k = th.kfold
    order = np.random.default_rng(0).permutation(n)  # fixed seed: the same set, same folds
    return [np.sort(order[f::k]) for f in range(k)], f"k-fold (k={k})"


def _heldout(A: np.ndarray, B: np.ndarray, X: np.ndarray, Y: np.ndarray,
             th: HandEyeThresholds) -> tuple[float, float, str]:
    """Refit without each fold (from the full solution) and score the left-out poses."""
    folds, how = _folds(len(A), th)
    d_all, a_all = [], []
    for test in folds:
        train = np.setdiff1d(np.arange(len(A)), test)
        Xf, Yf = _refine(A[train], B[train], X, Y, th.rotation_scale_mm)
        d, a = _residuals_raw(A[test], B[test], Xf, Yf)
        d_all.append(d)
        a_all.append(a)
    return _rms(np.concatenate(d_all)), _rms(np.concatenate(a_all)), how


def _residuals_raw(A, B, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hand_eye_residuals` on validated stacks of any length."""
    Bhat = invert_rigid(Y) @ A @ X
    d = np.linalg.norm(Bhat[:, :3, 3] - B[:, :3, 3], axis=1)
    return d, np.degrees(_angle(np.swapaxes(B[:, :3, :3], 1, 2) @ Bhat[:, :3, :3]))


# --------------------------------------------------------------------------- the calibration


_METHODS = (("shah", solve_axyb_shah), ("park", solve_axxb_park), ("horaud", solve_axxb_horaud))


def calibrate_hand_eye(T_robot_ee, T_tracker_marker,
                       thresholds: HandEyeThresholds | None = None) -> HandEyeResult:
    """Hand-eye ``T_ee_marker`` and robot-world ``T_robot_tracker`` from paired poses.

    ``T_robot_ee`` (N, 4, 4): robot forward kinematics; ``T_tracker_marker`` (N, 4, 4): the
    tracker's pose of the drill marker at the same instants; mm. Pose diversity is checked
    first (refused with :class:`CalibrationError` saying what is missing); then Shah's
    ``AX = YB`` seeds the joint refinement, Park's and Horaud's ``AX = XB`` are compared with
    it, and the held-out residual is computed (see the module doc).
    """
    th = thresholds or HandEyeThresholds()
    A, B = _pairs(T_robot_ee, T_tracker_marker)
    diversity = check_pose_diversity(A, th)
    if not diversity.ok:
        raise CalibrationError("hand-eye refused: " + "; ".join(diversity.problems()))
    closed = {}
    for name, solver in _METHODS:
        try:
            closed[name] = solver(A, B)
        except CalibrationError as exc:
            closed[name] = exc
    if isinstance(closed["shah"], CalibrationError):
        raise closed["shah"]
    X, Y = _refine(A, B, *closed["shah"], th.rotation_scale_mm)
    d, a = hand_eye_residuals(A, B, X, Y)
    flags = []
    methods = []
    for name, _ in _METHODS:
        sol = closed[name]
        if isinstance(sol, CalibrationError):
            flags.append(f"{name}: failed ({sol})")
            methods.append(MethodDisagreement(name, *(float("nan"),) * 6, True))
            continue
        Xm, Ym = sol
        x_mm, x_deg = _transform_difference(Xm, X)
        y_deg = _transform_difference(Ym, Y)[1]
        y_mm = _y_difference_at_markers(Ym, Y, B)
        dm, am = hand_eye_residuals(A, B, Xm, Ym)
        flagged = (max(x_mm, y_mm) > th.max_disagreement_mm
                   or max(x_deg, y_deg) > th.max_disagreement_deg)
        if flagged:
            flags.append(f"{name} differs from the refined solution by X {x_mm:.3g} mm / "
                         f"{x_deg:.3g}°, Y {y_mm:.3g} mm / {y_deg:.3g}° (limits "
                         f"{th.max_disagreement_mm:g} mm / {th.max_disagreement_deg:g}°)")
        methods.append(MethodDisagreement(name, x_mm, x_deg, y_mm, y_deg, _rms(dm), _rms(am),
                                          flagged))
    pairing = _pairing_mismatch_deg(A, B)
    if pairing > th.max_pairing_mismatch_deg:
        flags.append(f"relative rotation angles of robot and tracker differ by {pairing:.3g}° "
                     f"RMS (limit {th.max_pairing_mismatch_deg:g}°): are pose i of both files "
                     "the same instant?")
    h_mm, h_deg, how = _heldout(A, B, X, Y, th)
    return HandEyeResult(
        T_ee_marker=X, T_robot_tracker=Y, rms_mm=_rms(d), rms_deg=_rms(a),
        max_mm=float(d.max()), max_deg=float(a.max()), residuals_mm=d, residuals_deg=a,
        heldout_rms_mm=h_mm, heldout_rms_deg=h_deg, heldout_method=how,
        methods=tuple(methods), pairing_mismatch_deg=pairing, diversity=diversity,
        rotation_scale_mm=th.rotation_scale_mm, flags=tuple(flags))
