"""Bad input is a clear error (exit 2 naming the option or file), never a traceback and never
half-written data: ports and hosts, trial lengths, recording where nothing can be written,
damaged session folders, and JSON that is always strict."""

from __future__ import annotations

import errno
import json
import math
import shutil
from pathlib import Path

import pyarrow as pa
import pytest

from console import jsonsafe
from console.cli import main
from console.session import Recorder, SessionError, load_session


def _strict(text: str):
    def refuse(name):
        raise AssertionError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


# --------------------------------------------------------------------------- ports, hosts
@pytest.mark.parametrize("args, words", [
    (["--port", "99999"], "--port 99999: a TCP port"),
    (["--api-port", "-1"], "--api-port -1: a TCP port"),
    (["--host", "no-such-host.invalid"], "cannot resolve"),
    (["--host", "192.0.2.77"], "not an address of this machine"),
])
def test_run_refuses_bad_ports_and_hosts_naming_them(capsys, args, words):
    assert main(["run", "--no-open-browser", *args]) == 2
    err = capsys.readouterr().err
    assert words in err and "in use" not in err and "Traceback" not in err


# --------------------------------------------------------------------------- trial lengths
@pytest.mark.parametrize("seconds", ["0", "-1", "nan", "inf"])
def test_trial_refuses_a_length_that_is_not_a_positive_time(capsys, seconds):
    assert main(["trial", "--fast", "--seconds", seconds]) == 2
    assert "trial length" in capsys.readouterr().err


# --------------------------------------------------------------------------- recording
def test_trial_record_where_nothing_can_be_written_is_a_clear_error(capsys):
    # /proc takes no new folders, not even from root: a read-only sessions folder.
    assert main(["trial", "--fast", "--seconds", "0.2", "--record", "--sessions-dir",
                 "/proc/vfconsole-no-such"]) == 2
    err = capsys.readouterr().err
    assert "cannot record a session there" in err and "Traceback" not in err


def test_a_full_disk_at_start_leaves_no_half_written_session(tmp_path, monkeypatch):
    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pa, "OSFile", full)
    rec = Recorder(tmp_path, "full", ["A"], 1000.0)
    with pytest.raises(SessionError, match="No space left"):
        rec.start()
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    assert rec.folder is None


# --------------------------------------------------------------------------- sessions
@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """One good recorded trial and copies of it damaged in each way."""
    root = tmp_path_factory.mktemp("sessions")
    assert main(["trial", "--fast", "--seconds", "0.3", "--record", "--sessions-dir",
                 str(root), "--name", "good"]) == 0
    good = next(root.iterdir())
    damaged = {}
    for name in ("meta-list", "dt-zero", "event-not-object", "event-bad-utf8"):
        d = root / f"{good.name}-{name}"
        shutil.copytree(good, d)
        damaged[name] = d
    (damaged["meta-list"] / "meta.json").write_text("[1, 2, 3]")
    meta = json.loads((damaged["dt-zero"] / "meta.json").read_text())
    meta["dt_s"] = 0
    (damaged["dt-zero"] / "meta.json").write_text(json.dumps(meta))
    with open(damaged["event-not-object"] / "events.jsonl", "a") as f:
        f.write("[1, 2]\n42\n")
    with open(damaged["event-bad-utf8"] / "events.jsonl", "ab") as f:
        f.write(b'{"kind": "note", "text": "\xff\xfe"}\n')
    return root, good, damaged


def test_damaged_meta_is_refused_naming_the_file_and_field(sessions):
    _, _, damaged = sessions
    with pytest.raises(SessionError, match="meta.json: not a JSON object"):
        load_session(damaged["meta-list"])
    with pytest.raises(SessionError, match="dt_s 0 must be a finite number > 0"):
        load_session(damaged["dt-zero"])


def test_bad_event_lines_are_skipped_and_counted(sessions):
    _, _, damaged = sessions
    for name in ("event-not-object", "event-bad-utf8"):
        s = load_session(damaged[name])
        assert any("unreadable line" in p for p in s.problems), s.problems
        assert s.events["kind"].map(lambda k: isinstance(k, str)).all()


def test_sessions_list_shows_the_broken_ones_with_their_reason(sessions, capsys):
    root, good, _ = sessions
    assert main(["sessions", "list", "--sessions-dir", str(root)]) == 0
    out = capsys.readouterr().out
    assert good.name in out and out.count("unreadable:") == 2
    assert main(["sessions", "list", "--sessions-dir", str(root), "--json"]) == 0
    rows = _strict(capsys.readouterr().out)
    assert len(rows) == 5 and sum("error" in r for r in rows) == 2
    assert main(["sessions", "show", f"{good.name}-meta-list", "--sessions-dir",
                 str(root)]) == 2


# --------------------------------------------------------------------------- JSON
def test_json_output_writes_null_with_a_flag_for_non_finite_numbers():
    doc = {"a": math.inf, "b": [1.0, math.nan], "c": {"d": -math.inf}, "e": 2}
    out = _strict(jsonsafe.dumps(doc))
    assert out["a"] is None and out["b"] == [1.0, None] and out["c"]["d"] is None
    assert out["non_finite"] == {"a": "inf", "b[1]": "nan", "c.d": "-inf"}
    assert "non_finite" not in _strict(jsonsafe.dumps({"x": 1.0}))


def test_trial_json_is_strict(capsys):
    assert main(["trial", "--fast", "--seconds", "0.3", "--json"]) == 0
    doc = _strict(capsys.readouterr().out)
    assert doc["ticks"] == 300


def test_sessions_dir_under_a_file_is_a_clear_error(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["trial", "--fast", "--seconds", "0.2", "--record", "--sessions-dir",
                 str(Path(f) / "sub")]) == 2
    assert "cannot record a session there" in capsys.readouterr().err
