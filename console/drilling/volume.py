"""Virtual drilling: the remaining material of a segmentation, removed sphere by sphere.

What it models
--------------
While the drill is on, the burr (a sphere of radius ``r`` at the burr centre) removes every
voxel of drillable material (the union of the segmentation's ``drillable`` segments: bone,
dental stone) whose **centre** lies inside the sphere. A voxel of a critical anatomy whose
centre lies inside the sphere is *damaged*, once: a damaged voxel never counts again.
Air (no drillable segment, no critical anatomy) never counts.

Frames and units
----------------
Burr centres are in the ``image`` frame (LPS, mm); the grid is the segmentation's, with
``T_image_ijk`` a general affine (oblique and anisotropic grids are exact: voxel centres are
tested in image mm, never in index space). Volumes are voxel counts × the voxel volume
``|det T[:3, :3]|`` (mm³).

Storage
-------
One ``uint8`` *state* byte per voxel, so the hot loop reads one byte per voxel:

========  ===================================================
bit 0     drillable material, remaining (the occupancy grid)
bit 1     drillable material, removed
bit 2     critical anatomy, intact
bit 3     critical anatomy, damaged
========  ===================================================

plus a critical-index grid (``uint8``, or ``uint16`` beyond 255 anatomies): 0 none,
``1..A`` the anatomy in ``names`` order. A voxel in two critical anatomies (overlapping
segments on separate Slicer layers) belongs to the first in ``names`` order; the number of
such extra memberships is reported in ``warnings``. A voxel that is both drillable and critical (a
critical segment overlapping the bone) is removed *and* damaged.

The hot path
------------
One compiled kernel (``_remove_sphere_kernel``, ``nogil``, allocates nothing: its outputs
and work rows are preallocated) scans the sphere's index-space ellipsoid row by row: the
``i`` range and, per ``i``, the ``j`` range of its slice are solved in closed form; along
each ``k`` row the voxel centres are ``q0 + k·c`` (``c`` the k voxel axis in mm), so the
centres inside the sphere are the integers of the root interval of the quadratic
``|q0 + k c|² ≤ r²`` (the same test as a distance per voxel, up to rounding at the
1e-12 mm level, where a centre on the sphere may fall either way) — one square root per
row, computed for a whole slice in a branch-free loop that the compiler vectorises, instead
of a distance per voxel.

Consecutive ticks overlap almost entirely (at 10 mm/s and 1 kHz the burr moves 0.01 mm), so
the kernel remembers the previous call's sphere: every voxel inside it was processed then,
so on each row only the part of the new interval outside the old one is visited (at most a
run at each end). This is exact, not a heuristic: the skipped interval is computed with the
old radius² reduced by a relative 1e-9 (far beyond rounding error), so a skipped voxel is
always one the old call processed; and processing a voxel twice is harmless (a removed voxel
stays removed). A new sphere inside the old one (or the same sphere again) returns at once.
The memory is dropped whenever the state is changed otherwise (``reset``), and can be
switched off (``incremental = False``) to time the full scan.

Dirty chunks
------------
Every changed voxel stamps its chunk (``chunk_size``³ voxels, default 16) in a chunk grid
with the number of the call that changed it; ``take_dirty_chunks()`` returns the chunks
stamped since the last take, so a UI re-meshes only those.

Threads: a ``DrillVolume`` has one writer (the control loop, whose compiled tick runs the
kernel without the GIL). A UI thread may take the dirty chunks and read masks meanwhile:
the stamps only grow and the take never clears them, so a chunk the running call changes
is taken now or next time (perhaps twice), never lost; a mask read during a call shows
each voxel before or after it, and its chunk is taken again (docs/architecture.md: drilled
bone). Everything else (``reset``) belongs to the writer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from console.anatomy.segmentation import Segmentation
from console.control.compiled import store_release
from console.pages import small_pages

RADIUS_MAX_MM = 5.0  # largest burr radius accepted (mm)
DEFAULT_CHUNK_SHIFT = 4  # chunks of 2**4 = 16 voxels per side

# State bits (see the module docstring).
REMAINING = np.uint8(1)
REMOVED = np.uint8(2)
INTACT = np.uint8(4)
DAMAGED = np.uint8(8)

# Relative shrink of the previous sphere's radius² before its interval is skipped, and the
# margin (mm, relative to the old radius) for "the new sphere lies inside the old one". Both
# dwarf double rounding (~1e-13 mm² here) yet are far below anything physical.
_SKIP_REL = 1e-9
_NEST_REL = 1e-7

# Slack (index units) when rounding the sphere's index box and slices outwards: these only
# bound the scan; the per-row root interval alone decides which voxels are inside.
_BOX_SLACK = 1e-9
_SLICE_SLACK = 1e-6
_NO_ROW = 1e300  # S0 of a row that misses the previous sphere (S0 > S1: empty)


class DrillError(ValueError):
    """Bad drilling input (point, radius, names, grids): the message says which and why."""


@dataclass(frozen=True)
class RemovalResult:
    """What one ``remove_sphere`` call changed.

    Attributes:
        removed_voxels: drillable voxels removed by this call.
        damaged_voxels: (A,) newly damaged voxels per critical anatomy, in ``names`` order.
        voxel_volume_mm3: volume of one voxel (mm³).
        bbox_ijk: inclusive index box ``((i0, j0, k0), (i1, j1, k1))`` of the changed voxels,
            or None when nothing changed.
        names: the critical anatomy names (A,).
    """

    removed_voxels: int
    damaged_voxels: tuple[int, ...]
    voxel_volume_mm3: float
    bbox_ijk: tuple[tuple[int, int, int], tuple[int, int, int]] | None
    names: tuple[str, ...] = field(repr=False)

    @property
    def removed_mm3(self) -> float:
        """Drillable volume removed by this call (mm³)."""
        return self.removed_voxels * self.voxel_volume_mm3

    @property
    def damaged_mm3(self) -> tuple[float, ...]:
        """(A,) newly damaged volume per anatomy (mm³), in ``names`` order."""
        return tuple(n * self.voxel_volume_mm3 for n in self.damaged_voxels)

    @property
    def damage_by_name(self) -> dict[str, float]:
        """Newly damaged volume (mm³) by anatomy name."""
        return dict(zip(self.names, self.damaged_mm3, strict=True))

    @property
    def changed(self) -> bool:
        """Whether any voxel changed."""
        return self.bbox_ijk is not None


class DrillVolume:
    """Remaining drillable material and critical-anatomy damage on one voxel grid.

    Build it with :meth:`from_segmentation`; the constructor takes the grids directly.

    Args:
        drillable: (I, J, K) bool, drillable material present at the start.
        critical_index: (I, J, K) integer, 0 none, ``1..A`` the critical anatomy (``names``
            order).
        T_image_ijk: 4×4 voxel index → image frame (LPS mm), any non-singular affine.
        names: the A critical anatomy names.
        chunk_shift: dirty chunks are ``2**chunk_shift`` voxels per side (0..8).
    """

    def __init__(self, drillable: np.ndarray, critical_index: np.ndarray,
                 T_image_ijk: np.ndarray, names, chunk_shift: int = DEFAULT_CHUNK_SHIFT,
                 warnings: list[str] | None = None) -> None:
        drillable = np.asarray(drillable)
        critical_index = np.asarray(critical_index)
        self._configure(T_image_ijk, names, drillable.shape, chunk_shift, warnings)
        A = len(self.names)
        if drillable.ndim != 3 or critical_index.shape != drillable.shape:
            raise DrillError(f"drillable {drillable.shape} and critical_index "
                             f"{critical_index.shape} must be 3-D grids of one shape")
        if drillable.dtype != np.bool_:
            raise DrillError(f"drillable must be a bool grid, got {drillable.dtype}")
        if not np.issubdtype(critical_index.dtype, np.integer):
            raise DrillError(f"critical_index must be integer, got {critical_index.dtype}")

        # One pass builds the C-ordered state and index grids (whatever the inputs' memory
        # order) and the start counts; the kernel also checks the index range.
        drillable = np.ascontiguousarray(drillable)
        critical_index = np.ascontiguousarray(critical_index)
        state = np.empty(self.shape, np.uint8)
        crit = np.empty(self.shape, np.uint8 if A <= 255 else np.uint16)
        start = np.zeros(A + 1, np.int64)
        if _init_grids(drillable, critical_index, A, state, crit, start):
            raise DrillError(f"critical_index values must lie in 0..{A} (one per name)")
        self._adopt(state, crit, start)

    def _configure(self, T_image_ijk, names, shape, chunk_shift, warnings) -> None:
        """Check and set what does not depend on the grids' contents: the names, the
        geometry, the grid ``shape`` and the chunk size (DrillError naming what is wrong)."""
        self.names: tuple[str, ...] = tuple(str(n) for n in names)
        A = len(self.names)
        if len(set(self.names)) != A:
            raise DrillError(f"critical anatomy names repeat: {list(self.names)}")
        if A > 65535:
            raise DrillError(f"{A} critical anatomies: at most 65535 are supported")
        T = np.asarray(T_image_ijk, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DrillError("T_image_ijk must be a finite 4x4 matrix")
        det = float(np.linalg.det(T[:3, :3]))
        if abs(det) < 1e-12:
            raise DrillError("T_image_ijk: voxel axes are singular")
        if not (isinstance(chunk_shift, int | np.integer) and 0 <= chunk_shift <= 8):
            raise DrillError(f"chunk_shift must be an integer in 0..8, got {chunk_shift!r}")
        self.T_image_ijk = T
        self.T_ijk_image = np.linalg.inv(T)
        self.voxel_volume_mm3 = abs(det)
        self.shape: tuple[int, int, int] = tuple(int(n) for n in shape)  # type: ignore
        self.chunk_shift = int(chunk_shift)
        self.warnings: list[str] = list(warnings or [])
        #: Remember the previous sphere to visit only newly covered voxels (exact; see the
        #: module docstring). False scans the whole sphere every call.
        self.incremental = True

    def _adopt(self, state: np.ndarray, crit: np.ndarray, start: np.ndarray) -> None:
        """Take the start grids (C-ordered state bits and anatomy index) and their counts
        (A+1,) [drillable, anatomy 1..A]; set up the drilling state around them."""
        self._state = state
        self._crit = crit
        self._initial_drillable = int(start[0])
        self._initial_critical = start[1:]
        chunks = tuple(-(-n // (1 << self.chunk_shift)) for n in self.shape)
        # Per chunk the number of the last call that changed it (0: none); [completed calls'
        # stamp, the stamp the last take saw].
        self._dirty = np.zeros(chunks, np.int64)
        self._marks = np.zeros(2, np.int64)
        self._geom = _pack_geometry(self.T_image_ijk)
        # Preallocated kernel outputs: per-call counts [bone, damage 1..A], running totals
        # in the same layout, the changed box (i0, j0, k0, i1, j1, k1) and the last sphere
        # (x, y, z, r, valid).
        self._counts = np.zeros(len(self.names) + 1, np.int64)
        self._totals = np.zeros(len(self.names) + 1, np.int64)
        self._bbox = np.zeros(6, np.int64)
        self._last = np.zeros(5, np.float64)
        self._scratch = np.zeros((4, self.shape[1]), np.float64)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_segmentation(cls, seg: Segmentation, critical: list[str] | None = None,
                          chunk_shift: int = DEFAULT_CHUNK_SHIFT) -> DrillVolume:
        """The drillable material (union of drillable segments) and critical anatomies of ``seg``.

        ``critical``: anatomy names in index order (default ``seg.critical_names()``); each
        must be a segment of ``seg`` (KeyError listing the names otherwise). A voxel in
        several of them belongs to the first listed (counted in ``warnings``).
        """
        names = seg.critical_names() if critical is None else list(critical)
        for n in names:
            seg.segment(n)  # KeyError naming the segments if absent
        volume = cls.__new__(cls)
        volume._configure(seg.T_image_ijk, names, seg.shape, chunk_shift, [])
        # Per layer, label value → drillable? and → first critical anatomy (1..A, 0 none);
        # then one compiled pass per layer, in blocks (NRRD layers are Fortran-ordered, the
        # grids here C-ordered: blocks keep both sides in cache).
        with small_pages():  # written once here: no huge-page compaction stalls
            state = np.zeros(seg.shape, np.uint8)
            crit = np.zeros(seg.shape, np.uint8 if len(names) <= 255 else np.uint16)
        order = {n: a for a, n in enumerate(names, start=1)}
        overlap = 0
        for L, layer in enumerate(seg.layers):
            on_layer = [sg for sg in seg.segments if L in sg.layers]
            if not on_layer:
                continue
            top = max(sg.label for sg in on_layer)
            drill_lut = np.zeros(top + 1, np.bool_)
            crit_lut = np.zeros(top + 1, np.int64)
            for sg in on_layer:
                if sg.drillable:
                    drill_lut[sg.label] = True
                a = order.get(sg.name, 0)
                if a and (crit_lut[sg.label] == 0 or a < crit_lut[sg.label]):
                    crit_lut[sg.label] = a
            # A Fortran-ordered layer goes in as its C-ordered transpose: one compiled
            # version of the kernel serves both orders (each version is a compile).
            transposed = layer.flags.f_contiguous and not layer.flags.c_contiguous
            overlap += _rasterise_layer(layer.T if transposed else np.ascontiguousarray(layer),
                                        transposed, drill_lut, crit_lut, state, crit)
        if overlap:
            volume.warnings.append(f"{overlap} voxels lie in more than one critical anatomy; "
                                   "each counts for the first in order only")
        start = np.zeros(len(names) + 1, np.int64)
        _start_counts(state, crit, start)
        volume._adopt(state, crit, start)
        return volume

    # ------------------------------------------------------------------ drilling
    def remove_sphere(self, p_image, radius_mm: float) -> RemovalResult:
        """Remove the burr sphere at ``p_image`` (3,) image mm, radius ``radius_mm`` (0, 5].

        Removes every remaining drillable voxel whose centre lies within the sphere and
        damages every intact critical voxel whose centre does. Returns what changed; the
        running totals, damage and dirty chunks accumulate. DrillError on a non-finite point
        or a radius outside (0, 5] mm.
        """
        counts = self.remove_sphere_counts(p_image, radius_mm)
        b = self._bbox
        bbox = None if b[3] < 0 else ((int(b[0]), int(b[1]), int(b[2])),
                                      (int(b[3]), int(b[4]), int(b[5])))
        return RemovalResult(int(counts[0]), tuple(counts[1:].tolist()),
                             self.voxel_volume_mm3, bbox, self.names)

    def remove_sphere_counts(self, p_image, radius_mm: float) -> np.ndarray:
        """As :meth:`remove_sphere`, for the 1 kHz loop: returns the preallocated counts.

        Returns (A+1,) int64 ``[bone voxels removed, newly damaged voxels of anatomy 1..A]``,
        a buffer **overwritten by the next call** (copy it to keep it). Allocates no array
        when ``p_image`` is a float64 (3,) array. The changed box is in ``last_bbox_ijk``.
        """
        p = self._point(p_image)
        r = _radius(radius_mm)
        if not self.incremental:
            self._last[4] = 0.0
        _remove_sphere_kernel(self._state, self._crit, self._dirty, self._marks, self._geom,
                              p[0], p[1], p[2], r, self._last, self._counts, self._totals,
                              self._bbox, self.chunk_shift, self._scratch)
        return self._counts

    def _point(self, p_image) -> np.ndarray:
        if (isinstance(p_image, np.ndarray) and p_image.dtype == np.float64
                and p_image.shape == (3,)):
            p = p_image
        else:
            try:
                p = np.asarray(p_image, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise DrillError(f"burr centre must be 3 numbers (image mm), "
                                 f"got {p_image!r}") from None
            if p.shape != (3,):
                raise DrillError(f"burr centre must be 3 numbers (image mm), got {p_image!r}")
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            raise DrillError(f"burr centre must be finite (image mm), got {p.tolist()}")
        return p

    @property
    def last_bbox_ijk(self) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
        """Inclusive index box of the voxels the last call changed, or None."""
        b = self._bbox
        if b[3] < 0:
            return None
        return (int(b[0]), int(b[1]), int(b[2])), (int(b[3]), int(b[4]), int(b[5]))

    def reset(self) -> None:
        """Restore all material and intact flags; the restored chunks are marked dirty."""
        changed = (self._state & (REMOVED | DAMAGED)) != 0
        self._mark_dirty(changed)
        s = self._state
        s[:] = (s & ~np.uint8(REMOVED | DAMAGED)) | ((s & (REMOVED | DAMAGED)) >> 1)
        self._totals[:] = 0
        self._counts[:] = 0
        self._bbox[:] = (0, 0, 0, -1, -1, -1)
        self._last[4] = 0.0  # the state changed outside the kernel: forget the last sphere

    def _mark_dirty(self, changed: np.ndarray) -> None:
        c = 1 << self.chunk_shift
        pad = [(0, (-n) % c) for n in self.shape]
        grid = np.pad(changed, pad)
        cs = self._dirty.shape
        stamp = int(self._marks[0]) + 1
        self._dirty[grid.reshape(cs[0], c, cs[1], c, cs[2], c).any(axis=(1, 3, 5))] = stamp
        self._marks[0] = stamp

    # ------------------------------------------------------------------ dirty chunks
    @property
    def chunk_size(self) -> int:
        """Voxels per side of a dirty chunk."""
        return 1 << self.chunk_shift

    @property
    def chunk_grid_shape(self) -> tuple[int, int, int]:
        """Number of chunks along i, j, k."""
        return tuple(int(n) for n in self._dirty.shape)  # type: ignore[return-value]

    def take_dirty_chunks(self) -> np.ndarray:
        """(N, 3) int64 chunk indices (ci, cj, ck) changed since the last take; clears them.

        Chunk ``(ci, cj, ck)`` covers voxels ``chunk_slices(ci, cj, ck)``. Sorted (C order).
        """
        seen = int(self._marks[0])  # first: a chunk stamped later is taken next time
        idx = np.argwhere(self._dirty > self._marks[1])
        self._marks[1] = seen
        return idx.astype(np.int64, copy=False)

    def chunk_slices(self, ci: int, cj: int, ck: int) -> tuple[slice, slice, slice]:
        """The ijk slices of one chunk (clipped to the grid)."""
        c = self.chunk_size
        return tuple(slice(int(n) * c, min((int(n) + 1) * c, s))  # type: ignore[return-value]
                     for n, s in zip((ci, cj, ck), self.shape, strict=True))

    # ------------------------------------------------------------------ accessors
    @property
    def state(self) -> np.ndarray:
        """Read-only (I, J, K) uint8 state bits (see the module docstring)."""
        v = self._state.view()
        v.setflags(write=False)
        return v

    @property
    def critical_index(self) -> np.ndarray:
        """Read-only (I, J, K) critical anatomy index (0 none, 1..A in ``names`` order)."""
        v = self._crit.view()
        v.setflags(write=False)
        return v

    def remaining_mask(self, box: tuple[slice, slice, slice] | None = None) -> np.ndarray:
        """Bool mask of the remaining drillable material (whole grid or the index box)."""
        return (self._box(box) & REMAINING) != 0

    def removed_mask(self, box: tuple[slice, slice, slice] | None = None) -> np.ndarray:
        """Bool mask of the drillable material removed so far."""
        return (self._box(box) & REMOVED) != 0

    def damaged_mask(self, name: str | None = None,
                     box: tuple[slice, slice, slice] | None = None) -> np.ndarray:
        """Bool mask of damaged critical voxels (of anatomy ``name``, or of all)."""
        out = (self._box(box) & DAMAGED) != 0
        if name is not None:
            out &= self._crit[box if box is not None else (slice(None),) * 3] == \
                self.index(name) + 1
        return out

    def intact_mask(self, box: tuple[slice, slice, slice] | None = None) -> np.ndarray:
        """Bool mask of critical voxels not yet damaged."""
        return (self._box(box) & INTACT) != 0

    def _box(self, box) -> np.ndarray:
        return self._state if box is None else self._state[box]

    def index(self, name: str) -> int:
        """Position of anatomy ``name`` in ``names`` (KeyError listing them otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no critical anatomy {name!r}; anatomies: "
                           f"{', '.join(self.names)}") from None

    @property
    def removed_voxels(self) -> int:
        """Drillable voxels removed so far."""
        return int(self._totals[0])

    @property
    def removed_volume_mm3(self) -> float:
        """Drillable volume removed so far (mm³)."""
        return float(self._totals[0]) * self.voxel_volume_mm3

    @property
    def remaining_volume_mm3(self) -> float:
        """Drillable volume still present (mm³)."""
        return (self._initial_drillable - float(self._totals[0])) * self.voxel_volume_mm3

    def damage_voxels(self) -> dict[str, int]:
        """Damaged voxels so far, by anatomy name."""
        return {n: int(v) for n, v in zip(self.names, self._totals[1:], strict=True)}

    def damage_mm3(self) -> dict[str, float]:
        """Damaged volume so far (mm³), by anatomy name."""
        return {n: float(v) * self.voxel_volume_mm3
                for n, v in zip(self.names, self._totals[1:], strict=True)}

    def critical_volume_mm3(self) -> dict[str, float]:
        """Volume (mm³) of each critical anatomy on the grid at the start."""
        return {n: float(v) * self.voxel_volume_mm3
                for n, v in zip(self.names, self._initial_critical, strict=True)}


