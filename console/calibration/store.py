"""The calibration store: one JSON file per setup, every result with its evidence
(docs/calibration.md).

File layout (``schema_version`` 1)::

    {"schema": "vfconsole.calibration", "schema_version": 1,
     "setup": "<name>", "tool": {"name": "...", "burr_radius_mm": 2.0},
     "created_utc": "...", "saved_utc": "...", "software_version": "...",
     "results": {"pivot": [entry, ...], "hand_eye": [...], "registration": [...],
                 "gravity": [...]}}

    entry = {"id", "kind", "time_utc" (ISO 8601, UTC), "software_version"
             (``console.__version__`` that computed it), "tool" (as above), "note",
             "metrics": the solver result's ``as_dict()`` (every metric by its exact name),
             "samples": the raw input (pivot: T_tracker_marker (N,4,4); hand-eye: T_robot_ee,
             T_tracker_marker; registration: image_points_mm, measured_points_mm (N,3);
             gravity: T_robot_ee (N,4,4), w_ee (N,6)),
             "info": {"frame": registration frame, "depends_on": {kind: id}}}

Each kind keeps its history, oldest first; **the last entry is the one in force**. Entries
are appended, never edited; times must not decrease.

Loading refuses (:class:`CalibrationFileError`, naming the file and the field): a missing or
unreadable file, truncated or invalid JSON, another schema or schema version, a tool (name or
burr radius) other than the console's, an unknown kind, a malformed entry (missing field,
non-finite number, a matrix that is not rigid), and — for the entry in force of each kind —
metrics that fail :class:`StoreThresholds` or that the stored samples do not reproduce (the
stored transform's residuals are recomputed from the raw samples: a hand-edited transform or
metric is caught). Older entries are checked for structure only.

Writes are atomic: a temporary file in the same folder, flushed and ``fsync``-ed, then
``os.replace``-d over the file and the folder ``fsync``-ed: a crash leaves the old file or
the new one, never half of one.

:class:`CalibrationSet` gives the loop what it needs, with the chains written so names cancel:

* ``p_ee_tip = T_ee_marker @ p_marker_tip`` (hand-eye ∘ pivot), mm;
* ``T_image_robot`` by the registration's measured frame:
  ``robot``:   ``T_image_robot = T_image_measured`` (pins touched with the burr, robot FK);
  ``tracker``: ``T_image_robot = T_image_tracker @ T_tracker_robot``,
  ``T_tracker_robot = inv(T_robot_tracker)`` (hand-eye's robot-world part);
  ``ref``:     ``T_image_robot = T_image_ref @ T_ref_tracker @ T_tracker_robot``, with the
  *live* reference-marker pose ``T_ref_tracker = inv(T_tracker_ref)``;
* the gravity model's hook ``compensate(T_robot_ee, w_ee) -> w_ee`` (NaN outside its range).

A registration records the pivot / hand-eye it was measured with (``depends_on``); if another
is in force now, :meth:`CalibrationSet.T_image_robot` refuses (re-register).

Pure module: no threads.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..frames import apply, compose, invert_rigid
from ..jsonsafe import finite_number
from .errors import CalibrationError
from .gravity import GravityFit, GravityModel
from .handeye import HandEyeResult, check_pose_diversity, hand_eye_residuals
from .pivot import (
    PivotResult,
    aos_system,
    orientation_spread_deg,
    pivot_residuals,
    rank_and_condition,
)
from .registration import RegistrationResult, check_mirror_threshold, mirror_fre, predict_tre

__all__ = [
    "KINDS",
    "REGISTRATION_FRAMES",
    "SCHEMA",
    "SCHEMA_VERSION",
    "CalibrationEntry",
    "CalibrationFileError",
    "CalibrationSet",
    "CalibrationStore",
    "StoreThresholds",
    "Tool",
]

SCHEMA = "vfconsole.calibration"
SCHEMA_VERSION = 1
KINDS = ("pivot", "hand_eye", "registration", "gravity")
REGISTRATION_FRAMES = ("robot", "tracker", "ref")
#: Samples each kind must carry: name → trailing shape.
_SAMPLES = {
    "pivot": {"T_tracker_marker": (4, 4)},
    "hand_eye": {"T_robot_ee": (4, 4), "T_tracker_marker": (4, 4)},
    "registration": {"image_points_mm": (3,), "measured_points_mm": (3,)},
    "gravity": {"T_robot_ee": (4, 4), "w_ee": (6,)},
}
#: Recomputed metrics must match the stored ones to this (absolute + relative).
_REPRO_TOL = 1e-6


class CalibrationFileError(CalibrationError):
    """A calibration file (or a result for it) was refused; the message names the file and
    the field."""


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Tool:
    """The drill tool a calibration belongs to: its name and burr radius (mm)."""

    name: str
    burr_radius_mm: float

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name.strip()):
            raise CalibrationError(f"Tool.name {self.name!r}: a non-empty string")
        r = self.burr_radius_mm
        if isinstance(r, bool) or not isinstance(r, int | float) or not (math.isfinite(r)
                                                                         and r > 0):
            raise CalibrationError(f"Tool.burr_radius_mm {r!r}: a finite number > 0 (mm)")
        object.__setattr__(self, "burr_radius_mm", float(r))

    def as_dict(self) -> dict:
        return {"name": self.name, "burr_radius_mm": self.burr_radius_mm}

    def matches(self, other: Tool) -> bool:
        return self.name == other.name and abs(self.burr_radius_mm - other.burr_radius_mm) < 1e-9


def check_thresholds(limits) -> None:
    """Refuse (CalibrationError naming the field) a limit of a thresholds dataclass that is
    not a finite number ≥ 0 (a NaN would silently disable its check), and a planar-set
    guard that could not bite (:func:`.registration.check_mirror_threshold`)."""
    name = type(limits).__name__
    for f in dataclasses.fields(limits):
        v = getattr(limits, f.name)
        if isinstance(v, bool):
            continue
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise CalibrationError(f"{name}.{f.name} {v!r}: finite and ≥ 0")
    check_mirror_threshold(limits.registration_min_mirror_fre_mm,
                           limits.registration_max_fre_mm, name)


@dataclass(frozen=True)
class StoreThresholds:
    """What a result in force must meet (checked when added and at every load).

    Defaults: docs/calibration.md where it gives a number (pivot orientation spread ≥ 15° and
    rank 6;
    hand-eye ≥ 20 poses and ≥ ±30° about two axes); the residual limits are this module's
    choice for drilling near nerves (simulated results are 10× inside them) — set them per
    site. ``hand_eye_refuse_flagged``: refuse a hand-eye whose closed-form methods disagree
    with the refined solution (``methods_disagree``). ``gravity_max_margin_rad`` /
    ``gravity_max_spin_tol``: how far beyond its fitted (roll, tilt) box a stored load model
    may extrapolate, and how much spin about the drill it may accept (the fit's own defaults:
    0 and 0.01).
    """

    pivot_max_rms_3d_mm: float = 0.5
    pivot_min_spread_deg: float = 15.0
    hand_eye_max_rms_mm: float = 0.5
    hand_eye_max_rms_deg: float = 0.5
    hand_eye_min_poses: int = 20
    hand_eye_min_rotation_spread_deg: float = 30.0
    hand_eye_refuse_flagged: bool = True
    registration_max_fre_mm: float = 1.0
    registration_max_tre_mm: float = 1.0
    registration_min_mirror_fre_mm: float = 2.0
    gravity_max_heldout_rms_force_n: float = 0.1
    gravity_max_margin_rad: float = 0.05
    gravity_max_spin_tol: float = 0.05
    rigid_tol: float = 1e-6

    def __post_init__(self) -> None:
        check_thresholds(self)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


# --------------------------------------------------------------------------- entries


@dataclass(frozen=True)
class CalibrationEntry:
    """One stored result (see the module docstring for each field)."""

    kind: str
    id: str
    time_utc: str
    software_version: str
    tool: Tool
    metrics: dict
    samples: dict
    info: dict = field(default_factory=dict)
    note: str = ""

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "time_utc": self.time_utc,
                "software_version": self.software_version, "tool": self.tool.as_dict(),
                "note": self.note, "metrics": self.metrics, "samples": self.samples,
                "info": self.info}

    def summary(self) -> dict:
        """The few numbers the console shows for this entry."""
        m = self.metrics
        keys = {"pivot": ("tip_mm", "rms_3d_mm", "mean_3d_mm", "orientation_spread_deg",
                          "n_poses"),
                "hand_eye": ("rms_mm", "rms_deg", "heldout_rms_mm", "heldout_rms_deg",
                             "n_poses", "methods_disagree"),
                "registration": ("fre_mm", "tre_mm", "n_fiducials", "fle_source"),
                "gravity": ("heldout_rms_force_n", "mass_kg", "degree", "n_poses")}[self.kind]
        out = {"id": self.id, "time_utc": self.time_utc,
               "software_version": self.software_version}
        out.update({k: m.get(k) for k in keys})
        if self.kind == "registration":
            out["frame"] = self.info.get("frame")
        return out


def _jsonable(x):
    """Plain JSON values: numpy → Python, NaN/inf → None, tuples → lists, keys → str."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple | np.ndarray):
        return [_jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def _now_utc() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")


def _make_id(kind: str, time_utc: str, metrics: dict) -> str:
    digest = hashlib.sha1(json.dumps(metrics, sort_keys=True).encode()).hexdigest()[:8]
    stamp = time_utc.replace("-", "").replace(":", "").split(".")[0].split("+")[0]
    return f"{kind}-{stamp}-{digest}"


# --------------------------------------------------------------------------- field checks


class _Where:
    """Builds error messages naming the file and the field."""

    def __init__(self, path: str | os.PathLike | None, field_: str = "") -> None:
        self.path = str(path) if path is not None else "<calibration>"
        self.field = field_

    def __truediv__(self, name) -> _Where:
        if isinstance(name, int):
            return _Where(self.path, f"{self.field}[{name}]")
        return _Where(self.path, f"{self.field}.{name}" if self.field else str(name))

    def error(self, what: str) -> CalibrationFileError:
        return CalibrationFileError(f"{self.path}: {self.field or '<top>'}: {what}")


def _get(d, key: str, where: _Where):
    if not isinstance(d, Mapping):
        raise where.error(f"expected an object, got {type(d).__name__}")
    if key not in d:
        raise (where / key).error("missing")
    return d[key]


def _number(d, key: str, where: _Where) -> float:
    v = _get(d, key, where)
    x = finite_number(v)
    if x is None:
        raise (where / key).error(f"expected a finite number, got {str(v)[:40]}")
    return x


def _array(v, where: _Where, shape: tuple) -> np.ndarray:
    """``v`` as a finite float array of ``shape`` (``-1`` = any length ≥ 1)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise where.error("expected an array of numbers (null or text inside?)") from None
    ok = a.ndim == len(shape) and all(s == -1 or s == n for s, n in zip(shape, a.shape,
                                                                          strict=False))
    if not ok or a.size == 0:
        want = "×".join("N" if s == -1 else str(s) for s in shape)
        raise where.error(f"expected shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise where.error("contains a non-finite number")
    return a


def _rigid(v, where: _Where, tol: float) -> np.ndarray:
    """A (4, 4) or (N, 4, 4) rigid transform array, else the field is named."""
    a = np.asarray(v, dtype=np.float64) if not isinstance(v, np.ndarray) else v
    T = _array(a, where, (4, 4) if np.ndim(a) == 2 else (-1, 4, 4))
    stack = T[None] if T.ndim == 2 else T
    for i, Ti in enumerate(stack):
        w = where if T.ndim == 2 else where / i
        if np.max(np.abs(Ti[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
            raise w.error(f"not a rigid transform: last row {Ti[3].tolist()}")
        R = Ti[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > tol or np.linalg.det(R) <= 0.0:
            raise w.error(f"not a rigid transform: max |RᵀR − I| = {err:.3g} (tolerance "
                          f"{tol:g}), det R = {np.linalg.det(R):.6g}")
    return T


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= _REPRO_TOL * (1.0 + abs(b))


def _indices(v, n: int, w: _Where) -> np.ndarray:
    """A list of distinct pose indices in 0..n−1 (int64), else the field's error."""
    try:
        idx = np.asarray(v, dtype=np.int64).reshape(-1)
        ok = all(isinstance(i, int) and not isinstance(i, bool) for i in v)
    except (ValueError, TypeError):
        ok = False
    if not ok or (idx.size and (idx.min() < 0 or idx.max() >= n)) \
            or len(np.unique(idx)) != idx.size:
        raise w.error(f"not a list of distinct pose indices in 0..{n - 1}")
    return idx


# --------------------------------------------------------------------------- per-kind checks


def _check_pivot(m: dict, s: dict, w: _Where, th: StoreThresholds, full: bool) -> None:
    wm = w / "metrics"
    tip = _array(_get(m, "tip_mm", wm), wm / "tip_mm", (3,))
    pivot = _array(_get(m, "pivot_mm", wm), wm / "pivot_mm", (3,))
    rms = _number(m, "rms_3d_mm", wm)
    spread = _number(m, "orientation_spread_deg", wm)
    rank = _number(m, "rank", wm)
    T = _rigid(_get(s, "T_tracker_marker", w / "samples"), w / "samples" / "T_tracker_marker",
               1e-4)
    n = int(_number(m, "n_poses", wm))
    if n != len(T):
        raise (wm / "n_poses").error(f"{n} but the samples hold {len(T)} poses")
    if not full:
        return
    used = m.get("n_used", n)
    outliers = m.get("outliers") or []
    mask = np.ones(n, dtype=bool)
    if m.get("method") == "ransac":
        idx = _indices(outliers, n, wm / "outliers")
        mask[idx] = False
    if int(mask.sum()) != used:
        raise (wm / "n_used").error(f"{used} but the outliers leave {int(mask.sum())} poses")
    # The numbers the thresholds judge are recomputed from the poses the fit used: a stored
    # number that differs from them was not produced from these samples.
    spread_re = orientation_spread_deg(T[mask])
    if not _close(spread_re, spread):
        raise (wm / "orientation_spread_deg").error(
            f"{spread:.6g}° but the stored poses give {spread_re:.6g}°: the metrics do not "
            "belong to these samples (edited?)")
    rank_re = rank_and_condition(aos_system(T[mask])[0])[0]
    if rank_re != rank:
        raise (wm / "rank").error(f"{rank:g} but the stored poses give rank {rank_re}: the "
                                  "metrics do not belong to these samples (edited?)")
    if rank != 6:
        raise (wm / "rank").error(f"{rank:g}: the pivot system must have rank 6")
    if spread < th.pivot_min_spread_deg:
        raise (wm / "orientation_spread_deg").error(
            f"{spread:.3g}° < {th.pivot_min_spread_deg:g}° (pivot_min_spread_deg)")
    if rms > th.pivot_max_rms_3d_mm:
        raise (wm / "rms_3d_mm").error(
            f"{rms:.4g} mm > {th.pivot_max_rms_3d_mm:g} mm (pivot_max_rms_3d_mm)")
    d = np.linalg.norm(pivot_residuals(T[mask], tip, pivot), axis=1)
    rms_re = float(np.sqrt(np.mean(d * d)))
    if not _close(rms_re, rms):
        raise (wm / "rms_3d_mm").error(
            f"{rms:.6g} mm but tip_mm/pivot_mm on the stored poses give {rms_re:.6g} mm: "
            "the metrics do not belong to these samples (edited?)")


def _check_hand_eye(m: dict, s: dict, w: _Where, th: StoreThresholds, full: bool) -> None:
    wm, ws = w / "metrics", w / "samples"
    X = _rigid(_get(m, "T_ee_marker", wm), wm / "T_ee_marker", th.rigid_tol)
    Y = _rigid(_get(m, "T_robot_tracker", wm), wm / "T_robot_tracker", th.rigid_tol)
    rms_mm = _number(m, "rms_mm", wm)
    rms_deg = _number(m, "rms_deg", wm)
    A = _rigid(_get(s, "T_robot_ee", ws), ws / "T_robot_ee", 1e-4)
    B = _rigid(_get(s, "T_tracker_marker", ws), ws / "T_tracker_marker", 1e-4)
    if len(A) != len(B):
        raise ws.error(f"{len(A)} robot poses but {len(B)} tracker poses")
    n = int(_number(m, "n_poses", wm))
    if n != len(A):
        raise (wm / "n_poses").error(f"{n} but the samples hold {len(A)} pose pairs")
    if not full:
        return
    if n < th.hand_eye_min_poses:
        raise (wm / "n_poses").error(f"{n} < {th.hand_eye_min_poses} (hand_eye_min_poses)")
    spread = _array(_get(m, "rotation_spread_deg", wm), wm / "rotation_spread_deg", (3,))
    spread_re = np.asarray(check_pose_diversity(A).rotation_spread_deg, dtype=np.float64)
    if not all(_close(a, b) for a, b in zip(spread_re, spread, strict=True)):
        raise (wm / "rotation_spread_deg").error(
            f"{np.round(spread, 6).tolist()}° but the stored robot poses give "
            f"{np.round(spread_re, 6).tolist()}°: the metrics do not belong to these samples "
            "(edited?)")
    if spread[1] < th.hand_eye_min_rotation_spread_deg:
        raise (wm / "rotation_spread_deg").error(
            f"±{spread[1]:.3g}° about the second axis < ±{th.hand_eye_min_rotation_spread_deg:g}"
            "° (hand_eye_min_rotation_spread_deg)")
    if rms_mm > th.hand_eye_max_rms_mm:
        raise (wm / "rms_mm").error(
            f"{rms_mm:.4g} mm > {th.hand_eye_max_rms_mm:g} mm (hand_eye_max_rms_mm)")
    if rms_deg > th.hand_eye_max_rms_deg:
        raise (wm / "rms_deg").error(
            f"{rms_deg:.4g}° > {th.hand_eye_max_rms_deg:g}° (hand_eye_max_rms_deg)")
    if th.hand_eye_refuse_flagged and m.get("methods_disagree"):
        raise (wm / "methods_disagree").error(
            "true: the closed-form methods disagree with the refined solution "
            f"({'; '.join(map(str, m.get('flags') or []))}) (hand_eye_refuse_flagged)")
    d, a = hand_eye_residuals(A, B, X, Y)
    re_mm, re_deg = float(np.sqrt(np.mean(d * d))), float(np.sqrt(np.mean(a * a)))
    if not (_close(re_mm, rms_mm) and _close(re_deg, rms_deg)):
        raise (wm / "rms_mm").error(
            f"{rms_mm:.6g} mm / {rms_deg:.6g}° but T_ee_marker/T_robot_tracker on the stored "
            f"poses give {re_mm:.6g} mm / {re_deg:.6g}°: the metrics do not belong to these "
            "samples (edited?)")


def _check_registration(m: dict, s: dict, w: _Where, th: StoreThresholds, full: bool,
                        info: dict) -> None:
    wm, ws = w / "metrics", w / "samples"
    T = _rigid(_get(m, "T_image_measured", wm), wm / "T_image_measured", th.rigid_tol)
    fre = _number(m, "fre_mm", wm)
    y = _array(_get(s, "image_points_mm", ws), ws / "image_points_mm", (-1, 3))
    x = _array(_get(s, "measured_points_mm", ws), ws / "measured_points_mm", (-1, 3))
    if len(x) != len(y) or len(y) < 3:
        raise ws.error(f"{len(y)} image and {len(x)} measured points: need ≥ 3 pairs")
    frame = _get(info, "frame", w / "info")
    if frame not in REGISTRATION_FRAMES:
        raise (w / "info" / "frame").error(f"{frame!r}: one of {REGISTRATION_FRAMES}")
    tre = _get(m, "tre_mm", wm)
    if not isinstance(tre, Mapping):
        raise (wm / "tre_mm").error("expected an object target → mm")
    for k in tre:
        _number(tre, k, wm / "tre_mm")
    if not full:
        return
    if fre > th.registration_max_fre_mm:
        raise (wm / "fre_mm").error(
            f"{fre:.4g} mm > {th.registration_max_fre_mm:g} mm (registration_max_fre_mm)")
    mfre = mirror_fre(y)
    if mfre < th.registration_min_mirror_fre_mm:
        raise (ws / "image_points_mm").error(
            f"(nearly) planar fiducials: their mirror image fits them with FRE {mfre:.3g} mm "
            f"< {th.registration_min_mirror_fre_mm:g} mm (registration_min_mirror_fre_mm), so "
            "this registration could not have detected a mirrored image")
    fle = _number(m, "fle_mm", wm)
    targets = m.get("targets_mm") or {}
    for k, v in tre.items():
        if k not in targets:
            raise (wm / "tre_mm" / k).error(
                "no position of this target in targets_mm: its predicted TRE cannot be checked")
        p = _array(targets[k], wm / "targets_mm" / k, (3,))
        v_re = float(np.asarray(predict_tre(y, p, fle)).reshape(-1)[0])
        if not _close(v_re, float(v)):
            raise (wm / "tre_mm" / k).error(
                f"{float(v):.6g} mm but the stored fiducials, target and FLE give "
                f"{v_re:.6g} mm: the metrics do not belong to these samples (edited?)")
        if v > th.registration_max_tre_mm:
            raise (wm / "tre_mm" / k).error(
                f"predicted TRE {v:.4g} mm > {th.registration_max_tre_mm:g} mm "
                "(registration_max_tre_mm)")
    r = np.linalg.norm(apply(T, x) - y, axis=1)
    fre_re = float(np.sqrt(np.mean(r * r)))
    if not _close(fre_re, fre):
        raise (wm / "fre_mm").error(
            f"{fre:.6g} mm but T_image_measured on the stored points gives {fre_re:.6g} mm: "
            "the metrics do not belong to these samples (edited?)")


def _gravity_model(m: dict, w: _Where) -> GravityModel:
    try:
        return GravityModel.from_dict(_get(m, "model", w / "metrics"))
    except CalibrationError as exc:
        if isinstance(exc, CalibrationFileError):
            raise
        raise (w / "metrics" / "model").error(str(exc)) from None


def _check_gravity(m: dict, s: dict, w: _Where, th: StoreThresholds, full: bool) -> None:
    wm, ws = w / "metrics", w / "samples"
    model = _gravity_model(m, w)
    heldout = _number(m, "heldout_rms_force_n", wm)
    rms = _number(m, "rms_force_n", wm)
    T = _rigid(_get(s, "T_robot_ee", ws), ws / "T_robot_ee", 1e-4)
    W = _array(_get(s, "w_ee", ws), ws / "w_ee", (-1, 6))
    if len(T) != len(W):
        raise ws.error(f"{len(T)} poses but {len(W)} wrenches")
    if not full:
        return
    for name, v, limit in (("margin_rad", model.margin_rad, th.gravity_max_margin_rad),
                           ("spin_tol", model.spin_tol, th.gravity_max_spin_tol)):
        if v > limit:
            raise (wm / "model" / name).error(
                f"{v:.4g} > {limit:g} (gravity_max_{name}): the model would be used beyond "
                "what the sweep measured")
    if heldout > th.gravity_max_heldout_rms_force_n:
        raise (wm / "heldout_rms_force_n").error(
            f"{heldout:.4g} N > {th.gravity_max_heldout_rms_force_n:g} N "
            "(gravity_max_heldout_rms_force_n)")
    try:
        E = model.predict(T) - W
    except CalibrationError as exc:
        raise (ws / "T_robot_ee").error(f"outside the stored model: {exc}") from None
    rms_re = float(np.sqrt(np.mean(np.sum(E[:, :3] ** 2, axis=1))))
    if not _close(rms_re, rms):
        raise (wm / "rms_force_n").error(
            f"{rms:.6g} N but the stored model on the stored samples gives {rms_re:.6g} N: "
            "the metrics do not belong to these samples (edited?)")


def _parse_entry(d, kind: str, w: _Where, th: StoreThresholds, full: bool
                 ) -> CalibrationEntry:
    if not isinstance(d, Mapping):
        raise w.error(f"expected an object, got {type(d).__name__}")
    for key in ("id", "time_utc", "software_version"):
        if not isinstance(_get(d, key, w), str):
            raise (w / key).error("expected a string")
    if _get(d, "kind", w) != kind:
        raise (w / "kind").error(f"{d['kind']!r} in the {kind!r} list")
    try:
        t = _dt.datetime.fromisoformat(d["time_utc"])
    except ValueError:
        raise (w / "time_utc").error(f"{d['time_utc']!r} is not an ISO 8601 time") from None
    if t.tzinfo is None:
        raise (w / "time_utc").error(f"{d['time_utc']!r} has no time zone (write UTC)")
    tool = _parse_tool(_get(d, "tool", w), w / "tool")
    metrics, samples = _get(d, "metrics", w), _get(d, "samples", w)
    info = d.get("info") or {}
    for name, v in (("metrics", metrics), ("samples", samples), ("info", info)):
        if not isinstance(v, Mapping):
            raise (w / name).error("expected an object")
    if kind == "pivot":
        _check_pivot(metrics, samples, w, th, full)
    elif kind == "hand_eye":
        _check_hand_eye(metrics, samples, w, th, full)
    elif kind == "registration":
        _check_registration(metrics, samples, w, th, full, info)
    else:
        _check_gravity(metrics, samples, w, th, full)
    return CalibrationEntry(kind=kind, id=d["id"], time_utc=d["time_utc"],
                            software_version=d["software_version"], tool=tool,
                            metrics=dict(metrics), samples=dict(samples), info=dict(info),
                            note=str(d.get("note", "")))


def _parse_tool(d, w: _Where) -> Tool:
    name = _get(d, "name", w)
    r = _number(d, "burr_radius_mm", w)
    try:
        return Tool(name, r)
    except CalibrationError as exc:
        raise w.error(str(exc)) from None


# --------------------------------------------------------------------------- the set


@dataclass
class CalibrationSet:
    """The results in force and the transforms the loop needs (module docstring: chains).

    Any of the four may be missing (``None``); what needs one raises CalibrationError saying
    which. ``warnings``: things the console should show (e.g. a stale registration).
    """

    tool: Tool
    pivot: CalibrationEntry | None = None
    hand_eye: CalibrationEntry | None = None
    registration: CalibrationEntry | None = None
    gravity: CalibrationEntry | None = None
    warnings: list[str] = field(default_factory=list)
    _gravity_model: GravityModel | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.gravity is not None and self._gravity_model is None:
            self._gravity_model = _gravity_model(self.gravity.metrics, _Where(None, "gravity"))
        reg = self.registration
        if reg is not None:
            for kind, dep in (reg.info.get("depends_on") or {}).items():
                now = getattr(self, kind, None) if kind in KINDS else None
                now_id = now.id if now is not None else None
                if dep != now_id:
                    self.warnings.append(
                        f"registration {reg.id} was measured with {kind} {dep}; {kind} "
                        f"{now_id} is in force now: re-register before drilling")

    # ------------------------------------------------------------ what is there
    def missing(self) -> list[str]:
        return [k for k in KINDS if getattr(self, k) is None]

    @property
    def complete(self) -> bool:
        return not self.missing() and not self.registration_stale

    @property
    def registration_stale(self) -> bool:
        return any(w.startswith("registration ") for w in self.warnings)

    def _need(self, kind: str) -> CalibrationEntry:
        e = getattr(self, kind)
        if e is None:
            raise CalibrationError(f"no {kind} calibration in force")
        return e

    # ------------------------------------------------------------ transforms
    @property
    def p_marker_tip(self) -> np.ndarray:
        """Burr centre in the drill-marker frame (3,), mm (pivot ``tip_mm``)."""
        return np.array(self._need("pivot").metrics["tip_mm"], dtype=np.float64)

    @property
    def T_ee_marker(self) -> np.ndarray:
        """Drill marker in the flange frame (4, 4), mm (hand-eye ``X``)."""
        return np.array(self._need("hand_eye").metrics["T_ee_marker"], dtype=np.float64)

    @property
    def T_robot_tracker(self) -> np.ndarray:
        """Tracker in the robot frame (4, 4), mm (hand-eye ``Y``)."""
        return np.array(self._need("hand_eye").metrics["T_robot_tracker"], dtype=np.float64)

    @property
    def T_tracker_robot(self) -> np.ndarray:
        return invert_rigid(self.T_robot_tracker)

    @property
    def p_ee_tip(self) -> np.ndarray:
        """Burr centre in the flange frame (3,), mm: ``T_ee_marker @ p_marker_tip``."""
        missing = [k for k in ("hand_eye", "pivot") if getattr(self, k) is None]
        if missing:
            raise CalibrationError(f"p_ee_tip needs hand_eye and pivot: no {' or '.join(missing)}"
                                   " calibration in force")
        return apply(self.T_ee_marker, self.p_marker_tip)

    @property
    def registration_frame(self) -> str:
        return str(self._need("registration").info["frame"])

    @property
    def needs_reference_marker(self) -> bool:
        """``T_image_robot`` needs the live reference-marker pose (frame ``ref``)."""
        return self.registration is not None and self.registration_frame == "ref"

    def T_image_robot(self, T_tracker_ref: np.ndarray | None = None) -> np.ndarray:
        """``T_image_robot`` (4, 4) by the registration's frame (module docstring).

        ``T_tracker_ref``: the reference marker's live pose, required for frame ``ref``.
        Refuses (CalibrationError) a stale registration or a missing piece.
        """
        reg = self._need("registration")
        if self.registration_stale:
            raise CalibrationError("; ".join(w for w in self.warnings
                                             if w.startswith("registration ")))
        T_image_measured = np.array(reg.metrics["T_image_measured"], dtype=np.float64)
        frame = self.registration_frame
        if frame == "robot":
            return T_image_measured                               # T_image_robot
        if frame == "tracker":
            return compose(T_image_measured, self.T_tracker_robot)  # T_image_tracker @ T_t_r
        if T_tracker_ref is None:
            raise CalibrationError("T_image_robot: the registration is to the reference "
                                   "marker; its live pose T_tracker_ref is required")
        T_ref_tracker = invert_rigid(np.asarray(T_tracker_ref, dtype=np.float64))
        return compose(T_image_measured, T_ref_tracker, self.T_tracker_robot)

    # ------------------------------------------------------------ gravity
    @property
    def gravity_model(self) -> GravityModel | None:
        return self._gravity_model

    @property
    def gravity_hook(self):
        """The loop's hook ``(T_robot_ee, w_ee) -> w_ee`` or None when there is no model."""
        return None if self._gravity_model is None else self._gravity_model.compensate

    def compensate(self, T_robot_ee: np.ndarray, w_ee: np.ndarray) -> np.ndarray:
        """``w_ee − load(T_robot_ee)`` (NaN outside the model's range); raises without one."""
        if self._gravity_model is None:
            raise CalibrationError("no gravity calibration in force")
        return self._gravity_model.compensate(T_robot_ee, w_ee)

    def summary(self) -> dict:
        """For the console: per kind the entry in force (or None), missing, warnings."""
        out = {k: (getattr(self, k).summary() if getattr(self, k) is not None else None)
               for k in KINDS}
        out.update(tool=self.tool.as_dict(), missing=self.missing(),
                   warnings=list(self.warnings))
        return out


# --------------------------------------------------------------------------- the store


class CalibrationStore:
    """One setup's calibration file: history per kind, the newest in force.

    ``path``: the JSON file. ``tool``: the console's tool; a file for another is refused.
    Create with :meth:`load` (the file must exist) or :meth:`open` (empty if absent); add
    results with ``add_*`` (checked like a load; refused results raise), then :meth:`save`.
    """

    def __init__(self, path: str | os.PathLike, tool: Tool, *, setup: str = "default",
                 thresholds: StoreThresholds | None = None) -> None:
        self.path = Path(path)
        self.tool = tool
        self.setup = setup
        self.thresholds = thresholds or StoreThresholds()
        self.created_utc = _now_utc()
        self._history: dict[str, list[CalibrationEntry]] = {k: [] for k in KINDS}

    # ------------------------------------------------------------ loading
    @classmethod
    def open(cls, path, tool: Tool, *, setup: str = "default",
             thresholds: StoreThresholds | None = None) -> CalibrationStore:
        """:meth:`load` the file, or an empty store for ``setup`` when it does not exist."""
        if not Path(path).exists():
            return cls(path, tool, setup=setup, thresholds=thresholds)
        return cls.load(path, tool, thresholds=thresholds)

    @classmethod
    def load(cls, path, tool: Tool, *, thresholds: StoreThresholds | None = None
             ) -> CalibrationStore:
        """Read and check ``path`` (module docstring: what is refused)."""
        w = _Where(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise w.error("the calibration file does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise w.error(f"cannot read: {exc}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise w.error(f"truncated or not JSON (line {exc.lineno}, column {exc.colno}: "
                          f"{exc.msg})") from None
        return cls._from_doc(doc, path, tool, thresholds or StoreThresholds())

    @classmethod
    def _from_doc(cls, doc, path, tool: Tool, th: StoreThresholds) -> CalibrationStore:
        w = _Where(path)
        if not isinstance(doc, Mapping):
            raise w.error(f"expected a JSON object, got {type(doc).__name__}")
        if _get(doc, "schema", w) != SCHEMA:
            raise (w / "schema").error(f"{doc['schema']!r}: not a vfconsole calibration file "
                                       f"(expected {SCHEMA!r})")
        version = _get(doc, "schema_version", w)
        if version != SCHEMA_VERSION:
            why = ("written by a newer vfconsole" if isinstance(version, int)
                   and not isinstance(version, bool) and version > SCHEMA_VERSION
                   else "unsupported")
            raise (w / "schema_version").error(f"{version!r}: {why}; this vfconsole reads "
                                               f"version {SCHEMA_VERSION}")
        file_tool = _parse_tool(_get(doc, "tool", w), w / "tool")
        if not file_tool.matches(tool):
            raise (w / "tool").error(
                f"calibrated for tool {file_tool.name!r} (burr radius "
                f"{file_tool.burr_radius_mm:g} mm), the console has {tool.name!r} (burr radius "
                f"{tool.burr_radius_mm:g} mm): calibrate this tool or load its file")
        store = cls(path, tool, setup=str(doc.get("setup", "default")), thresholds=th)
        store.created_utc = str(doc.get("created_utc", store.created_utc))
        results = _get(doc, "results", w)
        if not isinstance(results, Mapping):
            raise (w / "results").error("expected an object kind → list")
        unknown = sorted(set(results) - set(KINDS))
        if unknown:
            raise (w / "results").error(f"unknown kind(s) {unknown}; known: {list(KINDS)}")
        for kind in KINDS:
            items = results.get(kind, [])
            wk = w / "results" / kind
            if not isinstance(items, list):
                raise wk.error("expected a list of entries")
            entries = [_parse_entry(e, kind, wk / i, th, full=(i == len(items) - 1))
                       for i, e in enumerate(items)]
            store._check_order(entries, wk)
            if entries and not entries[-1].tool.matches(tool):
                t = entries[-1].tool
                raise (wk / (len(entries) - 1) / "tool").error(
                    f"the {kind} in force was made with tool {t.name!r} (burr radius "
                    f"{t.burr_radius_mm:g} mm), the console has {tool.name!r} "
                    f"({tool.burr_radius_mm:g} mm)")
            store._history[kind] = entries
        return store

    @staticmethod
    def _check_order(entries: list[CalibrationEntry], w: _Where) -> None:
        times = [_dt.datetime.fromisoformat(e.time_utc) for e in entries]
        for i in range(1, len(times)):
            if times[i] < times[i - 1]:
                raise (w / i / "time_utc").error(
                    f"{entries[i].time_utc} is before the previous entry's "
                    f"{entries[i - 1].time_utc}: entries are appended, the last is in force")
        ids = [e.id for e in entries]
        if len(set(ids)) != len(ids):
            raise w.error("duplicate entry ids")

    # ------------------------------------------------------------ reading
    def history(self, kind: str) -> list[CalibrationEntry]:
        """Every entry of ``kind``, oldest first (the last is in force)."""
        return list(self._history[self._kind(kind)])

    def current(self, kind: str) -> CalibrationEntry | None:
        h = self._history[self._kind(kind)]
        return h[-1] if h else None

    def calibration_set(self) -> CalibrationSet:
        return CalibrationSet(self.tool, *(self.current(k) for k in KINDS))

    @staticmethod
    def _kind(kind: str) -> str:
        if kind not in KINDS:
            raise CalibrationError(f"unknown calibration kind {kind!r}; known: {KINDS}")
        return kind

    # ------------------------------------------------------------ adding
    def _add(self, kind: str, metrics: dict, samples: dict, info: dict, time_utc: str | None,
             note: str) -> CalibrationEntry:
        time_utc = time_utc or _now_utc()
        metrics, samples, info = _jsonable(metrics), _jsonable(samples), _jsonable(info)
        d = {"id": _make_id(kind, time_utc, metrics), "kind": kind, "time_utc": time_utc,
             "software_version": __version__, "tool": self.tool.as_dict(), "note": note,
             "metrics": metrics, "samples": samples, "info": info}
        h = self._history[kind]
        w = _Where(self.path) / "results" / kind / len(h)
        entry = _parse_entry(d, kind, w, self.thresholds, full=True)
        self._check_order(h + [entry], _Where(self.path) / "results" / kind)
        h.append(entry)
        return entry

    def add_pivot(self, result: PivotResult, T_tracker_marker, *, time_utc: str | None = None,
                  note: str = "") -> CalibrationEntry:
        """Store a pivot result and its poses (N, 4, 4); refused if it fails the checks."""
        return self._add("pivot", result.as_dict(),
                         {"T_tracker_marker": np.asarray(T_tracker_marker, dtype=float)}, {},
                         time_utc, note)

    def add_hand_eye(self, result: HandEyeResult, T_robot_ee, T_tracker_marker, *,
                     time_utc: str | None = None, note: str = "") -> CalibrationEntry:
        """Store a hand-eye result and its pose pairs (N, 4, 4) each."""
        return self._add("hand_eye", result.as_dict(),
                         {"T_robot_ee": np.asarray(T_robot_ee, dtype=float),
                          "T_tracker_marker": np.asarray(T_tracker_marker, dtype=float)}, {},
                         time_utc, note)

    def add_registration(self, result: RegistrationResult, *, frame: str = "robot",
                         depends_on: Mapping[str, str | None] | None = None,
                         time_utc: str | None = None, note: str = "") -> CalibrationEntry:
        """Store a registration whose measured points are in ``frame`` (robot, tracker or
        ref). ``depends_on`` (kind → id): the calibrations the measured points were computed
        with; default: for ``robot`` the pivot and hand-eye in force, else the pivot."""
        if frame not in REGISTRATION_FRAMES:
            raise CalibrationError(f"registration frame {frame!r}: one of "
                                   f"{REGISTRATION_FRAMES}")
        if depends_on is None:
            kinds = ("pivot", "hand_eye") if frame == "robot" else ("pivot",)
            depends_on = {k: (self.current(k).id if self.current(k) else None) for k in kinds}
        samples = {"image_points_mm": result.image_points_mm,
                   "measured_points_mm": result.measured_points_mm}
        return self._add("registration", result.as_dict(), samples,
                         {"frame": frame, "depends_on": dict(depends_on)}, time_utc, note)

    def add_gravity(self, fit: GravityFit, T_robot_ee, w_ee, *, time_utc: str | None = None,
                    note: str = "") -> CalibrationEntry:
        """Store a gravity fit and its sweep: poses (N, 4, 4) and sensor wrenches (N, 6)."""
        return self._add("gravity", fit.as_dict(),
                         {"T_robot_ee": np.asarray(T_robot_ee, dtype=float),
                          "w_ee": np.asarray(w_ee, dtype=float)}, {}, time_utc, note)

    # ------------------------------------------------------------ saving
    def as_dict(self) -> dict:
        return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "setup": self.setup,
                "tool": self.tool.as_dict(), "created_utc": self.created_utc,
                "saved_utc": _now_utc(), "software_version": __version__,
                "results": {k: [e.as_dict() for e in self._history[k]] for k in KINDS}}

    def save(self) -> Path:
        """Write the file atomically (temp file + fsync + rename + folder fsync)."""
        text = json.dumps(self.as_dict(), indent=1, allow_nan=False)
        folder = self.path.parent
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=folder)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        try:
            dfd = os.open(folder, os.O_RDONLY)
        except OSError:
            return self.path  # a folder that cannot be opened (some file systems): renamed
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        return self.path
