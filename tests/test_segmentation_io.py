"""Segmentation import: every real Slicer file, the nnU-Net label map, the FIVRS PNG stacks,
and clear errors for bad input. Facts checked against ../shared/data/*/README.md."""

from __future__ import annotations

import json
import shutil

import nrrd
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from console.anatomy.labels import LabelEntry, LabelTable, read_label_table
from console.anatomy.nrrd_io import read_nrrd_segmentation
from console.anatomy.png_stack import overlap_color, read_png_stack
from console.anatomy.segmentation import Segment, Segmentation, SegmentationError
from console.anatomy.sources import load_source
from console.frames import T_LPS_RAS

SEG = "slicer/seg"


def seg_path(data, rel):
    return data / SEG / rel


def read_seg(data, rel):
    return read_nrrd_segmentation(seg_path(data, rel))


def centre_of_voxel(seg, ijk):
    return seg.T_image_ijk @ np.array([*ijk, 1.0])


# --------------------------------------------------------------------------- Slicer files
def test_single_layer_slicerio(shared_data):
    seg = read_seg(shared_data, "slicerio/Segmentation.seg.nrrd")
    assert seg.names == ["ribs", "cervical vertebral column", "thoracic vertebral column",
                         "lumbar vertebral column", "right lung", "left lung", "tissue"]
    assert [s.label for s in seg.segments] == list(range(1, 8))
    assert len(seg.layers) == 1 and seg.shape == (128, 128, 34)
    assert seg.source_space == "LPS"
    np.testing.assert_allclose(seg.T_image_ijk[:3, 3], [193.095993, 216.395996, -340.25])
    np.testing.assert_allclose(np.diag(seg.T_image_ijk)[:3], [-3.046876, -3.046876, 10.0],
                               rtol=1e-6)
    assert seg.segment("right lung").color == pytest.approx((0.0862745, 0.772549, 0.278431))
    # Segments partition the single layer: their voxel counts add up to the non-zero voxels.
    assert sum(s.voxels for s in seg.stats()) == int(np.count_nonzero(seg.layers[0]))


def test_overlapping_multilayer(shared_data):
    seg = read_seg(shared_data, "slicerio/SegmentationOverlapping.seg.nrrd")
    assert len(seg.layers) == 2
    sphere = seg.segment("overlapping sphere")
    assert (sphere.label, sphere.layers) == (1, (1,))
    assert sphere.segment_id.startswith("2.25.")
    ribs = seg.segment("ribs")
    assert (ribs.label, ribs.layers) == (1, (0,))
    # Same label value on two layers are two different segments; they overlap in space.
    both = seg.mask("overlapping sphere") & seg.mask("tissue")
    assert both.any()
    single = read_seg(shared_data, "slicerio/Segmentation.seg.nrrd")
    np.testing.assert_array_equal(single.mask("tissue"), seg.mask("tissue"))


def test_sanam_multilayer_ids_out_of_order(shared_data):
    seg = read_seg(shared_data, "sanam-t-3dmodel-dicom/Segmentation.seg.nrrd")
    assert seg.names == ["Ulna", "Radius", "Humerus", "Forearm"]
    assert [s.segment_id for s in seg.segments] == ["Segment_2", "Segment_3", "Segment_4",
                                                     "Segment_1"]
    assert seg.segment("Forearm").layers == (1,)
    np.testing.assert_allclose(seg.spacing_mm, [0.318359, 0.318359, 0.7], rtol=1e-5)


def test_old_slicer4_one_segment_per_index_ras_permuted(shared_data):
    seg = read_seg(shared_data, "slicer-core/OldSlicerSegmentation.seg.nrrd")
    assert seg.names == ["Segment_1", "Segment_2", "Segment_3"]
    assert [s.layers for s in seg.segments] == [(0,), (1,), (2,)]
    assert seg.source_space == "RAS"
    # RAS directions (0,-1,0) (0,0,-1) (1.3,0,0) become LPS (0,1,0) (0,0,-1) (-1.3,0,0).
    np.testing.assert_allclose(seg.T_image_ijk[:3, :3],
                               [[0, 0, -1.3], [1, 0, 0], [0, -1, 0]], atol=1e-5)
    np.testing.assert_allclose(seg.T_image_ijk[:3, 3], [65.844971, -62.928604, 21.785698])


def test_shared_labelmap_ras_matches_old_style(shared_data):
    new = read_seg(shared_data, "slicer-core/SlicerSegmentation.seg.nrrd")
    old = read_seg(shared_data, "slicer-core/OldSlicerSegmentation.seg.nrrd")
    assert [(s.name, s.label, s.layers) for s in new.segments] == [
        ("Segment_1", 1, (0,)), ("Segment_2", 1, (1,)), ("Segment_3", 2, (0,))]
    np.testing.assert_allclose(new.T_image_ijk, old.T_image_ijk)
    for name in ("Segment_1", "Segment_3"):  # the same scene: identical where unchanged
        np.testing.assert_array_equal(new.mask(name), old.mask(name))


