"""Recording from the running console (Session tab and /api/session): start, notes, stop,
the list, reports — through the same LiveSessions object."""

from __future__ import annotations

import numpy as np
import pytest
from api_helpers import enabled_console
from api_helpers import operator_client as controlling_client

from console.session import SessionError, load_session


@pytest.fixture()
def console(phantom, tmp_path):
    c = enabled_console(phantom, tmp_path)
    yield c
    c.stop()


def ticks(console, n):
    for _ in range(n):
        console.loop.tick()


def test_record_note_and_stop_through_the_api(console):
    client = controlling_client(console)
    assert client.get("/api/session").json()["recording"] is False
    for body, field in (({"name": ["a"]}, "name"), ({"name": "x", "subject": 5}, "subject"),
                        ({"name": "x", "notes": {"a": 1}}, "notes")):  # not texts: refused
        r = client.post("/api/session/start", json=body)
        assert r.status_code == 422 and r.json()["detail"].startswith(field), r.text
    assert client.get("/api/session").json()["recording"] is False
    r = client.post("/api/session/start", json={"name": "bench-1", "notes": "phantom, VF on"})
    assert r.status_code == 200, r.text
    assert client.post("/api/session/start", json={"name": "again"}).status_code == 422
    console.enable("api")  # sleeps a few loop periods: the loop is not running, fine
    ticks(console, 200)
    client.put("/api/params", json={"anatomies": {"Bony Labyrinth": {"tau0_mm": 2.0}}})
    ticks(console, 100)
    assert client.post("/api/session/note", json={"text": "burr touched the stone"}
                       ).status_code == 200
    assert client.post("/api/session/note", json={"text": "  "}).status_code == 422
    ticks(console, 50)
    assert client.post("/api/session/stop").status_code == 200
    assert client.post("/api/session/stop").status_code == 422  # nothing to stop
    listed = client.get("/api/sessions").json()
    assert listed[0]["id"].endswith("bench-1") and listed[0]["complete"] is True
    assert listed[0]["samples"] >= 340
    s = load_session(console.sessions.last_folder)
    assert s.complete and len(s.samples) >= 340  # every tick since the start (queued)
    assert np.all(np.diff(s.samples["tick"].to_numpy()) == 1)
    kinds = list(s.events["kind"])
    assert "note" in kinds and "param" in kinds
    note = s.events[s.events["kind"] == "note"].iloc[0]
    assert note["text"] == "burr touched the stone" and note["source"] == "api testclient"
    param = s.events[s.events["kind"] == "param"].iloc[0]
    assert param["source"] == "api testclient"  # the client: API, and its address
    commands = s.events[s.events["kind"] == "command"]
    assert {"session_note", "params"} <= set(commands["command"])
    assert set(commands["client"]) == {"api testclient"} and set(commands["via"]) == {"api"}
    assert commands["accepted"].all()
    assert s.meta["notes"] == "phantom, VF on" and s.meta["backend"] == "sim"
    assert s.meta["params"]["burr_radius_mm"] == 1.0
    cal = s.meta["calibration"]
    assert "in_force" in cal and cal["applied"] is None  # nothing calibrated in this console
    assert len(cal["T_image_robot"]) == 4


def test_report_from_the_console_is_served(console):
    client = controlling_client(console)
    console.sessions.start("for-report")
    ticks(console, 100)
    console.sessions.stop()
    r = client.post("/api/sessions/report", json={"ids": [console.sessions.last_folder.name]})
    assert r.status_code == 200, r.text
    page = client.get(r.json()["url"])
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert client.get("/reports/../meta.json").status_code == 404
    assert client.get("/reports/report-nothing.html").status_code == 404
    assert client.post("/api/sessions/report", json={"ids": ["no-such"]}).status_code == 422


def test_shutdown_closes_the_recording(console):
    console.sessions.start("cut")
    ticks(console, 20)
    console.stop()  # Ctrl-C path: the recording ends cleanly
    assert not console.sessions.recording
    assert load_session(console.sessions.last_folder).complete


def test_note_without_a_recording_is_refused(console):
    with pytest.raises(SessionError, match="not recording"):
        console.sessions.note("hello")
