"""Crash-safe session recording: ``meta.json``, ``events.jsonl`` and ``samples.arrows``.

A session is a folder ``<sessions dir>/YYYYmmdd-HHMMSS-<name>/``:

``meta.json``
    Everything needed to interpret the trial (software version, host, start time, backend,
    anatomy source and content hash, SDF build parameters and hash, calibration in force,
    configuration and parameters at start, operator notes, the column table with units).
    Written atomically (temporary file, fsync, rename) at start and again at stop, when it
    gains ``end_time``, the counts, the queue overflow, the gaps and ``complete: true``.
``events.jsonl``
    One JSON object per line: ``seq``, ``kind``, ``t_s`` (session time), ``tick`` (the loop
    tick it happened at, or null), ``unix_s`` (wall time the line was written), and the
    kind's fields. Each line is flushed and fsynced as it is written. Kinds:
    ``recording_start`` (first line), ``param`` (name, old, new, source), ``safety_state``,
    ``fault``, ``ack``, ``enable_refused``, ``conditions``, ``clamp`` (the safety layer's
    events: old, new, message), ``robot_state``, ``enable``, ``estop`` (edges seen in the
    samples), ``overflow``, ``disk_low``, ``disk_stop``, ``recorder_error``, and whatever the
    caller records (``trial_start``, ``trial_stop``, ``note``, ``calibration``, …);
    ``recording_stop`` is the last line of a session that ended cleanly (the end marker).
``samples.arrows``
    One row per loop tick (columns and units: :mod:`console.session.schema`), an **Arrow
    IPC stream** (not the IPC *file* format, whose footer is written only at close).

Why the Arrow IPC stream (and not HDF5)
---------------------------------------
A stream is a schema message followed by self-delimited record-batch messages, appended and
never rewritten: a file cut anywhere by a crash reads back up to its last complete batch
(``reader.read_samples`` stops at the first incomplete message; ``tests/test_session_*``
cut one at every byte offset). HDF5 updates its B-tree and superblock in place; a process
killed between those writes may leave the whole file unreadable unless SWMR mode is used,
and its chunked appends cost more per batch. Arrow is columnar and typed, pandas reads it
zero-copy, batches are lz4-compressed, and the export command converts to HDF5 or CSV.

Timing and the loop
-------------------
Nothing of the recording runs in the loop's tick. The loop's compiled tick writes every
tick's record into its ring (``ControlLoop.records``, ``console/loop/tick_kernel.py``); the
recorder thread reads the records since its last batch every ``flush_s`` (≤ 0.5 s; default
0.25 s), builds the columns from them with whole-array operations, writes, flushes and
fsyncs them, so a ``kill -9`` loses at most the last ``flush_s`` plus one batch's encoding
time. Records the loop overwrote before the recorder read them (it lagged by more than the
ring, 8 s at 1 kHz) are dropped and counted: the count is written as ``overflow`` events, in
``meta.json`` and as a gap (missing tick indices) that the reader reports — never silent.
The events of ``loop.events`` (parameter and safety events) are taken with the tick they
happened at. A loop without a ring (tests' stand-ins) calls :meth:`Recorder.sink` once per
tick instead (``ControlLoop.sink``): it appends the snapshot to a bounded deque and returns
(no lock, no I/O, never blocks); a full deque drops and counts the same way.

Time base: ``t_s`` is seconds since the session start. ``time_base="clock"`` (real time):
the loop's clock minus its value at start; the wall time of a sample is
``meta["start_unix_s"] + t_s``. ``time_base="ticks"`` (``--fast`` trials, stepped faster
than real time): ``(tick − first tick) × dt``, simulated time.

Removed voxels: per tick the counts ``removed_bone_vox`` and ``damaged_<anatomy>_vox`` and the
burr centre ``p_image_tip_*_mm`` with ``burr_radius_mm``. Replaying the spheres through
``DrillVolume`` over the segmentation named by its content hash rebuilds exactly which voxels
went (the drilling is deterministic); the counts give the volumes directly.

Disk space: the recorder thread checks ``shutil.disk_usage`` of the session folder every
``disk_check_s``; below ``disk_warn_bytes`` free it records ``disk_low`` and logs a warning
(once); below ``disk_stop_bytes`` it records ``disk_stop`` and ends the recording cleanly
(stream closed, meta complete with ``stopped_reason: "disk_low"``) while the loop runs on.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import platform
import re
import shutil
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import __version__
from . import schema as sch

log = logging.getLogger("vfconsole.session")

FORMAT = "vfconsole-session"
FORMAT_VERSION = 2  # 2: every samples batch carries its checksum (docs/formats.md)
SAMPLES_FILE = "samples.arrows"
EVENTS_FILE = "events.jsonl"
META_FILE = "meta.json"
DEFAULT_SESSIONS_DIR = "sessions"

#: The safety layer's event kinds, as recorded.
_SAFETY_KINDS = {"state": "safety_state"}


class SessionError(ValueError):
    """A session that cannot be written or read: the message names the folder and why."""


def sessions_dir(explicit: str | os.PathLike | None = None) -> Path:
    """``explicit`` (``--sessions-dir``), else ``$VFCONSOLE_SESSIONS``, else ``./sessions``."""
    if explicit:
        return Path(explicit)
    env = os.environ.get("VFCONSOLE_SESSIONS")
    return Path(env) if env else Path(DEFAULT_SESSIONS_DIR)


def jsonable(x):
    """``x`` as plain JSON types (dataclasses, numpy, tuples, paths; NaN/inf → None)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return repr(x)


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write ``doc`` to ``path`` so that a crash leaves the old or the new file, never half."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def session_meta(*, seg=None, fields=None, params=None, calibration: dict | None = None,
                 backend: str | None = None, config: dict | None = None, notes: str = "",
                 source: str | None = None, **extra) -> dict:
    """The context part of ``meta.json`` from the objects a trial or the console holds.

    ``seg``: the :class:`Segmentation` (source, content hash, grid); ``fields``: the
    :class:`SDFSet` (names, margin, build hash and info); ``params``: the
    :class:`LiveParams` at start (burr radius, per-anatomy τ0/τf/λ, gains, mode, …);
    ``calibration``: the calibration in force (e.g. ``T_image_robot``, ``p_ee_tip_mm``, the
    gravity hook's name, metrics); ``config``: any other configuration (trial spec, loop
    config). Extra keywords are stored as they are (made JSON-safe).
    """
    from ..anatomy.sdf import build_params_hash

    meta: dict = {"backend": backend, "notes": notes}
    seg_hash = None
    if fields is not None:
        seg_hash = fields.info.get("segmentation_hash")
    if seg is not None:
        seg_hash = seg_hash or seg.content_hash()
        meta["anatomy"] = {
            "source": source or seg.source, "content_hash": seg_hash,
            "source_space": seg.source_space, "shape": list(seg.shape),
            "spacing_mm": [float(v) for v in seg.spacing_mm],
            "T_image_ijk": seg.T_image_ijk.tolist(),
            "voxel_volume_mm3": float(seg.voxel_volume_mm3),
            "segments": [s.name for s in seg.segments],
        }
    elif source is not None:
        meta["anatomy"] = {"source": source}
    if fields is not None:
        names = list(fields.names)
        meta["sdf"] = {
            "names": names, "margin_mm": float(fields.margin_mm),
            "build_params_hash": fields.info.get("cache_key") or (
                build_params_hash(seg_hash, names, fields.margin_mm,
                                  resampled="resampled" in fields.info) if seg_hash else None),
            "info": fields.info,
        }
    if params is not None:
        meta["params"] = params_doc(params)
    meta["calibration"] = calibration or {}
    meta["config"] = config or {}
    meta.update(extra)
    return jsonable(meta)


