"""Benchmark: distance-field build, ours against scipy's exact EDT, side by side in one run.

1. All critical anatomies of ``stacks/ear3_512`` (512×512×505, 0.096 mm): wall time of the
   build (loading the PNG stack is timed apart), peak memory, stored bytes, side by side with
   the exact reference (the one-level ``stride=1`` build) and, with ``--baseline-rev REV``,
   the same build of the code at git revision REV (run from ``git archive`` of its
   ``console/`` in a temporary folder). Targets: ≤ 3 s on 2 cores, ≤ 0.5 GB stored.
   ``build_sdf`` alone: the segmentation's content hash (the cache key, which
   :func:`load_or_build` computes before building) is timed apart.
   Accuracy of the stored field (``--no-accuracy`` skips it), on ``ear3_512`` and
   ``labelmaps/jhu_011.seg.nrrd``, every critical anatomy, by
   :func:`console.anatomy.accuracy.compare_with_exact`: at every voxel centre with exact SDF
   ≤ 10 mm (τf max + burr max), the signed distance error against the exact signed EDT of
   the same crop and the angle between the query's direction and the exact field's gradient
   (away from medial-axis ridges; the points left out are counted). Targets: |error| ≤ 0.02
   mm, angle p99 ≤ 1°, max ≤ 5°.
2. One label of a 256³ volume (``stacks/RT143_256``, Facial Nerve by default): the signed
   distance by ``scipy.ndimage.distance_transform_edt`` (outside − inside, the same half-voxel
   convention) on the whole volume, against ours on the same label, both on the whole volume
   (the kernel) and as the console builds it (cropped to bbox + margin). Target ≥ 100×.

Each measurement runs in a fresh child process so that its peak RSS is its own; times are the
median of ``--repeat`` runs. Compilation is not timed: numba's disk cache is filled first, and
each child loads the kernels on a tiny input before the clock starts.

    python bench/sdf_build.py [--data DIR] [--label "Facial Nerve"] [--repeat 3]
        [--baseline-rev REV]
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
        from console.anatomy.sources import load_source

        ear = read_png_stack(Path(data) / "anatomy/stacks/ear3_512", labels)
        t = time.perf_counter()
        rows = {"ear3_512": _accuracy(ear, margin)}
        del ear
        # Its values follow labels.csv (the shared data's README): Bone is drillable, the rest
        # its 15 critical anatomies.
        jhu = load_source(Path(data) / "anatomy/labelmaps/jhu_011.seg.nrrd",
                          Path(data) / "anatomy/labels.csv")
        rows["jhu_011"] = _accuracy(jhu, margin)
        out.put({"wall_s": time.perf_counter() - t, **rows})
        return
    if task in ("ear3_512", "ear3_512_exact"):
        t = time.perf_counter()
        seg = read_png_stack(Path(data) / "anatomy/stacks/ear3_512", labels)
        load_s = time.perf_counter() - t
        rss0 = _rss_mb()
        t = time.perf_counter()
        fields = build_sdf(seg, margin_mm=margin, progress=False,
                           stride=1 if task == "ear3_512_exact" else None)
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
    """The stored field against the exact one, per anatomy and pooled (see above)."""
    from console.anatomy.accuracy import compare_with_exact
    from console.anatomy.sdf import build_sdf

    fields = build_sdf(seg, margin_mm=margin, progress=False)
    rows, pooled = {}, None
    for name in fields.names:
        c = compare_with_exact(fields, seg, name, zone_mm=margin)
        rows[name] = {**c.summary(), "stride": fields.levels(name)["coarse_stride"]}
        pooled = c if pooled is None else pooled.merge(c)
    rows["all"] = {**pooled.summary(), "stride": rows[fields.names[0]]["stride"]}
    return rows


_BASELINE_CHILD = """
import json, sys, time
from pathlib import Path
import numpy as np
from console.anatomy.labels import read_label_table
from console.anatomy.png_stack import read_png_stack
from console.anatomy.sdf import build_sdf
from console.anatomy.segmentation import Segment, Segmentation
data, margin = sys.argv[1], float(sys.argv[2])
lab = np.zeros((24, 24, 24), np.uint8)
lab[9:14, 9:14, 9:14] = 1
for stride in (1, 4):
    seg = Segmentation([lab, lab.copy()], [Segment("x", 1, (0, 1), (1, 1, 1))],
                       np.diag([0.1] * 3 + [1.0]))
    build_sdf(seg, margin_mm=0.5, progress=False, stride=stride).query_batch(np.zeros((2, 3)))
