"""The touch steps: pin registration (the burr touches each fiducial in turn) and the
verification touch on a landmark (which alone allows the fixture)."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from ...frames import apply, invert_rigid
from ..errors import CalibrationError
from ..registration import planar_refusal, register_points, rigid_fit
from .settings import REF_PAIR_MAX_DT_S, Check, StepState
from .step import WizardStep, angle_deg, at_least, at_most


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
        if any(angle_deg(Ts[0, :3, :3], Ti[:3, :3]) > s.still_tol_deg for Ti in Ts[1:]):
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
            quality[f"tre_mm[{name}]"] = at_most(v, th.registration_max_tre_mm)
        quality["mirror_fre_mm"] = at_least(res.mirror_fre_mm, th.registration_min_mirror_fre_mm)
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
        quality = {"fre_mm": at_most(fre, th.registration_max_fre_mm),
                   "max_residual_mm": at_most(float(norms.max()), th.registration_max_residual_mm)}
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
        q = {"verification_error_mm": at_most(self.error_mm, th.verification_max_error_mm)}
        problems = []
        if not q["verification_error_mm"].ok:
            problems.append(f"the landmark is {self.error_mm:.2f} mm from where the "
                            "calibration puts the burr: check the burr is seated and the "
                            "reference has not moved; retry the touch or redo the registration")
        self._judge(q, problems)

    def _apply(self) -> None:
        pass  # nothing stored: the wizard's fixture_allowed records it
