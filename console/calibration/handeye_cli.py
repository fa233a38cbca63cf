"""``vfconsole calibrate hand-eye``: hand-eye calibration of recorded paired poses (issue 5 §5).

::

    vfconsole calibrate hand-eye --robot POSES --tracker POSES [--json]
                                 [--min-poses N] [--min-rotation-deg DEG]
                                 [--rotation-scale-mm MM]

``POSES`` is a CSV with one pose per row ``x,y,z,qw,qx,qy,qz`` (mm, quaternion w-first; a
header row naming those columns is optional and, when present, columns are taken by name) or
a folder of 4×4 text files (one pose per ``*.txt`` file, taken in natural name order:
``pose2.txt`` before ``pose10.txt``). Pose ``i`` of ``--robot`` (forward kinematics
``T_robot_ee``) pairs with pose ``i`` of ``--tracker`` (the drill marker ``T_tracker_marker``).
Output: the result and its metrics (:meth:`HandEyeResult.as_dict`; ``--json`` one document
``{"T_ee_marker", "T_robot_tracker", "rms_mm", "rms_deg", ...}``), readable text otherwise.
Bad files raise :class:`PoseFileError` (a ``ValueError``) naming the file, row and problem;
refusals (too few poses, too little rotation) raise ``CalibrationError``.

:func:`add_handeye_action` adds the action to the ``calibrate`` subparsers; the ``vfconsole``
command wires it (``console/cli.py``).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

import numpy as np

from ..frames import make_transform, quat_to_matrix
from .errors import CalibrationError
from .handeye import HandEyeResult, HandEyeThresholds, calibrate_hand_eye

__all__ = ["PoseFileError", "add_handeye_action", "cmd_hand_eye", "format_result", "load_poses",
           "units_warnings"]

CSV_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
_QUAT_NORM_TOL = 1e-3  # a stored unit quaternion off by more than this is not a rounding
_RIGID_TOL = 1e-4
_METRES_HINT_MM = 5.0


class PoseFileError(CalibrationError):
    """A pose file or folder could not be read as poses; the message names it."""


# --------------------------------------------------------------------------- loading


def _natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _load_matrix_folder(folder: Path) -> np.ndarray:
    files = sorted((f for f in folder.iterdir() if f.is_file() and f.suffix.lower() == ".txt"
                    and not f.name.startswith(".")), key=_natural_key)
    if not files:
        raise PoseFileError(f"{folder}: no *.txt pose files (expected one 4x4 matrix per file)")
    out = np.empty((len(files), 4, 4))
    for i, f in enumerate(files):
        try:
            M = np.loadtxt(f, ndmin=2)
        except ValueError as exc:
            raise PoseFileError(f"{f}: not a 4x4 matrix of numbers ({exc})") from exc
        if M.shape != (4, 4):
            raise PoseFileError(f"{f}: expected a 4x4 matrix, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise PoseFileError(f"{f}: contains non-finite values")
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
            raise PoseFileError(f"{f}: last row must be 0 0 0 1, got {M[3].tolist()}")
        R = M[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > _RIGID_TOL or np.linalg.det(R) <= 0:
            raise PoseFileError(f"{f}: the 3x3 part is not a rotation (max |RᵀR − I| = "
                                f"{err:.2g}, det {np.linalg.det(R):.4g})")
        out[i] = M
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _header_columns(path: Path, header: list[str]) -> list[int]:
    """Indices of x, y, z, qw, qx, qy, qz in a header row (names may carry a unit suffix,
    ``x_mm``); PoseFileError when one is missing or repeated."""
    names = [re.sub(r"_(mm|deg|rad)$", "", h.strip().lower()) for h in header]
    idx = []
    for c in CSV_COLUMNS:
        hits = [i for i, n in enumerate(names) if n == c]
        if len(hits) != 1:
            raise PoseFileError(f"{path}: header {header} must name each of "
                                f"{','.join(CSV_COLUMNS)} exactly once ({c!r} found "
                                f"{len(hits)} times)")
        idx.append(hits[0])
    return idx


def _load_csv(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseFileError(f"{path}: cannot read ({exc})") from exc
    rows = [(n, r) for n, r in enumerate(csv.reader(text.splitlines()), start=1)
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise PoseFileError(f"{path}: no poses (expected rows of {','.join(CSV_COLUMNS)})")
    cols = list(range(7))
    if not all(_is_number(c) for c in rows[0][1]):
        cols = _header_columns(path, rows[0][1])
        rows = rows[1:]
    poses = []
    for line, r in rows:
        if len(r) <= max(cols):
            raise PoseFileError(f"{path}: line {line} has {len(r)} values, expected "
                                f"{max(cols) + 1} ({','.join(CSV_COLUMNS)})")
        try:
            v = np.array([float(r[c]) for c in cols])
        except ValueError as exc:
            raise PoseFileError(f"{path}: line {line}: not a number ({exc})") from exc
        if not np.all(np.isfinite(v)):
            raise PoseFileError(f"{path}: line {line}: non-finite value")
        norm = float(np.linalg.norm(v[3:]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise PoseFileError(f"{path}: line {line}: quaternion (qw,qx,qy,qz) has norm "
                                f"{norm:.6g}, not 1: wrong columns or not a unit quaternion")
        poses.append(make_transform(quat_to_matrix(v[3:]), v[:3]))
    if not poses:
        raise PoseFileError(f"{path}: only a header, no poses")
    return np.stack(poses)


def load_poses(path) -> np.ndarray:
    """Poses (N, 4, 4) in mm from a CSV of ``x,y,z,qw,qx,qy,qz`` or a folder of 4×4 files.

    Raises :class:`PoseFileError` naming the file (and line) for anything it cannot read as
    rigid poses.
    """
    p = Path(path)
    if p.is_dir():
        return _load_matrix_folder(p)
    if p.is_file():
        return _load_csv(p)
    raise PoseFileError(f"{p}: no such file or folder")


def units_warnings(poses: np.ndarray, name: str) -> list[str]:
    """A warning when every translation is under 5 mm: the file is probably in metres."""
    if float(np.max(np.abs(poses[:, :3, 3]))) < _METRES_HINT_MM:
        return [f"{name}: every translation is below {_METRES_HINT_MM:g} mm: are these poses "
                "in metres? (the console expects mm)"]
    return []


# --------------------------------------------------------------------------- the action


def add_handeye_action(actions) -> argparse.ArgumentParser:
    """Add ``hand-eye`` to the ``calibrate`` subparsers ``actions`` (from
    ``add_subparsers``); the parser's ``func`` is :func:`cmd_hand_eye`. Returns the parser."""
    p = actions.add_parser(
        "hand-eye", help="hand-eye (ee <- drill marker) and robot <- tracker from paired poses",
        description="Solves A_i X = Y B_i for X = T_ee_marker and Y = T_robot_tracker (Shah's "
                    "closed form, cross-checked with Park/Martin and Horaud/Dornaika AX = XB, "
                    "then refined jointly). POSES: a CSV of x,y,z,qw,qx,qy,qz per row (mm) or "
                    "a folder of 4x4 text files; pose i of --robot pairs with pose i of "
                    "--tracker.")
    p.add_argument("--robot", required=True, metavar="POSES",
                   help="robot forward kinematics T_robot_ee, one pose per row/file (mm)")
    p.add_argument("--tracker", required=True, metavar="POSES",
                   help="tracked drill marker T_tracker_marker, same order (mm)")
    d = HandEyeThresholds()
    p.add_argument("--min-poses", type=int, default=d.min_poses, metavar="N",
                   help=f"fewest pose pairs accepted (default {d.min_poses})")
    p.add_argument("--min-rotation-deg", type=float, default=d.min_rotation_spread_deg,
                   metavar="DEG", help="required rotation spread, ± degrees about two axes "
                                       f"(default {d.min_rotation_spread_deg:g})")
    p.add_argument("--rotation-scale-mm", type=float, default=d.rotation_scale_mm,
                   metavar="MM", help="length weighting rotation residuals in the refinement "
                                      f"(default {d.rotation_scale_mm:g})")
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.set_defaults(func=cmd_hand_eye)
    return p


