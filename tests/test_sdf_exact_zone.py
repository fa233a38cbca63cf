"""The stored field is the exact field wherever the fixture can act (docs/distance-fields.md,
"Accuracy"): at every voxel centre with SDF up to the crop margin (τf max + burr max), the
distance is the exact signed EDT's (so within the binary mask's limit of the analytic truth)
and the query's direction is the exact field's gradient, away from medial-axis ridges
(:mod:`console.anatomy.accuracy`).
"""

from __future__ import annotations

import numpy as np
import pytest

from console.anatomy.accuracy import compare_with_exact, ridge_voxels
from console.anatomy.sdf import _crop_mask, build_sdf, coarse_stride, query_voxels
from console.anatomy.segmentation import Segment, Segmentation
from console.control.virtual_fixture import TAU_F_MAX_MM
from console.frames import axis_angle_to_matrix

ZONE_MM = 10.0  # τf max (8) + burr radius max (2): the whole default crop margin
DIST_TOL_MM = 0.02  # the stored field against the exact signed EDT
ANGLE_P99_DEG, ANGLE_MAX_DEG = 1.0, 5.0

TORUS_R, TORUS_r = 2.0, 0.7  # ring radius and tube radius (mm), the ring in image x-y


def torus_sdf(p):
    """Exact signed distance (mm) to a torus about image z: concave inside its hole, with a
    medial-axis ridge (the z axis, equidistant from the whole ring) inside the zone."""
    q = np.linalg.norm(p[:, :2], axis=1) - TORUS_R
    return np.hypot(q, p[:, 2]) - TORUS_r


