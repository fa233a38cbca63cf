"""Fiducials from 3D Slicer markups files (``.mrk.json``, ``.fcsv``), in LPS mm.

Positions are returned in the image frame's space, **LPS** (mm); a file in RAS is converted
with :func:`console.frames.ras_to_lps_points` and :attr:`Markups.source_space` records what
the file said (and whether it was said or assumed).

``.mrk.json`` (Slicer ≥ 4.11, schemas ``markups-schema-v1.0.0`` … ``v1.0.4``)
    ``{"@schema", "markups": [{"type", "coordinateSystem", "coordinateUnits",
    "controlPoints": [{"id", "label", "description", "position", "selected", "locked",
    "visibility", "positionStatus"}, …]}, …]}``. ``coordinateSystem`` ``LPS`` or ``RAS``
    (absent: ``LPS``, the schema's default); ``coordinateUnits`` ``mm`` or ``um`` (or the
    ``[code, scheme, meaning]`` form; absent: ``mm``), ``um`` converted to mm. Every markup
    ``type`` is read (Fiducial/point list, Line, Angle, Curve, ClosedCurve, Plane, ROI: their
    control points). Control points with ``positionStatus`` ``undefined``/``missing`` (no
    placed position) or ``preview`` (being placed) are skipped and listed in
    :attr:`Markups.skipped`. A file with several markups needs ``markup_index``.
``.fcsv``
    * Slicer 4.4 … 5.x: ``# Markups fiducial file version = V``, ``# CoordinateSystem = C``
      and ``# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID``.
      ``C`` is ``0``/``RAS`` or ``1``/``LPS`` (anything else is refused). Columns are taken
      by the names on the ``# columns`` line (the fixed Slicer 4 layout when it is absent);
      Slicer 5's two extra unnamed trailing fields are ignored. Fields may be quoted
      (Slicer quotes labels that contain commas).
    * Slicer 4.0–4.3 files (a version line but no ``CoordinateSystem``): RAS, the only
      space those versions wrote — assumed, with a warning and ``source_space`` saying so.
    * Slicer 3 "Fiducial List file" (no version; ``# columns = label,x,y,z,sel,vis``):
      RAS, assumed as Slicer reads it; list-level ``# locked`` applies to every point.

Refused with :class:`MarkupsError` (a ``ValueError``) naming the file and, where it applies,
the line/point and field: unreadable or non-UTF-8 files, truncated or invalid JSON, a
missing ``markups`` list, an unknown coordinate system or unit, missing x/y/z columns,
non-numeric or non-finite coordinates, rows with too few fields, and a file with no
(defined) points.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..frames import ras_to_lps_points
from .errors import CalibrationError

__all__ = ["ControlPoint", "Markups", "MarkupsError", "read_markups"]

# Slicer 4's fixed column layout (vtkMRMLMarkupsFiducialStorageNode).
_SLICER4_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label",
                    "desc", "associatedNodeID")
_SLICER3_COLUMNS = ("label", "x", "y", "z", "sel", "vis")
_FCSV_SPACES = {"0": "RAS", "RAS": "RAS", "1": "LPS", "LPS": "LPS"}
_JSON_UNITS_TO_MM = {"mm": 1.0, "um": 1e-3}
_SKIPPED_STATUS = ("undefined", "missing", "preview")


class MarkupsError(CalibrationError):
    """A markups file was refused; the message names the file and what is wrong."""


@dataclass(frozen=True)
class ControlPoint:
    """One fiducial: ``position_lps`` (3,) in LPS mm; flags are ``None`` where the file has none."""

    label: str
    position_lps: tuple[float, float, float]
    id: str = ""
    description: str = ""
    selected: bool | None = None
    visible: bool | None = None
    locked: bool | None = None

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        return {"label": self.label, "position_lps_mm": list(self.position_lps), "id": self.id,
                "description": self.description, "selected": self.selected,
                "visible": self.visible, "locked": self.locked}


@dataclass(frozen=True)
class Markups:
    """Fiducials read from one file.

    ``format``: ``"mrk.json"`` or ``"fcsv"``; ``format_version``: the schema URL's version or
    the fcsv version line (``"slicer3"`` for the legacy list); ``source_space``: ``"LPS"``,
    ``"RAS"`` or ``"RAS (assumed: …)"``; ``points``: the defined control points in file
    order; ``skipped``: labels of control points without a placed position.
    """

    path: str
    format: str
    format_version: str
    source_space: str
    markup_type: str
    name: str
    points: tuple[ControlPoint, ...]
    skipped: tuple[str, ...] = ()
    locked: bool | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def labels(self) -> list[str]:
        """Point labels in file order."""
        return [p.label for p in self.points]

    @property
    def positions_lps(self) -> np.ndarray:
        """Positions (N, 3), LPS mm, in file order."""
        return np.array([p.position_lps for p in self.points], dtype=np.float64).reshape(-1, 3)

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        return {"path": self.path, "format": self.format, "format_version": self.format_version,
                "source_space": self.source_space, "markup_type": self.markup_type,
                "name": self.name, "points": [p.as_dict() for p in self.points],
                "skipped": list(self.skipped), "locked": self.locked,
                "warnings": list(self.warnings)}


# --------------------------------------------------------------------------- entry point


def read_markups(path, *, markup_index: int | None = None, allow_empty: bool = False) -> Markups:
    """Read the fiducials of a Slicer ``.mrk.json`` or ``.fcsv`` file (module docstring).

    ``markup_index`` picks one markup of a JSON file holding several; ``allow_empty`` returns
    a file without defined points instead of refusing it. Raises :class:`MarkupsError`.
    """
    path = Path(path)
    text = _read_text(path)
    name = path.name.lower()
    if name.endswith(".json"):
        result = _read_json(path, text, markup_index)
    elif name.endswith(".fcsv"):
        result = _read_fcsv(path, text)
    elif text.lstrip().startswith("{"):
        result = _read_json(path, text, markup_index)
    else:
        raise MarkupsError(f"{path}: not a Slicer markups file (expected .mrk.json or .fcsv)")
    if not result.points and not allow_empty:
        extra = f" ({len(result.skipped)} without a placed position)" if result.skipped else ""
        raise MarkupsError(f"{path}: no control points{extra}")
    return result


def _read_text(path: Path) -> str:
    """The file's text (UTF-8, BOM tolerated), or MarkupsError naming it."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MarkupsError(f"{path}: cannot read markups file: {exc.strerror or exc}") from exc
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MarkupsError(f"{path}: not UTF-8 text (byte {exc.start})") from exc


