"""Virtual drilling (DrillVolume) and trial metrics (TrialMetrics) against known answers.

Brute force here means: every voxel centre ``T_image_ijk @ [i, j, k, 1]`` (numpy), inside
when ``|centre − p|² ≤ r²``. Voxel centres within 1e-9 mm² of the sphere are *ambiguous*
(rounding may put them either side, in either method) and left out of the comparisons;
random centres make them vanishingly rare.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console.anatomy.segmentation import Segment, Segmentation
from console.drilling import DrillError, DrillVolume, RemovalResult, TrialMetrics
from console.drilling.metrics import MetricsError
from console.drilling.volume import DAMAGED, INTACT, REMAINING, REMOVED

AMBIGUOUS_MM2 = 1e-9


# ---------------------------------------------------------------------------- fixtures
def rotation(axis, angle_rad) -> np.ndarray:
    """Rodrigues rotation matrix about ``axis`` (3,) by ``angle_rad``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1 - math.cos(angle_rad)) * K @ K


def iso_T(s=0.2, origin=(-4.1, -3.3, -2.9)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = origin
    return T


def oblique_T() -> np.ndarray:
    """Oblique (rotated about a skew axis) and anisotropic (0.2 × 0.25 × 0.3 mm) grid."""
    T = np.eye(4)
    T[:3, :3] = rotation([1.0, 2.0, 0.5], math.radians(33.0)) @ np.diag([0.2, 0.25, 0.3])
    T[:3, 3] = [-2.3, 1.7, -4.4]
    return T


SHAPE = (40, 36, 30)


def labels_block(shape=SHAPE, border=2) -> np.ndarray:
    """Air border, bone (1) inside; label 2 'Alpha' and 3 'Beta' boxes embedded in the bone."""
    lab = np.zeros(shape, np.uint8)
    lab[border:-border, border:-border, border:-border] = 1
    lab[8:16, 10:20, 6:14] = 2
    lab[22:30, 20:28, 15:22] = 3
    return lab


def make_seg(T, labels=None, extra_layers=()) -> Segmentation:
    lab = labels_block() if labels is None else labels
    segments = [
        Segment("Bone", 1, (0,), (1.0, 1.0, 0.9), drillable=True),
        Segment("Alpha", 2, (0,), (0.2, 0.6, 0.2)),
        Segment("Beta", 3, (0,), (0.9, 0.8, 0.1)),
    ]
    layers = [lab, *extra_layers]
    return Segmentation(layers=layers, segments=segments, T_image_ijk=T, source="test")


def centres(T, shape) -> np.ndarray:
    """(I, J, K, 3) voxel centres in image mm."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return ijk @ T[:3, :3].T + T[:3, 3]


def brute_inside(C, p, r) -> tuple[np.ndarray, np.ndarray]:
    """(inside, ambiguous) masks of the centres C for the sphere (p, r)."""
    d2 = ((C - np.asarray(p)) ** 2).sum(-1)
    return d2 <= r * r, np.abs(d2 - r * r) <= AMBIGUOUS_MM2


def assert_masks_equal(got, want, ambiguous):
    bad = (got != want) & ~ambiguous
    assert not bad.any(), f"{int(bad.sum())} voxels differ, e.g. at {np.argwhere(bad)[:3]}"


def block_point(T, rng, shape=SHAPE, margin=4) -> np.ndarray:
    """A random point at a random (continuous) index inside the block, in image mm."""
    u = rng.uniform(margin, np.asarray(shape) - 1 - margin)
    return T[:3, :3] @ u + T[:3, 3]


GRIDS = {"isotropic": iso_T(), "oblique": oblique_T()}


# ---------------------------------------------------------------------------- removal
@pytest.mark.parametrize("grid", list(GRIDS))
@pytest.mark.parametrize("radius", [0.45, 1.3, 2.0])
def test_one_sphere_removes_the_voxel_centres_inside(grid, radius):
    T = GRIDS[grid]
    seg = make_seg(T, labels=np.where(labels_block() > 0, 1, 0).astype(np.uint8))  # uniform
    C = centres(T, SHAPE)
    rng = np.random.default_rng(7)
    for _ in range(4):
        vol = DrillVolume.from_segmentation(seg)
        p = block_point(T, rng, margin=3 + radius / 0.2)  # the sphere inside the block
        res = vol.remove_sphere(p, radius)
        inside, amb = brute_inside(C, p, radius)
        want = inside & seg.mask("Bone")
        assert_masks_equal(vol.removed_mask(), want, amb)
        if not (amb & seg.mask("Bone")).any():
            assert res.removed_voxels == int(want.sum())
        assert vol.voxel_volume_mm3 == pytest.approx(abs(np.linalg.det(T[:3, :3])))
        assert res.removed_mm3 == pytest.approx(res.removed_voxels * vol.voxel_volume_mm3)
        assert vol.removed_volume_mm3 == pytest.approx(res.removed_mm3)
        assert vol.remaining_volume_mm3 == pytest.approx(
            (seg.mask("Bone").sum() - res.removed_voxels) * vol.voxel_volume_mm3)
        assert not (vol.remaining_mask() & vol.removed_mask()).any()
        # The sphere's volume, to within the voxel discretisation.
        assert res.removed_mm3 == pytest.approx(4 / 3 * math.pi * radius**3, rel=0.15)


def test_sphere_cut_by_the_grid_edge_is_clipped():
    T = oblique_T()
    lab = np.ones(SHAPE, np.uint8)  # bone up to the grid edge
    seg = make_seg(T, labels=lab)
    C = centres(T, SHAPE)
    for corner in ([0, 0, 0], [39, 35, 29], [0, 35, 15], [20, 0, 29]):
        vol = DrillVolume.from_segmentation(seg)
        p = T[:3, :3] @ np.asarray(corner, float) + T[:3, 3] + 0.013
        res = vol.remove_sphere(p, 1.7)
        inside, amb = brute_inside(C, p, 1.7)
        assert_masks_equal(vol.removed_mask(), inside, amb)
        assert res.removed_voxels == int(vol.removed_mask().sum()) > 0
    vol = DrillVolume.from_segmentation(seg)
    assert vol.remove_sphere([100.0, 0.0, 0.0], 2.0).removed_voxels == 0  # far outside


@pytest.mark.parametrize("grid", list(GRIDS))
def test_repeated_removal_removes_nothing_more(grid):
    T = GRIDS[grid]
    vol = DrillVolume.from_segmentation(make_seg(T))
    p = block_point(T, np.random.default_rng(3))
    first = vol.remove_sphere(p, 1.5)
    assert first.removed_voxels > 0 and first.changed
    for q, r in ((p, 1.5), (p, 1.0), (p + [0.1, -0.05, 0.02], 1.2)):  # same or inside it
        again = vol.remove_sphere(q, r)
        assert again.removed_voxels == 0 and sum(again.damaged_voxels) == 0
        assert again.bbox_ijk is None and not again.changed
    # The same sphere with the incremental memory off also finds nothing left.
    vol.incremental = False
    assert vol.remove_sphere(p, 1.5).removed_voxels == 0
    assert vol.removed_voxels == first.removed_voxels


@pytest.mark.parametrize("grid", list(GRIDS))
def test_drill_path_removes_the_union(grid):
    """Overlapping spheres along a path (tiny steps, turns, radius changes) = the union."""
    T = GRIDS[grid]
    seg = make_seg(T)
    C = centres(T, SHAPE)
    rng = np.random.default_rng(11)
    vol = DrillVolume.from_segmentation(seg)
    full = DrillVolume.from_segmentation(seg)
    full.incremental = False
    p = block_point(T, rng, margin=8)
    union = np.zeros(SHAPE, bool)
    amb = np.zeros(SHAPE, bool)
    total = 0
    v = rng.normal(size=3)
    for n in range(600):
        if n % 50 == 0:
            v = rng.normal(size=3)
            v *= rng.uniform(0.005, 0.08) / np.linalg.norm(v)  # 5–80 mm/s at 1 kHz
        p = p + v
        r = 1.2 if (n // 100) % 2 else 0.9
        res = vol.remove_sphere(p, r)
        full.remove_sphere(p, r)
        total += res.removed_voxels
        inside, a = brute_inside(C, p, r)
        union |= inside
        amb |= a
    bone = seg.mask("Bone")
    assert_masks_equal(vol.removed_mask(), union & bone, amb)
    assert total == vol.removed_voxels == int(vol.removed_mask().sum())
    np.testing.assert_array_equal(vol.state, full.state)  # the memory only skips work


def test_damage_only_inside_critical_voxels_and_once():
    T = oblique_T()
    seg = make_seg(T)
    C = centres(T, SHAPE)
    vol = DrillVolume.from_segmentation(seg)
    assert vol.names == ("Alpha", "Beta")
    alpha, bone = seg.mask("Alpha"), seg.mask("Bone")
    # A sphere on the corner of Alpha: part bone, part Alpha.
    p = T[:3, :3] @ np.array([8.0, 10.0, 6.0]) + T[:3, 3] + 0.011
    res = vol.remove_sphere(p, 1.4)
    inside, amb = brute_inside(C, p, 1.4)
    assert not (amb & (alpha | bone)).any()
    assert res.damaged_voxels == (int((inside & alpha).sum()), 0)
    assert res.removed_voxels == int((inside & bone).sum())  # critical voxels are not bone
    assert res.damaged_voxels[0] > 0 and res.removed_voxels > 0
    assert res.damage_by_name["Alpha"] == pytest.approx(res.damaged_voxels[0]
                                                        * vol.voxel_volume_mm3)
    assert_masks_equal(vol.damaged_mask("Alpha"), inside & alpha, amb)
    assert not vol.damaged_mask("Beta").any()
    # Overlapping second sphere: only the newly covered Alpha voxels count.
    q = p + T[:3, :3] @ np.array([1.5, 0.5, 0.0])
    res2 = vol.remove_sphere(q, 1.4)
    inside2, amb2 = brute_inside(C, q, 1.4)
    assert res2.damaged_voxels[0] == int((inside2 & ~inside & alpha).sum())
    assert vol.damage_voxels()["Alpha"] == int(((inside | inside2) & alpha).sum())
    # Hammering the same place damages nothing more, with or without the memory.
    vol.incremental = False
    for _ in range(3):
        assert vol.remove_sphere(p, 1.4).damaged_voxels == (0, 0)
    assert vol.damage_mm3()["Alpha"] == pytest.approx(
        vol.damage_voxels()["Alpha"] * vol.voxel_volume_mm3)
    assert (vol.intact_mask() | vol.damaged_mask()).sum() == int(
        (seg.mask("Alpha") | seg.mask("Beta")).sum())


def test_air_never_counts():
    T = iso_T()
    vol = DrillVolume.from_segmentation(make_seg(T))
    C = centres(T, SHAPE)
    corner = C[0, 0, 0]  # the air border is 2 voxels (0.4 mm) thick
    res = vol.remove_sphere(corner, 0.35)
    assert res.removed_voxels == 0 and res.damaged_voxels == (0, 0)
    assert res.bbox_ijk is None and len(vol.take_dirty_chunks()) == 0
    # A sphere reaching into the block counts only the bone voxels it covers.
    inside, _ = brute_inside(C, corner, 1.0)
    res = vol.remove_sphere(corner, 1.0)
    assert res.removed_voxels == int((inside & (labels_block() == 1)).sum()) > 0


def test_overlapping_segments():
    """A critical segment over the bone (own layer) is removed and damaged; two critical
    anatomies sharing voxels count for the first listed only, with a warning."""
    T = iso_T()
    lab = labels_block()
    layer1 = np.zeros(SHAPE, np.uint8)
    layer1[18:24, 4:10, 4:10] = 4  # inside the bone of layer 0
    layer1[8:12, 10:14, 6:10] = 5  # inside Alpha of layer 0
    seg = make_seg(T, lab, extra_layers=[layer1])
    seg.segments += [Segment("Gamma", 4, (1,), (0.1, 0.2, 0.9)),
                     Segment("Delta", 5, (1,), (0.9, 0.2, 0.1))]
    vol = DrillVolume.from_segmentation(seg)
    assert vol.names == ("Alpha", "Beta", "Gamma", "Delta")
    assert "more than one critical anatomy" in vol.warnings[0]
    assert vol.critical_volume_mm3()["Delta"] == 0.0  # all its voxels went to Alpha
    C = centres(T, SHAPE)
    p = C[21, 7, 7] + 0.013
    res = vol.remove_sphere(p, 0.5)
    inside, _ = brute_inside(C, p, 0.5)
    n = int(inside.sum())
    assert res.removed_voxels == n and res.damaged_voxels == (0, 0, n, 0)
    assert (vol.state[inside] == (REMOVED | DAMAGED)).all()
    # Reordered: Delta first keeps the shared voxels.
    vol2 = DrillVolume.from_segmentation(seg, critical=["Delta", "Alpha"])
    assert vol2.critical_volume_mm3()["Delta"] == pytest.approx(4 * 4 * 4 * 0.008)


def test_dirty_chunks_cover_exactly_the_changed_voxels():
    T = oblique_T()
    seg = make_seg(T)
    for shift in (3, 4):
        vol = DrillVolume.from_segmentation(seg, chunk_shift=shift)
        before = vol.state.copy()
        rng = np.random.default_rng(5)
        boxes = []
        for _ in range(5):
            res = vol.remove_sphere(block_point(T, rng), 1.1)
            if res.bbox_ijk is not None:
                boxes.append(res.bbox_ijk)
        changed = vol.state != before
        want = {tuple(int(c) >> shift for c in ijk) for ijk in np.argwhere(changed)}
        got = vol.take_dirty_chunks()
        assert {tuple(map(int, c)) for c in got} == want
        assert len(vol.take_dirty_chunks()) == 0  # fetch-and-clear
        # The chunks' slices hold every changed voxel.
        cover = np.zeros(SHAPE, bool)
        for c in got:
            cover[vol.chunk_slices(*c)] = True
        assert not (changed & ~cover).any()
        assert vol.chunk_size == 1 << shift
        # Each call's bbox is the box of the voxels it changed (checked on a fresh call).
        before = vol.state.copy()
        res = vol.remove_sphere(block_point(T, rng), 1.3)
        idx = np.argwhere(vol.state != before)
        assert res.bbox_ijk == (tuple(int(v) for v in idx.min(0)),
                                tuple(int(v) for v in idx.max(0)))
        assert vol.last_bbox_ijk == res.bbox_ijk


def test_reset_restores_everything_and_marks_it_dirty():
    T = iso_T()
    vol = DrillVolume.from_segmentation(make_seg(T))
    before = vol.state.copy()
    p = T[:3, :3] @ np.array([10.0, 12.0, 8.0]) + T[:3, 3]
    first = vol.remove_sphere(p, 1.5)
    vol.take_dirty_chunks()
    vol.reset()
    np.testing.assert_array_equal(vol.state, before)
    assert vol.removed_voxels == 0 and vol.damage_voxels() == {"Alpha": 0, "Beta": 0}
    assert len(vol.take_dirty_chunks()) > 0
    again = vol.remove_sphere(p, 1.5)  # the memory was dropped: all removed again
    assert (again.removed_voxels, again.damaged_voxels) == (first.removed_voxels,
                                                            first.damaged_voxels)


def test_state_bits_and_read_only_views():
    vol = DrillVolume.from_segmentation(make_seg(iso_T()))
    lab = labels_block()
    np.testing.assert_array_equal(vol.remaining_mask(), lab == 1)
    np.testing.assert_array_equal(vol.intact_mask(), lab >= 2)
    assert set(np.unique(vol.state).tolist()) == {0, int(REMAINING), int(INTACT)}
    np.testing.assert_array_equal(vol.critical_index, np.where(lab >= 2, lab - 1, 0))
    with pytest.raises(ValueError):
        vol.state[0, 0, 0] = 1
    box = (slice(2, 5), slice(3, 9), slice(0, 4))
    np.testing.assert_array_equal(vol.remaining_mask(box), (lab == 1)[box])
    with pytest.raises(KeyError, match="Alpha"):
        vol.damaged_mask("Gamma")


@pytest.mark.parametrize("p, r, what", [
    ([0.0, np.nan, 0.0], 1.0, "finite"),
    ([0.0, np.inf, 0.0], 1.0, "finite"),
    ([0.0, 0.0], 1.0, "3 numbers"),
    ("abc", 1.0, "3 numbers"),
    ([0.0, 0.0, 0.0], 0.0, "radius"),
    ([0.0, 0.0, 0.0], -1.0, "radius"),
    ([0.0, 0.0, 0.0], 5.01, "radius"),
    ([0.0, 0.0, 0.0], float("nan"), "radius"),
])
def test_validation(p, r, what):
    vol = DrillVolume.from_segmentation(make_seg(iso_T()))
    with pytest.raises(DrillError, match=what):
        vol.remove_sphere(p, r)
    with pytest.raises(DrillError, match=what):
        vol.remove_sphere_counts(p, r)


def test_validation_of_inputs():
    seg = make_seg(iso_T())
    vol = DrillVolume.from_segmentation(seg)
    vol.remove_sphere([0.0, 0.0, 0.0], 5.0)  # the largest radius is accepted
    with pytest.raises(KeyError, match="Bone"):
        DrillVolume.from_segmentation(seg, critical=["Nope"])
    with pytest.raises(DrillError, match="repeat"):
        DrillVolume.from_segmentation(seg, critical=["Alpha", "Alpha"])
    with pytest.raises(DrillError, match="0..1"):
        DrillVolume(np.ones((4, 4, 4), bool), np.full((4, 4, 4), 2), np.eye(4), ["a"])
    with pytest.raises(DrillError, match="singular"):
        DrillVolume(np.ones((4, 4, 4), bool), np.zeros((4, 4, 4), int),
                    np.diag([1.0, 0.0, 1.0, 1.0]), [])


def test_counts_buffer_matches_the_result():
    T = oblique_T()
    seg = make_seg(T)
    a, b = DrillVolume.from_segmentation(seg), DrillVolume.from_segmentation(seg)
    p = T[:3, :3] @ np.array([10.0, 14.0, 8.0]) + T[:3, 3]
    counts = a.remove_sphere_counts(p, 1.6)
    res = b.remove_sphere(p, 1.6)
    assert counts.tolist() == [res.removed_voxels, *res.damaged_voxels]
    assert a.remove_sphere_counts(p, 1.6) is counts  # one preallocated buffer
    assert counts.tolist() == [0, 0, 0]


# ---------------------------------------------------------------------------- properties
_T_OBL = oblique_T()
_SEG_OBL = make_seg(_T_OBL)
_C_OBL = centres(_T_OBL, SHAPE)
_CRIT = [_SEG_OBL.mask("Alpha"), _SEG_OBL.mask("Beta")]
_BONE = _SEG_OBL.mask("Bone")

sphere = st.tuples(st.floats(3.0, 36.0), st.floats(3.0, 32.0), st.floats(3.0, 26.0),
                   st.floats(0.05, 2.5))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(sphere, min_size=1, max_size=8))
def test_property_union_monotone_and_order_free(spheres):
    pts = [(_T_OBL[:3, :3] @ np.array(s[:3]) + _T_OBL[:3, 3], s[3]) for s in spheres]
    fwd = DrillVolume.from_segmentation(_SEG_OBL)
    union = np.zeros(SHAPE, bool)
    amb = np.zeros(SHAPE, bool)
    removed = 0.0
    for p, r in pts:
        res = fwd.remove_sphere(p, r)
        assert res.removed_voxels >= 0 and min(res.damaged_voxels) >= 0
        assert fwd.removed_volume_mm3 >= removed  # monotone non-decreasing
        removed = fwd.removed_volume_mm3
        inside, a = brute_inside(_C_OBL, p, r)
        union |= inside
        amb |= a
    assert_masks_equal(fwd.removed_mask(), union & _BONE, amb)
    for n, crit in enumerate(_CRIT):
        assert_masks_equal(fwd.damaged_mask(fwd.names[n]), union & crit, amb)
    # The union does not depend on the order, nor on the incremental memory: bit-exact.
    rev = DrillVolume.from_segmentation(_SEG_OBL)
    rev.incremental = False
    for p, r in reversed(pts):
        rev.remove_sphere(p, r)
    np.testing.assert_array_equal(fwd.state, rev.state)
    assert fwd.damage_voxels() == rev.damage_voxels()


@settings(max_examples=30, deadline=None)
@given(sphere, st.lists(st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05),
                                  st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)),
                        min_size=1, max_size=30))
def test_property_small_steps_equal_full_scans(start, steps):
    """Tiny moves (the memory's skip at work) give exactly the state of full scans."""
    inc = DrillVolume.from_segmentation(_SEG_OBL)
    full = DrillVolume.from_segmentation(_SEG_OBL)
    full.incremental = False
    u = np.array(start[:3])
    r = start[3]
    for du in steps:
        u = u + np.array(du[:3]) / 0.25
        r = float(np.clip(r + du[3], 0.05, 2.5))
        p = _T_OBL[:3, :3] @ u + _T_OBL[:3, 3]
        a = inc.remove_sphere_counts(p, r).copy()
        b = full.remove_sphere_counts(p, r)
        assert a.tolist() == b.tolist()
    np.testing.assert_array_equal(inc.state, full.state)


# ---------------------------------------------------------------------------- phantom
@pytest.fixture(scope="module")
def phantom():
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import build_sdf

    seg = make_phantom(0.2)
    return seg, build_sdf(seg, progress=False)


def test_phantom_drilling_down_onto_the_labyrinth(phantom):
    """Straight down from the top face over the superior canal (its top at z ≈ 6.45 mm):
    bone goes first; the labyrinth is damaged only once the burr reaches it, i.e. when the
    SDF's burr-surface distance to it is within about one voxel; metrics agree throughout."""
    seg, sdf = phantom
    h, r, dt = 0.2, 1.0, 1e-3
    vol = DrillVolume.from_segmentation(seg, critical=list(sdf.names))
    metrics = TrialMetrics(sdf.names, tau0=1.0, tauf=4.0)
    lab = sdf.index("Bony Labyrinth")
    lab_centres = centres(seg.T_image_ijk, seg.shape)[seg.mask("Bony Labyrinth")]
    top = 12.5
    d_all, damaged_before = [], []
    first = None
    z_values = np.arange(15.0, 6.45 + r - 0.8, -0.01)  # 10 mm/s at 1 kHz, 0.8 mm into it
    for z in z_values:
        p = np.array([1.0, -3.0, z])
        q = sdf.query(p, r)
        res = vol.remove_sphere(p, r)
        metrics.update(dt, q.distance_mm, res)
        d = float(q.distance_mm[lab])
        d_all.append(q.distance_mm.copy())
        if z - r > top:
            assert res.removed_voxels == 0  # above the block: nothing to drill
        if res.damaged_voxels[lab] and first is None:
            first = (z, d)
            # The burr reached a labyrinth voxel centre exactly now (brute force).
            reach = np.linalg.norm(lab_centres - p, axis=1).min()
            reach_before = np.linalg.norm(lab_centres - p - [0, 0, 0.01], axis=1).min()
            assert reach <= r < reach_before
        if first is None:
            damaged_before.append(d)
            assert sum(res.damaged_voxels) == 0
    assert first is not None, "the burr never damaged the labyrinth"
    z_first, d_first = first
    assert -1.5 * h <= d_first <= h  # about one voxel from the SDF's surface (voxel faces)
    assert min(damaged_before) > -1.5 * h  # no damage while clearly outside
    assert z_first == pytest.approx(6.45 + r, abs=1.5 * h)
    dm = vol.damage_voxels()
    assert dm["Bony Labyrinth"] > 0 and dm["Facial Nerve"] == dm["Sigmoid Sinus"] == 0
    assert vol.removed_volume_mm3 > 0.5 * math.pi * r**2 * (top - z_first)

    d_all = np.array(d_all)
    s = metrics.summary()
    json.dumps(s, allow_nan=False)  # JSON-ready, no inf/nan
    assert s["duration_s"] == pytest.approx(dt * len(z_values))
    assert s["drilled_mm3"] == pytest.approx(vol.removed_volume_mm3)
    assert s["damage_mm3"] == pytest.approx(vol.damage_mm3())
    for n, name in enumerate(sdf.names):
        assert s["min_distance_mm"][name] == pytest.approx(d_all[:, n].min())
        assert s["time_within_tau0_s"][name] == pytest.approx(dt * (d_all[:, n] < 1.0).sum())
        assert s["time_within_tauf_s"][name] == pytest.approx(dt * (d_all[:, n] < 4.0).sum())


# ---------------------------------------------------------------------------- metrics
def test_metrics_known_answers():
    """a: d = (500 − n)/100 mm for n = 0..999 (5 → −4.99); b: constant 2 mm; c: NaN then 9."""
    m = TrialMetrics(["a", "b", "c"], tau0=[1.0, 0.5, 1.0], tauf=[4.0, 4.0, 4.0])
    assert m.summary()["min_distance_mm"] == {"a": None, "b": None, "c": None}
    dt = 0.5  # exact in binary: sums are exact
    for n in range(1000):
        m.update(dt, np.array([(500 - n) / 100, 2.0, np.nan if n < 500 else 9.0]))
    s = m.summary()
    assert s["duration_s"] == 500.0
    assert s["min_distance_mm"] == {"a": -4.99, "b": 2.0, "c": 9.0}
    # a < 1 ⇔ n ≥ 401 (599 ticks); a < 4 ⇔ n ≥ 101 (899 ticks); b always < 4, never < 0.5.
    assert s["time_within_tau0_s"] == {"a": 599 * dt, "b": 0.0, "c": 0.0}
    assert s["time_within_tauf_s"] == {"a": 899 * dt, "b": 1000 * dt, "c": 0.0}
    assert s["drilled_mm3"] == 0.0 and s["damage_mm3"] == {"a": 0.0, "b": 0.0, "c": 0.0}
    json.dumps(s, allow_nan=False)
    m.reset()
    assert m.summary()["duration_s"] == 0.0 and m.ticks == 0


def test_metrics_volumes_from_results_and_counts():
    names = ("a", "b")
    res = RemovalResult(10, (2, 0), 0.008, ((0, 0, 0), (1, 1, 1)), names)
    m1 = TrialMetrics(names, 1.0, 4.0)
    m2 = TrialMetrics(names, 1.0, 4.0, voxel_volume_mm3=0.008)
    d = np.array([3.0, 5.0])
    for _ in range(3):
        m1.update(1e-3, d, res)
        m2.update(1e-3, d, np.array([10, 2, 0], np.int64))
        m1.update(1e-3, d, None)  # drill off
        m2.update(1e-3, d)
    for m in (m1, m2):
        s = m.summary()
        assert s["drilled_mm3"] == pytest.approx(30 * 0.008)
        assert s["damage_mm3"] == pytest.approx({"a": 6 * 0.008, "b": 0.0})
        assert s["duration_s"] == pytest.approx(6e-3)
        assert s["time_within_tauf_s"] == pytest.approx({"a": 6e-3, "b": 0.0})


def test_metrics_validation():
    with pytest.raises(MetricsError, match="below tauf"):
        TrialMetrics(["a"], 4.0, 1.0)
    with pytest.raises(MetricsError, match="tau0"):
        TrialMetrics(["a", "b"], [1.0, 2.0, 3.0], 4.0)
    with pytest.raises(MetricsError, match="repeat"):
        TrialMetrics(["a", "a"], 1.0, 4.0)
    m = TrialMetrics(["a", "b"], 1.0, 4.0)
    with pytest.raises(MetricsError, match="shape"):
        m.update(1e-3, [1.0, 2.0, 3.0])
    with pytest.raises(MetricsError, match="dt_s"):
        m.update(-1e-3, [1.0, 2.0])
    with pytest.raises(MetricsError, match="dt_s"):
        m.update(float("nan"), [1.0, 2.0])
    with pytest.raises(MetricsError, match="voxel_volume_mm3"):
        m.update(1e-3, [1.0, 2.0], np.array([1, 0, 0]))
    with pytest.raises(MetricsError, match="shape"):
        TrialMetrics(["a", "b"], 1.0, 4.0, 0.008).update(1e-3, [1.0, 2.0], np.array([1, 0]))
    assert m.ticks == 0  # nothing was accounted by the failed updates


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.01), st.floats(-5.0, 10.0)), min_size=1,
                max_size=60))