def test_ras_and_lps_versions_of_mrhead_agree(shared_data):
    """The pradhanbabut file is MRHead saved by Slicer 5 in LPS; Slicer-core's are RAS."""
    lps = read_nrrd_segmentation(seg_path(shared_data, "pradhanbabut-brain-NO-LICENSE/"
                                                        "Segmentation.seg.nrrd"))
    ras = read_seg(shared_data, "slicer-core/SlicerSegmentation.seg.nrrd")
    assert lps.source_space == "LPS" and ras.source_space == "RAS"
    # Both describe the same MRHead voxel axes once in LPS.
    np.testing.assert_allclose(lps.T_image_ijk[:3, :3], ras.T_image_ijk[:3, :3], atol=1e-5)


def test_early_slicerrt_format(shared_data):
    path = seg_path(shared_data, "slicerrt/EclipseProstate_Expanded_5_5_5_Rectum.seg.nrrd")
    seg = read_nrrd_segmentation(path)
    assert seg.names == ["Expanded_5_5_5_Rectum"]
    assert seg.segment("Expanded_5_5_5_Rectum").color == (0.5, 0.5, 0.5)  # DefaultColor
    assert seg.shape == (46, 52, 48)
    assert "RAS" in seg.source_space
    # The file origin is that of extent index 0; the first stored voxel is at (231, 266, -2).
    ras_first = np.array([250 - 0.976562 * 231, 250 - 0.976562 * 266, -122.5 + 2.5 * -2])
    np.testing.assert_allclose(centre_of_voxel(seg, (0, 0, 0))[:3],
                               (T_LPS_RAS[:3, :3] @ ras_first), atol=1e-4)


@pytest.mark.parametrize("rel", [
    "slicerio/Segmentation.seg.nrrd", "slicerio/SegmentationOverlapping.seg.nrrd",
    "slicer-core/OldSlicerSegmentation.seg.nrrd", "slicer-core/SlicerSegmentation.seg.nrrd",
    "slicerrt/EclipseProstate_Expanded_5_5_5_Rectum.seg.nrrd",
    "sanam-t-3dmodel-dicom/Segmentation.seg.nrrd",
    "pradhanbabut-brain-NO-LICENSE/Segmentation.seg.nrrd",
])
def test_every_slicer_file_bbox_within_segment_extent(shared_data, rel):
    """Each segment's voxels lie inside its SegmentN_Extent (relative to the file)."""
    path = seg_path(shared_data, rel)
    seg = read_nrrd_segmentation(path)
    _, header = nrrd.read(str(path), index_order="F")
    early = "space" not in header
    start = np.array([int(v) for v in header.get("Segmentation_Extent", "0 0 0 0 0 0")
                      .split()][0::2]) if early else np.zeros(3, int)
    for n, (s, stat) in enumerate(zip(seg.segments, seg.stats(), strict=True)):
        ext = np.array([int(v) for v in header[f"Segment{n}_Extent"].split()])
        lo, hi = ext[0::2] - start, ext[1::2] - start
        assert np.all(np.array(stat.bbox_ijk[0]) >= lo), s.name
        assert np.all(np.array(stat.bbox_ijk[1]) <= hi), s.name
        assert stat.volume_mm3 == pytest.approx(stat.voxels * seg.voxel_volume_mm3)


# --------------------------------------------------------------------------- label maps
def test_label_map_float_oblique(jhu):
    assert len(jhu.segments) == 16
    assert jhu.layers[0].dtype == np.uint8
    iac = {s.name: s for s in jhu.stats()}["IAC"]
    assert iac.label == 6 and 280 < iac.volume_mm3 < 340  # "label 6 is about 312 mm³"
    lab = {s.name: s for s in jhu.stats()}["Bony Labyrinth"]
    assert lab.label == 5
    # Oblique directions are kept, not squared off.
    off_diag = jhu.T_image_ijk[:3, :3] - np.diag(np.diag(jhu.T_image_ijk[:3, :3]))
    assert np.abs(off_diag).max() > 1e-4
    np.testing.assert_allclose(jhu.spacing_mm, 0.0961, atol=1e-4)
    assert not jhu.segment("Facial Nerve").drillable and jhu.segment("Bone").drillable
    assert "Bone" not in jhu.critical_names()


def test_label_map_with_slicer_colour_table_formats(shared_data, tmp_path):
    seg_csv = read_label_table(shared_data / "anatomy/colortables/tbone_colortable.csv")
    assert seg_csv.entries[0] == LabelEntry(1, "Bone", (1.0, 0.980392, 0.862745))
    ctbl = tmp_path / "t.ctbl"
    ctbl.write_text("# Color table\n0 Background 0 0 0 0\n1 Bone 255 250 220 255\n"
                    "2 Nerve 244 214 49 255\n")
    table = read_label_table(ctbl)
    assert [(e.label, e.name) for e in table.entries] == [(1, "Bone"), (2, "Nerve")]
    lab = np.zeros((6, 6, 6), np.float32)
    lab[1:3, 1:3, 1:3] = 1
    lab[4, 4, 4] = 2
    nrrd.write(str(tmp_path / "m.nrrd"), lab, {"space": "left-posterior-superior",
                                               "space directions": np.eye(3) * 0.5,
                                               "space origin": [1.0, 2.0, 3.0]})
    seg = load_source(tmp_path / "m.nrrd", ctbl)
    assert [(s.name, s.voxels) for s in seg.stats()] == [("Bone", 8), ("Nerve", 1)]
    assert seg.stats()[1].bbox_mm == ((2.75, 3.75, 4.75), (3.25, 4.25, 5.25))


