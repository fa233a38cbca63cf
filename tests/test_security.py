"""The control surface admits only the operator (docs/safety.md, docs/architecture.md).

Real attackers on loopback addresses against the real ``vfconsole run``: a raw websocket
client with a foreign Origin, a same-origin client that is not in control (it reads the
button ids from the GUI messages and sends ``GuiUpdateMessage``s, as the attack did),
cross-origin "simple" POSTs, foreign Host headers, a bind on 127.0.0.2 without the token,
TLS. Then, in-process: the request policy, control and its handover, the parameter merge
(200 pairs of concurrent changes, none lost), the read budget and snapshot, the sessions
API's names and folders, the offline docs.
"""

from __future__ import annotations

import http.client
import json
import re
import shutil
import socket
import ssl
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import pandas as pd
import pytest
import viser
from api_helpers import enabled_console
from api_helpers import operator_client as _controlling
from fastapi.testclient import TestClient
from viser import _messages as vmsg
from websockets.exceptions import InvalidMessage, InvalidStatus
from websockets.sync.client import connect

from console.api import make_api
from console.app.launch import ConsoleProcess
from console.control.params import LiveParams, ParamStore
from console.surface import CommandError, Console
from console.surface.access import AccessPolicy, Client, NotInControl, OperatorControl

LAB = "Bony Labyrinth"
SUBPROTOCOL = [f"viser-v{viser.__version__}"]
EVIL = "http://evil.example"


