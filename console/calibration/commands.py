"""The ``vfconsole calibrate`` command for recorded data.

``vfconsole calibrate pivot POSES_DIR_OR_FILE [--method aos|ransac|sphere] [--json]``
    POSES: a folder of 4×4 text files (``T_tracker_marker``, mm; taken in natural file-name
    order, ``pose2`` before ``pose10``), one text file of stacked 4×4 matrices, or one CSV with
    a row ``x,y,z,qw,qx,qy,qz`` per pose (mm, quaternion w-first; an optional header row naming
    those columns, in any order). Read by :func:`.pose_files.read_poses`, the reader every
    calibrate action shares; poses that look like metres get a warning on stderr.
``vfconsole calibrate register --image-points MARKUPS --measured-points FILE
[--targets MARKUPS] [--fle MM] [--unordered] [--json]``
    Image fiducials from a Slicer markups file (LPS mm after conversion); measured points as
    a CSV ``x,y,z`` per row (mm, optional header; or a markups file), in the markups' order
    unless ``--unordered``; ``--targets``: markups whose points are the TRE targets (image
    frame); ``--fle``: RMS 3-D fiducial localisation error, mm (default: estimated from FRE).
``vfconsole calibrate hand-eye …``
    :mod:`.handeye_cli` (``vfconsole calibrate hand-eye --help``).

``--json`` prints one document carrying every metric by its exact name (``PivotResult`` /
``RegistrationResult.as_dict()`` plus the input paths); without it a readable summary.
Input errors raise ``ValueError`` subclasses (:class:`PoseFileError`, ``MarkupsError``,
``CalibrationError``, ``RegistrationError``) whose message names the file; the CLI's main turns
them into exit status 2 and ``vfconsole: error: …``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .. import jsonsafe
from .errors import CalibrationError
from .handeye_cli import add_handeye_action
from .markups import read_markups
from .pivot import METHODS, calibrate_pivot
from .pose_files import PoseFileError, read_numeric_csv, read_poses, read_text, units_warnings
from .registration import MIN_MIRROR_FRE_MM, register_points, tre_map

__all__ = [
    "PoseFileError",
    "add_calibrate_parser",
    "cmd_calibrate_pivot",
    "cmd_calibrate_register",
    "read_points_csv",
    "read_poses",
]

#: TRE region reported with --targets: their bounding box grown by this, sampled at this step.
_TRE_REGION_MARGIN_MM = 10.0
_TRE_REGION_STEP_MM = 2.0


# --------------------------------------------------------------------------- readers


def read_points_csv(path) -> tuple[np.ndarray, list[str] | None]:
    """Measured points (N, 3), mm, and labels (or None) from a CSV or a markups file.

    CSV: one ``x,y,z`` row per point (optional header naming x,y,z; '#' comments). A
    ``.fcsv``/``.mrk.json`` file is read with :func:`read_markups` (LPS mm, its labels).
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".fcsv") or name.endswith(".json"):
        mk = read_markups(path)
        return mk.positions_lps, mk.labels
    table, _ = read_numeric_csv(path, read_text(path), ("x", "y", "z"))
    return table, None


def _targets(path) -> dict[str, np.ndarray]:
    """Target name → image point (LPS mm) from a markups file; repeated labels get ``#k``."""
    mk = read_markups(path)
    out: dict[str, np.ndarray] = {}
    for label, p in zip(mk.labels, mk.positions_lps, strict=True):
        key, k = label, 2
        while key in out:
            key, k = f"{label}#{k}", k + 1
        out[key] = p
    return out


# --------------------------------------------------------------------------- pivot


