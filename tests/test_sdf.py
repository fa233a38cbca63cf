"""Signed distance fields: known answers on analytic shapes, storage, cache, export, query.

Error bounds asserted (binary masks limit accuracy to about half a voxel, DESIGN §5):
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

from console.anatomy.edt import signed_distance, squared_edt
from console.anatomy.sdf import (
    SDFError,
    SDFSet,
    _crop_mask,
    build_sdf,
    load_or_build,
    plane_spacing,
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
    assert fields.data.dtype == np.int16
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


def test_real_label_matches_scipy_exact_edt(rt143):
    """RT143 facial nerve: our stored field equals scipy's exact EDT (same convention)."""
    fields = build_sdf(rt143, ["Facial Nerve", "Chorda Tympani"], margin_mm=4.0, progress=False)
    for name in fields.names:
        values, _ = fields.field(name)
        a = fields.index(name)
        start, shape = fields.imeta[a, 1:4], fields.imeta[a, 4:7]
        mask = _crop_mask(rt143, name, start, start + shape)
        h = rt143.spacing_mm
        raw = (ndimage.distance_transform_edt(~mask, sampling=h)
               - ndimage.distance_transform_edt(mask, sampling=h))
        ref = np.sign(raw) * (np.abs(raw) - h.min() / 2)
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