def wait_until(predicate, timeout_s: float = 30.0, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(every_s)


def http_request(host: str, port: int, method: str, path: str, headers=None, body=b"",
                 tls: ssl.SSLContext | None = None):
    """One raw HTTP request (any Host header, no redirect following); (status, headers,
    body)."""
    conn = (http.client.HTTPSConnection(host, port, timeout=30, context=tls) if tls
            else http.client.HTTPConnection(host, port, timeout=30))
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def upgrade_status(host: str, port: int, headers: dict) -> int:
    """The status line of a websocket upgrade sent by hand (a Host header of our choosing)."""
    lines = ["GET / HTTP/1.1", "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
             f"Sec-WebSocket-Protocol: {SUBPROTOCOL[0]}",
             *(f"{k}: {v}" for k, v in headers.items())]
    with socket.create_connection((host, port), timeout=30) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return int(s.recv(4096).split(b" ", 2)[1])


class RawPage:
    """A websocket client speaking viser's protocol, as the attack did: it reads the GUI
    elements' ids from the messages and sends updates for them."""

    def __init__(self, url: str, origin: str, headers=None) -> None:
        self.ws = connect(url, origin=origin, subprotocols=SUBPROTOCOL, open_timeout=30,
                          additional_headers=headers, max_size=None)
        self.uuids: dict[str, str] = {}

    def read_gui(self, labels, timeout_s: float = 60.0) -> None:
        """Read frames until every label in ``labels`` has been seen."""
        from bench.console import decode_viser_frame

        deadline = time.monotonic() + timeout_s
        while not set(labels) <= set(self.uuids) and time.monotonic() < deadline:
            try:
                raw = self.ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(raw, bytes):
                for m in decode_viser_frame(raw):
                    props = m.get("props")
                    if isinstance(props, dict) and "label" in props and "uuid" in m:
                        self.uuids.setdefault(props["label"], m["uuid"])
        assert set(labels) <= set(self.uuids), sorted(self.uuids)

    def send(self, message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def register(self) -> None:
        """The camera message a page sends first (viser registers the client on it)."""
        self.send(vmsg.ViewerCameraMessage((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 300.0), 1.0, 0.01,
                                           1e4, 800, 1280, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))

    def set(self, label: str, value) -> None:
        self.send(vmsg.GuiUpdateMessage(self.uuids[label], {"value": value}))

    def close(self) -> None:
        self.ws.close()


# ---------------------------------------------------------------------------- loopback
@pytest.fixture(scope="module")
def loopback(tmp_path_factory):
    # the full scene: its page is served as it is (the light one redirects to a pixel ratio)
    proc = ConsoleProcess(["--scene", "full"],
                          env={"VFCONSOLE_SESSIONS": str(tmp_path_factory.mktemp("s"))})
    proc.start()
    yield proc
    assert proc.stop() == 0, proc.output[-3000:]


def reset(proc) -> None:
    """The launcher takes control, releases the e-stop, acknowledges: safety idle."""
    proc.take_control()
    proc.send("POST", "/api/disable", {})
    proc.send("POST", "/api/estop/release", {})
    proc.send("POST", "/api/faults/ack", {})
    assert wait_until(lambda: proc.get("/api/status")["safety"] == "idle"), \
        proc.get("/api/status")


def test_a_foreign_origin_websocket_is_refused_at_the_handshake(loopback):
    url = f"ws://127.0.0.1:{loopback.port}"
    for origin in (EVIL, "null", "http://127.0.0.1:1", f"https://127.0.0.1:{loopback.port}"):
        with pytest.raises(InvalidStatus) as info:
            connect(url, origin=origin, subprotocols=SUBPROTOCOL, open_timeout=30)
        assert info.value.response.status_code == 403, origin
    page = RawPage(url, origin=f"http://127.0.0.1:{loopback.port}")  # the console's own
    page.read_gui(["Enable"])
    page.close()


def test_an_observer_can_neither_enable_nor_move_a_slider_but_can_estop(loopback):
    reset(loopback)
    tau0 = loopback.get("/api/params")["anatomies"][LAB]["tau0_mm"]
    page = RawPage(f"ws://127.0.0.1:{loopback.port}", f"http://127.0.0.1:{loopback.port}")
    try:
        page.read_gui(["Enable", "τ0 (mm)", "Release emergency stop"])
        page.register()
        time.sleep(1.0)  # (the camera message reaches viser first)
        page.set("Enable", True)
        page.set("τ0 (mm)", 2.75)
        page.set("Release emergency stop", True)
        time.sleep(2.0)  # nothing may happen: give a wrong acceptance time to show
        st = loopback.get("/api/status")
        assert st["safety"] == "idle" and st["operator_enable"] is False, st
        assert loopback.get("/api/params")["anatomies"][LAB]["tau0_mm"] == tau0
        # The page's E-STOP is a form posting to the API from the page's own origin,
        # independent of the websocket and of control: always accepted, from every page.
        origin = f"http://127.0.0.1:{loopback.port}"
        status, _, _ = http_request("127.0.0.1", loopback.api_port, "POST", "/api/estop",
                                    {"Origin": origin, "Sec-Fetch-Site": "same-site",
                                     "Content-Type": "application/x-www-form-urlencoded"}, b"")
        assert status == 200
        assert wait_until(lambda: loopback.get("/api/status")["estop"])
        # A foreign page's form is still refused (Origin), E-STOP or not.
        status, _, _ = http_request("127.0.0.1", loopback.api_port, "POST", "/api/estop",
                                    {"Origin": "http://evil.example",
                                     "Content-Type": "application/x-www-form-urlencoded"}, b"")
        assert status == 403
    finally:
        page.close()
    reset(loopback)


def test_a_cross_origin_simple_post_changes_nothing(loopback):
    reset(loopback)  # the launcher holds control: only the request's origin and type count
    for path in ("/api/enable", "/api/session/start"):
        status, _, body = http_request("127.0.0.1", loopback.api_port, "POST", path, {
            "Origin": EVIL, "Content-Type": "text/plain",
            "X-Client-Id": "launcher"}, b'{"name": "evil"}')
        assert status == 403, body
        status, _, body = http_request("127.0.0.1", loopback.api_port, "POST", path, {
            "Content-Type": "text/plain", "X-Client-Id": "launcher"}, b'{"name": "x"}')
        assert status == 415, body  # a form's type never reaches a route
        status, _, _ = http_request("127.0.0.1", loopback.api_port, "POST", path, {
            "Sec-Fetch-Site": "cross-site", "Content-Type": "application/json",
            "X-Client-Id": "launcher"}, b"{}")
        assert status == 403
    st = loopback.get("/api/status")
    assert st["safety"] == "idle" and not st["operator_enable"]
    assert loopback.get("/api/session")["recording"] is False


def test_a_foreign_host_gets_a_4xx_on_both_servers(loopback):
    for port in (loopback.api_port, loopback.port):
        status, headers, _ = http_request("127.0.0.1", port, "GET", "/",
                                          {"Host": f"evil.example:{port}"})
        assert status == 421, port
        ok, headers, _ = http_request("127.0.0.1", port, "GET", "/",
                                      {"Host": f"localhost:{port}"})
        assert ok == 200 and headers["x-frame-options"] == "DENY"
    assert upgrade_status("127.0.0.1", loopback.port,
                          {"Host": f"evil.example:{loopback.port}"}) == 421
    status, _, _ = http_request("127.0.0.1", loopback.api_port, "GET", "/api/status",
                                {"Host": "127.0.0.1.evil.example"})
    assert status == 421


def test_api_commands_need_control_and_the_estop_does_not(loopback):
    reset(loopback)
    other = {"Content-Type": "application/json", "X-Client-Id": "intruder"}
    status, _, body = http_request("127.0.0.1", loopback.api_port, "POST", "/api/enable",
                                   other, b"{}")
    assert status == 409 and b"api launcher" in body
    status, _, body = http_request("127.0.0.1", loopback.api_port, "PUT", "/api/params",
                                   other, b'{"vf_on": false}')
    assert status == 409
    status, _, _ = http_request("127.0.0.1", loopback.api_port, "POST", "/api/estop",
                                other, b"{}")
    assert status == 200 and loopback.get("/api/status")["estop"] is True
    reset(loopback)
    assert loopback.get("/api/control")["you_hold_control"] is True


# ---------------------------------------------------------------------------- 127.0.0.2
TOKEN = "t0ken-for-the-test-" + "x" * 12


@pytest.fixture(scope="module")
def beyond():
    proc = ConsoleProcess(["--scene", "full"], host="127.0.0.2", token=TOKEN)
    proc.start()
    yield proc
    assert proc.stop() == 0, proc.output[-3000:]


def test_beyond_loopback_the_page_its_websocket_and_the_api_need_the_token(beyond):
    out = beyond.output
    assert "need the token" in out and "travel in CLEAR" in out
    assert f"/?token={TOKEN}" in out  # the link that logs a browser in
    host, port, api = "127.0.0.2", beyond.port, beyond.api_port
    html = {"Accept": "text/html"}
    status, _, body = http_request(host, port, "GET", "/", html)
    assert status == 401 and b"<form" in body and b"viser" not in body.lower()
    assert http_request(host, port, "GET", "/?token=wrong", html)[0] == 401
    status, headers, _ = http_request(host, port, "GET", f"/?token={TOKEN}", html)
    assert status == 303 and headers["location"] == "/"
    cookie = headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and TOKEN not in cookie
    jar = cookie.split(";", 1)[0]
    status, _, body = http_request(host, port, "GET", "/", {"Cookie": jar})
    assert status == 200 and b"<html" in body.lower()
    with pytest.raises(InvalidStatus) as info:
        connect(f"ws://{host}:{port}", origin=f"http://{host}:{port}",
                subprotocols=SUBPROTOCOL, open_timeout=30)
    assert info.value.response.status_code == 401
    page = RawPage(f"ws://{host}:{port}", f"http://{host}:{port}", headers={"Cookie": jar})
    page.read_gui(["Enable"])
    page.close()
    for path in ("/api/status", "/docs", "/openapi.json", "/"):
        assert http_request(host, api, "GET", path)[0] == 401, path
    assert http_request(host, api, "GET", "/api/status",
                        {"Authorization": f"Bearer {TOKEN}"})[0] == 200
    assert http_request(host, api, "GET", "/api/status", {"Cookie": jar})[0] == 200
    assert http_request(host, api, "POST", "/api/estop",
                        {"Content-Type": "application/json"}, b"{}")[0] == 401


def _self_signed(folder: Path, ip: str) -> tuple[Path, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is missing (apt-get install openssl)")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
                    "-subj", f"/CN={ip}", "-addext", f"subjectAltName=IP:{ip}",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True)
    return cert, key


def test_tls_serves_https_and_wss(tmp_path):
    ip = "127.0.0.3"
    cert, key = _self_signed(tmp_path, ip)
    proc = ConsoleProcess(host=ip, token=TOKEN,
                          args=["--scene", "full", "--tls-cert", str(cert), "--tls-key", str(key)])
    proc.start()
    try:
        assert "travel in CLEAR" not in proc.output
        assert f"https://{ip}:{proc.port}/?token=" in proc.output
        tls = ssl.create_default_context(cafile=str(cert))
        status, headers, _ = http_request(ip, proc.port, "GET", f"/?token={TOKEN}",
                                          {"Accept": "text/html"}, tls=tls)
        assert status == 303 and "Secure" in headers["set-cookie"]
        jar = headers["set-cookie"].split(";", 1)[0]
        # A console that has just started may still be loading its kernels (numba holds the
        # GIL while it does): a websocket opening handshake that the server timed out is
        # tried again, up to a generous deadline; what is tested is that wss works at all.
        deadline, tries = time.monotonic() + 120.0, []
        while True:
            try:
                ws = connect(f"wss://{ip}:{proc.port}", origin=f"https://{ip}:{proc.port}",
                             subprotocols=SUBPROTOCOL, open_timeout=30, ssl=tls,
                             additional_headers={"Cookie": jar})
                break
            except (InvalidMessage, TimeoutError, ConnectionError, EOFError) as exc:
                tries.append(repr(exc))
                if time.monotonic() > deadline:
                    raise AssertionError(f"no wss handshake in 120 s: {tries}") from exc
                time.sleep(1.0)
        ws.close()
        assert http_request(ip, proc.api_port, "GET", "/api/status",
                            {"Authorization": f"Bearer {TOKEN}"}, tls=tls)[0] == 200
        with pytest.raises((ssl.SSLError, ConnectionError, http.client.HTTPException)):
            http_request(ip, proc.api_port, "GET", "/api/status")  # plain HTTP: no answer
    finally:
        assert proc.stop() == 0, proc.output[-3000:]


# ---------------------------------------------------------------------------- policy
def test_policy_host_origin_and_token_rules():
    p = AccessPolicy.for_servers(["127.0.0.2"], [8080, 8081], token="s3cret")
    assert p.check_host("127.0.0.2:8080") is None and p.check_host("127.0.0.2") is None
    for bad in ("evil.example", "127.0.0.2.evil", "127.0.0.2@evil", "", None, "[::1]:8080",
                "127.0.0.2:8080/x"):
        assert p.check_host(bad).status == 421, bad
    assert p.check_origin("http://127.0.0.2:8081", None) is None
    for bad in (EVIL, "null", "https://127.0.0.2:8080", "http://127.0.0.2:9999"):
        assert p.check_origin(bad, None).status == 403, bad
    assert p.check_origin(None, "cross-site").status == 403
    assert p.check_origin(None, "same-origin") is None
    assert not p.token_ok() and not p.token_ok(authorization="Bearer nope")
    assert p.token_ok(authorization="Bearer s3cret") and p.token_ok(api_token="s3cret")
    assert p.token_ok(query_token="s3cret")
    cookie = p.set_cookie_header().split(";", 1)[0]
    assert p.token_ok(cookie=f"other=1; {cookie}") and not p.token_ok(cookie="vfconsole=x")
    v6 = AccessPolicy.for_servers(["::1"], [8080])
    assert v6.check_host("[::1]:8080") is None and v6.check_origin("http://[::1]:8080",
                                                                    None) is None


# ---------------------------------------------------------------------------- control
@pytest.fixture()
def console(phantom, tmp_path):
    c = enabled_console(phantom, tmp_path)
    yield c
    c.stop()


def test_control_is_taken_explicitly_and_a_handover_holds_the_robot(console):
    a, b = Client.api("10.0.0.7", "a"), Client.page(3, "127.0.0.1:5000")
    with pytest.raises(NotInControl, match="nobody holds control"):
        console.enable(a)
    with pytest.raises(CommandError, match="confirm"):
        console.operator.take(a, confirm=False)
    console.operator.take(a, confirm=True)
    console.loop.tick()
    console.enable(a)
    assert console.loop.operator_enable
    with pytest.raises(NotInControl, match=r"api a \(10.0.0.7\) holds control"):
        console.update_params({"vf_on": False}, b)
    console.estop(b)  # the e-stop: always
    assert console.loop.operator_estop
    console.operator.take(b, confirm=True)
    assert not console.loop.operator_enable  # the new holder inherits a held robot
    with pytest.raises(NotInControl):
        console.release_estop(a)
    console.release_estop(b)
    assert console.operator.gone(b) and console.operator.holder is None


def test_commands_and_changes_of_holder_are_recorded_with_their_client(console):
    from console.session import load_session

    a, b = Client.api("10.0.0.7", "a"), Client.page(3, "127.0.0.1:5000")
    console.sessions.start("control")
    console.operator.take(a, confirm=True)
    console.update_params({"vf_on": False}, a)
    with pytest.raises(NotInControl):
        console.enable(b)
    console.estop(b)
    for _ in range(5):
        console.loop.tick()
    console.sessions.stop()
    ev = load_session(console.sessions.last_folder).events
    control = ev[ev["kind"] == "control"].iloc[0]
    assert control["holder"] == "api a 10.0.0.7" and pd.isna(control["previous"])
    cmd = ev[ev["kind"] == "command"]
    got = list(zip(cmd["command"], cmd["client"], cmd["accepted"], strict=True))
    assert got == [("params", "api a 10.0.0.7", True), ("enable", "page 3 127.0.0.1:5000",
                                                          False),
                   ("estop", "page 3 127.0.0.1:5000", True)]
    assert list(ev[ev["kind"] == "param"]["source"]) == ["api a 10.0.0.7"]


def test_operator_control_notifies_and_is_idempotent():
    seen = []
    op = OperatorControl()
    op.subscribe(lambda old, new: seen.append((old, new)))
    a = Client.api("h", None)
    assert op.take(a, True) and not op.take(a, True)
    assert not op.release(Client.api("other", None))
    assert op.release(a) and seen == [(None, a), (a, None)]


# ---------------------------------------------------------------------------- parameters
def test_changes_of_different_fields_merge_and_validate_against_what_is_queued(phantom):
    _, fields = phantom
    store = ParamStore(LiveParams.from_preset(fields.names))
    store.request("a", fixture={LAB: {"tau0_mm": 2.0}})
    store.request("b", fixture={LAB: {"lam": 3.0}})
    store.request("c", gains={"translation_gain": 0.5})
    store.request("d", gains={"max_linear_speed": 5.0})
    store.apply()
    f = store.current.fixture[fields.index(LAB)]
    assert (f.tau0_mm, f.tauf_mm, f.lam) == (2.0, 4.0, 3.0)
    g = store.current.gains
    assert g.translation_gain == 0.5 and g.max_linear_speed == 5.0
    store.request("a", fixture={LAB: {"tauf_mm": 2.5}})
    with pytest.raises(ValueError, match="tauf_mm"):  # τ0 3 ≥ the queued τf 2.5: refused now
        store.request("b", fixture={LAB: {"tau0_mm": 3.0}})
    with pytest.raises(ValueError, match="unknown field"):
        store.request("b", fixture={LAB: {"colour": 1.0}})


def test_200_pairs_of_concurrent_changes_to_different_fields_lose_none(console):
    """Two clients change τ0 and λ of one anatomy at the same instant, 200 times, with the
    loop running; every change is in force afterwards."""
    console.start()
    k = console.fields.names.index(LAB)
    barrier = threading.Barrier(2)
    lost = []

    def change(field, value, source):
        barrier.wait(10)
        console.update_params({"anatomies": {LAB: {field: value}}}, source)

    for i in range(200):
        tau0, lam = 0.5 + (i % 10) * 0.1, 1.0 + (i % 7) * 0.25
        ts = [threading.Thread(target=change, args=("tau0_mm", tau0, "a")),
              threading.Thread(target=change, args=("lam", lam, "b"))]
        for t in ts:
            t.start()
        for t in ts:
            t.join(10)
        ok = wait_until(lambda t0=tau0, la=lam: (console.params.current.fixture[k].tau0_mm,
                                                 console.params.current.fixture[k].lam)
                        == (t0, la), timeout_s=5.0, every_s=0.002)
        if not ok:
            lost.append((i, console.params.current.fixture[k]))
    assert lost == []


# ---------------------------------------------------------------------------- reads
def test_reads_serve_a_snapshot_and_are_rate_limited_per_client(console):
    from console.surface.access import RateLimiter

    now = [1000.0]  # the limiter's own clock, so a slow machine cannot refill it
    app = make_api(console, reads=RateLimiter(2.0, 5.0, clock=lambda: now[0]),
                   read_cache_s=60.0)
    client = TestClient(app)
    codes = [client.get("/api/status").status_code for _ in range(30)]
    assert codes == [200] * 5 + [429] * 25
    r = client.get("/api/status")
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert app.state.read_cache.computed == 1  # one encoding served every 200
    now[0] += 0.6  # 2/s: one more read
    assert client.get("/api/status").status_code == 200
    assert client.get("/api/status").status_code == 429


def test_a_cached_read_says_its_age_and_never_outlives_a_command(console):
    """A status served from the read cache says how long ago it was composed (X-Cached-Ms:
    its snapshot is that much older than its own ages say); a command's answer is never
    followed by a read of the state from before it — not even from a read that was being
    composed while the command ran."""
    from console.api.routes import ReadCache

    app = make_api(console, read_cache_s=60.0, reads=None)
    client = TestClient(app, headers={"Content-Type": "application/json"})
    assert client.post("/api/control/take", json={"confirm": True}).status_code == 200
    first = client.get("/api/status")
    t0 = time.monotonic()
    assert float(first.headers["x-cached-ms"]) >= 0.0
    while time.monotonic() - t0 < 0.05:
        time.sleep(0.005)
    again = client.get("/api/status")
    assert again.content == first.content  # the same snapshot...
    assert float(again.headers["x-cached-ms"]) >= 50.0  # ...and it says it is older now
    assert not first.json()["estop"]
    assert client.post("/api/estop").status_code == 200
    assert client.get("/api/status").json()["estop"]  # fresh after the command
    client.post("/api/estop/release")
    # A read composed while a command runs (the command clears the cache once more when it
    # has answered) is not served after it.
    cache = ReadCache(60.0)
    body, _ = cache.get("k", lambda: (cache.clear(), {"v": "before"})[1])
    assert json.loads(body) == {"v": "before"}
    body, _ = cache.get("k", lambda: {"v": "after"})
    assert json.loads(body) == {"v": "after"} and cache.computed == 2


# ---------------------------------------------------------------------------- sessions
def test_session_ids_resolve_strictly_inside_the_sessions_folder(console, tmp_path):
    client = _controlling(console)
    root = console.sessions.root
    console.sessions.start("inside")
    console.loop.tick()
    console.sessions.stop()
    outside = tmp_path / "outside" / "20260101-000000-secret"
    shutil.copytree(console.sessions.last_folder, outside)
    (root / "20260101-000000-link").symlink_to(outside, target_is_directory=True)
    for bad, words in ((str(outside), "not a path"), ("../outside/" + outside.name, "not a"),
                       ("20260101-000000-link", "outside the sessions folder"),
                       ("a\x00b", "control characters"), ("x" * 5000, "at most"),
                       ("..", "not a path"), ("", "non-empty")):
        r = client.post("/api/sessions/report", json={"ids": [bad]})
        assert r.status_code == 422 and words in r.json()["detail"], (bad, r.text)
    ok = client.post("/api/sessions/report", json={"ids": [console.sessions.last_folder.name]})
    assert ok.status_code == 200
    assert client.get("/reports/report-%00.html").status_code == 404
    assert client.get("/reports/" + "r" * 5000 + ".html").status_code == 404


def test_bad_session_names_are_a_422_with_the_reason(console):
    client = _controlling(console)
    for name, words in (("x" * 5000, "at most 100"), ("a\x00b", "U+0000"),
                        ("tab\x07", "U+0007")):
        r = client.post("/api/session/start", json={"name": name})
        assert r.status_code == 422 and words in r.json()["detail"], r.text
    r = client.post("/api/session/start", json={"name": "ok", "notes": "n" * 20_000})
    assert r.status_code == 422 and "notes" in r.json()["detail"]
    assert client.get("/api/session").json()["recording"] is False


def _mount_tmpfs(path: Path, options: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): needs root")


@pytest.mark.parametrize("options, status, words", [
    ("ro,size=512m", 409, "not writable"), ("size=1m", 507, "MB free")])
def test_a_read_only_or_full_sessions_folder_is_a_409_or_507(phantom, tmp_path, options,
                                                               status, words):
    folder = tmp_path / "mnt"
    _mount_tmpfs(folder, options)
    try:
        seg, fields = phantom
        c = Console(seg, fields, sessions_dir=folder / "sessions")
        try:
            client = _controlling(c)
            r = client.post("/api/session/start", json={"name": "s"})
            assert r.status_code == status and words in r.json()["detail"], r.text
            assert str(folder) in r.json()["detail"]
        finally:
            c.stop()
    finally:
        subprocess.run(["umount", str(folder)], check=False)


# ---------------------------------------------------------------------------- docs
LOCAL_REF = re.compile(r"""(?:src|href|url)\s*[=:]\s*["']([^"']+)["']""")


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_refer_to_local_files_only(console, page):
    client = TestClient(make_api(console))
    r = client.get(page)
    html = r.text
    csp = r.headers["content-security-policy"]  # the browser asks no other host for anything
    assert "default-src 'self'" in csp and "img-src 'self' data:" in csp and "http" not in csp
    assert not re.search(r"(?i)(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", html), html
    refs = LOCAL_REF.findall(html)
    assert refs and all(r.startswith("/") and not r.startswith("//") for r in refs), refs
    for ref in refs:
        assert client.get(ref).status_code == 200, ref


def test_state_changes_need_json_in_process(console):
    client = TestClient(make_api(console))
    assert client.post("/api/enable").status_code == 415
    assert client.post("/api/enable", content="{}",
                       headers={"Content-Type": "text/plain"}).status_code == 415
    assert client.post("/api/estop", content="{}",
                       headers={"Content-Type": "text/plain"}).status_code == 415
    assert client.post("/api/estop", json={}).status_code == 200
    # The page's E-STOP is a plain form (it must work while the websocket is stalled): the
    # one state change a form may make.
    console.loop.operator_estop = False
    assert client.post("/api/estop", data={}).status_code == 200
    assert client.post("/api/estop").status_code == 200
