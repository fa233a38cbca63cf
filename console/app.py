"""The console process: anatomy, distance fields, backend, loop thread, web UI and REST API.

This is the one module that wires threads (DESIGN §3, §6). :class:`Console` owns the loop
and its thread and is the single, thread-safe command surface that both the viser panels
(``console/ui``) and the REST API (``console/api.py``) call, so a change through one shows
up in the other: parameters go through :class:`~console.control.params.ParamStore` (validated
at once, applied between ticks, recorded as events); operator buttons set flags the loop
reads once per tick; reads come from the loop's published :class:`Snapshot` (immutable).

Frames: the viewer's world frame is the **image** frame (anatomy meshes in image mm); the
robot frame sits in it at ``T_image_robot`` (from registration; the simulator's ground truth
until calibration lands).
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from .anatomy.sdf import BURR_RADIUS_MAX_MM, SDFSet
from .anatomy.segmentation import Segmentation
from .control.admittance import AdmittanceGains
from .control.loop import LoopThread, Snapshot
from .control.params import LiveParams
from .control.timing import configure_realtime, restore_realtime
from .control.virtual_fixture import MODES, PRESETS, TAU_F_MAX_MM, FixtureParams, preset
from .frames import apply, invert
from .trial import sim_rig

BACKENDS = ("sim", "rems")

#: Shown in the status and the UI banner while the REMS backend runs on the simulator's model.
SIM_GROUND_TRUTH_WARNING = "SIM GROUND TRUTH — not for a real robot"

#: Shown while ``--calibrate`` runs without an applied calibration.
UNCALIBRATED_WARNING = ("UNCALIBRATED — no fixture: calibrate in the Calibration tab and "
                        "apply the result")

#: Why ``--backend rems`` without a calibration does not start.
NEEDS_CALIBRATION = (
    "--backend rems needs the geometry from a calibration: T_image_robot (registration), "
    "p_ee_tip (pivot / hand-eye) and the drill's load compensation. Pass --calibration FILE, "
    "or --sim-ground-truth when driving `vfconsole sim-node` (the simulator's own model; "
    "never for a real robot). Refusing to start rather than guess the geometry.")

#: Slider bounds the panels and the API share (the validators enforce the hard ones).
PARAM_BOUNDS = {
    "tau0_mm": (0.0, TAU_F_MAX_MM - 0.1),
    "tauf_mm": (0.1, TAU_F_MAX_MM),
    "lam": (0.05, 10.0),
    "burr_radius_mm": (0.1, BURR_RADIUS_MAX_MM),
    "translation_gain": (0.0, 5.0),
    "rotation_gain": (0.0, 5e-3),
    "max_linear_speed": (0.5, 20.0),
}

_GAIN_KEYS = tuple(f.name for f in dataclasses.fields(AdmittanceGains))


class CommandError(ValueError):
    """A command or parameter document the console refuses; the message names the field."""


def start_point(seg: Segmentation, height_mm: float = 5.0, stats=None) -> np.ndarray:
    """Image point (mm) above the middle of the drillable material, ``height_mm`` over its top.

    Where the burr starts: above the bone, so the operator drills down into it (image +z is
    superior in LPS). ``stats``: ``seg.stats()`` when the caller has it already.
    """
    stats = {s.name: s for s in (stats if stats is not None else seg.stats())}
    names = [s.name for s in seg.segments if s.drillable] or [s.name for s in seg.segments]
    boxes = [stats[n].bbox_mm for n in names if n in stats and stats[n].bbox_mm is not None]
    if not boxes:
        raise ValueError("the segmentation has no voxels to place the drill above")
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    centre = (lo + hi) / 2.0
    return np.array([centre[0], centre[1], hi[2] + height_mm])


@dataclass
class ConsoleOptions:
    """How the console runs (``vfconsole run``'s options that reach the loop)."""

    backend: str = "sim"
    preset: str = "dental_stone"
    mode: str = "paper"
    burr_radius_mm: float = 1.0
    rate_hz: float = 1000.0
    seed: int = 0
    switch_interval_s: float = 1e-4  # DESIGN §6: the loop needs the GIL back quickly
    realtime_priority: int | None = 10  # SCHED_FIFO for the loop thread where permitted
    # The REMS backend (``--backend rems``): CRTK namespace, the robot's Cartesian length
    # unit, and where the geometry comes from: a calibration file, or (only against
    # ``vfconsole sim-node``) the simulator's ground truth. ``rate_hz`` is the robot's rate.
    ns: str = "/REMS/Research"
    units: str = "mm"
    calibration: str | None = None
    sim_ground_truth: bool = False
    # ``--calibrate`` (rems): start with the calibration file absent or incomplete and make
    # it in the console's wizard (live tracker topics, the pins and landmark from 3D Slicer
    # markups); until a complete calibration is applied the loop knows no geometry (no
    # fixture, no drilling: the robot's own compliance only).
    calibrate: bool = False
    fiducials: str | None = None
    landmark: str | None = None
    tracker_prefix: str = "/atracsys"
    tracker_markers: tuple[str, str] = ("drill", "ref")
    tracker_units: str = "mm"
    #: The wizard's registration frame: robot (the paper's chain: T_image_robot fixed),
    #: tracker, or ref (the anatomy's reference marker, followed live by the loop).
    registration_frame: str = "robot"
    warmup_ticks: int = 5  # ticks before the loop thread starts (loads compiled kernels)

    def __post_init__(self) -> None:
        if self.registration_frame not in ("robot", "tracker", "ref"):
            raise ValueError(f"--registration-frame {self.registration_frame!r}: robot, "
                             "tracker or ref")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r}: valid {', '.join(BACKENDS)}")
        preset(self.preset)  # ValueError listing the presets
        if self.backend != "rems" and (self.sim_ground_truth or self.calibration
                                       or self.calibrate):
            raise ValueError("--sim-ground-truth, --calibration and --calibrate apply to "
                             "--backend rems (the sim backend is its own ground truth)")
        if self.backend == "rems":
            if self.sim_ground_truth and self.calibration:
                raise ValueError("--sim-ground-truth and --calibration exclude each other")
            if not self.sim_ground_truth and not self.calibration:
                raise ValueError(NEEDS_CALIBRATION)
            if self.calibrate and not (self.calibration and self.fiducials and self.landmark):
                raise ValueError("--calibrate needs --calibration FILE (the file the wizard "
                                 "writes; absent or incomplete is fine), --fiducials MARKUPS "
                                 "(the pins in the image) and --landmark MARKUPS (the "
                                 "verification landmark)")
        elif self.fiducials or self.landmark:
            raise ValueError("--fiducials and --landmark apply to --backend rems --calibrate "
                             "(the simulator places its own pins)")
        cls = type(self)  # (a dataclass's class attributes are its defaults)
        tracker_given = (self.tracker_prefix != cls.tracker_prefix
                         or self.tracker_units != cls.tracker_units
                         or tuple(self.tracker_markers) != tuple(cls.tracker_markers))
        wizard_here = self.backend == "sim" or self.calibrate
        if tracker_given and not (self.backend == "rems" and self.calibrate):
            raise ValueError("--tracker-prefix, --tracker-markers and --tracker-units apply to "
                             "--backend rems --calibrate (the simulator has its own tracker)")
        if self.registration_frame != "robot" and not wizard_here:
            raise ValueError("--registration-frame applies where the console's wizard runs: "
                             "the simulator, or --backend rems --calibrate")
        markers = tuple(self.tracker_markers)
        if len(markers) != 2 or len(set(markers)) != 2 or not all(
                isinstance(m, str) and m.strip("/") for m in markers):
            raise ValueError(f"--tracker-markers {list(markers)}: two distinct names (the "
                             "drill's and the reference's)")


