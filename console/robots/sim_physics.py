"""Physical models of the simulated REMS that are not kinematics: drill load, sensor, hand.

Pure functions and small dataclasses (no threads). Frames: ``robot`` (base), ``ee`` (force
sensor flange), ``tip`` (burr centre). Units: mm, N, N·mm, s, kg.

* **Drill load**: the drill's weight acts at its centre of mass, and its cable pulls the
  handle towards a fixed anchor with a force that grows with the cable's stretch. Both depend
  on the pose, so a force sensor at the flange reads them on top of the surgeon's hand — the
  calibration issue fits and removes this; here ``load_wrench`` is also the ground truth.
* **Force sensor**: an ATI-Nano-like six-axis sensor in the ``ee`` frame with bias, white
  noise and a saturation range.
* **Virtual hand**: a spring-damper from a hand *target* point (moved by a person or a script)
  to the drill tip, giving a realistic hand force ``F_H``.

The per-step physics is compiled in ``sim.py`` (``_sim_step``); ``load_wrench_robot`` here is
the plain-numpy statement of the load model that the compiled one is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

G_ROBOT = np.array([0.0, 0.0, -1.0])  # gravity direction in the robot frame (z up)


@dataclass(frozen=True)
class DrillLoad:
    """Drill mass and cable.

    Attributes:
        mass_kg: drill + handle mass carried by the sensor.
        com_ee_mm: centre of mass in the ``ee`` frame, mm.
        cable_anchor_robot_mm: where the cable hangs from, robot frame, mm.
        cable_attach_ee_mm: where the cable leaves the handle, ``ee`` frame, mm.
        cable_k_n_per_mm: pull per mm of distance from the anchor beyond ``cable_slack_mm``.
        cable_slack_mm: distance below which the cable does not pull.
    """

    mass_kg: float = 0.35
    com_ee_mm: tuple[float, float, float] = (0.0, 0.0, -60.0)
    cable_anchor_robot_mm: tuple[float, float, float] = (0.0, 400.0, 200.0)
    cable_attach_ee_mm: tuple[float, float, float] = (0.0, 20.0, -20.0)
    cable_k_n_per_mm: float = 0.002
    cable_slack_mm: float = 150.0

    def __post_init__(self) -> None:
        if not (self.mass_kg >= 0 and self.cable_k_n_per_mm >= 0 and self.cable_slack_mm >= 0):
            raise ValueError("DrillLoad: mass, cable stiffness and slack must be >= 0")


def load_wrench_robot(T_robot_ee: np.ndarray, load: DrillLoad) -> np.ndarray:
    """Wrench (6,) the drill's weight and cable put on the sensor, robot frame, about the ee
    origin: ``[f (N), m (N·mm)]``."""
    R, p = T_robot_ee[:3, :3], T_robot_ee[:3, 3]
    f_grav = load.mass_kg * 9.80665 * G_ROBOT
    r_com = R @ np.asarray(load.com_ee_mm)
    attach = p + R @ np.asarray(load.cable_attach_ee_mm)
    to_anchor = np.asarray(load.cable_anchor_robot_mm) - attach
    dist = float(np.linalg.norm(to_anchor))
    stretch = max(0.0, dist - load.cable_slack_mm)
    f_cable = load.cable_k_n_per_mm * stretch * to_anchor / dist if dist > 0 else np.zeros(3)
    r_cable = attach - p
    m = np.cross(r_com, f_grav) + np.cross(r_cable, f_cable)
    return np.concatenate([f_grav + f_cable, m])


def wrench_robot_to_ee(T_robot_ee: np.ndarray, w_robot: np.ndarray) -> np.ndarray:
    """Re-express a wrench about the ee origin from robot axes to ee axes (6,)."""
    R = T_robot_ee[:3, :3]
    return np.concatenate([R.T @ w_robot[:3], R.T @ w_robot[3:]])


_NOISE_BLOCK = 1024


@dataclass
class ForceSensor:
    """Six-axis sensor model: ``reading = true + bias + noise``, saturated beyond ``range``.

    ``noise_n``/``noise_nmm`` are standard deviations (N, N·mm); the generator is seeded so
    trials repeat exactly.
    """

    bias: np.ndarray = field(default_factory=lambda: np.array([0.05, -0.03, 0.08, 2.0, -1.5,
                                                               0.5]))
    noise_n: float = 0.02
    noise_nmm: float = 0.5
    range_n: float = 50.0  # ATI Nano (SI-50 calibration): ±50 N in x/y
    range_nmm: float = 500.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.bias = np.asarray(self.bias, dtype=np.float64).reshape(6)
        self._rng = np.random.default_rng(self.seed)
        self._sigma = np.array([self.noise_n] * 3 + [self.noise_nmm] * 3)
        self._range = np.array([self.range_n] * 3 + [self.range_nmm] * 3)
        # Noise drawn a block at a time (one draw per second at 1 kHz, not one per sample).
        self._noise = np.empty((0, 6))
        self._next = 0

    @property
    def range(self) -> np.ndarray:
        """Per-channel range (6,): N for forces, N·mm for moments."""
        return self._range.copy()

    def fill_noise(self, out: np.ndarray) -> None:
        """The next ``len(out)`` samples of noise (N, 6) into ``out``, in place: the same
        numbers :meth:`read` would add, block by block (``standard_normal`` draws what
        ``normal(0, 1)`` draws; the simulator's compiled step adds them)."""
        self._rng.standard_normal(out=out)
        out *= self._sigma

    def read(self, true_ee: np.ndarray) -> tuple[np.ndarray, bool]:
        """(reading (6,) in the ee frame, saturated). The plain-numpy statement of the
        sensor the simulator's compiled step implements (it draws its own noise blocks
        with :meth:`fill_noise`)."""
        if self._next >= len(self._noise):
            self._noise = self._rng.normal(0.0, 1.0, (_NOISE_BLOCK, 6)) * self._sigma
            self._next = 0
        raw = true_ee + self.bias + self._noise[self._next]
        self._next += 1
        saturated = bool((np.abs(raw) >= self._range).any())
        return np.clip(raw, -self._range, self._range), saturated


@dataclass(frozen=True)
class HandSpring:
    """The virtual hand: ``F_H = k (p_target − p_tip) − c v_tip`` (robot frame, N).

    Stiffness and damping of a relaxed human grip on a drill handle (order 0.1–1 N/mm).
    ``max_force_n`` caps the pull like a person would (and keeps a runaway script bounded).
    """

    k_n_per_mm: float = 0.3
    c_n_s_per_mm: float = 0.01
    max_force_n: float = 15.0
