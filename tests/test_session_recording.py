"""Session recording: every field round-trips, a cut stream reads up to its last complete
batch, a full queue is counted (never silent), a full disk stops the recording cleanly."""

from __future__ import annotations

import json
import time
from collections import namedtuple

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.control.params import LiveParams, ParamEvent
from console.control.safety import SafetyEvent
from console.loop import Snapshot
from console.session import Recorder, SessionError, load_session, resolve
from console.session import schema as sch
from console.session.reader import gaps_in_words, read_samples

NAMES = ("Bony Labyrinth", "Facial Nerve", "Sigmoid Sinus")
T0 = 100.0


class FakeLoop:
    """What the recorder uses of a ControlLoop: events, tick_index, sink."""

    def __init__(self):
        self.events: list = []
        self.tick_index = 0
        self.sink = None
        self.sink_errors = 0

    def emit(self, snap):
        self.tick_index = snap.tick
        if self.sink is not None:
            self.sink(snap)


def snapshots(n: int, seed: int = 0, first_tick: int = 1):
    """``n`` snapshots with random values in every field (NaN, None and flags included)."""
    rng = np.random.default_rng(seed)
    p_on = LiveParams.from_preset(NAMES, burr_radius_mm=1.5, drill_on=True)
    p_off = LiveParams.from_preset(NAMES, vf_on=False, burr_radius_mm=2.0)
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.normal(size=3) * 100
        dist = rng.normal(size=3) * 5
        if k % 97 == 5:
            dist[:] = np.nan
        w_raw = rng.normal(size=6)
        w_raw.setflags(write=False)
        removed = (rng.integers(0, 50, 4) if k % 3 == 0 else None)
        out.append(Snapshot(
            t_s=T0 + k * 1e-3 + rng.uniform(0, 1e-4), tick=first_tick + k,
            lateness_ms=float(rng.uniform(0, 0.5)),
            state=("ENABLED", "PAUSED")[k % 7 == 3], hold=bool(k % 5 == 0),
            T_robot_ee=T, p_image_tip=rng.normal(size=3), f_hand=rng.normal(size=3),
            f_sdf=rng.normal(size=3), f_c=rng.normal(size=3), distances_mm=dist,
            directions_image=rng.normal(size=(3, 3)), far=rng.random(3) < 0.3,
            nearest=(None if k % 11 == 0 else NAMES[k % 3]),
            faults=(("force_invalid: NaN",) if k % 13 == 0 else ()),
            safety=("active", "fault", "idle")[k % 3],
            conditions=(("estop", "pose_invalid") if k % 17 == 0 else ()),
            pose_age_ms=float(rng.uniform(0, 2)),
            force_age_ms=(np.nan if k % 19 == 0 else float(rng.uniform(0, 2))),
            w_raw_ee=w_raw, w_comp_ee=rng.normal(size=6), drill_on=bool(k % 2),
            removed=removed, enable=bool(k % 4 != 0), estop=bool(k % 29 == 0),
            params=(p_on if k < n // 2 else p_off)))
    return out


def expected_columns(snaps, t0=T0):
    """The columns the recorder must write for ``snaps`` (computed independently)."""
    A = len(NAMES)
    cols = {"t_s": [s.t_s - t0 for s in snaps], "tick": [s.tick for s in snaps],
            "lateness_ms": [s.lateness_ms for s in snaps]}
    for r in range(3):
        for c in range(3):
            cols[f"R_robot_ee_{r}{c}"] = [s.T_robot_ee[r, c] for s in snaps]
    for i, a in enumerate("xyz"):
        cols[f"p_robot_ee_{a}_mm"] = [s.T_robot_ee[i, 3] for s in snaps]
        cols[f"p_image_tip_{a}_mm"] = [s.p_image_tip[i] for s in snaps]
        cols[f"f_raw_ee_{a}_n"] = [s.w_raw_ee[i] for s in snaps]
        cols[f"m_raw_ee_{a}_nmm"] = [s.w_raw_ee[3 + i] for s in snaps]
        cols[f"f_comp_ee_{a}_n"] = [s.w_comp_ee[i] for s in snaps]
        cols[f"m_comp_ee_{a}_nmm"] = [s.w_comp_ee[3 + i] for s in snaps]
        cols[f"f_hand_robot_{a}_n"] = [s.f_hand[i] for s in snaps]
        cols[f"f_sdf_robot_{a}_n"] = [s.f_sdf[i] for s in snaps]
        cols[f"f_c_robot_{a}_n"] = [s.f_c[i] for s in snaps]
    cols["nearest_index"] = [-1 if s.nearest is None else NAMES.index(s.nearest)
                             for s in snaps]
    cols["nearest"] = [s.nearest for s in snaps]
    cols["robot_state"] = [s.state for s in snaps]
    cols["safety"] = [s.safety for s in snaps]
    cols["hold"] = [s.hold for s in snaps]
    cols["conditions"] = [",".join(s.conditions) for s in snaps]
    cols["faults"] = ["; ".join(s.faults) for s in snaps]
    cols["enable"] = [s.enable for s in snaps]
    cols["estop"] = [s.estop for s in snaps]
    cols["vf_on"] = [s.params.vf_on for s in snaps]
    cols["drill_on"] = [s.drill_on for s in snaps]
    cols["burr_radius_mm"] = [s.params.burr_radius_mm for s in snaps]
    cols["pose_age_ms"] = [s.pose_age_ms for s in snaps]
    cols["force_age_ms"] = [s.force_age_ms for s in snaps]
    rem = [s.removed if s.removed is not None else np.zeros(A + 1, int) for s in snaps]
    cols["removed_bone_vox"] = [r[0] for r in rem]
    for k, slug in enumerate(sch.anatomy_slugs(NAMES)):
        cols[f"d_{slug}_mm"] = [s.distances_mm[k] for s in snaps]
        cols[f"far_{slug}"] = [bool(s.far[k]) for s in snaps]
        cols[f"damaged_{slug}_vox"] = [r[k + 1] for r in rem]
    return cols


def recorder(tmp_path, **kw):
    kw.setdefault("clock", lambda: T0)
    return Recorder(tmp_path / "sessions", kw.pop("name", "test"), NAMES, 1000.0,
                    meta={"notes": "round trip", "subject": "synthetic"}, **kw)


def test_every_field_round_trips(tmp_path):
    loop = FakeLoop()
    rec = recorder(tmp_path, flush_s=0.05)
    folder = rec.start(loop)
    snaps = snapshots(1200)
    for k, s in enumerate(snaps):
        if k == 400:
            loop.events.append(ParamEvent(T0 + 0.4, "fixture",
                                          {"Facial Nerve": (1.0, 4.0, 1.0)},
                                          {"Facial Nerve": (0.5, 3.0, 2.0)}, "api"))
            loop.events.append(SafetyEvent(T0 + 0.4, "fault", None, "force_invalid",
                                           "force sample is not finite"))
        loop.emit(s)
        if k % 300 == 299:
            time.sleep(0.12)  # several batches
    assert rec.event("note", text="burr changed", by="operator")
    meta = rec.stop()
    assert meta["complete"] and meta["counts"]["samples"] == 1200
    assert meta["counts"]["batches"] >= 3
    assert loop.sink is None  # detached

    s = load_session(folder)
    assert s.complete and not s.truncated and s.gaps == [] and s.problems == []
    df = s.samples
    exp = expected_columns(snaps)
    assert set(df.columns) == set(exp)
    assert len(df) == 1200
    for c, v in exp.items():
        got = df[c].to_numpy()
        if c in ("nearest",) or df[c].dtype == object:
            assert list(got) == list(v), c
        else:
            np.testing.assert_array_equal(got, np.asarray(v, dtype=got.dtype), err_msg=c)
    # Units: in the column names and in the metadata (and the Arrow schema).
    assert s.meta["units"]["d_bony_labyrinth_mm"] == "mm"
    assert s.meta["units"]["f_raw_ee_x_n"] == "N"
    assert s.meta["anatomy_columns"]["Facial Nerve"]["distance"] == "d_facial_nerve_mm"
    np.testing.assert_array_equal(s.distance("Facial Nerve"), exp["d_facial_nerve_mm"])
    table, _ = read_samples(folder / "samples.arrows")
    units = json.loads(table.schema.metadata[b"vfconsole"])["units"]
    assert units["m_comp_ee_z_nmm"] == "N*mm"
    # Events: loop events with their tick, edges seen in the samples, the API's note.
    ev = s.events
    kinds = list(ev["kind"])
    assert kinds[0] == "recording_start" and kinds[-1] == "recording_stop"
    param = ev[ev["kind"] == "param"].iloc[0]
    assert param["name"] == "fixture" and param["source"] == "api"
    assert param["old"] == {"Facial Nerve": [1.0, 4.0, 1.0]}
    assert param["new"] == {"Facial Nerve": [0.5, 3.0, 2.0]}
    assert param["tick"] == snaps[400].tick
    assert param["t_s"] == pytest.approx(0.4)
    fault = ev[ev["kind"] == "fault"].iloc[0]
    assert fault["new"] == "force_invalid" and "not finite" in fault["message"]
    note = ev[ev["kind"] == "note"].iloc[0]
    assert note["text"] == "burr changed" and note["by"] == "operator"
    n_state = sum(a.state != b.state for a, b in zip(snaps, snaps[1:], strict=False))
    n_estop = sum(a.estop != b.estop for a, b in zip(snaps, snaps[1:], strict=False))
    assert kinds.count("robot_state") == n_state
    assert kinds.count("estop") == n_estop
    assert list(ev["seq"]) == list(range(len(ev)))
    # The folder is YYYYmmdd-HHMMSS-<name>, found by a prefix.
    assert folder.name[8] == "-" and folder.name.endswith("-test")
    assert resolve(folder.name[:10], tmp_path / "sessions") == folder


def record_in_batches(tmp_path, seed: int, n: int = 600, per_batch: int = 150):
    """The folder of a recording of ``n`` snapshots in at least ``n / per_batch`` batches
    (after each ``per_batch`` snapshots it waits until the recorder has written them)."""
    loop = FakeLoop()
    rec = recorder(tmp_path, flush_s=0.05)
    folder = rec.start(loop)
    for k, s in enumerate(snapshots(n, seed=seed)):
        loop.emit(s)
        if k % per_batch == per_batch - 1:
            deadline = time.monotonic() + 60
            while rec.samples < k + 1 and time.monotonic() < deadline:
                time.sleep(0.01)
    rec.stop()
    return folder


def test_stream_cut_anywhere_reads_up_to_the_last_complete_batch(tmp_path):
    folder = record_in_batches(tmp_path, seed=1)
    data = (folder / "samples.arrows").read_bytes()
    full, info = read_samples(folder / "samples.arrows")
    assert info["ended"] and not info["truncated"] and full.num_rows == 600
    # Batch boundaries: the cumulative row counts of the complete batches.
    reader = pa.ipc.open_stream(pa.BufferReader(data))
    bounds = {0}
    total = 0
    for b in reader:
        total += b.num_rows
        bounds.add(total)
    assert len(bounds) >= 4
    cut = tmp_path / "cut.arrows"
    previous = 0
    offsets = sorted(set(range(0, len(data), max(1, len(data) // 120)))
                     | {len(data) - 8, len(data) - 1})
    for off in offsets:
        cut.write_bytes(data[:off])
        t, inf = read_samples(cut, NAMES)
        assert t.num_rows in bounds, off
        assert t.num_rows >= previous
        if t.num_rows != previous:  # (pandas: NaN equals NaN in the same place)
            assert t.to_pandas().equals(full.slice(0, t.num_rows).to_pandas()), off
        previous = t.num_rows
        if off < len(data):
            assert inf["truncated"] or t.num_rows == 600
    # Each batch reads back exactly from the byte that completes it (binary search).
    def rows_at(off):
        cut.write_bytes(data[:off])
        return read_samples(cut, NAMES)[0].num_rows

    for bound in sorted(bounds)[1:3]:
        lo, hi = 0, len(data)
        while lo < hi:
            mid = (lo + hi) // 2
            if rows_at(mid) >= bound:
                hi = mid
            else:
                lo = mid + 1
        assert rows_at(lo) == bound and rows_at(lo - 1) < bound
    # Without its end-of-stream marker (killed after the last flush) nothing is lost.
    cut.write_bytes(data[:-8])
    assert read_samples(cut)[0].num_rows == 600


def test_a_flipped_byte_is_a_damaged_batch_never_good_data(tmp_path):
    """Every batch carries its checksum: a byte flipped anywhere in the sample stream leaves
    out its batch (or cuts the stream there); no row read back differs from what was
    recorded, and the session says which batch was damaged and where ticks are missing."""
    folder = record_in_batches(tmp_path, seed=3)
    path = folder / "samples.arrows"
    data = path.read_bytes()
    full, info = read_samples(path)
    assert info["unchecked"] == 0 and info["damaged"] == [] and info["batches"] >= 4
    good = full.to_pandas().set_index("tick")
    schema_end = len(full.schema.serialize())  # (a flip there is the schema's, no batch's)
    rng = np.random.default_rng(0)
    damaged_seen = 0
    for off in sorted(rng.integers(schema_end, len(data) - 8, 120)):
        bad = bytearray(data)
        bad[off] ^= 0x10
        path.write_bytes(bytes(bad))
        t, inf = read_samples(path, NAMES)
        got = t.to_pandas().set_index("tick")
        # (pandas: NaN equals NaN in the same place)
        assert got.equals(good.loc[got.index]), off  # never a changed row
        if inf["damaged"]:
            damaged_seen += 1
            assert t.num_rows == 600 - inf["damaged_rows"] and not inf["truncated"]
    assert damaged_seen > 10  # the checksum, not the decoder, caught most flips
    # A whole session: its problems name the batch, its gaps say where ticks are missing.
    n_batches = info["batches"]
    for off in sorted(rng.integers(schema_end, len(data) - 8, 400)):
        bad = bytearray(data)
        bad[off] ^= 0x01
        path.write_bytes(bytes(bad))
        damaged = read_samples(path, NAMES)[1]["damaged"]
        if damaged and 0 < damaged[0] < n_batches - 1:  # (inside: ticks on both sides)
            break
    else:
        pytest.fail("no flip inside the stream that a checksum catches")
    session = load_session(folder)
    assert any(f"damaged batch(es) (checksum mismatch: batch {damaged[0]})" in p
               for p in session.problems), session.problems
    (gap,) = [g for g in session.gaps if g["kind"] == "damaged"]
    assert gap["ticks_missing"] == full.to_batches()[damaged[0]].num_rows
    assert "where the file is damaged" in gaps_in_words(session.gaps)


def test_queue_overflow_is_counted_reported_and_a_gap(tmp_path):
    loop = FakeLoop()
    rec = recorder(tmp_path, queue_size=100, flush_s=0.5)
    folder = rec.start(loop)
    for s in snapshots(1000, seed=2):
        loop.emit(s)  # the recorder thread is asleep: the queue fills after 100
    meta = rec.stop()
    assert rec.dropped == 900
    assert meta["overflow"]["dropped"] == 900
    assert meta["counts"]["samples"] == 100
    s = load_session(folder)
    ov = s.events[s.events["kind"] == "overflow"]
    assert int(ov["dropped_total"].iloc[-1]) == 900
    stop = s.events[s.events["kind"] == "recording_stop"].iloc[0]
    assert stop["dropped"] == 900
    # The next recorded tick after a drop shows up as a gap in the stream.
    rec2 = recorder(tmp_path, queue_size=100, flush_s=0.05, name="gap")
    folder2 = rec2.start(loop := FakeLoop())
    snaps = snapshots(300, seed=3)
    for s_ in snaps[:100]:
        loop.emit(s_)
    for s_ in snaps[100:150]:
        loop.emit(s_)  # dropped: the queue holds 100 until the thread wakes
    time.sleep(0.2)
    for s_ in snaps[150:250]:
        loop.emit(s_)
    meta2 = rec2.stop()
    s2 = load_session(folder2)
    dropped = [g for g in s2.gaps if g["kind"] == "dropped"]
    assert sum(g["ticks_missing"] for g in dropped) == meta2["overflow"]["dropped"] == 50
    assert meta2["gaps"][0]["ticks_missing"] == 50


Usage = namedtuple("Usage", "total used free")


def test_disk_low_warns_then_stops_cleanly(tmp_path):
    free = [10_000_000]

    def disk_usage(path):
        assert str(path).startswith(str(tmp_path))
        return Usage(100_000_000, 100_000_000 - free[0], free[0])

    loop = FakeLoop()
    rec = recorder(tmp_path, flush_s=0.02, disk_usage=disk_usage, disk_warn_bytes=1_000_000,
                   disk_stop_bytes=200_000, disk_check_s=0.01)
    folder = rec.start(loop)
    snaps = snapshots(900, seed=4)
    for s in snaps[:300]:
        loop.emit(s)
    time.sleep(0.1)
    free[0] = 900_000  # below the warning level
    for s in snaps[300:600]:
        loop.emit(s)
    time.sleep(0.1)
    assert rec.recording
    free[0] = 100_000  # below the stop level: the recorder ends by itself
    deadline = time.monotonic() + 5
    while rec.recording and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not rec.recording and rec.stopped_reason == "disk_low"
    assert loop.sink is None  # detached: the loop runs on without it
    for s in snaps[600:]:
        loop.emit(s)  # nothing happens
    assert rec.event("note", text="after the stop") is False
    rec.stop()  # idempotent
    s = load_session(folder)
    assert s.complete and s.meta["stopped_reason"] == "disk_low"
    kinds = list(s.events["kind"])
    assert kinds.count("disk_low") == 1 and kinds.count("disk_stop") == 1
    assert kinds.index("disk_low") < kinds.index("disk_stop") < kinds.index("recording_stop")
    assert len(s.samples) == 600  # everything queued before the stop was written
    # A disk already below the stop level: refused at start, naming the folder.
    with pytest.raises(SessionError, match="MB free"):
        recorder(tmp_path, disk_usage=disk_usage, disk_warn_bytes=1_000_000,
                 disk_stop_bytes=200_000).start(FakeLoop())


def test_reader_errors_name_the_folder(tmp_path):
    root = tmp_path / "sessions"
    with pytest.raises(SessionError, match="no sessions folder"):
        resolve("x", root)
    (root / "20260101-000000-a").mkdir(parents=True)
    with pytest.raises(SessionError, match="not a session"):
        load_session(root / "20260101-000000-a")
    for name in ("20260101-000001-a", "20260101-000002-b"):
        (root / name).mkdir()
        (root / name / "meta.json").write_text("{}")
    with pytest.raises(SessionError, match="matches 2 sessions"):
        resolve("20260101", root)
    with pytest.raises(SessionError, match="no session 'zzz'"):
        resolve("zzz", root)
    assert resolve("20260101-000002", root).name == "20260101-000002-b"
    (root / "20260101-000001-a" / "meta.json").write_text("{not json")
    with pytest.raises(SessionError, match="unreadable"):
        load_session(root / "20260101-000001-a")


def test_a_session_of_another_format_or_a_wrong_nearest_index_is_refused(tmp_path):
    """meta.json of another format, or of a newer format version than this reader knows,
    is refused naming the field; a nearest_index beyond the session's anatomies is refused
    naming the file (it raised IndexError)."""
    folder = record_in_batches(tmp_path, seed=6, n=300)
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    for key, value, match in (("format", "other-thing", r"format 'other-thing' is not"),
                              ("format_version", 99, r"format_version 99: this reader reads"),
                              ("format_version", "2", r"format_version 2: this reader")):
        meta_path.write_text(json.dumps({**meta, key: value}))
        with pytest.raises(SessionError, match=match):
            load_session(folder)
    meta_path.write_text(json.dumps(meta))
    load_session(folder)
    table, _ = read_samples(folder / "samples.arrows")
    i = table.schema.get_field_index("nearest_index")
    idx = table.column(i).to_numpy().copy()
    idx[3] = len(NAMES) + 4
    bad = table.set_column(i, table.schema.field(i), pa.array(idx, table.schema.field(i).type))
    with pa.OSFile(str(folder / "samples.arrows"), "wb") as f, \
            pa.ipc.new_stream(f, bad.schema) as w:
        w.write_table(bad)
    with pytest.raises(SessionError, match=rf"samples\.arrows: nearest_index {len(NAMES) + 4}"):
        load_session(folder)


def test_sink_errors_never_reach_the_loop(phantom):
    from console.rigs import sim_rig

    seg, fields = phantom
    params = LiveParams.from_preset(fields.names, drill_on=True)
    rig = sim_rig(seg, fields, params, np.array([0.0, 0.0, 10.0]))
    calls = []

    def bad_sink(snap):
        calls.append(snap)
        raise RuntimeError("disk on fire")

    rig.loop.sink = bad_sink
    for _ in range(5):
        rig.loop.tick()
    assert len(calls) == 5 and rig.loop.sink_errors == 5
    snap = calls[-1]
    assert snap.w_raw_ee.shape == (6,) and snap.w_comp_ee.shape == (6,)
    assert snap.params is rig.params.current and snap.drill_on


@settings(max_examples=200, deadline=None)
@given(names=st.lists(st.text(alphabet="Nn ervé2_-1", min_size=1, max_size=8), min_size=1,
                      max_size=8, unique=True))
def test_anatomy_columns_never_collide(names):
    """Distinct anatomy names always get distinct columns (``Nerve``, ``Nerve 2`` and
    ``nerve`` gave two ``d_nerve_2_mm`` columns, one anatomy's distances lost), and names
    without a collision keep their plain slugs."""
    slugs = sch.anatomy_slugs(names)
    assert len(set(slugs)) == len(slugs)
    cols = [c for c, *_ in sch.columns(names)]
    assert len(set(cols)) == len(cols)
    sch.schema(names)
    for n, s in zip(names, slugs, strict=True):
        if [sch.slug(m) for m in names].count(sch.slug(n)) == 1:
            assert s == sch.slug(n)
    assert sch.anatomy_slugs(["Nerve", "Nerve 2", "nerve"]) == ["nerve", "nerve_2", "nerve_2_1"]


def _batch_bounds(data: bytes) -> list[int]:
    """Byte offsets just past each complete batch message of an Arrow IPC stream."""
    buf = pa.BufferReader(data)
    reader = pa.ipc.open_stream(buf)
    out = []
    for _ in reader:
        out.append(buf.tell())
    return out


def test_a_clean_session_that_lost_samples_is_not_called_complete(tmp_path):
    """A recording that closed cleanly but whose stream no longer holds every sample meta
    counts (cut at a batch boundary: no tick gap shows it; or cut inside a batch) is
    incomplete, says how many samples are missing, and the HTML report says so."""
    from console.session.report import render_report

    folder = record_in_batches(tmp_path, seed=3)
    s = load_session(folder)
    assert s.complete and not s.problems and s.gaps == []
    data = (folder / "samples.arrows").read_bytes()
    bounds = _batch_bounds(data)
    assert len(bounds) >= 3
    for cut_at in (bounds[1], bounds[1] + 40):  # at a batch boundary, inside the next batch
        (folder / "samples.arrows").write_bytes(data[:cut_at])
        s = load_session(folder)
        assert not s.complete and s.truncated
        missing = 600 - len(s.samples)
        assert missing > 0
        assert any(f"counts 600 samples written but samples.arrows holds {len(s.samples)}"
                   in p and f"{missing} are missing" in p for p in s.problems), s.problems
        assert {"kind": "missing", "samples_missing": missing} in s.gaps
        assert f"{missing} are missing" in render_report([s], with_figures=False)
        assert f"{missing} sample(s) the recorder wrote are missing" in gaps_in_words(s.gaps)


def test_a_recorder_that_fails_does_not_write_complete(tmp_path, monkeypatch):
    """A write that fails (e.g. the disk full) ends the record: meta says it is not complete
    and how many samples the failed batch held; the reader reports the error, the loop is
    never affected."""
    loop = FakeLoop()
    rec = recorder(tmp_path, flush_s=0.05)
    folder = rec.start(loop)
    real = rec._write_batch
    calls = []

    def failing(batch):
        calls.append(batch.num_rows)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real(batch)

    monkeypatch.setattr(rec, "_write_batch", failing)
    for k, s in enumerate(snapshots(600, seed=4)):
        loop.emit(s)
        if k % 150 == 149:
            deadline = time.monotonic() + 60
            while len(calls) < (k + 1) // 150 and rec.stopped_reason is None \
                    and time.monotonic() < deadline:
                time.sleep(0.01)
    meta = rec.stop()
    assert meta["complete"] is False and meta["stopped_reason"].startswith("error")
    assert meta["lost_on_error"] == calls[1] > 0
    s = load_session(folder)
    assert not s.complete and len(s.samples) == calls[0]
    assert any("recorder stopped on an error (" in p and "No space left" in p
               and f"the {calls[1]} samples it was writing" in p for p in s.problems), s.problems


@pytest.mark.parametrize("column, to", [("tick", pa.float64()), ("removed_bone_vox", pa.float64()),
                                        ("robot_state", pa.binary()),
                                        ("damaged_bony_labyrinth_vox", pa.int64())])
def test_a_stream_whose_schema_is_damaged_is_refused(tmp_path, column, to):
    """The batches' checksums cover their buffers, not the schema message: a schema that
    gives a known column another type (a flipped bit: int64 ticks read as float64
    denormals, strings as bytes) is refused naming the column, never read as data."""
    folder = record_in_batches(tmp_path, seed=5)
    table, _ = read_samples(folder / "samples.arrows")
    i = table.schema.get_field_index(column)
    bad = table.set_column(i, pa.field(column, to), table.column(i).cast(to))
    with pa.OSFile(str(folder / "samples.arrows"), "wb") as f, \
            pa.ipc.new_stream(f, bad.schema) as w:
        w.write_table(bad)
    with pytest.raises(SessionError, match=rf"samples\.arrows: column '{column}' is .* "
                                           r"expected .*: the schema is damaged"):
        load_session(folder)
