"""The sweep report: one self-contained HTML file from a sweep's Parquet rows.

What it computes (docs/surgeons.md, "The sweep report"; only rows without an error):

* **Parameter sets**: the rows with the fixture on, grouped by anatomy source, scope, τ0, τf,
  λ and compliance mode. The fixture-off rows are one more point ("off"), taken once per
  (anatomy, surgeon, seed): without the fixture its parameters change nothing.
* **Pareto front** per anatomy source, structure and surgeon: each set's mean damage to that
  structure (mm³) against its mean drilled volume (mm³); a set is on the front when no other
  set has less or equal damage and more or equal drilled volume, one of them strictly.
* **Each parameter's effect**: for every column that varies (surgeon, fixture on/off, mode,
  scope, τ0, τf, λ), per value: trials, drilled and damage (mean ± sd) and the breach rate.
* **Table II over the population** (the paper's Table II, per anatomy source, surgeon and
  parameter set): damage and drilled volume without and with the fixture, mean ± sd with
  the 95 % interval of the mean (Student t), the breach rate (damage > 0) with its 95 %
  Wilson interval, and the ratio of the mean drilled volumes with / without.
* **The set per structure**: among the sets whose scope covers the structure (``global`` or
  the structure itself), those with no damage to it in ≥ 99 % of their trials; of those the
  one with the most mean drilled volume (ties: the smaller τf, then τ0, then λ). A structure
  no trial came within the largest τf of is reported as not engaged: no parameter acted on
  it, so none is chosen.

The numbers are embedded as JSON (``<script type="application/json" id="sweep-data">``)
for tools; ``write_preset`` turns the chosen sets into a preset file (docs/formats.md).
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from ..control.virtual_fixture import PRESET_SCHEMA, PRESET_SCHEMA_VERSION, PRESETS
from ..session.report import _f, _png, _stylesheet
from ..session.schema import anatomy_slugs

#: The fraction of a set's trials that must leave a structure undamaged for it to be chosen.
NO_DAMAGE_FRACTION = 0.99
SET_KEYS = ("anatomy_source", "param_scope", "tau0_mm", "tauf_mm", "lam", "mode")
EFFECT_COLUMNS = ("surgeon", "vf", "mode", "param_scope", "tau0_mm", "tauf_mm", "lam")
#: What makes two fixture-off rows the same trial (its parameters change nothing then).
OFF_KEYS = ("anatomy_hash", "target", "surgeon", "seed", "seconds", "burr_radius_mm")
REQUIRED = ("trial_key", "anatomy_source", "surgeon", "seed", "vf", "mode", "param_scope",
            "tau0_mm", "tauf_mm", "lam", "drilled_mm3", "damage_mm3", "anatomy_names",
            "error")


# ------------------------------------------------------------------ statistics
def mean_sd_ci(x) -> dict:
    """``{n, mean, sd, lo, hi}``: sample mean, sd (ddof 1) and the 95 % t interval of the
    mean (None where it does not exist: no values, or one)."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return {"n": 0, "mean": None, "sd": None, "lo": None, "hi": None}
    m = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": m, "sd": None, "lo": None, "hi": None}
    sd = float(x.std(ddof=1))
    h = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return {"n": n, "mean": m, "sd": sd, "lo": m - h, "hi": m + h}


def wilson(k: int, n: int) -> dict:
    """``{k, n, rate, lo, hi}``: the proportion k/n and its 95 % Wilson score interval."""
    if n == 0:
        return {"k": 0, "n": 0, "rate": None, "lo": None, "hi": None}
    z = 1.959963984540054
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return {"k": int(k), "n": int(n), "rate": p, "lo": max(0.0, centre - half),
            "hi": min(1.0, centre + half)}


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """For each ``(damage, drilled)``: whether no other point has damage ≤ and drilled ≥,
    one of them strictly (minimise damage, maximise drilled)."""
    out = []
    for i, (d, v) in enumerate(points):
        dominated = any(d2 <= d and v2 >= v and (d2 < d or v2 > v)
                        for j, (d2, v2) in enumerate(points) if j != i)
        out.append(not dominated)
    return out


