"""Signed distance fields of the critical anatomies: build, store, cache, export, query.

Convention (DESIGN §5): ``SDF < 0`` inside the anatomy, ``> 0`` outside, ``0`` on its
boundary (the voxel faces of the mask); exact Euclidean distance between voxel centres with
the grid's anisotropic spacing, then half the smallest spacing taken off ``|SDF|``. A binary
mask limits the accuracy to about ±h/2 (h the voxel size); on an anisotropic grid the bound is
``h_max − h_min/2`` (the mask's h/2 along the coarse axis plus the correction's mismatch
there), 0.2 mm at 0.2/0.25/0.3 mm spacing. Nothing here hides that.

Storage: each anatomy's field is cropped to its bounding box plus a margin ``M`` (default
10 mm ≥ the largest τf plus the largest burr radius, see ``DEFAULT_MARGIN_MM``), clipped to
one voxel beyond the scanned grid (outside the CT the field is not stored: a point there gets
the far lower bound, which only errs towards more fixture force), and stored as
int16 in steps of 1 µm (±32.767 mm), or a coarser step only for an anatomy whose cropped field
spans more than that (reported in ``steps_mm``). All fields sit in one flat array so one
compiled function queries every anatomy.

Query (``query_point`` / ``SDFSet.query``): at a point in the image frame (LPS mm) — not index
space, so oblique grids work — per anatomy the distance from the burr surface
``d = SDF(p) − r_burr`` (trilinear), the unit direction *away* from the anatomy (the gradient
of the field by central differences of the trilinear interpolant, one voxel either side,
which is continuous in position unlike the raw cell gradient), and a *far* flag. The
direction inherits the binary mask's faceting: on a 0.2–0.3 mm sphere it is within ≈3° (median)
of the true normal a few mm out, but up to ≈25° within a voxel of the surface. Outside an
anatomy's crop the field is unknown but the anatomy is at least the distance to its bounding
box away (≥ M): that lower bound is returned with ``far = True``, never a wrong small number.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit, prange

from .. import __version__
from .edt import signed_distance_int16
from .segmentation import Segmentation

DEFAULT_MARGIN_MM = 10.0  # >= TAU_F_MAX_MM (8) + BURR_RADIUS_MAX_MM (2)
BURR_RADIUS_MAX_MM = 2.0
STEP_MM = 1e-3  # int16 quantisation step: 1 µm
FORMAT_VERSION = 1  # bump when the stored layout or the build algorithm changes

_EDGE = 1e-6  # index units
DELTA = 1.0  # central-difference half-width, voxels (±1 voxel: smoother than ±0.5)
_GEOM_ROWS = 10  # packed geometry: see _pack_geometry


class SDFError(ValueError):
    """Bad SDF input or a stored field that cannot be used: the message says which and why."""


@dataclass(frozen=True)
class SDFQuery:
    """Result of one query, per anatomy in ``SDFSet.names`` order.

    Attributes:
        distance_mm: (A,) distance from the burr surface (SDF − r_burr), mm; a lower bound
            where ``far``.
        direction: (A, 3) unit vectors in the image frame pointing away from each anatomy.
        far: (A,) True where the point is outside that anatomy's stored crop.
        nearest: name of the anatomy with the smallest distance (None if there are none).
    """

    names: tuple[str, ...]
    distance_mm: np.ndarray
    direction: np.ndarray
    far: np.ndarray
    nearest: str | None

    def as_dict(self) -> dict:
        """JSON-ready form: ``{"anatomies": [{name, distance_mm, direction, far}], "nearest"}``."""
        return {
            "anatomies": [
                {"name": n, "distance_mm": float(d), "direction": [float(c) for c in v],
                 "far": bool(f)}
                for n, d, v, f in zip(self.names, self.distance_mm, self.direction, self.far,
                                      strict=True)
            ],
            "nearest": self.nearest,
        }


@dataclass
class SDFSet:
    """The stored fields of all critical anatomies of one segmentation.

    Attributes:
        names, labels, colors: per anatomy (A entries).
        T_image_ijk: 4×4 voxel index → image (LPS mm) of the source grid.
        data: flat int16 array of every crop, C order.
        imeta: (A, 7) int64: offset into ``data``, crop start ijk (3), crop shape (3).
        fmeta: (A, 7) float64: quantisation step (mm), bbox face box lo ijk (3), hi ijk (3).
        margin_mm: the crop margin M the fields were built with.
        info: build parameters, hashes, timings (JSON-serialisable).
    """

    names: tuple[str, ...]
    labels: tuple[int, ...]
    colors: tuple[tuple[float, float, float], ...]
    T_image_ijk: np.ndarray
    data: np.ndarray
    imeta: np.ndarray
    fmeta: np.ndarray
    margin_mm: float
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.T_image_ijk = np.asarray(self.T_image_ijk, np.float64)
        self._geom = _pack_geometry(self.T_image_ijk)

    # ------------------------------------------------------------------ queries
    @property
    def stored_bytes(self) -> int:
        return int(self.data.nbytes + self.imeta.nbytes + self.fmeta.nbytes)

    @property
    def steps_mm(self) -> dict[str, float]:
        return {n: float(s) for n, s in zip(self.names, self.fmeta[:, 0], strict=True)}

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no distance field {name!r}; fields: {', '.join(self.names)}") from None

    def query(self, p_image, burr_radius_mm: float = 0.0,
              smooth_below_mm: float = np.inf) -> SDFQuery:
        """Distances and directions at one point ``p_image`` (3,), image frame mm.

        ``smooth_below_mm``: see :func:`query_point` (default: continuous directions everywhere).
        """
        p = _point(p_image)
        r = _burr(burr_radius_mm)
        A = len(self.names)
        dist, dirs, far = np.empty(A), np.empty((A, 3)), np.empty(A, np.bool_)
        k = query_point(p, r, self._geom, self.data, self.imeta, self.fmeta, dist, dirs, far,
                        float(smooth_below_mm))
        return SDFQuery(self.names, dist, dirs, far, self.names[k] if k >= 0 else None)

    def query_batch(self, points_image, burr_radius_mm: float = 0.0,
                    smooth_below_mm: float = np.inf):
        """Vectorised query of (N, 3) image-frame points.

        Returns:
            distance_mm (N, A), direction (N, A, 3), far (N, A), nearest index (N,) (−1: none).
        """
        pts = np.ascontiguousarray(points_image, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise SDFError(f"points must be a finite (N, 3) array, got shape {pts.shape}")
        r = _burr(burr_radius_mm)
        N, A = len(pts), len(self.names)
        dist, dirs = np.empty((N, A)), np.empty((N, A, 3))
        far, nearest = np.empty((N, A), np.bool_), np.empty(N, np.int64)
        _query_many(pts, r, self._geom, self.data, self.imeta, self.fmeta, dist, dirs, far,
                    nearest, float(smooth_below_mm))
        return dist, dirs, far, nearest

    def check_covers(self, tau_f_mm: float, burr_radius_mm: float) -> None:
        """Refuse a τf + burr radius beyond the crop margin (the far bound would then be < τf)."""
        if tau_f_mm + burr_radius_mm > self.margin_mm + 1e-9:
            raise SDFError(
                f"tau_f {tau_f_mm} mm + burr radius {burr_radius_mm} mm exceeds the distance "
                f"fields' margin {self.margin_mm} mm; rebuild with --margin "
                f"{math.ceil(tau_f_mm + burr_radius_mm)} or more"
            )

    # ------------------------------------------------------------------ fields
    def field(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(float32 SDF of the crop in mm, shape (I, J, K); 4×4 T_image_ijk of the crop)."""
        a = self.index(name)
        off, start, shape = self.imeta[a, 0], self.imeta[a, 1:4], self.imeta[a, 4:7]
        n = int(np.prod(shape))
        values = self.data[off:off + n].reshape(tuple(int(s) for s in shape))
        T = self.T_image_ijk.copy()
        T[:3, 3] = self.T_image_ijk[:3, :3] @ start + self.T_image_ijk[:3, 3]
        return values.astype(np.float32) * np.float32(self.fmeta[a, 0]), T

    def export_nrrd(self, name: str, path: str | Path) -> Path:
        """Write one field as a float32 NRRD in the image frame (LPS), to open over the CT."""
        import nrrd

        values, T = self.field(name)
        header = {
            "space": "left-posterior-superior",
            "space directions": T[:3, :3].T,  # one row per axis
            "space origin": T[:3, 3],
            "kinds": ["domain"] * 3,
            "encoding": "gzip",
            "vfconsole_anatomy": name,
            "vfconsole_units": "mm; negative inside, burr radius not subtracted",
        }
        path = Path(path)
        nrrd.write(str(path), values, header, index_order="F")
        return path

    # ------------------------------------------------------------------ storage
    def save(self, folder: str | Path) -> Path:
        """Write ``sdf.json`` + ``data.npy`` into ``folder`` (created)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        np.save(folder / "data.npy", self.data)
        meta = {
            "format_version": FORMAT_VERSION,
            "names": list(self.names), "labels": list(self.labels),
            "colors": [list(c) for c in self.colors],
            "T_image_ijk": self.T_image_ijk.tolist(),
            "imeta": self.imeta.tolist(), "fmeta": self.fmeta.tolist(),
            "margin_mm": self.margin_mm, "info": self.info,
        }
        tmp = folder / "sdf.json.tmp"
        tmp.write_text(json.dumps(meta, indent=1))
        tmp.replace(folder / "sdf.json")  # written last: a folder with sdf.json is complete
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> SDFSet:
        """Read a folder written by :meth:`save`; clear errors for missing/mismatched files."""
        folder = Path(folder)
        meta_path = folder / "sdf.json"
        if not meta_path.is_file():
            raise SDFError(f"{folder}: not a distance-field folder (no sdf.json); build one "
                           "with 'vfconsole sdf build SOURCE --out DIR'")
        try:
            meta = json.loads(meta_path.read_text())
            data = np.load(folder / "data.npy", mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise SDFError(f"{folder}: unreadable distance fields ({exc})") from exc
        if meta.get("format_version") != FORMAT_VERSION:
            raise SDFError(f"{meta_path}: format version {meta.get('format_version')}, this "
                           f"vfconsole reads {FORMAT_VERSION}; rebuild the fields")
        imeta = np.asarray(meta["imeta"], np.int64).reshape(-1, 7)
        need = int((imeta[:, 4:7].prod(axis=1)).sum()) if len(imeta) else 0
        if data.dtype != np.int16 or data.ndim != 1 or data.size != need:
            raise SDFError(f"{folder}/data.npy: expected {need} int16 values, found "
                           f"{data.size} {data.dtype}: the folder is truncated or mixed")
        return cls(
            names=tuple(meta["names"]), labels=tuple(meta["labels"]),
            colors=tuple(tuple(c) for c in meta["colors"]),
            T_image_ijk=np.asarray(meta["T_image_ijk"]), data=data, imeta=imeta,
            fmeta=np.asarray(meta["fmeta"], np.float64).reshape(-1, 7),
            margin_mm=float(meta["margin_mm"]), info=meta.get("info", {}),
        )


# ====================================================================== build
def plane_spacing(T_image_ijk: np.ndarray) -> np.ndarray:
    """Distance (mm) between neighbouring index planes of each axis, shape (3,).

    Equals the voxel size for orthogonal axes; for an oblique grid it is smaller, which is
    what makes the far-field bound (distance to a bounding half-space) a true lower bound.
    """
    Minv = np.linalg.inv(np.asarray(T_image_ijk)[:3, :3])
    return 1.0 / np.linalg.norm(Minv, axis=1)


def build_params_hash(seg_hash: str, names: list[str], margin_mm: float) -> str:
    """Cache key of a build: segmentation content, chosen anatomies, margin, format."""
    key = json.dumps([seg_hash, names, round(float(margin_mm), 6), FORMAT_VERSION])
    return hashlib.blake2b(key.encode(), digest_size=16).hexdigest()


def build_sdf(seg: Segmentation, critical: list[str] | None = None,
              margin_mm: float = DEFAULT_MARGIN_MM, progress: bool | None = None,
              seg_hash: str | None = None) -> SDFSet:
    """Build the signed distance field of each critical anatomy of ``seg``.

    Args:
        seg: the segmentation.
        critical: names to build (default: every segment but the drillable bone).
        margin_mm: crop margin M around each anatomy's bounding box (mm, ≥ largest τf + burr
            radius; points farther out get the far lower bound).
        progress: show a progress bar (default: when stderr is a terminal).
        seg_hash: ``seg.content_hash()`` when the caller has it already (recorded in ``info``).
    """
    if not (math.isfinite(margin_mm) and margin_mm > 0):
        raise SDFError(f"margin {margin_mm!r} mm: must be a positive number")
    names = seg.critical_names() if critical is None else list(critical)
    for n in names:
        seg.segment(n)  # KeyError with the list of names
    if not names:
        raise SDFError(f"{seg.source}: no critical anatomies to build fields for")
    stats = {s.name: s for s in seg.stats()}
    spacing = seg.spacing_mm
    gaps = plane_spacing(seg.T_image_ijk)
    pad = np.ceil(margin_mm / gaps).astype(np.int64) + 1
    t0 = time.perf_counter()
    boxes = {}
    for name in names:
        st = stats[name]
        if st.voxels == 0:
            raise SDFError(f"{seg.source}: segment {name!r} is empty; it has no distance field")
        lo, hi = np.array(st.bbox_ijk[0]), np.array(st.bbox_ijk[1])
        # Crop to bbox + margin, but not beyond one voxel outside the scanned grid: nothing
        # is known out there, and a structure cut by the grid edge ends at that voxel.
        start = np.maximum(lo - pad, -1)
        stop = np.minimum(hi + pad + 1, np.asarray(seg.shape) + 1)
        boxes[name] = (lo, hi, start, stop)
    sizes = [int(np.prod(b[3] - b[2])) for b in boxes.values()]
    # One output array and one work buffer for all anatomies: no concatenation copy, and
    # fresh pages (whose first touch costs as much as a pass) are faulted in once.
    data = np.empty(sum(sizes), np.int16)
    work = np.empty(max(sizes), np.float32)
    imeta, fmeta, timings = [], [], {}
    offset = 0
    for name, n in zip(_progress(names, progress), sizes, strict=True):
        t = time.perf_counter()
        lo, hi, start, stop = boxes[name]
        shape = tuple(int(v) for v in stop - start)
        mask = _crop_mask(seg, name, start, stop)
        inner = tuple(slice(int(a), int(b)) for a, b in zip(lo - start - 1, hi - start + 2,
                                                            strict=True))
        step = signed_distance_int16(mask, spacing, inner, STEP_MM,
                                     data[offset:offset + n].reshape(shape),
                                     work[:n].reshape(shape))
        imeta.append([offset, *start.tolist(), *shape])
        fmeta.append([step, *(lo - 0.5).tolist(), *(hi + 0.5).tolist()])
        offset += n
        timings[name] = round(time.perf_counter() - t, 4)
    build_s = round(time.perf_counter() - t0, 4)
    by_name = {s.name: s for s in seg.segments}
    info = {
        "vfconsole_version": __version__, "source": seg.source,
        "source_space": seg.source_space,
        "segmentation_hash": seg_hash or seg.content_hash(),
        "margin_mm": margin_mm, "spacing_mm": spacing.tolist(),
        "build_s": build_s, "per_anatomy_s": timings,
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return SDFSet(
        names=tuple(names), labels=tuple(by_name[n].label for n in names),
        colors=tuple(by_name[n].color for n in names), T_image_ijk=seg.T_image_ijk,
        data=data, imeta=np.asarray(imeta, np.int64).reshape(-1, 7),
        fmeta=np.asarray(fmeta, np.float64).reshape(-1, 7), margin_mm=float(margin_mm),
        info=info,
    )


def _crop_mask(seg: Segmentation, name: str, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Mask of ``name`` on index box [start, stop), zero-padded where it leaves the grid.

    Built in the memory order of the label layers (NRRD layers are Fortran-ordered), so the
    kernel walks both arrays contiguously; the EDT makes its own C-ordered copy.
    """
    shape = np.asarray(seg.shape)
    seg_def = seg.segment(name)
    fortran = all(seg.layers[L].flags.f_contiguous and not seg.layers[L].flags.c_contiguous
                  for L in seg_def.layers)
    mask = np.zeros(tuple((stop - start).tolist()), np.bool_, order="F" if fortran else "C")
    a, b = np.maximum(start, 0), np.minimum(stop, shape)
    src = tuple(slice(int(x), int(y)) for x, y in zip(a, b, strict=True))
    dst = tuple(slice(int(x), int(y)) for x, y in zip(a - start, b - start, strict=True))
    for L in seg_def.layers:
        layer_box, mask_box = seg.layers[L][src], mask[dst]
        if fortran:  # transposed views are C-ordered: the kernel's k loop runs along memory
            layer_box, mask_box = layer_box.T, mask_box.T
        _or_equal(layer_box, seg_def.label, mask_box)
    return mask


