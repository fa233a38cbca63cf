"""The robot-driven steps: the gravity sweep and the hand-eye pose plan (the robot moves
through planned poses after the operator's Start; hands off)."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from ...frames import invert_rigid, relative_rotation_angle
from ...robots import kinematics as kin
from ...robots.base import OperatingState
from ..errors import CalibrationError
from ..gravity import fit_gravity, plan_sweep
from ..handeye import HandEyeThresholds, calibrate_hand_eye, check_pose_diversity
from .settings import Check, HandEyePlanSettings, MotionSettings
from .step import WizardStep, angle_deg, at_least, at_most, mean_pose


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
        if not np.isfinite(self._q_start).all():  # (a NaN start would plan NaN moves)
            self._judge({}, ["no valid measured joints to plan from"])
            return False
        try:
            self._plan_q = self._make_plan(self._q_start)
        except (CalibrationError, ValueError) as exc:
            self._judge({}, [f"cannot plan the poses: {exc}"])
            return False
        if self.motion.command == "move_cp":
            cp = robot.measured_cp()
            if not cp.ok:
                self._judge({}, ["no valid measured pose to plan from"])
                return False
            T_model = kin.forward(self._q_start, self.wizard.geometry)
            T_meas = np.array(cp.T)
            d = float(np.linalg.norm(T_model[:3, 3] - T_meas[:3, 3]))
            a = angle_deg(T_model[:3, :3], T_meas[:3, :3])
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
            if angle_deg(T[:3, :3], T_ref[:3, :3]) > m.settle_tol_deg:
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
        self._T.append(mean_pose(self._accT))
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
        quality["heldout_rms_force_n"] = at_most(fit.heldout_rms_force_n,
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
        self._A.append(mean_pose(self._accA))
        self._B.append(mean_pose(self._accB))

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
                   "rotation_spread_deg": at_least(spread, th.hand_eye_min_rotation_spread_deg)}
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
            rms_mm=at_most(res.rms_mm, th.hand_eye_max_rms_mm),
            rms_deg=at_most(res.rms_deg, th.hand_eye_max_rms_deg),
            heldout_rms_mm=at_most(res.heldout_rms_mm, th.hand_eye_max_heldout_rms_mm),
            heldout_rms_deg=at_most(res.heldout_rms_deg, th.hand_eye_max_heldout_rms_deg))
        if th.hand_eye_refuse_flagged:
            quality["methods_disagree"] = Check(res.methods_disagree, False,
                                                not res.methods_disagree)
            problems += list(res.flags)
        self._judge(quality, problems)

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_hand_eye(self.result, np.array(self._A), np.array(self._B))
        st.save()
