"""Meshes for the viewer: known-answer spheres, winding, decimation, cache, bone chunks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.anatomy import meshes as M
from console.anatomy.phantom import make_phantom
from console.anatomy.segmentation import Segment, Segmentation
from console.drilling.volume import DrillVolume

R_MM = 3.0


def _rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def _T(M3, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = M3
    T[:3, 3] = origin
    return T


# Voxel axes: isotropic; mirrored (RAS permuted to LPS: det < 0); anisotropic; oblique and
# sheared with a mirror; a 25° gantry tilt (k axis leaning towards j). Marching cubes runs in
# index space and its vertices are mapped through the whole affine, so shear is exact.
GRIDS = {
    "iso": _T(np.diag([0.4, 0.4, 0.4]), (-7.0, 3.0, 1.0)),
    "mirrored": _T(np.diag([-0.4, -0.4, 0.4]), (7.0, -5.0, 0.0)),
    "anisotropic": _T(np.diag([0.3, 0.45, 0.6]), (2.0, 2.0, -9.0)),
    "oblique_mirrored": _T(_rot((1, 2, 3), 25) @ np.diag([0.35, 0.4, -0.5])
                           @ np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), (1.0, 2.0, 3.0)),
    "gantry_tilt_25": _T(np.array([[1, 0, 0], [0, 1, math.sin(math.radians(25))],
                                   [0, 0, math.cos(math.radians(25))]])
                         @ np.diag([0.35, 0.4, 0.5]), (-1.0, 0.5, 2.0)),
}


def sphere_seg(T: np.ndarray, r_mm: float = R_MM, centre=(0.3, -0.2, 0.1)) -> Segmentation:
    """A label map with a sphere (label 1, "Ball") whose voxel centres are within r_mm."""
    Ti = np.linalg.inv(T)
    c = np.asarray(centre)
    half = np.abs(Ti[:3, :3]).sum(axis=1) * r_mm + 3
    c_ijk = Ti[:3, :3] @ c + Ti[:3, 3]
    lo = np.floor(c_ijk - half).astype(int)
    T = T.copy()
    T[:3, 3] = T[:3, :3] @ lo + T[:3, 3]  # move index 0 to lo so the box starts at 0
    shape = tuple(int(n) for n in np.ceil(2 * half) + 1)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk @ T[:3, :3].T + T[:3, 3]
    lab = (np.linalg.norm(p - c, axis=-1) <= r_mm).astype(np.uint8)
    return Segmentation([lab], [Segment("Ball", 1, (0,), (0.1, 0.2, 0.3)),
                                Segment("Void", 2, (0,), (1, 1, 1))], T, source="test")


def _radii(mesh: M.Mesh, centre=(0.3, -0.2, 0.1)) -> np.ndarray:
    return np.linalg.norm(mesh.vertices - np.asarray(centre), axis=1)


# ---------------------------------------------------------------------------- segments
@pytest.mark.parametrize("smooth", [0, 10])
@pytest.mark.parametrize("grid", list(GRIDS))
def test_sphere_surface_volume_and_outward_normals(grid, smooth):
    T = GRIDS[grid]
    seg = sphere_seg(T)
    mesh = M.segment_mesh(seg, "Ball", max_faces=None, smooth=smooth)
    voxel = float(seg.spacing_mm.max())
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
    assert mesh.color == (0.1, 0.2, 0.3) and mesh.name == "Ball"
    # Vertices lie within one voxel of the sphere (binary mask: ±½ voxel, plus chamfers).
    assert np.abs(_radii(mesh) - R_MM).max() < voxel
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    # Outward winding: positive signed volume, close to the ball's (4 % at ~8 voxels/radius:
    # the level-0.5 surface cuts the staircase's corners).
    exact = 4 / 3 * math.pi * R_MM**3
    vol = mesh.signed_volume_mm3()
    assert vol == pytest.approx(tm.volume, rel=1e-6)
    assert vol == pytest.approx(exact, rel=0.04)
    # Far from the voxel count's volume only by the chamfers.
    assert vol == pytest.approx(seg.stats()[0].volume_mm3, rel=0.03)


@pytest.mark.parametrize("grid", list(GRIDS))
def test_bone_kernel_sphere_matches_skimage(grid):
    seg = sphere_seg(GRIDS[grid])
    ours = M.mask_surface(seg.mask("Ball"), seg.T_image_ijk)
    ref = M.segment_mesh(seg, "Ball", max_faces=None, smooth=0)
    tm = ours.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert ours.signed_volume_mm3() > 0
    assert ours.signed_volume_mm3() == pytest.approx(ref.signed_volume_mm3(), rel=0.01)
    assert np.abs(_radii(ours) - R_MM).max() < float(seg.spacing_mm.max())


@pytest.mark.parametrize("step", [2, 4])
@pytest.mark.parametrize("grid", ["anisotropic", "oblique_mirrored", "gantry_tilt_25"])
def test_a_segment_with_many_faces_is_meshed_on_blocks_that_keep_it_whole(grid, step,
                                                                          monkeypatch):
    """Above RAW_FACES_LIMIT (estimated before meshing) a segment is meshed on blocks of
    step³ voxels, any voxel set → block set: a closed, outward surface enclosing the sphere,
    at most step − 1 voxels (plus the level set's half voxel) outside it; a one-voxel sheet
    beside it stays (as a block layer). Its own faces fall about step²-fold."""
    seg = sphere_seg(GRIDS[grid])
    mask, _ = M._padded_mask(seg, "Ball", seg.stats()[0].bbox_ijk)
    full = M.segment_mesh(seg, "Ball", max_faces=None, smooth=0)
    estimate = M.FACES_PER_BOUNDARY_VOXEL * M._boundary_voxels(mask)
    assert 0.4 < estimate / full.n_faces < 2.5
    monkeypatch.setattr(M, "RAW_FACES_LIMIT", int(estimate / step**2) + 1)
    assert M.segment_step(mask) == step
    blocks = M.segment_mesh(seg, "Ball", max_faces=None, smooth=0)
    tm = blocks.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert blocks.signed_volume_mm3() > full.signed_volume_mm3()
    assert blocks.n_faces < full.n_faces / (0.5 * step**2)
    A = seg.T_image_ijk[:3, :3]
    cell = max(float(np.linalg.norm(A @ np.array(v, float))) for v in
               ((1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1)))  # the voxel's longest diagonal
    r = _radii(blocks)
    assert r.min() > R_MM - cell and r.max() < R_MM + step * cell
    # Every inside voxel centre is enclosed (the surface is only ever outwards).
    centres = np.argwhere(seg.mask("Ball")) @ A.T + seg.T_image_ijk[:3, 3]
    np.testing.assert_allclose(_winding_numbers(blocks, centres[::23]), 1.0, atol=1e-6)


def _winding_numbers(mesh: M.Mesh, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed, outward mesh at each point (1 inside, 0 out):
    the triangles' solid angles (Van Oosterom & Strackee) over 4π."""
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    a, b, c = (tri[None, :, k] - points[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
           + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
    return 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)


def test_a_thin_sheet_survives_block_meshing(monkeypatch):
    """A one-voxel sheet meshed on 4³ blocks is still there (a block layer), where averaging
    the voxels would have dropped it."""
    lab = np.zeros((40, 40, 40), np.uint8)
    lab[5:35, 5:35, 17] = 1
    seg = Segmentation([lab], [Segment("Sheet", 1, (0,), (1, 1, 1))],
                       _T(np.diag([0.1, 0.1, 0.1])), source="test")
    monkeypatch.setattr(M, "RAW_FACES_LIMIT", 10)
    mesh = M.segment_mesh(seg, "Sheet", max_faces=None, smooth=0)
    z = mesh.vertices[:, 2]
    assert mesh.n_faces > 0 and mesh.to_trimesh().is_watertight
    assert 1.7 - 0.4 <= z.min() and z.max() <= 1.7 + 0.4  # one block layer round k = 17


def test_decimation_respects_budget_and_keeps_volume():
    seg = sphere_seg(GRIDS["oblique_mirrored"], r_mm=4.0)
    full = M.segment_mesh(seg, "Ball", max_faces=None)
    budget = full.n_faces // 8
    small = M.segment_mesh(seg, "Ball", max_faces=budget)
    assert 0 < small.n_faces <= budget
    assert small.signed_volume_mm3() == pytest.approx(full.signed_volume_mm3(), rel=0.03)
    assert small.faces.max() < small.n_vertices
    assert np.abs(_radii(small) - 4.0).max() < 2 * float(seg.spacing_mm.max())


def test_budgets_water_filling():
    assert M._budgets([10, 20], 100) == [10, 20]
    assert M._budgets([10, 500, 1000], 310) == [10, 150, 150]
    assert sum(M._budgets([7, 900, 30, 4000], 1000)) <= 1000


def test_empty_segment_is_a_clear_error_and_skipped_by_default():
    seg = sphere_seg(GRIDS["iso"])
    with pytest.raises(ValueError, match="Void"):
        M.segment_mesh(seg, "Void")
    assert [m.name for m in M.anatomy_meshes(seg, use_cache=False)] == ["Ball"]


def test_mesh_is_cropped_not_the_whole_grid(monkeypatch):
    seg = sphere_seg(GRIDS["iso"])
    big = np.zeros((200, 200, 200), np.uint8)
    big[:seg.shape[0], :seg.shape[1], :seg.shape[2]] = seg.layers[0]
    seg = Segmentation([big], seg.segments, seg.T_image_ijk)
    import skimage.measure

    shapes = []
    real = skimage.measure.marching_cubes
    monkeypatch.setattr(skimage.measure, "marching_cubes",
                        lambda vol, **kw: shapes.append(vol.shape) or real(vol, **kw))
    M.segment_mesh(seg, "Ball")
    lo, hi = seg.stats()[0].bbox_ijk
    assert shapes == [tuple(int(h - l + 3) for l, h in zip(lo, hi, strict=True))]


def test_phantom_anatomy_meshes():
    seg = make_phantom()
    meshes = M.anatomy_meshes(seg, use_cache=False)
    assert [m.name for m in meshes] == seg.critical_names()
    stats = {s.name: s for s in seg.stats()}
    for m in meshes:
        assert m.color == seg.segment(m.name).color
        assert m.signed_volume_mm3() == pytest.approx(stats[m.name].volume_mm3, rel=0.03)
        assert m.to_trimesh().is_watertight


# ---------------------------------------------------------------------------- cache
def test_cache_second_call_loads_and_corrupt_file_is_rebuilt(monkeypatch, tmp_path):
    seg = sphere_seg(GRIDS["anisotropic"])
    first, cached = M.load_or_build_meshes(seg, cache=tmp_path)
    assert not cached
    import skimage.measure

    def boom(*a, **k):
        raise AssertionError("marching cubes ran: the cache was not used")

    with monkeypatch.context() as mp:
        mp.setattr(skimage.measure, "marching_cubes", boom)
        second, cached = M.load_or_build_meshes(seg, cache=tmp_path)
    assert cached
    assert np.array_equal(first[0].vertices, second[0].vertices)
    assert np.array_equal(first[0].faces, second[0].faces)
    (path,) = tmp_path.glob("*.npz")
    for damage in (b"not a zip file", path.read_bytes()[:200]):
        path.write_bytes(damage)
        rebuilt, cached = M.load_or_build_meshes(seg, cache=tmp_path)
        assert not cached and np.array_equal(rebuilt[0].faces, first[0].faces)
    # Other parameters, other key.
    assert not M.load_or_build_meshes(seg, cache=tmp_path, smooth=0)[1]


def test_cache_default_location_is_under_vfconsole_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VFCONSOLE_CACHE", str(tmp_path))
    seg = sphere_seg(GRIDS["iso"])
    M.anatomy_meshes(seg)
    assert len(list((tmp_path / "meshes").glob("*.npz"))) == 1
    assert M.load_or_build_meshes(seg)[1]


# ---------------------------------------------------------------------------- bone chunks
@pytest.fixture(scope="module")
def phantom():
    return make_phantom()


def _union_checks(mesher: M.BoneMesher, chunks: dict, volume: DrillVolume,
                  voxel_volume_check: bool = True) -> None:
    """The chunk meshes together: one watertight surface, equal to the whole-grid mesh."""
    whole = M.mask_surface(volume.remaining_mask(), volume.T_image_ijk)
    union = M.concatenate(chunks.values(), "union", (1, 1, 1))
    # A far origin makes any missing or doubled piece of surface show in the sum.
    far = (300.0, -200.0, 100.0)
    # (A missing voxel face there would be off by ~far × its area; float32 rounding ≪ 1e-3.)
    assert union.signed_volume_mm3(far) == pytest.approx(whole.signed_volume_mm3(), abs=1e-3)
    assert union.n_faces == whole.n_faces
    tm = union.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    if voxel_volume_check:  # smooth solids: the chamfers are a tiny part of the volume
        assert union.signed_volume_mm3() == pytest.approx(volume.remaining_volume_mm3,
                                                          rel=1e-3)


def test_bone_chunks_join_and_update_only_touched(phantom):
    volume = DrillVolume.from_segmentation(phantom)
    mesher = M.BoneMesher(volume, color=M.bone_color(phantom))
    assert mesher.grid_shape == (4, 3, 3)
    start = mesher.initial()
    assert not start.damage and all(m.color == M.bone_color(phantom)
                                    for m in start.bone.values())
    _union_checks(mesher, start.bone, volume)
    assert mesher.update() == ({}, {})
    # A burr on the corner of four display chunks (i = j = 64 are chunk boundaries).
    p = volume.T_image_ijk @ [64, 64, 130, 1]
    res = volume.remove_sphere(p[:3], 1.5)
    assert res.removed_voxels > 0
    changes = mesher.update()
    # The chunks holding a removed voxel, and the chunk below one on its lower boundary
    # plane (its one-voxel overlap), must be re-meshed; nothing far away.
    needed = set()
    for v in np.argwhere(volume.removed_mask()):
        for off in np.ndindex(2, 2, 2):
            o = np.asarray(off)
            if np.all((o == 0) | (v % 64 == 0)):
                needed.add(tuple(int(x) for x in v // 64 - o))
    assert len(needed) == 8  # the four corner chunks at k chunks 1 and 2
    assert needed <= set(changes.bone) and len(changes.bone) <= 8
    after = dict(start.bone)
    after.update(changes.bone)
    _union_checks(mesher, after, volume)
    # Every chunk whose surface changed was returned; the others are unchanged.
    for key in mesher.keys():
        new = mesher.chunk_mesh(key)
        old = start.bone.get(key, M.Mesh.empty("", (0, 0, 0)))
        same = new.n_faces == old.n_faces and np.array_equal(new.vertices, old.vertices)
        assert same or key in changes.bone


def test_damage_mesh_appears_where_critical_voxels_were_drilled(phantom):
    volume = DrillVolume.from_segmentation(phantom)
    mesher = M.BoneMesher(volume)
    mesher.initial()
    ijk = np.argwhere(phantom.mask("Bony Labyrinth"))
    target = ijk[len(ijk) // 2]
    p = (volume.T_image_ijk @ [*target, 1])[:3]
    volume.remove_sphere(p, 0.8)
    n_damaged = volume.damage_voxels()["Bony Labyrinth"]
    assert n_damaged > 0
    bone, damage = mesher.update()
    assert tuple(int(x) for x in target // 64) in damage
    dmesh = mesher.damage()
    assert dmesh.color == M.DAMAGE_COLOR and dmesh.signed_volume_mm3() > 0
    assert np.linalg.norm(dmesh.vertices - p, axis=1).max() < 0.8 + 0.2
    vol = n_damaged * volume.voxel_volume_mm3
    assert dmesh.signed_volume_mm3() == pytest.approx(vol, rel=0.35)
    assert mesher.damage("Bony Labyrinth").n_faces == dmesh.n_faces
    assert mesher.damage("Facial Nerve").is_empty


def test_vanished_chunk_gives_empty_mesh_and_mirrored_grid_is_outward():
    drill = np.zeros((16, 16, 16), bool)
    drill[9:12, 9:12, 9:12] = True  # a small block, all of it in chunk (1, 1, 1)
    T = _T(_rot((0, 1, 1), 30) @ np.diag([0.5, -0.5, 0.5]), (3, 4, 5))
    volume = DrillVolume(drill, np.zeros(drill.shape, np.uint8), T, [], chunk_shift=2)
    mesher = M.BoneMesher(volume, chunk_voxels=8)
    start = mesher.initial()
    assert list(start.bone) == [(1, 1, 1)]
    assert start.bone[(1, 1, 1)].signed_volume_mm3() > 0
    centre = (T @ [10, 10, 10, 1])[:3]
    volume.remove_sphere(centre, 2.0)
    bone, _ = mesher.update()
    assert bone[(1, 1, 1)].is_empty


def test_coarse_step_keeps_thin_walls(phantom):
    volume = DrillVolume.from_segmentation(phantom)
    fine = M.BoneMesher(volume).initial().bone
    coarse = M.BoneMesher(volume, step=2).initial().bone
    n_fine = sum(m.n_faces for m in fine.values())
    n_coarse = sum(m.n_faces for m in coarse.values())
    assert n_coarse < n_fine / 3
    v = sum(m.signed_volume_mm3() for m in coarse.values())
    assert v == pytest.approx(volume.remaining_volume_mm3, rel=0.03)
    wall = np.zeros((16, 16, 16), bool)
    wall[:, :, 7] = True  # one voxel thick
    vol = DrillVolume(wall, np.zeros(wall.shape, np.uint8), np.eye(4), [])
    assert M.concatenate(M.BoneMesher(vol, 16, step=2).initial().bone.values(), "w",
                         (1, 1, 1)).signed_volume_mm3() > 0


@settings(max_examples=30)
@given(seed=st.integers(0, 2**31), shift=st.integers(1, 2), ratio=st.integers(1, 3),
       fill=st.floats(0.2, 0.8))
def test_chunks_are_crack_free_on_random_volumes(seed, shift, ratio, fill):
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(4, 14, 3))
    drill = rng.random(shape) < fill
    volume = DrillVolume(drill, np.zeros(shape, np.uint8), GRIDS["oblique_mirrored"], [],
                         chunk_shift=shift)
    mesher = M.BoneMesher(volume, chunk_voxels=(1 << shift) * ratio)
    _union_checks(mesher, mesher.initial().bone, volume, voxel_volume_check=False)


def test_bad_display_chunk_size(phantom):
    volume = DrillVolume.from_segmentation(phantom)
    with pytest.raises(ValueError, match="multiple"):
        M.BoneMesher(volume, chunk_voxels=40)


# ---------------------------------------------------------------------------- real data
def test_real_label_map_meshes_are_outward(jhu):
    names = ["Malleus", "Incus", "Stapes", "Chorda Tympani"]
    meshes = M.anatomy_meshes(jhu, names, max_faces_total=20_000, use_cache=False)
    assert sum(m.n_faces for m in meshes) <= 20_000
    stats = {s.name: s for s in jhu.stats()}
    for m in meshes:
        assert m.signed_volume_mm3() == pytest.approx(stats[m.name].volume_mm3, rel=0.1)


def _in_order(seg: Segmentation, order: str) -> Segmentation:
    """The same segmentation with its layers in ``order`` ("C" or "F") memory order."""
    return Segmentation([np.asarray(layer, order=order) for layer in seg.layers],
                        list(seg.segments), seg.T_image_ijk, source=seg.source)


@pytest.mark.parametrize("step", [1, 2, 4])
@pytest.mark.parametrize("grid", ["mirrored", "oblique_mirrored"])
def test_a_fortran_ordered_layer_gives_the_surface_of_a_c_ordered_one(grid, step,
                                                                     monkeypatch):
    """NRRD layers are Fortran-ordered and are meshed through their C-ordered transpose
    (no copy): the surface is the C-ordered layer's, vertex for vertex (as a set), wound
    outward, with the same enclosed volume, at every block step."""
    seg = sphere_seg(GRIDS[grid])
    if step > 1:
        monkeypatch.setattr(M, "RAW_FACES_LIMIT", 10)
        monkeypatch.setattr(M, "MAX_SEGMENT_STEP", step)
    c, f = (M.segment_mesh(_in_order(seg, o), "Ball", max_faces=None, smooth=0)
            for o in ("C", "F"))
    assert f.n_faces == c.n_faces and f.n_vertices == c.n_vertices
    key = lambda v: np.unique(np.round(v.astype(np.float64), 4), axis=0)  # noqa: E731
    np.testing.assert_array_equal(key(f.vertices), key(c.vertices))
    assert f.signed_volume_mm3() > 0
    assert f.signed_volume_mm3() == pytest.approx(c.signed_volume_mm3(), rel=1e-5)
    tm = f.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent


@settings(max_examples=60, deadline=None)
@given(shape=st.tuples(*[st.integers(1, 13)] * 3), step=st.sampled_from([2, 3, 4]),
       seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 0.3))
def test_block_max_is_any_over_each_block_with_a_zero_border(shape, step, seed, density):
    """_block_max (one compiled pass) against numpy's pad-reshape-any on random masks,
    partial blocks at the upper ends included."""
    mask = np.random.default_rng(seed).random(shape) < density
    pad = [(0, -n % step) for n in shape]
    m = np.pad(mask, pad)
    a, b, c = (n // step for n in m.shape)
    ref = np.pad(m.reshape(a, step, b, step, c, step).any(axis=(1, 3, 5)), 1)
    got = M._block_max(mask, step)
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got.astype(bool), ref)


def test_the_raw_face_limit_follows_the_face_budget():
    """Light scene budgets (2 000 faces a mesh) let a segment keep 100× that before it is
    meshed on blocks; no budget, or a large one, keeps RAW_FACES_LIMIT; the limit never
    falls below one face."""
    assert M.raw_faces_limit(30_000, 15) == 100 * 2_000
    assert M.raw_faces_limit(None, 15) == M.RAW_FACES_LIMIT
    assert M.raw_faces_limit(300_000, 15) == M.RAW_FACES_LIMIT
    assert M.raw_faces_limit(30_000, 0) == M.RAW_FACES_LIMIT
    assert M.raw_faces_limit(1, 10**6) == 1


def test_a_light_budget_meshes_a_large_segment_on_blocks(monkeypatch):
    """A segment whose raw surface is far above 100× its share of the budget is meshed on
    blocks (fewer raw faces) and still decimated to its budget, outward and closed."""
    seg = sphere_seg(GRIDS["iso"], r_mm=6.0)
    raw = M.segment_mesh(seg, "Ball", max_faces=None, smooth=0).n_faces
    budget = raw // 400  # its limit: a quarter of the raw faces -> 2^3 blocks
    calls = []
    real = M._raw_segment_mesh

    def spy(*args, **kw):
        mesh = real(*args, **kw)
        calls.append(mesh.n_faces)
        return mesh

    monkeypatch.setattr(M, "_raw_segment_mesh", spy)
    meshes, cached = M.load_or_build_meshes(seg, ["Ball"], max_faces_total=budget,
                                            use_cache=False)
    assert not cached and calls and calls[0] < raw / 2
    assert 0 < meshes[0].n_faces <= budget
    tm = meshes[0].to_trimesh()
    assert tm.is_watertight and meshes[0].signed_volume_mm3() > 0