@njit(cache=True, nogil=True, parallel=True)
def _or_equal(layer, label, out):
    """out |= (layer == label), elementwise over two 3-D arrays of one shape (any layout)."""
    ni, nj, nk = layer.shape
    for i in prange(ni):
        for j in range(nj):
            for k in range(nk):
                if layer[i, j, k] == label:
                    out[i, j, k] = True


def _progress(names, enabled):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return names
    from tqdm import tqdm

    return tqdm(names, desc="distance fields", unit="anatomy", file=sys.stderr)


def cache_dir() -> Path:
    """Where built fields are cached: ``$VFCONSOLE_CACHE`` or ``~/.cache/vfconsole``."""
    root = os.environ.get("VFCONSOLE_CACHE") or Path.home() / ".cache" / "vfconsole"
    return Path(root) / "sdf"


def load_or_build(seg: Segmentation, critical: list[str] | None = None,
                  margin_mm: float = DEFAULT_MARGIN_MM, progress: bool | None = None,
                  cache: Path | None = None) -> tuple[SDFSet, bool]:
    """Fields for ``seg`` from the cache, or built and cached. Returns (fields, from_cache).

    The key hashes the segmentation's voxels, segment table and geometry together with the
    build parameters, so a changed input never reuses a stale field.
    """
    names = seg.critical_names() if critical is None else list(critical)
    seg_hash = seg.content_hash()
    key = build_params_hash(seg_hash, names, margin_mm)
    folder = (cache or cache_dir()) / key
    if (folder / "sdf.json").is_file():
        try:
            return SDFSet.load(folder), True
        except SDFError:
            pass  # a damaged cache entry is rebuilt below
    fields = build_sdf(seg, names, margin_mm, progress, seg_hash)
    fields.info["cache_key"] = key
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    fields.save(tmp)
    try:
        tmp.replace(folder)
    except OSError:
        pass  # another process cached it first; ours is equally valid
    return fields, False


