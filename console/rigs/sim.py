"""The loop wired to the simulated REMS over one anatomy (trials and ``vfconsole run``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams, ParamStore
from ..drilling.metrics import TrialMetrics
from ..drilling.volume import DrillVolume
from ..frames import invert
from ..loop import ControlLoop, LoopConfig
from ..robots.sim import SimConfig, SimulatedREMS
from ..robots.sim_physics import ForceSensor, HandSpring
from .placement import ground_truth_compensation, place_anatomy
from .wiring import wire_loop


@dataclass
class SimRig:
    """The loop wired to a simulated REMS over one anatomy (what trials and the console run).

    ``T_robot_image``: where the anatomy sits in the robot frame (ground truth; a
    registration would estimate it).
    """

    sim: SimulatedREMS
    loop: ControlLoop
    params: ParamStore
    drill: DrillVolume
    metrics: TrialMetrics
    T_robot_image: np.ndarray


def sim_rig(seg: Segmentation, fields: SDFSet, params: LiveParams, start_image: np.ndarray,
            *, seed: int = 0, rate_hz: float = 1000.0, command: str = "compliance",
            clock=time.monotonic, hand: HandSpring | None = None) -> SimRig:
    """Simulator, placement, load compensation, drilling and metrics around one loop.

    ``start_image`` (3,) mm: the image point put at the burr's home position.
    ``params``: the loop's starting :class:`LiveParams` (names = the fields' names).
    ``hand``: the virtual hand's spring (None: the simulator's default grip).
    """
    config = SimConfig(sensor=ForceSensor(seed=seed), rate_hz=rate_hz)
    if hand is not None:
        config.hand = hand
    sim = SimulatedREMS(config)
    T_robot_image = place_anatomy(sim, start_image)
    config = LoopConfig(T_image_robot=invert(T_robot_image), p_ee_tip=sim.T_ee_tip[:3, 3],
                        gravity=ground_truth_compensation(sim), rate_hz=rate_hz,
                        command=command)
    parts = wire_loop(sim, seg, fields, params, config, clock)
    return SimRig(sim, *parts, T_robot_image)
