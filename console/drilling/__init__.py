"""Virtual drilling: bone removal by the burr, critical-anatomy damage, and trial metrics."""

from .metrics import TrialMetrics
from .volume import RADIUS_MAX_MM, DrillError, DrillVolume, RemovalResult

__all__ = ["DrillVolume", "DrillError", "RemovalResult", "RADIUS_MAX_MM", "TrialMetrics"]
