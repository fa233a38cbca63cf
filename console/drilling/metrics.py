"""Per-trial drilling metrics, accumulated tick by tick: pure, no threads, no allocation.

Per tick the loop calls ``update(dt_s, distances_mm, removal)``:

* ``dt_s`` (s): the time since the previous tick; the whole of it is attributed to this tick's
  state (the distances just measured), so a constant-``dt`` sequence of N ticks lasts N·dt.
* ``distances_mm`` (A,): per anatomy, the distance from the **burr surface** as the SDF
  query reports it (``SDF(burr centre) − r_burr``, mm; negative inside; a lower bound where
  the query says *far*). NaN counts as unknown: it changes no minimum and no time.
* ``removal``: what the drill removed this tick — a :class:`RemovalResult`, the (A+1,) int
  counts of ``DrillVolume.remove_sphere_counts`` (``[bone voxels, damaged voxels per
  anatomy]``, needs ``voxel_volume_mm3``), or None (drill off).

"Within τ0" means ``d < τ0`` and "within τf" ``d < τf``: the fixture law's zones
(docs/virtual-fixture.md:
full constraint below τ0, a force below τf, none at ``d ≥ τf``), so the time within τf is
the time the fixture acted on that anatomy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .volume import RemovalResult


class MetricsError(ValueError):
    """Bad metrics input: the message says which argument and why."""


class TrialMetrics:
    """Accumulates one trial's drilled volume, damage, closest approach and time near anatomy.

    Args:
        names: the A anatomy names, in the order of the distances (the SDF's names).
        tau0, tauf: (A,) or scalar thresholds (mm), ``tau0 < tauf``, finite.
        voxel_volume_mm3: volume of one voxel (mm³); needed only when ``update`` is given
            voxel counts instead of a :class:`RemovalResult`.
    """

    def __init__(self, names, tau0, tauf, voxel_volume_mm3: float | None = None) -> None:
        self.names: tuple[str, ...] = tuple(str(n) for n in names)
        A = len(self.names)
        if len(set(self.names)) != A:
            raise MetricsError(f"anatomy names repeat: {list(self.names)}")
        self.tau0 = _thresholds(tau0, A, "tau0")
        self.tauf = _thresholds(tauf, A, "tauf")
        if np.any(self.tau0 >= self.tauf):
            raise MetricsError(f"tau0 {self.tau0.tolist()} must be below tauf "
                               f"{self.tauf.tolist()} for every anatomy")
        if voxel_volume_mm3 is not None:
            v = float(voxel_volume_mm3)
            if not (math.isfinite(v) and v > 0.0):
                raise MetricsError(f"voxel_volume_mm3 must be > 0, got {voxel_volume_mm3!r}")
            voxel_volume_mm3 = v
        self.voxel_volume_mm3 = voxel_volume_mm3
        self._min = np.empty(A)
        self._t0 = np.empty(A)
        self._tf = np.empty(A)
        self._vol = np.empty(A + 1)  # [drilled, damage per anatomy], mm³
        self._acc = np.zeros(1)  # duration (s)
        self._n = np.zeros(1, np.int64)  # ticks
        self._none = np.zeros(0, np.int64)  # "no counts" for the kernel
        self.reset()

    def set_thresholds(self, tau0, tauf) -> None:
        """New τ0/τf (mm, scalar or (A,)) for the time-within counts from now on (a live
        parameter change); MetricsError unless ``tau0 < tauf`` for every anatomy."""
        A = len(self.names)
        t0, tf = _thresholds(tau0, A, "tau0"), _thresholds(tauf, A, "tauf")
        if np.any(t0 >= tf):
            raise MetricsError(f"tau0 {t0.tolist()} must be below tauf {tf.tolist()}")
        self.tau0[:] = t0  # in place: the loop's compiled tick holds these arrays
        self.tauf[:] = tf

    def reset(self) -> None:
        """Start a new trial: everything back to zero (minimum distances to +inf)."""
        self._min[:] = np.inf
        self._t0[:] = 0.0
        self._tf[:] = 0.0
        self._vol[:] = 0.0
        self._acc[:] = 0.0
        self._n[:] = 0

    @property
    def duration_s(self) -> float:
        """Time accounted so far (s)."""
        return float(self._acc[0])

    @property
    def ticks(self) -> int:
        """Ticks accounted so far."""
        return int(self._n[0])

    @property
    def kernel_args(self) -> tuple:
        """The arrays :func:`accumulate` works on after ``(dt, d, counts, vv)``:
        ``(tau0, tauf, min_d, t0, tf, vol, acc, n)`` (the loop's compiled tick updates
        them; the thresholds are changed in place)."""
        return (self.tau0, self.tauf, self._min, self._t0, self._tf, self._vol, self._acc,
                self._n)

    def update(self, dt_s: float, distances_mm, removal=None) -> None:
        """Account one tick: ``dt_s`` (s, ≥ 0), ``distances_mm`` (A,) mm, ``removal`` or None.

        Allocation-free when ``distances_mm`` is a float64 (A,) array and ``removal`` is None
        or the counts array.
        """
        dt = float(dt_s)
        if not (0.0 <= dt < math.inf):
            raise MetricsError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        d = distances_mm
        if not (isinstance(d, np.ndarray) and d.dtype == np.float64):
            d = np.asarray(d, dtype=np.float64)
        if d.shape != self._min.shape:
            raise MetricsError(f"distances_mm has shape {d.shape}, expected "
                               f"({len(self.names)},) for {list(self.names)}")
        counts = self._none
        vv = 0.0
        if isinstance(removal, RemovalResult):
            if len(removal.damaged_voxels) != len(self.names):
                raise MetricsError(f"removal has {len(removal.damaged_voxels)} anatomies, "
                                   f"expected {len(self.names)}")
            self._vol[0] += removal.removed_mm3
            for a, n in enumerate(removal.damaged_voxels):
                self._vol[a + 1] += n * removal.voxel_volume_mm3
        elif removal is not None:
            counts = removal
            if counts.shape != self._vol.shape:
                raise MetricsError(f"removal counts have shape {counts.shape}, expected "
                                   f"({len(self.names) + 1},): [bone, damage per anatomy]")
            if self.voxel_volume_mm3 is None:
                raise MetricsError("voxel counts need voxel_volume_mm3 (give it to "
                                   "TrialMetrics) or pass the RemovalResult")
            vv = self.voxel_volume_mm3
        accumulate(dt, d, counts, vv, *self.kernel_args)

    # ------------------------------------------------------------------ results
    @property
    def drilled_mm3(self) -> float:
        """Drillable volume removed during the trial (mm³)."""
        return float(self._vol[0])

    @property
    def damage_mm3(self) -> dict[str, float]:
        """Damaged volume per anatomy (mm³)."""
        return {n: float(v) for n, v in zip(self.names, self._vol[1:], strict=True)}

    @property
    def min_distance_mm(self) -> dict[str, float]:
        """Smallest burr-surface distance per anatomy (mm); +inf before any finite sample."""
        return {n: float(v) for n, v in zip(self.names, self._min, strict=True)}

    @property
    def time_within_tau0_s(self) -> dict[str, float]:
        """Time (s) with ``d < τ0`` per anatomy."""
        return {n: float(v) for n, v in zip(self.names, self._t0, strict=True)}

    @property
    def time_within_tauf_s(self) -> dict[str, float]:
        """Time (s) with ``d < τf`` per anatomy."""
        return {n: float(v) for n, v in zip(self.names, self._tf, strict=True)}

    def summary(self) -> dict:
        """JSON-ready results (floats, names as keys; a minimum never sampled is None)."""
        return {
            "duration_s": float(self.duration_s),
            "drilled_mm3": self.drilled_mm3,
            "damage_mm3": self.damage_mm3,
            "min_distance_mm": {n: (v if math.isfinite(v) else None)
                                for n, v in self.min_distance_mm.items()},
            "time_within_tau0_s": self.time_within_tau0_s,
            "time_within_tauf_s": self.time_within_tauf_s,
        }


def _thresholds(tau, A: int, what: str) -> np.ndarray:
    """(A,) float64 thresholds from a scalar or a sequence; MetricsError unless finite."""
    t = np.asarray(tau, dtype=np.float64)
    if t.ndim == 0:
        t = np.full(A, float(t))
    if t.shape != (A,) or not np.all(np.isfinite(t)):
        raise MetricsError(f"{what} must be a finite scalar or {A} values, got {tau!r}")
    return t.copy()


@njit(cache=True, nogil=True)
def accumulate(dt, d, counts, vv, tau0, tauf, min_d, t0, tf, vol, acc, n):
    """One tick, in place: minima, times within τ0/τf, volumes from voxel counts, the
    duration ``acc[0] += dt`` and the tick count ``n[0] += 1``.

    ``counts`` is (A+1,) [bone, damage per anatomy] voxels, or empty for none; ``vv`` the
    voxel volume (mm³). NaN distances compare false everywhere, so they count nowhere.
    """
    for a in range(d.shape[0]):
        x = d[a]
        if x < min_d[a]:
            min_d[a] = x
        if x < tau0[a]:
            t0[a] += dt
        if x < tauf[a]:
            tf[a] += dt
    for k in range(counts.shape[0]):
        vol[k] += counts[k] * vv
    acc[0] += dt
    n[0] += 1


__all__ = ["TrialMetrics", "MetricsError", "accumulate"]
