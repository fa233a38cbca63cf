"""The compiled tick (console/loop/tick_kernel.py): the same state machine as the reference
safety monitor, the same ticks whichever way they run (one per call, many per call, the
simulator fused or called through Python), no allocation, no GIL while it ticks; and the
runtime guards it carries: ``distance_invalid`` and ``overspeed`` on both command paths
(docs/safety.md)."""

from __future__ import annotations

import math
import threading
import time
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.control.params import LiveParams, ParamStore
from console.control.safety import (
    CompiledSafety,
    SafetyConfig,
    SafetyInputs,
    SafetyMonitor,
)
from console.loop import ControlLoop, LoopConfig, LoopThread
from console.loop import tick_kernel as tk
from console.robots.base import OperatingState
from console.robots.sim import RUNAWAY_SPEED_MM_S, SimulatedREMS
from console.session import Recorder, load_session
from console.session.reader import read_samples

# ----------------------------------------------------------------- safety: compiled == reference

CFG = SafetyConfig(overrun_consecutive=3)
_F = (1.0, -2.0, 3.0, 10.0, 0.0, -5.0)


def _pick(p_true, a, b):
    return st.sampled_from([a] * int(100 * p_true) + [b] * int(100 * (1 - p_true)))


ticks = st.fixed_dictionaries({
    "enable": _pick(0.8, True, False),
    "estop": _pick(0.03, True, False),
    "force": st.sampled_from([_F] * 20 + [None, (math.nan,) * 6, (0, 0, 60.0, 0, 0, 0),
                                          (1.0, 2.0), (0, 0, 0, 0, 600.0, 0)]),
    "force_valid": _pick(0.95, True, False),
    "force_age_s": st.sampled_from([0.001] * 20 + [0.2, math.nan, -0.01]),
    "pose_valid": _pick(0.95, True, False),
    "pose_age_s": st.sampled_from([0.01] * 20 + [0.5, math.inf]),
    "loop_late_s": st.sampled_from([0.0] * 6 + [1e-3, 1e-3, 0.2, math.nan]),
    "loop_missed": st.sampled_from([0] * 8 + [1, 3]),
    "cmd_linear_speed": st.sampled_from([0.0, 5.0, 15.0, 8.0, 30.0, math.nan]),
    "cmd_angular_speed": st.sampled_from([0.0, 0.1, 0.5, 0.2, 1.5]),
    "cmd_force": st.sampled_from([0.0, 10.0, 40.0, 5.0, 70.0, math.inf]),
    "acknowledge": _pick(0.15, True, False),
    "tracker_ok": _pick(0.95, True, False),
    "tracker_problem": st.just("STALE (120 ms)"),
    "distance_ok": _pick(0.95, True, False),
    "distance_problem": st.just("Facial Nerve: distance nan"),
    "measured_linear_speed": st.sampled_from([0.5] * 10 + [12.0, 30.0, math.nan]),
    "measured_angular_speed": st.sampled_from([0.01] * 10 + [0.5, 1.5, math.nan]),
})


@settings(max_examples=300, deadline=None)
@given(seq=st.lists(ticks, min_size=1, max_size=60))
def test_compiled_safety_step_equals_the_reference_monitor(seq):
    """The same decisions (every field, scales bit for bit) and the same events (kinds,
    values, messages, times) as SafetyMonitor, for random input sequences."""
    ref, comp = SafetyMonitor(CFG), CompiledSafety(CFG)
    for i, kw in enumerate(seq):
        x = SafetyInputs(**kw)
        a, b = ref.evaluate(i * 1e-3, x), comp.evaluate(i * 1e-3, x)
        assert a == b, (i, a, b)
    assert ref.drain_events() == comp.drain_events()
    assert (ref.state, ref.fault, ref.overruns) == (comp.state, comp.fault, comp.overruns)


# ----------------------------------------------------------------- the same ticks, every way


def _loop(fields, backend=None, command="compliance", drill=None, metrics=None, safety=None):
    sim = backend or SimulatedREMS()
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(p_ee_tip=sim.T_ee_tip[:3, 3],
                                  gravity=sim.load_compensation(), command=command),
                       drill=drill, metrics=metrics, safety=safety)
    sim.state_command("enable")
    sim.reset_hand()
    return sim, loop