# ====================================================================== query kernel
def _pack_geometry(T_image_ijk: np.ndarray) -> np.ndarray:
    """(10, 4) float64: rows 0–2 T_ijk_image; rows 3–5 cols 0–2 M⁻ᵀ (index-space gradient →
    image gradient); row 6 cols 0–2 plane spacing (mm), col 3 = 1 if the voxel axes are
    orthogonal; rows 7–9 cols 0–2 M (index displacement → image displacement)."""
    T = np.asarray(T_image_ijk, np.float64)
    geom = np.zeros((_GEOM_ROWS, 4))
    geom[0:3, :] = np.linalg.inv(T)[0:3, :]
    geom[3:6, 0:3] = np.linalg.inv(T[:3, :3]).T
    geom[6, 0:3] = plane_spacing(T)
    cols = T[:3, :3] / np.linalg.norm(T[:3, :3], axis=0)
    gram = cols.T @ cols
    geom[6, 3] = 1.0 if np.allclose(gram, np.eye(3), atol=1e-9) else 0.0
    geom[7:10, 0:3] = T[:3, :3]
    return geom


@njit(cache=True, nogil=True, inline="always")
def _sample_grad(data, off, n0, n1, n2, x, y, z):
    """Trilinear value of a crop and its cell gradient (index coords, clamped to the crop).

    Returns (value, d/dx, d/dy, d/dz) in stored units per index step. The cell gradient is
    discontinuous across cell faces; it is only used where its direction does not matter.
    """
    x = min(max(x, 0.0), n0 - 1.0)
    y = min(max(y, 0.0), n1 - 1.0)
    z = min(max(z, 0.0), n2 - 1.0)
    i = min(int(x), n0 - 2) if n0 > 1 else 0
    j = min(int(y), n1 - 2) if n1 > 1 else 0
    k = min(int(z), n2 - 2) if n2 > 1 else 0
    fx, fy, fz = x - i, y - j, z - k
    i1 = i + 1 if n0 > 1 else i
    j1 = j + 1 if n1 > 1 else j
    k1 = k + 1 if n2 > 1 else k
    s1, s0 = n2, n1 * n2
    c000 = data[off + i * s0 + j * s1 + k]
    c001 = data[off + i * s0 + j * s1 + k1]
    c010 = data[off + i * s0 + j1 * s1 + k]
    c011 = data[off + i * s0 + j1 * s1 + k1]
    c100 = data[off + i1 * s0 + j * s1 + k]
    c101 = data[off + i1 * s0 + j * s1 + k1]
    c110 = data[off + i1 * s0 + j1 * s1 + k]
    c111 = data[off + i1 * s0 + j1 * s1 + k1]
    c00 = c000 + (c001 - c000) * fz
    c01 = c010 + (c011 - c010) * fz
    c10 = c100 + (c101 - c100) * fz
    c11 = c110 + (c111 - c110) * fz
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    gz0 = (c001 - c000) + ((c011 - c010) - (c001 - c000)) * fy
    gz1 = (c101 - c100) + ((c111 - c110) - (c101 - c100)) * fy
    gy = (c01 - c00) + ((c11 - c10) - (c01 - c00)) * fx
    return c0 + (c1 - c0) * fx, c1 - c0, gy, gz0 + (gz1 - gz0) * fx