def _radius(r) -> float:
    r = float(r)
    if not (math.isfinite(r) and 0.0 < r <= RADIUS_MAX_MM):
        raise DrillError(f"burr radius {r} mm: must be in (0, {RADIUS_MAX_MM}] mm")
    return r


def _pack_geometry(T: np.ndarray) -> np.ndarray:
    """(8, 4) float64 for the kernel.

    Rows 0–2: ``T_image_ijk[:3, :]`` (columns: voxel axes a, b, c in mm, then the centre of
    voxel 0). Rows 3–5: ``T_ijk_image[:3, :]``. Row 6, cols 0–2: the sphere's index-space
    half-extent along i per mm of radius (``‖row 0 of M⁻¹‖``: the ellipsoid ``|M δ| ≤ r``
    spans ``±r‖(M⁻¹)_m‖`` along index axis m), col 3: ``|c|²``.
    Row 7: P, Q, R of the ellipse the slice ``i = const`` cuts, with ``k`` eliminated:
    with ``G = MᵀM``, ``P δj² + 2 Q δi δj + R δi² ≤ r²`` (Schur complement of G₂₂), so the
    slice spans ``δj = (−Q δi ± √((Q² − P R) δi² + P r²)) / P``.
    """
    M = T[:3, :3]
    G = M.T @ M
    geom = np.zeros((8, 4))
    geom[0:3, :] = T[:3, :]
    Ti = np.linalg.inv(T)
    geom[3:6, :] = Ti[:3, :]
    geom[6, 0] = np.linalg.norm(Ti[0, :3])
    geom[6, 3] = G[2, 2]
    geom[7, 0] = G[1, 1] - G[1, 2] ** 2 / G[2, 2]
    geom[7, 1] = G[0, 1] - G[0, 2] * G[1, 2] / G[2, 2]
    geom[7, 2] = G[0, 0] - G[0, 2] ** 2 / G[2, 2]
    return geom