def _press_enable(loop):
    """The operator presses enable (a fresh edge); two ticks: the first resumes the robot
    the idle loop had paused."""
    loop.operator_enable = False
    loop.tick()
    loop.operator_enable = True
    loop.tick()
    loop.tick()


def _hand_track(sim, n):
    """A hand that pulls down and sideways, then back: a few seconds of real motion."""
    p0 = sim.tip_robot()
    k = np.arange(n)[:, None]
    return p0 + np.hstack([3.0 * np.sin(k / 700.0), 2.0 * np.cos(k / 900.0) - 2.0,
                           -6.0 * np.sin(np.pi * k / n)])


class _Through(SimulatedREMS):
    """The simulator called through its Python methods (not fused into the tick)."""


def _state(loop, sim):
    s = loop.snapshot
    return (s.tick, s.T_robot_ee.tobytes(), s.f_hand.tobytes(), s.f_c.tobytes(),
            s.distances_mm.tobytes(), s.hold, s.safety, sim.tip_robot().tobytes())


@pytest.mark.parametrize("command", ["compliance", "velocity"])
def test_one_tick_per_call_many_per_call_and_through_python_are_the_same_ticks(phantom,
                                                                                command):
    """tick() N times, run_ticks(N), and the simulator through its Python methods give
    bit-identical states at every checkpoint (the sensor noise crosses several blocks)."""
    _, fields = phantom
    n, every = 5000, 500
    runs = []
    for mode in ("tick", "run_ticks", "through"):
        sim, loop = _loop(fields, _Through() if mode == "through" else None, command)
        sim.set_hand_track(_hand_track(sim, n))
        loop.tick()
        loop.operator_enable = True
        states = []
        for _ in range(n // every):
            if mode == "run_ticks":
                loop.run_ticks(every)
            else:
                for _ in range(every):
                    loop.tick()
            states.append(_state(loop, sim))
        assert loop._fused() == (mode != "through")
        assert not loop.hold and loop.faults == []
        runs.append(states)
    assert runs[0] == runs[1] == runs[2]


def test_a_run_of_ticks_allocates_nothing(phantom):
    from numba.core.runtime import _nrt_python, rtsys

    _, fields = phantom
    sim, loop = _loop(fields)
    sim.set_hand_track(_hand_track(sim, 3000))
    loop.tick()
    loop.operator_enable = True
    loop.run_ticks(200)  # warm (events: the enable edge)
    was = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()

    def allocations(n):
        before = rtsys.get_allocation_stats()
        loop.run_ticks(n)
        after = rtsys.get_allocation_stats()
        return after.alloc - before.alloc, after.mi_alloc - before.mi_alloc

    try:
        short, long = allocations(10), allocations(2000)
    finally:
        if not was:
            _nrt_python.memsys_disable_stats()
    assert loop.tick_index == 2211
    # One call each (its arguments' wrappers are all it allocates): 2000 ticks, no more.
    assert short == long


# --------------------------------------------------------------------------- no GIL while ticking


def test_a_thread_holding_the_gil_does_not_stop_the_ticks(phantom, monkeypatch):
    """Another thread holds the GIL for a few hundred ms inside one C call (sorting a big
    list): the loop thread keeps ticking at its deadlines meanwhile (the records' times
    say so); a loop that needed the GIL per tick would record none in that interval. (The
    loop thread's calls are made long enough here that none ends during the sort: at its
    end a call needs the GIL, and waits for it like any thread.)"""
    from console.loop import thread as lt

    monkeypatch.setattr(lt, "TICKS_PER_CALL", 100_000)
    _, fields = phantom
    # No overrun_stall here: a ≈100 ms stall of this VM (docs/architecture.md) would make
    # one tick an event, and a call that returns for an event needs the GIL (once, the
    # ticks stopped 1.47 s that way). What this test is about: no GIL between events.
    safety = CompiledSafety(SafetyConfig(stale_s=LoopConfig().force_stale_s,
                                         overrun_stall_s=5.0))
    sim, loop = _loop(fields, safety=safety)
    thread = LoopThread(loop, realtime_priority=10)
    rng = np.random.default_rng(0)
    probe = rng.integers(0, 2**62, 200_000).tolist()
    took = []
    for _ in range(3):  # the quickest of three: a busy moment makes the sort longer, not shorter
        a = list(probe)
        t = time.perf_counter()
        a.sort()
        took.append(time.perf_counter() - t)
    n = int(200_000 * min(0.6 / max(min(took), 1e-4), 60.0))  # ≥ 0.6 s of sort
    big = rng.integers(0, 2**62, n).tolist()
    span = {}

    def hog():
        time.sleep(0.3)  # let the loop run first
        span["t0"] = time.monotonic()
        big.sort()  # one C call: the GIL is held throughout
        span["t1"] = time.monotonic()

    thread.start()
    try:
        h = threading.Thread(target=hog)
        h.start()
        h.join()
        deadline = time.monotonic() + 5.0
        while loop.tick_index < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        thread.stop()
    assert thread.error is None
    t0, t1 = span["t0"], span["t1"]
    assert 0.25 < t1 - t0 < 4.0, "the sort was too quick (or slow) to tell"
    k = loop._k
    n = loop.tick_index
    times = k.rec_f[:min(n, k.rec_f.shape[0]), tk.RF_T]
    inside = np.sort(times[(times > t0) & (times < t1)])
    # Ticks all through the sort: a loop that needed the GIL would leave one gap as long as
    # the sort. (Not a count against the 1 kHz deadlines: with both vCPUs busy these VMs
    # stall every thread for ≈100 ms now and then, docs/architecture.md: with a CPU-bound
    # process beside it, once only 153 ticks in 675 ms; gaps of 0.100 s in 3 of 6 runs.)
    gaps = np.diff(np.concatenate([[t0], inside, [t1]]))
    assert inside.size >= 0.1 * (t1 - t0) * 1000 and gaps.max() < 0.5 * (t1 - t0), \
        (inside.size, t1 - t0, gaps.max())


def test_the_loop_thread_says_which_scheduling_it_got(phantom, monkeypatch):
    """The thread records what the OS granted (refused: the reason) before its first tick,
    and the console's one start-up line says it (``console/app/server.py``)."""
    from console.app.server import scheduling_line
    from console.loop import thread as lt

    _, fields = phantom
    sim, loop = _loop(fields)
    monkeypatch.setattr(lt, "set_thread_realtime_priority",
                        lambda p: "not permitted (needs CAP_SYS_NICE or an rtprio limit)")
    th = LoopThread(loop, realtime_priority=10, max_ticks=5)
    th.start()
    assert th.scheduled.wait(5.0)
    th.join(5.0)
    line = scheduling_line(types.SimpleNamespace(thread=th))
    assert line.startswith("loop scheduling: normal") and "not permitted" in line
    assert "rtprio" in line
    monkeypatch.setattr(lt, "set_thread_realtime_priority", lambda p: f"SCHED_FIFO {p}")
    th = LoopThread(loop, realtime_priority=10, max_ticks=10)
    th.start()
    th.join(5.0)
    assert scheduling_line(types.SimpleNamespace(thread=th)).startswith(
        "loop scheduling: SCHED_FIFO 10")
    assert th.error is None and loop.tick_index >= 10


def test_a_real_time_loop_thread_spins_less_before_each_deadline(phantom, monkeypatch):
    """Granted SCHED_FIFO, the loop thread's own compiled wait spins REALTIME_SPIN_S (its
    absolute sleep wakes in time: bench/loop_cpu.py); refused, or with a timer given to it,
    the spin stays what it was. Ticks run either way."""
    from console.control.timing import DEFAULT_SPIN_S, REALTIME_SPIN_S, LoopTimer
    from console.loop import thread as lt

    _, fields = phantom
    sim, loop = _loop(fields)
    spins = {}
    for got in ("SCHED_FIFO 10", "not permitted (needs CAP_SYS_NICE or an rtprio limit)"):
        monkeypatch.setattr(lt, "set_thread_realtime_priority", lambda p, got=got: got)
        for timer in (None, LoopTimer(loop.dt)):
            end = loop.tick_index + 5
            th = LoopThread(loop, timer=timer, realtime_priority=10, max_ticks=end)
            th.start()
            th.join(5.0)
            assert th.error is None and loop.tick_index >= end
            spins[got.split()[0], timer is None] = th.timer.spin_s
    assert REALTIME_SPIN_S < DEFAULT_SPIN_S
    assert spins == {("SCHED_FIFO", True): REALTIME_SPIN_S, ("SCHED_FIFO", False): DEFAULT_SPIN_S,
                     ("not", True): DEFAULT_SPIN_S, ("not", False): DEFAULT_SPIN_S}


# --------------------------------------------------------------------------- distance_invalid


@pytest.mark.parametrize("command", ["compliance", "velocity"])
@pytest.mark.parametrize("fault", ["distance_nan", "direction_nan"])
def test_a_non_finite_distance_holds_and_latches_distance_invalid(phantom, command, fault):
    _, fields = phantom
    sim, loop = _loop(fields, command=command)
    sim.set_hand_track(_hand_track(sim, 400))
    _press_enable(loop)
    for _ in range(50):
        assert not loop.tick().hold
    loop.inject(fault)
    snap = loop.tick()
    assert snap.hold and snap.safety == "fault"  # the same tick
    assert loop.decision.fault.code == "distance_invalid"
    assert fields.names[0] in loop.decision.fault.message
    assert np.all(loop._cmd == 0.0)
    assert sim.operating_state().state is OperatingState.PAUSED
    # Latched: the distances come back, an acknowledge and a fresh enable are needed.
    loop.inject(None)
    for _ in range(5):
        assert loop.tick().hold
    loop.acknowledge()
    _press_enable(loop)
    assert not loop.tick().hold


def test_a_disabled_anatomy_with_a_non_finite_distance_is_not_a_fault(phantom):
    _, fields = phantom
    sim, loop = _loop(fields)
    loop.params.request("test", enabled=dict.fromkeys(fields.names, False))
    _press_enable(loop)
    loop.inject("distance_nan")
    assert not loop.tick().hold and loop.decision.fault is None


def test_the_tick_reads_the_exact_field_wherever_a_force_can_act(phantom):
    """The tick's query is exact below the largest τf in force (tick_kernel.exact_below_mm):
    where an anatomy's distance is below it, the tick's distance and direction are the exact
    query's (cutoff τf max); beyond it (+ burr + coarse bound) the coarse level's, cheaper.
    Raising τf live moves that boundary with it."""
    from console.anatomy.sdf import build_sdf
    from console.control.virtual_fixture import TAU_F_MAX_MM

    seg = phantom[0]
    fields = build_sdf(seg, progress=False, stride=2)  # two levels, as a real CT's
    r = LiveParams.from_preset(fields.names).burr_radius_mm
    # Registered so that the tip starts 3 mm from an anatomy: the track then moves it
    # through the fixture's zone and beyond.
    centre = (seg.T_image_ijk @ np.r_[np.array(seg.layers[0].shape) / 2.0, 1.0])[:3]
    pts = centre + np.random.default_rng(3).uniform(-15.0, 15.0, (4000, 3))
    d, _, far, _ = fields.query_batch(pts, r)
    target = pts[np.argmin(np.abs(np.where(far, np.inf, d).min(axis=1) - 3.0))]
    sim = SimulatedREMS()
    T_image_robot = np.eye(4)
    T_image_robot[:3, 3] = target - sim.tip_robot()
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(p_ee_tip=sim.T_ee_tip[:3, 3], T_image_robot=T_image_robot,
                                  gravity=sim.load_compensation()))  # dental_stone: τf 4 mm
    sim.state_command("enable")
    sim.reset_hand()
    sim.set_hand_track(_hand_track(sim, 4000))
    _press_enable(loop)
    for tauf in (4.0, 6.5):
        loop.params.request("test", fixture={n: {"tauf_mm": tauf} for n in fields.names})
        coarse_answers = 0
        for _ in range(80):
            loop.run_ticks(25)
            snap = loop.tick()
            got = fields.query(snap.p_image_tip, r, smooth_below_mm=tauf)
            exact = fields.query(snap.p_image_tip, r, smooth_below_mm=TAU_F_MAX_MM)
            assert np.allclose(snap.distances_mm, got.distance_mm, rtol=0, atol=1e-12)
            assert np.allclose(snap.directions_image, got.direction, rtol=0, atol=1e-12)
            near = snap.distances_mm < tauf
            assert np.allclose(snap.directions_image[near], exact.direction[near], rtol=0,
                               atol=1e-12)
            coarse_answers += int((np.abs(got.direction - exact.direction) > 1e-6).any())
        assert coarse_answers > 0  # the path reaches beyond τf: the two queries do differ there
    assert tk.exact_below_mm(np.array([1.0, 6.5, 2.0])) == 6.5
    assert tk.exact_below_mm(np.array([4.0, math.nan])) == math.inf  # never less exact


