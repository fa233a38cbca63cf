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
