"""Scripted surgeons: hand-target paths that drive the simulator's virtual hand in trials.

A scenario is a function of time returning where the surgeon's hand *wants* the burr to be
(the virtual hand's spring pulls the drill towards it). Paths are planned in the ``image``
frame (mm, LPS) from the anatomy, then mapped to the robot frame by the scene placement.

* ``novice``: starts above the target structure and pushes steadily towards it (through its
  top surface and on, to ``overshoot_mm`` inside): without a fixture it breaches.
* ``expert``: sweeps back and forth over the structure at a safe standoff above its top.
* ``replay``: a recorded hand-target path (CSV ``t_s,x_mm,y_mm,z_mm`` in image mm),
  interpolated linearly and held at its last point.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..anatomy.segmentation import Segmentation

APPROACH_IMAGE = np.array([0.0, 0.0, -1.0])  # drilling from the superior (+z) side, downwards


@dataclass(frozen=True)
class Scenario:
    """A hand-target path ``p_image(t)`` (mm) and the point the drill starts at."""

    name: str
    start_image: np.ndarray
    waypoints_t: np.ndarray  # (N,) s, increasing
    waypoints_image: np.ndarray  # (N, 3) mm

    def target(self, t_s: float) -> np.ndarray:
        """Hand-target point (3,) in image mm at time ``t_s`` (held before/after the path)."""
        t = self.waypoints_t
        return np.array([np.interp(t_s, t, self.waypoints_image[:, a]) for a in range(3)])

    @property
    def duration_s(self) -> float:
        return float(self.waypoints_t[-1])


def structure_top(seg: Segmentation, name: str) -> np.ndarray:
    """Image point (3,) on the superior (+z) surface of segment ``name``, above its centre.

    The voxel of the structure with the highest z among those nearest (in x, y) to the
    structure's centroid column: the point a surgeon drilling from above reaches first.
    """
    ijk = np.argwhere(seg.mask(name))
    if len(ijk) == 0:
        raise ValueError(f"segment {name!r} is empty")
    pts = ijk @ seg.T_image_ijk[:3, :3].T + seg.T_image_ijk[:3, 3]
    centre = pts.mean(axis=0)
    h = float(seg.spacing_mm.max())
    column = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) <= max(
        2.0 * h, np.linalg.norm(pts[:, :2] - centre[:2], axis=1).min() + h)
    top = pts[column][np.argmax(pts[column, 2])]
    return top + np.array([0.0, 0.0, 0.5 * float(seg.spacing_mm[2])])


def novice(seg: Segmentation, target: str, start_height_mm: float = 8.0,
           speed_mm_s: float = 1.0, overshoot_mm: float = 3.0, hold_s: float = 3.0) -> Scenario:
    """Push steadily from ``start_height_mm`` above the structure's top to ``overshoot_mm``
    inside it at ``speed_mm_s``, then keep pushing there for ``hold_s``."""
    top = structure_top(seg, target)
    start = top - start_height_mm * APPROACH_IMAGE
    end = top + overshoot_mm * APPROACH_IMAGE
    t_move = (start_height_mm + overshoot_mm) / speed_mm_s
    return Scenario("novice", start, np.array([0.0, t_move, t_move + hold_s]),
                    np.array([start, end, end]))


def expert(seg: Segmentation, target: str, standoff_mm: float = 5.0, width_mm: float = 6.0,
           passes: int = 4, speed_mm_s: float = 2.0, start_height_mm: float = 8.0) -> Scenario:
    """Descend to ``standoff_mm`` above the structure's top, then sweep ±``width_mm``/2 across
    it (along image x) ``passes`` times at ``speed_mm_s``."""
    top = structure_top(seg, target)
    start = top - start_height_mm * APPROACH_IMAGE
    above = top - standoff_mm * APPROACH_IMAGE
    half = np.array([width_mm / 2.0, 0.0, 0.0])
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
