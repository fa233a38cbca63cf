"""Trial metrics from a recorded session, and the self-contained HTML report.

The metrics are recomputed from the samples alone, the way ``drilling.metrics.TrialMetrics``
counts them during the trial (so the two agree; a test checks it):

* duration: the span of the time column plus one tick (dropped ticks do not shorten it);
  drilled volume and damage per anatomy: the per-tick voxel counts × the voxel volume
  (``meta.anatomy.voxel_volume_mm3``);
* minimum distance per anatomy: the smallest finite burr-surface distance;
* time within τ0 / τf per anatomy: ``dt`` × ticks with ``d < τ0`` / ``d < τf``, with the
  thresholds in force at each tick (``meta.params`` at start, then each ``fixture`` change
  from the parameter events, from the tick it was applied);
* force statistics of ``|F_H|``, ``|F_SDF|``, ``|F_C|`` (N): mean, p95, max.

The report (one HTML file, images embedded as base64 PNG, the console stylesheet inlined,
viewable offline) has per trial these numbers, the parameter timeline and three figures
(distance and force over time with τ0/τf and the parameter changes marked; the burr path
projected on the axial and coronal planes, coloured by the distance to the nearest anatomy,
with drilled and damaging ticks and each anatomy's closest approach marked), and across the
trials a comparison in the form of the paper's Table II (per subject; damage without and with
the fixture; drilled volume without and with), from which a trial with a latched fault is
left out and counted apart: its fixture was holding, not guiding, when the fault came. The
numbers are also embedded as JSON, in ``<script type="application/json" id="report-data">``,
for tools.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from importlib import resources

import numpy as np

from .reader import Session, gaps_in_words
from .recorder import jsonable


# ------------------------------------------------------------------ metrics
def thresholds_per_tick(s: Session) -> tuple[np.ndarray, np.ndarray]:
    """(n, A) τ0 and τf (mm) in force at each sample, from the params and their events."""
    names = s.anatomies
    n, A = len(s.samples), len(names)
    start = s.meta.get("params", {}).get("anatomies", {})
    tau0 = np.empty((n, A))
    tauf = np.empty((n, A))
    cur0 = np.array([start.get(a, {}).get("tau0_mm", np.nan) for a in names], float)
    curf = np.array([start.get(a, {}).get("tauf_mm", np.nan) for a in names], float)
    changes = []
    ev = s.events
    if len(ev) and "name" in ev:
        sel = ev[(ev["kind"] == "param") & (ev["name"] == "fixture")]
        changes = [(int(r.tick), r.new) for r in sel.itertuples()]
    ticks = s.samples["tick"].to_numpy() if n else np.zeros(0, int)
    pos = 0
    for tick, new in sorted(changes, key=lambda c: c[0]) + [(None, None)]:
        end = n if tick is None else int(np.searchsorted(ticks, tick, side="left"))
        tau0[pos:end] = cur0
        tauf[pos:end] = curf
        pos = max(pos, end)
        if new:
            for k, a in enumerate(names):
                if a in new:
                    cur0[k], curf[k] = float(new[a][0]), float(new[a][1])
    return tau0, tauf


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if not len(x):
        return {"mean": None, "p95": None, "max": None}
    return {"mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _norm(S, prefix: str) -> np.ndarray:
    v = S[[f"{prefix}_{a}_n" for a in "xyz"]].to_numpy()
    return np.sqrt((v * v).sum(axis=1))


def session_metrics(s: Session) -> dict:
    """The trial's metrics, from the samples (see the module docstring)."""
    S, meta, dt = s.samples, s.meta, s.dt_s
    names = s.anatomies
    vv = float(meta.get("anatomy", {}).get("voxel_volume_mm3") or math.nan)
    n = len(S)
    tau0, tauf = thresholds_per_tick(s)
    damage, min_d, t0, tf = {}, {}, {}, {}
    for k, a in enumerate(names):
        d = s.distance(a).to_numpy()
        damage[a] = float(s.damaged_vox(a).to_numpy().sum() * vv)
        finite = d[np.isfinite(d)]
        min_d[a] = float(finite.min()) if len(finite) else None
        with np.errstate(invalid="ignore"):
            t0[a] = float(np.count_nonzero(d < tau0[:, k]) * dt)
            tf[a] = float(np.count_nonzero(d < tauf[:, k]) * dt)
    timeline = _timeline(s)
    trial = meta.get("trial", {})
    params = meta.get("params", {})
    # The fixture per tick (the operator may toggle it during a trial), not only at the start.
    vf_start = bool(params.get("vf_on", trial.get("vf_on", False)))
    vf_fraction = (float(S["vf_on"].to_numpy(dtype=bool).mean()) if n and "vf_on" in S
                   else float(vf_start))
    return jsonable({
        "id": s.id, "name": meta.get("name"), "subject": meta.get("subject")
        or meta.get("anatomy", {}).get("source"),
        "start_time": meta.get("start_time"), "complete": s.complete,
        "truncated": s.truncated, "gaps": s.gaps,
        "vf_on": vf_fraction == 1.0, "vf_on_fraction": vf_fraction,
        "scenario": trial.get("scenario"), "target": trial.get("target"),
        "burr_radius_mm": params.get("burr_radius_mm"),
        "samples": n, "duration_s": _duration_s(S, dt),
        "drilled_mm3": float(S["removed_bone_vox"].to_numpy().sum() * vv) if n else 0.0,
        "damage_mm3": damage, "damage_total_mm3": float(sum(damage.values())),
        "min_distance_mm": min_d, "time_within_tau0_s": t0, "time_within_tauf_s": tf,
        "tau0_mm": {a: float(tau0[0, k]) if n else None for k, a in enumerate(names)},
        "tauf_mm": {a: float(tauf[0, k]) if n else None for k, a in enumerate(names)},
        "force_n": {"hand": _stats(_norm(S, "f_hand_robot")) if n else _stats(np.zeros(0)),
                    "sdf": _stats(_norm(S, "f_sdf_robot")) if n else _stats(np.zeros(0)),
                    "compliance": _stats(_norm(S, "f_c_robot")) if n else _stats(np.zeros(0))},
        "faults": sorted({f for f in S["faults"].unique() if f}) if n else [],
        "parameter_timeline": timeline,
    })


