"""The ``vfconsole`` command.

Subcommands::

    vfconsole run            the console: loop + viser scene + REST API on localhost
    vfconsole anatomy info   the segments of a SOURCE: label, voxels, volume, bounding box
    vfconsole sdf build      build (and cache) the distance fields of a SOURCE
    vfconsole sdf query      distance/direction to every anatomy at a point (image mm)
    vfconsole sdf export     one anatomy's field as NRRD in the image frame (opens in Slicer)
    vfconsole trial          a headless trial: loop + simulated REMS + scripted surgeon
    vfconsole sweep          many trials on Ray (a grid of surgeons, parameters, seeds);
                             ``sweep report`` turns the results into an HTML report
    vfconsole calibrate      pivot, hand-eye, registration from recorded data
    vfconsole sim-node       the simulated REMS as a ROS 1 CRTK node (for --backend rems)
    vfconsole sessions       recorded sessions: list, show, export, report

``SOURCE`` is ``phantom`` (embedded), a Slicer ``.seg.nrrd`` / label-map ``.nrrd`` file, or a
FIVRS PNG-stack folder; every command that takes a SOURCE takes ``--labels``, ``--spacing``
and ``--header``. Errors in the input exit with status 2 and a message naming the file and
the problem.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__, jsonsafe

EXIT_INPUT_ERROR = 2
#: ``vfconsole trial``: the trial ran, but a safety fault latched during it.
EXIT_FAULT = 3


# ---------------------------------------------------------------------------- helpers
def _source_args(p: argparse.ArgumentParser, default: str | None = None) -> None:
    if default is None:
        p.add_argument("source", metavar="SOURCE",
                       help="'phantom', a .seg.nrrd/.nrrd file, or a PNG-stack folder")
    else:
        p.add_argument("--anatomy", dest="source", metavar="SOURCE", default=default,
                       help=f"'phantom', a .seg.nrrd/.nrrd file, or a PNG-stack folder "
                            f"(default: {default})")
    p.add_argument("--labels", metavar="CSV",
                   help="label table (labels.csv, a Slicer colour table, or Segment,Color CSV); "
                        "needed for PNG stacks, names the labels of a plain label map")
    p.add_argument("--spacing", metavar="MM", type=float, nargs="+",
                   help="voxel size in mm (one value, or three for i j k): PNG stacks without "
                        "a header JSON; the phantom's grid")
    p.add_argument("--header", metavar="JSON",
                   help="NRRD header JSON giving a PNG stack's orientation and origin "
                        "(default: <folder>.nrrd_header.json when present)")


def _load(args):
    from .anatomy.sources import load_source

    if args.spacing is not None and len(args.spacing) not in (1, 3):
        raise _InputError("--spacing takes one value or three (mm)")
    seg = load_source(args.source, args.labels, args.spacing, args.header)
    for w in seg.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return seg


class _InputError(ValueError):
    pass


def _segments_json(seg) -> dict:
    return {
        "source": seg.source,
        "source_space": seg.source_space,
        "shape": list(seg.shape),
        "spacing_mm": [float(v) for v in seg.spacing_mm],
        "T_image_ijk": seg.T_image_ijk.tolist(),
        "segments": [
            {"name": s.name, "label": s.label, "voxels": s.voxels,
             "volume_mm3": s.volume_mm3,
             "bbox_mm": [list(s.bbox_mm[0]), list(s.bbox_mm[1])] if s.bbox_mm else None}
            for s in seg.stats()
        ],
    }


def _print_segments(doc: dict) -> None:
    print(f"source: {doc['source']}  (space: {doc['source_space']})")
    print(f"grid: {' x '.join(map(str, doc['shape']))} voxels, spacing "
          f"{' x '.join(f'{v:.4g}' for v in doc['spacing_mm'])} mm")
    print(f"{'name':<28}{'label':>6}{'voxels':>11}{'volume mm3':>12}  bbox mm (min .. max, image)")
    for s in doc["segments"]:
        lo, hi = s["bbox_mm"] or ([np.nan] * 3, [np.nan] * 3)
        box = (f"({', '.join(f'{v:.1f}' for v in lo)}) .. ({', '.join(f'{v:.1f}' for v in hi)})")
        print(f"{s['name']:<28}{s['label']:>6}{s['voxels']:>11}{s['volume_mm3']:>12.2f}  {box}")


# ---------------------------------------------------------------------------- commands
def cmd_anatomy_info(args) -> int:
    doc = _segments_json(_load(args))
    if args.json:
        print(jsonsafe.dumps(doc))
    else:
        _print_segments(doc)
    return 0


def _build(args, seg):
    from .anatomy.sdf import build_sdf, load_or_build

    critical = args.critical or None
    if getattr(args, "out", None):
        return build_sdf(seg, critical, args.margin, seg_hash=seg.content_hash()), False
    return load_or_build(seg, critical, args.margin)


def _fields_json(fields, from_cache: bool, out: str | None) -> dict:
    anatomies = []
    for n, lab in zip(fields.names, fields.labels, strict=True):
        lv = fields.levels(n)
        anatomies.append({
            "name": n, "label": int(lab), "crop_shape": lv["crop_shape"],
            "step_mm": fields.steps_mm[n], "coarse_stride": lv["coarse_stride"],
            "coarse_shape": lv["coarse_shape"], "fine_bricks": lv["fine_bricks"],
            "fine_voxels": lv["fine_voxels"],
            "build_s": fields.info.get("per_anatomy_s", {}).get(n),
        })
    return {
        "out": out, "from_cache": from_cache, "margin_mm": fields.margin_mm,
        "band_mm": fields.info.get("band_mm"), "blend_mm": fields.info.get("blend_mm"),
        "stored_bytes": fields.stored_bytes, "build_s": fields.info.get("build_s"),
        # A sheared (gantry-tilted) scan's fields are on an orthogonal grid it was resampled
        # onto (docs/distance-fields.md "Sheared grids"): say so, with the angle and spacing.
        "resampled": ({k: res[k] for k in ("source_shear_deg", "spacing_mm", "grid_shape")}
                      if (res := fields.info.get("resampled")) else None),
        "anatomies": anatomies,
    }


def cmd_sdf_build(args) -> int:
    seg = _load(args)
    t = time.perf_counter()
    fields, cached = _build(args, seg)
    elapsed = time.perf_counter() - t
    if args.out:
        fields.save(args.out)
    doc = _fields_json(fields, cached, args.out)
    doc["elapsed_s"] = round(elapsed, 4)
    if args.json:
        print(jsonsafe.dumps(doc))
        return 0
    where = f"written to {args.out}" if args.out else ("loaded from cache" if cached else "cached")
    print(f"{len(fields.names)} distance fields, margin {fields.margin_mm} mm, "
          f"{fields.stored_bytes / 1e6:.1f} MB stored, {elapsed:.2f} s ({where})")
    if doc["resampled"] is not None:
        r = doc["resampled"]
        print(f"  the scan's grid is sheared {r['source_shear_deg']:.2f}° (gantry tilt): built "
              f"on an orthogonal {r['spacing_mm']:.3f} mm grid it was resampled onto")
    if doc["band_mm"] is not None:
        print(f"  exact within {doc['band_mm']} mm of each surface and inside (fine bricks), "
              f"blended over {doc['blend_mm']} mm to the coarse feature level beyond")
    for a in doc["anatomies"]:
        t_a = f"{a['build_s']:.2f} s" if a["build_s"] is not None else ""
        fine = (f"coarse 1/{a['coarse_stride']} {' x '.join(map(str, a['coarse_shape']))}, "
                f"{a['fine_voxels'] / 1e6:.2f} M fine voxels" if a["coarse_stride"] > 1
                else "exact at every voxel")
        print(f"  {a['name']:<28} crop {' x '.join(map(str, a['crop_shape'])):<16} "
              f"{fine:<40} step {a['step_mm'] * 1000:.2g} um  {t_a}")
    return 0


def cmd_sdf_query(args) -> int:
    from .anatomy.sdf import SDFSet

    fields = SDFSet.load(args.dir)
    q = fields.query([args.x, args.y, args.z], args.burr_radius)
    doc = q.as_dict()
    if args.json:
        print(jsonsafe.dumps(doc))
        return 0
    print(f"at ({args.x}, {args.y}, {args.z}) mm image, burr radius {args.burr_radius} mm:")
    for a, d, v in zip(doc["anatomies"], q.distance_mm, q.direction, strict=True):
        flag = "  (far: lower bound)" if a["far"] else ""
        print(f"  {a['name']:<28}{d:>9.3f} mm  away ({', '.join(f'{c:+.3f}' for c in v)}){flag}")
    print(f"nearest: {doc['nearest']}")
    return 0


def cmd_sdf_export(args) -> int:
    from .anatomy.sdf import SDFSet

    fields = SDFSet.load(args.dir)
    names = fields.names if args.anatomy == ["all"] else args.anatomy
    out = Path(args.out)
    if len(names) > 1:
        out.mkdir(parents=True, exist_ok=True)
    for name in names:
        target = out / f"{name.replace(' ', '_')}.nrrd" if len(names) > 1 else out
        fields.export_nrrd(name, target)
        print(f"{name}: {target}")
    return 0


def cmd_run(args) -> int:
    """The console: loop thread against the backend, viser scene and REST API on localhost
    (the composition root, ``console/app/server.py``, builds and runs it)."""
    if args.summary:
        return _pipeline_summary(args)
    t_start = _T_MAIN  # "ready in" counts the imports too (numba, scipy: ≈1 s)
    from .app.network import is_loopback
    from .app.server import ServeOptions, run_console, run_replay
    from .control.virtual_fixture import resolve_preset
    from .surface import ConsoleOptions

    args.preset = resolve_preset(args.preset)  # a preset file: loaded, listed by its name
    token = args.token
    if bool(args.tls_cert) != bool(args.tls_key):
        raise _InputError("--tls-cert and --tls-key go together (PEM certificate and key)")
    if not is_loopback(args.host):
        import secrets

        token = token or secrets.token_urlsafe(24)
        print(f"WARNING: binding {args.host}: the console is reachable beyond this machine's "
              "loopback address (other users, other machines). The page, its websocket and "
              f"the REST API need the token {token} (the console link below carries it "
              "once; API: Authorization: Bearer ...).", file=sys.stderr)
        if not args.tls_cert:
            print("WARNING: no --tls-cert/--tls-key: the token and every command travel in "
                  "CLEAR over the network; anyone on the path can read them.",
                  file=sys.stderr)
    serve = ServeOptions(host=args.host, port=args.port, api_port=args.api_port, token=token,
                         tls_cert=args.tls_cert, tls_key=args.tls_key,
                         allow_hosts=tuple(args.allow_host or ()), scene=args.scene)
    rate = args.rate if args.rate is not None else (200.0 if args.backend == "rems" else 1000.0)
    options = ConsoleOptions(backend=args.backend, preset=args.preset, mode=args.mode,
                             burr_radius_mm=args.burr_radius, rate_hz=rate, seed=args.seed,
                             ns=args.ns,
                             units=args.units, calibration=args.calibration,
                             sim_ground_truth=args.sim_ground_truth, calibrate=args.calibrate,
                             fiducials=args.fiducials, landmark=args.landmark,
                             tracker_prefix=args.tracker_prefix,
                             tracker_markers=tuple(args.tracker_markers),
                             tracker_units=args.tracker_units,
                             registration_frame=args.registration_frame)
    if args.backend == "rems":
        code = _check_rems(options)  # calibration and ROS, before the slow steps
        if code:
            return code
    _check_ports(serve)  # fail at once, before the slow steps
    open_browser = args.open_browser or (args.open_browser is None and _has_display())
    if args.replay:
        return run_replay(args.replay, args.sessions_dir, serve, load=_replay_loader(args),
                          t_start=t_start)
    return run_console(options, serve, load=lambda: _load(args), source=args.source,
                       critical=args.critical or None, margin=args.margin,
                       sessions_dir=args.sessions_dir, open_browser=open_browser,
                       t_start=t_start)


def _replay_loader(args):
    """``load(session)``: the replayed session's segmentation — ``--anatomy``, or by default
    (``phantom``) the anatomy the session recorded."""
    def load(session):
        if args.source == "phantom" and session.meta.get("anatomy", {}).get("source"):
            args.source = session.meta["anatomy"]["source"]
        print(f"[1/2] loading anatomy {args.source} for the replay of {session.id} ...",
              flush=True)
        return _load(args)

    return load


def _check_rems(options) -> int:
    """``run --backend rems``'s early checks: the calibration loads, ROS 1 imports (the
    install hint otherwise). 0 when fine, else the exit status (message printed)."""
    from .rigs.calibration_file import rig_calibration_or_none
    from .robots import ros1

    if options.calibration:
        # ValueError (CalibrationError): exit 2 with the message, before the slow steps
        rig_calibration_or_none(options.calibration, options.burr_radius_mm,
                                options.calibrate)
    if options.calibrate:
        from .surface.calibration import read_rems_points

        # A bad, short or planar pin file: exit 2 naming it, before the slow steps.
        for w in read_rems_points(options.fiducials, options.landmark)["warnings"]:
            print(f"vfconsole: warning: {w}", file=sys.stderr)
    ok, why = ros1.available()
    if not ok:
        print(f"vfconsole: error: --backend rems: {why}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    return 0


def _has_display() -> bool:
    import os

    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY")
                                                       or os.environ.get("WAYLAND_DISPLAY"))


def _check_ports(serve) -> None:
    from .app.network import PortBusyError, check_port, port_free

    for port, option in ((serve.port, "--port"), (serve.api_port, "--api-port")):
        check_port(port, option)
        if not port_free(serve.host, port):
            raise PortBusyError(f"port {port} on {serve.host} is in use (another vfconsole?): "
                                f"pass {option} with a free port")


def _pipeline_summary(args) -> int:
    """``run --summary``: load the anatomy, build its fields, show the fixture on a descent."""
    from .anatomy.sdf import load_or_build
    from .control.virtual_fixture import preset, virtual_fixture_force

    t0 = time.perf_counter()
    seg = _load(args)
    t_load = time.perf_counter() - t0
    _print_segments(_segments_json(seg))
    t1 = time.perf_counter()
    fields, cached = load_or_build(seg, args.critical or None, args.margin)
    t_sdf = time.perf_counter() - t1
    print(f"\ndistance fields: {', '.join(fields.names)}; margin {fields.margin_mm} mm, "
          f"{fields.stored_bytes / 1e6:.1f} MB, {'from cache' if cached else 'built'} in "
          f"{t_sdf:.2f} s (anatomy loaded in {t_load:.2f} s)")
    params = preset(args.preset)
    fields.check_covers(params.tauf_mm, args.burr_radius)
    print(f"virtual fixture: preset {args.preset} (tau0 {params.tau0_mm} mm, tauf "
          f"{params.tauf_mm} mm, lambda {params.lam}), burr radius {args.burr_radius} mm")
    # A short descent from above the nearest structure, the way a drill would approach it.
    target = _top_of(seg, fields.names[0])
    f_hand = np.array([0.0, 0.0, -2.0])  # 2 N pushing down (−z, inferior) toward it
    print(f"\ndescending onto {fields.names[0]} with a {np.linalg.norm(f_hand):.1f} N push:")
    print(f"{'z mm':>8}{'nearest':>18}{'d mm':>9}{'|F_SDF| N':>11}{'F_C z N':>9}")
    per_anatomy = [params] * len(fields.names)
    for dz in (8.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.5, 0.0):
        p = target + np.array([0.0, 0.0, dz + args.burr_radius])
        q = fields.query(p, args.burr_radius)
        f_sdf, f_c = virtual_fixture_force(f_hand, q.distance_mm, q.direction, per_anatomy,
                                           args.mode)
        k = fields.index(q.nearest)
        print(f"{p[2]:>8.2f}{q.nearest:>18.18}{q.distance_mm[k]:>9.2f}"
              f"{np.linalg.norm(f_sdf):>11.3f}{f_c[2]:>9.3f}")
    return 0


def cmd_trial(args) -> int:
    """A headless trial: the loop against the simulator, driven by a scripted surgeon."""
    from .anatomy.sdf import load_or_build
    from .app.trial import TrialSpec, run_trial
    from .control.virtual_fixture import FixtureParams, preset_params, resolve_preset

    args.preset = resolve_preset(args.preset)  # a preset file: loaded, known by its name
    fixture = None
    if any(v is not None for v in (args.tau0, args.tauf, args.lam)):
        base = preset_params(args.preset, [args.target])[0]
        fixture = FixtureParams(
            args.tau0 if args.tau0 is not None else base.tau0_mm,
            args.tauf if args.tauf is not None else base.tauf_mm,
            args.lam if args.lam is not None else base.lam)
    spec = TrialSpec(scenario=args.scenario, surgeon=args.surgeon, target=args.target,
                     vf_on=args.vf == "on",
                     preset=args.preset, fixture=fixture, seconds=args.seconds,
                     seed=args.seed, fast=args.fast, burr_radius_mm=args.burr_radius,
                     record=args.record, sessions_dir=args.sessions_dir,
                     session_name=args.name, notes=args.notes or "", mode=args.mode,
                     subject=args.subject)

    seg = _load(args)  # (the spec is checked first: a bad option fails at once)
    fields, _ = load_or_build(seg, None, args.margin)

    def announce(folder) -> None:
        print(f"recording: {folder}", file=sys.stderr, flush=True)

    doc = run_trial(seg, fields, spec, announce=announce)
    code = EXIT_FAULT if doc["faults"] else 0
    if code:
        print(f"vfconsole trial: a fault latched during the trial ({'; '.join(doc['faults'])}): "
              "its results are those of a held robot", file=sys.stderr)
    if args.json:
        print(jsonsafe.dumps(doc))
        return code
    print(f"trial: {doc['scenario']} towards {args.target}, fixture {args.vf}, "
          f"{doc['duration_s']:.1f} s ({doc['ticks']} ticks)")
    print(f"drilled {doc['drilled_mm3']:.2f} mm3")
    if "surgeon" in doc:
        s = doc["surgeon"]
        print(f"surgeon: {s['population']} seed {s['seed']}, reaction {s['reaction']}, "
              f"aim {s['aim_mm']:+.2f} mm, speed {s['speed_mm_s']:.2f} mm/s, "
              f"{s['passes']} passes; reacted {doc['surgeon_state']['reactions']} time(s)")
    print(f"{'anatomy':<28}{'damage mm3':>11}{'min d mm':>10}{'t<tau0 s':>10}{'t<tauf s':>10}")
    for name in doc["damage_mm3"]:
        print(f"{name:<28}{doc['damage_mm3'][name]:>11.3f}{doc['min_distance_mm'][name]:>10.2f}"
              f"{doc['time_within_tau0_s'][name]:>10.2f}{doc['time_within_tauf_s'][name]:>10.2f}")
    loop = doc["loop"]
    if loop.get("rate_hz"):
        print(f"loop: {loop['rate_hz']:.0f} Hz, late p50 {loop['late_p50_ms']:.3f} ms, "
              f"p99 {loop['late_p99_ms']:.3f} ms, missed {loop['missed']}")
    if doc["faults"]:
        print("faults: " + "; ".join(doc["faults"]))
    if "session" in doc:
        print(f"session: {doc['session']}")
    return code


def cmd_prepare(args) -> int:
    """Compile the kernels and cache the phantom's fields and meshes, once after install
    (``console/app/prepare.py``)."""
    from .app.prepare import prepare

    prepare(lambda: _load(args), args.source, args.margin)
    return 0


def cmd_sweep(args) -> int:
    """``sweep SPEC``, the quick form (``--anatomy ... --out``), or ``sweep report RESULTS``."""
    from .app import sweep

    pos = list(args.positional)
    if pos[:1] == ["report"]:
        return _sweep_report(args, pos[1:])
    if len(pos) > 1:
        raise _InputError(f"sweep: one SPEC file, got {pos}")
    if pos:
        quick = [o for o in ("surgeon", "tau0", "tauf", "lam", "vf", "seeds")
                 if getattr(args, o) is not None]
        if quick or args.out:
            raise _InputError(f"sweep SPEC: the grid is in the file; drop --{', --'.join(quick)}"
                              f"{' --out' if args.out else ''}")
        spec = sweep.load_spec(pos[0])
        if args.address:
            spec = dataclasses.replace(spec, address=args.address)
    else:
        if not args.out:
            raise _InputError("sweep: give a SPEC file, or the quick form with --out "
                              "RESULTS.parquet (see vfconsole sweep --help)")
        spacing = tuple(args.spacing) if args.spacing else None
        spec = sweep.quick_spec(args.source, args.surgeon or "novice,expert",
                                args.tau0 or "1", args.tauf or "4", args.lam or "1",
                                args.vf or "on,off", args.seeds or 1, args.out, args.address,
                                args.labels, spacing, args.header)
    sweep.import_ray(local=not spec.address)  # the install hint (exit 2) before the slow steps

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    try:
        outcome = sweep.run_sweep(spec, progress=True, log=log)
    except KeyboardInterrupt:  # before the trials started: nothing was written
        log("interrupted before any trial ran")
        return 130
    if outcome.interrupted:
        log(f"interrupted: {outcome.rows} finished row(s) in {outcome.out}; run the same "
            "command again to resume")
        return 130
    if args.json:
        print(json.dumps(outcome.doc()))
        return 0
    print(f"sweep: {outcome.rows} rows ({outcome.failed} failed) in {outcome.out}; ran "
          f"{outcome.ran} now, {outcome.skipped} finished before, {outcome.retried} retried")
    print(f"ray: {outcome.ray['address']}, {len(outcome.ray['nodes'])} node(s)")
    return 0


def _sweep_report(args, pos: list[str]) -> int:
    from .app import sweep_report

    if len(pos) != 1:
        raise _InputError("sweep report RESULTS: one results file (.parquet)")
    results = Path(pos[0])
    out = Path(args.out) if args.out else results.with_suffix(".html")
    doc = sweep_report.write_report(results, out)
    if args.export_preset:
        preset_doc = sweep_report.write_preset(doc, args.export_preset)
        print(f"preset {preset_doc['name']}: {args.export_preset} "
              f"({len(preset_doc['anatomies'])} anatomies chosen)", file=sys.stderr)
    if args.json:
        print(json.dumps({"report": str(out), "rows": doc["rows"],
                          "best": doc["best"], "preset": args.export_preset}))
    else:
        print(f"report: {out} ({doc['rows']} rows)")
    return 0


def _top_of(seg, name: str) -> np.ndarray:
    """Image-frame centre (mm) of the most superior (+z) voxel of segment ``name``."""
    ijk = np.argwhere(seg.mask(name))
    pts = ijk @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
    return pts[np.argmax(pts[:, 2])]


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from .anatomy.sdf import DEFAULT_MARGIN_MM

    parser = argparse.ArgumentParser(
        prog="vfconsole",
        description="Operator console for haptic-assisted cooperative robot drilling: "
                    "segmentation -> signed distance fields -> virtual-fixture force.",
    )
    parser.add_argument("--version", action="version", version=f"vfconsole {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run", help="start the console (loop + 3D scene + REST API on localhost)",
        description="Load the anatomy (the embedded phantom by default) and its distance "
                    "fields, run the admittance loop in a thread against the backend, and "
                    "serve the console (viser 3D scene and panels) and the REST API on "
                    "localhost. Ctrl-C holds the robot and stops.")
    _source_args(run, default="phantom")
    run.add_argument("--backend", default="sim", choices=["sim", "rems"],
                     help="robot backend: sim (the simulated REMS in-process, default) or "
                          "rems (the REMS, or `vfconsole sim-node`, over CRTK on ROS 1)")
    run.add_argument("--ns", default="/REMS/Research",
                     help="rems: the robot's CRTK namespace (default %(default)s)")
    run.add_argument("--rate", type=float, metavar="HZ",
                     help="loop rate; rems: the robot's stream rate, which paces the loop "
                          "(default: 200 rems, 1000 sim)")
    run.add_argument("--units", choices=["mm", "m"], default="mm",
                     help="rems: the robot's Cartesian length unit (the REMS: mm; SI CRTK "
                          "robots: m); checked against the robot's pose at start-up")
    run.add_argument("--calibration", metavar="FILE",
                     help="rems: the calibration (registration, pivot/hand-eye, load model); "
                          "required with a real robot")
    run.add_argument("--calibrate", action="store_true",
                     help="rems: calibrate in the console's wizard (Calibration tab): "
                          "--calibration FILE may be absent or incomplete (the wizard writes "
                          "it); until a complete calibration is applied there is no fixture "
                          "and no drilling (the robot's own compliance only)")
    run.add_argument("--fiducials", metavar="MARKUPS",
                     help="rems --calibrate: 3D Slicer markups (.mrk.json/.fcsv) of the pins "
                          "in the image, touched in this order (≥ 4, not in one plane)")
    run.add_argument("--landmark", metavar="MARKUPS",
                     help="rems --calibrate: markups whose first point is the verification "
                          "landmark (image)")
    run.add_argument("--tracker-prefix", default="/atracsys",
                     help="rems --calibrate: the tracker's CRTK topics "
                          "<prefix>/<marker>/measured_cp (default %(default)s)")
    run.add_argument("--tracker-markers", nargs=2, default=["drill", "ref"],
                     metavar=("DRILL", "REF"),
                     help="rems --calibrate: the drill and reference marker names "
                          "(default: drill ref)")
    run.add_argument("--tracker-units", choices=["mm", "m"], default="mm",
                     help="rems --calibrate: the tracker topics' length unit")
    run.add_argument("--registration-frame", choices=["robot", "tracker", "ref"],
                     default="robot",
                     help="the wizard's pin registration: robot (T_image_robot fixed, the "
                          "paper's chain; default), tracker, or ref (to the anatomy's "
                          "reference marker: the loop follows it live and holds, latching a "
                          "fault, when it is missing or stale > 100 ms)")
    run.add_argument("--sim-ground-truth", action="store_true",
                     help="rems against `vfconsole sim-node` only: take the geometry and "
                          "load model from the simulator (never for a real robot)")
    run.add_argument("--seed", type=int, default=0,
                     help="simulator seed (sensor noise; --sim-ground-truth: the sim node's "
                          "--seed)")
    run.add_argument("--host", default="127.0.0.1",
                     help="address to bind (default 127.0.0.1; any other, 127.0.0.2 "
                          "included, makes the page, its websocket and the API need the "
                          "token)")
    run.add_argument("--port", type=int, default=8080, help="console (viser) port")
    run.add_argument("--api-port", type=int, default=8081, help="REST API port")
    run.add_argument("--scene", choices=["auto", "full", "light"], default="auto",
                     help="the 3D scene's detail: light (no environment lighting, coarser "
                          "bone and anatomy meshes, half-resolution canvas) for a page drawn "
                          "without a GPU; auto (the default) picks light when this machine "
                          "has no GPU device")
    run.add_argument("--token", help="the token the page, its websocket and the API need "
                                     "(default: generated for a bind beyond 127.0.0.1/::1; "
                                     "given on loopback: required there too)")
    run.add_argument("--tls-cert", metavar="PEM",
                     help="serve HTTPS and WSS with this certificate (with --tls-key)")
    run.add_argument("--tls-key", metavar="PEM", help="the certificate's private key")
    run.add_argument("--allow-host", metavar="NAME", action="append",
                     help="another name the console is reached by (the Host header; e.g. "
                          "the DNS name in the certificate); repeatable")
    run.add_argument("--open-browser", action=argparse.BooleanOptionalAction, default=None,
                     help="open the console in the default browser (default: when there is "
                          "a display)")
    run.add_argument("--replay", metavar="SESSION",
                     help="replay a recorded session (folder name or unique prefix) through "
                          "the console: scene, plots, metrics; no robot, nothing commanded")
    run.add_argument("--sessions-dir", metavar="DIR",
                     help="where sessions are recorded and read (default: "
                          "$VFCONSOLE_SESSIONS or ./sessions)")
    run.add_argument("--summary", action="store_true",
                     help="print the pipeline summary (fields, a descent onto a structure) "
                          "and exit without serving")
    run.add_argument("--preset", default="dental_stone",
                     help="fixture parameters: dental_stone, temporal_bone, or a preset file "
                          "(JSON, e.g. from 'sweep report --export-preset'; then listed "
                          "with the others)")
    run.add_argument("--mode", default="paper", choices=["paper", "passive"],
                     help="compliance rule (docs/virtual-fixture.md)")
    run.add_argument("--burr-radius", type=float, default=1.0, metavar="MM",
                     help="burr radius (default 1.0)")
    run.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM, metavar="MM",
                     help=f"distance-field crop margin (default {DEFAULT_MARGIN_MM})")
    run.add_argument("--critical", nargs="+", metavar="NAME",
                     help="anatomies to guard (default: all but the drillable bone)")
    run.set_defaults(func=cmd_run)

    trial = sub.add_parser(
        "trial", help="run a headless trial against the simulator",
        description="The control loop against the simulated REMS, driven by a scripted "
                    "surgeon (novice: pushes into the target; expert: sweeps at a standoff; "
                    "or a CSV hand path t_s,x_mm,y_mm,z_mm), with drilling; prints the "
                    "trial metrics.")
    _source_args(trial, default="phantom")
    trial.add_argument("--scenario", default="novice", metavar="novice|expert|FILE",
                       help="the scripted surgeon: novice (pushes steadily into the target), "
                            "expert (sweeps over it at a 5 mm standoff) or a CSV hand path "
                            "t_s,x_mm,y_mm,z_mm in image mm (default %(default)s)")
    trial.add_argument("--surgeon", choices=["novice", "expert"],
                       help="instead of --scenario: the surgeon this population draws for "
                            "--seed (docs/surgeons.md)")
    trial.add_argument("--target", default="Bony Labyrinth", metavar="NAME",
                       help="the anatomy the scenario heads for (default Bony Labyrinth)")
    trial.add_argument("--vf", choices=["on", "off"], default="on",
                       help="the virtual fixture on or off (default %(default)s)")
    trial.add_argument("--mode", choices=["paper", "passive"], default="paper",
                       help="the compliance rule (docs/virtual-fixture.md; default "
                            "%(default)s)")
    trial.add_argument("--preset", default="dental_stone",
                       help="dental_stone, temporal_bone, or a preset file (JSON, e.g. from "
                            "'sweep report --export-preset')")
    trial.add_argument("--tau0", type=float, metavar="MM", help="override the preset's tau0")
    trial.add_argument("--tauf", type=float, metavar="MM", help="override the preset's tauf")
    trial.add_argument("--lam", type=float, metavar="X", help="override the preset's lambda")
    trial.add_argument("--seconds", type=float, metavar="S",
                       help="trial length (default: the scenario's)")
    trial.add_argument("--seed", type=int, default=0,
                       help="sensor-noise seed (with --surgeon: also the surgeon's draw)")
    trial.add_argument("--fast", action="store_true",
                       help="step as fast as it computes (same results for the same seed)")
    trial.add_argument("--burr-radius", type=float, default=1.0, metavar="MM",
                       help="burr radius in mm (default %(default)s)")
    trial.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM, metavar="MM",
                       help="distance-field crop margin")
    trial.add_argument("--json", action="store_true", help="one JSON document")
    trial.add_argument("--record", action="store_true",
                       help="record the trial as a session (see 'vfconsole sessions')")
    trial.add_argument("--sessions-dir", metavar="DIR",
                       help="where sessions go (default: $VFCONSOLE_SESSIONS or ./sessions)")
    trial.add_argument("--name", metavar="NAME", help="session name (default: trial-...)")
    trial.add_argument("--notes", metavar="TEXT", help="operator notes for the session")
    trial.add_argument("--subject", metavar="NAME",
                       help="who drilled, for the report's per-subject rows (default: the "
                            "scenario's name)")
    trial.set_defaults(func=cmd_trial)

    prep = sub.add_parser(
        "prepare", help="once after install: compile the kernels, cache the phantom's fields",
        description="Compile the console's numba kernels (about a minute and a half on 2 "
                    "cores) and build and cache the distance fields and meshes of SOURCE, so "
                    "that the first `vfconsole run` starts in seconds instead of compiling "
                    "first.")
    _source_args(prep, "phantom")
    prep.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM, metavar="MM",
                      help=f"distance-field crop margin (default {DEFAULT_MARGIN_MM}, as "
                           "`vfconsole run`)")
    prep.set_defaults(func=cmd_prepare)

    sw = sub.add_parser(
        "sweep", help="many headless trials on Ray; 'sweep report RESULTS' for the report",
        description="vfconsole sweep SPEC (a TOML file), or the quick form: --anatomy SOURCE "
                    "--surgeon novice,expert --tau0 0.5,1 --tauf 4 --lam 1,2 --vf on,off "
                    "--seeds N --out RESULTS.parquet (lists are comma-separated; the grid is "
                    "their product). Each trial is a Ray task (--fast); rows stream to the "
                    "Parquet file; re-running resumes. vfconsole sweep report RESULTS "
                    "[--out REPORT.html] [--export-preset FILE] writes the HTML report.")
    sw.add_argument("positional", nargs="*", metavar="SPEC | report RESULTS",
                    help="a sweep spec file (TOML, docs/surgeons.md), or 'report' and a "
                         "results file; none: the quick form from the options below")
    _source_args(sw, default="phantom")
    sw.add_argument("--surgeon", metavar="LIST", help="populations (default novice,expert)")
    sw.add_argument("--tau0", metavar="LIST", help="tau0 values, mm (default 1)")
    sw.add_argument("--tauf", metavar="LIST", help="tauf values, mm (default 4)")
    sw.add_argument("--lam", metavar="LIST", help="lambda values, 1/mm (default 1)")
    sw.add_argument("--vf", metavar="LIST", help="on, off or on,off (default on,off)")
    sw.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 (default 1)")
    sw.add_argument("--out", metavar="FILE",
                    help="the results (.parquet); with 'report': the HTML file (default "
                         "RESULTS with .html)")
    sw.add_argument("--address", metavar="ADDR",
                    help="join an existing Ray cluster (HOST:PORT, or auto); default: an "
                         "embedded local Ray")
    sw.add_argument("--export-preset", metavar="FILE",
                    help="report: write the chosen parameter set per structure as a preset "
                         "file (vfconsole run/trial --preset FILE)")
    sw.add_argument("--json", action="store_true",
                    help="one JSON document {rows, failed, out, ray: {address, nodes}}")
    sw.set_defaults(func=cmd_sweep)

    anatomy = sub.add_parser("anatomy", help="inspect segmentations").add_subparsers(
        dest="anatomy_command", required=True, metavar="ACTION")
    info = anatomy.add_parser("info", help="list the segments of SOURCE",
                              description="Each segment: name, label value, voxel count, "
                                          "volume (mm3), bounding box in image mm (LPS).")
    _source_args(info)
    info.add_argument("--json", action="store_true", help="one JSON document")
    info.set_defaults(func=cmd_anatomy_info)

    sdf = sub.add_parser("sdf", help="signed distance fields").add_subparsers(
        dest="sdf_command", required=True, metavar="ACTION")
    build = sdf.add_parser("build", help="build the distance fields of SOURCE",
                           description="Signed distance per critical anatomy over its "
                                       "bounding box + margin: exact (int16 at 1 um) inside "
                                       "and near the surface, a coarse exact-sample level "
                                       "beyond. Without --out the fields go to the cache.")
    _source_args(build)
    build.add_argument("--out", metavar="DIR", help="write the fields to DIR")
    build.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM, metavar="MM",
                       help=f"crop margin (default {DEFAULT_MARGIN_MM}; >= largest tau_f + "
                            "burr radius)")
    build.add_argument("--critical", nargs="+", metavar="NAME",
                       help="anatomies to build (default: all but the drillable bone)")
    build.add_argument("--json", action="store_true", help="one JSON document")
    build.set_defaults(func=cmd_sdf_build)

    query = sdf.add_parser("query", help="query the fields in DIR at X Y Z (image mm)",
                           description="Distance from the burr surface (SDF - r_burr), unit "
                                       "direction away from each anatomy, far flag, nearest.")
    query.add_argument("dir", metavar="DIR", help="a folder written by 'sdf build --out'")
    for c in "xyz":
        query.add_argument(c, type=float, metavar=c.upper(),
                           help=f"{c} of the burr centre in image mm (LPS)")
    query.add_argument("--burr-radius", type=float, default=0.0, metavar="MM",
                       help="burr radius subtracted from the SDF (default 0)")
    query.add_argument("--json", action="store_true", help="one JSON document")
    query.set_defaults(func=cmd_sdf_query)

    export = sdf.add_parser("export", help="write fields as NRRD (image frame) for 3D Slicer")
    export.add_argument("dir", metavar="DIR", help="a folder written by 'sdf build --out'")
    export.add_argument("anatomy", nargs="+", metavar="NAME", help="anatomy names, or 'all'")
    export.add_argument("--out", required=True, metavar="PATH",
                        help="NRRD file (one anatomy) or folder (several)")
    export.set_defaults(func=cmd_sdf_export)

    from .robots.sim_node import add_sim_node_parser

    add_sim_node_parser(sub)
    from .calibration.commands import add_calibrate_parser

    add_calibrate_parser(sub)
    from .session.commands import add_sessions_parser

    add_sessions_parser(sub)
    return parser


#: When :func:`main` began (perf_counter s): start-up's clock (``vfconsole run``'s steps).
_T_MAIN = time.perf_counter()


def main(argv: list[str] | None = None) -> int:
    global _T_MAIN
    _T_MAIN = time.perf_counter()
    parser = build_parser()
    args = parser.parse_args(argv)
    from .anatomy.sdf import SDFError
    from .anatomy.segmentation import SegmentationError
    from .app.network import BindError

    try:
        return args.func(args)
    except (SegmentationError, SDFError, _InputError, KeyError, ValueError,
            BindError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"vfconsole: error: {msg}", file=sys.stderr)
        return EXIT_INPUT_ERROR


if __name__ == "__main__":
    sys.exit(main())
