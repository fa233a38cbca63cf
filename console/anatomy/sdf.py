"""Signed distance fields of the critical anatomies: build, store, cache, export, query.

Convention (docs/distance-fields.md): ``SDF < 0`` inside the anatomy, ``> 0`` outside, ``0`` on its
boundary (the voxel faces of the mask); exact Euclidean distance between voxel centres with
the grid's anisotropic spacing, then half the smallest spacing taken off ``|SDF|``. A binary
mask limits the accuracy to about ±h/2 (h the voxel size); on an anisotropic grid the bound is
``h_max − h_min/2`` (the mask's h/2 along the coarse axis plus the correction's mismatch
there), 0.2 mm at 0.2/0.25/0.3 mm spacing. Nothing here hides that.

Crop: each anatomy's field covers its bounding box plus a margin ``M`` (default 10 mm ≥ the
largest τf plus the largest burr radius, see ``DEFAULT_MARGIN_MM``), clipped to one voxel
beyond the scanned grid (outside the CT the field is not stored: a point there gets the far
lower bound, which only errs towards more fixture force).

Storage: two levels and a feature level per anatomy (why: the exact field over a 10 mm margin
is ~555 M voxels for ear3_512's 15 anatomies, 1.1 GB and 10 s to build; the fixture needs it
exact wherever the burr centre can be while a force acts, SDF ≤ τf max + r_burr max: the whole
margin; docs/distance-fields.md gives the measured alternatives):

1. **Coarse level** over the whole crop: the exact fine-grid signed distance sampled at every
   k-th voxel (``k`` = ``coarse_stride``: the largest of 4, 2, 1 with ``k·h_max ≤ 0.4 mm``;
   k = 1 means one exact level, also the default for a small grid, ≤ ``ONE_LEVEL_MAX_VOXELS``
   (200³; e.g. the embedded phantom, whose first start then compiles only the one-level
   kernels)), computed by :func:`~console.anatomy.sparse_edt.coarse_squared_edt`. Between the
   samples it is trilinear. The query reads it alone only where it puts the burr beyond
   ``smooth_below_mm + COARSE_UNDER_MM`` (no force acts there); it places the fine band.
2. **Fine level**: the exact full-resolution field in bricks of 8³ voxels wherever the coarse
   interpolant ``c`` is below ``band_mm + BLEND_MM`` somewhere in a coarse cell (that includes
   every anatomy's whole interior, see below), computed by
   :func:`~console.anatomy.sparse_edt.band_signed_distance_into`, whose windows come from the
   feature level's distances (a voxel's nearest feature is within its distance, which the
   lattice samples bound by Lipschitz continuity). Stored as a brick index table over the
   crop's brick grid (int32, −1 = none) and a pool of int16 bricks.
3. **Feature level**: at every ``kf``-th voxel (:func:`feature_stride`) the nearest inside voxel
   (a feature transform, the same passes as the coarse level), packed as an int32 index into
   the anatomy's box. At a point the query takes the features of the 3×3×3 nearest lattice
   nodes as candidates: ``F* = min |p − f| − h_min/2`` is a distance to a real inside voxel
   (never below the exact field) and the exact field wherever a candidate is the nearest
   feature, at every distance; the central-difference samples use the same candidates.

The field at a point is ``F*`` where ``c ≥ band_mm + BLEND_MM``, the fine trilinear value ``F``
where ``c ≤ band_mm``, and ``F* + w·(F − F*)``, ``w = (band_mm + BLEND_MM − c)/BLEND_MM``,
between: ``c`` is continuous in position, so the blend weight, the field and its central
differences (the direction) are continuous across the transition. Every point with
``c < band_mm + BLEND_MM`` lies in a coarse cell whose fine bricks are stored (checked at
build and load).

Accuracy (asserted in tests/test_sdf.py and tests/test_sdf_exact_zone.py, measured by
bench/sdf_build.py through :mod:`console.anatomy.accuracy`):

* Where ``c ≤ band_mm`` (default 1.6 mm) the values are those of the exact full-resolution
  field (the same kernel arithmetic; int16 at 1 µm). Every point inside an anatomy is there:
  ``c`` at an inside point is below the coarse cell diagonal ``D = k·|h|`` (≤ 0.69 mm <
  band_mm, by the field's 1-Lipschitz continuity between voxel centres), so interiors are
  always exact.
* Elsewhere the feature level: at voxel centres the exact field up to the candidates' rare
  misses (measured on jhu_011 ≤ +0.018 mm, the direction against the exact field's gradient
  p99 ≤ 0.3°, max 2.8–7.4° per anatomy away from medial-axis ridges; docs/distance-fields.md).
* The coarse level alone (read only beyond the force's reach) overestimates the exact field
  by ≤ ``COARSE_OVER_MM`` and underestimates it by ≤ ``COARSE_UNDER_MM`` (at ridges of the
  field; asserted bounds, measured 0.031 and 0.20 mm on ear3_512 and RT143_256).

Quantisation: int16 steps of 1 µm (±32.767 mm) per level, or a coarser step only for a level
whose values span more than that (``steps_mm`` reports the coarser of an anatomy's two).
All anatomies' levels sit in one flat int16 array and one flat int32 array (brick tables and
feature lattices), so one compiled function queries every anatomy.

Sheared grids (docs/distance-fields.md "Sheared grids"): the separable transform above
assumes orthogonal index axes. A segmentation grid sheared beyond ``MAX_SHEAR_DEG`` (a
gantry-tilted CT) is not refused: its fields are built on an orthogonal grid in image space
(:func:`orthogonal_grid`: the QR frame of its axes, isotropic at its finest spacing, finer
where a one-voxel-thin layer of its cells would fall between the new centres), whose exact
``T_image_ijk`` is what is stored, so the query is unchanged. One level: the lattice
transform (:func:`_lattice_signed`), the distances from the new grid's nodes to the scan's
own voxel centres, exact in physical space (within the mask's limit, half the sheared voxel's
diagonal), whatever the scan's size. Two levels only where a caller asks for a stride: each
crop's labels resampled onto the new grid, nearest neighbour, and built there (that limit plus
half the new spacing). Stored fields are always on an orthogonal
grid; a sheared stored one is refused at load.

Query (``query_point`` / ``SDFSet.query``): at a point in the image frame (LPS mm) — not index
space, so oblique grids work — per anatomy the distance from the burr surface
``d = SDF(p) − r_burr``, the unit direction *away* from the anatomy (the gradient of the field
by central differences, one voxel either side, which is continuous in position unlike the raw
cell gradient), and a *far* flag. The direction inherits the binary mask's faceting: on a
0.2–0.3 mm sphere it is within ≈3° (median) of the true normal a few mm out, but up to ≈25°
within a voxel of the surface. Outside an anatomy's crop the field is unknown but the anatomy
is at least the distance to its bounding box away (≥ M): that lower bound is returned with
``far = True``, never a wrong small number.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit, prange

from .. import __version__
from ..pages import small_pages
from .edt import lattice_squared_edt, squared_edt
from .segmentation import Segmentation, SegmentStats
from .sparse_edt import (
    BRICK,
    Scratch,
    band_signed_distance_into,
    coarse_squared_edt,
    feature_bits,
    pool_index,
)

assert BRICK == 8  # _fine_corner indexes bricks with shifts by 3

DEFAULT_MARGIN_MM = 10.0  # >= TAU_F_MAX_MM (8) + BURR_RADIUS_MAX_MM (2)
BURR_RADIUS_MAX_MM = 2.0
STEP_MM = 1e-3  # int16 quantisation step: 1 µm
FORMAT_VERSION = 3  # bump when the stored layout or the build algorithm changes
DEFAULT_BAND_MM = 1.6  # exact (fine level only) where the coarse interpolant is below this
BLEND_MM = 0.4  # width of the fine → coarse blend beyond the band
MAX_COARSE_SPACING_MM = 0.4  # coarse stride k: the largest of 4, 2, 1 with k·h_max ≤ this
FEATURE_STRIDE = 2  # the feature level's largest stride (see feature_stride)
#: A segmentation grid of at most this many voxels (200³) gets one exact level by default
#: (stride 1): it builds in a fraction of a second and stores a few tens of MB, and it needs
#: only the one-level kernels, whose first-start compile is a third of the two-level ones'
#: (the embedded phantom, 5.4 M voxels). Real CTs (256³ and up) get two levels.
ONE_LEVEL_MAX_VOXELS = 8_000_000
COARSE_OVER_MM = 0.045  # asserted bound on the stored field's overestimate (see above)
COARSE_UNDER_MM = 0.25  # asserted bound on its underestimate (ridges of the field; safe side)
_NO_FINE = -1.0e30  # blend edge of an anatomy without a fine level (k = 1): never below it

_EDGE = 1e-6  # index units
DELTA = 1.0  # central-difference half-width, voxels (±1 voxel: smoother than ±0.5)
_GEOM_ROWS = 11  # packed geometry: see _pack_geometry

# imeta columns (int64), one row per anatomy.
_I_COFF, _I_POFF, _I_TOFF, _I_NPOOL = 0, 1, 2, 3  # data offsets of coarse level and pool,
_I_START, _I_N, _I_M, _I_NB, _I_K = 4, 7, 10, 13, 16  # table offset, pool bricks; then 3-vecs
_I_FOFF, _I_KF, _I_MF, _I_BOX, _I_BITS = 17, 18, 19, 22, 25  # the feature level (see SDFSet)
_IMETA_COLS = 27
# fmeta columns (float64).
_F_STEPC, _F_STEPF, _F_BLEND, _F_INVW, _F_LO, _F_HI = 0, 1, 2, 3, 4, 7
_FMETA_COLS = 10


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
        """JSON-ready form: ``{"anatomies": [{name, distance_mm, distance_finite, direction,
        far}], "nearest"}``; a non-finite distance (a point so far that it overflows) is
        written ``null`` with ``distance_finite: false`` (JSON has no Infinity)."""
        return {
            "anatomies": [
                {"name": n, "distance_mm": float(d) if math.isfinite(d) else None,
                 "distance_finite": bool(math.isfinite(d)),
                 "direction": [float(c) if math.isfinite(c) else None for c in v],
                 "far": bool(f)}
                for n, d, v, f in zip(self.names, self.distance_mm, self.direction, self.far,
                                      strict=True)
            ],
            "nearest": self.nearest,
        }


@dataclass
class SDFSet:
    """The stored two-level fields of all critical anatomies of one segmentation.

    Attributes:
        names, labels, colors: per anatomy (A entries).
        T_image_ijk: 4×4 voxel index → image (LPS mm) of the grid the fields are on: the
            segmentation's, or for a sheared one the orthogonal grid its crops were resampled
            onto (``info["resampled"]``); always orthogonal.
        data: flat int16 array: per anatomy its coarse level (m0, m1, m2) C order, then its
            pool of fine bricks (count, 8, 8, 8).
        bricks: flat int32 array: per anatomy with two levels its brick table (nb0, nb1, nb2),
            −1 = no brick, then its feature lattice (mf0, mf1, mf2): per node kf·t the
            nearest inside voxel's index in the feature box, packed (``feature_bits``).
        imeta: (A, 27) int64: data offset of the coarse level, of the pool, table offset, pool
            bricks, crop start ijk (3), crop shape n (3), coarse shape m (3), brick grid nb (3),
            coarse stride k; feature lattice offset, its stride kf (0: none), its shape (3),
            the feature box's origin in the crop (3), bits of k and of j + k in a code.
        fmeta: (A, 10) float64: coarse step, fine step (mm), blend edge (mm; coarse only at
            and beyond), 1/blend width (1/mm), bbox face box lo ijk (3), hi ijk (3).
        margin_mm: the crop margin M the fields were built with.
        info: build parameters, the segmentation's content hash (None when the builder
            was not given it), cache key, timings (JSON-serialisable).

    ``kernel_args`` is the tuple ``(geom, data, bricks, imeta, fmeta)`` that
    :func:`query_point` takes after the point and burr radius.
    """

    names: tuple[str, ...]
    labels: tuple[int, ...]
    colors: tuple[tuple[float, float, float], ...]
    T_image_ijk: np.ndarray
    data: np.ndarray
    bricks: np.ndarray
    imeta: np.ndarray
    fmeta: np.ndarray
    margin_mm: float
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.T_image_ijk = np.asarray(self.T_image_ijk, np.float64)
        self._geom = _pack_geometry(self.T_image_ijk)
        self.kernel_args = (self._geom, self.data, self.bricks, self.imeta, self.fmeta)

    # ------------------------------------------------------------------ queries
    @property
    def stored_bytes(self) -> int:
        return int(self.data.nbytes + self.bricks.nbytes + self.imeta.nbytes
                   + self.fmeta.nbytes)

    @property
    def steps_mm(self) -> dict[str, float]:
        """Per anatomy the coarser of its two quantisation steps, mm."""
        out = {}
        for a, n in enumerate(self.names):
            step = self.fmeta[a, _F_STEPC]
            if self.imeta[a, _I_NPOOL] > 0:
                step = max(step, self.fmeta[a, _F_STEPF])
            out[n] = float(step)
        return out

    def levels(self, name: str) -> dict:
        """Storage of one anatomy: coarse stride and shape, fine bricks, blend edges (mm)."""
        a = self.index(name)
        im, fm = self.imeta[a], self.fmeta[a]
        fine = int(im[_I_NPOOL]) > 0
        return {
            "crop_start": [int(v) for v in im[_I_START:_I_START + 3]],
            "crop_shape": [int(v) for v in im[_I_N:_I_N + 3]],
            "coarse_stride": int(im[_I_K]),
            "coarse_shape": [int(v) for v in im[_I_M:_I_M + 3]],
            "fine_bricks": int(im[_I_NPOOL]),
            "fine_voxels": int(im[_I_NPOOL]) * BRICK ** 3,
            "band_mm": float(fm[_F_BLEND] - 1.0 / fm[_F_INVW]) if fine else None,
            "blend_edge_mm": float(fm[_F_BLEND]) if fine else None,
            "step_coarse_mm": float(fm[_F_STEPC]),
            "step_fine_mm": float(fm[_F_STEPF]) if fine else None,
        }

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
        k = query_point(p, r, *self.kernel_args, dist, dirs, far, float(smooth_below_mm))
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
        _query_many(pts, r, *self.kernel_args, dist, dirs, far, nearest,
                    float(smooth_below_mm))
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
        """(float32 SDF of the crop in mm, shape (I, J, K); 4×4 T_image_ijk of the crop).

        Full resolution, reconstructed from the two levels: at every voxel centre the value the
        query returns there.
        """
        a = self.index(name)
        start, shape = self.imeta[a, _I_START:_I_START + 3], self.imeta[a, _I_N:_I_N + 3]
        values = np.empty(tuple(int(s) for s in shape), np.float32)
        _reconstruct(*self.kernel_args, a, values)
        T = self.T_image_ijk.copy()
        T[:3, 3] = self.T_image_ijk[:3, :3] @ start + self.T_image_ijk[:3, 3]
        return values, T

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
        """Write ``sdf.json`` + ``data.npy`` + ``bricks.npy`` into ``folder`` (created).

        Every file goes to a temporary name first; only once all are written are they renamed,
        ``sdf.json`` last (a folder with ``sdf.json`` is complete). A failure (a full or
        read-only disk) leaves the folder as it was — a folder this call created is removed —
        and raises :class:`SDFError` naming the folder and the reason.
        """
        folder = Path(folder)
        created = not folder.exists()
        temps: list[tuple[Path, Path]] = []
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for name, arr in (("data.npy", self.data), ("bricks.npy", self.bricks)):
                tmp = folder / f".{name}.tmp{os.getpid()}"
                temps.append((tmp, folder / name))
                with open(tmp, "wb") as fh:
                    np.save(fh, np.asarray(arr))
            meta = {
                "format_version": FORMAT_VERSION, "brick": BRICK,
                "names": list(self.names), "labels": list(self.labels),
                "colors": [list(c) for c in self.colors],
                "T_image_ijk": self.T_image_ijk.tolist(),
                "imeta": self.imeta.tolist(), "fmeta": self.fmeta.tolist(),
                "margin_mm": self.margin_mm, "info": self.info,
                "manifest": {final.name: _file_entry(tmp) for tmp, final in temps},
            }
            tmp = folder / f".sdf.json.tmp{os.getpid()}"
            temps.append((tmp, folder / "sdf.json"))
            tmp.write_text(json.dumps(meta, indent=1))
        except BaseException as exc:
            for tmp, _ in temps:
                tmp.unlink(missing_ok=True)
            if created:
                shutil.rmtree(folder, ignore_errors=True)
            if isinstance(exc, OSError):
                raise SDFError(f"{folder}: could not write the distance fields "
                               f"({exc.strerror or exc}); nothing was left there") from exc
            raise
        for tmp, final in temps:  # sdf.json last
            tmp.replace(final)
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> SDFSet:
        """Read a folder written by :meth:`save`; clear errors for missing/mismatched files.

        Every offset and brick index is checked before the compiled query may read through
        them (a damaged file must not make it read outside the arrays).
        """
        folder = Path(folder)
        meta_path = folder / "sdf.json"
        if not meta_path.is_file():
            raise SDFError(f"{folder}: not a distance-field folder (no sdf.json); build one "
                           "with 'vfconsole sdf build SOURCE --out DIR'")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:  # (invalid UTF-8 is a ValueError too)
            raise SDFError(f"{meta_path}: unreadable ({exc}); rebuild the fields") from exc
        if not isinstance(meta, dict):
            raise SDFError(f"{meta_path}: not a JSON object ({type(meta).__name__}); rebuild "
                           "the fields")
        arrays = {}
        for name in _MANIFEST_FILES:
            try:
                arrays[name] = np.load(folder / name, mmap_mode="r")
            except Exception as exc:  # noqa: BLE001 - numpy's header parser raises
                # ValueError, EOFError (an empty file), SyntaxError and tokenize's TokenError
                # (a flipped bit in the header's dict): any of them means unreadable
                raise SDFError(f"{folder / name}: unreadable ({exc or type(exc).__name__}); "
                               "rebuild the fields") from exc
        data, bricks = arrays["data.npy"], arrays["bricks.npy"]
        if meta.get("format_version") != FORMAT_VERSION or meta.get("brick") != BRICK:
            raise SDFError(f"{meta_path}: format version {meta.get('format_version')}, this "
                           f"vfconsole reads {FORMAT_VERSION}; rebuild the fields")
        try:
            imeta = np.asarray(meta["imeta"], np.int64).reshape(-1, _IMETA_COLS)
            fmeta = np.asarray(meta["fmeta"], np.float64).reshape(-1, _FMETA_COLS)
        except (KeyError, ValueError) as exc:
            raise SDFError(f"{meta_path}: malformed field table ({exc}); rebuild") from exc
        tables = [meta.get(key) for key in ("names", "labels", "colors")]
        if (not all(isinstance(t, list) for t in tables)
                or len({len(t) for t in tables} | {len(imeta), len(fmeta)}) != 1):
            raise SDFError(f"{meta_path}: names, labels, colours and field tables disagree in "
                           f"length ({[len(t) if isinstance(t, list) else None for t in tables]}"
                           f", {len(imeta)}, {len(fmeta)} rows); rebuild")
        try:
            T = np.asarray(meta["T_image_ijk"], np.float64).reshape(4, 4)
        except (KeyError, ValueError, TypeError) as exc:
            raise SDFError(f"{meta_path}: malformed T_image_ijk ({exc}); rebuild") from exc
        if (not np.all(np.isfinite(T)) or np.any(T[3] != [0, 0, 0, 1])
                or abs(np.linalg.det(T[:3, :3])) < 1e-12):
            raise SDFError(f"{meta_path}: T_image_ijk is not a finite invertible transform; "
                           "rebuild")
        check_orthogonal(T, str(meta_path))
        need_d, need_b = _layout_sizes(imeta)
        if data.dtype != np.int16 or data.ndim != 1 or data.size != need_d:
            raise SDFError(f"{folder}/data.npy: expected {need_d} int16 values, found "
                           f"{data.size} {data.dtype}: the folder is truncated or mixed")
        if bricks.dtype != np.int32 or bricks.ndim != 1 or bricks.size != need_b:
            raise SDFError(f"{folder}/bricks.npy: expected {need_b} int32 values, found "
                           f"{bricks.size} {bricks.dtype}: the folder is truncated or mixed")
        problem = check_manifest(folder, meta.get("manifest"))
        if problem:
            raise SDFError(f"{problem}; rebuild the fields")
        fields = cls(
            names=tuple(meta["names"]), labels=tuple(meta["labels"]),
            colors=tuple(tuple(c) for c in meta["colors"]),
            T_image_ijk=np.asarray(meta["T_image_ijk"]), data=data, bricks=bricks,
            imeta=imeta, fmeta=fmeta, margin_mm=float(meta["margin_mm"]),
            info=meta.get("info", {}),
        )
        problem = fields.validate()
        if problem:
            raise SDFError(f"{folder}: {problem}; rebuild the fields")
        return fields

    def validate(self) -> str | None:
        """None if the layout is consistent and every point the query may blend has its fine
        bricks; else what is wrong."""
        need_d, need_b = _layout_sizes(self.imeta)
        if need_d != self.data.size or need_b != self.bricks.size:
            return "array sizes do not match the field table"
        for a, name in enumerate(self.names):
            im = self.imeta[a]
            n, m, nb, k = im[_I_N:_I_N + 3], im[_I_M:_I_M + 3], im[_I_NB:_I_NB + 3], im[_I_K]
            if np.any(n < 2) or k < 1 or np.any(m != (n - 2) // k + 2):
                return f"{name!r}: bad crop or coarse shape"
            if k == 1:
                if im[_I_NPOOL] or im[_I_KF] or np.any(nb != 0):
                    return f"{name!r}: a one-level field with a fine or feature level"
                continue
            if np.any(nb != (n + BRICK - 1) // BRICK):
                return f"{name!r}: bad brick grid"
            if im[_I_KF] != feature_stride(k) or np.any(im[_I_MF:_I_MF + 3] != feature_shape(n, k)):
                return f"{name!r}: bad feature lattice"
            f0 = int(im[_I_FOFF])
            codes = np.asarray(self.bricks[f0:f0 + int(np.prod(im[_I_MF:_I_MF + 3]))])
            if (not 1 <= im[_I_BITS] < im[_I_BITS + 1] < 31) or codes.min() < 0:
                return f"{name!r}: bad feature codes"
            t0, t1 = int(im[_I_TOFF]), int(im[_I_TOFF] + np.prod(nb))
            table = np.asarray(self.bricks[t0:t1])
            if table.min() < -1 or table.max() >= im[_I_NPOOL]:
                return f"{name!r}: brick table points outside its pool"
            coarse = np.asarray(self.data[im[_I_COFF]:im[_I_COFF] + np.prod(m)]).reshape(
                tuple(int(v) for v in m))
            need = np.zeros(tuple(int(v) for v in nb), np.uint8)
            _needed_bricks(coarse, self.fmeta[a, _F_STEPC], self.fmeta[a, _F_BLEND], int(k),
                           int(n[0]), int(n[1]), int(n[2]), need)
            if np.any(table.reshape(need.shape)[need.astype(bool)] < 0):
                return f"{name!r}: a fine brick the blend needs is missing"
        return self._check_values()

    def _check_values(self) -> str | None:
        """Every stored value within the crop's possible range: no distance in a crop exceeds
        its diagonal (its features lie in it)."""
        spacing = np.linalg.norm(self.T_image_ijk[:3, :3], axis=0)
        for a, name in enumerate(self.names):
            im, fm = self.imeta[a], self.fmeta[a]
            reach = float(np.linalg.norm(im[_I_N:_I_N + 3] * spacing)) + 1.0
            c0 = int(im[_I_COFF])
            for what, lo, hi, step in (
                    ("coarse level", c0, c0 + int(np.prod(im[_I_M:_I_M + 3])), fm[_F_STEPC]),
                    ("fine bricks", int(im[_I_POFF]),
                     int(im[_I_POFF]) + int(im[_I_NPOOL]) * BRICK ** 3, fm[_F_STEPF])):
                if not (math.isfinite(step) and step > 0):
                    return f"{name!r}: bad quantisation step of its {what}"
                part = np.asarray(self.data[lo:hi])
                if part.size and max(-int(part.min()), int(part.max())) * step > reach:
                    return (f"{name!r}: {what} holds distances beyond its crop's reach "
                            f"({reach:.1f} mm)")
        return None


def _layout_sizes(imeta: np.ndarray) -> tuple[int, int]:
    """(int16 values, int32 table entries) the field table describes; checks its offsets."""
    off_d = off_b = 0
    for im in imeta:
        m, nb = im[_I_M:_I_M + 3], im[_I_NB:_I_NB + 3]
        if im[_I_COFF] != off_d or im[_I_TOFF] != off_b or im[_I_NPOOL] < 0:
            return -1, -1
        off_d += int(np.prod(m))
        if im[_I_POFF] != off_d:
            return -1, -1
        off_d += int(im[_I_NPOOL]) * BRICK ** 3
        off_b += int(np.prod(nb)) if im[_I_K] > 1 else 0
        if im[_I_FOFF] != off_b:
            return -1, -1
        off_b += int(np.prod(im[_I_MF:_I_MF + 3])) if im[_I_K] > 1 else 0
    return off_d, off_b


# ====================================================================== build
def plane_spacing(T_image_ijk: np.ndarray) -> np.ndarray:
    """Distance (mm) between neighbouring index planes of each axis, shape (3,).

    Equals the voxel size for orthogonal axes; for an oblique grid it is smaller, which is
    what makes the far-field bound (distance to a bounding half-space) a true lower bound.
    """
    Minv = np.linalg.inv(np.asarray(T_image_ijk)[:3, :3])
    return 1.0 / np.linalg.norm(Minv, axis=1)


#: Largest angle (degrees) by which two image axes may miss 90° for the distance transform to
#: run on the segmentation's own grid: it treats the index axes as orthogonal (anisotropic
#: spacing, any rotation), and on a sheared grid (a gantry-tilted CT) its distances came out
#: 2.5–4.8 mm too large, the unsafe side. 0.05° moves a point 0.1 mm over a 115 mm grid.
#: Beyond it the build resamples each anatomy onto an orthogonal grid (:func:`orthogonal_grid`,
#: docs/distance-fields.md "Sheared grids"); a *stored* field's grid is always orthogonal,
#: so a stored one sheared beyond it is refused at load.
MAX_SHEAR_DEG = 0.05
#: Version of the resampling of sheared segmentations: part of the cache key of fields built
#: through it (fields once built directly on a sheared grid, with the wrong distances, had the
#: same key as the resampled ones would have without it). Bump when the resampling changes.
RESAMPLE_VERSION = 2


def shear_deg(T_image_ijk) -> float:
    """The largest angle (degrees) by which two of the grid's index axes miss 90°."""
    A = np.asarray(T_image_ijk, np.float64)[:3, :3]
    U = A / np.linalg.norm(A, axis=0)
    cos = max(abs(float(U[:, i] @ U[:, j])) for i, j in ((0, 1), (0, 2), (1, 2)))
    return math.degrees(math.asin(min(1.0, cos)))


