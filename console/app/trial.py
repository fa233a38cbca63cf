"""Headless trials: the loop against the simulated REMS, driven by a scripted surgeon.

This is app-level wiring (it owns the loop's thread in real-time mode): the anatomy and its
fields, the simulator placed so that the anatomy sits under the drill, the virtual hand
following a scenario, drilling and metrics. ``fast=True`` steps the same ticks as fast as they
compute (no thread, no clock): the same seed gives the same result.

The surgeon is either a fixed script (``scenario``: ``novice``, ``expert`` or a CSV path,
``robots/scenarios.py``; the seed then only varies the sensor noise) or, with ``surgeon``
set, one drawn from a population (``robots/surgeons.py``, docs/surgeons.md): the seed then
draws the surgeon too, and the surgeon feels the hand force and sees the drill every tick.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams
from ..control.timing import configure_realtime, restore_realtime
from ..control.virtual_fixture import FixtureParams, preset_params
from ..frames import invert
from ..loop import LoopThread
from ..rigs import SimRig, sim_rig
from ..robots import scenarios, surgeons
from ..robots.sim_physics import HandSpring

SCENARIOS = ("novice", "expert")


@dataclass(frozen=True)
class TrialSpec:
    """What to run. ``scenario`` is ``novice``, ``expert`` or a CSV path (replay);
    ``surgeon`` (a population's name, ``novice`` or ``expert``) replaces it by the surgeon
    that population draws for ``seed``."""

    scenario: str = "novice"
    target: str = "Bony Labyrinth"
    vf_on: bool = True
    preset: str = "dental_stone"  # built-in, or a file preset registered in this process
    fixture: FixtureParams | None = None  # overrides the preset's τ0/τf/λ (every anatomy)
    #: Per-anatomy overrides ``((name, FixtureParams), ...)``, applied after ``fixture``.
    anatomy_fixtures: tuple = ()
    surgeon: str | None = None
    mode: str = "paper"  # compliance rule (docs/virtual-fixture.md)
    seconds: float | None = None  # default: the scenario's length
    seed: int = 0
    fast: bool = True
    burr_radius_mm: float = 1.0
    rate_hz: float = 1000.0
    command: str = "compliance"  # or "velocity": the console runs the admittance law
    #: The compliance rule (docs/virtual-fixture.md): ``paper`` or ``passive``.
    mode: str = "paper"
    #: SCHED_FIFO priority for the loop thread of a real-time trial (None: normal
    #: scheduling; the console asks for 10), where the OS permits it.
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
        s = self.seconds
        if s is not None and (isinstance(s, bool) or not isinstance(s, int | float)
                              or not math.isfinite(s) or s <= 0):
            raise ValueError(f"trial length {s!r} s: must be a finite number of seconds > 0")
        if self.mode not in ("paper", "passive"):
            raise ValueError(f"mode {self.mode!r}: paper or passive")
        p = self.realtime_priority
        if p is not None and (isinstance(p, bool) or not isinstance(p, int)
                              or not 1 <= p <= 99):
            raise ValueError(f"TrialSpec.realtime_priority {p!r}: None or an integer 1..99")
    #: Record the trial as a session (``console.session``) in ``sessions_dir`` (None: the
    #: default, ``$VFCONSOLE_SESSIONS`` or ``./sessions``) named ``session_name``.
    record: bool = False
    sessions_dir: str | None = None
    session_name: str | None = None
    notes: str = ""
    #: Who drilled, for the report's per-subject rows (None: the scenario's name).
    subject: str | None = None


def make_scenario(seg: Segmentation, fields: SDFSet, spec: TrialSpec):
    """The surgeon of ``spec``: a population's draw for ``spec.seed`` when ``spec.surgeon``
    is set, else the scripted one, approaching along the clearest direction."""
    if spec.surgeon is not None:
        drawn = surgeons.draw(spec.surgeon, spec.seed)
        return surgeons.make_surgeon(seg, fields, spec.target, drawn)
    if spec.scenario in SCENARIOS:
        approach = scenarios.clear_approach(seg, fields, spec.target)
        make = scenarios.novice if spec.scenario == "novice" else scenarios.expert
        return make(seg, spec.target, approach=approach)
    return scenarios.replay(spec.scenario)


def trial_fixtures(names, spec: TrialSpec) -> tuple[FixtureParams, ...]:
    """τ0/τf/λ per anatomy of ``names``: the preset, ``spec.fixture`` over every anatomy,
    then ``spec.anatomy_fixtures`` by name (ValueError naming an unknown anatomy)."""
    names = tuple(names)
    per = list(preset_params(spec.preset, names))
    if spec.fixture is not None:
        per = [spec.fixture] * len(names)
    for name, params in spec.anatomy_fixtures:
        if name not in names:
            raise ValueError(f"fixture parameters for {name!r}: no such field; fields: "
                             f"{', '.join(names)}")
        if not isinstance(params, FixtureParams):
            raise ValueError(f"fixture parameters for {name!r} must be FixtureParams")
        per[names.index(name)] = params
    return tuple(per)


def start_recording(seg: Segmentation, fields: SDFSet, spec: TrialSpec, rig: SimRig,
                    scenario_name: str):
    """A :class:`console.session.Recorder` started on ``rig``'s loop for this trial."""
    from ..session import Recorder, session_meta, sessions_dir

    loop = rig.loop
    name = spec.session_name or f"trial-{scenario_name}-vf{'on' if spec.vf_on else 'off'}"
    gravity = loop.config.gravity
    calibration = {
        "T_image_robot": loop.config.T_image_robot, "p_ee_tip_mm": loop.config.p_ee_tip,
        "gravity": f"{gravity.__module__}.{gravity.__qualname__}",
        "note": "simulated: ground-truth placement and the simulator's exact load model",
    }
    spec_doc = dataclasses.asdict(spec)
    meta = session_meta(
        seg=seg, fields=fields, params=rig.params.current, calibration=calibration,
        backend="sim", notes=spec.notes, subject=spec.subject or scenario_name,
        config={"trial": spec_doc, "scenario": scenario_name,
                "loop": {"rate_hz": loop.config.rate_hz, "command": loop.config.command,
                         "force_stale_s": loop.config.force_stale_s},
                "safety": dataclasses.asdict(loop.safety.config)},
        trial={"scenario": scenario_name, "target": spec.target, "vf_on": spec.vf_on,
               "preset": spec.preset, "seed": spec.seed, "fast": spec.fast})
    rec = Recorder(sessions_dir(spec.sessions_dir), name, fields.names, spec.rate_hz,
                   meta=meta, time_base="ticks" if spec.fast else "clock", clock=loop.clock)
    rec.start(loop)
    return rec


def run_trial(seg: Segmentation, fields: SDFSet, spec: TrialSpec, announce=None) -> dict:
    """Run one trial and return its metrics (the ``vfconsole trial --json`` document).

    With ``spec.record`` the trial is recorded as a session; ``announce(folder)`` is called
    once it has started, and the result gains ``"session"`` (the folder).
    """
    if spec.target not in fields.names:
        raise ValueError(f"target {spec.target!r} has no distance field; fields: "
                         f"{', '.join(fields.names)}")
    scen = make_scenario(seg, fields, spec)
    params = LiveParams(tuple(fields.names), trial_fixtures(fields.names, spec),
                        (True,) * len(fields.names), vf_on=spec.vf_on, mode=spec.mode,
                        burr_radius_mm=spec.burr_radius_mm, drill_on=True)
    drawn = scen.params if isinstance(scen, surgeons.PopulationSurgeon) else None
    hand_spring = None if drawn is None else HandSpring(k_n_per_mm=drawn.grip_k_n_per_mm)
    rig = sim_rig(seg, fields, params, scen.start_image, seed=spec.seed,
                  rate_hz=spec.rate_hz, command=spec.command, hand=hand_spring)
    sim, loop, metrics, T_robot_image = rig.sim, rig.loop, rig.metrics, rig.T_robot_image
    seconds = spec.seconds if spec.seconds is not None else scen.duration_s
    n_ticks = int(round(seconds * spec.rate_hz))
    sim.reset_hand()
    sim.state_command("enable")
    if drawn is None and n_ticks > 0:
        # The scripted surgeon's hand, one target per tick (robot frame), replayed by the
        # simulator itself: no Python in the tick (console/loop/tick_kernel.py).
        sim.set_hand_track(np.array([T_robot_image[:3, :3] @ scen.target(k * loop.dt)
                                     + T_robot_image[:3, 3] for k in range(n_ticks)]))
    elif drawn is not None:
        # The drawn surgeon feels its push and sees the drill (image frame) every tick, so
        # its hand is Python before each tick (ControlLoop.pre_tick: one tick per call).
        T_image_robot = invert(T_robot_image)
        R_image_robot = T_image_robot[:3, :3]

        def hand(tick: int) -> None:
            f_image = R_image_robot @ sim.ground_truth_hand_force()
            tip_image = R_image_robot @ sim.tip_robot() + T_image_robot[:3, 3]
            p_image = scen.target(tick * loop.dt, f_image, tip_image)
            sim.set_hand_target(T_robot_image[:3, :3] @ p_image + T_robot_image[:3, 3])

        loop.pre_tick = hand

    rec = None
    if spec.record:
        rec = start_recording(seg, fields, spec, rig, scen.name)
        rec.event("trial_start", scenario=scen.name, target=spec.target, vf_on=spec.vf_on,
                  seconds=seconds, ticks=n_ticks)
        if announce is not None:
            announce(rec.folder)
    try:
        out = _run_ticks(spec, rig, n_ticks)
    finally:
        if rec is not None:
            rec.event("trial_stop", ticks=loop.tick_index, faults=sorted(set(loop.faults)),
                      metrics=metrics.summary())
            rec.stop()
    out["scenario"] = scen.name
    out["vf_on"] = spec.vf_on
    out["mode"] = spec.mode
    if drawn is not None:
        out["surgeon"] = drawn.as_dict()
        out["surgeon_state"] = {"reactions": scen.reactions, "trusting": scen.trusting,
                                "start_back_mm": scen.start_back_mm,
                                "felt_fixture_s": scen.felt_s,
                                "depth_limit_mm": scen.depth_limit
                                if scen.depth_limit != float("inf") else None}
    out["ticks"] = loop.tick_index
    out["faults"] = sorted(set(loop.faults))
    if rec is not None:
        out["session"] = str(rec.folder)
        out["recording"] = {"samples": rec.samples, "dropped": rec.dropped,
                            "stopped_reason": rec.stopped_reason}
    return out


def _run_ticks(spec: TrialSpec, rig: SimRig, n_ticks: int) -> dict:
    """The trial's ticks (fast or on the loop thread); its metrics and loop statistics.

    The scripted surgeon presses enable after the first tick and holds it throughout (the
    safety layer needs a fresh press, not a button held at start-up)."""
    sim, loop, metrics = rig.sim, rig.loop, rig.metrics
    loop_stats = {}
    if n_ticks > 0:
        loop.operator_enable = False
        loop.tick()
        loop.operator_enable = True
    if spec.fast:
        loop.run_ticks(n_ticks - loop.tick_index)
    else:
        thread = LoopThread(loop, realtime_priority=spec.realtime_priority,
                            max_ticks=n_ticks)
        # 0.1 ms: a busy thread gives the GIL back within 0.1 ms (bench/loop.py).
        previous = configure_realtime(switch_interval_s=1e-4)
        try:
            thread.start()
            while thread.is_alive() and loop.tick_index < n_ticks:
                time.sleep(0.05)
        finally:
            thread.stop()
            restore_realtime(previous)
        if thread.error is not None:
            raise thread.error
        loop_stats = dataclasses.asdict(thread.timer.stats())
        loop_stats["scheduling"] = thread.scheduling
    sim.state_command("disable")
    out = metrics.summary()
    out["loop"] = loop_stats or {"rate_hz": None, "note": "fast mode: stepped, not timed"}
    return out