class Console:
    """The running console: loop + backend over one anatomy; thread-safe operator surface.

    Call :meth:`start` once, :meth:`stop` at the end (robot held, thread joined).
    """

    def __init__(self, seg: Segmentation, fields: SDFSet, options: ConsoleOptions | None = None,
                 source: str = "", sessions_dir=None, calibration_path=None,
                 calibration_settings=None) -> None:
        from .calibration.console_wizard import ConsoleCalibration
        from .session.live import LiveSessions

        self.options = opt = options or ConsoleOptions()
        self.seg = seg
        self.fields = fields
        self.source = source
        self.preset_name = opt.preset
        self.stats = {st.name: st for st in seg.stats()}
        params = LiveParams.from_preset(fields.names, opt.preset, mode=opt.mode,
                                        burr_radius_mm=opt.burr_radius_mm)
        start = start_point(seg, stats=list(self.stats.values()))
        self._start_image = start
        #: ``<ns>/sim/control`` publisher: the virtual hand of ``vfconsole sim-node`` (REMS
        #: backend with --sim-ground-truth only); None otherwise.
        self._sim_control = None
        if opt.backend == "rems":
            self.rig = self._rems_rig(params, start)
            self.backend = self.rig.backend
        else:
            self.rig = sim_rig(seg, fields, params, start, seed=opt.seed, rate_hz=opt.rate_hz)
            self.backend = self.rig.sim
        self.loop = self.rig.loop
        self.params = self.rig.params
        self.T_image_robot = invert(self.rig.T_robot_image)
        self.thread: LoopThread | None = None
        self._realtime = None
        self._lock = threading.Lock()  # serialises operator commands from UI and API
        self._t_start = time.monotonic()
        self._hand_image: np.ndarray | None = None
        #: Extra sections of :meth:`status` (name → callable returning a JSON-ready dict),
        #: e.g. the UI's update counters, registered by the server that owns them.
        self.status_sections: dict = {}
        self.status_sections["geometry"] = self._geometry_status
        if opt.backend == "rems":
            self.status_sections["backend_topics"] = self._backend_topics
        #: Session recording (the Session tab and ``/api/session``); ``sessions_dir``: None
        #: for ``$VFCONSOLE_SESSIONS`` or ``./sessions``.
        self.sessions = LiveSessions(self, sessions_dir)
        self.status_sections["session"] = self.sessions.status
        #: The calibration wizard in the console (the Calibration tab and
        #: ``/api/calibration``); its store file: ``calibration_path``, else
        #: ``<sessions dir>/calibration-sim.json`` (sim) or ``--calibration`` /
        #: ``<sessions dir>/calibration.json`` (rems). ``calibration_settings``: the
        #: wizard's :class:`~console.calibration.wizard.WizardSettings` (tests: faster).
        self.calibration = ConsoleCalibration(self, calibration_path,
                                              settings=calibration_settings)
        self.status_sections["calibration"] = self.calibration.status

    # ------------------------------------------------------------------ REMS backend
    def _rems_rig(self, params: LiveParams, start: np.ndarray) -> RemsRig:
        """The loop on the REMS over CRTK/ROS 1 (``console/robots/rems.py``).

        Connects (RosUnavailable with the install hint; RuntimeError: no master, no robot,
        or no sim node for --sim-ground-truth; UnitsError), then wires the geometry: with
        ``sim_ground_truth`` the simulator model the sim node runs (``sim_node.make_sim``:
        T_ee_tip, load, bias; the anatomy placed as ``sim_rig`` places it), otherwise the
        calibration file (:func:`load_rig_calibration`).
        """
        from .control.loop import ControlLoop, LoopConfig, no_compensation
        from .control.params import ParamStore
        from .drilling.metrics import TrialMetrics
        from .drilling.volume import DrillVolume
        from .robots.rems import make_rems_backend

        opt = self.options
        geometry = None if opt.sim_ground_truth else \
            rig_calibration_or_none(opt.calibration, opt.burr_radius_mm, opt.calibrate)
        backend = make_rems_backend(opt.ns, opt.rate_hz, opt.units)
        try:
            if opt.sim_ground_truth:
                T_robot_image, p_ee_tip, compensate = self._sim_ground_truth(start)
                self._sim_control = self._connect_sim_control(backend)
                source = "sim-ground-truth"
            elif isinstance(geometry, str):  # --calibrate, nothing usable yet
                T_robot_image, p_ee_tip, compensate = np.eye(4), np.zeros(3), None
                source = geometry
                params = dataclasses.replace(params, vf_on=False)
            else:
                T_robot_image, p_ee_tip, compensate, source = geometry
            config = LoopConfig(T_image_robot=invert(T_robot_image), p_ee_tip=p_ee_tip,
                                gravity=compensate or no_compensation, rate_hz=opt.rate_hz,
                                geometry_known=compensate is not None)
            drill = DrillVolume.from_segmentation(self.seg, critical=list(self.fields.names))
            ref = params.fixture[0]
            metrics = TrialMetrics(self.fields.names, ref.tau0_mm, ref.tauf_mm,
                                   voxel_volume_mm3=self.seg.voxel_volume_mm3)
            store = ParamStore(params)
            loop = ControlLoop(backend, self.fields, store, config, drill, metrics)
        except BaseException:
            if self._sim_control is not None:
                self._sim_control.unregister()
            backend.close()
            raise
        return RemsRig(backend, loop, store, drill, metrics, T_robot_image, source)

    def _sim_ground_truth(self, start: np.ndarray):
        """(T_robot_image, p_ee_tip, load compensation) from the sim node's own model."""
        from .robots.sim_node import make_sim
        from .trial import place_anatomy

        model = make_sim(self.options.seed)
        T_robot_image = place_anatomy(model, start)
        bias = model.sensor_bias()

        def compensate(T_robot_ee, w_ee):
            return w_ee - model.ground_truth_load(T_robot_ee) - bias

        return T_robot_image, model.T_ee_tip[:3, 3].copy(), compensate

    def _connect_sim_control(self, backend):
        """The publisher of ``<ns>/sim/control``, once the sim node subscribes it.

        No subscriber means no ``vfconsole sim-node`` on the namespace (a real robot?):
        the simulator's ground truth would then be wrong geometry, so refuse."""
        from .robots import ros1

        r = ros1.ros()
        topic = ros1.join_ns(self.options.ns, "sim/control")
        pub = r.rospy.Publisher(topic, r.std_msgs.String, queue_size=10)
        deadline = time.monotonic() + backend.config.connect_timeout_s
        while pub.get_num_connections() < 1:
            if time.monotonic() > deadline:
                pub.unregister()
                raise RuntimeError(
                    f"--sim-ground-truth: nothing subscribes {topic}, so {self.options.ns} "
                    "is not `vfconsole sim-node`. The simulator's ground truth is only for "
                    "the sim node; a real robot needs --calibration FILE.")
            time.sleep(0.01)
        return pub

    def _sim_control_send(self, **doc) -> None:
        from .robots import ros1

        self._sim_control.publish(ros1.ros().std_msgs.String(data=json.dumps(doc)))

    @property
    def has_virtual_hand(self) -> bool:
        """Whether the console drives a virtual hand (the simulator in-process, or the sim
        node's over ``<ns>/sim/control``); a real robot is moved by the surgeon's hand."""
        return self.options.backend == "sim" or self._sim_control is not None

    def _backend_topics(self) -> dict:
        """The ``backend_topics`` status section: the REMS backend's ``topic_status()``
        (per topic count/age/rate/stale, sent counts, connected, state, notice) and
        ``enable_hint``: what the operator must do in the robot's own GUI (None when
        nothing)."""
        doc = self.backend.topic_status()
        hint = None
        if doc.get("state") == "DISABLED" and not self.backend.config.remote_enable:
            hint = ("enable the robot in its own GUI (Research mode); the console's Enable "
                    "is the deadman of the fixture and safety layer")
        doc["enable_hint"] = hint
        return doc

    def _geometry_status(self) -> dict:
        """The ``geometry`` status section: where T_image_robot, p_ee_tip and the load
        compensation come from, and the warning the UI shows (None when none)."""
        sim = self.options.backend == "sim"
        if not sim and not self.loop.config.geometry_known:
            return {"source": self.rig.geometry_source, "known": False,
                    "warning": UNCALIBRATED_WARNING}
        src = "simulator" if sim else self.rig.geometry_source
        applied = self.calibration.applied if hasattr(self, "calibration") else None
        if applied is not None:
            src = f"calibration applied in the console ({self.calibration.path})"
        doc = {"source": src, "known": True,
               "warning": SIM_GROUND_TRUTH_WARNING if src == "sim-ground-truth" else None}
        ref = self.loop.config.reference
        if ref is not None:  # followed live: known only while the marker is usable
            problem = self.loop._tracker_problem
            doc.update(known=not problem, reference_marker=ref.marker,
                       reference_problem=problem or None)
        return doc

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the loop thread (real time). The simulator is enabled here; the REMS
        enables in its own GUI (the backend's notice says so), its loop follows the robot's
        ``measured_cf`` (:class:`~console.robots.rems.RobotPacedTimer`)."""
        opt = self.options
        timer = None
        self._realtime = configure_realtime(switch_interval_s=opt.switch_interval_s)
        if opt.backend == "rems":
            from .robots.rems import RobotPacedTimer

            if self._sim_control is not None:
                self._sim_control_send(reset_hand=True)
            self.backend.state_command("enable")  # the REMS: a notice (enable in its GUI)
            for _ in range(opt.warmup_ticks):  # the first kernel calls stall: not timed
                self.backend.wait_for_data(0.1)
                self.loop.tick()
            timer = RobotPacedTimer(self.backend, 1.0 / opt.rate_hz)
        else:
            self.backend.reset_hand()
            self.backend.state_command("enable")
        self.thread = LoopThread(self.loop, timer=timer,
                                 realtime_priority=opt.realtime_priority)
        self.thread.start()

    def stop(self) -> None:
        """Hold the robot, stop the loop, disable the robot (idempotent); the REMS backend
        is closed (topics unregistered)."""
        self.loop.operator_enable = False
        if self.thread is not None and self.thread.is_alive():
            time.sleep(5 * self.loop.dt)  # a few ticks: the loop commands its hold itself
            self.thread.stop()
        self.sessions.close()  # after the last tick: the recording ends with the hold
        self.calibration.close()  # the solver's worker process
        self.backend.servo_cf(np.zeros(6))
        self.backend.state_command("disable")
        if self.options.backend == "rems":
            if self._sim_control is not None:
                self._sim_control.unregister()
                self._sim_control = None
            self.backend.close()
        if self._realtime is not None:
            restore_realtime(self._realtime)
            self._realtime = None

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    # ------------------------------------------------------------------ reads
    @property
    def snapshot(self) -> Snapshot | None:
        """The loop's latest snapshot (immutable; None before the first tick)."""
        return self.loop.snapshot

    def loop_stats(self) -> dict:
        """Rate and lateness of the last ticks (``LoopStats`` as a dict; NaN → None)."""
        if self.thread is None:
            return {"rate_hz": None, "late_p50_ms": None, "late_p99_ms": None,
                    "late_max_ms": None, "missed": 0, "ticks": 0}
        return _finite_or_none(dataclasses.asdict(self.thread.timer.stats()))

    def status(self) -> dict:
        """Everything the Live panel and ``GET /api/status`` show (JSON-ready)."""
        snap = self.snapshot
        decision = self.loop.decision
        fault = decision.fault if decision is not None else None
        doc = {
            "backend": self.options.backend,
            "source": self.source,
            "running": self.running,
            # The loop thread died (robot paused, nothing commanded): shown as the fault.
            "loop_error": (None if self.thread is None or self.thread.error is None
                           else f"control loop stopped: {self.thread.error!r}"),
            "uptime_s": time.monotonic() - self._t_start,
            "robot_state": snap.state if snap else None,
            "safety": snap.safety if snap else None,
            "hold": snap.hold if snap else True,
            "operator_enable": bool(self.loop.operator_enable),
            "estop": bool(self.loop.operator_estop),
            "fault": None if fault is None else {"code": fault.code, "message": fault.message,
                                                 "t_s": fault.t_s},
            "conditions": list(snap.conditions) if snap else [],
            "fault_history": list(dict.fromkeys(self.loop.faults)),
            "loop": {**self.loop_stats(), "scheduling": self.thread.scheduling
                     if self.thread is not None else None},
            "streams": {"pose_age_ms": snap.pose_age_ms if snap else None,
                        "force_age_ms": snap.force_age_ms if snap else None,
                        "snapshot_age_ms": (time.monotonic() - snap.t_s) * 1e3
                        if snap else None},
            "nearest": None,
            "tick": snap.tick if snap else 0,
            "tip_image_mm": snap.p_image_tip.tolist() if snap else None,
            "hand": {"target_image_mm": None if self._hand_image is None
                     else self._hand_image.tolist(),
                     "force_n": float(np.linalg.norm(snap.f_hand)) if snap else None},
        }
        for name, section in list(self.status_sections.items()):
            doc[name] = section()
        if snap is not None and snap.nearest is not None:
            k = self.fields.names.index(snap.nearest)
            # beyond_field: farther than the field reaches; the distance is a lower bound.
            doc["nearest"] = {"name": snap.nearest,
                              "distance_mm": float(snap.distances_mm[k]),
                              "beyond_field": bool(snap.far[k])}
        return _finite_or_none(doc)

    def anatomies(self) -> list[dict]:
        """Every segment: name, label, colour (hex), drillable, and whether it has a field."""
        crit = set(self.fields.names)
        out = []
        for s in self.seg.segments:
            out.append({"name": s.name, "label": int(s.label), "color": _hex(s.color),
                        "drillable": bool(s.drillable), "critical": s.name in crit,
                        "volume_mm3": self.stats[s.name].volume_mm3
                        if s.name in self.stats else None})
        return out

    def params_doc(self, p: LiveParams | None = None) -> dict:
        """The live parameters as a JSON document (the ``/api/params`` schema)."""
        p = p or self.params.current
        return {
            "preset": self.preset_name,
            "vf_on": p.vf_on,
            "mode": p.mode,
            "burr_radius_mm": p.burr_radius_mm,
            "drill_on": p.drill_on,
            "gains": dataclasses.asdict(p.gains),
            "anatomies": {n: {"enabled": on, "tau0_mm": f.tau0_mm, "tauf_mm": f.tauf_mm,
                              "lam": f.lam}
                          for n, f, on in zip(p.names, p.fixture, p.enabled, strict=True)},
        }

    def trial(self) -> dict:
        """Trial metrics so far (drilled volume, damage and minimum distance per anatomy)."""
        doc = self.rig.metrics.summary()
        doc["removed_mm3"] = float(self.rig.drill.removed_volume_mm3)
        return _finite_or_none(doc)

    # ------------------------------------------------------------------ parameters
    def update_params(self, doc: dict, source: str) -> dict:
        """Validate a (partial) parameter document and queue it; the parameters as they will be.

        Same schema as :meth:`params_doc` (``preset`` applies a preset's τ0/τf/λ to every
        anatomy first). Raises :class:`CommandError` naming the field that is wrong.
        """
        if not isinstance(doc, dict):
            raise CommandError("parameters must be a JSON object")
        with self._lock:
            changes = self._changes(doc)
            try:
                candidate = self.params.request(source, **changes) if changes else \
                    self.params.current
            except ValueError as exc:
                raise CommandError(str(exc)) from None
            if "preset" in doc:
                self.preset_name = doc["preset"]
            return self.params_doc(candidate)

    def apply_preset(self, name: str, source: str) -> dict:
        """Every anatomy's τ0/τf/λ from preset ``name`` (``dental_stone``, ``temporal_bone``)."""
        return self.update_params({"preset": name}, source)

    def _changes(self, doc: dict) -> dict:
        """The ParamStore request of a parameter document (CommandError naming bad fields)."""
        known = {"preset", "vf_on", "mode", "burr_radius_mm", "drill_on", "gains", "anatomies"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise CommandError(f"unknown parameter(s) {unknown}; known: {sorted(known)}")
        cur = self.params.current
        changes: dict = {}
        for key in ("vf_on", "drill_on"):
            if key in doc:
                changes[key] = _bool(doc[key], key)
        if changes.get("vf_on") and not self.loop.config.geometry_known:
            raise CommandError("vf_on: no calibration is applied yet (--calibrate), so where "
                               "the burr is in the image is unknown; finish the calibration "
                               "and apply it first")
        if "mode" in doc:
            if doc["mode"] not in MODES:
                raise CommandError(f"mode {doc['mode']!r}: valid {', '.join(MODES)}")
            changes["mode"] = doc["mode"]
        if "burr_radius_mm" in doc:
            changes["burr_radius_mm"] = _number(doc["burr_radius_mm"], "burr_radius_mm")
        if "gains" in doc:
            g = doc["gains"]
            if not isinstance(g, dict) or set(g) - set(_GAIN_KEYS):
                raise CommandError(f"gains must be an object with keys among {list(_GAIN_KEYS)}")
            values = dataclasses.asdict(cur.gains)
            values.update({k: _number(v, f"gains.{k}") for k, v in g.items()})
            try:
                changes["gains"] = AdmittanceGains(**values)
            except ValueError as exc:
                raise CommandError(str(exc)) from None
        fixture = dict(zip(cur.names, cur.fixture, strict=True))
        touched: set[str] = set()
        if "preset" in doc:
            try:
                p = preset(doc["preset"])
            except ValueError as exc:
                raise CommandError(str(exc)) from None
            fixture = dict.fromkeys(cur.names, p)
            touched = set(cur.names)
        if "anatomies" in doc:
            per = doc["anatomies"]
            if not isinstance(per, dict):
                raise CommandError("anatomies must be an object {name: {...}}")
            enabled = {}
            for name, fields in per.items():
                if name not in cur.names:
                    raise CommandError(f"anatomies: no anatomy {name!r}; anatomies: "
                                       f"{', '.join(cur.names)}")
                if not isinstance(fields, dict) or set(fields) - {"enabled", "tau0_mm",
                                                                  "tauf_mm", "lam"}:
                    raise CommandError(f"anatomies[{name!r}] must be an object with keys among "
                                       "enabled, tau0_mm, tauf_mm, lam")
                if "enabled" in fields:
                    enabled[name] = _bool(fields["enabled"], f"anatomies[{name!r}].enabled")
                f = fixture[name]
                vals = {k: _number(fields.get(k, getattr(f, k)), f"anatomies[{name!r}].{k}")
                        for k in ("tau0_mm", "tauf_mm", "lam")}
                if any(k in fields for k in vals):
                    try:
                        fixture[name] = FixtureParams(**vals)
                    except ValueError as exc:
                        raise CommandError(f"anatomies[{name!r}]: {exc}") from None
                    touched.add(name)
            if enabled:
                changes["enabled"] = enabled
        if touched:
            changes["fixture"] = {n: fixture[n] for n in cur.names if n in touched}
        return changes

    # ------------------------------------------------------------------ operator
    def enable(self, source: str = "ui") -> None:
        """The operator's enable (a press: the safety layer needs a fresh edge while idle)."""
        if self.options.backend == "rems" and \
                self.backend.operating_state().state.value == "DISABLED":
            # The REMS enables in its own GUI: the backend does not send it, and its notice
            # tells the operator so (this press is the console's deadman, as with the sim).
            self.backend.state_command("enable")
        if self.loop.operator_enable:
            # Already pressed (e.g. after a fault): release for one tick so the next press
            # is a real edge, as a deadman pedal would be lifted and pressed again.
            self.loop.operator_enable = False
            time.sleep(3 * self.loop.dt)
        self.loop.operator_enable = True

    def disable(self, source: str = "ui") -> None:
        """Release enable: the loop holds at once (no fault)."""
        self.loop.operator_enable = False

    def estop(self, source: str = "ui") -> None:
        """Engage the e-stop: hold at once, latch a fault."""
        self.loop.operator_estop = True
        self.loop.operator_enable = False

    def release_estop(self, source: str = "ui") -> None:
        """Release the e-stop button (the fault stays latched until acknowledged)."""
        self.loop.operator_estop = False

    def acknowledge(self, source: str = "ui") -> None:
        """Acknowledge the latched fault (then clear the condition and enable again)."""
        self.loop.acknowledge()

    # ------------------------------------------------------------------ virtual hand
    def hand_target_image(self) -> np.ndarray | None:
        """Where the virtual hand pulls the burr (image mm), None when it lets go."""
        return None if self._hand_image is None else self._hand_image.copy()

    def set_hand_image(self, p_image) -> None:
        """Pull the burr toward ``p_image`` (3,) image mm through the simulator's hand spring
        (in-process, or the sim node's over ``<ns>/sim/control``). With a real robot there
        is no virtual hand: :class:`CommandError`."""
        if not self.has_virtual_hand:
            raise CommandError("no virtual hand with a real robot (--backend rems with a "
                               "calibration): the surgeon's hand moves the drill")
        p = np.asarray(p_image, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise CommandError(f"hand target {p.tolist()} is not finite")
        p_robot = apply(self.rig.T_robot_image, p)
        self._hand_image = p
        if self._sim_control is not None:
            self._sim_control_send(hand_target=[float(v) for v in p_robot])
        else:
            self.backend.set_hand_target(p_robot)

    def reset_hand(self) -> None:
        """Put the hand on the burr: no pull (nothing to do without a virtual hand)."""
        if self._sim_control is not None:
            self._sim_control_send(reset_hand=True)
        elif self.options.backend == "sim":
            self.backend.reset_hand()
        self._hand_image = None

    def tip_image(self) -> np.ndarray:
        """The burr centre now (image mm), from the latest snapshot or the robot."""
        snap = self.snapshot
        if snap is not None and np.all(np.isfinite(snap.p_image_tip)):
            return snap.p_image_tip.copy()
        T_image_robot = self.loop.config.T_image_robot  # (what the loop uses now)
        if self.options.backend == "sim":
            return apply(T_image_robot, self.backend.tip_robot())
        cp = self.backend.measured_cp()
        if not cp.ok or not self.loop.config.geometry_known:
            return self._start_image.copy()  # (where the geometry puts the burr's home)
        return apply(T_image_robot, apply(cp.T, self.loop.config.p_ee_tip))


def _hex(rgb) -> str:
    r, g, b = (min(255, max(0, round(float(c) * 255))) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


def _bool(v, name: str) -> bool:
    if not isinstance(v, bool):
        raise CommandError(f"{name} must be true or false, got {v!r}")
    return v


def _number(v, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CommandError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _finite_or_none(x):
    """JSON-ready copy: NaN/inf → None (JSON has no NaN; None says "no value", never 0)."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


@dataclass
class RemsRig:
    """The loop wired to the REMS over CRTK/ROS 1 (the counterpart of ``trial.SimRig``).

    ``geometry_source``: ``"sim-ground-truth"`` or ``"calibration <file>"``."""

    backend: object  # console.robots.rems.RemsBackend (imported lazily: ROS is optional)
    loop: object
    params: object
    drill: object
    metrics: object
    T_robot_image: np.ndarray
    geometry_source: str


def rig_calibration_or_none(path: str, burr_radius_mm: float, calibrate: bool):
    """:func:`load_rig_calibration`'s answer, or with ``calibrate`` (``--calibrate``) the
    reason the loop starts without geometry (a string) when the file is absent or not yet
    complete. A file that exists but is broken (bad JSON, another tool, edited results) is
    refused either way: the wizard would otherwise write over it."""
    from pathlib import Path

    if not calibrate:
        return load_rig_calibration(path, burr_radius_mm)
    if not Path(path).exists():
        return f"uncalibrated: {path} does not exist yet (the wizard writes it)"
    try:
        return load_rig_calibration(path, burr_radius_mm)
    except NotUsableByTheLoop as exc:
        return f"uncalibrated: {exc}"


class NotUsableByTheLoop(ValueError):
    """A calibration file that loads but cannot give the loop its geometry yet (incomplete,
    or registered to the reference marker): ``--calibrate`` starts without geometry then."""


def load_rig_calibration(path: str, burr_radius_mm: float):
    """``(T_robot_image, p_ee_tip, compensate, source)`` for the loop from the calibration
    file ``path`` (``console/calibration/store.py``).

    The file must load (the store's checks: schema, a tool with this ``burr_radius_mm``,
    every result in force reproduced from its samples) and be complete — pivot, hand-eye,
    registration (not stale) and gravity — so that ``T_image_robot`` (registration),
    ``p_ee_tip`` (hand-eye ∘ pivot, mm) and the load compensation (the gravity model) all
    come from it; otherwise ValueError (CalibrationError) saying what is wrong: geometry is
    never filled in with a default. A registration to the reference marker (the loop then
    follows the marker's live pose) is refused here: only the console's wizard
    (``--calibrate``) applies one, after a verification touch in that session.
    """
    try:
        from .calibration.store import CalibrationStore, Tool
    except ImportError:
        raise ValueError(f"--calibration {path}: this build has no calibration store to "
                         "load it with (console/calibration/store.py); --backend rems cannot "
                         "start without one (--sim-ground-truth only for `vfconsole "
                         "sim-node`)") from None
    from pathlib import Path

    # The console has no tool name of its own yet: the file's name, with the console's burr
    # radius, so a file for another burr size is refused by the store.
    try:
        name = json.loads(Path(path).read_text(encoding="utf-8"))["tool"]["name"]
    except Exception:  # unreadable or malformed: the store's load names the problem
        name = None
    tool = Tool(name if isinstance(name, str) and name.strip() else "(unnamed tool)",
                burr_radius_mm)
    cs = CalibrationStore.load(path, tool).calibration_set()
    if not cs.complete:
        why = [f"no {k} calibration in force" for k in cs.missing()] + list(cs.warnings)
        raise NotUsableByTheLoop(
            f"--calibration {path}: incomplete for the loop: {'; '.join(why)}. "
            "--backend rems needs pivot, hand-eye, registration and gravity")
    if cs.needs_reference_marker:
        raise NotUsableByTheLoop(
            f"--calibration {path}: the registration is to the reference marker, which the "
            "loop follows live only in a console that verified it: start with --calibrate "
            "(the wizard; redo the verification, then Apply), or register in the robot or "
            "tracker frame")
    T = np.asarray(cs.T_image_robot(), dtype=float)
    p = np.asarray(cs.p_ee_tip, dtype=float).reshape(3)
    return invert(T), p, cs.compensate, f"calibration {path}"


__all__ = ["Console", "ConsoleOptions", "CommandError", "PARAM_BOUNDS", "PRESETS",
           "RemsRig", "SIM_GROUND_TRUTH_WARNING", "load_rig_calibration", "start_point"]


# ====================================================================== serving
LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds only the loopback interface (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: assume it reaches the network


class PortBusyError(OSError):
    """A port the console needs is taken (the message names it and the option to change)."""


def bind_socket(host: str, port: int, option: str):
    """A listening TCP socket on ``host:port``; :class:`PortBusyError` naming ``option``."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise PortBusyError(f"cannot listen on {host}:{port} ({exc.strerror}); another "
                            f"program (another vfconsole?) uses it: pass {option} "
                            "with a free port") from None
    sock.listen(128)
    return sock


def port_free(host: str, port: int) -> bool:
    """Whether ``host:port`` can be bound now (checked before the slow start-up steps)."""
    try:
        bind_socket(host, port, "").close()
    except PortBusyError:
        return False
    return True


@dataclass
class ServeOptions:
    """Where and how ``vfconsole run`` serves the console."""

    host: str = "127.0.0.1"
    port: int = 8080  # viser: the 3D scene and panels (page + WebSocket)
    api_port: int = 8081  # FastAPI: REST API and its docs
    token: str | None = None  # required by the API on a non-loopback bind
    scene_hz: float = 30.0  # scene updates (poses, arrows, lines)
    panel_hz: float = 5.0  # panels (status, metrics, plots)
    mesh_hz: float = 2.0  # re-meshing of drilled bone
    #: SCHED_FIFO priority for the console's other threads (UI, servers), below the loop's;
    #: None leaves them normal. See ``timing.raise_process_threads``.
    threads_priority: int | None = 1


class ConsoleServer:
    """The console's servers around a :class:`Console`: viser (scene + panels), the REST API
    (uvicorn), and the UI thread that pushes snapshots to the browser.

    ``start()`` binds both ports (PortBusyError naming the option), builds the scene, starts
    the servers, the UI thread and the loop; ``stop()`` holds the robot first, then stops
    everything (idempotent).
    """

    def __init__(self, console: Console, options: ServeOptions | None = None,
                 log=print) -> None:
        self.console = console
        self.options = opt = options or ServeOptions()
        self.log = log
        if not is_loopback(opt.host) and not opt.token:
            raise ValueError(f"--host {opt.host} is not loopback: the API then needs a token "
                             "(--token)")
        if opt.port == opt.api_port:
            raise ValueError(f"--port and --api-port are both {opt.port}: they must differ")
        self.viser = None
        self.ui = None
        self._uvicorn = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.ui_error: BaseException | None = None
        self.scheduling = "normal"  # of the threads other than the loop

    @property
    def viewer_url(self) -> str:
        return f"http://{_url_host(self.options.host)}:{self.options.port}"

    @property
    def api_url(self) -> str:
        return f"http://{_url_host(self.options.host)}:{self.options.api_port}"

    def start(self) -> None:
        import uvicorn

        from . import ui
        from .api import make_api

        opt = self.options
        api_sock = bind_socket(opt.host, opt.api_port, "--api-port")
        try:
            if not port_free(opt.host, opt.port):
                raise PortBusyError(f"cannot listen on {opt.host}:{opt.port} (in use): pass "
                                    "--port with a free port")
            t0 = time.perf_counter()
            self.viser = ui.open_server(opt.host, opt.port)
            self.ui = ui.ConsoleUI(self.viser, self.console)
            self.ui.panels.session_tab.api_url = self.api_url  # reports open from the API
            self.log(f"scene ready in {time.perf_counter() - t0:.1f} s")
        except BaseException:
            api_sock.close()
            if self.viser is not None:
                self.viser.stop()
            raise
        app = make_api(self.console, token=opt.token, viewer_url=self.viewer_url)
        config = uvicorn.Config(app, log_level="warning", lifespan="off")
        self._uvicorn = uvicorn.Server(config)
        self._spawn("vfconsole-api", lambda: self._uvicorn.run(sockets=[api_sock]))
        self.console.start()
        self._spawn("vfconsole-ui", self._ui_loop)
        self.scheduling = self._raise_threads()
        self.console.status_sections["ui"] = self._ui_status

    def _ui_status(self) -> dict:
        """The ``ui`` section of ``GET /api/status``: browsers connected, scene updates."""
        return {"clients": len(self.viser.get_clients()) if self.viser is not None else 0,
                "scene_updates_sent": self.ui.updates_sent if self.ui is not None else 0,
                "threads_scheduling": self.scheduling}

    def _raise_threads(self) -> str:
        """The other threads just above normal scheduling, when the loop got real time."""
        from .control.timing import raise_process_threads

        loop = self.console.thread
        if self.options.threads_priority is None or loop is None:
            return "normal"
        deadline = time.monotonic() + 1.0
        while loop.scheduling == "normal" and time.monotonic() < deadline:
            time.sleep(0.01)  # the loop thread sets its own scheduling as it starts
        if not loop.scheduling.startswith("SCHED_FIFO"):
            return "normal"
        outcomes = raise_process_threads(self.options.threads_priority,
                                         exclude=(loop.native_id,))
        granted = sum(v.startswith("SCHED_FIFO") for v in outcomes.values())
        return f"SCHED_FIFO {self.options.threads_priority} ({granted} threads)"

    def _spawn(self, name: str, target) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _ui_loop(self) -> None:
        """Scene at ``scene_hz``, panels and meshes at their slower rates, on deadlines."""
        opt = self.options
        period = 1.0 / opt.scene_hz
        every_panel = max(1, round(opt.scene_hz / opt.panel_hz))
        every_mesh = max(1, round(opt.scene_hz / opt.mesh_hz))
        k = 0
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                # No browser: no scene to draw (a tab that connects gets the current state
                # on the next update); the panels keep refreshing (they also drive the
                # calibration wizard and the session list).
                viewers = bool(self.viser.get_clients())
                if viewers:
                    self.ui.update()
                if k % every_panel == 0:
                    self.ui.refresh_panels()
                if viewers and k % every_mesh == 0:
                    self.ui.update_meshes()
                k += 1
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:
                    next_t = time.monotonic()  # fell behind: skip, do not catch up
                self._stop.wait(max(0.0, delay))
        except BaseException as exc:  # surfaced by the owner; the loop keeps supervising
            self.ui_error = exc
            raise

    def stop(self) -> None:
        """Hold the robot and stop the loop first, then the UI and the servers."""
        self.console.stop()
        self._stop.set()
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        for t in self._threads:
            t.join(timeout=3.0)
        if self.ui is not None:
            self.ui.close()
        if self.viser is not None:
            self.viser.stop()
            self.viser = None


def _url_host(host: str) -> str:
    if host in ("0.0.0.0", "::"):
        return "localhost"
    return f"[{host}]" if ":" in host else host
