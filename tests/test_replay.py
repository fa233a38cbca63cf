"""Replay: a recorded trial fed through the console surface, with no command path."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from console.api import make_api
from console.app.trial import TrialSpec, run_trial
from console.rigs.replay import ReplayPlayer
from console.session import load_session
from console.surface import CommandError
from console.surface.replay import ReplayConsole


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def recorded(phantom, tmp_path_factory):
    """The novice trial without the fixture (it drills into the labyrinth), recorded."""
    seg, fields = phantom
    spec = TrialSpec(scenario="novice", vf_on=False, fast=True, record=True,
                     sessions_dir=str(tmp_path_factory.mktemp("sessions")),
                     session_name="replay-test")
    doc = run_trial(seg, fields, spec)
    return doc, load_session(doc["session"])


@pytest.fixture()
def replay(phantom, recorded):
    seg, _ = phantom
    clock = FakeClock()
    return ReplayConsole(recorded[1], seg, clock=clock), clock


def test_player_plays_pauses_seeks_and_stops_at_the_end():
    p = ReplayPlayer(np.arange(0.0, 2.0, 0.001))
    assert p.index == 0 and not p.playing
    p.advance(1.0)
    assert p.index == 0  # paused: time does not move
    p.play()
    p.set_speed(2.0)
    p.advance(0.25)
    assert p.index == 500
    p.seek(1.5)
    p.advance(10.0)
    assert p.t_s == p.end_s and not p.playing and p.index == len(p.t) - 1
    p.seek(-3.0)
    assert p.index == 0
    for bad in (0.0, 20.0, float("nan"), True):
        with pytest.raises(ValueError, match="speed"):
            p.set_speed(bad)
    with pytest.raises(ValueError, match="backwards"):
        ReplayPlayer(np.array([0.0, 1.0, 0.5]))


def test_replay_to_the_end_reproduces_the_trial(replay, recorded):
    rc, clock = replay
    doc, session = recorded
    assert doc["drilled_mm3"] > 0 and doc["damage_mm3"]["Bony Labyrinth"] > 0
    rc.control({"playing": True, "speed": 16.0})
    rc.snapshot  # noqa: B018
    clock.t += 1.0 + rc.replay_status()["duration_s"] / 16.0  # past the end at 16x
    snap = rc.snapshot
    assert snap.tick == int(session.samples["tick"].iloc[-1])
    t = rc.trial()
    assert t["drilled_mm3"] == pytest.approx(doc["drilled_mm3"], rel=1e-9)
    for name, v in doc["damage_mm3"].items():
        assert t["damage_mm3"][name] == pytest.approx(v, rel=1e-9, abs=1e-12)
        assert t["min_distance_mm"][name] == pytest.approx(doc["min_distance_mm"][name])
    # The drilled bone is rebuilt exactly from the recorded burr spheres.
    assert rc.rig.drill.removed_volume_mm3 == pytest.approx(doc["drilled_mm3"], rel=1e-9)
    np.testing.assert_allclose(snap.p_image_tip,
                               session.samples[[f"p_image_tip_{a}_mm" for a in "xyz"]]
                               .to_numpy()[-1])


def test_seeking_back_rebuilds_less_drilled_bone(replay):
    rc, clock = replay
    end = rc.replay_status()["duration_s"]
    rc.control({"t_s": end})
    rc.snapshot  # noqa: B018
    full = rc.rig.drill.removed_volume_mm3
    rc.control({"t_s": 0.6 * end})
    rc.snapshot  # noqa: B018
    half = rc.rig.drill.removed_volume_mm3
    assert 0.0 <= half < full
    assert rc.trial()["drilled_mm3"] == pytest.approx(half, rel=1e-9)


def test_replay_has_no_command_path(replay):
    rc, _ = replay
    for command in (lambda: rc.enable("ui"), lambda: rc.acknowledge("ui"),
                    lambda: rc.set_hand_image([0, 0, 0]),
                    lambda: rc.update_params({"vf_on": True}, "ui"),
                    lambda: rc.apply_preset("temporal_bone", "ui")):
        with pytest.raises(CommandError, match="replay"):
            command()
    rc.estop("ui")  # always accepted, nothing to stop
    assert not hasattr(rc, "backend")  # no robot object at all
    with pytest.raises(CommandError, match="speed"):
        rc.control({"speed": 100})


def test_replay_through_the_api(replay):
    rc, clock = replay
    client = TestClient(make_api(rc), headers={"Content-Type": "application/json"})
    doc = client.get("/api/status").json()
    assert doc["backend"] == "replay" and doc["replay"]["duration_s"] > 2.9
    assert client.post("/api/replay", json={"t_s": 2.0}).status_code == 409  # not in control
    assert client.post("/api/control/take", json={"confirm": True}).status_code == 200
    assert client.post("/api/enable").status_code == 422
    assert "replay" in client.post("/api/enable").json()["detail"]
    assert client.put("/api/params", json={"vf_on": False}).status_code == 422
    r = client.post("/api/replay", json={"t_s": 2.0})
    assert r.status_code == 200 and r.json()["t_s"] == pytest.approx(2.0)
    assert client.get("/api/replay").json()["playing"] is False
    assert client.post("/api/replay", json={"speed": "fast"}).status_code == 422
    assert client.get("/api/params").json()["read_only"] is True


def test_replay_needs_the_recorded_anatomy(recorded):
    from console.anatomy.phantom import make_phantom

    other = make_phantom(0.25)  # a different grid: a different content hash
    with pytest.raises(ValueError, match="different segmentation"):
        ReplayConsole(recorded[1], other)


def test_replay_in_the_ui_shows_replay_and_moves_the_drill(replay):
    from console.ui import ConsoleUI, open_server

    rc, clock = replay
    server = open_server("127.0.0.1", 0)
    try:
        ui = ConsoleUI(server, rc)
        ui.update()
        ui.refresh_panels()
        assert "REPLAY" in ui.panels.banner.content
        assert "REPLAY" in ui.panels.session_tab.player_md.content
        assert ui.scene.hand.visible is False  # no virtual hand in a recording
        ui.panels.session_tab.console.control({"t_s": rc.replay_status()["duration_s"]})
        ui.update()
        assert ui.update_meshes() > 0  # the drilled bone changed where the burr went
        ui.refresh_panels()
        assert abs(ui.panels.session_tab.timeline.value
                   - rc.replay_status()["duration_s"]) < 0.05
        ui.close()
    finally:
        server.stop()


def test_vfconsole_run_replay(recorded, tmp_path):
    from console.app.launch import ConsoleProcess

    _, session = recorded
    proc = ConsoleProcess(["--replay", session.id, "--sessions-dir", str(session.path.parent)],
                          env={"VFCONSOLE_CACHE": str(tmp_path / "cache")})
    proc.start()
    try:
        doc = proc.get("/api/status")
        assert doc["backend"] == "replay" and doc["replay"]["session"] == session.id
        code, body = proc.send("POST", "/api/enable")
        assert code == 422 and "replay" in body["detail"]
    finally:
        assert proc.stop() == 0, proc.output[-2000:]
