"""Exports of a session: CSV (``samples.csv``, ``events.csv``, ``meta.json``) or one HDF5 file.

HDF5 (``<id>.h5``, through pandas/PyTables ``tables``): ``/samples`` and ``/events`` as
tables; the metadata as JSON in the ``meta_json`` attribute of ``/samples`` (units in the
column names and in ``meta["units"]``). Event fields that are not scalars (a parameter's
old/new value) are written as JSON strings in both formats.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd

from .reader import Session
from .recorder import META_FILE, SessionError, jsonable

FORMATS = ("csv", "hdf5")


def _flat_events(events: pd.DataFrame) -> pd.DataFrame:
    ev = events.copy()
    for c in ev.columns:
        if ev[c].dtype == object:
            ev[c] = [v if v is None or isinstance(v, str) else json.dumps(jsonable(v))
                     for v in ev[c]]
    return ev


def export_session(s: Session, fmt: str, out: Path | None = None) -> list[Path]:
    """Write ``s`` as ``fmt`` into ``out`` (default: the session folder); the files written."""
    if fmt not in FORMATS:
        raise SessionError(f"export format {fmt!r}: one of {', '.join(FORMATS)}")
    out = Path(out) if out is not None else s.path
    out.mkdir(parents=True, exist_ok=True)
    samples = s.samples
    events = _flat_events(s.events)
    if fmt == "csv":
        paths = [out / "samples.csv", out / "events.csv"]
        samples.to_csv(paths[0], index=False)
        events.to_csv(paths[1], index=False)
        if out.resolve() != s.path.resolve():
            shutil.copyfile(s.path / META_FILE, out / META_FILE)
            paths.append(out / META_FILE)
        return paths
    try:
        import tables  # noqa: F401
    except ImportError:
        raise SessionError("HDF5 export needs PyTables: pip install tables") from None
    path = out / f"{s.id}.h5"
    samples = samples.astype({"nearest": "str"}) if "nearest" in samples else samples
    with pd.HDFStore(path, mode="w", complevel=5, complib="blosc:lz4") as store:
        store.put("samples", samples, format="table", track_times=False)
        store.put("events", events.astype(str) if len(events) else events, format="fixed",
                  track_times=False)
        store.get_storer("samples").attrs.meta_json = json.dumps(s.meta)
    return [path]
