"""``vfconsole sessions list|show|export|report``: recorded sessions from the command line.

Every subcommand takes ``--sessions-dir DIR`` (default ``$VFCONSOLE_SESSIONS`` or
``./sessions``); ``ID`` is a session folder's name, a unique prefix of it, or a path.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from .. import jsonsafe
from .export import FORMATS, export_session
from .reader import gaps_in_words, list_sessions, load_session, resolve
from .recorder import SessionError, sessions_dir


def _dir_arg(p) -> None:
    p.add_argument("--sessions-dir", metavar="DIR",
                   help="the sessions folder (default: $VFCONSOLE_SESSIONS or ./sessions)")


def add_sessions_parser(sub) -> None:
    """Add ``sessions`` and its subcommands to the ``vfconsole`` parser's ``sub``."""
    sessions = sub.add_parser("sessions", help="recorded sessions: list, show, export, report")
    ss = sessions.add_subparsers(dest="sessions_command", required=True, metavar="COMMAND")
    p = ss.add_parser("list", help="the recorded sessions")
    _dir_arg(p)
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.set_defaults(func=cmd_list)
    p = ss.add_parser("show", help="summary and metrics of one session")
    p.add_argument("id", metavar="ID", help="session folder name, or a unique prefix of it")
    _dir_arg(p)
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.set_defaults(func=cmd_show)
    p = ss.add_parser("export", help="write a session as CSV or HDF5")
    p.add_argument("id", metavar="ID", help="session folder name, or a unique prefix of it")
    _dir_arg(p)
    p.add_argument("--format", choices=FORMATS, required=True,
                   help="csv (one file per table) or hdf5 (one file)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: the session's)")
    p.set_defaults(func=cmd_export)
    p = ss.add_parser("report", help="HTML report of one or more sessions")
    p.add_argument("ids", metavar="ID", nargs="+",
                   help="sessions to report on (folder names or unique prefixes)")
    _dir_arg(p)
    p.add_argument("--out", metavar="FILE.html",
                   help="output file (default: report-<first id>.html in the sessions folder)")
    p.set_defaults(func=cmd_report)


def _summary(path: Path) -> dict:
    try:
        s = load_session(path)
    except SessionError as exc:
        return {"id": path.name, "error": str(exc)}
    m = s.meta
    n = len(s.samples)
    t = s.samples["t_s"].to_numpy() if n else None
    return {"id": s.id, "name": m.get("name"), "start_time": m.get("start_time"),
            "duration_s": float(t[-1] - t[0]) + s.dt_s if n else 0.0, "samples": n,
            "complete": s.complete,
            "truncated": s.truncated, "notes": m.get("notes", "")}


def cmd_list(args) -> int:
    root = sessions_dir(args.sessions_dir)
    rows = [_summary(p) for p in list_sessions(root)]
    if args.json:
        print(jsonsafe.dumps(rows))
        return 0
    if not rows:
        print(f"no sessions in {root}")
        return 0
    print(f"{'session':<48}{'duration s':>11}{'samples':>9}  state")
    for r in rows:
        if "error" in r:
            print(f"{r['id']:<48}{'':>11}{'':>9}  unreadable: {r['error']}")
            continue
        state = "complete" if r["complete"] else "TRUNCATED"
        print(f"{r['id']:<48}{r['duration_s']:>11.1f}{r['samples']:>9}  {state}"
              + (f"  {r['notes']}" if r["notes"] else ""))
    return 0


def cmd_show(args) -> int:
    from .report import session_metrics, vf_words

    s = load_session(resolve(args.id, args.sessions_dir))
    m = session_metrics(s)
    doc = {"path": str(s.path), "meta": {k: s.meta.get(k) for k in (
        "name", "start_time", "end_time", "host", "backend", "time_base", "rate_hz",
        "stopped_reason", "notes", "software", "overflow")},
        "problems": s.problems, "events": len(s.events), **m}
    if args.json:
        print(jsonsafe.dumps(doc))
        return 0
    print(f"session {s.id} ({'complete' if s.complete else 'TRUNCATED'})  {s.path}")
    for p in s.problems:
        print(f"  warning: {p}")
    print(f"start {m['start_time']}, duration {m['duration_s']:.3f} s, {m['samples']} samples, "
          f"{len(s.events)} events, fixture {vf_words(m)}")
    print(f"drilled {m['drilled_mm3']:.3f} mm3")
    print(f"{'anatomy':<28}{'damage mm3':>11}{'min d mm':>10}{'t<tau0 s':>10}{'t<tauf s':>10}")
    for a in s.anatomies:
        md = m["min_distance_mm"][a]
        print(f"{a:<28}{m['damage_mm3'][a]:>11.3f}"
              f"{(md if md is not None else math.nan):>10.2f}"
              f"{m['time_within_tau0_s'][a]:>10.3f}{m['time_within_tauf_s'][a]:>10.3f}")
    for key, label in (("hand", "|F_H|"), ("sdf", "|F_SDF|"), ("compliance", "|F_C|")):
        f = m["force_n"][key]
        if f["mean"] is not None:
            print(f"{label:<8} mean {f['mean']:.3f} N, p95 {f['p95']:.3f} N, max {f['max']:.3f} N")
    words = gaps_in_words(s.gaps)
    if words:
        print(f"gaps: {words}")
    if m["faults"]:
        print(f"faults: {'; '.join(m['faults'])}")
    return 0


def cmd_export(args) -> int:
    s = load_session(resolve(args.id, args.sessions_dir))
    for p in s.problems:  # the export holds what could be read: say what could not
        print(f"warning: {p}", file=sys.stderr)
    for p in export_session(s, args.format, Path(args.out) if args.out else None):
        print(p)
    return 0


def cmd_report(args) -> int:
    from .report import render_report

    sessions = [load_session(resolve(i, args.sessions_dir)) for i in args.ids]
    out = Path(args.out) if args.out else (sessions_dir(args.sessions_dir)
                                           / f"report-{sessions[0].id}.html")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_report(sessions), encoding="utf-8")
    for s in sessions:
        for p in s.problems:
            print(f"warning: {s.id}: {p}", file=sys.stderr)
    print(out)
    return 0
