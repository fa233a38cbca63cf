"""The calibration wizard inside the running console (docs/calibration.md, docs/safety.md).

:class:`ConsoleCalibration` (``Console.calibration``) is the one object the Calibration tab
and ``/api/calibration`` both call. It owns, on the simulator backend:

* a :class:`~console.tracking.sim_tracker.SimTracker` on the console's simulated REMS, its
  scene built from the simulator's ground truth (``T_image_robot`` = the console's anatomy
  placement);
* a :class:`~.store.CalibrationStore`: ``path`` given to the console, else
  ``<sessions dir>/calibration-sim.json`` (the simulator: a fresh store each run, written on
  the first accept — the simulated scene is re-made every run, an old file would not fit it);
* the phantom's pins, targets and landmark (:func:`default_points`): six pins on the
  drillable stone's bounding-box faces (two on top, one on each of four sides), the targets
  at the critical anatomies' bounding-box centres (predicted and actual TRE), the landmark
  another point on the top face;
* a :class:`~.wizard.CalibrationWizard` over them.

Driving. :meth:`ConsoleCalibration.tick` calls ``wizard.step()``; the console's UI thread
calls it at ≈30 Hz (``Panels.record``, every scene update) and at the 5 Hz panel refresh.
At 5 Hz alone settle detection works but is slow (the gravity sweep's ≥ 5 force samples per
pose take 1 s, the hand-eye's ≥ 10 tracker samples 2 s, the pivot's 150 samples ≥ 30 s);
at 30 Hz a pose takes ≈ 0.35 s of samples. The solves (hand-eye ≈ 1.6 s) run in a separate
process (:func:`.solver.make_process_solver`: one ``spawn`` worker, owned here, started and
warmed — the solver modules imported — at the first Start; the wizard's ``solver``): on the
UI thread a solve held the GIL for its whole length and the 1 kHz loop thread in this
process missed hundreds of ticks. ``tick`` only polls the solve's future; the step shows
"solving…" meanwhile. ``solver=None`` solves inline (as the stepped tests of the wizard do).
:meth:`close` shuts the worker down (also when this object is collected).

Robot motion. Start of a robot-driven step (gravity, hand-eye) enters the loop's
*calibration motion* mode (``console/loop/control_loop.py``: no fixture command, no pause, every
safety check kept; any problem aborts the sweep and pauses the robot at once); the manager
refuses the step with the loop's reason, and ends the mode when the step ends (after the
robot's return move) or is refused.

Simulated user (simulator only, labelled so in the tab): :meth:`simulate` plays the user of
the current hand-driven step the way ``tests/test_wizard.py`` does — pivot: the robot is
teleported each tick onto a ±20° Lissajous cone about the burr's position at Start;
registration/verification: the burr is teleported onto each pin/the landmark (robot frame,
ground truth) with a slightly different wrist per point, and held until recorded.

Applying. When the wizard is complete and the verification was accepted
(``fixture_allowed``), :meth:`apply` queues ``T_image_robot``, ``p_ee_tip`` and the gravity
model for the loop (swapped between ticks, ``calibration_applied`` event); the operator must
not be enabled then. Thread-safe: one lock around every action and the tick.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import weakref
from pathlib import Path

import numpy as np

from ..calibration.errors import CalibrationError
from ..calibration.solver import make_process_solver, warm_up
from ..calibration.store import CalibrationStore, Tool
from ..calibration.wizard import CalibrationWizard, StepState, WizardSettings
from ..frames import apply as apply_T
from ..robots import kinematics as kin
from ..robots.base import OperatingState
from .values import finite_or_none

__all__ = ["ACTIONS", "ConsoleCalibration", "SIM_USER_STEPS", "default_points"]

#: The actions of ``POST /api/calibration/<action>`` (and the tab's buttons).
ACTIONS = ("start", "accept", "refuse", "retry", "finish", "undo", "restart", "simulate",
           "apply")
#: Steps a hand performs (a Simulate button on the simulator).
SIM_USER_STEPS = ("pivot", "registration", "verification")
ROBOT_STEPS = ("gravity", "hand_eye")
#: The simulated user's pivot cone (rad) and its Lissajous frequencies (Hz).
PIVOT_AMP_RAD = 0.35
PIVOT_HZ = (0.23, 0.31)


def default_points(stats: dict, critical) -> dict:
    """Pins, targets and landmark (image mm) for an anatomy from its ``stats`` (name →
    SegmentInfo) and ``critical`` names: pins on the drillable segments' bounding-box faces,
    targets at each critical anatomy's box centre, the landmark on the top face."""
    boxes = [np.array(s.bbox_mm, dtype=float) for s in stats.values()
             if getattr(s, "bbox_mm", None) is not None]
    drill = [np.array(stats[n].bbox_mm, dtype=float) for n in stats
             if getattr(stats[n], "drillable", False) and stats[n].bbox_mm is not None]
    lo, hi = (np.min([b[0] for b in (drill or boxes)], axis=0),
              np.max([b[1] for b in (drill or boxes)], axis=0))
    c, h = (lo + hi) / 2, (hi - lo) / 2
    pins = np.array([
        [c[0] + 0.5 * h[0], c[1] + 0.4 * h[1], hi[2]],    # top
        [c[0] - 0.5 * h[0], c[1] - 0.5 * h[1], hi[2]],    # top
        [hi[0], c[1] - 0.3 * h[1], c[2] + 0.2 * h[2]],    # +x side
        [lo[0], c[1] + 0.3 * h[1], c[2] + 0.3 * h[2]],    # -x side
        [c[0] + 0.2 * h[0], hi[1], c[2] + 0.1 * h[2]],    # +y side
        [c[0] - 0.2 * h[0], lo[1], c[2] + 0.4 * h[2]],    # -y side
    ])
    targets = {n: (np.array(stats[n].bbox_mm[0]) + np.array(stats[n].bbox_mm[1])) / 2
               for n in critical if n in stats and stats[n].bbox_mm is not None}
    landmark = np.array([c[0] - 0.3 * h[0], c[1] + 0.55 * h[1], hi[2]])
    return {"pins": pins, "labels": [f"P{i + 1}" for i in range(len(pins))],
            "targets": targets, "landmark": landmark, "landmark_name": "stone top (L1)"}