def check_orthogonal(T_image_ijk, where: str) -> None:
    """SDFError naming ``where`` when a stored field's grid is sheared beyond
    :data:`MAX_SHEAR_DEG`: the build only ever stores orthogonal grids (a sheared
    segmentation is resampled), and the query's feature level measures distances with
    per-axis spacing, which is only right on an orthogonal grid."""
    angle = shear_deg(T_image_ijk)
    if angle > MAX_SHEAR_DEG:
        raise SDFError(
            f"{where}: the stored field's grid axes are {angle:.2f}° from orthogonal; fields "
            "are always stored on an orthogonal grid (a sheared, gantry-tilted segmentation "
            "is resampled when they are built), so this folder is damaged or was written by "
            "another program; rebuild the fields")


def needs_resampling(T_image_ijk) -> bool:
    """True when a segmentation grid is sheared beyond :data:`MAX_SHEAR_DEG`: its fields are
    built on an orthogonal grid (:func:`orthogonal_grid`)."""
    return shear_deg(T_image_ijk) > MAX_SHEAR_DEG


@dataclass(frozen=True)
class OrthogonalGrid:
    """The orthogonal grid a sheared segmentation's fields are built on (docs/distance-fields.md
    "Sheared grids").

    Attributes:
        T_image_ijk: 4×4, this grid's voxel index → image (LPS mm); its axes are the
            orthonormal frame ``Q`` of the segmentation's direction matrix (``A = Q·R``, QR
            with R's diagonal positive: axis 0 along the segmentation's i axis, axis 1 in its
            i–j plane) times the isotropic ``spacing_mm``.
        T_src_ijk: 4×4, this grid's voxel index → the segmentation's voxel index
            (``T_image_ijk(seg)⁻¹ · T_image_ijk``).
        shape: (3,) voxels along each axis: the bounding box of the segmentation's voxel cells.
        spacing_mm: the isotropic spacing (mm): the segmentation's finest axis spacing, or
            less where a one-voxel-thin layer of its cells would fall between this grid's
            centres (see :func:`orthogonal_grid`).
        shear_deg: the segmentation grid's shear (:func:`shear_deg`).
    """

    T_image_ijk: np.ndarray
    T_src_ijk: np.ndarray
    shape: tuple[int, int, int]
    spacing_mm: float
    shear_deg: float


