"""Signed distance fields: known answers on analytic shapes, storage, cache, export, query.

Error bounds asserted (binary masks limit accuracy to about half a voxel, docs/distance-fields.md):
* distance: |SDF − true| ≤ h_max − h_min/2 + 0.01 mm within the crop on an axis-aligned grid:
  the mask puts a surface up to h/2 off along an axis of spacing h, and the half-voxel
  correction takes h_min/2 where a face along that axis is h/2 from the voxel centre (0.21 mm
  at 0.2/0.25/0.3 mm spacing); on an oblique grid ≤ |h|/2 + 0.01 (half the voxel diagonal);
* direction: median angle to the true normal ≤ 5° and p95 ≤ 15° beyond 1 mm from the
  surface; direction change between points 0.02 mm apart p99 ≤ 3° (continuity).
"""

from __future__ import annotations

import json

import nrrd
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from console.anatomy import sdf as sdf_module
from console.anatomy.edt import signed_distance, squared_edt
from console.anatomy.sdf import (
    BLEND_MM,
    COARSE_OVER_MM,
    COARSE_UNDER_MM,
    DEFAULT_BAND_MM,
    SDFError,
    SDFSet,
    _crop_mask,
    build_sdf,
    coarse_stride,
    load_or_build,
    plane_spacing,
    reconstruct_levels,
)
from console.anatomy.segmentation import Segment, Segmentation
from console.frames import axis_angle_to_matrix

SPACING = np.array([0.2, 0.25, 0.3])
# Distance error bounds (see the module docstring): axis-aligned grid, and oblique grid
# (where the mask's surface can sit up to half a voxel diagonal off).
BOUND_MM = {"anisotropic": SPACING.max() - SPACING.min() / 2 + 0.01,
            "oblique": float(np.linalg.norm(SPACING)) / 2 + 0.01}


def grid(shape, spacing=SPACING, R=None, centre_mm=(0.0, 0.0, 0.0)):
    """T_image_ijk whose grid of ``shape`` is centred at ``centre_mm``, axes R·diag(spacing)."""
    T = np.eye(4)
    T[:3, :3] = (np.eye(3) if R is None else R) @ np.diag(spacing)
    T[:3, 3] = np.asarray(centre_mm) - T[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    return T


def voxel_centres(shape, T):
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return ijk.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]


def analytic_seg(shape, T, inside_fn, name="shape"):
    pts = voxel_centres(shape, T)
    lab = inside_fn(pts).reshape(shape).astype(np.uint8)
    return Segmentation([lab], [Segment(name, 1, (0,), (1.0, 0.0, 0.0))], T)


def sphere_sdf(p, R):
    r = np.linalg.norm(p, axis=1)
    return r - R, p / np.maximum(r, 1e-12)[:, None]


def box_sdf(p, half):
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return outside + inside


def tube_sdf(p, radius):
    """Infinite tube along image x."""
    r = np.linalg.norm(p[:, 1:], axis=1)
    n = np.zeros_like(p)
    n[:, 1:] = p[:, 1:] / np.maximum(r, 1e-12)[:, None]
    return r - radius, n


def angles_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


OBLIQUE = axis_angle_to_matrix(np.array([1.0, 2.0, 0.5]), np.radians(25.0))
GEOMETRIES = {"anisotropic": np.eye(3), "oblique": OBLIQUE}


@pytest.fixture(scope="module", params=list(GEOMETRIES))
def sphere_fields(request):
    shape = (110, 90, 75)
    T = grid(shape, R=GEOMETRIES[request.param])
    R = 4.0
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p, axis=1) <= R)
    return build_sdf(seg, margin_mm=5.0, progress=False), R, request.param


def test_sphere_distance_and_direction(sphere_fields):
    fields, R, geometry = sphere_fields
    rng = np.random.default_rng(0)
    p = rng.uniform(-8.0, 8.0, (20000, 3))
    d, v, far, nearest = fields.query_batch(p)
    true_d, true_n = sphere_sdf(p, R)
    ok = ~far[:, 0]
    assert ok.sum() > 10000
    assert np.abs(d[ok, 0] - true_d[ok]).max() <= BOUND_MM[geometry]
    assert np.all(nearest == 0)
    ang = angles_deg(v[:, 0], true_n)
    away = ok & (true_d > 1.0)
    assert np.median(ang[away]) <= 5.0
    assert np.percentile(ang[away], 95) <= 15.0
    # Inside, pointing out of the anatomy too (distance increases along it).
    inside = ok & (true_d < -1.0) & (np.linalg.norm(p, axis=1) > 1.0)
    assert np.median(ang[inside]) <= 8.0


def test_direction_is_continuous(sphere_fields):
    fields, R, _ = sphere_fields
    rng = np.random.default_rng(1)
    p = rng.uniform(-7.0, 7.0, (20000, 3))
    u = rng.normal(size=p.shape)
    u /= np.linalg.norm(u, axis=1)[:, None]
    _, v1, far1, _ = fields.query_batch(p)
    _, v2, far2, _ = fields.query_batch(p + 0.02 * u)
    near = ~far1[:, 0] & ~far2[:, 0] & (np.linalg.norm(p, axis=1) > 1.0)
    jump = angles_deg(v1[near, 0], v2[near, 0])
    assert np.percentile(jump, 99) <= 3.0


