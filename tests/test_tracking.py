"""The tracker protocol and the simulator's optical tracker (console/tracking/).

Known answers against the simulator's ground truth: pivoting the simulated drill about a
fixed burr centre while the tracker reports the drill marker, ``calibrate_pivot`` recovers
the true ``p_marker_tip``; the hand-eye solver recovers the true ``T_ee_marker`` and
``T_robot_tracker``; the pose noise matches the fiducial model's first-order statistics;
dropouts, line of sight, field of view and freezing make poses invalid (stale after the age
limit), never zeros.
"""

from __future__ import annotations

import numpy as np
import pytest

from console.calibration.handeye import calibrate_hand_eye
from console.calibration.pivot import calibrate_pivot
from console.frames import apply, compose, invert_rigid, rotation_angle_between
from console.robots import kinematics as kin
from console.robots.sim import SimulatedREMS
from console.tracking import MarkerPose, Tracker, invalid_pose, mark_stale
from console.tracking.sim_tracker import SimTracker, SimTrackerConfig

FRAME_S = 1.0 / 335.0


def _pivot_poses(robot, tracker, n, half_angle_rad, seed=1):
    """Pivot the drill about its current burr centre: ``n`` random (roll, tilt) within
    ``half_angle_rad``; returns the tracker's drill poses (n, 4, 4)."""
    geom = robot.config.geometry
    p0 = robot.tip_robot()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        roll, tilt = rng.uniform(-half_angle_rad, half_angle_rad, 2)
        robot.teleport(kin.inverse_tip(p0, roll, tilt, geom))
        robot.advance(FRAME_S)
        p = tracker.pose("drill")
        assert p.ok, p.status
        out.append(p.T_tracker_marker)
    return np.array(out)


def test_protocol_and_ground_truth_chain():
    robot = SimulatedREMS()
    tr = SimTracker(robot)
    assert isinstance(tr, Tracker)
    assert tr.markers() == ("drill", "ref")
    # The ground truth closes: T_image_robot = T_image_ref T_ref_tracker T_tracker_robot.
    np.testing.assert_allclose(tr.T_image_robot, np.eye(4), atol=1e-9)
    T_true = tr.true_pose("drill")
    expect = compose(tr.T_tracker_robot, robot.measured_cp().T, tr.T_ee_marker)
    np.testing.assert_allclose(T_true, expect, atol=1e-12)
    # The burr centre seen through the marker is the robot's burr centre.
    p_tracker_tip = apply(T_true, tr.p_marker_tip)
    np.testing.assert_allclose(apply(tr.T_robot_tracker, p_tracker_tip), robot.tip_robot(),
                               atol=1e-9)
    with pytest.raises(KeyError, match="drill, ref"):
        tr.pose("Drill")


def test_scene_follows_a_given_registration():
    robot = SimulatedREMS()
    T_image_robot = np.eye(4)
    T_image_robot[:3, 3] = [10.0, -20.0, 600.0]
    tr = SimTracker(robot, SimTrackerConfig(T_image_robot=T_image_robot))
    np.testing.assert_allclose(tr.T_image_robot, T_image_robot, atol=1e-9)


def test_pivot_recovers_the_true_tip():
    """The docs/calibration.md scenario: 0.02 mm fiducial noise, 200 poses, ≈30° cone → tip
    ≤ 0.05 mm."""
    robot = SimulatedREMS()
    tr = SimTracker(robot, SimTrackerConfig(seed=3))
    T = _pivot_poses(robot, tr, 200, np.radians(21.0))
    res = calibrate_pivot(T, n_bootstrap=50)
    err = float(np.linalg.norm(res.tip_mm - tr.p_marker_tip))
    assert err <= 0.05, err
    # The pivot point is the burr centre in the tracker frame.
    p_tracker_tip = apply(tr.T_tracker_robot, robot.tip_robot())
    assert np.linalg.norm(res.pivot_mm - p_tracker_tip) <= 0.05
    assert res.orientation_spread_deg >= 15.0
    print(f"pivot: tip error {err * 1000:.1f} µm, rms_3d {res.rms_3d_mm:.4f} mm, "
          f"spread {res.orientation_spread_deg:.1f}°")


