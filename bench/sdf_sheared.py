"""Benchmark: distance-field build of the embedded phantom on its orthogonal grid against the
same labels on a sheared (gantry-tilted) grid, side by side in one run.

The sheared versions keep the phantom's voxels and tilt its k axis by θ towards j (a gantry
tilt, ``T_image_ijk[:3, 2] = s·(0, sin θ, cos θ)``); their fields are built on the orthogonal
grid each anatomy's crop is resampled onto (docs/distance-fields.md "Sheared grids"). Per
case: the wall time of ``build_sdf`` (median of ``--repeat``), the peak memory it adds
(resident high-water mark, a fresh child process per case), the stored bytes and the voxels
of the grid the fields are built on (the crops, summed).

Compilation is not timed: each child first builds a tiny orthogonal and a tiny sheared
segmentation, which loads (or compiles into numba's disk cache) every kernel the build uses.

    python bench/sdf_sheared.py [--spacing 0.2] [--angles 15 25] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _tilted(seg, theta_deg: float):
    """``seg`` with its k axis tilted ``theta_deg`` towards j (the same voxels)."""
    import math

    import numpy as np

    from console.anatomy.segmentation import Segmentation

    T = seg.T_image_ijk.copy()
    s = float(np.linalg.norm(T[:3, 2]))
    t = math.radians(theta_deg)
    T[:3, 2] = [0.0, s * math.sin(t), s * math.cos(t)]
    return Segmentation(seg.layers, seg.segments, T, source=f"{seg.source} tilted {theta_deg}°")


def _warm_up() -> None:
    import numpy as np

    from console.anatomy.sdf import build_sdf
    from console.anatomy.segmentation import Segment, Segmentation

    lab = np.zeros((24, 24, 24), np.uint8)
    lab[9:14, 9:14, 9:14] = 1
    seg = Segmentation([lab], [Segment("x", 1, (0,), (1, 1, 1))], np.diag([0.2] * 3 + [1.0]))
    for theta in (0.0, 15.0):
        build_sdf(_tilted(seg, theta), margin_mm=0.5, progress=False).query_batch(
            np.zeros((2, 3)))


def _child(spacing: float, theta: float, repeat: int, out) -> None:
    import numpy as np

    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import build_sdf

    _warm_up()
    seg = make_phantom(spacing)
    if theta:
        seg = _tilted(seg, theta)
    rss0 = _rss_mb()
    walls = []
    for _ in range(repeat):
        t = time.perf_counter()
        fields = build_sdf(seg, progress=False)
        walls.append(time.perf_counter() - t)
    crops = sum(int(np.prod(fields.imeta[a, 7:10])) for a in range(len(fields.names)))
    res = fields.info.get("resampled")
    out.put({"theta_deg": theta, "wall_s": statistics.median(walls), "walls_s": walls,
             "peak_extra_mb": _rss_mb() - rss0, "stored_mb": fields.stored_bytes / 1e6,
             "segmentation_voxels": int(np.prod(seg.shape)), "crop_voxels": crops,
             "field_spacing_mm": res["spacing_mm"] if res else float(seg.spacing_mm.min()),
             "field_grid_shape": res["grid_shape"] if res else list(seg.shape),
             "coarse_stride": fields.info["coarse_stride"]})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=0.2)
    ap.add_argument("--angles", type=float, nargs="+", default=[15.0, 25.0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    ctx = mp.get_context("spawn")
    rows = []
    for theta in [0.0, *args.angles]:
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(args.spacing, theta, args.repeat, q))
        p.start()
        rows.append(q.get())
        p.join()
    print(f"{'tilt':>6} {'build s':>8} {'peak +MB':>9} {'stored MB':>9} {'crop Mvox':>9} "
          f"{'h mm':>6} {'k':>2}")
    for r in rows:
        print(f"{r['theta_deg']:6.1f} {r['wall_s']:8.3f} {r['peak_extra_mb']:9.0f} "
              f"{r['stored_mb']:9.1f} {r['crop_voxels'] / 1e6:9.2f} "
              f"{r['field_spacing_mm']:6.3f} {r['coarse_stride']:2d}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
