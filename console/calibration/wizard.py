"""The guided calibration wizard: a UI-agnostic state machine (issue 5 §4; DESIGN §8, §9).

The wizard walks the operator through the calibration chain, in order:

1. ``gravity`` — a hands-off sweep: the robot moves (``move_cp`` to the flange pose of each
   planned joint pose, or ``move_jp``: :class:`MotionSettings`) through a grid of
   orientations (:func:`.gravity.plan_sweep`), waits at each until it has *settled* (not busy,
   measured pose still for ``settle_s``), averages the force sensor for ``average_s`` and fits
   :func:`.gravity.fit_gravity`.
2. ``hand_eye`` — a robot-driven pose plan (a roll × tilt grid of ±``roll_deg``/±``tilt_deg``
   with carriage offsets; DESIGN §8 asks ≥ 20 settled poses and ≥ ±30° about two axes, which
   the REMS roll (±90°) and tilt (−60…+55°) ranges allow); at each settled pose the tracker's
   drill-marker pose and the robot's ``measured_cp`` are averaged; then
   :func:`.handeye.calibrate_hand_eye`.
3. ``pivot`` — the user pivots the burr in a divot; a tracker sample is kept only when the
   marker rotated ≥ ``min_rotation_deg`` or moved ≥ ``min_move_mm`` since the last kept one;
   live orientation coverage and AOS residual; collection stops when the coverage targets are
   met (or at ``finish()``); then :func:`.pivot.calibrate_pivot`.
4. ``registration`` — the user touches each pin (fiducial) in turn with the burr; the burr
   centre (robot frame: ``measured_cp @ p_ee_tip``, or tracker frame: ``T_tracker_marker @
   p_marker_tip``, from the calibrations in force) is recorded when it has been still for
   ``still_s``; live residuals from 3 pins on; optional unordered matching; then
   :func:`.registration.register_points` with the image fiducials and the targets (predicted
   TRE at the anatomy centroids).
5. ``verification`` — the user touches a landmark; its burr centre mapped to the image
   (``T_image_robot @ p_robot_tip``) must lie within ``verification_max_error_mm`` of the
   landmark's image position. Only after this passes (and is accepted) is
   :attr:`CalibrationWizard.fixture_allowed` true.

No viser, no threads, no clock of its own: the console's UI thread (or a test) calls
:meth:`CalibrationWizard.step` periodically (every robot sample in a test, ≈ 30–100 Hz in the
console); time comes from the readings (``t_s``) and from ``step(now_s)``. Solving runs
inside the ``step`` that completes a collection (hand-eye ≈ 1.6 s with its held-out refits)
unless the wizard has a ``solver`` (a :class:`concurrent.futures.Executor`, e.g.
:func:`.solver.make_process_solver`'s process pool): then that ``step`` submits the solve and
returns at once, the step stays ``collecting`` with :attr:`WizardStep.solving` true (its
instruction says "solving…"), and each later ``step`` polls the future; the result, or the
solver's :class:`CalibrationError`, is judged exactly as inline. ``refuse``, ``retry`` and
``restart_from`` while solving drop the solve (cancelled if not yet running; a running one's
result is discarded). ``finish`` and ``undo`` are refused while solving.

Each step (:class:`WizardStep`) has a ``state`` (:class:`StepState`), an ``instruction``
(what to do now), ``progress`` (0..1) and ``counts``, ``quality`` (``{metric: Check(value,
threshold, ok)}``, metric names exactly as the solvers name them), ``problems`` (why it is
refused), ``live`` numbers while collecting, and the actions ``start()``, ``accept()``,
``refuse()``, ``retry(**settings)``, ``finish()`` (pivot: stop collecting now), ``undo()``
(registration: drop the last pin). ``accept()`` raises :class:`CalibrationError` unless the
step is in ``review`` (a result that passed every threshold): a refused or failing result can
never be applied. An accepted result goes into the :class:`~.store.CalibrationStore`
(``add_*`` then ``save``); the store's own checks apply too.

Safety: a robot-driven step moves the robot only after ``start()`` (an operator action), only
while the robot is ENABLED (it waits otherwise and re-issues the interrupted move once
enabled again), and ``refuse()`` during a sweep stops it (a move to the measured pose).
Invalid samples (tracker ``ok`` false, wrench invalid or saturated) are dropped, never averaged;
a pose that yields too few valid samples within ``pose_timeout_s`` is skipped and said so.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..frames import apply, invert_rigid, relative_rotation_angle
from ..robots import kinematics as kin
from ..robots.base import OperatingState
from .errors import CalibrationError
from .gravity import GravityThresholds, fit_gravity, plan_sweep
from .handeye import HandEyeThresholds, calibrate_hand_eye, check_pose_diversity
from .pivot import calibrate_pivot, pivot_aos, pivot_residuals
from .registration import planar_refusal, register_points, rigid_fit
from .store import CalibrationSet, CalibrationStore, StoreThresholds, check_thresholds

__all__ = [
    "STEP_NAMES",
    "CalibrationWizard",
    "Check",
    "GravityStep",
    "GravitySweepSettings",
    "HandEyePlanSettings",
    "HandEyeStep",
    "MotionSettings",
    "PivotSettings",
    "PivotStep",
    "RegistrationStep",
    "StepState",
    "TouchSettings",
    "VerificationStep",
    "WizardSettings",
    "WizardStep",
    "WizardThresholds",
    "plan_hand_eye",
]

STEP_NAMES = ("gravity", "hand_eye", "pivot", "registration", "verification")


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


# --------------------------------------------------------------------------- settings


#: Touches in frame ``ref``: the drill and reference marker poses must be this close in time
#: (s; one frame of a 60–335 Hz tracker, with margin).
REF_PAIR_MAX_DT_S = 0.02


@dataclass(frozen=True)
class WizardThresholds:
    """Acceptance thresholds of the wizard (defaults: DESIGN §8 and :class:`StoreThresholds`).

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


