"""Sweep specs and the grid (console/app/sweep.py), without Ray: TOML and the quick form
give the same trials; bad specs are refused naming the field; the results file resumes."""

from __future__ import annotations

import json

import pytest

from console.app import sweep
from console.app.sweep import ResultsFile, SweepError, expand, load_spec, quick_spec

ANAT = [{"source": "phantom", "hash": "h",
         "names": ["Bony Labyrinth", "Facial Nerve", "Sigmoid Sinus"]}]


def write(tmp_path, text: str):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_quick_form_and_toml_give_the_same_grid(tmp_path):
    q = quick_spec("phantom", "novice,expert", "0.5,1", "4", "1,2", "on,off", 3,
                   str(tmp_path / "r.parquet"))
    t = load_spec(write(tmp_path, """
out = "r.parquet"
surgeons = ["novice", "expert"]
vf = [true, false]
seeds = 3
[params]
tau0_mm = [0.5, 1]
tauf_mm = [4]
lam = [1, 2]
"""))
    assert q == t
    jobs = expand(q, ANAT)
    assert len(jobs) == 2 * 4 * 2 * 3  # surgeons × (τ0 × τf × λ) × vf × seeds
    assert len({j["trial_key"] for j in jobs}) == len(jobs)
    for j in jobs:  # a global set gives every anatomy the same τ0/τf/λ
        assert all(f[1:] == [j["tau0_mm"], j["tauf_mm"], j["lam"]] for f in j["fixtures"])


def test_per_structure_and_random_sets(tmp_path):
    s = load_spec(write(tmp_path, """
out = "r.parquet"
preset = "temporal_bone"
[[params]]
scope = "Facial Nerve"
tau0_mm = [0.25]
tauf_mm = [3.0]
lam = [1.5]
[[params]]
random = 5
random_seed = 4
tau0_mm = [0.25, 1.5]
tauf_mm = [3.0, 6.0]
lam = [0.5, 3.0]
"""))
    assert len(s.params) == 6
    jobs = [j for j in expand(s, ANAT) if j["param_scope"] == "Facial Nerve"]
    fx = {f[0]: f[1:] for f in jobs[0]["fixtures"]}
    assert fx["Facial Nerve"] == [0.25, 3.0, 1.5]
    assert fx["Bony Labyrinth"] == [0.5, 4.0, 2.0]  # the spec's preset for the others
    rand = [p for p in s.params if p.scope == "global"]
    assert all(0.25 <= p.tau0_mm < p.tauf_mm <= 6.0 and 0.5 <= p.lam <= 3.0 for p in rand)
    again = load_spec(tmp_path / "s.toml")
    assert again.params == s.params  # seeded: the same samples


@pytest.mark.parametrize("text, match", [
    ('out = "r.parquet"\nsurgeon = ["novice"]', "unknown keys"),
    ('surgeons = ["novice"]', "out"),
    ('out = "r.parquet"\nsurgeons = ["intern"]', "surgeon 'intern'"),
    ('out = "r.parquet"\nmodes = ["soft"]', "mode 'soft'"),
    ('out = "r.parquet"\nseeds = [-1]', "seed -1"),
    ('out = "r.parquet"\n[params]\ntau0_mm = [2]\ntauf_mm = [1]\nlam = [1]', "tauf_mm"),
    ('out = "r.parquet"\n[params]\ntau0_mm = [1]\ntauf_mm = [4]', "needs tau0_mm"),
    ('out = "r.parquet"\npreset = "granite"', "unknown fixture preset"),
    ('out = "r.parquet"\nvf = []', "vf is empty"),
    ("out = ", "s.toml"),
])
def test_bad_specs_are_refused_naming_the_field(tmp_path, text, match):
    with pytest.raises(SweepError, match=match):
        load_spec(write(tmp_path, text))


def test_a_scope_or_target_the_anatomy_lacks_is_refused(tmp_path):
    s = load_spec(write(tmp_path, 'out = "r.parquet"\n[params]\nscope = "Cochlea"\n'
                                  "tau0_mm = [1]\ntauf_mm = [4]\nlam = [1]"))
    with pytest.raises(SweepError, match="scope 'Cochlea'"):
        expand(s, ANAT)
    s = load_spec(write(tmp_path, 'out = "r.parquet"\ntarget = "Cochlea"'))
    with pytest.raises(SweepError, match="target 'Cochlea'"):
        expand(s, ANAT)


@pytest.mark.parametrize("args, match", [
    (("phantom", "novice", "1", "4", "1", "maybe", 1), "--vf"),
    (("phantom", "novice", "1,,2", "4", "1", "on", 1), "--tau0"),
    (("phantom", "novice", "a", "4", "1", "on", 1), "--tau0"),
    (("phantom", "novice", "1", "4", "1", "on", 0), "--seeds"),
])
def test_bad_quick_options_are_refused(tmp_path, args, match):
    with pytest.raises(SweepError, match=match):
        quick_spec(*args, out=str(tmp_path / "r.parquet"))


def test_results_file_resumes_and_retries_failed_rows(tmp_path):
    path = tmp_path / "r.parquet"
    f = ResultsFile(path)
    f.add({"trial_key": "a", "drilled_mm3": 1.0, "error": None})
    f.add({"trial_key": "b", "drilled_mm3": None, "error": "WorkerCrashedError: died"})
    f.flush(force=True)
    g = ResultsFile(path)
    assert g.finished() == {"a"}
    assert g.drop_failed() == 1 and [r["trial_key"] for r in g.rows] == ["a"]
    g.add({"trial_key": "b", "drilled_mm3": 2.0, "error": None, "extra": "new column"})
    g.flush(force=True)
    rows = ResultsFile(path).rows
    assert [(r["trial_key"], r["drilled_mm3"], r["extra"]) for r in rows] == \
        [("a", 1.0, None), ("b", 2.0, "new column")]
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic rewrite left nothing behind


def test_unreadable_results_are_refused(tmp_path):
    path = tmp_path / "r.parquet"
    path.write_text("not parquet")
    with pytest.raises(SweepError, match="not a readable Parquet file"):
        ResultsFile(path)


def test_describe_error_names_the_trials_own_exception():
    class Wrapped(Exception):
        def __init__(self, cause):
            super().__init__("wrapper text")
            self.cause = cause

    assert sweep.describe_error(Wrapped(ValueError("bad seed"))) == "ValueError: bad seed"
    assert sweep.describe_error(RuntimeError("worker died\nmore")) == \
        "RuntimeError: worker died"
    assert json.dumps(sweep.failed_row({"fixtures": [["A", 1, 4, 1]], "anatomy": 0,
                                        "seed": 1}, "x"))
