"""The one segmentation type every loader produces and every consumer reads.

Frames and units
----------------
* Voxel ``(i, j, k)`` of a layer is ``layers[L][i, j, k]``; its centre is at
  ``T_image_ijk @ [i, j, k, 1]`` in the ``image`` frame.
* The ``image`` frame is **LPS, millimetres** (the frame of the CT as 3D Slicer, ITK and DICOM
  store it). Files written in RAS are converted on load (``T_LPS_RAS = diag(-1, -1, 1, 1)``)
  and ``source_space`` records what the file said, so nothing is silently reinterpreted.
* ``T_image_ijk`` is a general affine (never assumed diagonal): its 3×3 part holds the voxel
  axes (columns = direction × spacing, mm per index step), its last column the centre of
  voxel (0, 0, 0).

Storage
-------
Segments live on *label layers* (3-D integer arrays sharing one grid), as Slicer 5 stores them:
a segment is the set of voxels whose value equals its ``label`` on any layer it lists in
``layers``. A single label map is one layer; Slicer's overlapping segments use several layers;
the FIVRS PNG stacks put the second label of an overlap voxel on layer 1. Invariant: a voxel
never holds the same label on two of a segment's layers (so per-layer counts add up). This keeps a
512³ × 16-label volume at one byte per voxel instead of sixteen boolean masks.
"""

from __future__ import annotations

import colorsys
import hashlib
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

# Segment names treated as the drillable target (not a critical structure) by default.
DRILLABLE_NAMES = frozenset({"bone", "temporal bone", "dental stone", "phantom block"})


class SegmentationError(ValueError):
    """Bad segmentation input: the message names the file or field and what is wrong."""


@dataclass(frozen=True)
class Segment:
    """One segment: a name, the label value it has on its layers, and a display colour.

    ``color`` is RGB in 0..1. ``layers`` are indices into ``Segmentation.layers``.
    ``drillable`` marks the drill's target (bone), which gets no virtual fixture by default.
    """

    name: str
    label: int
    layers: tuple[int, ...]
    color: tuple[float, float, float]
    segment_id: str = ""
    drillable: bool = False


@dataclass(frozen=True)
class SegmentStats:
    """Summary of one segment: voxel count, volume (mm³) and bounding boxes.

    ``bbox_ijk`` is ``((i0, j0, k0), (i1, j1, k1))`` inclusive voxel indices; ``bbox_mm`` is the
    axis-aligned box in the image frame (LPS mm) enclosing the segment's voxels (their faces,
    not only their centres).
    """

    name: str
    label: int
    voxels: int
    volume_mm3: float
    bbox_ijk: tuple[tuple[int, int, int], tuple[int, int, int]] | None
    bbox_mm: tuple[tuple[float, float, float], tuple[float, float, float]] | None


