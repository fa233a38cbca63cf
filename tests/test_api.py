"""The REST API and the Console surface behind it (httpx through FastAPI's TestClient).

The loop is ticked by hand here (no thread): each request's effect is checked after the
ticks that apply it, deterministically. The real process, ports and browser are tested in
tests/test_browser.py.
"""

from __future__ import annotations

import json
import math
import socket

import numpy as np
import pytest
from api_helpers import operator_client as api_client
from fastapi.testclient import TestClient

from console.api import make_api
from console.app.network import PortBusyError, bind_socket, is_loopback
from console.app.server import ConsoleServer, ServeOptions
from console.cli import main
from console.rigs import start_point
from console.surface import CommandError, Console

LAB = "Bony Labyrinth"


@pytest.fixture()
def console(phantom):
    seg, fields = phantom
    c = Console(seg, fields, source="phantom")
    c.backend.reset_hand()
    c.backend.state_command("enable")
    yield c
    c.stop()


@pytest.fixture()
def client(console):
    return api_client(console, viewer_url="http://127.0.0.1:9999")


def ticks(console, n=5):
    for _ in range(n):
        console.loop.tick()


def strict_json(response):
    """The body parsed without accepting NaN/Infinity (JSON has none: None means no value)."""
    def refuse(name):
        raise AssertionError(f"non-JSON constant {name} in {response.url}")
    return json.loads(response.text, parse_constant=refuse)


def test_status_is_strict_json_with_state_and_nearest(client, console):
    ticks(console, 3)
    doc = strict_json(client.get("/api/status"))
    assert doc["backend"] == "sim" and doc["safety"] == "idle" and doc["hold"] is True
    assert doc["robot_state"] == "PAUSED"  # held by the loop until the operator enables
    assert doc["nearest"]["name"] in console.fields.names
    assert doc["streams"]["pose_age_ms"] == 0.0 and doc["fault"] is None


def test_status_marks_invalid_sensor_as_none_not_zero(client, console):
    console.backend.inject("nan")
    ticks(console, 3)
    doc = strict_json(client.get("/api/status"))
    assert doc["streams"]["force_age_ms"] is None
    assert "force_invalid" in doc["conditions"]


def test_anatomies_list_segments_with_colours(client, console):
    docs = client.get("/api/anatomies").json()
    names = {d["name"] for d in docs}
    assert set(console.fields.names) <= names
    for d in docs:
        assert d["critical"] == (d["name"] in console.fields.names)
        assert len(d["color"]) == 7 and d["color"].startswith("#")
    assert any(d["drillable"] for d in docs)


def test_put_params_applies_between_ticks_and_records_an_event(client, console):
    r = client.put("/api/params", json={"anatomies": {LAB: {"tau0_mm": 2.0}}})
    assert r.status_code == 200 and r.json()["anatomies"][LAB]["tau0_mm"] == 2.0
    assert client.get("/api/params").json()["anatomies"][LAB]["tau0_mm"] == 1.0  # not yet
    ticks(console, 1)
    doc = client.get("/api/params").json()
    assert doc["anatomies"][LAB] == {"enabled": True, "tau0_mm": 2.0, "tauf_mm": 4.0,
                                     "lam": 1.0}
    ev = [e for e in console.loop.events if getattr(e, "name", None) == "fixture"]
    # The source names the client: API, from the test client's address.
    assert ev and ev[-1].source == "api testclient" and ev[-1].new[LAB] == (2.0, 4.0, 1.0)
    assert ev[-1].old[LAB] == (1.0, 4.0, 1.0)


