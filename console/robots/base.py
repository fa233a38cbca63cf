"""The backend protocol: what the control loop needs from a robot, in CRTK vocabulary.

Every backend (the simulated REMS, the real REMS over CRTK/ROS, a replay) speaks this
protocol, so the loop never knows which one it drives. Names follow CRTK
(https://crtk-robotics.readthedocs.io): ``measured_js/cp/cf``, ``setpoint_cp``,
``operating_state``, ``state_command``, ``servo_cf``, ``servo_cv``, ``move_cp``, ``move_jp``.

Conventions (``console/frames.py``): poses are ``T_robot_ee`` 4×4 in mm; wrenches are
``[fx, fy, fz (N), mx, my, mz (N·mm)]``; twists ``[vx, vy, vz (mm/s), wx, wy, wz (rad/s)]``;
both in the ``robot`` frame unless the name says otherwise. Each reading carries the time it
was measured (``t_s``, seconds on the console's monotonic clock); **``t_s == 0`` or
``valid == False`` means invalid data** (CRTK's convention): it is never replaced by zeros or
the last value — the safety layer decides what to do with it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


class OperatingState(enum.Enum):
    """CRTK operating states."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


STATE_COMMANDS = ("enable", "disable", "pause", "resume", "home")


def _finite(a: np.ndarray) -> bool:
    """All entries finite (read every tick: the method form is about twice as fast)."""
    return bool(np.isfinite(a).all())


def _frozen(a, shape, dtype=np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype).reshape(shape)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class StateReport:
    """``operating_state``: the CRTK state plus ``is_homed``/``is_busy``, at time ``t_s``."""

    state: OperatingState
    is_homed: bool
    is_busy: bool
    t_s: float


@dataclass(frozen=True)
class JointState:
    """``measured_js``: joint positions (mm for prismatic, rad for revolute) and velocities."""

    t_s: float
    position: np.ndarray
    velocity: np.ndarray
    names: tuple[str, ...] = ()
    valid: bool = True

    def __post_init__(self) -> None:
        n = len(np.ravel(self.position))
        object.__setattr__(self, "position", _frozen(self.position, (n,)))
        object.__setattr__(self, "velocity", _frozen(self.velocity, (n,)))

    @property
    def ok(self) -> bool:
        return self.valid and self.t_s > 0 and _finite(self.position)


@dataclass(frozen=True)
class Pose:
    """``measured_cp``/``setpoint_cp``: ``T_robot_ee`` (4×4, mm) at time ``t_s``.

    ``sample_t_s``: the time the robot sampled it on its own clock (s; a ROS header stamp),
    NaN where the backend has none. Only its differences are used (the speed estimate,
    ``loop/tick_kernel._measure_speed``): the robot's clock may be offset from ours.
    """

    t_s: float
    T: np.ndarray
    valid: bool = True
    sample_t_s: float = math.nan

    def __post_init__(self) -> None:
        object.__setattr__(self, "T", _frozen(self.T, (4, 4)))

    @property
    def ok(self) -> bool:
        return self.valid and self.t_s > 0 and _finite(self.T)


@dataclass(frozen=True)
class Wrench:
    """``measured_cf``: the force sensor's wrench ``[f (N), m (N·mm)]`` in the ``ee`` frame.

    ``saturated`` is set by backends whose sensor reports it (or when a channel is at its
    range); a saturated reading is not a valid measurement of the hand force.
    """

    t_s: float
    wrench: np.ndarray
    valid: bool = True
    saturated: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "wrench", _frozen(self.wrench, (6,)))

    @property
    def ok(self) -> bool:
        return self.valid and not self.saturated and self.t_s > 0 and _finite(self.wrench)


INVALID_POSE = Pose(0.0, np.full((4, 4), np.nan), valid=False)
INVALID_WRENCH = Wrench(0.0, np.full(6, np.nan), valid=False)


@dataclass
class BackendInfo:
    """Static facts about a backend, shown by the console."""

    name: str
    rate_hz: float
    has_compliance: bool  # servo_cf adds to the robot's own admittance (the REMS path)
    can_command: bool = True  # False for replay: no command path at all
    joint_names: tuple[str, ...] = field(default_factory=tuple)


@runtime_checkable
class Backend(Protocol):
    """What the control loop needs from a robot.

    Reads return the latest sample with its timestamp; they never block. ``wait_for_data``
    blocks until a sample newer than the last one read arrives (or the timeout passes), so a
    loop can follow the robot's own rate. Commands are fire-and-forget; a backend that is not
    ENABLED ignores motion commands (and says so in ``operating_state``).
    """

    info: BackendInfo

    def measured_js(self) -> JointState: ...
    def measured_cp(self) -> Pose: ...
    def measured_cf(self) -> Wrench: ...
    def setpoint_cp(self) -> Pose: ...
    def operating_state(self) -> StateReport: ...
    def state_command(self, command: str) -> None: ...
    def servo_cf(self, wrench_robot: np.ndarray) -> None: ...
    def servo_cv(self, twist_robot: np.ndarray) -> None: ...
    def move_cp(self, T_robot_ee: np.ndarray, speed_mm_s: float = 5.0) -> None: ...
    def move_jp(self, q: np.ndarray, speed: float = 0.1) -> None: ...
    def wait_for_data(self, timeout_s: float) -> bool: ...
    def close(self) -> None: ...


@runtime_checkable
class Steppable(Protocol):
    """A simulated backend whose time the loop advances (real time, or as fast as it computes)."""

    def advance(self, dt_s: float) -> None: ...


def check_state_command(command: str) -> str:
    """``command`` if it is a CRTK state command, else ValueError listing the valid ones."""
    if command not in STATE_COMMANDS:
        raise ValueError(f"unknown state command {command!r}; valid: {', '.join(STATE_COMMANDS)}")
    return command