# --------------------------------------------------------------------------- overspeed


@pytest.mark.parametrize("command", ["compliance", "velocity"])
def test_a_runaway_robot_latches_overspeed_and_is_stopped(phantom, command):
    _, fields = phantom
    sim, loop = _loop(fields, command=command)
    _press_enable(loop)
    for _ in range(20):
        assert not loop.tick().hold
    sim.inject("runaway")
    snaps = [loop.tick() for _ in range(100)]
    first = next(i for i, s in enumerate(snaps) if s.hold)
    assert first <= 15  # the filtered speed crosses 25 mm/s within ≈10 ms
    assert loop.decision.fault.code == "overspeed"
    assert snaps[first].speed_mm_s > 25.0
    assert sim.operating_state().state is OperatingState.PAUSED
    p = sim.tip_robot()
    for _ in range(50):
        loop.tick()
    np.testing.assert_allclose(sim.tip_robot(), p, atol=1e-9)  # paused: it stays
    assert snaps[-1].speed_mm_s < RUNAWAY_SPEED_MM_S


class _StalledLink(SimulatedREMS):
    """The simulator's poses as a stalled link delivers them (through the Python path):
    :meth:`stall` holds them back for ``ticks`` ticks (the loop reads the last one again),
    then as many arrive one per tick :data:`BURST_S` apart, the oldest first, each with its
    sample time (``stamps``; NaN: a backend without the robot's stamps); then the link has
    caught up (the newest, on time)."""

    BURST_S = 1e-5

    def __init__(self, stamps: bool = True) -> None:
        super().__init__()
        self.stamps = stamps
        self._held: list = []
        self._hold_for = 0
        self._burst_left = 0
        self._burst_t = None
        self._shown = None

    def stall(self, ticks: int) -> None:
        self._hold_for = self._burst_left = ticks

    def _arrived(self, p, t_s: float):
        from console.robots.base import Pose

        self._shown = Pose(t_s, p.T, sample_t_s=p.sample_t_s if self.stamps else math.nan)
        return self._shown

    def measured_cp(self):
        p = super().measured_cp()
        if self._hold_for > 0:
            self._hold_for -= 1
            self._held.append(p)
            self._burst_t = p.t_s
            return self._shown
        if self._burst_left > 0:  # the burst: the oldest held pose now, the newest waits
            self._burst_left -= 1
            self._held.append(p)
            self._burst_t += self.BURST_S
            return self._arrived(self._held.pop(0), self._burst_t)
        self._held.clear()
        return self._arrived(p, p.t_s)


