"""Stored distance fields are verified before the loop trusts them (docs/safety.md,
docs/formats.md): the manifest's sizes and checksums, the tables' lengths, the transform,
the value range; a damaged cache entry is removed and rebuilt with one line saying why;
leftovers of interrupted writes are cleaned up; a critical anatomy without a field refuses
the start."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from console.anatomy.sdf import (
    SDFError,
    SDFSet,
    build_params_hash,
    build_sdf,
    check_covers_critical,
    load_or_build,
    manifest,
    shear_deg,
    store_in_cache,
)
from console.anatomy.segmentation import Segment, Segmentation


def two_balls() -> Segmentation:
    """Two balls on a small 0.2 mm grid (one exact level)."""
    shape = (50, 40, 40)
    T = np.diag([0.2, 0.2, 0.2, 1.0])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    p = ijk * 0.2
    lab = np.zeros(shape, np.uint8)
    lab[np.linalg.norm(p - [3.0, 4.0, 4.0], axis=-1) <= 1.5] = 1
    lab[np.linalg.norm(p - [7.0, 4.0, 4.0], axis=-1) <= 1.0] = 2
    return Segmentation([lab], [Segment("a", 1, (0,), (1, 0, 0)),
                                Segment("b", 2, (0,), (0, 1, 0))], T)


@pytest.fixture
def folder(tmp_path):
    fields = build_sdf(two_balls(), margin_mm=2.0, progress=False)
    return fields.save(tmp_path / "f")


def _meta(folder):
    return json.loads((folder / "sdf.json").read_text())


def _write_meta(folder, meta, rehash=True):
    if rehash:
        meta["manifest"] = manifest(folder)
    (folder / "sdf.json").write_text(json.dumps(meta))


def test_manifest_records_sizes_and_checksums(folder):
    meta = _meta(folder)
    for name in ("data.npy", "bricks.npy"):
        assert meta["manifest"][name]["bytes"] == (folder / name).stat().st_size
        assert len(meta["manifest"][name]["sha256"]) == 64
    assert meta["info"]["segmentation_hash"] is None or meta["info"]["segmentation_hash"]
    assert meta["info"]["margin_mm"] == 2.0
    assert not list(folder.glob(".*tmp*"))  # the temporary names are gone
    SDFSet.load(folder)


def test_a_flipped_byte_is_refused_naming_the_file(folder):
    raw = bytearray((folder / "data.npy").read_bytes())
    raw[-7] ^= 0x10
    (folder / "data.npy").write_bytes(bytes(raw))
    with pytest.raises(SDFError, match=r"data\.npy: checksum \(sha256\) differs"):
        SDFSet.load(folder)


def test_no_manifest_is_refused(folder):
    meta = _meta(folder)
    del meta["manifest"]
    _write_meta(folder, meta, rehash=False)
    with pytest.raises(SDFError, match="no manifest"):
        SDFSet.load(folder)


def test_names_one_short_is_refused(folder):
    meta = _meta(folder)
    meta["names"] = meta["names"][:1]
    _write_meta(folder, meta)
    with pytest.raises(SDFError, match="disagree in length"):
        SDFSet.load(folder)


@pytest.mark.parametrize("bad", [np.nan, 0.0])
def test_a_non_finite_or_singular_transform_is_refused(folder, bad):
    meta = _meta(folder)
    meta["T_image_ijk"][1][1] = bad
    (folder / "sdf.json").write_text(json.dumps(meta))  # (NaN: json's extension)
    with pytest.raises(SDFError, match="finite invertible"):
        SDFSet.load(folder)


@pytest.mark.parametrize("name", ["data.npy", "bricks.npy"])
@pytest.mark.parametrize("old, new", [(b")", b"("), (b"'shape'", b"'shape")])
def test_a_damaged_array_header_is_refused_as_unreadable(folder, name, old, new):
    """A flipped byte in an array file's header dict (numpy's parser then raises
    tokenize's TokenError or SyntaxError, neither a ValueError; the fuzz test found it):
    refused naming the file, never an uncaught error."""
    raw = (folder / name).read_bytes()
    head = raw.index(b"}")
    assert old in raw[:head]
    (folder / name).write_bytes(raw[:head].replace(old, new, 1) + raw[head:])
    with pytest.raises(SDFError, match=rf"{name}: unreadable"):
        SDFSet.load(folder)


def test_values_beyond_the_crop_are_refused_even_with_a_matching_manifest(folder):
    data = np.load(folder / "data.npy")
    data[: data.size // 2] = 29000  # "29 mm away" written over the field
    np.save(folder / "data.npy", data)
    _write_meta(folder, _meta(folder))  # a consistent tamper: the checksums agree
    with pytest.raises(SDFError, match="beyond its crop's reach"):
        SDFSet.load(folder)


def test_a_damaged_cache_entry_is_removed_and_rebuilt_saying_why(tmp_path, capfd):
    seg = two_balls()
    fields, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert not cached
    key = fields.info["cache_key"]
    entry = tmp_path / key
    raw = bytearray((entry / "data.npy").read_bytes())
    raw[-3] ^= 0x01
    (entry / "data.npy").write_bytes(bytes(raw))
    capfd.readouterr()
    again, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    err = capfd.readouterr().err.strip().splitlines()
    assert not cached and len(err) == 1
    assert key in err[0] and "checksum" in err[0] and "rebuilding" in err[0]
    np.testing.assert_array_equal(np.asarray(again.data), np.asarray(fields.data))
    assert SDFSet.load(entry).names == fields.names  # the rebuilt entry is good
    _, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert cached


def test_leftovers_of_an_interrupted_write_are_removed(tmp_path):
    seg = two_balls()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    key = build_params_hash("x", ["a"], 2.0, 1.0, None)
    gone = tmp_path / f"{key}.tmp{dead}"
    alive = tmp_path / f"{key}.tmp{os.getppid()}"  # a running writer's: kept
    for d in (gone, alive):
        d.mkdir()
        (d / "data.npy").write_bytes(b"half")
    load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert not gone.exists() and alive.exists()
    assert not [p for p in tmp_path.iterdir() if f".tmp{os.getpid()}" in p.name]


def test_fields_built_without_storing_are_cached_by_store_in_cache_alone(tmp_path):
    """load_or_build(store=False) (the console's start-up, which writes the entry beside
    its start) leaves the cache as it was; store_in_cache then writes the complete entry,
    which the next load_or_build loads, equal to the fields built; a second store of the
    same key keeps one entry and leaves no temporary folder."""
    seg = two_balls()
    fields, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path,
                                   store=False)
    assert not cached and list(tmp_path.iterdir()) == []
    entry = store_in_cache(fields, tmp_path)
    assert entry == tmp_path / fields.info["cache_key"] and (entry / "sdf.json").is_file()
    again, cached = load_or_build(seg, margin_mm=2.0, progress=False, cache=tmp_path)
    assert cached and again.names == fields.names
    np.testing.assert_array_equal(np.asarray(again.data), np.asarray(fields.data))
    store_in_cache(fields, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [entry.name]


def test_a_critical_anatomy_without_a_field_refuses_the_start():
    seg = two_balls()
    fields = build_sdf(seg, ["a"], margin_mm=2.0, progress=False)
    check_covers_critical(fields, seg, ["a"])
    with pytest.raises(SDFError, match="critical anatomy 'b'.*refusing to start"):
        check_covers_critical(fields, seg)


def test_sdf_query_json_writes_null_for_a_non_finite_distance(folder, capsys):
    from console.cli import main

    assert main(["sdf", "query", str(folder), "1e300", "1e300", "0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)  # strict JSON: no Infinity
    assert all(a["distance_mm"] is None and a["distance_finite"] is False and a["far"]
               for a in doc["anatomies"])
    assert main(["sdf", "query", str(folder), "1", "1", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert all(a["distance_finite"] and isinstance(a["distance_mm"], float)
               for a in doc["anatomies"])
    assert main(["sdf", "query", str(folder), "1e300", "1e300", "0"]) == 0
    assert "inf mm" in capsys.readouterr().out


def test_a_damaged_out_folder_is_refused_with_exit_2(folder, capsys):
    from console.cli import main

    raw = bytearray((folder / "data.npy").read_bytes())
    raw[-1] ^= 0x01
    (folder / "data.npy").write_bytes(bytes(raw))
    assert main(["sdf", "query", str(folder), "1", "1", "1"]) == 2
    err = capsys.readouterr().err
    assert "data.npy" in err and "checksum" in err


@pytest.mark.parametrize("name", ["data.npy", "bricks.npy"])
def test_an_empty_array_file_is_refused_naming_it(folder, name):
    (folder / name).write_bytes(b"")
    with pytest.raises(SDFError, match=rf"{name}: unreadable .*rebuild"):
        SDFSet.load(folder)


@pytest.mark.parametrize("text", ["[1, 2]", "{not json", b"\xff\xfe{}"])
def test_an_sdf_json_that_is_no_object_is_refused_naming_it(folder, text):
    path = folder / "sdf.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(SDFError, match=r"sdf\.json: (unreadable|not a JSON object)"):
        SDFSet.load(folder)


def test_a_full_disk_leaves_nothing_and_says_so(tmp_path, monkeypatch):
    import errno

    fields = build_sdf(two_balls(), margin_mm=2.0, progress=False)
    real_save = np.save
    calls = []

    def full_disk(fh, arr, *a, **kw):  # the second array does not fit
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(fh, arr, *a, **kw)

    monkeypatch.setattr(np, "save", full_disk)
    with pytest.raises(SDFError, match="could not write .*No space left on device"):
        fields.save(tmp_path / "new")
    assert not (tmp_path / "new").exists()  # the folder this save created is gone
    monkeypatch.setattr(np, "save", real_save)
    old = fields.save(tmp_path / "old")
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    calls.clear()
    monkeypatch.setattr(np, "save", full_disk)
    with pytest.raises(SDFError):
        fields.save(old)
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before  # as it was
    SDFSet.load(old)


def _sheared(seg: Segmentation, k: float) -> Segmentation:
    T = seg.T_image_ijk.copy()
    T[0, 1] = k * T[1, 1]  # i axis leans into j by atan(k)
    return Segmentation(seg.layers, seg.segments, T)


def test_a_sheared_grid_is_built_on_an_orthogonal_grid_and_stored_verified(tmp_path):
    """A sheared segmentation is not refused: its fields are built on an orthogonal grid
    (tests/test_sdf_sheared.py checks them against the truth), which is what is stored, so
    the loader's checks pass; a shear within rounding keeps the segmentation's own grid."""
    seg = two_balls()
    fields = build_sdf(_sheared(seg, 0.1), margin_mm=2.0, progress=False)
    assert fields.info["resampled"]["source_shear_deg"] == pytest.approx(5.71, abs=0.01)
    assert shear_deg(fields.T_image_ijk) < 1e-9
    again = SDFSet.load(fields.save(tmp_path / "f"))
    np.testing.assert_array_equal(np.asarray(again.data), fields.data)
    tiny = build_sdf(_sheared(seg, 1e-4), margin_mm=2.0, progress=False)  # 0.006°: rounding
    assert "resampled" not in tiny.info
    np.testing.assert_array_equal(tiny.T_image_ijk, _sheared(seg, 1e-4).T_image_ijk)


def test_stored_fields_on_a_sheared_grid_are_refused(folder):
    """Stored fields are always on an orthogonal grid: a sheared one is damage."""
    meta = _meta(folder)
    meta["T_image_ijk"][0][1] = 0.02  # 5.7° on the 0.2 mm grid
    _write_meta(folder, meta)
    with pytest.raises(SDFError, match=r"5\.71° from orthogonal.*damaged.*rebuild"):
        SDFSet.load(folder)
