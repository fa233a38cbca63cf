"""Replay a recorded session through the console: the same scene, panels, plots and metrics.

A replay has **no robot and no command path**: :class:`ReplayConsole` offers the read side
of :class:`~console.app.Console`'s surface (snapshot, status, parameters, metrics, burr
position) computed from the recording at the player's time, and refuses every command that
would reach a robot (enable, parameters, the virtual hand) with a :class:`CommandError`
that says so. E-STOP is accepted and does nothing (there is nothing to stop), so the one
button an operator may always press never fails. The status says ``backend: replay`` and the
panels show REPLAY.

The player (:class:`ReplayPlayer`) is pure: time advances only when the UI thread reads the
snapshot (``advance`` with the wall time since the last read, times ``speed``); play,
pause, speed and seek come from the Session tab or ``/api/replay``. The drilled bone is
rebuilt by replaying the recorded burr spheres (centre, radius, ticks that removed
material) through a :class:`~console.drilling.volume.DrillVolume` of the same segmentation
(checked by its content hash); seeking backwards starts it over.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from .anatomy.segmentation import Segmentation
from .app import CommandError, _finite_or_none, _hex
from .control.loop import Snapshot
from .control.params import LiveParams
from .control.virtual_fixture import FixtureParams
from .drilling.volume import DrillVolume
from .session.reader import Session
from .session.report import thresholds_per_tick

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
NO_ROBOT = "replay: a recorded session has no robot; nothing can be commanded"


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
        if isinstance(speed, bool) or not isinstance(speed, int | float) or \
                not (math.isfinite(speed) and 0.1 <= speed <= 16.0):
            raise ValueError(f"replay speed {speed!r}: must be within 0.1..16")
        self.speed = float(speed)

    def seek(self, t_s: float) -> None:
        """Jump to ``t_s`` (clamped to the recording)."""
        if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise ValueError(f"replay time {t_s!r}: must be a finite number of seconds")
        self.t_s = min(max(float(t_s), self.start_s), self.end_s)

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


@dataclass(frozen=True)
class _Fields:
    """What the UI needs of the distance fields in a replay: the anatomy names."""

    names: tuple[str, ...]


class ReplayConsole:
    """The console surface over a recorded session (see the module docstring).

    ``seg``: the recording's segmentation (its content hash must match the session's).
    """

    def __init__(self, session: Session, seg: Segmentation, clock=time.monotonic) -> None:
        meta = session.meta
        expected = meta.get("anatomy", {}).get("content_hash")
        got = seg.content_hash()
        if expected and expected != got:
            raise ValueError(f"{session.path}: recorded on anatomy {expected[:12]}…, but the "
                             f"one loaded hashes to {got[:12]}… (a different segmentation)")
        self.session = session
        self.seg = seg
        self.source = f"replay of {session.id}"
        self.options = SimpleNamespace(backend="replay")
        names = tuple(session.anatomies)
        self.fields = _Fields(names)
        self.stats = {st.name: st for st in seg.stats()}
        self.status_sections: dict = {}
        self.thread = None
        self.running = True
        self.clock = clock
        self._lock = threading.Lock()
        S = session.samples
        if len(S) == 0:
            raise ValueError(f"{session.path}: no samples to replay")
        self.player = ReplayPlayer(S["t_s"].to_numpy())
        self._cols(S, names)
        cal = meta.get("calibration", {})
        self.T_image_robot = np.asarray(cal.get("T_image_robot", np.eye(4)), dtype=float)
        p_tip = np.asarray(cal.get("p_ee_tip_mm", np.zeros(3)), dtype=float)
        self.loop = SimpleNamespace(config=SimpleNamespace(p_ee_tip=p_tip,
                                                           T_image_robot=self.T_image_robot),
                                    events=[])
        self.params = SimpleNamespace(current=self._start_params(meta, names))
        self.preset_name = "recorded"
        self.rig = SimpleNamespace(drill=DrillVolume.from_segmentation(seg, critical=list(names)))
        self._drilled_to = -1  # last sample whose removal the drill volume holds
        self._last_wall: float | None = None
        self._snapshot: Snapshot | None = None
        self._shown = -1

    # ------------------------------------------------------------------ columns
    def _cols(self, S, names) -> None:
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

    @staticmethod
    def _start_params(meta: dict, names) -> LiveParams:
        """The parameters at the start of the recording (read only in a replay)."""
        doc = meta.get("params", {})
        per = doc.get("anatomies", {})
        fixture = tuple(FixtureParams(per[a]["tau0_mm"], per[a]["tauf_mm"], per[a]["lam"])
                        if a in per else FixtureParams(1.0, 4.0, 1.0) for a in names)
        enabled = tuple(bool(per.get(a, {}).get("enabled", True)) for a in names)
        return LiveParams(tuple(names), fixture, enabled, vf_on=bool(doc.get("vf_on", True)),
                          mode=doc.get("mode", "paper"),
                          burr_radius_mm=float(doc.get("burr_radius_mm", 1.0)),
                          drill_on=bool(doc.get("drill_on", False)))

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Nothing to start: time moves when the UI reads the snapshot."""

    def stop(self) -> None:
        self.player.pause()

    # ------------------------------------------------------------------ reads
    @property
    def snapshot(self) -> Snapshot:
        """The sample at the player's time (advancing the player by the wall time since the
        last read); the drilled bone follows."""
        with self._lock:
            now = self.clock()
            if self._last_wall is not None:
                self.player.advance(now - self._last_wall)
            self._last_wall = now
            i = self.player.index
            if i != self._shown or self._snapshot is None:
                self._drill_to(i)
                self._snapshot = self._snap(i)
                self._shown = i
            return self._snapshot

    def _snap(self, i: int) -> Snapshot:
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
            directions_image=np.full((len(self.fields.names), 3), np.nan),
            far=self._far[i].copy(), nearest=self.fields.names[k] if k >= 0 else None,
            faults=faults, safety=str(self._str["safety"][i]), conditions=conditions,
            pose_age_ms=float(self._pose_age[i]), force_age_ms=float(self._force_age[i]),
            drill_on=bool(self._bool["drill_on"][i]), enable=bool(self._bool["enable"][i]),
            estop=bool(self._bool["estop"][i]))

    def _drill_to(self, i: int) -> None:
        """Drill volume = every recorded removal up to sample ``i`` (from scratch if back)."""
        drill = self.rig.drill
        if i < self._drilled_to:
            drill.reset()
            self._drilled_to = -1
        lo = int(np.searchsorted(self._removes, self._drilled_to, side="right"))
        hi = int(np.searchsorted(self._removes, i, side="right"))
        for j in self._removes[lo:hi]:
            drill.remove_sphere_counts(self._tip[j], float(self._burr[j]))
        self._drilled_to = i

    def replay_status(self) -> dict:
        p = self.player
        return {"session": self.session.id, "t_s": p.t_s - p.start_s,
                "duration_s": p.end_s - p.start_s, "playing": p.playing, "speed": p.speed,
                "complete": self.session.complete, "gaps": self.session.gaps}

    def status(self) -> dict:
        """``GET /api/status`` in a replay: the recorded state at the player's time."""
        snap = self.snapshot
        i = self._shown
        doc = {
            "backend": "replay", "source": self.source, "running": True,
            "replay": self.replay_status(),
            "robot_state": snap.state, "safety": snap.safety, "hold": snap.hold,
            "operator_enable": snap.enable, "estop": snap.estop,
            "fault": ({"code": snap.faults[0].split(":")[0], "message": snap.faults[0],
                       "t_s": snap.t_s} if snap.faults else None),
            "conditions": list(snap.conditions),
            "fault_history": sorted({f for f in self._str["faults"][: i + 1] if f}),
            "loop": {"rate_hz": self.session.meta.get("rate_hz"),
                     "late_p50_ms": float(np.median(self._late[max(0, i - 999): i + 1])),
                     "late_p99_ms": float(np.percentile(self._late[max(0, i - 999): i + 1],
                                                        99)),
                     "late_max_ms": float(np.max(self._late[: i + 1])),
                     "missed": 0, "ticks": int(i + 1), "scheduling": "replay"},
            "streams": {"pose_age_ms": snap.pose_age_ms, "force_age_ms": snap.force_age_ms,
                        "snapshot_age_ms": 0.0},
            "nearest": None, "tick": snap.tick, "tip_image_mm": snap.p_image_tip.tolist(),
            "hand": {"target_image_mm": None,
                     "force_n": float(np.linalg.norm(snap.f_hand))},
        }
        if snap.nearest is not None:
            k = self.fields.names.index(snap.nearest)
            doc["nearest"] = {"name": snap.nearest, "distance_mm": float(snap.distances_mm[k]),
                              "beyond_field": bool(snap.far[k])}
        for name, section in list(self.status_sections.items()):
            doc[name] = section()
        return _finite_or_none(doc)

    def anatomies(self) -> list[dict]:
        crit = set(self.fields.names)
        return [{"name": s.name, "label": int(s.label), "color": _hex(s.color),
                 "drillable": bool(s.drillable), "critical": s.name in crit,
                 "volume_mm3": self.stats[s.name].volume_mm3 if s.name in self.stats else None}
                for s in self.seg.segments]

    def params_doc(self, p: LiveParams | None = None) -> dict:
        import dataclasses

        p = p or self.params.current
        return {"preset": self.preset_name, "vf_on": p.vf_on, "mode": p.mode,
                "burr_radius_mm": p.burr_radius_mm, "drill_on": p.drill_on,
                "gains": dataclasses.asdict(p.gains), "read_only": True,
                "anatomies": {n: {"enabled": on, "tau0_mm": f.tau0_mm, "tauf_mm": f.tauf_mm,
                                  "lam": f.lam}
                              for n, f, on in zip(p.names, p.fixture, p.enabled, strict=True)}}

    def trial(self) -> dict:
        """Metrics of the recording up to the player's time."""
        self.snapshot  # noqa: B018 (advances the player)
        i = self._shown
        names = self.fields.names
        return _finite_or_none({
            "duration_s": (i + 1) * self._dt,
            "drilled_mm3": float(self._cum_drilled[i]),
            "damage_mm3": {a: float(self._cum_damage[i, k]) for k, a in enumerate(names)},
            "min_distance_mm": {a: float(self._cum_min[i, k]) for k, a in enumerate(names)},
            "time_within_tau0_s": {a: float(self._cum_t0[i, k]) for k, a in enumerate(names)},
            "time_within_tauf_s": {a: float(self._cum_tf[i, k]) for k, a in enumerate(names)},
            "removed_mm3": float(self.rig.drill.removed_volume_mm3),
        })

    def tip_image(self) -> np.ndarray:
        return self.snapshot.p_image_tip.copy()

    def hand_target_image(self) -> None:
        return None

    #: No virtual hand in a recording (the panels hide the gizmo and Reset hand).
    has_virtual_hand = False

    # ------------------------------------------------------------------ refused commands
    def update_params(self, doc: dict, source: str) -> dict:
        raise CommandError("replay: the parameters are the recording's; nothing can be changed")

    def apply_preset(self, name: str, source: str) -> dict:
        return self.update_params({"preset": name}, source)

    def enable(self, source: str = "ui") -> None:
        raise CommandError(NO_ROBOT)

    def disable(self, source: str = "ui") -> None:
        """Nothing moves in a replay: releasing enable is always fine."""

    def estop(self, source: str = "ui") -> None:
        """Accepted and does nothing: there is no robot to stop."""

    def release_estop(self, source: str = "ui") -> None:
        """Nothing to release."""

    def acknowledge(self, source: str = "ui") -> None:
        raise CommandError(NO_ROBOT)

    def set_hand_image(self, p_image) -> None:
        raise CommandError("replay: there is no virtual hand in a recording")

    def reset_hand(self) -> None:
        """No hand to reset."""

    # ------------------------------------------------------------------ player control
    def control(self, doc: dict) -> dict:
        """``{"playing": bool, "speed": x, "t_s": seconds from the start}`` (any subset);
        ValueError naming the field that is wrong. Returns :meth:`replay_status`."""
        if not isinstance(doc, dict) or set(doc) - {"playing", "speed", "t_s"}:
            raise CommandError("replay control: an object with keys among playing, speed, t_s")
        with self._lock:
            try:
                if "speed" in doc:
                    self.player.set_speed(doc["speed"])
                if "t_s" in doc:
                    t = doc["t_s"]
                    if isinstance(t, bool) or not isinstance(t, int | float):
                        raise ValueError(f"replay time {t!r}: must be a number of seconds")
                    self.player.seek(self.player.start_s + float(t))
                if "playing" in doc:
                    if not isinstance(doc["playing"], bool):
                        raise ValueError("playing must be true or false")
                    (self.player.play if doc["playing"] else self.player.pause)()
            except ValueError as exc:
                raise CommandError(str(exc)) from None
            self._last_wall = self.clock()
        return self.replay_status()
