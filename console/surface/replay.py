"""Replay a recorded session through the console: the same scene, panels, plots and metrics.

A replay has **no robot and no command path**: :class:`ReplayConsole` offers the read side
of :class:`~console.surface.Console`'s surface (snapshot, status, parameters, metrics, burr
position) computed from the recording at the player's time, and refuses every command that
would reach a robot (enable, parameters, the virtual hand) with a :class:`CommandError`
that says so. E-STOP is accepted and does nothing (there is nothing to stop), so the one
button an operator may always press never fails. The status says ``backend: replay`` and the
panels show REPLAY.

The recording itself is a rig (:class:`~console.rigs.replay.ReplayRig`: the samples as arrays,
the player, the drilled bone rebuilt); time advances only when the UI thread reads the
snapshot, and play, pause, speed and seek come from the Session tab or ``/api/replay``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams
from ..control.virtual_fixture import FixtureParams
from ..loop import Snapshot
from ..rigs.replay import ReplayRig
from ..session.reader import Session
from .access import OperatorControl
from .parameters import params_to_doc
from .values import CommandError, anatomies_doc, finite_or_none, nearest_doc

NO_ROBOT = "replay: a recorded session has no robot; nothing can be commanded"


@dataclass(frozen=True)
class _Fields:
    """What the UI needs of the distance fields in a replay: the anatomy names."""

    names: tuple[str, ...]


class ReplayConsole:
    """The console surface over a recorded session (see the module docstring).

    ``seg``: the recording's segmentation (its content hash must match the session's).
    """

    def __init__(self, session: Session, seg: Segmentation, clock=time.monotonic) -> None:
        self.rig = rig = ReplayRig(session, seg)
        self.session = session
        self.seg = seg
        self.source = f"replay of {session.id}"
        self.options = SimpleNamespace(backend="replay")
        self.fields = _Fields(rig.names)
        self.stats = {st.name: st for st in seg.stats()}
        self.status_sections: dict = {}
        self.thread = None
        self.running = True
        self.clock = clock
        self._lock = threading.Lock()
        self.player = rig.player
        self.T_image_robot = rig.T_image_robot
        self.loop = SimpleNamespace(config=SimpleNamespace(p_ee_tip=rig.p_ee_tip,
                                                           T_image_robot=self.T_image_robot),
                                    events=[])
        self.params = SimpleNamespace(current=self._start_params(session.meta, rig.names))
        self.preset_name = "recorded"
        self._last_wall: float | None = None
        self._snapshot: Snapshot | None = None
        self._shown = -1
        #: One operator in control of the player, as in a live console (docs/architecture.md).
        self.operator = OperatorControl()
        self.status_sections["control"] = self.operator.doc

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
                self.rig.drill_to(i)
                self._snapshot = self.rig.snapshot(i)
                self._shown = i
            return self._snapshot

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
            "fault_history": self.rig.fault_history(i),
            "loop": self.rig.loop_stats(i),
            "streams": {"pose_age_ms": snap.pose_age_ms, "force_age_ms": snap.force_age_ms,
                        "snapshot_age_ms": 0.0},
            "nearest": nearest_doc(snap, self.fields.names), "tick": snap.tick,
            "tip_image_mm": snap.p_image_tip.tolist(),
            "hand": {"target_image_mm": None,
                     "force_n": float(np.linalg.norm(snap.f_hand))},
        }
        for name, section in list(self.status_sections.items()):
            doc[name] = section()
        return finite_or_none(doc)

    def anatomies(self) -> list[dict]:
        return anatomies_doc(self.seg, self.stats, self.fields.names)

    def params_doc(self, p: LiveParams | None = None) -> dict:
        return {**params_to_doc(p or self.params.current, self.preset_name), "read_only": True}

    def trial(self) -> dict:
        """Metrics of the recording up to the player's time."""
        self.snapshot  # noqa: B018 (advances the player)
        return finite_or_none(self.rig.metrics(self._shown))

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
