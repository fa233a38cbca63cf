"""Recorded trials: a kill -9 in the middle of a real-time trial loses at most 0.5 s, and the
report of a real two-trial recording (fixture off and on) carries the trials' own metrics."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from console.cli import main
from console.session import load_session

REPO = Path(__file__).resolve().parents[1]


def test_kill_9_loses_at_most_half_a_second(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    child = subprocess.Popen(
        [sys.executable, "-m", "console.cli", "trial", "--record", "--sessions-dir",
         str(tmp_path), "--name", "killed", "--seconds", "30", "--vf", "on"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        folder = None
        deadline = time.monotonic() + 120
        while folder is None and time.monotonic() < deadline:
            line = child.stderr.readline()
            if not line:
                break
            m = re.match(r"recording: (.+)$", line.strip())
            if m:
                folder = Path(m.group(1))
        assert folder is not None, "the child never announced its session"
        time.sleep(2.0)
        t_kill = time.time()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    s = load_session(folder)
    assert not s.complete and s.truncated
    end = [g for g in s.gaps if g["kind"] == "end"]
    assert len(end) == 1 and end[0]["lost_s"] is not None
    last_wall = s.sample_unix_s()[-1]
    lost = t_kill - last_wall
    print(f"kill -9: {len(s.samples)} samples kept, {lost * 1e3:.0f} ms lost before the "
          f"kill, reported gap >= {end[0]['lost_s'] * 1e3:.0f} ms")
    assert 0.0 <= lost <= 0.5
    assert end[0]["lost_s"] <= lost + 0.05
    assert len(s.samples) > 1000  # ~2 s at 1 kHz
    assert s.meta["time_base"] == "clock" and s.meta["name"] == "killed"
    kinds = set(s.events["kind"])
    assert "trial_start" in kinds and "recording_stop" not in kinds
    assert any("did not end cleanly" in p for p in s.problems)


@pytest.fixture(scope="module")
def two_trials(tmp_path_factory):
    """Two recorded --fast novice trials on the phantom, fixture off and on (the CLI)."""
    root = tmp_path_factory.mktemp("sessions")
    docs = {}
    for vf in ("off", "on"):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["trial", "--fast", "--record", "--vf", vf, "--sessions-dir",
                         str(root), "--name", f"vf{vf}", "--json"]) == 0
        docs[vf] = json.loads(buf.getvalue())
    return root, docs


def test_recorded_trial_matches_its_metrics(two_trials):
    root, docs = two_trials
    for vf, doc in docs.items():
        s = load_session(doc["session"])
        assert s.complete and s.gaps == [] and doc["recording"]["dropped"] == 0
        assert len(s.samples) == doc["ticks"]
        assert s.meta["time_base"] == "ticks" and s.meta["trial"]["vf_on"] == (vf == "on")
        m = s.meta
        assert m["software"]["version"] and m["host"]
        assert len(m["anatomy"]["content_hash"]) == 40 and m["sdf"]["build_params_hash"]
        assert m["params"]["burr_radius_mm"] == 1.0
        assert m["params"]["anatomies"]["Bony Labyrinth"]["tau0_mm"] == 1.0
        assert "T_image_robot" in m["calibration"] and "gravity" in m["calibration"]


def test_report_of_two_trials_has_the_right_numbers(two_trials, tmp_path, capsys):
    root, docs = two_trials
    ids = [Path(docs[v]["session"]).name for v in ("off", "on")]
    out = tmp_path / "report.html"
    assert main(["sessions", "report", *ids, "--sessions-dir", str(root), "--out",
                 str(out)]) == 0
    text = out.read_text()
    assert "<img" in text and "data:image/png;base64," in text
    assert "http://" not in text and "https://" not in text  # offline
    data = json.loads(re.search(r'id="report-data">(.*?)</script>', text, re.S).group(1))
    off, on = docs["off"], docs["on"]
    assert off["damage_mm3"]["Bony Labyrinth"] > 0.5 and on["damage_mm3"]["Bony Labyrinth"] == 0
    for trial, doc in zip(data["trials"], (off, on), strict=True):
        assert trial["vf_on"] == doc["vf_on"]
        assert trial["duration_s"] == pytest.approx(doc["duration_s"], abs=1e-9)
        assert trial["drilled_mm3"] == pytest.approx(doc["drilled_mm3"], rel=1e-9)
        for a in doc["damage_mm3"]:
            assert trial["damage_mm3"][a] == pytest.approx(doc["damage_mm3"][a], abs=1e-9)
            assert trial["min_distance_mm"][a] == pytest.approx(doc["min_distance_mm"][a],
                                                                abs=1e-12)
            assert trial["time_within_tau0_s"][a] == pytest.approx(
                doc["time_within_tau0_s"][a], abs=1e-9)
            assert trial["time_within_tauf_s"][a] == pytest.approx(
                doc["time_within_tauf_s"][a], abs=1e-9)
    # The visible Table II row: damage w/o, w/, drilled w/o, w/ (3 decimals).
    row = re.search(r'<table class=table-ii>.*?</tr>\s*<tr>.*?</tr>\s*<tr>(.*?)</tr>', text,
                    re.S).group(1)
    cells = re.findall(r"<td>(.*?)</td>", row)
    assert cells[0] == "novice"  # rows per subject: the scenario, by default
    assert [float(c) for c in cells[1:5]] == pytest.approx(
        [sum(off["damage_mm3"].values()), sum(on["damage_mm3"].values()),
         off["drilled_mm3"], on["drilled_mm3"]], abs=6e-4)
    assert cells[5] == "1 / 1"
    # sessions show --json (by a unique prefix) / list agree; a wrong ID names the folder.
    capsys.readouterr()
    assert main(["sessions", "show", ids[0][:20], "--sessions-dir", str(root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["damage_mm3"] == pytest.approx(off["damage_mm3"], abs=1e-9)
    assert main(["sessions", "list", "--sessions-dir", str(root)]) == 0
    listing = capsys.readouterr().out
    assert ids[0] in listing and ids[1] in listing and "complete" in listing
    assert main(["sessions", "show", "nope", "--sessions-dir", str(root)]) == 2
    err = capsys.readouterr().err
    assert "no session 'nope'" in err and str(root) in err


def test_export_csv_and_hdf5(two_trials, tmp_path, capsys):
    root, docs = two_trials
    sid = Path(docs["on"]["session"]).name
    s = load_session(root / sid)
    assert main(["sessions", "export", sid, "--sessions-dir", str(root), "--format", "csv",
                 "--out", str(tmp_path / "csv")]) == 0
    csv = pd.read_csv(tmp_path / "csv" / "samples.csv")
    assert len(csv) == len(s.samples) and list(csv.columns) == list(s.samples.columns)
    assert (tmp_path / "csv" / "meta.json").is_file()
    pytest.importorskip("tables")
    assert main(["sessions", "export", sid, "--sessions-dir", str(root), "--format", "hdf5",
                 "--out", str(tmp_path / "h5")]) == 0
    path = tmp_path / "h5" / f"{sid}.h5"
    back = pd.read_hdf(path, "samples")
    pd.testing.assert_series_equal(back["d_bony_labyrinth_mm"],
                                   s.samples["d_bony_labyrinth_mm"])
    with pd.HDFStore(path, "r") as store:
        assert json.loads(store.get_storer("samples").attrs.meta_json)["id"] == sid
    # No nearest anatomy is "" (never the text "None"); numeric event columns stay numbers.
    from console.session.export import export_session

    s.samples.loc[s.samples.index[:5], "nearest"] = None  # ticks with no anatomy nearest
    path = export_session(s, "hdf5", tmp_path / "h5b")[0]
    back = pd.read_hdf(path, "samples")
    none = s.samples["nearest"].isna()
    assert none.sum() == 5 and (back["nearest"][none] == "").all()
    assert (back["nearest"][~none] == s.samples["nearest"][~none]).all()
    ev = pd.read_hdf(path, "events")
    assert ev["t_s"].dtype.kind == "f" and len(ev) == len(s.events)
    np.testing.assert_allclose(ev["t_s"].to_numpy(), s.events["t_s"].to_numpy(dtype=float))
    assert not ev.map(lambda v: v in ("None", "nan")).any().any()
