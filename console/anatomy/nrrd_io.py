"""Read 3D Slicer ``.seg.nrrd`` segmentations and plain label-map ``.nrrd`` files.

Variants handled (all seen in real files, see ``../shared/data/slicer/README.md``):

* Slicer ≥ 4.11 single layer: 3-D, segments share the layer by ``SegmentN_LabelValue``.
* Slicer 5 multi-layer (overlapping segments): 4-D, ``kinds: list domain domain domain``,
  ``SegmentN_Layer`` picks the list index.
* Slicer 4 before shared label maps: 4-D list, **one segment per list index**, no
  ``LabelValue``/``Layer`` keys (any non-zero voxel belongs to the segment).
* The early SlicerRT format (≈2015): 4-D, all kinds ``domain``, ``space dimension: 4``, no
  ``space`` line (Slicer's world, RAS, is assumed), ``SegmentN_DefaultColor``, and segment
  extents that are absolute: the file's origin is that of extent index 0, so the first stored
  voxel sits at ``Segmentation_Extent``'s start (``T_image_ijk`` is shifted accordingly).
* A plain label map (no ``SegmentN_*`` keys, e.g. nnU-Net output), integer or float labels,
  named through a label table.

Geometry: ``T_image_ijk`` is built from ``space directions`` and ``space origin`` (never
assumed diagonal) and expressed in LPS; a RAS file is converted with ``T_LPS_RAS``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import nrrd
import numpy as np
from numba import njit, prange

from ..frames import T_LPS_RAS
from ..pages import small_pages
from .labels import LabelTable
from .segmentation import (
    Segment,
    Segmentation,
    SegmentationError,
    default_color,
    is_drillable,
)

_SPACES = {
    "left-posterior-superior": "LPS", "lps": "LPS",
    "right-anterior-superior": "RAS", "ras": "RAS",
}

_SEGMENT_KEY = re.compile(r"^Segment(\d+)_(\w+)$")


def read_nrrd_segmentation(path: str | Path, labels: LabelTable | None = None) -> Segmentation:
    """Read a ``.seg.nrrd`` or a label-map ``.nrrd`` into a :class:`Segmentation` (image = LPS).

    ``labels`` names the labels of a plain label map; for a Slicer segmentation the file's own
    segment metadata wins and a given table is ignored (with a warning).
    """
    path = Path(path)
    data, header = _read(path)
    segment_keys = _segment_metadata(header)
    warnings: list[str] = []
    if segment_keys:
        if labels is not None:
            warnings.append(f"{path}: has its own segment names; label table {labels.source} "
                            "ignored")
        seg = _slicer_segmentation(path, data, header, segment_keys)
    else:
        seg = _label_map(path, data, header, labels)
        if labels is None and seg.segments:
            # Every value becomes a critical anatomy: a bone label too (jhu_011's 1, "Bone",
            # would be guarded and not drillable), under a name that says nothing.
            warnings.append(
                f"{path}: a plain label map read without a label table: its "
                f"{len(seg.segments)} values are named label_<value> and all are critical "
                "anatomies, none drillable bone; give its table (--labels CSV)")
    if "assumed" in seg.source_space:
        warnings.append(f"{path}: {seg.source_space}")
    if "space origin" not in header:  # (NRRD's default; Slicer writes one)
        warnings.append(f"{path}: no 'space origin': voxel 0 is placed at the image origin "
                        "(0, 0, 0); if the file was cropped from a scan, its anatomy is "
                        "shifted by the crop's offset")
    seg.warnings[:0] = warnings
    return seg.drop_empty()


# --------------------------------------------------------------------------- reading
def _read(path: Path) -> tuple[np.ndarray, dict]:
    if not path.is_file():
        raise SegmentationError(f"{path}: no such file")
    _check_data_file(path)
    try:
        with open(path, "rb") as fh, small_pages():  # buffers written once: 4 KB pages
            header = nrrd.read_header(fh)
            data = _read_gzip_data(path, header, fh)
            if data is None:
                data = nrrd.read_data(header, fh, str(path))
    except SegmentationError:
        raise
    except Exception as exc:  # pynrrd raises many types for corrupt input
        raise SegmentationError(
            f"{path}: cannot read NRRD ({type(exc).__name__}: {exc}); the file is truncated, "
            "corrupt or not NRRD"
        ) from exc
    return data, header


#: NRRD type names (the format's spelling variants) → numpy kinds; "block" is not one.
_NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), "i1"),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16",
                     "int16_t"), "i2"),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"),
                    "u2"),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), "i4"),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    **dict.fromkeys(("longlong", "long long", "long long int", "signed long long",
                     "signed long long int", "int64", "int64_t"), "i8"),
    **dict.fromkeys(("ulonglong", "unsigned long long", "unsigned long long int", "uint64",
                     "uint64_t"), "u8"),
    "float": "f4", "double": "f8",
}
#: Decompressed bytes per step of :func:`_read_gzip_data` (each copied into the array).
_INFLATE_CHUNK = 1 << 24


def _read_gzip_data(path: Path, header: dict, fh) -> np.ndarray | None:
    """The data of an attached, gzip-encoded NRRD (Slicer's default), Fortran index order as
    pynrrd returns it, or None for any other layout (pynrrd reads those).

    Inflated with ISA-L (``isal``), 3–4× faster than zlib: a real CT's 133 M float voxels
    took 1.9 s to inflate with zlib, 0.56 s with ISA-L; and straight into the array, without
    the copy of the whole buffer pynrrd makes. **Float data are label maps here** (every
    reader of this module takes labels; ``_as_labels`` refuses anything else): they are
    checked and turned into uint8 labels (uint16 above 255) chunk by chunk as they are
    inflated, so the float array (4 bytes a voxel: jhu_011's 532 MB, whose first touch alone
    took ≈1.5 s on the 2-core VM) never exists. A stream that ends early, holds more than
    the sizes say or is corrupt raises SegmentationError naming the file; so do values that
    are not labels (the messages of ``_as_labels``).
    """
    if (str(header.get("encoding", "")).lower() not in ("gzip", "gz")
            or header.get("data file", header.get("datafile")) is not None
            or int(header.get("line skip", header.get("lineskip", 0))) != 0
            or int(header.get("byte skip", header.get("byteskip", 0))) != 0):
        return None
    kind = _NRRD_TYPES.get(str(header.get("type", "")).lower())
    sizes = np.asarray(header.get("sizes", []), dtype=np.int64)
    if kind is None or sizes.ndim != 1 or len(sizes) != int(header.get("dimension", -1)):
        return None
    endian = str(header.get("endian", "")).lower()
    if kind[1] != "1" and endian not in ("little", "big"):
        # No (or no valid) endian for multi-byte data: pynrrd refuses it, naming the field;
        # never guess (a big-endian file read as little-endian is a silent wrong label map).
        return None
    dtype = np.dtype(("<" if endian == "little" else ">") + kind)
    compressed = fh.read()
    n = int(sizes.prod())
    if dtype.kind == "f":
        flat = _inflate_float_labels(path, header, sizes, compressed, dtype, np.uint8)
        if flat is None:  # a label above 255: once more, into uint16
            flat = _inflate_float_labels(path, header, sizes, compressed, dtype, np.uint16)
    else:
        flat = np.empty(n, dtype)
        dst = memoryview(flat).cast("B")

        def sink(chunk: bytes, pos: int) -> None:
            dst[pos:pos + len(chunk)] = chunk

        _inflate(path, header, sizes, compressed, n * dtype.itemsize, sink)
    return flat.reshape(tuple(sizes[::-1].tolist())).T


def _inflate(path: Path, header: dict, sizes, compressed: bytes, nbytes: int, sink) -> None:
    """Inflate the gzip stream ``compressed`` in steps of :data:`_INFLATE_CHUNK` bytes,
    ``sink(chunk, offset)`` each; exactly ``nbytes`` must come out (SegmentationError
    naming the file otherwise, or when the stream is corrupt)."""
    from isal import isal_zlib

    inflate = isal_zlib.decompressobj(16 + isal_zlib.MAX_WBITS)
    pos, pending = 0, compressed
    what = f"its sizes {sizes.tolist()} and type {header.get('type')!r} say"
    try:
        while pending and not inflate.eof:
            chunk = inflate.decompress(pending, _INFLATE_CHUNK)
            pending = inflate.unconsumed_tail
            if pos + len(chunk) > nbytes:
                raise SegmentationError(f"{path}: its gzip data holds more than the "
                                        f"{nbytes} bytes {what}")
            sink(chunk, pos)
            pos += len(chunk)
    except isal_zlib.error as exc:
        raise SegmentationError(f"{path}: its gzip data is corrupt ({exc})") from exc
    if not inflate.eof or pos != nbytes:
        raise SegmentationError(f"{path}: its gzip data ends after {pos} of the {nbytes} "
                                f"bytes {what}: the file is truncated")


def _inflate_float_labels(path: Path, header: dict, sizes, compressed: bytes, dtype,
                          out_dtype) -> np.ndarray | None:
    """Float label data inflated and turned into ``out_dtype`` labels as they come (one
    compiled pass a chunk); None when a label exceeds ``out_dtype`` (uint8: call again
    with uint16). Refuses non-finite, non-integer, negative values and labels above
    65535 as ``_as_labels`` does."""
    n = int(sizes.prod())
    out = np.empty(n, out_dtype)
    flags = np.zeros(4, np.int64)  # [non-finite, not whole, negative, largest label]
    carry = b""  # a value split across two chunks

    def sink(chunk: bytes, pos: int) -> None:
        nonlocal carry
        data = carry + chunk if carry else chunk
        whole = len(data) - len(data) % dtype.itemsize
        carry = data[whole:]
        values = np.frombuffer(data, dtype, count=whole // dtype.itemsize)
        if not values.dtype.isnative:
            values = values.astype(values.dtype.newbyteorder("="))
        first = (pos - (len(data) - len(chunk))) // dtype.itemsize
        _float_labels_chunk(values, out, first, flags)

    _inflate(path, header, sizes, compressed, n * dtype.itemsize, sink)
    _refuse_bad_labels(path, bool(flags[0]), bool(flags[1]), bool(flags[2]), int(flags[3]))
    return out if flags[3] <= np.iinfo(out_dtype).max else None


@njit(cache=True, nogil=True)
def _float_labels_chunk(values, out, first, flags):
    """``out[first + n] = values[n]`` as an integer label; flags (4,) int64 gather
    [any non-finite, any not whole, any negative, the largest value] (a value that does
    not fit ``out``: the caller sees it in the largest value). The common chunk, every
    value a label that fits, takes one branch-free pass; the checks that say what is wrong
    run only over a chunk that has something wrong."""
    top = np.iinfo(out.dtype).max
    fits = True
    largest = 0.0
    for n in range(values.size):
        x = values[n]
        fits &= (x >= 0.0) & (x <= top) & (x == math.floor(x))  # NaN fails every test
        largest = max(largest, x)
        out[first + n] = int(x) if x <= top else 0
    if fits:
        flags[3] = max(flags[3], int(largest))
        return
    for n in range(values.size):
        x = values[n]
        if not math.isfinite(x):
            flags[0] = 1
            continue
        if x != math.floor(x):
            flags[1] = 1
        if x < 0:
            flags[2] = 1
        elif x > flags[3]:
            flags[3] = int(x) if x < 1e12 else 1 << 40  # (beyond any label: refused)


def _check_data_file(path: Path) -> None:
    """A detached header's data file (``data file``/``datafile``) must lie in or under the
    header's folder: a header must not make the console read any file it names elsewhere."""
    try:
        header = nrrd.read_header(str(path))
    except Exception as exc:  # pynrrd raises many types for corrupt input
        raise SegmentationError(
            f"{path}: cannot read the NRRD header ({type(exc).__name__}: {exc}); the file is "
            "truncated, corrupt or not NRRD"
        ) from exc
    value = header.get("data file", header.get("datafile"))
    if value is None:
        return
    first = str(value).split()[0] if str(value).split() else ""
    if first.upper() == "LIST":
        raise SegmentationError(f"{path}: 'data file: LIST' (a list of data files) is not "
                                "supported; write one attached or detached data file")
    folder = path.parent.resolve()
    target = (folder / first).resolve()
    if not target.is_relative_to(folder):
        raise SegmentationError(f"{path}: its data file {first!r} lies outside the header's "
                                f"folder {folder}; a detached data file must be in or under it")


def _segment_metadata(header: dict) -> dict[int, dict[str, str]]:
    """``{segment index: {key: value}}`` from the ``SegmentN_*`` header fields."""
    out: dict[int, dict[str, str]] = {}
    for key, value in header.items():
        m = _SEGMENT_KEY.match(key)
        if m:
            out.setdefault(int(m.group(1)), {})[m.group(2)] = str(value)
    return dict(sorted(out.items()))


def _space(path: Path, header: dict) -> tuple[str, str]:
    """(frame of the file's coordinates: LPS or RAS, how that was decided)."""
    space = header.get("space")
    if space is None:
        if "space dimension" in header:
            # Early Slicer segmentations wrote ITK's 4-D image without a space line; Slicer
            # read the coordinates as its world frame, RAS.
            return "RAS", "RAS (assumed: no 'space' field, early Slicer format)"
        return "LPS", "unknown (LPS assumed: no 'space' field)"
    name = _SPACES.get(str(space).strip().lower())
    if name is None:
        raise SegmentationError(
            f"{path}: unsupported space {space!r}; expected left-posterior-superior (LPS) or "
            "right-anterior-superior (RAS)"
        )
    return name, name


def _geometry(path: Path, header: dict, spatial_axes: list[int]) -> np.ndarray:
    """4×4 ``T_file_ijk`` (file's space, mm) from space directions/origin of the spatial axes."""
    if "space directions" in header:
        dirs = np.asarray(header["space directions"], dtype=np.float64)
        cols = []
        for ax in spatial_axes:
            v = dirs[ax]
            if not np.all(np.isfinite(v)):
                raise SegmentationError(
                    f"{path}: 'space directions' of axis {ax} is 'none' but the axis is spatial"
                )
            cols.append(v[:3])
            if v.shape[0] > 3 and np.any(v[3:] != 0):
                raise SegmentationError(f"{path}: axis {ax} has a non-spatial direction {v}")
        linear = np.stack(cols, axis=1)
    elif "spacings" in header:
        sp = np.asarray(header["spacings"], dtype=np.float64)[spatial_axes]
        linear = np.diag(sp)
    else:
        raise SegmentationError(f"{path}: no 'space directions' or 'spacings': voxel size unknown")
    origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)[:3]
    if not (np.all(np.isfinite(linear)) and np.all(np.isfinite(origin))):
        raise SegmentationError(f"{path}: space directions or origin are not finite")
    if abs(np.linalg.det(linear)) < 1e-12:
        raise SegmentationError(f"{path}: space directions are singular {linear.tolist()}")
    T = np.eye(4)
    T[:3, :3] = linear
    T[:3, 3] = origin
    return T


