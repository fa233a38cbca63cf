"""The one reader of recorded pose and point files, shared by every ``vfconsole calibrate``
action (``pivot`` in :mod:`.commands`, ``hand-eye`` in :mod:`.handeye_cli`).

Pose formats (mm; each pose a rigid 4×4 ``T_<to>_<from>``):

* a folder: every ``*.txt`` file (suffix in any case, hidden files skipped) holds one 4×4
  matrix; files are taken in natural name order (``pose2.txt`` before ``pose10.txt``), so pose
  ``i`` of one folder pairs with pose ``i`` of another;
* a file with commas: CSV rows ``x,y,z,qw,qx,qy,qz`` (quaternion w-first, unit within 1e-3);
  an optional header row names the columns, which are then taken by name in any order (a
  unit suffix ``_mm``/``_deg``/``_rad`` is ignored; each name exactly once);
* any other file: whitespace-separated stacked 4×4 matrices (4N rows of 4 numbers).

``#`` starts a comment line (and, in matrix text, a trailing comment). Every pose is checked
to be finite with last row ``0 0 0 1`` and a proper rotation (:func:`.pivot.validate_poses`).
Anything refused raises :class:`PoseFileError` (a :class:`.errors.CalibrationError`, hence a
``ValueError``) whose message names the file and, where there is one, the line.
:func:`units_warnings` flags poses that look like metres.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from ..frames import make_transform, quat_to_matrix
from .errors import CalibrationError
from .pivot import validate_poses

__all__ = [
    "POSE_COLUMNS",
    "PoseFileError",
    "natural_key",
    "read_numeric_csv",
    "read_poses",
    "read_text",
    "units_warnings",
]

POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
#: A CSV quaternion whose norm is further than this from 1 is refused (wrong column order or
#: not a quaternion), rather than silently normalised.
_QUAT_NORM_TOL = 1e-3
#: Every translation below this (mm) suggests a file in metres.
_METRES_HINT_MM = 5.0
_UNIT_SUFFIX = re.compile(r"_(mm|deg|rad)$")


class PoseFileError(CalibrationError):
    """A pose or point file was refused; the message names the file and what is wrong."""


def read_poses(path) -> np.ndarray:
    """Poses (N, 4, 4), mm, from a folder of 4×4 files, a matrix file or a CSV (see the module
    docstring). Raises :class:`PoseFileError` naming the file (and line) for unreadable,
    malformed or non-rigid poses."""
    path = Path(path)
    if path.is_dir():
        return _read_matrix_folder(path)
    text = read_text(path)
    T = _read_pose_csv(path, text) if _is_csv(text) else _read_matrix_text(path, text)
    try:
        return validate_poses(T, name=str(path))
    except CalibrationError as exc:
        raise PoseFileError(str(exc)) from None


def _is_csv(text: str) -> bool:
    """A CSV has commas outside its comments (a matrix file's ``# T_tracker_marker, mm``
    comment line does not make it one)."""
    return any("," in line.split("#", 1)[0] for line in text.splitlines())


def natural_key(path: Path) -> tuple:
    """Sort key of a file name with its digit runs compared as numbers (``pose2`` <
    ``pose10``); ties (``pose01``/``pose1``) fall back to the plain name."""
    parts = [(0, int(t), "") if t.isdigit() else (1, 0, t.lower())
             for t in re.split(r"(\d+)", path.name) if t]
    return (parts, path.name)


def units_warnings(poses: np.ndarray, name: str) -> list[str]:
    """A warning when every translation is under 5 mm: the file is probably in metres."""
    if float(np.max(np.abs(poses[:, :3, 3]))) < _METRES_HINT_MM:
        return [f"{name}: every translation is below {_METRES_HINT_MM:g} mm: are these poses "
                "in metres? (the console expects mm)"]
    return []


def read_text(path: Path) -> str:
    """The file's text (UTF-8, BOM tolerated), else :class:`PoseFileError` naming it."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise PoseFileError(f"{path}: no such file or folder") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseFileError(f"{path}: cannot read: {exc}") from None


