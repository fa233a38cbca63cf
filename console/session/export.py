"""Exports of a session: CSV (``samples.csv``, ``events.csv``, ``meta.json``) or one HDF5 file.

HDF5 (``<id>.h5``, through pandas/PyTables ``tables``): ``/samples`` and ``/events`` as
tables; the metadata as JSON in the ``meta_json`` attribute of ``/samples`` (units in the
column names and in ``meta["units"]``). Event fields that are not scalars (a parameter's
old/new value) are written as JSON strings in both formats.
"""

from __future__ import annotations

import json
import math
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
    if "nearest" in samples:  # "" where no anatomy is nearest (never the text "None")
        samples = samples.assign(nearest=samples["nearest"].map(_text))
    with pd.HDFStore(path, mode="w", complevel=5, complib="blosc:lz4") as store:
        store.put("samples", samples, format="table", track_times=False)
        store.put("events", _hdf_events(events), format="fixed", track_times=False)
        store.get_storer("samples").attrs.meta_json = json.dumps(s.meta)
    return [path]


def _text(v) -> str:
    """A cell of a text column for HDF5: "" for a missing value (None or NaN), else str."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, dict | list | tuple):
        return json.dumps(jsonable(v))
    return str(v)


def _hdf_events(events: pd.DataFrame) -> pd.DataFrame:
    """The events for HDF5's fixed format: numeric columns stay numbers (NaN where an event
    has none), every other column text ("" where missing, never "None" or "nan")."""
    out = events.copy()
    for c in out.columns:
        if out[c].dtype == object:
            nums = pd.to_numeric(out[c], errors="coerce")
            present = out[c].map(lambda v: v is not None and not (isinstance(v, float)
                                                                  and math.isnan(v)))
            if (nums.notna() == present).all() and not out[c].map(
                    lambda v: isinstance(v, bool | str)).any():
                out[c] = nums.astype(float)
            else:
                out[c] = out[c].map(_text)
    return out