# --------------------------------------------------------------------------- PNG stacks
@pytest.fixture(scope="module")
def labels(shared_data):
    return read_label_table(shared_data / "anatomy/labels.csv")


def test_png_stack_rt143(shared_data, labels):
    seg = read_png_stack(shared_data / "anatomy/stacks/RT143_256", labels, 0.192198)
    assert seg.shape == (256, 256, 253)
    st = {s.name: s for s in seg.stats()}
    assert st["Chorda Tympani"].volume_mm3 == pytest.approx(2.3, abs=0.2)  # README: 2.3 mm³
    assert 6000 < st["Sinus + Dura"].volume_mm3 < 20000
    assert "unknown" in seg.source_space
    # Overlap voxels (alpha 254) are in both segments: bone and the facial nerve share some.
    assert (seg.mask("Bone") & seg.mask("Facial Nerve")).any()


def test_png_pixel_mapping_and_overlap_decoding(tmp_path, labels):
    """Pixel [row, col] of file k is voxel (row, col, k); alpha 254 decodes into both."""
    bone, nerve = labels.by_label()[1], labels.by_label()[10]
    folder = tmp_path / "stack"
    folder.mkdir()
    for k in range(12):  # 12 files: plane0010.png must sort after plane009.png
        rgba = np.zeros((4, 5, 4), np.uint8)
        if k == 10:
            rgba[1, 3] = [*bone.png_rgb, 255]
            rgba[2, 4] = [*overlap_color(bone.color, nerve.color), 254]
        Image.fromarray(rgba, "RGBA").save(folder / f"plane00{k}.png")
    seg = read_png_stack(folder, labels, [0.1, 0.2, 0.3])
    assert seg.names == ["Bone", "Facial Nerve"]
    assert np.argwhere(seg.mask("Bone")).tolist() == [[1, 3, 10], [2, 4, 10]]
    assert np.argwhere(seg.mask("Facial Nerve")).tolist() == [[2, 4, 10]]
    assert [w for w in seg.warnings if "empty" in w]  # the table's other labels are empty
    np.testing.assert_allclose(np.diag(seg.T_image_ijk)[:3], [0.1, 0.2, 0.3])


def test_png_stack_header_in_ras_is_recorded_as_ras_and_labels_above_255_refused(
        tmp_path, labels):
    """A stack whose header JSON is in RAS: the geometry is converted to LPS and the source
    space says RAS (it said LPS); a table giving a PNG colour to a label above 255 (the
    layers hold 1..255) is refused naming the table, not an OverflowError."""
    bone = labels.by_label()[1]
    folder = tmp_path / "stk"
    folder.mkdir()
    for k in range(3):
        rgba = np.zeros((4, 5, 4), np.uint8)
        rgba[1, 2] = [*bone.png_rgb, 255]
        Image.fromarray(rgba, "RGBA").save(folder / f"plane{k}.png")
    (tmp_path / "stk.nrrd_header.json").write_text(json.dumps({
        "space": "right-anterior-superior", "sizes": [4, 5, 3],
        "space directions": [[0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.3]],
        "space origin": [10.0, 20.0, 30.0]}))
    seg = read_png_stack(folder, labels)
    assert seg.source_space.startswith("RAS") and "converted to LPS" in seg.source_space
    np.testing.assert_allclose(seg.T_image_ijk[:3, 3], [-10.0, -20.0, 30.0])
    big = LabelTable((*labels.entries, LabelEntry(300, "Extra", (0.5, 0.5, 0.5), (1, 2, 3))),
                     "big.csv")
    with pytest.raises(SegmentationError, match=r"big\.csv: label\(s\) \[300\].*1\.\.255"):
        read_png_stack(folder, big)


def test_png_three_way_overlap_rt147(shared_data, labels):
    seg = read_png_stack(shared_data / "anatomy/stacks/RT147_256", labels, 0.192138)
    assert len(seg.layers) == 3
    triple = seg.mask("Bone") & seg.mask("IAC") & seg.mask("Superior Vestibular Nerve")
    assert triple.sum() == 7  # the seven alpha-253 voxels of the file
    assert {"Mandible", "EAC"}.isdisjoint(seg.names)  # README: RT147 has no EAC/TMJ