def _duration_s(S, dt: float) -> float:
    """Seconds the samples span (the time column), plus the last tick's period."""
    if not len(S):
        return 0.0
    t = S["t_s"].to_numpy()
    return float(t[-1] - t[0]) + dt


#: Event kinds that go in a trial's timeline.
TIMELINE_KINDS = ("param", "fault", "ack", "safety_state", "estop", "note", "calibration",
                  "calibration_applied", "disk_low", "disk_stop", "overflow")


def _timeline(s: Session) -> list[dict]:
    """Parameter changes, faults and the other events worth a line, in time order. A fault
    that latched in the samples but has no ``fault`` event (an older recorder) gets its line
    from the samples, so the timeline never says "no faults" while the trial had one."""
    ev = s.events
    timeline = []
    if len(ev):
        keep = ev[ev["kind"].isin(TIMELINE_KINDS)]
        for r in keep.to_dict("records"):
            timeline.append({k: v for k, v in r.items()
                             if k in ("t_s", "tick", "kind", "name", "old", "new", "source",
                                      "message", "text", "value")
                             and not (isinstance(v, float) and math.isnan(v))})
    seen = {str(e.get("message", "")) for e in timeline if e.get("kind") == "fault"}
    S = s.samples
    if len(S):
        f = S["faults"].to_numpy(object)
        t = S["t_s"].to_numpy()
        ticks = S["tick"].to_numpy()
        for j in range(len(f)):
            msg = f[j] or ""
            if msg and (j == 0 or f[j - 1] != msg) and not any(
                    part in seen or any(part in m for m in seen) for part in msg.split("; ")):
                timeline.append({"t_s": float(t[j]), "tick": int(ticks[j]), "kind": "fault",
                                 "message": msg})
                seen.add(msg)
    return sorted(timeline, key=lambda e: (e.get("t_s") if e.get("t_s") is not None
                                           else math.inf))


