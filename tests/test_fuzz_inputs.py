"""Fuzzing the inputs people hand the console (hypothesis): 3D Slicer markups and
segmentation headers, distance-field folders, session folders and API payloads. Each mutated
input ends in a clear error of the module's own kind (naming the file or field) or in a
correct result — never another exception, a 500, or a change that was refused and still
applied. Bounded: a few seconds each (≤ 60 s in all).
"""

from __future__ import annotations

import json
import shutil

import pytest
from api_helpers import operator_client
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console.calibration.markups import MarkupsError, read_markups
from console.cli import main
from console.session import SessionError, load_session
from console.surface import Console

FUZZ = settings(max_examples=80, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def _mutate(data: bytes, draw_ops) -> bytes:
    """Apply (kind, position, byte) edits: flip, delete, insert, truncate."""
    b = bytearray(data)
    for kind, pos, val in draw_ops:
        if not b:
            break
        i = pos % len(b)
        if kind == "flip":
            b[i] ^= val or 1
        elif kind == "delete":
            del b[i]
        elif kind == "insert":
            b.insert(i, val)
        else:
            del b[i:]
    return bytes(b)


OPS = st.lists(st.tuples(st.sampled_from(["flip", "delete", "insert", "truncate"]),
                         st.integers(0, 1 << 20), st.integers(0, 255)), min_size=1, max_size=6)


# --------------------------------------------------------------------------- markups
@pytest.fixture(scope="module")
def markup_files(shared_data):
    files = sorted((shared_data / "slicer" / "markups").rglob("*"))
    files = [f for f in files if f.suffix in (".fcsv", ".json")]
    assert files, "no markups in the shared data"
    return files


@FUZZ
@given(pick=st.integers(0, 100), ops=OPS)
def test_mutated_markups_read_or_refuse_clearly(markup_files, tmp_path_factory, pick, ops):
    src = markup_files[pick % len(markup_files)]
    path = tmp_path_factory.mktemp("mk") / src.name
    path.write_bytes(_mutate(src.read_bytes(), ops))
    try:
        m = read_markups(path, allow_empty=True)
    except MarkupsError as exc:
        assert str(path) in str(exc) or path.name in str(exc), exc
        return
    import numpy as np

    assert np.all(np.isfinite(m.positions_lps))  # a result is a real geometry, never NaN


# --------------------------------------------------------------------------- sessions
@pytest.fixture(scope="module")
def good_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("sess")
    assert main(["trial", "--fast", "--seconds", "0.3", "--record", "--sessions-dir",
                 str(root), "--name", "fuzz"]) == 0
    return next(root.iterdir())


@FUZZ
@given(which=st.sampled_from(["meta.json", "events.jsonl", "samples.arrows"]), ops=OPS)
def test_mutated_sessions_load_or_refuse_clearly(good_session, tmp_path_factory, which, ops):
    d = tmp_path_factory.mktemp("s") / good_session.name
    shutil.copytree(good_session, d)
    f = d / which
    f.write_bytes(_mutate(f.read_bytes(), ops))
    try:
        s = load_session(d)
    except SessionError as exc:
        assert str(d) in str(exc), exc
        return
    # Loaded: what it read is self-consistent, and damage is reported, not hidden.
    assert len(s.samples) == 0 or s.samples["tick"].is_monotonic_increasing
    assert isinstance(s.problems, list)


# --------------------------------------------------------------------------- API payloads
@pytest.fixture(scope="module")
def api(phantom, tmp_path_factory):
    seg, fields = phantom
    console = Console(seg, fields, sessions_dir=tmp_path_factory.mktemp("api-sessions"))
    # The parameters are the operator's to change; hundreds of examples read faster than the
    # read limit allows a client.
    client = operator_client(console, reads=None)
    yield console, client
    console.stop()


JSONS = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6)
    | st.sampled_from([10 ** 400, -10 ** 400])  # JSON integers too large for a float
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["vf_on", "mode", "burr_radius_mm", "drill_on", "gains", "anatomies",
                         "preset", "Bony Labyrinth", "tau0_mm", "tauf_mm", "lam", "enabled",
                         "translation_gain", "damping", "p_image_mm", "name", "ids", "x"]),
        inner, max_size=4),
    max_leaves=12)