def _split_axes(path: Path, data: np.ndarray, header: dict) -> tuple[np.ndarray, list[int]]:
    """Data as (layers, I, J, K) and the indices of the spatial axes in the file."""
    kinds = [str(k).lower() for k in header.get("kinds", ["domain"] * data.ndim)]
    if data.ndim == 3:
        return data[np.newaxis], [0, 1, 2]
    if data.ndim == 4:
        if kinds[0] in ("list", "vector", "point", "covariant-vector", "normal", "none"):
            return data, [1, 2, 3]
        if kinds == ["domain"] * 4:  # early format: segments along the 4th axis
            return np.moveaxis(data, 3, 0), [0, 1, 2]
    raise SegmentationError(
        f"{path}: {data.ndim}-D data with kinds {kinds}; a segmentation must be 3-D, or 4-D "
        "with one list axis of layers"
    )


def _as_labels(path: Path, layers: np.ndarray) -> np.ndarray:
    """Integer label layers (uint8/uint16), refusing non-integer or negative values."""
    finite = whole = True
    if np.issubdtype(layers.dtype, np.floating):
        finite, whole = _float_flags(_flat(layers))
        _refuse_bad_labels(path, not finite, not whole, False, 0)
    elif not np.issubdtype(layers.dtype, np.integer):
        raise SegmentationError(f"{path}: data type {layers.dtype} is not a label type")
    if layers.dtype == np.uint8:  # labels as they are (the gzip reader's float labels too)
        return layers
    negative = bool(layers.size and not np.issubdtype(layers.dtype, np.unsignedinteger)
                    and layers.min() < 0)
    top = int(layers.max()) if layers.size else 0
    _refuse_bad_labels(path, False, False, negative, top)
    return layers.astype(np.uint8 if top < 256 else np.uint16, copy=False)