@pytest.mark.parametrize("body, words", [
    ({"anatomies": {LAB: {"tau0_mm": 5.0}}}, ["tauf_mm", "tau0_mm"]),
    ({"anatomies": {"Spleen": {"tau0_mm": 0.5}}}, ["Spleen"]),
    ({"anatomies": {LAB: {"tau0_mm": "1"}}}, ["tau0_mm", "number"]),
    ({"anatomies": {LAB: {"colour": 1}}}, ["keys"]),
    ({"burr_radius_mm": 0.0}, ["burr_radius_mm"]),
    ({"burr_radius_mm": 2.5}, ["burr_radius_mm"]),
    ({"burr_radius_mm": 10 ** 400}, ["burr_radius_mm", "finite"]),  # too large for a float
    ({"anatomies": {LAB: {"tauf_mm": -10 ** 400}}}, ["tauf_mm"]),
    ({"vf_on": 1}, ["vf_on"]),
    ({"mode": "stiff"}, ["mode"]),
    ({"preset": "granite"}, ["granite"]),
    ({"gains": {"translation_gain": -1.0}}, ["translation_gain"]),
    ({"speed": 3}, ["speed"]),
    ([1, 2], ["object"]),
])
def test_put_params_refuses_bad_values_with_422_naming_the_field(client, console, body, words):
    before = client.get("/api/params").json()
    r = client.put("/api/params", json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    for w in words:
        assert w in detail, detail
    ticks(console, 2)
    assert client.get("/api/params").json() == before  # nothing half-applied


def test_put_params_refuses_nan(client):
    r = client.put("/api/params", content='{"burr_radius_mm": NaN}',
                   headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_preset_and_gains_through_the_api(client, console):
    r = client.put("/api/params", json={"preset": "temporal_bone",
                                        "gains": {"translation_gain": 0.5}})
    assert r.status_code == 200
    ticks(console, 1)
    doc = client.get("/api/params").json()
    assert doc["preset"] == "temporal_bone"
    assert all(a["tau0_mm"] == 0.5 and a["lam"] == 2.0 for a in doc["anatomies"].values())
    assert doc["gains"]["translation_gain_mm_s_per_n"] == 0.5  # the name says its unit
    # The simulated robot's own admittance now uses the new gain.
    assert console.backend.config.gains.translation_gain == 0.5
    # The names with units are accepted too; one gain under both names is refused.
    r = client.put("/api/params", json={"gains": {"max_linear_speed_mm_s": 8.0}})
    assert r.status_code == 200 and r.json()["gains"]["max_linear_speed_mm_s"] == 8.0
    r = client.put("/api/params", json={"gains": {"translation_gain": 0.4,
                                                  "translation_gain_mm_s_per_n": 0.6}})
    assert r.status_code == 422 and "same gain" in r.json()["detail"]


def test_refusals_are_in_plain_words(client):
    r = client.put("/api/params", json={"anatomies": {"Bony Labyrinth": {"tauf_mm": 0.5,
                                                                         "tau0_mm": 1.0}}})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "Bony Labyrinth" in detail and "tauf_mm" in detail and "FixtureParams" not in detail


def test_enable_estop_acknowledge_cycle(client, console):
    ticks(console, 2)
    client.post("/api/enable")
    ticks(console, 3)
    doc = client.get("/api/status").json()
    assert doc["safety"] == "active" and doc["hold"] is False
    assert doc["robot_state"] == "ENABLED"
    client.post("/api/estop")
    ticks(console, 1)
    assert console.backend.operating_state().state.value == "PAUSED"  # in that very tick
    doc = client.get("/api/status").json()
    assert doc["safety"] == "fault" and doc["hold"] is True and doc["fault"]["code"] == "estop"
    # Acknowledge alone does not recover while the button is engaged.
    client.post("/api/faults/ack")
    ticks(console, 3)
    assert client.get("/api/status").json()["safety"] == "fault_acked"
    client.post("/api/estop/release")
    ticks(console, 3)
    doc = client.get("/api/status").json()
    assert doc["safety"] == "idle" and doc["hold"] is True  # no automatic resume
    client.post("/api/enable")
    ticks(console, 3)
    assert client.get("/api/status").json()["safety"] == "active"
    assert "estop: e-stop engaged" in client.get("/api/status").json()["fault_history"]


def test_hand_target_makes_a_hand_force(client, console):
    ticks(console, 2)
    tip = console.tip_image()
    target = (tip + np.array([0.0, 0.0, -4.0])).tolist()
    assert client.post("/api/hand", json={"p_image_mm": target}).status_code == 200
    ticks(console, 20)
    f_image = console.T_image_robot[:3, :3] @ console.snapshot.f_hand
    assert f_image[2] < -0.5  # pulled down (inferior) toward the target
    assert client.post("/api/hand", json={"p_image_mm": [1, 2]}).status_code == 422
    r = client.post("/api/hand", json={"p_image_mm": [10 ** 400, 0, 0]})
    assert r.status_code == 422 and "p_image_mm[0]" in r.json()["detail"], r.text
    assert client.post("/api/hand/reset").status_code == 200
    ticks(console, 50)
    assert abs(console.snapshot.f_hand[2]) < 0.3


def test_trial_metrics(client, console):
    ticks(console, 10)
    doc = strict_json(client.get("/api/trial"))
    assert doc["drilled_mm3"] == 0.0 and set(doc["damage_mm3"]) == set(console.fields.names)
    assert doc["duration_s"] == pytest.approx(10 * console.loop.dt)


def test_landing_page_assets_and_openapi(client):
    page = client.get("/")
    assert page.status_code == 200 and "http://127.0.0.1:9999" in page.text
    assert client.get("/assets/console.css").status_code == 200
    assert client.get("/assets/favicon.svg").headers["content-type"].startswith("image/svg")
    paths = client.get("/openapi.json").json()["paths"]
    for route in ("/api/status", "/api/params", "/api/estop", "/api/faults/ack", "/api/trial"):
        assert route in paths
    assert "put" in paths["/api/params"] and client.get("/docs").status_code == 200


def test_token_required_when_configured(console):
    client = TestClient(make_api(console, token="s3cret"))
    assert client.get("/api/status").status_code == 401
    assert client.get("/api/status", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert client.get("/api/status",
                      headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/api/estop", json={},
                       headers={"X-API-Token": "s3cret"}).status_code == 200
    assert client.get("/docs").status_code == 401  # the docs too, not only /api


def test_update_params_is_the_same_path_as_the_panels(console):
    doc = console.update_params({"anatomies": {LAB: {"enabled": False}}}, source="ui")
    assert doc["anatomies"][LAB]["enabled"] is False
    with pytest.raises(CommandError, match="tau0_mm"):
        console.update_params({"anatomies": {LAB: {"tau0_mm": -1.0}}}, source="ui")
    ticks(console, 1)
    assert console.params.current.enabled[console.fields.names.index(LAB)] is False
    assert console.loop.events[-1].source == "ui"


def test_start_point_is_above_the_drillable_material(phantom):
    seg, _ = phantom
    p = start_point(seg, height_mm=5.0)
    top = max(s.bbox_mm[1][2] for s in seg.stats() if seg.segment(s.name).drillable)
    assert p[2] == pytest.approx(top + 5.0)


@pytest.mark.parametrize("host, loop", [("127.0.0.1", True), ("127.0.0.2", False),
                                        ("127.2", False), ("::1", True), ("localhost", True),
                                        ("0.0.0.0", False), ("192.168.1.5", False),
                                        ("example.org", False)])
def test_is_loopback(host, loop):
    assert is_loopback(host) is loop


def test_busy_port_is_refused_with_the_option_to_change(console):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(PortBusyError, match="--api-port"):
            bind_socket("127.0.0.1", port, "--api-port")
        server = ConsoleServer(console, ServeOptions(port=port + 1 if port < 65535 else 1,
                                                     api_port=port))
        with pytest.raises(PortBusyError, match="--api-port"):
            server.start()
        assert not console.running  # nothing started


def test_non_loopback_bind_needs_a_token(console):
    with pytest.raises(ValueError, match="token"):
        ConsoleServer(console, ServeOptions(host="0.0.0.0"))
    with pytest.raises(ValueError, match="differ"):
        ConsoleServer(console, ServeOptions(port=9000, api_port=9000))


def test_cli_run_refuses_a_busy_port(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        code = main(["run", "--port", str(port), "--api-port", str(_free_port())])
    err = capsys.readouterr().err
    assert code == 2 and f"port {port}" in err and "--port" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_strict_json_helper_catches_nan():
    class R:
        text = '{"a": NaN}'
        url = "x"
    with pytest.raises(AssertionError):
        strict_json(R())
    assert math.isnan(json.loads('{"a": NaN}')["a"])  # what plain json would have let through


def test_time_within_counts_follow_live_thresholds(client, console):
    names = console.fields.names
    client.put("/api/params", json={"anatomies": {n: {"tauf_mm": 8.0, "tau0_mm": 7.5}
                                                  for n in names}})
    ticks(console, 1)
    np.testing.assert_array_equal(console.rig.metrics.tauf, [8.0] * len(names))
    np.testing.assert_array_equal(console.rig.metrics.tau0, [7.5] * len(names))