def orthogonal_grid(T_image_src, shape_src) -> OrthogonalGrid:
    """The orthogonal grid covering a (sheared) segmentation grid: ``T_image_src`` (4×4,
    its voxel index → image mm) of ``shape_src`` (3,) voxels. See :class:`OrthogonalGrid`."""
    T_image_src = np.asarray(T_image_src, np.float64)
    A = T_image_src[:3, :3]
    Q, R = np.linalg.qr(A)
    Q = Q * np.where(np.diag(R) < 0, -1.0, 1.0)  # column i of Q along A's i-th axis, not against
    # The spacing: no coarser than the finest axis (the binary mask's limit stays the scan's),
    # and no coarser than the length over which a line of this grid's centres, along the axis
    # most nearly normal to a layer of the scan's cells one voxel thick (its planes p_l apart,
    # normal n_l), crosses that layer: p_l / max_m |q_m · n_l|. Then every such line has a
    # centre in every layer, so a one-voxel-thin structure does not fall between the centres
    # (for a gantry tilt whose slices lie at least the in-plane spacing apart, the in-plane
    # spacing: the slices' axes are q_0 and q_1, their normal q_2).
    rows = np.linalg.inv(A)  # row l: the normal of the l-planes over their spacing p_l
    p = 1.0 / np.linalg.norm(rows, axis=1)
    normals = rows * p[:, None]
    crossing = p / np.abs(normals @ Q).max(axis=1)
    g = float(min(np.linalg.norm(A, axis=0).min(), crossing.min()))
    # Corners of the segmentation's voxel cells (index −0.5 .. n − 0.5) in the rotated frame
    # w = Qᵀ p (mm): this grid's cells tile their bounding box.
    n = np.asarray(shape_src, np.float64)
    corners = np.array([[x, y, z] for x in (-0.5, n[0] - 0.5) for y in (-0.5, n[1] - 0.5)
                        for z in (-0.5, n[2] - 0.5)])
    w = (corners @ A.T + T_image_src[:3, 3]) @ Q
    w_lo, w_hi = w.min(axis=0), w.max(axis=0)
    shape = tuple(int(v) for v in np.maximum(np.ceil((w_hi - w_lo) / g - 1e-9), 1))
    T = np.eye(4)
    T[:3, :3] = Q * g
    T[:3, 3] = Q @ (w_lo + 0.5 * g)  # the centre of voxel 0: half a voxel in from the corner
    return OrthogonalGrid(T, np.linalg.inv(T_image_src) @ T, shape, g,  # type: ignore[arg-type]
                          shear_deg(T_image_src))


def coarse_stride(spacing_mm) -> int:
    """The coarse level's stride k for a grid: the largest of 4, 2, 1 with k·h_max ≤ 0.4 mm."""
    h = float(np.max(spacing_mm))
    for k in (4, 2):
        if k * h <= MAX_COARSE_SPACING_MM + 1e-9:
            return k
    return 1


def build_params_hash(seg_hash: str, names: list[str], margin_mm: float,
                      band_mm: float = DEFAULT_BAND_MM, stride: int | None = None,
                      resampled: bool = False) -> str:
    """Cache key of a build: segmentation content, chosen anatomies, margin, band, format, and
    for a sheared segmentation (``resampled``, :func:`needs_resampling`) the resampling's
    version. An orthogonal grid's key is what it was before resampling existed: its fields
    are unchanged."""
    parts = [seg_hash, names, round(float(margin_mm), 6), round(float(band_mm), 6), stride,
             FORMAT_VERSION]
    if resampled:
        parts.append(["resampled", RESAMPLE_VERSION])
    key = json.dumps(parts)
    return hashlib.blake2b(key.encode(), digest_size=16).hexdigest()


