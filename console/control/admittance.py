"""The REMS admittance law: hand + compliance wrench → joint velocity (and Cartesian velocity).

Pure functions (numpy, and one numba kernel for the 1 kHz loop); no threads, no UI, no robot.
Units: mm, N, N·mm, s, rad. Every vector is in the ``robot`` (base) frame, at the **tool
point** (the burr centre): the wrench is the force and moment there, the twist the velocity
of that point and the angular velocity of the tool.

The law (docs/virtual-fixture.md)
-------------------
The REMS moves so that its tool twist follows the admittance ``G w``::

    q̇ = argmin_q̇ |G (F_H + F_C) − J q̇|_W            (the paper: argmin_dq |G(F_H+F_C) − J dq|)

solved by damped least squares (DLS, Levenberg–Marquardt / Nakamura–Hanafusa)::

    q̇ = (JᵀWJ + μ² I)⁻¹ JᵀW G w

``J`` (6, n): the geometric Jacobian, ``J q̇ = [v (mm/s), ω (rad/s)]`` with ``q̇`` in mm/s for
the three prismatic carriages of the delta stage and rad/s for roll and tilt (n = 5 on the
REMS). Its prismatic columns are dimensionless, its revolute ones are ``[a × r (mm); a]``.
``w = [f (N), m (N·mm)]`` (6,): the wrench ``F_H + F_C`` at the tool point. ``G`` (6,)
diagonal: translation gain (mm/s per N) on ``f``, rotation gain (rad/s per N·mm) on ``m``, so
``G w`` is a twist. ``W`` (6,) diagonal task weights (default ``I``), ``μ`` the damping.

What least squares does for a 5-DOF robot
-----------------------------------------
``range(J)`` is 5-dimensional in the 6-D twist space: one twist direction ``n`` (``Jᵀ W n =
0``; on a roll + tilt wrist, essentially the rotation about the tool axis) cannot be
produced. The solution reproduces the ``W``-orthogonal projection of ``G w`` onto
``range(J)`` and **drops** the component along ``n``: a moment about the tool axis moves
nothing, and the rest of the wrench still moves the tool as asked. The residual
``r = G w − J q̇`` obeys ``Jᵀ W r = μ² q̇`` exactly (the DLS normal equations): it is
``W``-orthogonal to ``range(J)`` as ``μ → 0``. Which direction is "the" dropped one depends on
``W``: with ``W = I`` a 1 rad/s error weighs as much as a 1 mm/s error.

The damping ``μ`` (in the units of ``J``'s singular values ``σ``) bounds the response
near a singularity: each singular direction gets ``σ / (σ² + μ²)`` instead of ``1 / σ``,
at most ``1 / (2μ)``. Away from singularities (``σ ≫ μ``) the relative change is
``μ² / σ²``. ``μ > 0`` is required: it keeps ``JᵀWJ + μ² I`` positive definite, also with
columns locked by the position limiter, as long as ``μ²`` is not lost to rounding against
``|J|²`` (``μ ≳ 1e-7 σ_max``; the default 0.01 is safe up to ``σ_max ≈ 1e5``). The numpy
functions solve the equivalent stacked problem by SVD and never fail; the kernel's Cholesky
holds (zero velocity) if its factorisation does.

Limits, in this order, each pass
--------------------------------
1. **Joint velocity**: the whole ``q̇`` is scaled by one factor ``s ≤ 1`` so that every
   ``|q̇_i| ≤ q̇max_i`` (:func:`limit_joint_velocity`): the direction of motion is kept, the
   tool just moves slower. (Clipping each joint would bend the path.)
2. **Joint position**: a joint whose step ``q_i + q̇_i dt`` would leave ``[q_min_i,
   q_max_i]`` *moving outward* is **locked** (its column removed, ``q̇_i = 0``) and the
   least-squares problem is **re-solved** with the remaining joints
   (:func:`admittance_step`). Re-solving is the least-squares answer under the constraint
   "this joint stays": the tool slides along the limit like along a wall, instead of
   moving in whatever direction the unlocked joints happened to produce. Locks only grow
   within a step (at most n passes); a locked joint stops up to one step short of its
   limit (≤ ``q̇max · dt``, 0.01 mm at 10 mm/s and 1 kHz). A joint already outside its
   range may only move back in.

Every pass ends with a velocity-scaled ``q̇`` checked against the position limits exactly
as :func:`integrate` will step it (``q + q̇ dt``), so the final ``q̇`` respects both limits
and ``integrate`` never crosses a limit from inside.

Console-side Cartesian admittance
---------------------------------
Robots commanded by ``servo_cv`` get ``G w`` directly (:func:`cartesian_velocity`), the
whole twist scaled down uniformly so ``|v| ≤ max_linear_speed`` and ``|ω| ≤
max_angular_speed`` (the screw axis of the motion is kept).

Hot path
--------
:func:`admittance_step_into` is :func:`admittance_step` (``W = I``, n = 5) as one ``nogil``
numba kernel writing into caller-owned arrays; it allocates nothing: the 5×5 system is
solved by a hand-written Cholesky factorisation held in scalars. For task weights, call it
with the rows of ``J`` and the entries of ``G`` multiplied by ``√W`` (the same solution).
The numpy functions validate their inputs (this module's API boundary); the kernel only
checks shapes (docs/architecture.md: not inside the 1 kHz path).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .bounds import check_bounds

__all__ = [
    "N_JOINTS",
    "AdmittanceGains",
    "AdmittanceStep",
    "admittance_qdot",
    "admittance_step",
    "admittance_step_into",
    "cartesian_velocity",
    "integrate",
    "limit_joint_velocity",
    "position_limited_joints",
]

#: Joints of the REMS (3 prismatic carriages + roll + tilt): the kernel's size.
N_JOINTS = 5


# --------------------------------------------------------------------------- gains


@dataclass(frozen=True)
class AdmittanceGains:
    """Gains of the admittance law, validated.

    ``translation_gain`` (mm/s per N, ``≥ 0``), default 1.0: a 5 N push moves the drill at
    5 mm/s, the speed of the authors' REMS examples; the 10 N at which the clamp starts
    is a firm push. It also leaves stability margin against a stiff contact (docs/architecture.md:
    ``G·k·τ < π/2`` allows ``k`` up to ≈310 N/mm at the REMS's 5 ms).
    ``rotation_gain`` (rad/s per N·mm, ``≥ 0``), default 5e-4: the same feel for a twist of
    the handle as for a push, at a grip ``L = √(translation/rotation) ≈ 45 mm`` from the
    burr (a force ``F`` at lever ``L`` turns the tool at ``g_r F L``, moving the grip at
    ``g_r F L² = g_t F``). 250 N·mm (5 N at 50 mm) turns at 0.125 rad/s (7°/s).
    ``damping`` μ (``> 0``, units of ``J``'s singular values), default 0.01: changes the
    well-conditioned REMS solution by ≤ ``μ²/σ²`` ≈ 4e-4 relative (σ ≳ 0.5) and caps the
    gain near a singularity at ``1/(2μ) = 50``; the joint-velocity limit does the rest.
    ``max_linear_speed`` (mm/s, ``> 0``), default 10.0 (twice the 5 mm/s of the examples),
    ``max_angular_speed`` (rad/s, ``> 0``), default 0.35 (20°/s): the Cartesian clamp of
    :func:`cartesian_velocity`.

    Hard bounds (:attr:`BOUNDS`, the console's sliders and API share them): translation gain
    [0, 5] mm/s per N (a 15 N pull at 5 reaches 75 mm/s, the safety layer's limits clamp
    and latch long before), rotation gain [0, 5e-3] rad/s per N·mm, damping [1e-3, 1] (the
    response near a singularity is capped at ``1/(2μ)`` ≤ 500; the DLS math itself takes any
    μ > 0, :func:`admittance_qdot`'s ``damping``), linear speed clamp [0.5, 20] mm/s,
    angular [0.05, 1] rad/s (the hard limits are 25 mm/s, 1 rad/s).

    Raises ValueError naming the field that is wrong (and the bound it is beyond).
    """

    translation_gain: float = 1.0
    rotation_gain: float = 5e-4
    damping: float = 0.01
    max_linear_speed: float = 10.0
    max_angular_speed: float = 0.35

    #: ``field: (lowest, highest)`` accepted (inclusive).
    BOUNDS = {
        "translation_gain": (0.0, 5.0),
        "rotation_gain": (0.0, 5e-3),
        "damping": (1e-3, 1.0),
        "max_linear_speed": (0.5, 20.0),
        "max_angular_speed": (0.05, 1.0),
    }

    def __post_init__(self) -> None:
        for name in (
            "translation_gain",
            "rotation_gain",
            "damping",
            "max_linear_speed",
            "max_angular_speed",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"AdmittanceGains.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"AdmittanceGains.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("translation_gain", "rotation_gain"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"AdmittanceGains.{name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("damping", "max_linear_speed", "max_angular_speed"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"AdmittanceGains.{name} must be > 0, got {getattr(self, name)}")
        check_bounds(self, "AdmittanceGains", self.BOUNDS)

    def diagonal(self) -> np.ndarray:
        """``G`` (6,): ``[g_t, g_t, g_t, g_r, g_r, g_r]`` (mm/s/N, rad/s/(N·mm)) for the kernel."""
        t, r = self.translation_gain, self.rotation_gain
        return np.array([t, t, t, r, r, r], dtype=np.float64)


# --------------------------------------------------------------------------- validation


def _as_vector(x, name: str, n: int, allow_inf: bool = False) -> np.ndarray:
    """``x`` as a float64 (n,) array without NaN (and without ±inf unless ``allow_inf``)."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    ok = ~np.isnan(a) if allow_inf else np.isfinite(a)
    if not np.all(ok):
        raise ValueError(f"{name} must be {'not NaN' if allow_inf else 'finite'}, got {a!r}")
    return a


def _as_jacobian(J) -> np.ndarray:
    """``J`` as a finite float64 (6, n) array, 1 ≤ n ≤ 6."""
    a = np.asarray(J, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != 6 or not 1 <= a.shape[1] <= 6:
        raise ValueError(f"J must have shape (6, n) with 1 ≤ n ≤ 6, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("J must be finite")
    return a


def _as_dt(dt) -> float:
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (
        math.isfinite(dt) and dt > 0.0
    ):
        raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
    return float(dt)


def _check_gains(gains) -> AdmittanceGains:
    if not isinstance(gains, AdmittanceGains):
        raise ValueError(f"gains must be AdmittanceGains, got {gains!r}")
    return gains


def _as_limits(q_min, q_max, n: int) -> tuple[np.ndarray, np.ndarray]:
    q_min = _as_vector(q_min, "q_min", n, allow_inf=True)
    q_max = _as_vector(q_max, "q_max", n, allow_inf=True)
    if np.any(q_min > q_max):
        raise ValueError(f"q_min must be ≤ q_max for every joint, got {q_min} and {q_max}")
    return q_min, q_max


def _as_qdot_max(qdot_max, n: int) -> np.ndarray:
    qdot_max = _as_vector(qdot_max, "qdot_max", n, allow_inf=True)
    if not np.all(qdot_max > 0.0):
        raise ValueError(f"qdot_max must be > 0 (mm/s, rad/s) for every joint, got {qdot_max}")
    return qdot_max


# --------------------------------------------------------------------------- numpy law


def _dls(J, twist, mu, locked) -> np.ndarray:
    """DLS ``(JᵀJ + μ²I)⁻¹ Jᵀ twist`` with the ``locked`` (n,) columns removed (q̇ = 0 there).

    Solved as the equivalent stacked problem ``min |[J; μI] q̇ − [twist; 0]|`` by SVD
    (``lstsq``): it never squares the condition number and never fails, also when ``μ²`` is
    lost to rounding against ``|J|²`` on a rank-deficient ``J`` (then it returns the
    ``μ → 0`` limit, the minimum-norm solution). Inputs already weighted and validated.
    """
    n = J.shape[1]
    stacked = np.vstack([np.where(locked[None, :], 0.0, J), mu * np.eye(n)])
    qdot = np.linalg.lstsq(stacked, np.concatenate([twist, np.zeros(n)]), rcond=None)[0]
    qdot[locked] = 0.0
    return qdot


def _weights_sqrt(weights) -> np.ndarray:
    if weights is None:
        return np.ones(6)
    w = _as_vector(weights, "weights", 6)
    if not np.all(w > 0.0):
        raise ValueError(f"weights must be > 0, got {w}")
    return np.sqrt(w)


def _as_damping(damping, gains: AdmittanceGains) -> float:
    """μ for a solve: ``damping`` (any finite μ > 0: the math's own range, beyond the live
    parameter's bound) or the gains'."""
    if damping is None:
        return gains.damping
    if isinstance(damping, bool) or not isinstance(damping, numbers.Real) or not (
            math.isfinite(damping) and damping > 0.0):
        raise ValueError(f"damping must be a finite number > 0, got {damping!r}")
    return float(damping)


def admittance_qdot(J, wrench, gains: AdmittanceGains, *, weights=None, locked=None,
                    damping: float | None = None) -> np.ndarray:
    """Joint velocity ``q̇ = (JᵀWJ + μ²I)⁻¹ JᵀW G w`` (n,), mm/s and rad/s; no limits.

    ``J`` (6, n), 1 ≤ n ≤ 6: tool-point Jacobian in the robot frame (``J q̇`` = [v mm/s,
    ω rad/s]). ``wrench`` (6,): ``[f (N), m (N·mm)]`` at the tool point, robot frame
    (``F_H + F_C``). ``gains``: ``G`` and ``μ``. ``weights`` (6,) > 0: the diagonal of ``W``
    (default ones). ``locked`` (n,) bool: joints held still (their columns removed,
    ``q̇ = 0`` there; the others re-solve the problem without them). ``damping``: μ instead
    of the gains' (the solver's μ → 0 behaviour, below the live parameter's bound).
    """
    J = _as_jacobian(J)
    n = J.shape[1]
    w = _as_vector(wrench, "wrench", 6)
    gains = _check_gains(gains)
    if locked is None:
        locked = np.zeros(n, dtype=bool)
    else:
        locked = np.asarray(locked)
        if locked.shape != (n,) or locked.dtype != np.bool_:
            raise ValueError(f"locked must be a bool array of shape ({n},), got {locked!r}")
    sw = _weights_sqrt(weights)
    # (√W J)ᵀ(√W J) = JᵀWJ and (√W J)ᵀ(√W G w) = JᵀW G w: the weighted problem unweighted.
    return _dls(J * sw[:, None], sw * gains.diagonal() * w, _as_damping(damping, gains), locked)


def _velocity_scale(qdot, qdot_max) -> float:
    scale = 1.0
    for a, m in zip(np.abs(qdot), qdot_max, strict=True):
        if a > m:
            scale = min(scale, m / a)
    return scale


def _scale_and_clip(qdot, qdot_max) -> np.ndarray:
    # s·|q̇_i| can exceed q̇max_i by one rounding: the clip makes the bound exact and moves
    # a component by at most one ulp, so the direction is kept.
    return np.clip(qdot * _velocity_scale(qdot, qdot_max), -qdot_max, qdot_max)


def limit_joint_velocity(qdot, qdot_max) -> np.ndarray:
    """``q̇`` (n,) scaled by one factor ``s ∈ (0, 1]`` so that ``|q̇_i| ≤ q̇max_i`` for all i.

    ``qdot_max`` (n,) > 0, mm/s for prismatic and rad/s for revolute joints (``inf`` = no
    limit). Uniform scaling keeps the direction of motion (per-joint clipping would not).
    """
    qdot = _as_vector(qdot, "qdot", np.size(qdot))
    return _scale_and_clip(qdot, _as_qdot_max(qdot_max, qdot.shape[0]))


def _crossing(q, qdot, q_min, q_max, dt) -> np.ndarray:
    q_next = q + qdot * dt  # exactly as integrate() will compute it
    return ((qdot > 0.0) & (q_next > q_max)) | ((qdot < 0.0) & (q_next < q_min))


def position_limited_joints(q, qdot, q_min, q_max, dt) -> np.ndarray:
    """Joints (n,) bool whose step ``q + q̇ dt`` would leave ``[q_min, q_max]`` moving outward.

    ``q``, ``q_min``, ``q_max`` (n,) in mm / rad (limits may be ±inf), ``qdot`` (n,) mm/s /
    rad/s, ``dt`` s. A joint already outside its range is flagged only if moving further out.
    """
    q = _as_vector(q, "q", np.size(q))
    n = q.shape[0]
    qdot = _as_vector(qdot, "qdot", n)
    q_min, q_max = _as_limits(q_min, q_max, n)
    return _crossing(q, qdot, q_min, q_max, _as_dt(dt))


def integrate(q, qdot, dt) -> np.ndarray:
    """Explicit Euler step ``q + q̇ dt`` (n,): ``q`` mm / rad, ``qdot`` mm/s / rad/s, ``dt`` s."""
    q = _as_vector(q, "q", np.size(q))
    return q + _as_vector(qdot, "qdot", q.shape[0]) * _as_dt(dt)


class AdmittanceStep(NamedTuple):
    """Result of :func:`admittance_step`: ``q`` (n,) after the step, ``qdot`` (n,) applied,
    ``locked`` (n,) bool: joints stopped by their position limit this step."""

    q: np.ndarray
    qdot: np.ndarray
    locked: np.ndarray


def admittance_step(
    J, wrench, gains: AdmittanceGains, q, q_min, q_max, qdot_max, dt, *, weights=None,
    damping: float | None = None
) -> AdmittanceStep:
    """One limited admittance step: solve, limit velocity, lock joints at limits, integrate.

    ``J`` (6, n), ``wrench`` (6,), ``gains``, ``weights`` as in :func:`admittance_qdot`;
    ``q`` (n,) joint positions, ``q_min``/``q_max`` (n,) limits (mm / rad, may be ±inf),
    ``qdot_max`` (n,) > 0 (mm/s / rad/s), ``dt`` (s); ``damping`` as in
    :func:`admittance_qdot`. Each pass solves with the locked
    joints removed and scales to the velocity limit; joints whose step would cross a limit
    outward are locked and the problem re-solved (module docstring). The numpy reference of
    :func:`admittance_step_into`.
    """
    J = _as_jacobian(J)
    n = J.shape[1]
    w = _as_vector(wrench, "wrench", 6)
    gains = _check_gains(gains)
    q = _as_vector(q, "q", n)
    q_min, q_max = _as_limits(q_min, q_max, n)
    qdot_max = _as_qdot_max(qdot_max, n)
    dt = _as_dt(dt)
    sw = _weights_sqrt(weights)
    Jw, twist = J * sw[:, None], sw * gains.diagonal() * w
    mu = _as_damping(damping, gains)

    locked = np.zeros(n, dtype=bool)
    for _ in range(n + 1):  # every pass but the last locks ≥ 1 more joint
        qdot = _scale_and_clip(_dls(Jw, twist, mu, locked), qdot_max)
        new = _crossing(q, qdot, q_min, q_max, dt) & ~locked
        if not np.any(new):
            break
        locked |= new
    return AdmittanceStep(q + qdot * dt, qdot, locked)


def cartesian_velocity(wrench, gains: AdmittanceGains) -> np.ndarray:
    """Console-side admittance for ``servo_cv`` robots: twist ``G w`` (6,), clamped.

    ``wrench`` (6,) ``[f (N), m (N·mm)]`` at the tool point, robot frame → twist ``[v
    (mm/s), ω (rad/s)]`` of the tool point, robot frame. The whole twist is scaled by one
    factor so that ``|v| ≤ max_linear_speed`` and ``|ω| ≤ max_angular_speed``: the motion
    keeps its screw axis and only slows down.
    """
    w = _as_vector(wrench, "wrench", 6)
    twist = _check_gains(gains).diagonal() * w
    v, om = float(np.linalg.norm(twist[:3])), float(np.linalg.norm(twist[3:]))
    scale = 1.0
    if v > gains.max_linear_speed:
        scale = gains.max_linear_speed / v
    if om > gains.max_angular_speed:
        scale = min(scale, gains.max_angular_speed / om)
    return twist * scale


# --------------------------------------------------------------------------- numba kernel


@njit(cache=True, nogil=True)
def _a(J, locked, mu2, i, j):
    """Entry (i, j) of ``JᵀJ + μ²I`` with the locked columns of J zeroed."""
    s = mu2 if i == j else 0.0
    if (locked >> i) & 1 or (locked >> j) & 1:
        return s
    for k in range(6):
        s += J[k, i] * J[k, j]
    return s


@njit(cache=True, nogil=True)
def _dls5_into(J, wrench, G, mu, locked, x):
    """Write the DLS solution (5,) into ``x``; ``locked``: bit i set = joint i removed.

    Cholesky ``A = L Lᵀ`` of the 5×5 ``A = JᵀJ + μ²I`` (positive definite for μ > 0), its
    15 entries held in scalars so nothing is allocated; then ``L y = b``, ``Lᵀ x = y`` in
    ``x``. A locked joint has a zero row and column in ``A`` except ``μ²`` and a zero ``b``:
    its ``x`` is 0 and the others solve the reduced problem.
    """
    mu2 = mu * mu
    for i in range(5):  # b = Jᵀ (G w)
        s = 0.0
        if not (locked >> i) & 1:
            for k in range(6):
                s += J[k, i] * (G[k] * wrench[k])
        x[i] = s
    l00 = math.sqrt(_a(J, locked, mu2, 0, 0))
    l10 = _a(J, locked, mu2, 1, 0) / l00
    l20 = _a(J, locked, mu2, 2, 0) / l00
    l30 = _a(J, locked, mu2, 3, 0) / l00
    l40 = _a(J, locked, mu2, 4, 0) / l00
    l11 = math.sqrt(_a(J, locked, mu2, 1, 1) - l10 * l10)
    l21 = (_a(J, locked, mu2, 2, 1) - l20 * l10) / l11
    l31 = (_a(J, locked, mu2, 3, 1) - l30 * l10) / l11
    l41 = (_a(J, locked, mu2, 4, 1) - l40 * l10) / l11
    l22 = math.sqrt(_a(J, locked, mu2, 2, 2) - l20 * l20 - l21 * l21)
    l32 = (_a(J, locked, mu2, 3, 2) - l30 * l20 - l31 * l21) / l22
    l42 = (_a(J, locked, mu2, 4, 2) - l40 * l20 - l41 * l21) / l22
    l33 = math.sqrt(_a(J, locked, mu2, 3, 3) - l30 * l30 - l31 * l31 - l32 * l32)
    l43 = (_a(J, locked, mu2, 4, 3) - l40 * l30 - l41 * l31 - l42 * l32) / l33
    l44 = math.sqrt(_a(J, locked, mu2, 4, 4) - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43)
    # L y = b (forward)
    x[0] = x[0] / l00
    x[1] = (x[1] - l10 * x[0]) / l11
    x[2] = (x[2] - l20 * x[0] - l21 * x[1]) / l22
    x[3] = (x[3] - l30 * x[0] - l31 * x[1] - l32 * x[2]) / l33
    x[4] = (x[4] - l40 * x[0] - l41 * x[1] - l42 * x[2] - l43 * x[3]) / l44
    # Lᵀ x = y (backward)
    x[4] = x[4] / l44
    x[3] = (x[3] - l43 * x[4]) / l33
    x[2] = (x[2] - l32 * x[3] - l42 * x[4]) / l22
    x[1] = (x[1] - l21 * x[2] - l31 * x[3] - l41 * x[4]) / l11
    x[0] = (x[0] - l10 * x[1] - l20 * x[2] - l30 * x[3] - l40 * x[4]) / l00
    for i in range(5):
        if (locked >> i) & 1:
            x[i] = 0.0  # already 0 in exact arithmetic; make it exact


@njit(cache=True, nogil=True)
def admittance_step_into(J, wrench, G, mu, qdot_max, q, q_min, q_max, dt, out_q, out_qdot):
    """:func:`admittance_step` (``W = I``, 5 joints) for the 1 kHz loop; allocates nothing.

    ``J`` (6, 5) tool-point Jacobian (robot frame); ``wrench`` (6,) [N, N·mm]; ``G`` (6,)
    diagonal gains (:meth:`AdmittanceGains.diagonal`); ``mu`` damping > 0; ``qdot_max`` (5,)
    > 0 (mm/s, rad/s; may be inf); ``q``, ``q_min``, ``q_max`` (5,) mm / rad (limits may be
    ±inf); ``dt`` s. Writes ``q + q̇ dt`` into ``out_q`` (5,) and ``q̇`` into ``out_qdot``
    (5,). All float64; ``out_*`` must not alias the inputs. Task weights: pass ``√W``-scaled
    rows of ``J`` and entries of ``G``.

    Only shapes are checked (ValueError). Values are not validated (the caller's job,
    outside the hot path), but a non-finite solution (a NaN wrench, μ = 0 on a singular
    ``J``) is never integrated: it gives ``q̇ = 0`` and ``out_q = q`` (hold).
    """
    if J.shape[0] != 6 or J.shape[1] != 5:
        raise ValueError("admittance_step_into: J must have shape (6, 5)")
    if (
        wrench.shape[0] != 6
        or G.shape[0] != 6
        or qdot_max.shape[0] != 5
        or q.shape[0] != 5
        or q_min.shape[0] != 5
        or q_max.shape[0] != 5
        or out_q.shape[0] != 5
        or out_qdot.shape[0] != 5
    ):
        raise ValueError("admittance_step_into: wrench, G (6,); qdot_max, q, limits, out (5,)")
    locked = 0
    for _ in range(6):  # every pass but the last locks ≥ 1 more joint
        _dls5_into(J, wrench, G, mu, locked, out_qdot)
        finite = True
        for i in range(5):
            if not math.isfinite(out_qdot[i]):
                finite = False
        if not finite:
            for i in range(5):
                out_qdot[i] = 0.0
                out_q[i] = q[i]
            return
        # Uniform scale to the joint-velocity limit (keeps the direction), exact bound.
        scale = 1.0
        for i in range(5):
            a = abs(out_qdot[i])
            if a > qdot_max[i]:
                scale = min(scale, qdot_max[i] / a)
        for i in range(5):
            out_qdot[i] = min(max(out_qdot[i] * scale, -qdot_max[i]), qdot_max[i])
        new = 0
        for i in range(5):
            if not (locked >> i) & 1:
                v = out_qdot[i]
                qn = q[i] + v * dt
                if (v > 0.0 and qn > q_max[i]) or (v < 0.0 and qn < q_min[i]):
                    new |= 1 << i
        if new == 0:
            break
        locked |= new
    for i in range(5):
        out_q[i] = q[i] + out_qdot[i] * dt
