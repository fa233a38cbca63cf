"""The wizard: the chain of steps in order, the current one, the calibration set, and
the operator's actions on the current step."""

from __future__ import annotations

import concurrent.futures
from collections.abc import Mapping, Sequence

import numpy as np

from ...robots import kinematics as kin
from ..errors import CalibrationError
from ..store import CalibrationSet, CalibrationStore
from .pivoting import PivotStep
from .settings import STEP_NAMES, Check, StepState, WizardSettings, WizardThresholds
from .step import WizardStep
from .sweeps import GravityStep, HandEyeStep
from .touches import RegistrationStep, VerificationStep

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
        self._now_fresh = False  # _last_now is the last collecting tick's clock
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
        """The robot's clock (s): the last collecting tick's, else read now."""
        if not self._now_fresh:
            self._last_now = float(self.robot.measured_cp().t_s)
        return self._last_now

    # ------------------------------------------------------------ driving
    def step(self, now_s: float | None = None) -> None:
        """Advance the current step by one tick. ``now_s``: the time (s) on the robot's
        clock; default the robot's latest ``measured_cp().t_s``, read only while a step
        collects: the read takes the simulator's lock, and the UI ticks the wizard at 30 Hz
        whether or not a calibration runs (each lock made the loop's compiled run return to
        Python, where it waited for the GIL; docs/architecture.md)."""
        cur = self.current
        if now_s is None:
            if cur is None or cur.state is not StepState.COLLECTING:
                self._now_fresh = False
                return
            now_s = float(self.robot.measured_cp().t_s)
        self._last_now = float(now_s)
        self._now_fresh = True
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
