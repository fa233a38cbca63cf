"""Recording from the running console: start/stop, notes, the session list, reports.

The Session tab and the REST API (``/api/session/...``) both call one :class:`LiveSessions`
owned by the :class:`~console.surface.Console`, so a recording started in one shows in the
other. The recorder is the same as for headless trials (``recorder.Recorder`` on the loop's
per-tick sink, real-time time base): the loop never blocks on disk, and an operator's note
is written and fsynced before the call returns.
"""

from __future__ import annotations

import dataclasses
import errno
import threading
import time
from pathlib import Path

from ..session.reader import list_sessions, load_session, resolve
from ..session.recorder import Recorder, SessionError, session_meta, sessions_dir
from .access import source_name

#: Longest session name and note (characters); longer ones are refused with the reason.
NAME_MAX = 100
NOTE_MAX = 10_000


class StorageError(SessionError):
    """The sessions folder cannot take a recording or a report: ``kind`` is
    ``"not_writable"`` (read-only, no permission) or ``"full"`` (no space left); the message
    names the folder and what to do."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


#: errno values that mean "cannot write here" and "no space".
_NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)
_FULL = (errno.ENOSPC, errno.EDQUOT)


def storage_error(exc: OSError, root: Path, doing: str) -> SessionError:
    """The :class:`StorageError` (or a plain SessionError) an OSError while ``doing``
    something in the sessions folder ``root`` amounts to."""
    if exc.errno in _NOT_WRITABLE:
        return StorageError(f"{root}: the sessions folder is not writable ({exc.strerror}): "
                            f"cannot {doing}; pass a writable --sessions-dir", "not_writable")
    if exc.errno in _FULL:
        return StorageError(f"{root}: no space left for the sessions ({exc.strerror}): "
                            f"cannot {doing}; free space or pass another --sessions-dir",
                            "full")
    return SessionError(f"{root}: cannot {doing}: {exc.strerror or exc}")


def check_text(value, what: str, limit: int) -> str:
    """``value`` as a string without control characters and at most ``limit`` characters;
    SessionError giving the reason otherwise."""
    text = str(value)
    if len(text) > limit:
        raise SessionError(f"{what}: {len(text)} characters; at most {limit}")
    bad = sorted({f"U+{ord(c):04X}" for c in text if ord(c) < 32 and c not in "\t\n"})
    if bad:
        raise SessionError(f"{what}: control characters {', '.join(bad)} are not allowed")
    return text


def calibration_in_force(console) -> dict:
    """The calibration results in force with their metrics (the console's store), and the
    one applied to the loop, for ``meta.json`` (empty when the console has none)."""
    cal = getattr(console, "calibration", None)
    store = getattr(cal, "store", None)
    out: dict = {}
    if cal is not None:
        out["applied"] = getattr(cal, "applied", None)
        out["store_path"] = str(getattr(cal, "path", "") or "") or None
    if store is not None:
        entries = {k: store.current(k) for k in ("pivot", "hand_eye", "registration",
                                                  "gravity")}
        out["in_force"] = {k: {"id": e.id, "time_utc": e.time_utc, "metrics": e.summary()}
                           for k, e in entries.items() if e is not None}
    return out


class LiveSessions:
    """Session recording for one console.

    Args:
        console: the :class:`~console.surface.Console` (its loop, anatomy, fields, parameters).
        root: the sessions folder (None: ``$VFCONSOLE_SESSIONS`` or ``./sessions``).
    """

    def __init__(self, console, root=None) -> None:
        self.console = console
        self.root = sessions_dir(root)
        self.recorder: Recorder | None = None
        self._lock = threading.Lock()
        self.last_folder: Path | None = None

    @property
    def recording(self) -> bool:
        return self.recorder is not None and self.recorder.recording

    def event(self, kind: str, **fields) -> bool:
        """Record an event in the running session (False when none runs): the operator
        control's commands and changes of holder."""
        rec = self.recorder
        if rec is None or not rec.recording:
            return False
        return rec.event(kind, **fields)

    def start(self, name: str = "session", notes: str = "", source="ui",
              subject: str | None = None) -> Path:
        """Start recording a new session now; its folder. SessionError when one runs, when
        the name, subject or notes are refused (the reason given), StorageError when the
        folder cannot take it (read-only, full). ``subject``: who drills, for the report's
        per-subject rows (default: the name)."""
        self._authorize(source, "session_start")
        name = check_text((name or "session").strip() or "session", "session name", NAME_MAX)
        notes = check_text(notes or "", "notes", NOTE_MAX)
        subject = check_text((subject or "").strip() or name, "subject", NAME_MAX)
        with self._lock:
            if self.recording:
                raise SessionError(f"already recording {self.recorder.folder.name}: stop it "
                                   "first")
            c = self.console
            loop = c.loop
            gravity = loop.config.gravity
            calibration = {
                "T_image_robot": loop.config.T_image_robot,
                "p_ee_tip_mm": loop.config.p_ee_tip,
                "gravity": f"{gravity.__module__}.{gravity.__qualname__}",
                **calibration_in_force(c),
            }
            meta = session_meta(
                seg=c.seg, fields=c.fields, params=c.params.current, calibration=calibration,
                backend=c.options.backend, notes=notes, source=c.source,
                subject=subject,
                config={"console": dataclasses.asdict(c.options),
                        "loop": {"rate_hz": loop.config.rate_hz,
                                 "command": loop.config.command,
                                 "force_stale_s": loop.config.force_stale_s},
                        "safety": dataclasses.asdict(loop.safety.config)})
            rec = Recorder(self.root, name, c.fields.names, loop.config.rate_hz, meta=meta,
                           time_base="clock", clock=loop.clock)
            try:
                free = rec.disk_usage(self.root if self.root.is_dir() else
                                      _existing_parent(self.root)).free
            except OSError:
                free = None
            if free is not None and free < rec.disk_stop_bytes:
                raise StorageError(f"{self.root}: only {free / 1e6:.0f} MB free, below the "
                                   f"{rec.disk_stop_bytes / 1e6:.0f} MB a recording needs: "
                                   "free space or pass another --sessions-dir", "full")
            try:
                folder = rec.start(loop)
            except SessionError as exc:  # Recorder.start cleaned up; its cause says why
                if isinstance(exc.__cause__, OSError):
                    raise storage_error(exc.__cause__, self.root, "start a recording") from None
                raise
            rec.event("recording_started_by", source=source_name(source))
            self.recorder = rec
            self.last_folder = folder
            return folder

    def stop(self, source="ui") -> dict:
        """Stop the running recording; its final meta. SessionError when none runs."""
        self._authorize(source, "session_stop")
        with self._lock:
            rec = self.recorder
            if rec is None or rec.folder is None:
                raise SessionError("not recording")
            if rec.recording:
                rec.event("recording_stopped_by", source=source_name(source))
            meta = rec.stop()
            self.recorder = None
            return meta

    def note(self, text: str, source="ui") -> None:
        """An operator note in the running session (written and fsynced now)."""
        self._authorize(source, "session_note")
        text = check_text(str(text).strip(), "note", NOTE_MAX)
        if not text:
            raise SessionError("an empty note")
        rec = self.recorder
        if rec is None or not rec.recording:
            raise SessionError("not recording: start a session to take notes")
        try:
            rec.event("note", text=text, source=source_name(source))
        except OSError as exc:
            raise storage_error(exc, self.root, "write the note") from None

    def _authorize(self, source, command: str) -> None:
        operator = getattr(self.console, "operator", None)
        if operator is not None:
            operator.authorize(source, command)

    def status(self) -> dict:
        """What the Session tab and ``GET /api/session`` show."""
        rec = self.recorder
        doc = {"recording": self.recording, "root": str(self.root),
               "folder": str(rec.folder) if rec is not None and rec.folder else None}
        if rec is not None:
            doc.update(samples=rec.samples, dropped=rec.dropped,
                       stopped_reason=rec.stopped_reason)
        return doc

    def list(self, limit: int = 50) -> list[dict]:
        """The newest sessions first: id, complete, samples, duration."""
        out = []
        for path in reversed(list_sessions(self.root)[-limit:]):
            try:
                import json

                meta = json.loads((path / "meta.json").read_text(encoding="utf-8"))
                if not isinstance(meta, dict):
                    raise ValueError("meta.json is not a JSON object")
            except (OSError, ValueError) as exc:
                out.append({"id": path.name, "readable": False, "error": str(exc)})
                continue
            out.append({"id": path.name, "readable": True,
                        "complete": bool(meta.get("complete")),
                        "samples": (meta.get("counts") or {}).get("samples"),
                        "name": meta.get("name"),
                        "start_time": meta.get("start_time")})
        return out

    def report(self, ids: list[str], source="ui") -> Path:
        """Write the HTML report of sessions ``ids`` (names or unique prefixes of folders in
        the sessions folder, never paths) into the sessions folder; its path."""
        from ..session.report import render_report

        self._authorize(source, "session_report")
        if not ids:
            raise SessionError("no sessions given for the report")
        sessions = [load_session(resolve(i, self.root, inside=True)) for i in ids]
        out = self.root / f"report-{time.strftime('%Y%m%d-%H%M%S')}-{sessions[0].id}.html"
        try:
            out.write_text(render_report(sessions), encoding="utf-8")
        except OSError as exc:
            raise storage_error(exc, self.root, "write the report") from None
        return out

    def close(self) -> None:
        """Stop a running recording (console shutdown: files closed, end marker written)."""
        if self.recorder is not None:
            try:
                self.stop(source="shutdown")
            except SessionError:
                pass


def _existing_parent(path: Path) -> Path:
    """The nearest folder above ``path`` that exists (where its free space is measured)."""
    for p in [path, *path.parents]:
        if p.is_dir():
            return p
    return Path(".")
