"""Headless trials: the loop against the simulated REMS, driven by a scripted surgeon.

This is app-level wiring (it owns the loop's thread in real-time mode): the anatomy and its
fields, the simulator placed so that the anatomy sits under the drill, the virtual hand
following a scenario, drilling and metrics. ``fast=True`` steps the same ticks as fast as they
compute (no thread, no clock): the same seed gives the same result.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from ..anatomy.sdf import SDFSet
from ..anatomy.segmentation import Segmentation
from ..control.params import LiveParams
from ..control.timing import configure_realtime, restore_realtime
from ..control.virtual_fixture import FixtureParams, preset
from ..loop import LoopThread
from ..rigs import SimRig, sim_rig
from ..robots import scenarios

SCENARIOS = ("novice", "expert")


@dataclass(frozen=True)
class TrialSpec:
    """What to run. ``scenario`` is ``novice``, ``expert`` or a CSV path (replay)."""

    scenario: str = "novice"
    target: str = "Bony Labyrinth"
    vf_on: bool = True
    preset: str = "dental_stone"
    fixture: FixtureParams | None = None  # overrides the preset's τ0/τf/λ
    seconds: float | None = None  # default: the scenario's length
    seed: int = 0
    fast: bool = True
    burr_radius_mm: float = 1.0
    rate_hz: float = 1000.0
    command: str = "compliance"  # or "velocity": the console runs the admittance law
    #: SCHED_FIFO priority for the loop thread of a real-time trial (None: normal
    #: scheduling; the console asks for 10), where the OS permits it.
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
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


def make_scenario(seg: Segmentation, fields: SDFSet, spec: TrialSpec) -> scenarios.Scenario:
    """The scripted surgeon of ``spec``, approaching along the clearest direction."""
    if spec.scenario in SCENARIOS:
        approach = scenarios.clear_approach(seg, fields, spec.target)
        make = scenarios.novice if spec.scenario == "novice" else scenarios.expert
        return make(seg, spec.target, approach=approach)
    return scenarios.replay(spec.scenario)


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
        backend="sim", notes=spec.notes, subject=seg.source or "phantom",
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
    fixture = spec.fixture or preset(spec.preset)
    params = LiveParams(tuple(fields.names), (fixture,) * len(fields.names),
                        (True,) * len(fields.names), vf_on=spec.vf_on,
                        burr_radius_mm=spec.burr_radius_mm, drill_on=True)
    rig = sim_rig(seg, fields, params, scen.start_image, seed=spec.seed,
                  rate_hz=spec.rate_hz, command=spec.command)
    sim, loop, metrics, T_robot_image = rig.sim, rig.loop, rig.metrics, rig.T_robot_image
    seconds = spec.seconds if spec.seconds is not None else scen.duration_s
    n_ticks = int(round(seconds * spec.rate_hz))
    sim.reset_hand()
    sim.state_command("enable")
    if n_ticks > 0:
        # The scripted surgeon's hand, one target per tick (robot frame), replayed by the
        # simulator itself: no Python in the tick (console/loop/tick_kernel.py).
        sim.set_hand_track(np.array([T_robot_image[:3, :3] @ scen.target(k * loop.dt)
                                     + T_robot_image[:3, 3] for k in range(n_ticks)]))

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
                            max_ticks=n_ticks, announce=None)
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