def test_png_stack_with_header_json_ear3_512(shared_data, labels):
    seg = read_png_stack(shared_data / "anatomy/stacks/ear3_512", labels)
    hdr = json.loads((shared_data / "anatomy/stacks/ear3_512.nrrd_header.json").read_text())
    np.testing.assert_allclose(seg.T_image_ijk[:3, :3], np.asarray(hdr["space directions"]).T)
    np.testing.assert_allclose(seg.T_image_ijk[:3, 3], hdr["space origin"])
    assert seg.source_space.startswith("LPS")
    with pytest.raises(SegmentationError, match="disagrees"):
        read_png_stack(shared_data / "anatomy/stacks/ear3_512", labels, 0.2)


def test_png_stack_needs_spacing_and_matching_table(shared_data, labels, tmp_path):
    with pytest.raises(SegmentationError, match="--spacing"):
        read_png_stack(shared_data / "anatomy/stacks/LT151_256", labels)
    wrong = LabelTable((LabelEntry(1, "Bone", (1.0, 0.980392, 0.862745), (255, 249, 219)),),
                       "wrong.csv")
    with pytest.raises(SegmentationError, match=r"plane00\d+\.png.*does not match"):
        read_png_stack(shared_data / "anatomy/stacks/LT151_256", wrong, 0.19)
    with pytest.raises(SegmentationError, match="needs --labels"):
        load_source(shared_data / "anatomy/stacks/LT151_256", None, 0.19)


# --------------------------------------------------------------------------- bad input
@pytest.fixture
def slicer_copy(shared_data, tmp_path):
    src = seg_path(shared_data, "slicerio/Segmentation.seg.nrrd")
    dst = tmp_path / "s.seg.nrrd"
    shutil.copy(src, dst)
    return dst


def test_truncated_file_is_refused(slicer_copy):
    raw = slicer_copy.read_bytes()
    slicer_copy.write_bytes(raw[: len(raw) - 4000])
    with pytest.raises(SegmentationError, match=r"s\.seg\.nrrd.*truncated"):
        read_nrrd_segmentation(slicer_copy)


def test_corrupt_gzip_is_refused(slicer_copy):
    raw = bytearray(slicer_copy.read_bytes())
    head = raw.index(b"\n\n") + 2
    raw[head + 100: head + 140] = b"\x00" * 40
    slicer_copy.write_bytes(bytes(raw))
    with pytest.raises(SegmentationError, match=r"s\.seg\.nrrd"):
        read_nrrd_segmentation(slicer_copy)


def _rewrite_header(path, old: bytes, new: bytes):
    raw = path.read_bytes()
    assert old in raw
    path.write_bytes(raw.replace(old, new, 1))


def test_unknown_space_is_refused(slicer_copy):
    _rewrite_header(slicer_copy, b"space: left-posterior-superior",
                    b"space: left-anterior-superior")
    with pytest.raises(SegmentationError, match="unsupported space 'left-anterior-superior'"):
        read_nrrd_segmentation(slicer_copy)


def test_duplicate_names_are_refused(slicer_copy):
    _rewrite_header(slicer_copy, b"Segment1_Name:=cervical vertebral column",
                    b"Segment1_Name:=ribs")
    with pytest.raises(SegmentationError, match="duplicate segment name 'ribs'"):
        read_nrrd_segmentation(slicer_copy)


def test_shared_label_value_is_refused_naming_both(slicer_copy):
    _rewrite_header(slicer_copy, b"Segment1_LabelValue:=2", b"Segment1_LabelValue:=1")
    with pytest.raises(SegmentationError, match="segments 'ribs' and 'cervical vertebral "
                                                "column' both have label value 1 on layer 0"):
        read_nrrd_segmentation(slicer_copy)


def test_missing_label_value_in_a_multi_segment_file_is_refused(slicer_copy):
    _rewrite_header(slicer_copy, b"Segment1_LabelValue:=2\n", b"")
    with pytest.raises(SegmentationError, match=r"Segment1 \('cervical vertebral column'\) has "
                                                r"no Segment1_LabelValue.*'ribs'"):
        read_nrrd_segmentation(slicer_copy)


def _detached(tmp_path, data_file):
    """A detached label map (header + raw) whose header names ``data_file``; returns its path."""
    lab = np.zeros((4, 5, 6), np.uint8)
    lab[1:3, 1:4, 2:5] = 1
    header = tmp_path / "h" / "m.nhdr"
    header.parent.mkdir(parents=True)
    nrrd.write(str(header), lab, {"space": "left-posterior-superior",
                                  "space directions": np.eye(3) * 0.5},
               detached_header=True)
    raw = next(header.parent.glob("m.raw*"))
    target = (header.parent / data_file)
    target.parent.mkdir(parents=True, exist_ok=True)
    raw.replace(target)
    text = header.read_text()
    old = next(line for line in text.splitlines() if line.startswith("data file:"))
    header.write_text(text.replace(old, f"data file: {data_file}"))
    return header, lab


def test_detached_data_file_must_lie_under_the_header_folder(tmp_path):
    header, lab = _detached(tmp_path, "sub/m.raw")
    seg = read_nrrd_segmentation(header)  # in a subfolder: read
    assert seg.mask(seg.segments[0].name).sum() == lab.sum()
    for n, bad in enumerate(("../m.raw", str(tmp_path / "elsewhere" / "m.raw"))):
        header, _ = _detached(tmp_path / f"bad{n}", bad)
        with pytest.raises(SegmentationError, match="lies outside the header's folder"):
            read_nrrd_segmentation(header)


