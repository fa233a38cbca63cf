"""Read the FIVRS / volumetric_drilling RGBA PNG slice stacks.

Format (``../shared/data/anatomy/README.md``): files ``<prefix><k>.png`` for k = 0..N-1, the
number not zero-padded (sort numerically). Pixel ``[row, col]`` of file k is voxel
``(i=row, j=col, k)``. Alpha 0 = empty; alpha 255 = one label whose colour is the table's
``png_r/g/b``; alpha 254 = two overlapping segments, whose colour the converter wrote as
``uint8(255 · (c1 + c2)) mod 256`` from the two float colours; alpha 253 likewise marks three
(seen in RT147_256). Overlap voxels are decoded into every segment: the lowest label (usually
Bone) on layer 0, the next on layer 1, the third on layer 2.

The stacks carry no geometry. The spacing comes from the user; orientation and origin from a
NRRD header JSON (``<folder>.nrrd_header.json`` beside the folder, or given explicitly) when
there is one, else the grid is axis-aligned at the origin and ``source_space`` says so.
"""

from __future__ import annotations

import itertools
import json
import os
import re
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from ..frames import T_LPS_RAS
from .labels import LabelTable
from .segmentation import Segment, Segmentation, SegmentationError, is_drillable

_PLANE = re.compile(r"^(.*?)(\d+)\.png$", re.IGNORECASE)


def stack_files(folder: Path) -> list[Path]:
    """The slice files of a stack folder in k order (prefix ``plane00`` or any common prefix)."""
    files = [p for p in folder.iterdir() if _PLANE.match(p.name)]
    if not files:
        raise SegmentationError(f"{folder}: no PNG slices (expected planeNNN.png files)")
    prefixes = {_split(p)[0] for p in files}
    if len(prefixes) != 1:
        raise SegmentationError(f"{folder}: mixed slice prefixes {sorted(prefixes)}")
    ks = sorted(_split(p)[1] for p in files)
    if ks != list(range(len(ks))):
        gaps = sorted(set(range(ks[-1] + 1)) - set(ks))[:5]
        raise SegmentationError(f"{folder}: slice numbers are not contiguous from 0 "
                                f"(missing e.g. {gaps})")
    return sorted(files, key=lambda p: _split(p)[1])


def _split(p: Path) -> tuple[str, int]:
    """(prefix, k) of a slice file; ``plane0010.png`` is prefix ``plane00``, k = 10."""
    m = _PLANE.match(p.name)
    assert m
    prefix, digits = m.group(1), m.group(2)
    # The converter wrote "plane00" + str(k): peel the "00" off the number.
    if digits.startswith("00"):
        prefix, digits = prefix + "00", digits[2:] or "0"
    return prefix, int(digits)


def overlap_color(*colors: tuple[float, float, float]) -> np.ndarray:
    """The 8-bit RGB the FIVRS converter wrote for a voxel in all of ``colors`` (0..1 floats)."""
    total = np.sum(np.asarray(colors, dtype=np.float64), axis=0)
    return np.floor(255.0 * total + 1e-6).astype(np.int64) % 256


