"""Drill + cable load compensation of the force sensor (docs/calibration.md).

The sensor at the flange (frame ``ee``) reads the surgeon's hand plus the drill's weight,
its cable's pull and the sensor's bias. This module fits that load from a hands-off sweep of
orientations and removes it: ``F_H = F_measured − model``.

Model
-----
1. **Physics** (linear least squares): mass ``m`` (kg), centre of mass ``c`` (mm, ``ee``
   frame) and sensor bias ``b = [b_f (N), b_m (N·mm)]``, with ``g_ee = R_robot_eeᵀ g`` the
   gravity vector (``g = (0, 0, −9.80665)`` m/s² in the robot frame, z up)::

       w(R) = [ m g_ee + b_f ,  c × (m g_ee) + b_m ]       (6,) ee frame, about the ee origin

   Linear in ``θ = [m, b_f, m c, b_m]``: the force rows give ``m, b_f``, the moment rows
   (``m c × g_ee = −[g_ee]× (m c)``) give ``m c, b_m``. A cable that pulls roughly the same
   way in the robot frame looks like extra (or less) weight, so ``m`` and ``c`` are the
   *apparent* mass and centre of mass of drill + cable (the simulator's cable, pulling up
   towards its anchor, makes 0.35 kg look like ≈ 0.26 kg).
2. **Residual** (what physics misses: the cable's changing pull): a tensor-product Bernstein
   polynomial of degree ``n`` in the wrist orientation ``(roll, tilt)`` (rad), normalised to
   the fitted box ``u = (roll − roll_min)/(roll_max − roll_min)``, ``v`` likewise::

       r(roll, tilt) = Σ_ij C_ij B_i,n(u) B_j,n(v),    B_i,n(u) = C(n, i) uⁱ (1 − u)ⁿ⁻ⁱ

   fitted per wrench channel by least squares on the physics residuals (as in the REMS
   paper's load model). ``n`` is chosen by k-fold cross-validation over ``degrees`` (2, 3)
   on the held-out force RMS.

Orientation
-----------
``(roll, tilt)`` are the REMS wrist joints, ``R_robot_ee = Rx(roll) Ry(tilt)``
(``kinematics.py``); from a pose they are ``roll = atan2(R21, R11)``, ``tilt = atan2(R02,
R00)``. A rotation that is not of that form (``|R01| = |sin spin| > spin_tol``) is outside
the model.

Extrapolation is refused: :meth:`GravityModel.predict` raises
:class:`~console.calibration.errors.CalibrationError` outside the fitted box (plus
``margin_rad``); the 1 kHz hook :meth:`GravityModel.compensate` cannot raise in the loop, so
it returns an all-NaN wrench there (an invalid sample — never a number that looks right) and
counts it in ``out_of_range_count`` / ``last_in_range``. The loop must treat a non-finite
compensated wrench as an invalid force sample (hold and latch, docs/safety.md).

Quality numbers (:class:`GravityFit`): ``rms_force_n`` (fit), ``heldout_rms_force_n`` and
``heldout_rms_moment_nmm`` (k-fold, of the chosen degree), ``cv_rms_force_n`` per candidate
degree. A force RMS is the RMS over poses of the 3-D force error norm (N); a moment RMS
likewise (N·mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, types

from ..frames import is_rigid
from .errors import CalibrationError

__all__ = [
    "STANDARD_GRAVITY_M_S2",
    "GravityFit",
    "GravityModel",
    "GravityThresholds",
    "fit_gravity",
    "plan_sweep",
    "roll_tilt_from_pose",
]

#: Standard gravity, m/s² (mass in kg × this = N), along −z of the robot frame.
STANDARD_GRAVITY_M_S2 = 9.80665
_G = STANDARD_GRAVITY_M_S2
_MAX_DEGREE = 6

# Kernel status codes.
_OK = 0
_OUT_OF_BOX = 1
_SPIN = 2


@dataclass(frozen=True)
class GravityThresholds:
    """Fit settings and refusal thresholds.

    Attributes:
        degrees: candidate Bernstein degrees for cross-validation (docs/calibration.md: 2–3).
        folds: k of the k-fold cross-validation (seeded, so a set always gives one answer).
        min_poses: fewest sweep poses accepted.
        min_range_deg: smallest roll and tilt range (max − min, degrees) accepted: below it
            the mass, centre of mass and bias are not separable.
        margin_rad: how far outside the fitted box a pose is still accepted (rad).
        spin_tol: largest ``|R01|`` (sine of the spin about the drill) accepted (REMS: 0).
        ridge: Tikhonov weight on the Bernstein coefficients, relative to the mean diagonal
            of the normal matrix (keeps sparse corners tame; 0 = plain least squares).
    """

    degrees: tuple[int, ...] = (2, 3)
    folds: int = 5
    min_poses: int = 25
    min_range_deg: float = 10.0
    margin_rad: float = 0.0
    spin_tol: float = 0.01
    ridge: float = 1e-8

    def __post_init__(self) -> None:
        if not self.degrees or any(not (isinstance(d, int) and 0 <= d <= _MAX_DEGREE)
                                   for d in self.degrees):
            raise CalibrationError(f"GravityThresholds.degrees {self.degrees!r}: ints in "
                                   f"0..{_MAX_DEGREE}")
        if not (isinstance(self.folds, int) and self.folds >= 2):
            raise CalibrationError(f"GravityThresholds.folds {self.folds!r}: an int ≥ 2")
        for name in ("min_range_deg", "margin_rad", "spin_tol", "ridge"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise CalibrationError(f"GravityThresholds.{name} {v!r}: finite and ≥ 0")


# --------------------------------------------------------------------------- orientation


def roll_tilt_from_pose(T_robot_ee) -> np.ndarray:
    """``(roll, tilt)`` (rad) of poses (4, 4) → (2,) or (N, 4, 4) → (N, 2).

    REMS convention ``R = Rx(roll) Ry(tilt)``: ``roll = atan2(R21, R11)``, ``tilt =
    atan2(R02, R00)``. The spin about the drill is not checked here (see
    :meth:`GravityModel.in_range`).
    """
    T = np.asarray(T_robot_ee, dtype=np.float64)
    roll = np.arctan2(T[..., 2, 1], T[..., 1, 1])
    tilt = np.arctan2(T[..., 0, 2], T[..., 0, 0])
    return np.stack([roll, tilt], axis=-1)


def plan_sweep(roll_range_rad: tuple[float, float], tilt_range_rad: tuple[float, float],
               n_roll: int = 7, n_tilt: int = 7) -> np.ndarray:
    """A grid of ``(roll, tilt)`` (N, 2) rad covering the box, in a serpentine order (short
    moves between neighbours): the hands-off sweep the wizard drives with ``move_cp``."""
    if n_roll < 2 or n_tilt < 2:
        raise CalibrationError("plan_sweep: n_roll and n_tilt must be ≥ 2")
    rolls = np.linspace(*roll_range_rad, n_roll)
    tilts = np.linspace(*tilt_range_rad, n_tilt)
    rows = [np.c_[np.full(n_tilt, r), tilts if k % 2 == 0 else tilts[::-1]]
            for k, r in enumerate(rolls)]
    return np.concatenate(rows)


# --------------------------------------------------------------------------- math


def _gravity_ee(T: np.ndarray) -> np.ndarray:
    """``g_ee = Rᵀ (0, 0, −g)`` (N, 3) in m/s² for poses (N, 4, 4): ``−g`` × row 2 of R."""
    return -_G * T[:, 2, :3]


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices ``[v]×`` of vectors (N, 3)."""
    S = np.zeros((len(v), 3, 3))
    x, y, z = v.T
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 0] = -z, y, z
    S[:, 1, 2], S[:, 2, 0], S[:, 2, 1] = -x, -y, x
    return S


