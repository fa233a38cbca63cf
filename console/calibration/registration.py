"""Paired-point rigid registration (image ← measured) and its predicted target error.

Fiducials are known in the image (CT, LPS mm: ``p_image``) and measured in another frame
(robot or tracker, touched with the burr: ``p_measured``), pair by pair. The registration
``T_image_measured`` (4, 4, rigid) minimises ``Σ_i |R m_i + t − y_i|²``.

Method: Arun, Huang & Blostein (IEEE PAMI 9(5), 1987) / Horn (JOSA A 4(4), 1987) with
Umeyama's reflection-safe correction ("Least-squares estimation of transformation parameters
between two point patterns", IEEE PAMI 13(4), 1991): with centroids ``m̄, ȳ`` and
``H = Σ (m_i − m̄)(y_i − ȳ)ᵀ = U S Vᵀ``, ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ`` and ``t = ȳ − R m̄``.
The ``det`` term makes ``R`` a proper rotation (never a reflection), also for coplanar
fiducials, where the reflection would fit exactly as well.

Quality numbers:

* ``fre_mm`` — fiducial registration error, the RMS over fiducials of the 3-D residual
  ``|T m_i − y_i|``; per-fiducial residuals (vector and magnitude);
* leave-one-out error per fiducial ``i``: register with the others, then ``|T_{−i} m_i − y_i|``
  (needs ≥ 4 fiducials; ``None`` where the others are collinear);
* predicted TRE (Fitzpatrick, West & Maurer, "Predicting error in rigid-body point-based
  registration", IEEE TMI 17(5):694–702, 1998; its first-order expression for the
  expected squared TRE at a target ``r``)::

      TRE²(r) ≈ FLE² / N · (1 + 1/3 · Σ_{k=1..3} d_k² / f_k²)

  with ``FLE²`` the expected squared 3-D fiducial localisation error (``FLE = √3 σ`` for an
  isotropic per-axis σ), ``N`` the number of fiducials, ``d_k`` the distance of the target
  ``r`` from the k-th principal axis of the fiducial configuration (through its centroid) and
  ``f_k`` the RMS distance of the fiducials from that axis. With ``λ_1 ≥ λ_2 ≥ λ_3`` the
  eigenvalues of the fiducials' covariance ``(1/N) Σ (y_i − ȳ)(y_i − ȳ)ᵀ`` and ``e_k`` its
  eigenvectors: ``f_k² = Σ_j λ_j − λ_k`` and ``d_k² = |r − ȳ|² − ((r − ȳ)·e_k)²``.
  Without a given FLE it is estimated from the FRE by the same paper's
  ``⟨FRE²⟩ ≈ (1 − 2/N) ⟨FLE²⟩``, ``FLE² ≈ FRE² · N / (N − 2)``; the result says which
  (``fle_source``). FRE itself does not predict TRE (Fitzpatrick, "Fiducial registration
  error and target registration error are uncorrelated", Proc. SPIE 7261, 2009): it only
  sizes the FLE.

Validity of the predicted TRE (and refusals, :class:`RegistrationError`): fewer than 3 pairs,
mismatched counts, collinear fiducials (``sqrt(λ_2) ≤ 1e-6 · sqrt(λ_1)``: the rotation about
the line is undetermined), and near-degenerate configurations for the prediction: the formula
is first order in ``FLE / f_k`` (isotropic, independent, identically distributed FLE), so it
is refused when ``min_k f_k < min_extent_to_fle · FLE`` (default 10).

Planar and near-planar sets are refused too (``min_mirror_fre_mm``, default
:data:`MIN_MIRROR_FRE_MM`), not because their fit is undetermined (it is unique for any
non-collinear set, and the TRE formula holds with every ``f_k > 0``) but because they cannot
detect a **mirrored image**: the mirror image of a planar set is a proper rotation of it, so
image fiducials read with one axis flipped (a mirrored image: left and right swapped, one
direction's sign lost; not RAS↔LPS, which is a rotation about the S axis that no fiducial
set can detect, handled by the files' coordinate system) register with the same small FRE,
and every target off the fiducials' plane lands on the wrong side of it — a silent wrong
geometry. :func:`mirror_fre` is the FRE of the best proper rigid fit of the
fiducials onto their own mirror image (≈ twice their RMS distance from the best-fit plane; 0
for any 3 pins): the FRE a flipped image would show. Below ``min_mirror_fre_mm`` (2 mm, twice
the wizard's default FRE limit) a flipped image could pass the FRE check, so the set is
refused and the message says how far off the plane a pin must go. ``min_mirror_fre_mm=0``
accepts planar sets (a user who knows the image's handedness is right).

Unordered matching (``match_unordered``): for ≤ 8 fiducials, every permutation is scored by
how well it preserves the pairwise distances (rigid motions preserve them), the 64 best are
registered and the one with the smallest FRE wins; for more, each point's sorted distances to
the others (its distance signature) are matched by the Hungarian algorithm
(``scipy.optimize.linear_sum_assignment``) and the result registered. A match is refused as
ambiguous when another candidate fits nearly as well (second-best FRE < ``ambiguity_ratio`` ×
best FRE + 1e-9 mm) — e.g. symmetric fiducial layouts.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..frames import apply, make_transform
from .errors import CalibrationError

__all__ = [
    "MIN_EXTENT_TO_FLE",
    "MIN_MIRROR_FRE_MM",
    "RegistrationError",
    "RegistrationResult",
    "TREMap",
    "configuration_axes",
    "match_unordered",
    "check_mirror_threshold",
    "mirror_fre",
    "planar_refusal",
    "predict_tre",
    "register_points",
    "rigid_fit",
    "rigid_fit_batch",
    "tre_map",
]

#: Refuse a TRE prediction when the smallest RMS fiducial distance from a principal axis is
#: below this many FLEs (the formula is first order in FLE / f_k).
MIN_EXTENT_TO_FLE = 10.0
#: Refuse a fiducial set whose own mirror image fits it with an FRE below this (mm): a
#: mirrored (axis-flipped) image would register nearly as well (module docstring).
MIN_MIRROR_FRE_MM = 2.0
_COLLINEAR_RTOL = 1e-6
_EXHAUSTIVE_MAX = 8
_EXHAUSTIVE_REFINE = 64


class RegistrationError(CalibrationError):
    """Registration input or configuration refused; the message says which and why."""


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class RegistrationResult:
    """A paired-point registration and its quality numbers (module docstring).

    ``T_image_measured`` (4, 4) maps measured points into the image (LPS mm). Arrays are
    per fiducial in input (image) order: ``residuals_mm`` (N, 3) = ``T m_i − y_i``,
    ``residual_norms_mm`` (N,), ``loo_errors_mm`` (N,) with NaN where undefined (shown as
    ``None`` in :meth:`as_dict`). ``principal_rms_mm`` (3,) = sqrt(λ_k), ``axis_rms_mm`` (3,)
    = f_k, ``axes`` (3, 3) rows e_k, ``mirror_fre_mm`` :func:`mirror_fre`. ``tre_mm``
    maps target name → predicted RMS TRE (mm).
    """

    T_image_measured: np.ndarray
    fre_mm: float
    residuals_mm: np.ndarray
    residual_norms_mm: np.ndarray
    loo_errors_mm: np.ndarray
    fle_mm: float
    fle_source: str
    n_fiducials: int
    labels: tuple[str, ...]
    image_points_mm: np.ndarray
    measured_points_mm: np.ndarray
    centroid_mm: np.ndarray
    axes: np.ndarray
    principal_rms_mm: np.ndarray
    axis_rms_mm: np.ndarray
    rotation_deg: float
    mirror_fre_mm: float = float("nan")
    tre_mm: dict[str, float] = field(default_factory=dict)
    targets_mm: dict[str, list[float]] = field(default_factory=dict)
    matching: dict | None = None

    def predict_tre(self, targets_image_mm) -> np.ndarray:
        """Predicted RMS TRE (mm) at image points (3,) or (M, 3) for this result's FLE."""
        return predict_tre(self.image_points_mm, targets_image_mm, self.fle_mm)

    def as_dict(self) -> dict:
        """JSON-ready values under the exact metric names."""
        fiducials = []
        for i, label in enumerate(self.labels):
            loo = self.loo_errors_mm[i]
            fiducials.append({
                "label": label,
                "image_mm": [float(v) for v in self.image_points_mm[i]],
                "measured_mm": [float(v) for v in self.measured_points_mm[i]],
                "residual_mm": float(self.residual_norms_mm[i]),
                "residual_vector_mm": [float(v) for v in self.residuals_mm[i]],
                "loo_error_mm": None if np.isnan(loo) else float(loo),
            })
        finite_loo = self.loo_errors_mm[~np.isnan(self.loo_errors_mm)]
        return {
            "T_image_measured": self.T_image_measured.tolist(),
            "fre_mm": self.fre_mm,
            "fiducials": fiducials,
            "n_fiducials": self.n_fiducials,
            "loo_rms_mm": (float(np.sqrt(np.mean(finite_loo ** 2)))
                           if finite_loo.size else None),
            "fle_mm": self.fle_mm,
            "fle_source": self.fle_source,
            "tre_mm": dict(self.tre_mm),
            "targets_mm": {k: list(v) for k, v in self.targets_mm.items()},
            "rotation_deg": self.rotation_deg,
            "configuration": {
                "centroid_mm": [float(v) for v in self.centroid_mm],
                "principal_axes": self.axes.tolist(),
                "principal_rms_mm": [float(v) for v in self.principal_rms_mm],
                "axis_rms_mm": [float(v) for v in self.axis_rms_mm],
                "mirror_fre_mm": self.mirror_fre_mm,
            },
            "matching": self.matching,
        }