def read_png_stack(folder: str | Path, labels: LabelTable, spacing_mm=None,
                   header_json: str | Path | None = None) -> Segmentation:
    """Read a PNG stack into a :class:`Segmentation` (layers 1, 2 hold overlapping labels).

    Args:
        folder: the stack folder.
        labels: the table giving each label's ``png_rgb`` (e.g. ``labels.csv``).
        spacing_mm: voxel size, one number or three (i, j, k), mm. Required unless a header
            JSON gives the geometry; if both are given they must agree within 1 %.
        header_json: NRRD header (``space``, ``space directions``, ``space origin``) as JSON;
            defaults to ``<folder>.nrrd_header.json`` when that exists.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SegmentationError(f"{folder}: not a folder of PNG slices")
    colour_of = {e.label: e.png_rgb for e in labels.entries if e.png_rgb is not None}
    if not colour_of:
        raise SegmentationError(f"{labels.source}: no png_r/png_g/png_b colours; a PNG stack "
                                "needs a table that gives them (labels.csv)")
    big = sorted(lab for lab in colour_of if not 1 <= lab <= 255)
    if big:
        raise SegmentationError(f"{labels.source}: label(s) {big} have PNG colours but a PNG "
                                "stack's label layers hold labels 1..255")
    files = stack_files(folder)
    layers = _decode_slices(files, labels, colour_of)
    T_image_ijk, space = _stack_geometry(folder, layers[0].shape, spacing_mm, header_json)
    on = tuple(range(len(layers)))
    segments = [Segment(e.name, e.label, on, e.color, drillable=is_drillable(e.name))
                for e in labels.entries]
    seg = Segmentation(layers=layers, segments=segments, T_image_ijk=T_image_ijk,
                       source=str(folder), source_space=space)
    return seg.drop_empty()


MAX_OVERLAP = 3  # alpha 253: three segments in one voxel (seen in RT147_256)


def _decode_slices(files: list[Path], labels: LabelTable,
                   colour_of: dict[int, tuple[int, int, int]]) -> list[np.ndarray]:
    """Label layers (I, J, K) uint8 from RGBA slices; layer n holds the (n+1)-th label of a voxel.

    A voxel in n segments has alpha ``256 - n`` (255 one label, 254 two, 253 three).
    """
    table = {(255 << 24) | _key(rgb): (lab,) for lab, rgb in colour_of.items()}
    for n in range(2, MAX_OVERLAP + 1):
        table.update({((256 - n) << 24) | k: combo
                      for k, combo in _overlap_lookup(labels, n).items()})
    keys = np.array(sorted(table), dtype=np.int64)
    label_of = np.zeros((MAX_OVERLAP, len(keys)), np.uint8)
    for col, k in enumerate(keys):
        label_of[: len(table[k]), col] = table[k]
    first = _read_rgba(files[0])
    ni, nj = first.shape[:2]
    layers = [np.zeros((ni, nj, len(files)), np.uint8)]
    for k, (path, rgba) in enumerate(_read_ahead(files, first)):
        if rgba.shape[:2] != (ni, nj):
            raise SegmentationError(f"{path}: slice is {rgba.shape[:2]}, the stack is {(ni, nj)}")
        sel = rgba[..., 3] != 0
        key = _key_image(rgba[sel])
        pos = np.minimum(np.searchsorted(keys, key), len(keys) - 1)
        miss = keys[pos] != key
        if miss.any():
            _raise_unmatched(path, key[miss], labels)
        alpha = rgba[..., 3][sel]
        depth = 256 - int(alpha.min()) if alpha.size else 0  # labels per voxel, at most
        while len(layers) < depth:
            layers.append(np.zeros_like(layers[0]))
        for n in range(depth):
            layers[n][..., k][sel] = label_of[n, pos]
    return layers


def _raise_unmatched(path: Path, keys: np.ndarray, labels: LabelTable) -> None:
    values, counts = np.unique(keys, return_counts=True)
    kv = int(values[np.argmax(counts)])
    alpha, rgb = kv >> 24, ((kv >> 16) & 255, (kv >> 8) & 255, kv & 255)
    if not 256 - MAX_OVERLAP <= alpha <= 255:
        raise SegmentationError(f"{path}: {len(keys)} pixels have alpha {alpha}; expected 0 "
                                f"(empty), 255 (one label) or 254..{256 - MAX_OVERLAP} (overlaps)")
    what = "label" if alpha == 255 else f"combination of {256 - alpha} labels"
    raise SegmentationError(
        f"{path}: {len(keys)} pixels ({len(values)} colours, e.g. {rgb} alpha {alpha}) match no "
        f"{what} of {labels.source}: the label table does not match this stack"
    )


def _read_ahead(files: list[Path], first: np.ndarray, window: int = 8):
    """Yield ``(path, rgba)`` in order, decoding up to ``window`` slices ahead on a thread
    pool (PNG decoding releases the GIL): about 2× faster on 2 cores, bounded memory."""
    yield files[0], first
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        pending: deque = deque()
        it = iter(files[1:])
        for path in it:
            pending.append((path, pool.submit(_read_rgba, path)))
            if len(pending) >= window:
                break
        while pending:
            path, fut = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(_read_rgba, nxt)))
            yield path, fut.result()


def _read_rgba(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            if im.mode != "RGBA":
                raise SegmentationError(f"{path}: PNG mode {im.mode}, expected RGBA")
            return np.asarray(im)
    except SegmentationError:
        raise
    except Exception as exc:  # PIL raises several types for truncated/corrupt files
        raise SegmentationError(f"{path}: cannot read PNG ({exc})") from exc


def _key(rgb) -> int:
    r, g, b = (int(c) for c in rgb)
    return (r << 16) | (g << 8) | b


def _key_image(rgba: np.ndarray) -> np.ndarray:
    """(alpha << 24 | r << 16 | g << 8 | b) of each RGBA pixel, int64."""
    c = rgba.astype(np.int64)
    return (c[..., 3] << 24) | (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]


def _overlap_lookup(labels: LabelTable, n: int) -> dict[int, tuple[int, ...]]:
    """Colour key → labels (ascending) for every n-combination, allowing ±1 rounding per channel.

    A colour that two different combinations could have produced is left out (so it fails
    loudly if it occurs) rather than guessed.
    """
    found: dict[int, set[tuple[int, ...]]] = {}
    entries = sorted(labels.entries, key=lambda e: e.label)
    for combo in itertools.combinations(entries, n):
        base = overlap_color(*(e.color for e in combo))
        for d in itertools.product((-1, 0, 1), repeat=3):
            found.setdefault(_key((base + d) % 256), set()).add(tuple(e.label for e in combo))
    return {k: next(iter(v)) for k, v in found.items() if len(v) == 1}


def _stack_geometry(folder: Path, shape, spacing_mm, header_json) -> tuple[np.ndarray, str]:
    """``T_image_ijk`` and the space description for a stack."""
    if header_json is None:
        sibling = folder.with_name(folder.name + ".nrrd_header.json")
        header_json = sibling if sibling.is_file() else None
    spacing = None
    if spacing_mm is not None:
        spacing = np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64).ravel(), (3,)).copy()
        if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise SegmentationError(f"--spacing {spacing_mm}: must be positive finite mm")
    if header_json is None:
        if spacing is None:
            raise SegmentationError(
                f"{folder}: a PNG stack carries no voxel size; give --spacing MM (e.g. from "
                "gui_setup.yaml) or a header JSON"
            )
        return np.diag([*spacing, 1.0]), "unknown (axis-aligned LPS assumed, origin 0)"
    header_json = Path(header_json)
    try:
        hdr = json.loads(header_json.read_text())
        dirs = np.asarray(hdr["space directions"], dtype=np.float64)
        origin = np.asarray(hdr["space origin"], dtype=np.float64)
        space = str(hdr.get("space", "left-posterior-superior")).lower()
        sizes = [int(v) for v in hdr.get("sizes", shape)]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SegmentationError(f"{header_json}: not a readable NRRD header JSON ({exc})") from exc
    if dirs.shape != (3, 3) or origin.shape != (3,):
        raise SegmentationError(f"{header_json}: space directions must be 3x3 and origin 3")
    if space not in ("left-posterior-superior", "lps", "right-anterior-superior", "ras"):
        raise SegmentationError(f"{header_json}: unsupported space {space!r}")
    T = np.eye(4)
    T[:3, :3] = dirs.T  # NRRD lists one direction vector per axis: they are the columns
    T[:3, 3] = origin
    # A stack subsampled from the header's grid (ear3_256 = ear3_512[::2, ::2, ::2]) has
    # voxel axes `step` times longer; the origin (voxel 0) is shared.
    step = np.maximum(np.round(np.asarray(sizes[:3], float) / np.asarray(shape, float)), 1)
    if np.any(np.ceil(np.asarray(sizes[:3]) / step) != np.asarray(shape)):
        raise SegmentationError(f"{header_json}: header sizes {sizes} do not fit the stack "
                                f"shape {list(shape)}")
    T[:3, :3] = T[:3, :3] * step[np.newaxis, :]
    if space.startswith("r"):
        T = T_LPS_RAS @ T
    described = (f"RAS (from {header_json.name}; converted to LPS)" if space.startswith("r")
                 else f"LPS (from {header_json.name})")
    if spacing is not None:
        have = np.linalg.norm(T[:3, :3], axis=0)
        if np.any(np.abs(have - spacing) > 0.01 * have):
            raise SegmentationError(f"--spacing {spacing.tolist()} disagrees with {header_json} "
                                    f"({have.round(6).tolist()} mm)")
    return T, described