def torus_seg(spacing, R, margin):
    """A torus on a grid of ``spacing`` with axes R·diag(spacing) (oblique), large enough for
    the whole crop of ``margin``."""
    extent = 2 * np.array([TORUS_R + TORUS_r] * 2 + [TORUS_r]) + 2 * margin
    shape = tuple(int(v) for v in np.ceil(extent / spacing) + 4)
    T = np.eye(4)
    T[:3, :3] = R @ np.diag(spacing)
    T[:3, 3] = -T[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    lab = (torus_sdf(p) <= 0).reshape(shape).astype(np.uint8)
    return Segmentation([lab], [Segment("torus", 1, (0,), (1.0, 0.0, 0.0))], T)


OBLIQUE = axis_angle_to_matrix(np.array([1.0, 2.0, 0.5]), np.radians(25.0))


@pytest.mark.parametrize(("spacing", "margin", "stride"), [
    (np.array([0.18, 0.2, 0.16]), ZONE_MM, 2),  # the whole 10 mm zone, coarse stride 2
    (np.array([0.1, 0.09, 0.08]), 4.0, 4),  # stride 4 (a smaller margin: the test's size)
], ids=["stride2-10mm", "stride4-4mm"])
def test_analytic_torus_on_an_anisotropic_oblique_grid(spacing, margin, stride):
    seg = torus_seg(spacing, OBLIQUE, margin)
    # (A grid this small defaults to one exact level: ask for the two levels of a real CT.)
    fields = build_sdf(seg, margin_mm=margin, progress=False, stride=coarse_stride(spacing))
    assert fields.levels("torus")["coarse_stride"] == stride
    # Against the exact signed EDT of the same mask, and its gradient.
    c = compare_with_exact(fields, seg, "torus", zone_mm=margin)
    assert c.points > 1_000_000
    assert -DIST_TOL_MM <= c.error_min_mm and c.error_max_mm <= DIST_TOL_MM
    assert c.angle_p99_deg <= ANGLE_P99_DEG and c.angle_max_deg <= ANGLE_MAX_DEG
    # Few points left out as near a ridge (none on grids coarser than RIDGE_WITHIN_MM).
    assert c.ridge_points < 0.05 * c.points
    # Against the analytic truth: within the mask's limit (half a voxel diagonal, oblique).
    lv = fields.levels("torus")
    start, n = np.array(lv["crop_start"]), np.array(lv["crop_shape"])
    rng = np.random.default_rng(3)
    ijk = start + rng.integers(0, n, (200_000, 3))
    p = ijk @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
    truth = torus_sdf(p)
    keep = truth <= margin
    sdf, _ = query_voxels(fields, "torus", ijk[keep] - start)
    bound = float(np.linalg.norm(spacing)) / 2 + 0.01
    assert np.abs(sdf - truth[keep]).max() <= bound


def test_query_point_is_the_compared_field():
    """What compare_with_exact measures is what the loop reads: query_point at voxel centres
    (image mm) gives query_voxels' values and directions wherever d < τf max."""
    spacing = np.array([0.1, 0.09, 0.08])
    seg = torus_seg(spacing, OBLIQUE, 4.0)
    fields = build_sdf(seg, margin_mm=4.0, progress=False, stride=coarse_stride(spacing))
    start = np.array(fields.levels("torus")["crop_start"])
    n = np.array(fields.levels("torus")["crop_shape"])
    ijk = np.random.default_rng(4).integers(1, n - 1, (20_000, 3))
    sdf, direction = query_voxels(fields, "torus", ijk)
    p = (ijk + start) @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
    burr = 1.0
    d, v, far, _ = fields.query_batch(p, burr, smooth_below_mm=TAU_F_MAX_MM)
    assert not far.any()
    act = d[:, 0] < TAU_F_MAX_MM
    assert act.sum() > 5000
    # The same arithmetic, up to rounding in image → index coordinates, which can pick the
    # neighbouring 3×3×3 feature nodes at a voxel centre halfway between two (another set of
    # candidates: equal but where one of the sets misses the nearest feature).
    diff = np.abs(d[act, 0] - (sdf[act] - burr))
    ang = np.degrees(np.arccos(np.clip((v[act, 0] * direction[act]).sum(1), -1.0, 1.0)))
    assert (diff < 1e-9).mean() > 0.999 and diff.max() <= DIST_TOL_MM
    assert (ang < 1e-3).mean() > 0.99 and ang.max() <= ANGLE_MAX_DEG
    # Beyond τf the cheaper coarse value is a true "that far" (within its asserted bounds).
    assert (d[~act, 0] >= TAU_F_MAX_MM - 0.05).all()


def test_real_anatomy_matches_the_stride_one_build(jhu):
    """jhu_011 (0.096 mm, oblique, coarse stride 4): the stored field of the Chorda Tympani
    against the one-level stride-1 build (the exact field) at voxel centres over the whole
    zone up to SDF 10 mm, directions away from ridges."""
    name = "Chorda Tympani"
    fields = build_sdf(jhu, [name], margin_mm=ZONE_MM, progress=False)
    exact = build_sdf(jhu, [name], margin_mm=ZONE_MM, progress=False, stride=1)
    assert fields.levels(name)["coarse_stride"] == 4
    lv = exact.levels(name)
    assert lv == {**lv, **{k: fields.levels(name)[k] for k in ("crop_start", "crop_shape")}}
    start, n = np.array(lv["crop_start"]), np.array(lv["crop_shape"])
    mask = _crop_mask(jhu, name, start, start + n)
    ridge = ridge_voxels(mask, np.linalg.norm(jhu.T_image_ijk[:3, :3], axis=0))
    ijk = np.random.default_rng(5).integers(0, n, (400_000, 3))
    ref, ref_dir = query_voxels(exact, name, ijk)
    keep = ref <= ZONE_MM
    ijk, ref, ref_dir = ijk[keep], ref[keep], ref_dir[keep]
    sdf, direction = query_voxels(fields, name, ijk)
    assert np.abs(sdf - ref).max() <= DIST_TOL_MM
    off = ~ridge[tuple(ijk.T)]
    ang = np.degrees(np.arccos(np.clip((direction * ref_dir).sum(1), -1.0, 1.0)))[off]
    assert off.mean() > 0.9
    assert np.percentile(ang, 99) <= ANGLE_P99_DEG and ang.max() <= ANGLE_MAX_DEG


def test_a_one_voxel_structure_has_no_direction_to_compare_on_its_axis():
    """A rod one voxel thick: on its axis the exact field's central difference vanishes by
    symmetry (no direction there); those points are counted with the ridges, not compared as
    a 180° error, and everywhere else the figures hold."""
    spacing = np.array([0.1, 0.1, 0.1])
    shape = (60, 60, 60)
    lab = np.zeros(shape, np.uint8)
    lab[30, 30, 10:50] = 1  # along k: on its axis the i and j differences cancel, k's too
    T = np.diag([*spacing, 1.0])
    seg = Segmentation([lab], [Segment("rod", 1, (0,), (1.0, 0.0, 0.0))], T)
    fields = build_sdf(seg, margin_mm=2.0, progress=False, stride=2)
    # With no turn large enough to make a ridge (180°), only the vanishing gradients are left
    # out: the rod's 38 inner voxels.
    c = compare_with_exact(fields, seg, "rod", zone_mm=2.0, ridge_deg=180.0)
    assert c.angle_max_all_deg == 180.0  # the vanishing gradients are there ...
    assert c.ridge_points == 38  # ... on the rod's inner voxels
    assert c.angle_max_deg <= ANGLE_MAX_DEG  # ... and left out of the comparison
    assert -DIST_TOL_MM <= c.error_min_mm and c.error_max_mm <= DIST_TOL_MM
