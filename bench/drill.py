"""Benchmark: per-tick bone removal (``DrillVolume.remove_sphere``) against plain numpy.

The path: 1 kHz ticks with the drill on, into the dental-stone phantom from above the top
face: a plunge at 5 mm/s, then back-and-forth milling strokes at 8 mm/s that step sideways
and deeper, with a 9 Hz, 0.05 mm hand tremor on top (what a control tick sees: each tick
moves the burr ≈ 0.005–0.01 mm). Burr radius 2 mm; the phantom at 0.2 mm and at 0.1 mm.

Timed per call on the same path, each implementation on its own volume in its own pass:

* ``remove_sphere``: the API (validation, kernel, a ``RemovalResult``);
* ``remove_sphere_counts``: the loop's allocation-free call (counts in a preallocated buffer);
* ``full scan``: the same kernel with its memory of the previous sphere switched off
  (``incremental = False``): every voxel of the sphere visited every call;
* baseline ``numpy``: the same removal vectorised over the sphere's index bounding box
  (voxel centres → image mm, distance test, state update, per-anatomy ``bincount``, dirty
  chunks and changed box from ``argwhere``).

Plus the jump case: spheres in fresh stone with nothing removed yet (a teleporting
simulator, or the first contact of a jump): the whole sphere changes in one call.
Median, p99 and max in µs, and numpy's time over ours. Target: p99 ≤ 50 µs per call.

    python bench/drill.py [--spacing 0.2 0.1] [--seconds 4] [--radius 2]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.drilling import DrillVolume  # noqa: E402
from console.drilling.volume import DAMAGED, INTACT, REMAINING, REMOVED  # noqa: E402

TICK_S = 1e-3


def drill_path(seconds: float, radius: float, seed: int = 0) -> np.ndarray:
    """(N, 3) burr centres (image mm), one per 1 ms tick: plunge, then milling strokes."""
    top = 12.5
    start = np.array([6.0, 4.0, top + radius + 0.5])
    pts = [start]
    plunge = start - [0.0, 0.0, radius + 0.5 + 2.0]  # 2 mm into the stone
    legs = [(plunge, 5.0)]
    p = plunge.copy()
    for n in range(200):  # strokes along x, stepping 0.8 mm in y and 0.15 mm down
        p = p + [8.0 if n % 2 == 0 else -8.0, 0.0, -0.1]
        legs.append((p.copy(), 8.0))
        p = p + [0.0, -0.8, -0.05]
        legs.append((p.copy(), 6.0))
    ticks = int(seconds / TICK_S)
    cur = start
    for end, speed in legs:
        n = max(1, int(np.linalg.norm(end - cur) / (speed * TICK_S)))
        pts.extend(cur + (end - cur) * (np.arange(1, n + 1)[:, None] / n))
        cur = end
        if len(pts) > ticks:
            break
    path = np.array(pts[:ticks])
    t = np.arange(len(path)) * TICK_S
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    tremor = 0.05 * np.sin(2 * np.pi * 9.0 * t[:, None] + phase)
    return path + tremor


class NumpyDrill:
    """The baseline: the same removal, vectorised with numpy over the sphere's index box."""

    def __init__(self, vol: DrillVolume) -> None:
        self.state = vol.state.copy()
        self.crit = vol.critical_index.copy()
        self.T = vol.T_image_ijk
        self.Ti = vol.T_ijk_image
        self.half = np.linalg.norm(self.Ti[:3, :3], axis=1)  # index half-extent per mm
        self.shape = np.asarray(self.state.shape)
        self.A = len(vol.names)
        self.shift = vol.chunk_shift
        self.dirty = np.zeros(vol.chunk_grid_shape, bool)

    def remove_sphere(self, p: np.ndarray, r: float):
        u = self.Ti[:3, :3] @ p + self.Ti[:3, 3]
        lo = np.maximum(np.ceil(u - r * self.half), 0).astype(int)
        hi = np.minimum(np.floor(u + r * self.half), self.shape - 1).astype(int)
        if np.any(lo > hi):
            return np.zeros(self.A + 1, np.int64), None
        ii, jj, kk = (np.arange(lo[d], hi[d] + 1) for d in range(3))
        M, o = self.T[:3, :3], self.T[:3, 3] - p
        # Voxel centres relative to p, (ni, nj, nk) per component, by broadcasting.
        q = [o[c] + M[c, 0] * ii[:, None, None] + M[c, 1] * jj[None, :, None]
             + M[c, 2] * kk[None, None, :] for c in range(3)]
        inside = q[0] ** 2 + q[1] ** 2 + q[2] ** 2 <= r * r
        box = tuple(slice(a, b + 1) for a, b in zip(lo, hi, strict=True))
        sub = self.state[box]
        rem = inside & ((sub & REMAINING) != 0)
        dmg = inside & ((sub & INTACT) != 0)
        counts = np.bincount(self.crit[box][dmg], minlength=self.A + 1)
        counts[0] = np.count_nonzero(rem)
        sub[rem] = (sub[rem] & ~REMAINING) | REMOVED
        sub[dmg] = (sub[dmg] & ~INTACT) | DAMAGED
        changed = np.argwhere(rem | dmg)
        if len(changed) == 0:
            return counts, None
        changed += lo
        self.dirty[tuple((changed >> self.shift).T)] = True
        return counts, (changed.min(0), changed.max(0))