def cmd_calibrate_pivot(args) -> int:
    """``calibrate pivot``: print the pivot result (text or ``--json``); 0 on success."""
    T = read_poses(args.poses)
    for w in units_warnings(T, str(args.poses)):
        print(f"warning: {w}", file=sys.stderr)
    try:
        res = calibrate_pivot(T, args.method)
    except CalibrationError as exc:
        raise CalibrationError(f"{args.poses}: {exc}") from None
    doc = {"poses": str(args.poses), **res.as_dict()}
    if args.json:
        print(jsonsafe.dumps(doc))
        return 0
    pct = doc["residual_3d_percentiles_mm"]
    print(f"pivot calibration ({res.method}) of {res.n_poses} poses from {args.poses}")
    if res.ransac:
        print(f"  RANSAC: {res.ransac['n_inliers']} inliers of {res.n_poses} "
              f"(threshold {res.ransac['threshold_mm']:g} mm, {res.ransac['n_iterations']} "
              "samples)")
    print("  tip, marker frame    " + _vec(res.tip_mm) + " mm")
    print("  pivot, tracker frame " + _vec(res.pivot_mm) + " mm")
    print(f"  residual: 3-D RMS {res.rms_3d_mm:.3f} mm, mean 3-D {res.mean_3d_mm:.3f} mm, "
          f"component RMS {res.rms_component_mm:.3f} mm")
    print(f"  3-D residual p50/p90/p99/max: {pct['p50']:.2f} / {pct['p90']:.2f} / "
          f"{pct['p99']:.2f} / {pct['max']:.2f} mm")
    ci = "n/a" if res.tip_ci95_mm is None else f"{res.tip_ci95_mm:.3f} mm"
    print(f"  tip uncertainty: 95 % bootstrap radius {ci} ({res.n_bootstrap} resamples), "
          f"standard error {res.tip_se_mm:.3f} mm")
    print(f"  orientation spread {res.orientation_spread_deg:.1f} deg, rank {res.rank}, "
          f"condition {res.condition:.1f}")
    shown = ", ".join(str(i) for i in res.outliers[:10]) + (" ..." if len(res.outliers) > 10
                                                            else "")
    print(f"  outliers: {len(res.outliers)} ({res.outlier_rule})" + (f": {shown}" if shown
                                                                     else ""))
    return 0


def _vec(v) -> str:
    return " ".join(f"{x:10.3f}" for x in v)


# --------------------------------------------------------------------------- register


def cmd_calibrate_register(args) -> int:
    """``calibrate register``: print the registration (text or ``--json``); 0 on success."""
    image = read_markups(args.image_points)
    measured, _ = read_points_csv(args.measured_points)
    targets = _targets(args.targets) if args.targets else None
    if args.fle is not None and not (np.isfinite(args.fle) and args.fle >= 0.0):
        raise CalibrationError(f"--fle must be a finite value ≥ 0 mm, got {args.fle}")
    if not args.unordered and len(measured) != len(image.points):
        raise CalibrationError(
            f"{args.measured_points}: {len(measured)} measured points but "
            f"{args.image_points} has {len(image.points)} fiducials (they pair in order; "
            "use --unordered to match them by geometry)")
    try:
        res = register_points(image.positions_lps, measured, labels=image.labels,
                              fle_mm=args.fle, targets=targets, unordered=args.unordered,
                              min_mirror_fre_mm=args.min_mirror_fre)
    except CalibrationError as exc:
        raise CalibrationError(f"{args.image_points} / {args.measured_points}: {exc}") from None
    doc = {"image_points": str(args.image_points), "image_source_space": image.source_space,
           "measured_points": str(args.measured_points),
           "targets": None if args.targets is None else str(args.targets), **res.as_dict()}
    if targets:
        pts = np.array(list(targets.values()))
        lo = pts.min(axis=0) - _TRE_REGION_MARGIN_MM
        hi = pts.max(axis=0) + _TRE_REGION_MARGIN_MM
        region = tre_map(res.image_points_mm, lo, hi, _TRE_REGION_STEP_MM, res.fle_mm)
        doc["tre_region"] = {"lo_mm": lo.tolist(), "hi_mm": hi.tolist(),
                             "step_mm": _TRE_REGION_STEP_MM,
                             "max_mm": float(region.tre_mm.max()),
                             "mean_mm": float(region.tre_mm.mean())}
    if args.json:
        print(jsonsafe.dumps(doc))
        return 0
    _print_registration(args, image, res, doc)
    return 0


def _print_registration(args, image, res, doc) -> None:
    """Readable summary of a registration."""
    print(f"registration image <- measured: {res.n_fiducials} fiducials from "
          f"{args.image_points} ({image.source_space}) and {args.measured_points}")
    if res.matching:
        print(f"  unordered matching: {res.matching['method']}; runner-up FRE "
              f"{res.matching['second_fre_mm']:.3f} mm")
    print("  T_image_measured:")
    for row in res.T_image_measured:
        print("    " + " ".join(f"{v:12.6f}" for v in row))
    print(f"  FRE {res.fre_mm:.3f} mm (RMS); rotation {res.rotation_deg:.2f} deg")
    print(f"  {'fiducial':<16} {'residual mm':>12} {'leave-one-out mm':>17}")
    for f in doc["fiducials"]:
        loo = "n/a" if f["loo_error_mm"] is None else f"{f['loo_error_mm']:.3f}"
        print(f"  {f['label']:<16} {f['residual_mm']:>12.3f} {loo:>17}")
    src = "given" if res.fle_source == "given" else "estimated from FRE x sqrt(N/(N-2))"
    print(f"  FLE {res.fle_mm:.3f} mm ({src})")
    if res.tre_mm:
        print("  predicted TRE (Fitzpatrick 1998):")
        for name, v in res.tre_mm.items():
            print(f"    {name:<20} {v:.3f} mm")
        reg = doc["tre_region"]
        print(f"  over the targets' box + {_TRE_REGION_MARGIN_MM:g} mm: max "
              f"{reg['max_mm']:.3f} mm, mean {reg['mean_mm']:.3f} mm")


