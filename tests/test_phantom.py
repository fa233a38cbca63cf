"""The procedural dental-stone phantom: table, grid, geometry known answers, raster quality."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy import ndimage

from console.anatomy.phantom import (
    PHANTOM_STRUCTURES,
    Ellipsoid,
    make_phantom,
    phantom_grid,
    rasterize_part,
)
from console.anatomy.segmentation import SegmentationError

SPACING = 0.2
GEO = PHANTOM_STRUCTURES
EXPECTED = {  # name: (label, colour, drillable)
    "Dental stone": (1, None, True),
    "Bony Labyrinth": (2, (0.356863, 0.482353, 0.356863), False),
    "Facial Nerve": (3, (0.956863, 0.839216, 0.192157), False),
    "Sigmoid Sinus": (4, (0.0, 0.592157, 0.807843), False),
}
FACE6 = ndimage.generate_binary_structure(3, 1)


@pytest.fixture(scope="module")
def built():
    t0 = time.perf_counter()
    seg = make_phantom(SPACING)
    return seg, time.perf_counter() - t0


@pytest.fixture(scope="module")
def seg(built):
    return built[0]


@pytest.fixture(scope="module")
def grid():
    return phantom_grid(SPACING)


def _standalone(part, grid, shape):
    """Full-grid boolean mask of one analytic part rasterised alone (clipped to the block)."""
    out = np.zeros(shape, dtype=bool)
    box, mask = rasterize_part(part, grid)
    out[box] = mask
    return out


# ----------------------------------------------------------------------------- build


def test_builds_fast(built):
    seg, seconds = built
    # Target < 1.5 s at 0.2 mm on one core; ≈0.02 s measured.
    assert seconds < 1.5, f"make_phantom(0.2) took {seconds:.2f} s"
    assert seg.shape == (220, 170, 145)


def test_deterministic(seg):
    again = make_phantom(SPACING)
    assert np.array_equal(again.layers[0], seg.layers[0])
    assert np.array_equal(again.T_image_ijk, seg.T_image_ijk)
    assert again.content_hash() == seg.content_hash()


def test_bad_spacing_rejected():
    for bad in (0.0, -0.2, float("nan"), 5.0):
        with pytest.raises(SegmentationError):
            make_phantom(bad)


# ----------------------------------------------------------------------------- table


def test_segment_table(seg):
    assert seg.source == "phantom" and seg.source_space == "LPS"
    assert len(seg.layers) == 1 and seg.layers[0].dtype == np.uint8
    assert seg.names == list(EXPECTED)
    assert len({s.label for s in seg.segments}) == len(seg.segments)
    assert len({s.color for s in seg.segments}) == len(seg.segments)
    for s in seg.segments:
        label, colour, drillable = EXPECTED[s.name]
        assert s.label == label and s.layers == (0,) and s.drillable is drillable
        assert all(0.0 <= c <= 1.0 for c in s.color)
        if colour is not None:
            assert s.color == pytest.approx(colour, abs=1e-6)
    stone = seg.segment("Dental stone").color
    assert min(stone) > 0.8 and max(stone) - min(stone) < 0.15  # off-white
    assert seg.critical_names() == ["Bony Labyrinth", "Facial Nerve", "Sigmoid Sinus"]
    assert set(np.unique(seg.layers[0]).tolist()) == {0, 1, 2, 3, 4}
    assert [s.name for s in GEO.segments] == seg.names


def test_every_segment_nonempty(seg):
    for st in seg.stats():
        assert st.voxels > 0, st.name


# ----------------------------------------------------------------------------- grid


def test_T_image_ijk_as_documented(seg, grid):
    s = SPACING
    T = seg.T_image_ijk
    assert np.allclose(T[:3, :3], np.eye(3) * s, atol=0, rtol=1e-15)
    assert np.array_equal(T[3], [0, 0, 0, 1])
    # Voxel 0's centre: block lower face - 2 mm border + half a voxel.
    assert T[:3, 3] == pytest.approx([-21.9, -16.9, -14.4], abs=1e-12)
    assert np.array_equal(T, grid.T_image_ijk)
    assert seg.spacing_mm == pytest.approx([s, s, s])


def test_block_centred_and_sized(seg):
    (box,) = ndimage.find_objects((seg.layers[0] > 0).astype(np.uint8))
    lo, hi = np.array([s.start for s in box]), np.array([s.stop - 1 for s in box])
    box_lo, box_hi = seg.ijk_box_to_mm(lo, hi)
    assert np.subtract(box_hi, box_lo) == pytest.approx(GEO.block_size_mm, abs=1e-9)
    assert np.add(box_hi, box_lo) / 2 == pytest.approx([0, 0, 0], abs=1e-9)
    # ≥ 2 mm of air on every side.
    shape = np.array(seg.shape)
    assert np.all(lo * SPACING >= 2.0 - 1e-9) and np.all((shape - 1 - hi) * SPACING >= 2.0 - 1e-9)


@pytest.mark.parametrize("s", [0.3, 0.5])
def test_other_spacings_centred(s):
    seg = make_phantom(s)
    assert np.allclose(seg.T_image_ijk[:3, :3], np.eye(3) * s)
    inside = np.argwhere(seg.layers[0] > 0)
    box_lo, box_hi = seg.ijk_box_to_mm(inside.min(0), inside.max(0))
    assert np.linalg.norm(np.add(box_hi, box_lo) / 2) <= s  # within half a voxel per axis
    assert np.subtract(box_hi, box_lo) == pytest.approx(GEO.block_size_mm, abs=s / 2 + 1e-9)
    assert all(st.voxels > 0 for st in seg.stats())


def test_block_filled_with_stone_and_air_outside(seg, grid):
    L = seg.layers[0]
    assert np.all(L[grid.block] > 0)  # no air inside the block
    outside = np.ones(L.shape, dtype=bool)
    outside[grid.block] = False
    assert not np.any(L[outside])  # nothing but air outside


# ----------------------------------------------------------------------------- geometry


def test_analytic_geometry_known_answers():
    V = GEO.vestibule.centre
    normals = np.array([c.normal for c in GEO.canals])
    assert normals @ normals.T == pytest.approx(np.eye(3), abs=1e-12)  # mutually orthogonal
    for c in GEO.canals:
        assert c.major_radius == pytest.approx(3.0) and 0.4 <= c.tube_radius <= 0.5
        # Each canal's centreline circle passes through the vestibule centre.
        assert np.linalg.norm(V - c.centre) == pytest.approx(c.major_radius)
        assert abs((V - c.centre) @ c.normal) < 1e-12
    assert GEO.vestibule.semi_axes == pytest.approx([2.5, 2.0, 2.0])
    coch = GEO.cochlea
    assert coch.radius == pytest.approx(0.6)
    assert GEO.vestibule.distance(coch.points[:1])[0] == 0.0  # starts inside the vestibule
    assert 0.6 <= GEO.facial_nerve.radius <= 0.7
    assert 1.5 <= GEO.nerve_labyrinth_gap_mm <= 2.0
    assert GEO.sigmoid_sinus.thickness_mm == pytest.approx(3.0)
    # The documented gap is the nerve's closest approach to the union of the parts.
    d = GEO.labyrinth_distance(GEO.facial_nerve.points) - GEO.facial_nerve.radius
    assert d.min() == pytest.approx(GEO.nerve_labyrinth_gap_mm)


def test_ellipsoid_distance_known_answers():
    e = Ellipsoid("e", np.zeros(3), np.array([3.0, 2.0, 1.0]), np.eye(3))
    pts = np.array([[5.0, 0, 0], [0, -4.0, 0], [0, 0, 1.5], [0.5, 0.5, 0.2], [3.0, 2.0, 1.0]])
    got = e.distance(pts)
    assert got[:4] == pytest.approx([2.0, 2.0, 0.5, 0.0], abs=1e-9)
    # Brute force against a dense sampling of the surface.
    u, v = np.meshgrid(np.linspace(0, np.pi, 801), np.linspace(0, 2 * np.pi, 1601))
    surf = np.stack([3 * np.sin(u) * np.cos(v), 2 * np.sin(u) * np.sin(v), np.cos(u)], -1)
    brute = np.linalg.norm(surf.reshape(-1, 3) - pts[4], axis=1).min()
    assert got[4] == pytest.approx(brute, abs=2e-3)


def test_cochlea_spiral_dimensions():
    sp, pts = GEO.cochlea_spiral, GEO.cochlea.points
    assert np.array_equal(pts, sp.points())
    rel = pts - sp.centre
    h = rel @ sp.axis
    radial = rel - h[:, None] * sp.axis[None]
    rho = np.linalg.norm(radial, axis=1)
    assert (rho[0], rho[-1], h[0], h[-1]) == pytest.approx((4.0, 1.0, 0.0, 2.0), abs=1e-9)
    assert np.all(np.diff(rho) < 0) and np.all(np.diff(h) > 0)
    u = sp.start_dir
    w = np.cross(sp.axis, u)
    ang = np.unwrap(np.arctan2(radial @ w, radial @ u))
    assert (ang[-1] - ang[0]) / (2 * np.pi) == pytest.approx(2.5, abs=1e-9)
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 0.25


# ----------------------------------------------------------------------------- raster


def test_structures_do_not_overlap_and_are_rasterised_whole(seg, grid):
    """Each structure's final voxels are exactly the union of its parts rasterised alone."""
    L = seg.layers[0]
    for label, parts in GEO.parts_by_label().items():
        union = np.zeros(L.shape, dtype=bool)
        for part in parts:
            union |= _standalone(part, grid, L.shape)
        assert np.array_equal(union, L == label), label


