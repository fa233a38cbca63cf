"""Triangle meshes of the anatomy and of the drilled bone, for the 3D viewer (no UI here).

What it makes
-------------
* :func:`segment_mesh` / :func:`anatomy_meshes`: one closed surface per segment (critical
  anatomy), sent to the browser once. Marching cubes (``skimage.measure.marching_cubes``,
  Lewiner: topologically correct) on the segment's mask cropped to its bounding box with a
  1-voxel zero pad, level 0.5; optional Taubin smoothing (volume-preserving, keeps 1-voxel
  nerves that a Gaussian pre-blur would erase); quadric decimation to a face budget
  (``fast_simplification``, the library behind ``trimesh``'s ``simplify_quadric_decimation``).
  Decimation rather than marching cubes' ``step_size``: subsampling the mask drops
  structures thinner than the step (chorda, facial nerve), decimation keeps them and spends
  the faces where the curvature is. A segment whose surface would have more than
  ``RAW_FACES_LIMIT`` faces (a real CT's skull-sized segments: ~10 M faces at 0.1 mm, ~50 s
  to mesh, smooth and decimate) is meshed on blocks of 2³ or 4³ voxels instead, a block set
  when any of its voxels is (as the bone's ``step``): thin parts stay, the surface moves up
  to ``step − 1`` voxels outwards, and the decimation that follows has ~step² fewer faces
  to remove (jhu_011's 16 segments: 57.8 → 7.0 s). With a total face budget the limit is
  100 raw faces per face kept (:func:`raw_faces_limit`; the light scene's 2 000 faces a mesh:
  200 k), and the mask is read through its C-ordered transpose when the layer is Fortran-
  ordered, as NRRD layers are (jhu_011's 15 meshes for the light scene 6.1 → 2.2–2.5 s).
  :func:`anatomy_meshes` caches the result on disk.
* :class:`BoneMesher`: the surface of the *remaining drillable material* of a
  :class:`~console.drilling.volume.DrillVolume`, in display chunks that are re-meshed as
  the drill removes material, and the surface of the *damaged* critical voxels (shown in
  red where the drill damaged them).

Frames, shapes and units
------------------------
Every :class:`Mesh` has ``vertices`` (N, 3) float32 in the ``image`` frame (LPS, mm, the
frame of ``Segmentation.T_image_ijk``) and ``faces`` (M, 3) int32, counter-clockwise seen
from outside: normals point out of the structure (the winding is flipped when
``T_image_ijk`` has a negative determinant, so this holds for RAS files permuted to LPS and
for oblique grids too). Vertices of the level-0.5 surface of a binary mask lie on the
midpoints of the grid edges between an inside and an outside voxel centre.

The bone chunks: GIL and cracks
-------------------------------
The viewer calls :meth:`BoneMesher.update` at a few Hz while the 1 kHz control loop runs in
another thread of the same process. ``skimage``'s marching cubes holds the GIL for the whole
call (measured: ~5 ms for a 65³ chunk, so the loop would miss ticks), so the bone uses a
small marching-cubes kernel of its own (``_mesh_region``, numba ``nogil``) on the drill
volume's state bits. Its case table is generated below from one rule for the ambiguous
faces (the two inside corners of a face are always separated), which depends only on the
face's four corners: two cells sharing a face cut it identically, so the surface is
watertight with no topology tables copied from elsewhere.

Display chunk ``(a, b, c)`` owns voxels ``[a·D, (a+1)·D)`` (likewise j, k; ``D`` =
``chunk_voxels``) and is meshed with one voxel of overlap on its upper sides, so every
marching-cubes cell (between 2×2×2 voxel centres) belongs to exactly one chunk; zeros are
padded only beyond the volume's border. Neighbouring chunks therefore share their boundary
vertices exactly and join without cracks. A change to a voxel on a chunk's lower boundary
plane also changes the cells of the chunk below, so dirty drill chunks on a display chunk's
lower boundary mark that neighbour too.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from console.anatomy.sdf import cache_dir
from console.anatomy.segmentation import Segmentation

DEFAULT_MAX_FACES = 100_000  # per segment (browser budget)
DEFAULT_MAX_FACES_TOTAL = 300_000  # all anatomy meshes together
DEFAULT_SMOOTH_ITERATIONS = 10  # Taubin iterations for the anatomy meshes (0: none)
DEFAULT_CHUNK_VOXELS = 64  # display chunk edge: 512³ → 8³ = 512 chunks at most
DAMAGE_COLOR = (0.9, 0.1, 0.1)
BONE_COLOR = (0.945098, 0.929412, 0.862745)  # Slicer's bone colour, when none is given
MESH_CACHE_VERSION = 3
#: Marching cubes' faces (estimated before meshing) above which a segment is meshed on blocks
#: of 2³ or 4³ voxels (any voxel set → block set): a real CT's largest segments give ~10 M
#: faces at 0.1 mm, which took ~50 s to mesh, smooth and decimate to the browser's budget.
RAW_FACES_LIMIT = 600_000
MAX_SEGMENT_STEP = 4
#: Raw faces per face kept after decimation, at most (:func:`raw_faces_limit`): quadric
#: decimation from 100× as many faces keeps the shape; the rest of the raw faces only cost.
RAW_PER_KEPT_FACE = 100
#: Marching cubes' faces per boundary voxel (a set voxel with an unset face neighbour):
#: measured 1.7–2.1 on jhu_011's 16 segments (0.1 mm), 3.6 on its largest.
FACES_PER_BOUNDARY_VOXEL = 3.6

ChunkKey = tuple[int, int, int]


# ====================================================================== the mesh type
@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in the image frame.

    Attributes:
        vertices: (N, 3) float32, image frame (LPS mm).
        faces: (M, 3) int32 vertex indices, counter-clockwise seen from outside.
        color: RGB in 0..1.
        name: what it shows (segment name, or ``"bone/a_b_c"`` for a chunk).
    """

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float]
    name: str

    @classmethod
    def empty(cls, name: str, color=(1.0, 1.0, 1.0)) -> Mesh:
        """A mesh with no vertices and no faces (a chunk whose surface vanished)."""
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                   _rgb(color), name)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.n_faces == 0

    def signed_volume_mm3(self, origin=(0.0, 0.0, 0.0)) -> float:
        """Σ over faces of the tetrahedron (origin, face) volume (mm³).

        For a closed, outward-wound surface: its enclosed volume (positive), independent of
        ``origin``. For an open piece (one chunk) it depends on ``origin``; the pieces of a
        closed surface still add up to its volume when all use the same origin.
        """
        if self.is_empty:
            return 0.0
        v = self.vertices.astype(np.float64) - np.asarray(origin, np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def to_trimesh(self, process: bool = True):
        """A ``trimesh.Trimesh`` of this mesh (``process`` merges duplicate vertices)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=process)


def concatenate(meshes, name: str, color) -> Mesh:
    """One mesh holding all faces of ``meshes`` (vertices not merged)."""
    meshes = [m for m in meshes if not m.is_empty]
    if not meshes:
        return Mesh.empty(name, color)
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
    faces = np.concatenate([m.faces + np.int32(o) for m, o in zip(meshes, offsets, strict=True)])
    verts = np.concatenate([m.vertices for m in meshes])
    return Mesh(verts, faces.astype(np.int32, copy=False), _rgb(color), name)


def _rgb(color) -> tuple[float, float, float]:
    return tuple(float(c) for c in color)  # type: ignore[return-value]


# ====================================================================== segments
def segment_mesh(seg: Segmentation, name: str, max_faces: int | None = DEFAULT_MAX_FACES,
                 smooth: int = DEFAULT_SMOOTH_ITERATIONS) -> Mesh:
    """The closed surface of segment ``name`` (image frame, outward winding).

    Args:
        seg: the segmentation (any affine ``T_image_ijk``, oblique and mirrored included).
        name: the segment (KeyError listing the names if absent).
        max_faces: decimate to at most this many faces (None: keep all).
        smooth: Taubin smoothing iterations before decimation (0: none).

    Raises ValueError naming the segment when it has no voxels: asking for the surface of
    nothing is a caller's mistake (loaders drop empty segments; :func:`anatomy_meshes`
    skips them).
    """
    stats = {s.name: s for s in seg.stats()}
    seg.segment(name)  # KeyError with the names
    mesh = _raw_segment_mesh(seg, name, stats[name].bbox_ijk, smooth)
    return decimate(mesh, max_faces) if max_faces is not None else mesh


def _raw_segment_mesh(seg: Segmentation, name: str, bbox_ijk, smooth: int,
                      raw_limit: int | None = None) -> Mesh:
    """Marching cubes on the padded bounding box of ``name``, smoothed, not decimated.

    A segment whose surface would have more than ``raw_limit`` faces (default
    :data:`RAW_FACES_LIMIT`) is meshed on blocks of ``step``³ voxels (:func:`segment_step`),
    as the bone is (``BoneMesher``'s ``step``): a block is set when any of its voxels is, so
    thin walls and nerves stay, and the surface lies up to ``step − 1`` voxels outwards (the
    safe side for the eye); the face budget it is decimated to is far below the faces it had
    anyway.

    The mask comes in the layer's memory order (Fortran for NRRD files); every pass here
    runs on its C-ordered transpose instead of a copy (a real CT's whole-grid segment: two
    124 MB copies and 1.5 s), and the transposition is undone on the vertices.
    """
    from skimage.measure import marching_cubes

    if bbox_ijk is None:
        raise ValueError(f"segment {name!r} of {seg.source or 'segmentation'} is empty: "
                         "no surface to mesh")
    mask, origin = _padded_mask(seg, name, bbox_ijk)
    swapped = not mask.flags.c_contiguous and mask.flags.f_contiguous
    work = mask.T if swapped else np.ascontiguousarray(mask)  # C-ordered either way
    step = segment_step(work, raw_limit)
    if step > 1:
        work = _block_max(work, step)
    verts, faces, _, _ = marching_cubes(work.astype(np.float32), level=0.5)
    if swapped:  # back to (i, j, k); swapping two axes reverses every winding
        verts = verts[:, ::-1]
    faces = _outward(faces.astype(np.int32), seg.T_image_ijk, _skimage_flips() != swapped)
    if step > 1:  # block b (after its one-block zero pad) is centred on voxel s·(b−1) + (s−1)/2
        verts = (verts.astype(np.float64) - 1.0) * step + 0.5 * (step - 1)
    verts_image = _ijk_to_image(verts.astype(np.float64) + origin, seg.T_image_ijk)
    if smooth > 0:
        verts_image = _taubin(verts_image, faces, smooth)
    return Mesh(verts_image.astype(np.float32), faces, _rgb(seg.segment(name).color), name)


def _padded_mask(seg: Segmentation, name: str, bbox_ijk) -> tuple[np.ndarray, np.ndarray]:
    """Mask of ``name`` on its bounding box grown by one voxel, zeros beyond the grid.

    Returns the mask and the ijk index (3,) of its voxel (0, 0, 0).
    """
    lo = np.asarray(bbox_ijk[0]) - 1
    hi = np.asarray(bbox_ijk[1]) + 2  # exclusive
    shape = np.asarray(seg.shape)
    a, b = np.maximum(lo, 0), np.minimum(hi, shape)
    box = tuple(slice(int(x), int(y)) for x, y in zip(a, b, strict=True))
    mask = seg.mask(name, box)
    pad = [(int(x), int(y)) for x, y in zip(a - lo, hi - b, strict=True)]
    if any(p != (0, 0) for p in pad):
        mask = np.pad(mask, pad)
    return mask, lo.astype(np.float64)


def segment_step(mask: np.ndarray, raw_limit: int | None = None) -> int:
    """The block edge (1, 2 or 4 voxels) a padded segment mask is meshed on: the smallest whose
    estimated faces (:data:`FACES_PER_BOUNDARY_VOXEL`, over ``step``²) are within
    ``raw_limit`` (default :data:`RAW_FACES_LIMIT`), at most :data:`MAX_SEGMENT_STEP`.
    The count is the same for the mask's transpose (pass whichever is C-ordered)."""
    limit = RAW_FACES_LIMIT if raw_limit is None else raw_limit
    if FACES_PER_BOUNDARY_VOXEL * mask.size <= limit:
        return 1  # a box this small cannot hold that many boundary voxels: no pass over it
    faces = FACES_PER_BOUNDARY_VOXEL * _boundary_voxels(np.ascontiguousarray(mask,
                                                                              dtype=np.bool_))
    step = 1
    while step < MAX_SEGMENT_STEP and faces / step**2 > limit:
        step *= 2
    return step


def raw_faces_limit(max_faces_total: int | None, n_meshes: int) -> int:
    """The raw faces a segment may have before it is meshed on blocks, for a build of
    ``n_meshes`` decimated to ``max_faces_total`` together: :data:`RAW_PER_KEPT_FACE` times
    an equal share, at most :data:`RAW_FACES_LIMIT`. The light scene's 30 000 faces over 15
    meshes (2 000 each) need no 600 000-face surfaces: their decimation was most of a real
    CT's mesh time (jhu_011's Mandible: 531 k faces, 1.35 s to decimate)."""
    if max_faces_total is None or n_meshes <= 0:
        return RAW_FACES_LIMIT
    share = max_faces_total / n_meshes
    return int(min(RAW_FACES_LIMIT, max(RAW_PER_KEPT_FACE * share, 1)))


@njit(cache=True, nogil=True, parallel=True)
def _boundary_voxels(mask):
    """The set voxels with an unset 6-neighbour (voxels beyond the array count as unset)."""
    ni, nj, nk = mask.shape
    per_plane = np.zeros(ni, np.int64)
    for i in prange(ni):
        n = 0
        for j in range(nj):
            for k in range(nk):
                if not mask[i, j, k]:
                    continue
                if (i == 0 or i == ni - 1 or j == 0 or j == nj - 1 or k == 0 or k == nk - 1
                        or not mask[i - 1, j, k] or not mask[i + 1, j, k]
                        or not mask[i, j - 1, k] or not mask[i, j + 1, k]
                        or not mask[i, j, k - 1] or not mask[i, j, k + 1]):
                    n += 1
        per_plane[i] = n
    return per_plane.sum()


@njit(cache=True, nogil=True, parallel=True)
def _block_max(mask, step):
    """(I, J, K) bool → (I', J', K') uint8 blocks of ``step``³ voxels, set when any voxel is,
    with one unset block around (marching cubes closes the surface on it); a partial block
    at the upper ends counts the voxels it has. One pass, the block planes on the cores."""
    ni, nj, nk = mask.shape
    a, b, c = -(-ni // step), -(-nj // step), -(-nk // step)
    out = np.zeros((a + 2, b + 2, c + 2), np.uint8)
    for p in prange(a):
        for i in range(p * step, min((p + 1) * step, ni)):
            for j in range(nj):
                q = j // step + 1
                for k in range(nk):
                    if mask[i, j, k]:
                        out[p + 1, q, k // step + 1] = 1
    return out


def _ijk_to_image(ijk: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N, 3) index coordinates → (N, 3) float64 image mm through the 4×4 ``T``."""
    return ijk @ T[:3, :3].T + T[:3, 3]


def _outward(faces: np.ndarray, T: np.ndarray, flips: bool) -> np.ndarray:
    """Faces wound outward in the image frame, from faces of a known index-space winding.

    ``flips``: the index-space faces are wound inward. A mirroring ``T`` (det < 0) reverses
    every winding once more.
    """
    if flips != (np.linalg.det(T[:3, :3]) < 0):
        faces = faces[:, [0, 2, 1]]
    return np.ascontiguousarray(faces, dtype=np.int32)


def _taubin(verts: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """Taubin λ|μ smoothing (shrink-free), uniform weights; (N, 3) float64 → (N, 3)."""
    import scipy.sparse as sp

    n = len(verts)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # an edge shared by two faces appears twice: weight it once
    deg = np.asarray(adj.sum(axis=1)).ravel()
    W = sp.diags(1.0 / np.maximum(deg, 1.0)) @ adj
    v = verts.copy()
    for _ in range(iterations):
        v += 0.5 * (W @ v - v)
        v += -0.53 * (W @ v - v)
    return v


def decimate(mesh: Mesh, max_faces: int) -> Mesh:
    """Quadric decimation (``fast_simplification``) to at most ``max_faces`` faces.

    The winding is kept. A mesh already within the budget is returned as it is.
    """
    if max_faces < 4:
        raise ValueError(f"max_faces must be at least 4, got {max_faces}")
    if mesh.n_faces <= max_faces:
        return mesh
    import fast_simplification

    v, f = mesh.vertices.astype(np.float64), mesh.faces
    target = max_faces
    for _ in range(4):  # the simplifier stops near the target: tighten until under it
        v, f = fast_simplification.simplify(v, f, target_count=target)
        if len(f) <= max_faces:
            break
        target = max(4, int(target * max_faces / len(f)) - 1)
    v, f = _drop_unused(v, np.asarray(f))
    return Mesh(v.astype(np.float32), f.astype(np.int32), mesh.color, mesh.name)


def _drop_unused(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if used.all():
        return v, f
    remap = np.cumsum(used) - 1
    return v[used], remap[f]


def _budgets(raw_faces: list[int], total: int | None) -> list[int]:
    """Face budget per mesh: water-filling, so small meshes keep all their faces.

    Every mesh gets ``min(raw, share)`` where ``share`` is the largest equal share the total
    allows after the smaller meshes took what they have.
    """
    if total is None or sum(raw_faces) <= total:
        return list(raw_faces)
    out = [0] * len(raw_faces)
    left, n_left = total, len(raw_faces)
    for i in sorted(range(len(raw_faces)), key=lambda i: raw_faces[i]):
        share = left // n_left
        out[i] = min(raw_faces[i], max(share, 4))
        left -= out[i]
        n_left -= 1
    return out


# ====================================================================== cached anatomy
def mesh_cache_dir() -> Path:
    """``$VFCONSOLE_CACHE/meshes`` (beside the SDF cache, ``sdf.cache_dir()``)."""
    return cache_dir().parent / "meshes"


def mesh_cache_key(seg_hash: str, names: list[str], max_faces_total: int | None,
                   smooth: int) -> str:
    """Hex key of one anatomy-mesh build: the segmentation's content and the parameters."""
    h = hashlib.blake2b(digest_size=20)
    h.update(json.dumps([MESH_CACHE_VERSION, seg_hash, list(names), max_faces_total,
                         int(smooth)]).encode())
    return h.hexdigest()


def anatomy_meshes(seg: Segmentation, names: list[str] | None = None,
                   max_faces_total: int | None = DEFAULT_MAX_FACES_TOTAL,
                   smooth: int = DEFAULT_SMOOTH_ITERATIONS, use_cache: bool = True,
                   cache: Path | None = None, seg_hash: str | None = None) -> list[Mesh]:
    """The meshes of ``names`` (default: the critical, non-drillable segments), cached.

    See :func:`load_or_build_meshes`; this returns the meshes only.
    """
    return load_or_build_meshes(seg, names, max_faces_total, smooth, use_cache, cache,
                                seg_hash)[0]


def load_or_build_meshes(seg: Segmentation, names: list[str] | None = None,
                         max_faces_total: int | None = DEFAULT_MAX_FACES_TOTAL,
                         smooth: int = DEFAULT_SMOOTH_ITERATIONS, use_cache: bool = True,
                         cache: Path | None = None,
                         seg_hash: str | None = None) -> tuple[list[Mesh], bool]:
    """Anatomy meshes from the disk cache, or built and cached. Returns (meshes, from_cache).

    ``names`` default to ``seg.critical_names()`` (the bone is :class:`BoneMesher`'s);
    empty segments among the defaults are skipped, a named empty one raises ValueError.
    The faces are shared out over the meshes by :func:`_budgets` (``max_faces_total``).
    The cache file ``<cache or mesh_cache_dir()>/<key>.npz`` is keyed like the SDF cache by
    ``seg.content_hash()`` (pass ``seg_hash`` when you have it) and the parameters; colours
    are not in the key and come from ``seg`` on load. A file that is unreadable or does not
    match is rebuilt.
    """
    stats = {s.name: s for s in seg.stats()}
    if names is None:
        names = [n for n in seg.critical_names() if stats[n].voxels > 0]
    for n in names:
        seg.segment(n)
    names = list(names)
    colors = {n: _rgb(seg.segment(n).color) for n in names}
    path = None
    if use_cache:
        key = mesh_cache_key(seg_hash or seg.content_hash(), names, max_faces_total, smooth)
        path = (cache or mesh_cache_dir()) / f"{key}.npz"
        loaded = _load_cached(path, names, colors)
        if loaded is not None:
            return loaded, True
    limit = raw_faces_limit(max_faces_total, len(names))
    raw = [_raw_segment_mesh(seg, n, stats[n].bbox_ijk, smooth, limit) for n in names]
    budgets = _budgets([m.n_faces for m in raw], max_faces_total)
    meshes = [decimate(m, b) for m, b in zip(raw, budgets, strict=True)]
    if path is not None:
        _save_cached(path, meshes)
    return meshes, False


def _save_cached(path: Path, meshes: list[Mesh]) -> None:
    """Write atomically (temporary file, then rename): a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"meta": np.array(json.dumps({"version": MESH_CACHE_VERSION,
                                           "names": [m.name for m in meshes]}))}
    for i, m in enumerate(meshes):
        arrays[f"v{i}"] = m.vertices
        arrays[f"f{i}"] = m.faces
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    try:
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)  # another process cached it first; ours is equal


def _load_cached(path: Path, names: list[str], colors: dict) -> list[Mesh] | None:
    """The cached meshes, or None when the file is absent, unreadable or inconsistent.

    The zip members' CRCs catch flipped bits; the checks below catch a file that reads but
    does not hold what was asked (other names, wrong shapes, indices out of range).
    """
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("version") != MESH_CACHE_VERSION or meta.get("names") != names:
                return None
            out = []
            for i, n in enumerate(names):
                v, f = z[f"v{i}"], z[f"f{i}"]
                if not _valid_arrays(v, f):
                    return None
                out.append(Mesh(v, f, colors[n], n))
            return out
    except Exception:  # noqa: BLE001 - any failure to read means: rebuild, never trust
        return None


def _valid_arrays(v: np.ndarray, f: np.ndarray) -> bool:
    return (v.dtype == np.float32 and v.ndim == 2 and v.shape[1] == 3
            and f.dtype == np.int32 and f.ndim == 2 and f.shape[1] == 3
            and bool(np.isfinite(v).all())
            and (f.size == 0 or (int(f.min()) >= 0 and int(f.max()) < len(v))))


# ====================================================================== marching-cubes table
# Cube corner c = x + 2y + 4z at (x, y, z) ∈ {0, 1}³. Edge e = 4·axis + u + 2v runs along
# ``axis`` with the other two axes (in increasing order) at (u, v).
def _edge_corners(e: int) -> tuple[int, int]:
    axis, u, v = e // 4, e % 2, (e // 2) % 2
    others = [a for a in range(3) if a != axis]
    pos = [0, 0, 0]
    pos[others[0]], pos[others[1]] = u, v
    c0 = pos[0] + 2 * pos[1] + 4 * pos[2]
    return c0, c0 + (1 << axis)


def _corner_pos(c: int) -> np.ndarray:
    return np.array([c & 1, (c >> 1) & 1, (c >> 2) & 1], float)


def _face_segments(case: int) -> list[tuple[int, int]]:
    """The surface's segments on the cube's six faces, as pairs of crossed edges.

    On a face whose two inside corners are diagonal (ambiguous), each inside corner is cut
    off on its own: the rule reads only the face's corners, so both cells sharing the face
    agree (no cracks).
    """
    inside = [(case >> c) & 1 for c in range(8)]
    edges = [_edge_corners(e) for e in range(12)]
    segs = []
    for axis in range(3):
        for side in (0, 1):
            on_face = [e for e in range(12) if e // 4 != axis
                       and _corner_pos(edges[e][0])[axis] == side]
            crossed = [e for e in on_face if inside[edges[e][0]] != inside[edges[e][1]]]
            if len(crossed) == 2:
                segs.append((crossed[0], crossed[1]))
            elif len(crossed) == 4:
                corners = {c for e in on_face for c in edges[e] if inside[c]}
                for c in corners:
                    a, b = (e for e in on_face if c in edges[e])
                    segs.append((a, b))
    return segs


def _loops(segs: list[tuple[int, int]]) -> list[list[int]]:
    """Cycles of crossed edges (every crossed edge lies on exactly two segments)."""
    nbr: dict[int, list[int]] = {}
    for a, b in segs:
        nbr.setdefault(a, []).append(b)
        nbr.setdefault(b, []).append(a)
    seen: set[int] = set()
    loops = []
    for start in nbr:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            nxt = nbr[cur][0] if nbr[cur][0] != prev else nbr[cur][1]
            if nxt == start:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, cur = cur, nxt
        loops.append(loop)
    return loops


def _case_triangles(case: int) -> list[tuple[int, int, int]]:
    """Triangles (edge ids) of one case, wound so their normals point from inside to out."""
    edges = [_edge_corners(e) for e in range(12)]
    mid = [(_corner_pos(a) + _corner_pos(b)) / 2 for a, b in edges]
    tris = []
    for loop in _loops(_face_segments(case)):
        pts = np.array([mid[e] for e in loop])
        normal = np.cross(pts - pts.mean(0), np.roll(pts, -1, 0) - pts.mean(0)).sum(0)
        outward = sum(_corner_pos(edges[e][0]) - _corner_pos(edges[e][1])
                      if (case >> edges[e][1]) & 1 else
                      _corner_pos(edges[e][1]) - _corner_pos(edges[e][0]) for e in loop)
        if normal @ outward < 0:
            loop = loop[::-1]
        tris += [(loop[a], loop[b], loop[c]) for a, b, c in _best_triangulation(loop, mid)]
    return tris


def _triangulations(idx: tuple[int, ...]):
    """All triangulations of the convex polygon ``idx`` (tuples of index triples)."""
    if len(idx) < 3:
        yield ()
        return
    a, b = idx[0], idx[-1]
    for m in range(1, len(idx) - 1):  # the triangle on edge (a, b) has apex idx[m]
        for left in _triangulations(idx[:m + 1]):
            for right in _triangulations(idx[m:]):
                yield left + right + ((a, idx[m], b),)


def _best_triangulation(loop: list[int], mid: list[np.ndarray]) -> tuple:
    """The loop's triangulation with no diagonal inside a cube face, shortest diagonals.

    A diagonal between two crossed edges of one (ambiguous) face would lie in that face,
    where the neighbouring cell may draw the same diagonal: four triangles on one edge.
    """
    edges = [_edge_corners(e) for e in range(12)]
    n = len(loop)

    def in_face(e1: int, e2: int) -> bool:
        p = np.array([_corner_pos(c) for c in (*edges[e1], *edges[e2])])
        return bool(np.any(np.all(p == p[0], axis=0)))

    best, best_score = None, None
    for tri in _triangulations(tuple(range(n))):
        diag = {tuple(sorted(d)) for t in tri for d in ((t[0], t[1]), (t[1], t[2]),
                                                         (t[0], t[2]))}
        diag = [d for d in diag if (d[1] - d[0]) % n not in (1, n - 1)]
        score = (sum(in_face(loop[a], loop[b]) for a, b in diag),
                 sum(float(np.linalg.norm(mid[loop[a]] - mid[loop[b]])) for a, b in diag))
        if best_score is None or score < best_score:
            best, best_score = tri, score
    if best_score is not None and best_score[0]:
        raise AssertionError(f"loop {loop}: every triangulation has an in-face diagonal")
    return best


@functools.cache
def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(256,) triangle counts, (256, T, 3) edge ids per triangle, (12, 4) edge geometry.

    Built once, on first use (~0.1 s). Edge geometry rows: axis, then the ijk offset of
    the edge's lower corner in the cell.
    """
    per_case = [_case_triangles(c) for c in range(256)]
    t_max = max(len(t) for t in per_case)
    counts = np.array([len(t) for t in per_case], np.int64)
    tris = np.full((256, t_max, 3), -1, np.int64)
    for c, t in enumerate(per_case):
        if t:
            tris[c, :len(t)] = t
    geom = np.zeros((12, 4), np.int64)
    for e in range(12):
        c0, _ = _edge_corners(e)
        geom[e, 0] = e // 4
        geom[e, 1:] = _corner_pos(c0).astype(np.int64)
    return counts, tris, geom



@functools.cache
def _skimage_flips() -> bool:
    """Whether skimage's faces are wound inward in index space (checked on one voxel)."""
    from skimage.measure import marching_cubes

    cube = np.zeros((3, 3, 3), np.float32)
    cube[1, 1, 1] = 1.0
    v, f, _, _ = marching_cubes(cube, 0.5)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a - 1, np.cross(b - 1, c - 1)).sum()) < 0


# ====================================================================== bone kernel
@njit(cache=True, nogil=True)
def _mesh_region(state, crit, bit, anatomy, g0, g1, step, T, flip, tri_count, tri_edges,
                 edge_geom):
    """Level-0.5 surface of ``(state & bit) != 0`` (and ``crit == anatomy`` if > 0).

    Works on the grid of *display voxels*: blocks of ``step``³ voxels, a display voxel
    being set when any voxel of its block is (so thin walls never vanish; the surface grows
    by up to ``step − 1`` voxels). Reads display voxels ``g0 .. g1 - 1`` ((3,) int64 each;
    outside the grid they read as 0) once into a local copy, so a concurrent writer can
    only make the surface of a mixed-time state, never an inconsistent mesh. Meshes the
    cells whose lower corner is in ``g0 .. g1 - 2``. Returns vertices (N, 3) float32
    through ``T`` (3×4, voxel index → image mm) and faces (M, 3) int32, wound outward in
    index space (reversed when ``flip``).
    """
    a, b, c = g1[0] - g0[0], g1[1] - g0[1], g1[2] - g0[2]
    ni, nj, nk = state.shape
    vals = np.zeros((a, b, c), np.uint8)
    if step == 1:  # the common case, 3× faster than the block loop
        for i in range(max(0, -g0[0]), min(a, ni - g0[0])):
            for j in range(max(0, -g0[1]), min(b, nj - g0[1])):
                for k in range(max(0, -g0[2]), min(c, nk - g0[2])):
                    v = state[g0[0] + i, g0[1] + j, g0[2] + k] & bit
                    if v and anatomy != 0:
                        v = crit[g0[0] + i, g0[1] + j, g0[2] + k] == anatomy
                    vals[i, j, k] = 1 if v else 0
    else:
        for i in range(a):
            for j in range(b):
                for k in range(c):
                    vals[i, j, k] = _block_any(state, crit, bit, anatomy, (g0[0] + i) * step,
                                               (g0[1] + j) * step, (g0[2] + k) * step, step,
                                               ni, nj, nk)
    # Pass 1: cases, triangle count, one vertex per crossed grid edge (numbered on first use).
    cases = np.zeros((max(a - 1, 0), max(b - 1, 0), max(c - 1, 0)), np.uint8)
    vid = np.full((3, a, b, c), -1, np.int32)
    keys = np.empty((3 * a * b * c, 4), np.int64)
    nv = 0
    nt = 0
    for i in range(a - 1):
        for j in range(b - 1):
            for k in range(c - 1):
                cs = (vals[i, j, k] | vals[i + 1, j, k] << 1 | vals[i, j + 1, k] << 2
                      | vals[i + 1, j + 1, k] << 3 | vals[i, j, k + 1] << 4
                      | vals[i + 1, j, k + 1] << 5 | vals[i, j + 1, k + 1] << 6
                      | vals[i + 1, j + 1, k + 1] << 7)
                cases[i, j, k] = cs
                if cs == 0 or cs == 255:
                    continue
                nt += tri_count[cs]
                for t in range(tri_count[cs]):
                    for m in range(3):
                        e = tri_edges[cs, t, m]
                        ax = edge_geom[e, 0]
                        ei, ej, ek = i + edge_geom[e, 1], j + edge_geom[e, 2], k + edge_geom[e, 3]
                        if vid[ax, ei, ej, ek] < 0:
                            vid[ax, ei, ej, ek] = nv
                            keys[nv, 0], keys[nv, 1], keys[nv, 2], keys[nv, 3] = ax, ei, ej, ek
                            nv += 1
    verts = np.empty((nv, 3), np.float32)
    for n in range(nv):
        # Display voxel p is centred on voxel index step·p + (step − 1)/2.
        half = 0.5 * (step - 1)
        p0 = (keys[n, 1] + g0[0] + (0.5 if keys[n, 0] == 0 else 0.0)) * step + half
        p1 = (keys[n, 2] + g0[1] + (0.5 if keys[n, 0] == 1 else 0.0)) * step + half
        p2 = (keys[n, 3] + g0[2] + (0.5 if keys[n, 0] == 2 else 0.0)) * step + half
        for r in range(3):
            verts[n, r] = T[r, 0] * p0 + T[r, 1] * p1 + T[r, 2] * p2 + T[r, 3]
    # Pass 2: faces from the stored cases (not re-read: the counts stay exact).
    faces = np.empty((nt, 3), np.int32)
    f = 0
    for i in range(a - 1):
        for j in range(b - 1):
            for k in range(c - 1):
                cs = cases[i, j, k]
                if cs == 0 or cs == 255:
                    continue
                for t in range(tri_count[cs]):
                    for m in range(3):
                        e = tri_edges[cs, t, m]
                        mm = m if not flip or m == 0 else 3 - m
                        faces[f, mm] = vid[edge_geom[e, 0], i + edge_geom[e, 1],
                                           j + edge_geom[e, 2], k + edge_geom[e, 3]]
                    f += 1
    return verts, faces


@njit(cache=True, nogil=True)
def _block_any(state, crit, bit, anatomy, i0, j0, k0, step, ni, nj, nk):
    """1 when any voxel of the block at (i0, j0, k0) (clipped to the grid) is set."""
    for i in range(max(i0, 0), min(i0 + step, ni)):
        for j in range(max(j0, 0), min(j0 + step, nj)):
            for k in range(max(k0, 0), min(k0 + step, nk)):
                if state[i, j, k] & bit and (anatomy == 0 or crit[i, j, k] == anatomy):
                    return 1
    return 0


def mask_surface(mask: np.ndarray, T_image_ijk: np.ndarray, name: str = "",
                 color=(1.0, 1.0, 1.0)) -> Mesh:
    """Level-0.5 surface of a boolean (I, J, K) mask with a zero border, by the bone kernel.

    Vertices through ``T_image_ijk`` (image mm), outward winding. For tests and one-off
    masks; :class:`BoneMesher` calls the kernel on the drill state directly.
    """
    state = np.ascontiguousarray(mask, dtype=np.uint8)
    g0 = np.full(3, -1, np.int64)
    g1 = np.asarray(state.shape, np.int64) + 1
    T = np.asarray(T_image_ijk, np.float64)
    v, f = _mesh_region(state, state, np.uint8(1), 0, g0, g1, 1, np.ascontiguousarray(T[:3]),
                        bool(np.linalg.det(T[:3, :3]) < 0), *_tables())
    return Mesh(v, f, _rgb(color), name)


# ====================================================================== bone chunks
class MeshChanges(NamedTuple):
    """What :meth:`BoneMesher.update` returns: changed chunks of bone and of damage.

    Both map a display chunk key ``(a, b, c)`` to its new mesh; an empty :class:`Mesh`
    means the chunk's surface vanished (remove it from the scene).
    """

    bone: dict[ChunkKey, Mesh]
    damage: dict[ChunkKey, Mesh]


class BoneMesher:
    """Chunked surfaces of a drill volume's remaining material and of its damage.

    Args:
        volume: the :class:`~console.drilling.volume.DrillVolume` (read only).
        chunk_voxels: display chunk edge in voxels, a multiple of ``volume.chunk_size``
            (default 64: a 512³ grid has at most 512 chunks).
        color: bone colour (use :func:`bone_color` for the segmentation's).
        damage_color: colour of the damage meshes.
        step: mesh blocks of ``step``³ voxels (any voxel set → block set) for big volumes:
            about ``step``² fewer faces, surfaces up to ``step − 1`` voxels outwards, thin
            walls kept. At most the drill chunk size, dividing ``chunk_voxels``.

    Threads: the meshing kernel releases the GIL, so the control loop keeps running while
    a chunk is meshed. ``DrillVolume.take_dirty_chunks`` must be called by the volume's
    owner (the loop); hand its result to :meth:`update` (``dirty_chunks``). Called without
    it, :meth:`update` takes them itself (single-threaded use: tests, trials).
    """

    def __init__(self, volume, chunk_voxels: int = DEFAULT_CHUNK_VOXELS,
                 color=BONE_COLOR, damage_color=DAMAGE_COLOR, step: int = 1) -> None:
        c = volume.chunk_size
        if chunk_voxels < c or chunk_voxels % c:
            raise ValueError(f"chunk_voxels {chunk_voxels} must be a positive multiple of the "
                             f"drill's chunk size {c}")
        if not (1 <= step <= c and chunk_voxels % step == 0):
            raise ValueError(f"step {step} must divide chunk_voxels {chunk_voxels} and be at "
                             f"most the drill's chunk size {c}")
        self.volume = volume
        self.chunk_voxels = int(chunk_voxels)
        self.step = int(step)
        self.color = _rgb(color)
        self.damage_color = _rgb(damage_color)
        self.grid_shape: tuple[int, int, int] = tuple(  # type: ignore[assignment]
            -(-n // self.chunk_voxels) for n in volume.shape)
        self._ratio = self.chunk_voxels // c
        T = np.asarray(volume.T_image_ijk, np.float64)
        self._T = np.ascontiguousarray(T[:3])
        self._flip = bool(np.linalg.det(T[:3, :3]) < 0)
        self._damage_keys: set[ChunkKey] = set()

    # ---------------------------------------------------------------- geometry
    def keys(self) -> list[ChunkKey]:
        """All display chunk keys, C order."""
        return [tuple(int(x) for x in k) for k in np.ndindex(*self.grid_shape)]  # type: ignore

    def chunk_slices(self, key: ChunkKey) -> tuple[slice, slice, slice]:
        """The ijk slices of the voxels chunk ``key`` owns (clipped to the grid)."""
        D = self.chunk_voxels
        return tuple(slice(k * D, min((k + 1) * D, n))  # type: ignore[return-value]
                     for k, n in zip(key, self.volume.shape, strict=True))

    def _region(self, key: ChunkKey) -> tuple[np.ndarray, np.ndarray]:
        """Display voxels (``step``³ blocks) read for chunk ``key``: its own plus one on the
        upper sides (and one virtual zero voxel below index 0); see the module docstring."""
        D, s = self.chunk_voxels // self.step, self.step
        g0 = np.array([k * D - (1 if k == 0 else 0) for k in key], np.int64)
        g1 = np.array([min((k + 1) * D, -(-n // s)) + 1
                       for k, n in zip(key, self.volume.shape, strict=True)], np.int64)
        return g0, g1

    def display_chunks(self, drill_chunks: np.ndarray) -> list[ChunkKey]:
        """Display chunks whose surface a change in the (N, 3) drill chunks can change.

        A drill chunk at the low end of its display chunk along an axis also touches the
        display chunk below along that axis (whose one-voxel overlap it is), and so the
        corner combinations.
        """
        out: set[ChunkKey] = set()
        for ch in np.asarray(drill_chunks, np.int64).reshape(-1, 3):
            base = ch // self._ratio
            low = (ch % self._ratio == 0) & (base > 0)
            for di in (0, 1) if low[0] else (0,):
                for dj in (0, 1) if low[1] else (0,):
                    for dk in (0, 1) if low[2] else (0,):
                        out.add((int(base[0] - di), int(base[1] - dj), int(base[2] - dk)))
        return sorted(out)

    # ---------------------------------------------------------------- meshing
    def chunk_mesh(self, key: ChunkKey) -> Mesh:
        """The remaining material's surface in chunk ``key`` (empty Mesh when none)."""
        return self._mesh(key, 1, 0, f"bone/{key[0]}_{key[1]}_{key[2]}", self.color)

    def damage_chunk_mesh(self, key: ChunkKey, name: str | None = None) -> Mesh:
        """Surface of the damaged critical voxels (of anatomy ``name``, or all) in ``key``."""
        anatomy = 0 if name is None else self.volume.index(name) + 1
        return self._mesh(key, 8, anatomy, f"damage/{key[0]}_{key[1]}_{key[2]}",
                          self.damage_color)

    def _mesh(self, key: ChunkKey, bit: int, anatomy: int, name: str, color) -> Mesh:
        g0, g1 = self._region(key)
        v, f = _mesh_region(self.volume.state, self.volume.critical_index, np.uint8(bit),
                            anatomy, g0, g1, self.step, self._T, self._flip, *_tables())
        return Mesh(v, f, color, name)

    def initial(self, clear_dirty: bool = True) -> MeshChanges:
        """Every non-empty chunk of bone and of damage.

        ``clear_dirty``: first take (and drop) the volume's dirty chunks, which this
        meshes anyway; only where this thread owns the volume (else pass False and let the
        owner's next hand-over re-mesh them, harmlessly).
        """
        if clear_dirty:
            self.volume.take_dirty_chunks()
        bone, damage = {}, {}
        any_damage = sum(self.volume.damage_voxels().values()) > 0
        self._damage_keys.clear()
        for key in self.keys():
            m = self.chunk_mesh(key)
            if not m.is_empty:
                bone[key] = m
            if any_damage:
                d = self.damage_chunk_mesh(key)
                if not d.is_empty:
                    damage[key] = d
                    self._damage_keys.add(key)
        return MeshChanges(bone, damage)

    def update(self, dirty_chunks: np.ndarray | None = None) -> MeshChanges:
        """Re-mesh the display chunks touched since the last call.

        ``dirty_chunks``: (N, 3) drill chunk indices from ``volume.take_dirty_chunks()``
        (taken here when None). Returns the new mesh of each touched chunk (bone always;
        damage where the chunk has or had damage), empty meshes for surfaces that vanished.
        """
        if dirty_chunks is None:
            dirty_chunks = self.volume.take_dirty_chunks()
        bone, damage = {}, {}
        any_damage = sum(self.volume.damage_voxels().values()) > 0
        for key in self.display_chunks(dirty_chunks):
            bone[key] = self.chunk_mesh(key)
            if any_damage or key in self._damage_keys:
                d = self.damage_chunk_mesh(key)
                if d.is_empty and key not in self._damage_keys:
                    continue
                damage[key] = d
                if d.is_empty:
                    self._damage_keys.discard(key)
                else:
                    self._damage_keys.add(key)
        return MeshChanges(bone, damage)

    def damage(self, name: str | None = None) -> Mesh:
        """The whole damage surface (of anatomy ``name``, or of all) as one mesh.

        Meshes only the chunks known to hold damage (from the last :meth:`initial` /
        :meth:`update`).
        """
        label = "damage" if name is None else f"damage/{name}"
        parts = [self.damage_chunk_mesh(k, name) for k in sorted(self._damage_keys)]
        return concatenate(parts, label, self.damage_color)


def bone_color(seg: Segmentation) -> tuple[float, float, float]:
    """Colour of the first drillable segment of ``seg`` (``BONE_COLOR`` if none)."""
    for s in seg.segments:
        if s.drillable:
            return _rgb(s.color)
    return BONE_COLOR


__all__ = [
    "BONE_COLOR", "DAMAGE_COLOR", "BoneMesher", "Mesh", "MeshChanges", "anatomy_meshes",
    "bone_color", "concatenate", "decimate", "load_or_build_meshes", "mask_surface",
    "mesh_cache_dir", "mesh_cache_key", "segment_mesh",
]
