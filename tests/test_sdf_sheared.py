"""Distance fields of a sheared (gantry-tilted) segmentation grid (docs/distance-fields.md,
"Sheared grids"): built on an orthogonal grid in image space, and compared with the
analytic truth; an orthogonal grid's fields unchanged.

Error bounds asserted (analytic shapes voxelised at voxel centres on a grid whose axes miss
90° by 5°, 15° or 25°, anisotropic 0.2/0.25/0.3 mm spacing; every point in the crop with
|true SDF| ≤ 10 mm), for one level (these grids' fields: the lattice transform, exact in
physical space):

* distance: the binary mask's own limit, as tests/test_sdf.py asserts it for oblique grids:
  |SDF − true| ≤ r_src + 0.01 mm for the smooth shapes (sphere, cylinder), r_src half the
  longest diagonal of the source voxel (the sheared cell); for the box, whose edges and
  corners put the mask's surface up to a whole cell diagonal off, ≤ 2·r_src − s/2 + 0.01 (s
  the smallest plane spacing, the half-voxel correction taken off) and p99 ≤ r_src + 0.02.
  Measured max 0.225 mm on the smooth shapes (r_src 0.227–0.263), 0.254 on the box, p99 ≤
  0.236 (the labels resampled onto the new grid, as before: max 0.31, p99 0.26 mm).
* direction (outside the shapes, 1–10 mm out: these shapes are convex, so no medial-axis
  ridge is there to exclude; inside the sphere beyond 1 mm from its centre): median ≤ 5° and
  p95 ≤ 15°, the bounds tests/test_sdf.py asserts on orthogonal grids (measured median ≤ 3.6°,
  p95 ≤ 10.3°).

Two levels (a sheared scan fine enough for them) are built from the labels resampled onto the
new grid: within r_src + g/2 (g the new spacing), the bound of the last test.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.anatomy import phantom as phantom_module
from console.anatomy.sdf import (
    MAX_SHEAR_DEG,
    RESAMPLE_VERSION,
    SDFError,
    SDFSet,
    _resampled_mask,
    build_params_hash,
    build_sdf,
    field_mask,
    load_or_build,
    orthogonal_grid,
    plane_spacing,
    query_voxels,
    shear_deg,
)
from console.anatomy.segmentation import Segment, Segmentation
from console.frames import axis_angle_to_matrix

SPACING = np.array([0.2, 0.25, 0.3])
ROTATION = axis_angle_to_matrix(np.array([1.0, 2.0, 0.5]), np.radians(25.0))


def sheared_T(shape, theta_deg, spacing=SPACING, general=False):
    """T_image_ijk (4×4) of a grid of ``shape`` centred at the image origin whose k axis leans
    ``theta_deg`` towards its j axis (a gantry tilt); ``general``: its j axis leans θ/2
    towards i too, and the whole grid is rotated (every pair of axes off 90°)."""
    t = np.radians(theta_deg)
    D = np.eye(3)
    D[:, 2] = [0.0, np.sin(t), np.cos(t)]
    R = np.eye(3)
    if general:
        D[:, 1] = [np.sin(t / 2), np.cos(t / 2), 0.0]
        R = ROTATION
    A = R @ D @ np.diag(spacing)
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = -A @ ((np.asarray(shape) - 1) / 2.0)
    return T


def voxelised(shape, T, inside_fn, name="shape") -> Segmentation:
    """Label 1 where the voxel centre is inside (the segmentation a scanner-based one
    approximates)."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    lab = inside_fn(p).reshape(shape).astype(np.uint8)
    return Segmentation([lab], [Segment(name, 1, (0,), (1.0, 0.0, 0.0))], T, source="test")


def sphere(p, radius=4.0):
    r = np.linalg.norm(p, axis=1)
    return r - radius, p / np.maximum(r, 1e-12)[:, None]


