"""A recorded session as a rig: the samples as arrays, a player over their times, and the
drilled bone rebuilt from the recorded burr spheres (``vfconsole run --replay``).

The player (:class:`ReplayPlayer`) is pure: time advances only when its owner says so
(``advance`` with the wall time since the last read, times ``speed``). The drilled bone is
rebuilt by replaying the recorded burr spheres (centre, radius, ticks that removed material)
through a :class:`~console.drilling.volume.DrillVolume` of the same segmentation (checked by
its content hash); seeking backwards starts it over. The session format: ``docs/formats.md``.
"""

from __future__ import annotations

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..drilling.volume import DrillVolume
from ..jsonsafe import finite_number
from ..loop import Snapshot
from ..session.reader import Session
from ..session.report import thresholds_per_tick

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


class ReplayPlayer:
    """Time on a recording: play/pause, speed, seek; ``index`` is the sample shown.

    ``t_s`` (s, the recording's ``t_s`` column) runs from the first to the last sample.
    """

    def __init__(self, t_s: np.ndarray) -> None:
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1 or len(t) == 0:
            raise ValueError("a replay needs at least one sample")
        if np.any(np.diff(t) < 0):
            raise ValueError("sample times go backwards: not a session's t_s column")
        self.t = t
        self.t_s = float(t[0])
        self.playing = False
        self.speed = 1.0

    @property
    def start_s(self) -> float:
        return float(self.t[0])

    @property
    def end_s(self) -> float:
        return float(self.t[-1])

    def play(self) -> None:
        if self.t_s >= self.end_s:
            self.t_s = self.start_s  # at the end, play starts over
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, speed: float) -> None:
        """Playback speed (× real time), one of :data:`SPEEDS`' range 0.1..16."""
        x = finite_number(speed)
        if x is None or not 0.1 <= x <= 16.0:
            raise ValueError(f"replay speed {speed!r}: must be within 0.1..16")
        self.speed = x

    def seek(self, t_s: float) -> None:
        """Jump to ``t_s`` (clamped to the recording)."""
        x = finite_number(t_s)
        if x is None:
            raise ValueError(f"replay time {t_s!r}: must be a finite number of seconds")
        self.t_s = min(max(x, self.start_s), self.end_s)

    def advance(self, wall_dt_s: float) -> None:
        """Move on by ``wall_dt_s`` × speed while playing; pause at the end."""
        if self.playing and wall_dt_s > 0:
            self.t_s = min(self.t_s + wall_dt_s * self.speed, self.end_s)
            if self.t_s >= self.end_s:
                self.playing = False

    @property
    def index(self) -> int:
        """The last sample at or before ``t_s``."""
        return max(0, int(np.searchsorted(self.t, self.t_s, side="right")) - 1)


