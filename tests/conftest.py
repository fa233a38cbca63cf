"""Shared fixtures: the real test data in ../shared/data, found in exactly one place.

``shared_data`` looks for ``$VFCONSOLE_DATA`` or ``../shared/data`` beside the repository.
It skips the test with the reason when the data is absent, and fails instead when ``CI`` is
set (CI must never pass by skipping the real-data tests). Numba compiles into the package's
``__pycache__`` (``cache=True``), so only the first run of a fresh checkout pays for it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parents[1]

# No per-example deadlines: speed is measured by bench/, and a shared CI machine (or the
# first example loading a compiled kernel) must not turn a slow example into a failure.
settings.register_profile("vfconsole", deadline=None)
settings.load_profile("vfconsole")


def _data_root() -> Path | None:
    env = os.environ.get("VFCONSOLE_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data")
    for c in candidates:
        if (c / "anatomy").is_dir() and (c / "slicer").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = _data_root()
    if root is None:
        msg = ("real test data not found: set VFCONSOLE_DATA or put the data at "
               f"{REPO.parent / 'shared' / 'data'}")
        if os.environ.get("CI"):
            pytest.fail(msg + " (CI is set: real-data tests must run)")
        pytest.skip(msg)
    return root


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    """Keep SDF cache writes of every test inside pytest's temporary folders."""
    monkeypatch.setenv("VFCONSOLE_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture(scope="session")
def jhu(shared_data):
    """The nnU-Net label map jhu_011 (float labels, oblique LPS grid) with labels.csv."""
    from console.anatomy.labels import read_label_table
    from console.anatomy.nrrd_io import read_nrrd_segmentation

    return read_nrrd_segmentation(shared_data / "anatomy/labelmaps/jhu_011.seg.nrrd",
                                  read_label_table(shared_data / "anatomy/labels.csv"))


@pytest.fixture(scope="session")
def rt143(shared_data):
    """FIVRS stack RT143_256 at its published spacing, with labels.csv."""
    from console.anatomy.labels import read_label_table
    from console.anatomy.png_stack import read_png_stack

    return read_png_stack(shared_data / "anatomy/stacks/RT143_256",
                          read_label_table(shared_data / "anatomy/labels.csv"), 0.192198)


@pytest.fixture(scope="session")
def phantom():
    """The embedded phantom and its distance fields (built once per test session)."""
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import build_sdf

    seg = make_phantom()
    return seg, build_sdf(seg, progress=False)