@dataclass(frozen=True)
class TREMap:
    """Predicted TRE over an axis-aligned grid of image points (the drilling region).

    ``x_mm`` (nx,), ``y_mm`` (ny,), ``z_mm`` (nz,) are the grid axes (LPS mm); ``tre_mm``
    (nx, ny, nz) the predicted RMS TRE at ``(x_mm[i], y_mm[j], z_mm[k])``.
    """

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    tre_mm: np.ndarray
    fle_mm: float

    def as_dict(self) -> dict:
        """Axes, the grid of values (nested lists), and its max/mean."""
        return {"x_mm": self.x_mm.tolist(), "y_mm": self.y_mm.tolist(),
                "z_mm": self.z_mm.tolist(), "tre_mm": self.tre_mm.tolist(),
                "fle_mm": self.fle_mm, "max_mm": float(self.tre_mm.max()),
                "mean_mm": float(self.tre_mm.mean())}


# --------------------------------------------------------------------------- rigid fit


def _as_point_set(points, name: str) -> np.ndarray:
    """Finite float64 (N, 3) array, else RegistrationError naming ``name``."""
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise RegistrationError(f"{name} must have shape (N, 3), got {a.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    if bad.size:
        raise RegistrationError(f"{name}[{bad[0]}] is not finite: {a[bad[0]]}")
    return a


def rigid_fit_batch(measured: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Least-squares rigid ``T_image_measured`` (..., 4, 4) of point sets (..., N, 3), mm.

    Umeyama 1991 (no scale): ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ`` from the SVD of the
    cross-covariance ``H = Σ (m_i − m̄)(y_i − ȳ)ᵀ = U S Vᵀ``, ``t = ȳ − R m̄``. Always a
    proper rotation. No validation (a batched kernel for Monte Carlo and matching).
    """
    mc = measured.mean(axis=-2, keepdims=True)
    yc = image.mean(axis=-2, keepdims=True)
    H = np.swapaxes(measured - mc, -1, -2) @ (image - yc)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0.0, 1.0, d)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)
    t = yc[..., 0, :] - (R @ mc[..., 0, :, None])[..., 0]
    T = np.zeros(H.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def configuration_axes(image_points) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Principal axes of a fiducial set (N, 3): ``(centroid, axes (3, 3) rows, sqrt λ, f)``.

    ``λ_1 ≥ λ_2 ≥ λ_3`` are the eigenvalues of ``(1/N) Σ (y_i − ȳ)(y_i − ȳ)ᵀ`` (mm²), ``axes``
    their unit eigenvectors (rows), ``f_k = sqrt(Σ_j λ_j − λ_k)`` the RMS distance of the
    fiducials from axis k (Fitzpatrick et al. 1998).
    """
    y = np.asarray(image_points, dtype=np.float64)
    c = y.mean(axis=0)
    cov = (y - c).T @ (y - c) / len(y)
    lam, vec = np.linalg.eigh(cov)
    order = np.argsort(lam)[::-1]
    lam = np.clip(lam[order], 0.0, None)
    axes = vec[:, order].T
    f = np.sqrt(np.clip(lam.sum() - lam, 0.0, None))
    return c, axes, np.sqrt(lam), f


def _check_configuration(image: np.ndarray, name: str) -> None:
    """Refuse fewer than 3 fiducials and collinear (or coincident) sets."""
    if len(image) < 3:
        raise RegistrationError(f"{name}: {len(image)} fiducials; registration needs ≥ 3 "
                                "(non-collinear)")
    _, _, s, _ = configuration_axes(image)
    if s[0] == 0.0 or s[1] <= _COLLINEAR_RTOL * s[0]:
        raise RegistrationError(
            f"{name}: the fiducials are collinear (principal RMS extents "
            f"{s[0]:.3g}, {s[1]:.3g}, {s[2]:.3g} mm); the rotation about their line is "
            "undetermined")


def mirror_fre(image_points) -> float:
    """FRE (mm) of the best proper rigid fit of a fiducial set (N, 3) onto its mirror image.

    What a registration to a mirrored (one axis flipped) image of these fiducials would show
    as FRE at best: 0 for a planar set, about twice the RMS distance from the best-fit plane
    otherwise. Every mirror is the same up to a rigid motion, so mirroring x is enough.
    """
    y = np.asarray(image_points, dtype=np.float64)
    flipped = y * np.array([-1.0, 1.0, 1.0])
    T = rigid_fit_batch(y, flipped)
    r = apply(T, y) - flipped
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def planar_refusal(image_points, min_mirror_fre_mm: float = MIN_MIRROR_FRE_MM) -> str | None:
    """Why a fiducial set (N, 3) is refused as (nearly) planar, or None when it is not
    (its :func:`mirror_fre` ≥ ``min_mirror_fre_mm``; module docstring)."""
    image = np.asarray(image_points, dtype=np.float64)
    mfre = mirror_fre(image)
    if mfre >= min_mirror_fre_mm:
        return None
    c, axes, s, _ = configuration_axes(image)
    off = np.abs((image - c) @ axes[2])
    need = _off_plane_needed_mm(image, min_mirror_fre_mm)
    fix = (f"Add a fiducial ≥ {need:.2g} mm off the plane of the others" if need is not None
           else "Spread the fiducials out of line and off one plane")
    return (f"the {len(image)} fiducials are (nearly) planar: they lie within "
            f"{off.max():.3g} mm of one plane (RMS {s[2]:.3g} mm), so their mirror image fits "
            f"them with FRE {mfre:.3g} mm < {min_mirror_fre_mm:g} mm (min_mirror_fre_mm). An "
            "image with one flipped axis (a mirrored image, left and right swapped) would "
            "register as well and put every target off that plane on its mirror side. "
            f"{fix}, or set "
            "min_mirror_fre_mm to 0 to accept a planar set knowing the image's handedness is "
            "right")


def check_mirror_threshold(min_mirror_fre_mm: float, max_fre_mm: float, where: str) -> None:
    """The planar guard protects only if a flipped image fails the FRE limit: refuse a
    ``min_mirror_fre_mm`` that is neither 0 (planar sets knowingly accepted) nor above
    ``max_fre_mm`` (CalibrationError naming ``where``)."""
    if min_mirror_fre_mm != 0.0 and not min_mirror_fre_mm > max_fre_mm:
        raise RegistrationError(
            f"{where}.registration_min_mirror_fre_mm {min_mirror_fre_mm:g} mm must be 0 "
            f"(planar sets accepted) or above registration_max_fre_mm ({max_fre_mm:g} mm): "
            "a mirrored image must fail the FRE limit")


def _off_plane_needed_mm(image: np.ndarray, min_mirror_fre_mm: float) -> float | None:
    """Height (mm) above the centroid, along the set's plane normal, at which one added
    fiducial brings :func:`mirror_fre` of the set to ``min_mirror_fre_mm`` (bisection);
    None when no single added fiducial can (a nearly collinear set stays planar with one)."""
    c, axes, s, _ = configuration_axes(image)
    lo, hi = 0.0, 10.0 * (min_mirror_fre_mm + s[0]) * math.sqrt(len(image) + 1)
    if mirror_fre(np.vstack([image, c + hi * axes[2]])) < min_mirror_fre_mm:
        return None
    for _ in range(50):
        z = 0.5 * (lo + hi)
        if mirror_fre(np.vstack([image, c + z * axes[2]])) < min_mirror_fre_mm:
            lo = z
        else:
            hi = z
    return hi


def rigid_fit(measured_points, image_points) -> np.ndarray:
    """Validated least-squares rigid ``T_image_measured`` (4, 4) of pairs (N, 3), mm.

    Raises RegistrationError on mismatched or too few pairs, non-finite points or collinear
    fiducials. See :func:`rigid_fit_batch` for the method.
    """
    m = _as_point_set(measured_points, "measured points")
    y = _as_point_set(image_points, "image points")
    if m.shape != y.shape:
        raise RegistrationError(f"{len(m)} measured points but {len(y)} image points: they "
                                "must pair one to one")
    _check_configuration(y, "image points")
    _check_configuration(m, "measured points")
    return rigid_fit_batch(m, y)


# --------------------------------------------------------------------------- TRE


def predict_tre(image_points, targets_image_mm, fle_mm: float) -> np.ndarray:
    """Predicted RMS TRE (mm) at targets (3,) or (M, 3) — Fitzpatrick, West & Maurer 1998.

    ``image_points`` (N, 3): the fiducials (image frame, mm); ``fle_mm``: RMS 3-D fiducial
    localisation error (``√3 σ`` for per-axis σ). Returns a float for a (3,) target, else (M,).
    Raises RegistrationError for collinear fiducials or a negative/non-finite FLE.
    """
    y = _as_point_set(image_points, "image points")
    _check_configuration(y, "image points")
    fle = float(fle_mm)
    if not np.isfinite(fle) or fle < 0.0:
        raise RegistrationError(f"FLE must be a finite value ≥ 0 mm, got {fle_mm!r}")
    r = np.asarray(targets_image_mm, dtype=np.float64)
    single = r.shape == (3,)
    r = _as_point_set(r.reshape(-1, 3) if r.ndim == 1 else r.reshape(-1, 3), "targets")
    c, axes, _, f = configuration_axes(y)
    q = r - c
    along = q @ axes.T                                    # (M, 3) components on e_k
    d2 = np.sum(q * q, axis=1, keepdims=True) - along ** 2
    tre2 = fle ** 2 / len(y) * (1.0 + np.sum(d2 / f ** 2, axis=1) / 3.0)
    tre = np.sqrt(tre2)
    return float(tre[0]) if single else tre


def tre_map(image_points, lo_mm, hi_mm, step_mm: float, fle_mm: float) -> TREMap:
    """Predicted TRE over the grid ``lo_mm ≤ p ≤ hi_mm`` (image frame, (3,) each), ``step_mm``.

    Axes include both ends where the step divides the range (``numpy.arange`` up to
    ``hi + step/2``). Raises RegistrationError for an empty/inverted box or a step ≤ 0.
    """
    lo = np.asarray(lo_mm, dtype=np.float64).reshape(3)
    hi = np.asarray(hi_mm, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise RegistrationError(f"TRE map box must have finite lo ≤ hi, got {lo} .. {hi}")
    if not step_mm > 0.0:
        raise RegistrationError(f"TRE map step must be > 0 mm, got {step_mm}")
    xs, ys, zs = (np.arange(lo[i], hi[i] + step_mm / 2.0, step_mm) for i in range(3))
    grid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)
    tre = predict_tre(image_points, grid.reshape(-1, 3), fle_mm).reshape(grid.shape[:3])
    return TREMap(xs, ys, zs, tre, float(fle_mm))


# --------------------------------------------------------------------------- LOO


def _leave_one_out(m: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-fiducial leave-one-out error (N,), mm; NaN when N < 4 or the rest is collinear."""
    n = len(y)
    out = np.full(n, np.nan)
    if n < 4:
        return out
    for i in range(n):
        keep = np.arange(n) != i
        try:
            _check_configuration(y[keep], "image points")
            _check_configuration(m[keep], "measured points")
        except RegistrationError:
            continue
        T = rigid_fit_batch(m[keep], y[keep])
        out[i] = float(np.linalg.norm(apply(T, m[i]) - y[i]))
    return out


# --------------------------------------------------------------------------- matching


def _fre_batch(measured: np.ndarray, image: np.ndarray) -> np.ndarray:
    """RMS FRE (mm) of the rigid fit of each pair of stacked sets (..., N, 3)."""
    T = rigid_fit_batch(measured, image)
    pred = measured @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]
    return np.sqrt(np.mean(np.sum((pred - image) ** 2, axis=-1), axis=-1))


def match_unordered(image_points, measured_points, ambiguity_ratio: float = 3.0
                    ) -> tuple[np.ndarray, dict]:
    """Pair unordered measured points with image fiducials: ``(order, info)``.

    Returns ``order`` (N,) such that ``measured_points[order[i]]`` pairs with
    ``image_points[i]``, and ``info`` (``method``, ``fre_mm`` of the best and
    ``second_fre_mm`` of the runner-up candidate, ``ambiguity_ratio``). Method in the module
    docstring. Raises RegistrationError for unequal counts or an ambiguous match.
    """
    y = _as_point_set(image_points, "image points")
    m = _as_point_set(measured_points, "measured points")
    n = len(y)
    if len(m) != n:
        raise RegistrationError(f"unordered matching needs as many measured points as image "
                                f"fiducials: {len(m)} vs {n}")
    _check_configuration(y, "image points")
    Dy = np.linalg.norm(y[:, None] - y[None], axis=2)
    Dm = np.linalg.norm(m[:, None] - m[None], axis=2)
    if n <= _EXHAUSTIVE_MAX:
        perms = np.array(list(itertools.permutations(range(n))), dtype=np.intp)
        cost = np.abs(Dm[perms[:, :, None], perms[:, None, :]] - Dy).sum(axis=(1, 2))
        keep = np.argsort(cost, kind="stable")[:_EXHAUSTIVE_REFINE]
        cand = perms[keep]
        fre = _fre_batch(m[cand], np.broadcast_to(y, (len(cand), n, 3)))
        rank = np.argsort(fre, kind="stable")
        order = cand[rank[0]]
        best = float(fre[rank[0]])
        second = float(fre[rank[1]]) if len(rank) > 1 else float("inf")
        method = f"exhaustive over {len(perms)} permutations (distance-preservation ranked)"
    else:
        from scipy.optimize import linear_sum_assignment

        sig_y = np.sort(Dy, axis=1)[:, 1:]
        sig_m = np.sort(Dm, axis=1)[:, 1:]
        C = np.abs(sig_y[:, None, :] - sig_m[None, :, :]).sum(axis=2)
        rows, cols = linear_sum_assignment(C)
        order = cols[np.argsort(rows)]
        best = float(_fre_batch(m[order], y))
        # Runner-up: the cheapest assignment that differs in at least one pair.
        second = float("inf")
        for i in range(n):
            C2 = C.copy()
            C2[i, order[i]] = 1e300
            r2, c2 = linear_sum_assignment(C2)
            second = min(second, float(_fre_batch(m[c2[np.argsort(r2)]], y)))
        method = "distance signatures + Hungarian assignment"
    if not second > ambiguity_ratio * best + 1e-9:
        raise RegistrationError(
            f"unordered matching is ambiguous: the best pairing has FRE {best:.3f} mm and "
            f"another {second:.3f} mm (< {ambiguity_ratio:g} x); the fiducial layout is too "
            "symmetric — give the measured points in the markups' order")
    info = {"method": method, "order": [int(i) for i in order], "fre_mm": best,
            "second_fre_mm": second, "ambiguity_ratio": ambiguity_ratio}
    return order, info


# --------------------------------------------------------------------------- entry point


def register_points(image_points, measured_points, *, labels=None, fle_mm: float | None = None,
                    targets: dict | None = None, unordered: bool = False,
                    min_extent_to_fle: float = MIN_EXTENT_TO_FLE,
                    min_mirror_fre_mm: float = MIN_MIRROR_FRE_MM) -> RegistrationResult:
    """Register measured fiducials (N, 3) onto image fiducials (N, 3), both mm.

    ``labels``: one name per image fiducial (default ``F1..FN``). ``fle_mm``: RMS 3-D FLE;
    ``None`` estimates it from the FRE (``fle_source`` says which). ``targets``: name →
    image-frame point (3,) at which to predict TRE. ``unordered``: pair the measured points by
    :func:`match_unordered` first. ``min_mirror_fre_mm``: refuse (near-)planar sets whose
    mirror image fits them better than this (0 accepts them). Raises RegistrationError
    (module docstring: refusals).
    """
    y = _as_point_set(image_points, "image points")
    m = _as_point_set(measured_points, "measured points")
    n = len(y)
    if labels is None:
        labels = [f"F{i + 1}" for i in range(n)]
    labels = tuple(str(v) for v in labels)
    if len(labels) != n:
        raise RegistrationError(f"{len(labels)} labels for {n} image fiducials")
    _check_configuration(y, "image points")
    if not (np.isfinite(min_mirror_fre_mm) and min_mirror_fre_mm >= 0.0):
        raise RegistrationError(f"min_mirror_fre_mm must be a finite value ≥ 0 mm, got "
                                f"{min_mirror_fre_mm!r}")
    why = planar_refusal(y, float(min_mirror_fre_mm))
    if why is not None:
        raise RegistrationError(why)
    matching = None
    if unordered:
        order, matching = match_unordered(y, m)
        m = m[order]
    elif len(m) != n:
        raise RegistrationError(f"{len(m)} measured points but {n} image fiducials: they must "
                                "pair one to one, in the same order (or use unordered "
                                "matching)")
    _check_configuration(m, "measured points")
    T = rigid_fit_batch(m, y)
    res = apply(T, m) - y
    norms = np.linalg.norm(res, axis=1)
    fre = float(np.sqrt(np.mean(norms ** 2)))
    if fle_mm is None:
        if n < 3:
            raise RegistrationError("cannot estimate FLE from FRE with < 3 fiducials")
        fle = fre * np.sqrt(n / (n - 2.0))
        fle_source = "estimated_from_fre"
    else:
        fle = float(fle_mm)
        if not np.isfinite(fle) or fle < 0.0:
            raise RegistrationError(f"FLE must be a finite value ≥ 0 mm, got {fle_mm!r}")
        fle_source = "given"
    c, axes, s, f = configuration_axes(y)
    if f.min() < min_extent_to_fle * fle:
        raise RegistrationError(
            f"fiducial configuration is near-degenerate for TRE prediction: its smallest RMS "
            f"distance from a principal axis is {f.min():.3g} mm < {min_extent_to_fle:g} x FLE "
            f"({fle:.3g} mm, {fle_source}); spread the fiducials out of line")
    tre, tpos = {}, {}
    for name, p in (targets or {}).items():
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise RegistrationError(f"target {name!r} must be a finite (3,) point, got {p}")
        tre[str(name)] = predict_tre(y, p, fle)
        tpos[str(name)] = [float(v) for v in p]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    return RegistrationResult(
        T_image_measured=make_transform(T[:3, :3], T[:3, 3]), fre_mm=fre, residuals_mm=res,
        residual_norms_mm=norms, loo_errors_mm=_leave_one_out(m, y), fle_mm=float(fle),
        fle_source=fle_source, n_fiducials=n, labels=labels, image_points_mm=y,
        measured_points_mm=m, centroid_mm=c, axes=axes, principal_rms_mm=s, axis_rms_mm=f,
        rotation_deg=angle, mirror_fre_mm=mirror_fre(y), tre_mm=tre, targets_mm=tpos,
        matching=matching)