def test_far_points_get_a_true_lower_bound(sphere_fields):
    fields, R, _ = sphere_fields
    rng = np.random.default_rng(2)
    p = rng.uniform(-30.0, 30.0, (5000, 3))
    d, v, far, _ = fields.query_batch(p)
    true_d, true_n = sphere_sdf(p, R)
    assert far[:, 0].sum() > 1000
    f = far[:, 0]
    assert np.all(d[f, 0] <= true_d[f] + 1e-9)  # never more than the truth
    assert np.all(d[f, 0] >= fields.margin_mm - 1e-9)  # at least the margin away
    assert np.all(angles_deg(v[f, 0], true_n[f]) < 90.0)  # and points away from it


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
def test_box_distance(geometry):
    shape = (80, 70, 50)
    T = grid(shape, R=GEOMETRIES[geometry])
    half = np.array([3.0, 2.0, 2.5])
    seg = analytic_seg(shape, T, lambda p: np.all(np.abs(p) <= half, axis=1))
    fields = build_sdf(seg, margin_mm=3.0, progress=False)
    p = np.random.default_rng(3).uniform(-6, 6, (20000, 3))
    d, _, far, _ = fields.query_batch(p)
    ok = ~far[:, 0]
    err = d[ok, 0] - box_sdf(p[ok], half)
    assert np.abs(err).max() <= BOUND_MM[geometry]


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
def test_thin_tube(geometry):
    """A 0.6 mm radius tube (about 2–3 voxels across): distance and direction off its axis."""
    shape = (60, 70, 60)
    T = grid(shape, R=GEOMETRIES[geometry])
    radius = 0.6
    seg = analytic_seg(shape, T, lambda p: tube_sdf(p, radius)[0] <= 0)
    fields = build_sdf(seg, margin_mm=3.0, progress=False)
    rng = np.random.default_rng(4)
    p = rng.uniform(-3.5, 3.5, (20000, 3))
    p[:, 0] = rng.uniform(-2.0, 2.0, len(p))  # stay away from the grid's ends along the tube
    d, v, far, _ = fields.query_batch(p)
    true_d, true_n = tube_sdf(p, radius)
    ok = ~far[:, 0]
    assert np.abs(d[ok, 0] - true_d[ok]).max() <= BOUND_MM[geometry]
    away = ok & (true_d > 1.0)
    assert np.median(angles_deg(v[away, 0], true_n[away])) <= 5.0


def test_burr_radius_is_subtracted(sphere_fields):
    fields, _, _ = sphere_fields
    p = np.array([5.5, 0.3, -0.2])
    assert fields.query(p, 1.5).distance_mm[0] == pytest.approx(
        fields.query(p, 0.0).distance_mm[0] - 1.5, abs=1e-12)
    with pytest.raises(SDFError, match="burr radius"):
        fields.query(p, -1.0)
    with pytest.raises(SDFError, match="finite"):
        fields.query([np.nan, 0, 0])


def test_single_and_batch_agree_and_nearest_is_min():
    shape = (70, 60, 50)
    T = grid(shape)
    lab = np.zeros(shape, np.uint8)
    pts = voxel_centres(shape, T).reshape(*shape, 3)
    lab[np.linalg.norm(pts - [-3, 0, 0], axis=-1) <= 1.5] = 1
    lab[np.linalg.norm(pts - [3, 0, 0], axis=-1) <= 1.0] = 2
    seg = Segmentation([lab], [Segment("a", 1, (0,), (1, 0, 0)), Segment("b", 2, (0,), (0, 1, 0))],
                       T)
    fields = build_sdf(seg, margin_mm=4.0, progress=False)
    p = np.random.default_rng(5).uniform(-6, 6, (300, 3))
    d, v, far, nearest = fields.query_batch(p, 0.5)
    for n in range(0, 300, 37):
        q = fields.query(p[n], 0.5)
        np.testing.assert_allclose(q.distance_mm, d[n])
        np.testing.assert_allclose(q.direction, v[n])
        assert q.nearest == fields.names[int(np.argmin(d[n]))] == fields.names[nearest[n]]


def test_half_voxel_convention_zero_on_faces():
    """One voxel's field: ±h_min/2 at its centre's neighbours, zero level on its faces."""
    shape = (41, 41, 41)
    T = grid(shape, spacing=(0.2, 0.2, 0.2))
    seg = analytic_seg(shape, T, lambda p: np.all(np.abs(p) <= 0.3, axis=1))  # 3 voxels
    fields = build_sdf(seg, margin_mm=2.0, progress=False)
    # Face of the 3-voxel cube is at 0.3 mm; the stored value at voxel centre 0.4 is 0.1.
    assert fields.query([0.4, 0.0, 0.0]).distance_mm[0] == pytest.approx(0.1, abs=1e-3)
    assert fields.query([0.2, 0.0, 0.0]).distance_mm[0] == pytest.approx(-0.1, abs=1e-3)
    assert fields.query([0.3, 0.0, 0.0]).distance_mm[0] == pytest.approx(0.0, abs=1e-3)


@settings(max_examples=40, deadline=None)
@given(mask=arrays(np.bool_, st.tuples(st.integers(1, 9), st.integers(1, 9),
                                        st.integers(1, 9))),
       spacing=st.tuples(*[st.floats(0.05, 2.0)] * 3))
def test_edt_matches_scipy(mask, spacing):
    if not mask.any():
        assert np.all(np.isinf(squared_edt(mask, spacing)))
        return
    ours = squared_edt(mask, spacing)
    ref = ndimage.distance_transform_edt(~mask, sampling=spacing) ** 2
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-9)  # float32 buffer
    if not mask.all():
        s = signed_distance(mask, spacing)
        ref_s = (ndimage.distance_transform_edt(~mask, sampling=spacing)
                 - ndimage.distance_transform_edt(mask, sampling=spacing))
        half = 0.5 * min(spacing)
        np.testing.assert_allclose(s, np.sign(ref_s) * (np.abs(ref_s) - half), atol=1e-5)


def test_storage_is_int16_micrometres(sphere_fields):
    fields, _, _ = sphere_fields
    assert fields.data.dtype == np.int16 and fields.bricks.dtype == np.int32
    assert all(step == pytest.approx(1e-3) for step in fields.steps_mm.values())