def _fmt_matrix(T: np.ndarray) -> str:
    return "\n".join("  " + " ".join(f"{v:12.6f}" for v in row) for row in T)


def format_result(r: HandEyeResult) -> str:
    """The result as readable text (every number under its metric name)."""
    s = r.diversity.rotation_spread_deg
    lines = [
        f"hand-eye: {r.diversity.n_poses} pose pairs, Shah AX = YB refined jointly "
        f"(rotation_scale_mm {r.rotation_scale_mm:g})",
        "T_ee_marker (mm):", _fmt_matrix(r.T_ee_marker),
        "T_robot_tracker (mm):", _fmt_matrix(r.T_robot_tracker),
        f"rms_mm {r.rms_mm:.4f}  rms_deg {r.rms_deg:.4f}  max_mm {r.max_mm:.4f}  "
        f"max_deg {r.max_deg:.4f}",
        f"heldout_rms_mm {r.heldout_rms_mm:.4f}  heldout_rms_deg {r.heldout_rms_deg:.4f}  "
        f"({r.heldout_method})",
        f"rotation_spread_deg ±{s[0]:.1f} / ±{s[1]:.1f} / ±{s[2]:.1f}  "
        f"pairing_mismatch_deg {r.pairing_mismatch_deg:.4f}",
        "methods (difference from the refined solution):",
    ]
    for m in r.methods:
        lines.append(f"  {m.method:7s} X {m.X_mm:.4f} mm / {m.X_deg:.4f} deg  Y {m.Y_mm:.4f} mm "
                     f"/ {m.Y_deg:.4f} deg  rms {m.rms_mm:.4f} mm / {m.rms_deg:.4f} deg"
                     + ("  FLAGGED" if m.flagged else ""))
    lines.append("flags: " + ("; ".join(r.flags) if r.flags else "none"))
    return "\n".join(lines)


def cmd_hand_eye(args) -> int:
    """Run the action for parsed ``args``; prints the result, returns 0. Input errors and
    refusals raise (ValueError subclasses naming the file or the check)."""
    robot = load_poses(args.robot)
    tracker = load_poses(args.tracker)
    if len(robot) != len(tracker):
        raise PoseFileError(f"{args.robot} has {len(robot)} poses but {args.tracker} has "
                            f"{len(tracker)}: pose i of one pairs with pose i of the other")
    for w in units_warnings(robot, str(args.robot)) + units_warnings(tracker, str(args.tracker)):
        print(f"warning: {w}", file=sys.stderr)
    th = HandEyeThresholds(min_poses=args.min_poses,
                           min_rotation_spread_deg=args.min_rotation_deg,
                           rotation_scale_mm=args.rotation_scale_mm)
    result = calibrate_hand_eye(robot, tracker, th)
    if args.json:
        doc = result.as_dict()
        doc["robot"] = str(args.robot)
        doc["tracker"] = str(args.tracker)
        print(json.dumps(doc, indent=2))
    else:
        print(format_result(result))
    return 0
