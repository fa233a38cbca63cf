"""Benchmark: distance-field build, ours against scipy's exact EDT, side by side in one run.

1. All critical anatomies of ``stacks/ear3_512`` (512×512×505, 0.096 mm): wall time of the
   build (loading the PNG stack is timed apart), peak memory, stored bytes.
   Targets: ≤ 3 s on 2 cores, ≤ 0.5 GB stored. ``build_sdf`` alone: the segmentation's content
   hash (the cache key, which :func:`load_or_build` computes before building) is timed apart.
   Accuracy of the stored two-level field (``--no-accuracy`` skips it): at every voxel centre
   of every anatomy's crop, against the exact full-resolution field of the same mask (the
   one-level kernel, :func:`console.anatomy.edt.signed_distance`): the largest error where the
   fine level is alone (should be the int16 half step, 0.5 µm), the distance up to which every
   voxel is exact, and over the fixture-relevant rest (exact SDF < τf max + burr max = 10 mm)
   the largest over- and underestimate and the p99 |error|; per anatomy and the worst. The
   same for RT143_256 (stride 2). Voxel centres suffice: between them both fields are
   trilinear in each fine cell, and the blend only weights the coarse error down.
2. One label of a 256³ volume (``stacks/RT143_256``, Facial Nerve by default): the signed
   distance by ``scipy.ndimage.distance_transform_edt`` (outside − inside, the same half-voxel
   convention) on the whole volume, against ours on the same label, both on the whole volume
   (the kernel) and as the console builds it (cropped to bbox + margin). Target ≥ 100×.

Each measurement runs in a fresh child process so that its peak RSS is its own; times are the
median of ``--repeat`` runs. Compilation is not timed: numba's disk cache is filled first, and
each child loads the kernels on a tiny input before the clock starts.

    python bench/sdf_build.py [--data DIR] [--label "Facial Nerve"] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _warm_up() -> None:
    """Load every compiled kernel into this process (numba loads from its cache lazily)."""
    import numpy as np

    from console.anatomy.edt import signed_distance
    from console.anatomy.sdf import build_sdf
    from console.anatomy.segmentation import Segment, Segmentation

    lab = np.zeros((24, 24, 24), np.uint8)
    lab[9:14, 9:14, 9:14] = 1
    for stride in (1, 4):  # one exact level, and two levels (a grid this small defaults to one)
        T = np.diag([0.1] * 3 + [1.0])
        seg = Segmentation([lab, lab.copy()], [Segment("x", 1, (0, 1), (1, 1, 1))], T)
        fields = build_sdf(seg, margin_mm=0.5, progress=False, stride=stride)
        assert fields.levels("x")["coarse_stride"] == stride
        assert stride == 1 or fields.info["work"]["x"].get("fine_bricks"), "no band warmed"
        fields.query_batch(np.zeros((2, 3)))
    signed_distance(lab == 1, (1.0, 1.0, 1.0))


def _child(task: str, data: str, label: str, margin: float, out):
    import numpy as np

    from console.anatomy.edt import signed_distance
    from console.anatomy.labels import read_label_table
    from console.anatomy.png_stack import read_png_stack
    from console.anatomy.sdf import build_sdf

    if task != "scipy":
        _warm_up()

    labels = read_label_table(Path(data) / "anatomy/labels.csv")
    if task == "accuracy":
        ear = read_png_stack(Path(data) / "anatomy/stacks/ear3_512", labels)
        rt = read_png_stack(Path(data) / "anatomy/stacks/RT143_256", labels, 0.192198)
        t = time.perf_counter()
        rows = {"ear3_512": _accuracy(ear, margin), "RT143_256": _accuracy(rt, margin)}
        out.put({"wall_s": time.perf_counter() - t, **rows})
        return
    if task == "ear3_512":
        t = time.perf_counter()
        seg = read_png_stack(Path(data) / "anatomy/stacks/ear3_512", labels)
        load_s = time.perf_counter() - t
        rss0 = _rss_mb()
        t = time.perf_counter()
        fields = build_sdf(seg, margin_mm=margin, progress=False)
        wall = time.perf_counter() - t
        t = time.perf_counter()
        seg.content_hash()
        hash_s = time.perf_counter() - t
        out.put({"wall_s": wall, "load_s": load_s, "hash_s": hash_s,
                 "peak_extra_mb": _rss_mb() - rss0,
                 "stored_bytes": fields.stored_bytes, "anatomies": len(fields.names),
                 "per_anatomy_s": fields.info["per_anatomy_s"]})
        return
    seg = read_png_stack(Path(data) / "anatomy/stacks/RT143_256", labels, 0.192198)
    mask = seg.mask(label)
    spacing = seg.spacing_mm
    rss0 = _rss_mb()
    t = time.perf_counter()
    if task == "scipy":
        from scipy import ndimage

        raw = (ndimage.distance_transform_edt(~mask, sampling=spacing)
               - ndimage.distance_transform_edt(mask, sampling=spacing))
        np.sign(raw) * (np.abs(raw) - spacing.min() / 2)
    elif task == "ours_full":
        signed_distance(mask, spacing)
    elif task == "ours_cropped":
        build_sdf(seg, [label], margin_mm=margin, progress=False)
    out.put({"wall_s": time.perf_counter() - t, "peak_extra_mb": _rss_mb() - rss0,
             "shape": list(mask.shape)})


def _accuracy(seg, margin) -> dict:
    """Errors of the stored two-level field against the exact field, per anatomy (see above)."""
    import numpy as np

    from console.anatomy.edt import signed_distance
    from console.anatomy.sdf import _crop_mask, build_sdf, reconstruct_levels

    fields = build_sdf(seg, margin_mm=margin, progress=False)
    rows = {}
    for name in fields.names:
        lv = fields.levels(name)
        start = np.asarray(lv["crop_start"])
        mask = _crop_mask(seg, name, start, start + np.asarray(lv["crop_shape"]))
        ref = signed_distance(mask, seg.spacing_mm)
        values, _, weight = reconstruct_levels(fields, name)
        fine = weight >= 1.0
        rest = ~fine & (ref < 10.0)
        err = (values - ref)[rest]
        rows[name] = {
            "fine_max_um": float(np.abs(values[fine] - ref[fine]).max() * 1e3) if fine.any()
            else 0.0,
            "exact_below_mm": float(ref[~fine].min()) if (~fine).any() else float("inf"),
            "inside_all_exact": bool(fine[ref < 0].all()),
            "over_mm": float(err.max()) if err.size else 0.0,
            "under_mm": float(-err.min()) if err.size else 0.0,
            "p99_mm": float(np.percentile(np.abs(err), 99)) if err.size else 0.0,
            "stride": lv["coarse_stride"],
        }
        del ref, values, weight, mask
    return rows


def measure(task, data, label, margin, repeat):
    ctx = mp.get_context("spawn")
    runs = []
    for _ in range(repeat):
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(task, data, label, margin, q))
        p.start()
        res = q.get()
        p.join()
        runs.append(res)
    best = dict(runs[0])
    best["wall_s"] = statistics.median(r["wall_s"] for r in runs)
    best["runs_s"] = [round(r["wall_s"], 4) for r in runs]
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("VFCONSOLE_DATA") or str(HERE.parent.parent / "shared/data")
    ap.add_argument("--data", default=default_data)
    ap.add_argument("--label", default="Facial Nerve")
    ap.add_argument("--margin", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scipy-repeat", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-accuracy", action="store_true",
                    help="skip the accuracy check against the exact field (≈1 min, 4 GB)")
    args = ap.parse_args()

    # Warm numba's on-disk cache so that no child pays for compilation.
    measure("ours_cropped", args.data, args.label, args.margin, 1)

    ear = measure("ear3_512", args.data, args.label, args.margin, args.repeat)
    scipy_res = measure("scipy", args.data, args.label, args.margin, args.scipy_repeat)
    full = measure("ours_full", args.data, args.label, args.margin, args.repeat)
    crop = measure("ours_cropped", args.data, args.label, args.margin, args.repeat)
    acc = None if args.no_accuracy else measure("accuracy", args.data, args.label, args.margin,
                                                 1)
    doc = {"ear3_512": ear, "scipy_256": scipy_res, "ours_full_256": full,
           "ours_cropped_256": crop, "cpus": os.cpu_count(),
           "ratio_full": scipy_res["wall_s"] / full["wall_s"],
           "ratio_cropped": scipy_res["wall_s"] / crop["wall_s"], "accuracy": acc}
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"cores: {os.cpu_count()}")
    print(f"ear3_512, {ear['anatomies']} critical anatomies, margin {args.margin} mm: "
          f"build {ear['wall_s']:.2f} s (median of {ear['runs_s']}; target <= 3 s), "
          f"peak +{ear['peak_extra_mb']:.0f} MB, stored {ear['stored_bytes'] / 1e9:.3f} GB "
          f"(target <= 0.5 GB); PNG load {ear['load_s']:.2f} s (not in the build time)")
    print(f"  content hash of the segmentation {ear['hash_s']:.2f} s: not in the build time "
          "(build_sdf takes it from its caller; load_or_build computes it first, as the cache "
          "key, so a console start that misses the cache pays build + hash)")
    print(f"RT143_256 '{args.label}' signed distance, whole {scipy_res['shape']} volume:")
    print(f"  scipy distance_transform_edt (baseline) {scipy_res['wall_s']:.3f} s, "
          f"peak +{scipy_res['peak_extra_mb']:.0f} MB")
    print(f"  ours, whole volume                      {full['wall_s']:.3f} s, "
          f"peak +{full['peak_extra_mb']:.0f} MB   ratio {doc['ratio_full']:.0f}x")
    print(f"  ours, as built (cropped, int16)         {crop['wall_s']:.3f} s, "
          f"peak +{crop['peak_extra_mb']:.0f} MB   ratio {doc['ratio_cropped']:.0f}x "
          "(target >= 100x)")
    if acc:
        for source in ("ear3_512", "RT143_256"):
            rows = acc[source]
            print(f"{source} accuracy of the stored field vs the exact field (voxel centres; "
                  f"coarse stride {next(iter(rows.values()))['stride']}):")
            for name, r in rows.items():
                inside = "" if r["inside_all_exact"] else " (NOT every inside voxel)"
                print(f"  {name:<27} fine level max {r['fine_max_um']:.2f} um, exact below "
                      f"{r['exact_below_mm']:.3f} mm{inside};"
                      f" beyond, SDF < 10 mm: over {r['over_mm']:.4f}, under "
                      f"{r['under_mm']:.4f}, p99 |err| {r['p99_mm']:.4f} mm")
            worst = {key: max(r[key] for r in rows.values())
                     for key in ("fine_max_um", "over_mm", "under_mm", "p99_mm")}
            print(f"  worst: fine level {worst['fine_max_um']:.2f} um; exact below "
                  f"{min(r['exact_below_mm'] for r in rows.values()):.3f} mm; over "
                  f"{worst['over_mm']:.4f} mm (unsafe side; h/2 = "
                  f"{'0.048' if source == 'ear3_512' else '0.096'} mm), under "
                  f"{worst['under_mm']:.4f} mm, p99 |err| {worst['p99_mm']:.4f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