# ------------------------------------------------------------------ the rows
def load_results(path):
    """The sweep's rows (pandas DataFrame); SweepError naming the file or the column."""
    import pandas as pd

    from .sweep import SweepError

    path = Path(path)
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise SweepError(f"results {path}: not a readable Parquet file ({exc})") from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise SweepError(f"results {path}: missing columns {missing}: not a sweep's results")
    return df


def structures(df) -> dict[str, str]:
    """``{anatomy name: slug}`` over every anatomy source of the rows."""
    out: dict[str, str] = {}
    for names_json in df["anatomy_names"].dropna().unique():
        names = json.loads(names_json)
        out.update(zip(names, anatomy_slugs(names), strict=True))
    return out


def _set_key(r) -> tuple:
    return tuple(r[k] for k in SET_KEYS)


def _set_label(key: tuple) -> str:
    src, scope, t0, tf, la, mode = key
    where = "" if scope == "global" else f" on {scope}"
    return f"τ0 {t0:g} τf {tf:g} λ {la:g}{where} ({mode})"


def analyse(df) -> dict:
    """Every number of the report (see the module docstring), JSON-ready."""
    ok = df[df["error"].isna()]
    names = structures(ok)
    on = ok[ok["vf"]]
    off = ok[~ok["vf"]].drop_duplicates(subset=[c for c in OFF_KEYS if c in ok.columns])
    sets = sorted({_set_key(r) for r in on.to_dict("records")},
                  key=lambda k: tuple(str(x) for x in k))
    max_tauf = float(on["tauf_mm"].max()) if len(on) else 0.0
    doc = {"rows": int(len(df)), "failed": int(df["error"].notna().sum()),
           "ok": int(len(ok)), "structures": names, "sets": [], "pareto": [],
           "effects": {}, "table_ii": [], "best": {}, "versions": sorted(
               {str(v) for v in df.get("version", []) if v is not None})}
    for key in sets:
        rows = on[[_set_key(r) == key for r in on.to_dict("records")]]
        doc["sets"].append({"key": list(key), "label": _set_label(key), "n": int(len(rows))})
    _pareto(doc, ok, on, off, sets, names)
    _effects(doc, ok)
    _table_ii(doc, on, off, sets)
    _best(doc, ok, on, sets, names, max_tauf)
    return doc


def _rows_of(on, key):
    return on[[_set_key(r) == key for r in on.to_dict("records")]]


def _pareto(doc, ok, on, off, sets, names) -> None:
    for src in sorted(ok["anatomy_source"].unique()):
        for surgeon in sorted(ok["surgeon"].unique()):
            for name, slug in names.items():
                col = f"damage_{slug}_mm3"
                if col not in ok.columns:
                    continue
                pts = []
                for key in sets:
                    if key[0] != src:
                        continue
                    rows = _rows_of(on, key)
                    rows = rows[rows["surgeon"] == surgeon]
                    if len(rows) and rows[col].notna().all():
                        pts.append({"set": _set_label(key), "n": int(len(rows)),
                                    "damage_mm3": float(rows[col].mean()),
                                    "drilled_mm3": float(rows["drilled_mm3"].mean())})
                rows = off[(off["anatomy_source"] == src) & (off["surgeon"] == surgeon)]
                if len(rows) and rows[col].notna().all():
                    pts.append({"set": "off", "n": int(len(rows)),
                                "damage_mm3": float(rows[col].mean()),
                                "drilled_mm3": float(rows["drilled_mm3"].mean())})
                if not pts:
                    continue
                front = pareto([(p["damage_mm3"], p["drilled_mm3"]) for p in pts])
                for p, f in zip(pts, front, strict=True):
                    p["front"] = f
                doc["pareto"].append({"anatomy_source": src, "surgeon": surgeon,
                                      "structure": name, "points": pts})