def _speeds_behind(fields, link: _StalledLink, stall: int, n: int = 300):
    """Tip speeds (mm/s) of ``n`` ticks of a robot running away at 8 mm/s (under the soft
    limit) behind ``link``, stalled for ``stall`` ticks from the first, and the loop."""
    sim, loop = _loop(fields, link)
    _press_enable(loop)
    sim.inject("runaway", runaway_speed_mm_s=8.0)
    for _ in range(300):
        loop.tick()
    sim.stall(stall)
    return np.array([loop.tick().speed_mm_s for _ in range(n)]), loop


@pytest.mark.parametrize("stamps", [True, False])
def test_a_burst_of_poses_after_a_stalled_link_is_no_overspeed(phantom, stamps):
    """Behind a link that stalls for 60 ms and then delivers the held poses 10 µs apart: with
    the robot's sample times the speed reads as with no stall (the same run, unstalled), no
    fault; by the arrivals alone each pose of the burst would read as a leap (8 µm in 10 µs)
    and add up past the 25 mm/s hard limit (what the sample times are for:
    ``tick_kernel._measure_speed``)."""
    _, fields = phantom
    ref, _ = _speeds_behind(fields, _StalledLink(stamps), 0)
    got, loop = _speeds_behind(fields, _StalledLink(stamps), 60)
    if stamps:
        assert loop.decision.fault is None and not loop.hold
        assert got.max() <= ref.max() * 1.001, (got.max(), ref.max())
        # (The first pose after the stall reads low for a moment: its interval, the longer
        # of the two, spans the stall. Back within 30 samples of the burst's.)
        np.testing.assert_allclose(got[150:], ref[150:], rtol=0.02)
    else:
        assert loop.decision.fault is not None and loop.decision.fault.code == "overspeed"