def vf_words(m: dict) -> str:
    """"on", "off", or how much of the trial it was on (then it is in neither column)."""
    f = m["vf_on_fraction"]
    if f in (0.0, 1.0):
        return "on" if f == 1.0 else "off"
    return f"on for {f:.0%} of the ticks (toggled: left out of the comparison)"


def comparison_table(metrics: list[dict]) -> list[dict]:
    """Table II of the paper: per subject, damage and drilled volume without / with the
    fixture (mean over that subject's trials of each kind; ``n_*`` trials counted). A trial
    with a latched fault is not averaged (its fixture was holding the robot, not guiding the
    surgeon): it is counted in ``faulted_without`` / ``faulted_with``. A trial whose fixture
    was on for only part of its ticks belongs to neither column: it is counted in ``mixed``."""
    rows: dict[str, dict] = {}
    for m in metrics:
        subject = m["subject"] or "?"
        r = rows.setdefault(subject, {"subject": subject, "_off": [], "_on": [],
                                      "faulted_without": 0, "faulted_with": 0, "mixed": 0})
        if 0.0 < m["vf_on_fraction"] < 1.0:
            r["mixed"] += 1
            continue
        if m["faults"]:
            r["faulted_with" if m["vf_on"] else "faulted_without"] += 1
            continue
        r["_on" if m["vf_on"] else "_off"].append(m)
    out = []
    for r in rows.values():
        def mean(ms, key):
            return float(np.mean([x[key] for x in ms])) if ms else None
        out.append({"subject": r["subject"],
                    "damage_without_mm3": mean(r["_off"], "damage_total_mm3"),
                    "damage_with_mm3": mean(r["_on"], "damage_total_mm3"),
                    "drilled_without_mm3": mean(r["_off"], "drilled_mm3"),
                    "drilled_with_mm3": mean(r["_on"], "drilled_mm3"),
                    "n_without": len(r["_off"]), "n_with": len(r["_on"]),
                    "faulted_without": r["faulted_without"],
                    "faulted_with": r["faulted_with"], "mixed": r["mixed"]})
    return out


# ------------------------------------------------------------------ figures
def _png(fig) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _events_marks(ax, s: Session, m: dict) -> None:
    for e in m["parameter_timeline"]:
        if e.get("kind") == "param":
            ax.axvline(e["t_s"], color="0.4", lw=0.8, ls=":")
            ax.text(e["t_s"], 1.0, f" {e.get('name')}", transform=ax.get_xaxis_transform(),
                    rotation=90, va="top", fontsize=7, color="0.3")
        elif e.get("kind") == "fault":
            ax.axvline(e["t_s"], color="#c0392b", lw=0.8, ls="--")


