"""The wizard's step names and states, quality checks, thresholds and settings."""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import NamedTuple

from ...jsonsafe import finite_number
from ..errors import CalibrationError
from ..gravity import GravityThresholds
from ..store import StoreThresholds, check_thresholds

STEP_NAMES = ("gravity", "hand_eye", "pivot", "registration", "verification")

#: The largest count a step setting may be given (poses per axis, samples): a sweep's plan
#: grows with their product, and an absurd count must be refused, not run out of memory.
MAX_SETTING_COUNT = 500


def replace_settings(current, changes, where: str):
    """``current`` (a settings dataclass) with ``changes`` (field → value, e.g. from a JSON
    body) applied, each checked against the field's kind: a bool stays a bool, a count an
    int in 0..``MAX_SETTING_COUNT`` (a ``seed`` any int ≥ 0), a number a finite real ≥ 0, a
    range a list of as many finite numbers (a pair ascending), a list of counts a list of
    such ints, a text a str, a nested
    settings object a mapping of its own fields. CalibrationError naming ``where.field``
    otherwise (never a value that fails later, in the step, on the UI thread)."""
    if not isinstance(changes, dict):
        raise CalibrationError(f"{where}: expected an object of settings, got {changes!r}")
    names = {f.name for f in dataclasses.fields(current)}
    out = {}
    for name, v in changes.items():
        at = f"{where}.{name}"
        if name not in names:
            raise CalibrationError(f"{at}: no such setting (settings: {', '.join(sorted(names))})")
        old = getattr(current, name)
        if dataclasses.is_dataclass(old):
            out[name] = replace_settings(old, v, at)
        elif isinstance(old, bool):
            if not isinstance(v, bool):
                raise CalibrationError(f"{at}: {v!r}: expected true or false")
            out[name] = v
        elif isinstance(old, int):
            top = 2 ** 32 - 1 if name == "seed" else MAX_SETTING_COUNT
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= top:
                raise CalibrationError(f"{at}: {v!r}: expected an integer in 0..{top}")
            out[name] = v
        elif isinstance(old, tuple) and all(isinstance(x, int) for x in old):
            if not (isinstance(v, list | tuple) and v and all(
                    isinstance(x, int) and not isinstance(x, bool)
                    and 0 <= x <= MAX_SETTING_COUNT for x in v)):
                raise CalibrationError(f"{at}: {v!r}: expected a list of integers in "
                                       f"0..{MAX_SETTING_COUNT}")
            out[name] = tuple(v)
        elif isinstance(old, tuple):  # a range (lo, hi) of floats
            ok = (isinstance(v, list | tuple) and len(v) == len(old)
                  and all(finite_number(x) is not None for x in v))
            if ok and len(v) == 2:
                ok = float(v[0]) < float(v[1])
            if not ok:
                raise CalibrationError(f"{at}: {v!r}: expected {len(old)} finite numbers"
                                       + (" in ascending order" if len(old) == 2 else ""))
            out[name] = tuple(float(x) for x in v)
        elif isinstance(old, str):
            if not isinstance(v, str):
                raise CalibrationError(f"{at}: {v!r}: expected a text")
            out[name] = v
        elif isinstance(old, float) or old is None:
            x = finite_number(v)
            if not ((v is None and old is None) or (x is not None and x >= 0.0)):
                raise CalibrationError(f"{at}: {v!r}: expected a finite number ≥ 0")
            out[name] = x
        else:  # a kind this function does not know: refuse rather than pass it unchecked
            raise CalibrationError(f"{at}: cannot be changed here")
    return dataclasses.replace(current, **out)


class StepState(enum.StrEnum):
    """Where a step is.

    ``idle``: not started (press Start). ``collecting``: gathering samples (robot moving or
    user acting). ``review``: a result that passes every threshold, waiting for accept or
    refuse. ``failed``: the solver refused or a threshold failed (cannot be accepted; retry).
    ``refused``: the operator refused it (cannot be accepted; retry). ``accepted``: stored.
    """

    IDLE = "idle"
    COLLECTING = "collecting"
    REVIEW = "review"
    FAILED = "failed"
    REFUSED = "refused"
    ACCEPTED = "accepted"


class Check(NamedTuple):
    """One quality number against its threshold: ``(value, threshold, ok)``."""

    value: object
    threshold: object
    ok: bool