def cylinder(p, radius=1.5):
    """Infinite cylinder along image x."""
    r = np.linalg.norm(p[:, 1:], axis=1)
    n = np.zeros_like(p)
    n[:, 1:] = p[:, 1:] / np.maximum(r, 1e-12)[:, None]
    return r - radius, n


BOX_HALF = np.array([3.0, 2.0, 2.5])


def box(p, half=BOX_HALF):
    """Signed distance of a box; the direction (outside only) away from its nearest point."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    g = np.maximum(q, 0.0) * np.sign(p)
    return outside + np.minimum(q.max(axis=1), 0.0), g / np.maximum(outside, 1e-12)[:, None]


# name: (truth, half-extent of the grid around the shape (mm))
SHAPES = {"sphere": (sphere, 9.5), "cylinder": (cylinder, 7.0), "box": (box, 9.0)}


def angles_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def half_diagonal(T) -> float:
    """Half the longest diagonal of the voxel cell of T_image_ijk (mm)."""
    A = np.asarray(T)[:3, :3]
    return max(float(np.linalg.norm(A @ s)) for s in
               ([1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1])) / 2


def sheared_fields(shape_name, theta, general, margin=5.0):
    fn, ext = SHAPES[shape_name]
    shape = tuple(int(v) for v in
                  np.ceil(2 * ext / SPACING * (1 + np.tan(np.radians(theta)))))
    T = sheared_T(shape, theta, general=general)
    seg = voxelised(shape, T, lambda p: fn(p)[0] <= 0)
    return seg, build_sdf(seg, margin_mm=margin, progress=False)


@pytest.mark.parametrize("general", [False, True], ids=["gantry", "general"])
@pytest.mark.parametrize("theta", [5.0, 15.0, 25.0])
@pytest.mark.parametrize("shape_name", list(SHAPES))
def test_sheared_fields_match_the_analytic_shape(shape_name, theta, general):
    seg, fields = sheared_fields(shape_name, theta, general)
    fn, ext = SHAPES[shape_name]
    assert shear_deg(seg.T_image_ijk) > 4.0
    # Built on an orthogonal grid, no coarser than the finest source axis, stored exactly.
    assert shear_deg(fields.T_image_ijk) < 1e-9
    g = fields.info["resampled"]["spacing_mm"]
    assert g <= SPACING.min() + 1e-12
    np.testing.assert_allclose(np.linalg.norm(fields.T_image_ijk[:3, :3], axis=0), g)
    rng = np.random.default_rng(int(theta) + 100 * general)
    p = rng.uniform(-ext + 1.0, ext - 1.0, (40000, 3))
    if shape_name == "cylinder":
        p[:, 0] = rng.uniform(-3.0, 3.0, len(p))  # away from the grid's ends along it
    d, v, far, _ = fields.query_batch(p)
    truth, normal = fn(p)
    ok = ~far[:, 0] & (np.abs(truth) <= 10.0)
    assert ok.sum() > 30000
    err = d[ok, 0] - truth[ok]
    assert fields.info["resampled"]["method"] == "lattice"
    r_src = half_diagonal(seg.T_image_ijk)
    if shape_name == "box":
        s = plane_spacing(seg.T_image_ijk).min()
        assert np.abs(err).max() <= 2 * r_src - s / 2 + 0.01
        assert np.percentile(np.abs(err), 99) <= r_src + 0.02
    else:
        assert np.abs(err).max() <= r_src + 0.01
    ang = angles_deg(v[:, 0], normal)
    out = ok & (truth > 1.0)
    assert out.sum() > 5000
    assert np.median(ang[out]) <= 5.0
    assert np.percentile(ang[out], 95) <= 15.0
    if shape_name == "sphere":  # inside, away from the centre (its one medial point)
        inside = ok & (truth < -1.0) & (np.linalg.norm(p, axis=1) > 1.0)
        assert np.median(ang[inside]) <= 8.0


def test_the_orthogonal_grid_covers_the_sheared_one_and_maps_back_exactly():
    shape = (30, 40, 20)
    T = sheared_T(shape, 25.0, general=True)
    grid = orthogonal_grid(T, shape)
    # T_src_ijk maps the new grid's indices to the source's: the two image positions agree.
    ijk = np.array([[0, 0, 0, 1], [5, 7, 3, 1], [grid.shape[0] - 1, 2, 9, 1]], float)
    np.testing.assert_allclose(T @ grid.T_src_ijk @ ijk.T, grid.T_image_ijk @ ijk.T,
                               atol=1e-12)
    # Every source voxel centre lies inside the new grid's index box.
    src = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    src = np.c_[src.reshape(-1, 3), np.ones(src.size // 3)]
    u = (np.linalg.inv(grid.T_src_ijk) @ src.T)[:3]
    assert u.min() >= -0.5 and np.all(u.max(axis=1) <= np.asarray(grid.shape) - 0.5)
    # Its first axis is the source's i axis (a gantry tilt keeps the slices' in-plane axes).
    np.testing.assert_allclose(grid.T_image_ijk[:3, 0] / grid.spacing_mm,
                               T[:3, 0] / np.linalg.norm(T[:3, 0]), atol=1e-12)


def test_resampling_takes_the_label_of_the_cell_holding_each_centre():
    """Each resampled voxel has the label of the segmentation voxel nearest its centre in that
    grid's index space (the cell holding it), computed here directly; False off the grid."""
    shape = (12, 14, 10)
    T = sheared_T(shape, 25.0, general=True)
    lab = np.random.default_rng(5).integers(0, 3, shape).astype(np.uint8)
    seg = Segmentation([lab], [Segment("x", 1, (0,), (1, 0, 0)),
                               Segment("y", 2, (0,), (0, 1, 0))], T, source="test")
    grid = orthogonal_grid(T, shape)
    start, stop = np.array([-2, -1, -3]), np.asarray(grid.shape) + [1, 2, 1]
    got = _resampled_mask(seg, "x", grid, start, stop)
    ijk = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(start, stop, strict=True)],
                               indexing="ij"), -1).reshape(-1, 3)
    n = np.floor(ijk @ grid.T_src_ijk[:3, :3].T + grid.T_src_ijk[:3, 3] + 0.5).astype(int)
    on = np.all((n >= 0) & (n < shape), axis=1)
    want = np.zeros(len(ijk), bool)
    want[on] = lab[tuple(n[on].T)] == 1
    np.testing.assert_array_equal(got.reshape(-1), want)
    assert want.sum() > 500 and not on.all()  # many on "x", some off the grid