# ====================================================================== kernels
_BLOCK = 32  # block edge (voxels) of the construction passes


@njit(cache=True, nogil=True)
def _rasterise_layer(layer, transposed, drill_lut, crit_lut, state, crit):
    """One label layer into the state bits (REMAINING for drillable material, INTACT for a
    critical anatomy) and the anatomy index grid, in place.

    ``layer``: C-ordered, (I, J, K) or, when ``transposed``, (K, J, I) (a Fortran layer's
    transpose: one compiled version for both orders). ``drill_lut[v]``: label v is
    drillable; ``crit_lut[v]``: its anatomy (1..A, 0 none). A voxel keeps the lowest
    anatomy index it meets. Walks 32³ blocks so that the layer and the C grids both stay in
    cache. Returns the number of extra anatomy memberships (voxels in two anatomies).
    Serial: numba's parallel version ran 2× faster on 2 cores but took 6.8 s to compile
    (1.0 s this one), which every start without ``vfconsole prepare`` paid.
    """
    ni, nj, nk = state.shape
    top = drill_lut.shape[0]
    overlap = 0
    for bi in range(0, ni, _BLOCK):
        for bj in range(0, nj, _BLOCK):
            for bk in range(0, nk, _BLOCK):
                for i in range(bi, min(bi + _BLOCK, ni)):
                    for j in range(bj, min(bj + _BLOCK, nj)):
                        for k in range(bk, min(bk + _BLOCK, nk)):
                            v = layer[k, j, i] if transposed else layer[i, j, k]
                            if v <= 0 or v >= top:
                                continue
                            if drill_lut[v]:
                                state[i, j, k] |= REMAINING
                            a = crit_lut[v]
                            if a:
                                cur = crit[i, j, k]
                                if cur == 0:
                                    crit[i, j, k] = a
                                    state[i, j, k] |= INTACT
                                elif cur != a:
                                    overlap += 1
                                    if a < cur:
                                        crit[i, j, k] = a
    return overlap


