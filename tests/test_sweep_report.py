"""The sweep report (console/app/sweep_report.py) and preset files (virtual_fixture.py).

The report is run on rows made here with known values, and every number it embeds is
recomputed in this file with plain pandas/numpy/scipy (not the module's functions). The
exported preset goes through the loader, ``vfconsole trial --preset FILE``, and the
console's preset list.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from console.app import sweep_report
from console.app.trial import TrialSpec, trial_fixtures
from console.cli import main
from console.control import virtual_fixture as vf
from console.control.virtual_fixture import FixtureParams

NAMES = ["Bony Labyrinth", "Facial Nerve"]
SETS = [(0.5, 4.0, 1.0), (1.0, 4.0, 1.0), (1.0, 4.0, 2.0)]


def synthetic_rows() -> pd.DataFrame:
    """2 surgeons × 3 sets × fixture on/off × 10 seeds, the fixture-off trials repeated per
    set as the grid's product makes them. Set 1 (τ0 0.5) never damages the labyrinth and
    drills most; set 2 damages it in 1 of 10 trials per surgeon; set 3 never, drills less.
    The facial nerve is never approached (min distance 9 mm > τf)."""
    rng = np.random.default_rng(1)
    rows = []
    off = {(s, n): (rng.uniform(40, 60), rng.uniform(0, 2) * (rng.uniform() < 0.6))
           for s in ("novice", "expert") for n in range(10)}
    for s in ("novice", "expert"):
        for k, (t0, tf, la) in enumerate(SETS):
            for on in (True, False):
                for n in range(10):
                    if on:
                        drilled = rng.uniform(30, 40) + (5.0 if k == 0 else 0.0) - 3.0 * k
                        dmg = 0.5 if (k == 1 and n == 3) else 0.0
                    else:
                        drilled, dmg = off[(s, n)]
                    rows.append({
                        "trial_key": f"{s}{k}{on}{n}", "anatomy_source": "phantom",
                        "anatomy_hash": "h", "anatomy_names": json.dumps(NAMES),
                        "target": "Bony Labyrinth", "surgeon": s, "seed": n, "vf": on,
                        "mode": "paper", "param_scope": "global", "tau0_mm": t0,
                        "tauf_mm": tf, "lam": la, "preset": "dental_stone", "seconds": None,
                        "burr_radius_mm": 1.0, "drilled_mm3": float(drilled),
                        "damage_mm3": float(dmg), "damage_bony_labyrinth_mm3": float(dmg),
                        "damage_facial_nerve_mm3": 0.0,
                        "min_distance_bony_labyrinth_mm": -0.5 if dmg else 0.9,
                        "min_distance_facial_nerve_mm": 9.0, "error": None,
                        "version": "0.1.0"})
    rows.append({**rows[0], "trial_key": "failed", "error": "RuntimeError: x",
                 "drilled_mm3": None, "damage_mm3": None})
    return pd.DataFrame(rows)


@pytest.fixture()
def report(tmp_path):
    df = synthetic_rows()
    path = tmp_path / "r.parquet"
    df.to_parquet(path)
    out = tmp_path / "r.html"
    sweep_report.write_report(path, out)
    text = out.read_text()
    data = json.loads(re.search(r'id="sweep-data">(.*?)</script>', text, re.S).group(1))
    return df, data, text, path


def _ci(x):
    x = np.asarray(x, float)
    m, sd = x.mean(), x.std(ddof=1)
    h = stats.t.ppf(0.975, len(x) - 1) * sd / math.sqrt(len(x))
    return m, sd, m - h, m + h


def _wilson(k, n):
    z = stats.norm.ppf(0.975)
    p = k / n
    c = (p + z ** 2 / (2 * n)) / (1 + z ** 2 / n)
    h = z / (1 + z ** 2 / n) * math.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2))
    return p, max(0.0, c - h), min(1.0, c + h)


def test_table_ii_recomputed(report):
    df, data, text, _ = report
    ok = df[df.error.isna()]
    assert data["rows"] == len(df) and data["failed"] == 1
    assert len(data["table_ii"]) == 2 * len(SETS)
    for r in data["table_ii"]:
        t0, la = r["key"][2], r["key"][4]
        on = ok[ok.vf & (ok.surgeon == r["surgeon"]) & (ok.tau0_mm == t0) & (ok.lam == la)]
        off = ok[~ok.vf & (ok.surgeon == r["surgeon"])].drop_duplicates("seed")
        assert len(on) == 10 and len(off) == 10  # fixture-off trials counted once
        for key, rows in (("drilled_with_mm3", on), ("drilled_without_mm3", off)):
            m, sd, lo, hi = _ci(rows.drilled_mm3)
            got = r[key]
            assert (got["n"], got["mean"], got["sd"]) == (10, pytest.approx(m),
                                                           pytest.approx(sd))
            assert (got["lo"], got["hi"]) == (pytest.approx(lo), pytest.approx(hi))
        for key, rows in (("breach_with", on), ("breach_without", off)):
            k = int((rows.damage_mm3 > 0).sum())
            p, lo, hi = _wilson(k, 10)
            assert r[key]["k"] == k and r[key]["rate"] == pytest.approx(p)
            assert (r[key]["lo"], r[key]["hi"]) == (pytest.approx(lo), pytest.approx(hi))
        assert r["drilled_ratio"] == pytest.approx(on.drilled_mm3.mean()
                                                   / off.drilled_mm3.mean())
    assert "Table II over the population" in text and "<img" in text


def test_best_set_per_structure_recomputed(report):
    df, data, _, _ = report
    on = df[df.error.isna() & df.vf]
    g = on.groupby(["tau0_mm", "tauf_mm", "lam"])
    frac = g.damage_bony_labyrinth_mm3.apply(lambda x: (x == 0).mean())
    drilled = g.drilled_mm3.mean()
    good = drilled[frac >= 0.99]
    expect = good.idxmax()
    assert expect == SETS[0]  # the synthetic rows were made so
    chosen = data["best"]["Bony Labyrinth"]["chosen"]
    assert (chosen["tau0_mm"], chosen["tauf_mm"], chosen["lam"]) == expect
    assert chosen["drilled_mm3"] == pytest.approx(drilled[expect])
    cands = {tuple(c["key"][2:5]): c for c in data["best"]["Bony Labyrinth"]["candidates"]}
    assert cands[SETS[1]]["no_damage_fraction"] == pytest.approx(0.9)
    assert not cands[SETS[1]]["qualifies"]
    nerve = data["best"]["Facial Nerve"]
    assert not nerve["engaged"] and nerve["chosen"] is None  # never within τf


def test_pareto_front_recomputed(report):
    df, data, _, _ = report
    ok = df[df.error.isna()]
    for p in data["pareto"]:
        slug = {"Bony Labyrinth": "bony_labyrinth", "Facial Nerve": "facial_nerve"}[
            p["structure"]]
        rows = ok[ok.surgeon == p["surgeon"]]
        pts = []
        for t0, _, la in SETS:
            s = rows[rows.vf & (rows.tau0_mm == t0) & (rows.lam == la)]
            pts.append((s[f"damage_{slug}_mm3"].mean(), s.drilled_mm3.mean()))
        s = rows[~rows.vf].drop_duplicates("seed")
        pts.append((s[f"damage_{slug}_mm3"].mean(), s.drilled_mm3.mean()))
        front = [not any(d2 <= d and v2 >= v and (d2, v2) != (d, v) for d2, v2 in pts)
                 for d, v in pts]
        got = [(q["damage_mm3"], q["drilled_mm3"]) for q in p["points"]]
        assert got == [pytest.approx(x) for x in pts]
        assert [q["front"] for q in p["points"]] == front


def test_effects_recomputed(report):
    df, data, _, _ = report
    ok = df[df.error.isna()]
    assert set(data["effects"]) == {"surgeon", "vf", "tau0_mm", "lam"}  # what varies
    for v in data["effects"]["lam"]:
        rows = ok[ok.lam == v["value"]]
        assert v["n"] == len(rows)
        assert v["drilled_mm3"]["mean"] == pytest.approx(rows.drilled_mm3.mean())
        assert v["breach"]["k"] == int((rows.damage_mm3 > 0).sum())


# ------------------------------------------------------------------ presets
def test_export_preset_loads_and_trial_uses_it(report, tmp_path, capsys):
    _, data, _, path = report
    target = tmp_path / "best.json"
    assert main(["sweep", "report", str(path), "--out", str(tmp_path / "x.html"),
                 "--export-preset", str(target)]) == 0
    p = vf.load_preset_file(target)
    assert p.anatomies == {"Bony Labyrinth": FixtureParams(*SETS[0])}
    assert p.default == vf.preset("dental_stone")  # the sweep's preset, for the rest
    name = vf.resolve_preset(str(target))
    assert name in vf.preset_names()
    per = trial_fixtures(NAMES + ["Sigmoid Sinus"], TrialSpec(preset=name))
    assert per == (FixtureParams(*SETS[0]), vf.preset("dental_stone"),
                   vf.preset("dental_stone"))
    capsys.readouterr()
    assert main(["trial", "--preset", str(target), "--seconds", "0.2", "--fast",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ticks"] == 200


@pytest.mark.parametrize("doc, match", [
    ({"schema": "x"}, "schema must be"),
    ({"schema_version": 2}, "schema_version"),
    ({"name": "dental_stone"}, "built-in"),
    ({"anatomies": {"A": {"tau0_mm": 2.0, "tauf_mm": 1.0, "lam": 1.0}}},
     r"anatomies\['A'\].*tauf_mm"),
    ({"anatomies": {"A": {"tau0_mm": 1.0, "tauf_mm": 9.0, "lam": 1.0}}}, "TAU_F_MAX_MM"),
    ({"anatomies": {"A": {"tau0_mm": 1.0, "lam": 1.0}}}, "exactly tau0_mm, tauf_mm and lam"),
    ({"anatomies": {}, "default": None}, "needs anatomies or a default"),
    ({"default": "nope"}, "unknown fixture preset"),
])
def test_bad_preset_files_are_refused_naming_the_field(tmp_path, doc, match):
    base = {"schema": "vfconsole.preset", "schema_version": 1, "name": "p",
            "anatomies": {"A": {"tau0_mm": 1.0, "tauf_mm": 4.0, "lam": 1.0}}}
    path = tmp_path / "p.json"
    path.write_text(json.dumps({**base, **doc}))
    with pytest.raises(ValueError, match=match) as info:
        vf.load_preset_file(path)
    assert str(path) in str(info.value)


def test_preset_file_must_cover_every_anatomy_it_is_used_with(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"schema": "vfconsole.preset", "schema_version": 1,
                                "name": "cover", "anatomies": {
                                    "Facial Nerve": {"tau0_mm": 0.5, "tauf_mm": 3.0,
                                                     "lam": 2.0}}}))
    p = vf.load_preset_file(path)
    with pytest.raises(ValueError, match="no parameters for anatomy 'Bony Labyrinth'"):
        p.for_anatomies(["Bony Labyrinth", "Facial Nerve"])
    with pytest.raises(ValueError, match=r"\['Facial Nerve'\] are not among"):
        p.for_anatomies(["Bony Labyrinth"])


def test_console_lists_and_applies_a_file_preset(phantom, tmp_path):
    """``run --preset FILE``: the console starts with the file's values per anatomy, its
    preset list shows the file's preset by name, and the API applies it by that name."""
    from console.surface import Console, ConsoleOptions
    from console.ui import ConsoleUI, open_server

    seg, fields = phantom
    path = tmp_path / "lab.json"
    path.write_text(json.dumps({"schema": "vfconsole.preset", "schema_version": 1,
                                "name": "lab-tuned", "default": "temporal_bone",
                                "anatomies": {"Facial Nerve": {"tau0_mm": 0.25,
                                                               "tauf_mm": 3.0,
                                                               "lam": 1.5}}}))
    name = vf.resolve_preset(str(path))
    c = Console(seg, fields, ConsoleOptions(preset=name))
    per = dict(zip(fields.names, c.params.current.fixture, strict=True))
    assert per["Facial Nerve"] == FixtureParams(0.25, 3.0, 1.5)
    assert per["Bony Labyrinth"] == vf.preset("temporal_bone")
    c.apply_preset("dental_stone", "api")
    c.loop.tick()
    assert c.params.current.fixture[fields.index("Facial Nerve")] == vf.preset("dental_stone")
    doc = c.apply_preset(name, "api")
    assert doc["preset"] == name and doc["anatomies"]["Facial Nerve"]["tau0_mm"] == 0.25
    srv = open_server("127.0.0.1", 0)
    try:
        ui = ConsoleUI(srv, c)
        try:
            assert name in ui.panels.preset.options
            assert ui.panels.preset.value == name
        finally:
            ui.close()
    finally:
        srv.stop()