# --------------------------------------------------------------------------- helpers


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (deg) of ``R1ᵀ R2`` (no validation; accurate near 0)."""
    return math.degrees(relative_rotation_angle(R1, R2))


def _mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Mean of rigid transforms: mean translation, chordal-mean rotation (nearest the sum)."""
    T = np.asarray(Ts, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = T[:, :3, 3].mean(axis=0)
    return out


def _num(v):
    """JSON-ready value: numpy → Python, non-finite → None."""
    if isinstance(v, np.ndarray):
        return [_num(x) for x in v.tolist()]
    if isinstance(v, list | tuple):
        return [_num(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _num(x) for k, x in v.items()}
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        v = float(v)
        return v if math.isfinite(v) else None
    return v


def plan_hand_eye(q_start, settings: HandEyePlanSettings, geometry: kin.RemsGeometry
                  ) -> np.ndarray:
    """Joint targets (N, 5) of the hand-eye pose plan about ``q_start`` (5,).

    Roll and tilt on a serpentine ``n_roll × n_tilt`` grid of ±``roll_deg`` × ±``tilt_deg``
    about the start orientation, clipped to the joint limits (so the REMS ranges bound the
    diversity: the quality numbers show what was reached); carriages at the start plus seeded
    offsets in ±``translate_mm``, clipped likewise.
    """
    s = settings
    if s.n_roll < 2 or s.n_tilt < 2:
        raise CalibrationError("hand-eye plan: n_roll and n_tilt must be ≥ 2")
    q0 = np.asarray(q_start, dtype=np.float64).reshape(5)
    lo, hi = geometry.limits()
    rolls = q0[3] + np.radians(np.linspace(-s.roll_deg, s.roll_deg, s.n_roll))
    tilts = q0[4] + np.radians(np.linspace(-s.tilt_deg, s.tilt_deg, s.n_tilt))
    rt = plan_sweep((rolls[0], rolls[-1]), (tilts[0], tilts[-1]), s.n_roll, s.n_tilt)
    rng = np.random.default_rng(s.seed)
    q = np.empty((len(rt), 5))
    q[:, :3] = q0[:3] + rng.uniform(-s.translate_mm, s.translate_mm, (len(rt), 3))
    q[:, 3:] = rt
    return np.clip(q, lo + 1e-9, hi - 1e-9)


# --------------------------------------------------------------------------- the step base


class WizardStep:
    """One step of the wizard (see the module docstring for the contract).

    Read by a UI: ``name``, ``title``, ``state``, ``instruction``, ``progress``, ``counts``,
    ``quality``, ``problems``, ``live``, ``result``; :meth:`as_dict` for all of them at once.
    """

    name = "step"
    title = "Step"

    def __init__(self, wizard: CalibrationWizard, settings) -> None:
        self.wizard = wizard
        self.settings = settings
        self.state = StepState.IDLE
        self.quality: dict[str, Check] = {}
        self.problems: list[str] = []
        self.live: dict = {}
        self.result = None
        self._pending: _PendingSolve | None = None
        self._reset()

    # ------------------------------------------------------------ for subclasses
    def _reset(self) -> None:
        """Clear the samples (start of a collection)."""

    def _begin(self, now: float) -> None:
        """Start collecting (after _reset)."""

    def _update(self, now: float) -> None:
        """One tick while collecting."""

    def _stop(self) -> None:
        """Stop whatever moves (refuse during collection)."""

    def _apply(self) -> None:
        """Put the reviewed result into the store (accept)."""

    def _collecting_instruction(self) -> str:
        return "Collecting…"

    def _idle_instruction(self) -> str:
        return f"{self.title}: press Start."

    def _progress(self) -> tuple[float, dict]:
        return 0.0, {}

    # ------------------------------------------------------------ the contract
    @property
    def solving(self) -> bool:
        """True while the step's solve runs in the wizard's ``solver`` (state collecting)."""
        return self._pending is not None

    @property
    def instruction(self) -> str:
        st = self.state
        if st is StepState.IDLE:
            return self._idle_instruction()
        if st is StepState.COLLECTING and self._pending is not None:
            return (f"{self.title}: solving… (collection done: {self._pending.what}; the "
                    "result follows)")
        if st is StepState.COLLECTING:
            return self._collecting_instruction()
        if st is StepState.REVIEW:
            return (f"{self.title}: the result passes every threshold. Check the numbers, "
                    "then Accept or Refuse.")
        if st is StepState.FAILED:
            return (f"{self.title} refused: {'; '.join(self.problems)}. It cannot be applied; "
                    "Retry.")
        if st is StepState.REFUSED:
            return f"{self.title} refused by the operator. Retry to collect again."
        return f"{self.title}: accepted and saved."

    @property
    def progress(self) -> float:
        if self.state in (StepState.REVIEW, StepState.ACCEPTED):
            return 1.0
        return float(min(max(self._progress()[0], 0.0), 1.0))

    @property
    def counts(self) -> dict:
        counts = self._progress()[1]
        return {**counts, "solving": True} if self._pending is not None else counts

    @property
    def can_accept(self) -> bool:
        return self.state is StepState.REVIEW

    def start(self) -> None:
        """Begin collecting (robot-driven steps start moving the robot)."""
        if self.state is not StepState.IDLE:
            raise CalibrationError(f"{self.title}: start() needs the idle state, it is "
                                   f"{self.state.value}")
        self._go(self.wizard._now())

    def _go(self, now: float) -> None:
        self._drop_solve()
        self.quality, self.problems, self.live, self.result = {}, [], {}, None
        self._reset()
        self.state = StepState.COLLECTING
        self._begin(now)

    def update(self, now: float) -> None:
        if self.state is not StepState.COLLECTING:
            return
        if self._pending is not None:
            self._poll_solve()
        else:
            self._update(now)

    def accept(self) -> None:
        """Apply the result (store add + save). Raises CalibrationError unless in review."""
        if self.state is not StepState.REVIEW:
            why = "; ".join(self.problems) if self.problems else self.state.value
            raise CalibrationError(f"{self.title}: cannot accept a result that is not in "
                                   f"review ({self.state.value}: {why})")
        try:
            self._apply()
        except CalibrationError as exc:
            self.problems.append(f"the store refused it: {exc}")
            self.state = StepState.FAILED
            raise
        except OSError as exc:
            self.problems.append(f"could not save the calibration file: {exc}")
            self.state = StepState.FAILED
            raise CalibrationError(f"{self.title}: could not save: {exc}") from exc
        self.state = StepState.ACCEPTED
        self.wizard._advance()

    def refuse(self, reason: str = "") -> None:
        """Refuse the result (or abort the collection; a sweep stops the robot)."""
        if self.state is StepState.ACCEPTED:
            raise CalibrationError(f"{self.title}: already accepted; use restart_from()")
        if self.state is StepState.COLLECTING:
            self._stop()
        self._drop_solve()
        self.problems.append("refused by the operator" + (f": {reason}" if reason else ""))
        self.state = StepState.REFUSED

    def retry(self, **settings) -> None:
        """Collect again from scratch, optionally with changed settings (field=value of
        this step's settings dataclass)."""
        if self.state is StepState.ACCEPTED:
            raise CalibrationError(f"{self.title}: already accepted; use restart_from()")
        if self.state is StepState.COLLECTING:
            self._stop()
        if settings:
            try:
                self.settings = dataclasses.replace(self.settings, **settings)
            except TypeError as exc:
                raise CalibrationError(f"{self.title}: retry: {exc}") from None
        self._go(self.wizard._now())

    def reset(self) -> None:
        """Back to idle (restart_from)."""
        if self.state is StepState.COLLECTING:
            self._stop()
        self._drop_solve()
        self.state = StepState.IDLE
        self.quality, self.problems, self.live, self.result = {}, [], {}, None
        self._reset()

    # ------------------------------------------------------------ solving
    def _run_solve(self, what: str, fn: Callable, args: tuple, kwargs: dict,
                   done: Callable) -> None:
        """Solve ``fn(*args, **kwargs)`` and call ``done(result, None)``, or ``done(None,
        error)`` when the solver refuses (:class:`CalibrationError`). Without a ``solver``:
        now, inline. With one: ``fn`` (a module-level function) and its arguments (picklable)
        are submitted and the step polls the future on each ``update``. Any other error from
        the solver fails the step (it can never be accepted) and is raised from that call."""
        solver = self.wizard.solver
        if solver is None:
            self._finish_solve(done, lambda: fn(*args, **kwargs))
            return
        try:
            fut = solver.submit(fn, *args, **kwargs)
        except Exception as exc:  # a shut-down or broken pool
            self._judge({}, [f"the solver could not start: {type(exc).__name__}: {exc}"])
            return
        self._pending = _PendingSolve(fut, done, what)

    def _poll_solve(self) -> None:
        p = self._pending
        if not p.future.done():
            return
        self._pending = None
        self._finish_solve(p.done, p.future.result)

    def _finish_solve(self, done: Callable, get: Callable) -> None:
        try:
            res = get()
        except CalibrationError as exc:
            done(None, exc)
            return
        except concurrent.futures.CancelledError:
            self._judge({}, ["the solve was cancelled"])
            return
        except Exception as exc:
            self._judge({}, [f"the solver failed: {type(exc).__name__}: {exc}"])
            raise
        done(res, None)

    def _drop_solve(self) -> None:
        """Forget a pending solve (cancelled if it has not started; a running one's result
        is never looked at)."""
        p, self._pending = self._pending, None
        if p is not None:
            p.future.cancel()

    def _refuse_while_solving(self, action: str) -> None:
        if self._pending is not None:
            raise CalibrationError(f"{self.title}: {action}() while solving: wait for the "
                                   "result (or refuse)")

    def finish(self) -> None:
        raise CalibrationError(f"{self.title}: finish() is not available for this step")

    def undo(self) -> None:
        raise CalibrationError(f"{self.title}: undo() is not available for this step")

    # ------------------------------------------------------------ judging
    def _judge(self, quality: dict[str, Check], problems: list[str]) -> None:
        """Set quality, problems and the state (review only when everything passes)."""
        self.quality = quality
        for k, c in quality.items():
            if not c.ok:
                problems.append(f"{k} {_fmt(c.value)} fails its threshold {_fmt(c.threshold)}")
        self.problems = problems
        self.state = StepState.FAILED if problems else StepState.REVIEW

    def as_dict(self) -> dict:
        """Everything a panel shows, JSON-ready."""
        p, counts = self.progress, self.counts
        return {"name": self.name, "title": self.title, "state": self.state.value,
                "instruction": self.instruction, "progress": p, "counts": _num(counts),
                "quality": {k: {"value": _num(c.value), "threshold": _num(c.threshold),
                                "ok": bool(c.ok)} for k, c in self.quality.items()},
                "problems": list(self.problems), "live": _num(self.live),
                "can_accept": self.can_accept, "solving": self.solving}


class _PendingSolve(NamedTuple):
    future: concurrent.futures.Future
    done: Callable
    what: str


def _fmt(v) -> str:
    if isinstance(v, float | np.floating):
        return f"{float(v):.4g}"
    return str(v)


def _le(value, limit) -> Check:
    return Check(float(value), float(limit), bool(math.isfinite(value) and value <= limit))


def _ge(value, limit) -> Check:
    return Check(float(value), float(limit), bool(math.isfinite(value) and value >= limit))


# --------------------------------------------------------------------------- robot sweeps


class _SweepStep(WizardStep):
    """Move through a plan of joint targets; settle and average samples at each."""

    def _reset(self) -> None:
        self._plan_q: np.ndarray = np.zeros((0, 5))
        self._i = 0
        self._phase = "wait_idle"
        self._phase_t = 0.0
        self._pose_t0 = 0.0
        self._reissued = 0
        self._window: deque = deque()
        self._ref_T: np.ndarray | None = None
        self._q_start: np.ndarray | None = None
        self._T_correction = np.eye(4)  # measured_cp_start @ inv(FK(q_start)) (move_cp)
        self._skipped: list[str] = []
        self._waiting_enable = False
        self._last_cp_t = -math.inf
        self._invalid = ""

    @property
    def motion(self) -> MotionSettings:
        return self.settings.motion

    def _make_plan(self, q_start: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _begin(self, now: float) -> None:
        self._phase, self._phase_t = "wait_idle", now

    def _plan_from_here(self) -> bool:
        """Plan about where the robot is now (it has stopped); False if it cannot."""
        robot = self.wizard.robot
        js = robot.measured_js()
        self._q_start = np.array(js.position, dtype=np.float64)
        try:
            self._plan_q = self._make_plan(self._q_start)
        except (CalibrationError, ValueError) as exc:
            self._judge({}, [f"cannot plan the poses: {exc}"])
            return False
        if self.motion.command == "move_cp":
            cp = robot.measured_cp()
            if not cp.ok or not np.isfinite(self._q_start).all():
                self._judge({}, ["no valid measured pose and joints to plan from"])
                return False
            T_model = kin.forward(self._q_start, self.wizard.geometry)
            T_meas = np.array(cp.T)
            d = float(np.linalg.norm(T_model[:3, 3] - T_meas[:3, 3]))
            a = _angle_deg(T_model[:3, :3], T_meas[:3, :3])
            if d > self.motion.model_tol_mm or a > self.motion.model_tol_deg:
                self._judge({}, [
                    f"the kinematic model puts the flange {d:.2f} mm / {a:.2f}° from where the "
                    f"robot measures it (limit {self.motion.model_tol_mm:g} mm / "
                    f"{self.motion.model_tol_deg:g}°): its poses cannot be trusted; check the "
                    "robot geometry and units"])
                return False
            # Goals relative to the measured start: T_goal = T_meas @ inv(T_model) @ FK(q).
            self._T_correction = T_meas @ invert_rigid(T_model)
        if not len(self._plan_q):
            self._judge({}, ["the pose plan is empty"])
            return False
        return True

    # per-pose samples (subclasses)
    def _begin_samples(self) -> None: ...
    def _take_sample(self, now: float, T_robot_ee: np.ndarray) -> None: ...
    def _samples_ready(self) -> bool: return True
    def _finish_pose(self) -> None: ...
    def _solve(self) -> None: ...

    def _stop(self) -> None:
        robot = self.wizard.robot
        try:
            if robot.operating_state().is_busy:
                if self.motion.command == "move_cp":
                    robot.move_cp(np.array(robot.measured_cp().T), self.motion.speed_mm_s)
                else:
                    robot.move_jp(np.array(robot.measured_js().position), speed=1.0)
        except ValueError:
            pass

    def _goal_T(self, q: np.ndarray) -> np.ndarray:
        """The ``move_cp`` goal (flange, robot frame) of planned joints ``q``."""
        return self._T_correction @ kin.forward(q, self.wizard.geometry)

    def _move(self, q: np.ndarray) -> None:
        if self.motion.command == "move_cp":
            self.wizard.robot.move_cp(self._goal_T(q), self.motion.speed_mm_s)
        else:
            self.wizard.robot.move_jp(q, speed=self.motion.speed)

    def _arrival_error(self, goal_q: np.ndarray) -> tuple[bool, str]:
        """Whether the robot reached the planned pose ``goal_q``, and the error in words."""
        m, robot = self.motion, self.wizard.robot
        if m.command == "move_cp":
            T = np.asarray(robot.measured_cp().T)
            G = self._goal_T(goal_q)
            d = float(np.linalg.norm(T[:3, 3] - G[:3, 3]))
            a = relative_rotation_angle(T[:3, :3], G[:3, :3])
            return (d <= m.at_target_tol_mm and a <= m.at_target_tol_rad,
                    f"pose error {d:.3g} mm / {math.degrees(a):.3g}°")
        dq = np.abs(np.asarray(robot.measured_js().position) - goal_q)
        return (dq[:3].max() <= m.at_target_tol_mm and dq[3:].max() <= m.at_target_tol_rad,
                f"joint error {dq.max():.3g}")

    def _update(self, now: float) -> None:
        robot = self.wizard.robot
        rep = robot.operating_state()
        if rep.state is not OperatingState.ENABLED:
            self._waiting_enable = True
            self._pose_t0 = now  # the pose timeout does not run while disabled
            return
        if self._waiting_enable:
            self._waiting_enable = False
            if self._phase in ("settling", "averaging", "moving"):
                self._phase = "moving"  # an interrupted move is checked and re-issued
        m = self.motion
        if self._phase == "wait_idle":
            if not rep.is_busy and self._plan_from_here():
                self._start_pose(now)
            return
        if self._phase == "moving":
            if rep.is_busy:
                return
            goal = self._plan_q[self._i]
            arrived, error = self._arrival_error(goal)
            if not arrived:
                if self._reissued >= m.max_reissue:
                    self._skip(f"pose {self._i + 1} not reached ({error})", now)
                    return
                self._reissued += 1
                self._move(goal)
                return
            self._phase, self._phase_t = "settling", now
            self._pose_t0 = now  # the timeout counts from arrival (moves may be long)
            self._window.clear()
            return
        if now - self._pose_t0 > m.pose_timeout_s:
            why = f" (last invalid sample: {self._invalid})" if self._invalid else ""
            self._skip(f"pose {self._i + 1}: no settled, valid samples within "
                       f"{m.pose_timeout_s:g} s{why}", now)
            return
        cp = robot.measured_cp()
        if not cp.ok or cp.t_s <= self._last_cp_t:
            return
        self._last_cp_t = cp.t_s
        T = np.array(cp.T)
        if self._phase == "settling":
            self._window.append((cp.t_s, T))
            # Keep the shortest window that still spans settle_s.
            while len(self._window) > 1 and cp.t_s - self._window[1][0] >= m.settle_s:
                self._window.popleft()
            t0 = self._window[0][0]
            if cp.t_s - t0 >= m.settle_s and self._still(
                    [w[1] for w in self._window], T):
                self._phase, self._phase_t = "averaging", cp.t_s
                self._ref_T = T
                self._begin_samples()
            return
        # averaging
        if not self._still([T], self._ref_T):
            self._phase = "settling"  # it moved: settle again
            self._window.clear()
            return
        self._take_sample(now, T)
        if cp.t_s - self._phase_t >= m.average_s and self._samples_ready():
            self._finish_pose()
            self._next_pose(now)

    def _still(self, Ts, T_ref) -> bool:
        m = self.motion
        for T in Ts:
            if np.linalg.norm(T[:3, 3] - T_ref[:3, 3]) > m.settle_tol_mm:
                return False
            if _angle_deg(T[:3, :3], T_ref[:3, :3]) > m.settle_tol_deg:
                return False
        return True

    def _start_pose(self, now: float) -> None:
        self._pose_t0 = now
        self._reissued = 0
        self._phase, self._phase_t = "moving", now
        self._move(self._plan_q[self._i])

    def _skip(self, why: str, now: float) -> None:
        self._skipped.append(why)
        self._next_pose(now)

    def _next_pose(self, now: float) -> None:
        self._i += 1
        if self._i < len(self._plan_q):
            self._start_pose(now)
            return
        if self.motion.return_to_start and self._q_start is not None:
            try:
                self._move(self._q_start)
            except ValueError:
                pass
        self._phase = "done"
        self._solve()

    def _progress(self) -> tuple[float, dict]:
        n = len(self._plan_q)
        done = min(self._i, n)
        return (done / n if n else 0.0), {"poses": (done, n), "skipped": len(self._skipped)}

    def _collecting_instruction(self) -> str:
        n = len(self._plan_q)
        if self._waiting_enable:
            return (f"{self.title}: the robot is not enabled. Enable it (REMS GUI) to "
                    "continue; it resumes the interrupted move.")
        what = {"wait_idle": "waiting for the robot to stop", "moving": "moving",
                "settling": "settling", "averaging": self._averaging_what,
                "done": "solving"}.get(self._phase, self._phase)
        return (f"{self.title} — hands off the drill, keep the workspace clear: pose "
                f"{min(self._i + 1, n)}/{n}, {what}.")

    _averaging_what = "averaging"


class GravityStep(_SweepStep):
    """Step 1: the hands-off gravity sweep and :func:`fit_gravity`."""

    name = "gravity"
    title = "Gravity sweep"
    _averaging_what = "averaging the force sensor"

    def _reset(self) -> None:
        super()._reset()
        self._T: list[np.ndarray] = []
        self._W: list[np.ndarray] = []
        self._acc: list[np.ndarray] = []
        self._accT: list[np.ndarray] = []
        self._last_cf_t = -math.inf

    def _idle_instruction(self) -> str:
        s = self.settings
        return (f"{self.title}: take your hands off the drill and clear the workspace, then "
                f"press Start. The robot moves through {s.n_roll * s.n_tilt} orientations "
                f"(roll {math.degrees(s.roll_range_rad[0]):.0f}…"
                f"{math.degrees(s.roll_range_rad[1]):.0f}°, tilt "
                f"{math.degrees(s.tilt_range_rad[0]):.0f}…"
                f"{math.degrees(s.tilt_range_rad[1]):.0f}°) and reads the force sensor.")

    def _make_plan(self, q_start: np.ndarray) -> np.ndarray:
        s = self.settings
        geom = self.wizard.geometry
        rt = plan_sweep(s.roll_range_rad, s.tilt_range_rad, s.n_roll, s.n_tilt)
        q = np.empty((len(rt), 5))
        q[:, :3] = q_start[:3]
        q[:, 3:] = rt
        bad = [i for i in range(len(q)) if not kin.within_limits(q[i], geom)]
        if bad:
            raise CalibrationError(f"sweep pose {bad[0] + 1} (roll {q[bad[0], 3]:.3f}, tilt "
                                   f"{q[bad[0], 4]:.3f} rad) is outside the joint limits")
        return q

    def _begin_samples(self) -> None:
        self._acc, self._accT = [], []

    def _take_sample(self, now: float, T_robot_ee: np.ndarray) -> None:
        cf = self.wizard.robot.measured_cf()
        if cf.t_s <= self._last_cf_t:
            return
        self._last_cf_t = cf.t_s
        if cf.ok:  # invalid / saturated: dropped, never averaged
            self._acc.append(np.array(cf.wrench))
            self._accT.append(T_robot_ee)
        else:
            self._invalid = "force sensor " + ("saturated" if cf.saturated else "invalid")

    def _samples_ready(self) -> bool:
        return len(self._acc) >= 5

    def _finish_pose(self) -> None:
        self._T.append(_mean_pose(self._accT))
        self._W.append(np.mean(self._acc, axis=0))

    def _solve(self) -> None:
        th = self.wizard.thresholds
        problems = list(self._skipped)
        n = len(self._T)
        fit_th = dataclasses.replace(self.settings.fit, min_poses=min(
            self.settings.fit.min_poses, th.gravity_min_poses))
        quality = {"n_poses": Check(n, th.gravity_min_poses, n >= th.gravity_min_poses)}
        self._run_solve(f"{n} poses", fit_gravity,
                        (np.array(self._T).reshape(-1, 4, 4),
                         np.array(self._W).reshape(-1, 6), fit_th), {},
                        lambda fit, exc: self._solved(fit, exc, quality, problems))

    def _solved(self, fit, exc, quality: dict, problems: list[str]) -> None:
        th = self.wizard.thresholds
        if exc is not None:
            self._judge(quality, problems + [str(exc)])
            return
        self.result = fit
        quality["heldout_rms_force_n"] = _le(fit.heldout_rms_force_n,
                                             th.gravity_max_heldout_rms_force_n)
        quality["flags"] = Check(len(fit.flags), 0, not fit.flags)
        self.live = {"mass_kg": fit.mass_kg, "degree": fit.degree,
                     "rms_force_n": fit.rms_force_n,
                     "heldout_rms_moment_nmm": fit.heldout_rms_moment_nmm}
        self._judge(quality, problems + list(fit.flags))

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_gravity(self.result, np.array(self._T), np.array(self._W))
        st.save()


class HandEyeStep(_SweepStep):
    """Step 2: the robot-driven hand-eye plan and :func:`calibrate_hand_eye`."""

    name = "hand_eye"
    title = "Hand-eye"
    _averaging_what = "averaging tracker and robot poses"

    def _reset(self) -> None:
        super()._reset()
        self._A: list[np.ndarray] = []
        self._B: list[np.ndarray] = []
        self._accA: list[np.ndarray] = []
        self._accB: list[np.ndarray] = []
        self._last_tr_t = -math.inf

    def _idle_instruction(self) -> str:
        s = self.settings
        return (f"{self.title}: make sure the tracker sees the drill marker, take your hands "
                f"off the drill, then press Start. The robot moves through "
                f"{s.n_roll * s.n_tilt} poses (roll ±{s.roll_deg:g}°, tilt ±{s.tilt_deg:g}°).")

    def _make_plan(self, q_start: np.ndarray) -> np.ndarray:
        return plan_hand_eye(q_start, self.settings, self.wizard.geometry)

    def _begin_samples(self) -> None:
        self._accA, self._accB = [], []

    def _take_sample(self, now: float, T_robot_ee: np.ndarray) -> None:
        p = self.wizard.tracker.pose(self.wizard.drill_marker)
        if not p.ok:
            self._invalid = f"drill marker {p.status}"
            return
        if p.t_s <= self._last_tr_t:
            return
        self._last_tr_t = p.t_s
        self._accA.append(T_robot_ee)
        self._accB.append(np.array(p.T_tracker_marker))

    def _samples_ready(self) -> bool:
        return len(self._accB) >= self.settings.min_tracker_samples

    def _finish_pose(self) -> None:
        self._A.append(_mean_pose(self._accA))
        self._B.append(_mean_pose(self._accB))

    def _solve(self) -> None:
        th = self.wizard.thresholds
        problems = list(self._skipped)
        A = np.array(self._A).reshape(-1, 4, 4)
        B = np.array(self._B).reshape(-1, 4, 4)
        he_th = HandEyeThresholds(min_poses=max(3, th.hand_eye_min_poses),
                                  min_rotation_spread_deg=th.hand_eye_min_rotation_spread_deg)
        div = check_pose_diversity(A, he_th) if len(A) else None
        spread = div.rotation_spread_deg[1] if div else 0.0
        quality = {"n_poses": Check(len(A), th.hand_eye_min_poses,
                                    len(A) >= th.hand_eye_min_poses),
                   "rotation_spread_deg": _ge(spread, th.hand_eye_min_rotation_spread_deg)}
        self.live = {"rotation_spread_deg": list(div.rotation_spread_deg) if div else None}
        if not all(c.ok for c in quality.values()):
            self._judge(quality, problems + (div.problems() if div else ["no poses"]))
            return
        self._run_solve(f"{len(A)} poses", calibrate_hand_eye, (A, B, he_th), {},
                        lambda res, exc: self._solved(res, exc, quality, problems))

    def _solved(self, res, exc, quality: dict, problems: list[str]) -> None:
        th = self.wizard.thresholds
        if exc is not None:
            self._judge(quality, problems + [str(exc)])
            return
        self.result = res
        quality.update(
            rms_mm=_le(res.rms_mm, th.hand_eye_max_rms_mm),
            rms_deg=_le(res.rms_deg, th.hand_eye_max_rms_deg),
            heldout_rms_mm=_le(res.heldout_rms_mm, th.hand_eye_max_heldout_rms_mm),
            heldout_rms_deg=_le(res.heldout_rms_deg, th.hand_eye_max_heldout_rms_deg))
        if th.hand_eye_refuse_flagged:
            quality["methods_disagree"] = Check(res.methods_disagree, False,
                                                not res.methods_disagree)
            problems += list(res.flags)
        self._judge(quality, problems)

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_hand_eye(self.result, np.array(self._A), np.array(self._B))
        st.save()


# --------------------------------------------------------------------------- pivot


class PivotStep(WizardStep):
    """Step 3: pivot auto-collection with motion thresholds and :func:`calibrate_pivot`."""

    name = "pivot"
    title = "Pivot"

    def _reset(self) -> None:
        self._poses: list[np.ndarray] = []
        self._last_t = -math.inf
        self._spread = 0.0
        self._axis_spread = 0.0
        self._seen = 0

    def _idle_instruction(self) -> str:
        return (f"{self.title}: seat the burr in the divot, press Start, then pivot the drill "
                f"slowly in a cone (≥ ±{self.settings.target_spread_deg / 2:.0f}° every way) "
                "keeping the burr in the divot.")

    def _collecting_instruction(self) -> str:
        s = self.settings
        need = []
        if len(self._poses) < s.target_samples:
            need.append(f"{s.target_samples - len(self._poses)} more samples")
        if self._spread < s.target_spread_deg:
            need.append(f"tilt further (spread {self._spread:.0f}° of "
                        f"{s.target_spread_deg:g}°)")
        if self._axis_spread < s.min_axis_spread_deg:
            need.append("pivot in a cone, not in one plane")
        return (f"{self.title}: keep pivoting with the burr in the divot — "
                + (", ".join(need) if need else "done") + ".")

    def _progress(self) -> tuple[float, dict]:
        s = self.settings
        n = len(self._poses)
        p = min(n / s.target_samples, self._spread / s.target_spread_deg,
                self._axis_spread / s.min_axis_spread_deg if s.min_axis_spread_deg else 1.0)
        return p, {"samples": (n, s.target_samples), "frames_seen": self._seen}

    def _update(self, now: float) -> None:
        s = self.settings
        p = self.wizard.tracker.pose(self.wizard.drill_marker)
        if not p.ok or p.t_s <= self._last_t:
            return
        self._last_t = p.t_s
        self._seen += 1
        T = np.array(p.T_tracker_marker)
        if self._poses:
            last = self._poses[-1]
            moved = float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
            turned = _angle_deg(last[:3, :3], T[:3, :3])
            if moved < s.min_move_mm and turned < s.min_rotation_deg:
                return
            self._spread = max(self._spread, _angle_deg(self._poses[0][:3, :3], T[:3, :3]))
        self._poses.append(T)
        n = len(self._poses)
        if n % s.live_every == 0 or n >= s.target_samples:
            self._live_update()
        done = (n >= s.target_samples and self._spread >= s.target_spread_deg
                and self._axis_spread >= s.min_axis_spread_deg)
        if done or n >= s.max_samples:
            self._solve()

    def _live_update(self) -> None:
        P = np.array(self._poses)
        self._axis_spread = check_pose_diversity(P).rotation_spread_deg[1]
        live = {"n_poses": len(P), "orientation_spread_deg": self._spread,
                "axis_spread_deg": self._axis_spread, "rms_3d_mm": None, "tip_mm": None}
        try:
            tip, piv = pivot_aos(P)
            d = np.linalg.norm(pivot_residuals(P, tip, piv), axis=1)
            live.update(rms_3d_mm=float(np.sqrt(np.mean(d * d))), tip_mm=tip.tolist())
        except CalibrationError:
            pass
        self.live = live

    def finish(self) -> None:
        """Stop collecting now and solve with the samples so far."""
        if self.state is not StepState.COLLECTING:
            raise CalibrationError(f"{self.title}: finish() while collecting only")
        self._refuse_while_solving("finish")
        self._solve()

    def _solve(self) -> None:
        th, s = self.wizard.thresholds, self.settings
        P = np.array(self._poses).reshape(-1, 4, 4)
        quality = {"n_poses": Check(len(P), th.pivot_min_poses, len(P) >= th.pivot_min_poses)}
        self._run_solve(f"{len(P)} poses", calibrate_pivot, (P, s.method),
                        dict(min_spread_deg=th.pivot_min_spread_deg,
                             n_bootstrap=s.n_bootstrap, seed=s.seed),
                        lambda res, exc: self._solved(res, exc, quality))

    def _solved(self, res, exc, quality: dict) -> None:
        th = self.wizard.thresholds
        if exc is not None:
            self._judge(quality, [str(exc)])
            return
        self.result = res
        frac = len(res.outliers) / max(res.n_poses, 1)
        quality.update(rms_3d_mm=_le(res.rms_3d_mm, th.pivot_max_rms_3d_mm),
                       orientation_spread_deg=_ge(res.orientation_spread_deg,
                                                  th.pivot_min_spread_deg),
                       outlier_fraction=_le(frac, th.pivot_max_outlier_fraction))
        self.live = {**self.live, "rms_3d_mm": res.rms_3d_mm, "mean_3d_mm": res.mean_3d_mm,
                     "rms_component_mm": res.rms_component_mm, "tip_mm": res.tip_mm.tolist(),
                     "tip_ci95_mm": res.tip_ci95_mm, "outliers": list(res.outliers)}
        self._judge(quality, [])

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_pivot(self.result, np.array(self._poses))
        st.save()


# --------------------------------------------------------------------------- touches


class _TouchStep(WizardStep):
    """Record burr-centre positions when the burr has been still (pins, landmark)."""

    def _reset(self) -> None:
        self._window: deque = deque()
        self._recorded: list[np.ndarray] = []
        self._home: np.ndarray | None = None
        self._armed = False
        self._last_t = -math.inf
        self._last_tr_t = -math.inf
        self._p_tip: np.ndarray | None = None
        self._p_latest: np.ndarray | None = None
        self._message = ""

    def _begin(self, now: float) -> None:
        s = self.settings
        if s.frame not in ("robot", "tracker", "ref"):
            self._judge({}, [f"touch frame {s.frame!r}: robot, tracker or ref"])
            return
        cs = self.wizard.store.calibration_set()
        try:
            self._p_tip = cs.p_ee_tip if s.frame == "robot" else cs.p_marker_tip
        except CalibrationError as exc:
            self._judge({}, [f"the burr centre needs the calibrations before it: {exc}"])

    def _sample(self) -> tuple[float, np.ndarray, np.ndarray | None] | None:
        """One new robot sample: ``(t_s, T_robot_ee, burr centre in the touch frame or None
        when the tracker has no valid new pose)``; None when the robot has no new sample."""
        w = self.wizard
        cp = w.robot.measured_cp()
        if not cp.ok or cp.t_s <= self._last_t:
            return None
        self._last_t = cp.t_s
        T = np.array(cp.T)
        if self.settings.frame == "robot":
            return cp.t_s, T, apply(T, self._p_tip)
        p = w.tracker.pose(w.drill_marker)
        if not p.ok or p.t_s <= self._last_tr_t:
            return cp.t_s, T, None
        self._last_tr_t = p.t_s
        p_tracker = apply(np.array(p.T_tracker_marker), self._p_tip)
        if self.settings.frame == "tracker":
            return cp.t_s, T, p_tracker
        ref = w.tracker.pose(w.ref_marker)
        # Both markers from (nearly) the same frame: the anatomy may move between frames.
        if not ref.ok or abs(ref.t_s - p.t_s) > REF_PAIR_MAX_DT_S:
            return cp.t_s, T, None
        return cp.t_s, T, apply(invert_rigid(np.array(ref.T_tracker_marker)), p_tracker)

    def _touch(self) -> np.ndarray | None:
        """The burr centre (touch frame) when a new touch is complete, else None.

        Stillness is judged on the robot's measured flange pose (noise-free kinematics: the
        flange within ``still_tol_mm`` and ``still_tol_mm / 100`` rad of its mean for
        ``still_s``); the recorded point is the mean of the burr centres over that window in
        the touch frame (the tracker's noise averages out instead of blocking stillness).
        """
        s = self.settings
        got = self._sample()
        if got is None:
            return None
        t, T, p = got
        if p is not None:
            self._p_latest = p
        p = self._p_latest
        if p is None:
            return None
        if self._home is None:
            self._home = p
        if not self._armed:
            if all(np.linalg.norm(p - b) >= s.rearm_mm for b in [self._home, *self._recorded]):
                self._armed = True
                self._window.clear()
            return None
        self._window.append((t, T, got[2]))
        while len(self._window) > 1 and t - self._window[1][0] >= s.still_s:
            self._window.popleft()
        if t - self._window[0][0] < s.still_s:
            return None
        Ts = np.array([w[1] for w in self._window])
        dp = np.linalg.norm(Ts[:, :3, 3] - Ts[:, :3, 3].mean(axis=0), axis=1)
        if dp.max() > s.still_tol_mm:
            return None
        if any(_angle_deg(Ts[0, :3, :3], Ti[:3, :3]) > s.still_tol_deg for Ti in Ts[1:]):
            return None
        pts = [w[2] for w in self._window if w[2] is not None]
        if len(pts) < 3:
            return None
        mean = np.mean(pts, axis=0)
        self._window.clear()
        self._armed = False
        if any(np.linalg.norm(mean - r) < s.rearm_mm for r in self._recorded):
            self._message = "that point is already recorded: touch the next one"
            return None
        self._home = mean
        return mean


class RegistrationStep(_TouchStep):
    """Step 4: touch each pin; live residuals; :func:`register_points`."""

    name = "registration"
    title = "Registration"

    def _idle_instruction(self) -> str:
        n = len(self.wizard.fiducial_labels)
        order = "in any order" if self.settings.unordered else "in the order shown"
        return (f"{self.title}: press Start, then touch each of the {n} pins {order} with "
                f"the burr and hold still {self.settings.still_s:g} s on each.")

    def _collecting_instruction(self) -> str:
        labels = self.wizard.fiducial_labels
        k = len(self._recorded)
        msg = f" ({self._message})" if self._message else ""
        if self.settings.unordered:
            what = f"touch any pin not yet touched ({k}/{len(labels)} recorded)"
        else:
            what = f"touch pin {labels[k]} ({k + 1}/{len(labels)})"
        state = "hold still" if self._armed else "move the burr to it"
        return f"{self.title}: {what}, {state}{msg}."

    def _progress(self) -> tuple[float, dict]:
        n = len(self.wizard.fiducial_labels)
        return len(self._recorded) / n, {"pins": (len(self._recorded), n)}

    def undo(self) -> None:
        """Drop the last recorded pin (touch it again)."""
        if self.state is not StepState.COLLECTING or not self._recorded:
            raise CalibrationError(f"{self.title}: nothing to undo")
        self._refuse_while_solving("undo")
        self._recorded.pop()
        self._armed = False
        self._live()

    def _update(self, now: float) -> None:
        p = self._touch()
        if p is None:
            return
        self._message = ""
        self._recorded.append(p)
        self._live()
        if len(self._recorded) == len(self.wizard.fiducial_labels):
            self._solve()

    def _live(self) -> None:
        w = self.wizard
        k = len(self._recorded)
        live = {"recorded_mm": [r.tolist() for r in self._recorded], "fre_mm": None,
                "residuals_mm": None}
        if k >= 3 and not self.settings.unordered:
            try:
                # Live residuals only (3 pins are always planar): the solve judges the set.
                r = register_points(w.fiducials_image_mm[:k], np.array(self._recorded),
                                    labels=w.fiducial_labels[:k], fle_mm=self.settings.fle_mm,
                                    min_mirror_fre_mm=0.0)
                live.update(fre_mm=r.fre_mm, residuals_mm=dict(zip(
                    r.labels, (float(v) for v in r.residual_norms_mm), strict=True)))
            except CalibrationError as exc:
                live["message"] = str(exc)
        self.live = live

    def _solve(self) -> None:
        w, s = self.wizard, self.settings
        measured = np.array(self._recorded)
        self._run_solve(f"{len(measured)} pins", register_points,
                        (w.fiducials_image_mm, measured),
                        dict(labels=w.fiducial_labels, fle_mm=s.fle_mm,
                             targets=w.targets_image_mm, unordered=s.unordered,
                             min_mirror_fre_mm=0.0),  # judged below, with the result shown
                        lambda res, exc: self._solved(res, exc, measured))

    def _solved(self, res, exc, measured: np.ndarray) -> None:
        w, th, s = self.wizard, self.wizard.thresholds, self.settings
        if exc is not None:
            quality, problems = {}, [str(exc)]
            if not s.unordered:  # still show the fit's residuals: they say which pin
                try:
                    T = rigid_fit(measured, w.fiducials_image_mm)
                    norms = np.linalg.norm(apply(T, measured) - w.fiducials_image_mm, axis=1)
                    quality, hint = self._residual_checks(float(np.sqrt(np.mean(norms ** 2))),
                                                          norms, w.fiducial_labels)
                    problems += hint
                except CalibrationError:
                    pass
            self._judge(quality, problems)
            return
        self.result = res
        quality, problems = self._residual_checks(res.fre_mm, res.residual_norms_mm,
                                                  res.labels)
        for name, v in res.tre_mm.items():
            quality[f"tre_mm[{name}]"] = _le(v, th.registration_max_tre_mm)
        quality["mirror_fre_mm"] = _ge(res.mirror_fre_mm, th.registration_min_mirror_fre_mm)
        if not quality["mirror_fre_mm"].ok:
            problems.append(planar_refusal(res.image_points_mm,
                                           th.registration_min_mirror_fre_mm))
        self.live = {**self.live, "fre_mm": res.fre_mm, "fle_mm": res.fle_mm,
                     "fle_source": res.fle_source, "tre_mm": dict(res.tre_mm),
                     "residuals_mm": dict(zip(res.labels, (float(v) for v in
                                                           res.residual_norms_mm),
                                              strict=True))}
        self._judge(quality, problems)

    def _residual_checks(self, fre: float, norms: np.ndarray, labels
                         ) -> tuple[dict[str, Check], list[str]]:
        th = self.wizard.thresholds
        quality = {"fre_mm": _le(fre, th.registration_max_fre_mm),
                   "max_residual_mm": _le(float(norms.max()), th.registration_max_residual_mm)}
        problems = []
        if not quality["max_residual_mm"].ok:
            worst = int(np.argmax(norms))
            problems.append(f"pin {labels[worst]} is {norms[worst]:.2f} mm off: was the right "
                            "pin touched, and was the burr seated?")
        return quality, problems

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_registration(self.result, frame=self.settings.frame)
        st.save()


class VerificationStep(_TouchStep):
    """Step 5: touch a landmark; its image position must match within the threshold."""

    name = "verification"
    title = "Verification"

    def _reset(self) -> None:
        super()._reset()
        self.error_mm: float | None = None
        self.p_image_touched: np.ndarray | None = None
        self._cs = None

    def _begin(self, now: float) -> None:
        if self.settings.frame != "robot":
            # The check maps the burr as the fixture does: robot FK ∘ p_ee_tip ∘ T_image_robot.
            self.settings = dataclasses.replace(self.settings, frame="robot")
        super()._begin(now)
        if self.state is not StepState.COLLECTING:
            return
        try:
            self._cs = self.wizard.store.calibration_set()
            self._T_image_robot = self._T_image_robot_now()
        except CalibrationError as exc:
            self._judge({}, [f"no registration to verify: {exc}"])

    def _T_image_robot_now(self) -> np.ndarray:
        """``T_image_robot`` as the loop would use it now: for a registration to the
        reference marker, with the marker's live pose (CalibrationError when not seen)."""
        ref = None
        if self._cs.needs_reference_marker:
            pose = self.wizard.tracker.pose(self.wizard.ref_marker)
            if not pose.ok:
                raise CalibrationError(f"the reference marker {self.wizard.ref_marker!r} is "
                                       f"not seen ({pose.status})")
            ref = np.array(pose.T_tracker_marker)
        return self._cs.T_image_robot(ref)

    def _idle_instruction(self) -> str:
        return (f"{self.title}: press Start, then touch the landmark "
                f"{self.wizard.landmark_name!r} with the burr and hold still "
                f"{self.settings.still_s:g} s.")

    def _collecting_instruction(self) -> str:
        state = "hold still" if self._armed else "move the burr to it"
        msg = f" ({self._message})" if self._message else ""
        return (f"{self.title}: touch the landmark {self.wizard.landmark_name!r}, "
                f"{state}{msg}.")

    def _progress(self) -> tuple[float, dict]:
        return (1.0 if self._recorded else 0.0), {"touches": (len(self._recorded), 1)}

    def _update(self, now: float) -> None:
        p = self._touch()
        if p is None:
            return
        if self._cs is not None and self._cs.needs_reference_marker:
            try:  # the anatomy may have moved since Start: map the touch as the loop would
                self._T_image_robot = self._T_image_robot_now()
            except CalibrationError as exc:
                self._message = str(exc)
                return
        self._recorded.append(p)
        self.p_image_touched = apply(self._T_image_robot, p)
        self.error_mm = float(np.linalg.norm(self.p_image_touched - self.wizard.landmark_mm))
        th = self.wizard.thresholds
        self.live = {"p_image_touched_mm": self.p_image_touched.tolist(),
                     "landmark_mm": self.wizard.landmark_mm.tolist()}
        q = {"verification_error_mm": _le(self.error_mm, th.verification_max_error_mm)}
        problems = []
        if not q["verification_error_mm"].ok:
            problems.append(f"the landmark is {self.error_mm:.2f} mm from where the "
                            "calibration puts the burr: check the burr is seated and the "
                            "reference has not moved; retry the touch or redo the registration")
        self._judge(q, problems)

    def _apply(self) -> None:
        pass  # nothing stored: the wizard's fixture_allowed records it


# --------------------------------------------------------------------------- the wizard


_STEP_CLASSES = {"gravity": GravityStep, "hand_eye": HandEyeStep, "pivot": PivotStep,
                 "registration": RegistrationStep, "verification": VerificationStep}


class CalibrationWizard:
    """The guided calibration: steps in order, one current, driven by :meth:`step`.

    ``robot``: a backend (``measured_js/cp/cf``, ``operating_state``, ``move_jp``);
    ``tracker``: a :class:`~console.tracking.base.Tracker` with the drill marker
    ``drill_marker`` (and ``ref_marker``, the anatomy's reference marker, for touches in
    frame ``ref``); ``store``: the :class:`CalibrationStore` accepted results go into.
    ``fiducials_image_mm`` (N, 3) and ``fiducial_labels``: the pins in the image (LPS mm,
    e.g. from Slicer markups); ``targets_image_mm``: name → image point for predicted TRE
    (the anatomy centroids); ``landmark_image_mm`` and ``landmark_name``: the verification
    landmark. ``steps``: which steps, in the canonical order (skipped ones use what the store
    has in force). ``geometry``: the REMS geometry for joint limits (default: the robot's
    ``config.geometry``, else the default model). ``solver``: a
    :class:`concurrent.futures.Executor` the solves run in (the console: a one-worker spawn
    process pool, :func:`.solver.make_process_solver`, so a solve never holds the loop's
    interpreter); None (default): inline, inside the ``step`` that completes a collection.
    The wizard does not own it (never shuts it down).
    """

    def __init__(self, robot, tracker, store: CalibrationStore, *,
                 fiducials_image_mm=None, fiducial_labels: Sequence[str] | None = None,
                 targets_image_mm: Mapping[str, Sequence[float]] | None = None,
                 landmark_image_mm=None, landmark_name: str = "landmark",
                 thresholds: WizardThresholds | None = None,
                 settings: WizardSettings | None = None,
                 steps: Sequence[str] = STEP_NAMES, drill_marker: str = "drill",
                 ref_marker: str = "ref",
                 geometry: kin.RemsGeometry | None = None,
                 solver: concurrent.futures.Executor | None = None) -> None:
        self.robot = robot
        self.solver = solver
        self.tracker = tracker
        self.store = store
        self.drill_marker = drill_marker
        self.ref_marker = ref_marker
        self.thresholds = thresholds or WizardThresholds.from_store(store.thresholds)
        self.settings = settings or WizardSettings()
        cfg = getattr(robot, "config", None)
        self.geometry = geometry or getattr(cfg, "geometry", None) or kin.RemsGeometry()
        steps = tuple(steps)
        unknown = [s for s in steps if s not in STEP_NAMES]
        if unknown or not steps:
            raise CalibrationError(f"wizard steps {list(steps)}: choose from {STEP_NAMES}")
        if list(steps) != [s for s in STEP_NAMES if s in steps]:
            raise CalibrationError(f"wizard steps must keep the order {STEP_NAMES}")
        if "registration" in steps:
            y = np.asarray(fiducials_image_mm, dtype=np.float64)
            if y.ndim != 2 or y.shape[1] != 3 or len(y) < 3 or not np.isfinite(y).all():
                raise CalibrationError("registration needs fiducials_image_mm: finite (N ≥ 3, "
                                       f"3) image mm, got shape {y.shape}")
            self.fiducials_image_mm = y
            labels = (tuple(str(v) for v in fiducial_labels) if fiducial_labels is not None
                      else tuple(f"F{i + 1}" for i in range(len(y))))
            if len(labels) != len(y):
                raise CalibrationError(f"{len(labels)} fiducial labels for {len(y)} fiducials")
            self.fiducial_labels = labels
        else:
            self.fiducials_image_mm, self.fiducial_labels = np.zeros((0, 3)), ()
        self.targets_image_mm = {str(k): np.asarray(v, dtype=np.float64)
                                 for k, v in (targets_image_mm or {}).items()}
        if "verification" in steps:
            lm = np.asarray(landmark_image_mm, dtype=np.float64)
            if lm.shape != (3,) or not np.isfinite(lm).all():
                raise CalibrationError("verification needs landmark_image_mm: a finite (3,) "
                                       "image point")
            self.landmark_mm = lm
        else:
            self.landmark_mm = np.full(3, np.nan)
        self.landmark_name = str(landmark_name)
        self.steps: tuple[WizardStep, ...] = tuple(
            _STEP_CLASSES[n](self, getattr(self.settings, n)) for n in steps)
        self._index = 0
        self._last_now = 0.0
        self._verified = False

    # ------------------------------------------------------------ navigation
    def __getitem__(self, name: str) -> WizardStep:
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(f"no step {name!r} in this wizard ({[s.name for s in self.steps]})")

    @property
    def current(self) -> WizardStep | None:
        """The step to work on, or None when every step is accepted."""
        return self.steps[self._index] if self._index < len(self.steps) else None

    @property
    def complete(self) -> bool:
        return self._index >= len(self.steps)

    @property
    def fixture_allowed(self) -> bool:
        """True only when the verification touch passed and was accepted, after every step,
        and the store's calibration set is complete (nothing missing or stale)."""
        return self._verified

    def calibration_set(self) -> CalibrationSet:
        """The store's calibration set once the wizard is complete (else CalibrationError)."""
        if not self.complete:
            cur = self.current
            raise CalibrationError(f"the calibration wizard is not complete (at "
                                   f"{cur.title}: {cur.state.value})")
        return self.store.calibration_set()

    def restart_from(self, name: str) -> None:
        """Make step ``name`` current again (idle); it and every later step are reset. The
        store keeps what was accepted (its history); the fixture is not allowed until the
        verification passes again."""
        idx = [s.name for s in self.steps].index(self[name].name)
        for s in self.steps[idx:]:
            s.reset()
        self._index = idx
        self._verified = False

    def _advance(self) -> None:
        self._index += 1
        self._verified = False
        if self.complete and self.steps[-1].name == "verification":
            ver = self.steps[-1]
            self._verified = bool(
                ver.state is StepState.ACCEPTED
                and ver.quality.get("verification_error_mm", Check(None, None, False)).ok
                and self.store.calibration_set().complete)

    def _now(self) -> float:
        return self._last_now

    # ------------------------------------------------------------ driving
    def step(self, now_s: float | None = None) -> None:
        """Advance the current step by one tick. ``now_s``: the time (s) on the robot's
        clock; default the robot's latest ``measured_cp().t_s``."""
        if now_s is None:
            now_s = float(self.robot.measured_cp().t_s)
        self._last_now = float(now_s)
        cur = self.current
        if cur is not None:
            cur.update(self._last_now)

    def _need_current(self) -> WizardStep:
        cur = self.current
        if cur is None:
            raise CalibrationError("the calibration wizard is complete")
        return cur

    def start(self) -> None:
        self._need_current().start()

    def accept(self) -> None:
        self._need_current().accept()

    def refuse(self, reason: str = "") -> None:
        self._need_current().refuse(reason)

    def retry(self, **settings) -> None:
        self._need_current().retry(**settings)

    def finish(self) -> None:
        self._need_current().finish()

    def undo(self) -> None:
        self._need_current().undo()

    def snapshot(self) -> dict:
        """JSON-ready view for a panel or the API: every step's view, the current one,
        ``complete`` and ``fixture_allowed``."""
        cur = self.current
        return {"current": cur.name if cur else None, "complete": self.complete,
                "fixture_allowed": self.fixture_allowed,
                "steps": [s.as_dict() for s in self.steps]}