def params_doc(p) -> dict:
    """A :class:`LiveParams` as JSON: per anatomy τ0/τf/λ and enabled, and the rest."""
    doc = jsonable(p)
    doc["anatomies"] = {n: {"tau0_mm": f.tau0_mm, "tauf_mm": f.tauf_mm, "lam": f.lam,
                            "enabled": bool(e)}
                        for n, f, e in zip(p.names, p.fixture, p.enabled, strict=True)}
    return doc


def folder_name(name: str, when: float | None = None) -> str:
    """``YYYYmmdd-HHMMSS-<name>`` (local time; the name made filename-safe)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "session"
    return f"{stamp}-{safe}"


class Recorder:
    """Records one session: attach it to a :class:`ControlLoop`, ``start()``, ``stop()``.

    Args:
        root: the sessions folder (created if missing); the session is a new folder in it.
        name: the session name (the folder's suffix).
        anatomies: the anatomy names, in the loop's distance order.
        rate_hz: the loop rate (``dt`` of the tick time base, and for the reader).
        meta: context for ``meta.json`` (:func:`session_meta`).
        time_base: ``"clock"`` (real time) or ``"ticks"`` (stepped, simulated time).
        clock: the loop's clock (``time_base="clock"``; events' ``t_s`` use it too).
        queue_size: snapshots the deque holds before it drops (and counts) new ones.
        flush_s: the period of record batches (≤ 0.5 s).
        disk_usage: ``shutil.disk_usage``-like function (injected by tests).
        disk_warn_bytes, disk_stop_bytes: free-space thresholds (warn, then stop cleanly).
        disk_check_s: how often free space is checked.
        compression: Arrow IPC body compression (``"lz4"``, ``"zstd"`` or None).
        lossless: when the queue is full, make the sink wait for room instead of dropping
            (for stepped trials, which have no deadline; default: ``time_base == "ticks"``).
            Never for a real-time loop.
    """

    def __init__(self, root, name: str, anatomies, rate_hz: float, *, meta: dict | None = None,
                 time_base: str = "clock", clock: Callable[[], float] = time.monotonic,
                 queue_size: int = 8192, flush_s: float = 0.25,
                 disk_usage: Callable = shutil.disk_usage,
                 disk_warn_bytes: int = 2 << 30, disk_stop_bytes: int = 256 << 20,
                 disk_check_s: float = 1.0, compression: str | None = "lz4",
                 lossless: bool | None = None) -> None:
        if time_base not in ("clock", "ticks"):
            raise SessionError(f"time_base {time_base!r}: clock or ticks")
        if not (0.0 < flush_s <= 0.5):
            raise SessionError(f"flush_s {flush_s}: must be in (0, 0.5] s")
        if disk_stop_bytes > disk_warn_bytes:
            raise SessionError("disk_stop_bytes must not exceed disk_warn_bytes")
        self.root = Path(root)
        self.name = name
        self.anatomies = tuple(str(a) for a in anatomies)
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.time_base = time_base
        self.clock = clock
        self.queue_size = int(queue_size)
        self.flush_s = float(flush_s)
        self.disk_usage = disk_usage
        self.disk_warn_bytes = int(disk_warn_bytes)
        self.disk_stop_bytes = int(disk_stop_bytes)
        self.disk_check_s = float(disk_check_s)
        self.compression = compression
        self.lossless = (time_base == "ticks") if lossless is None else bool(lossless)
        self._context = dict(meta or {})
        self.folder: Path | None = None
        self.meta: dict = {}
        self.samples = 0
        self.batches = 0
        self.dropped = 0  # snapshots the full queue refused
        self.stopped_reason: str | None = None
        self._in_flight = 0  # rows of the batch being written (lost if the write fails)
        self.lost_on_error = 0
        self._q: collections.deque = collections.deque()
        self._q_ev: collections.deque = collections.deque()
        self._loop = None
        self._loop_events: list | None = None
        self._ev_seen = 0
        self._ev_lock = threading.Lock()
        self._ev_file = None
        self._seq = 0
        self._writer = None
        self._sink_file = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._t0 = 0.0
        self._tick0 = 0
        self._last_tick: int | None = None
        self._last_flags: tuple | None = None
        self._gaps: list[dict] = []
        self._dropped_reported = 0
        self._disk_warned = False
        self._schema = sch.schema(self.anatomies)
        self._A = len(self.anatomies)
        self._records = None  # the loop's record ring (console.loop.Records), when it has one
        self._next = 0  # the next tick to read from the ring
        self._ring_end: int | None = None  # the last tick to read (set when detached)
        self._ev_ticks: list | None = None
        self._ring_batches: collections.deque = collections.deque()  # (rf, ri) taken

    # ------------------------------------------------------------------ lifecycle
    def start(self, loop=None) -> Path:
        """Create the session folder, write ``meta.json``, attach to ``loop`` (its ``sink``
        and its ``events``), start the recorder thread; returns the folder."""
        if self.folder is not None:
            raise SessionError(f"{self.folder}: recording already started")
        try:
            return self._start(loop)
        except OSError as exc:  # read-only, full, gone: a clear error, no half a session
            folder, self.folder = self.folder, None
            self._close_files()
            if folder is not None:
                shutil.rmtree(folder, ignore_errors=True)
            # The OSError stays the cause: the console maps its errno (read-only, full)
            # to its own answer (console/surface/recording.py).
            raise SessionError(f"{folder or self.root}: cannot record a session there "
                               f"({exc.strerror or exc})") from exc

    def _close_files(self) -> None:
        """Close whatever :meth:`_start` opened (after it failed)."""
        for name in ("_writer", "_sink_file", "_ev_file"):
            f = getattr(self, name, None)
            if f is not None:
                try:
                    f.close()
                except Exception:  # closing a half-open file on a failing disk
                    pass
                setattr(self, name, None)

    def _start(self, loop) -> Path:
        self.root.mkdir(parents=True, exist_ok=True)
        free = self.disk_usage(self.root).free
        if free < self.disk_stop_bytes:
            raise SessionError(f"{self.root}: only {free / 1e6:.0f} MB free, below the "
                               f"{self.disk_stop_bytes / 1e6:.0f} MB needed to record")
        start_unix = time.time()
        base = folder_name(self.name, start_unix)
        for k in range(1, 1000):
            folder = self.root / (base if k == 1 else f"{base}-{k}")
            try:
                folder.mkdir()
                break
            except FileExistsError:
                continue
        else:  # pragma: no cover
            raise SessionError(f"{self.root}: cannot create a folder for {base}")
        self.folder = folder
        self._t0 = self.clock()
        self._tick0 = loop.tick_index if loop is not None else 0
        self.meta = jsonable({
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "id": folder.name, "name": self.name,
            "software": {"name": "vfconsole", "version": __version__,
                         "python": platform.python_version(), "pyarrow": pa.__version__},
            "host": socket.gethostname(), "platform": platform.platform(),
            "pid": os.getpid(),
            "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(start_unix)),
            "start_unix_s": start_unix, "time_base": self.time_base,
            "rate_hz": self.rate_hz, "dt_s": self.dt, "first_tick": self._tick0,
            "anatomies": list(self.anatomies),
            "anatomy_columns": sch.anatomy_columns(self.anatomies),
            "units": sch.units(self.anatomies),
            "pose_columns": "T_robot_ee as R_robot_ee_<row><col> (9, row-major) and "
                            "p_robot_ee_{x,y,z}_mm; forces N, moments N*mm, lengths mm",
            "files": {"samples": SAMPLES_FILE, "events": EVENTS_FILE},
            "recording": {"queue_size": self.queue_size, "flush_s": self.flush_s,
                          "disk_warn_bytes": self.disk_warn_bytes,
                          "disk_stop_bytes": self.disk_stop_bytes,
                          "compression": self.compression},
            **self._context,
            "complete": False,
        })
        write_json_atomic(folder / META_FILE, self.meta)
        self._ev_file = open(folder / EVENTS_FILE, "a", encoding="utf-8")
        self._sink_file = pa.OSFile(str(folder / SAMPLES_FILE), "wb")
        md = {"vfconsole": json.dumps({"anatomies": list(self.anatomies),
                                       "units": self.meta["units"],
                                       "time_base": self.time_base, "rate_hz": self.rate_hz})}
        opts = pa.ipc.IpcWriteOptions(compression=self.compression)
        self._writer = pa.ipc.new_stream(self._sink_file, self._schema.with_metadata(md),
                                         options=opts)
        self._sink_file.flush()
        self.event("recording_start", session=folder.name)
        if loop is not None:
            self.attach(loop)
        self._thread = threading.Thread(target=self._run, name="vfconsole-recorder",
                                        daemon=True)
        self._thread.start()
        return folder

    def attach(self, loop) -> None:
        """Take ``loop``'s records (its ring, or ``loop.sink``) and its events from now on."""
        self._loop = loop
        self._loop_events = loop.events
        records = getattr(loop, "records", None)
        if records is not None:
            self._records = records
            self._next = records.published + 1
            self._ev_ticks = loop._event_ticks
            self._ev_seen = len(self._ev_ticks)
            if self.lossless:
                records.consumed = self._next - 1  # the loop waits for us
            return
        self._ev_seen = len(loop.events)
        loop.sink = self.sink

    def _detach(self) -> None:
        loop = self._loop
        if self._records is not None:
            if self._ring_end is None:
                self._ring_end = self._records.published  # the last tick of the session
            return
        if loop is not None and getattr(loop, "sink", None) == self.sink:
            loop.sink = None

    def stop(self, reason: str = "stop", timeout_s: float = 10.0) -> dict:
        """Stop recording: detach, write what is queued, close the stream, write the end
        marker and the final ``meta.json`` (returned). Idempotent."""
        if self._thread is None:
            raise SessionError("recording was never started")
        self._detach()
        if self.stopped_reason is None:
            self.stopped_reason = reason
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise SessionError(f"{self.folder}: the recorder thread did not finish in "
                               f"{timeout_s} s")
        return self.meta

    @property
    def recording(self) -> bool:
        return self._thread is not None and not self._finished.is_set()

    # ------------------------------------------------------------------ the loop's side
    def sink(self, snap) -> None:
        """The per-tick hook (loop thread): queue the snapshot or count it dropped."""
        q = self._q
        if self.lossless:
            while len(q) >= self.queue_size and not self._finished.is_set():
                time.sleep(0.001)
        if len(q) < self.queue_size:
            q.append(snap)
        else:
            self.dropped += 1
        ev = self._loop_events
        if ev is not None:
            n = len(ev)
            if n != self._ev_seen:
                if n > self._ev_seen:
                    self._q_ev.append((snap.tick, ev[self._ev_seen:n]))
                self._ev_seen = n

    # ------------------------------------------------------------------ events
    def now_s(self) -> tuple[float, int | None]:
        """This moment in session time, and the loop's tick (None without a loop)."""
        tick = self._loop.tick_index if self._loop is not None else None
        if self.time_base == "ticks":
            return ((tick or self._tick0) - self._tick0) * self.dt, tick
        return self.clock() - self._t0, tick

    def event(self, kind: str, **fields) -> bool:
        """Record an event now (flushed and fsynced before it returns); False once the
        recording has ended. Not from the loop thread (it waits on the disk)."""
        t_s, tick = self.now_s()
        return self._write_events([{"kind": kind, "t_s": t_s, "tick": tick, **fields}])

    def _write_events(self, records: list[dict]) -> bool:
        with self._ev_lock:
            f = self._ev_file
            if f is None:
                return False
            now = time.time()
            for r in records:
                r = {"seq": self._seq, "kind": r.pop("kind"), "t_s": r.pop("t_s"),
                     "tick": r.pop("tick"), "unix_s": now, **r}
                self._seq += 1
                f.write(json.dumps(jsonable(r)) + "\n")
            f.flush()
            os.fsync(f.fileno())
            return True

    def _loop_event_records(self, tick: int, events) -> list[dict]:
        out = []
        for e in events:
            t = (e.t_s - self._t0 if self.time_base == "clock"
                 else (tick - self._tick0) * self.dt)
            if hasattr(e, "source"):  # ParamEvent
                out.append({"kind": "param", "t_s": t, "tick": tick, "name": e.name,
                            "old": e.old, "new": e.new, "source": e.source})
            else:  # SafetyEvent
                out.append({"kind": _SAFETY_KINDS.get(e.kind, e.kind), "t_s": t,
                            "tick": tick, "old": e.old, "new": e.new,
                            "message": e.message})
        return out

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        next_disk = 0.0
        # A lossless recording (stepped trials) holds the loop back while it lags: read often.
        period = 0.02 if self.lossless and self._records is not None else self.flush_s
        try:
            while True:
                stopping = self._stop.wait(period)
                self._drain()
                if stopping:
                    break
                now = time.monotonic()
                if now >= next_disk:
                    next_disk = now + self.disk_check_s
                    if self._check_disk():
                        self._detach()
                        self.stopped_reason = "disk_low"
                        break
        except Exception as exc:  # the record is lost from here on; the loop is not
            log.exception("session recorder failed")
            self._detach()
            self.stopped_reason = f"error: {exc}"
            self.lost_on_error = self._in_flight  # the batch being written when it failed
            try:
                self._write_events([{"kind": "recorder_error", "t_s": self.now_s()[0],
                                     "tick": None, "message": str(exc)}])
            except Exception:
                pass
        finally:
            self._finish()

    def _check_disk(self) -> bool:
        """Warn once below the warning threshold; True (stop) below the stop threshold."""
        free = self.disk_usage(self.folder).free
        if free < self.disk_stop_bytes:
            log.warning("%s: %.0f MB free: recording stopped", self.folder, free / 1e6)
            self._write_events([{"kind": "disk_stop", "t_s": self.now_s()[0], "tick": None,
                                 "free_bytes": free, "threshold_bytes": self.disk_stop_bytes,
                                 "message": "recording stopped: disk almost full"}])
            return True
        if free < self.disk_warn_bytes and not self._disk_warned:
            self._disk_warned = True
            log.warning("%s: only %.0f MB free: recording stops below %.0f MB", self.folder,
                        free / 1e6, self.disk_stop_bytes / 1e6)
            self._write_events([{"kind": "disk_low", "t_s": self.now_s()[0], "tick": None,
                                 "free_bytes": free, "threshold_bytes": self.disk_warn_bytes,
                                 "message": f"disk space low; recording stops below "
                                            f"{self.disk_stop_bytes} bytes free"}])
        return False

    def _take_ring(self) -> None:
        """Copy the loop's records since the last take (and its new events) for the next
        batch; count the records it overwrote before we read them."""
        rec = self._records
        if rec is None:
            return
        most = rec.size if self._ring_end is None else self._ring_end - self._next + 1
        got = rec.read(self._next, most) if most > 0 else None
        if got is not None:
            first, rf, ri = got
            if first > self._next:
                self.dropped += first - self._next
            if len(rf):
                self._ring_batches.append((rf, ri))
                self._next = int(ri[-1, 0]) + 1
            else:
                self._next = first
            if self.lossless:
                rec.consumed = self._next - 1
        ticks = self._ev_ticks
        n = len(ticks)  # (the loop appends an event's tick after the event)
        if n > self._ev_seen:
            evs = self._loop_events[self._ev_seen:n]
            for tick, e in zip(ticks[self._ev_seen:n], evs, strict=True):
                self._q_ev.append((tick, [e]))
            self._ev_seen = n

    def _drain(self) -> None:
        """Write every queued record (one batch) and every queued loop event."""
        self._take_ring()
        q = self._q
        n = len(q)
        snaps = [q.popleft() for _ in range(n)]
        records: list[dict] = []
        while self._q_ev:
            tick, evs = self._q_ev.popleft()
            records += self._loop_event_records(tick, evs)
        ring = [self._ring_batches.popleft() for _ in range(len(self._ring_batches))]
        if ring:
            rf = np.concatenate([b[0] for b in ring])
            ri = np.concatenate([b[1] for b in ring])
            batch, derived = self._batch_from_records(rf, ri)
            self._in_flight = len(rf)
            self._write_batch(batch)  # with its CRC-32, like every batch (docs/formats.md)
            self._in_flight = 0
            self.samples += len(rf)
            self.batches += 1
            records += derived
        if snaps:
            batch, derived = self._batch(snaps)
            self._in_flight = n
            self._write_batch(batch)
            self._in_flight = 0
            self.samples += n
            self.batches += 1
            records += derived
        if self.dropped != self._dropped_reported:
            new = self.dropped - self._dropped_reported
            self._dropped_reported = self.dropped
            records.append({"kind": "overflow", "t_s": self.now_s()[0], "tick": None,
                            "dropped": new, "dropped_total": self.dropped,
                            "message": f"recorder queue full: {new} samples dropped"})
            log.warning("%s: recorder queue full, %d samples dropped", self.folder, new)
        if records:
            records.sort(key=lambda r: r["t_s"])
            self._write_events(records)

    def _write_batch(self, batch: pa.RecordBatch) -> None:
        """Append ``batch`` to the sample stream with its checksum, and make it durable."""
        self._writer.write_batch(batch, custom_metadata={
            sch.BATCH_CHECKSUM_KEY: sch.batch_checksum(batch)})
        self._sink_file.flush()
        os.fsync(self._sink_file.fileno())

    def _batch(self, S: list) -> tuple[pa.RecordBatch, list[dict]]:
        """Columns of the snapshots ``S``, and the edges they show (state, enable, e-stop)."""
        n = len(S)
        A = self._A
        tick = np.fromiter((s.tick for s in S), np.int64, n)
        if self.time_base == "ticks":
            t = (tick - self._tick0) * self.dt
        else:
            t = np.fromiter((s.t_s for s in S), np.float64, n) - self._t0
        T = np.stack([s.T_robot_ee for s in S])
        cols: dict[str, object] = {"t_s": t, "tick": tick,
                                   "lateness_ms": np.fromiter((s.lateness_ms for s in S),
                                                              np.float64, n)}
        for r in range(3):
            for c in range(3):
                cols[f"R_robot_ee_{r}{c}"] = T[:, r, c]
        for i, a in enumerate("xyz"):
            cols[f"p_robot_ee_{a}_mm"] = T[:, i, 3]
        vec = {"p_image_tip": np.stack([s.p_image_tip for s in S]),
               "f_hand_robot": np.stack([s.f_hand for s in S]),
               "f_sdf_robot": np.stack([s.f_sdf for s in S]),
               "f_c_robot": np.stack([s.f_c for s in S])}
        w_raw = np.stack([s.w_raw_ee for s in S])
        w_comp = np.stack([s.w_comp_ee for s in S])
        for i, a in enumerate("xyz"):
            cols[f"p_image_tip_{a}_mm"] = vec["p_image_tip"][:, i]
        for i, a in enumerate("xyz"):
            cols[f"f_raw_ee_{a}_n"] = w_raw[:, i]
        for i, a in enumerate("xyz"):
            cols[f"m_raw_ee_{a}_nmm"] = w_raw[:, 3 + i]
        for i, a in enumerate("xyz"):
            cols[f"f_comp_ee_{a}_n"] = w_comp[:, i]
        for i, a in enumerate("xyz"):
            cols[f"m_comp_ee_{a}_nmm"] = w_comp[:, 3 + i]
        for key in ("f_hand_robot", "f_sdf_robot", "f_c_robot"):
            for i, a in enumerate("xyz"):
                cols[f"{key}_{a}_n"] = vec[key][:, i]
        index = {name: k for k, name in enumerate(self.anatomies)}
        cols["nearest_index"] = np.fromiter(
            (index.get(s.nearest, -1) if s.nearest is not None else -1 for s in S),
            np.int16, n)
        states = [s.state for s in S]
        cols["robot_state"] = states
        cols["safety"] = [s.safety for s in S]
        cols["hold"] = np.fromiter((s.hold for s in S), np.bool_, n)
        cols["conditions"] = [",".join(s.conditions) for s in S]
        cols["faults"] = ["; ".join(s.faults) for s in S]
        enable = np.fromiter((s.enable for s in S), np.bool_, n)
        estop = np.fromiter((s.estop for s in S), np.bool_, n)
        cols["enable"] = enable
        cols["estop"] = estop
        cols["vf_on"] = np.fromiter((bool(getattr(s.params, "vf_on", False)) for s in S),
                                    np.bool_, n)
        cols["drill_on"] = np.fromiter((s.drill_on for s in S), np.bool_, n)
        cols["burr_radius_mm"] = np.fromiter(
            (getattr(s.params, "burr_radius_mm", math.nan) for s in S), np.float64, n)
        cols["pose_age_ms"] = np.fromiter((s.pose_age_ms for s in S), np.float64, n)
        cols["force_age_ms"] = np.fromiter((s.force_age_ms for s in S), np.float64, n)
        rem = np.zeros((n, A + 1), np.int32)
        for i, s in enumerate(S):
            if s.removed is not None:
                rem[i] = s.removed
        cols["removed_bone_vox"] = rem[:, 0]
        dist = np.stack([s.distances_mm for s in S]).reshape(n, A)
        far = np.stack([s.far for s in S]).reshape(n, A).astype(np.bool_)
        acols = sch.anatomy_columns(self.anatomies)
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["distance"]] = dist[:, k]
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["far"]] = far[:, k]
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["damaged"]] = rem[:, k + 1]
        return self._arrow(cols), self._edges(tick, t, states, enable, estop)

    def _arrow(self, cols: dict) -> pa.RecordBatch:
        arrays = [pa.array(np.ascontiguousarray(cols[f.name]) if isinstance(cols[f.name],
                                                                          np.ndarray)
                           else cols[f.name], type=f.type) for f in self._schema]
        return pa.RecordBatch.from_arrays(arrays, schema=self._schema)

    def _batch_from_records(self, rf: np.ndarray, ri: np.ndarray
                            ) -> tuple[pa.RecordBatch, list[dict]]:
        """The columns of the loop's records ``rf``/``ri`` (rows of its ring, one per tick;
        console/loop/tick_kernel.py), the same as :meth:`_batch` of their snapshots gives,
        by whole-array operations; and the edges they show."""
        from ..loop import tick_kernel as tk

        rec = self._records
        n, A = len(rf), self._A
        tick = ri[:, tk.RI_TICK].copy()
        if self.time_base == "ticks":
            t = (tick - self._tick0) * self.dt
        else:
            t = rf[:, tk.RF_T] - self._t0
        cols: dict[str, object] = {"t_s": t, "tick": tick, "lateness_ms": rf[:, tk.RF_LATE_MS]}
        for r in range(3):
            for c in range(3):
                cols[f"R_robot_ee_{r}{c}"] = rf[:, tk.RF_T_EE + 4 * r + c]
        for i, a in enumerate("xyz"):
            cols[f"p_robot_ee_{a}_mm"] = rf[:, tk.RF_T_EE + 4 * i + 3]
        for i, a in enumerate("xyz"):
            cols[f"p_image_tip_{a}_mm"] = rf[:, tk.RF_P_IMAGE + i]
        for i, a in enumerate("xyz"):
            cols[f"f_raw_ee_{a}_n"] = rf[:, tk.RF_W_RAW + i]
            cols[f"m_raw_ee_{a}_nmm"] = rf[:, tk.RF_W_RAW + 3 + i]
            cols[f"f_comp_ee_{a}_n"] = rf[:, tk.RF_W_COMP + i]
            cols[f"m_comp_ee_{a}_nmm"] = rf[:, tk.RF_W_COMP + 3 + i]
        for key, col in (("f_hand_robot", tk.RF_F_HAND), ("f_sdf_robot", tk.RF_F_SDF),
                         ("f_c_robot", tk.RF_F_C)):
            for i, a in enumerate("xyz"):
                cols[f"{key}_{a}_n"] = rf[:, col + i]
        cols["nearest_index"] = ri[:, tk.RI_NEAREST].astype(np.int16)
        states = _lookup(ri[:, tk.RI_ROBOT], lambda c: rec.state_names[c])
        cols["robot_state"] = states
        cols["safety"] = _lookup(ri[:, tk.RI_SAFETY], lambda c: rec.safety_names[c])
        cols["hold"] = ri[:, tk.RI_HOLD].astype(np.bool_)
        cols["conditions"] = _lookup(ri[:, tk.RI_CONDS], lambda m: ",".join(
            c for i, c in enumerate(rec.conditions) if (m >> i) & 1))
        serial = np.where(ri[:, tk.RI_FAULT] >= 0, ri[:, tk.RI_SERIAL], -1)
        cols["faults"] = _lookup(serial, lambda s: rec.fault_message(s) if s >= 0 else "")
        enable = ri[:, tk.RI_ENABLE].astype(np.bool_)
        estop = ri[:, tk.RI_ESTOP].astype(np.bool_)
        cols["enable"] = enable
        cols["estop"] = estop
        versions = ri[:, tk.RI_PARAMS]
        cols["vf_on"] = _lookup(versions, lambda v: bool(rec.params(v).vf_on), np.bool_)
        cols["drill_on"] = ri[:, tk.RI_DRILL_ON].astype(np.bool_)
        cols["burr_radius_mm"] = _lookup(versions, lambda v: rec.params(v).burr_radius_mm,
                                         np.float64)
        cols["pose_age_ms"] = rf[:, tk.RF_POSE_AGE]
        cols["force_age_ms"] = rf[:, tk.RF_FORCE_AGE]
        removed = np.where(ri[:, tk.RI_REMOVED, None] != 0,
                           ri[:, tk.RI_FIXED + A:tk.RI_FIXED + 2 * A + 1], 0).astype(np.int32)
        cols["removed_bone_vox"] = removed[:, 0]
        acols = sch.anatomy_columns(self.anatomies)
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["distance"]] = rf[:, tk.RF_FIXED + k]
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["far"]] = ri[:, tk.RI_FIXED + k].astype(np.bool_)
        for k, name in enumerate(self.anatomies):
            cols[acols[name]["damaged"]] = removed[:, k + 1]
        del n
        return self._arrow(cols), self._edges(tick, t, states, enable, estop)

    def _edges(self, tick, t, states, enable, estop) -> list[dict]:
        """Robot-state changes, enable and e-stop edges, and dropped ticks, as events."""
        out: list[dict] = []
        if self._last_tick is not None and tick[0] > self._last_tick + 1:
            self._gap(self._last_tick, int(tick[0]), float(t[0]))
        jumps = np.flatnonzero(np.diff(tick) > 1)
        for j in jumps:
            self._gap(int(tick[j]), int(tick[j + 1]), float(t[j + 1]))
        self._last_tick = int(tick[-1])
        last = self._last_flags
        for i in range(len(states)):
            cur = (states[i], bool(enable[i]), bool(estop[i]))
            if last is None:
                last = cur
                continue
            if cur != last:
                base = {"t_s": float(t[i]), "tick": int(tick[i])}
                if cur[0] != last[0]:
                    out.append({"kind": "robot_state", **base, "old": last[0], "new": cur[0]})
                if cur[1] != last[1]:
                    out.append({"kind": "enable", **base, "value": cur[1]})
                if cur[2] != last[2]:
                    out.append({"kind": "estop", **base, "value": cur[2]})
                last = cur
        self._last_flags = last
        return out

    def _gap(self, before: int, after: int, t_s: float) -> None:
        cause = ("dropped (recorder ring overrun)" if self._records is not None
                 else "dropped (recorder queue full)")
        self._gaps.append({"after_tick": before, "next_tick": after,
                           "ticks_missing": after - before - 1, "t_s": t_s,
                           "cause": cause})

    def _finish(self) -> None:
        """Close the stream (end-of-stream marker), write the end marker and final meta."""
        try:
            if self._writer is not None:
                self._writer.close()
                self._sink_file.flush()
                os.fsync(self._sink_file.fileno())
                self._sink_file.close()
        except Exception:
            log.exception("closing the sample stream")
        late = len(self._q)
        self._q.clear()
        if self._records is not None and self.lossless:
            self._records.consumed = None  # the loop no longer waits for us
        end_unix = time.time()
        failed = str(self.stopped_reason or "").startswith("error")
        self.meta.update(jsonable({
            # A recorder that failed ends its files cleanly but its record is not complete:
            # the batch it was writing and everything after are missing.
            "complete": not failed,
            "lost_on_error": self.lost_on_error if failed else 0,
            "end_time": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(end_unix)),
            "end_unix_s": end_unix, "stopped_reason": self.stopped_reason or "stop",
            "counts": {"samples": self.samples, "batches": self.batches,
                       "events": self._seq + 1},
            "overflow": {"dropped": self.dropped, "discarded_at_stop": late},
            "gaps": self._gaps,
            "last_tick": self._last_tick,
            "sink_errors": getattr(self._loop, "sink_errors", 0),
        }))
        try:
            self._write_events([{"kind": "recording_stop", "t_s": self.now_s()[0],
                                 "tick": self._last_tick, "reason": self.meta["stopped_reason"],
                                 "samples": self.samples, "dropped": self.dropped}])
            with self._ev_lock:
                self._ev_file.close()
                self._ev_file = None
            write_json_atomic(self.folder / META_FILE, self.meta)
        except Exception:
            log.exception("finishing the session record")
        self._finished.set()


def _lookup(codes: np.ndarray, value, dtype=object):
    """``[value(c) for c in codes]`` computed once per distinct code (a column of states,
    condition sets or parameter versions has a handful per batch): a list for objects
    (strings), else an array of ``dtype``."""
    uniq, inverse = np.unique(codes, return_inverse=True)
    table = np.array([value(int(c)) for c in uniq], dtype=dtype)
    out = table[inverse.reshape(-1)]
    return out.tolist() if dtype is object else out
