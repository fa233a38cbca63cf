"""Optical trackers (docs/architecture.md, docs/safety.md): timestamped marker poses
``T_tracker_marker``.

* :mod:`.base` — the :class:`~.base.Tracker` protocol, :class:`~.base.MarkerPose` (validity
  as for the robot's readings: ``t_s == 0`` or ``valid == False`` is invalid, never zeros) and
  the staleness rule.
* :mod:`.sim_tracker` — the simulator's optical tracker (FusionTrack-like fiducial noise,
  dropouts, line of sight, a reference marker and a drill marker with ground truth), reading
  the robot pose from a :class:`~console.robots.sim.SimulatedREMS`. Pure: no threads.
* :mod:`.igtl` — an OpenIGTLink client for PLUS-served trackers (Atracsys). The only module
  here that owns a thread (its receive thread, stoppable, documented there).
"""

from .base import MarkerPose, Tracker, invalid_pose, mark_stale

__all__ = ["MarkerPose", "Tracker", "invalid_pose", "mark_stale"]
