"""Where the burr starts and where the anatomy sits in the robot frame (image mm, robot mm)."""

from __future__ import annotations

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..frames import make_transform


def start_point(seg: Segmentation, height_mm: float = 5.0, stats=None) -> np.ndarray:
    """Image point (mm) above the middle of the drillable material, ``height_mm`` over its top.

    Where the burr starts: above the bone, so the operator drills down into it (image +z is
    superior in LPS). ``stats``: ``seg.stats()`` when the caller has it already.
    """
    stats = {s.name: s for s in (stats if stats is not None else seg.stats())}
    names = [s.name for s in seg.segments if s.drillable] or [s.name for s in seg.segments]
    boxes = [stats[n].bbox_mm for n in names if n in stats and stats[n].bbox_mm is not None]
    if not boxes:
        raise ValueError("the segmentation has no voxels to place the drill above")
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    centre = (lo + hi) / 2.0
    return np.array([centre[0], centre[1], hi[2] + height_mm])


def place_anatomy(sim, start_image: np.ndarray) -> np.ndarray:
    """``T_robot_image`` putting ``start_image`` (3,) image mm at the burr's home position of
    ``sim`` (a :class:`~console.robots.sim.SimulatedREMS`).

    The image axes are kept parallel to the robot's (image +z superior = robot up), so the
    surgeon drills "down" in both; the ground truth a registration would estimate.
    """
    return make_transform(np.eye(3), sim.tip_robot() - np.asarray(start_image))


def ground_truth_compensation(sim):
    """The load compensation hook ``(T_robot_ee, w_ee) -> w_ee`` of ``sim``'s own model: its
    exact drill load and sensor bias (the simulator until a calibration is applied; never for
    a real robot). The bias is constant: read once here, not every tick."""
    return sim.load_compensation()