#: Touches in frame ``ref``: the drill and reference marker poses must be this close in time
#: (s; one frame of a 60–335 Hz tracker, with margin).
REF_PAIR_MAX_DT_S = 0.02


@dataclass(frozen=True)
class WizardThresholds:
    """Acceptance thresholds of the wizard (defaults: docs/calibration.md and
    :class:`StoreThresholds`).

    A result in ``review`` passes all of these; the store checks its own on ``accept``.
    ``pivot_max_outlier_fraction``: the share of poses whose 3-D residual exceeds 3 × the RMS
    (the AOS outlier rule) above which the pivot is refused (the burr left the divot);
    ``registration_max_residual_mm``: largest single-fiducial residual (a wrong pin);
    ``registration_min_mirror_fre_mm``: (nearly) planar pins are refused, since a mirrored
    image would register onto them as well (:func:`.registration.planar_refusal`; 0 accepts
    them);
    ``verification_max_error_mm``: landmark distance in the image.
    """

    gravity_min_poses: int = 25
    gravity_max_heldout_rms_force_n: float = 0.1
    hand_eye_min_poses: int = 20
    hand_eye_min_rotation_spread_deg: float = 30.0
    hand_eye_max_rms_mm: float = 0.5
    hand_eye_max_rms_deg: float = 0.5
    hand_eye_max_heldout_rms_mm: float = 0.5
    hand_eye_max_heldout_rms_deg: float = 0.5
    hand_eye_refuse_flagged: bool = True
    pivot_min_poses: int = 50
    pivot_max_rms_3d_mm: float = 0.5
    pivot_min_spread_deg: float = 15.0
    pivot_max_outlier_fraction: float = 0.02
    registration_max_fre_mm: float = 1.0
    registration_max_residual_mm: float = 1.0
    registration_max_tre_mm: float = 1.0
    registration_min_mirror_fre_mm: float = 2.0
    verification_max_error_mm: float = 1.0

    def __post_init__(self) -> None:
        check_thresholds(self)

    @classmethod
    def from_store(cls, st: StoreThresholds, **overrides) -> WizardThresholds:
        """The store's limits where it has one (so review ⇒ the store accepts), else ours."""
        shared = {f.name for f in dataclasses.fields(st)}
        base = {f.name: getattr(st, f.name) for f in dataclasses.fields(cls)
                if f.name in shared}
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class MotionSettings:
    """How a robot-driven step moves and settles.

    ``command``: how each planned pose is commanded: ``"move_cp"`` (default; the REMS exposes
    ``move_cp``, and its own inverse kinematics and speed apply) or ``"move_jp"`` (the
    planned joints). A ``move_cp`` goal is the planned pose *relative to where the robot
    measures itself at the start*, ``measured_cp_start @ inv(FK(q_start)) @ FK(q_i)``, so an
    approximate kinematic model only shapes the small relative motions, and the start is
    refused when the model's flange pose for the measured joints is further than
    ``model_tol_mm`` / ``model_tol_deg`` from ``measured_cp`` (a wrong model or unit). Arrival
    is checked on the measured flange pose for ``move_cp`` (``at_target_tol_mm`` and
    ``at_target_tol_rad`` as an angle), on the joints for ``move_jp``.
    ``speed``: ``move_jp`` speed (fraction of each joint's velocity limit); ``speed_mm_s``:
    ``move_cp``'s tip speed (a robot may impose its own). Settled: not busy
    and the measured pose within ``settle_tol_mm``/``settle_tol_deg`` of its mean for
    ``settle_s``. Then samples are averaged for ``average_s`` (the pose must stay still).
    ``pose_timeout_s``: give up on a pose (skip it, say so) after this long at it.
    ``at_target_tol_mm``/``at_target_tol_rad``: the joints must reach the plan's pose to this
    (else the move is re-issued, at most ``max_reissue`` times). ``return_to_start``: move
    back to where the step started when done.
    """

    command: str = "move_cp"
    speed: float = 0.3
    speed_mm_s: float = 20.0
    model_tol_mm: float = 5.0
    model_tol_deg: float = 3.0
    settle_s: float = 0.2
    settle_tol_mm: float = 0.01
    settle_tol_deg: float = 0.01
    average_s: float = 0.1
    pose_timeout_s: float = 10.0
    at_target_tol_mm: float = 0.05
    at_target_tol_rad: float = 1e-3
    max_reissue: int = 3
    return_to_start: bool = True

    def __post_init__(self) -> None:
        if self.command not in ("move_cp", "move_jp"):
            raise CalibrationError(f"MotionSettings.command {self.command!r}: move_cp or "
                                   "move_jp")
        if not (math.isfinite(self.speed_mm_s) and self.speed_mm_s > 0):
            raise CalibrationError(f"MotionSettings.speed_mm_s {self.speed_mm_s!r}: > 0")


