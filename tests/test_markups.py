"""3D Slicer markups: every real file in shared/data/slicer/markups, the variants written
here (RAS/LPS JSON, units, point states, fcsv 4.0–5.x headers) and the refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from console.calibration.markups import MarkupsError, read_markups

MK = "slicer/markups"


# --------------------------------------------------------------------------- real files


def test_real_mrk_json_lps(shared_data):
    mk = read_markups(shared_data / MK / "20as179-ibd-NO-LICENSE/F.mrk.json")
    assert mk.format == "mrk.json" and mk.format_version == "1.0.3"
    assert mk.source_space == "LPS" and mk.markup_type == "Fiducial"
    assert mk.labels == ["F_5-1", "F_5-2", "F_5-3"]
    np.testing.assert_allclose(mk.positions_lps[1], [90.61249489795915, -62.44872959183671,
                                                     0.700000000000017])
    p = mk.points[0]
    assert (p.id, p.selected, p.visible, p.locked) == ("1", True, True, False)
    assert mk.locked is False


def test_real_mrk_json_without_points_is_refused(shared_data):
    path = shared_data / MK / "monailabel-autoanomalies/P.mrk.json"
    with pytest.raises(MarkupsError, match=r"P\.mrk\.json: no control points"):
        read_markups(path)
    assert read_markups(path, allow_empty=True).positions_lps.shape == (0, 3)


def test_real_fcsv_4_4_ras(shared_data):
    mk = read_markups(shared_data / MK / "slicer-core/L1.fcsv")
    assert mk.format_version == "4.4" and mk.source_space == "RAS"     # CoordinateSystem = 0
    assert mk.labels == ["L1-P1", "L1-P2"]
    np.testing.assert_allclose(mk.positions_lps, [[-43.3769, -23.1343, 0.0],
                                                  [-49.8834, 4.33769, 0.0]])
    assert mk.points[1].id == "vtkMRMLMarkupsFiducialNode_1"
    assert (mk.points[0].visible, mk.points[0].selected, mk.points[0].locked) == (True, True,
                                                                                  False)


def test_real_fcsv_4_7_noncontiguous_ids(shared_data):
    mk = read_markups(shared_data / MK / "slicerigt/ModelLandmarks.fcsv")
    assert len(mk.points) == 34 and mk.labels[0] == "T1L" and mk.labels[-1] == "L5R"
    assert mk.points[1].id == "vtkMRMLMarkupsFiducialNode_2"
    np.testing.assert_allclose(mk.positions_lps[0], [31.8965, 50.4649, 588.08])
    assert mk.positions_lps[:, 2].min() > 147 and mk.positions_lps[:, 2].max() < 591


def test_real_slicer3_fiducial_list(shared_data):
    mk = read_markups(shared_data / MK / "slicer-core/slicer3.fcsv")
    assert mk.format_version == "slicer3" and mk.source_space.startswith("RAS (assumed")
    assert mk.warnings and mk.name == "midsag"
    assert len(mk.points) == 56 and mk.labels[0] == "midsag2" and mk.labels[-1] == "midsag57"
    np.testing.assert_allclose(mk.positions_lps[0], [-12.5, 93.5, 7.5])
    assert mk.points[0].selected is True and mk.points[0].visible is True
    assert mk.points[0].locked is False and mk.points[0].id == ""    # list-level "# locked = 0"


# --------------------------------------------------------------------------- JSON variants


def _mrk(tmp_path, markups, name="x.mrk.json", schema="1.0.0"):
    doc = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                      f"Markups/Resources/Schema/markups-schema-v{schema}.json#",
           "markups": markups}
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def _cp(label, pos, **kw):
    return {"id": label, "label": label, "position": pos, **kw}


def test_mrk_json_ras_units_and_point_states(tmp_path):
    path = _mrk(tmp_path, [{"type": "Fiducial", "coordinateSystem": "RAS",
                            "coordinateUnits": ["um", "UCUM", "micrometer"],
                            "controlPoints": [
                                _cp("a", [1000.0, 2000.0, 3000.0], positionStatus="defined"),
                                _cp("b", [0.0, 0.0, 0.0], positionStatus="preview"),
                                {"label": "c", "positionStatus": "undefined"},
                                _cp("d", [-500.0, 0.0, 250.0])]}], schema="1.0.4")
    mk = read_markups(path)
    assert mk.format_version == "1.0.4" and mk.source_space == "RAS"
    assert mk.labels == ["a", "d"] and mk.skipped == ("b", "c")
    np.testing.assert_allclose(mk.positions_lps, [[-1.0, -2.0, 3.0], [0.5, 0.0, 0.25]])
    assert mk.points[0].selected is None          # no flags in the file


def test_mrk_json_without_coordinate_system_is_lps_by_schema(tmp_path):
    path = _mrk(tmp_path, [{"type": "Line", "controlPoints": [_cp("p", [1.0, 2.0, 3.0]),
                                                              _cp("q", [4.0, 5.0, 6.0])]}])
    mk = read_markups(path)
    assert mk.source_space.startswith("LPS (schema default")
    assert mk.markup_type == "Line"
    np.testing.assert_allclose(mk.positions_lps, [[1, 2, 3], [4, 5, 6]])


def test_mrk_json_several_markups_need_an_index(tmp_path):
    path = _mrk(tmp_path, [
        {"type": "Fiducial", "name": "F", "controlPoints": [_cp("a", [1, 2, 3])]},
        {"type": "Fiducial", "name": "G", "controlPoints": [_cp("b", [4, 5, 6])]}])
    with pytest.raises(MarkupsError, match=r"holds 2 markups .*'F'.*'G'"):
        read_markups(path)
    assert read_markups(path, markup_index=1).labels == ["b"]
    with pytest.raises(MarkupsError, match="out of range"):
        read_markups(path, markup_index=2)


@pytest.mark.parametrize("text, match", [
    ('{"@schema": "x", "markups": [{"type": "Fiducial", "controlPoints": [{"posi', "invalid JSON"),
    ("[1, 2]", "no 'markups' list"),
    ('{"markups": []}', "'markups' list is empty"),
    ('{"markups": [{"type": "Fiducial", "coordinateSystem": "IJK", "controlPoints": []}]}',
     r"markups\[0\]\.coordinateSystem: unknown coordinate system 'IJK'"),
    ('{"markups": [{"type": "Fiducial", "coordinateUnits": "cm", "controlPoints": []}]}',
     "unsupported unit 'cm'"),
    ('{"markups": [{"controlPoints": [{"label": "a", "position": [1, "x", 3]}]}]}',
     r"controlPoints\[0\]\.position: must be 3 numbers"),
    ('{"markups": [{"controlPoints": [{"label": "a", "position": [1, 2]}]}]}',
     "must be 3 numbers"),
    ('{"markups": [{"controlPoints": [{"label": "a"}]}]}', r"position: missing"),
    ('{"markups": [{"controlPoints": [{"label": "a", "position": [1, 2, 3], '
     '"positionStatus": "maybe"}]}]}', "unknown status 'maybe'"),
    ('{"markups": [{"controlPoints": [{"label": "a", "position": [1, 2, 3], '
     '"selected": "yes"}]}]}', r"controlPoints\[0\]\.selected: must be true/false"),
])
def test_mrk_json_refusals(tmp_path, text, match):
    path = tmp_path / "bad.mrk.json"
    path.write_text(text)
    with pytest.raises(MarkupsError, match=match) as info:
        read_markups(path)
    assert "bad.mrk.json" in str(info.value)


# --------------------------------------------------------------------------- FCSV variants

HEAD = "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"


def _fcsv(tmp_path, text, name="x.fcsv"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("cs, flip", [("0", True), ("RAS", True), ("1", False), ("LPS", False)])
def test_fcsv_coordinate_system_header(tmp_path, cs, flip):
    path = _fcsv(tmp_path, f"# Markups fiducial file version = 4.11\n# CoordinateSystem = {cs}\n"
                           + HEAD + "1,10,20,30,0,0,0,1,1,0,1,pin,,\n")
    mk = read_markups(path)
    np.testing.assert_allclose(mk.positions_lps[0], [-10, -20, 30] if flip else [10, 20, 30])
    assert mk.source_space == ("RAS" if flip else "LPS")
    assert (mk.points[0].visible, mk.points[0].selected, mk.points[0].locked) == (True, False,
                                                                                  True)


def test_fcsv_slicer5_extra_columns_and_quoted_label(tmp_path):
    path = _fcsv(tmp_path, "# Markups fiducial file version = 5.2\n# CoordinateSystem = LPS\n"
                           + HEAD + '1,1.5,2.5,3.5,0,0,0,1,1,1,0,"pin, left",a note,,2,0\n'
                           "2,4,5,6,0,0,0,1,1,1,0,F-2,,,2,0\n")
    mk = read_markups(path)
    assert mk.labels == ["pin, left", "F-2"] and mk.points[0].description == "a note"
    np.testing.assert_allclose(mk.positions_lps, [[1.5, 2.5, 3.5], [4, 5, 6]])


def test_fcsv_old_version_without_coordinate_system_is_ras_assumed(tmp_path):
    path = _fcsv(tmp_path, "# Markups fiducial file version = 4.2\n" + HEAD
                 + "vtkMRMLMarkupsFiducialNode_0,1,2,3,0,0,0,1,1,1,0,F-1,,\n")
    mk = read_markups(path)
    assert mk.source_space.startswith("RAS (assumed") and mk.warnings
    np.testing.assert_allclose(mk.positions_lps[0], [-1, -2, 3])


def test_fcsv_without_columns_line_uses_the_slicer4_layout(tmp_path):
    path = _fcsv(tmp_path, "# Markups fiducial file version = 4.6\n# CoordinateSystem = 1\n"
                           "id0,7,8,9,0,0,0,1,0,1,0,X,,\n")
    mk = read_markups(path)
    assert mk.labels == ["X"] and mk.points[0].visible is False
    np.testing.assert_allclose(mk.positions_lps[0], [7, 8, 9])


@pytest.mark.parametrize("text, match", [
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = 2\n" + HEAD
     + "1,1,2,3,0,0,0,1,1,1,0,a,,\n", r"unknown coordinate system '# CoordinateSystem = 2'"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
     "# columns = id,label,vis\n1,a,1\n", "lacks x, y, z"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n" + HEAD
     + "1,1,2\n", "line 4: 3 fields"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n" + HEAD
     + "1,1,abc,3,0,0,0,1,1,1,0,a,,\n", "line 4: column y is not a number: 'abc'"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n" + HEAD
     + "1,1,2,nan,0,0,0,1,1,1,0,a,,\n", "column z is not finite"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n" + HEAD
     + "1,1,2,3,0,0,0,1,yes,1,0,a,,\n", "flag vis is not 0/1"),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n" + HEAD,
     "no control points"),
])
def test_fcsv_refusals(tmp_path, text, match):
    path = _fcsv(tmp_path, text, "bad.fcsv")
    with pytest.raises(MarkupsError, match=match) as info:
        read_markups(path)
    assert "bad.fcsv" in str(info.value)


def test_unreadable_and_unknown_files(tmp_path):
    with pytest.raises(MarkupsError, match="cannot read"):
        read_markups(tmp_path / "missing.fcsv")
    (tmp_path / "bin.fcsv").write_bytes(b"# Markups\xff\xfe\n")
    with pytest.raises(MarkupsError, match="not UTF-8"):
        read_markups(tmp_path / "bin.fcsv")
    (tmp_path / "pts.txt").write_text("1 2 3\n")
    with pytest.raises(MarkupsError, match="not a Slicer markups file"):
        read_markups(tmp_path / "pts.txt")
    assert issubclass(MarkupsError, ValueError)
