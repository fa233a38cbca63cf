"""``vfconsole calibrate pivot|register``: JSON and text output, input formats, exit status 2
with the file named. Until the lead wires ``add_calibrate_parser`` into console/cli.py, the
tests build the parser here and mimic cli.main's error path (ValueError → 2)."""

from __future__ import annotations

import argparse
import json
import re
import sys

import numpy as np
import pytest

from console.calibration.commands import (
    PoseFileError,
    add_calibrate_parser,
    read_points_csv,
    read_poses,
)
from console.calibration.errors import CalibrationError
from console.frames import apply, axis_angle_to_matrix, invert, make_transform, matrix_to_quat

PIVOT_DIR = "calib/scikit-surgery_pivot/PivotCalibration"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vfconsole")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_calibrate_parser(sub)
    return parser


def run_cli(capsys, *argv):
    """Parse and run like console.cli.main: ValueError → 'vfconsole: error: …', exit 2."""
    args = build_parser().parse_args(list(argv))
    try:
        code = args.func(args)
    except ValueError as exc:
        print(f"vfconsole: error: {exc}", file=sys.stderr)
        code = 2
    out, err = capsys.readouterr()
    return code, out, err


def sim_poses(n=40, tip=(2.0, -1.0, 150.0), pivot=(10.0, 20.0, -800.0), seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        az = rng.uniform(0, 2 * np.pi)
        T[i, :3, :3] = axis_angle_to_matrix([np.cos(az), np.sin(az), 0.0],
                                            np.radians(rng.uniform(0, 35)))
    T[0, :3, :3] = np.eye(3)
    T[:, :3, 3] = np.asarray(pivot) - T[:, :3, :3] @ np.asarray(tip)
    return T


# --------------------------------------------------------------------------- pivot


def test_pivot_json_on_the_real_set(capsys, shared_data):
    code, out, _ = run_cli(capsys, "calibrate", "pivot", str(shared_data / PIVOT_DIR), "--json")
    assert code == 0
    doc = json.loads(out)
    np.testing.assert_allclose(doc["tip_mm"], [-14.476, 395.143, -7.558], atol=5e-4)
    np.testing.assert_allclose(doc["pivot_mm"], [-805.285, -85.448, -2112.066], atol=5e-4)
    assert doc["rms_component_mm"] == pytest.approx(1.838, abs=5e-4)
    assert doc["rms_3d_mm"] == pytest.approx(3.184, abs=5e-4)
    assert doc["mean_3d_mm"] == pytest.approx(2.531, abs=5e-4)
    assert isinstance(doc["outliers"], list) and doc["n_poses"] == 1151
    assert doc["method"] == "aos" and doc["poses"].endswith("PivotCalibration")


def test_pivot_text_sphere_on_the_real_set(capsys, shared_data):
    code, out, _ = run_cli(capsys, "calibrate", "pivot", str(shared_data / PIVOT_DIR),
                           "--method", "sphere")
    assert code == 0
    assert "-16.653" in out and "382.309" in out and "component RMS 2.489 mm" in out
    assert "orientation spread 31.3 deg" in out


def test_pivot_single_real_file_is_refused(capsys, shared_data):
    path = shared_data / PIVOT_DIR / "1378476417807806000.txt"
    code, _, err = run_cli(capsys, "calibrate", "pivot", str(path))
    assert code == 2
    assert err.startswith("vfconsole: error: ") and path.name in err and "rank-deficient" in err


def test_pivot_csv_with_and_without_header(capsys, tmp_path):
    T = sim_poses()
    rows = [[*t[:3, 3], *matrix_to_quat(t[:3, :3])] for t in T]
    plain = tmp_path / "poses.csv"
    plain.write_text("\n".join(",".join(f"{v:.12g}" for v in r) for r in rows) + "\n")
    code, out, _ = run_cli(capsys, "calibrate", "pivot", str(plain), "--json", "--method",
                           "ransac")
    assert code == 0
    np.testing.assert_allclose(json.loads(out)["tip_mm"], [2.0, -1.0, 150.0], atol=1e-6)
    # A header in another order is followed by name.
    named = tmp_path / "named.csv"
    named.write_text("qx,qy,qz,qw,x_mm,y_mm,z_mm\n" + "\n".join(
        ",".join(f"{v:.12g}" for v in [*r[4:], r[3], *r[:3]]) for r in rows))
    np.testing.assert_allclose(read_poses(named), T, atol=1e-9)


def test_pivot_folder_and_stacked_matrices(tmp_path):
    T = sim_poses(n=12)
    folder = tmp_path / "poses"
    folder.mkdir()
    for i, t in enumerate(T):
        np.savetxt(folder / f"{i:04d}.txt", t)
    np.testing.assert_allclose(read_poses(folder), T)
    stacked = tmp_path / "all.txt"
    np.savetxt(stacked, T.reshape(-1, 4))
    np.testing.assert_allclose(read_poses(stacked), T)
    # A comment with a comma does not make a matrix file a CSV.
    commented = tmp_path / "commented.txt"
    np.savetxt(commented, T.reshape(-1, 4), header="T_tracker_marker, mm (4x4 per pose)")
    assert commented.read_text().startswith("# T_tracker_marker, mm")
    np.testing.assert_allclose(read_poses(commented), T)


@pytest.mark.parametrize("content, match", [
    ("1,2,3,0.5,0.5,0.5,0.6\n", r"line 1: quaternion .* norm"),
    ("1,2,3,1,0,0\n", "line 1: 6 fields, expected 7"),
    ("x,y,z,qw,qx,qy\n1,2,3,1,0,0\n", "lacks column"),
    ("1,2,3,1,0,0,zero\n", "qz is not a number"),
    ("x,y,z,qw,qx,qy,qz\n", "a header but no data rows"),
])
def test_bad_pose_csv(capsys, tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(PoseFileError, match=match):
        read_poses(path)
    code, _, err = run_cli(capsys, "calibrate", "pivot", str(path))
    assert code == 2 and "bad.csv" in err


def test_bad_pose_folders(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PoseFileError, match="no \\*.txt pose files"):
        read_poses(empty)
    with pytest.raises(PoseFileError, match="no such file"):
        read_poses(tmp_path / "nope.csv")
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savetxt(bad / "a.txt", np.eye(4))
    (bad / "b.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(PoseFileError, match=r"b\.txt: 3 matrix rows"):
        read_poses(bad)
    (bad / "b.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(PoseFileError, match=r"b\.txt: rotation is not orthonormal"):
        read_poses(bad)


def test_folder_is_read_in_numeric_order(tmp_path):
    """pose1..pose12 come back as 1, 2, …, 12 (not 1, 10, 11, 12, 2, …): hand-eye pairs pose i
    of one folder with pose i of the other, so plain name order would mispair them."""
    from console.calibration.handeye_cli import load_poses

    T = sim_poses(n=12)
    folder = tmp_path / "poses"
    folder.mkdir()
    for i, t in enumerate(T, start=1):
        np.savetxt(folder / f"pose{i}.txt", t)
    (folder / ".pose0.txt").write_text("hidden, skipped\n")
    (folder / "notes.md").write_text("not a pose\n")
    assert sorted(p.name for p in folder.glob("pose*.txt"))[:3] == [
        "pose1.txt", "pose10.txt", "pose11.txt"]
    np.testing.assert_allclose(read_poses(folder), T)
    np.testing.assert_allclose(load_poses(folder), T)


def test_pivot_and_hand_eye_share_one_reader(capsys, tmp_path):
    """The same bad file gives the same error text from both actions, and one error class."""
    from console.calibration import handeye_cli, pose_files

    assert PoseFileError is pose_files.PoseFileError is handeye_cli.PoseFileError
    assert issubclass(PoseFileError, CalibrationError)
    assert read_poses is pose_files.read_poses is handeye_cli.load_poses
    good = tmp_path / "good.csv"
    good.write_text("\n".join(",".join(f"{v:.12g}" for v in [*t[:3, 3],
                                                               *matrix_to_quat(t[:3, :3])])
                              for t in sim_poses(n=20)) + "\n")
    bad_folder = tmp_path / "bad"
    bad_folder.mkdir()
    np.savetxt(bad_folder / "pose1.txt", np.eye(4))
    (bad_folder / "pose2.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n")
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("x_mm,y_mm,z_mm,qw,qx,qy,qz\n1,2,3,1,0,0,0\n1,2,3,0.5,0.5,0.5,0.6\n")
    for bad, what in ((bad_folder, r"pose2\.txt: line 3: not numbers"),
                      (bad_csv, r"bad\.csv: line 3: quaternion .* norm")):
        code_p, _, err_p = run_cli(capsys, "calibrate", "pivot", str(bad))
        code_h, _, err_h = run_cli(capsys, "calibrate", "hand-eye", "--robot", str(bad),
                                   "--tracker", str(good))
        assert code_p == code_h == 2
        assert err_p == err_h and re.search(what, err_p), (err_p, err_h)
        with pytest.raises(PoseFileError, match=what):
            read_poses(bad)


def test_pivot_warns_about_metres(capsys, tmp_path):
    T = sim_poses(tip=(0.002, -0.001, 0.15), pivot=(0.01, 0.02, -0.8))  # a file in metres
    path = tmp_path / "metres.csv"
    path.write_text("\n".join(",".join(f"{v:.12g}" for v in [*t[:3, 3],
                                                               *matrix_to_quat(t[:3, :3])])
                              for t in T) + "\n")
    code, _, err = run_cli(capsys, "calibrate", "pivot", str(path), "--json")
    assert code == 0
    assert "metres.csv: every translation is below 5 mm: are these poses in metres?" in err


# --------------------------------------------------------------------------- register

IMAGE = np.array([[-40.0, 10.0, 0.0], [35.0, 15.0, 5.0], [0.0, -30.0, 20.0],
                  [-10.0, 25.0, 35.0], [20.0, -10.0, -15.0]])
T_IM = make_transform(axis_angle_to_matrix([0.3, -1.0, 0.5], 1.1), [200.0, 50.0, -30.0])


def _write_fixture(tmp_path, space="LPS", order=None, noise=0.0):
    pts = IMAGE if space == "LPS" else IMAGE * [-1, -1, 1]
    doc = {"@schema": "markups-schema-v1.0.3.json#", "markups": [{
        "type": "Fiducial", "coordinateSystem": space, "controlPoints": [
            {"id": str(i), "label": f"pin{i}", "position": p.tolist(),
             "positionStatus": "defined"} for i, p in enumerate(pts)]}]}
    (tmp_path / "pins.mrk.json").write_text(json.dumps(doc))
    measured = apply(invert(T_IM), IMAGE)
    measured += np.random.default_rng(0).normal(0, noise, measured.shape)
    if order is not None:
        measured = measured[order]
    np.savetxt(tmp_path / "touched.csv", measured, delimiter=",", header="x,y,z", comments="")
    (tmp_path / "targets.fcsv").write_text(
        "# Markups fiducial file version = 5.6\n# CoordinateSystem = LPS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        "1,0,0,10,0,0,0,1,1,1,0,Facial Nerve,,,2,0\n2,30,30,-20,0,0,0,1,1,1,0,Cochlea,,,2,0\n")
    return tmp_path / "pins.mrk.json", tmp_path / "touched.csv", tmp_path / "targets.fcsv"


def test_register_json(capsys, tmp_path):
    image, measured, targets = _write_fixture(tmp_path, space="RAS", noise=0.1)
    code, out, _ = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(measured), "--targets", str(targets),
                           "--json")
    assert code == 0
    doc = json.loads(out)
    T = np.array(doc["T_image_measured"])
    np.testing.assert_allclose(apply(T, apply(invert(T_IM), IMAGE)), IMAGE, atol=0.3)
    assert 0.0 < doc["fre_mm"] < 0.3 and doc["fle_source"] == "estimated_from_fre"
    assert [f["label"] for f in doc["fiducials"]] == [f"pin{i}" for i in range(5)]
    assert set(doc["tre_mm"]) == {"Facial Nerve", "Cochlea"}
    assert all(0 < v < 1 for v in doc["tre_mm"].values())
    assert doc["image_source_space"] == "RAS"
    assert doc["tre_region"]["max_mm"] >= max(doc["tre_mm"].values())


def test_register_text_with_fle_and_unordered(capsys, tmp_path):
    image, measured, targets = _write_fixture(tmp_path, order=[3, 0, 4, 1, 2])
    code, out, _ = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(measured), "--targets", str(targets),
                           "--fle", "0.5", "--unordered")
    assert code == 0
    assert "FRE 0.000 mm" in out and "FLE 0.500 mm (given)" in out
    assert "Facial Nerve" in out and "unordered matching" in out
    code, out, _ = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(measured), "--fle", "0.5", "--unordered",
                           "--json")
    assert json.loads(out)["matching"]["order"] == [1, 3, 4, 0, 2]


def test_register_errors_name_the_file(capsys, tmp_path):
    image, measured, _ = _write_fixture(tmp_path)
    short = tmp_path / "short.csv"
    short.write_text("1,2,3\n4,5,6\n7,8,9.5\n")
    code, _, err = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(short))
    assert code == 2 and "short.csv: 3 measured points" in err and "--unordered" in err
    broken = tmp_path / "broken.mrk.json"
    broken.write_text('{"markups": [{"controlPoints": [')
    code, _, err = run_cli(capsys, "calibrate", "register", "--image-points", str(broken),
                           "--measured-points", str(measured))
    assert code == 2 and "broken.mrk.json: invalid JSON" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n4,five,6\n")
    code, _, err = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(bad))
    assert code == 2 and "bad.csv: line 2: y is not a number" in err
    code, _, err = run_cli(capsys, "calibrate", "register", "--image-points", str(image),
                           "--measured-points", str(measured), "--fle", "-1")
    assert code == 2 and "--fle" in err