# --------------------------------------------------------------------------- JSON


def _json_error(path: Path, where: str, what: str) -> MarkupsError:
    return MarkupsError(f"{path}: {where}: {what}")


def _read_json(path: Path, text: str, markup_index: int | None) -> Markups:
    """Parse a ``.mrk.json`` document (module docstring)."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MarkupsError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno} column "
                           f"{exc.colno}; truncated or corrupt file?)") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise MarkupsError(f"{path}: not a Slicer markups JSON document (no 'markups' list)")
    schema = doc.get("@schema", "")
    m = re.search(r"markups-schema-v([0-9.]+[0-9])", str(schema))
    version = m.group(1) if m else (str(schema) or "unknown")
    markups = doc["markups"]
    if not markups:
        raise MarkupsError(f"{path}: the 'markups' list is empty")
    if markup_index is None:
        if len(markups) > 1:
            kinds = ", ".join(f"[{i}] {mk.get('type', '?')} {mk.get('name', '')!r}"
                              for i, mk in enumerate(markups) if isinstance(mk, dict))
            raise MarkupsError(f"{path}: holds {len(markups)} markups ({kinds}); choose one "
                               "with markup_index")
        markup_index = 0
    if not 0 <= markup_index < len(markups):
        raise MarkupsError(f"{path}: markup_index {markup_index} out of range "
                           f"(0..{len(markups) - 1})")
    mk = markups[markup_index]
    where = f"markups[{markup_index}]"
    if not isinstance(mk, dict):
        raise _json_error(path, where, "is not an object")
    space = mk.get("coordinateSystem", "LPS")
    if space not in ("LPS", "RAS"):
        raise _json_error(path, f"{where}.coordinateSystem",
                          f"unknown coordinate system {space!r} (expected 'LPS' or 'RAS')")
    scale = _json_units(path, where, mk.get("coordinateUnits", "mm"))
    cps = mk.get("controlPoints", [])
    if not isinstance(cps, list):
        raise _json_error(path, f"{where}.controlPoints", "is not a list")
    points, skipped = [], []
    for i, cp in enumerate(cps):
        pw = f"{where}.controlPoints[{i}]"
        if not isinstance(cp, dict):
            raise _json_error(path, pw, "is not an object")
        label = str(cp.get("label", "") or cp.get("id", "") or f"P{i + 1}")
        status = cp.get("positionStatus", "defined")
        if status in _SKIPPED_STATUS:
            skipped.append(label)
            continue
        if status != "defined":
            raise _json_error(path, f"{pw}.positionStatus", f"unknown status {status!r}")
        pos = _json_position(path, pw, cp.get("position"))
        points.append((label, pos * scale, cp, pw))
    xyz = np.array([p[1] for p in points]).reshape(-1, 3)
    if space == "RAS" and len(xyz):
        xyz = ras_to_lps_points(xyz)
    out = tuple(
        ControlPoint(label=label, position_lps=tuple(float(v) for v in xyz[k]),
                     id=str(cp.get("id", "")), description=str(cp.get("description", "")),
                     selected=_json_flag(path, pw, cp, "selected"),
                     visible=_json_flag(path, pw, cp, "visibility"),
                     locked=_json_flag(path, pw, cp, "locked"))
        for k, (label, _, cp, pw) in enumerate(points))
    locked = mk.get("locked")
    return Markups(path=str(path), format="mrk.json", format_version=version,
                   source_space=space if "coordinateSystem" in mk else
                   "LPS (schema default: no coordinateSystem field)",
                   markup_type=str(mk.get("type", "")), name=str(mk.get("name", "")),
                   points=out, skipped=tuple(skipped),
                   locked=bool(locked) if isinstance(locked, bool) else None)


def _json_units(path: Path, where: str, units) -> float:
    """mm per file unit for ``coordinateUnits`` (``"mm"``, ``"um"`` or ``[code, scheme, …]``)."""
    code = units[0] if isinstance(units, list) and units else units
    if code not in _JSON_UNITS_TO_MM:
        raise _json_error(path, f"{where}.coordinateUnits",
                          f"unsupported unit {units!r} (expected 'mm' or 'um')")
    return _JSON_UNITS_TO_MM[code]


def _json_position(path: Path, where: str, pos) -> np.ndarray:
    """A control point's ``position`` as a finite (3,) array, else MarkupsError."""
    if pos is None:
        raise _json_error(path, f"{where}.position", "missing (positionStatus is 'defined')")
    if (not isinstance(pos, list) or len(pos) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos)):
        raise _json_error(path, f"{where}.position", f"must be 3 numbers, got {pos!r}")
    a = np.array(pos, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise _json_error(path, f"{where}.position", f"not finite: {pos!r}")
    return a


def _json_flag(path: Path, where: str, cp: dict, key: str) -> bool | None:
    """A boolean control-point flag, ``None`` when absent, MarkupsError when not a boolean."""
    if key not in cp:
        return None
    v = cp[key]
    if not isinstance(v, bool):
        raise _json_error(path, f"{where}.{key}", f"must be true/false, got {v!r}")
    return v


# --------------------------------------------------------------------------- FCSV


def _read_fcsv(path: Path, text: str) -> Markups:
    """Parse a ``.fcsv`` (Slicer 3 list, Slicer 4.0–5.x markups; module docstring)."""
    header: dict[str, str] = {}
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        if line.startswith("#"):
            key, sep, value = line[1:].partition("=")
            if sep:
                header.setdefault(key.strip(), value.strip())
            continue
        rows.append((lineno, next(csv.reader([line]))))
    warnings: list[str] = []
    version = header.get("Markups fiducial file version")
    if version is None:
        version_name = "slicer3"
        default_columns = _SLICER3_COLUMNS
    else:
        version_name = version
        default_columns = _SLICER4_COLUMNS
    cs = header.get("CoordinateSystem")
    if cs is None:
        space = "RAS"
        reason = ("Slicer 3 fiducial list" if version is None
                  else f"version {version} without a CoordinateSystem line")
        source_space = f"RAS (assumed: {reason}, as Slicer reads it)"
        warnings.append(f"{path}: no CoordinateSystem line; taken as RAS ({reason})")
    else:
        if cs not in _FCSV_SPACES:
            raise MarkupsError(f"{path}: unknown coordinate system '# CoordinateSystem = {cs}' "
                               "(expected 0/RAS or 1/LPS)")
        space = _FCSV_SPACES[cs]
        source_space = space
    columns = default_columns
    if "columns" in header:
        columns = tuple(c.strip() for c in header["columns"].split(","))
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise MarkupsError(f"{path}: the '# columns' line lacks {', '.join(missing)} "
                           f"(got {', '.join(columns)})")
    col = {c: i for i, c in enumerate(columns)}
    list_locked = _fcsv_int_flag(path, "header", "locked", header.get("locked"))
    points = []
    xyz = np.empty((len(rows), 3))
    for k, (lineno, fields) in enumerate(rows):
        need = max(col["x"], col["y"], col["z"]) + 1
        if len(fields) < need:
            raise MarkupsError(f"{path}: line {lineno}: {len(fields)} fields, x/y/z need "
                               f"{need} ({', '.join(columns)})")
        for j, c in enumerate("xyz"):
            raw = fields[col[c]].strip()
            try:
                v = float(raw)
            except ValueError:
                raise MarkupsError(f"{path}: line {lineno}: column {c} is not a number: "
                                   f"{raw!r}") from None
            if not np.isfinite(v):
                raise MarkupsError(f"{path}: line {lineno}: column {c} is not finite: {raw!r}")
            xyz[k, j] = v

        def get(name, fields=fields):
            i = col.get(name)
            return fields[i] if i is not None and i < len(fields) else None

        where = f"line {lineno}"
        locked = _fcsv_int_flag(path, where, "lock", get("lock"))
        points.append(dict(label=get("label") or get("id") or f"P{k + 1}", id=get("id") or "",
                           description=get("desc") or "",
                           selected=_fcsv_int_flag(path, where, "sel", get("sel")),
                           visible=_fcsv_int_flag(path, where, "vis", get("vis")),
                           locked=list_locked if locked is None else locked))
    if space == "RAS" and len(rows):
        xyz = ras_to_lps_points(xyz)
    out = tuple(ControlPoint(position_lps=tuple(float(v) for v in xyz[k]), **p)
                for k, p in enumerate(points))
    return Markups(path=str(path), format="fcsv", format_version=version_name,
                   source_space=source_space, markup_type="Fiducial",
                   name=header.get("name", ""), points=out, locked=list_locked,
                   warnings=tuple(warnings))


def _fcsv_int_flag(path: Path, where: str, name: str, raw: str | None) -> bool | None:
    """A 0/1 flag field: ``None`` when absent or empty, MarkupsError when not an integer."""
    if raw is None or not raw.strip():
        return None
    try:
        return int(raw.strip()) != 0
    except ValueError:
        raise MarkupsError(f"{path}: {where}: flag {name} is not 0/1: {raw!r}") from None
