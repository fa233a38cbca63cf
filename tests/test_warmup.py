"""The first-start kernel compile in a second process (console/warmup.py)."""

from __future__ import annotations

import subprocess

from console import warmup


def test_cold_start_spawns_the_compiler_once_then_the_marker_skips_it(monkeypatch, tmp_path):
    # A cache of its own: other tests start `vfconsole run`, which warms the shared one.
    monkeypatch.setenv("VFCONSOLE_CACHE", str(tmp_path / "cache"))
    started = []

    class FakePopen:
        def __init__(self, argv, **kw):
            started.append(argv)

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    assert not warmup.marker_path().exists()
    assert warmup.start_if_cold() is not None
    assert started and started[0][1:] == ["-m", "console.warmup"]
    assert warmup.main() == 0  # compiles (here: loads from numba's cache) and marks warm
    assert warmup.marker_path().exists()
    assert warmup.start_if_cold() is None and len(started) == 1


def test_prepare_compiles_marks_warm_and_caches_the_phantom(monkeypatch, tmp_path, capsys):
    """`vfconsole prepare` (the Quickstart's once-after-install step): after it, a start
    spawns no compiling child and finds the phantom's fields and both details' meshes."""
    from console.anatomy.meshes import load_or_build_meshes
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import load_or_build
    from console.app.prepare import prepare
    from console.cli import main
    from console.ui.scene import SCENE_DETAILS

    monkeypatch.setenv("VFCONSOLE_CACHE", str(tmp_path / "cache"))
    assert main(["prepare"]) == 0
    out = capsys.readouterr().out
    assert "[1/3] compiling" in out and "[3/3] anatomy meshes of phantom" in out
    assert "built and cached" in out and "prepared in" in out
    assert warmup.marker_path().exists() and warmup.start_if_cold() is None
    seg = make_phantom()
    fields, cached = load_or_build(seg, None, progress=False)
    assert cached and set(fields.names) == set(seg.critical_names())
    for detail in SCENE_DETAILS.values():
        budget = {} if detail.anatomy_faces is None else {"max_faces_total":
                                                         detail.anatomy_faces}
        assert load_or_build_meshes(seg, list(fields.names), **budget)[1], detail.name
    prepare(out=None)  # again: nothing to build
    assert "already cached" in capsys.readouterr().out