@njit(cache=True, nogil=True)
def _start_counts(state, crit, start):
    """``start`` (A+1,) += [drillable voxels, voxels of anatomy 1..A] of the start grids."""
    ni, nj, nk = state.shape
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                if state[i, j, k] & REMAINING:
                    start[0] += 1
                c = crit[i, j, k]
                if c:
                    start[c] += 1


@njit(cache=True, nogil=True)
def _init_grids(drillable, critical_index, A, state, crit, start):
    """State bits and index grid from the start masks; start counts [drillable, per anatomy].

    Returns the number of index values outside 0..A (then the outputs are not usable).
    """
    ni, nj, nk = drillable.shape
    bad = 0
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                c = critical_index[i, j, k]
                if c < 0 or c > A:
                    bad += 1
                    c = 0
                s = 0
                if drillable[i, j, k]:
                    s = 1
                    start[0] += 1
                if c > 0:
                    s |= 4
                    start[c] += 1
                state[i, j, k] = s
                crit[i, j, k] = c
    return bad


@njit(cache=True, nogil=True)
def _process_run(state, crit, dirty, stamp, i, j, k0, k1, counts, shift, box):
    """Remove/damage voxels (i, j, k0..k1); update counts, dirty chunks (``stamp``) and the
    changed box.

    ``box`` is (6,) i0 j0 k0 i1 j1 k1, widened in place to the voxels that changed.
    """
    first = -1
    last = -1
    for k in range(k0, k1 + 1):
        s = state[i, j, k]
        if s & 5:  # remaining material (bit 0) or an intact critical voxel (bit 2)
            if s & 1:
                counts[0] += 1
            if s & 4:
                counts[crit[i, j, k]] += 1
            # bit 0 → bit 1, bit 2 → bit 3; other bits kept.
            state[i, j, k] = (s & 0xFA) | ((s & 5) << 1)
            dirty[i >> shift, j >> shift, k >> shift] = stamp
            if first < 0:
                first = k
            last = k
    if first >= 0:
        box[0] = min(box[0], i)
        box[1] = min(box[1], j)
        box[2] = min(box[2], first)
        box[3] = max(box[3], i)
        box[4] = max(box[4], j)
        box[5] = max(box[5], last)