def test_a_runaway_behind_a_stalled_link_still_latches_overspeed(phantom):
    """The sample times never hide a real runaway: one that starts while the link is
    stalled latches overspeed as the burst arrives."""
    _, fields = phantom
    sim, loop = _loop(fields, _StalledLink())
    _press_enable(loop)
    for _ in range(20):
        assert not loop.tick().hold
    sim.stall(60)
    sim.inject("runaway")
    snaps = [loop.tick() for _ in range(100)]
    first = next(i for i, s in enumerate(snaps) if s.hold)
    assert 60 < first <= 60 + 15  # within ≈10 ms of samples once they arrive
    assert loop.decision.fault.code == "overspeed"


def test_a_measured_speed_above_the_soft_limit_is_scaled_down_on_the_compliance_path(phantom):
    """A gain that moves the tip at ≈25 mm/s on the robot's own compliance (the path the
    API could once push to 47 mm/s, unsupervised): the loop scales that motion down to
    about the 10 mm/s soft limit (F_C' = s (F_H + F_C) − F_H), no fault."""
    from console.control.admittance import AdmittanceGains

    _, fields = phantom
    sim, loop = _loop(fields)
    fast = AdmittanceGains(translation_gain=5.0, max_linear_speed=20.0)
    loop.params.request("test", gains=fast, vf_on=False)
    _press_enable(loop)
    sim.set_hand_target(sim.tip_robot() + [0.0, 0.0, -20.0])  # a 6 N pull: 30 mm/s at gain 5
    speeds = [loop.tick().speed_mm_s for _ in range(800)]
    assert loop.decision.fault is None and not loop.hold
    assert max(speeds) > 10.0  # it went beyond the soft limit before the scaling caught it
    assert max(speeds[400:]) <= 10.0 * 1.1 and min(speeds[400:]) > 5.0
    assert loop.speed_scale < 0.8  # the motion is scaled (by the regulation, not a clamp)
    assert any(getattr(e, "kind", None) == "clamp" and e.new for e in loop.events)