def test_hand_eye_recovers_the_truth():
    robot = SimulatedREMS()
    tr = SimTracker(robot, SimTrackerConfig(seed=5))
    rng = np.random.default_rng(2)
    A, B = [], []
    for _ in range(24):
        roll, tilt = rng.uniform(-0.6, 0.6, 2)
        xyz = rng.uniform(-20.0, 20.0, 3)
        robot.teleport(np.array([*xyz, roll, tilt]))
        robot.advance(FRAME_S)
        p = tr.pose("drill")
        assert p.ok, p.status
        A.append(robot.measured_cp().T)
        B.append(p.T_tracker_marker)
    res = calibrate_hand_eye(np.array(A), np.array(B))
    X, Y = tr.T_ee_marker, tr.T_robot_tracker
    assert np.linalg.norm(res.T_ee_marker[:3, 3] - X[:3, 3]) <= 0.2
    assert np.degrees(rotation_angle_between(res.T_ee_marker[:3, :3], X[:3, :3])) <= 0.1
    # Y where it matters: at the marker positions.
    pts = np.array([b[:3, 3] for b in B])
    assert np.max(np.linalg.norm(apply(res.T_robot_tracker, pts) - apply(Y, pts), axis=1)) \
        <= 0.2


def _static_samples(n_frames, **cfg):
    robot = SimulatedREMS()
    tr = SimTracker(robot, SimTrackerConfig(**cfg))
    poses = []
    for _ in range(n_frames):
        poses.append(tr.capture()["ref"])
    return tr, poses