def test_tube_volumes_match_analytic(seg, grid):
    vox = seg.voxel_volume_mm3
    nerve = GEO.facial_nerve
    lo, hi = GEO.block_bounds_mm
    L_in = nerve.length_inside_mm(lo, hi)
    assert nerve.length_mm - L_in > 1.0  # it leaves the block
    expected = math.pi * nerve.radius**2 * L_in + 2 / 3 * math.pi * nerve.radius**3  # one cap
    got = np.count_nonzero(seg.layers[0] == 3) * vox
    assert got == pytest.approx(expected, rel=0.15)
    for part in (*GEO.canals, GEO.cochlea):
        got = np.count_nonzero(rasterize_part(part, grid)[1]) * vox
        assert got == pytest.approx(part.volume_mm3, rel=0.15), part.name
    # The labyrinth: no less than its largest part, no more than the sum of its parts.
    lab = np.count_nonzero(seg.layers[0] == 2) * vox
    volumes = [p.volume_mm3 for p in GEO.labyrinth_parts]
    assert 0.85 * max(volumes) <= lab <= 1.15 * sum(volumes)
    sinus = GEO.sigmoid_sinus
    assert np.count_nonzero(seg.layers[0] == 4) * vox == pytest.approx(sinus.volume_mm3, rel=0.05)