labels = read_label_table(Path(data) / "anatomy/labels.csv")
seg = read_png_stack(Path(data) / "anatomy/stacks/ear3_512", labels)
t = time.perf_counter()
fields = build_sdf(seg, margin_mm=margin, progress=False)
wall = time.perf_counter() - t
print(json.dumps({"wall_s": wall, "stored_bytes": fields.stored_bytes,
                  "anatomies": len(fields.names)}))
"""


def measure_baseline(rev: str, data: str, margin: float, repeat: int) -> dict:
    """The ear3_512 build of the code at git revision ``rev`` (its ``console/`` extracted to a
    temporary folder and imported from there), median of ``repeat`` fresh processes after one
    that fills its numba cache."""
    import subprocess
    import tempfile

    root = HERE.parent
    tmp = Path(tempfile.mkdtemp(prefix="sdf-baseline-"))
    archive = subprocess.run(["git", "-C", str(root), "archive", rev, "console"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    env = {**os.environ, "PYTHONPATH": str(tmp)}
    runs = []
    for n in range(repeat + 1):
        res = subprocess.run([sys.executable, "-c", _BASELINE_CHILD, data, str(margin)],
                             check=True, capture_output=True, text=True, env=env, cwd=tmp)
        if n:  # the first run compiles the revision's kernels into its own cache
            runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    best = dict(runs[0])
    best["wall_s"] = statistics.median(r["wall_s"] for r in runs)
    best["runs_s"] = [round(r["wall_s"], 4) for r in runs]
    best["rev"] = rev
    return best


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
    ap.add_argument("--baseline-rev", default=None,
                    help="also build ear3_512 with the code at this git revision (the old build)")
    ap.add_argument("--no-accuracy", action="store_true",
                    help="skip the accuracy check against the exact field (≈1 min, 4 GB)")
    args = ap.parse_args()

    # Warm numba's on-disk cache so that no child pays for compilation.
    measure("ours_cropped", args.data, args.label, args.margin, 1)

    ear = measure("ear3_512", args.data, args.label, args.margin, args.repeat)
    exact = measure("ear3_512_exact", args.data, args.label, args.margin, args.repeat)
    old = (None if args.baseline_rev is None else
           measure_baseline(args.baseline_rev, args.data, args.margin, args.repeat))
    scipy_res = measure("scipy", args.data, args.label, args.margin, args.scipy_repeat)
    full = measure("ours_full", args.data, args.label, args.margin, args.repeat)
    crop = measure("ours_cropped", args.data, args.label, args.margin, args.repeat)
    acc = None if args.no_accuracy else measure("accuracy", args.data, args.label, args.margin,
                                                 1)
    doc = {"ear3_512": ear, "ear3_512_exact": exact, "ear3_512_old": old,
           "scipy_256": scipy_res, "ours_full_256": full,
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
    print(f"  exact reference (stride 1, one level): build {exact['wall_s']:.2f} s (median of "
          f"{exact['runs_s']}), peak +{exact['peak_extra_mb']:.0f} MB, stored "
          f"{exact['stored_bytes'] / 1e9:.3f} GB; ours/exact: build "
          f"{ear['wall_s'] / exact['wall_s']:.2f}x, stored "
          f"{ear['stored_bytes'] / exact['stored_bytes']:.2f}x")
    if old:
        print(f"  old build (git {old['rev']}): {old['wall_s']:.2f} s (median of "
              f"{old['runs_s']}), stored {old['stored_bytes'] / 1e9:.3f} GB; new/old: build "
              f"{ear['wall_s'] / old['wall_s']:.2f}x, stored "
              f"{ear['stored_bytes'] / old['stored_bytes']:.2f}x")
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
        for source in ("ear3_512", "jhu_011"):
            rows = acc[source]
            print(f"{source}: the stored field vs the exact field at every voxel centre with "
                  f"exact SDF <= {args.margin} mm (coarse stride {rows['all']['stride']}; "
                  "targets |error| <= 0.02 mm, angle p99 <= 1 deg, max <= 5 deg):")
            for name, r in rows.items():
                print(f"  {name:<27} {r['points']:>10} pts, ridge {r['ridge_points']:>8} "
                      f"({100 * r['ridge_fraction']:.2f} %); error {r['error_min_mm']:+.4f}"
                      f"..{r['error_max_mm']:+.4f} mm (p99 |e| {r['error_abs_p99_mm']:.4f}); "
                      f"angle p99 {r['angle_p99_deg']:.3f} max {r['angle_max_deg']:.2f} deg "
                      f"(with ridges: p99 {r['angle_p99_all_deg']:.3f} max "
                      f"{r['angle_max_all_deg']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