def _fit_physics(T: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``θ = [m, b_f (3), m c (3), b_m (3)]`` (10,) by linear least squares (see module doc)."""
    n = len(T)
    g = _gravity_ee(T)
    Af = np.zeros((n, 3, 4))
    Af[:, :, 0] = g
    Af[:, :, 1:] = np.eye(3)
    thf, *_ = np.linalg.lstsq(Af.reshape(3 * n, 4), W[:, :3].reshape(3 * n), rcond=None)
    Am = np.concatenate([-_skew(g), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
    thm, *_ = np.linalg.lstsq(Am.reshape(3 * n, 6), W[:, 3:].reshape(3 * n), rcond=None)
    return np.concatenate([thf, thm])


def _physics(theta: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Physics wrench (N, 6) at poses (N, 4, 4)."""
    g = _gravity_ee(T)
    f = theta[0] * g + theta[1:4]
    m = np.cross(theta[4:7], g) + theta[7:10]
    return np.concatenate([f, m], axis=1)


def _bernstein_1d(x: np.ndarray, n: int) -> np.ndarray:
    """(N, n + 1) Bernstein basis of degree ``n`` at ``x`` (N,) in [0, 1]."""
    i = np.arange(n + 1)
    binom = np.array([math.comb(n, k) for k in i], dtype=np.float64)
    return binom * x[:, None] ** i * (1.0 - x[:, None]) ** (n - i)


def _bernstein_2d(rt: np.ndarray, n: int, box: np.ndarray) -> np.ndarray:
    """(N, (n + 1)²) tensor basis at ``rt`` (N, 2) rad in ``box`` [roll0, roll1, tilt0, tilt1]."""
    u = (rt[:, 0] - box[0]) / (box[1] - box[0])
    v = (rt[:, 1] - box[2]) / (box[3] - box[2])
    Bu, Bv = _bernstein_1d(u, n), _bernstein_1d(v, n)
    return (Bu[:, :, None] * Bv[:, None, :]).reshape(len(rt), (n + 1) ** 2)


def _fit_residual(rt: np.ndarray, R: np.ndarray, n: int, box: np.ndarray, ridge: float
                  ) -> np.ndarray:
    """Bernstein coefficients ((n + 1)², 6) fitting residuals ``R`` (N, 6) at ``rt``."""
    Bm = _bernstein_2d(rt, n, box)
    N = Bm.T @ Bm
    lam = ridge * float(np.trace(N)) / len(N)
    return np.linalg.solve(N + lam * np.eye(len(N)), Bm.T @ R)


def _fit(T, W, rt, n, box, ridge) -> tuple[np.ndarray, np.ndarray]:
    theta = _fit_physics(T, W)
    C = _fit_residual(rt, W - _physics(theta, T), n, box, ridge)
    return theta, C


def _predict(theta, C, n, box, T, rt) -> np.ndarray:
    return _physics(theta, T) + _bernstein_2d(rt, n, box) @ C


def _rms_norm(E: np.ndarray) -> float:
    """RMS over rows of the row norms of ``E`` (N, 3)."""
    return float(np.sqrt(np.mean(np.sum(E * E, axis=1))))


# --------------------------------------------------------------------------- the 1 kHz kernel


# Kernel parameters packed in one array ([n, margin, spin_tol, box (4), theta (10), binom]):
# numba's dispatch cost grows with the argument count.


def _pack(theta, degree, box, margin, spin_tol) -> np.ndarray:
    binom = [math.comb(degree, k) for k in range(degree + 1)]
    return np.array([degree, margin, spin_tol, *box, *theta, *binom], dtype=np.float64)


_RO2 = types.Array(types.float64, 2, "C", readonly=True)
_RO1 = types.Array(types.float64, 1, "C", readonly=True)
_RW1 = types.Array(types.float64, 1, "C")


# One eager signature taking read-only inputs: writable arrays convert to it, so the loop's
# frozen Pose/Wrench arrays and plain arrays use the same compiled code (no compile at the
# first tick).
@njit(types.int64(_RO2, _RO1, _RO1, _RO2, _RW1, _RW1), cache=True)
def _compensate_kernel(T, w, P, C, scratch, out):
    """``out = w − (physics + Bernstein)(T)`` (6,); status 0, or 1 (outside the box) / 2
    (spin about the drill) with ``out`` all NaN. ``P`` from :func:`_pack`, ``C`` the
    coefficients, ``scratch`` (2 (n + 1),). Allocation-free; inputs not validated."""
    n = int(P[0])
    margin = P[1]
    roll = math.atan2(T[2, 1], T[1, 1])
    tilt = math.atan2(T[0, 2], T[0, 0])
    r0, r1, t0, t1 = P[3], P[4], P[5], P[6]
    status = 0
    if abs(T[0, 1]) > P[2]:
        status = 2
    elif (roll < r0 - margin or roll > r1 + margin or tilt < t0 - margin
          or tilt > t1 + margin or not (math.isfinite(roll) and math.isfinite(tilt))):
        status = 1
    if status != 0:
        for k in range(6):
            out[k] = np.nan
        return status
    u = (roll - r0) / (r1 - r0)
    v = (tilt - t0) / (t1 - t0)
    for i in range(n + 1):
        b = P[17 + i]
        scratch[i] = b * u ** i * (1.0 - u) ** (n - i)
        scratch[n + 1 + i] = b * v ** i * (1.0 - v) ** (n - i)
    gx = -_G * T[2, 0]
    gy = -_G * T[2, 1]
    gz = -_G * T[2, 2]
    m = P[7]
    out[0] = w[0] - (m * gx + P[8])
    out[1] = w[1] - (m * gy + P[9])
    out[2] = w[2] - (m * gz + P[10])
    cx, cy, cz = P[11], P[12], P[13]
    out[3] = w[3] - (cy * gz - cz * gy + P[14])
    out[4] = w[4] - (cz * gx - cx * gz + P[15])
    out[5] = w[5] - (cx * gy - cy * gx + P[16])
    for i in range(n + 1):
        for j in range(n + 1):
            b = scratch[i] * scratch[n + 1 + j]
            row = i * (n + 1) + j
            for k in range(6):
                out[k] -= b * C[row, k]
    return status


# --------------------------------------------------------------------------- model and fit


class GravityModel:
    """A fitted load model: predicts the load wrench and removes it (the loop's hook).

    ``theta`` (10,) ``[m (kg), b_f (N), m·c (kg·mm), b_m (N·mm)]``; ``coefficients``
    ((n + 1)², 6) Bernstein residual (N, N·mm); ``degree`` n; ``box_rad`` (4,)
    ``[roll_min, roll_max, tilt_min, tilt_max]``; ``margin_rad``, ``spin_tol`` as in
    :class:`GravityThresholds`. Everything the hook needs is precomputed here.
    """

    def __init__(self, theta, coefficients, degree: int, box_rad, margin_rad: float = 0.0,
                 spin_tol: float = 0.01) -> None:
        self.theta = np.array(theta, dtype=np.float64).reshape(10)
        self.degree = int(degree)
        if not 0 <= self.degree <= _MAX_DEGREE:
            raise CalibrationError(f"GravityModel.degree {degree!r}: 0..{_MAX_DEGREE}")
        self.coefficients = np.ascontiguousarray(coefficients, dtype=np.float64)
        if self.coefficients.shape != ((self.degree + 1) ** 2, 6):
            raise CalibrationError(f"GravityModel.coefficients shape {self.coefficients.shape}"
                                   f", expected {((self.degree + 1) ** 2, 6)}")
        self.box_rad = np.array(box_rad, dtype=np.float64).reshape(4)
        if not (self.box_rad[1] > self.box_rad[0] and self.box_rad[3] > self.box_rad[2]):
            raise CalibrationError(f"GravityModel.box_rad {self.box_rad.tolist()}: "
                                   "needs roll_max > roll_min and tilt_max > tilt_min")
        self.margin_rad = float(margin_rad)
        self.spin_tol = float(spin_tol)
        for name in ("margin_rad", "spin_tol"):  # a NaN would silently disable the check
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise CalibrationError(f"GravityModel.{name} {v!r}: finite and ≥ 0")
        for name, a in (("theta", self.theta), ("coefficients", self.coefficients),
                        ("box_rad", self.box_rad)):
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"GravityModel.{name} is not finite")
        self._P = _pack(self.theta, self.degree, self.box_rad, self.margin_rad, self.spin_tol)
        self._scratch = np.empty(2 * (self.degree + 1))
        self._out = np.empty(6)
        #: Calls of the hook outside the model (outside the box or with spin), and whether
        #: the last call was inside.
        self.out_of_range_count = 0
        self.last_in_range = True
        self.compensate_into(np.eye(4), np.zeros(6), self._out)  # compile / load now
        self.out_of_range_count, self.last_in_range = 0, True

    # ------------------------------------------------------------ range
    @property
    def mass_kg(self) -> float:
        return float(self.theta[0])

    @property
    def com_ee_mm(self) -> np.ndarray:
        m = self.theta[0]
        return self.theta[4:7] / m if m != 0.0 else np.full(3, np.nan)

    def in_range(self, T_robot_ee) -> bool:
        """Whether the pose (4, 4) is inside the fitted (roll, tilt) box (+ margin) with no
        spin about the drill beyond ``spin_tol``."""
        T = np.asarray(T_robot_ee, dtype=np.float64)
        return self._status(*roll_tilt_from_pose(T), abs(T[0, 1])) == _OK

    def _status(self, roll: float, tilt: float, spin: float) -> int:
        b, m = self.box_rad, self.margin_rad
        if spin > self.spin_tol:
            return _SPIN
        if not (b[0] - m <= roll <= b[1] + m and b[2] - m <= tilt <= b[3] + m):
            return _OUT_OF_BOX
        return _OK

    def _check(self, T: np.ndarray) -> np.ndarray:
        rt = roll_tilt_from_pose(T)
        for i in range(len(T)):
            st = self._status(rt[i, 0], rt[i, 1], abs(T[i, 0, 1]))
            if st == _SPIN:
                raise CalibrationError(
                    f"gravity model: pose {i} is not Rx(roll)·Ry(tilt) (|R01| = "
                    f"{abs(T[i, 0, 1]):.3g} > spin_tol {self.spin_tol:g})")
            if st == _OUT_OF_BOX:
                b = self.box_rad
                raise CalibrationError(
                    f"gravity model: pose {i} (roll {rt[i, 0]:.4f}, tilt {rt[i, 1]:.4f} rad) "
                    f"is outside the fitted box roll [{b[0]:.4f}, {b[1]:.4f}], tilt "
                    f"[{b[2]:.4f}, {b[3]:.4f}] rad (margin {self.margin_rad:g}): refusing to "
                    "extrapolate; recalibrate over a wider sweep")
        return rt

    # ------------------------------------------------------------ prediction
    def predict(self, T_robot_ee) -> np.ndarray:
        """Load wrench (6,) or (N, 6) ``[f (N), m (N·mm)]``, ee frame, about the ee origin,
        at poses (4, 4) or (N, 4, 4). Raises CalibrationError outside the fitted range."""
        T = np.asarray(T_robot_ee, dtype=np.float64)
        one = T.ndim == 2
        T = T[None] if one else T
        if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
            raise CalibrationError(f"T_robot_ee must be finite (4, 4) or (N, 4, 4), got "
                                   f"{np.shape(T_robot_ee)}")
        rt = self._check(T)
        w = _predict(self.theta, self.coefficients, self.degree, self.box_rad, T, rt)
        return w[0] if one else w

    def compensate_into(self, T_robot_ee: np.ndarray, w_ee: np.ndarray, out: np.ndarray
                        ) -> np.ndarray:
        """``out = w_ee − load(T_robot_ee)`` without allocating; all-NaN outside the model.

        ``T_robot_ee`` (4, 4) and ``w_ee``/``out`` (6,) float64, C-contiguous; not validated
        (set-up code validates; this runs per tick).
        """
        st = _compensate_kernel(T_robot_ee, w_ee, self._P, self.coefficients, self._scratch,
                                out)
        if st:
            self.out_of_range_count += 1
            self.last_in_range = False
        else:
            self.last_in_range = True
        return out

    def compensate(self, T_robot_ee: np.ndarray, w_ee: np.ndarray) -> np.ndarray:
        """The loop's gravity hook ``(T_robot_ee (4, 4), w_ee (6,)) -> w_ee (6,)``: the
        sensor wrench minus the modelled load, ee frame (N, N·mm). A new array each call.

        Outside the fitted (roll, tilt) box (or with spin about the drill) it returns NaN
        in every channel — an invalid sample, never a plausible wrong number — and counts
        it (``out_of_range_count``, ``last_in_range``). Plugs into ``LoopConfig.gravity``.
        """
        out = np.empty(6)
        return self.compensate_into(np.ascontiguousarray(T_robot_ee, dtype=np.float64),
                                    np.ascontiguousarray(w_ee, dtype=np.float64), out)

    __call__ = compensate

    # ------------------------------------------------------------ storage
    def to_dict(self) -> dict:
        """JSON-ready parameters (for the calibration store); :meth:`from_dict` reads them."""
        return {"theta": self.theta.tolist(), "degree": self.degree,
                "coefficients": self.coefficients.tolist(), "box_rad": self.box_rad.tolist(),
                "margin_rad": self.margin_rad, "spin_tol": self.spin_tol}

    @classmethod
    def from_dict(cls, d: dict) -> GravityModel:
        missing = [k for k in ("theta", "degree", "coefficients", "box_rad") if k not in d]
        if missing:
            raise CalibrationError(f"gravity model: missing field(s) {', '.join(missing)}")
        try:
            return cls(d["theta"], d["coefficients"], d["degree"], d["box_rad"],
                       d.get("margin_rad", 0.0), d.get("spin_tol", 0.01))
        except (TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"gravity model: malformed field: {exc}") from exc