@pytest.mark.parametrize("stride", [1, 2], ids=["lattice", "labels"])
def test_a_thin_sheared_sheet_keeps_no_holes(stride):
    """One-voxel-thick sheets of a sheared grid (a k layer, 0.3·cos 25° mm thick; a j layer,
    0.25·cos 25° mm thick) stay whole: every scan voxel centre on them is inside or on the
    field's surface (the lattice transform: inside, SDF ≤ 0). Built from resampled labels (two
    levels), seen along the new axis most nearly normal to each, the resampled masks have no
    holes, which holds only if the new centres do not fall between the layer's cells (the
    spacing, docs/distance-fields.md "Sheared grids"), and the centres are in or on a
    resampled inside voxel (SDF ≤ g/2)."""
    from scipy import ndimage

    shape = (60, 60, 40)
    T = sheared_T(shape, 25.0)
    lab = np.zeros(shape, np.uint8)
    lab[5:55, 5:55, 20] = 1
    lab[5:55, 30, 5:35] = 2
    seg = Segmentation([lab], [Segment("k sheet", 1, (0,), (1, 0, 0)),
                               Segment("j sheet", 2, (0,), (0, 1, 0))], T, source="test")
    fields = build_sdf(seg, margin_mm=2.0, progress=False, stride=stride)
    g = fields.info["resampled"]["spacing_mm"]
    grid = [np.mgrid[15:45, 15:45, 20:21], np.mgrid[15:45, 30:31, 10:30]]
    for a, (name, normal_axis) in enumerate([("k sheet", 2), ("j sheet", 1)]):
        if stride > 1:
            lv = fields.levels(name)
            start = np.asarray(lv["crop_start"])
            mask = field_mask(fields, seg, name, start, start + np.asarray(lv["crop_shape"]))
            seen = mask.any(axis=normal_axis)
            assert seen.sum() > 1000
            np.testing.assert_array_equal(ndimage.binary_fill_holes(seen), seen, err_msg=name)
        ijk = grid[a].reshape(3, -1).T
        ijk = ijk[lab[tuple(ijk.T)] == a + 1]  # off the other sheet
        d, _, far, _ = fields.query_batch(ijk @ T[:3, :3].T + T[:3, 3])
        assert not far[:, a].any()
        assert d[:, a].max() <= (0.0 if stride == 1 else g / 2) + 1e-6, name


