"""Benchmark: per-tick distance query of all anatomies from Python, against scipy.

Ours: one call of the compiled ``query_point`` (every anatomy: the two-level field — fine
bricks near the surface blended into the coarse level beyond — central-difference direction
where d < τf max, far flag, nearest) with preallocated outputs, as the 1 kHz loop calls it;
also with central differences at every distance. Baseline, on the same fields reconstructed
at full resolution: ``scipy.ndimage.map_coordinates`` (order 1) of each anatomy's crop at the
point and at the six central-difference points (the same work on one level).
Both are timed per call at points scattered near the anatomies (cold caches: each call lands
somewhere else), median and p99 in µs and the ratio; ours also along a drill path (1 kHz
ticks at 10 mm/s), which is what a control tick sees. Target: p99 ≤ 5 µs. A call from Python
also pays numba's dispatch (≈1–2 µs here), which the tick does not: the tick kernel calls
``query_point`` from compiled code. So the path is also timed that way, each call between two
reads of the monotonic clock inside one compiled loop (``in the kernel``), beside the same
timing of the exact reference, both with the cutoff at τf max (8 mm) and at the presets' τf
(4 mm): the tick passes the largest τf in force. Beside it, the
exact reference: the same query on the one-level fields (``stride=1``, the exact field at
every voxel), its timing and the largest differences from it along the path.
Direction continuity along the drill paths: the angle between the directions 0.02 mm apart
(every second tick), for every anatomy whose burr-surface distance is in the active zone
(0 < d < τf max) at both ends; p99 and max. Target: p99 ≤ 3°.

    python bench/sdf_query.py [--source phantom|rt143|ear3] [--data DIR] [--n 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.anatomy.sdf import DELTA, build_sdf, query_point  # noqa: E402
from console.control.compiled import monotonic_s  # noqa: E402
from console.control.virtual_fixture import PRESETS, TAU_F_MAX_MM  # noqa: E402


def _kernel_timer():
    """A compiled loop that times each ``query_point`` call as the tick kernel makes it
    (from compiled code, no dispatch): µs per call into ``out``."""
    from numba import njit

    @njit(cache=False)
    def timed_in_kernel(pts, r, geom, data, bricks, imeta, fmeta, dist, dirs, far, cutoff,
                        out):
        nearest = 0
        for n in range(pts.shape[0]):
            t = monotonic_s()
            nearest += query_point(pts[n], r, geom, data, bricks, imeta, fmeta, dist, dirs,
                                   far, cutoff)
            out[n] = (monotonic_s() - t) * 1e6
        return nearest

    return timed_in_kernel


def in_kernel_us(timer, path, r, kernel, A, cutoff, repeats: int = 3) -> np.ndarray:
    """Per-call µs of ``query_point`` along ``path`` timed inside compiled code, the median
    of ``repeats`` passes per point (the machine's interruptions are not the query's)."""
    dist, dirs, far = np.empty(A), np.empty((A, 3)), np.empty(A, np.bool_)
    out = np.empty(len(path))
    timer(path[:10], r, *kernel, dist, dirs, far, cutoff, out[:10])  # compile, warm
    runs = []
    for _ in range(repeats):
        timer(path, r, *kernel, dist, dirs, far, cutoff, out)
        runs.append(out.copy())
    return np.median(runs, axis=0)


def load_fields(args):
    from console.anatomy.sources import load_source

    if args.source == "phantom":
        seg = load_source("phantom")
    elif args.source == "ear3":
        data = Path(args.data)
        seg = load_source(data / "anatomy/stacks/ear3_512", data / "anatomy/labels.csv")
    else:
        data = Path(args.data)
        seg = load_source(data / "anatomy/stacks/RT143_256", data / "anatomy/labels.csv",
                          [0.192198])
    return seg, build_sdf(seg, progress=False), build_sdf(seg, progress=False, stride=1)


def scipy_query(fields, crops, p, burr_r):
    """The same per-anatomy distance + direction with map_coordinates (order 1)."""
    from scipy.ndimage import map_coordinates

    u = fields._geom[0:3, :3] @ p + fields._geom[0:3, 3]
    offsets = np.vstack([np.zeros(3), DELTA * np.eye(3), -DELTA * np.eye(3)])
    dist = np.empty(len(crops))
    for a, (vals, start) in enumerate(crops):
        coords = (u - start + offsets).T
        s = map_coordinates(vals, coords, order=1, mode="nearest")
        g = fields._geom[3:6, :3] @ (s[1:4] - s[4:7])
        g /= np.linalg.norm(g) or 1.0
        dist[a] = s[0] - burr_r
    return int(np.argmin(dist))


def timed(fn, points, repeat_warm=200):
    for p in points[:repeat_warm]:
        fn(p)
    ts = np.empty(len(points))
    clock = time.perf_counter_ns
    for n, p in enumerate(points):
        t = clock()
        fn(p)
        ts[n] = clock() - t
    return ts / 1000.0  # µs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="phantom", choices=["phantom", "rt143", "ear3"])
    default_data = os.environ.get("VFCONSOLE_DATA") or str(HERE.parent.parent / "shared/data")
    ap.add_argument("--data", default=default_data)
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--burr-radius", type=float, default=1.0)
    args = ap.parse_args()

    seg, fields, exact = load_fields(args)
    A = len(fields.names)
    rng = np.random.default_rng(0)
    # Points within a few mm of the anatomies: centres of random structure voxels + jitter.
    centres = []
    for name in fields.names:
        ijk = np.argwhere(seg.mask(name))
        pick = ijk[rng.integers(0, len(ijk), args.n // A + 1)]
        centres.append(pick @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3])
    points = np.concatenate(centres)[: args.n] + rng.normal(0, 3.0, (args.n, 3))
    points = np.ascontiguousarray(rng.permutation(points))
    # A drill path as the loop sees it: 1 kHz ticks at 10 mm/s, smooth random heading,
    # restarted every 2000 ticks at another of the scattered points.
    path = []
    for start in points[: max(1, args.n // 2000)]:
        heading = rng.normal(size=3)
        p = start.copy()
        for _ in range(2000):
            heading += rng.normal(0, 0.05, 3)
            p = p + 0.01 * heading / np.linalg.norm(heading)
            path.append(p)
    path = np.ascontiguousarray(path)

    dist, dirs, far = np.empty(A), np.empty((A, 3)), np.empty(A, np.bool_)
    kernel = fields.kernel_args  # (geom, data, bricks, imeta, fmeta)
    r = args.burr_radius

    cutoff = TAU_F_MAX_MM  # continuous directions wherever the fixture can use them

    def ours(p):
        return query_point(p, r, *kernel, dist, dirs, far, cutoff)

    def ours_all_smooth(p):
        return query_point(p, r, *kernel, dist, dirs, far, np.inf)

    crops = []
    for name in fields.names:
        vals, _ = fields.field(name)
        start = np.asarray(fields.levels(name)["crop_start"], np.float64)
        crops.append((vals.astype(np.float64), start))

    def baseline(p):
        return scipy_query(fields, crops, p, r)

    # Same nearest anatomy from both (inside the crops) before timing.
    agree = np.mean([ours(p) == baseline(p) for p in points[:500]])
    t_ours = timed(ours, points)
    t_smooth = timed(ours_all_smooth, points)
    t_path = timed(ours, path)
    t_scipy = timed(baseline, points[: max(2000, args.n // 10)])
    kernel_x = exact.kernel_args
    dist_x, dirs_x, far_x = np.empty(A), np.empty((A, 3)), np.empty(A, np.bool_)

    def reference(p):
        return query_point(p, r, *kernel_x, dist_x, dirs_x, far_x, cutoff)

    t_exact = timed(reference, points)
    t_exact_path = timed(reference, path)
    timer = _kernel_timer()
    k_ours = in_kernel_us(timer, path, r, kernel, A, cutoff)
    k_exact = in_kernel_us(timer, path, r, kernel_x, A, cutoff)
    # The tick passes the largest τf in force (exact_below_mm), the presets' 4 mm by default.
    tauf_preset = max(p.tauf_mm for p in PRESETS.values())
    k_preset = in_kernel_us(timer, path, r, kernel, A, tauf_preset)
    k_exact_preset = in_kernel_us(timer, path, r, kernel_x, A, tauf_preset)
    # Along the path: continuity, and the differences from the exact reference.
    d_p, v_p, f_p, _ = fields.query_batch(path, r)
    d_x, v_x, f_x, _ = exact.query_batch(path, r)
    active = (~f_p) & (d_p > 0) & (d_p < TAU_F_MAX_MM)
    both = active[2:] & active[:-2]
    both[1999::2000] = both[1998::2000] = False  # a restart is not a step
    cosang = np.clip(np.einsum("nai,nai->na", v_p[2:], v_p[:-2]), -1.0, 1.0)
    step_deg = np.degrees(np.arccos(cosang[both]))
    cosx = np.clip(np.einsum("nai,nai->na", v_p, v_x), -1.0, 1.0)
    ref_deg = np.degrees(np.arccos(cosx[active]))
    ref_err = np.abs(d_p - d_x)[active]
    med_o, p99_o = np.median(t_ours), np.percentile(t_ours, 99)
    med_s, p99_s = np.median(t_scipy), np.percentile(t_scipy, 99)
    print(f"{args.source}: {A} anatomies ({', '.join(fields.names)}), {len(points)} points")
    print(f"  ours  query_point (smooth below tau_f max {cutoff} mm) median {med_o:7.2f} us"
          f"   p99 {p99_o:7.2f} us   (target p99 <= 5 us)")
    print(f"  ours along a drill path (1 kHz, 10 mm/s): median {np.median(t_path):7.2f} us"
          f"   p99 {np.percentile(t_path, 99):7.2f} us   (from Python: with numba dispatch)")
    print(f"  ours along the path, in the kernel (as the tick calls it): median "
          f"{np.median(k_ours):7.2f} us   p99 {np.percentile(k_ours, 99):7.2f} us   (target p99 "
          f"<= 5 us); exact reference the same way: median {np.median(k_exact):7.2f} us   p99 "
          f"{np.percentile(k_exact, 99):7.2f} us; ours/exact p99 "
          f"{np.percentile(k_ours, 99) / np.percentile(k_exact, 99):.2f}x")
    print(f"  the same at the presets' tau_f {tauf_preset} mm (the tick's cutoff follows the "
          f"tau_f in force): median {np.median(k_preset):7.2f} us   p99 "
          f"{np.percentile(k_preset, 99):7.2f} us; exact reference median "
          f"{np.median(k_exact_preset):7.2f} us   p99 {np.percentile(k_exact_preset, 99):7.2f}"
          f" us; ours/exact p99 "
          f"{np.percentile(k_preset, 99) / np.percentile(k_exact_preset, 99):.2f}x")
    print(f"  ours, smooth directions at every distance median {np.median(t_smooth):7.2f} us"
          f"   p99 {np.percentile(t_smooth, 99):7.2f} us")
    print(f"  exact reference (stride 1) query_point median {np.median(t_exact):7.2f} us"
          f"   p99 {np.percentile(t_exact, 99):7.2f} us; along the path p99 "
          f"{np.percentile(t_exact_path, 99):7.2f} us; ours/exact p99 on the path "
          f"{np.percentile(t_path, 99) / np.percentile(t_exact_path, 99):.2f}x")
    if step_deg.size:
        print(f"  direction change per 0.02 mm along the paths, active zone (0 < d < "
              f"{TAU_F_MAX_MM} mm), {step_deg.size} steps: p99 {np.percentile(step_deg, 99):.3f}"
              f" deg, max {step_deg.max():.2f} deg (target p99 <= 3 deg); against the exact "
              f"reference on the path: angle p99 {np.percentile(ref_deg, 99):.3f} max "
              f"{ref_deg.max():.2f} deg, |distance| max {ref_err.max():.4f} mm")
    print(f"  scipy map_coordinates (base) median {med_s:7.2f} us   p99 {p99_s:7.2f} us")
    print(f"  ratio scipy/ours: median {med_s / med_o:.0f}x, p99 {p99_s / p99_o:.0f}x; "
          f"nearest anatomy agrees on {agree * 100:.1f} % of points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