def read_numeric_csv(path: Path, text: str, wanted: tuple[str, ...]) -> tuple[np.ndarray, list]:
    """Rows of the ``wanted`` columns as finite floats (M, len(wanted)) and their line numbers.

    Without a header (a first row with no number in it) each row has exactly the ``wanted``
    columns in that order; with one, columns are taken by name.
    """
    rows = _csv_rows(path, text)
    idx = list(range(len(wanted)))
    header = not any(_is_number(f) for f in rows[0][1])
    if header:
        idx = _header_map(path, rows[0][1], wanted)
        rows = rows[1:]
        if not rows:
            raise PoseFileError(f"{path}: a header but no data rows")
    out = np.empty((len(rows), len(wanted)))
    for k, (lineno, fields) in enumerate(rows):
        if len(fields) < max(idx) + 1 or (not header and len(fields) != len(wanted)):
            need = max(idx) + 1 if header else len(wanted)
            raise PoseFileError(f"{path}: line {lineno}: {len(fields)} fields, expected "
                                f"{need} ({','.join(wanted)})")
        for j, i in enumerate(idx):
            try:
                v = float(fields[i])
            except ValueError:
                raise PoseFileError(f"{path}: line {lineno}: {wanted[j]} is not a number: "
                                    f"{fields[i]!r}") from None
            if not np.isfinite(v):
                raise PoseFileError(f"{path}: line {lineno}: {wanted[j]} is not finite")
            out[k, j] = v
    return out, [r[0] for r in rows]


# --------------------------------------------------------------------------- internals


def _read_matrix_folder(folder: Path) -> np.ndarray:
    files = sorted((f for f in folder.iterdir() if f.is_file() and f.suffix.lower() == ".txt"
                    and not f.name.startswith(".")), key=natural_key)
    if not files:
        raise PoseFileError(f"{folder}: no *.txt pose files (4×4 matrices) in the folder")
    mats = []
    for f in files:
        m = _read_matrix_text(f, read_text(f))
        if len(m) != 1:
            raise PoseFileError(f"{f}: holds {len(m)} matrices; a pose file in a folder "
                                "holds one 4×4")
        try:
            mats.append(validate_poses(m, name=str(f))[0])
        except CalibrationError as exc:
            raise PoseFileError(str(exc).replace(f"{f}[0]", str(f))) from None
    return np.stack(mats)


def _read_matrix_text(path: Path, text: str) -> np.ndarray:
    """Stacked 4×4 matrices (N, 4, 4) from whitespace-separated text; '#' starts a comment."""
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise PoseFileError(f"{path}: line {lineno}: not numbers: {line!r}") from None
        if len(vals) != 4:
            raise PoseFileError(f"{path}: line {lineno}: {len(vals)} values, a 4×4 matrix row "
                                "has 4")
        rows.append(vals)
    if not rows or len(rows) % 4:
        raise PoseFileError(f"{path}: {len(rows)} matrix rows; expected a multiple of 4 "
                            "(stacked 4×4 matrices)")
    return np.array(rows).reshape(-1, 4, 4)


def _read_pose_csv(path: Path, text: str) -> np.ndarray:
    """CSV ``x,y,z,qw,qx,qy,qz`` rows (mm, w-first) → (N, 4, 4); quaternions must be unit."""
    table, lines = read_numeric_csv(path, text, POSE_COLUMNS)
    T = np.empty((len(table), 4, 4))
    for k, row in enumerate(table):
        q = row[3:]
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise PoseFileError(f"{path}: line {lines[k]}: quaternion (qw,qx,qy,qz) has norm "
                                f"{norm:.6g}, not 1 (columns must be x,y,z,qw,qx,qy,qz)")
        T[k] = make_transform(quat_to_matrix(q), row[:3])
    return T


def _csv_rows(path: Path, text: str) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment CSV rows with their line numbers."""
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        out.append((lineno, [f.strip() for f in next(csv.reader([line]))]))
    if not out:
        raise PoseFileError(f"{path}: no rows")
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _header_map(path: Path, header: list[str], wanted: tuple[str, ...]) -> list[int]:
    """Column index of each ``wanted`` name in a header row (a unit suffix such as ``x_mm`` is
    ignored); each must be named exactly once."""
    names = [_UNIT_SUFFIX.sub("", h.lower()) for h in header]
    missing = [w for w in wanted if w not in names]
    if missing:
        raise PoseFileError(f"{path}: header {','.join(header)!r} lacks column(s) "
                            f"{', '.join(missing)} (expected {','.join(wanted)})")
    repeated = [w for w in wanted if names.count(w) > 1]
    if repeated:
        raise PoseFileError(f"{path}: header {','.join(header)!r} names column(s) "
                            f"{', '.join(repeated)} more than once")
    return [names.index(w) for w in wanted]