def test_deep_field_coarsens_step_instead_of_saturating():
    shape = (40, 40, 40)
    T = grid(shape, spacing=(2.0, 2.0, 2.0))
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p, axis=1) <= 30.0)
    fields = build_sdf(seg, margin_mm=10.0, progress=False)
    step = fields.steps_mm["shape"]
    assert step > 1e-3
    values, _ = fields.field("shape")
    assert values.min() < -25.0  # the deep interior is represented, not clipped at -32.767


def test_save_load_roundtrip_and_errors(sphere_fields, tmp_path):
    fields, _, _ = sphere_fields
    folder = fields.save(tmp_path / "f")
    back = SDFSet.load(folder)
    p = np.array([[4.5, 0.1, 0.2], [0.0, 5.0, 1.0]])
    np.testing.assert_array_equal(fields.query_batch(p)[0], back.query_batch(p)[0])
    with pytest.raises(SDFError, match="no sdf.json"):
        SDFSet.load(tmp_path / "missing")
    np.save(folder / "data.npy", np.zeros(10, np.int16))
    with pytest.raises(SDFError, match="truncated"):
        SDFSet.load(folder)
    meta = json.loads((folder / "sdf.json").read_text())
    meta["format_version"] = 999
    (folder / "sdf.json").write_text(json.dumps(meta))
    with pytest.raises(SDFError, match="format version"):
        SDFSet.load(folder)


def test_cache_hit_and_key_changes_with_input(tmp_path):
    shape = (40, 40, 40)
    T = grid(shape)
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p, axis=1) <= 2.0)
    a, cached_a = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    b, cached_b = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert (cached_a, cached_b) == (False, True)
    np.testing.assert_array_equal(a.data, b.data)
    seg.layers[0][20, 20, 5] = 1  # one voxel changed: a new key, a new build
    _, cached_c = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    _, cached_d = load_or_build(seg, margin_mm=2.5, progress=False, cache=tmp_path)
    assert (cached_c, cached_d) == (False, False)


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
def test_export_nrrd_is_in_image_frame(geometry, tmp_path):
    shape = (50, 40, 30)
    T = grid(shape, R=GEOMETRIES[geometry], centre_mm=(10.0, -20.0, 5.0))
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p - [10, -20, 5], axis=1) <= 2.0)
    fields = build_sdf(seg, margin_mm=2.0, progress=False)
    path = fields.export_nrrd("shape", tmp_path / "shape.nrrd")
    values, header = nrrd.read(str(path))
    assert header["space"] == "left-posterior-superior"
    T_file = np.eye(4)
    T_file[:3, :3] = np.asarray(header["space directions"]).T
    T_file[:3, 3] = header["space origin"]
    rng = np.random.default_rng(6)
    ijk = np.stack([rng.integers(0, n, 50) for n in values.shape], axis=1)
    p = ijk @ T_file[:3, :3].T + T_file[:3, 3]
    d, _, far, _ = fields.query_batch(p)
    assert not far.any()
    np.testing.assert_allclose(d[:, 0], values[tuple(ijk.T)], atol=1e-5)
    # And the exported values are the true distances to the sphere, to half a voxel.
    true = np.linalg.norm(p - [10, -20, 5], axis=1) - 2.0
    assert np.abs(values[tuple(ijk.T)] - true).max() <= BOUND_MM[geometry]


def test_plane_spacing_and_margin_checks(sphere_fields):
    fields, _, _ = sphere_fields
    T = grid((3, 3, 3))
    np.testing.assert_allclose(plane_spacing(T), SPACING)
    fields.check_covers(4.0, 1.0)
    with pytest.raises(SDFError, match="margin"):
        fields.check_covers(4.5, 1.0)
    with pytest.raises(SDFError, match="margin"):
        build_sdf(analytic_seg((5, 5, 5), grid((5, 5, 5)), lambda p: p[:, 0] > 0),
                  margin_mm=-1.0)