class ReplayRig:
    """A recorded session as per-sample arrays, and the drill volume rebuilt from it.

    ``seg``: the recording's segmentation (its content hash must match the session's:
    ValueError otherwise, and for a session without samples). ``names``: the recorded
    anatomies; ``player``: a :class:`ReplayPlayer` over the samples' times;
    ``T_image_robot`` (4, 4) and ``p_ee_tip`` (3,) mm: the calibration the session recorded.
    """

    def __init__(self, session: Session, seg: Segmentation) -> None:
        meta = session.meta
        expected = meta.get("anatomy", {}).get("content_hash")
        got = seg.content_hash()
        if expected and expected != got:
            raise ValueError(f"{session.path}: recorded on anatomy {expected[:12]}…, but the "
                             f"one loaded hashes to {got[:12]}… (a different segmentation)")
        self.session = session
        self.seg = seg
        self.names = tuple(session.anatomies)
        S = session.samples
        if len(S) == 0:
            raise ValueError(f"{session.path}: no samples to replay")
        self.player = ReplayPlayer(S["t_s"].to_numpy())
        self._columns(S, self.names)
        cal = meta.get("calibration", {})
        self.T_image_robot = np.asarray(cal.get("T_image_robot", np.eye(4)), dtype=float)
        self.p_ee_tip = np.asarray(cal.get("p_ee_tip_mm", np.zeros(3)), dtype=float)
        self.drill = DrillVolume.from_segmentation(seg, critical=list(self.names))
        self._drilled_to = -1  # last sample whose removal the drill volume holds

    def _columns(self, S, names) -> None:
        """Arrays of the recording (one row per sample), built once."""
        def vec(prefix, unit="mm"):
            return S[[f"{prefix}_{a}_{unit}" for a in "xyz"]].to_numpy(dtype=float)

        n = len(S)
        R = S[[f"R_robot_ee_{r}{c}" for r in range(3) for c in range(3)]].to_numpy(float)
        T = np.zeros((n, 4, 4))
        T[:, :3, :3] = R.reshape(n, 3, 3)
        T[:, :3, 3] = vec("p_robot_ee")
        T[:, 3, 3] = 1.0
        self._T = T
        self._tip = vec("p_image_tip")
        self._f_hand = vec("f_hand_robot", "n")
        self._f_sdf = vec("f_sdf_robot", "n")
        self._f_c = vec("f_c_robot", "n")
        cols = self.session.meta.get("anatomy_columns", {})
        self._d = np.stack([S[cols[a]["distance"]].to_numpy(float) for a in names], axis=1)
        self._far = np.stack([S[cols[a]["far"]].to_numpy(bool) for a in names], axis=1)
        damaged = np.stack([S[cols[a]["damaged"]].to_numpy(np.int64) for a in names], axis=1)
        self._nearest = S["nearest_index"].to_numpy(np.int64)
        self._str = {k: S[k].to_numpy(object) for k in ("robot_state", "safety", "conditions",
                                                        "faults")}
        self._bool = {k: S[k].to_numpy(bool) for k in ("hold", "enable", "estop", "vf_on",
                                                       "drill_on")}
        self._burr = S["burr_radius_mm"].to_numpy(float)
        self._late = S["lateness_ms"].to_numpy(float)
        self._pose_age = S["pose_age_ms"].to_numpy(float)
        self._force_age = S["force_age_ms"].to_numpy(float)
        self._tick = S["tick"].to_numpy(np.int64)
        removed = S["removed_bone_vox"].to_numpy(np.int64)
        self._removes = np.flatnonzero((removed > 0) | (damaged.sum(axis=1) > 0))
        # Metrics so far, by cumulative sums over the samples (the report's definitions).
        vv = float(self.seg.voxel_volume_mm3)
        dt = self.session.dt_s
        self._cum_drilled = np.cumsum(removed) * vv
        self._cum_damage = np.cumsum(damaged, axis=0) * vv
        d = np.where(np.isfinite(self._d), self._d, np.inf)
        self._cum_min = np.minimum.accumulate(d, axis=0)
        tau0, tauf = thresholds_per_tick(self.session)
        with np.errstate(invalid="ignore"):
            self._cum_t0 = np.cumsum(self._d < tau0, axis=0) * dt
            self._cum_tf = np.cumsum(self._d < tauf, axis=0) * dt
        self._dt = dt

    def snapshot(self, i: int) -> Snapshot:
        """The snapshot the loop published at sample ``i`` (directions were not recorded:
        NaN)."""
        k = int(self._nearest[i])
        faults = tuple(f for f in str(self._str["faults"][i] or "").split("; ") if f)
        conditions = tuple(c for c in str(self._str["conditions"][i] or "").split(",") if c)
        return Snapshot(
            t_s=float(self.player.t[i]), tick=int(self._tick[i]),
            lateness_ms=float(self._late[i]), state=str(self._str["robot_state"][i]),
            hold=bool(self._bool["hold"][i]), T_robot_ee=self._T[i].copy(),
            p_image_tip=self._tip[i].copy(), f_hand=self._f_hand[i].copy(),
            f_sdf=self._f_sdf[i].copy(), f_c=self._f_c[i].copy(),
            distances_mm=self._d[i].copy(),
            directions_image=np.full((len(self.names), 3), np.nan),
            far=self._far[i].copy(), nearest=self.names[k] if k >= 0 else None,
            faults=faults, safety=str(self._str["safety"][i]), conditions=conditions,
            pose_age_ms=float(self._pose_age[i]), force_age_ms=float(self._force_age[i]),
            drill_on=bool(self._bool["drill_on"][i]), enable=bool(self._bool["enable"][i]),
            estop=bool(self._bool["estop"][i]))

    def drill_to(self, i: int) -> None:
        """Drill volume = every recorded removal up to sample ``i`` (from scratch if back)."""
        drill = self.drill
        if i < self._drilled_to:
            drill.reset()
            self._drilled_to = -1
        lo = int(np.searchsorted(self._removes, self._drilled_to, side="right"))
        hi = int(np.searchsorted(self._removes, i, side="right"))
        for j in self._removes[lo:hi]:
            drill.remove_sphere_counts(self._tip[j], float(self._burr[j]))
        self._drilled_to = i

    def fault_history(self, i: int) -> list[str]:
        """Every fault recorded up to sample ``i``."""
        return sorted({f for f in self._str["faults"][: i + 1] if f})

    def loop_stats(self, i: int) -> dict:
        """The recorded loop timing at sample ``i`` (lateness over the last 1000 samples)."""
        recent = self._late[max(0, i - 999): i + 1]
        return {"rate_hz": self.session.meta.get("rate_hz"),
                "late_p50_ms": float(np.median(recent)),
                "late_p99_ms": float(np.percentile(recent, 99)),
                "late_max_ms": float(np.max(self._late[: i + 1])),
                "missed": 0, "ticks": int(i + 1), "scheduling": "replay"}

    def metrics(self, i: int) -> dict:
        """The trial metrics of the recording up to sample ``i`` (the report's definitions)."""
        names = self.names
        return {
            "duration_s": (i + 1) * self._dt,
            "drilled_mm3": float(self._cum_drilled[i]),
            "damage_mm3": {a: float(self._cum_damage[i, k]) for k, a in enumerate(names)},
            "min_distance_mm": {a: float(self._cum_min[i, k]) for k, a in enumerate(names)},
            "time_within_tau0_s": {a: float(self._cum_t0[i, k]) for k, a in enumerate(names)},
            "time_within_tauf_s": {a: float(self._cum_tf[i, k]) for k, a in enumerate(names)},
            "removed_mm3": float(self.drill.removed_volume_mm3),
        }