def digest(fields: SDFSet) -> str:
    h = hashlib.sha256()
    for a in (fields.data, fields.bricks, fields.imeta):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def two_balls(R=None, tilt=0.0) -> Segmentation:
    shape = (48, 40, 36)
    A = (np.eye(3) if R is None else R) @ np.diag(SPACING)
    A[:, 2] += tilt * A[:, 1]
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = -A @ ((np.asarray(shape) - 1) / 2)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk.reshape(-1, 3) @ A.T + T[:3, 3]
    lab = np.zeros(len(p), np.uint8)
    lab[np.linalg.norm(p - [-1.5, 0.0, 0.0], axis=1) <= 1.8] = 1
    lab[np.linalg.norm(p - [2.2, 0.5, -0.3], axis=1) <= 1.1] = 2
    return Segmentation([lab.reshape(shape)], [Segment("a", 1, (0,), (1, 0, 0)),
                                               Segment("b", 2, (0,), (0, 1, 0))], T)


# The digests of these builds' stored arrays (int16 field values, int32 tables, int64 field
# table) made by the build before sheared grids were resampled (commit 1bdbd39), the same here:
# the orthogonal path must not change. (The arithmetic is IEEE without fast-math: the same on
# any x86-64; should a platform round one value differently, compare with that commit there.)
ORTHOGONAL_DIGESTS = {
    ("axis", 1): "28b542bec4b1e525", ("axis", 2): "05f7f7d1d32ca4b2",
    ("oblique", 1): "a282111c903e7a5b", ("oblique", 2): "d825523a99ef6d11",
    ("tiny shear", 1): "a1c1cf83ee99db9a",
}


@pytest.mark.parametrize("case", list(ORTHOGONAL_DIGESTS), ids=lambda c: f"{c[0]}-k{c[1]}")
def test_orthogonal_grids_give_the_fields_they_gave_before(case):
    geometry, k = case
    seg = {"axis": lambda: two_balls(), "oblique": lambda: two_balls(ROTATION),
           "tiny shear": lambda: two_balls(tilt=1e-4)}[geometry]()
    assert shear_deg(seg.T_image_ijk) <= MAX_SHEAR_DEG  # 1e-4: 0.005°, rounding
    fields = build_sdf(seg, margin_mm=2.0, progress=False, stride=k)
    assert "resampled" not in fields.info
    np.testing.assert_array_equal(fields.T_image_ijk, seg.T_image_ijk)
    assert digest(fields) == ORTHOGONAL_DIGESTS[case]