def test_phantom_fields_separate_the_structures():
    from console.anatomy.phantom import PHANTOM_STRUCTURES, make_phantom

    seg = make_phantom()
    fields = build_sdf(seg, progress=False)
    assert set(fields.names) == {"Bony Labyrinth", "Facial Nerve", "Sigmoid Sinus"}
    # On the facial nerve's centreline: inside the nerve by about its radius.
    nerve = PHANTOM_STRUCTURES.facial_nerve
    mid = nerve.points[len(nerve.points) // 2]
    q = fields.query(mid)
    assert q.nearest == "Facial Nerve"
    # Trilinear interpolation cuts the cusp of the field on the medial axis: allow one voxel.
    assert q.distance_mm[fields.index("Facial Nerve")] == pytest.approx(-nerve.radius, abs=0.2)
    assert q.distance_mm[fields.index("Facial Nerve")] < -0.3


REAL_SLICER_FILES = [
    "slicerio/Segmentation.seg.nrrd", "slicerio/SegmentationOverlapping.seg.nrrd",
    "slicer-core/OldSlicerSegmentation.seg.nrrd", "slicer-core/SlicerSegmentation.seg.nrrd",
    "slicerrt/EclipseProstate_Expanded_5_5_5_Rectum.seg.nrrd",
    "pradhanbabut-brain-NO-LICENSE/Segmentation.seg.nrrd",
]


@pytest.mark.parametrize("rel", REAL_SLICER_FILES)
def test_real_slicer_fields_agree_with_masks_in_image_mm(shared_data, rel):
    """Queried in image mm at voxel centres (RAS/permuted/early geometries), the sign of
    every field matches its segment's mask: the whole T_image_ijk chain is consistent."""
    from console.anatomy.nrrd_io import read_nrrd_segmentation

    seg = read_nrrd_segmentation(shared_data / "slicer/seg" / rel)
    fields = build_sdf(seg, margin_mm=3.0, progress=False)
    rng = np.random.default_rng(7)
    for a, name in enumerate(fields.names):
        mask = seg.mask(name)
        inside = np.argwhere(mask)
        outside = np.argwhere(~mask)
        ijk = np.concatenate([inside[rng.integers(0, len(inside), 300)],
                              outside[rng.integers(0, len(outside), 300)]])
        p = ijk @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
        d, _, far, _ = fields.query_batch(p)
        expect_inside = mask[tuple(ijk.T)]
        assert np.all(d[expect_inside, a] < 0), name
        near = ~far[:, a]
        assert np.all(d[~expect_inside & near, a] > 0), name


def _field_mask(seg, fields, name):
    """The mask of ``name`` on its field's crop."""
    a = fields.index(name)
    lv = fields.levels(name)
    start = fields.imeta[a, 4:7]
    return _crop_mask(seg, name, start, start + np.asarray(lv["crop_shape"]))


def _scipy_signed(mask, h):
    raw = (ndimage.distance_transform_edt(~mask, sampling=h)
           - ndimage.distance_transform_edt(mask, sampling=h))
    return np.sign(raw) * (np.abs(raw) - h.min() / 2)


def test_real_label_matches_scipy_exact_edt(rt143):
    """RT143 facial nerve and chorda: where the stored field is the fine level (inside, and up
    to ≈0.75 mm out) it equals scipy's exact EDT (same convention) to the int16 step; beyond,
    the coarse level overestimates by at most COARSE_OVER_MM and underestimates by at most
    COARSE_UNDER_MM. Built with one exact level (stride 1) it equals scipy everywhere.

    (Changed with the two-level storage: the whole crop was exact before.)"""
    fields = build_sdf(rt143, ["Facial Nerve", "Chorda Tympani"], margin_mm=4.0, progress=False,
                       stride=coarse_stride(rt143.spacing_mm))
    single = build_sdf(rt143, ["Facial Nerve"], margin_mm=4.0, progress=False, stride=1)
    assert fields.info["coarse_stride"] == 2 and single.info["coarse_stride"] == 1
    h = rt143.spacing_mm
    for name in fields.names:
        values, coarse, weight = reconstruct_levels(fields, name)
        ref = _scipy_signed(_field_mask(rt143, fields, name), h)
        fine = weight >= 1.0
        assert fine[ref < 0].all()  # every inside voxel is exact
        np.testing.assert_allclose(values[fine], ref[fine], atol=1e-3 / 2 + 1e-5)
        assert ref[~fine].min() > 0.6
        err = values[~fine] - ref[~fine]
        assert err.max() <= COARSE_OVER_MM and -err.min() <= COARSE_UNDER_MM
    values, _ = single.field("Facial Nerve")
    ref = _scipy_signed(_field_mask(rt143, single, "Facial Nerve"), h)
    np.testing.assert_allclose(values, ref, atol=1e-3 / 2 + 1e-5)  # int16 at 1 µm


def test_chorda_branches_from_facial_nerve(rt143):
    """Anatomy regression: the chorda tympani leaves the facial nerve, so somewhere on the
    chorda the facial-nerve field is within a voxel of zero; the IAC is millimetres away."""
    fields = build_sdf(rt143, ["Facial Nerve"], margin_mm=4.0, progress=False)
    ijk = np.argwhere(rt143.mask("Chorda Tympani"))
    p = ijk @ rt143.T_image_ijk[:3, :3].T + rt143.T_image_ijk[:3, 3]
    d, _, _, _ = fields.query_batch(p)
    assert d[:, 0].min() < 0.2


def test_oblique_real_label_map_fields(jhu):
    """jhu_011's oblique grid: signs at voxel centres queried in image mm match the mask."""
    fields = build_sdf(jhu, ["Facial Nerve", "Chorda Tympani"], margin_mm=3.0, progress=False)
    rng = np.random.default_rng(8)
    for a, name in enumerate(fields.names):
        mask = jhu.mask(name)
        inside = np.argwhere(mask)
        ijk = inside[rng.integers(0, len(inside), 400)]
        ijk = np.concatenate([ijk, ijk + rng.integers(-6, 7, ijk.shape)])  # + nearby voxels
        p = ijk @ jhu.T_image_ijk[:3, :3].T + jhu.T_image_ijk[:3, 3]
        d, _, far, _ = fields.query_batch(p)
        truth = mask[tuple(ijk.T)]
        assert not far[:, a].any() and 0 < (~truth).sum()
        np.testing.assert_array_equal(d[:, a] < 0, truth)


# ---------------------------------------------------------------------------- two levels
# Fine grids (0.1 mm: stride 4; 0.2 mm: stride 2) so that both levels and the blend between
# them are exercised; the error bounds add the coarse level's to the mask's.
FINE = np.array([0.1, 0.1, 0.1])
FINE_ANISO = np.array([0.09, 0.1, 0.08])


def _two_level(shape, spacing, inside_fn, R=None, margin=2.5, stride=None):
    T = grid(shape, spacing=spacing, R=R)
    seg = analytic_seg(shape, T, inside_fn)
    # (These volumes are small: the default would be one exact level; ask for two.)
    k = coarse_stride(spacing) if stride is None else stride
    return seg, build_sdf(seg, margin_mm=margin, progress=False, stride=k)


def _mask_bound(spacing):
    """The binary mask's limit, half a voxel diagonal (as on oblique grids above): on these
    fine grids a thin tube's trilinear cusp on its axis reaches past h_max − h_min/2."""
    return float(np.linalg.norm(spacing)) / 2 + 0.01


SHAPES_2L = {
    "sphere": (lambda p: np.linalg.norm(p, axis=1) <= 2.5,
               lambda p: np.linalg.norm(p, axis=1) - 2.5),
    "box": (lambda p: np.all(np.abs(p) <= [2.0, 1.5, 1.0], axis=1),
            lambda p: box_sdf(p, np.array([2.0, 1.5, 1.0]))),
    "tube": (lambda p: tube_sdf(p, 0.5)[0] <= 0, lambda p: tube_sdf(p, 0.5)[0]),
}


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
@pytest.mark.parametrize("shape_name", list(SHAPES_2L))
@pytest.mark.parametrize("spacing", [FINE, FINE_ANISO, np.array([0.2, 0.2, 0.18])],
                         ids=["iso", "aniso", "stride2"])
def test_two_level_known_answers(shape_name, geometry, spacing):
    """Analytic shapes in both levels and across the blend, against the analytic distance and
    against the one-level exact field of the same mask (stride 1): identical where the fine
    level is alone; beyond, off it by at most the coarse level's bounds."""
    inside_fn, true_fn = SHAPES_2L[shape_name]
    shape = tuple(int(v) for v in np.ceil(11.0 / spacing))
    seg, fields = _two_level(shape, spacing, inside_fn, R=GEOMETRIES[geometry])
    exact = build_sdf(seg, margin_mm=2.5, progress=False, stride=1)
    assert fields.info["coarse_stride"] == (2 if spacing[0] > 0.15 else 4)
    rng = np.random.default_rng(11)
    p = rng.uniform(-4.5, 4.5, (30000, 3))
    if shape_name == "tube":
        p[:, 0] = rng.uniform(-2.5, 2.5, len(p))  # away from the grid's ends along the tube
    d, v, far, _ = fields.query_batch(p)
    d1, v1, far1, _ = exact.query_batch(p)
    np.testing.assert_array_equal(far, far1)
    ok = ~far[:, 0]
    truth = true_fn(p[ok])
    d, d1, v, v1 = d[ok, 0], d1[ok, 0], v[ok, 0], v1[ok, 0]
    # Every region is sampled: inside, exact zone, blend zone, coarse zone.
    band, edge = DEFAULT_BAND_MM, DEFAULT_BAND_MM + BLEND_MM
    for lo, hi in [(-9, 0), (0, band - 0.2), (band, edge), (edge + 0.3, 9)]:
        assert ((truth > lo) & (truth < hi)).sum() > 200
    near = truth < band - 0.25  # the fine level alone there (inside and near the surface)
    np.testing.assert_allclose(d[near], d1[near], atol=1e-3)
    # Its direction too: the query reads the fine level alone at all seven samples there.
    cos = np.clip(np.einsum("ni,ni->n", v[near], v1[near]), -1.0, 1.0)
    assert np.degrees(np.arccos(cos)).max() <= 0.5
    diff = d - d1
    assert diff.max() <= COARSE_OVER_MM and -diff.min() <= COARSE_UNDER_MM
    # The binary mask's own limit (half a voxel diagonal; up to a voxel diagonal at box
    # corners on an oblique grid and where trilinear interpolation cuts the cusp of the field
    # on a medial axis inside), and the coarse level on top of it.
    h = float(np.linalg.norm(spacing))
    assert np.abs(d1 - truth).max() <= h + 0.01
    assert np.abs(d[truth > 0] - truth[truth > 0]).max() <= h + 0.01 + COARSE_UNDER_MM
    far_out = truth > edge + 0.2
    assert (d - truth)[far_out].max() <= h / 2 + 0.01 + COARSE_OVER_MM


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
@pytest.mark.parametrize("spacing", [FINE_ANISO, np.array([0.2, 0.2, 0.18])],
                         ids=["stride4", "stride2"])
def test_fine_level_is_the_exact_field(geometry, spacing):
    """Where the stored field is the fine level alone it equals the exact full-resolution
    kernel (:func:`signed_distance` of the crop) to the int16 step; inside voxels all are;
    beyond, the stored field at voxel centres stays within the coarse bounds of it."""
    shape = tuple(int(v) for v in np.ceil(10.0 / spacing))
    for inside_fn, _ in SHAPES_2L.values():
        seg, fields = _two_level(shape, spacing, inside_fn, R=GEOMETRIES[geometry])
        values, coarse, weight = reconstruct_levels(fields, "shape")
        ref = signed_distance(_field_mask(seg, fields, "shape"), seg.spacing_mm)
        fine = weight >= 1.0
        assert fine[ref < 0].all()
        assert ref[~fine].min() > DEFAULT_BAND_MM - 0.3
        np.testing.assert_allclose(values[fine], ref[fine], atol=1e-3 / 2 + 1e-5)
        err = values[~fine] - ref[~fine]
        assert err.max() <= COARSE_OVER_MM and -err.min() <= COARSE_UNDER_MM
        # The coarse level alone holds the exact samples at its nodes.
        k = fields.info["coarse_stride"]
        np.testing.assert_allclose(coarse[::k, ::k, ::k], ref[::k, ::k, ::k], atol=1e-3 / 2 + 1e-5)


def test_small_volumes_default_to_one_exact_level_large_ones_to_two():
    """The default stride: one level for a grid of ≤ ONE_LEVEL_MAX_VOXELS voxels (the
    phantom), else the spacing's stride."""
    from console.anatomy import sdf as sdf_mod
    from console.anatomy.phantom import make_phantom

    seg = make_phantom()
    small = build_sdf(seg, progress=False)
    assert small.info["coarse_stride"] == 1
    old = sdf_mod.ONE_LEVEL_MAX_VOXELS
    try:
        sdf_mod.ONE_LEVEL_MAX_VOXELS = 1000
        big = build_sdf(seg, progress=False)
    finally:
        sdf_mod.ONE_LEVEL_MAX_VOXELS = old
    assert big.info["coarse_stride"] == coarse_stride(seg.spacing_mm) == 2
    p = np.array(small.T_image_ijk[:3, 3]) + 5.0
    np.testing.assert_allclose(big.query(p).distance_mm, small.query(p).distance_mm,
                               atol=0.05)


def test_build_restores_numpy_huge_page_advice():
    """The build allocates without numpy's huge-page advice (see console.pages) and puts the
    process's setting back afterwards, whichever it was, also when the build fails and when
    builds overlap; without the (private) numpy switch it builds as usual."""
    from console import pages

    mod = pytest.importorskip("numpy._core.multiarray")
    original = mod._set_madvise_hugepage(True)
    mod._set_madvise_hugepage(original)
    shape = (30, 30, 30)
    seg = analytic_seg(shape, grid(shape), lambda p: np.linalg.norm(p, axis=1) <= 1.0)
    seen = []
    real_build_all = sdf_module._build_all

    def spy(*args):
        seen.append(mod._set_madvise_hugepage(False))  # the setting during the build
        return real_build_all(*args)

    try:
        for setting in (True, False):
            mod._set_madvise_hugepage(setting)
            sdf_module._build_all = spy
            build_sdf(seg, margin_mm=1.0, progress=False)
            assert mod._set_madvise_hugepage(setting) is setting
            sdf_module._build_all = lambda *a: 1 / 0
            with pytest.raises(ZeroDivisionError):
                build_sdf(seg, margin_mm=1.0, progress=False)
            assert mod._set_madvise_hugepage(setting) is setting
            sdf_module._build_all = real_build_all
            with pages.small_pages():  # overlapping builds: the last one out restores
                with pages.small_pages():
                    pass
                assert mod._set_madvise_hugepage(False) is False
            assert mod._set_madvise_hugepage(setting) is setting
    finally:
        sdf_module._build_all = real_build_all
        mod._set_madvise_hugepage(original)
    assert seen == [False, False]
    real_setter = pages._numpy_hugepage_setter
    try:
        for missing in (lambda: None, lambda: (lambda flag: 1 / 0)):
            pages._numpy_hugepage_setter = missing
            fields = build_sdf(seg, margin_mm=1.0, progress=False)
            assert fields.query(np.zeros(3)).distance_mm[0] < 0
    finally:
        pages._numpy_hugepage_setter = real_setter
    assert mod._set_madvise_hugepage(original) is original


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2 ** 31), spacing=st.tuples(*[st.floats(0.05, 0.3)] * 3))
def test_coarse_lattice_at_stride_one_is_the_full_kernel_bit_for_bit(seed, spacing):
    """The sparse coarse transform (uint16 pass-1 counts, squared through a table) at stride 1
    over a padded domain equals the full kernel's float32 squared EDT exactly."""
    from console.anatomy.sparse_edt import coarse_squared_edt

    rng = np.random.default_rng(seed)
    mask = rng.random((17, 13, 19)) < rng.uniform(0.002, 0.2)
    mask[8, 6, 9] = True
    off = rng.integers(0, 5, 3)
    shape = np.array(mask.shape) + off + rng.integers(0, 5, 3)
    domain = np.zeros(tuple(shape), bool)
    domain[off[0]:off[0] + 17, off[1]:off[1] + 13, off[2]:off[2] + 19] = mask
    got = coarse_squared_edt(mask, off, 1, shape, spacing)
    assert np.array_equal(got, squared_edt(domain, spacing))


