"""OpenIGTLink tracker client for PLUS-served trackers (the Atracsys fusionTrack, NDI, …).

PLUS (``PlusServer``) streams each tool as a ``TRANSFORM`` message named
``<Marker>ToTracker`` (its ``<From>To<To>`` transform name): the 4×4 ``T_tracker_marker``
in mm, column-major rotation + translation as float32 (OpenIGTLink TRANSFORM spec). This
client maps those device names to the console's marker names and keeps the latest pose of
each, judged like every tracker (:mod:`.base`).

Messages are decoded with ``pyigtl`` (``MessageBase.parse_header``,
``MessageBase.create_message``, ``unpack``, ``TransformMessage.matrix``/``metadata``, and
its ``CRC64``). The socket loop is our own rather than ``pyigtl.OpenIGTLinkClient``: that
client (0.3.4) treats a peer's close (``recv() == b""``) as "no message yet" and keeps
spinning on the dead socket while ``is_connected()`` stays True, so it would never reconnect
to a restarted PlusServer and never tell us the link is gone.

What a received TRANSFORM becomes (:class:`~.base.MarkerPose`):

* device name: the ``IGTL_DEVICE_NAME`` metadata when present (PLUS puts the full name there
  when it is longer than the 20-byte header field), else the header's;
* validity: ``TransformStatus`` metadata (OpenIGTLink v3 header; PLUS sends ``OK``,
  ``MISSING``, ``OUT_OF_VIEW``, ``OUT_OF_VOLUME``, ``INVALID``, …) other than ``OK`` and
  ``TransformValid`` false make it invalid (``MISSING``/``OUT_OF_VIEW`` kept, anything else
  ``INVALID``); a message without status is taken as valid, as PLUS itself does — PLUS's
  default ``SendValidTransformsOnly`` simply stops sending a lost tool, which the age limit
  catches. A matrix that is not finite, whose last row is not ``0 0 0 1`` or whose rotation
  is not orthonormal within ``rigid_tol`` (float32 gives ≈1e-7) is ``NOT_RIGID``; an
  accepted rotation is projected onto the nearest rotation (SVD) so consumers get a rigid
  matrix;
* units: translations × ``mm_per_unit`` (1: PLUS sends mm);
* time: ``t_s`` is the **receive time on the console's monotonic clock** (``clock``,
  ``time.monotonic`` by default), the clock staleness is judged on. The device's timestamp
  (header, sender's clock, UNIX seconds; 0 = none) is kept as ``device_time_s``. A message
  whose device timestamp equals the previous one of that marker is a re-sent old frame: it
  does not refresh ``t_s``, so a frozen source goes stale. ``stats()`` reports the apparent
  latency ``time.time() − device_time_s`` (meaningful only with synchronised clocks; it is
  not used to judge validity);
* integrity: a body whose CRC-64 does not match the header is dropped and counted.

Thread: :class:`IGTLTracker` owns one daemon receive thread (``igtl-tracker-<host>:<port>``)
that connects (``connect_timeout_s``), reads with a short socket timeout (``poll_s``) so it
sees :meth:`IGTLTracker.close` promptly, and on any connection loss marks every marker
``DISCONNECTED`` at once and reconnects every ``reconnect_interval_s``. The caller never
blocks on it: reads take a lock held only to copy a reference; :meth:`close` joins the thread
for at most ``join_timeout_s``.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

from .base import DEFAULT_STALE_AFTER_S, MarkerPose, invalid_pose, mark_stale

__all__ = ["DEFAULT_PORT", "IGTLTracker", "device_names", "pose_from_transform_message"]

#: OpenIGTLink's registered port (PlusServer's default).
DEFAULT_PORT = 18944
_HEADER = struct.Struct("> H 12s 20s II Q Q")
_MAX_BODY_BYTES = 64 << 20
_DEVICE_STATUS = {"OK": "OK", "MISSING": "MISSING", "OUT_OF_VIEW": "OUT_OF_VIEW"}
_FALSE = {"0", "false", "no", "off"}


def device_names(markers: Mapping[str, str] | Sequence[str]) -> dict[str, str]:
    """Device name → marker name. ``markers``: marker → device mapping, or marker names whose
    device is ``<name>ToTracker`` (PLUS's transform name, e.g. ``Drill`` → ``DrillToTracker``).
    Raises ValueError on an empty set, duplicates or names that are not strings."""
    if isinstance(markers, Mapping):
        pairs = list(markers.items())
    else:
        pairs = [(m, f"{m}ToTracker") for m in markers]
    if not pairs:
        raise ValueError("IGTLTracker: no markers given")
    out: dict[str, str] = {}
    for marker, device in pairs:
        if not (isinstance(marker, str) and marker and isinstance(device, str) and device):
            raise ValueError(f"IGTLTracker: marker {marker!r} → device {device!r}: non-empty "
                             "strings")
        if device in out:
            raise ValueError(f"IGTLTracker: device {device!r} mapped twice")
        out[device] = marker
    if len(set(out.values())) != len(out):
        raise ValueError("IGTLTracker: a marker name is used twice")
    return out


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _status_of(metadata: Mapping[str, str]) -> str:
    """The console status a message's metadata says (``OK`` without metadata)."""
    valid = metadata.get("TransformValid")
    if valid is not None and str(valid).strip().lower() in _FALSE:
        return "INVALID"
    status = metadata.get("TransformStatus")
    if status is None:
        return "OK"
    return _DEVICE_STATUS.get(str(status).strip().upper(), "INVALID")


def pose_from_transform_message(marker: str, matrix, metadata: Mapping[str, str], t_s: float,
                                device_time_s: float | None, *, mm_per_unit: float = 1.0,
                                rigid_tol: float = 1e-4) -> MarkerPose:
    """A :class:`MarkerPose` from one decoded TRANSFORM (see the module docstring).

    ``matrix`` (4, 4) as received; ``t_s``: receive time (console clock).
    """
    status = _status_of(metadata)
    if status != "OK":
        return invalid_pose(marker, status, t_s, device_time_s=device_time_s)
    M = np.asarray(matrix, dtype=np.float64)
    if M.shape != (4, 4) or not np.isfinite(M).all():
        return invalid_pose(marker, "NOT_RIGID", t_s, visible=True, device_time_s=device_time_s)
    R = M[:3, :3]
    if (np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6
            or np.max(np.abs(R.T @ R - np.eye(3))) > rigid_tol or np.linalg.det(R) <= 0.0):
        return invalid_pose(marker, "NOT_RIGID", t_s, visible=True, device_time_s=device_time_s)
    T = np.eye(4)
    T[:3, :3] = _nearest_rotation(R)
    T[:3, 3] = M[:3, 3] * mm_per_unit
    return MarkerPose(marker, t_s, T, valid=True, visible=True, device_time_s=device_time_s)


class IGTLTracker:
    """A :class:`~console.tracking.base.Tracker` fed by an OpenIGTLink server (PlusServer).

    ``markers``: marker → device-name mapping, or marker names (device ``<name>ToTracker``).
    ``start``: start the receive thread now (else call :meth:`start`). See the module
    docstring for everything else.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 markers: Mapping[str, str] | Sequence[str] = ("Drill", "Reference"), *,
                 stale_after_s: float = DEFAULT_STALE_AFTER_S, mm_per_unit: float = 1.0,
                 rigid_tol: float = 1e-4, connect_timeout_s: float = 0.5,
                 reconnect_interval_s: float = 0.2, poll_s: float = 0.02,
                 join_timeout_s: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 start: bool = True) -> None:
        if not (isinstance(port, int) and 0 < port < 65536):
            raise ValueError(f"IGTLTracker.port {port!r}: an int in 1..65535")
        for name, v in (("stale_after_s", stale_after_s), ("mm_per_unit", mm_per_unit),
                        ("connect_timeout_s", connect_timeout_s),
                        ("reconnect_interval_s", reconnect_interval_s), ("poll_s", poll_s),
                        ("join_timeout_s", join_timeout_s), ("rigid_tol", rigid_tol)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"IGTLTracker.{name} must be finite and > 0, got {v!r}")
        self.host, self.port = host, port
        self.stale_after_s = float(stale_after_s)
        self.mm_per_unit = float(mm_per_unit)
        self.rigid_tol = float(rigid_tol)
        self.connect_timeout_s = float(connect_timeout_s)
        self.reconnect_interval_s = float(reconnect_interval_s)
        self.poll_s = float(poll_s)
        self.join_timeout_s = float(join_timeout_s)
        self._clock = clock
        self._by_device = device_names(markers)
        self._marker_names = tuple(self._by_device.values())
        self._lock = threading.Lock()
        self._latest: dict[str, MarkerPose] = {m: invalid_pose(m, "NEVER_SEEN")
                                               for m in self._marker_names}
        self._stats = {"connected": False, "connects": 0, "disconnects": 0, "messages": 0,
                       "transforms": 0, "crc_errors": 0, "decode_errors": 0, "repeated": 0,
                       "unknown_devices": set(), "latency_s": {}, "last_error": None}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        if start:
            self.start()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the receive thread (idempotent while it runs)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"igtl-tracker-{self.host}:{self.port}")
        self._thread.start()

    def close(self) -> None:
        """Stop the receive thread (joined for at most ``join_timeout_s``) and the socket."""
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(self.join_timeout_s)
        self._invalidate_all("DISCONNECTED")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def is_connected(self) -> bool:
        with self._lock:
            return bool(self._stats["connected"])

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a connection (for set-up and tests, not the loop)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.is_connected():
                return True
            time.sleep(0.005)
        return self.is_connected()

    def wait_for_pose(self, name: str, timeout_s: float) -> MarkerPose:
        """Wait up to ``timeout_s`` for a valid pose of ``name``; the last one either way."""
        deadline = time.monotonic() + timeout_s
        while True:
            p = self.pose(name)
            if p.ok or time.monotonic() >= deadline:
                return p
            time.sleep(0.002)

    # ------------------------------------------------------------------ Tracker protocol
    def markers(self) -> tuple[str, ...]:
        return self._marker_names

    def now_s(self) -> float:
        return float(self._clock())

    def pose(self, name: str) -> MarkerPose:
        with self._lock:
            try:
                p = self._latest[name]
            except KeyError:
                raise KeyError(f"unknown marker {name!r}; this tracker has "
                               f"{', '.join(self._marker_names)}") from None
        return mark_stale(p, self.now_s(), self.stale_after_s)

    def poses(self) -> dict[str, MarkerPose]:
        with self._lock:
            latest = dict(self._latest)
        now = self.now_s()
        return {n: mark_stale(p, now, self.stale_after_s) for n, p in latest.items()}

    def stats(self) -> dict:
        """Connection and message counters, unknown device names, apparent latency per
        marker (s; needs synchronised clocks) and the last connection error."""
        with self._lock:
            s = dict(self._stats)
            s["unknown_devices"] = sorted(s["unknown_devices"])
            s["latency_s"] = dict(s["latency_s"])
        return s

    # ------------------------------------------------------------------ receive thread
    def _invalidate_all(self, status: str) -> None:
        with self._lock:
            for m in self._marker_names:
                p = self._latest[m]
                self._latest[m] = invalid_pose(m, status, p.t_s if p.t_s > 0 else 0.0,
                                               device_time_s=p.device_time_s)

    def _set_connected(self, connected: bool, error: str | None = None) -> None:
        with self._lock:
            was = self._stats["connected"]
            self._stats["connected"] = connected
            if connected and not was:
                self._stats["connects"] += 1
            if was and not connected:
                self._stats["disconnects"] += 1
            if error is not None:
                self._stats["last_error"] = error

    def _run(self) -> None:
        while not self._stop.is_set():
            sock = self._connect()
            if sock is None:
                self._stop.wait(self.reconnect_interval_s)
                continue
            self._sock = sock
            self._set_connected(True)
            try:
                self._receive_loop(sock)
            except (OSError, ConnectionError, ValueError) as exc:
                self._set_connected(False, f"{type(exc).__name__}: {exc}")
            else:
                self._set_connected(False, None if self._stop.is_set() else "peer closed")
            finally:
                self._sock = None
                try:
                    sock.close()
                except OSError:
                    pass
                self._invalidate_all("DISCONNECTED")
            if not self._stop.is_set():
                self._stop.wait(self.reconnect_interval_s)

    def _connect(self) -> socket.socket | None:
        try:
            sock = socket.create_connection((self.host, self.port), self.connect_timeout_s)
        except OSError as exc:
            with self._lock:
                self._stats["last_error"] = f"connect: {exc}"
            return None
        sock.settimeout(self.poll_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    def _recv_exact(self, sock: socket.socket, n: int, first: bool) -> bytes | None:
        """``n`` bytes, or None when stopping (or, before the first byte of a header, when
        nothing arrived within ``poll_s``). Raises ConnectionError on EOF."""
        buf = bytearray()
        while len(buf) < n:
            if self._stop.is_set():
                return None
            try:
                chunk = sock.recv(n - len(buf))
            except TimeoutError:
                if first and not buf:
                    return None
                continue
            if not chunk:
                raise ConnectionError("the server closed the connection")
            buf += chunk
        return bytes(buf)

    def _receive_loop(self, sock: socket.socket) -> None:
        size = pyigtl.MessageBase.IGTL_HEADER_SIZE
        while not self._stop.is_set():
            header = self._recv_exact(sock, size, first=True)
            if header is None:
                continue
            fields = pyigtl.MessageBase.parse_header(header)
            crc = _HEADER.unpack(header)[6]
            n = fields["body_size"]
            if n > _MAX_BODY_BYTES:
                raise ValueError(f"message body of {n} bytes: the stream is out of step")
            body = self._recv_exact(sock, n, first=False) if n else b""
            if body is None:
                return
            self._handle(fields, crc, body)

    def _handle(self, fields: dict, crc: int, body: bytes) -> None:
        t_recv = self.now_s()
        with self._lock:
            self._stats["messages"] += 1
        if CRC64(body) != crc:
            with self._lock:
                self._stats["crc_errors"] += 1
            return
        if fields["message_type"] != "TRANSFORM":
            return
        try:
            msg = pyigtl.MessageBase.create_message("TRANSFORM")
            msg.unpack(fields, body)
        except Exception as exc:  # a malformed body must not kill the receive thread
            with self._lock:
                self._stats["decode_errors"] += 1
                self._stats["last_error"] = f"decode: {type(exc).__name__}: {exc}"
            return
        metadata = dict(msg.metadata or {})
        device = metadata.get("IGTL_DEVICE_NAME", msg.device_name)
        marker = self._by_device.get(device)
        if marker is None:
            with self._lock:
                self._stats["unknown_devices"].add(device)
            return
        device_t = float(msg.timestamp) if msg.timestamp else None
        with self._lock:
            self._stats["transforms"] += 1
            prev = self._latest[marker]
            repeated = (device_t is not None and prev.ok and prev.device_time_s == device_t)
            if repeated:
                self._stats["repeated"] += 1
                return
            if device_t is not None:
                self._stats["latency_s"][marker] = time.time() - device_t
        pose = pose_from_transform_message(marker, msg.matrix, metadata, t_recv, device_t,
                                           mm_per_unit=self.mm_per_unit,
                                           rigid_tol=self.rigid_tol)
        with self._lock:
            self._latest[marker] = pose
