"""Honest reports and trials: a trial with a latched fault is left out of Table II and says
so, durations come from the time column, the timeline lists faults, gaps are in words, rows
group by subject, ``vfconsole trial`` exits 3 when a fault latched and takes ``--mode``."""

from __future__ import annotations

import json

import pytest

from console.cli import EXIT_FAULT, main
from console.session import load_session
from console.session.reader import gaps_in_words
from console.session.report import comparison_table, render_report, session_metrics

YANK = "t_s,x_mm,y_mm,z_mm\n0,0,0,10\n0.2,0,0,10\n0.21,80,0,10\n1.0,80,0,10\n"


def _trial(tmp_path, *args) -> tuple[int, dict]:
    out = tmp_path / "out.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["trial", "--fast", "--json", *args])
    out.write_text(buf.getvalue())
    return code, json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Three recorded phantom trials: a novice with and without the fixture, and a trial
    whose surgeon yanks the drill (its force sensor saturates: a latched fault)."""
    root = tmp_path_factory.mktemp("sessions")
    yank = root / "yank.csv"
    yank.write_text(YANK)
    codes = {}
    for name, extra in (("off", ["--vf", "off"]), ("on", ["--vf", "on"]),
                        ("yank", ["--scenario", str(yank), "--subject", "novice"])):
        codes[name], doc = _trial(root, "--seconds", "1.5", "--record", "--sessions-dir",
                                  str(root), "--name", name, *extra)
        codes[name + "_doc"] = doc
    return root, codes


def test_trial_exits_3_when_a_fault_latched_and_0_otherwise(recorded):
    _, codes = recorded
    assert codes["off"] == 0 and codes["on"] == 0
    assert codes["yank"] == EXIT_FAULT and codes["yank_doc"]["faults"]


def test_table_ii_leaves_out_the_faulted_trial_and_groups_by_subject(recorded):
    root, codes = recorded
    sessions = [load_session(codes[k + "_doc"]["session"]) for k in ("off", "on", "yank")]
    metrics = [session_metrics(s) for s in sessions]
    assert [m["subject"] for m in metrics] == ["novice"] * 3  # the scenario, or --subject
    table = comparison_table(metrics)
    assert len(table) == 1
    row = table[0]
    assert row["n_without"] == 1 and row["n_with"] == 1 and row["faulted_with"] == 1
    # The means are those of the two clean trials only (recomputed here from their metrics).
    assert row["drilled_with_mm3"] == pytest.approx(metrics[1]["drilled_mm3"])
    assert row["damage_without_mm3"] == pytest.approx(metrics[0]["damage_total_mm3"])
    html = render_report(sessions, with_figures=False)
    assert "left out of the comparison table" in html
    # The faulted trial's timeline lists its fault.
    tl = metrics[2]["parameter_timeline"]
    assert any(e["kind"] == "fault" and "saturated" in str(e.get("message")) for e in tl)


def test_a_trial_whose_fixture_was_toggled_is_in_neither_column(recorded):
    """The fixture is judged per tick, not by the start parameters: a trial that switched it
    off halfway (its samples' vf_on) is neither a with- nor a without-fixture trial; the
    comparison counts it apart and the report says how long it was on."""
    _, codes = recorded
    off, on, toggled = (load_session(codes[k + "_doc"]["session"]) for k in ("off", "on", "on"))
    half = len(toggled.samples) // 2
    toggled.samples.loc[toggled.samples.index[half:], "vf_on"] = False
    metrics = [session_metrics(s) for s in (off, on, toggled)]
    assert metrics[1]["vf_on"] and metrics[1]["vf_on_fraction"] == 1.0
    assert not metrics[2]["vf_on"]
    assert metrics[2]["vf_on_fraction"] == pytest.approx(half / len(toggled.samples))
    row = comparison_table(metrics)[0]
    assert (row["n_without"], row["n_with"], row["mixed"]) == (1, 1, 1)
    assert row["drilled_with_mm3"] == pytest.approx(metrics[1]["drilled_mm3"])
    html = render_report([toggled], with_figures=False)
    assert f"on for {half / len(toggled.samples):.0%} of the ticks (toggled" in html


def test_duration_comes_from_the_time_column(recorded):
    _, codes = recorded
    s = load_session(codes["on_doc"]["session"])
    t = s.samples["t_s"].to_numpy()
    m = session_metrics(s)
    assert m["duration_s"] == pytest.approx(t[-1] - t[0] + s.dt_s)
    # Drop a stretch of samples (as a recorder overflow would): the span stays.
    s.samples = s.samples.drop(index=range(100, 400)).reset_index(drop=True)
    assert session_metrics(s)["duration_s"] == pytest.approx(m["duration_s"])
    assert len(s.samples) * s.dt_s < m["duration_s"] - 0.29


def test_gaps_in_words():
    gaps = [{"kind": "dropped", "t_s": 1.5, "after_tick": 10, "ticks_missing": 30},
            {"kind": "dropped", "t_s": 2.25, "after_tick": 90, "ticks_missing": 5},
            {"kind": "late", "t_s": 3.0, "duration_s": 0.05},
            {"kind": "late", "t_s": 4.0, "duration_s": 0.2},
            {"kind": "end", "last_sample_t_s": 5.0, "lost_s": 0.4}]
    text = gaps_in_words(gaps)
    assert text.startswith("35 tick(s) dropped in 2 place(s) (at 1.50 s, 2.25 s)")
    assert "2 late stretch(es), the longest 0.200 s at 4.00 s" in text
    assert "cut short (no end marker), at least 0.40 s lost" in text
    assert gaps_in_words([]) == ""
    assert "{" not in text  # words, not JSON


def test_sessions_show_summarises_gaps(recorded, capsys):
    root, codes = recorded
    sid = load_session(codes["yank_doc"]["session"]).id
    assert main(["sessions", "show", sid, "--sessions-dir", str(root)]) == 0
    out = capsys.readouterr().out
    assert "gap:" not in out and "faults:" in out


def test_trial_mode_reaches_the_loop(tmp_path):
    for mode in ("paper", "passive"):
        code, doc = _trial(tmp_path, "--seconds", "0.5", "--mode", mode, "--record",
                           "--sessions-dir", str(tmp_path), "--name", mode)
        assert code == 0 and doc["mode"] == mode
        assert load_session(doc["session"]).meta["params"]["mode"] == mode
