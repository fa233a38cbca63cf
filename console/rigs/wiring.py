"""The parts every rig puts around its loop: parameters, drill volume, metrics, the loop."""

from __future__ import annotations

import time
from typing import NamedTuple

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams, ParamStore
from ..drilling.metrics import TrialMetrics
from ..drilling.volume import DrillVolume
from ..loop import ControlLoop, LoopConfig


class LoopParts(NamedTuple):
    loop: ControlLoop
    params: ParamStore
    drill: DrillVolume
    metrics: TrialMetrics


def wire_loop(backend, seg: Segmentation, fields: SDFSet, params: LiveParams,
              config: LoopConfig, clock=time.monotonic) -> LoopParts:
    """A :class:`ControlLoop` on ``backend`` over ``fields``, with a :class:`ParamStore` of
    ``params`` (names = the fields' names), the drill volume of ``seg`` (critical = the
    fields' anatomies) and trial metrics at the first anatomy's τ0/τf."""
    drill = DrillVolume.from_segmentation(seg, critical=list(fields.names))
    ref = params.fixture[0]
    metrics = TrialMetrics(fields.names, ref.tau0_mm, ref.tauf_mm,
                           voxel_volume_mm3=seg.voxel_volume_mm3)
    store = ParamStore(params, clock=clock)
    loop = ControlLoop(backend, fields, store, config, drill, metrics, clock=clock)
    return LoopParts(loop, store, drill, metrics)