def test_a_measured_speed_above_the_soft_limit_scales_the_velocity_command(phantom):
    """On the velocity path the console's twist is clamped to the soft limit already; a
    robot that moves faster than commanded (a slow runaway, 15 mm/s) makes the loop scale
    the twist it sends by soft / measured as well (no fault: below the hard limit)."""
    _, fields = phantom
    sim, loop = _loop(fields, command="velocity")
    _press_enable(loop)
    sim.set_hand_target(sim.tip_robot() + [0.0, 0.0, -40.0])  # 12 N: clamped to 10 mm/s
    for _ in range(100):
        loop.tick()
    assert np.linalg.norm(loop._cmd[:3]) == pytest.approx(10.0, rel=1e-9)
    sim.inject("runaway", runaway_speed_mm_s=15.0)
    for _ in range(200):
        loop.tick()
    d = loop.decision
    assert d.fault is None and not loop.hold and d.speed_scale < 0.8
    assert np.linalg.norm(loop._cmd[:3]) <= 10.0 * d.speed_scale * (1 + 1e-9)


def test_calibration_motion_does_not_supervise_the_tip_speed(phantom):
    _, fields = phantom
    sim, loop = _loop(fields)
    for _ in range(3):
        loop.tick()
    sim.set_hand_target(None)  # hands off, as the wizard asks
    loop.begin_calibration_motion()
    loop.tick()
    assert loop.calibration_motion
    sim.move_jp(np.array([0.0, 0.0, 0.0, 0.3, 0.0]), speed=1.0)  # a wrist turn at 1 rad/s
    for _ in range(200):
        snap = loop.tick()
    assert loop.calibration_motion and loop.calibration_motion_aborted is None
    assert "overspeed" not in snap.conditions