def test_sheared_fields_are_cached_under_their_own_key_and_load_verified(tmp_path):
    seg = two_balls(tilt=np.tan(np.radians(15.0)))
    fields, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert not cached
    info = fields.info["resampled"]
    assert info["version"] == RESAMPLE_VERSION
    tilt = np.degrees(np.arctan(np.tan(np.radians(15.0)) * SPACING[1] / SPACING[2]))
    assert info["source_shear_deg"] == pytest.approx(tilt, abs=1e-3)
    # The key differs from the one the same segmentation had before it was resampled (when its
    # fields were built on the sheared grid, 2.5–4.8 mm too large): no stale entry is reused.
    plain = build_params_hash(seg.content_hash(), ["a", "b"], 2.0)
    assert fields.info["cache_key"] != plain
    assert not (tmp_path / plain).exists() and (tmp_path / fields.info["cache_key"]).is_dir()
    again, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert cached  # its stored grid is orthogonal: the loader's checks pass
    np.testing.assert_array_equal(np.asarray(again.data), fields.data)
    np.testing.assert_array_equal(again.T_image_ijk, fields.T_image_ijk)
    p = np.array([[0.5, -3.0, 1.0], [-1.5, 0.0, 0.0], [4.0, 2.0, -1.0]])
    np.testing.assert_array_equal(again.query_batch(p)[0], fields.query_batch(p)[0])


def test_a_resampled_build_too_large_for_memory_is_refused(monkeypatch):
    seg = two_balls(tilt=0.2)
    monkeypatch.setattr(phantom_module, "available_memory_bytes", lambda: 10_000)
    with pytest.raises(SDFError, match=r"built on an orthogonal 0\.\d+ mm grid.*GB "
                                       r"available"):
        build_sdf(seg, margin_mm=2.0, progress=False)
    build_sdf(two_balls(), margin_mm=2.0, progress=False)  # an orthogonal grid: not resampled


def test_two_levels_on_a_sheared_grid_are_the_exact_field_of_the_resampled_mask():
    """A sheared scan fine enough for two levels (stride 2, as a real CT gets): the stored
    field is the exact signed EDT of the resampled mask (the bounds of
    tests/test_sdf_exact_zone.py), and within the bound above of the analytic truth."""
    from console.anatomy.accuracy import compare_with_exact

    spacing = np.array([0.18, 0.2, 0.16])
    shape = (90, 100, 100)
    T = sheared_T(shape, 20.0, spacing=spacing, general=True)
    seg = voxelised(shape, T, lambda p: sphere(p, 2.5)[0] <= 0)
    fields = build_sdf(seg, margin_mm=4.0, progress=False, stride=2)
    levels = fields.levels("shape")
    assert levels["coarse_stride"] == 2 and levels["fine_bricks"] > 0
    c = compare_with_exact(fields, seg, "shape", zone_mm=4.0)
    assert c.points > 300_000
    assert -0.02 <= c.error_min_mm and c.error_max_mm <= 0.02
    assert c.angle_p99_deg <= 1.0 and c.angle_max_deg <= 5.0
    p = np.random.default_rng(9).uniform(-6.0, 6.0, (30000, 3))
    d, _, far, _ = fields.query_batch(p)
    truth = sphere(p, 2.5)[0]
    ok = ~far[:, 0] & (truth <= 4.0)
    g = fields.info["resampled"]["spacing_mm"]
    assert np.abs(d[ok, 0] - truth[ok]).max() <= half_diagonal(T) + g / 2 + 0.01