def build_sdf(seg: Segmentation, critical: list[str] | None = None,
              margin_mm: float = DEFAULT_MARGIN_MM, progress: bool | None = None,
              seg_hash: str | None = None, band_mm: float = DEFAULT_BAND_MM,
              stride: int | None = None) -> SDFSet:
    """Build the two-level signed distance field of each critical anatomy of ``seg``.

    Args:
        seg: the segmentation.
        critical: names to build (default: every segment but the drillable bone).
        margin_mm: crop margin M around each anatomy's bounding box (mm, ≥ largest τf + burr
            radius; points farther out get the far lower bound).
        progress: show a progress bar (default: when stderr is a terminal).
        seg_hash: ``seg.content_hash()`` when the caller has it (recorded in ``info`` as the
            fields' provenance; None records none: hashing is the cache's cost, not the build's,
            and :func:`load_or_build` and ``vfconsole sdf build`` pass it).
        band_mm: the field is exact (fine level only) where the coarse interpolant is below
            this, blended to the coarse level over the next ``BLEND_MM``; must exceed the coarse
            cell diagonal (which keeps every anatomy's interior exact).
        stride: coarse stride k (1, 2 or 4; default: 1 when the segmentation's grid holds at
            most :data:`ONE_LEVEL_MAX_VOXELS` voxels or is sheared, else
            :func:`coarse_stride`); 1 stores the exact field at every voxel (one level).
    """
    if not (math.isfinite(margin_mm) and margin_mm > 0):
        raise SDFError(f"margin {margin_mm!r} mm: must be a positive number")
    names = seg.critical_names() if critical is None else list(critical)
    for n in names:
        seg.segment(n)  # KeyError with the list of names
    if not names:
        raise SDFError(f"{seg.source}: no critical anatomies to build fields for")
    if stride is not None and int(stride) not in (1, 2, 4):
        raise SDFError(f"coarse stride {stride!r}: must be 1, 2 or 4")
    # The grid the fields are built on: the segmentation's own when it is orthogonal (any
    # rotation and spacing), else an orthogonal grid in image space onto which each anatomy's
    # crop is resampled (docs/distance-fields.md "Sheared grids"): the distance transform
    # assumes orthogonal axes.
    grid = orthogonal_grid(seg.T_image_ijk, seg.shape) if needs_resampling(seg.T_image_ijk) \
        else None
    if grid is None:
        T_field, grid_shape, spacing = seg.T_image_ijk, seg.shape, seg.spacing_mm
        stats = {s.name: s for s in seg.stats(names)}
        bboxes = {n: stats[n].bbox_ijk for n in names}
        t0 = time.perf_counter()

        def crop_mask(name, start, stop):
            return _crop_mask(seg, name, start, stop)
        exact_values = None
    else:
        T_field, grid_shape = grid.T_image_ijk, grid.shape
        spacing = np.full(3, grid.spacing_mm)
        t0 = time.perf_counter()  # the resampling is part of the build
        stats = {s.name: s for s in seg.stats(names)}  # one pass over the labels for all
        bboxes = {n: _resampled_bbox(seg, stats[n], grid) for n in names}

        def crop_mask(name, start, stop):
            return _resampled_mask(seg, name, grid, start, stop)

        def exact_values(name, start, stop):
            return _lattice_signed(seg, stats[name], grid, start, stop)
    gaps = plane_spacing(T_field)
    pad = np.ceil(margin_mm / gaps).astype(np.int64) + 1
    boxes = {}
    for name in names:
        if bboxes[name] is None:
            raise SDFError(f"{seg.source}: segment {name!r} is empty; it has no distance field")
        lo, hi = np.array(bboxes[name][0]), np.array(bboxes[name][1])
        # Crop to bbox + margin, but not beyond one voxel outside the scanned grid: nothing
        # is known out there, and a structure cut by the grid edge ends at that voxel.
        start = np.maximum(lo - pad, -1)
        stop = np.minimum(hi + pad + 1, np.asarray(grid_shape) + 1)
        boxes[name] = (lo, hi, start, stop)
    if stride is not None:
        k = int(stride)
    elif grid is not None:
        # A sheared scan: one level, the lattice transform, exact in physical space (two
        # levels would be built from resampled labels, half a new voxel less exact).
        k = 1
    else:
        small = int(np.prod(seg.shape)) <= ONE_LEVEL_MAX_VOXELS
        k = 1 if small else coarse_stride(spacing)
    if grid is not None:
        _check_resampled_fits(seg, grid, boxes, k)
    diag = k * float(np.linalg.norm(spacing))
    if k > 1 and not (math.isfinite(band_mm) and band_mm > diag):
        raise SDFError(f"band {band_mm!r} mm: must exceed the coarse cell diagonal "
                       f"{diag:.3f} mm (stride {k}), or interiors would not be exact")
    with small_pages():
        data, bricks, imeta, fmeta, timings, levels = _build_all(
            crop_mask, names, boxes, spacing, k, band_mm, progress,
            exact_values if k == 1 else None)
    build_s = round(time.perf_counter() - t0, 4)
    by_name = {s.name: s for s in seg.segments}
    info = {
        "vfconsole_version": __version__, "source": seg.source,
        "source_space": seg.source_space,
        "segmentation_hash": seg_hash,
        "margin_mm": margin_mm, "spacing_mm": spacing.tolist(),
        "coarse_stride": k, "band_mm": band_mm if k > 1 else None, "blend_mm": BLEND_MM,
        "build_s": build_s, "per_anatomy_s": timings, "work": levels,
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if grid is not None:
        info["resampled"] = {
            "version": RESAMPLE_VERSION, "source_shear_deg": round(grid.shear_deg, 4),
            "source_spacing_mm": seg.spacing_mm.tolist(), "source_shape": list(seg.shape),
            "source_T_image_ijk": seg.T_image_ijk.tolist(), "grid_shape": list(grid.shape),
            "spacing_mm": grid.spacing_mm,
            "method": "lattice" if k == 1 else "labels",
        }
    return SDFSet(
        names=tuple(names), labels=tuple(by_name[n].label for n in names),
        colors=tuple(by_name[n].color for n in names), T_image_ijk=T_field,
        data=data, bricks=bricks, imeta=np.asarray(imeta, np.int64).reshape(-1, _IMETA_COLS),
        fmeta=np.asarray(fmeta, np.float64).reshape(-1, _FMETA_COLS),
        margin_mm=float(margin_mm), info=info,
    )


def _build_all(crop_mask, names, boxes, spacing, k, band_mm, progress, exact_values=None):
    """Every anatomy's two levels, laid out in the flat arrays (see :class:`SDFSet`).

    ``crop_mask(name, start, stop)``: the anatomy's boolean mask on the field grid's index box
    [start, stop), False beyond the scanned grid. ``exact_values(name, start, stop)`` (one
    level only; None: from ``crop_mask``): the signed field (mm, float32) on that box, for a
    sheared segmentation the lattice transform (:func:`_lattice_signed`)."""
    scratch = Scratch()
    parts, imeta, fmeta, timings, levels = [], [], [], {}, {}
    # The int32 array's layout is known before the build (per anatomy with two levels its
    # brick table over the crop's brick grid, then its feature lattice): the kernels write
    # the feature lattices in place, which saves copying the largest part of the fields.
    shapes = {}
    total = 0
    for name in names:
        n = boxes[name][3] - boxes[name][2]
        nb, mf = ((n + BRICK - 1) // BRICK, feature_shape(n, k)) if k > 1 else (None, None)
        shapes[name] = (nb, mf, total)
        total += int(np.prod(nb)) + int(np.prod(mf)) if k > 1 else 0
    bricks = np.empty(total, np.int32)
    off_d = 0
    for name in _progress(names, progress):
        t = time.perf_counter()
        lo, hi, start, stop = boxes[name]
        nb, mf, off_b = shapes[name]
        if k > 1:
            off_f = off_b + int(np.prod(nb))
            table = bricks[off_b:off_f].reshape(tuple(nb))
            feats = bricks[off_f:off_f + int(np.prod(mf))].reshape(tuple(mf))
        else:
            off_f, table, feats = off_b, None, None
        if exact_values is not None:
            one = _one_level_of(exact_values(name, start, stop))
        else:
            one = _build_one(crop_mask, name, lo, hi, start, stop, spacing, k, band_mm,
                             scratch, table, feats)
        timings[name] = round(time.perf_counter() - t, 4)
        coarse, pool = one["coarse"], one["pool"]
        npool = 0 if pool is None else len(pool)
        if k > 1:
            _, bj, bl = feature_bits(one["box_shape"])
            feature_cols = [off_f, feature_stride(k), *mf.tolist(), *one["box"].tolist(), bl,
                            bj + bl]
        else:
            feature_cols = [off_f, 0, 0, 0, 0, 0, 0, 0, 0, 0]
        imeta.append([off_d, off_d + coarse.size, off_b, npool, *start.tolist(),
                      *(stop - start).tolist(), *coarse.shape,
                      *(nb.tolist() if k > 1 else [0, 0, 0]), k, *feature_cols])
        fmeta.append([one["step_c"], one["step_f"], one["blend_edge"], 1.0 / BLEND_MM,
                      *(lo - 0.5).tolist(), *(hi + 0.5).tolist()])
        parts.append(coarse.reshape(-1))
        off_d += coarse.size
        if npool:
            parts.append(pool.reshape(-1))
            off_d += pool.size
        levels[name] = one["work"]
    data = np.concatenate(parts) if parts else np.zeros(0, np.int16)
    return data, bricks, imeta, fmeta, timings, levels


def feature_stride(k: int) -> int:
    """The feature level's stride for coarse stride k > 1: ``FEATURE_STRIDE`` or k if smaller
    (both powers of two: it divides k)."""
    return min(FEATURE_STRIDE, int(k))


def feature_shape(n, k: int) -> np.ndarray:
    """The feature lattice's shape over a crop of ``n`` voxels (coarse stride ``k`` > 1): its
    nodes kf·t reach the crop's last voxel and the coarse level's last node (every k/kf-th
    node is a coarse node), and it has at least 3 nodes along each axis (the query reads the
    3×3×3 nodes nearest to a point)."""
    n = np.asarray(n, np.int64)
    m = (n - 2) // k + 2
    kf = feature_stride(k)
    return np.maximum.reduce([(n - 2) // kf + 2, (k // kf) * (m - 1) + 1, np.full(3, 3)])


def _build_one(crop_mask, name, lo, hi, start, stop, spacing, k, band_mm, scratch, table,
               features) -> dict:
    """Both levels of one anatomy on the crop [start, stop) (see the module docstring); with
    two levels, its brick table and feature lattice are written into ``table`` and
    ``features`` (int32 views of the stored array)."""
    n = stop - start
    half = 0.5 * float(min(spacing))
    # The box holding every inside voxel plus one outside layer: the outside transform's
    # features all lie in it, and so do the inside transform's nearest features of every
    # inside voxel (everything outside it is a feature of that transform).
    box_lo, box_hi = lo - 1 - start, hi + 2 - start
    mask = np.ascontiguousarray(crop_mask(name, lo - 1, hi + 2))
    m = (n - 2) // k + 2  # coarse nodes at 0, k, .., (m−1)k ≥ n−1: the last cell covers the end
    if k > 1:
        # The feature level: the nearest inside voxel of every kf-th voxel, and with it the
        # exact squared distances, of which the coarse nodes are every (k/kf)-th.
        kf = feature_stride(k)
        r = k // kf
        d2f = coarse_squared_edt(mask, box_lo, kf, features.shape, spacing,
                                 features)
        d2o = d2f[::r, ::r, ::r][:m[0], :m[1], :m[2]].copy()  # d2f becomes d_out_f below
        # The fine band's outside radii come from this finer lattice: tighter windows.
        d_out_f = np.sqrt(d2f, out=d2f)
    else:
        d2o = coarse_squared_edt(mask, box_lo, k, m, spacing)
    hd = 0.5 * k * float(np.linalg.norm(spacing))  # voxel → nearest coarse node, mm
    # Inside nodes: an upper bound on their depth for now (the coarse cell of the nearest node
    # whose ±k/2 block holds an outside voxel, + that block's half diagonal); their exact value
    # is taken from the fine level below, which covers every inside voxel.
    if k > 1:
        # Only the nodes of the box (and a ring around it) can be inside or hold the witnesses
        # nearest to inside nodes (the box's border layer is all outside); fewer witnesses
        # could only loosen the bound, never break it.
        n_lo = np.maximum(box_lo // k - 1, 0)
        n_hi = np.minimum(-(-(box_hi - 1) // k) + 2, m)
        witness = np.zeros(tuple(int(v) for v in n_hi - n_lo), np.bool_)
        _outside_blocks(mask, box_lo.astype(np.int64), n.astype(np.int64), k,
                        n_lo.astype(np.int64), d2o, witness)
        inside_src = np.sqrt(squared_edt(witness, k * np.asarray(spacing))) + hd
        src_off, squared = n_lo, False
    else:  # one level: the exact inside transform on the box, at every voxel
        inside_src = squared_edt(~mask, spacing)
        src_off, squared = box_lo, True
    values = np.empty(tuple(int(v) for v in m), np.float32)
    d_out = np.empty_like(values)
    d_in = np.empty_like(values)
    _coarse_signed(d2o, inside_src, src_off.astype(np.int64), squared, half, values, d_out,
                   d_in)
    del d2o, inside_src
    out = _one_level_of(values)
    coarse, step_c = out["coarse"], out["step_c"]
    nb = (n + BRICK - 1) // BRICK
    out.update(box=box_lo, box_shape=mask.shape)
    if k == 1:
        return out
    out["work"]["feature_nodes"] = int(features.size)
    blend_edge = float(band_mm) + BLEND_MM
    need = np.zeros(tuple(int(v) for v in nb), np.uint8)
    _needed_bricks(coarse, step_c, blend_edge, k, int(n[0]), int(n[1]), int(n[2]), need)
    has_in = np.zeros(need.shape, np.uint8)
    has_out = np.zeros(need.shape, np.uint8)
    _brick_classes(mask, box_lo.astype(np.int64), n.astype(np.int64), need, has_in, has_out)
    R_out = np.full(need.shape, -1.0)
    R_in = np.full(need.shape, -1.0)
    kf = feature_stride(k)
    hf = 0.5 * kf * float(np.linalg.norm(spacing))
    _brick_radii(d_out_f, kf, hf + 1e-4, d_in, k, hd + 1e-4, need, has_in,
                 has_out, R_out, R_in)
    del d_out_f
    idxF, count = pool_index(need)
    table[...] = idxF
    if count == 0:  # no coarse cell comes near the blend edge: the feature level is all there is
        return out
    span = max(float(R_out.max()), float(R_in.max()), 0.0)
    step_f = max(STEP_MM, span / 32000.0)
    pool = np.zeros((count, BRICK, BRICK, BRICK), np.int16)
    work = dict(out["work"], fine_bricks=count)
    for label, R, invert in (("out", R_out, False), ("in", R_in, True)):
        if np.any(R >= 0):
            w = band_signed_distance_into(mask, box_lo, invert, n, spacing, R, half, step_f,
                                          idxF, pool, scratch)
            work.update({f"{label}_{key}": v for key, v in w.items()})
    missing = _exact_inside_nodes(d_out, k, step_f / step_c, idxF, pool, coarse)
    if missing:  # cannot happen: every inside voxel is a corner of an active coarse cell
        raise SDFError(f"{name!r}: {missing} inside coarse nodes without a fine brick")
    out.update(pool=pool, step_f=step_f, blend_edge=blend_edge, work=work)
    return out


def _one_level_of(values: np.ndarray) -> dict:
    """The coarse level of signed values (mm, float32, the crop's shape) at 1 µm steps (coarser
    only for a field spanning more than ±32.767 mm), as :func:`_build_one` returns it; with
    stride 1 it is the whole field."""
    step_c = max(STEP_MM, float(np.abs(values).max()) / 32000.0)
    coarse = np.empty(values.shape, np.int16)
    _quantise(values, 1.0 / step_c, coarse)
    return {"coarse": coarse, "step_c": step_c, "step_f": STEP_MM, "blend_edge": _NO_FINE,
            "pool": None, "work": {"coarse_nodes": int(coarse.size)}}


@njit(cache=True, nogil=True, parallel=True)
def _outside_blocks(mask, off, n, k, node_off, d2o, witness):
    """witness[v − node_off] = True where coarse node v is outside (d2o > 0, within the crop),
    or inside with an outside voxel of the crop within ±k/2 of it along each axis.

    Every voxel lies in the ±k/2 block of its nearest node, so the nearest outside voxel of an
    inside node v is within (distance from v to the nearest witness) + k/2·|h| of it.
    """
    w0, w1, w2 = witness.shape
    s0, s1, s2 = mask.shape
    r = k // 2
    for a0 in prange(w0):
        a = a0 + node_off[0]
        for b0 in range(w1):
            b = b0 + node_off[1]
            for c0 in range(w2):
                c = c0 + node_off[2]
                if d2o[a, b, c] > 0.0:
                    witness[a0, b0, c0] = a * k < n[0] and b * k < n[1] and c * k < n[2]
                    continue
                hit = False
                for i in range(max(a * k - r, 0), min(a * k + r, n[0] - 1) + 1):
                    for j in range(max(b * k - r, 0), min(b * k + r, n[1] - 1) + 1):
                        for l_ in range(max(c * k - r, 0), min(c * k + r, n[2] - 1) + 1):
                            x, y, z = i - off[0], j - off[1], l_ - off[2]
                            if not (0 <= x < s0 and 0 <= y < s1 and 0 <= z < s2
                                    and mask[x, y, z]):
                                hit = True
                                break
                        if hit:
                            break
                    if hit:
                        break
                witness[a0, b0, c0] = hit


@njit(cache=True, nogil=True, parallel=True)
def _exact_inside_nodes(d_out, k, ratio, idxF, pool, coarse):
    """Replace the inside coarse nodes' provisional values with the exact fine values (pool
    steps × ratio = coarse steps). Returns how many inside nodes had no fine brick (0)."""
    m0, m1, m2 = coarse.shape
    missing = 0
    for a in prange(m0):
        for b in range(m1):
            for c in range(m2):
                if d_out[a, b, c] > 0.0:
                    continue
                i, j, l_ = a * k, b * k, c * k
                p = idxF[i >> 3, j >> 3, l_ >> 3]
                if p < 0:
                    missing += 1
                    continue
                v = pool[p, i & 7, j & 7, l_ & 7]
                coarse[a, b, c] = np.int16(np.rint(v * ratio))
    return missing


@njit(cache=True, nogil=True, parallel=True)
def _coarse_signed(d2o, src, off, squared, half, values, d_out, d_in):
    """Signed distance (mm) at the coarse nodes, and the unsigned distances to the nearest
    inside voxel (``d_out``, 0 at inside nodes) and outside voxel (``d_in``, 0 outside).

    Inside nodes take their depth from ``src`` at node − ``off``: the exact squared inside
    transform (``squared``; one level), or a provisional upper bound of the depth (mm).
    """
    m0, m1, m2 = values.shape
    for a in prange(m0):
        for b in range(m1):
            for c in range(m2):
                q = d2o[a, b, c]
                if q > 0.0:
                    r = np.sqrt(q)
                    values[a, b, c] = r - half
                    d_out[a, b, c] = r
                    d_in[a, b, c] = 0.0
                else:
                    r = src[a - off[0], b - off[1], c - off[2]]
                    if squared:
                        r = np.sqrt(r)
                    values[a, b, c] = half - r
                    d_out[a, b, c] = 0.0
                    d_in[a, b, c] = r


@njit(cache=True, nogil=True, parallel=True)
def _quantise(values, inv_step, out):
    m0, m1, m2 = values.shape
    for a in prange(m0):
        for b in range(m1):
            for c in range(m2):
                out[a, b, c] = np.int16(np.rint(values[a, b, c] * inv_step))


@njit(cache=True, nogil=True)
def _needed_bricks(coarse, step_c, blend_edge, k, n0, n1, n2, need):
    """Mark the bricks holding the fine-cell corners of every coarse cell where the coarse
    interpolant goes below ``blend_edge`` (its minimum over a cell is the minimum corner)."""
    m0, m1, m2 = coarse.shape
    limit = blend_edge / step_c + 1e-6 / step_c  # in stored units, with a hair of slack
    for a in range(m0 - 1):
        if a * k > n0 - 2:
            break
        for b in range(m1 - 1):
            if b * k > n1 - 2:
                break
            for c in range(m2 - 1):
                if c * k > n2 - 2:
                    break
                lo = coarse[a, b, c]
                for da in range(2):
                    for db in range(2):
                        for dc in range(2):
                            lo = min(lo, coarse[a + da, b + db, c + dc])
                if lo >= limit:
                    continue
                i1, j1, l1 = (min((a + 1) * k, n0 - 1), min((b + 1) * k, n1 - 1),
                              min((c + 1) * k, n2 - 1))
                for bi in range((a * k) // BRICK, i1 // BRICK + 1):
                    for bj in range((b * k) // BRICK, j1 // BRICK + 1):
                        for bk in range((c * k) // BRICK, l1 // BRICK + 1):
                            need[bi, bj, bk] = 1


@njit(cache=True, nogil=True, parallel=True)
def _brick_classes(mask, off, n, need, has_in, has_out):
    """Per needed brick: does it hold inside voxels, outside voxels (within the crop)?"""
    nb0, nb1, nb2 = need.shape
    s0, s1, s2 = mask.shape
    for a in prange(nb0):
        for b in range(nb1):
            for c in range(nb2):
                if not need[a, b, c]:
                    continue
                n_in = 0
                total = 0
                for i in range(a * BRICK, min(a * BRICK + BRICK, n[0])):
                    for j in range(b * BRICK, min(b * BRICK + BRICK, n[1])):
                        for l_ in range(c * BRICK, min(c * BRICK + BRICK, n[2])):
                            total += 1
                            x, y, z = i - off[0], j - off[1], l_ - off[2]
                            if 0 <= x < s0 and 0 <= y < s1 and 0 <= z < s2 and mask[x, y, z]:
                                n_in += 1
                has_in[a, b, c] = n_in > 0
                has_out[a, b, c] = n_in < total


@njit(cache=True, nogil=True)
def _brick_radii(d_out, k_out, slack_out, d_in, k_in, slack_in, need, has_in, has_out, R_out,
                 R_in):
    """Upper bounds (mm) on each needed brick's distances to the nearest inside / outside voxel,
    from those of lattice nodes: ``d_out`` at every ``k_out``-th voxel, ``d_in`` at every
    ``k_in``-th (each a divisor of BRICK).

    Every voxel of a brick is within ``slack`` (half a lattice cell's diagonal) of one of the
    nodes k·[b·BRICK/k, b·BRICK/k + BRICK/k], and distance to a set is 1-Lipschitz.
    """
    nb0, nb1, nb2 = need.shape
    for a in range(nb0):
        for b in range(nb1):
            for c in range(nb2):
                if not need[a, b, c]:
                    continue
                if has_out[a, b, c]:
                    R_out[a, b, c] = _block_max(d_out, BRICK // k_out, a, b, c) + slack_out
                if has_in[a, b, c]:
                    R_in[a, b, c] = _block_max(d_in, BRICK // k_in, a, b, c) + slack_in


@njit(cache=True, nogil=True)
def _block_max(d, s, a, b, c):
    """Largest of d over the lattice nodes [s·(a, b, c), s·(a, b, c) + s] (clipped)."""
    m0, m1, m2 = d.shape
    r = 0.0
    for x in range(a * s, min(a * s + s, m0 - 1) + 1):
        for y in range(b * s, min(b * s + s, m1 - 1) + 1):
            for z in range(c * s, min(c * s + s, m2 - 1) + 1):
                r = max(r, d[x, y, z])
    return r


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


def _resampled_mask(seg: Segmentation, name: str, grid: OrthogonalGrid, start: np.ndarray,
                    stop: np.ndarray) -> np.ndarray:
    """Mask of ``name`` on the index box [start, stop) of the orthogonal ``grid`` (C order):
    a voxel centre of ``grid`` takes the label of the segmentation voxel whose cell holds it
    (nearest neighbour on the label: the segmentation's mask, not a blurred one), False
    where it lies outside the segmentation's grid."""
    start = np.asarray(start, np.int64)
    mask = np.zeros(tuple(int(v) for v in np.asarray(stop) - start), np.bool_)
    M = np.ascontiguousarray(grid.T_src_ijk[:3, :])
    seg_def = seg.segment(name)
    for L in seg_def.layers:
        _or_resampled(seg.layers[L], seg_def.label, M, start, mask)
    return mask


@njit(cache=True, nogil=True, parallel=True)
def _or_resampled(layer, label, M, start, out):
    """out[i, j, l] |= layer[n] == label, n the segmentation voxel whose cell holds the
    centre of grid voxel start + (i, j, l): n = floor(M·(ijk, 1) + 1/2), M = T_src_ijk[:3]
    (3×4); nothing where n is outside ``layer``."""
    n0, n1, n2 = out.shape
    s0, s1, s2 = layer.shape
    for i in prange(n0):
        x = float(start[0] + i)
        for j in range(n1):
            y = float(start[1] + j)
            b0 = M[0, 0] * x + M[0, 1] * y + M[0, 3] + 0.5
            b1 = M[1, 0] * x + M[1, 1] * y + M[1, 3] + 0.5
            b2 = M[2, 0] * x + M[2, 1] * y + M[2, 3] + 0.5
            for l_ in range(n2):
                z = float(start[2] + l_)
                u = math.floor(b0 + M[0, 2] * z)
                v = math.floor(b1 + M[1, 2] * z)
                w = math.floor(b2 + M[2, 2] * z)
                if 0 <= u < s0 and 0 <= v < s1 and 0 <= w < s2 and layer[u, v, w] == label:
                    out[i, j, l_] = True


def _lattice_signed(seg: Segmentation, st: SegmentStats, grid: OrthogonalGrid, start,
                    stop) -> np.ndarray:
    """The signed field (mm, float32) of a sheared segmentation's anatomy ``st`` on the index
    box [start, stop) of its orthogonal ``grid``, exact in physical space
    (docs/distance-fields.md "Sheared grids"): at each grid node p, with D_in and D_out the
    distances to the nearest inside and outside voxel centre of the segmentation's own
    lattice (:func:`~console.anatomy.edt.lattice_squared_edt`), ``D_in − s/2`` where p is
    nearer an outside centre (or as near), ``s/2 − D_out`` where it is nearer an inside one; s
    the lattice's smallest plane spacing. On an orthogonal grid's own voxel centres this is
    the one-level field (``EDT(outside) − EDT(inside)``, half the smallest spacing off).
    """
    A = seg.T_image_ijk[:3, :3]
    g = grid.spacing_mm
    Q = grid.T_image_ijk[:3, :3] / g
    R = Q.T @ A  # upper triangular: Q is A's QR frame (orthogonal_grid)
    R[np.tril_indices(3, -1)] = 0.0
    c = Q.T @ (seg.T_image_ijk[:3, 3] - grid.T_image_ijk[:3, 3])
    start, stop = np.asarray(start, np.int64), np.asarray(stop, np.int64)
    lo, hi = np.asarray(st.bbox_ijk[0], np.int64), np.asarray(st.bbox_ijk[1], np.int64)
    planes = plane_spacing(seg.T_image_ijk)
    half = 0.5 * float(planes.min())
    d2_in = lattice_squared_edt(_crop_mask(seg, st.name, lo, hi + 1), lo, R, c, g, start, stop)
    values = (np.sqrt(d2_in) - half).astype(np.float32)
    # Only where a node's nearest lattice centre can be an inside one (within the covering
    # radius, at most half the cell's longest diagonal, of the node) is D_out needed: the box
    # of the anatomy's voxels grown by G layers. Its nearest outside centres lie within G
    # more, all of them in the outside mask's block (beyond the scan counts as outside).
    G = int(math.ceil(_half_diagonal(A) / planes.min())) + 1
    a, b = _grid_box(grid, lo - G, hi + G, start, stop)
    if np.any(b <= a):
        return values
    blo = lo - 2 * G - 2
    outside = ~_crop_mask(seg, st.name, blo, hi + 2 * G + 3)
    d_out = np.sqrt(lattice_squared_edt(outside, blo, R, c, g, a, b))
    box = tuple(slice(int(x), int(y)) for x, y in zip(a - start, b - start, strict=True))
    sub, d_in = values[box], np.sqrt(d2_in[box])
    inner = d_in < d_out
    sub[inner] = (half - d_out[inner]).astype(np.float32)
    return values


def _half_diagonal(A) -> float:
    """Half the longest diagonal (mm) of the voxel cell spanned by the columns of ``A`` (3×3)."""
    return max(float(np.linalg.norm(A @ np.array(s, float))) for s in
               ((1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1))) / 2.0


def _grid_box(grid: OrthogonalGrid, lo, hi, start, stop) -> tuple[np.ndarray, np.ndarray]:
    """The index box [a, b) of ``grid``'s nodes in the cells of the segmentation voxels
    lo..hi (inclusive), clipped to [start, stop)."""
    lo, hi = np.asarray(lo) - 0.5, np.asarray(hi) + 0.5
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    u = (np.linalg.inv(grid.T_src_ijk) @ corners.T)[:3].T
    a = np.maximum(np.floor(u.min(axis=0)).astype(np.int64), start)
    b = np.minimum(np.ceil(u.max(axis=0)).astype(np.int64) + 1, stop)
    return a, b


def _resampled_bbox(seg: Segmentation, st: SegmentStats, grid: OrthogonalGrid):
    """Inclusive index box ``((lo), (hi))`` of a segment's voxels on the orthogonal ``grid``
    (:func:`_resampled_mask`); ``st`` its ``SegmentStats``. None when it is empty; SDFError
    when it has voxels but none of the grid's centres falls in them."""
    name = st.name
    if st.voxels == 0:
        return None
    # The grid voxel centres that can fall in the segment lie in the image of its voxel box's
    # cells: their corners mapped to this grid's index space bound them.
    a, b = _grid_box(grid, st.bbox_ijk[0], st.bbox_ijk[1], np.zeros(3, np.int64),
                     np.asarray(grid.shape))
    mask = _resampled_mask(seg, name, grid, a, b)
    hit = [np.flatnonzero(mask.any(axis=tuple(d for d in range(3) if d != ax)))
           for ax in range(3)]
    if any(h.size == 0 for h in hit):  # cells thinner than the grid's spacing everywhere
        raise SDFError(f"{seg.source}: segment {name!r} ({st.voxels} voxels) holds no voxel "
                       f"centre of the orthogonal {grid.spacing_mm:.3f} mm grid its sheared "
                       "grid is resampled onto; it has no distance field")
    return (tuple(int(a[d] + hit[d][0]) for d in range(3)),
            tuple(int(a[d] + hit[d][-1]) for d in range(3)))


def field_mask(fields: SDFSet, seg: Segmentation, name: str, start, stop) -> np.ndarray:
    """The mask ``name``'s field was built from, on the index box [start, stop) of the grid
    the fields are stored on (``fields.T_image_ijk``): the segmentation's own crop, or for a
    sheared segmentation its resampled one (C order; False beyond the scanned grid). For
    accuracy checks against the exact transform of the same mask (tests, bench). SDFError
    when ``fields`` were not built on the grid ``seg`` gives, or not from a mask on it (a
    sheared segmentation's one-level fields are its lattice transform: no mask of the new
    grid is behind them)."""
    if fields.info.get("resampled", {}).get("method") == "lattice":
        raise SDFError(f"{seg.source}: these fields are the lattice transform of its sheared "
                       "grid, built from no mask of the grid they are stored on")
    start, stop = np.asarray(start, np.int64), np.asarray(stop, np.int64)
    grid = orthogonal_grid(seg.T_image_ijk, seg.shape) if needs_resampling(seg.T_image_ijk) \
        else None
    T = seg.T_image_ijk if grid is None else grid.T_image_ijk
    if not np.allclose(T, fields.T_image_ijk, rtol=0.0, atol=1e-9):
        raise SDFError(f"{seg.source}: these fields were not built on its grid (their "
                       "T_image_ijk differs)")
    if grid is None:
        return _crop_mask(seg, name, start, stop)
    return _resampled_mask(seg, name, grid, start, stop)


#: Scratch bytes per crop voxel of the lattice transform (float64 passes and their results;
#: measured: the phantom tilted 25°, 170 MB peak for 12.9 M crop voxels, the largest 5.0 M).
LATTICE_BYTES_PER_VOXEL = 40


def _check_resampled_fits(seg: Segmentation, grid: OrthogonalGrid, boxes: dict,
                          k: int) -> None:
    """SDFError before allocating when a sheared segmentation's crops would not fit in
    memory, naming the segmentation, the grid, the need and what is available (as the
    phantom's check does): the build holds one crop's scratch at a time (the lattice
    transform's ``LATTICE_BYTES_PER_VOXEL`` per voxel, with stride ``k`` > 1 the resampled
    build's ``BYTES_PER_VOXEL``, measured on the phantom's whole build) and keeps every
    crop's int16 field (2 B per voxel at most)."""
    from .phantom import BYTES_PER_VOXEL, available_memory_bytes

    crops = [int(np.prod(stop - start)) for _, _, start, stop in boxes.values()]
    scratch = LATTICE_BYTES_PER_VOXEL if k == 1 else BYTES_PER_VOXEL
    need = max(crops) * scratch + 2 * sum(crops)
    available = available_memory_bytes()
    if available is not None and need > available:
        raise SDFError(
            f"{seg.source}: the sheared grid ({grid.shear_deg:.2f}° from orthogonal) has "
            f"its fields built on an orthogonal {grid.spacing_mm:.3f} mm grid; its crops "
            f"({sum(crops) / 1e6:.0f} M voxels, the largest {max(crops) / 1e6:.0f} M) need "
            f"about {need / 1e9:.1f} GB to build, this machine has {available / 1e9:.1f} GB "
            "available: use a smaller margin or fewer anatomies")


def _progress(names, enabled):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return names
    from tqdm import tqdm

    return tqdm(names, desc="distance fields", unit="anatomy", file=sys.stderr)


_MANIFEST_FILES = ("data.npy", "bricks.npy")


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _file_entry(path: Path) -> dict:
    """A manifest entry: ``{"bytes", "sha256"}`` of ``path``."""
    return {"bytes": path.stat().st_size, "sha256": _sha256(path)}


def manifest(folder: Path) -> dict:
    """``{file: {"bytes", "sha256"}}`` of a field folder's array files (docs/formats.md)."""
    return {name: _file_entry(folder / name)
            for name in _MANIFEST_FILES}


def check_manifest(folder: Path, recorded) -> str | None:
    """None if every array file of ``folder`` has the size and checksum ``recorded``; else
    the file and the check that failed."""
    if not isinstance(recorded, dict):
        return f"{folder}/sdf.json: no manifest (file sizes and checksums)"
    for name in _MANIFEST_FILES:
        entry, path = recorded.get(name), folder / name
        if not isinstance(entry, dict):
            return f"{folder}/sdf.json: the manifest lists no {name}"
        if path.stat().st_size != entry.get("bytes"):
            return f"{path}: size {path.stat().st_size} B, the manifest says {entry.get('bytes')}"
        if _sha256(path) != entry.get("sha256"):
            return f"{path}: checksum (sha256) differs from the manifest's"
    return None


def check_covers_critical(fields: SDFSet, seg: Segmentation,
                          critical: list[str] | None = None) -> None:
    """Refuse (SDFError, naming them) critical anatomies of ``seg`` (``critical``, default
    every segment but the drillable bone) that have no field in ``fields``: the console must
    not start with one unguarded."""
    wanted = seg.critical_names() if critical is None else list(critical)
    missing = [n for n in wanted if n not in fields.names]
    if missing:
        raise SDFError(f"no distance field for the critical anatom"
                       f"{'y' if len(missing) == 1 else 'ies'} {', '.join(map(repr, missing))}"
                       f" (fields: {', '.join(fields.names) or 'none'}); refusing to start")


def _remove_leftovers(cache: Path) -> None:
    """Remove ``<key>.tmp<pid>`` folders of interrupted writes whose process is gone."""
    import shutil

    for tmp in cache.glob("*.tmp*"):
        pid = tmp.name.rpartition(".tmp")[2]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # its writer still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(tmp, ignore_errors=True)


def cache_dir() -> Path:
    """Where built fields are cached: ``$VFCONSOLE_CACHE`` or ``~/.cache/vfconsole``."""
    root = os.environ.get("VFCONSOLE_CACHE") or Path.home() / ".cache" / "vfconsole"
    return Path(root) / "sdf"


def load_or_build(seg: Segmentation, critical: list[str] | None = None,
                  margin_mm: float = DEFAULT_MARGIN_MM, progress: bool | None = None,
                  cache: Path | None = None, band_mm: float = DEFAULT_BAND_MM,
                  stride: int | None = None, store: bool = True) -> tuple[SDFSet, bool]:
    """Fields for ``seg`` from the cache, or built and cached. Returns (fields, from_cache).

    The key hashes the segmentation's voxels, segment table and geometry together with the
    build parameters, so a changed input never reuses a stale field. ``store=False``: a
    field built here is not written; the caller stores it (:func:`store_in_cache`; the
    console does once it serves: writing and checksumming a real CT's 0.45 GB took 0.9 s
    of its start-up).
    """
    names = seg.critical_names() if critical is None else list(critical)
    seg_hash = seg.content_hash()
    key = build_params_hash(seg_hash, names, margin_mm, band_mm, stride,
                            resampled=needs_resampling(seg.T_image_ijk))
    folder = (cache or cache_dir()) / key
    if folder.parent.is_dir():
        _remove_leftovers(folder.parent)
    if folder.exists():
        try:
            return SDFSet.load(folder), True
        except SDFError as exc:  # a damaged cache entry is removed and rebuilt
            print(f"vfconsole: distance-field cache entry {key} is damaged ({exc}); "
                  "rebuilding it", file=sys.stderr, flush=True)
            shutil.rmtree(folder, ignore_errors=True)
    fields = build_sdf(seg, names, margin_mm, progress, seg_hash, band_mm, stride)
    fields.info["cache_key"] = key
    if store:
        store_in_cache(fields, cache)
    return fields, False


def store_in_cache(fields: SDFSet, cache: Path | None = None) -> Path:
    """Write ``fields`` (built by :func:`load_or_build`, which set ``info["cache_key"]``) as
    their cache entry ``<cache or cache_dir()>/<key>``: into a temporary folder, renamed
    when complete, so a reader never sees half an entry (an interrupted write leaves a
    ``.tmp<pid>`` folder that a later :func:`load_or_build` removes). Returns the entry.
    SDFError as :meth:`SDFSet.save` raises it."""
    folder = (cache or cache_dir()) / fields.info["cache_key"]
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    fields.save(tmp)
    try:
        tmp.replace(folder)
    except OSError:  # another process cached it first; ours is equally valid
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


# ====================================================================== query kernel
def _pack_geometry(T_image_ijk: np.ndarray) -> np.ndarray:
    """(11, 4) float64: rows 0–2 T_ijk_image; rows 3–5 cols 0–2 M⁻ᵀ (index-space gradient →
    image gradient); row 6 cols 0–2 plane spacing (mm), col 3 = 1 if the voxel axes are
    orthogonal; rows 7–9 cols 0–2 M (index displacement → image displacement); row 10 cols
    0–2 the voxel size along each axis (mm; the metric of the feature level, whose grids are
    orthogonal), col 3 the half-voxel correction h_min/2 (mm)."""
    T = np.asarray(T_image_ijk, np.float64)
    geom = np.zeros((_GEOM_ROWS, 4))
    geom[0:3, :] = np.linalg.inv(T)[0:3, :]
    geom[3:6, 0:3] = np.linalg.inv(T[:3, :3]).T
    geom[6, 0:3] = plane_spacing(T)
    cols = T[:3, :3] / np.linalg.norm(T[:3, :3], axis=0)
    gram = cols.T @ cols
    geom[6, 3] = 1.0 if np.allclose(gram, np.eye(3), atol=1e-9) else 0.0
    geom[7:10, 0:3] = T[:3, :3]
    spacing = np.linalg.norm(T[:3, :3], axis=0)
    geom[10, 0:3] = spacing
    geom[10, 3] = 0.5 * spacing.min()
    return geom


@njit(cache=True, nogil=True)
def _fine_corner(data, bricks, poff, toff, nb1, nb2, i, j, l):
    """Stored fine value of voxel (i, j, l) of the crop (its brick must exist)."""
    return data[_fine_index(bricks, poff, toff, nb1, nb2, i, j, l)]


@njit(cache=True, nogil=True)
def _fine_index(bricks, poff, toff, nb1, nb2, i, j, l):
    """Index into ``data`` of the fine value of voxel (i, j, l) of the crop (its brick must
    exist): one brick lookup; the voxels of that brick follow at C-order offsets."""
    b = bricks[toff + ((i >> 3) * nb1 + (j >> 3)) * nb2 + (l >> 3)]
    return poff + b * 512 + ((i & 7) << 6) + ((j & 7) << 3) + (l & 7)


@njit(cache=True, nogil=True)
def _coarse_at(data, imeta, fmeta, a, x, y, z):
    """The coarse level of anatomy ``a`` at crop index coords (x, y, z) (clamped to the crop):
    (trilinear value mm, its cell gradient (3, mm per voxel)). The cell gradient is
    discontinuous across coarse cells: it is only used where the direction does not matter."""
    n0, n1, n2 = imeta[a, _I_N], imeta[a, _I_N + 1], imeta[a, _I_N + 2]
    m1, m2 = imeta[a, _I_M + 1], imeta[a, _I_M + 2]
    k = imeta[a, _I_K]
    x = min(max(x, 0.0), n0 - 1.0)
    y = min(max(y, 0.0), n1 - 1.0)
    z = min(max(z, 0.0), n2 - 1.0)
    # The coarse cell of the fine cell (i, j, l), as the fine level uses (the two agree);
    # k is 1, 2 or 4: a shift, and a product with 1/k (exact: a power of two).
    sh = 0 if k == 1 else (1 if k == 2 else 2)
    ik = 1.0 / (1 << sh)
    ci, cj, cl = min(int(x), n0 - 2) >> sh, min(int(y), n1 - 2) >> sh, min(int(z), n2 - 2) >> sh
    fx, fy, fz = (x - ci * k) * ik, (y - cj * k) * ik, (z - cl * k) * ik
    s1, s0 = m2, m1 * m2
    base = imeta[a, _I_COFF] + ci * s0 + cj * s1 + cl
    c000 = data[base]
    c001 = data[base + 1]
    c010 = data[base + s1]
    c011 = data[base + s1 + 1]
    c100 = data[base + s0]
    c101 = data[base + s0 + 1]
    c110 = data[base + s0 + s1]
    c111 = data[base + s0 + s1 + 1]
    c00 = c000 + (c001 - c000) * fz
    c01 = c010 + (c011 - c010) * fz
    c10 = c100 + (c101 - c100) * fz
    c11 = c110 + (c111 - c110) * fz
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    gz0 = (c001 - c000) + ((c011 - c010) - (c001 - c000)) * fy
    gz1 = (c101 - c100) + ((c111 - c110) - (c101 - c100)) * fy
    gy = (c01 - c00) + ((c11 - c10) - (c01 - c00)) * fx
    sc = fmeta[a, _F_STEPC]
    g = sc * ik
    return ((c0 + (c1 - c0) * fx) * sc, (c1 - c0) * g, gy * g,
            (gz0 + (gz1 - gz0) * fx) * g)


@njit(cache=True, nogil=True)
def _fine_at(data, bricks, imeta, fmeta, a, x, y, z):
    """The fine level's trilinear value (mm) at crop index coords (clamped; bricks needed)."""
    n0, n1, n2 = imeta[a, _I_N], imeta[a, _I_N + 1], imeta[a, _I_N + 2]
    x = min(max(x, 0.0), n0 - 1.0)
    y = min(max(y, 0.0), n1 - 1.0)
    z = min(max(z, 0.0), n2 - 1.0)
    i, j, l = min(int(x), n0 - 2), min(int(y), n1 - 2), min(int(z), n2 - 2)
    poff, toff = imeta[a, _I_POFF], imeta[a, _I_TOFF]
    nb1, nb2 = imeta[a, _I_NB + 1], imeta[a, _I_NB + 2]
    fx, fy, fz = x - i, y - j, z - l
    if (i & 7) < 7 and (j & 7) < 7 and (l & 7) < 7:  # the cell within one brick (343/512)
        base = _fine_index(bricks, poff, toff, nb1, nb2, i, j, l)
        f000, f001, f010, f011 = data[base], data[base + 1], data[base + 8], data[base + 9]
        f100, f101 = data[base + 64], data[base + 65]
        f110, f111 = data[base + 72], data[base + 73]
    else:
        f000 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i, j, l)
        f001 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i, j, l + 1)
        f010 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i, j + 1, l)
        f011 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i, j + 1, l + 1)
        f100 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i + 1, j, l)
        f101 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i + 1, j, l + 1)
        f110 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i + 1, j + 1, l)
        f111 = _fine_corner(data, bricks, poff, toff, nb1, nb2, i + 1, j + 1, l + 1)
    return _trilinear(f000, f001, f010, f011, f100, f101, f110, f111, fx, fy,
                      fz) * fmeta[a, _F_STEPF]


@njit(cache=True, nogil=True)
def _trilinear(f000, f001, f010, f011, f100, f101, f110, f111, fx, fy, fz):
    """Trilinear interpolation of a cell's corners ``f<di><dj><dl>`` at fractions (fx, fy, fz),
    in the one order of operations every fine read uses (so that they agree to the bit)."""
    f00 = f000 + (f001 - f000) * fz
    f01 = f010 + (f011 - f010) * fz
    f10 = f100 + (f101 - f100) * fz
    f11 = f110 + (f111 - f110) * fz
    f0 = f00 + (f01 - f00) * fy
    f1 = f10 + (f11 - f10) * fy
    return f0 + (f1 - f0) * fx


@njit(cache=True, nogil=True)
def _fine_seven(data, bricks, imeta, fmeta, a, x, y, z):
    """The fine level at (x, y, z) and at its six central-difference samples (±DELTA voxels:
    x+, x−, y+, y−, z+, z−), each exactly what :func:`_fine_at` gives there (the same corners,
    fractions and arithmetic), reading the 32 voxels they share once. For a point whose cell
    lies within one brick, away from the crop's faces (else seven :func:`_fine_at` calls):
    one brick lookup, and one more for each sample cell that crosses into the next brick."""
    n0, n1, n2 = imeta[a, _I_N], imeta[a, _I_N + 1], imeta[a, _I_N + 2]
    xp, xm, yp, ym, zp, zm = x + DELTA, x - DELTA, y + DELTA, y - DELTA, z + DELTA, z - DELTA
    i, j, l = int(x), int(y), int(z)
    if not (1.0 <= x <= n0 - 3.0 and 1.0 <= y <= n1 - 3.0 and 1.0 <= z <= n2 - 3.0
            and (i & 7) < 7 and (j & 7) < 7 and (l & 7) < 7
            and int(xp) == i + 1 and int(xm) == i - 1 and int(yp) == j + 1
            and int(ym) == j - 1 and int(zp) == l + 1 and int(zm) == l - 1):
        return (_fine_at(data, bricks, imeta, fmeta, a, x, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, xp, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, xm, y, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, yp, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, ym, z),
                _fine_at(data, bricks, imeta, fmeta, a, x, y, zp),
                _fine_at(data, bricks, imeta, fmeta, a, x, y, zm))
    poff, toff = imeta[a, _I_POFF], imeta[a, _I_TOFF]
    nb1, nb2 = imeta[a, _I_NB + 1], imeta[a, _I_NB + 2]
    o = _fine_index(bricks, poff, toff, nb1, nb2, i, j, l)
    f000, f001, f010, f011 = data[o], data[o + 1], data[o + 8], data[o + 9]
    f100, f101, f110, f111 = data[o + 64], data[o + 65], data[o + 72], data[o + 73]
    # The 4 voxels each sample cell adds (the point's brick's offsets, or its neighbour's):
    # planes i + 2 and i − 1 at (j..j+1, l..l+1) ...
    p = (o + 128 if (i & 7) <= 5
         else _fine_index(bricks, poff, toff, nb1, nb2, i + 2, j, l))
    g0, g1, g2, g3 = data[p], data[p + 1], data[p + 8], data[p + 9]
    p = o - 64 if (i & 7) >= 1 else _fine_index(bricks, poff, toff, nb1, nb2, i - 1, j, l)
    h0, h1, h2, h3 = data[p], data[p + 1], data[p + 8], data[p + 9]
    # ... rows j + 2 and j − 1 at (i..i+1, l..l+1) ...
    p = o + 16 if (j & 7) <= 5 else _fine_index(bricks, poff, toff, nb1, nb2, i, j + 2, l)
    r0, r1, r2, r3 = data[p], data[p + 1], data[p + 64], data[p + 65]
    p = o - 8 if (j & 7) >= 1 else _fine_index(bricks, poff, toff, nb1, nb2, i, j - 1, l)
    s0, s1, s2, s3 = data[p], data[p + 1], data[p + 64], data[p + 65]
    # ... columns l + 2 and l − 1 at (i..i+1, j..j+1).
    p = o + 2 if (l & 7) <= 5 else _fine_index(bricks, poff, toff, nb1, nb2, i, j, l + 2)
    t0, t1, t2, t3 = data[p], data[p + 8], data[p + 64], data[p + 72]
    p = o - 1 if (l & 7) >= 1 else _fine_index(bricks, poff, toff, nb1, nb2, i, j, l - 1)
    u0, u1, u2, u3 = data[p], data[p + 8], data[p + 64], data[p + 72]
    fx, fy, fz = x - i, y - j, z - l
    sf = fmeta[a, _F_STEPF]
    return (_trilinear(f000, f001, f010, f011, f100, f101, f110, f111, fx, fy, fz) * sf,
            _trilinear(f100, f101, f110, f111, g0, g1, g2, g3, xp - (i + 1), fy, fz) * sf,
            _trilinear(h0, h1, h2, h3, f000, f001, f010, f011, xm - (i - 1), fy, fz) * sf,
            _trilinear(f010, f011, r0, r1, f110, f111, r2, r3, fx, yp - (j + 1), fz) * sf,
            _trilinear(s0, s1, f000, f001, s2, s3, f100, f101, fx, ym - (j - 1), fz) * sf,
            _trilinear(f001, t0, f011, t1, f101, t2, f111, t3, fx, fy, zp - (l + 1)) * sf,
            _trilinear(u0, f000, u1, f010, u2, f100, u3, f110, fx, fy, zm - (l - 1)) * sf)


@njit(cache=True, nogil=True)
def _clamped_shift(x, d, n):
    """The index shift from x to the sample x + d clamped to the crop [0, n − 1]."""
    return min(max(x + d, 0.0), n - 1.0) - min(max(x, 0.0), n - 1.0)


@njit(cache=True, nogil=True)
def _far_squares(geom, bricks, imeta, a, x, y, z, all7):
    """Squared distances (mm²) from (x, y, z) and from its six central-difference samples
    (±DELTA voxels along each axis, clamped to the crop) to the nearest of the candidate
    features: those of the 3×3×3 feature-lattice nodes nearest to (x, y, z)
    (docs/distance-fields.md, "Feature level"). Each is a distance to a real inside voxel
    centre, so never below the exact one; it is the exact one wherever a candidate is the
    sample's nearest feature. ``all7`` False: only the first is computed (the others +inf).
    """
    n0, n1, n2 = imeta[a, _I_N], imeta[a, _I_N + 1], imeta[a, _I_N + 2]
    kf = imeta[a, _I_KF]
    mf1, mf2 = imeta[a, _I_MF + 1], imeta[a, _I_MF + 2]
    foff = imeta[a, _I_FOFF]
    bl, bjl = imeta[a, _I_BITS], imeta[a, _I_BITS + 1]
    ml, mj = (1 << bl) - 1, (1 << (bjl - bl)) - 1
    h0, h1, h2 = geom[10, 0], geom[10, 1], geom[10, 2]
    x = min(max(x, 0.0), n0 - 1.0)
    y = min(max(y, 0.0), n1 - 1.0)
    z = min(max(z, 0.0), n2 - 1.0)
    # A sample shifted by s (mm) along an axis: |e + s|² = q + 2s·e + s², as q + A·e + B.
    s = _clamped_shift(x, DELTA, n0) * h0
    ap0, bp0 = 2.0 * s, s * s
    s = _clamped_shift(x, -DELTA, n0) * h0
    am0, bm0 = 2.0 * s, s * s
    s = _clamped_shift(y, DELTA, n1) * h1
    ap1, bp1 = 2.0 * s, s * s
    s = _clamped_shift(y, -DELTA, n1) * h1
    am1, bm1 = 2.0 * s, s * s
    s = _clamped_shift(z, DELTA, n2) * h2
    ap2, bp2 = 2.0 * s, s * s
    s = _clamped_shift(z, -DELTA, n2) * h2
    am2, bm2 = 2.0 * s, s * s
    ikf = 1.0 / kf
    t0 = min(max(int(x * ikf + 0.5), 1), imeta[a, _I_MF] - 2)
    t1 = min(max(int(y * ikf + 0.5), 1), mf1 - 2)
    t2 = min(max(int(z * ikf + 0.5), 1), mf2 - 2)
    # p − box origin, in voxels: the candidates' box indices are subtracted from it.
    px = x - imeta[a, _I_BOX]
    py = y - imeta[a, _I_BOX + 1]
    pz = z - imeta[a, _I_BOX + 2]
    q0 = q1 = q2 = q3 = q4 = q5 = q6 = np.inf
    last = -1
    for u in range(t0 - 1, t0 + 2):
        for v in range(t1 - 1, t1 + 2):
            row = foff + (u * mf1 + v) * mf2
            for w in range(t2 - 1, t2 + 2):
                code = bricks[row + w]
                # Neighbouring nodes often share their nearest feature: one already taken
                # along w, v or u is skipped (the minimum is the same without it).
                if (code == last or (v > t1 - 1 and code == bricks[row - mf2 + w])
                        or (u > t0 - 1 and code == bricks[row - mf1 * mf2 + w])):
                    continue
                last = code
                e0 = (px - (code >> bjl)) * h0
                e1 = (py - ((code >> bl) & mj)) * h1
                e2 = (pz - (code & ml)) * h2
                q = e0 * e0 + e1 * e1 + e2 * e2
                q0 = min(q0, q)
                if all7:
                    q1 = min(q1, q + ap0 * e0 + bp0)
                    q2 = min(q2, q + am0 * e0 + bm0)
                    q3 = min(q3, q + ap1 * e1 + bp1)
                    q4 = min(q4, q + am1 * e1 + bm1)
                    q5 = min(q5, q + ap2 * e2 + bp2)
                    q6 = min(q6, q + am2 * e2 + bm2)
    return q0, q1, q2, q3, q4, q5, q6


@njit(cache=True, nogil=True)
def _blend_at(data, bricks, imeta, fmeta, a, x, y, z, far_sq, half):
    """The stored field (mm) at crop index coords (x, y, z): the fine level where the coarse
    interpolant c ≤ band, the feature level (``far_sq``: its squared distance there) where
    c ≥ the blend edge, blended linearly in c between (docs/distance-fields.md)."""
    c = _coarse_at(data, imeta, fmeta, a, x, y, z)[0]
    w = (fmeta[a, _F_BLEND] - c) * fmeta[a, _F_INVW]
    if w <= 0.0:
        return math.sqrt(far_sq) - half
    fine = _fine_at(data, bricks, imeta, fmeta, a, x, y, z)
    if w >= 1.0:
        return fine
    far = math.sqrt(far_sq) - half
    return far + w * (fine - far)


@njit(cache=True, nogil=True)
def _one_level_at(data, imeta, fmeta, a, x, y, z):
    return _coarse_at(data, imeta, fmeta, a, x, y, z)[0]


@njit(cache=True, nogil=True)
def _anatomy_at(geom, data, bricks, imeta, fmeta, a, x, y, z, cutoff_mm):
    """SDF (mm, the burr radius not subtracted) of anatomy ``a`` at crop index coords
    (x, y, z) and its index-space gradient (3; central differences ±DELTA voxels).

    Where the coarse interpolant is at or beyond ``cutoff_mm`` (and beyond the blend edge) the
    value is the coarse level's and the gradient its cell gradient: cheaper, and exact enough
    only to say that the point is that far (see :func:`query_point`).
    """
    c, g0, g1, g2 = _coarse_at(data, imeta, fmeta, a, x, y, z)
    if imeta[a, _I_KF] == 0:  # one exact level (stride 1)
        if c >= cutoff_mm:
            return c, g0, g1, g2
        return (c,
                _one_level_at(data, imeta, fmeta, a, x + DELTA, y, z)
                - _one_level_at(data, imeta, fmeta, a, x - DELTA, y, z),
                _one_level_at(data, imeta, fmeta, a, x, y + DELTA, z)
                - _one_level_at(data, imeta, fmeta, a, x, y - DELTA, z),
                _one_level_at(data, imeta, fmeta, a, x, y, z + DELTA)
                - _one_level_at(data, imeta, fmeta, a, x, y, z - DELTA))
    edge = fmeta[a, _F_BLEND]
    if c >= cutoff_mm and c >= edge:
        return c, g0, g1, g2
    half = geom[10, 3]
    # Within one voxel of the point c moves by at most that voxel's size (the coarse nodes
    # are 1-Lipschitz samples): all seven samples are fine-only below band − slack, and
    # feature-only beyond the blend edge + slack.
    slack = max(geom[10, 0], geom[10, 1], geom[10, 2]) + 1e-5
    if c < edge - 1.0 / fmeta[a, _F_INVW] - slack:  # every sample has w ≥ 1: fine only
        f0, fxp, fxm, fyp, fym, fzp, fzm = _fine_seven(data, bricks, imeta, fmeta, a, x, y, z)
        return f0, fxp - fxm, fyp - fym, fzp - fzm
    q0, q1, q2, q3, q4, q5, q6 = _far_squares(geom, bricks, imeta, a, x, y, z, True)
    if c > edge + slack:
        return (math.sqrt(q0) - half, math.sqrt(q1) - math.sqrt(q2),
                math.sqrt(q3) - math.sqrt(q4), math.sqrt(q5) - math.sqrt(q6))
    d = _blend_at(data, bricks, imeta, fmeta, a, x, y, z, q0, half)
    g0 = (_blend_at(data, bricks, imeta, fmeta, a, x + DELTA, y, z, q1, half)
          - _blend_at(data, bricks, imeta, fmeta, a, x - DELTA, y, z, q2, half))
    g1 = (_blend_at(data, bricks, imeta, fmeta, a, x, y + DELTA, z, q3, half)
          - _blend_at(data, bricks, imeta, fmeta, a, x, y - DELTA, z, q4, half))
    g2 = (_blend_at(data, bricks, imeta, fmeta, a, x, y, z + DELTA, q5, half)
          - _blend_at(data, bricks, imeta, fmeta, a, x, y, z - DELTA, q6, half))
    return d, g0, g1, g2


@njit(cache=True, nogil=True)
def _value_at(geom, data, bricks, imeta, fmeta, a, x, y, z):
    """The stored field (mm) alone at crop index coords: what the query returns there."""
    if imeta[a, _I_KF] == 0:
        return _one_level_at(data, imeta, fmeta, a, x, y, z)
    c = _coarse_at(data, imeta, fmeta, a, x, y, z)[0]
    w = (fmeta[a, _F_BLEND] - c) * fmeta[a, _F_INVW]
    q = 0.0 if w >= 1.0 else _far_squares(geom, bricks, imeta, a, x, y, z, False)[0]
    return _blend_at(data, bricks, imeta, fmeta, a, x, y, z, q, geom[10, 3])


@njit(cache=True)  # holds the GIL: see the note in console/loop/control_loop.py
def query_point(p, burr_r, geom, data, bricks, imeta, fmeta, out_dist, out_dir, out_far,
                smooth_below_mm=np.inf):
    """Query every anatomy at image point ``p`` (3,) mm; fills the outputs, allocates nothing.

    Args:
        p: (3,) float64 point, image frame (LPS) mm.
        burr_r: burr radius, mm (subtracted from the SDF).
        geom, data, bricks, imeta, fmeta: ``SDFSet.kernel_args``.
        smooth_below_mm: where the burr-surface distance may be below this, the distance and
            direction are the exact field's (docs/distance-fields.md); where the coarse level
            puts it beyond ``smooth_below_mm + COARSE_UNDER_MM`` (a margin well above the
            coarse level's largest overestimate, ``COARSE_OVER_MM``), the coarse value and its
            cell gradient, ≈4× cheaper: the exact distance there is ≥ ``smooth_below_mm`` too.
            The tick passes the largest τf in force (``tick_kernel.exact_below_mm``): no
            force acts beyond it, whatever the value.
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
    cutoff = smooth_below_mm + burr_r + COARSE_UNDER_MM
    best = -1
    best_d = np.inf
    for a in range(imeta.shape[0]):
        n0, n1, n2 = imeta[a, _I_N], imeta[a, _I_N + 1], imeta[a, _I_N + 2]
        x = u0 - imeta[a, _I_START]
        y = u1 - imeta[a, _I_START + 1]
        z = u2 - imeta[a, _I_START + 2]
        # A hair of slack so that points computed onto the crop's edge voxels count as inside.
        inside = ((-_EDGE <= x <= n0 - 1.0 + _EDGE) and (-_EDGE <= y <= n1 - 1.0 + _EDGE)
                  and (-_EDGE <= z <= n2 - 1.0 + _EDGE))
        if inside:
            d, g0, g1, g2 = _anatomy_at(geom, data, bricks, imeta, fmeta, a, x, y, z, cutoff)
            out_far[a] = False
            # Index-space gradient → image frame: grad_image = M^-T grad_ijk.
            v0 = geom[3, 0] * g0 + geom[3, 1] * g1 + geom[3, 2] * g2
            v1 = geom[4, 0] * g0 + geom[4, 1] * g1 + geom[4, 2] * g2
            v2 = geom[5, 0] * g0 + geom[5, 1] * g1 + geom[5, 2] * g2
        else:
            # Lower bound: distance to the anatomy's bounding box (voxel faces), in mm.
            e0 = _excess(u0, fmeta[a, _F_LO], fmeta[a, _F_HI])
            e1 = _excess(u1, fmeta[a, _F_LO + 1], fmeta[a, _F_HI + 1])
            e2 = _excess(u2, fmeta[a, _F_LO + 2], fmeta[a, _F_HI + 2])
            h0, h1, h2 = geom[6, 0] * e0, geom[6, 1] * e1, geom[6, 2] * e2
            if geom[6, 3] > 0.5:
                d = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
            else:
                d = max(abs(h0), abs(h1), abs(h2))
            out_far[a] = True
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


@njit(cache=True, nogil=True)
def _excess(u, lo, hi):
    """Signed index distance of u beyond [lo, hi] (0 inside)."""
    if u < lo:
        return u - lo
    if u > hi:
        return u - hi
    return 0.0


@njit(cache=True, nogil=True, parallel=True)
def _query_many(pts, burr_r, geom, data, bricks, imeta, fmeta, dist, dirs, far, nearest,
                smooth_below_mm):
    for n in prange(pts.shape[0]):
        nearest[n] = query_point(pts[n], burr_r, geom, data, bricks, imeta, fmeta, dist[n],
                                 dirs[n], far[n], smooth_below_mm)


@njit(cache=True, nogil=True, parallel=True)
def _at_voxels(geom, data, bricks, imeta, fmeta, a, ijk, sdf, grad):
    """SDF (mm) and image-frame gradient (not normalised) of anatomy ``a`` at crop voxels
    ``ijk`` (N, 3), as the query computes them with continuous directions everywhere."""
    for n in prange(ijk.shape[0]):
        d, g0, g1, g2 = _anatomy_at(geom, data, bricks, imeta, fmeta, a, float(ijk[n, 0]),
                                    float(ijk[n, 1]), float(ijk[n, 2]), np.inf)
        sdf[n] = d
        for r in range(3):
            grad[n, r] = geom[3 + r, 0] * g0 + geom[3 + r, 1] * g1 + geom[3 + r, 2] * g2


@njit(cache=True, nogil=True, parallel=True)
def _reconstruct(geom, data, bricks, imeta, fmeta, a, out):
    """The field of anatomy ``a`` at every voxel centre of its crop (what the query returns)."""
    n0, n1, n2 = out.shape
    for i in prange(n0):
        for j in range(n1):
            for l in range(n2):
                out[i, j, l] = _value_at(geom, data, bricks, imeta, fmeta, a, float(i),
                                         float(j), float(l))


@njit(cache=True, nogil=True, parallel=True)
def _reconstruct_levels(data, bricks, imeta, fmeta, a, coarse, weight):
    """The coarse interpolant alone and the fine level's blend weight at every voxel centre."""
    n0, n1, n2 = coarse.shape
    edge, invw = fmeta[a, _F_BLEND], fmeta[a, _F_INVW]
    for i in prange(n0):
        for j in range(n1):
            for l in range(n2):
                coarse[i, j, l] = _coarse_at(data, imeta, fmeta, a, float(i), float(j),
                                             float(l))[0]
                w = (edge - coarse[i, j, l]) * invw
                weight[i, j, l] = min(max(w, 0.0), 1.0)


def reconstruct_levels(fields: SDFSet, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stored field, coarse level alone, fine blend weight) at every voxel centre of a crop.

    float32 arrays of the crop's shape; the weight is 1 where the field is the fine level
    alone and 0 where it is the feature level alone. For accuracy checks (tests, bench).
    """
    a = fields.index(name)
    shape = tuple(int(s) for s in fields.imeta[a, _I_N:_I_N + 3])
    values, coarse, weight = (np.empty(shape, np.float32) for _ in range(3))
    _reconstruct(*fields.kernel_args, a, values)
    _reconstruct_levels(fields.data, fields.bricks, fields.imeta, fields.fmeta, a, coarse,
                        weight)
    return values, coarse, weight


def query_voxels(fields: SDFSet, name: str, ijk) -> tuple[np.ndarray, np.ndarray]:
    """SDF (mm) and unit image-frame direction of ``name`` at voxels ``ijk`` (N, 3) of its
    crop, computed as :func:`query_point` does with continuous directions everywhere (zero
    where the gradient vanishes). For accuracy checks (tests, bench)."""
    a = fields.index(name)
    ijk = np.ascontiguousarray(ijk, dtype=np.int64).reshape(-1, 3)
    n = fields.imeta[a, _I_N:_I_N + 3]
    if ijk.size and (ijk.min() < 0 or np.any(ijk.max(axis=0) >= n)):
        raise SDFError(f"{name!r}: voxel indices outside its crop {n.tolist()}")
    sdf = np.empty(len(ijk))
    grad = np.empty((len(ijk), 3))
    _at_voxels(*fields.kernel_args, a, ijk, sdf, grad)
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    return sdf, np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)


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
           "coarse_stride", "reconstruct_levels", "field_mask", "orthogonal_grid",
           "DEFAULT_MARGIN_MM", "DEFAULT_BAND_MM"]