@dataclass(frozen=True)
class GravityFit:
    """A fitted :class:`GravityModel` and its quality numbers (see the module doc).

    ``cv_rms_force_n``/``cv_rms_moment_nmm``: k-fold held-out RMS per candidate degree;
    ``heldout_rms_force_n``/``heldout_rms_moment_nmm``: those of the chosen ``degree``;
    ``rms_force_n``/``rms_moment_nmm``: on the fitting poses; ``physics_rms_force_n``: the
    physics model alone (what the Bernstein residual gains); ranges in rad;
    ``p_robot_ee_mean_mm``/``p_robot_ee_spread_mm``: where the sweep was (the cable's pull
    also depends on position, which the model does not see).
    """

    model: GravityModel
    degree: int
    mass_kg: float
    com_ee_mm: tuple[float, float, float]
    bias_force_n: tuple[float, float, float]
    bias_moment_nmm: tuple[float, float, float]
    rms_force_n: float
    rms_moment_nmm: float
    physics_rms_force_n: float
    heldout_rms_force_n: float
    heldout_rms_moment_nmm: float
    heldout_method: str
    cv_rms_force_n: dict[int, float]
    cv_rms_moment_nmm: dict[int, float]
    n_poses: int
    roll_range_rad: tuple[float, float]
    tilt_range_rad: tuple[float, float]
    p_robot_ee_mean_mm: tuple[float, float, float]
    p_robot_ee_spread_mm: float
    flags: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict:
        """JSON-ready: every metric by its exact name, and the model's parameters."""
        return {
            "degree": self.degree,
            "mass_kg": self.mass_kg,
            "com_ee_mm": list(self.com_ee_mm),
            "bias_force_n": list(self.bias_force_n),
            "bias_moment_nmm": list(self.bias_moment_nmm),
            "rms_force_n": self.rms_force_n,
            "rms_moment_nmm": self.rms_moment_nmm,
            "physics_rms_force_n": self.physics_rms_force_n,
            "heldout_rms_force_n": self.heldout_rms_force_n,
            "heldout_rms_moment_nmm": self.heldout_rms_moment_nmm,
            "heldout_method": self.heldout_method,
            "cv_rms_force_n": {str(k): v for k, v in self.cv_rms_force_n.items()},
            "cv_rms_moment_nmm": {str(k): v for k, v in self.cv_rms_moment_nmm.items()},
            "n_poses": self.n_poses,
            "roll_range_rad": list(self.roll_range_rad),
            "tilt_range_rad": list(self.tilt_range_rad),
            "p_robot_ee_mean_mm": list(self.p_robot_ee_mean_mm),
            "p_robot_ee_spread_mm": self.p_robot_ee_spread_mm,
            "flags": list(self.flags),
            "model": self.model.to_dict(),
        }


