"""Label tables: which integer label (or PNG colour) is which anatomy, and its display colour.

Three table formats are read, detected from their content:

* the project's ``labels.csv`` (columns ``label,name,...,png_r,png_g,png_b,slicer_color_float``),
* a 3D Slicer colour table (``.ctbl``/``.txt``: lines ``index name R G B A`` with 0–255 ints,
  ``#`` comments),
* the nnU-Net temporal-bone ``Segment,Color`` CSV, whose row order is label 1, 2, 3 …
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from .segmentation import SegmentationError


@dataclass(frozen=True)
class LabelEntry:
    """One row of a label table.

    ``color`` is RGB in 0..1 (the Slicer colour); ``png_rgb`` the 8-bit colour a FIVRS PNG
    stack uses for this label, when the table gives it.
    """

    label: int
    name: str
    color: tuple[float, float, float]
    png_rgb: tuple[int, int, int] | None = None


@dataclass(frozen=True)
class LabelTable:
    """Label entries keyed by label value, with the file they came from (for messages)."""

    entries: tuple[LabelEntry, ...]
    source: str

    def __post_init__(self) -> None:
        labels = [e.label for e in self.entries]
        names = [e.name for e in self.entries]
        for what, values in (("label value", labels), ("name", names)):
            dup = sorted({v for v in values if values.count(v) > 1}, key=str)
            if dup:
                raise SegmentationError(f"{self.source}: duplicate {what}(s) {dup}")
        if any(v <= 0 for v in labels):
            raise SegmentationError(f"{self.source}: label values must be positive integers")

    def by_label(self) -> dict[int, LabelEntry]:
        return {e.label: e for e in self.entries}


def read_label_table(path: str | Path) -> LabelTable:
    """Read a label table in any of the supported formats (see module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise SegmentationError(f"{path}: cannot read label table ({exc.strerror})") from exc
    first = next((ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")), "")
    header = [h.strip().lower() for h in first.split(",")]
    if "label" in header and "name" in header:
        entries = _read_project_csv(text, path)
    elif header[:2] == ["segment", "color"]:
        entries = _read_segment_color_csv(text, path)
    else:
        entries = _read_slicer_ctbl(text, path)
    if not entries:
        raise SegmentationError(f"{path}: label table has no entries")
    return LabelTable(tuple(entries), str(path))


def _float_color(text: str, path: Path, row: int) -> tuple[float, float, float]:
    try:
        rgb = tuple(float(v) for v in text.replace("[", " ").replace("]", " ")
                    .replace(",", " ").split())
    except ValueError as exc:
        raise SegmentationError(f"{path}: row {row}: bad colour {text!r}") from exc
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise SegmentationError(f"{path}: row {row}: colour {text!r} is not 3 values in 0..1")
    return rgb  # type: ignore[return-value]


def _int(value: str, path: Path, row: int, field: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError) as exc:
        raise SegmentationError(f"{path}: row {row}: {field} {value!r} is not an integer") from exc


def _read_project_csv(text: str, path: Path) -> list[LabelEntry]:
    out = []
    for n, row in enumerate(csv.DictReader(io.StringIO(text)), start=2):
        label = _int(row.get("label"), path, n, "label")
        name = (row.get("name") or "").strip()
        if not name:
            raise SegmentationError(f"{path}: row {n}: empty name")
        png = None
        if row.get("png_r") not in (None, ""):
            png = tuple(_int(row[k], path, n, k) for k in ("png_r", "png_g", "png_b"))
        if row.get("slicer_color_float"):
            color = _float_color(row["slicer_color_float"], path, n)
        elif png is not None:
            color = tuple(c / 255.0 for c in png)
        else:  # only label,name: a colour from the default palette, by label
            color = default_color(label)
        out.append(LabelEntry(label, name, color, png))  # type: ignore[arg-type]
    return out


#: Colours (RGB 0..1) for labels a table gives no colour: distinct hues, light enough to see
#: the meshes' shading (label k gets entry (k − 1) mod len).
DEFAULT_PALETTE = (
    (0.90, 0.80, 0.55), (0.85, 0.30, 0.30), (0.95, 0.85, 0.20), (0.30, 0.45, 0.85),
    (0.35, 0.75, 0.45), (0.75, 0.45, 0.80), (0.95, 0.55, 0.20), (0.30, 0.75, 0.80),
    (0.80, 0.60, 0.45), (0.60, 0.80, 0.30), (0.85, 0.45, 0.60), (0.50, 0.55, 0.95),
)


def default_color(label: int) -> tuple[float, float, float]:
    """The default palette's colour for ``label``."""
    return DEFAULT_PALETTE[(int(label) - 1) % len(DEFAULT_PALETTE)]


def _read_segment_color_csv(text: str, path: Path) -> list[LabelEntry]:
    rows = list(csv.reader(io.StringIO(text)))[1:]
    return [LabelEntry(i, r[0].strip(), _float_color(r[1], path, i + 1))
            for i, r in enumerate((r for r in rows if r), start=1)]


def _read_slicer_ctbl(text: str, path: Path) -> list[LabelEntry]:
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 5:
            raise SegmentationError(
                f"{path}: line {n}: not a label table row (expected 'index name R G B A' for a "
                "Slicer colour table, or a CSV with label,name columns)"
            )
        label = _int(parts[0], path, n, "index")
        rgb = tuple(_int(v, path, n, "colour") for v in parts[2:5])
        if label == 0:
            continue  # Slicer tables list "0 Background"; label 0 is never a segment.
        out.append(LabelEntry(label, parts[1], tuple(c / 255.0 for c in rgb), None))
    return out