def test_register_refuses_planar_pins_unless_told(capsys, tmp_path):
    image, measured, _ = _write_fixture(tmp_path)
    doc = json.loads(image.read_text())
    doc["markups"][0]["controlPoints"] = doc["markups"][0]["controlPoints"][:3]
    three = tmp_path / "three.mrk.json"
    three.write_text(json.dumps(doc))
    short = tmp_path / "three.csv"
    short.write_text("\n".join(",".join(map(str, p)) for p in apply(invert(T_IM), IMAGE[:3])))
    code, _, err = run_cli(capsys, "calibrate", "register", "--image-points", str(three),
                           "--measured-points", str(short))
    assert code == 2 and "three.mrk.json" in err and "planar" in err and "flipped axis" in err
    code, out, _ = run_cli(capsys, "calibrate", "register", "--image-points", str(three),
                           "--measured-points", str(short), "--min-mirror-fre", "0",
                           "--json")
    assert code == 0 and json.loads(out)["configuration"]["mirror_fre_mm"] < 1e-9


def test_measured_points_from_markups(tmp_path):
    image, _, _ = _write_fixture(tmp_path)
    pts, labels = read_points_csv(image)
    np.testing.assert_allclose(pts, IMAGE)
    assert labels[0] == "pin0"


# --------------------------------------------------------------------------- parser


def test_help_lists_the_actions(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["calibrate", "--help"])
    out = capsys.readouterr().out
    assert "pivot" in out and "register" in out


def test_through_vfconsole_main(capsys, tmp_path, monkeypatch):
    """Through console.cli.main (its real ValueError → exit 2 path). Until console/cli.py's
    build_parser calls add_calibrate_parser itself, the test adds it the way the lead will."""
    from console import cli

    def subparsers(parser):
        return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))

    if "calibrate" not in subparsers(cli.build_parser()).choices:
        original = cli.build_parser

        def build_parser_with_calibrate():
            parser = original()
            add_calibrate_parser(subparsers(parser))
            return parser

        monkeypatch.setattr(cli, "build_parser", build_parser_with_calibrate)
    image, measured, _ = _write_fixture(tmp_path)
    assert cli.main(["calibrate", "register", "--image-points", str(image),
                     "--measured-points", str(measured), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["fre_mm"] < 1e-6
    assert cli.main(["calibrate", "pivot", str(tmp_path / "missing")]) == 2
    assert "vfconsole: error: " in (err := capsys.readouterr().err)
    assert "missing: no such file" in err