def test_nerve_labyrinth_distance_measured(seg):
    """Closest nerve-labyrinth distance on the grid (EDT), against the analytic gap."""
    L = seg.layers[0]
    lab, nerve = L == 2, L == 3
    both = np.argwhere(lab | nerve)
    box = tuple(slice(a - 3, b + 4) for a, b in zip(both.min(0), both.max(0), strict=True))
    edt = ndimage.distance_transform_edt(~lab[box], sampling=SPACING)
    measured = float(edt[nerve[box]].min())  # nerve voxel centre to labyrinth voxel centre
    gap = GEO.nerve_labyrinth_gap_mm
    # Both centres lie inside their solids, so the measured distance is never below the gap,
    # and each lies within half a voxel diagonal of the surface.
    assert gap - 1e-9 <= measured <= gap + math.sqrt(3) * SPACING
    assert 1.5 <= measured - SPACING <= 2.0  # face-to-face distance of the closest voxels


def test_nerve_does_not_touch_labyrinth(seg, grid):
    L = seg.layers[0]
    nerve = L == 3
    assert not np.any(ndimage.binary_dilation(nerve, FACE6) & (L == 2))
    alone = _standalone(GEO.facial_nerve, grid, L.shape)
    for part in GEO.labyrinth_parts:
        assert not np.any(alone & _standalone(part, grid, L.shape)), part.name