def _validate(T_robot_ee, w_ee) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T_robot_ee, dtype=np.float64)
    W = np.asarray(w_ee, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"T_robot_ee must have shape (N, 4, 4), got {T.shape}")
    if W.shape != (len(T), 6):
        raise CalibrationError(f"w_ee must have shape ({len(T)}, 6) to pair with T_robot_ee, "
                               f"got {W.shape}")
    for name, a in (("T_robot_ee", T), ("w_ee", W)):
        bad = np.nonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))[0]
        if bad.size:
            raise CalibrationError(f"{name}[{bad[0]}] is not finite (an invalid sample must "
                                   "be dropped, not fitted)")
    for i in range(len(T)):
        if not is_rigid(T[i], 1e-6):
            raise CalibrationError(f"T_robot_ee[{i}] is not a rigid transform")
    return T, W


def fit_gravity(T_robot_ee, w_ee, thresholds: GravityThresholds | None = None) -> GravityFit:
    """Fit the load model to a hands-off sweep.

    ``T_robot_ee`` (N, 4, 4): flange poses (mm); ``w_ee`` (N, 6): the sensor's wrench at each
    (ee frame, N and N·mm; average the samples of each settled pose). Refuses (raises
    :class:`CalibrationError`) too few poses, a roll or tilt range below ``min_range_deg``,
    poses with spin about the drill, and non-finite samples. The box is the sweep's
    (roll, tilt) range; the degree is chosen by k-fold CV on the held-out force RMS.
    """
    th = thresholds or GravityThresholds()
    T, W = _validate(T_robot_ee, w_ee)
    n_poses = len(T)
    if n_poses < th.min_poses:
        raise CalibrationError(f"gravity fit refused: {n_poses} poses, need ≥ {th.min_poses}")
    spin = np.abs(T[:, 0, 1])
    if np.any(spin > th.spin_tol):
        i = int(np.argmax(spin))
        raise CalibrationError(f"gravity fit refused: pose {i} is not Rx(roll)·Ry(tilt) "
                               f"(|R01| = {spin[i]:.3g} > spin_tol {th.spin_tol:g})")
    rt = roll_tilt_from_pose(T)
    box = np.array([rt[:, 0].min(), rt[:, 0].max(), rt[:, 1].min(), rt[:, 1].max()])
    ranges_deg = np.degrees([box[1] - box[0], box[3] - box[2]])
    if np.any(ranges_deg < th.min_range_deg):
        raise CalibrationError(
            f"gravity fit refused: roll range {ranges_deg[0]:.1f}°, tilt range "
            f"{ranges_deg[1]:.1f}°: both must be ≥ {th.min_range_deg:g}° to separate mass, "
            "centre of mass and bias")
    degrees = [d for d in th.degrees if (d + 1) ** 2 < n_poses * (1.0 - 1.0 / th.folds)]
    if not degrees:
        raise CalibrationError(f"gravity fit refused: {n_poses} poses are too few for "
                               f"Bernstein degree(s) {th.degrees}")
    order = np.random.default_rng(0).permutation(n_poses)
    folds = [np.sort(order[f::th.folds]) for f in range(th.folds)]
    cv_f: dict[int, float] = {}
    cv_m: dict[int, float] = {}
    for d in degrees:
        E = np.empty((n_poses, 6))
        for test in folds:
            train = np.setdiff1d(np.arange(n_poses), test)
            theta, C = _fit(T[train], W[train], rt[train], d, box, th.ridge)
            E[test] = _predict(theta, C, d, box, T[test], rt[test]) - W[test]
        cv_f[d], cv_m[d] = _rms_norm(E[:, :3]), _rms_norm(E[:, 3:])
    best = min(degrees, key=lambda d: cv_f[d])
    theta, C = _fit(T, W, rt, best, box, th.ridge)
    model = GravityModel(theta, C, best, box, th.margin_rad, th.spin_tol)
    E = _predict(theta, C, best, box, T, rt) - W
    Ep = _physics(theta, T) - W
    flags = []
    if theta[0] <= 0.0:
        flags.append(f"apparent mass {theta[0]:.4g} kg ≤ 0: is the sensor's z axis flipped "
                     "or the drill missing?")
    p = T[:, :3, 3]
    return GravityFit(
        model=model, degree=best, mass_kg=float(theta[0]),
        com_ee_mm=tuple(float(v) for v in model.com_ee_mm),
        bias_force_n=tuple(float(v) for v in theta[1:4]),
        bias_moment_nmm=tuple(float(v) for v in theta[7:10]),
        rms_force_n=_rms_norm(E[:, :3]), rms_moment_nmm=_rms_norm(E[:, 3:]),
        physics_rms_force_n=_rms_norm(Ep[:, :3]),
        heldout_rms_force_n=cv_f[best], heldout_rms_moment_nmm=cv_m[best],
        heldout_method=f"k-fold (k={th.folds})", cv_rms_force_n=cv_f, cv_rms_moment_nmm=cv_m,
        n_poses=n_poses, roll_range_rad=(float(box[0]), float(box[1])),
        tilt_range_rad=(float(box[2]), float(box[3])),
        p_robot_ee_mean_mm=tuple(float(v) for v in p.mean(axis=0)),
        p_robot_ee_spread_mm=float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=1))),
        flags=tuple(flags))