def figures(s: Session, m: dict) -> dict[str, str]:
    """The three figures of one trial as base64 PNG."""
    from matplotlib.figure import Figure

    S = s.samples
    n = len(S)
    if not n:
        return {}
    step = max(1, n // 4000)
    t = S["t_s"].to_numpy()[::step]
    names = s.anatomies
    order = sorted(names, key=lambda a: m["min_distance_mm"][a]
                   if m["min_distance_mm"][a] is not None else math.inf)
    shown = order[:5]
    out = {}
    # Distance over time.
    fig = Figure(figsize=(8, 3.2))
    ax = fig.add_subplot()
    for a in shown:
        ax.plot(t, s.distance(a).to_numpy()[::step], lw=1.2, label=a)
    near = shown[0] if shown else None
    if near is not None and m["tau0_mm"][near] is not None:
        ax.axhline(m["tau0_mm"][near], color="#c0392b", ls="--", lw=1, label="τ0")
        ax.axhline(m["tauf_mm"][near], color="#e67e22", ls="--", lw=1, label="τf")
        top = max(3 * m["tauf_mm"][near], 1.0)
        lo = min([v for v in m["min_distance_mm"].values() if v is not None] + [0.0])
        ax.set_ylim(lo - 0.5, top)
    ax.axhline(0, color="k", lw=0.6)
    _events_marks(ax, s, m)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance from burr surface (mm)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    ax.grid(alpha=0.3)
    out["distance"] = _png(fig)
    # Forces over time.
    fig = Figure(figsize=(8, 3.0))
    ax = fig.add_subplot()
    for key, label in (("f_hand_robot", "|F_H|"), ("f_sdf_robot", "|F_SDF|"),
                       ("f_c_robot", "|F_C|")):
        ax.plot(t, _norm(S, key)[::step], lw=1.0, label=label)
    _events_marks(ax, s, m)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("force (N)")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    out["force"] = _png(fig)
    # Burr path on two planes, coloured by distance to the nearest anatomy.
    P = S[["p_image_tip_x_mm", "p_image_tip_y_mm", "p_image_tip_z_mm"]].to_numpy()
    D = np.column_stack([s.distance(a).to_numpy() for a in names]) if names else None
    with np.errstate(all="ignore"):
        dmin = np.nanmin(D, axis=1) if D is not None else np.zeros(n)
    drilled = S["removed_bone_vox"].to_numpy() > 0
    damaged = np.zeros(n, bool)
    for a in names:
        damaged |= s.damaged_vox(a).to_numpy() > 0
    fig = Figure(figsize=(9, 4.2))
    tf_ref = m["tauf_mm"][near] if near is not None and m["tauf_mm"][near] else 4.0
    for i, (u, v, title) in enumerate(((0, 1, "axial (x–y)"), (0, 2, "coronal (x–z)"))):
        ax = fig.add_subplot(1, 2, i + 1)
        sc = ax.scatter(P[::step, u], P[::step, v], c=dmin[::step], s=2, cmap="RdYlGn",
                        vmin=-1.0, vmax=tf_ref)
        if drilled.any():
            ax.scatter(P[drilled, u][::step], P[drilled, v][::step], s=8, facecolors="none",
                       edgecolors="0.3", lw=0.4, label="drilling")
        if damaged.any():
            ax.scatter(P[damaged, u], P[damaged, v], s=14, marker="x", color="#c0392b",
                       label="damage")
        for k, a in enumerate(shown):
            d = s.distance(a).to_numpy()
            if np.isfinite(d).any():
                j = int(np.nanargmin(d))
                ax.plot(P[j, u], P[j, v], "*", ms=10, mec="k", mfc="gold")
                ax.annotate(f"{a} {d[j]:.2f} mm", (P[j, u], P[j, v]), fontsize=7,
                            xytext=(6, 4 + 11 * k), textcoords="offset points",
                            arrowprops={"arrowstyle": "-", "color": "0.5", "lw": 0.5})
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("xyz"[u] + " image LPS (mm)")
        ax.set_ylabel("xyz"[v] + " image LPS (mm)")
        ok = np.isfinite(P[:, u]) & np.isfinite(P[:, v])
        if ok.any():  # equal scales, at least ±3 mm (a straight descent is a line)
            cu = 0.5 * (P[ok, u].min() + P[ok, u].max())
            cv = 0.5 * (P[ok, v].min() + P[ok, v].max())
            half = max(3.0, 0.55 * np.ptp(P[ok, u]), 0.55 * np.ptp(P[ok, v]))
            ax.set_xlim(cu - half, cu + half)
            ax.set_ylim(cv - half, cv + half)
        ax.set_aspect("equal", adjustable="box")
        if i == 1:
            fig.colorbar(sc, ax=ax, label="distance to nearest anatomy (mm)")
            if drilled.any() or damaged.any():
                ax.legend(fontsize=7, loc="lower right")
    out["path"] = _png(fig)
    return out


# ------------------------------------------------------------------ HTML
def _f(v, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return html.escape(str(v))


def _stylesheet() -> str:
    try:
        return resources.files("console.web_assets").joinpath("console.css").read_text()
    except (FileNotFoundError, ModuleNotFoundError, OSError):
        return ""


_EXTRA_CSS = """
body { max-width: 62rem; }
table { border-collapse: collapse; margin: .5rem 0 1rem; font-size: .9rem; }
th, td { border: 1px solid #d0d5d8; padding: .2rem .5rem; text-align: right; }
th:first-child, td:first-child { text-align: left; }
td.l { text-align: left; }
img { max-width: 100%; }
section.trial { border-top: 2px solid var(--brand, #1f6f8b); margin-top: 2rem; }
"""


def trial_html(s: Session, m: dict, figs: dict[str, str]) -> str:
    names = s.anatomies
    rows = "".join(
        f"<tr><td>{html.escape(a)}</td><td>{_f(m['damage_mm3'][a])}</td>"
        f"<td>{_f(m['min_distance_mm'][a])}</td><td>{_f(m['time_within_tau0_s'][a])}</td>"
        f"<td>{_f(m['time_within_tauf_s'][a])}</td><td>{_f(m['tau0_mm'][a], 2)}</td>"
        f"<td>{_f(m['tauf_mm'][a], 2)}</td></tr>" for a in names)
    force = "".join(
        f"<tr><td>{k}</td><td>{_f(v['mean'])}</td><td>{_f(v['p95'])}</td>"
        f"<td>{_f(v['max'])}</td></tr>"
        for k, v in (("|F_H| hand", m["force_n"]["hand"]), ("|F_SDF| fixture", m["force_n"]["sdf"]),
                     ("|F_C| compliance", m["force_n"]["compliance"])))
    tl = "".join(
        f"<tr><td>{_f(e.get('t_s'))}</td><td class=l>{html.escape(str(e.get('kind')))}</td>"
        f"<td class=l>{html.escape(str(e.get('name', '')))}</td>"
        f"<td class=l>{html.escape(json.dumps(e.get('old')) if 'old' in e else '')}</td>"
        f"<td class=l>{html.escape(json.dumps(e.get('new')) if 'new' in e else '')}</td>"
        f"<td class=l>{html.escape(str(e.get('source', e.get('message', e.get('text', '')))))}"
        f"</td></tr>" for e in m["parameter_timeline"]) or (
        "<tr><td colspan=6 class=l>no parameter changes, faults or notes</td></tr>")
    warn = ""
    if s.truncated:
        lost = [g for g in s.gaps if g["kind"] == "end"]
        ls = lost[0].get("lost_s") if lost else None
        tail = "" if ls is None else f"; at least {ls:.2f} s lost at the end"
        warn = f"<p class=warn>Recording incomplete{tail}.</p>"
    # What the reader found wrong with the files (damaged or missing samples, a recorder
    # error): the metrics below are of what could be read.
    warn += "".join(f"<p class=warn>{html.escape(p)}.</p>" for p in s.problems)
    other_gaps = [g for g in s.gaps if g["kind"] != "end"]
    if other_gaps:
        warn += f"<p class=warn>Gaps in the samples: {html.escape(gaps_in_words(other_gaps))}."\
                "</p>"
    if m["faults"]:
        warn += ("<p class=warn>A fault latched during this trial: it is left out of the "
                 "comparison table.</p>")
    img = "".join(f'<figure><img alt="{k}" src="data:image/png;base64,{v}"></figure>'
                  for k, v in figs.items())
    return f"""
<section class=trial id="{html.escape(s.id)}">
<h2>{html.escape(s.id)}</h2>
{warn}
<table class=summary>
<tr><th>subject</th><td class=l>{html.escape(str(m['subject']))}</td></tr>
<tr><th>scenario / target</th><td class=l>{_f(m['scenario'])} / {_f(m['target'])}</td></tr>
<tr><th>virtual fixture</th><td class=l>{vf_words(m)}</td></tr>
<tr><th>burr radius (mm)</th><td>{_f(m['burr_radius_mm'], 2)}</td></tr>
<tr><th>start</th><td class=l>{_f(m['start_time'])}</td></tr>
<tr><th>duration (s)</th><td class=duration>{_f(m['duration_s'])}</td></tr>
<tr><th>samples</th><td>{m['samples']}</td></tr>
<tr><th>drilled volume (mm³)</th><td class=drilled>{_f(m['drilled_mm3'])}</td></tr>
<tr><th>damage, all anatomies (mm³)</th><td>{_f(m['damage_total_mm3'])}</td></tr>
<tr><th>faults</th><td class=l>{html.escape('; '.join(m['faults']) or 'none')}</td></tr>
</table>
<h3>Per anatomy</h3>
<table class=anatomy>
<tr><th>anatomy</th><th>damage (mm³)</th><th>min distance (mm)</th><th>time &lt; τ0 (s)</th>
<th>time &lt; τf (s)</th><th>τ0 (mm)</th><th>τf (mm)</th></tr>
{rows}
</table>
<h3>Forces (N)</h3>
<table class=force><tr><th></th><th>mean</th><th>p95</th><th>max</th></tr>{force}</table>
<h3>Parameter timeline</h3>
<table class=timeline><tr><th>t (s)</th><th>kind</th><th>name</th><th>old</th><th>new</th>
<th>source / message</th></tr>{tl}</table>
{img}
</section>"""


def render_report(sessions: list[Session], with_figures: bool = True) -> str:
    """The HTML report of ``sessions`` (one string, self-contained)."""
    metrics = [session_metrics(s) for s in sessions]
    table = comparison_table(metrics)
    rows = "".join(
        f"<tr><td>{html.escape(r['subject'])}</td><td>{_f(r['damage_without_mm3'])}</td>"
        f"<td>{_f(r['damage_with_mm3'])}</td><td>{_f(r['drilled_without_mm3'])}</td>"
        f"<td>{_f(r['drilled_with_mm3'])}</td><td>{r['n_without']} / {r['n_with']}</td>"
        f"<td>{r['faulted_without']} / {r['faulted_with']}</td><td>{r['mixed']}</td></tr>"
        for r in table)
    body = "".join(trial_html(s, m, figures(s, m) if with_figures else {})
                   for s, m in zip(sessions, metrics, strict=True))
    data = json.dumps({"trials": metrics, "table_ii": table}).replace("</", "<\\/")
    return f"""<!doctype html>
<html lang=en><head><meta charset=utf-8>
<title>vfconsole report: {html.escape(', '.join(s.id for s in sessions))}</title>
<style>{_stylesheet()}{_EXTRA_CSS}</style></head>
<body>
<header><h1>vfconsole trial report</h1></header>
<p class=muted>{len(sessions)} trial(s). Distances are from the burr surface; damage is the
volume of critical-anatomy voxels whose centre the burr reached; times count ticks with
d &lt; τ0 (d &lt; τf).</p>
<h2>Comparison (Table II form)</h2>
<table class=table-ii>
<tr><th rowspan=2>subject</th><th colspan=2>damage (mm³)</th><th colspan=2>drilled volume (mm³)
</th><th rowspan=2>trials w/o / w/</th><th rowspan=2>left out, fault latched w/o / w/</th>
<th rowspan=2>left out, fixture toggled</th></tr>
<tr><th>w/o fixture</th><th>w/ fixture</th><th>w/o fixture</th><th>w/ fixture</th></tr>
{rows}
</table>
{body}
<script type="application/json" id="report-data">{data}</script>
</body></html>
"""