def test_band_and_coarse_transforms_refuse_what_they_cannot_represent():
    """uint16 pass-1 counts: grids of 65535 voxels or more along an axis are refused, as are
    NaN band radii (they would leave bricks unwritten)."""
    from console.anatomy.sparse_edt import (
        U16_NONE,
        band_signed_distance_into,
        coarse_squared_edt,
    )

    mask = np.ones((1, 1, 1), bool)
    with pytest.raises(ValueError, match="too long"):
        coarse_squared_edt(mask, (0, 0, 0), 4, (U16_NONE // 4 + 1, 1, 1), (0.1, 0.1, 0.1))
    R3 = np.full((1, 1, 1), -1.0)
    idx = np.full((1, 1, 1), -1, np.int32)
    pool = np.zeros((1, 8, 8, 8), np.int16)
    with pytest.raises(ValueError, match="too long"):
        band_signed_distance_into(mask, (0, 0, 0), False, (U16_NONE, 1, 1), (0.1,) * 3,
                                  np.full((U16_NONE // 8 + 1, 1, 1), -1.0), 0.05, 1e-3, idx,
                                  pool)
    R3[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        band_signed_distance_into(mask, (0, 0, 0), False, (8, 8, 8), (0.1,) * 3, R3, 0.05,
                                  1e-3, idx, pool)


def test_build_is_the_same_on_one_thread():
    """The brick kernels hand columns to the threads round-robin: one thread or all gives the
    same stored field, bit for bit."""
    import numba

    shape = (60, 56, 64)
    seg = analytic_seg(shape, grid(shape, np.full(3, 0.1)),
                       lambda p: (np.linalg.norm(p, axis=1) <= 1.6) | (np.abs(p[:, 0]) < 0.25))
    all_threads = build_sdf(seg, margin_mm=1.5, progress=False, stride=4)
    assert all_threads.info["work"]["shape"]["fine_bricks"] > 0
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = build_sdf(seg, margin_mm=1.5, progress=False, stride=4)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(one.data, all_threads.data)
    assert np.array_equal(one.bricks, all_threads.bricks)


def test_stride_one_is_the_old_exact_field():
    """One level (stride 1, the default for voxels over 0.2 mm): the exact field everywhere."""
    shape = (70, 60, 50)
    T = grid(shape)
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p, axis=1) <= 3.0)
    fields = build_sdf(seg, margin_mm=2.0, progress=False)
    assert fields.info["coarse_stride"] == 1 and fields.levels("shape")["fine_bricks"] == 0
    values, _ = fields.field("shape")
    ref = signed_distance(_field_mask(seg, fields, "shape"), SPACING)
    np.testing.assert_allclose(values, ref, atol=1e-3 / 2 + 1e-5)


@pytest.fixture(scope="module", params=list(GEOMETRIES))
def fine_sphere(request):
    shape = (100, 100, 100)
    T = grid(shape, spacing=FINE, R=GEOMETRIES[request.param])
    seg = analytic_seg(shape, T, lambda p: np.linalg.norm(p, axis=1) <= 2.0)
    fields = build_sdf(seg, margin_mm=2.5, progress=False, stride=coarse_stride(FINE))
    _SEGS[id(fields)] = seg
    return fields


_SEGS: dict = {}


def fields_seg(fields):
    """The segmentation a ``fine_sphere`` was built from."""
    return _SEGS[id(fields)]


def test_the_seven_fine_samples_read_together_equal_seven_reads():
    """The fine-only case reads its seven samples' 32 voxels together (sdf._fine_seven): the
    values must be, to the bit, those of seven separate reads (sdf._fine_at), wherever the
    point is: inside a brick, on a brick's last voxel (its samples cross into the next
    brick along each axis), at the crop's faces (the fallback)."""
    from console.anatomy.sdf import DELTA, _fine_at, _fine_seven

    _, fields = _two_level((70, 64, 60), FINE_ANISO, SHAPES_2L["box"][0])
    geom, data, bricks, imeta, fmeta = fields.kernel_args
    a = 0
    n = imeta[a, sdf_module._I_N:sdf_module._I_N + 3]
    edge, invw = fmeta[a, sdf_module._F_BLEND], fmeta[a, sdf_module._F_INVW]
    rng = np.random.default_rng(11)
    # Points near the surface (the band), with every position within a brick represented.
    pts = rng.uniform(0.0, 1.0, (20000, 3)) * (n - 1)
    # Half of the coordinates put on a brick's first, seventh or last voxel (+ a fraction):
    # there a sample's cell crosses into the brick before or after.
    edge_voxel = np.floor(pts / 8) * 8 + rng.choice([0, 6, 7], pts.shape)
    pts = np.where(rng.uniform(size=pts.shape) < 0.5,
                   edge_voxel + rng.uniform(0, 1, pts.shape), pts)
    pts = np.clip(pts, 0.0, n - 1.0)
    fast = checked = 0
    for x, y, z in pts:
        c = sdf_module._coarse_at(data, imeta, fmeta, a, x, y, z)[0]
        if (edge - c) * invw < 1.0 + 1.0:  # only where every sample is deep in the fine zone
            continue
        got = _fine_seven(data, bricks, imeta, fmeta, a, x, y, z)
        want = (_fine_at(data, bricks, imeta, fmeta, a, x, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, x + DELTA, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, x - DELTA, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, y + DELTA, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, y - DELTA, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, y, z + DELTA),
                _fine_at(data, bricks, imeta, fmeta, a, x, y, z - DELTA))
        assert got == want, (x, y, z, got, want)
        checked += 1
        i, j, l = int(x), int(y), int(z)
        fast += (1 <= x <= n[0] - 3 and 1 <= y <= n[1] - 3 and 1 <= z <= n[2] - 3
                 and max(i & 7, j & 7, l & 7) < 7
                 and bool({0, 6} & {i & 7, j & 7, l & 7}))
    assert checked > 2000 and fast > 100  # the shared-read path, across bricks, was taken


def test_two_level_direction_and_distance_are_continuous(fine_sphere):
    """Across the fine → coarse blend (and everywhere else in the crop): a step of 0.02 mm
    turns the direction by ≤ 3° (p99) and changes the distance by ≤ the step (1-Lipschitz)
    up to the interpolants' slope; the direction stays near the true normal."""
    fields = fine_sphere
    rng = np.random.default_rng(12)
    u = rng.normal(size=(20000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    # Radii concentrated on the exact zone, the blend zone and just beyond.
    r = 2.0 + rng.uniform(0.3, DEFAULT_BAND_MM + BLEND_MM + 0.5, len(u))
    p = u * r[:, None]
    step = rng.normal(size=p.shape)
    step /= np.linalg.norm(step, axis=1)[:, None]
    d1, v1, far1, _ = fields.query_batch(p)
    d2, v2, far2, _ = fields.query_batch(p + 0.02 * step)
    assert not far1.any() and not far2.any()
    assert np.percentile(angles_deg(v1[:, 0], v2[:, 0]), 99) <= 3.0
    # (trilinear cells and the blend weight let the slope exceed 1 a little; a jump would not
    # be a little)
    assert np.abs(d2[:, 0] - d1[:, 0]).max() <= 0.02 * 1.25
    # Against the true normal: no worse than the exact (stride-1) field's direction, which
    # inherits the mask's faceting (docs/distance-fields.md).
    exact = build_sdf(fields_seg(fields), margin_mm=2.5, progress=False, stride=1)
    _, v_exact, _, _ = exact.query_batch(p)
    ang, ang_exact = angles_deg(v1[:, 0], u), angles_deg(v_exact[:, 0], u)
    assert np.median(ang) <= np.median(ang_exact) + 0.25
    assert np.percentile(ang, 99) <= max(np.percentile(ang_exact, 99) + 1.0, 10.0)
    # Points exactly on the blend edges and on coarse-cell faces are no special case.
    edge = 2.0 + DEFAULT_BAND_MM + BLEND_MM
    for radius in (2.0 + DEFAULT_BAND_MM, edge):
        q = u[:2000] * radius
        a, _, _, _ = fields.query_batch(q)
        b, _, _, _ = fields.query_batch(q * (1 + 1e-7))
        assert np.abs(a - b).max() < 1e-4


def test_fine_sphere_save_load_validate(fine_sphere, tmp_path):
    fields = fine_sphere
    assert fields.validate() is None
    folder = fields.save(tmp_path / "f")
    back = SDFSet.load(folder)
    p = np.random.default_rng(13).uniform(-4, 4, (500, 3))
    for a, b in zip(fields.query_batch(p), back.query_batch(p), strict=True):
        np.testing.assert_array_equal(a, b)
    # A brick the blend needs, removed from the table: refused on load, not read.
    # (The int32 array holds the brick table, then the feature level: edit the table only.)
    lv = fields.levels("shape")
    t0 = int(fields.imeta[0, sdf_module._I_TOFF])
    table = slice(t0, t0 + int(np.prod(fields.imeta[0, sdf_module._I_NB:sdf_module._I_NB + 3])))
    assert lv["fine_bricks"] > 0
    bricks = np.load(folder / "bricks.npy")
    used = t0 + np.flatnonzero(bricks[table] >= 0)
    bricks[used[len(used) // 2]] = -1
    _save_consistently(folder, bricks)  # (past the checksums: the layout checks themselves)
    with pytest.raises(SDFError, match="missing"):
        SDFSet.load(folder)
    bricks[used] = 10 ** 6
    _save_consistently(folder, bricks)
    with pytest.raises(SDFError, match="outside its pool"):
        SDFSet.load(folder)


def _save_consistently(folder, bricks):
    """Write a changed bricks.npy with a manifest that agrees (a consistent tamper)."""
    np.save(folder / "bricks.npy", bricks)
    meta = json.loads((folder / "sdf.json").read_text())
    meta["manifest"] = sdf_module.manifest(folder)
    (folder / "sdf.json").write_text(json.dumps(meta))


def test_band_must_exceed_the_coarse_cell():
    seg = analytic_seg((60, 60, 60), grid((60, 60, 60), spacing=FINE),
                       lambda p: np.linalg.norm(p, axis=1) <= 1.0)
    with pytest.raises(SDFError, match="diagonal"):
        build_sdf(seg, margin_mm=2.0, progress=False, band_mm=0.5, stride=4)
    with pytest.raises(SDFError, match="stride"):
        build_sdf(seg, margin_mm=2.0, progress=False, stride=3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31), stride=st.sampled_from([2, 4]),
       spacing=st.tuples(*[st.floats(0.05, 0.1)] * 3), slab=st.sampled_from([1, 9, 0]))
def test_fine_level_exact_on_random_masks(seed, stride, spacing, slab):
    """Random blobs on random anisotropic grids: the fine level equals the exact kernel, every
    inside voxel is fine, the layout validates, the far bound holds; whether passes 2–3 run
    in one slab of brick rows (0: the default limit) or in many small ones."""
    from console.anatomy import sparse_edt

    default_slab = sparse_edt.SLAB_BRICKS
    if slab:
        sparse_edt.SLAB_BRICKS = slab
    try:
        _random_mask_checks(seed, stride, spacing, slab)
    finally:
        sparse_edt.SLAB_BRICKS = default_slab


def _random_mask_checks(seed, stride, spacing, slab):
    rng = np.random.default_rng(seed)
    shape = (40, 36, 44)
    lab = np.zeros(shape, np.uint8)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    for _ in range(rng.integers(1, 4)):
        c = rng.uniform(8, np.array(shape) - 8)
        r = rng.uniform(1.5, 7.0)
        lab[np.linalg.norm((ijk - c) * rng.uniform(0.6, 1.4, 3), axis=-1) <= r] = 1
    lab[tuple(rng.integers(0, shape))] = 1  # and a lone voxel
    T = np.diag([*spacing, 1.0])
    seg = Segmentation([lab], [Segment("blob", 1, (0,), (1.0, 0.0, 0.0))], T)
    fields = build_sdf(seg, margin_mm=1.5, progress=False, stride=stride)
    assert fields.validate() is None
    work = fields.info["work"]["blob"]
    if slab == 1:  # one brick row per slab: several slabs ran
        assert work["out_slabs"] > 1
    values, _, weight = reconstruct_levels(fields, "blob")
    ref = signed_distance(_field_mask(seg, fields, "blob"), seg.spacing_mm)
    fine = weight >= 1.0
    assert fine[ref < 0].all()
    np.testing.assert_allclose(values[fine], ref[fine], atol=1e-3 / 2 + 1e-5)


@settings(max_examples=60, deadline=None)
@given(rows=st.lists(st.integers(0, 12), min_size=1, max_size=12), limit=st.integers(1, 20))
def test_slabs_cover_every_needed_brick_once(rows, limit):
    """The slabs of passes 2–3: consecutive row ranges, every needed brick in exactly one,
    ≤ limit bricks per slab unless it is one row's (and empty rows), pool bases in C order."""
    from console.anatomy.sparse_edt import _slabs, pool_index

    R = np.full((len(rows), 3, 4), -1.0)
    for r, c in enumerate(rows):
        R[r].reshape(-1)[:c] = 1.0
    idx, total = pool_index(R >= 0.0)
    slabs = _slabs(R, limit)
    assert sum(c for *_, c in slabs) == total
    for (lo, hi, base, count), nxt in zip(slabs, [*slabs[1:], None][:len(slabs)],
                                          strict=True):
        assert lo < hi and (nxt is None or nxt[0] == hi)
        assert count == sum(rows[lo:hi])
        assert count <= limit or sum(c > 0 for c in rows[lo:hi]) == 1
        got = idx[lo:hi][idx[lo:hi] >= 0]
        assert got.size == count and (count == 0 or (got.min() == base
                                                     and got.max() == base + count - 1))
    if slabs:
        assert sum(rows[:slabs[0][0]]) == 0 and sum(rows[slabs[-1][1]:]) == 0