@njit(cache=True, nogil=True, error_model="numpy")
def _remove_sphere_kernel(state, crit, dirty, marks, geom, px, py, pz, r, last, counts, totals,
                          box, shift, scratch):
    """Remove the sphere (p, r) (image mm) from ``state``; allocates nothing.

    Args:
        state: (I, J, K) uint8 state bits, modified in place.
        crit: (I, J, K) critical index (0 none, 1..A).
        dirty: chunk grid, int64, stamped ``marks[0] + 1`` where a voxel changed.
        marks: (2,) int64: ``marks[0]`` the stamp of the calls completed, set to this one's
            at the end (published: another thread may read it meanwhile).
        geom: (8, 4) packed geometry (``_pack_geometry``).
        px, py, pz, r: burr centre (image mm) and radius (mm).
        last: (5,) previous sphere x, y, z, r, valid (> 0.5); read, then set to this one.
        counts: (A+1,) int64 out: [bone removed, damage of anatomy 1..A] by this call.
        totals: (A+1,) int64, counts added in place.
        box: (6,) int64 out: changed voxels' inclusive box i0 j0 k0 i1 j1 k1 (i1 = -1: none).
        shift: log2 of the chunk size.
        scratch: (4, J) float64 work rows (per-row intervals of one i slice).
    Returns:
        The sum of ``counts`` (0: nothing changed).
    """
    for n in range(counts.shape[0]):
        counts[n] = 0
    stamp = marks[0] + 1
    big = np.iinfo(np.int64).max
    box[0] = big
    box[1] = big
    box[2] = big
    box[3] = -1
    box[4] = -1
    box[5] = -1
    valid = last[4] > 0.5
    ox, oy, oz, ro = last[0], last[1], last[2], last[3]
    if valid:
        if px == ox and py == oy and pz == oz and r <= ro:
            return 0  # the same sphere (or a smaller one about the same centre): all done
        dx, dy, dz = px - ox, py - oy, pz - oz
        if math.sqrt(dx * dx + dy * dy + dz * dz) + r <= ro * (1.0 - _NEST_REL):
            return 0  # inside the previous sphere, every voxel of which was processed
    last[0], last[1], last[2], last[3], last[4] = px, py, pz, r, 1.0

    ni, nj, nk = state.shape
    # Index coordinates of the centre; the i range of the sphere's index-space ellipsoid.
    u0 = geom[3, 0] * px + geom[3, 1] * py + geom[3, 2] * pz + geom[3, 3]
    u1 = geom[4, 0] * px + geom[4, 1] * py + geom[4, 2] * pz + geom[4, 3]
    i0 = max(0, int(math.ceil(u0 - r * geom[6, 0] - _BOX_SLACK)))
    i1 = min(ni - 1, int(math.floor(u0 + r * geom[6, 0] + _BOX_SLACK)))
    ax, ay, az = geom[0, 0], geom[1, 0], geom[2, 0]
    bx, by, bz = geom[0, 1], geom[1, 1], geom[2, 1]
    cx, cy, cz = geom[0, 2], geom[1, 2], geom[2, 2]
    A = geom[6, 3]
    inv_a = 1.0 / A
    P, Q, R = geom[7, 0], geom[7, 1], geom[7, 2]
    r2 = r * r
    if valid:
        ro2 = ro * ro * (1.0 - _SKIP_REL)
    else:
        # No previous sphere: a negative radius² makes every old interval empty (Do ≤ −A).
        ox, oy, oz, ro2 = px, py, pz, -1.0
    k_max = nk - 1.0
    K0, K1, S0, S1 = scratch[0], scratch[1], scratch[2], scratch[3]
    for i in range(i0, i1 + 1):
        # The j range of the slice i = const of the ellipsoid (a little wider: only the
        # per-row root interval decides which voxels are inside).
        di = i - u0
        e = (Q * Q - P * R) * di * di + P * r2
        if e < 0.0:
            continue
        sq = math.sqrt(e)
        j0 = max(0, int(math.ceil(u1 + (-Q * di - sq) / P - _SLICE_SLACK)))
        j1 = min(nj - 1, int(math.floor(u1 + (-Q * di + sq) / P + _SLICE_SLACK)))
        vix = geom[0, 3] + i * ax
        viy = geom[1, 3] + i * ay
        viz = geom[2, 3] + i * az
        # Pass 1, branch-free so that it vectorises: on each row j, the centres are
        # v + k c (v = centre of voxel (i, j, 0)); inside the sphere while
        # |v − p + k c|² ≤ r², i.e. k in the root interval [K0, K1] (clipped to the grid;
        # K1 = −1 when the row misses). [S0, S1]: the same for the previous sphere with its
        # radius² shrunk, voxels that the previous call surely processed (empty: S0 > S1).
        for t in range(j1 - j0 + 1):
            j = j0 + t
            vx = vix + j * bx
            vy = viy + j * by
            vz = viz + j * bz
            qx, qy, qz = vx - px, vy - py, vz - pz
            B = qx * cx + qy * cy + qz * cz
            D = B * B - A * (qx * qx + qy * qy + qz * qz - r2)
            h = math.sqrt(max(D, 0.0)) * inv_a
            kc = -B * inv_a
            lo = max(math.ceil(kc - h), 0.0)
            hi = min(math.floor(kc + h), k_max)
            K0[t] = lo
            K1[t] = hi if D >= 0.0 else -1.0
            wx, wy, wz = vx - ox, vy - oy, vz - oz
            Bo = wx * cx + wy * cy + wz * cz
            Do = Bo * Bo - A * (wx * wx + wy * wy + wz * wz - ro2)
            ho = math.sqrt(max(Do, 0.0)) * inv_a
            ko = -Bo * inv_a
            S0[t] = math.ceil(ko - ho) if Do > 0.0 else _NO_ROW
            S1[t] = math.floor(ko + ho)
        # Pass 2: the new voxels of a row are [K0, K1] minus [S0, S1]: at most two runs.
        for t in range(j1 - j0 + 1):
            k0, k1 = K0[t], K1[t]
            if k0 > k1:
                continue
            j = j0 + t
            s0, s1 = S0[t], S1[t]
            if s0 > s1:
                _process_run(state, crit, dirty, stamp, i, j, int(k0), int(k1), counts, shift,
                             box)
                continue
            a = min(k1, s0 - 1.0)
            if a >= k0:
                _process_run(state, crit, dirty, stamp, i, j, int(k0), int(a), counts, shift,
                             box)
            b = max(k0, s1 + 1.0)
            if b <= k1:
                _process_run(state, crit, dirty, stamp, i, j, int(b), int(k1), counts, shift,
                             box)
    total = 0
    for n in range(counts.shape[0]):
        totals[n] += counts[n]
        total += counts[n]
    if total > 0:
        store_release(marks, 0, stamp)
    return total


__all__ = ["DrillVolume", "DrillError", "RemovalResult", "RADIUS_MAX_MM",
           "REMAINING", "REMOVED", "INTACT", "DAMAGED"]