def test_layer_out_of_range_is_refused(slicer_copy):
    _rewrite_header(slicer_copy, b"Segment0_Layer:=0", b"Segment0_Layer:=3")
    with pytest.raises(SegmentationError, match="layer 3"):
        read_nrrd_segmentation(slicer_copy)


def test_missing_layer_in_a_multi_layer_file_is_refused(shared_data, tmp_path):
    """A real two-layer Slicer file whose overlapping segment lost its SegmentN_Layer: its
    layer cannot be guessed (it was taken as layer 0, where another segment has its label
    value: a silent wrong geometry): refused naming the segment and the field."""
    dst = tmp_path / "o.seg.nrrd"
    shutil.copy(seg_path(shared_data, "slicerio/SegmentationOverlapping.seg.nrrd"), dst)
    _rewrite_header(dst, b"Segment7_Layer:=1\n", b"")
    with pytest.raises(SegmentationError, match=r"o\.seg\.nrrd: Segment7 \('overlapping "
                                                r"sphere'\) has no Segment7_Layer in a file of 2"):
        read_nrrd_segmentation(dst)


def test_a_label_map_without_an_origin_says_so(tmp_path):
    """A label map with no 'space origin' is placed at (0, 0, 0), and the reader says so (a
    file cropped from a scan would otherwise sit shifted, silently); with one it says
    nothing about it."""
    lab = np.zeros((4, 5, 6), np.uint8)
    lab[1:3, 1:4, 2:5] = 1
    for with_origin in (False, True):
        header = {"space": "left-posterior-superior", "space directions": np.eye(3) * 0.5}
        if with_origin:
            header["space origin"] = np.array([1.0, 2.0, 3.0])
        path = tmp_path / f"o{int(with_origin)}.nrrd"
        nrrd.write(str(path), lab, header)
        seg = read_nrrd_segmentation(path)
        said = [w for w in seg.warnings if "no 'space origin'" in w]
        assert bool(said) is not with_origin, seg.warnings
        np.testing.assert_allclose(seg.T_image_ijk[:3, 3], [1, 2, 3] if with_origin else 0)


def test_wrong_dimension_is_refused(tmp_path):
    nrrd.write(str(tmp_path / "flat.nrrd"), np.zeros((4, 4), np.uint8))
    with pytest.raises(SegmentationError, match="flat.nrrd.*2-D"):
        read_nrrd_segmentation(tmp_path / "flat.nrrd")


def test_float_image_is_not_a_label_map(tmp_path):
    nrrd.write(str(tmp_path / "ct.nrrd"), np.full((4, 4, 4), 0.5, np.float32))
    with pytest.raises(SegmentationError, match="non-integer"):
        read_nrrd_segmentation(tmp_path / "ct.nrrd")


def test_label_table_mismatch_and_empty_segment(tmp_path):
    lab = np.zeros((4, 4, 4), np.uint8)
    lab[0, 0, 0], lab[1, 1, 1] = 1, 7
    nrrd.write(str(tmp_path / "m.nrrd"), lab, {"space": "RAS", "space directions": np.eye(3)})
    table = tmp_path / "t.csv"
    table.write_text("label,name,slicer_color_float\n1,Bone,1 1 1\n2,Nerve,1 1 0\n")
    with pytest.raises(SegmentationError, match=r"\[7\].*not in the label table"):
        read_nrrd_segmentation(tmp_path / "m.nrrd", read_label_table(table))
    table.write_text("label,name,slicer_color_float\n1,Bone,1 1 1\n2,Nerve,1 1 0\n7,X,0 0 1\n")
    seg = read_nrrd_segmentation(tmp_path / "m.nrrd", read_label_table(table))
    assert seg.names == ["Bone", "X"]
    assert any("'Nerve'" in w and "empty" in w for w in seg.warnings)


def test_bad_label_tables(tmp_path):
    t = tmp_path / "t.csv"
    t.write_text("label,name,slicer_color_float\n1,Bone,1 1 1\n2,Bone,1 1 0\n")
    with pytest.raises(SegmentationError, match="duplicate name"):
        read_label_table(t)
    t.write_text("label,name,slicer_color_float\nx,Bone,1 1 1\n")
    with pytest.raises(SegmentationError, match="row 2: label 'x'"):
        read_label_table(t)
    with pytest.raises(SegmentationError, match="cannot read"):
        read_label_table(tmp_path / "missing.csv")


