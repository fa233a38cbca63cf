"""The guided calibration wizard (console/calibration/wizard.py) end to end in the simulator.

Fast stepped mode: each tick the test advances the simulated REMS by ``DT`` itself
(``sim.advance``), plays the simulated user, then calls ``wizard.step()``; no threads, no
real time. The SimTracker is built on the simulator (its ground truth: ``T_ee_marker``,
``T_robot_tracker``, ``p_marker_tip``, ``T_image_robot``).

The simulated user (a choice, stated here):

* **pivot**: a divot constrains the burr centre; the user's pivoting is scripted by
  ``teleport``-ing the robot every tick to ``inverse_tip(divot, roll(t), tilt(t))`` on a
  Lissajous cone of ±20° (the sim's admittance cannot rotate the tool from a hand force at
  the burr). A slipping user adds 3 mm to the divot for 0.2 s every second.
* **touching pins / the landmark**: the user moves the burr onto each pin with ``move_jp``
  to ``inverse_tip(pin, roll, tilt)`` (a slightly different wrist orientation per pin) and
  holds it there (the robot is still) until the wizard records it. The virtual hand
  (``set_hand_target``) converges too slowly (G·k = 0.3 /s) to be worth the test time.

Recovered against the ground truth: tip ≤ 0.05 mm, hand-eye ≤ 0.2 mm / 0.1°, registration
TRE at the targets ≤ 0.3 mm (actual and predicted), gravity held-out and true-load residual
≤ 0.05 N. Refusals: too little pose diversity, an outlier-ridden and a noisy pivot, a wrong
pin; none can be accepted and retry works; a failed verification keeps the fixture off.

The process solver (``solver=``, :func:`console.calibration.solver.make_process_solver`, as the
console runs it): the same full run, the test not advancing the simulator while a step is
solving (so both runs see the same samples), gives the inline run's numbers to 1e-9; a
solver refusal arrives as inline; refuse while solving drops the solve.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import time

import numpy as np
import pytest

from console.calibration.errors import CalibrationError
from console.calibration.gravity import roll_tilt_from_pose
from console.calibration.solver import make_process_solver, warm_up
from console.calibration.store import CalibrationStore, Tool
from console.calibration.wizard import (
    CalibrationWizard,
    GravitySweepSettings,
    HandEyePlanSettings,
    MotionSettings,
    PivotSettings,
    StepState,
    TouchSettings,
    WizardSettings,
)
from console.frames import apply, axis_angle_to_matrix, invert, make_transform
from console.robots import kinematics as kin
from console.robots.sim import SimulatedREMS
from console.tracking.sim_tracker import SimTracker, SimTrackerConfig

TOOL = Tool("4 mm diamond burr", 2.0)
DT = 0.002  # s per tick
T_IMAGE_ROBOT = make_transform(axis_angle_to_matrix([0.2, 1.0, 0.1], 0.8), [30.0, 5.0, 700.0])
FAST = MotionSettings(speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.06)
SETTINGS = WizardSettings(
    gravity=GravitySweepSettings(motion=FAST),
    hand_eye=HandEyePlanSettings(motion=MotionSettings(
        speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.1)),
)
PIN_OFFSETS = np.array([[30, 0, -10], [-25, 20, -5], [0, -30, 0], [10, 25, -25],
                        [-15, -20, -20], [20, 10, 15.0]])
TARGET_OFFSETS = {"Facial Nerve": [5.0, -5.0, -10.0], "Sigmoid Sinus": [-10.0, 8.0, -15.0]}
LANDMARK_OFFSET = np.array([12.0, -12.0, -8.0])


class World:
    """The simulator, its tracker, the pins/targets/landmark and a store."""

    def __init__(self, tmp_path, *, seed=0, sigma_mm=0.02, store=None):
        self.robot = SimulatedREMS()
        self.tracker = SimTracker(self.robot, SimTrackerConfig(
            seed=seed, T_image_robot=T_IMAGE_ROBOT, fiducial_sigma_mm=sigma_mm))
        self.geom = self.robot.config.geometry
        self.p0 = self.robot.tip_robot()  # the home burr centre: the divot
        self.pins_robot = self.p0 + PIN_OFFSETS
        self.pins_image = apply(self.tracker.T_image_robot, self.pins_robot)
        self.targets_robot = {k: self.p0 + v for k, v in TARGET_OFFSETS.items()}
        self.targets_image = {k: apply(self.tracker.T_image_robot, v)
                              for k, v in self.targets_robot.items()}
        self.landmark_robot = self.p0 + LANDMARK_OFFSET
        self.landmark_image = apply(self.tracker.T_image_robot, self.landmark_robot)
        self.store = store or CalibrationStore(tmp_path / "setup.json", TOOL, setup="bench")
        self.robot.state_command("enable")
        self.t = 0.0
        self.solving_seen: list[str] = []  # instructions seen while a step was solving

    def wizard(self, **kw) -> CalibrationWizard:
        kw.setdefault("settings", SETTINGS)
        return CalibrationWizard(
            self.robot, self.tracker, self.store, fiducials_image_mm=self.pins_image,
            fiducial_labels=[f"pin{i + 1}" for i in range(len(self.pins_image))],
            targets_image_mm=self.targets_image, landmark_image_mm=self.landmark_image,
            landmark_name="spine of Henle", **kw)

    def tick(self, wiz, user=None):
        if user is not None:
            user(self.t)
        self.robot.advance(DT)
        self.t += DT
        wiz.step()
        cur = wiz.current
        if cur is not None and cur.solving:
            # A solver process: step() returned at once; wait for the result without
            # advancing the simulator (the run stays the inline run, sample for sample).
            self.solving_seen.append(cur.instruction)
            while cur.solving:
                time.sleep(0.002)
                wiz.step()

    def run(self, wiz, user=None, max_s=120.0):
        """Tick until the current step stops collecting; returns that step."""
        step = wiz.current
        for _ in range(int(max_s / DT)):
            if step.state is not StepState.COLLECTING:
                return step
            self.tick(wiz, user)
        raise AssertionError(f"{step.title} still collecting after {max_s} s: "
                             f"{step.instruction}")

    # ---------------------------------------------------------------- the simulated user
    def pivoting(self, slip_mm=0.0, amp_rad=0.35):
        """A user pivoting about the divot (teleport on a Lissajous cone)."""
        def user(t):
            r = amp_rad * math.sin(2 * math.pi * 0.23 * t)
            s = amp_rad * math.sin(2 * math.pi * 0.31 * t + 0.7)
            divot = self.p0.copy()
            if slip_mm and (t % 1.0) > 0.8:
                divot[0] += slip_mm  # the burr left the divot
            self.robot.teleport(kin.inverse_tip(divot, r, s, self.geom))
        return user

    def touch(self, wiz, points_robot, count=lambda step: len(step._recorded)):
        """Touch each point in turn (move_jp there, hold until the wizard records it)."""
        step = wiz.current
        for k, p in enumerate(points_robot):
            before = count(step)
            roll, tilt = 0.12 * math.sin(1.3 * k), 0.1 * math.cos(0.7 * k)
            self.robot.move_jp(kin.inverse_tip(p, roll, tilt, self.geom), speed=1.0)
            for _ in range(int(10.0 / DT)):
                self.tick(wiz)
                if count(step) > before or step.state is not StepState.COLLECTING:
                    break
            else:
                raise AssertionError(f"touch {k} never recorded: {step.instruction}")
        return step


def _err(T_est, T_true):
    d = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    R = T_est[:3, :3].T @ T_true[:3, :3]
    return d, math.degrees(math.acos(min(1.0, (np.trace(R) - 1) / 2)))


# ---------------------------------------------------------------------------- end to end


def _full_run(w: World, wiz: CalibrationWizard):
    assert [s.name for s in wiz.steps] == ["gravity", "hand_eye", "pivot", "registration",
                                           "verification"]
    log = {}
    for name in ("gravity", "hand_eye"):
        assert wiz.current.name == name and wiz.current.state is StepState.IDLE
        assert "Start" in wiz.current.instruction
        wiz.start()
        step = w.run(wiz)
        assert step.state is StepState.REVIEW, step.problems
        log[name] = dict(step.quality)
        wiz.accept()
    # Let the robot finish returning home before the user takes over.
    while w.robot.is_busy:
        w.tick(wiz)
    wiz.start()
    step = w.run(wiz, w.pivoting())
    assert step.name == "pivot" and step.state is StepState.REVIEW, step.problems
    assert step.live["rms_3d_mm"] is not None and step.counts["samples"][0] >= 150
    log["pivot"] = dict(step.quality)
    wiz.accept()
    w.robot.teleport(kin.inverse_tip(w.p0, 0.0, 0.0, w.geom))
    wiz.start()
    seen_live = []
    step = wiz.current
    for k, p in enumerate(w.pins_robot):
        w.touch(wiz, [p])
        seen_live.append(step.live.get("fre_mm"))
        if k < len(w.pins_robot) - 1:
            assert step.state is StepState.COLLECTING
            assert f"pin{k + 2}" in step.instruction
    assert step.state is StepState.REVIEW, step.problems
    assert seen_live[:2] == [None, None] and all(v is not None for v in seen_live[2:])
    log["registration"] = dict(step.quality)
    wiz.accept()
    assert not wiz.fixture_allowed
    wiz.start()
    step = w.touch(wiz, [w.landmark_robot])
    assert step.state is StepState.REVIEW, step.problems
    assert not wiz.fixture_allowed  # passed, not yet accepted
    wiz.accept()
    return w, wiz, log


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    w = World(tmp_path_factory.mktemp("wiz"))
    return _full_run(w, w.wizard())


@pytest.fixture(scope="module")
def process_solver():
    ex = make_process_solver()
    ex.submit(warm_up).result(timeout=60)  # the worker up, the solvers imported
    yield ex
    ex.shutdown(wait=True, cancel_futures=True)


def test_full_run_recovers_ground_truth(full_run):
    w, wiz, log = full_run
    assert wiz.complete and wiz.fixture_allowed and wiz.current is None
    cs = wiz.calibration_set()
    assert cs.complete and not cs.warnings
    tr = w.tracker
    # Pivot: tip in the marker frame.
    tip_err = float(np.linalg.norm(cs.p_marker_tip - tr.p_marker_tip))
    assert tip_err <= 0.05, tip_err
    # Hand-eye and robot-world.
    x_mm, x_deg = _err(cs.T_ee_marker, tr.T_ee_marker)
    y_mm, y_deg = _err(cs.T_robot_tracker, tr.T_robot_tracker)
    assert x_mm <= 0.2 and x_deg <= 0.1, (x_mm, x_deg)
    assert y_deg <= 0.1, y_deg
    p_ee_err = float(np.linalg.norm(cs.p_ee_tip - tr.p_ee_tip))
    assert p_ee_err <= 0.1, p_ee_err
    # Registration: actual and predicted TRE at the targets.
    T = cs.T_image_robot()
    for name, p_robot in w.targets_robot.items():
        tre = float(np.linalg.norm(apply(T, p_robot) - w.targets_image[name]))
        assert tre <= 0.3, (name, tre)
        assert log["registration"][f"tre_mm[{name}]"].value <= 0.3
    # Gravity: held-out residual and against the true load at unseen in-box poses.
    assert log["gravity"]["heldout_rms_force_n"].value <= 0.05
    model = cs.gravity_model
    rng = np.random.default_rng(3)
    errs = []
    for r, t in zip(rng.uniform(-0.55, 0.55, 20), rng.uniform(-0.45, 0.45, 20), strict=True):
        T_ee = kin.forward(np.array([0.0, 0.0, 0.0, r, t]), w.geom)
        truth = w.robot.ground_truth_load(T_ee) + w.robot.sensor_bias()
        errs.append(model.predict(T_ee)[:3] - truth[:3])
    g_rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    assert g_rms <= 0.05, g_rms
    print(f"\nrecovery: tip {tip_err:.4f} mm; hand-eye X {x_mm:.4f} mm / {x_deg:.4f}°, "
          f"Y {y_mm:.4f} mm / {y_deg:.4f}°; p_ee_tip {p_ee_err:.4f} mm; gravity held-out "
          f"{log['gravity']['heldout_rms_force_n'].value:.4f} N, vs truth {g_rms:.4f} N; "
          f"TRE {[round(float(np.linalg.norm(apply(T, p) - w.targets_image[n])), 4) for n, p in w.targets_robot.items()]}")  # noqa: E501


def test_full_run_quality_and_store(full_run):
    w, wiz, log = full_run
    for name, q in log.items():
        assert q and all(c.ok for c in q.values()), (name, q)
        for metric, (value, threshold, ok) in q.items():  # (value, threshold, ok) tuples
            assert ok is True and threshold is not None and value is not None, metric
    he = log["hand_eye"]
    assert he["n_poses"].value >= 20 and he["rotation_spread_deg"].value >= 30.0
    back = CalibrationStore.load(w.store.path, TOOL)  # saved, and it loads with its checks
    for kind in ("gravity", "hand_eye", "pivot", "registration"):
        assert back.current(kind) is not None
    assert back.current("registration").info["frame"] == "robot"
    snap = wiz.snapshot()
    assert snap["fixture_allowed"] and snap["complete"] and snap["current"] is None
    assert [s["state"] for s in snap["steps"]] == ["accepted"] * 5
    ver = snap["steps"][-1]
    assert ver["quality"]["verification_error_mm"]["ok"]
    # The gravity sweep kept the wrist in its box and returned the robot home.
    rt = roll_tilt_from_pose(np.array(back.current("gravity").samples["T_robot_ee"]))
    assert rt[:, 0].min() >= -0.61 and rt[:, 1].max() <= 0.51


# ---------------------------------------------------------------------------- refusals


def test_sweep_by_move_jp_gives_the_same_gravity_fit_as_by_move_cp(tmp_path):
    """Both commands reach the same planned poses: the fits agree (the sensor noise is the
    same seeded stream only in distribution, so to its level)."""
    fits = {}
    for command in ("move_cp", "move_jp"):
        w = World(tmp_path / command, seed=2)
        motion = dataclasses.replace(FAST, command=command)
        wiz = w.wizard(steps=("gravity",), settings=WizardSettings(
            gravity=GravitySweepSettings(motion=motion)))
        wiz.start()
        step = w.run(wiz)
        assert step.state is StepState.REVIEW, (command, step.problems)
        fits[command] = step.result
    a, b = fits["move_cp"], fits["move_jp"]
    assert a.n_poses == b.n_poses
    assert abs(a.mass_kg - b.mass_kg) < 0.01
    with pytest.raises(CalibrationError, match="move_cp or move_jp"):
        MotionSettings(command="servo_cp")


def test_sweep_refuses_a_kinematic_model_that_does_not_match_the_robot(tmp_path):
    """move_cp goals come from the model: a model whose flange is 10 mm off the measured
    pose (a wrong arm length) is refused before anything moves."""
    w = World(tmp_path)
    wrong = dataclasses.replace(w.geom, arm_length=w.geom.arm_length + 10.0)
    wiz = w.wizard(steps=("gravity",), geometry=wrong)
    q0 = np.array(w.robot.measured_js().position)
    wiz.start()
    step = w.run(wiz)
    assert step.state is StepState.FAILED
    assert any("kinematic model" in p for p in step.problems), step.problems
    np.testing.assert_allclose(w.robot.measured_js().position, q0)  # nothing moved


@pytest.mark.parametrize("command", ["move_cp", "move_jp"])
def test_sweep_refuses_joints_it_cannot_plan_from(tmp_path, monkeypatch, command):
    """A robot whose measured joints are not finite: the sweep fails saying so, whichever
    command it moves by, and nothing is commanded (a NaN start planned NaN moves, and
    move_jp's refusal then escaped the step on the UI thread)."""
    from console.robots.base import JointState

    w = World(tmp_path)
    motion = dataclasses.replace(FAST, command=command)
    wiz = w.wizard(steps=("gravity",), settings=WizardSettings(
        gravity=GravitySweepSettings(motion=motion)))
    good = w.robot.measured_js()
    bad = JointState(good.t_s, np.full_like(good.position, np.nan), good.velocity,
                     good.names)
    monkeypatch.setattr(w.robot, "measured_js", lambda: bad)
    sent = []
    for name in ("move_jp", "move_cp"):
        monkeypatch.setattr(w.robot, name, lambda *a, _n=name, **k: sent.append(_n))
    wiz.start()
    step = w.run(wiz)
    assert step.state is StepState.FAILED
    assert any("no valid measured joints" in p for p in step.problems), step.problems
    assert sent == []


def test_hand_eye_with_too_little_diversity_is_refused_then_retried(tmp_path):
    w = World(tmp_path, seed=4)
    small = HandEyePlanSettings(roll_deg=10.0, tilt_deg=10.0, n_roll=3, n_tilt=3,
                                motion=FAST)
    wiz = w.wizard(steps=("hand_eye",), settings=WizardSettings(hand_eye=small))
    wiz.start()
    step = w.run(wiz)
    assert step.state is StepState.FAILED
    assert not step.quality["n_poses"].ok and not step.quality["rotation_spread_deg"].ok
    assert "Retry" in step.instruction and not step.can_accept
    with pytest.raises(CalibrationError, match="cannot accept"):
        wiz.accept()
    assert w.store.current("hand_eye") is None  # nothing applied
    while w.robot.is_busy:
        w.tick(wiz)
    wiz.retry(roll_deg=35.0, tilt_deg=35.0, n_roll=5, n_tilt=5)
    step = w.run(wiz)
    assert step.state is StepState.REVIEW, step.problems
    wiz.accept()
    assert w.store.current("hand_eye") is not None and wiz.complete
    assert not wiz.fixture_allowed  # no verification in this wizard


def test_outlier_ridden_pivot_is_refused_then_retried(tmp_path):
    w = World(tmp_path, seed=5)
    wiz = w.wizard(steps=("pivot",),
                   settings=WizardSettings(pivot=PivotSettings(n_bootstrap=20)))
    wiz.start()
    step = w.run(wiz, w.pivoting(slip_mm=3.0))
    assert step.state is StepState.FAILED
    assert not (step.quality["rms_3d_mm"].ok and step.quality["outlier_fraction"].ok)
    with pytest.raises(CalibrationError):
        step.accept()
    assert w.store.current("pivot") is None
    wiz.retry()
    step = w.run(wiz, w.pivoting())
    assert step.state is StepState.REVIEW, step.problems
    step.accept()
    assert w.store.current("pivot") is not None


def test_noisy_pivot_is_refused_and_operator_refusal_blocks_accept(tmp_path):
    w = World(tmp_path, seed=6, sigma_mm=0.3)
    wiz = w.wizard(steps=("pivot",),
                   settings=WizardSettings(pivot=PivotSettings(n_bootstrap=0,
                                                               target_samples=60)))
    wiz.start()
    step = w.run(wiz, w.pivoting())
    assert step.state is StepState.FAILED and not step.quality["rms_3d_mm"].ok
    wiz.refuse("noisy tracker")
    assert step.state is StepState.REFUSED
    with pytest.raises(CalibrationError):
        wiz.accept()
    assert w.store.current("pivot") is None


@pytest.fixture()
def calibrated(full_run, tmp_path):
    """A fresh world whose store holds the full run's gravity, hand-eye and pivot (the same
    simulated scene: the ground truth is deterministic)."""
    doc = json.loads(full_run[0].store.path.read_text())
    doc["results"]["registration"] = []
    path = tmp_path / "setup.json"
    path.write_text(json.dumps(doc))
    return World(tmp_path, seed=7, store=CalibrationStore.load(path, TOOL))


def test_wrong_pin_is_refused_retry_works_and_failed_verification_blocks_fixture(calibrated):
    w = calibrated
    wiz = w.wizard(steps=("registration", "verification"))
    wiz.start()
    wrong = w.pins_robot.copy()
    wrong[[1, 2]] = wrong[[2, 1]]  # pins 2 and 3 swapped
    step = w.touch(wiz, wrong)
    assert step.state is StepState.FAILED
    assert not step.quality["fre_mm"].ok and not step.quality["max_residual_mm"].ok
    with pytest.raises(CalibrationError):
        wiz.accept()
    assert w.store.current("registration") is None
    wiz.retry()
    step = w.touch(wiz, w.pins_robot)
    assert step.state is StepState.REVIEW, step.problems
    wiz.accept()
    # Verification: a touch 4 mm beside the landmark fails; the fixture stays off.
    wiz.start()
    step = w.touch(wiz, [w.landmark_robot + [4.0, 0.0, 0.0]])
    assert step.state is StepState.FAILED
    assert 3.8 < step.quality["verification_error_mm"].value < 4.2
    assert not wiz.fixture_allowed
    with pytest.raises(CalibrationError):
        wiz.accept()
    assert not wiz.fixture_allowed
    wiz.retry()
    step = w.touch(wiz, [w.landmark_robot])
    assert step.state is StepState.REVIEW and step.quality["verification_error_mm"].value < 0.2
    wiz.accept()
    assert wiz.fixture_allowed
    wiz.restart_from("verification")  # redoing a step withdraws the permission
    assert not wiz.fixture_allowed


def test_planar_pins_are_refused_with_the_reason(calibrated):
    w = calibrated
    # Four pins in one plane through the divot (robot frame), so in the image too.
    w.pins_robot = w.p0 + np.array([[30, 0, -10], [-25, 20, -10], [0, -30, -10.0],
                                    [10, 25, -10]])
    w.pins_image = apply(w.tracker.T_image_robot, w.pins_robot)
    wiz = w.wizard(steps=("registration",))
    wiz.start()
    step = w.touch(wiz, w.pins_robot)
    assert step.state is StepState.FAILED
    assert not step.quality["mirror_fre_mm"].ok and step.quality["fre_mm"].ok
    assert any("planar" in p and "mirror" in p for p in step.problems), step.problems
    with pytest.raises(CalibrationError):
        wiz.accept()


def test_reference_frame_registration_verified_where_the_anatomy_is_at_the_touch(calibrated):
    """Registered to the reference marker; the holder then moves 1.5 mm against the robot
    before the landmark is touched: the touch is mapped with the marker's pose at the touch
    (as the loop maps the burr), so the verification passes where the pose at Start would
    put the landmark 1.5 mm off (beyond the 1 mm limit)."""
    w = calibrated
    wiz = w.wizard(steps=("registration", "verification"), settings=dataclasses.replace(
        SETTINGS, registration=TouchSettings(frame="ref")))
    wiz.start()
    step = w.touch(wiz, w.pins_robot)
    assert step.state is StepState.REVIEW, step.problems
    wiz.accept()
    assert w.store.calibration_set().needs_reference_marker
    wiz.start()
    moved = w.tracker.T_robot_ref
    moved[:3, 3] += [1.5, 0.0, 0.0]
    w.tracker.move_reference(moved)
    landmark_robot = apply(invert(w.tracker.T_image_robot), w.landmark_image)
    step = w.touch(wiz, [landmark_robot])
    assert step.state is StepState.REVIEW, step.problems
    assert step.quality["verification_error_mm"].value < 0.3
    wiz.accept()
    assert wiz.fixture_allowed


def test_unordered_pins_and_tracker_frame(calibrated):
    w = calibrated
    wiz = w.wizard(steps=("registration",), settings=WizardSettings(
        registration=TouchSettings(unordered=True, frame="tracker")))
    wiz.start()
    order = [3, 0, 5, 1, 4, 2]
    step = w.touch(wiz, w.pins_robot[order])
    assert step.state is StepState.REVIEW, step.problems
    assert step.result.matching is not None
    wiz.accept()
    cs = w.store.calibration_set()
    assert cs.registration_frame == "tracker"
    T = cs.T_image_robot()
    for name, p in w.targets_robot.items():
        assert np.linalg.norm(apply(T, p) - w.targets_image[name]) <= 0.3, name


def test_robot_step_waits_while_disabled(tmp_path):
    w = World(tmp_path)
    wiz = w.wizard(steps=("gravity",))
    w.robot.state_command("disable")
    wiz.start()
    for _ in range(50):
        w.tick(wiz)
    step = wiz.current
    assert step.state is StepState.COLLECTING and "not enabled" in step.instruction
    assert step.counts["poses"][0] == 0
    w.robot.state_command("enable")
    for _ in range(2000):
        w.tick(wiz)
    assert step.counts["poses"][0] >= 1
    wiz.refuse("stop")
    assert step.state is StepState.REFUSED
    for _ in range(5):
        w.tick(wiz)
    assert not w.robot.is_busy


# ---------------------------------------------------------------------------- process solver


def _assert_same(a, b, where="result"):
    """Same values to 1e-9 (arrays, floats), recursively through dataclasses and objects."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.shape == b.shape, where
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9, err_msg=where)
    elif isinstance(a, float | np.floating):
        assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-9, (where, a, b)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif hasattr(a, "__dict__") and not isinstance(a, type):
        assert type(a) is type(b), where
        _assert_same(vars(a), vars(b), where)
    else:
        assert a == b, (where, a, b)


def test_process_solver_full_run_matches_inline(full_run, process_solver, tmp_path):
    w_in, wiz_in, log_in = full_run
    w = World(tmp_path)
    w, wiz, log = _full_run(w, w.wizard(solver=process_solver))
    assert wiz.complete and wiz.fixture_allowed
    # Each solving step returned from step() before its result, and said so.
    assert len(w.solving_seen) == 4, w.solving_seen
    assert all("solving…" in m for m in w.solving_seen)
    for name in ("gravity", "hand_eye", "pivot", "registration"):
        assert wiz[name].result is not None
        _assert_same(wiz_in[name].result, wiz[name].result, name)
        _assert_same({k: c.value for k, c in log_in[name].items()},
                     {k: c.value for k, c in log[name].items()}, f"{name}.quality")
    a, b = wiz_in.calibration_set(), wiz.calibration_set()
    np.testing.assert_allclose(b.T_image_robot(), a.T_image_robot(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.p_ee_tip, a.p_ee_tip, rtol=0, atol=1e-9)


def _pivot_then_finish(w: World, wiz: CalibrationWizard):
    wiz.start()
    user = w.pivoting()
    for _ in range(300):  # 0.6 s of pivoting: too few poses
        user(w.t)
        w.robot.advance(DT)
        w.t += DT
        wiz.step()
    wiz.finish()
    return wiz.current


def test_process_solver_refusal_as_inline_and_refuse_while_solving(tmp_path, process_solver):
    got = []
    for solver in (None, process_solver):
        w = World(tmp_path, seed=8)
        wiz = w.wizard(steps=("pivot",), solver=solver)
        step = _pivot_then_finish(w, wiz)
        assert step.solving is (solver is not None)
        while step.solving:
            time.sleep(0.002)
            wiz.step()
        got.append((step.state, list(step.problems),
                    {k: (c.value, c.threshold, c.ok) for k, c in step.quality.items()}))
    assert got[0][0] is StepState.FAILED and not got[0][2]["n_poses"][2]
    assert got[1] == got[0]
    # Refuse while solving: the solve is dropped, its result never applied; retry works.
    w = World(tmp_path, seed=8)
    wiz = w.wizard(steps=("pivot",), solver=process_solver)
    step = _pivot_then_finish(w, wiz)
    assert step.state is StepState.COLLECTING and step.solving
    assert "solving…" in step.instruction and step.as_dict()["solving"]
    assert step.counts["solving"] is True
    with pytest.raises(CalibrationError, match="while solving"):
        wiz.finish()
    fut = step._pending.future
    wiz.refuse("changed my mind")
    assert step.state is StepState.REFUSED and not step.solving
    concurrent.futures.wait([fut], timeout=30)
    for _ in range(3):
        wiz.step()
    assert step.state is StepState.REFUSED and step.result is None and not step.quality
    with pytest.raises(CalibrationError):
        wiz.accept()
    wiz.retry()
    assert step.state is StepState.COLLECTING and not step.solving


def test_an_idle_wizard_does_not_read_the_robot_each_tick(tmp_path, monkeypatch):
    """The UI ticks the wizard at 30 Hz whether or not a calibration runs: idle, a tick
    reads nothing (the read takes the simulator's lock, which made the loop's compiled run
    return to Python); a started step reads the clock at its start and at every tick."""
    world = World(tmp_path)
    wiz = world.wizard()
    reads = []
    measured_cp = world.robot.measured_cp
    monkeypatch.setattr(world.robot, "measured_cp", lambda: (reads.append(1), measured_cp())[1])
    for _ in range(10):
        world.robot.advance(DT)
        wiz.step()
    assert reads == [] and wiz.current.state is StepState.IDLE
    world.robot.advance(DT)
    wiz.current.start()
    assert len(reads) == 1  # the start's own time, read then (not a stale tick's)
    start_t = wiz._now()
    assert start_t == pytest.approx(float(measured_cp().t_s))
    for _ in range(3):
        world.tick(wiz)
    assert len(reads) >= 4  # each collecting tick reads the clock (the step may read more)