def test_a_teleport_is_no_speed(phantom):
    from console.robots import kinematics as kin

    _, fields = phantom
    sim, loop = _loop(fields)
    for _ in range(5):
        loop.tick()
    sim.teleport(kin.inverse_tip(sim.tip_robot() + [0.0, 0.0, 5.0], 0.0, 0.0,
                                 sim.config.geometry))
    snap = loop.tick()
    assert snap.speed_mm_s == 0.0 and "overspeed" not in snap.conditions


# ----------------------------------------------------------------- the recorder reads the ring


def test_the_recorder_builds_the_same_columns_from_the_ring_as_from_snapshots(phantom,
                                                                            tmp_path):
    """Recorded from the loop's ring (off the tick) and from the same ticks' snapshots
    through the per-tick sink: the same samples, column by column, bit for bit."""
    from console.rigs import sim_rig, start_point

    seg, fields = phantom
    rig = sim_rig(seg, fields, LiveParams.from_preset(fields.names, drill_on=True),
                  start_point(seg) - [0.0, 0.0, 5.5])  # the burr on the bone
    sim, loop = rig.sim, rig.loop
    sim.state_command("enable")
    sim.set_hand_track(_hand_track(sim, 1200) - [0.0, 0.0, 10.0])
    ring = Recorder(tmp_path, "ring", fields.names, 1000.0, time_base="ticks")
    ring.start(loop)
    snaps = [loop.tick()]
    loop.operator_enable = True
    for i in range(1200):
        snaps.append(loop.tick())
        if i == 600:
            loop.params.request("test", burr_radius_mm=1.5)
        if i == 900:
            loop.operator_estop = True
    ring.stop()

    class Sinkless:
        events: list = []
        tick_index = snaps[0].tick - 1
        sink = None
        sink_errors = 0

    fake = Sinkless()
    via_sink = Recorder(tmp_path, "sink", fields.names, 1000.0, time_base="ticks")
    via_sink.start(fake)
    for s in snaps:
        fake.sink(s)
    via_sink.stop()
    sa, sb = load_session(ring.folder), load_session(via_sink.folder)
    a, b = sa.samples, sb.samples
    assert len(a) == len(b) == 1201 and list(a.columns) == list(b.columns)
    # Every batch of both paths carries its checksum (session format 2, docs/formats.md).
    for folder in (ring.folder, via_sink.folder):
        info = read_samples(folder / "samples.arrows")[1]
        assert info["batches"] >= 1 and info["unchecked"] == 0 and info["damaged"] == []
    assert sa.problems == [] and sb.problems == []
    assert a["removed_bone_vox"].sum() > 0 and a["faults"].str.contains("estop").any()
    for col in a.columns:
        if col == "t_s":
            continue  # (the time bases start at their own first tick)
        assert a[col].equals(b[col]), col


# --------------------------------------------------------------------------- the cache


def test_a_cached_kernel_is_recompiled_when_code_it_inlines_changes(tmp_path):
    """numba's cache looks only at the file defining a function; the compiled tick inlines
    a dozen modules' code (another owner's field query among them). With
    ``track_dependencies`` a change of an inlined module recompiles the caller: shown on a
    two-file example, with the untracked twin beside it that keeps running the old code."""
    import os
    import subprocess
    import sys

    (tmp_path / "inlined.py").write_text("from numba import njit\n\n@njit(cache=True)\n"
                                         "def value():\n    return 1\n")
    for name, tracked in (("tracked", True), ("untracked", False)):
        track = ("from console.control.compiled import track_dependencies\n"
                 "track_dependencies(__file__, [inlined.__file__])\n" if tracked else "")
        (tmp_path / f"{name}.py").write_text(
            "from numba import njit\nimport inlined\n" + track +
            "@njit(cache=True)\ndef caller():\n    return inlined.value()\n")
    import console

    root = os.path.dirname(os.path.dirname(console.__file__))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), root])}

    def call(name):
        out = subprocess.run([sys.executable, "-c", f"import {name}; print({name}.caller())"],
                             env=env, cwd=tmp_path, capture_output=True, text=True, check=True)
        return int(out.stdout.strip())

    assert call("tracked") == 1 and call("untracked") == 1  # compiled and cached
    (tmp_path / "inlined.py").write_text("from numba import njit\n\n@njit(cache=True)\n"
                                         "def value():\n    return 2\n")
    assert call("tracked") == 2
    assert call("untracked") == 1  # numba's own cache: the stale inlined code