def test_segmentation_invariants():
    with pytest.raises(SegmentationError, match="singular"):
        Segmentation([np.zeros((2, 2, 2), np.uint8)], [], np.zeros((4, 4)))
    with pytest.raises(SegmentationError, match="shape"):
        Segmentation([np.zeros((2, 2, 2), np.uint8), np.zeros((2, 2, 3), np.uint8)], [],
                     np.eye(4))
    with pytest.raises(SegmentationError, match="layer 1"):
        Segmentation([np.zeros((2, 2, 2), np.uint8)], [Segment("a", 1, (1,), (1, 1, 1))],
                     np.eye(4))
    for label in (0, -2):
        with pytest.raises(SegmentationError, match=f"'a' has label value {label}"):
            Segmentation([np.zeros((2, 2, 2), np.int16)], [Segment("a", label, (0,), (1, 1, 1))],
                         np.eye(4))
    two = [np.zeros((2, 2, 2), np.uint8)] * 2
    with pytest.raises(SegmentationError, match="'a' and 'b' both have label value 2 on layer 1"):
        Segmentation(two, [Segment("a", 2, (0, 1), (1, 1, 1)), Segment("b", 2, (1,), (1, 1, 1))],
                     np.eye(4))
    Segmentation(two, [Segment("a", 2, (0,), (1, 1, 1)), Segment("b", 2, (1,), (1, 1, 1))],
                 np.eye(4))  # the same value on another layer is another segment


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1),
       dtype=st.sampled_from([np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.int64]),
       order=st.sampled_from("CF"), data=st.data())
