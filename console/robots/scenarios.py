"""Scripted surgeons: hand-target paths that drive the simulator's virtual hand in trials.

A scenario is a function of time returning where the surgeon's hand *wants* the burr to be
(the virtual hand's spring pulls the drill towards it). Paths are planned in the ``image``
frame (mm, LPS) from the anatomy, then mapped to the robot frame by the scene placement.

* ``novice``: starts in front of the target structure and pushes steadily towards it
  (through its surface and on, to ``overshoot_mm`` inside): without a fixture it breaches.
* ``expert``: sweeps back and forth over the structure at a safe standoff from its surface.

The approach direction is a parameter (default: from the superior side, downwards);
:func:`clear_approach` picks the one along which the path stays clear of other anatomies.
* ``replay``: a recorded hand-target path (CSV ``t_s,x_mm,y_mm,z_mm`` in image mm),
  interpolated linearly and held at its last point.
"""

from __future__ import annotations

import bisect
import csv
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..anatomy.segmentation import Segmentation

APPROACH_IMAGE = np.array([0.0, 0.0, -1.0])  # default: from the superior (+z) side, downwards

#: Candidate approach directions (image frame) a trial chooses from: the six axis directions
#: and the eight diagonals, i.e. every way into a block-shaped specimen.
CANDIDATE_APPROACHES = np.array(
    [[0, 0, -1], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]
    + [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


@dataclass(frozen=True)
class Scenario:
    """A hand-target path ``p_image(t)`` (mm) and the point the drill starts at."""

    name: str
    start_image: np.ndarray
    waypoints_t: np.ndarray  # (N,) s, increasing
    waypoints_image: np.ndarray  # (N, 3) mm

    def target(self, t_s: float) -> np.ndarray:
        """Hand-target point (3,) in image mm at time ``t_s`` (held before/after the path)."""
        t, p = self.waypoints_t, self.waypoints_image
        if t_s <= t[0]:
            return p[0].copy()
        if t_s >= t[-1]:
            return p[-1].copy()
        k = bisect.bisect_right(t, t_s) - 1  # t[k] <= t_s < t[k + 1]; called every tick
        f = (t_s - t[k]) / (t[k + 1] - t[k])
        return p[k] + f * (p[k + 1] - p[k])

    @property
    def duration_s(self) -> float:
        return float(self.waypoints_t[-1])


def structure_entry(seg: Segmentation, name: str, approach=APPROACH_IMAGE) -> np.ndarray:
    """Image point (3,) where a drill moving along ``approach`` first meets segment ``name``.

    Among the structure's voxels near the line through its centroid along ``approach``, the
    one farthest *against* the approach (the first reached), moved half a voxel outwards.
    """
    u = _unit(approach)
    pts = structure_points(seg, name)
    rel = pts - pts.mean(axis=0)
    off_line = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    h = float(seg.spacing_mm.max())
    near = off_line <= max(2.0 * h, off_line.min() + h)
    first = pts[near][np.argmin(pts[near] @ u)]
    return first - 0.5 * float(seg.spacing_mm.min()) * u


#: Voxel centres of each segment, by ``id`` of the segmentation, dropped with it: a trial
#: plans from them more than a dozen times (:func:`clear_approach`).
_POINTS: dict[int, dict] = {}


def structure_points(seg: Segmentation, name: str) -> np.ndarray:
    """(N, 3) image mm: the centres of segment ``name``'s voxels (read-only, cached)."""
    per = _POINTS.get(id(seg))
    if per is None:
        per = _POINTS[id(seg)] = {}
        weakref.finalize(seg, _POINTS.pop, id(seg), None)
    if name not in per:
        ijk = np.argwhere(seg.mask(name))
        if len(ijk) == 0:
            raise ValueError(f"segment {name!r} is empty")
        pts = ijk @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
        pts.setflags(write=False)
        per[name] = pts
    return per[name]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"approach direction {v.tolist()} must be a non-zero finite vector")
    return v / n


def novice(seg: Segmentation, target: str, start_height_mm: float = 8.0,
           speed_mm_s: float = 1.0, overshoot_mm: float = 3.0, hold_s: float = 3.0,
           approach=APPROACH_IMAGE) -> Scenario:
    """Push steadily from ``start_height_mm`` before the structure's surface to
    ``overshoot_mm`` inside it along ``approach`` at ``speed_mm_s``, then keep pushing there
    for ``hold_s``."""
    u = _unit(approach)
    entry = structure_entry(seg, target, u)
    start = entry - start_height_mm * u
    end = entry + overshoot_mm * u
    t_move = (start_height_mm + overshoot_mm) / speed_mm_s
    return Scenario("novice", start, np.array([0.0, t_move, t_move + hold_s]),
                    np.array([start, end, end]))


def expert(seg: Segmentation, target: str, standoff_mm: float = 5.0, width_mm: float = 6.0,
           passes: int = 4, speed_mm_s: float = 2.0, start_height_mm: float = 8.0,
           approach=APPROACH_IMAGE) -> Scenario:
    """Advance to ``standoff_mm`` before the structure's surface along ``approach``, then
    sweep ±``width_mm``/2 across it (perpendicular to the approach) ``passes`` times at
    ``speed_mm_s``."""
    u = _unit(approach)
    entry = structure_entry(seg, target, u)
    start = entry - start_height_mm * u
    above = entry - standoff_mm * u
    side = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 else [1.0, 0.0, 0.0])
    half = 0.5 * width_mm * side / np.linalg.norm(side)
    points = [start, above] + [above + (half if n % 2 == 0 else -half) for n in range(passes)]
    points.append(above)
    dists = np.linalg.norm(np.diff(points, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(dists / speed_mm_s)])
    return Scenario("expert", start, t, np.array(points))


def replay(path: str | Path) -> Scenario:
    """A recorded hand-target path: CSV with header ``t_s,x_mm,y_mm,z_mm`` (image mm)."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        t = np.array([float(r["t_s"]) for r in rows])
        p = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in rows])
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: not a hand-target path CSV with columns t_s,x_mm,y_mm,z_mm "
                         f"({exc})") from exc
    if len(t) < 1 or not np.all(np.isfinite(p)) or np.any(np.diff(t) <= 0):
        raise ValueError(f"{path}: needs at least one row, finite values and increasing t_s")
    return Scenario(f"replay:{path.name}", p[0], t - t[0], p)


def clear_approach(seg: Segmentation, fields, target: str, start_height_mm: float = 8.0,
                   candidates=CANDIDATE_APPROACHES) -> np.ndarray:
    """The approach (unit, image frame) whose path to ``target`` keeps farthest from the others.

    For each candidate, the straight path from ``start_height_mm`` before the entry point to
    the entry point is sampled every 0.25 mm; its clearance is the smallest distance from
    any *other* anatomy's field along it. Ties keep the earlier candidate (superior first).
    """
    others = [a for a, n in enumerate(fields.names) if n != target]
    best, best_clear = None, -np.inf
    for c in candidates:
        u = _unit(c)
        entry = structure_entry(seg, target, u)
        s = np.arange(0.0, start_height_mm + 1e-9, 0.25)
        path = entry - np.outer(s, u)
        d, _, _, _ = fields.query_batch(path)
        clear = float(d[:, others].min()) if others else np.inf
        if clear > best_clear + 1e-9:
            best, best_clear = u, clear
    return best
