"""Reading sessions back: ``load_session(path)`` → samples and events as pandas DataFrames.

A session that did not end cleanly (a crash, ``kill -9``, power loss) is read up to what
reached the disk: the sample stream up to its last complete record batch, the events up to
their last complete line. It is then ``complete == False`` and ``truncated == True``, and
``gaps`` says what is missing:

* ``end``: the recording has no end marker (no ``recording_stop`` event, ``meta.json`` not
  completed). ``lost_s`` is a lower bound of the time lost after the last sample: the latest
  of the last event's wall time and the sample file's modification time, minus the last
  sample's wall time (real-time sessions; the data after the last flush is gone, and when
  the process died after that is not recorded anywhere).
* ``dropped``: tick indices missing inside the stream (the recorder's queue overflowed).
* ``damaged``: tick indices missing where a samples batch failed its checksum and was left
  out (``problems`` names the batches).
* ``late``: consecutive samples further apart than 5 periods (real time: the loop missed its
  slots or stalled).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from ..jsonsafe import finite_number
from . import schema as sch
from .recorder import (
    EVENTS_FILE,
    FORMAT,
    FORMAT_VERSION,
    META_FILE,
    SAMPLES_FILE,
    SessionError,
    sessions_dir,
)


def read_samples(path: Path, anatomies=None) -> tuple[pa.Table, dict]:
    """The complete record batches of an Arrow IPC stream file, and what was wrong.

    Returns the table (empty, with the schema of ``anatomies`` when not even the schema
    survived) and ``{"batches", "truncated", "error", "bytes", "ended", "damaged",
    "damaged_rows", "damaged_at_row", "unchecked"}``. A batch whose checksum
    (:func:`schema.batch_checksum`) does not match what was decoded is left out, never read
    as good data: ``damaged`` lists
    its index in the stream (0-based), ``damaged_rows`` counts its rows, ``damaged_at_row``
    the row of the returned table where it would have been; ``unchecked``
    counts the batches that carry no checksum (recordings of format 1 have none).
    """
    info = {"batches": 0, "truncated": False, "error": None, "bytes": 0, "ended": False,
            "damaged": [], "damaged_rows": 0, "damaged_at_row": [], "unchecked": 0}
    batches: list[pa.RecordBatch] = []
    schema = None
    if not path.is_file():
        info["truncated"] = True
        info["error"] = "no sample file"
    else:
        info["bytes"] = path.stat().st_size
        with pa.OSFile(str(path), "rb") as f:
            try:
                reader = pa.ipc.open_stream(f)
                schema = reader.schema
                _check_schema(path, schema)
                index = 0
                while True:
                    try:
                        got = reader.read_next_batch_with_custom_metadata()
                    except StopIteration:
                        info["ended"] = True
                        break
                    if _batch_is_good(got.batch, got.custom_metadata, info):
                        batches.append(got.batch)
                    else:
                        info["damaged"].append(index)
                        info["damaged_rows"] += got.batch.num_rows
                        info["damaged_at_row"].append(sum(b.num_rows for b in batches))
                    index += 1
            except (pa.ArrowInvalid, OSError, EOFError, pa.ArrowException) as exc:
                info["truncated"] = True
                info["error"] = str(exc)
    info["batches"] = len(batches)
    if schema is None:
        schema = sch.schema(anatomies or [])
    table = pa.Table.from_batches(batches, schema=schema)
    return table, info


def _expected_type(name: str):
    """The Arrow type a sample column of this name has (docs/formats.md), None if unknown."""
    base = _BASE_TYPES.get(name)
    if base is not None:
        return base
    if name.startswith("d_") and name.endswith("_mm"):
        return pa.float64()
    if name.startswith("far_"):
        return pa.bool_()
    if name.startswith("damaged_") and name.endswith("_vox"):
        return pa.int32()
    return None


_BASE_TYPES = {c: t for c, t, _, _ in sch.BASE_COLUMNS}


def _check_schema(path: Path, schema: pa.Schema) -> None:
    """Refuse a stream whose schema message gives a known column another type: the batches'
    checksums cover their buffers, not the schema, so a damaged schema (a flipped bit turns
    int64 ticks into float64 denormals, strings into bytes) would read as plausible data."""
    names = schema.names
    if len(set(names)) != len(names):
        raise SessionError(f"{path}: the stream's schema repeats a column name: damaged")
    for col in schema:
        want = _expected_type(col.name)
        if want is not None and not col.type.equals(want):
            raise SessionError(f"{path}: column {col.name!r} is {col.type} in the stream's "
                               f"schema, expected {want}: the schema is damaged")
    for need in ("t_s", "tick"):
        if need not in names:
            raise SessionError(f"{path}: the stream's schema has no {need!r} column: not a "
                               "session's samples, or damaged")


def _batch_is_good(batch: pa.RecordBatch, metadata, info: dict) -> bool:
    """Whether ``batch`` matches the checksum in its custom ``metadata`` (a batch without one
    is counted in ``info["unchecked"]`` and kept: format 1 had none)."""
    key = sch.BATCH_CHECKSUM_KEY.encode()
    stored = None if metadata is None else dict(metadata).get(key)
    if stored is None:
        info["unchecked"] += 1
        return True
    return stored.decode("ascii", "replace") == sch.batch_checksum(batch)


def read_events(path: Path) -> tuple[list[dict], dict]:
    """Every complete JSON line of ``events.jsonl``, and what was wrong."""
    info = {"truncated": False, "bad_lines": 0}
    out: list[dict] = []
    if not path.is_file():
        return out, {"truncated": True, "bad_lines": 0, "error": "no events file"}
    data = path.read_bytes()
    lines = data.split(b"\n")
    if lines and lines[-1] != b"":
        info["truncated"] = True  # a last line without its newline: cut by the crash
    for raw in lines:
        if not raw.strip():
            continue
        try:
            doc = json.loads(raw)  # (bytes: invalid UTF-8 is a ValueError too)
        except ValueError:
            info["bad_lines"] += 1
            continue
        if not isinstance(doc, dict) or not isinstance(doc.get("kind"), str):
            info["bad_lines"] += 1  # a line that is not an event object
            continue
        out.append(doc)
    return out, info


@dataclass
class Session:
    """One recorded session.

    Attributes:
        path: the session folder.
        meta: ``meta.json`` (dict).
        samples: one row per recorded tick (columns with units: ``console.session.schema``),
            plus ``nearest`` (the anatomy name, or None).
        events: one row per event (``seq``, ``kind``, ``t_s``, ``tick``, ``unix_s`` and each
            kind's fields; absent fields NaN/None), in the order written.
        complete: the recording ended cleanly (end marker present).
        truncated: it did not (data after the last flush is lost).
        gaps: what is missing (see the module docstring).
        problems: readable notes on anything damaged.
    """

    path: Path
    meta: dict
    samples: pd.DataFrame
    events: pd.DataFrame
    complete: bool
    truncated: bool
    gaps: list[dict] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def id(self) -> str:
        return self.path.name

    @property
    def anatomies(self) -> list[str]:
        return list(self.meta.get("anatomies", []))

    @property
    def dt_s(self) -> float:
        return float(self.meta.get("dt_s") or 1.0 / float(self.meta.get("rate_hz", 1000.0)))

    def distance(self, name: str) -> pd.Series:
        """The burr-surface distance (mm) to anatomy ``name`` per sample."""
        return self.samples[self._col(name, "distance")]

    def damaged_vox(self, name: str) -> pd.Series:
        return self.samples[self._col(name, "damaged")]

    def _col(self, name: str, what: str) -> str:
        cols = self.meta.get("anatomy_columns", {})
        if name not in cols:
            raise SessionError(f"{self.path}: no anatomy {name!r}; anatomies: "
                               f"{', '.join(self.anatomies)}")
        return cols[name][what]

    def sample_unix_s(self) -> np.ndarray:
        """Wall time of each sample (real-time sessions: start wall time + ``t_s``)."""
        return float(self.meta["start_unix_s"]) + self.samples["t_s"].to_numpy()


def check_meta(meta, meta_path: Path) -> None:
    """SessionError naming the field when ``meta.json`` cannot describe a session: not an
    object, a time step or rate that is not a positive finite number, anatomies that are not
    a list of names, anatomy columns that are not a table."""
    if not isinstance(meta, dict):
        raise SessionError(f"{meta_path}: not a JSON object (a {type(meta).__name__})")
    fmt, version = meta.get("format"), meta.get("format_version")
    if fmt is not None and fmt != FORMAT:
        raise SessionError(f"{meta_path}: format {str(fmt)[:40]!r} is not {FORMAT!r}")
    if version is not None and not (isinstance(version, int) and not isinstance(version, bool)
                                    and 1 <= version <= FORMAT_VERSION):
        raise SessionError(f"{meta_path}: format_version {str(version)[:40]}: this reader "
                           f"reads 1..{FORMAT_VERSION} (a newer console wrote it?)")
    for key in ("dt_s", "rate_hz"):
        v = meta.get(key)
        if v is not None and not ((x := finite_number(v)) is not None and x > 0):
            raise SessionError(f"{meta_path}: {key} {str(v)[:40]} must be a finite number > 0")
    names = meta.get("anatomies", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise SessionError(f"{meta_path}: anatomies must be a list of names")
    cols = meta.get("anatomy_columns", {})
    if not isinstance(cols, dict) or not all(
            isinstance(c, dict) and {"distance", "far", "damaged"} <= set(c)
            for c in cols.values()):
        raise SessionError(f"{meta_path}: anatomy_columns must map each anatomy to its "
                           "distance, far and damaged columns")
    missing = [n for n in names if n not in cols]
    if missing:
        raise SessionError(f"{meta_path}: anatomy_columns lacks {missing}")


def load_session(path) -> Session:
    """Read the session folder ``path`` (see :class:`Session`); SessionError names what is
    wrong when it is not a session at all."""
    path = Path(path)
    if not path.is_dir():
        raise SessionError(f"{path}: no such session folder")
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise SessionError(f"{path}: not a session (no {META_FILE})")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # (invalid UTF-8 and bad JSON are ValueErrors)
        raise SessionError(f"{meta_path}: unreadable ({exc})") from None
    check_meta(meta, meta_path)
    problems: list[str] = []
    anatomies = meta.get("anatomies", [])
    try:
        table, sinfo = read_samples(path / SAMPLES_FILE, anatomies)
        samples = table.to_pandas()  # (decodes the strings: a damaged one fails here)
    except SessionError:
        raise
    except Exception as exc:  # a damaged stream must be refused, never half-read
        raise SessionError(f"{path / SAMPLES_FILE}: unreadable ({exc})") from None
    if sinfo["truncated"]:
        problems.append(f"{SAMPLES_FILE}: read {sinfo['batches']} complete batches; the rest "
                        f"is cut ({sinfo['error']})")
    if sinfo["damaged"]:
        problems.append(f"{SAMPLES_FILE}: {len(sinfo['damaged'])} damaged batch(es) (checksum "
                        f"mismatch: batch {', '.join(map(str, sinfo['damaged']))}); their "
                        f"{sinfo['damaged_rows']} samples are left out")
    version = meta.get("format_version")
    if sinfo["unchecked"] and isinstance(version, int) and version >= 2:
        problems.append(f"{SAMPLES_FILE}: {sinfo['unchecked']} batch(es) without a checksum "
                        f"in a format-{version} recording: they could not be verified")
    if "nearest_index" in samples:
        names = np.array(list(anatomies) + [None], dtype=object)
        idx = samples["nearest_index"].to_numpy().astype(np.int64)
        if len(idx) and int(idx.max()) >= len(anatomies):
            raise SessionError(f"{path / SAMPLES_FILE}: nearest_index {int(idx.max())} but "
                               f"the session has {len(anatomies)} anatomies")
        samples["nearest"] = pd.Series(names[np.where(idx < 0, len(anatomies), idx)],
                                       index=samples.index, dtype=object)
    ev, einfo = read_events(path / EVENTS_FILE)
    if einfo.get("error"):
        problems.append(f"{EVENTS_FILE}: {einfo['error']}")
    if einfo["bad_lines"]:
        problems.append(f"{EVENTS_FILE}: {einfo['bad_lines']} unreadable line(s) skipped")
    events = pd.DataFrame(ev)
    if events.empty:
        events = pd.DataFrame(columns=["seq", "kind", "t_s", "tick", "unix_s"])
    has_stop = bool((events["kind"] == "recording_stop").any())
    reason = str(meta.get("stopped_reason") or "")
    failed = reason.startswith("error")
    if failed:
        problems.append(f"the recorder stopped on an error ({reason[len('error:'):].strip()}):"
                        f" the {meta.get('lost_on_error') or 0} samples it was writing and "
                        "everything after were not recorded")
    # Samples the recorder wrote (meta's count) that the stream no longer holds: a stream
    # cut at a batch boundary, or a last batch damaged, leaves no gap between ticks.
    counted = (meta.get("counts") or {}).get("samples")
    missing = 0
    if isinstance(counted, int) and not isinstance(counted, bool) and has_stop:
        missing = counted - len(samples) - int(sinfo["damaged_rows"])
        if missing > 0:
            problems.append(f"{META_FILE} counts {counted} samples written but "
                            f"{SAMPLES_FILE} holds {len(samples)}"
                            + (f" (+ {sinfo['damaged_rows']} damaged)" if sinfo["damaged_rows"]
                               else "") + f": {missing} are missing")
    cut = bool(sinfo["truncated"]) or missing > 0
    complete = bool(meta.get("complete")) and has_stop and not failed and not cut
    truncated = not complete
    gaps = _gaps(meta, samples, events, complete, path, set(sinfo["damaged_at_row"]))
    if missing > 0:
        gaps.append({"kind": "missing", "samples_missing": int(missing)})
    if truncated and not failed and not cut:
        problems.append("the recording did not end cleanly (no end marker): it was cut "
                        "short, e.g. by a crash")
    return Session(path, meta, samples, events, complete, truncated, gaps, problems)


def _gaps(meta: dict, samples: pd.DataFrame, events: pd.DataFrame, complete: bool,
          path: Path, damaged_at_row: set[int] = frozenset()) -> list[dict]:
    """The gaps of the module docstring; ticks missing where a damaged batch was left out
    (rows ``damaged_at_row``) are kind ``damaged``, not ``dropped``."""
    gaps: list[dict] = []
    dt = float(meta.get("dt_s") or 1e-3)
    if len(samples):
        tick = samples["tick"].to_numpy()
        t = samples["t_s"].to_numpy()
        d = np.diff(tick)
        for j in np.flatnonzero(d > 1):
            gaps.append({"kind": "damaged" if j + 1 in damaged_at_row else "dropped",
                         "t_s": float(t[j + 1]),
                         "after_tick": int(tick[j]), "ticks_missing": int(d[j] - 1)})
        if meta.get("time_base") == "clock":
            dtt = np.diff(t)
            for j in np.flatnonzero(dtt > 5 * dt):
                gaps.append({"kind": "late", "t_s": float(t[j]), "duration_s": float(dtt[j])})
    if not complete:
        last_t = float(samples["t_s"].iloc[-1]) if len(samples) else None
        gap = {"kind": "end", "last_sample_t_s": last_t, "lost_s": None}
        if meta.get("time_base") == "clock" and "start_unix_s" in meta:
            start = float(meta["start_unix_s"])
            last_wall = start + (last_t if last_t is not None else 0.0)
            evidence = [os.stat(p).st_mtime for p in (path / SAMPLES_FILE, path / EVENTS_FILE)
                        if p.is_file()]
            if len(events) and "unix_s" in events:
                evidence.append(float(np.nanmax(events["unix_s"].to_numpy(dtype=float))))
            gap["last_sample_unix_s"] = last_wall
            gap["last_evidence_unix_s"] = max(evidence) if evidence else None
            gap["lost_s"] = max(0.0, max(evidence) - last_wall) if evidence else None
        gaps.append(gap)
    return gaps


# ------------------------------------------------------------------ finding sessions
def list_sessions(root=None) -> list[Path]:
    """The session folders under ``root`` (``sessions_dir`` rules), oldest first."""
    root = sessions_dir(root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / META_FILE).is_file())


#: Longest session id :func:`resolve` looks up (a folder name; the file system's limit).
ID_MAX = 255


def check_session_id(session_id) -> str:
    """``session_id`` if it can only name a folder directly inside the sessions folder: a
    non-empty string of at most :data:`ID_MAX` characters, no NUL or other control
    character, no ``/`` or ``\\``, not ``.`` or ``..``; SessionError giving the reason."""
    if not isinstance(session_id, str) or not session_id:
        raise SessionError(f"session id {session_id!r}: a non-empty folder name")
    if len(session_id) > ID_MAX:
        raise SessionError(f"session id of {len(session_id)} characters: at most {ID_MAX}")
    if any(ord(c) < 32 or c == "\x7f" for c in session_id):
        raise SessionError("session id: control characters (NUL included) are not allowed")
    if "/" in session_id or "\\" in session_id or session_id in (".", ".."):
        raise SessionError(f"session id {session_id!r}: a folder name in the sessions "
                           "folder, not a path")
    return session_id


def resolve(session_id: str, root=None, *, inside: bool = False) -> Path:
    """A session folder from its name, a unique prefix of it, or (``inside`` False, the
    command line) a path to it.

    ``inside`` True (the console's API and panels): only a name or prefix of a folder
    directly inside the sessions folder, checked by :func:`check_session_id`, and the folder
    found must still be inside it once symbolic links are resolved; SessionError otherwise.
    """
    if inside:
        check_session_id(session_id)
    p = Path(session_id)
    if not inside and (p / META_FILE).is_file():
        return p
    base = sessions_dir(root)
    if not base.is_dir():
        raise SessionError(f"{base}: no sessions folder (set --sessions-dir or "
                           f"VFCONSOLE_SESSIONS)")
    if (base / session_id / META_FILE).is_file():
        return _inside(base, base / session_id) if inside else base / session_id
    found = [s for s in list_sessions(base) if s.name.startswith(session_id)]
    if not found:
        names = ", ".join(s.name for s in list_sessions(base)[-10:]) or "none"
        raise SessionError(f"{base}: no session {session_id!r} (recent: {names})")
    if len(found) > 1:
        raise SessionError(f"{base}: {session_id!r} matches {len(found)} sessions: "
                           f"{', '.join(s.name for s in found)}")
    return _inside(base, found[0]) if inside else found[0]


def _inside(base: Path, folder: Path) -> Path:
    """``folder`` if, with symbolic links resolved, it is directly inside ``base``."""
    if folder.resolve().parent != base.resolve():
        raise SessionError(f"{folder.name}: resolves outside the sessions folder {base} "
                           "(a symbolic link): refused")
    return folder



def gaps_in_words(gaps: list[dict]) -> str:
    """The gaps of a session (:func:`load_session`'s ``gaps``) as one sentence for people,
    "" when there are none: dropped ticks in total and where, late stretches and the
    longest, and a recording cut short with what was lost."""
    parts = []
    dropped = [g for g in gaps if g["kind"] == "dropped"]
    if dropped:
        n = sum(g["ticks_missing"] for g in dropped)
        where = ", ".join(f"{g['t_s']:.2f} s" for g in dropped[:3])
        more = f" and {len(dropped) - 3} more places" if len(dropped) > 3 else ""
        parts.append(f"{n} tick(s) dropped in {len(dropped)} place(s) (at {where}{more})")
    damaged = [g for g in gaps if g["kind"] == "damaged"]
    if damaged:
        n = sum(g["ticks_missing"] for g in damaged)
        where = ", ".join(f"{g['t_s']:.2f} s" for g in damaged[:3])
        parts.append(f"{n} tick(s) left out where the file is damaged (before {where})")
    late = [g for g in gaps if g["kind"] == "late"]
    if late:
        worst = max(late, key=lambda g: g["duration_s"])
        parts.append(f"{len(late)} late stretch(es), the longest {worst['duration_s']:.3f} s "
                     f"at {worst['t_s']:.2f} s")
    for g in gaps:
        if g["kind"] == "missing":
            parts.append(f"{g['samples_missing']} sample(s) the recorder wrote are missing "
                         "from the file")
        if g["kind"] == "end":
            lost = g.get("lost_s")
            parts.append("the recording was cut short (no end marker)"
                         + (f", at least {lost:.2f} s lost at the end" if lost else ""))
    return "; ".join(parts)