def test_stats_of_chosen_segments_match_numpy(seed, dtype, order, data):
    """Counts and boxes of any chosen subset, over two layers, whatever the values around
    them (background, other labels, negative values, labels past 63): numpy's answer."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 40, 3))
    values = [1, 2, 5, 62, 63, 64, 200] + ([-3, 1000] if dtype != np.uint8 else [])
    labs = [np.where(rng.random(shape) < 0.7, 0, rng.choice(values, shape)).astype(dtype)
            for _ in range(2)]
    labs[1][labs[1] == labs[0]] = 0  # a label is in at most one layer at a voxel (as in files)
    layers = [np.asfortranarray(lab) if order == "F" else lab for lab in labs]
    labels = [1, 2, 5, 62, 63, 64, 200] + ([1000] if dtype != np.uint8 else [])
    segs = [Segment(f"s{v}", v, (0, 1) if v % 2 else (1,), (1, 1, 1)) for v in labels]
    seg = Segmentation(layers, segs, np.diag([0.5, 0.25, 1.0, 1.0]))
    chosen = data.draw(st.lists(st.sampled_from([s.name for s in segs]), min_size=1,
                                unique=True))
    got = seg.stats(chosen)
    assert [g.name for g in got] == chosen
    full = {g.name: g for g in seg.stats()}
    for g in got:
        s_def = seg.segment(g.name)
        inside = np.zeros(shape, bool)
        for L in s_def.layers:
            inside |= layers[L] == s_def.label
        assert g.voxels == int(inside.sum()) == full[g.name].voxels
        if g.voxels:
            idx = np.argwhere(inside)
            assert g.bbox_ijk == (tuple(idx.min(0).tolist()), tuple(idx.max(0).tolist()))
        else:
            assert g.bbox_ijk is None
    with pytest.raises(KeyError, match="nope"):
        seg.stats(["nope"])


def test_unsupported_source(tmp_path):
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(SegmentationError, match="unsupported file type"):
        load_source(tmp_path / "x.txt")
    with pytest.raises(SegmentationError, match="no such file"):
        load_source(tmp_path / "nope.nrrd")


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.integers(0, 700), min_size=1, max_size=300),
       dtype=st.sampled_from(["uint8", "uint16"]))
def test_present_labels_are_the_nonzero_values(values, dtype):
    from console.anatomy.nrrd_io import present_labels

    a = np.asarray(values) % (256 if dtype == "uint8" else 65536)
    layer = np.asfortranarray(np.resize(a.astype(dtype), (len(a), 1, 1)))
    assert present_labels(layer) == sorted(set(a.tolist()) - {0})


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.one_of(st.floats(-1e6, 1e6), st.integers(-300, 300),
                                 st.sampled_from([np.nan, np.inf, -np.inf])),
                       min_size=1, max_size=200), dtype=st.sampled_from(["float32", "float64"]))
def test_float_label_checks_match_numpy(values, dtype):
    from console.anatomy.nrrd_io import _float_flags

    a = np.asarray(values, dtype)
    finite, whole = _float_flags(a)
    assert finite == bool(np.isfinite(a).all())
    fin = a[np.isfinite(a)]
    assert whole == bool(np.array_equal(fin, np.round(fin)))


def test_a_plain_label_map_without_its_table_says_so(tmp_path):
    """Read without a label table, every value of a plain label map is a critical anatomy
    (its bone too): the load warns and names the fix; with the table it does not."""
    lab = np.zeros((6, 6, 6), np.float32)  # float labels, as jhu_011's
    lab[1:3, 1:3, 1:3] = 1
    lab[3:5, 3:5, 3:5] = 3
    nrrd.write(str(tmp_path / "lab.nrrd"), lab, {"space": "left-posterior-superior",
                                                 "space directions": np.eye(3) * 0.2,
                                                 "space origin": np.zeros(3)})
    seg = read_nrrd_segmentation(tmp_path / "lab.nrrd")
    assert [s.name for s in seg.segments] == ["label_1", "label_3"]
    assert [w for w in seg.warnings if "without a label table" in w and "--labels" in w
            and "2 values" in w]
    table = LabelTable((LabelEntry(1, "Bone", (1.0, 1.0, 1.0)),
                        LabelEntry(3, "Facial Nerve", (1.0, 1.0, 0.0))), source="t")
    named = read_nrrd_segmentation(tmp_path / "lab.nrrd", table)
    assert not [w for w in named.warnings if "label table" in w]
    assert named.critical_names() == ["Facial Nerve"]


@pytest.mark.parametrize("order", ["C", "F"])
def test_content_hash_names_the_voxels_in_either_memory_order(order):
    """The hash reads a layer in its own memory order (NRRD layers are Fortran-ordered; no
    copy): the same voxels give the same digest, one changed voxel another, and a layer
    holding the same values in the other order is told apart too (it names the array)."""
    rng = np.random.default_rng(3)
    lab = np.asarray(rng.integers(0, 3, (7, 5, 6)), np.uint8, order=order)
    T = np.diag([0.2, 0.2, 0.3, 1.0])
    segs = [Segment("a", 1, (0,), (1, 0, 0)), Segment("b", 2, (0,), (0, 1, 0))]
    seg = Segmentation([lab], segs, T)
    assert Segmentation([lab.copy(order=order)], segs, T).content_hash() == seg.content_hash()
    changed = lab.copy(order=order)
    changed[6, 4, 5] = (changed[6, 4, 5] + 1) % 3
    assert Segmentation([changed], segs, T).content_hash() != seg.content_hash()
    other = np.asarray(lab, order="F" if order == "C" else "C")
    assert Segmentation([other], segs, T).content_hash() != seg.content_hash()


# --------------------------------------------------------------------------- the gzip reader
def _every_shared_nrrd(shared_data):
    return sorted(p for p in shared_data.rglob("*.nrrd") if p.is_file())


def test_the_gzip_reader_reads_every_shared_file_as_pynrrd_does(shared_data):
    """ISA-L's inflate straight into the array (nrrd_io._read_gzip_data) gives the very
    array pynrrd gives, dtype, shape and memory order included, for every NRRD of the
    shared data (Slicer's segmentations of several versions, the float label map)."""
    from console.anatomy import nrrd_io

    paths = _every_shared_nrrd(shared_data)
    assert paths, f"no .nrrd files under {shared_data}"
    fast = 0
    for path in paths:
        with open(path, "rb") as fh:
            header = nrrd.read_header(fh)
            ours = nrrd_io._read_gzip_data(path, header, fh)
        if ours is None:
            continue
        fast += 1
        ref, _ = nrrd.read(str(path))
        if ref.dtype.kind == "f":  # float label data come out as labels
            ref = nrrd_io._as_labels(path, ref)
        assert ours.dtype == ref.dtype and ours.shape == ref.shape, path
        assert ours.flags.f_contiguous == ref.flags.f_contiguous and ours.flags.writeable
        np.testing.assert_array_equal(ours, ref, err_msg=str(path))
    assert fast >= len(paths) // 2, "the gzip path read fewer than half the shared files"


@pytest.mark.parametrize("dtype", ["u1", "<i2", ">i2", "<u2", ">f4", "<f8", "<i8", ">u4"])
@pytest.mark.parametrize("ndim", [3, 4])
def test_the_gzip_reader_agrees_with_pynrrd_on_every_type_and_endianness(tmp_path, dtype,
                                                                       ndim):
    """Written by pynrrd (gzip, either endianness, 3-D and 4-D): read back equal to pynrrd's
    own reading, the whole path (_read) included (float data as the labels they hold)."""
    from console.anatomy import nrrd_io

    rng = np.random.default_rng(7)
    shape = (3, 5, 4, 6)[:ndim] if ndim == 4 else (5, 4, 6)
    data = (rng.integers(0, 100, size=shape)).astype(np.dtype(dtype).newbyteorder("="))
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), data, {"encoding": "gzip",
                                 "endian": "big" if dtype.startswith(">") else "little"})
    with open(path, "rb") as fh:
        header = nrrd.read_header(fh)
        ours = nrrd_io._read_gzip_data(path, header, fh)
    ref, _ = nrrd.read(str(path))
    if ref.dtype.kind == "f":
        ref = nrrd_io._as_labels(path, ref)
    assert ours is not None and ours.dtype == ref.dtype and ours.shape == ref.shape
    np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(ours, data)
    np.testing.assert_array_equal(nrrd_io._read(path)[0], data)


