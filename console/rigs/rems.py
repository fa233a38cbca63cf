"""The loop wired to the REMS over CRTK/ROS 1 (``vfconsole run --backend rems``).

The geometry comes from a calibration file (:mod:`.calibration_file`), from nothing yet
(``--calibrate``: the console's wizard makes it; the loop knows no geometry until a
calibration is applied), or, only against ``vfconsole sim-node``, from the simulator's own
model (``--sim-ground-truth``). ROS is imported only through the backends
(``console/robots/rems.py``, ``sim_node.py``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams
from ..frames import invert
from ..loop import LoopConfig, no_compensation
from .calibration_file import rig_calibration_or_none
from .placement import ground_truth_compensation, place_anatomy
from .wiring import wire_loop


@dataclass
class RemsRig:
    """The loop wired to the REMS over CRTK/ROS 1 (the counterpart of
    :class:`~console.rigs.sim.SimRig`).

    ``geometry_source``: ``"sim-ground-truth"``, ``"calibration <file>"`` or, with
    ``--calibrate`` before a calibration is applied, ``"uncalibrated: <why>"``.
    ``hand``: the sim node's virtual hand (:class:`~console.robots.sim_node.SimNodeHand`;
    ``--sim-ground-truth`` only), None with a real robot.
    """

    backend: object  # console.robots.rems.RemsBackend (imported lazily: ROS is optional)
    loop: object
    params: object
    drill: object
    metrics: object
    T_robot_image: np.ndarray
    geometry_source: str
    hand: object = None

    def close(self) -> None:
        """Unregister the hand's and the backend's topics (idempotent)."""
        if self.hand is not None:
            self.hand.close()
            self.hand = None
        self.backend.close()


def sim_ground_truth(seed: int, start: np.ndarray):
    """``(T_robot_image, p_ee_tip, compensate)`` from the model ``vfconsole sim-node --seed
    seed`` runs (``sim_node.make_sim``), the anatomy placed as :func:`sim_rig` places it."""
    from ..robots.sim_node import make_sim

    model = make_sim(seed)
    T_robot_image = place_anatomy(model, start)
    return T_robot_image, model.T_ee_tip[:3, 3].copy(), ground_truth_compensation(model)


def rems_rig(seg: Segmentation, fields: SDFSet, params: LiveParams, start: np.ndarray, *,
             ns: str, rate_hz: float, units: str, burr_radius_mm: float,
             calibration: str | None = None, calibrate: bool = False,
             sim_ground_truth_seed: int | None = None) -> RemsRig:
    """Connect to the REMS on ``ns`` and wire the loop.

    ``sim_ground_truth_seed``: take the geometry from the sim node's model of that seed (and
    drive its virtual hand); otherwise from the file ``calibration`` (with ``calibrate``,
    absent or incomplete is fine: no geometry, fixture off). ``start`` (3,) image mm: the
    burr's home (ground truth only). Raises RosUnavailable (the install hint),
    RuntimeError (no master, no robot, no sim node), UnitsError, or ValueError for a
    calibration file the loop cannot use.
    """
    from ..robots.rems import make_rems_backend

    ground_truth = sim_ground_truth_seed is not None
    geometry = None if ground_truth else \
        rig_calibration_or_none(calibration, burr_radius_mm, calibrate)
    backend = make_rems_backend(ns, rate_hz, units)
    hand = None
    try:
        if ground_truth:
            from ..robots.sim_node import SimNodeHand

            T_robot_image, p_ee_tip, compensate = sim_ground_truth(sim_ground_truth_seed,
                                                                   start)
            hand = SimNodeHand(ns, backend.config.connect_timeout_s)
            source = "sim-ground-truth"
        elif isinstance(geometry, str):  # --calibrate, nothing usable yet
            T_robot_image, p_ee_tip, compensate = np.eye(4), np.zeros(3), None
            source = geometry
            params = dataclasses.replace(params, vf_on=False)
        else:
            T_robot_image, p_ee_tip, compensate, source = geometry
        config = LoopConfig(T_image_robot=invert(T_robot_image), p_ee_tip=p_ee_tip,
                            gravity=compensate or no_compensation, rate_hz=rate_hz,
                            geometry_known=compensate is not None)
        parts = wire_loop(backend, seg, fields, params, config)
    except BaseException:
        if hand is not None:
            hand.close()
        backend.close()
        raise
    return RemsRig(backend, *parts, T_robot_image, source, hand)