# --------------------------------------------------------------------------- parser


def add_calibrate_parser(sub) -> argparse.ArgumentParser:
    """Add ``calibrate`` (actions ``pivot``, ``hand-eye`` if available, ``register``) to ``sub``.

    ``sub`` is the ``add_subparsers()`` object of the ``vfconsole`` parser. Each action sets
    ``func`` (called with the parsed args, returns the exit status).
    """
    cal = sub.add_parser(
        "calibrate", help="calibrate from recorded data (pivot, hand-eye, registration)",
        description="Calibrations from recorded data; each prints its result with its quality "
                    "numbers and refuses a bad calibration with the reason (exit status 2).")
    actions = cal.add_subparsers(dest="calibrate_command", required=True, metavar="ACTION")

    pivot = actions.add_parser(
        "pivot", help="burr centre in the drill-marker frame from pivoting poses",
        description="Pivot calibration (Yaniv 2015) of tracked poses T_tracker_marker: the tip "
                    "(marker frame) and the pivot (tracker frame), 3-D RMS, mean 3-D and "
                    "component RMS residuals, outliers, rank/condition, orientation spread "
                    "(refused below 15 deg or when rank-deficient) and a 95 % bootstrap "
                    "radius of the tip.")
    pivot.add_argument("poses", metavar="POSES_DIR_OR_FILE",
                       help="folder of 4x4 text files (mm, natural file-name order: pose2 "
                            "before pose10), a file of stacked 4x4 matrices, or a CSV of "
                            "x,y,z,qw,qx,qy,qz rows (mm, w-first)")
    pivot.add_argument("--method", choices=METHODS, default="aos",
                       help="aos: algebraic one-step least squares (default); ransac: AOS "
                            "with RANSAC outlier rejection (4 mm, seed 0); sphere: sphere fit")
    pivot.add_argument("--json", action="store_true", help="one JSON document")
    pivot.set_defaults(func=cmd_calibrate_pivot)

    add_handeye_action(actions)

    reg = actions.add_parser(
        "register", help="paired-point registration image <- measured (robot/tracker)",
        description="Rigid paired-point registration (Umeyama, reflection-safe) of measured "
                    "fiducials onto image fiducials: T_image_measured, FRE, per-fiducial "
                    "residuals, leave-one-out errors, and predicted TRE (Fitzpatrick, West & "
                    "Maurer 1998) at the targets.")
    reg.add_argument("--image-points", required=True, metavar="MARKUPS",
                     help="3D Slicer markups (.mrk.json or .fcsv) of the fiducials in the "
                          "image (LPS/RAS read, LPS mm used)")
    reg.add_argument("--measured-points", required=True, metavar="FILE",
                     help="CSV with one x,y,z row (mm) per fiducial, in the markups' order "
                          "(or a markups file)")
    reg.add_argument("--targets", metavar="MARKUPS",
                     help="markups whose points are TRE targets (image frame), e.g. the "
                          "anatomies' centroids")
    reg.add_argument("--fle", type=float, metavar="MM",
                     help="RMS 3-D fiducial localisation error in mm (sqrt(3) x the per-axis "
                          "sigma); default: estimated from FRE as FRE x sqrt(N/(N-2))")
    reg.add_argument("--unordered", action="store_true",
                     help="the measured points are in any order: match them to the fiducials "
                          "by their geometry (refused when ambiguous)")
    reg.add_argument("--min-mirror-fre", type=float, metavar="MM", default=MIN_MIRROR_FRE_MM,
                     help="refuse (nearly) planar fiducials: those whose mirror image fits "
                          "them with an FRE below this, so that an image with a flipped axis "
                          f"would register as well (default {MIN_MIRROR_FRE_MM:g} mm; 0 "
                          "accepts planar sets)")
    reg.add_argument("--json", action="store_true", help="one JSON document")
    reg.set_defaults(func=cmd_calibrate_register)
    return cal
