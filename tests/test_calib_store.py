"""The calibration store (console/calibration/store.py): one JSON file per setup.

Real results from the simulator (pivot and hand-eye through the simulated tracker, gravity
from the simulated sensor, a paired-point registration of fiducials touched in the robot
frame) go in, are saved atomically, load back with every field equal, and give the chain the
loop needs (``p_ee_tip``, ``T_image_robot``, the gravity hook) matching the ground truth.
Refusals name the file and the field.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from console import __version__
from console.calibration.gravity import fit_gravity, plan_sweep
from console.calibration.handeye import calibrate_hand_eye
from console.calibration.pivot import calibrate_pivot
from console.calibration.registration import register_points
from console.calibration.store import (
    SCHEMA_VERSION,
    CalibrationError,
    CalibrationFileError,
    CalibrationStore,
    StoreThresholds,
    Tool,
)
from console.frames import apply, axis_angle_to_matrix, compose, make_transform
from console.robots import kinematics as kin
from console.robots.sim import SimulatedREMS
from console.tracking.sim_tracker import SimTracker, SimTrackerConfig

TOOL = Tool("4 mm diamond burr", 2.0)
FRAME_S = 1.0 / 335.0


@pytest.fixture(scope="module")
def results():
    robot = SimulatedREMS()
    T_image_robot = make_transform(axis_angle_to_matrix([0.2, 1.0, 0.1], 0.8), [30., 5., 700.])
    tr = SimTracker(robot, SimTrackerConfig(seed=2, T_image_robot=T_image_robot))
    geom = robot.config.geometry
    rng = np.random.default_rng(0)
    # Pivot.
    p0 = robot.tip_robot()
    piv = []
    for _ in range(120):
        r, t = rng.uniform(-0.35, 0.35, 2)
        robot.teleport(kin.inverse_tip(p0, r, t, geom))
        robot.advance(FRAME_S)
        piv.append(tr.pose("drill").T)
    piv = np.array(piv)
    pivot = calibrate_pivot(piv, n_bootstrap=20)
    # Hand-eye.
    A, B = [], []
    for _ in range(22):
        r, t = rng.uniform(-0.6, 0.6, 2)
        robot.teleport(np.array([*rng.uniform(-20, 20, 3), r, t]))
        robot.advance(FRAME_S)
        A.append(robot.measured_cp().T)
        B.append(tr.pose("drill").T)
    A, B = np.array(A), np.array(B)
    he = calibrate_hand_eye(A, B)
    # Gravity.
    Tg, Wg = [], []
    for r, t in plan_sweep((-0.5, 0.5), (-0.4, 0.4), 6, 6):
        robot.teleport(np.array([0.0, 0.0, 0.0, r, t]))
        acc = np.zeros(6)
        for _ in range(10):
            robot.advance(0.001)
            acc += robot.measured_cf().wrench
        Tg.append(robot.measured_cp().T)
        Wg.append(acc / 10)
    Tg, Wg = np.array(Tg), np.array(Wg)
    grav = fit_gravity(Tg, Wg)
    # Registration: pins in the image, touched with the burr (robot frame, 0.05 mm noise).
    pins_robot = p0 + np.array([[30, 0, -10], [-25, 20, -5], [0, -30, 0], [10, 25, -25],
                                [-15, -20, -20], [20, 10, 15.0]])
    pins_image = apply(tr.T_image_robot, pins_robot)
    measured = pins_robot + rng.normal(0, 0.05, pins_robot.shape)
    reg = register_points(pins_image, measured, fle_mm=0.1,
                          targets={"target": apply(tr.T_image_robot, p0)})
    return dict(robot=robot, tr=tr, pivot=(pivot, piv), he=(he, A, B), grav=(grav, Tg, Wg),
                reg=reg)


def _full_store(path, res):
    st = CalibrationStore(path, TOOL, setup="bench 1")
    st.add_pivot(*res["pivot"])
    st.add_hand_eye(*res["he"])
    st.add_gravity(*res["grav"])
    st.add_registration(res["reg"], frame="robot")
    return st


def test_round_trip_every_field(tmp_path, results):
    path = tmp_path / "setup.json"
    st = _full_store(path, results)
    st.save()
    back = CalibrationStore.load(path, TOOL)
    assert back.setup == "bench 1" and back.tool == TOOL
    for kind in ("pivot", "hand_eye", "registration", "gravity"):
        a, b = st.current(kind), back.current(kind)
        assert a.as_dict() == b.as_dict()
        assert b.software_version == __version__ and b.tool == TOOL
        assert b.time_utc.endswith("+00:00")
    doc = json.loads(path.read_text())
    assert doc["schema_version"] == SCHEMA_VERSION
    assert np.array(doc["results"]["pivot"][0]["samples"]["T_tracker_marker"]).shape == \
        results["pivot"][1].shape
    assert doc["results"]["pivot"][0]["metrics"]["rms_3d_mm"] == results["pivot"][0].rms_3d_mm
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed


def test_calibration_set_gives_the_true_chain(tmp_path, results):
    path = tmp_path / "setup.json"
    _full_store(path, results).save()
    cs = CalibrationStore.load(path, TOOL).calibration_set()
    tr, robot = results["tr"], results["robot"]
    assert cs.complete and not cs.warnings and cs.missing() == []
    # p_ee_tip = T_ee_marker @ p_marker_tip ≈ the simulator's burr centre.
    assert np.linalg.norm(cs.p_ee_tip - robot.T_ee_tip[:3, 3]) <= 0.1
    # T_image_robot (robot-frame registration) ≈ the ground truth at the target.
    p = robot.tip_robot()
    assert np.linalg.norm(apply(cs.T_image_robot(), p) - apply(tr.T_image_robot, p)) <= 0.2
    # Gravity hook: removes the load at an in-range pose (ee frame).
    T = robot.measured_cp().T
    w = robot.ground_truth_load(T) + robot.sensor_bias()
    assert np.linalg.norm(cs.compensate(T, w)[:3]) <= 0.1
    assert cs.gravity_hook is not None
    s = cs.summary()
    assert s["registration"]["frame"] == "robot" and s["pivot"]["rms_3d_mm"] > 0


def test_tracker_and_ref_frames(tmp_path, results):
    tr = results["tr"]
    st = _full_store(tmp_path / "a.json", results)
    cs = st.calibration_set()
    T_true = tr.T_image_robot
    # Registration to the reference marker: T_image_ref = T_image_robot T_robot_tracker T_t_ref
    T_image_ref = compose(T_true, tr.T_robot_tracker, tr.T_tracker_ref)
    reg = results["reg"]
    pts_ref = apply(np.linalg.inv(T_image_ref), reg.image_points_mm)
    reg_ref = register_points(reg.image_points_mm, pts_ref, fle_mm=0.1)
    st.add_registration(reg_ref, frame="ref")
    cs = st.calibration_set()
    assert cs.needs_reference_marker
    with pytest.raises(CalibrationError, match="T_tracker_ref"):
        cs.T_image_robot()
    T = cs.T_image_robot(tr.T_tracker_ref)
    p = results["robot"].tip_robot()
    assert np.linalg.norm(apply(T, p) - apply(T_true, p)) <= 0.3  # hand-eye Y error only
    assert len(st.history("registration")) == 2


def test_history_kept_newest_in_force(tmp_path, results):
    path = tmp_path / "h.json"
    st = _full_store(path, results)
    first = st.current("pivot")
    pivot2 = calibrate_pivot(results["pivot"][1][:80], n_bootstrap=0)
    st.add_pivot(pivot2, results["pivot"][1][:80])
    st.save()
    back = CalibrationStore.load(path, TOOL)
    h = back.history("pivot")
    assert [e.id for e in h] == [first.id, st.current("pivot").id]
    assert back.current("pivot").metrics["n_poses"] == 80
    # The registration was measured with the old pivot: refused until re-registered.
    cs = back.calibration_set()
    assert cs.registration_stale and "re-register" in cs.warnings[0]
    with pytest.raises(CalibrationError, match="re-register"):
        cs.T_image_robot()


def test_open_absent_file_is_empty(tmp_path):
    st = CalibrationStore.open(tmp_path / "none.json", TOOL, setup="new")
    cs = st.calibration_set()
    assert cs.missing() == ["pivot", "hand_eye", "registration", "gravity"]
    with pytest.raises(CalibrationError, match="no hand_eye or pivot"):
        _ = cs.p_ee_tip
    with pytest.raises(CalibrationFileError, match="does not exist"):
        CalibrationStore.load(tmp_path / "none.json", TOOL)


# --------------------------------------------------------------------------- refusals


@pytest.fixture
def saved(tmp_path, results):
    path = tmp_path / "s.json"
    _full_store(path, results).save()
    return path, json.loads(path.read_text())


def _refused(path, doc, match, tool=TOOL, thresholds=None):
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match=match) as exc:
        CalibrationStore.load(path, tool, thresholds=thresholds)
    assert str(path) in str(exc.value)
    return str(exc.value)


def test_truncated_json(saved):
    path, _ = saved
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(CalibrationFileError, match="truncated or not JSON") as exc:
        CalibrationStore.load(path, TOOL)
    assert str(path) in str(exc.value)


def test_wrong_schema_and_version(saved):
    path, doc = saved
    _refused(path, {**doc, "schema_version": 2}, r"schema_version: 2: written by a newer")
    _refused(path, {**doc, "schema": "other"}, "schema: 'other'")
    _refused(path, {k: v for k, v in doc.items() if k != "tool"}, "tool: missing")


def test_wrong_tool(saved):
    path, doc = saved
    _refused(path, doc,
             r"tool: calibrated for tool .* \(burr radius 2 mm\).*\(burr radius 3 mm\)",
             tool=Tool("4 mm diamond burr", 3.0))
    # The file says the console's tool but the pivot in force was made with another.
    doc["results"]["pivot"][-1]["tool"]["burr_radius_mm"] = 1.5
    _refused(path, doc, r"results\.pivot\[0\]\.tool: the pivot in force was made with")


def test_matrix_not_rigid(saved):
    path, doc = saved
    doc["results"]["hand_eye"][0]["metrics"]["T_ee_marker"][0][1] += 0.01
    _refused(path, doc, r"results\.hand_eye\[0\]\.metrics\.T_ee_marker: not a rigid")


def test_edited_transform_or_metric_is_caught(saved):
    path, doc = saved
    d = json.loads(json.dumps(doc))
    d["results"]["pivot"][0]["metrics"]["tip_mm"][2] += 0.5
    _refused(path, d, r"results\.pivot\[0\]\.metrics\.rms_3d_mm: .*do not belong")
    d = json.loads(json.dumps(doc))
    d["results"]["registration"][0]["metrics"]["fre_mm"] *= 0.5
    _refused(path, d, r"registration\[0\]\.metrics\.fre_mm: .*do not belong")
    d = json.loads(json.dumps(doc))
    d["results"]["gravity"][0]["metrics"]["rms_force_n"] *= 0.5
    _refused(path, d, r"gravity\[0\]\.metrics\.rms_force_n: .*do not belong")
    d = json.loads(json.dumps(doc))
    d["results"]["hand_eye"][0]["metrics"]["T_ee_marker"][0][3] += 1.0
    _refused(path, d, r"hand_eye\[0\]\.metrics\.rms_mm: .*do not belong")


def test_edited_numbers_the_thresholds_judge_are_caught(saved):
    """The numbers a threshold judges are recomputed from the stored samples at load: an
    edited orientation spread, rank, rotation spread or predicted TRE (which would let a
    result the thresholds refuse pass) is refused naming the field; so is a TRE whose target
    position is not stored (it cannot be checked)."""
    path, doc = saved

    def edited(kind, key, fn):
        d = json.loads(json.dumps(doc))
        m = d["results"][kind][0]["metrics"]
        m[key] = fn(m[key])
        return d

    _refused(path, edited("pivot", "orientation_spread_deg", lambda v: v + 20.0),
             r"pivot\[0\]\.metrics\.orientation_spread_deg: .*do not belong")
    _refused(path, edited("pivot", "rank", lambda v: 5),
             r"pivot\[0\]\.metrics\.rank: 5 but the stored poses give rank 6")
    _refused(path, edited("hand_eye", "rotation_spread_deg", lambda v: [x + 10.0 for x in v]),
             r"hand_eye\[0\]\.metrics\.rotation_spread_deg: .*do not belong")
    _refused(path, edited("registration", "tre_mm", lambda v: {k: x * 0.5 for k, x in v.items()}),
             r"registration\[0\]\.metrics\.tre_mm\.target: .*do not belong")
    _refused(path, edited("registration", "targets_mm", lambda v: {}),
             r"registration\[0\]\.metrics\.tre_mm\.target: no position of this target")


def test_a_load_model_beyond_its_sweep_is_refused(saved):
    """A stored gravity model that would extrapolate beyond its fitted box (margin_rad over
    gravity_max_margin_rad) or accept spin the sweep never had (spin_tol over its limit) is
    refused; a NaN margin or spin tolerance (JSON accepts NaN), which would disable the check
    in the 1 kHz hook, is refused naming the field."""
    path, doc = saved
    for key, value, match in (
            ("margin_rad", 10.0, r"model\.margin_rad: 10 > 0\.05 \(gravity_max_margin_rad\)"),
            ("spin_tol", 0.5, r"model\.spin_tol: 0\.5 > 0\.05 \(gravity_max_spin_tol\)"),
            ("spin_tol", float("nan"), r"metrics\.model: GravityModel\.spin_tol nan: finite"),
            ("margin_rad", -0.1, r"metrics\.model: GravityModel\.margin_rad -0\.1: finite")):
        d = json.loads(json.dumps(doc))
        d["results"]["gravity"][0]["metrics"]["model"][key] = value
        _refused(path, d, match)
    path.write_text(json.dumps(doc))
    CalibrationStore.load(path, TOOL)  # the file as written loads


def test_metrics_failing_thresholds(saved, results):
    path, doc = saved
    _refused(path, doc, r"pivot\[0\]\.metrics\.rms_3d_mm: .* \(pivot_max_rms_3d_mm\)",
             thresholds=StoreThresholds(pivot_max_rms_3d_mm=0.01))
    _refused(path, doc, r"registration\[0\]\.metrics\.tre_mm\.target: predicted TRE",
             thresholds=StoreThresholds(registration_max_tre_mm=0.01))
    _refused(path, doc, r"gravity\[0\]\.metrics\.heldout_rms_force_n",
             thresholds=StoreThresholds(gravity_max_heldout_rms_force_n=1e-4))
    _refused(path, doc, r"hand_eye\[0\]\.metrics\.n_poses: 22 < 30",
             thresholds=StoreThresholds(hand_eye_min_poses=30))
    _refused(path, doc, r"registration\[0\]\.samples\.image_points_mm: \(nearly\) planar "
             r".* \(registration_min_mirror_fre_mm\)",
             thresholds=StoreThresholds(registration_min_mirror_fre_mm=1e4))
    # Adding a failing result is refused too (a refused result cannot be applied).
    st = CalibrationStore(path, TOOL, thresholds=StoreThresholds(pivot_max_rms_3d_mm=0.01))
    with pytest.raises(CalibrationFileError, match="pivot_max_rms_3d_mm"):
        st.add_pivot(*results["pivot"])
    assert st.current("pivot") is None
    reg = results["reg"]
    planar = register_points(reg.image_points_mm[:3], reg.measured_points_mm[:3], fle_mm=0.1,
                             min_mirror_fre_mm=0.0)
    with pytest.raises(CalibrationFileError, match="planar fiducials"):
        st.add_registration(planar, frame="robot")


def test_malformed_entries(saved):
    path, doc = saved
    d = json.loads(json.dumps(doc))
    del d["results"]["gravity"][0]["samples"]["w_ee"]
    _refused(path, d, r"gravity\[0\]\.samples\.w_ee: missing")
    d = json.loads(json.dumps(doc))
    d["results"]["pivot"][0]["metrics"]["rms_3d_mm"] = None
    _refused(path, d, r"pivot\[0\]\.metrics\.rms_3d_mm: expected a finite number")
    d = json.loads(json.dumps(doc))
    d["results"]["drilling"] = []
    _refused(path, d, r"results: unknown kind")
    d = json.loads(json.dumps(doc))
    d["results"]["registration"][0]["info"]["frame"] = "camera"
    _refused(path, d, r"registration\[0\]\.info\.frame: 'camera'")
    d = json.loads(json.dumps(doc))
    d["results"]["pivot"].append(dict(d["results"]["pivot"][0], id="x",
                                      time_utc="2000-01-01T00:00:00+00:00"))
    _refused(path, d, r"pivot\[1\]\.time_utc: .* before the previous")
    path.write_text("[1, 2]")
    with pytest.raises(CalibrationFileError, match="expected a JSON object"):
        CalibrationStore.load(path, TOOL)


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, results, monkeypatch):
    path = tmp_path / "a.json"
    st = _full_store(path, results)
    st.save()
    before = path.read_text()
    import console.calibration.store as store_mod

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(store_mod.os, "replace", boom)
    st.add_pivot(calibrate_pivot(results["pivot"][1][:60], n_bootstrap=0),
                 results["pivot"][1][:60])
    with pytest.raises(OSError, match="disk full"):
        st.save()
    assert path.read_text() == before
    assert not list(tmp_path.glob(".*.tmp"))


def test_tool_validation():
    with pytest.raises(CalibrationError, match="burr_radius_mm"):
        Tool("x", 0.0)
    with pytest.raises(CalibrationError, match="name"):
        Tool("", 1.0)


def test_thresholds_are_validated_and_the_planar_guard_must_bite():
    from console.calibration.wizard import WizardThresholds

    with pytest.raises(CalibrationError, match="StoreThresholds.pivot_max_rms_3d_mm"):
        StoreThresholds(pivot_max_rms_3d_mm=float("nan"))  # NaN would disable the check
    for cls in (StoreThresholds, WizardThresholds):
        with pytest.raises(CalibrationError, match="must be 0.*above registration_max_fre"):
            cls(registration_min_mirror_fre_mm=0.5)          # a flipped image would pass
        assert cls(registration_min_mirror_fre_mm=0.0).registration_min_mirror_fre_mm == 0.0