def read_rems_points(fiducials: str, landmark: str,
                     min_mirror_fre_mm: float | None = None) -> dict:
    """Pins and landmark (image LPS mm) from 3D Slicer markups: ``--fiducials`` (every
    defined point a pin, its label kept; ≥ 4, not (nearly) in one plane:
    :func:`.registration.planar_refusal` at the store's default limit unless given) and
    ``--landmark`` (its first point), with the files' warnings (e.g. a coordinate system
    assumed). CalibrationError naming the file — at start-up, not after three steps."""
    from ..calibration.markups import read_markups
    from ..calibration.registration import planar_refusal
    from ..calibration.store import StoreThresholds

    pins = read_markups(fiducials)
    mark = read_markups(landmark)
    y = np.asarray(pins.positions_lps, dtype=float)
    if len(y) < 4:
        raise CalibrationError(f"--fiducials {fiducials}: {len(y)} pins; the registration "
                               "needs ≥ 4, not all in one plane")
    limit = (StoreThresholds().registration_min_mirror_fre_mm if min_mirror_fre_mm is None
             else min_mirror_fre_mm)
    why = planar_refusal(y, limit)
    if why is not None:
        raise CalibrationError(f"--fiducials {fiducials}: {why}")
    warnings = [f"{fiducials}: {w}" for w in pins.warnings] + \
        [f"{landmark}: {w}" for w in mark.warnings]
    return {"pins": y, "labels": list(pins.labels),
            "landmark": np.asarray(mark.positions_lps[0], dtype=float),
            "landmark_name": f"{mark.labels[0]} ({Path(landmark).name})",
            "warnings": warnings}


