"""console.pages: the start-up's large, written-once buffers are allocated without numpy's
huge-page advice (the label layers as they are read, the drill volume's start grids), and
the process's setting is back afterwards."""

from __future__ import annotations

import nrrd
import numpy as np
import pytest

from console import pages
from console.anatomy.nrrd_io import read_nrrd_segmentation
from console.anatomy.segmentation import Segment, Segmentation
from console.drilling.volume import DrillVolume


@pytest.fixture
def advice(monkeypatch):
    """numpy's huge-page advice as a recorded switch: (calls, the setting during each
    allocation the test asks about)."""
    state = {"on": True, "calls": []}

    def setter(flag):
        before = state["on"]
        state["on"] = bool(flag)
        state["calls"].append(bool(flag))
        return before

    monkeypatch.setattr(pages, "_numpy_hugepage_setter", lambda: setter)
    return state


def test_the_drill_volume_grids_are_allocated_without_the_advice(advice):
    """The advice is switched off once (the grids' allocation) and back on after; the
    grids are the start state all the same."""
    lab = np.zeros((6, 5, 4), np.uint8)
    lab[1:3, 1:3, 1:3] = 1
    lab[4, 3, 2] = 2
    seg = Segmentation([lab], [Segment("Bone", 1, (0,), (1, 1, 1), drillable=True),
                               Segment("Nerve", 2, (0,), (1, 1, 0))], np.eye(4))
    vol = DrillVolume.from_segmentation(seg)
    assert advice["calls"] == [False, True] and advice["on"] is True
    assert vol.remaining_volume_mm3 == 8.0 and vol.critical_volume_mm3() == {"Nerve": 1.0}


def test_a_label_map_is_read_without_the_advice(advice, tmp_path, monkeypatch):
    import console.anatomy.nrrd_io as nrrd_io

    seen = []
    real = nrrd_io._read_gzip_data

    def spy(*args):
        seen.append(advice["on"])
        return real(*args)

    monkeypatch.setattr(nrrd_io, "_read_gzip_data", spy)
    lab = np.zeros((6, 5, 4), np.float32)
    lab[2, 2, 2] = 3.0
    path = tmp_path / "m.nrrd"
    nrrd.write(str(path), lab, {"encoding": "gzip", "space": "left-posterior-superior",
                                "space directions": np.eye(3)})
    seg = read_nrrd_segmentation(path)
    assert seen == [False] and advice["on"] is True
    assert seg.layers[0].dtype == np.uint8 and seg.layers[0][2, 2, 2] == 3