def test_the_lattice_transform_is_the_exact_distance_to_the_sheared_voxel_centres():
    """At every node of the new grid, the one-level field is D_in − s/2 (nearer an outside
    centre) or s/2 − D_out (nearer an inside one), D the distance in image space to the nearest
    inside / outside voxel centre of the sheared scan, here by brute force over all of them."""
    shape = (22, 20, 16)
    T = sheared_T(shape, 25.0, general=True)
    p = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = p.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    inside = (np.linalg.norm(p - [0.3, -0.2, 0.1], axis=1) <= 0.9) | (
        np.abs(p - [-0.8, 0.6, 0.0]).max(axis=1) <= 0.5)
    seg = Segmentation([inside.reshape(shape).astype(np.uint8)],
                       [Segment("x", 1, (0,), (1, 0, 0))], T, source="test")
    fields = build_sdf(seg, margin_mm=0.6, progress=False)
    assert fields.info["resampled"]["method"] == "lattice"
    lv = fields.levels("x")
    start = np.asarray(lv["crop_start"])
    ijk = np.stack(np.meshgrid(*[np.arange(a, a + n) for a, n in
                                 zip(start, lv["crop_shape"], strict=True)], indexing="ij"), -1)
    q = ijk.reshape(-1, 3) @ fields.T_image_ijk[:3, :3].T + fields.T_image_ijk[:3, 3]
    d_in = np.sqrt(((q[:, None] - p[inside][None]) ** 2).sum(-1)).min(1)
    d_out = np.sqrt(((q[:, None] - p[~inside][None]) ** 2).sum(-1)).min(1)
    s = plane_spacing(T).min()
    want = np.where(d_in < d_out, s / 2 - d_out, d_in - s / 2)
    got, _ = query_voxels(fields, "x", ijk.reshape(-1, 3) - start)
    np.testing.assert_allclose(got, want, atol=1e-3)  # the int16 step is 1 µm
    assert (want < 0).sum() > 100 and (want > 0).sum() > 1000
    with pytest.raises(SDFError, match="lattice transform"):
        field_mask(fields, seg, "x", start, start + 2)


def test_a_sheared_scan_large_enough_for_two_levels_gets_the_exact_lattice_level(monkeypatch):
    """A grid that would get two levels untilted (here: its voxel count above a lowered
    ONE_LEVEL_MAX_VOXELS, 0.2 mm) gets one level, the lattice transform, when sheared:
    two levels would come from resampled labels, half a new voxel less exact."""
    import console.anatomy.sdf as sdf_module

    monkeypatch.setattr(sdf_module, "ONE_LEVEL_MAX_VOXELS", 1000)
    spacing = np.array([0.18, 0.2, 0.16])
    shape = (60, 60, 60)
    for theta, stride, method in [(0.0, 2, None), (20.0, 1, "lattice")]:
        T = sheared_T(shape, theta, spacing=spacing)
        seg = voxelised(shape, T, lambda p: sphere(p, 2.0)[0] <= 0)
        fields = build_sdf(seg, margin_mm=2.0, progress=False)
        assert fields.levels("shape")["coarse_stride"] == stride
        assert fields.info.get("resampled", {}).get("method") == method


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), density=st.floats(0.0, 0.3),
       shear=st.tuples(*[st.floats(-0.15, 0.15)] * 3), g=st.floats(0.08, 0.4))
def test_lattice_transform_is_the_brute_force_nearest_centre(seed, density, shear, g):
    """lattice_squared_edt against the brute-force squared distance from every output node to
    every feature node of a random sheared lattice block (and +inf when it has none)."""
    from console.anatomy.edt import lattice_squared_edt

    rng = np.random.default_rng(seed)
    B = tuple(int(v) for v in rng.integers(1, 8, 3))
    feature = rng.random(B) < density
    R = np.diag(rng.uniform(0.1, 0.4, 3))
    R[0, 1], R[0, 2], R[1, 2] = shear
    origin = rng.integers(-5, 5, 3)
    c = rng.uniform(-1.0, 1.0, 3)
    start = rng.integers(-6, 6, 3)
    stop = start + rng.integers(1, 9, 3)
    got = lattice_squared_edt(feature, origin, R, c, g, start, stop)
    nodes = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(start, stop, strict=True)],
                                 indexing="ij"), -1).reshape(-1, 3) * g
    if not feature.any():
        assert np.all(np.isinf(got))
        return
    centres = (np.argwhere(feature) + origin) @ R.T + c
    want = ((nodes[:, None] - centres[None]) ** 2).sum(-1).min(1).reshape(got.shape)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