def test_noise_statistics_match_the_fiducial_model():
    sigma = 0.02
    n = 3000
    tr, poses = _static_samples(n, seed=11)
    T_true = tr.T_tracker_ref
    g = tr.geometry("ref")
    N = len(g)
    dp = np.array([p.T[:3, 3] - T_true[:3, 3] for p in poses])
    # Marker origin = fiducial centroid: σ/√N per axis (in tracker axes).
    std = dp.std(axis=0)
    np.testing.assert_allclose(std, sigma / np.sqrt(N), rtol=0.08)
    assert np.all(np.abs(dp.mean(axis=0)) < 4 * sigma / np.sqrt(N * n))
    # Fit error: E[fit²] = σ² (3N − 6) / N.
    fit2 = np.mean([p.fit_error_mm ** 2 for p in poses])
    np.testing.assert_allclose(fit2, sigma ** 2 * (3 * N - 6) / N, rtol=0.08)
    # Rotation noise, in marker axes: cov(δθ) = σ² (Σ [g]×ᵀ[g]×)⁻¹ (isotropic noise).
    dth = []
    for p in poses:
        dR = T_true[:3, :3].T @ p.T[:3, :3]
        dth.append([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    dth = np.array(dth) / 2.0
    M = sum(np.eye(3) * (gi @ gi) - np.outer(gi, gi) for gi in g)
    cov_pred = sigma ** 2 * np.linalg.inv(M)
    cov = np.cov(dth.T)
    np.testing.assert_allclose(np.diag(cov), np.diag(cov_pred), rtol=0.12)
    print(f"noise: origin std {std * 1000} µm (pred {sigma / np.sqrt(N) * 1000:.1f}), "
          f"fit rms {np.sqrt(fit2) * 1000:.1f} µm, rot std "
          f"{np.degrees(np.sqrt(np.diag(cov)))} ° (pred "
          f"{np.degrees(np.sqrt(np.diag(cov_pred)))})")


def test_depth_noise_factor_scales_the_camera_z_axis():
    tr, poses = _static_samples(1500, seed=4, depth_sigma_factor=3.0)
    dp = np.array([p.T[:3, 3] - tr.T_tracker_ref[:3, 3] for p in poses])
    std = dp.std(axis=0)
    assert 2.6 < std[2] / std[0] < 3.4


def test_seeded_and_reproducible():
    _, a = _static_samples(5, seed=9)
    _, b = _static_samples(5, seed=9)
    _, c = _static_samples(5, seed=10)
    assert all(np.array_equal(x.T, y.T) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0].T, c[0].T)


def test_dropouts_make_poses_invalid_at_the_configured_rate():
    robot = SimulatedREMS()
    rate, dur = 2.0, 0.05
    tr = SimTracker(robot, SimTrackerConfig(seed=1, dropout_rate_hz=rate,
                                            dropout_duration_s=dur))
    seen, missing, starts, prev_missing = 0, 0, 0, False
    for _ in range(20000):  # 20 s of simulator ticks at 1 kHz
        robot.advance(0.001)
        p = tr.pose("drill")
        if not p.ok:
            assert p.status == "MISSING" and not p.visible
            assert np.isnan(p.T).all()  # never zeros, never the last value
        if tr.frames != seen:
            seen = tr.frames
            missing += not p.ok
            starts += (not p.ok) and not prev_missing
            prev_missing = not p.ok
    frac = missing / seen
    expect = rate * dur / (1 + rate * dur)  # on-fraction of an alternating renewal process
    assert abs(frac - expect) < 0.04, (frac, expect)
    assert 20 <= starts <= 65, starts  # ≈ 40 dropouts in 20 s (Poisson, ±3σ)
    # The reference marker drops out independently: not the same frames.
    assert tr.pose("ref").status in ("OK", "MISSING")


def test_stale_after_the_age_limit_and_fresh_again():
    robot = SimulatedREMS()
    tr = SimTracker(robot, SimTrackerConfig(stale_after_s=0.1))
    robot.advance(0.001)
    assert tr.pose("drill").ok
    tr.set_frozen(True)
    t_frozen = tr.pose("drill").t_s
    robot.advance(0.099)
    assert tr.pose("drill").ok and tr.pose("drill").t_s == t_frozen
    robot.advance(0.002)
    p = tr.pose("drill")
    assert not p.ok and p.status == "STALE" and p.t_s == t_frozen
    assert np.isnan(p.T).all()
    tr.set_frozen(False)
    robot.advance(0.001)
    assert tr.pose("drill").ok


def test_line_of_sight_and_field_of_view():
    robot = SimulatedREMS()
    tr = SimTracker(robot)
    tr.set_line_of_sight("drill", clear=False)
    assert tr.capture()["drill"].status == "BLOCKED"
    assert tr.capture()["ref"].ok
    tr.set_line_of_sight("drill", clear=True)
    assert tr.capture()["drill"].ok
    # Marker turned away from the camera: out of view.
    tr2 = SimTracker(robot, SimTrackerConfig(max_view_angle_deg=10.0))
    robot.teleport(np.array([0.0, 0.0, 0.0, 0.6, 0.5]))
    assert tr2.capture()["drill"].status == "OUT_OF_VIEW"


def test_frame_rate_is_the_configured_one():
    robot = SimulatedREMS()
    tr = SimTracker(robot, SimTrackerConfig(frame_rate_hz=250.0))
    for _ in range(1000):
        robot.advance(0.001)
        tr.pose("drill")
    assert 240 <= tr.frames <= 260


def test_mark_stale_and_invalid_pose():
    T = np.eye(4)
    p = MarkerPose("m", 10.0, T, fit_error_mm=0.01)
    assert mark_stale(p, 10.05, 0.1) is p
    assert mark_stale(p, 10.2, 0.1).status == "STALE"
    assert mark_stale(p, 9.8, 0.1).status == "FUTURE"
    q = invalid_pose("m", "MISSING", 3.0)
    assert not q.ok and q.as_dict()["T_tracker_marker"] is None and q.as_dict()["valid"] is False
    assert not MarkerPose("m", 0.0, T).ok  # timestamp 0 = invalid
    with pytest.raises(ValueError, match="status"):
        MarkerPose("m", 1.0, T, status="FINE")
    with pytest.raises(ValueError, match="collinear"):
        SimTrackerConfig(drill_geometry_mm=np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    with pytest.raises(ValueError, match="frame_rate_hz"):
        SimTrackerConfig(frame_rate_hz=0.0)
    assert invert_rigid(T).shape == (4, 4)
