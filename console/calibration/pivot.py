"""Pivot calibration: the burr centre in the drill-marker frame from tracked pivoting poses.

The tool is pivoted about a fixed point (a divot) while the tracker records the marker's pose
``T_tracker_marker`` (N, 4, 4), mm. Every pose must map the same unknown tip offset
``t = p_marker_tip`` (marker frame, mm) onto the same unknown pivot ``P = p_tracker_pivot``
(tracker frame, mm)::

    R_i t + p_i = P          (R_i, p_i: rotation and translation of pose i)

Methods (Yaniv, "Which pivot calibration?", Proc. SPIE 9415, 941527, 2015):

* ``aos`` — algebraic one-step least squares (Yaniv §2.1.2): stack ``[R_i  −I] [t; P] = −p_i``
  for all poses (3N × 6) and solve in the least-squares sense (SVD). Rank 6 is required.
* ``sphere`` — sphere fitting (Yaniv §2.1.1, the two-step method): the marker origins ``p_i``
  lie on a sphere about ``P``; ``P`` and the radius minimise the geometric distances
  ``|p_i − P| − r`` (algebraic fit to start, then Levenberg–Marquardt); then
  ``t = mean_i R_iᵀ (P − p_i)``.
* ``ransac`` — RANSAC (Fischler & Bolles, CACM 24(6), 1981) around AOS: minimal samples of
  3 poses give hypotheses; the hypothesis with most inliers wins and the result is AOS on its
  inliers. **Inlier threshold semantics**: pose ``i`` is an inlier of hypothesis ``(t, P)``
  when the tip position it predicts in the tracker frame, ``R_i t + p_i``, lies strictly
  closer than ``threshold_mm`` (a 3-D distance, mm) to the hypothesis's pivot ``P``. This is
  scikit-surgery's criterion (``pivot_calibration_with_ransac``, its ``error_threshold``).

Quality numbers (docs/calibration.md, named exactly): with the 3-D residual of pose ``i``
``e_i = R_i t + p_i − P``:

* ``rms_3d_mm`` = sqrt(mean_i |e_i|²), the 3-D RMS distance;
* ``mean_3d_mm`` = mean_i |e_i| (what SlicerIGT/PLUS/IGSIO call "RMSE");
* ``rms_component_mm`` = sqrt(mean over the 3N components of e²) = ``rms_3d_mm / √3``
  (scikit-surgery's "residual");
* ``residuals_3d_mm`` (per pose), their percentiles, ``outliers`` (indices; see below);
* ``rank`` and ``condition`` of the AOS matrix (3N × 6; for ``sphere`` those of the same
  matrix at its poses, which tells the same story about the orientations);
* ``orientation_spread_deg``: the largest rotation angle between the **first** pose and any
  other (IGSIO's "maximum orientation difference", whose default minimum is 15°; the first
  pose is the reference, not the mean, so the number is reproducible and cheap);
* ``tip_se_mm``: first-order standard error of the tip, sqrt(trace of the tip block of
  σ̂² (AᵀA)⁻¹) with σ̂² = SSR / (3N − 6) (assumes independent, identical component errors);
* ``tip_ci95_mm``: bootstrap (Efron & Tibshirani 1993; poses resampled with replacement,
  seeded ``numpy.random.Generator``) 95th percentile of ``|t_b − t|``: the radius of a
  sphere about the tip holding 95 % of the resampled tips.

``outliers``: for ``ransac`` the poses that are not inliers of the winning hypothesis (they
are excluded from the fit); for ``aos`` and ``sphere`` the poses whose 3-D residual exceeds
``outlier_factor × rms_3d_mm`` (flagged only, still in the fit).

Refused (:class:`~console.calibration.errors.CalibrationError`): malformed poses, fewer than 2
poses, a rank-deficient AOS system (rank < 6: a single pose, or rotations about one axis
only) or a condition number above ``max_condition``, and an orientation spread below
``min_spread_deg`` (default 15°).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import CalibrationError

__all__ = [
    "DEFAULT_MAX_CONDITION",
    "DEFAULT_MIN_SPREAD_DEG",
    "METHODS",
    "PivotResult",
    "aos_system",
    "calibrate_pivot",
    "orientation_spread_deg",
    "pivot_aos",
    "pivot_ransac",
    "pivot_residuals",
    "pivot_sphere",
    "rank_and_condition",
    "validate_poses",
]

METHODS = ("aos", "ransac", "sphere")
#: IGSIO's default minimum orientation spread (docs/calibration.md).
DEFAULT_MIN_SPREAD_DEG = 15.0
#: Condition number of the AOS matrix above which the set is refused as near rank-deficient.
#: A 15° cone of 20 poses gives ≈ 20–40; rotation about one axis only gives ≳ 1e7 with noise.
DEFAULT_MAX_CONDITION = 1e4
#: Rotation parts must be orthonormal to this (max |RᵀR − I|); files print ~10 digits.
_ORTHONORMAL_TOL = 1e-4
#: Relative singular-value tolerance for the rank of the AOS matrix.
_RANK_RTOL = 1e-9
_PERCENTILES = (50, 90, 99)


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class PivotResult:
    """A pivot calibration and its quality numbers (see the module docstring for each).

    ``tip_mm`` (3,) is ``p_marker_tip`` (marker frame, mm); ``pivot_mm`` (3,) is
    ``p_tracker_pivot`` (tracker frame, mm). ``residuals_3d_mm`` (N,) is per input pose, in
    input order, for every pose (RANSAC outliers included, evaluated against the final model).
    ``inliers`` are the poses the final fit used (all of them for ``aos``/``sphere``).
    """

    method: str
    tip_mm: np.ndarray
    pivot_mm: np.ndarray
    rms_3d_mm: float
    mean_3d_mm: float
    rms_component_mm: float
    residuals_3d_mm: np.ndarray
    outliers: tuple[int, ...]
    inliers: tuple[int, ...]
    n_poses: int
    rank: int
    condition: float
    orientation_spread_deg: float
    tip_se_mm: float
    tip_ci95_mm: float | None
    n_bootstrap: int
    seed: int | None
    outlier_rule: str
    sphere_radius_mm: float | None = None
    ransac: dict | None = None

    @property
    def T_marker_tip(self) -> np.ndarray:
        """``T_marker_tip`` (4, 4): identity rotation (tip axes follow the marker), tip offset."""
        T = np.eye(4)
        T[:3, 3] = self.tip_mm
        return T

    def residual_percentiles_mm(self) -> dict[str, float]:
        """3-D residual percentiles over the inliers: ``{"p50", "p90", "p99", "max"}`` in mm."""
        r = self.residuals_3d_mm[list(self.inliers)]
        out = {f"p{q}": float(np.percentile(r, q)) for q in _PERCENTILES}
        out["max"] = float(r.max())
        return out

    def as_dict(self) -> dict:
        """JSON-ready values under the exact metric names (lists for vectors)."""
        return {
            "method": self.method,
            "tip_mm": [float(v) for v in self.tip_mm],
            "pivot_mm": [float(v) for v in self.pivot_mm],
            "rms_3d_mm": self.rms_3d_mm,
            "mean_3d_mm": self.mean_3d_mm,
            "rms_component_mm": self.rms_component_mm,
            "residual_3d_percentiles_mm": self.residual_percentiles_mm(),
            "residuals_3d_mm": [float(v) for v in self.residuals_3d_mm],
            "outliers": list(self.outliers),
            "outlier_rule": self.outlier_rule,
            "n_poses": self.n_poses,
            "n_used": len(self.inliers),
            "rank": self.rank,
            "condition": self.condition,
            "orientation_spread_deg": self.orientation_spread_deg,
            "tip_se_mm": self.tip_se_mm,
            "tip_ci95_mm": self.tip_ci95_mm,
            "n_bootstrap": self.n_bootstrap,
            "seed": self.seed,
            "sphere_radius_mm": self.sphere_radius_mm,
            "ransac": self.ransac,
        }


# --------------------------------------------------------------------------- checks


def validate_poses(T_tracker_marker, name: str = "T_tracker_marker") -> np.ndarray:
    """Return the poses as a float64 (N, 4, 4) array, else raise CalibrationError.

    Each must be finite, have last row ``[0, 0, 0, 1]`` and a proper rotation (orthonormal
    within 1e-4, det > 0). The message names the first bad pose by index.
    """
    T = np.asarray(T_tracker_marker, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"{name} must have shape (N, 4, 4), got {T.shape}")
    if T.shape[0] == 0:
        raise CalibrationError(f"{name}: no poses")
    bad = np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))
    if bad.size:
        raise CalibrationError(f"{name}[{bad[0]}] is not finite")
    bad = np.flatnonzero(np.max(np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]), axis=1) > 1e-9)
    if bad.size:
        raise CalibrationError(f"{name}[{bad[0]}] has last row {T[bad[0], 3]}, not [0 0 0 1]")
    R = T[:, :3, :3]
    err = np.max(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)), axis=(1, 2))
    bad = np.flatnonzero(err > _ORTHONORMAL_TOL)
    if bad.size:
        raise CalibrationError(f"{name}[{bad[0]}]: rotation is not orthonormal "
                               f"(max |RᵀR − I| = {err[bad[0]]:.3g} > {_ORTHONORMAL_TOL:g})")
    bad = np.flatnonzero(np.linalg.det(R) <= 0.0)
    if bad.size:
        raise CalibrationError(f"{name}[{bad[0]}]: rotation has det ≤ 0 (a reflection)")
    return T


def orientation_spread_deg(T_tracker_marker) -> float:
    """Largest rotation angle (deg) between the first pose and any other, poses (N, 4, 4).

    ``angle_i = atan2(|vee(R_0ᵀR_i − R_iᵀR_0)| / 2, (trace(R_0ᵀR_i) − 1) / 2)`` (accurate near
    0 and π). The reference is the first pose (IGSIO's definition), not the mean.
    """
    R = np.asarray(T_tracker_marker, dtype=np.float64)[:, :3, :3]
    Rrel = np.einsum("ji,njk->nik", R[0], R)
    vee = np.stack([Rrel[:, 2, 1] - Rrel[:, 1, 2], Rrel[:, 0, 2] - Rrel[:, 2, 0],
                    Rrel[:, 1, 0] - Rrel[:, 0, 1]], axis=1)
    tr = np.trace(Rrel, axis1=1, axis2=2)
    return float(np.degrees(np.max(np.arctan2(np.linalg.norm(vee, axis=1), tr - 1.0))))


def aos_system(T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    """The AOS least-squares system ``A x = b`` (Yaniv 2015 §2.1.2) of poses (N, 4, 4).

    ``A`` (3N, 6) stacks ``[R_i  −I]``; ``b`` (3N,) stacks ``−p_i``; ``x = [t; P]`` (mm).
    """
    T = np.asarray(T_tracker_marker, dtype=np.float64)
    n = T.shape[0]
    A = np.empty((n, 3, 6))
    A[:, :, :3] = T[:, :3, :3]
    A[:, :, 3:] = -np.eye(3)
    return A.reshape(3 * n, 6), -T[:, :3, 3].reshape(3 * n)


def rank_and_condition(A: np.ndarray) -> tuple[int, float]:
    """Numerical rank (singular values above 1e-9 × the largest) and 2-norm condition of A."""
    s = np.linalg.svd(A, compute_uv=False)
    if s.size < 6 or s[0] == 0.0:
        return int(np.sum(s > _RANK_RTOL * (s[0] if s.size else 0.0))), float("inf")
    rank = int(np.sum(s > _RANK_RTOL * s[0]))
    return rank, float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def _check_geometry(T: np.ndarray, min_spread_deg: float, max_condition: float,
                    what: str = "poses") -> tuple[int, float, float]:
    """Refuse rank-deficient, ill-conditioned or too little rotated pose sets.

    Returns ``(rank, condition, orientation_spread_deg)`` of the set (N, 4, 4).
    """
    if T.shape[0] < 2:
        raise CalibrationError(f"pivot calibration refused: rank-deficient ({what}: "
                               f"{T.shape[0]} pose, rank 3 < 6; at least 2 differently "
                               "rotated poses are needed, ≥ 20 in practice)")
    A, _ = aos_system(T)
    rank, cond = rank_and_condition(A)
    if rank < 6:
        raise CalibrationError(f"pivot calibration refused: rank-deficient ({what}: rank "
                               f"{rank} < 6; the rotations must span more than one axis)")
    spread = orientation_spread_deg(T)
    if spread < min_spread_deg:
        raise CalibrationError(f"pivot calibration refused: orientation spread "
                               f"{spread:.1f}° < {min_spread_deg:g}° ({what}); pivot the tool "
                               "further in its divot")
    if cond > max_condition:
        raise CalibrationError(f"pivot calibration refused: ill-conditioned ({what}: condition "
                               f"{cond:.3g} > {max_condition:g}; the rotations are nearly about "
                               "one axis)")
    return rank, cond, spread


# --------------------------------------------------------------------------- solvers


def _solve_aos(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """AOS solution ``(t, P)`` of poses (N, 4, 4) by SVD least squares (no checks)."""
    A, b = aos_system(T)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x[:3], x[3:]


def pivot_residuals(T_tracker_marker, tip_mm, pivot_mm) -> np.ndarray:
    """Per-pose residual vectors ``e_i = R_i t + p_i − P`` (N, 3), tracker frame, mm."""
    T = np.asarray(T_tracker_marker, dtype=np.float64)
    return T[:, :3, :3] @ np.asarray(tip_mm, float) + T[:, :3, 3] - np.asarray(pivot_mm, float)


def pivot_aos(T_tracker_marker) -> tuple[np.ndarray, np.ndarray]:
    """AOS (Yaniv 2015 §2.1.2) tip ``p_marker_tip`` (3,) and pivot ``p_tracker_pivot`` (3,), mm.

    Validates the poses and refuses rank < 6; for the quality numbers and the spread check
    use :func:`calibrate_pivot`.
    """
    T = validate_poses(T_tracker_marker)
    _check_geometry(T, min_spread_deg=0.0, max_condition=np.inf)
    return _solve_aos(T)


def _fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere ``(centre (3,), radius)`` through points (N, 3), mm.

    Algebraic fit first (linear in ``c`` and ``r² − |c|²``: ``|p|² = 2 c·p + k``), then
    Levenberg–Marquardt on the geometric residuals ``|p_i − c| − r`` (scipy
    ``least_squares``), which is what scikit-surgery minimises (from a different start).
    """
    from scipy.optimize import least_squares

    centroid = points.mean(axis=0)
    q = points - centroid                     # centred for conditioning
    M = np.column_stack([2.0 * q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(M, np.sum(q * q, axis=1), rcond=None)
    c0 = sol[:3]
    r0 = np.sqrt(max(sol[3] + c0 @ c0, 0.0))

    def residual(x):
        return np.linalg.norm(q - x[:3], axis=1) - x[3]

    def jac(x):
        d = q - x[:3]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.column_stack([-d / np.maximum(n, 1e-300), -np.ones(len(q))])

    fit = least_squares(residual, np.append(c0, r0), jac=jac, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return fit.x[:3] + centroid, float(abs(fit.x[3]))


def pivot_sphere(T_tracker_marker) -> tuple[np.ndarray, np.ndarray, float]:
    """Sphere-fit pivot (Yaniv 2015 §2.1.1): ``(tip (3,), pivot (3,), radius)`` in mm.

    The pivot is the centre of the sphere through the marker origins (tracker frame); the tip
    is the mean over poses of the pivot expressed in the marker frame, ``R_iᵀ (P − p_i)``.
    """
    T = validate_poses(T_tracker_marker)
    _check_geometry(T, min_spread_deg=0.0, max_condition=np.inf)
    P, radius = _fit_sphere(T[:, :3, 3])
    tip = np.einsum("nji,nj->ni", T[:, :3, :3], P - T[:, :3, 3]).mean(axis=0)
    return tip, P, radius


def _aos_hypothesis(T: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """AOS on a minimal sample, or None where its rank is < 6 (scikit-surgery's 0.01 rule)."""
    A, b = aos_system(T)
    if np.sum(np.linalg.svd(A, compute_uv=False) >= 0.01) < 6:
        return None
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x[:3], x[3:]


def pivot_ransac(T_tracker_marker, *, n_iterations: int = 100, threshold_mm: float = 4.0,
                 min_inlier_fraction: float = 0.25, seed: int = 0,
                 samples: Iterable[Sequence[int]] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC around AOS: ``(tip (3,), pivot (3,), inlier mask (N,))``, mm.

    ``n_iterations`` minimal samples of 3 distinct poses are drawn with
    ``numpy.random.default_rng(seed)`` (or taken from ``samples``, an iterable of index
    triples, to replay another implementation's random stream). A sample whose AOS matrix has
    fewer than 6 singular values ≥ 0.01 is skipped. Each hypothesis ``(t, P)`` counts its
    inliers: poses with ``|R_i t + p_i − P| < threshold_mm`` (3-D distance in the tracker frame,
    strict). The hypothesis with the most inliers among those with an inlier fraction strictly
    above ``min_inlier_fraction`` wins (the first on ties); the result is AOS on its inliers.
    Raises CalibrationError if no hypothesis reaches the consensus.
    """
    T = validate_poses(T_tracker_marker)
    n = T.shape[0]
    if n_iterations < 1:
        raise CalibrationError(f"n_iterations must be ≥ 1, got {n_iterations}")
    if not threshold_mm > 0.0:
        raise CalibrationError(f"threshold_mm must be > 0, got {threshold_mm}")
    if not 0.0 <= min_inlier_fraction < 1.0:
        raise CalibrationError(f"min_inlier_fraction must be in [0, 1), got "
                               f"{min_inlier_fraction}")
    if n < 3:
        raise CalibrationError(f"RANSAC needs at least 3 poses, got {n}")
    if samples is None:
        rng = np.random.default_rng(seed)
        samples = (rng.choice(n, size=3, replace=False) for _ in range(n_iterations))
    best_mask, best_count = None, -1
    for sample in samples:
        idx = np.asarray(sample, dtype=np.intp)
        if idx.shape != (3,) or len(set(idx.tolist())) != 3 or idx.min() < 0 or idx.max() >= n:
            raise CalibrationError(f"RANSAC sample {idx.tolist()} is not 3 distinct pose "
                                   f"indices in [0, {n})")
        hyp = _aos_hypothesis(T[idx])
        if hyp is None:
            continue
        mask = np.linalg.norm(pivot_residuals(T, *hyp), axis=1) < threshold_mm
        count = int(mask.sum())
        if count / n > min_inlier_fraction and count > best_count:
            best_mask, best_count = mask, count
    if best_mask is None:
        raise CalibrationError(f"RANSAC found no model with more than "
                               f"{min_inlier_fraction:.0%} of the {n} poses within "
                               f"{threshold_mm:g} mm")
    if best_count < 2:
        raise CalibrationError("RANSAC: the best model has fewer than 2 inliers")
    tip, pivot = _solve_aos(T[best_mask])
    return tip, pivot, best_mask


# --------------------------------------------------------------------------- uncertainty


def _tip_standard_error(T: np.ndarray, residuals: np.ndarray) -> float:
    """First-order RMS standard error (mm) of the AOS tip: sqrt(trace σ̂² [(AᵀA)⁻¹]_tt)."""
    A, _ = aos_system(T)
    dof = A.shape[0] - 6
    if dof <= 0:
        return float("nan")
    sigma2 = float(np.sum(residuals * residuals)) / dof
    cov = np.linalg.pinv(A.T @ A)
    return float(np.sqrt(sigma2 * np.trace(cov[:3, :3])))


def _bootstrap_aos(T: np.ndarray, tip: np.ndarray, n_boot: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Bootstrap AOS tips (n_boot, 3) for poses (N, 4, 4), by weighted normal equations.

    A resample with replacement is a multinomial count ``w_i`` per pose; its normal equations
    are ``Σ w_i A_iᵀA_i x = Σ w_i A_iᵀ b_i`` (A_i the 3 × 6 block of pose i), so all resamples
    are solved at once from the per-pose blocks, in coordinates centred on the full solution's
    pivot for conditioning.
    """
    n = T.shape[0]
    A, b = aos_system(T)
    Ai = A.reshape(n, 3, 6)
    bi = b.reshape(n, 3)
    AtA = np.einsum("nki,nkj->nij", Ai, Ai).reshape(n, 36)
    Atb = np.einsum("nki,nk->ni", Ai, bi)
    W = rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(np.float64)
    H = (W @ AtA).reshape(n_boot, 6, 6)
    g = W @ Atb
    x = np.linalg.solve(H, g[..., None])[..., 0]
    return x[:, :3]


def _bootstrap_sphere(T: np.ndarray, pivot: np.ndarray, radius: float, n_boot: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Bootstrap sphere-fit tips (n_boot, 3): weighted Gauss–Newton from the full fit.

    Each resample's multinomial weights ``w_i`` enter ``Σ w_i (|p_i − c| − r)²``; six
    Gauss–Newton steps from the full solution converge for these well-posed fits. The tip of
    each resample is the weighted mean of ``R_iᵀ (c_b − p_i)``.
    """
    n = T.shape[0]
    p = T[:, :3, 3] - pivot
    W = rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(np.float64)
    x = np.tile(np.array([0.0, 0.0, 0.0, radius]), (n_boot, 1))
    for _ in range(6):
        d = p[None, :, :] - x[:, None, :3]                      # (B, N, 3)
        dist = np.linalg.norm(d, axis=2)
        r = dist - x[:, 3:4]                                    # (B, N)
        J = np.concatenate([-d / dist[..., None], -np.ones((n_boot, n, 1))], axis=2)
        WJt = (J * W[..., None]).transpose(0, 2, 1)            # (B, 4, N)
        H = WJt @ J
        g = (WJt @ r[..., None])[..., 0]
        x = x - np.linalg.solve(H, g[..., None])[..., 0]
    c = x[:, :3] + pivot
    # Σ_i w_i R_iᵀ (c − p_i) = (Σ_i w_i R_iᵀ) c − Σ_i w_i R_iᵀ p_i
    Rt = T[:, :3, :3].transpose(0, 2, 1)                        # (N, 3, 3)
    sum_Rt = (W @ Rt.reshape(n, 9)).reshape(n_boot, 3, 3)
    sum_Rtp = W @ np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    return (np.einsum("bij,bj->bi", sum_Rt, c) - sum_Rtp) / n


def _ci95_radius(tips: np.ndarray, tip: np.ndarray) -> float:
    """95th percentile of ``|t_b − t|`` over bootstrap tips (B, 3), mm."""
    return float(np.percentile(np.linalg.norm(tips - tip, axis=1), 95))


# --------------------------------------------------------------------------- entry point


def calibrate_pivot(T_tracker_marker, method: str = "aos", *,
                    min_spread_deg: float = DEFAULT_MIN_SPREAD_DEG,
                    max_condition: float = DEFAULT_MAX_CONDITION,
                    outlier_factor: float = 3.0, n_bootstrap: int = 200, seed: int = 0,
                    ransac_iterations: int = 100, ransac_threshold_mm: float = 4.0,
                    ransac_min_inlier_fraction: float = 0.25,
                    ransac_samples: Iterable[Sequence[int]] | None = None) -> PivotResult:
    """Pivot calibration of poses ``T_tracker_marker`` (N, 4, 4), mm, with its quality numbers.

    ``method``: ``"aos"``, ``"ransac"`` or ``"sphere"`` (module docstring). The geometry checks
    (rank 6, condition ≤ ``max_condition``, orientation spread ≥ ``min_spread_deg``) run on the
    poses the final fit uses (RANSAC: its inliers). ``n_bootstrap`` resamples (0 disables it)
    with ``numpy.random.default_rng(seed)``; RANSAC draws its samples from the same seed.
    Raises :class:`CalibrationError` for refused input.
    """
    if method not in METHODS:
        raise CalibrationError(f"unknown pivot method {method!r}; choose one of {METHODS}")
    if not outlier_factor > 0.0:
        raise CalibrationError(f"outlier_factor must be > 0, got {outlier_factor}")
    if n_bootstrap < 0:
        raise CalibrationError(f"n_bootstrap must be ≥ 0, got {n_bootstrap}")
    T = validate_poses(T_tracker_marker)
    n = T.shape[0]
    rng = np.random.default_rng(seed)
    radius = None
    ransac_info = None

    if method == "ransac":
        _check_geometry(T, 0.0, np.inf)          # the whole set must be solvable at all
        tip, pivot, mask = pivot_ransac(
            T, n_iterations=ransac_iterations, threshold_mm=ransac_threshold_mm,
            min_inlier_fraction=ransac_min_inlier_fraction, seed=seed, samples=ransac_samples)
        ransac_info = {"n_iterations": ransac_iterations, "threshold_mm": ransac_threshold_mm,
                       "min_inlier_fraction": ransac_min_inlier_fraction,
                       "n_inliers": int(mask.sum()),
                       "replayed_samples": ransac_samples is not None}
    else:
        mask = np.ones(n, dtype=bool)
    used = T[mask]
    rank, cond, spread = _check_geometry(used, min_spread_deg, max_condition,
                                         "RANSAC inliers" if method == "ransac" else "poses")
    if method == "aos":
        tip, pivot = _solve_aos(used)
    elif method == "sphere":
        pivot, radius = _fit_sphere(used[:, :3, 3])
        tip = np.einsum("nji,nj->ni", used[:, :3, :3], pivot - used[:, :3, 3]).mean(axis=0)

    e_all = pivot_residuals(T, tip, pivot)
    d_all = np.linalg.norm(e_all, axis=1)
    e_used = e_all[mask]
    d_used = d_all[mask]
    rms_3d = float(np.sqrt(np.mean(d_used * d_used)))
    if method == "ransac":
        outliers = tuple(int(i) for i in np.flatnonzero(~mask))
        rule = (f"not a RANSAC inlier (|R_i t + p_i - P| >= {ransac_threshold_mm:g} mm for the "
                "winning hypothesis); excluded from the fit")
    else:
        outliers = tuple(int(i) for i in np.flatnonzero(d_all > outlier_factor * rms_3d))
        rule = (f"3-D residual > {outlier_factor:g} x rms_3d_mm = "
                f"{outlier_factor * rms_3d:.3f} mm; flagged, kept in the fit")

    ci95 = None
    if n_bootstrap > 0:
        if method == "sphere":
            tips = _bootstrap_sphere(used, pivot, radius, n_bootstrap, rng)
        else:
            tips = _bootstrap_aos(used, tip, n_bootstrap, rng)
        ci95 = _ci95_radius(tips, tip)

    return PivotResult(
        method=method, tip_mm=np.asarray(tip, float), pivot_mm=np.asarray(pivot, float),
        rms_3d_mm=rms_3d, mean_3d_mm=float(np.mean(d_used)),
        rms_component_mm=float(np.sqrt(np.mean(e_used * e_used))),
        residuals_3d_mm=d_all, outliers=outliers,
        inliers=tuple(int(i) for i in np.flatnonzero(mask)), n_poses=n, rank=rank,
        condition=cond, orientation_spread_deg=spread,
        tip_se_mm=_tip_standard_error(used, e_used), tip_ci95_mm=ci95,
        n_bootstrap=n_bootstrap, seed=seed, outlier_rule=rule, sphere_radius_mm=radius,
        ransac=ransac_info)