def rems_points(fiducials: str, landmark: str, stats: dict, critical,
                min_mirror_fre_mm: float | None = None) -> dict:
    """:func:`read_rems_points` plus the targets at each critical anatomy's box centre
    (:func:`default_points`)."""
    pts = read_rems_points(fiducials, landmark, min_mirror_fre_mm)
    pts["targets"] = default_points(stats, critical)["targets"]
    return pts


class ConsoleCalibration:
    """The console's calibration manager (module docstring).

    ``console``: the :class:`~console.surface.Console`. ``path``: the store file (default
    ``<sessions dir>/calibration-sim.json`` on the simulator). ``settings``/``thresholds``:
    the wizard's (tests use faster motions). ``tool``: the drill tool (default: named by
    the console's burr radius). ``solver``: ``"process"`` (default: the solves run in a
    worker process owned here), None (inline, on the calling thread), or an executor (not
    owned: never shut down here).
    """

    def __init__(self, console, path=None, *, settings: WizardSettings | None = None,
                 thresholds=None, tool: Tool | None = None, tracker_seed: int = 0,
                 solver="process") -> None:
        self.console = console
        self.solver = None
        self._solver_warm = False
        self._close_solver = None
        self.simulated = console.options.backend == "sim"
        self._lock = threading.RLock()
        self.messages: list[str] = []
        self.wizard: CalibrationWizard | None = None
        self.tracker = None
        self.store: CalibrationStore | None = None
        self.unavailable: str | None = None
        self.applied: dict | None = None
        self._sim_user = None
        self._sim_step: str | None = None
        self._sim_count = -1
        self._motion_step: str | None = None
        self.tick_count = 0
        self.points = default_points(console.stats, console.fields.names)
        r = console.params.current.burr_radius_mm
        self.tool = tool or Tool(f"burr r={r:g} mm", r)
        base = Path(console.sessions.root)
        if path is None:
            path = base / ("calibration-sim.json" if self.simulated else "calibration.json")
            if not self.simulated and console.options.calibration:
                path = Path(console.options.calibration)
        self.path = Path(path)
        if not self.simulated:
            self._init_rems(console, settings, thresholds, solver)
            return
        from ..tracking.sim_tracker import SimTracker, SimTrackerConfig

        self.tracker = SimTracker(console.backend, SimTrackerConfig(
            seed=tracker_seed, T_image_robot=np.array(console.T_image_robot)))
        self.store = CalibrationStore(self.path, self.tool, setup="simulator")
        self._make_wizard(solver, settings, thresholds)

    def _init_rems(self, console, settings, thresholds, solver) -> None:
        """The REMS (or the sim node): the store file given with ``--calibration``; with
        ``--calibrate`` the wizard over the robot's CRTK topics and the tracker's
        (:class:`~console.tracking.crtk.TrackerTopics`), pins and landmark from the
        ``--fiducials`` / ``--landmark`` markups; without it the tab shows the file in force."""
        opt = console.options
        try:
            self.store = CalibrationStore.open(self.path, self.tool)
        except CalibrationError as exc:
            self.messages.append(f"calibration file: {exc}")
            self.unavailable = f"the calibration file cannot be used: {exc}"
            return
        if not opt.calibrate:
            self.unavailable = ("this console runs on the calibration file as it is; start "
                                "with --calibrate (plus --fiducials and --landmark markups) to "
                                "calibrate in the wizard")
            return
        from ..tracking.crtk import TrackerConfig, TrackerTopics

        self.points = rems_points(opt.fiducials, opt.landmark, console.stats,
                                  console.fields.names,
                                  self.store.thresholds.registration_min_mirror_fre_mm)
        self.messages += self.points["warnings"]
        self.tracker = TrackerTopics(TrackerConfig(
            markers=tuple(opt.tracker_markers), prefix=opt.tracker_prefix,
            units=opt.tracker_units))
        self._make_wizard(solver, settings, thresholds, drill_marker=opt.tracker_markers[0],
                          ref_marker=opt.tracker_markers[1])

    def _make_wizard(self, solver, settings, thresholds, drill_marker: str = "drill",
                     ref_marker: str = "ref") -> None:
        """The solver (``"process"``: a worker owned here; None: inline; an executor) and
        the wizard over ``self.tracker``, ``self.store`` and ``self.points``."""
        if solver == "process":
            self.solver = make_process_solver()  # the worker starts at the first Start
            self._close_solver = weakref.finalize(self, self.solver.shutdown, wait=False,
                                                  cancel_futures=True)
        elif solver is not None:
            self.solver, self._solver_warm = solver, True
        frame = self.console.options.registration_frame
        if frame != "robot":  # --registration-frame
            settings = settings or WizardSettings()
            settings = dataclasses.replace(settings, registration=dataclasses.replace(
                settings.registration, frame=frame))
        pts = self.points
        self.wizard = CalibrationWizard(
            self.console.backend, self.tracker, self.store, fiducials_image_mm=pts["pins"],
            fiducial_labels=pts["labels"], targets_image_mm=pts["targets"],
            landmark_image_mm=pts["landmark"], landmark_name=pts["landmark_name"],
            settings=settings, thresholds=thresholds, solver=self.solver,
            drill_marker=drill_marker, ref_marker=ref_marker)

    def close(self) -> None:
        """Shut the solver process down (a pending solve is dropped; idempotent). The wizard
        then solves inline."""
        with self._lock:
            if self.wizard is not None:
                for s in self.wizard.steps:
                    s._drop_solve()
                self.wizard.solver = None
            if self._close_solver is not None:
                self._close_solver()
            self.solver = None
            if self.tracker is not None and hasattr(self.tracker, "close"):
                self.tracker.close()

    def _warm_solver(self) -> None:
        """Start the worker and import the solvers in it while the step collects (once)."""
        if self.solver is not None and not self._solver_warm:
            self._solver_warm = True
            try:
                self.solver.submit(warm_up)
            except RuntimeError as exc:  # shut down: the solve will say so
                self.messages.append(f"solver process: {exc}")

    # ------------------------------------------------------------------ reads
    @property
    def fixture_allowed(self) -> bool:
        return bool(self.wizard is not None and self.wizard.fixture_allowed)

    def calibration_in_force(self) -> dict | None:
        """The store's entries in force (summary), or None without a store."""
        if self.store is None:
            return None
        try:
            return self.store.calibration_set().summary()
        except CalibrationError as exc:
            return {"error": str(exc)}

    def snapshot(self) -> dict:
        """The ``GET /api/calibration`` document (JSON-ready)."""

        with self._lock:
            wiz = self.wizard.snapshot() if self.wizard is not None else None
            cur = self.wizard.current if self.wizard is not None else None
            doc = {
                "available": self.wizard is not None,
                "unavailable": self.unavailable,
                "simulated": self.simulated,
                "store_path": str(self.path),
                "wizard": wiz,
                "fixture_allowed": self.fixture_allowed,
                "calibration_in_force": self.calibration_in_force(),
                "applied": self.applied,
                "can_apply": self._apply_problem() is None,
                "apply_problem": self._apply_problem(),
                "calibration_motion": bool(self.console.loop.calibration_motion),
                "calibration_motion_aborted": self.console.loop.calibration_motion_aborted,
                "simulating": self._sim_step,
                "hand_hint": self._hand_hint(cur),
                "solving": bool(cur is not None and cur.solving),
                "can_simulate": bool(self.simulated and cur is not None
                                     and cur.name in SIM_USER_STEPS
                                     and cur.state is StepState.COLLECTING),
                "messages": self.messages[-5:],
                "points": {"pins_mm": self.points["pins"].tolist(),
                           "labels": list(self.points["labels"]),
                           "targets_mm": {k: v.tolist()
                                          for k, v in self.points["targets"].items()},
                           "landmark_mm": self.points["landmark"].tolist()},
            }
        return finite_or_none(doc)

    def _hand_hint(self, cur) -> str | None:
        """On a real robot, a hand-driven step while Enable is off: the loop keeps the robot
        paused then, so the hand cannot move it (the fixture itself stays off until a
        calibration is applied)."""
        if self.simulated or cur is None or cur.name not in SIM_USER_STEPS:
            return None
        if self.console.loop.operator_enable:
            return None
        return ("Press Enable to move the drill by hand: the robot stays paused while Enable "
                "is off" + (" (no fixture acts until a calibration is applied)"
                            if not self.console.loop.config.geometry_known else "") + ".")

    def status(self) -> dict:
        """The ``calibration`` section of the console status."""
        w = self.wizard
        return {"available": w is not None, "current": w.current.name if w and w.current
                else None, "complete": bool(w and w.complete),
                "fixture_allowed": self.fixture_allowed,
                "calibration_motion": bool(self.console.loop.calibration_motion),
                "applied": self.applied is not None, "store_path": str(self.path)}

    # ------------------------------------------------------------------ actions
    def action(self, name: str, source: str = "ui", **kw) -> dict:
        """Run action ``name`` (:data:`ACTIONS`); CalibrationError (a refusal, with why)."""
        if name not in ACTIONS:
            raise CalibrationError(f"unknown calibration action {name!r}; valid: "
                                   f"{', '.join(ACTIONS)}")
        with self._lock:
            if name in ("start", "retry", "simulate"):
                self._warm_solver()
            if name == "apply":
                self.apply(source)
            elif name == "simulate":
                self.simulate()
            elif name == "restart":
                self.restart_from(kw.get("step"))
            else:
                wiz = self._need_wizard()
                cur = wiz.current
                if name in ("start", "retry") and cur is not None and cur.name in ROBOT_STEPS:
                    self._check_can_move()
                    if name == "retry":
                        self._stop_sim_user()
                        wiz.retry(**kw.get("settings", {}))
                    else:
                        wiz.start()
                    self._begin_motion(cur.name)
                elif name == "start":
                    wiz.start()
                elif name == "retry":
                    self._stop_sim_user()
                    wiz.retry(**kw.get("settings", {}))
                elif name == "refuse":
                    self._stop_sim_user()
                    wiz.refuse(str(kw.get("reason", "")) or f"by the operator ({source})")
                    self._end_motion()
                elif name == "accept":
                    wiz.accept()
                else:
                    getattr(wiz, name)()
            self.messages.append(f"{name}: done ({source})")
            return self.snapshot()

    def control_changed(self) -> None:
        """Another client (or nobody) holds control now: stop the robot-driven sweep the
        previous holder started, if any (its step is refused; the loop leaves calibration
        motion and pauses the robot at its next tick)."""
        with self._lock:
            if self._motion_step is None:
                return
            self._stop_sim_user()
            wiz = self.wizard
            cur = wiz.current if wiz is not None else None
            if cur is not None and cur.state is StepState.COLLECTING and cur.name in ROBOT_STEPS:
                wiz.refuse("sweep stopped: control changed hands")
            self._end_motion()
            self.messages.append("robot motion stopped: control changed hands")

    def _need_wizard(self) -> CalibrationWizard:
        if self.wizard is None:
            raise CalibrationError(self.unavailable or "no calibration wizard")
        return self.wizard

    def _check_can_move(self) -> None:
        """A robot-driven step starts only with the operator's hands off and nothing wrong."""
        loop = self.console.loop
        d = loop.decision
        if loop.operator_enable:
            raise CalibrationError("release Enable first: the sweep moves the robot by "
                                   "itself (hands off the drill)")
        if loop.operator_estop:
            raise CalibrationError("the e-stop is engaged: release and acknowledge it first")
        if d is not None and (d.state != "idle" or d.conditions):
            raise CalibrationError(f"the safety layer is not ready ({d.state}"
                                   + (f": {', '.join(d.conditions)}" if d.conditions else "")
                                   + "): clear and acknowledge it first")

    def _hands_off(self) -> None:
        """The simulator's virtual hand lets go of the drill (a sweep, a simulated user)."""
        if self.simulated:
            self.console.backend.set_hand_target(None)
            self.console._hand_image = None

    def _hand_back(self) -> None:
        if self.simulated:
            self.console.reset_hand()  # the hand on the burr again, no pull

    def _begin_motion(self, step: str) -> None:
        self._motion_step = step
        self._hands_off()
        self.console.loop.begin_calibration_motion()

    def _end_motion(self) -> None:
        if self._motion_step is not None:
            self._motion_step = None
            self.console.loop.end_calibration_motion()
            self._hand_back()

    def restart_from(self, step: str | None) -> None:
        wiz = self._need_wizard()
        if step is None:
            raise CalibrationError("restart: name the step (" + ", ".join(
                s.name for s in wiz.steps) + ")")
        try:
            wiz[step]
        except KeyError as exc:
            raise CalibrationError(str(exc.args[0])) from None
        self._stop_sim_user()
        self._end_motion()
        wiz.restart_from(step)

    def _apply_problem(self) -> str | None:
        if self.wizard is None:
            return self.unavailable or "no calibration wizard"
        if not self.wizard.complete:
            cur = self.wizard.current
            return f"the wizard is not complete (at {cur.title}: {cur.state.value})"
        if not self.wizard.fixture_allowed:
            return "the verification did not pass and was not accepted"
        loop = self.console.loop
        if loop.operator_enable or (loop.decision is not None and loop.decision.state
                                    == "active"):
            return "release Enable first: the geometry is never swapped under the fixture"
        return None

    def apply(self, source: str = "ui") -> dict:
        """Queue the wizard's calibration for the loop (swapped between ticks)."""
        with self._lock:
            why = self._apply_problem()
            if why is not None:
                raise CalibrationError(f"cannot apply the calibration: {why}")
            cs = self.wizard.calibration_set()
            hook = cs.gravity_hook
            if hook is None or not cs.complete:
                raise CalibrationError("cannot apply the calibration: incomplete set "
                                       f"(missing {cs.missing()}, {cs.warnings})")
            reference = None
            if cs.needs_reference_marker:
                reference, T = self._reference_tracking(cs)
            else:
                T = np.asarray(cs.T_image_robot(), dtype=float)
            p = np.asarray(cs.p_ee_tip, dtype=float)
            ids = {k: getattr(cs, k).id for k in ("pivot", "hand_eye", "registration",
                                                  "gravity")}
            self.console.loop.request_calibration(
                T, p, hook, {"source": source, "store": str(self.path), "ids": ids},
                reference=reference)
            self.console.T_image_robot = T.copy()
            self.applied = {"T_image_robot": T.tolist(), "p_ee_tip_mm": p.tolist(),
                            "ids": ids, "source": source}
            return self.applied

    def _reference_tracking(self, cs):
        """The loop's live following of the reference marker for a registration in frame
        ``ref``, and ``T_image_robot`` from the marker's pose now (one read: the two belong
        together); CalibrationError when the marker is not usable now."""
        from ..loop import ReferenceTracking

        marker = self.wizard.ref_marker
        ref = ReferenceTracking(self.tracker, marker,
                                np.array(cs.registration.metrics["T_image_measured"]),
                                cs.T_tracker_robot, stale_s=self.tracker.stale_after_s)
        T, why = ref.T_image_robot()
        if T is None:
            raise CalibrationError(f"cannot apply the calibration: the registration follows "
                                   f"the reference marker, which is not usable now ({why})")
        return ref, T

    # ------------------------------------------------------------------ simulated user
    def simulate(self) -> None:
        """Play the simulated user of the current hand-driven step (simulator only)."""
        if not self.simulated:
            raise CalibrationError("Simulate is for the simulator only: on a real robot the "
                                   "surgeon's hand performs this step")
        wiz = self._need_wizard()
        cur = wiz.current
        if cur is None or cur.name not in SIM_USER_STEPS:
            raise CalibrationError("Simulate: the current step is not performed by a hand "
                                   f"({cur.name if cur else 'complete'})")
        if cur.state is StepState.IDLE:
            cur.start()
        if cur.state is not StepState.COLLECTING:
            raise CalibrationError(f"Simulate: {cur.title} is {cur.state.value} (Retry first)")
        sim = self.console.backend
        self._hands_off()
        self._sim_step = cur.name
        self._sim_count = -1
        if cur.name == "pivot":
            divot = sim.tip_robot()
            geom = sim.config.geometry
            t0 = float(sim.measured_cp().t_s)

            def pivot_user(t):
                a = PIVOT_AMP_RAD
                r = a * math.sin(2 * math.pi * PIVOT_HZ[0] * (t - t0))
                s = a * math.sin(2 * math.pi * PIVOT_HZ[1] * (t - t0) + 0.7)
                sim.teleport(kin.inverse_tip(divot, r, s, geom))

            self._divot = divot
            self._sim_user = pivot_user
        else:
            self._sim_user = self._touch_user

    def _targets_robot(self, step: str) -> np.ndarray:
        T_robot_image = self.console.rig.T_robot_image  # the simulator's ground truth
        pts = self.points["pins"] if step == "registration" else self.points["landmark"][None]
        return apply_T(T_robot_image, pts)

    def _touch_user(self, t) -> None:
        step = self.wizard.current
        if step._home is None:
            return  # the step has not seen the burr at its start yet
        n = len(step._recorded)
        if n == self._sim_count:
            return  # holding still on the point until the wizard records it
        pts = self._targets_robot(step.name)
        k = n
        if k >= len(pts):
            return
        self._sim_count = n
        sim = self.console.backend
        roll, tilt = 0.12 * math.sin(1.3 * k), 0.1 * math.cos(0.7 * k)
        sim.teleport(kin.inverse_tip(pts[k], roll, tilt, sim.config.geometry))

    def _stop_sim_user(self) -> None:
        if self._sim_user is None:
            return
        self._sim_user = None
        if self._sim_step == "pivot":  # back upright over the divot
            sim = self.console.backend
            sim.teleport(kin.inverse_tip(self._divot, 0.0, 0.0, sim.config.geometry))
        self._sim_step = None
        self._hand_back()

    # ------------------------------------------------------------------ driving
    def tick(self) -> None:
        """One wizard step (UI thread, ≈30 Hz); the loop's aborts; the simulated user."""
        if self.wizard is None:
            return
        with self._lock:
            self.tick_count += 1
            wiz = self.wizard
            cur = wiz.current
            loop = self.console.loop
            if self._motion_step is not None and not loop.calibration_motion \
                    and loop._calib_request is None:
                # The loop aborted the sweep (or it never entered): refuse it, say why.
                why = loop.calibration_motion_aborted or "calibration motion ended"
                self._motion_step = None
                if cur is not None and cur.state is StepState.COLLECTING \
                        and cur.name in ROBOT_STEPS:
                    wiz.refuse(f"sweep aborted: {why}")
                self.messages.append(f"robot motion stopped: {why}")
            if self._sim_user is not None:
                if cur is None or cur.name != self._sim_step \
                        or cur.state is not StepState.COLLECTING:
                    self._stop_sim_user()
                else:
                    self._sim_user(float(self.console.backend.measured_cp().t_s))
            wiz.step()
            cur = wiz.current
            if self._motion_step is not None and (
                    cur is None or cur.name != self._motion_step
                    or cur.state is not StepState.COLLECTING):
                st = self.console.backend.operating_state()
                if not st.is_busy or st.state is not OperatingState.ENABLED:
                    self._end_motion()  # the step ended and the robot is back home
            if self._sim_user is not None and (
                    cur is None or cur.state is not StepState.COLLECTING):
                self._stop_sim_user()
