"""The command surface: what the operator's page and the REST API call.

* :class:`Console` (``console.py``): a running console over one rig — state, parameters,
  enable/disable/e-stop, the virtual hand, status. Thread-safe.
* :class:`~console.surface.replay.ReplayConsole` (``replay.py``): the same surface over a
  recorded session (reads only; every command that would reach a robot is refused).
* ``values.py``: what both faces share — :class:`CommandError`, checked values, slider
  bounds, JSON-safe documents; ``parameters.py``: the parameter document (read and change).
* ``calibration.py``: the calibration wizard in the console (the Calibration tab and
  ``/api/calibration``); ``recording.py``: session recording from the console.

Imports no UI, API or server module: ``console/ui`` and ``console/api`` depend on this
package, never the other way round (``docs/architecture.md``).
"""

from .console import (
    BACKENDS,
    SIM_GROUND_TRUTH_WARNING,
    UNCALIBRATED_WARNING,
    Console,
    ConsoleOptions,
    build_rig,
    initial_params,
)
from .values import PARAM_BOUNDS, CommandError

__all__ = ["BACKENDS", "PARAM_BOUNDS", "SIM_GROUND_TRUTH_WARNING", "UNCALIBRATED_WARNING",
           "CommandError", "Console", "ConsoleOptions", "build_rig", "initial_params"]
