"""Hand-eye / robot-world calibration (console/calibration/handeye.py) and its CLI action.

Known answers from simulated ground truth (REMS-like roll/tilt poses, 0.02 mm tracker
noise), exact recovery from noise-free poses for any X, Y (hypothesis), the real
scikit-surgery set with its published result, refusals, and the ``calibrate hand-eye`` action
on its own argparse parser (the lead wires it into console/cli.py).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from console.calibration.errors import CalibrationError
from console.calibration.handeye import (
    HandEyeThresholds,
    calibrate_hand_eye,
    check_pose_diversity,
    hand_eye_residuals,
    solve_axxb_horaud,
    solve_axxb_park,
    solve_axyb_shah,
)
from console.calibration.handeye_cli import PoseFileError, add_handeye_action, load_poses
from console.calibration.pose_files import read_poses
from console.frames import (
    axis_angle_to_matrix,
    invert_rigid,
    make_transform,
    matrix_to_quat,
    rotation_angle_between,
)

REAL = "calib/scikit-surgery_handeye_viking_18_36_09"
# The wizard's acceptance (docs/calibration.md): hand-eye within 0.2 mm / 0.1°.
TOL_MM, TOL_DEG = 0.2, 0.1


def _rot(axis, angle):
    return axis_angle_to_matrix(axis, angle)


def _robot_poses(n, rng, roll=(-0.8, 0.8), tilt=(-0.7, 0.7)):
    """REMS-like flange poses: R = Rx(roll) Ry(tilt) within the wrist's range, the flange in
    a 100 mm box about 300 mm below the base."""
    out = np.empty((n, 4, 4))
    for i in range(n):
        R = _rot([1, 0, 0], rng.uniform(*roll)) @ _rot([0, 1, 0], rng.uniform(*tilt))
        out[i] = make_transform(R, rng.uniform(-50, 50, 3) + [0, 0, -300])
    return out


def _truth(rng):
    X = make_transform(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(),
                       rng.uniform(-80, 80, 3))  # T_ee_marker
    Y = make_transform(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(),
                       rng.uniform(-1500, 1500, 3))  # T_robot_tracker
    return X, Y


def _tracker_poses(A, X, Y, rng, noise_mm=0.0, noise_rad=0.0):
    """T_tracker_marker = Y⁻¹ A X, with isotropic position and small-angle rotation noise."""
    B = invert_rigid(Y) @ A @ X
    for i in range(len(B)):
        B[i, :3, :3] = Rotation.from_rotvec(rng.normal(0, noise_rad, 3)).as_matrix() @ B[i, :3, :3]
        B[i, :3, 3] += rng.normal(0, noise_mm, 3)
    return B


def _diff(T1, T2):
    return float(np.linalg.norm(T1[:3, 3] - T2[:3, 3])), \
        float(np.degrees(rotation_angle_between(T1[:3, :3], T2[:3, :3])))


def _y_at_markers(Y1, Y2, B):
    p = B[:, :3, 3]
    return float(np.max(np.linalg.norm(p @ (Y1 - Y2)[:3, :3].T + (Y1 - Y2)[:3, 3], axis=1)))


# --------------------------------------------------------------------------- simulated truth


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_simulated_ground_truth(seed):
    rng = np.random.default_rng(seed)
    X, Y = _truth(rng)
    A = _robot_poses(25, rng)
    B = _tracker_poses(A, X, Y, rng, noise_mm=0.02, noise_rad=3e-4)
    r = calibrate_hand_eye(A, B)
    x_mm, x_deg = _diff(r.T_ee_marker, X)
    assert x_mm <= TOL_MM and x_deg <= TOL_DEG
    y_deg = _diff(r.T_robot_tracker, Y)[1]
    assert y_deg <= TOL_DEG and _y_at_markers(r.T_robot_tracker, Y, B) <= TOL_MM
    # The residuals are the noise (0.02 mm per axis → ≈ 0.035 mm 3-D), not the model.
    assert 0.01 < r.rms_mm < 0.06 and r.rms_deg < 0.05
    assert r.rms_mm <= r.heldout_rms_mm < 0.08 and r.heldout_method == "leave-one-out"
    assert r.residuals_mm.shape == (25,) and r.flags == () and not r.methods_disagree
    assert {m.method for m in r.methods} == {"shah", "park", "horaud"}
    assert r.pairing_mismatch_deg < 0.1


def test_kfold_for_large_sets():
    rng = np.random.default_rng(3)
    X, Y = _truth(rng)
    A = _robot_poses(40, rng)
    r = calibrate_hand_eye(A, _tracker_poses(A, X, Y, rng, 0.02, 3e-4),
                           HandEyeThresholds(loo_max_poses=30, kfold=5))
    assert r.heldout_method == "k-fold (k=5)"
    assert _diff(r.T_ee_marker, X)[0] <= TOL_MM


# Fixed REMS-like robot poses; hypothesis draws the unknown transforms.
_A_FIXED = _robot_poses(8, np.random.default_rng(42))
_quat = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
_vec = st.lists(st.floats(-2000, 2000), min_size=3, max_size=3)


@settings(max_examples=60)
@given(qx=_quat, tx=_vec, qy=_quat, ty=_vec)
def test_closed_forms_exact_without_noise(qx, tx, qy, ty):
    X = make_transform(Rotation.from_quat(qx).as_matrix(), tx)
    Y = make_transform(Rotation.from_quat(qy).as_matrix(), ty)
    B = invert_rigid(Y) @ _A_FIXED @ X
    for solve in (solve_axyb_shah, solve_axxb_park, solve_axxb_horaud):
        Xs, Ys = solve(_A_FIXED, B)
        assert _diff(Xs, X)[0] < 1e-6 and _diff(Xs, X)[1] < 1e-6, solve.__name__
        assert _diff(Ys, Y)[0] < 1e-6 and _diff(Ys, Y)[1] < 1e-6, solve.__name__


@settings(max_examples=5)
@given(qx=_quat, tx=_vec, qy=_quat, ty=_vec)
def test_refined_exact_without_noise(qx, tx, qy, ty):
    X = make_transform(Rotation.from_quat(qx).as_matrix(), tx)
    Y = make_transform(Rotation.from_quat(qy).as_matrix(), ty)
    B = invert_rigid(Y) @ _A_FIXED @ X
    r = calibrate_hand_eye(_A_FIXED, B, HandEyeThresholds(min_poses=8,
                                                          min_rotation_spread_deg=20))
    assert _diff(r.T_ee_marker, X)[0] < 1e-6 and _diff(r.T_robot_tracker, Y)[1] < 1e-6
    assert r.rms_mm < 1e-6 and r.heldout_rms_mm < 1e-5


def test_residuals_definition():
    rng = np.random.default_rng(5)
    X, Y = _truth(rng)
    A = _robot_poses(6, rng)
    B = invert_rigid(Y) @ A @ X
    B[2, :3, 3] += [0.3, 0.4, 0.0]  # marker 0.5 mm off at pose 2
    B[4, :3, :3] = B[4, :3, :3] @ _rot([0, 0, 1], np.radians(0.25))
    d, a = hand_eye_residuals(A, B, X, Y)
    assert d[2] == pytest.approx(0.5) and a[4] == pytest.approx(0.25)
    assert np.delete(d, 2).max() < 1e-9 and np.delete(a, 4).max() < 1e-6


# --------------------------------------------------------------------------- refusals, flags


def test_refuses_too_few_poses():
    rng = np.random.default_rng(6)
    X, Y = _truth(rng)
    A = _robot_poses(19, rng)
    with pytest.raises(CalibrationError, match="19 pose pairs, need ≥ 20"):
        calibrate_hand_eye(A, _tracker_poses(A, X, Y, rng))


def test_refuses_rotation_about_one_axis_only():
    rng = np.random.default_rng(7)
    X, Y = _truth(rng)
    A = _robot_poses(30, rng, roll=(-0.8, 0.8), tilt=(-0.05, 0.05))
    div = check_pose_diversity(A)
    assert not div.ok and div.rotation_spread_deg[0] > 30 > div.rotation_spread_deg[1]
    with pytest.raises(CalibrationError, match="rotation spread"):
        calibrate_hand_eye(A, _tracker_poses(A, X, Y, rng))


def test_refuses_bad_input():
    rng = np.random.default_rng(8)
    X, Y = _truth(rng)
    A = _robot_poses(25, rng)
    B = _tracker_poses(A, X, Y, rng)
    with pytest.raises(CalibrationError, match="25 poses but T_tracker_marker has 24"):
        calibrate_hand_eye(A, B[:-1])
    bad = B.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(CalibrationError, match=r"T_tracker_marker\[3\] is not finite"):
        calibrate_hand_eye(A, bad)
    bad = A.copy()
    bad[5, :3, :3] *= 1.01
    with pytest.raises(CalibrationError, match=r"T_robot_ee\[5\] is not a rigid"):
        calibrate_hand_eye(bad, B)
    with pytest.raises(CalibrationError, match="shape"):
        calibrate_hand_eye(A[:, :3], B)


def test_flags_wrong_pairing():
    rng = np.random.default_rng(9)
    X, Y = _truth(rng)
    A = _robot_poses(25, rng)
    B = _tracker_poses(A, X, Y, rng, 0.02, 3e-4)
    B = np.concatenate([B[1:], B[:1]])  # off by one
    r = calibrate_hand_eye(A, B)
    assert any("same instant" in f for f in r.flags)
    assert r.rms_mm > 10 and r.pairing_mismatch_deg > 1


# --------------------------------------------------------------------------- real data


def _real_set(root):
    d = root / REAL
    load = lambda name: np.loadtxt(d / name)  # noqa: E731
    D = np.stack([load(f"calib.device_tracking.{i}.txt") for i in range(10)])
    C = np.stack([load(f"calib.calib_obj_tracking.{i}.txt") for i in range(10)])
    E = np.stack([load(f"calib.left.extrinsics.{i}.txt") for i in range(10)])
    H = load("calib.left.handeye.txt")  # camera <- scope marker
    P = load("calib.left.pattern2marker.txt")  # pattern marker <- pattern
    # E_i = H D_i⁻¹ C_i P  ⇔  (D_i⁻¹ C_i) P = H⁻¹ E_i: A_i X = Y B_i with "robot" = scope
    # marker, "ee" = pattern marker, "marker" = pattern, "tracker" = camera.
    A = np.linalg.inv(D) @ C
    return A, E, P, np.linalg.inv(H)


_REAL_TH = HandEyeThresholds(min_poses=10, min_rotation_spread_deg=20)


def test_real_set_published_result(shared_data):
    A, B, X_pub, Y_pub = _real_set(shared_data)
    d, a = hand_eye_residuals(A, B, X_pub, Y_pub)
    # The README's RMS of the published H, P: 0.97 mm / 0.515°.
    assert np.sqrt(np.mean(d**2)) == pytest.approx(0.97, abs=0.005)
    assert np.sqrt(np.mean(a**2)) == pytest.approx(0.515, abs=0.005)
    # Shah's closed form: OpenCV's gives 0.90 mm / 0.505° and H 0.36 mm / 0.03° off.
    Xs, Ys = solve_axyb_shah(A, B)
    h_mm, h_deg = _diff(invert_rigid(Ys), invert_rigid(Y_pub))
    assert h_mm < 0.5 and h_deg < 0.1
    ds, as_ = hand_eye_residuals(A, B, Xs, Ys)
    assert np.sqrt(np.mean(ds**2)) < 0.92 and np.sqrt(np.mean(as_**2)) < 0.51
    r = calibrate_hand_eye(A, B, _REAL_TH)
    assert r.rms_mm < 0.97 and r.rms_deg < 0.53  # no worse than published
    assert r.heldout_method == "leave-one-out" and r.heldout_rms_mm < 1.2
    assert not r.methods_disagree, r.flags  # unlike OpenCV's Li (59 mm / 5° off here)
    for m in r.methods:
        assert m.rms_mm < 0.92


def test_real_set_refused_by_default(shared_data):
    A, B, _, _ = _real_set(shared_data)
    with pytest.raises(CalibrationError, match="10 pose pairs, need ≥ 20.*rotation spread"):
        calibrate_hand_eye(A, B)


# --------------------------------------------------------------------------- CLI action


def _parser(add=add_handeye_action):
    p = argparse.ArgumentParser(prog="vfconsole")
    sub = p.add_subparsers(dest="command", required=True)
    cal = sub.add_parser("calibrate").add_subparsers(dest="calibrate_command", required=True)
    add(cal)
    return p


def test_action_reachable_from_the_vfconsole_parser():
    from console.cli import build_parser

    args = build_parser().parse_args(
        ["calibrate", "hand-eye", "--robot", "r.csv", "--tracker", "t", "--json"])
    assert args.func.__name__ == "cmd_hand_eye" and args.json and args.min_poses == 20


def _write_csv(path, T, header=True):
    rows = ["x,y,z,qw,qx,qy,qz"] if header else []
    for M in T:
        q = matrix_to_quat(M[:3, :3])
        rows.append(",".join(f"{v:.10f}" for v in (*M[:3, 3], *q)))
    path.write_text("\n".join(rows) + "\n")


def _write_folder(folder, T):
    folder.mkdir()
    for i, M in enumerate(T):
        np.savetxt(folder / f"pose{i}.txt", M, fmt="%.10f")


def _run(argv):
    args = _parser().parse_args(argv)
    return args.func(args)


def test_cli_json_and_text(tmp_path, capsys):
    rng = np.random.default_rng(10)
    X, Y = _truth(rng)
    A = _robot_poses(22, rng)
    B = _tracker_poses(A, X, Y, rng, 0.02, 3e-4)
    _write_csv(tmp_path / "robot.csv", A)
    _write_folder(tmp_path / "tracker", B)  # pose10.txt after pose9.txt: natural order
    argv = ["calibrate", "hand-eye", "--robot", str(tmp_path / "robot.csv"),
            "--tracker", str(tmp_path / "tracker")]
    assert _run(argv + ["--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("T_ee_marker", "T_robot_tracker", "rms_mm", "rms_deg", "max_mm",
                "residuals_mm", "heldout_rms_mm", "heldout_rms_deg", "heldout_method",
                "rotation_spread_deg", "pairing_mismatch_deg", "methods", "flags"):
        assert key in doc
    assert _diff(np.array(doc["T_ee_marker"]), X)[0] <= TOL_MM
    assert set(doc["methods"]) == {"shah", "park", "horaud"}
    assert _run(argv) == 0
    out = capsys.readouterr().out
    assert "T_ee_marker (mm):" in out and "rms_mm" in out and "heldout_rms_mm" in out


def test_cli_real_set(shared_data, tmp_path, capsys):
    A, B, X_pub, _ = _real_set(shared_data)
    _write_folder(tmp_path / "robot", A)
    _write_csv(tmp_path / "tracker.csv", B, header=False)
    argv = ["calibrate", "hand-eye", "--robot", str(tmp_path / "robot"),
            "--tracker", str(tmp_path / "tracker.csv"), "--json"]
    with pytest.raises(CalibrationError, match="need ≥ 20"):
        _run(argv)
    assert _run(argv + ["--min-poses", "10", "--min-rotation-deg", "20"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["rms_mm"] < 0.97 and doc["n_poses"] == 10


def test_load_poses_csv_header_by_name(tmp_path):
    rng = np.random.default_rng(11)
    T = _robot_poses(3, rng)
    lines = ["qx,qy,qz,qw,x_mm,y_mm,z_mm"]
    for M in T:
        w, x, y, z = matrix_to_quat(M[:3, :3])
        lines.append(",".join(str(v) for v in (x, y, z, w, *M[:3, 3])))
    (tmp_path / "p.csv").write_text("\n".join(lines))
    assert np.allclose(load_poses(tmp_path / "p.csv"), T, atol=1e-9)


def test_load_poses_errors_name_the_file(tmp_path):
    # handeye_cli.load_poses is the shared reader under its old name (messages: pose_files).
    assert load_poses is read_poses
    with pytest.raises(PoseFileError, match="no such file"):
        load_poses(tmp_path / "missing.csv")
    f = tmp_path / "bad.csv"
    f.write_text("1,2,3,0.5,0.5,0.5,0.1\n")
    with pytest.raises(PoseFileError, match=r"bad\.csv: line 1: quaternion .* norm"):
        load_poses(f)
    f.write_text("x,y,z,qw,qx,qy,qz\n1,2,3,1,0,0\n")
    with pytest.raises(PoseFileError, match=r"bad\.csv: line 2: 6 fields, expected 7"):
        load_poses(f)
    f.write_text("x,y,z,qw,qx,qy\n")
    with pytest.raises(PoseFileError, match=r"lacks column\(s\) qz"):
        load_poses(f)
    f.write_text("x,y,z,qw,qx,qy,qz,x_mm\n1,2,3,1,0,0,0,1\n")
    with pytest.raises(PoseFileError, match="names column.s. x more than once"):
        load_poses(f)
    d = tmp_path / "folder"
    d.mkdir()
    with pytest.raises(PoseFileError, match="no \\*.txt pose files"):
        load_poses(d)
    np.savetxt(d / "a.txt", np.eye(3))
    with pytest.raises(PoseFileError, match=r"a\.txt: line 1: 3 values, a 4×4 matrix row"):
        load_poses(d)
    M = np.eye(4)
    M[0, 0] = 2.0
    np.savetxt(d / "a.txt", M)
    with pytest.raises(PoseFileError, match=r"a\.txt: rotation is not orthonormal"):
        load_poses(d)
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    np.savetxt(d / "a.txt", M)
    with pytest.raises(PoseFileError, match=r"a\.txt: rotation has det ≤ 0"):
        load_poses(d)
    assert issubclass(PoseFileError, CalibrationError) and issubclass(PoseFileError, ValueError)


def test_cli_warns_about_metres(tmp_path, capsys):
    rng = np.random.default_rng(13)
    X, Y = _truth(rng)
    A = _robot_poses(22, rng)
    B = _tracker_poses(A, X, Y, rng)
    A[:, :3, 3] /= 1000.0  # robot poses written in metres
    _write_csv(tmp_path / "robot_m.csv", A)
    _write_csv(tmp_path / "tracker.csv", B)
    _run(["calibrate", "hand-eye", "--robot", str(tmp_path / "robot_m.csv"),
          "--tracker", str(tmp_path / "tracker.csv"), "--json"])
    err = capsys.readouterr().err
    assert "robot_m.csv: every translation is below 5 mm" in err and "tracker.csv" not in err


def test_cli_count_mismatch(tmp_path):
    rng = np.random.default_rng(12)
    A = _robot_poses(4, rng)
    _write_csv(tmp_path / "r.csv", A)
    _write_csv(tmp_path / "t.csv", A[:3])
    with pytest.raises(PoseFileError, match="4 poses but .*t.csv has 3"):
        _run(["calibrate", "hand-eye", "--robot", str(tmp_path / "r.csv"),
              "--tracker", str(tmp_path / "t.csv")])
