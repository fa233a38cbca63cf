"""The OpenIGTLink tracker client against a real ``pyigtl.OpenIGTLinkServer`` on loopback.

Each test starts a server on a free loopback port (PlusServer's role), sends TRANSFORM
messages named ``<Marker>ToTracker`` and checks what the client makes of them: poses, units,
the matrix convention (a known rotation survives the wire; the client's quaternion-free
matrix equals the sender's), status metadata, device vs. receive time, staleness, a stopped
server (invalid at once: DISCONNECTED) and reconnection to a restarted one.
"""

from __future__ import annotations

import signal
import socket
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from console.frames import axis_angle_to_matrix, make_transform, matrix_to_quat  # noqa: E402
from console.tracking import Tracker  # noqa: E402
from console.tracking.igtl import (  # noqa: E402
    IGTLTracker,
    device_names,
    pose_from_transform_message,
)

STALE_S = 0.1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def restore_signals():
    """pyigtl's server installs SIGINT/SIGTERM handlers; put pytest's back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _server(port):
    srv = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    return srv


def _wait(cond, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.002)
    return cond()


def _send(srv, T, device, *, timestamp=None, metadata=None):
    msg = pyigtl.TransformMessage(T, timestamp=timestamp, device_name=device)
    if metadata:
        msg.header_version = 2
        msg.metadata = dict(metadata)
    assert srv.send_message(msg, wait=False)


@pytest.fixture
def link(restore_signals):
    port = _free_port()
    srv = _server(port)
    tr = IGTLTracker(port=port, markers={"drill": "DrillToTracker", "ref": "RefToTracker"},
                     stale_after_s=STALE_S, reconnect_interval_s=0.05)
    assert tr.wait_connected(3.0)
    assert _wait(srv.is_connected)
    yield port, srv, tr
    tr.close()
    srv.stop()


def _T():
    R = axis_angle_to_matrix([1.0, 2.0, 3.0], 0.7)
    return make_transform(R, [12.5, -40.25, 1250.0])


def test_pose_arrives_with_convention_units_and_times(link):
    _, srv, tr = link
    assert isinstance(tr, Tracker)
    T = _T()
    t_dev = time.time() - 0.01
    before = time.monotonic()
    _send(srv, T, "DrillToTracker", timestamp=t_dev)
    p = tr.wait_for_pose("drill", 2.0)
    assert p.ok and p.status == "OK" and p.visible
    # float32 on the wire: ≈1e-4 mm at 1.25 m, ≈1e-7 in the rotation.
    np.testing.assert_allclose(p.T[:3, 3], T[:3, 3], atol=2e-4)
    np.testing.assert_allclose(p.T[:3, :3], T[:3, :3], atol=1e-6)
    # The matrix is the sender's (not its transpose): same w-first quaternion.
    np.testing.assert_allclose(matrix_to_quat(p.T[:3, :3]), matrix_to_quat(T[:3, :3]),
                               atol=1e-6)
    # Rotation projected onto SO(3) exactly.
    np.testing.assert_allclose(p.T[:3, :3].T @ p.T[:3, :3], np.eye(3), atol=1e-12)
    # Receive time on the console clock; the device's own timestamp kept beside it.
    assert before <= p.t_s <= time.monotonic()
    assert p.device_time_s == pytest.approx(t_dev, abs=1e-6)
    assert p.fit_error_mm is None
    lat = tr.stats()["latency_s"]["drill"]
    assert 0.005 < lat < 1.0
    assert not tr.pose("ref").ok and tr.pose("ref").status == "NEVER_SEEN"


def test_units_scale(restore_signals):
    port = _free_port()
    srv = _server(port)
    tr = IGTLTracker(port=port, markers=["Drill"], mm_per_unit=1000.0)
    try:
        assert tr.markers() == ("Drill",)
        assert tr.wait_connected(3.0) and _wait(srv.is_connected)
        T = make_transform(np.eye(3), [0.1, 0.2, 1.5])  # metres
        _send(srv, T, "DrillToTracker")
        p = tr.wait_for_pose("Drill", 2.0)
        np.testing.assert_allclose(p.T[:3, 3], [100.0, 200.0, 1500.0], atol=1e-3)
    finally:
        tr.close()
        srv.stop()


def test_status_metadata_and_bad_matrices(link):
    _, srv, tr = link
    _send(srv, _T(), "DrillToTracker", metadata={"TransformStatus": "OUT_OF_VIEW"})
    assert _wait(lambda: tr.pose("drill").status == "OUT_OF_VIEW")
    assert np.isnan(tr.pose("drill").T).all()
    _send(srv, _T(), "DrillToTracker", metadata={"TransformStatus": "OK"})
    assert _wait(lambda: tr.pose("drill").ok)
    _send(srv, _T(), "DrillToTracker", metadata={"TransformStatus": "REQ_TIMEOUT"})
    assert _wait(lambda: tr.pose("drill").status == "INVALID")
    _send(srv, _T(), "DrillToTracker", metadata={"TransformValid": "0",
                                                 "TransformStatus": "OK"})
    assert _wait(lambda: tr.pose("drill").status == "INVALID")
    sheared = _T()
    sheared[0, 1] += 0.05
    _send(srv, sheared, "DrillToTracker")
    assert _wait(lambda: tr.pose("drill").status == "NOT_RIGID")
    # A long PLUS name travels in IGTL_DEVICE_NAME metadata.
    tr2_map = device_names({"probe": "AVeryLongMarkerNameToTracker"})
    assert tr2_map == {"AVeryLongMarkerNameToTracker": "probe"}
    _send(srv, _T(), "SomethingElse")
    assert _wait(lambda: "SomethingElse" in tr.stats()["unknown_devices"])


def test_long_device_name_from_metadata():
    p = pose_from_transform_message("probe", _T(), {"TransformStatus": "OK"}, 5.0, None)
    assert p.ok
    q = pose_from_transform_message("probe", np.full((4, 4), np.nan), {}, 5.0, None)
    assert q.status == "NOT_RIGID" and not q.ok


def test_stale_when_the_source_stops_or_repeats(link):
    _, srv, tr = link
    t_dev = time.time()
    _send(srv, _T(), "DrillToTracker", timestamp=t_dev)
    p = tr.wait_for_pose("drill", 2.0)
    assert p.ok
    # The same device frame re-sent does not refresh the pose: it goes stale anyway.
    deadline = time.monotonic() + 2 * STALE_S
    while time.monotonic() < deadline:
        _send(srv, _T(), "DrillToTracker", timestamp=t_dev)
        time.sleep(0.01)
    q = tr.pose("drill")
    assert not q.ok and q.status == "STALE" and q.t_s == p.t_s
    assert tr.stats()["repeated"] >= 5
    _send(srv, _T(), "DrillToTracker", timestamp=t_dev + 0.5)
    assert tr.wait_for_pose("drill", 2.0).ok


def test_stopped_server_invalid_within_budget_then_reconnect(link):
    port, srv, tr = link
    _send(srv, _T(), "DrillToTracker")
    assert tr.wait_for_pose("drill", 2.0).ok
    srv.stop()
    t0 = time.monotonic()
    assert _wait(lambda: not tr.pose("drill").ok, STALE_S)
    dt = time.monotonic() - t0
    assert dt <= STALE_S
    assert tr.pose("drill").status in ("DISCONNECTED", "STALE")
    assert _wait(lambda: not tr.is_connected(), 1.0)
    # PlusServer restarted on the same port: the client reconnects by itself.
    srv2 = _server(port)
    try:
        assert tr.wait_connected(3.0) and _wait(srv2.is_connected)
        _send(srv2, _T(), "DrillToTracker")
        assert tr.wait_for_pose("drill", 2.0).ok
        s = tr.stats()
        assert s["connects"] == 2 and s["disconnects"] == 1
    finally:
        tr.close()
        srv2.stop()


def test_no_server_never_blocks_and_close_is_prompt():
    port = _free_port()
    t0 = time.monotonic()
    tr = IGTLTracker(port=port, markers=["Drill"], connect_timeout_s=0.2)
    assert time.monotonic() - t0 < 0.1  # the constructor does not wait for the device
    assert tr.pose("Drill").status == "NEVER_SEEN"
    time.sleep(0.1)
    assert not tr.is_connected() and tr.stats()["last_error"].startswith("connect")
    t0 = time.monotonic()
    tr.close()
    assert time.monotonic() - t0 < 1.0 and not tr.running
    assert tr.pose("Drill").status == "DISCONNECTED"


def test_bad_configuration():
    with pytest.raises(ValueError, match="port"):
        IGTLTracker(port=0, start=False)
    with pytest.raises(ValueError, match="no markers"):
        IGTLTracker(markers=[], start=False)
    with pytest.raises(ValueError, match="twice"):
        IGTLTracker(markers={"a": "XToTracker", "b": "XToTracker"}, start=False)
    with pytest.raises(ValueError, match="stale_after_s"):
        IGTLTracker(stale_after_s=0.0, start=False)
    tr = IGTLTracker(markers=["Drill"], start=False)
    with pytest.raises(KeyError, match="Drill"):
        tr.pose("drill")
