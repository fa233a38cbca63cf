"""The ``vfconsole`` command: help, anatomy info, sdf build/query/export, run, input errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import nrrd
import numpy as np
import pytest

from console.anatomy.phantom import make_phantom
from console.cli import main


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_installed_entry_point_help():
    exe = shutil.which("vfconsole")
    cmd = [exe] if exe else [sys.executable, "-m", "console.cli"]
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, check=True).stdout
    for sub in ("run", "anatomy", "sdf"):
        assert sub in out
    out = subprocess.run([*cmd, "sdf", "query", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "--burr-radius" in out and "image mm" in out


def test_anatomy_info_json_phantom(capsys):
    code, out, _ = run_cli(capsys, "anatomy", "info", "phantom", "--json")
    assert code == 0
    doc = json.loads(out)
    seg = make_phantom()
    assert [s["name"] for s in doc["segments"]] == seg.names
    assert doc["spacing_mm"] == pytest.approx([0.2, 0.2, 0.2])
    np.testing.assert_allclose(doc["T_image_ijk"], seg.T_image_ijk)
    stone = doc["segments"][0]
    assert stone["bbox_mm"] == [pytest.approx([-20, -15, -12.5]), pytest.approx([20, 15, 12.5])]
    assert stone["volume_mm3"] == pytest.approx(stone["voxels"] * 0.008)
    assert set(stone) == {"name", "label", "voxels", "volume_mm3", "bbox_mm"}


def test_anatomy_info_text_png_stack(capsys, shared_data):
    code, out, _ = run_cli(capsys, "anatomy", "info",
                           str(shared_data / "anatomy/stacks/RT143_256"),
                           "--labels", str(shared_data / "anatomy/labels.csv"),
                           "--spacing", "0.192198")
    assert code == 0
    assert "Facial Nerve" in out and "Chorda Tympani" in out and "0.1922" in out


def test_sdf_build_query_export(capsys, tmp_path):
    out_dir = tmp_path / "fields"
    code, out, _ = run_cli(capsys, "sdf", "build", "phantom", "--out", str(out_dir), "--margin",
                           "6", "--json")
    assert code == 0
    doc = json.loads(out)
    assert [a["name"] for a in doc["anatomies"]] == ["Bony Labyrinth", "Facial Nerve",
                                                     "Sigmoid Sinus"]
    assert doc["margin_mm"] == 6.0 and doc["out"] == str(out_dir)

    # Far above the block: every anatomy far, lower bounds >= margin - burr radius.
    code, out, _ = run_cli(capsys, "sdf", "query", str(out_dir), "0", "0", "40", "--json",
                           "--burr-radius", "1")
    q = json.loads(out)
    assert code == 0 and all(a["far"] for a in q["anatomies"])
    assert all(a["distance_mm"] >= 5.0 for a in q["anatomies"])
    # Just above the top voxel of the labyrinth, pointing up (+z, superior) away from it.
    seg = make_phantom()
    ijk = np.argwhere(seg.mask("Bony Labyrinth"))
    top = ijk[np.argmax(ijk[:, 2])] * 0.2 + seg.T_image_ijk[:3, 3]
    x, y, z = top + [0, 0, 2.1]  # the top face is 0.1 mm above the voxel centre: 2 mm away
    code, out, _ = run_cli(capsys, "sdf", "query", str(out_dir), str(x), str(y), str(z),
                           "--json")
    q = json.loads(out)
    lab = q["anatomies"][0]
    assert q["nearest"] == "Bony Labyrinth" and not lab["far"]
    assert lab["distance_mm"] == pytest.approx(2.0, abs=0.15)
    assert lab["direction"][2] > 0.9
    code, text, _ = run_cli(capsys, "sdf", "query", str(out_dir), str(x), str(y), str(z))
    assert "nearest: Bony Labyrinth" in text

    target = tmp_path / "nerve.nrrd"
    code, out, _ = run_cli(capsys, "sdf", "export", str(out_dir), "Facial Nerve", "--out",
                           str(target))
    assert code == 0
    values, header = nrrd.read(str(target))
    assert header["space"] == "left-posterior-superior" and values.min() < 0 < values.max()
    code, out, _ = run_cli(capsys, "sdf", "export", str(out_dir), "all", "--out",
                           str(tmp_path / "all"))
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == [
        "Bony_Labyrinth.nrrd", "Facial_Nerve.nrrd", "Sigmoid_Sinus.nrrd"]


def test_sdf_build_of_a_gantry_tilted_label_map_says_it_was_resampled(capsys, tmp_path):
    """A label map whose slice axis is tilted 20° (a gantry tilt) is built, not refused, on
    the orthogonal grid it is resampled onto (docs/distance-fields.md "Sheared grids"); its
    query and export are in image mm as for any grid."""
    t = np.radians(20.0)
    A = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.3 * np.sin(t)], [0.0, 0.0, 0.3 * np.cos(t)]])
    shape = (50, 60, 40)
    origin = -A @ ((np.asarray(shape) - 1) / 2)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk.reshape(-1, 3) @ A.T + origin
    lab = (np.linalg.norm(p, axis=1) <= 3.0).reshape(shape).astype(np.uint8)
    path = tmp_path / "tilted.nrrd"
    nrrd.write(str(path), lab, {"space": "left-posterior-superior",
                                "space directions": A.T, "space origin": origin})
    out_dir = tmp_path / "fields"
    code, out, _ = run_cli(capsys, "sdf", "build", str(path), "--out", str(out_dir),
                           "--margin", "3", "--json")
    assert code == 0
    res = json.loads(out)["resampled"]
    assert res["source_shear_deg"] == pytest.approx(20.0, abs=1e-3)
    assert res["spacing_mm"] == pytest.approx(0.25)  # the in-plane spacing: the finest
    code, out, _ = run_cli(capsys, "sdf", "query", str(out_dir), "4.5", "0", "0", "--json")
    lab1 = json.loads(out)["anatomies"][0]
    assert code == 0 and not lab1["far"]
    assert lab1["distance_mm"] == pytest.approx(1.5, abs=0.35)  # the bound of test_sdf_sheared
    assert lab1["direction"][0] > 0.95
    code, out, _ = run_cli(capsys, "sdf", "build", str(path), "--out", str(tmp_path / "f2"),
                           "--margin", "3")
    assert code == 0 and "sheared 20.00° (gantry tilt)" in out
    code, _, _ = run_cli(capsys, "sdf", "export", str(out_dir), "label_1", "--out",
                         str(tmp_path / "ball.nrrd"))
    _, header = nrrd.read(str(tmp_path / "ball.nrrd"))
    D = np.asarray(header["space directions"], float)
    assert code == 0 and np.allclose(D @ D.T, np.eye(3) * 0.25 ** 2)  # an orthogonal grid


def test_sdf_build_uses_cache_second_time(capsys):
    first = json.loads(run_cli(capsys, "sdf", "build", "phantom", "--json", "--margin", "5")[1])
    second = json.loads(run_cli(capsys, "sdf", "build", "phantom", "--json", "--margin", "5")[1])
    assert (first["from_cache"], second["from_cache"]) == (False, True)


def test_run_prints_pipeline(capsys):
    code, out, _ = run_cli(capsys, "run", "--summary", "--margin", "6")
    assert code == 0
    assert "Bony Labyrinth" in out and "dental_stone" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip()[:1].isdigit() and
            "Labyrinth" in ln]
    forces = [float(r[-2]) for r in rows]  # |F_SDF| along the descent
    assert forces[0] == 0.0 and forces[-1] == pytest.approx(2.0, abs=1e-6)
    assert forces == sorted(forces)  # grows as the burr approaches


@pytest.mark.parametrize("argv, message", [
    (["anatomy", "info", "nowhere.seg.nrrd"], "no such file"),
    (["sdf", "query", "not-a-dir", "0", "0", "0"], "no sdf.json"),
    (["run", "--preset", "bogus"], "bogus"),
    (["anatomy", "info", "phantom", "--spacing", "0.2", "0.3"], "one value or three"),
    (["anatomy", "info", "phantom", "--spacing", "0.2", "0.3", "0.4"], "one number"),
])
def test_input_errors_exit_2_with_message(capsys, argv, message):
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert err.startswith("vfconsole: error:") and message in err


def test_flat_nrrd_error_names_file(capsys, tmp_path):
    path = tmp_path / "flat.nrrd"
    nrrd.write(str(path), np.zeros((3, 3), np.uint8))
    code, _, err = run_cli(capsys, "anatomy", "info", str(path))
    assert code == 2 and "flat.nrrd" in err


def test_every_subpackage_is_installed():
    """pyproject lists packages explicitly (web_assets is mapped into console.web_assets):
    a new subpackage missing from the list would be absent after a non-editable install."""
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(root).parts)
             for p in (root / "console").rglob("__init__.py")}
    assert found | {"console.web_assets"} == listed