def _effects(doc, ok) -> None:
    for col in EFFECT_COLUMNS:
        values = ok[col].dropna().unique()
        if len(values) < 2:
            continue
        per = []
        for v in sorted(values, key=str):
            rows = ok[ok[col] == v]
            per.append({"value": v.item() if hasattr(v, "item") else v, "n": int(len(rows)),
                        "drilled_mm3": mean_sd_ci(rows["drilled_mm3"]),
                        "damage_mm3": mean_sd_ci(rows["damage_mm3"]),
                        "breach": wilson(int((rows["damage_mm3"] > 0).sum()), len(rows))})
        doc["effects"][col] = per


def _table_ii(doc, on, off, sets) -> None:
    for key in sets:
        rows_on = _rows_of(on, key)
        for surgeon in sorted(rows_on["surgeon"].unique()):
            w = rows_on[rows_on["surgeon"] == surgeon]
            wo = off[(off["anatomy_source"] == key[0]) & (off["surgeon"] == surgeon)]
            d_on, d_off = mean_sd_ci(w["drilled_mm3"]), mean_sd_ci(wo["drilled_mm3"])
            ratio = (d_on["mean"] / d_off["mean"]
                     if d_on["mean"] is not None and d_off["mean"] else None)
            doc["table_ii"].append({
                "anatomy_source": key[0], "surgeon": surgeon, "set": _set_label(key),
                "key": list(key),
                "damage_without_mm3": mean_sd_ci(wo["damage_mm3"]),
                "damage_with_mm3": mean_sd_ci(w["damage_mm3"]),
                "drilled_without_mm3": d_off, "drilled_with_mm3": d_on,
                "breach_without": wilson(int((wo["damage_mm3"] > 0).sum()), len(wo)),
                "breach_with": wilson(int((w["damage_mm3"] > 0).sum()), len(w)),
                "drilled_ratio": ratio})


def _best(doc, ok, on, sets, names, max_tauf) -> None:
    for name, slug in names.items():
        dcol, mcol = f"damage_{slug}_mm3", f"min_distance_{slug}_mm"
        if dcol not in ok.columns:
            continue
        with_name = ok[ok["anatomy_names"].map(lambda s, n=name: n in json.loads(s))]
        engaged = bool(len(with_name)) and bool((with_name[mcol] < max_tauf).any())
        entry = {"engaged": engaged, "candidates": [], "chosen": None}
        for key in sets:
            if key[1] not in ("global", name):
                continue
            rows = _rows_of(on, key)
            rows = rows[rows[dcol].notna()]
            if not len(rows):
                continue
            frac = float((rows[dcol] == 0).mean())
            entry["candidates"].append({
                "key": list(key), "set": _set_label(key), "n": int(len(rows)),
                "no_damage_fraction": frac, "drilled_mm3": float(rows["drilled_mm3"].mean()),
                "qualifies": frac >= NO_DAMAGE_FRACTION})
        good = [c for c in entry["candidates"] if c["qualifies"]]
        if engaged and good:
            best = max(good, key=lambda c: (c["drilled_mm3"], -c["key"][3], -c["key"][2],
                                            -c["key"][4]))
            entry["chosen"] = {"tau0_mm": best["key"][2], "tauf_mm": best["key"][3],
                               "lam": best["key"][4], "set": best["set"], "n": best["n"],
                               "no_damage_fraction": best["no_damage_fraction"],
                               "drilled_mm3": best["drilled_mm3"]}
        doc["best"][name] = entry


# ------------------------------------------------------------------ the preset
def preset_doc(doc: dict, name: str, default: str | None) -> dict:
    """The chosen set per structure as a preset file's document (docs/formats.md)."""
    chosen = {n: {k: e["chosen"][k] for k in ("tau0_mm", "tauf_mm", "lam")}
              for n, e in doc["best"].items() if e["chosen"] is not None}
    out = {"schema": PRESET_SCHEMA, "schema_version": PRESET_SCHEMA_VERSION, "name": name,
           "anatomies": chosen,
           "provenance": {"rule": f"no damage in >= {NO_DAMAGE_FRACTION:.0%} of the set's "
                                  "trials, then the most mean drilled volume",
                          "rows": doc["rows"], "ok": doc["ok"]}}
    if default is not None:
        out["default"] = default
    return out