def _refuse_bad_labels(path: Path, nonfinite: bool, not_whole: bool, negative: bool,
                       top: int) -> None:
    """SegmentationError naming the file for values that are no labels (in this order)."""
    if nonfinite:
        raise SegmentationError(f"{path}: label map contains NaN or infinite values")
    if not_whole:
        raise SegmentationError(
            f"{path}: float label map has non-integer values: it is an image, not labels")
    if negative:
        raise SegmentationError(f"{path}: negative label values")
    if top > 65535:
        raise SegmentationError(f"{path}: label value {top} is above 65535")


def _flat(a: np.ndarray) -> np.ndarray:
    """A 1-D view of ``a`` in its memory order (a copy only when it is not contiguous)."""
    return a.ravel(order="K")


# One pass each over a real CT's 133 M voxels, in parallel: numpy's round / array_equal and
# bincount (which widens every voxel to int64 first) took 1.1 s and 2.0 s of its load.
_CHUNKS = 64


@njit(cache=True, nogil=True, parallel=True)
def _float_flags(flat):
    """(every value finite, every finite value a whole number) of a 1-D float array."""
    n = flat.size
    bad = np.zeros((_CHUNKS, 2), np.bool_)
    for c in prange(_CHUNKS):
        for i in range(c * n // _CHUNKS, (c + 1) * n // _CHUNKS):
            x = flat[i]
            if not math.isfinite(x):
                bad[c, 0] = True
            elif x != math.floor(x):
                bad[c, 1] = True
    return not bad[:, 0].any(), not bad[:, 1].any()


@njit(cache=True, nogil=True, parallel=True)
def _value_counts(flat, top):
    """Voxels of each value 0..top (1-D unsigned integer array, every value ≤ top)."""
    n = flat.size
    counts = np.zeros((_CHUNKS, top + 1), np.int64)
    for c in prange(_CHUNKS):
        for i in range(c * n // _CHUNKS, (c + 1) * n // _CHUNKS):
            counts[c, flat[i]] += 1
    return counts.sum(axis=0)


def present_labels(layer: np.ndarray) -> list[int]:
    """The non-zero values of an unsigned integer label layer, ascending."""
    top = int(layer.max()) if layer.size else 0
    return [int(v) for v in np.flatnonzero(_value_counts(_flat(layer), top)) if v != 0]


def _to_image(path: Path, header: dict, T_file_ijk: np.ndarray) -> tuple[np.ndarray, str]:
    space, described = _space(path, header)
    T = T_LPS_RAS @ T_file_ijk if space == "RAS" else T_file_ijk
    return T, described


# --------------------------------------------------------------------------- Slicer .seg.nrrd
def _slicer_segmentation(path: Path, data: np.ndarray, header: dict,
                         meta: dict[int, dict[str, str]]) -> Segmentation:
    stack, spatial = _split_axes(path, data, header)
    stack = _as_labels(path, stack)
    T_file_ijk = _geometry(path, header, spatial)
    early = "space" not in header and "space dimension" in header
    if early and "Segmentation_Extent" in header:
        start = _ints(path, "Segmentation_Extent", header["Segmentation_Extent"], 6)[0::2]
        T_file_ijk[:3, 3] += T_file_ijk[:3, :3] @ np.asarray(start, dtype=np.float64)
    T_image_ijk, described = _to_image(path, header, T_file_ijk)
    shared = any("LabelValue" in m for m in meta.values())
    n_layers = stack.shape[0]
    segments = []
    for index, m in meta.items():
        field = f"Segment{index}"
        name = m.get("Name") or m.get("ID") or field
        if shared:
            if "LabelValue" not in m and len(meta) > 1:
                named = [x.get("Name") or x.get("ID") or f"Segment{i}"
                         for i, x in meta.items() if i != index]
                raise SegmentationError(
                    f"{path}: {field} ({name!r}) has no {field}_LabelValue in a file of "
                    f"{len(meta)} segments: its voxels cannot be told from those of "
                    f"{', '.join(repr(n) for n in named)}")
            label = _ints(path, f"{field}_LabelValue", m.get("LabelValue", "1"), 1)[0]
            if "Layer" not in m and n_layers > 1:  # which layer holds it cannot be guessed
                raise SegmentationError(
                    f"{path}: {field} ({name!r}) has no {field}_Layer in a file of "
                    f"{n_layers} layers: its voxels cannot be found")
            layer = _ints(path, f"{field}_Layer", m.get("Layer", "0"), 1)[0]
        else:
            label, layer = 1, index  # one segment per list index, any non-zero voxel
        if not 0 <= layer < n_layers:
            raise SegmentationError(
                f"{path}: {field} ({name!r}) is on layer {layer} but the file has {n_layers}"
            )
        if label <= 0:
            raise SegmentationError(f"{path}: {field}_LabelValue must be positive, got {label}")
        color = _color(path, field, m, index)
        segments.append(Segment(name=name, label=label, layers=(layer,), color=color,
                                segment_id=m.get("ID", ""), drillable=is_drillable(name)))
    if not shared:
        stack = (stack != 0).astype(np.uint8)
    # One contiguous array per layer (a 4-D file interleaves its layers voxel by voxel).
    layers = [np.asfortranarray(layer) for layer in stack]
    return Segmentation(layers=layers, segments=segments, T_image_ijk=T_image_ijk,
                        source=str(path), source_space=described)


def _color(path: Path, field: str, m: dict[str, str], index: int) -> tuple[float, float, float]:
    text = m.get("Color") or m.get("DefaultColor")
    if text is None:
        return default_color(index)
    try:
        rgb = tuple(float(v) for v in text.split())
    except ValueError as exc:
        raise SegmentationError(f"{path}: {field}_Color {text!r} is not numeric") from exc
    if len(rgb) != 3 or not all(np.isfinite(rgb)):
        raise SegmentationError(f"{path}: {field}_Color {text!r} is not three numbers")
    return tuple(float(min(1.0, max(0.0, c))) for c in rgb)  # type: ignore[return-value]


def _ints(path: Path, field: str, text: str, n: int) -> list[int]:
    try:
        values = [int(v) for v in str(text).split()]
    except ValueError as exc:
        raise SegmentationError(f"{path}: {field} {text!r} is not integer") from exc
    if len(values) != n:
        raise SegmentationError(f"{path}: {field} {text!r} must have {n} integer(s)")
    return values


# --------------------------------------------------------------------------- label maps
def _label_map(path: Path, data: np.ndarray, header: dict,
               labels: LabelTable | None) -> Segmentation:
    if data.ndim != 3:
        raise SegmentationError(
            f"{path}: a label map must be 3-D, this one is {data.ndim}-D with no segment metadata"
        )
    layer = _as_labels(path, data)
    T_image_ijk, described = _to_image(path, header, _geometry(path, header, [0, 1, 2]))
    present = present_labels(layer)
    if labels is None:
        segments = [Segment(f"label_{v}", v, (0,), default_color(i)) for i, v in
                    enumerate(present)]
    else:
        table = labels.by_label()
        missing = sorted(set(present) - set(table))
        if missing:
            raise SegmentationError(
                f"{path}: label value(s) {missing} are in the image but not in the label table "
                f"{labels.source}: the table does not match this label map"
            )
        segments = [Segment(e.name, e.label, (0,), e.color, drillable=is_drillable(e.name))
                    for e in labels.entries]
    return Segmentation(layers=[layer], segments=segments, T_image_ijk=T_image_ijk,
                        source=str(path), source_space=described)