@dataclass
class Segmentation:
    """Label layers on one voxel grid, the segments on them and the grid's geometry.

    Attributes:
        layers: list of 3-D integer arrays, all of shape ``shape`` (I, J, K).
        segments: the segments, in file order; names are unique.
        T_image_ijk: 4×4 float64, voxel index → image (LPS) mm.
        source: what it was read from (path or ``"phantom"``), for messages and hashes.
        source_space: the anatomical space the file stated (``"LPS"``, ``"RAS"``, or
            ``"unknown (LPS assumed)"``), after which ``T_image_ijk`` was made LPS.
        warnings: things the loader noticed and dropped (e.g. empty segments).
    """

    layers: list[np.ndarray]
    segments: list[Segment]
    T_image_ijk: np.ndarray
    source: str = ""
    source_space: str = "LPS"
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.T_image_ijk = np.asarray(self.T_image_ijk, dtype=np.float64)
        where = self.source or "segmentation"
        if self.T_image_ijk.shape != (4, 4) or not np.all(np.isfinite(self.T_image_ijk)):
            raise SegmentationError(f"{where}: T_image_ijk must be a finite 4x4 matrix")
        if abs(np.linalg.det(self.T_image_ijk[:3, :3])) < 1e-12:
            raise SegmentationError(f"{where}: voxel axes (space directions) are singular")
        if not self.layers:
            raise SegmentationError(f"{where}: no label layers")
        shape = self.layers[0].shape
        for n, layer in enumerate(self.layers):
            if layer.ndim != 3 or layer.shape != shape:
                raise SegmentationError(
                    f"{where}: layer {n} has shape {layer.shape}, expected 3-D {shape}"
                )
            if not np.issubdtype(layer.dtype, np.integer):
                raise SegmentationError(f"{where}: layer {n} is {layer.dtype}, not integer")
        seen: set[str] = set()
        for seg in self.segments:
            if seg.name in seen:
                raise SegmentationError(f"{where}: duplicate segment name {seg.name!r}")
            seen.add(seg.name)
            for L in seg.layers:
                if not 0 <= L < len(self.layers):
                    raise SegmentationError(
                        f"{where}: segment {seg.name!r} refers to layer {L}, "
                        f"but there are {len(self.layers)}"
                    )
            if seg.label <= 0:
                raise SegmentationError(f"{where}: segment {seg.name!r} has label value "
                                        f"{seg.label} (label values are > 0; 0 is background)")
        # Two segments with one (layer, label value) would each get the other's voxels.
        owner: dict[tuple[int, int], str] = {}
        for seg in self.segments:
            for L in seg.layers:
                other = owner.setdefault((L, seg.label), seg.name)
                if other != seg.name:
                    raise SegmentationError(
                        f"{where}: segments {other!r} and {seg.name!r} both have label value "
                        f"{seg.label} on layer {L}: their voxels cannot be told apart")

    # ---------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid size (I, J, K) in voxels."""
        return tuple(int(n) for n in self.layers[0].shape)  # type: ignore[return-value]

    @property
    def spacing_mm(self) -> np.ndarray:
        """Voxel size along i, j, k in mm (norms of the columns of T_image_ijk), shape (3,)."""
        return np.linalg.norm(self.T_image_ijk[:3, :3], axis=0)

    @property
    def voxel_volume_mm3(self) -> float:
        """Volume of one voxel in mm³ (|det| of the voxel axes; exact for oblique grids)."""
        return float(abs(np.linalg.det(self.T_image_ijk[:3, :3])))

    # ---------------------------------------------------------------- access
    @property
    def names(self) -> list[str]:
        return [s.name for s in self.segments]

    def segment(self, name: str) -> Segment:
        """The segment called ``name``; KeyError listing the names if there is none."""
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(f"no segment {name!r} in {self.source or 'segmentation'}; "
                       f"segments: {', '.join(self.names)}")

    def mask(self, name: str, box: tuple[slice, slice, slice] | None = None) -> np.ndarray:
        """Boolean mask of segment ``name`` (whole grid, or the sub-box ``box``)."""
        seg = self.segment(name)
        sl = box if box is not None else (slice(None),) * 3
        out = self.layers[seg.layers[0]][sl] == seg.label
        for L in seg.layers[1:]:
            out |= self.layers[L][sl] == seg.label
        return out

    def critical_names(self) -> list[str]:
        """Names of the segments that get a distance field by default (all but drillable)."""
        return [s.name for s in self.segments if not s.drillable]

    # ---------------------------------------------------------------- summary
    def stats(self, names: list[str] | None = None) -> list[SegmentStats]:
        """Per-segment voxel count, volume and bounding boxes, one pass per layer that holds
        one of them; of every segment, or of ``names`` (in that order; KeyError if unknown)."""
        chosen = self.segments if names is None else [self.segment(n) for n in names]
        per_layer = []
        for n, layer in enumerate(self.layers):
            labels = np.unique([s.label for s in chosen if n in s.layers]).astype(np.int64)
            per_layer.append(_layer_counts_and_boxes(layer, labels) if labels.size else {})
        out = []
        for seg in chosen:
            voxels = 0
            lo = np.array([np.iinfo(np.int64).max] * 3)
            hi = np.array([-1] * 3)
            for L in seg.layers:  # layers never repeat a label in one voxel: counts add up
                count, box = per_layer[L].get(seg.label, (0, None))
                voxels += count
                if box is not None:
                    lo = np.minimum(lo, box[0])
                    hi = np.maximum(hi, box[1])
            if voxels == 0:
                out.append(SegmentStats(seg.name, seg.label, 0, 0.0, None, None))
                continue
            bbox_ijk = (tuple(int(v) for v in lo), tuple(int(v) for v in hi))
            out.append(SegmentStats(
                name=seg.name, label=seg.label, voxels=int(voxels),
                volume_mm3=float(voxels * self.voxel_volume_mm3),
                bbox_ijk=bbox_ijk,  # type: ignore[arg-type]
                bbox_mm=self.ijk_box_to_mm(lo, hi),
            ))
        return out

    def ijk_box_to_mm(self, lo, hi) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Axis-aligned image-frame box (mm) enclosing voxels lo..hi (inclusive, their faces)."""
        lo = np.asarray(lo, float) - 0.5
        hi = np.asarray(hi, float) + 0.5
        corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0])
                            for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        p = (self.T_image_ijk @ corners.T).T[:, :3]
        return tuple(float(v) for v in p.min(0)), tuple(float(v) for v in p.max(0))

    def content_hash(self) -> str:
        """Hex digest of the voxels, segment table and geometry (keys the SDF cache)."""
        h = hashlib.blake2b(digest_size=20)
        h.update(repr(self.shape).encode())
        h.update(np.ascontiguousarray(self.T_image_ijk).tobytes())
        for layer in self.layers:
            # In the layer's own memory order (NRRD layers are Fortran-ordered): a C-ordered
            # copy of a real CT's 133 M voxels took 1.9 of the hash's 2.3 s. The order is
            # hashed too, so the digest still names one voxel array.
            fortran = layer.flags.f_contiguous and not layer.flags.c_contiguous
            h.update(f"{layer.dtype}{' F' if fortran else ''}".encode())
            flat = layer.T if fortran else np.ascontiguousarray(layer)
            h.update(memoryview(flat).cast("B"))
        for s in self.segments:
            h.update(repr((s.name, s.label, s.layers, s.drillable)).encode())
        return h.hexdigest()

    def drop_empty(self) -> Segmentation:
        """Remove segments with no voxels, recording a warning for each (in place; returns self)."""
        kept = []
        for seg, st in zip(self.segments, self.stats(), strict=True):
            if st.voxels == 0:
                self.warnings.append(
                    f"{self.source or 'segmentation'}: segment {seg.name!r} (label {seg.label}) "
                    "is empty and was left out"
                )
            else:
                kept.append(seg)
        self.segments = kept
        return self


def _layer_counts_and_boxes(layer: np.ndarray, labels: np.ndarray) -> dict:
    """Voxel count and inclusive ijk bounding box of each label value on one layer."""
    top = int(labels.max()) if labels.size else 0
    if top > 65535:
        raise SegmentationError(f"label values up to {top} are not supported (max 65535)")
    # Walk the array in memory order: a Fortran-ordered NRRD layer is a C-ordered transpose.
    fortran = layer.flags.f_contiguous and not layer.flags.c_contiguous
    view = layer.T if fortran else np.ascontiguousarray(layer)
    wanted = np.zeros(top + 1, np.bool_)
    wanted[labels] = True
    counts, lo, hi = _label_stats_kernel(view, wanted)
    if fortran:
        lo, hi = lo[:, ::-1], hi[:, ::-1]
    out = {}
    for lab in labels:
        lab = int(lab)
        if counts[lab]:
            out[lab] = (int(counts[lab]), (lo[lab].copy(), hi[lab].copy()))
    return out


@njit(cache=True, nogil=True)
def _stats_update(row, i, j, top, wanted, counts, lo, hi):
    """Count and box-grow the wanted labels of one row (voxels (i, j, k))."""
    for k in range(row.shape[0]):
        v = row[k]
        if v <= 0 or v > top or not wanted[v]:  # (label values are > 0)
            continue
        counts[v] += 1
        if i < lo[v, 0]:
            lo[v, 0] = i
        if i > hi[v, 0]:
            hi[v, 0] = i
        if j < lo[v, 1]:
            lo[v, 1] = j
        if j > hi[v, 1]:
            hi[v, 1] = j
        if k < lo[v, 2]:
            lo[v, 2] = k
        if k > hi[v, 2]:
            hi[v, 2] = k


@njit(cache=True, nogil=True, parallel=True)
def _label_stats_kernel(layer, wanted):
    """Counts (top+1,) and inclusive index boxes lo/hi (top+1, 3) of the labels v ≤ top with
    ``wanted[v]`` (top = len(wanted) − 1; others stay 0 / empty), one pass.

    Slabs of i-planes are counted in parallel, each into its own tables, merged at the end.
    """
    top = wanted.shape[0] - 1
    wanted_bits = np.uint64(0)
    for v in range(1, top + 1):
        if wanted[v]:
            wanted_bits |= np.uint64(1) << np.uint64(min(v, 63))
    ni, nj, nk = layer.shape
    slabs = max(min(ni, 16), 1)
    counts_s = np.zeros((slabs, top + 1), np.int64)
    lo_s = np.full((slabs, top + 1, 3), np.iinfo(np.int64).max, np.int64)
    hi_s = np.full((slabs, top + 1, 3), -1, np.int64)
    for s in prange(slabs):
        counts, lo, hi = counts_s[s], lo_s[s], hi_s[s]
        for i in range(s * ni // slabs, (s + 1) * ni // slabs):
            for j in range(nj):
                row = layer[i, j]
                present = np.uint64(0)  # a bit per label value < 63, bit 63 for the rest
                for k in range(nk):
                    present |= np.uint64(1) << np.uint64(min(max(np.int64(row[k]), 0), 63))
                if present & wanted_bits:
                    _stats_update(row, i, j, top, wanted, counts, lo, hi)
    counts = np.zeros(top + 1, np.int64)
    lo = np.full((top + 1, 3), np.iinfo(np.int64).max, np.int64)
    hi = np.full((top + 1, 3), -1, np.int64)
    for s in range(slabs):
        for v in range(top + 1):
            counts[v] += counts_s[s, v]
            for a in range(3):
                lo[v, a] = min(lo[v, a], lo_s[s, v, a])
                hi[v, a] = max(hi[v, a], hi_s[s, v, a])
    return counts, lo, hi


def default_color(index: int) -> tuple[float, float, float]:
    """A distinct display colour for segment ``index`` when a file gives none (golden angle)."""
    hue = (index * 0.618033988749895) % 1.0
    return tuple(float(c) for c in colorsys.hsv_to_rgb(hue, 0.6, 0.9))  # type: ignore[return-value]


def is_drillable(name: str) -> bool:
    """Whether a segment name denotes the drillable target (bone/phantom block)."""
    return name.strip().lower().replace("_", " ") in DRILLABLE_NAMES


__all__ = [
    "Segment", "SegmentStats", "Segmentation", "SegmentationError",
    "default_color", "is_drillable",
]