def write_preset(doc: dict, path) -> dict:
    """Write :func:`preset_doc` to ``path`` (named after the file), and read it back
    through the loader (a preset that would not load is never left behind)."""
    from ..control.virtual_fixture import load_preset_file

    path = Path(path)
    presets = doc.get("presets", [])
    default = presets[0] if len(presets) == 1 and presets[0] in PRESETS else None
    out = preset_doc(doc, f"sweep-{path.stem}", default)
    if not out["anatomies"] and default is None:
        from .sweep import SweepError

        raise SweepError("export-preset: no structure has a parameter set with no damage in "
                         f">= {NO_DAMAGE_FRACTION:.0%} of its trials, and no built-in "
                         "default: nothing to write")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(out, indent=2) + "\n")
    try:
        load_preset_file(tmp)
    except ValueError:
        tmp.unlink()
        raise
    tmp.replace(path)
    return out


# ------------------------------------------------------------------ HTML
def _ms(s: dict, nd: int = 2) -> str:
    """``mean ± sd [lo, hi]``."""
    if s["mean"] is None:
        return "–"
    txt = f"{s['mean']:.{nd}f}"
    if s["sd"] is not None:
        txt += f" ± {s['sd']:.{nd}f} [{s['lo']:.{nd}f}, {s['hi']:.{nd}f}]"
    return txt


def _rate(w: dict) -> str:
    if w["rate"] is None:
        return "–"
    return f"{w['k']}/{w['n']} = {w['rate']:.0%} [{w['lo']:.0%}, {w['hi']:.0%}]"


def _pareto_figure(p: dict) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.6, 3.4))
    ax = fig.add_subplot()
    pts = p["points"]
    for q in pts:
        ax.scatter(q["drilled_mm3"], q["damage_mm3"], s=28,
                   color="#c0392b" if q["set"] == "off" else
                   ("#1f6f8b" if q["front"] else "0.6"), zorder=3)
    front = sorted((q for q in pts if q["front"]), key=lambda q: q["drilled_mm3"])
    if len(front) > 1:
        ax.plot([q["drilled_mm3"] for q in front], [q["damage_mm3"] for q in front],
                color="#1f6f8b", lw=1)
    ax.set_xlabel("mean drilled volume (mm³)")
    ax.set_ylabel(f"mean damage, {p['structure']} (mm³)")
    ax.set_title(f"{p['surgeon']} — {p['structure']}", fontsize=9)
    ax.grid(alpha=0.3)
    return _png(fig)