def test_property_metrics_match_a_direct_sum(ticks):
    m = TrialMetrics(["a"], 0.5, 4.0)
    for dt, d in ticks:
        m.update(dt, np.array([d]))
    dts = np.array([t[0] for t in ticks])
    ds = np.array([t[1] for t in ticks])
    s = m.summary()
    assert s["duration_s"] == pytest.approx(dts.sum())
    assert s["min_distance_mm"]["a"] == ds.min()
    assert s["time_within_tau0_s"]["a"] == pytest.approx(dts[ds < 0.5].sum())
    assert s["time_within_tauf_s"]["a"] == pytest.approx(dts[ds < 4.0].sum())
    assert s["time_within_tau0_s"]["a"] <= s["time_within_tauf_s"]["a"] <= s["duration_s"] \
        + 1e-12


@settings(max_examples=40, deadline=None)
@given(shape=st.tuples(st.integers(1, 75), st.integers(1, 9), st.integers(1, 40)),
       seed=st.integers(0, 2**31 - 1), order=st.sampled_from(["C", "F"]))
def test_property_start_grids_match_a_direct_construction(shape, seed, order):
    """The compiled construction (32³ blocks: a grid of up to 75 planes spans three along
    i) against numpy: two label layers of bone, two critical anatomies on layer 0 and one on
    layer 1 overlapping them; state bits, the anatomy of every voxel (the first listed), the
    start counts and the overlap count of the warning; either memory order of the layers
    (a Fortran layer is read through its transpose)."""
    rng = np.random.default_rng(seed)
    lab0 = rng.integers(0, 4, size=shape).astype(np.uint8)  # 1 bone, 2 Alpha, 3 Beta
    lab1 = np.where(rng.random(shape) < 0.3, 6, 0).astype(np.uint8)  # 6 Gamma
    seg = Segmentation(
        layers=[np.asarray(lab0, order=order), np.asarray(lab1, order=order)],
        segments=[Segment("Bone", 1, (0,), (1.0, 1.0, 0.9), drillable=True),
                  Segment("Alpha", 2, (0,), (0.2, 0.6, 0.2)),
                  Segment("Beta", 3, (0,), (0.9, 0.8, 0.1)),
                  Segment("Gamma", 6, (1,), (0.1, 0.2, 0.9))],
        T_image_ijk=iso_T(), source="test")
    vol = DrillVolume.from_segmentation(seg, critical=["Gamma", "Alpha", "Beta"])
    crit = np.where(lab1 == 6, 1, np.where(lab0 == 2, 2, np.where(lab0 == 3, 3, 0)))
    state = np.where(lab0 == 1, REMAINING, 0) | np.where(crit > 0, INTACT, 0)
    np.testing.assert_array_equal(vol.state, state)
    overlap = int(((lab1 == 6) & ((lab0 == 2) | (lab0 == 3))).sum())
    assert (overlap > 0) == any("more than one critical anatomy" in w for w in vol.warnings)
    if overlap:
        assert vol.warnings[0].startswith(f"{overlap} voxels")
    voxel = 0.2 ** 3
    assert vol.remaining_volume_mm3 == pytest.approx(int((lab0 == 1).sum()) * voxel)
    volumes = vol.critical_volume_mm3()
    for a, name in enumerate(("Gamma", "Alpha", "Beta"), start=1):
        assert volumes[name] == pytest.approx(int((crit == a).sum()) * voxel)
