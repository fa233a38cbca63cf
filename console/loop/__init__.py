"""The control loop: one tick reads the robot, computes the fixture, commands, publishes.

* :class:`ControlLoop` (``control_loop.py``): the tick, no thread; ``--fast`` trials call it
  directly.
* :class:`LoopThread` (``thread.py``): runs the tick at the loop rate on absolute deadlines.
* :class:`ReferenceTracking` (``reference.py``): ``T_image_robot`` from the reference
  marker's live pose.
* :class:`Snapshot`: what one tick publishes (the only state that crosses to the UI, the
  API and the recorder).

See ``docs/architecture.md`` (threads, what crosses between them) and ``docs/safety.md``.
"""

from .control_loop import (
    RESUME_GRACE_S,
    ControlLoop,
    GravityHook,
    LoopConfig,
    Snapshot,
    no_compensation,
)
from .reference import ReferenceTracking
from .thread import LoopThread

__all__ = ["RESUME_GRACE_S", "ControlLoop", "GravityHook", "LoopConfig", "LoopThread",
           "ReferenceTracking", "Snapshot", "no_compensation"]
