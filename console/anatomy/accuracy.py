"""Stored distance fields against the exact field: the reference the tests and
``bench/sdf_build.py`` compare with (docs/distance-fields.md, "Accuracy").

The exact field of an anatomy is the one-level signed EDT of its crop mask
(:func:`console.anatomy.edt.signed_distance`); its direction at a voxel centre is its central
difference gradient, one voxel either side (clamped at the crop's faces, as the query
clamps), mapped to the image frame by ``M⁻ᵀ``. The stored field is compared at every voxel
centre of the crop with exact SDF ≤ ``zone_mm`` (default: the fields' margin, where the
fixture can act), through the query's own code (:func:`console.anatomy.sdf.query_voxels`'s
kernel) with continuous directions everywhere.

Medial-axis ridges: the exact field's gradient is the direction from the nearest feature
(the nearest inside voxel centre, for an outside voxel; to the nearest outside voxel centre,
for an inside one). Where that nearest feature jumps to another part of the surface, the
field has a ridge and its gradient is discontinuous: a central difference across it is a
blend of the two sides, and neither side is "the" direction. A voxel centre is *within 0.1 mm
of a ridge* when the direction to its nearest feature and that of a voxel centre at most
``within_mm`` (0.1 mm) from it (a face neighbour on a 0.096 mm grid) differ by more than
``ridge_deg`` (30°); so is a voxel centre where the exact gradient vanishes (the medial
point of a structure one voxel thick: its central difference is zero by symmetry, and there
is no direction to compare). Directions are compared away from those points; the number of
points left out is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .edt import signed_distance
from .sdf import SDFSet, _anatomy_at, field_mask
from .segmentation import Segmentation
from .sparse_edt import coarse_squared_edt, feature_bits

RIDGE_DEG = 30.0  # a nearest-feature direction turning by more than this between neighbours
RIDGE_WITHIN_MM = 0.1  # ... at most this far apart: a medial-axis ridge
ANGLE_BIN_DEG = 0.005  # histogram bins: angles (0..180°)
ERROR_BIN_MM = 2e-5  # and signed distance errors (±ERROR_SPAN_MM)
ERROR_SPAN_MM = 0.5


def _inside_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the inside voxels' bounding box grown by one voxel, clipped to ``mask``:
    every inside voxel's nearest outside voxel lies in it (its border layer is outside, or the
    crop's face)."""
    lo, hi = [], []
    for axis in range(3):
        other = tuple(x for x in range(3) if x != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        lo.append(max(int(hit[0]) - 1, 0))
        hi.append(min(int(hit[-1]) + 2, mask.shape[axis]))
    return np.array(lo), np.array(hi)


@njit(cache=True, nogil=True)
def _direction(mask, f_out, f_in, off, bits, h0, h1, h2, i, j, k):
    """(mm) vector from the nearest feature of an outside voxel, or to that of an inside one
    (the inside transform's features are packed over its box, at ``off[0:3]`` in the crop;
    the outside transform's over the crop, ``off[3:6]`` = 0)."""
    if mask[i, j, k]:
        code = f_in[i - off[0], j - off[1], k - off[2]]
        bj, bk = bits[2], bits[3]
        o0, o1, o2 = off[0], off[1], off[2]
        sign = -1.0
    else:
        code = f_out[i, j, k]
        bj, bk = bits[0], bits[1]
        o0, o1, o2 = off[3], off[4], off[5]
        sign = 1.0
    fi = (code >> (bj + bk)) + o0
    fj = ((code >> bk) & ((1 << bj) - 1)) + o1
    fk = (code & ((1 << bk) - 1)) + o2
    return sign * (i - fi) * h0, sign * (j - fj) * h1, sign * (k - fk) * h2


@njit(cache=True, nogil=True, parallel=True)
def _ridge_kernel(mask, f_out, f_in, off, bits, h0, h1, h2, within, cos_max, out):
    n0, n1, n2 = mask.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                a0, a1, a2 = _direction(mask, f_out, f_in, off, bits, h0, h1, h2, i, j, k)
                na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
                hit = False
                for axis in range(3):
                    h = h0 if axis == 0 else (h1 if axis == 1 else h2)
                    if h > within or hit:
                        continue
                    for step in (-1, 1):
                        u, v, w = np.int64(i), np.int64(j), np.int64(k)
                        if axis == 0:
                            u += step
                        elif axis == 1:
                            v += step
                        else:
                            w += step
                        if not (0 <= u < n0 and 0 <= v < n1 and 0 <= w < n2):
                            continue
                        b0, b1, b2 = _direction(mask, f_out, f_in, off, bits, h0, h1, h2, u,
                                                v, w)
                        nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
                        if a0 * b0 + a1 * b1 + a2 * b2 < cos_max * na * nb:
                            hit = True
                out[i, j, k] = hit


def ridge_voxels(mask: np.ndarray, spacing, ridge_deg: float = RIDGE_DEG,
                 within_mm: float = RIDGE_WITHIN_MM) -> np.ndarray:
    """Bool array of ``mask``'s shape (the crop; it needs inside and outside voxels): the
    voxel centres within ``within_mm`` of a medial-axis ridge of the exact field (see the
    module docstring). ``spacing``: voxel size (mm) along i, j, k of an orthogonal grid."""
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    if not mask.any() or mask.all():
        raise ValueError("ridge_voxels needs inside and outside voxels")
    f_out = np.empty(mask.shape, np.int32)
    coarse_squared_edt(mask, (0, 0, 0), 1, mask.shape, spacing, f_out)
    lo, hi = _inside_box(mask)
    outside = np.ascontiguousarray(~mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    f_in = np.empty(outside.shape, np.int32)
    coarse_squared_edt(outside, (0, 0, 0), 1, outside.shape, spacing, f_in)
    bits = np.array([*feature_bits(mask.shape)[1:], *feature_bits(outside.shape)[1:]],
                    np.int64)
    out = np.zeros(mask.shape, np.bool_)
    h = [float(v) for v in spacing]
    off = np.array([*lo, 0, 0, 0], np.int64)  # the inside and outside transforms' boxes
    _ridge_kernel(mask, f_out, f_in, off, bits, h[0], h[1], h[2],
                  float(within_mm), math.cos(math.radians(ridge_deg)), out)
    return out


@dataclass
class Comparison:
    """Errors of a stored field against the exact one over a zone (histograms, so that any
    number of anatomies can be pooled with :meth:`merge`).

    Attributes:
        points: voxel centres compared (exact SDF ≤ the zone).
        ridge_points: of them, within ``RIDGE_WITHIN_MM`` of a ridge (directions not compared).
        error_max_mm, error_min_mm: the largest over- and underestimate (stored − exact).
        error_hist: counts of |stored − exact| per ``ERROR_BIN_MM`` (the last bin: beyond).
        angle_hist, angle_hist_all: counts of the angle to the exact direction per
            ``ANGLE_BIN_DEG``, away from ridges and everywhere.
        angle_max_deg, angle_max_all_deg: the largest of each.
    """

    points: int
    ridge_points: int
    error_max_mm: float
    error_min_mm: float
    error_hist: np.ndarray
    angle_hist: np.ndarray
    angle_hist_all: np.ndarray
    angle_max_deg: float
    angle_max_all_deg: float

    def merge(self, other: Comparison) -> Comparison:
        return Comparison(
            self.points + other.points, self.ridge_points + other.ridge_points,
            max(self.error_max_mm, other.error_max_mm), min(self.error_min_mm,
                                                            other.error_min_mm),
            self.error_hist + other.error_hist, self.angle_hist + other.angle_hist,
            self.angle_hist_all + other.angle_hist_all,
            max(self.angle_max_deg, other.angle_max_deg),
            max(self.angle_max_all_deg, other.angle_max_all_deg))

    @staticmethod
    def _quantile(hist: np.ndarray, q: float, width: float) -> float:
        total = int(hist.sum())
        if total == 0:
            return 0.0
        cum = np.cumsum(hist)
        return float((np.searchsorted(cum, q * total) + 1) * width)  # the bin's upper edge

    @property
    def error_p99_mm(self) -> float:
        return self._quantile(self.error_hist, 0.99, ERROR_BIN_MM)

    @property
    def angle_p99_deg(self) -> float:
        return self._quantile(self.angle_hist, 0.99, ANGLE_BIN_DEG)

    @property
    def angle_p99_all_deg(self) -> float:
        return self._quantile(self.angle_hist_all, 0.99, ANGLE_BIN_DEG)

    def summary(self) -> dict:
        """The figures as a JSON-ready dict."""
        return {
            "points": self.points, "ridge_points": self.ridge_points,
            "ridge_fraction": self.ridge_points / max(self.points, 1),
            "error_max_mm": self.error_max_mm, "error_min_mm": self.error_min_mm,
            "error_abs_p99_mm": self.error_p99_mm,
            "angle_p99_deg": self.angle_p99_deg, "angle_max_deg": self.angle_max_deg,
            "angle_p99_all_deg": self.angle_p99_all_deg,
            "angle_max_all_deg": self.angle_max_all_deg,
        }


@njit(cache=True, nogil=True, parallel=True)
def _compare_kernel(geom, data, bricks, imeta, fmeta, a, ref, ridge, zone, slabs, err_bin,
                    err_span, ang_bin, e_hist, a_hist, a_all, e_ext, a_ext, counts):
    """Per slab of i-planes (one histogram row each): every voxel with ref ≤ zone."""
    n0, n1, n2 = ref.shape
    ne = e_hist.shape[1]
    na = a_hist.shape[1]
    for s in prange(slabs):
        emax, emin, amax, amax_all = -np.inf, np.inf, 0.0, 0.0
        pts = 0
        rid = 0
        for i in range(s * n0 // slabs, (s + 1) * n0 // slabs):
            for j in range(n1):
                for k in range(n2):
                    r = ref[i, j, k]
                    if r > zone:
                        continue
                    d, g0, g1, g2 = _anatomy_at(geom, data, bricks, imeta, fmeta, a,
                                                float(i), float(j), float(k),
                                                np.inf)
                    pts += 1
                    e = d - r
                    emax = max(emax, e)
                    emin = min(emin, e)
                    b = min(int(abs(e) / err_bin), ne - 1)
                    e_hist[s, b] += 1
                    # The exact central differences, clamped as the query clamps.
                    x0 = ref[min(i + 1, n0 - 1), j, k] - ref[max(i - 1, 0), j, k]
                    x1 = ref[i, min(j + 1, n1 - 1), k] - ref[i, max(j - 1, 0), k]
                    x2 = ref[i, j, min(k + 1, n2 - 1)] - ref[i, j, max(k - 1, 0)]
                    ang = _angle(geom, g0, g1, g2, x0, x1, x2)
                    b = min(int(ang / ang_bin), na - 1)
                    a_all[s, b] += 1
                    amax_all = max(amax_all, ang)
                    # Where the exact gradient vanishes (the medial point of a structure one
                    # voxel thick, by symmetry) there is no direction to compare: a ridge.
                    if ridge[i, j, k] or (x0 == 0.0 and x1 == 0.0 and x2 == 0.0):
                        rid += 1
                    else:
                        a_hist[s, b] += 1
                        amax = max(amax, ang)
        e_ext[s, 0], e_ext[s, 1] = emax, emin
        a_ext[s, 0], a_ext[s, 1] = amax, amax_all
        counts[s, 0], counts[s, 1] = pts, rid


@njit(cache=True, nogil=True)
def _angle(geom, g0, g1, g2, x0, x1, x2):
    """Degrees between two index-space gradients once mapped to the image frame (M⁻ᵀ);
    180 where one of them vanishes (no direction: the worst case)."""
    a0 = geom[3, 0] * g0 + geom[3, 1] * g1 + geom[3, 2] * g2
    a1 = geom[4, 0] * g0 + geom[4, 1] * g1 + geom[4, 2] * g2
    a2 = geom[5, 0] * g0 + geom[5, 1] * g1 + geom[5, 2] * g2
    b0 = geom[3, 0] * x0 + geom[3, 1] * x1 + geom[3, 2] * x2
    b1 = geom[4, 0] * x0 + geom[4, 1] * x1 + geom[4, 2] * x2
    b2 = geom[5, 0] * x0 + geom[5, 1] * x1 + geom[5, 2] * x2
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if na == 0.0 or nb == 0.0:
        return 180.0
    c = (a0 * b0 + a1 * b1 + a2 * b2) / (na * nb)
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))


def compare_with_exact(fields: SDFSet, seg: Segmentation, name: str,
                       zone_mm: float | None = None, ridge_deg: float = RIDGE_DEG,
                       within_mm: float = RIDGE_WITHIN_MM) -> Comparison:
    """The stored field of ``name`` against the exact field of the same crop at every voxel
    centre with exact SDF ≤ ``zone_mm`` (default: the fields' margin): see the module
    docstring. ``seg`` is the segmentation the fields were built from (a sheared one: the
    exact field is that of its resampled mask, :func:`~console.anatomy.sdf.field_mask`)."""
    a = fields.index(name)
    lv = fields.levels(name)
    start = np.asarray(lv["crop_start"])
    mask = np.ascontiguousarray(field_mask(fields, seg, name, start, start + np.asarray(
        lv["crop_shape"])))
    spacing = np.linalg.norm(fields.T_image_ijk[:3, :3], axis=0)
    ref = signed_distance(mask, spacing)
    ridge = ridge_voxels(mask, spacing, ridge_deg, within_mm)
    del mask
    zone = fields.margin_mm if zone_mm is None else float(zone_mm)
    slabs = min(64, ref.shape[0])
    ne = int(round(ERROR_SPAN_MM / ERROR_BIN_MM)) + 1
    na = int(round(180.0 / ANGLE_BIN_DEG)) + 1
    e_hist = np.zeros((slabs, ne), np.int64)
    a_hist = np.zeros((slabs, na), np.int64)
    a_all = np.zeros((slabs, na), np.int64)
    e_ext = np.zeros((slabs, 2))
    a_ext = np.zeros((slabs, 2))
    counts = np.zeros((slabs, 2), np.int64)
    _compare_kernel(*fields.kernel_args, a, ref, ridge, zone, slabs, ERROR_BIN_MM,
                    ERROR_SPAN_MM, ANGLE_BIN_DEG, e_hist, a_hist, a_all, e_ext, a_ext, counts)
    return Comparison(
        points=int(counts[:, 0].sum()), ridge_points=int(counts[:, 1].sum()),
        error_max_mm=float(e_ext[:, 0].max()), error_min_mm=float(e_ext[:, 1].min()),
        error_hist=e_hist.sum(axis=0), angle_hist=a_hist.sum(axis=0),
        angle_hist_all=a_all.sum(axis=0), angle_max_deg=float(a_ext[:, 0].max()),
        angle_max_all_deg=float(a_ext[:, 1].max()))
