"""The command surface: one running console's state, parameters and operator commands.

:class:`Console` owns the loop's rig and its thread and is the single, thread-safe command
surface that both the viser panels (``console/ui``) and the REST API (``console/api``) call,
so a change through one shows up in the other: parameters go through
:class:`~console.control.params.ParamStore` (validated at once, applied between ticks,
recorded as events); operator buttons set flags the loop reads once per tick; reads come from
the loop's published :class:`~console.loop.Snapshot` (immutable). It imports no UI, API or
server module (``docs/architecture.md``, the layer rule).

One operator in control (:class:`~console.surface.access.OperatorControl`, ``console.operator``):
a command whose ``source`` is a :class:`~console.surface.access.Client` (what both faces
pass) is refused unless that client holds control, the e-stop excepted; a plain string
source is an in-process caller (a script, a test, the shutdown). Every decision about a
client, and every change of holder, is an event of the running session; a change of holder
releases Enable (``docs/safety.md``).

Frames: the viewer's world frame is the **image** frame (anatomy meshes in image mm); the
robot frame sits in it at ``T_image_robot`` (from registration; the simulator's ground truth
until calibration lands).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams
from ..control.timing import configure_realtime, restore_realtime
from ..control.virtual_fixture import preset_params
from ..frames import apply, invert
from ..loop import LoopThread, Snapshot
from ..rigs import sim_rig, start_point
from ..rigs.calibration_file import NEEDS_CALIBRATION
from .access import OperatorControl, source_name
from .parameters import param_changes, params_to_doc
from .values import CommandError, anatomies_doc, finite_or_none, nearest_doc

BACKENDS = ("sim", "rems")

#: Shown in the status and the UI banner while the REMS backend runs on the simulator's model.
SIM_GROUND_TRUTH_WARNING = "SIM GROUND TRUTH — not for a real robot"

#: Shown while ``--calibrate`` runs without an applied calibration.
UNCALIBRATED_WARNING = ("UNCALIBRATED — no fixture: calibrate in the Calibration tab and "
                        "apply the result")


@dataclass
class ConsoleOptions:
    """How the console runs (``vfconsole run``'s options that reach the loop)."""

    backend: str = "sim"
    preset: str = "dental_stone"
    mode: str = "paper"
    burr_radius_mm: float = 1.0
    rate_hz: float = 1000.0
    seed: int = 0
    switch_interval_s: float = 1e-4  # docs/architecture.md: the loop needs the GIL back quickly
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
        preset_params(self.preset, ())  # ValueError listing the presets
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
    ``rig``: the loop wired to its backend (:func:`build_rig`; the composition root passes
    it, None builds it here from ``options``).
    """

    def __init__(self, seg: Segmentation, fields: SDFSet, options: ConsoleOptions | None = None,
                 source: str = "", sessions_dir=None, calibration_path=None,
                 calibration_settings=None, rig=None) -> None:
        from .calibration import ConsoleCalibration
        from .recording import LiveSessions

        self.options = opt = options or ConsoleOptions()
        self.seg = seg
        self.fields = fields
        self.source = source
        self.preset_name = opt.preset
        self.stats = {st.name: st for st in seg.stats()}
        params = initial_params(fields.names, opt)
        start = start_point(seg, stats=list(self.stats.values()))
        self._start_image = start
        self.rig = rig if rig is not None else build_rig(seg, fields, opt, params, start)
        self.backend = self.rig.backend if opt.backend == "rems" else self.rig.sim
        #: The sim node's virtual hand (REMS backend with --sim-ground-truth only), else None.
        self._node_hand = getattr(self.rig, "hand", None)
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
        #: Who holds control (the pages and the API ask it before every command).
        self.operator = OperatorControl(record=self.sessions.event)
        self.operator.subscribe(self._control_changed)
        self.status_sections["control"] = self.operator.doc

    def _control_changed(self, previous, new) -> None:
        """A change of holder releases Enable: the robot holds (no fault) and the new
        holder presses Enable again; nobody inherits a moving robot: a robot-driven
        calibration sweep is stopped and its step refused, and the robot is paused."""
        self.loop.operator_enable = False
        self.calibration.control_changed()

    @property
    def has_virtual_hand(self) -> bool:
        """Whether the console drives a virtual hand (the simulator in-process, or the sim
        node's over ``<ns>/sim/control``); a real robot is moved by the surgeon's hand."""
        return self.options.backend == "sim" or self._node_hand is not None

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
            problem = self.loop.tracker_problem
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
            from ..robots.rems import RobotPacedTimer

            if self._node_hand is not None:
                self._node_hand.reset()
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
            self.rig.close()
            self._node_hand = None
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
        return finite_or_none(dataclasses.asdict(self.thread.timer.stats()))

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
            "nearest": nearest_doc(snap, self.fields.names),
            "tick": snap.tick if snap else 0,
            "tip_image_mm": snap.p_image_tip.tolist() if snap else None,
            "hand": {"target_image_mm": None if self._hand_image is None
                     else self._hand_image.tolist(),
                     "force_n": float(np.linalg.norm(snap.f_hand)) if snap else None},
        }
        for name, section in list(self.status_sections.items()):
            doc[name] = section()
        return finite_or_none(doc)

    def anatomies(self) -> list[dict]:
        """Every segment: name, label, colour (hex), drillable, and whether it has a field."""
        return anatomies_doc(self.seg, self.stats, self.fields.names)

    def params_doc(self, p: LiveParams | None = None) -> dict:
        """The live parameters as a JSON document (the ``/api/params`` schema)."""
        return params_to_doc(p or self.params.current, self.preset_name)

    def trial(self) -> dict:
        """Trial metrics so far (drilled volume, damage and minimum distance per anatomy)."""
        doc = self.rig.metrics.summary()
        doc["removed_mm3"] = float(self.rig.drill.removed_volume_mm3)
        return finite_or_none(doc)

    # ------------------------------------------------------------------ parameters
    def update_params(self, doc: dict, source: str) -> dict:
        """Validate a (partial) parameter document and queue it; the parameters as they will be.

        Same schema as :meth:`params_doc` (``preset`` applies a preset's τ0/τf/λ to every
        anatomy first). Raises :class:`CommandError` naming the field that is wrong.
        """
        self.operator.authorize(source, "params")
        if not isinstance(doc, dict):
            raise CommandError("parameters must be a JSON object")
        with self._lock:
            changes = param_changes(doc, self.params.pending,
                                    self.loop.config.geometry_known)
            try:
                candidate = self.params.request(source_name(source), **changes) if changes \
                    else self.params.pending
            except ValueError as exc:
                raise CommandError(str(exc)) from None
            if "preset" in doc:
                self.preset_name = doc["preset"]
            return self.params_doc(candidate)

    def apply_preset(self, name: str, source: str) -> dict:
        """Every anatomy's τ0/τf/λ from preset ``name`` (``dental_stone``, ``temporal_bone``)."""
        return self.update_params({"preset": name}, source)

    # ------------------------------------------------------------------ operator
    def enable(self, source="ui") -> None:
        """The operator's enable (a press: the safety layer needs a fresh edge while idle)."""
        self.operator.authorize(source, "enable")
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

    def disable(self, source="ui") -> None:
        """Release enable: the loop holds at once (no fault)."""
        self.operator.authorize(source, "disable")
        self.loop.operator_enable = False

    def estop(self, source="ui") -> None:
        """Engage the e-stop: hold at once, latch a fault. Accepted from every client, in
        control or not."""
        self.loop.operator_estop = True
        self.loop.operator_enable = False
        self.operator.authorize(source, "estop")  # (recorded after the robot holds)

    def release_estop(self, source="ui") -> None:
        """Release the e-stop button (the fault stays latched until acknowledged)."""
        self.operator.authorize(source, "release_estop")
        self.loop.operator_estop = False

    def acknowledge(self, source="ui") -> None:
        """Acknowledge the latched fault (then clear the condition and enable again)."""
        self.operator.authorize(source, "acknowledge")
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
        if self._node_hand is not None:
            self._node_hand.pull(p_robot)
        else:
            self.backend.set_hand_target(p_robot)

    def reset_hand(self) -> None:
        """Put the hand on the burr: no pull (nothing to do without a virtual hand)."""
        if self._node_hand is not None:
            self._node_hand.reset()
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


def initial_params(names, options: ConsoleOptions) -> LiveParams:
    """The parameters a console starts with: ``options``' preset for every anatomy of
    ``names``, its compliance mode and burr radius (fixture on, drill off)."""
    return LiveParams.from_preset(names, options.preset, mode=options.mode,
                                  burr_radius_mm=options.burr_radius_mm)


def build_rig(seg: Segmentation, fields: SDFSet, options: ConsoleOptions, params: LiveParams,
              start: np.ndarray):
    """The rig ``options`` asks for: :func:`~console.rigs.sim_rig` (the simulator) or
    :func:`~console.rigs.rems.rems_rig` (the REMS over CRTK/ROS 1; RosUnavailable,
    RuntimeError, UnitsError or ValueError when it cannot connect or has no geometry).
    ``start`` (3,) image mm: where the burr starts."""
    opt = options
    if opt.backend != "rems":
        return sim_rig(seg, fields, params, start, seed=opt.seed, rate_hz=opt.rate_hz)
    from ..rigs.rems import rems_rig

    return rems_rig(seg, fields, params, start, ns=opt.ns, rate_hz=opt.rate_hz,
                    units=opt.units, burr_radius_mm=opt.burr_radius_mm,
                    calibration=opt.calibration, calibrate=opt.calibrate,
                    sim_ground_truth_seed=opt.seed if opt.sim_ground_truth else None)