def test_the_loop_thread_takes_requests_and_lets_other_threads_at_the_simulator(phantom):
    """While the loop thread runs its compiled calls (1000 ticks each), a parameter request
    is applied within a few ticks (the request wakes it), and another thread's calls of the
    simulator go through within a few ticks too (the call returns at the end of its tick
    and lets the waiting thread take the simulator's lock)."""
    _, fields = phantom
    sim, loop = _loop(fields)
    thread = LoopThread(loop)
    thread.start()
    try:
        deadline = time.monotonic() + 10.0
        while loop.tick_index < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        lags = []
        for vf in (False, True, False):
            k0 = loop.tick_index
            loop.params.request("test", vf_on=vf)
            while loop.params.current.vf_on is not vf and time.monotonic() < deadline:
                time.sleep(0.001)
            event = next(t for e, t in zip(reversed(loop.events), reversed(loop._event_ticks),
                                           strict=False) if getattr(e, "name", "") == "vf_on")
            lags.append(event - k0)
        waits = []
        for _ in range(5):
            k0 = loop.tick_index
            sim.tip_robot()  # under the simulator's lock
            waits.append(loop.tick_index - k0)
    finally:
        thread.stop()
    assert thread.error is None
    assert max(lags) < 50, lags  # not the 1000 ticks of a call
    assert max(waits) < 50, waits


def test_a_posted_hand_target_reaches_the_simulator_without_stopping_the_compiled_run(
        phantom, monkeypatch):
    """A hand dragged on the page posts tens of targets a second: each is taken up within
    three steps, and none makes the loop's compiled call return for the lock (which
    a locked call of the simulator does)."""
    _, fields = phantom
    sim, loop = _loop(fields)
    p0 = sim.tip_robot()
    let_in = []
    let_waiters_in = loop._let_waiters_in
    monkeypatch.setattr(loop, "_let_waiters_in",
                        lambda timer: (let_in.append(loop.tick_index), let_waiters_in(timer)))
    thread = LoopThread(loop)
    thread.start()
    try:
        deadline = time.monotonic() + 30.0
        while loop.tick_index < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        missed = []
        for i in range(20):
            p = p0 + [0.1 * i, 0.0, -1.0]
            sim.set_hand_target(p)
            k0 = loop.tick_index  # after the post (the first call loads its kernel)
            # Looked at once 3 ticks have passed (however late this thread gets there).
            while loop.tick_index < k0 + 3 and time.monotonic() < deadline:
                time.sleep(0.0005)
            if not np.array_equal(sim._target, p):
                missed.append((i, loop.tick_index - k0))
            time.sleep(0.02)
        posted_let_in = list(let_in)
        sim.reset_hand()  # a locked call: the compiled run returns for it
        while not let_in and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        thread.stop()
    assert thread.error is None
    assert posted_let_in == [], posted_let_in
    assert missed == [], missed  # every post taken up within 3 ticks
    assert let_in, "the locked call never made the compiled run return (the check is void)"


def test_a_locked_hand_change_after_a_post_wins_and_a_post_ends_a_track():
    sim = SimulatedREMS()
    sim.state_command("enable")
    p = sim.tip_robot()
    sim.set_hand_track(np.array([p + [0.0, 0.0, -1.0]] * 3))
    sim.set_hand_target(p + [5.0, 0.0, 0.0])  # posted: ends the track at the next step
    sim.advance(1e-3)
    assert np.array_equal(sim._target, p + [5.0, 0.0, 0.0])
    sim.set_hand_target(p + [6.0, 0.0, 0.0])
    sim.set_hand_track(np.array([p + [0.0, 0.0, -2.0]] * 3))  # later, locked: it wins
    sim.advance(1e-3)
    assert np.array_equal(sim._target, p + [0.0, 0.0, -2.0])
    sim.set_hand_target(p + [7.0, 0.0, 0.0])
    sim.set_hand_target(None)  # lets go, the post before it dropped
    sim.advance(1e-3)
    sim.advance(1e-3)
    assert np.allclose(sim.ground_truth_hand_force(), 0.0)