def test_the_gzip_reader_leaves_other_layouts_to_pynrrd(tmp_path):
    """Raw encoding, a byte skip, a detached data file: not the fast path (None), and read
    right by pynrrd through _read."""
    from console.anatomy import nrrd_io

    data = np.arange(60, dtype=np.uint16).reshape(3, 4, 5)
    cases = {"raw": ({"encoding": "raw"}, False), "detached": ({"encoding": "gzip"}, True)}
    for name, (header, detached) in cases.items():
        path = tmp_path / (f"{name}.nhdr" if detached else f"{name}.nrrd")
        nrrd.write(str(path), data, header, detached_header=detached)
        with open(path, "rb") as fh:
            assert nrrd_io._read_gzip_data(path, nrrd.read_header(fh), fh) is None, name
        np.testing.assert_array_equal(nrrd_io._read(path)[0], data)


def test_gzip_data_longer_than_its_sizes_is_refused(tmp_path):
    """A header whose sizes say fewer voxels than the stream holds: refused naming the
    file, never cut to fit."""
    path = tmp_path / "long.nrrd"
    nrrd.write(str(path), np.ones((6, 6, 6), np.uint8), {"encoding": "gzip"})
    _rewrite_header(path, b"sizes: 6 6 6", b"sizes: 6 6 5")
    with pytest.raises(SegmentationError, match=r"long\.nrrd.*more than the 180 bytes"):
        read_nrrd_segmentation(path)


def test_gzip_data_cut_short_is_refused_as_truncated(tmp_path):
    """A stream that ends before the sizes' voxels (a file cut at the end of a gzip
    member, or one whose sizes say more): refused as truncated, naming the file."""
    path = tmp_path / "short.nrrd"
    nrrd.write(str(path), np.ones((6, 6, 6), np.uint8), {"encoding": "gzip"})
    _rewrite_header(path, b"sizes: 6 6 6", b"sizes: 6 6 7")
    with pytest.raises(SegmentationError, match=r"short\.nrrd.*ends after 216 of the 252 "
                                                r"bytes.*truncated"):
        read_nrrd_segmentation(path)


def _reference_labels(path):
    """pynrrd's reading, then the label checks (the path before the streaming decode):
    (labels, None) or (None, the error's message)."""
    from console.anatomy import nrrd_io

    data, _ = nrrd.read(str(path))
    try:
        return nrrd_io._as_labels(path, data), None
    except SegmentationError as exc:
        return None, str(exc)


@pytest.mark.parametrize("case", ["labels", "above_255", "nan", "inf", "half", "negative",
                                  "above_65535", "empty_labels"])
@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8"])
@pytest.mark.parametrize("chunk", [1001, 1 << 24])
def test_float_labels_decoded_while_inflating_match_the_checks_on_the_whole_array(
        tmp_path, monkeypatch, case, dtype, chunk):
    """Float label data are turned into labels chunk by chunk as they are inflated (no
    float array): the labels (uint8, uint16 above 255), or the error, are those of pynrrd's
    whole array through the label checks, for values that fit, a label above 255, NaN,
    infinity, a half, a negative value, one above 65535; chunks of 1001 bytes split values
    across chunks."""
    from console.anatomy import nrrd_io

    monkeypatch.setattr(nrrd_io, "_INFLATE_CHUNK", chunk)
    rng = np.random.default_rng(3)
    data = rng.integers(0, 17, size=(23, 19, 11)).astype(np.float64)
    special = {"above_255": 300.0, "nan": np.nan, "inf": np.inf, "half": 2.5,
               "negative": -1.0, "above_65535": 70000.0, "labels": 16.0,
               "empty_labels": 0.0}[case]
    data[11, 7, 5] = special
    if case == "empty_labels":
        data[:] = 0.0
    path = tmp_path / "f.nrrd"
    nrrd.write(str(path), data.astype(np.dtype(dtype).newbyteorder("=")),
               {"encoding": "gzip", "endian": "big" if dtype.startswith(">") else "little"})
    want, error = _reference_labels(path)
    if error is not None:
        with pytest.raises(SegmentationError) as got:
            nrrd_io._read(path)
        assert str(got.value) == error and str(path) in error
        return
    got, _ = nrrd_io._read(path)
    assert got.dtype == want.dtype == (np.uint16 if case == "above_255" else np.uint8)
    assert got.flags.f_contiguous
    np.testing.assert_array_equal(got, want)


def test_multibyte_gzip_data_without_endian_is_refused_not_guessed(tmp_path):
    """A gzip NRRD of 16-bit labels whose header has no ``endian`` line (written big-endian):
    refused naming the file and the field, as pynrrd refuses the raw encoding — never read
    as little-endian (labels 1 and 2 became 256 and 512)."""

    data = np.zeros((6, 5, 4), ">u2")
    data[1:3, 1:3, 1:3] = 1
    data[3:5, 2:4, 1:3] = 2
    path = tmp_path / "noendian.nrrd"
    nrrd.write(str(path), data, {"encoding": "gzip", "endian": "big"})
    raw = path.read_bytes()
    cut = raw.index(b"\n\n")
    head = b"\n".join(line for line in raw[:cut].split(b"\n")
                      if not line.startswith(b"endian:"))
    path.write_bytes(head + raw[cut:])
    assert b"endian" not in path.read_bytes()[:cut]
    with pytest.raises(SegmentationError, match=r"noendian\.nrrd.*endian"):
        read_nrrd_segmentation(path)
