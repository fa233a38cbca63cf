"""Rigs: the control loop wired to one backend over one anatomy.

A rig is everything a tick needs and nothing that serves it: the backend (the simulated
REMS in-process, or the REMS over CRTK/ROS 1), the :class:`~console.loop.ControlLoop` with
its :class:`~console.control.params.ParamStore`, the drill volume and the trial metrics, and
where the anatomy sits in the robot frame. Rigs start no thread: the command surface
(``console/surface``) and the headless trials (``console/app/trial.py``) run them.

* ``placement.py``: where the burr starts and where the anatomy sits (ground truth).
* ``sim.py``: :func:`sim_rig` (trials and ``vfconsole run``).
* ``rems.py``: :func:`rems_rig` (``--backend rems``: a calibration file or the sim node's
  ground truth).
* ``calibration_file.py``: a calibration file's geometry for the loop, or why not.
* ``replay.py``: a recorded session as per-sample arrays (``vfconsole run --replay``).
"""

from .placement import place_anatomy, start_point
from .sim import SimRig, sim_rig

__all__ = ["SimRig", "place_anatomy", "sim_rig", "start_point"]