@dataclass(frozen=True)
class GravitySweepSettings:
    """The gravity sweep: a ``n_roll × n_tilt`` grid over the box (rad), at the carriage
    position where the step starts; ``fit``: :class:`GravityThresholds` for the fit."""

    roll_range_rad: tuple[float, float] = (-0.6, 0.6)
    tilt_range_rad: tuple[float, float] = (-0.5, 0.5)
    n_roll: int = 6
    n_tilt: int = 6
    motion: MotionSettings = field(default_factory=MotionSettings)
    fit: GravityThresholds = field(default_factory=GravityThresholds)


@dataclass(frozen=True)
class HandEyePlanSettings:
    """The hand-eye plan: a ``n_roll × n_tilt`` grid of ±``roll_deg`` × ±``tilt_deg``
    (serpentine order) about the start orientation, each with carriage offsets drawn
    uniformly in ±``translate_mm`` (seeded). ``min_tracker_samples``: valid marker poses
    needed at each pose."""

    roll_deg: float = 35.0
    tilt_deg: float = 35.0
    n_roll: int = 5
    n_tilt: int = 5
    translate_mm: float = 15.0
    seed: int = 0
    min_tracker_samples: int = 10
    motion: MotionSettings = field(default_factory=lambda: MotionSettings(average_s=0.15))


@dataclass(frozen=True)
class PivotSettings:
    """Pivot auto-collection: keep a sample when the marker rotated ≥ ``min_rotation_deg`` or
    moved ≥ ``min_move_mm`` since the last kept one; done at ≥ ``target_samples`` with an
    orientation spread ≥ ``target_spread_deg`` (from the first sample) and ≥
    ``min_axis_spread_deg`` (±, about the second principal axis: a cone, not a fan), or at
    ``max_samples``. ``method``/``n_bootstrap``/``seed``: :func:`calibrate_pivot`'s."""

    min_rotation_deg: float = 1.0
    min_move_mm: float = 2.0
    target_samples: int = 150
    target_spread_deg: float = 30.0
    min_axis_spread_deg: float = 8.0
    max_samples: int = 400
    method: str = "aos"
    n_bootstrap: int = 200
    seed: int = 0
    live_every: int = 10


@dataclass(frozen=True)
class TouchSettings:
    """Touch recording: the burr centre is recorded when the robot's flange has stayed within
    ``still_tol_mm`` / ``still_tol_deg`` for ``still_s`` (the mean burr centre over that time
    is the point), after the burr has moved ≥ ``rearm_mm`` from where it was at the start and
    from every point already recorded. ``frame``: ``robot`` (FK ∘ hand-eye ∘ pivot),
    ``tracker`` (marker pose ∘ pivot) or ``ref`` (the anatomy's reference marker:
    ``inv(T_tracker_ref) ∘ T_tracker_marker ∘ pivot``; the loop then follows that
    marker live, so the fixture moves with the anatomy). ``unordered``: touch the pins in
    any order and pair them by :func:`.registration.match_unordered`. ``fle_mm``: FLE for
    the predicted TRE (``None``: estimated from the FRE, and said so)."""

    still_s: float = 0.3
    still_tol_mm: float = 0.05
    still_tol_deg: float = 0.05
    rearm_mm: float = 3.0
    frame: str = "robot"
    unordered: bool = False
    fle_mm: float | None = None


@dataclass(frozen=True)
class WizardSettings:
    gravity: GravitySweepSettings = field(default_factory=GravitySweepSettings)
    hand_eye: HandEyePlanSettings = field(default_factory=HandEyePlanSettings)
    pivot: PivotSettings = field(default_factory=PivotSettings)
    registration: TouchSettings = field(default_factory=TouchSettings)
    verification: TouchSettings = field(default_factory=TouchSettings)
