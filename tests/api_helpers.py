"""What the API tests share: a client that talks to the console as an operator's script would."""

from __future__ import annotations

from fastapi.testclient import TestClient

from console.api import make_api
from console.surface import Console


def enabled_console(phantom, tmp_path) -> Console:
    """A console on the embedded phantom whose simulated robot is enabled (the hand at rest),
    recording into ``tmp_path/sessions``; the caller stops it."""
    seg, fields = phantom
    c = Console(seg, fields, source="phantom", sessions_dir=tmp_path / "sessions")
    c.backend.reset_hand()
    c.backend.state_command("enable")
    return c


def operator_client(console, **kw) -> TestClient:
    """A TestClient of the API over ``console`` that sends JSON, reads fresh state (the tests
    tick by hand: no read cache) and holds control (the API's rules: docs/architecture.md,
    the web console). ``kw`` goes to :func:`console.api.make_api`; ``reads`` (the read rate
    limit) is on unless a test turns it off."""
    c = TestClient(make_api(console, read_cache_s=0.0, **kw),
                   headers={"Content-Type": "application/json"})
    r = c.post("/api/control/take", json={"confirm": True})
    assert r.status_code == 200, r.text
    return c