def test_sinus_slab_thickness(seg, grid):
    L = seg.layers[0]
    sinus = L == 4
    box = ndimage.find_objects(sinus.astype(np.uint8))[0]
    box = tuple(slice(s.start - 2, s.stop + 2) for s in box)
    edt = ndimage.distance_transform_edt(sinus[box], sampling=SPACING)
    assert 2 * edt.max() - SPACING == pytest.approx(3.0, abs=SPACING)
    # Along the radius through the middle of the sector, at mid-height: 3 mm of voxels.
    j = int(np.argmin(np.abs(grid.axes[1])))
    k = int(np.argmin(np.abs(grid.axes[2] - 0.5 * (GEO.sigmoid_sinus.z_min
                                                  + GEO.sigmoid_sinus.z_max))))
    assert np.count_nonzero(sinus[:, j, k]) * SPACING == pytest.approx(3.0, abs=SPACING)
    # Curved: the slab's inner face moves by > 1 mm in x across the sector.
    xs = [grid.axes[0][np.flatnonzero(sinus[:, jj, k]).max()] for jj in
          (int(np.argmin(np.abs(grid.axes[1] - y))) for y in (-10.0, 0.0, 10.0))]
    assert xs[1] - max(xs[0], xs[2]) > 1.0


def test_stone_surrounds_structures(seg, grid):
    """No structure voxel has an air face-neighbour, except the nerve where it exits."""
    L = seg.layers[0]
    air_next = ndimage.binary_dilation(L == 0, FACE6)
    touching = air_next & (L > 1)
    assert set(np.unique(L[touching]).tolist()) == {3}  # only the facial nerve
    k_bottom = grid.block[2].start
    ijk = np.argwhere(touching)
    assert np.all(ijk[:, 2] == k_bottom)  # ... on the bottom face of the block
    assert len(ijk) * SPACING**2 == pytest.approx(
        math.pi * GEO.facial_nerve.radius**2, rel=0.3)  # one tube cross-section


def test_structures_below_top_face(seg, grid):
    """Drilled from the top (+z): stone covers every structure column."""
    L = seg.layers[0]
    top = grid.block[2].stop - 1
    for label in (2, 3, 4):
        m = L == label
        k_max = np.argwhere(m)[:, 2].max()
        depth = (top - k_max) * SPACING
        assert depth >= 3.0, (label, depth)
        cols = m.any(axis=2)
        # For every column holding the structure, the voxels above its highest one are stone
        # (or other structures), right up to the top face.
        assert np.all(L[..., top][cols] == 1)


def test_a_phantom_too_large_for_memory_is_refused_naming_the_spacing_that_fits():
    from console.anatomy.phantom import BYTES_PER_VOXEL, check_phantom_fits

    grid = phantom_grid(0.1)
    need = math.prod(grid.shape) * BYTES_PER_VOXEL
    check_phantom_fits(grid, available=need)  # just fits: no error
    with pytest.raises(SegmentationError, match=r"spacing 0\.1 mm: .* at least 0\.2 mm"):
        check_phantom_fits(grid, available=need // 8)  # 8x less memory: 2x the spacing
    finer = phantom_grid(0.05)
    with pytest.raises(SegmentationError) as info:
        check_phantom_fits(finer, available=need)
    assert "0.1 mm" in str(info.value)  # 0.05 mm needs 8x: the 0.1 mm grid fits


def test_vfconsole_says_so_instead_of_a_memory_error(capsys):
    from console.cli import main

    assert main(["anatomy", "info", "phantom", "--spacing", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "need about" in err and "--spacing" in err and "Traceback" not in err
