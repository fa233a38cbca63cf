"""``vfconsole calibrate hand-eye``: hand-eye calibration of recorded paired poses
(docs/calibration.md).

::

    vfconsole calibrate hand-eye --robot POSES --tracker POSES [--json]
                                 [--min-poses N] [--min-rotation-deg DEG]
                                 [--rotation-scale-mm MM]

``POSES`` is a CSV with one pose per row ``x,y,z,qw,qx,qy,qz`` (mm, quaternion w-first; a
header row naming those columns is optional and, when present, columns are taken by name), a
text file of stacked 4×4 matrices, or a folder of 4×4 text files (one pose per ``*.txt`` file,
taken in natural name order: ``pose2.txt`` before ``pose10.txt``), read by
:func:`.pose_files.read_poses`, the reader every calibrate action shares (``load_poses`` is
its old name here). Pose ``i`` of ``--robot`` (forward kinematics ``T_robot_ee``) pairs with
pose ``i`` of ``--tracker`` (the drill marker ``T_tracker_marker``).
Output: the result and its metrics (:meth:`HandEyeResult.as_dict`; ``--json`` one document
``{"T_ee_marker", "T_robot_tracker", "rms_mm", "rms_deg", ...}``), readable text otherwise.
Bad files raise :class:`PoseFileError` (a ``ValueError``) naming the file, row and problem;
refusals (too few poses, too little rotation) raise ``CalibrationError``.

:func:`add_handeye_action` adds the action to the ``calibrate`` subparsers; the ``vfconsole``
command wires it (``console/cli.py``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .handeye import HandEyeResult, HandEyeThresholds, calibrate_hand_eye
from .pose_files import PoseFileError, read_poses, units_warnings

__all__ = ["PoseFileError", "add_handeye_action", "cmd_hand_eye", "format_result", "load_poses",
           "read_poses", "units_warnings"]

#: The old name of :func:`.pose_files.read_poses`, kept for callers of this module.
load_poses = read_poses


# --------------------------------------------------------------------------- the action


def add_handeye_action(actions) -> argparse.ArgumentParser:
    """Add ``hand-eye`` to the ``calibrate`` subparsers ``actions`` (from
    ``add_subparsers``); the parser's ``func`` is :func:`cmd_hand_eye`. Returns the parser."""
    p = actions.add_parser(
        "hand-eye", help="hand-eye (ee <- drill marker) and robot <- tracker from paired poses",
        description="Solves A_i X = Y B_i for X = T_ee_marker and Y = T_robot_tracker (Shah's "
                    "closed form, cross-checked with Park/Martin and Horaud/Dornaika AX = XB, "
                    "then refined jointly). POSES: a CSV of x,y,z,qw,qx,qy,qz per row (mm), a "
                    "file of stacked 4x4 matrices or a folder of 4x4 text files (natural "
                    "name order: pose2 before pose10); pose i of --robot pairs with pose i of "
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
    robot = read_poses(args.robot)
    tracker = read_poses(args.tracker)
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