@FUZZ
@given(doc=JSONS)
def test_fuzzed_parameter_documents_are_applied_whole_or_refused_whole(api, doc):
    console, client = api
    console.loop.tick()  # (the last example's accepted change applied first)
    before = client.get("/api/params").json()
    r = client.put("/api/params", content=json.dumps(doc),  # (json=None sends no body)
                   headers={"content-type": "application/json"})
    assert r.status_code in (200, 422), (r.status_code, r.text)
    if r.status_code == 422:
        console.loop.tick()
        assert client.get("/api/params").json() == before  # refused: nothing changed
        assert r.json()["detail"]  # says why (a message, or FastAPI's list for no body)


@FUZZ
@given(route=st.sampled_from(["/api/hand", "/api/session/note", "/api/sessions/report",
                              "/api/calibration/retry", "/api/calibration/restart"]),
       doc=JSONS)
def test_fuzzed_command_bodies_never_break_the_api(api, route, doc):
    _, client = api
    r = client.post(route, content=json.dumps(doc), headers={"content-type":
                                                             "application/json"})
    assert r.status_code < 500, (route, doc, r.status_code, r.text)


# --------------------------------------------------------------------------- anatomy
@pytest.fixture(scope="module")
def seg_files(shared_data):
    files = sorted(f for f in (shared_data / "slicer" / "seg").rglob("*.seg.nrrd")
                   if f.stat().st_size < 3_000_000)
    assert files, "no small .seg.nrrd files in the shared data"
    return files


def _header_end(raw: bytes) -> int:
    """Bytes of an NRRD header (up to and with its blank line)."""
    i = raw.find(b"\n\n")
    return len(raw) if i < 0 else i + 2


@FUZZ
@given(pick=st.integers(0, 100), ops=OPS)
def test_mutated_segmentation_headers_load_or_refuse_clearly(seg_files, tmp_path_factory,
                                                            pick, ops):
    import numpy as np

    from console.anatomy.segmentation import SegmentationError
    from console.anatomy.sources import load_source

    src = seg_files[pick % len(seg_files)]
    raw = src.read_bytes()
    end = _header_end(raw)
    path = tmp_path_factory.mktemp("seg") / src.name
    path.write_bytes(_mutate(raw[:end], ops) + raw[end:])  # the header only: keys and values
    try:
        seg = load_source(path)
    except SegmentationError as exc:
        assert path.name in str(exc), exc
        return
    T = np.asarray(seg.T_image_ijk)
    assert np.all(np.isfinite(T)) and abs(np.linalg.det(T[:3, :3])) > 0  # a real geometry


@pytest.fixture(scope="module")
def field_folder(tmp_path_factory):
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import build_sdf

    return build_sdf(make_phantom(1.0), margin_mm=3.0, progress=False).save(
        tmp_path_factory.mktemp("sdf") / "f")


@FUZZ
@given(which=st.sampled_from(["sdf.json", "bricks.npy", "data.npy"]), ops=OPS)
def test_mutated_field_folders_load_or_refuse_clearly(field_folder, tmp_path_factory, which,
                                                      ops):
    import numpy as np

    from console.anatomy.sdf import SDFError, SDFSet

    folder = tmp_path_factory.mktemp("sdfm") / "f"
    shutil.copytree(field_folder, folder)
    (folder / which).write_bytes(_mutate((folder / which).read_bytes(), ops))
    try:
        fields = SDFSet.load(folder)
    except SDFError as exc:
        assert str(folder) in str(exc), exc
        return
    q = fields.query(np.zeros(3), 1.0)  # a folder that loads answers (and never crashes)
    assert q.distance_mm.shape == (len(fields.names),)