def render(doc: dict, results: str) -> str:
    """The HTML report of :func:`analyse`'s ``doc``."""
    t2 = "".join(
        f"<tr><td class=l>{html.escape(r['surgeon'])}</td><td class=l>{html.escape(r['set'])}"
        f"</td><td>{_ms(r['damage_without_mm3'])}</td><td>{_ms(r['damage_with_mm3'])}</td>"
        f"<td>{_ms(r['drilled_without_mm3'])}</td><td>{_ms(r['drilled_with_mm3'])}</td>"
        f"<td>{_rate(r['breach_without'])}</td><td>{_rate(r['breach_with'])}</td>"
        f"<td>{_f(r['drilled_ratio'], 2)}</td></tr>" for r in doc["table_ii"])
    best = []
    for name, e in doc["best"].items():
        c = e["chosen"]
        if not e["engaged"]:
            what = "not engaged: no trial came within the largest τf of it"
        elif c is None:
            what = f"no set with no damage in ≥ {NO_DAMAGE_FRACTION:.0%} of its trials"
        else:
            what = (f"{html.escape(c['set'])}: {c['no_damage_fraction']:.1%} of {c['n']} "
                    f"trials undamaged, drilled {c['drilled_mm3']:.2f} mm³")
        cands = "".join(
            f"<tr><td class=l>{html.escape(k['set'])}</td><td>{k['n']}</td>"
            f"<td>{k['no_damage_fraction']:.1%}</td><td>{k['drilled_mm3']:.2f}</td>"
            f"<td>{'yes' if k['qualifies'] else 'no'}</td></tr>" for k in e["candidates"])
        best.append(f"<h3>{html.escape(name)}</h3><p>{what}</p><table class=best><tr>"
                    f"<th>set</th><th>trials</th><th>undamaged</th><th>drilled mm³</th>"
                    f"<th>≥ {NO_DAMAGE_FRACTION:.0%}</th></tr>{cands}</table>")
    effects = []
    for col, per in doc["effects"].items():
        rows = "".join(
            f"<tr><td class=l>{html.escape(str(v['value']))}</td><td>{v['n']}</td>"
            f"<td>{_ms(v['drilled_mm3'])}</td><td>{_ms(v['damage_mm3'])}</td>"
            f"<td>{_rate(v['breach'])}</td></tr>" for v in per)
        effects.append(f"<h3>{html.escape(col)}</h3><table class=effect><tr><th>value</th>"
                       f"<th>trials</th><th>drilled mm³</th><th>damage mm³</th>"
                       f"<th>breach</th></tr>{rows}</table>")
    figs = "".join(f'<figure><img alt="pareto {html.escape(p["surgeon"])} '
                   f'{html.escape(p["structure"])}" src="data:image/png;base64,'
                   f'{_pareto_figure(p)}"></figure>' for p in doc["pareto"])
    data = json.dumps(doc, default=_json_default).replace("</", "<\\/")
    versions = ", ".join(doc["versions"]) or "–"
    return f"""<!doctype html>
<html lang=en><head><meta charset=utf-8>
<title>vfconsole sweep report: {html.escape(results)}</title>
<style>{_stylesheet()}{_CSS}</style></head>
<body>
<header><h1>vfconsole sweep report</h1></header>
<p class=muted>{html.escape(results)}: {doc['rows']} rows, {doc['failed']} failed (left out
of every number); software {html.escape(versions)}. Means ± sd [95 % interval of the mean];
breach rates k/n [95 % Wilson interval]; damage is the critical-anatomy volume the burr
removed, over all critical structures unless a structure is named.</p>
<h2>Table II over the population</h2>
<table class=table-ii>
<tr><th rowspan=2>surgeon</th><th rowspan=2>fixture set</th><th colspan=2>damage (mm³)</th>
<th colspan=2>drilled volume (mm³)</th><th colspan=2>breach</th><th rowspan=2>drilled
w/ ÷ w/o</th></tr>
<tr><th>w/o fixture</th><th>w/ fixture</th><th>w/o fixture</th><th>w/ fixture</th>
<th>w/o</th><th>w/</th></tr>
{t2}
</table>
<h2>The parameter set per structure</h2>
<p>No damage to the structure in ≥ {NO_DAMAGE_FRACTION:.0%} of the set's trials, then the most
mean drilled volume.</p>
{''.join(best)}
<h2>Damage versus drilled volume (Pareto front)</h2>
<p>Each point a fixture set (blue: on the front; grey: dominated; red: fixture off).</p>
{figs}
<h2>Each parameter's effect</h2>
{''.join(effects) or '<p>no parameter varies</p>'}
<script type="application/json" id="sweep-data">{data}</script>
</body></html>
"""


_CSS = """
body { max-width: 70rem; }
table { border-collapse: collapse; margin: .5rem 0 1rem; font-size: .85rem; }
th, td { border: 1px solid #d0d5d8; padding: .2rem .45rem; text-align: right; }
td.l, th:first-child { text-align: left; }
figure { display: inline-block; margin: .3rem; }
img { max-width: 100%; }
"""


def _json_default(o):
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    raise TypeError(type(o).__name__)


def write_report(results, out) -> dict:
    """Read ``results``, write the HTML report to ``out``; the numbers (:func:`analyse`)."""
    df = load_results(results)
    doc = analyse(df)
    doc["presets"] = sorted({str(p) for p in df["preset"].dropna().unique()}) \
        if "preset" in df.columns else []
    out = Path(out)
    out.write_text(render(doc, str(results)))
    return doc