@njit(cache=True, nogil=True, inline="always")
def _sample(data, off, n0, n1, n2, x, y, z):
    """Trilinear value of a crop (index coords, clamped to the crop) in stored units."""
    return _sample_grad(data, off, n0, n1, n2, x, y, z)[0]


@njit(cache=True)  # holds the GIL: see DESIGN §6 note in console/control/loop.py
def query_point(p, burr_r, geom, data, imeta, fmeta, out_dist, out_dir, out_far,
                smooth_below_mm=np.inf):
    """Query every anatomy at image point ``p`` (3,) mm; fills the outputs, allocates nothing.

    Args:
        p: (3,) float64 point, image frame (LPS) mm.
        burr_r: burr radius, mm (subtracted from the SDF).
        smooth_below_mm: where the burr-surface distance is below this, the direction is the
            continuous central-difference gradient; beyond it, the cheaper trilinear cell
            gradient (discontinuous between cells). The loop passes the largest τf: the
            fixture ignores directions at d ≥ τf, and the query is then ≈4× cheaper.
        geom, data, imeta, fmeta: the packed fields of an :class:`SDFSet`.
        out_dist: (A,) distance from the burr surface, mm (a lower bound where far).
        out_dir: (A, 3) unit direction away from each anatomy, image frame.
        out_far: (A,) True outside an anatomy's crop.
    Returns:
        Index of the nearest anatomy, −1 if there are none.
    """
    # Continuous index coordinates of p.
    u0 = geom[0, 0] * p[0] + geom[0, 1] * p[1] + geom[0, 2] * p[2] + geom[0, 3]
    u1 = geom[1, 0] * p[0] + geom[1, 1] * p[1] + geom[1, 2] * p[2] + geom[1, 3]
    u2 = geom[2, 0] * p[0] + geom[2, 1] * p[1] + geom[2, 2] * p[2] + geom[2, 3]
    best = -1
    best_d = np.inf
    for a in range(imeta.shape[0]):
        off = imeta[a, 0]
        n0, n1, n2 = imeta[a, 4], imeta[a, 5], imeta[a, 6]
        x, y, z = u0 - imeta[a, 1], u1 - imeta[a, 2], u2 - imeta[a, 3]
        # A hair of slack so that points computed onto the crop's edge voxels count as inside.
        inside = ((-_EDGE <= x <= n0 - 1.0 + _EDGE) and (-_EDGE <= y <= n1 - 1.0 + _EDGE)
                  and (-_EDGE <= z <= n2 - 1.0 + _EDGE))
        if inside:
            step = fmeta[a, 0]
            v, g0, g1, g2 = _sample_grad(data, off, n0, n1, n2, x, y, z)
            d = v * step
            if d - burr_r < smooth_below_mm:
                # Central differences of the trilinear field, ±DELTA voxels: continuous in p.
                g0 = (_sample(data, off, n0, n1, n2, x + DELTA, y, z)
                      - _sample(data, off, n0, n1, n2, x - DELTA, y, z))
                g1 = (_sample(data, off, n0, n1, n2, x, y + DELTA, z)
                      - _sample(data, off, n0, n1, n2, x, y - DELTA, z))
                g2 = (_sample(data, off, n0, n1, n2, x, y, z + DELTA)
                      - _sample(data, off, n0, n1, n2, x, y, z - DELTA))
            out_far[a] = False
        else:
            # Lower bound: distance to the anatomy's bounding box (voxel faces), in mm.
            e0 = _excess(u0, fmeta[a, 1], fmeta[a, 4])
            e1 = _excess(u1, fmeta[a, 2], fmeta[a, 5])
            e2 = _excess(u2, fmeta[a, 3], fmeta[a, 6])
            h0, h1, h2 = geom[6, 0] * e0, geom[6, 1] * e1, geom[6, 2] * e2
            if geom[6, 3] > 0.5:
                d = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
            else:
                d = max(abs(h0), abs(h1), abs(h2))
            out_far[a] = True
        if inside:
            # Index-space gradient → image frame: grad_image = M^-T grad_ijk.
            v0 = geom[3, 0] * g0 + geom[3, 1] * g1 + geom[3, 2] * g2
            v1 = geom[4, 0] * g0 + geom[4, 1] * g1 + geom[4, 2] * g2
            v2 = geom[5, 0] * g0 + geom[5, 1] * g1 + geom[5, 2] * g2
        else:
            # Away from the box: its nearest point → p, an index displacement mapped by M.
            v0 = geom[7, 0] * e0 + geom[7, 1] * e1 + geom[7, 2] * e2
            v1 = geom[8, 0] * e0 + geom[8, 1] * e1 + geom[8, 2] * e2
            v2 = geom[9, 0] * e0 + geom[9, 1] * e1 + geom[9, 2] * e2
        norm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if norm > 0.0:
            out_dir[a, 0], out_dir[a, 1], out_dir[a, 2] = v0 / norm, v1 / norm, v2 / norm
        else:
            # A flat spot (e.g. the exact centre of a symmetric anatomy): no preferred
            # direction exists; report zero rather than invent one.
            out_dir[a, 0], out_dir[a, 1], out_dir[a, 2] = 0.0, 0.0, 0.0
        d -= burr_r
        out_dist[a] = d
        if d < best_d:
            best_d = d
            best = a
    return best


@njit(cache=True, nogil=True, inline="always")
def _excess(u, lo, hi):
    """Signed index distance of u beyond [lo, hi] (0 inside)."""
    if u < lo:
        return u - lo
    if u > hi:
        return u - hi
    return 0.0


@njit(cache=True, nogil=True, parallel=True)
def _query_many(pts, burr_r, geom, data, imeta, fmeta, dist, dirs, far, nearest,
                smooth_below_mm):
    for n in prange(pts.shape[0]):
        nearest[n] = query_point(pts[n], burr_r, geom, data, imeta, fmeta, dist[n], dirs[n],
                                 far[n], smooth_below_mm)


def _point(p) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise SDFError(f"point must be 3 finite numbers (image mm), got {p!r}")
    return arr


def _burr(r) -> float:
    r = float(r)
    if not (math.isfinite(r) and 0.0 <= r <= BURR_RADIUS_MAX_MM):
        raise SDFError(f"burr radius {r} mm: must be within 0..{BURR_RADIUS_MAX_MM} mm")
    return r


__all__ = ["SDFSet", "SDFQuery", "SDFError", "build_sdf", "load_or_build", "query_point",
           "DEFAULT_MARGIN_MM"]
