"""The guided calibration wizard: a UI-agnostic state machine (``docs/architecture.md``).

The wizard walks the operator through the calibration chain, in order:

1. ``gravity`` — a hands-off sweep: the robot moves (``move_cp`` to the flange pose of each
   planned joint pose, or ``move_jp``: :class:`MotionSettings`) through a grid of
   orientations (:func:`.gravity.plan_sweep`), waits at each until it has *settled* (not busy,
   measured pose still for ``settle_s``), averages the force sensor for ``average_s`` and fits
   :func:`.gravity.fit_gravity`.
2. ``hand_eye`` — a robot-driven pose plan (a roll × tilt grid of ±``roll_deg``/±``tilt_deg``
   with carriage offsets; docs/calibration.md asks ≥ 20 settled poses and ≥ ±30° about two
   axes, which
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

The package, one module per concern: ``settings.py`` (states, checks, thresholds, settings),
``step.py`` (:class:`WizardStep`, what every step shares), ``sweeps.py`` (gravity and
hand-eye: robot-driven), ``pivoting.py`` (pivot), ``touches.py`` (registration and
verification), ``chain.py`` (:class:`CalibrationWizard`).
"""

from .chain import CalibrationWizard
from .pivoting import PivotStep
from .settings import (
    STEP_NAMES,
    Check,
    GravitySweepSettings,
    HandEyePlanSettings,
    MotionSettings,
    PivotSettings,
    StepState,
    TouchSettings,
    WizardSettings,
    WizardThresholds,
)
from .step import WizardStep
from .sweeps import GravityStep, HandEyeStep, plan_hand_eye
from .touches import RegistrationStep, VerificationStep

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