def time_calls(fn, points: np.ndarray, r: float) -> np.ndarray:
    """Per-call wall time (µs) of fn(p, r) over points, GC off (as in the loop)."""
    clock = time.perf_counter_ns
    out = np.empty(len(points))
    gc.disable()
    try:
        for n, p in enumerate(points):
            t = clock()
            fn(p, r)
            out[n] = clock() - t
    finally:
        gc.enable()
    return out / 1000.0


def stats(ts: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(ts)), float(np.percentile(ts, 99)), float(ts.max())


def bench_spacing(spacing: float, seconds: float, r: float) -> None:
    t0 = time.perf_counter()
    seg = make_phantom(spacing)
    base = DrillVolume.from_segmentation(seg)
    print(f"\nphantom at {spacing} mm: grid {seg.shape}, "
          f"{np.prod(seg.shape) / 1e6:.1f} M voxels, built in {time.perf_counter() - t0:.2f} s;"
          f" burr r = {r} mm")
    path = drill_path(seconds, r)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / TICK_S
    print(f"path: {len(path)} ticks at 1 kHz, speed median {np.median(speed):.1f} mm/s "
          f"(p1–p99 {np.percentile(speed, 1):.1f}–{np.percentile(speed, 99):.1f})")

    def fresh():
        return DrillVolume.from_segmentation(seg)

    api, counts, full = fresh(), fresh(), fresh()
    full.incremental = False
    ref = NumpyDrill(base)
    # Compile/load the kernels and warm the caches on a throwaway volume.
    warm = fresh()
    for p in path[:200]:
        warm.remove_sphere(p, r)
        warm.remove_sphere_counts(p, r)
    NumpyDrill(base).remove_sphere(path[0], r)

    # One whole pass per implementation, as the loop would run it (interleaving calls
    # tick by tick would let numpy's large temporaries evict the others' cache lines).
    ts = np.array([time_calls(fn, path, r) for fn in (
        api.remove_sphere, counts.remove_sphere_counts, full.remove_sphere_counts,
        ref.remove_sphere)])
    same = (np.array_equal(api.state, ref.state) and np.array_equal(api.state, counts.state)
            and np.array_equal(api.state, full.state))
    print(f"drilled {api.removed_volume_mm3:.1f} mm³ ({api.removed_voxels} voxels, "
          f"{api.removed_voxels / len(path):.0f} per tick); damage "
          f"{ {k: round(v, 3) for k, v in api.damage_mm3().items()} }; "
          f"final states identical to numpy's: {same}")
    names = ["remove_sphere (API)", "remove_sphere_counts", "full scan (no memory)",
             "numpy baseline"]
    base_med, base_p99, _ = stats(ts[3])
    print(f"{'along the path':26s} {'median µs':>10s} {'p99 µs':>9s} {'max µs':>9s} "
          f"{'numpy/ours (median, p99)':>26s}")
    for name, row in zip(names, ts, strict=True):
        med, p99, mx = stats(row)
        print(f"{name:26s} {med:10.1f} {p99:9.1f} {mx:9.1f} "
              f"{base_med / med:12.1f}× {base_p99 / p99:10.1f}×")

    # Jump case: each call lands in untouched stone (whole sphere removed at once).
    rng = np.random.default_rng(1)
    jumps = np.column_stack([rng.uniform(-16, 16, 300), rng.uniform(-11, 11, 300),
                             rng.uniform(-8, 9, 300)])
    jumps = jumps[np.argsort(jumps[:, 2])]
    ours, ref2 = fresh(), NumpyDrill(base)
    tj = np.array([time_calls(fn, jumps, r) for fn in (ours.remove_sphere,
                                                       ref2.remove_sphere)])
    (m0, q0, x0), (m1, q1, _) = stats(tj[0]), stats(tj[1])
    print(f"{'jumps into fresh stone':26s} {m0:10.1f} {q0:9.1f} {x0:9.1f} "
          f"{m1 / m0:12.1f}× {q1 / q0:10.1f}×   (numpy: median {m1:.0f}, p99 {q1:.0f} µs;"
          f" {ours.removed_voxels / len(jumps):.0f} voxels per call)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, nargs="+", default=[0.2, 0.1])
    ap.add_argument("--seconds", type=float, default=4.0, help="path length in seconds")
    ap.add_argument("--radius", type=float, default=2.0)
    args = ap.parse_args()
    print(f"numpy {np.__version__}; target p99 ≤ 50 µs per call")
    for s in args.spacing:
        bench_spacing(s, args.seconds, args.radius)
    return 0


if __name__ == "__main__":
    sys.exit(main())
