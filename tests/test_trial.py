"""Headless trials reproduce the paper's experiment in simulation, and the pieces behind them.

The paper (Ishida et al.): on the dental-stone phantom a novice breaches the labyrinth
without the fixture and not with it; the same on a temporal bone. Asserted here on the
embedded phantom (dental-stone preset) and on the real RT143 temporal bone (facial nerve as
target, temporal-bone preset).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from console.anatomy.phantom import make_phantom
from console.anatomy.sdf import load_or_build
from console.app.trial import TrialSpec, run_trial
from console.cli import main
from console.control.params import LiveParams, ParamStore
from console.control.virtual_fixture import FixtureParams
from console.loop import ControlLoop, LoopConfig
from console.robots import scenarios
from console.robots.base import Backend, OperatingState
from console.robots.sim import SimulatedREMS
from console.robots.sim_physics import load_wrench_robot, wrench_robot_to_ee


def sim_loop(fields):
    """A simulator (robot enabled) and a loop on it whose operator has not pressed enable."""
    sim = SimulatedREMS()
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(p_ee_tip=sim.T_ee_tip[:3, 3]))
    sim.state_command("enable")
    return sim, loop


def press_enable(loop, ticks: int = 2) -> None:
    """The operator presses enable (a fresh edge) and the loop runs ``ticks`` ticks."""
    loop.operator_enable = False
    loop.tick()
    loop.operator_enable = True
    for _ in range(ticks):
        loop.tick()


@pytest.fixture(scope="module")
def rt143_fields(rt143):
    fields, _ = load_or_build(rt143, progress=False)
    return rt143, fields


# --------------------------------------------------------------------------- the paper's result
@pytest.mark.parametrize("vf", [False, True])
def test_novice_on_phantom_breaches_only_without_fixture(phantom, vf):
    seg, fields = phantom
    r = run_trial(seg, fields, TrialSpec(scenario="novice", target="Bony Labyrinth", vf_on=vf,
                                         preset="dental_stone"))
    damage = r["damage_mm3"]["Bony Labyrinth"]
    d_min = r["min_distance_mm"]["Bony Labyrinth"]
    assert r["drilled_mm3"] > 5.0  # the drill really drilled its way in
    if vf:
        assert damage == 0.0 and sum(r["damage_mm3"].values()) == 0.0
        assert d_min == pytest.approx(1.0, abs=0.2)  # held at about tau0 = 1 mm
    else:
        assert damage > 0.5 and d_min < 0.0
    assert r["faults"] == []


@pytest.mark.parametrize("vf", [False, True])
def test_novice_on_rt143_facial_nerve(rt143_fields, vf):
    seg, fields = rt143_fields
    r = run_trial(seg, fields, TrialSpec(scenario="novice", target="Facial Nerve", vf_on=vf,
                                         preset="temporal_bone"))
    nerve = r["damage_mm3"]["Facial Nerve"]
    if vf:
        assert sum(r["damage_mm3"].values()) == 0.0
        assert r["min_distance_mm"]["Facial Nerve"] == pytest.approx(0.5, abs=0.2)  # tau0
    else:
        assert nerve > 0.5 and r["min_distance_mm"]["Facial Nerve"] < 0.0


def test_console_side_admittance_path_gives_the_same_result(phantom):
    """servo_cv with the console's own admittance law (robots without compliance input)."""
    seg, fields = phantom
    off = run_trial(seg, fields, TrialSpec(vf_on=False, command="velocity"))
    on = run_trial(seg, fields, TrialSpec(vf_on=True, command="velocity"))
    assert off["damage_mm3"]["Bony Labyrinth"] > 0.5
    assert sum(on["damage_mm3"].values()) == 0.0
    assert on["min_distance_mm"]["Bony Labyrinth"] == pytest.approx(1.0, abs=0.2)


def test_sustained_overrun_latches_isolated_does_not(phantom):
    seg, fields = phantom
    sim, loop = sim_loop(fields)
    press_enable(loop)
    assert not loop.tick(lateness_s=0.002).hold  # one late tick: counted, not a fault
    for _ in range(5):
        assert not loop.tick().hold
    snaps = [loop.tick(lateness_s=0.002) for _ in range(25)]
    assert snaps[-1].hold and snaps[-1].safety == "fault"
    assert loop.decision.fault.code == "overrun_sustained"
    first = next(n for n, s in enumerate(snaps) if s.hold)
    assert first == loop.safety.config.overrun_consecutive - 1  # the 20th late tick in a row


def test_injected_overrun_in_real_time_latches(phantom):
    """The simulator's overrun hook stalls each step 2 ms: the real-time loop thread falls
    behind every tick and the safety layer latches a sustained overrun (no rate asserted)."""
    from console.loop import LoopThread

    seg, fields = phantom
    sim, loop = sim_loop(fields)
    loop.pre_tick = lambda k: setattr(loop, "operator_enable", k >= 1)
    thread = LoopThread(loop)
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while loop.tick_index < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        sim.inject("overrun")
        while (loop.decision is None or loop.decision.fault is None) and \
                time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        thread.stop()
    assert thread.error is None
    assert loop.decision.fault is not None
    assert loop.decision.fault.code in ("overrun_sustained", "overrun_stall")
    assert sim.operating_state().state is OperatingState.PAUSED


def test_expert_stays_clear_either_way(phantom):
    seg, fields = phantom
    for vf in (False, True):
        r = run_trial(seg, fields, TrialSpec(scenario="expert", vf_on=vf))
        assert sum(r["damage_mm3"].values()) == 0.0
        assert r["min_distance_mm"]["Bony Labyrinth"] > 3.0


def test_same_seed_same_result_and_seed_matters(phantom):
    seg, fields = phantom
    spec = TrialSpec(seconds=6.0, seed=3)
    a, b = run_trial(seg, fields, spec), run_trial(seg, fields, spec)
    assert a == b
    c = run_trial(seg, fields, TrialSpec(seconds=6.0, seed=4))
    assert c["min_distance_mm"] != a["min_distance_mm"]  # sensor noise is seeded


def test_replay_scenario_from_csv(phantom, tmp_path):
    seg, fields = phantom
    novice = scenarios.novice(seg, "Bony Labyrinth")
    path = tmp_path / "hand.csv"
    rows = ["t_s,x_mm,y_mm,z_mm"] + [f"{t},{x},{y},{z}" for t, (x, y, z) in
                                      zip(novice.waypoints_t, novice.waypoints_image,
                                          strict=True)]
    path.write_text("\n".join(rows) + "\n")
    r = run_trial(seg, fields, TrialSpec(scenario=str(path), vf_on=False))
    assert r["damage_mm3"]["Bony Labyrinth"] > 0.5
    bad = tmp_path / "bad.csv"
    bad.write_text("time,x\n1,2\n")
    with pytest.raises(ValueError, match="t_s,x_mm,y_mm,z_mm"):
        scenarios.replay(bad)


def test_trial_cli_json(capsys):
    assert main(["trial", "--fast", "--vf", "off", "--seconds", "4", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= {"drilled_mm3", "damage_mm3", "min_distance_mm", "loop", "faults"}
    assert doc["ticks"] == 4000
    assert main(["trial", "--fast", "--tau0", "5", "--tauf", "4"]) == 2  # tau0 >= tauf


# --------------------------------------------------------------------------- the simulator
def test_sim_is_a_backend_and_measures_hand_plus_load():
    sim = SimulatedREMS()
    assert isinstance(sim, Backend)
    sim.state_command("enable")
    sim.reset_hand()
    sim.set_hand_target(sim.tip_robot() + [0.0, 0.0, -5.0])
    for _ in range(500):
        sim.advance(1e-3)
    T = sim.measured_cp().T
    cf = sim.measured_cf()
    assert cf.ok and cf.t_s > 0
    f_hand = sim.ground_truth_hand_force()
    assert f_hand[2] < -1.0  # pulling down, ≈ k·5 mm minus what the drill followed
    # The reading is hand + load + bias (+ noise ≤ 0.1 N): subtracting the truth leaves F_H.
    w = cf.wrench - sim.ground_truth_load(T) - sim.sensor_bias()
    f_robot = T[:3, :3] @ w[:3]
    np.testing.assert_allclose(f_robot, f_hand, atol=0.1)
    # The load model is the physics module's (weight ≈ 3.4 N straight down at any pose).
    np.testing.assert_allclose(
        sim.ground_truth_load(T), wrench_robot_to_ee(T, load_wrench_robot(T, sim.config.load)))


def test_sim_moves_by_admittance_only_when_enabled():
    sim = SimulatedREMS()
    p0 = sim.tip_robot()
    sim.set_hand_target(p0 + [3.0, 0.0, 0.0])
    for _ in range(300):
        sim.advance(1e-3)
    np.testing.assert_allclose(sim.tip_robot(), p0, atol=1e-9)  # DISABLED: no motion
    sim.state_command("enable")
    for _ in range(300):
        sim.advance(1e-3)
    moved = sim.tip_robot() - p0
    assert moved[0] > 0.1 and abs(moved[1]) < 1e-6
    # A compliance wrench against the hand slows the approach (the fixture's channel).
    sim2 = SimulatedREMS()
    sim2.state_command("enable")
    sim2.set_hand_target(p0 + [3.0, 0.0, 0.0])
    for _ in range(300):
        sim2.servo_cf(np.array([-0.5, 0, 0, 0, 0, 0]))
        sim2.advance(1e-3)
    assert 0 < (sim2.tip_robot() - p0)[0] < moved[0]


def test_sim_moves_for_calibration_sweeps():
    from console.robots import kinematics as kin

    sim = SimulatedREMS()
    g = sim.config.geometry
    q_goal = np.array([10.0, 5.0, 0.0, 0.2, -0.1])
    sim.move_jp(q_goal, speed=0.5)
    sim.advance(1e-3)
    assert sim.measured_js().position.tolist() == [0.0] * 5  # DISABLED: no motion
    sim.state_command("enable")
    steps = 0
    while sim.operating_state().is_busy and steps < 10000:
        sim.advance(1e-3)
        steps += 1
    np.testing.assert_allclose(sim.measured_js().position, q_goal, atol=1e-9)
    assert steps == pytest.approx(0.2 / (0.5 * 1.0) * 1000, abs=2)  # roll is the slowest
    T_goal = kin.forward(np.array([0.0, 0.0, 10.0, -0.3, 0.2]), g)
    sim.move_cp(T_goal, speed_mm_s=20.0)
    while sim.operating_state().is_busy:
        sim.advance(1e-3)
    np.testing.assert_allclose(sim.measured_cp().T, T_goal, atol=1e-6)
    with pytest.raises(ValueError, match="outside the joint limits"):
        sim.move_jp(np.array([0, 0, 0, 3.0, 0]))


@pytest.mark.parametrize("fault", ["freeze", "nan", "dropout", "saturate"])
def test_fault_injection_makes_the_loop_hold(phantom, fault):
    seg, fields = phantom
    sim, loop = sim_loop(fields)
    press_enable(loop, ticks=1)
    for _ in range(5):
        assert not loop.tick().hold
    sim.inject(fault)
    snaps = [loop.tick() for _ in range(150)]  # freeze needs > 100 ms to count as stale
    assert snaps[-1].hold and snaps[-1].faults and snaps[-1].safety == "fault"
    expected = {"freeze": "force_invalid", "nan": "force_invalid", "dropout": "force_invalid",
                "saturate": "force_saturated"}[fault]
    assert loop.decision.fault.code == expected
    first = next(n for n, s in enumerate(snaps) if s.hold)
    assert first <= (101 if fault == "freeze" else 0)
    assert sim.operating_state().state is OperatingState.PAUSED  # the robot itself stopped
    p = sim.tip_robot()
    sim.set_hand_target(p + [0.0, 0.0, -5.0])
    for _ in range(50):
        loop.tick()
    np.testing.assert_allclose(sim.tip_robot(), p, atol=1e-9)  # the hand cannot move it
    # Latched: clearing the fault is not enough, nor acknowledging; enable must be re-pressed.
    sim.inject(None)
    loop.acknowledge()
    for _ in range(150):
        assert loop.tick().hold
    press_enable(loop)
    assert not loop.tick().hold
    assert sim.operating_state().state is OperatingState.ENABLED


def test_estop_and_enable_release_hold_at_once(phantom):
    seg, fields = phantom
    sim, loop = sim_loop(fields)
    press_enable(loop, ticks=3)
    assert not loop.tick().hold
    loop.operator_enable = False  # deadman released: hold the same tick, no fault
    snap = loop.tick()
    assert snap.hold and snap.safety == "idle" and not snap.faults
    loop.operator_enable = True
    loop.tick()
    loop.tick()
    loop.operator_estop = True
    snap = loop.tick()
    assert snap.hold and snap.safety == "fault"


def test_disabled_robot_gets_zero_command(phantom):
    seg, fields = phantom
    sim = SimulatedREMS()
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(p_ee_tip=sim.T_ee_tip[:3, 3]))
    loop.operator_enable = True
    snap = loop.tick()
    assert snap.hold and snap.state == OperatingState.DISABLED.value
    assert np.all(loop._cmd == 0.0)


# --------------------------------------------------------------------------- live parameters
def test_params_validate_swap_and_record(phantom):
    _, fields = phantom
    store = ParamStore(LiveParams.from_preset(fields.names), clock=lambda: 12.5)
    with pytest.raises(ValueError, match="no anatomy 'Nope'"):
        store.request("ui", enabled={"Nope": False})
    with pytest.raises(ValueError, match="burr_radius_mm"):
        store.request("ui", burr_radius_mm=9.0)
    with pytest.raises(ValueError, match="tauf_mm"):
        store.request("ui", fixture={"Facial Nerve": FixtureParams(2.0, 1.0, 1.0)})
    store.request("ui", fixture={"Facial Nerve": FixtureParams(0.5, 3.0, 2.0)}, vf_on=False)
    before = store.current
    assert before.vf_on  # nothing applied until the loop applies it
    events = store.apply()
    assert store.current.vf_on is False
    assert store.current.fixture[fields.index("Facial Nerve")] == FixtureParams(0.5, 3.0, 2.0)
    by_name = {e.name: e for e in events}
    assert by_name["vf_on"].old is True and by_name["vf_on"].new is False
    assert by_name["fixture"].new["Facial Nerve"] == (0.5, 3.0, 2.0)
    assert all(e.t_s == 12.5 and e.source == "ui" for e in events)


def test_loop_refuses_parameters_beyond_the_field_margin():
    seg = make_phantom()
    from console.anatomy.sdf import build_sdf

    fields = build_sdf(seg, margin_mm=5.0, progress=False)
    sim, loop = sim_loop(fields)
    with pytest.raises(ValueError, match="margin"):
        loop.params.request("ui", fixture={"Facial Nerve": FixtureParams(1.0, 4.5, 1.0)})
    loop.params.request("ui", fixture={"Facial Nerve": FixtureParams(1.0, 3.5, 1.0)})
    loop.tick()
    assert [e.name for e in loop.events if hasattr(e, "source")] == ["fixture"]


def test_unusable_tick_marks_values_invalid(phantom):
    _, fields = phantom
    sim, loop = sim_loop(fields)
    press_enable(loop)
    assert np.isfinite(loop.tick().distances_mm).all()
    sim.inject("nan")
    snap = loop.tick()
    assert np.isnan(snap.distances_mm).all() and np.isnan(snap.f_hand).all()
    assert snap.hold and np.all(loop._cmd == 0.0)


def test_disabled_anatomy_gets_no_force(phantom):
    names = phantom[1].names
    p = LiveParams.from_preset(names, enabled=tuple(n != "Bony Labyrinth" for n in names))
    tau0, tauf, _ = p.arrays()
    a = names.index("Bony Labyrinth")
    assert tauf[a] < 0 and tau0[a] < tauf[a]  # every real distance is >= tauf: inactive


def test_structure_entry_and_clear_approach_known_answer():
    """A ball of radius 3 mm at the origin with a second ball 6 mm above it: entering the
    first from above lands on its top; the clearest approach is not from above."""
    from console.anatomy.sdf import build_sdf
    from console.anatomy.segmentation import Segment, Segmentation

    h, n = 0.2, 101
    T = np.diag([h, h, h, 1.0])
    T[:3, 3] = -h * (n - 1) / 2
    ijk = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1)
    p = ijk * h + T[:3, 3]
    lab = np.zeros((n, n, n), np.uint8)
    lab[np.linalg.norm(p, axis=-1) <= 3.0] = 1
    lab[np.linalg.norm(p - [0, 0, 7.5], axis=-1) <= 1.5] = 2
    seg = Segmentation([lab], [Segment("target", 1, (0,), (1, 0, 0)),
                               Segment("above", 2, (0,), (0, 1, 0))], T)
    top = scenarios.structure_entry(seg, "target", [0, 0, -1])
    np.testing.assert_allclose(top, [0, 0, 3.0], atol=0.15)
    side = scenarios.structure_entry(seg, "target", [1, 0, 0])
    np.testing.assert_allclose(side, [-3.0, 0, 0], atol=0.15)
    fields = build_sdf(seg, margin_mm=3.0, progress=False)
    u = scenarios.clear_approach(seg, fields, "target")
    assert u[2] > -0.5  # not straight down past the other ball
    plan = scenarios.novice(seg, "target", approach=u)
    d, _, _, _ = fields.query_batch(np.linspace(plan.start_image, plan.target(1e9), 50))
    assert d[:, fields.index("above")].min() > 1.0


@pytest.mark.parametrize("vf_on", [True, False])
def test_refused_load_compensation_is_an_invalid_force_sample(phantom, vf_on):
    """A gravity model outside its fitted range answers NaN: the loop must hold and latch
    force_invalid the same tick (with the fixture off too, where no NaN reaches F_C)."""
    seg, fields = phantom
    sim, loop = sim_loop(fields)
    loop.params.request("test", vf_on=vf_on)
    refuse = [False]

    def gravity(T_robot_ee, w_ee):
        return np.full(6, np.nan) if refuse[0] else w_ee

    loop.config.gravity = gravity
    press_enable(loop, ticks=2)
    assert not loop.tick().hold
    refuse[0] = True
    snap = loop.tick()
    assert snap.hold and snap.safety == "fault"
    assert loop.decision.fault.code == "force_invalid"
    assert np.all(np.isnan(snap.f_hand)) and np.all(snap.f_c == 0.0)


def test_loop_without_geometry_computes_nothing_until_a_calibration_is_applied(phantom):
    """``LoopConfig.geometry_known=False`` (``--calibrate`` on the REMS): the hand force is
    measured, but no distance, fixture or drilling until ``request_calibration``."""
    from console.drilling.volume import DrillVolume

    seg, fields = phantom
    sim = SimulatedREMS()
    drill = DrillVolume.from_segmentation(seg, critical=list(fields.names))
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(geometry_known=False), drill)
    sim.state_command("enable")
    loop.params.request("test", drill_on=True)
    press_enable(loop, ticks=2)
    sim.set_hand_target(sim.tip_robot() + [0.0, 0.0, -3.0])  # a real push
    removed = 0
    for _ in range(200):
        snap = loop.tick()
        removed += 0 if snap.removed is None else int(np.sum(snap.removed))
    assert not snap.hold and np.linalg.norm(snap.f_hand) > 0.5   # the hand force is live
    assert np.all(np.isnan(snap.distances_mm)) and np.all(np.isnan(snap.p_image_tip))
    assert np.all(snap.f_c == 0.0) and snap.nearest is None and removed == 0
    loop.request_calibration(np.eye(4), sim.T_ee_tip[:3, 3], lambda T, w: w)
    snap = loop.tick()
    assert loop.config.geometry_known and np.all(np.isfinite(snap.distances_mm))
    assert snap.nearest is not None
    assert any(getattr(e, "kind", None) == "calibration_applied" for e in loop.events)


def test_trial_spec_refuses_a_bad_realtime_priority():
    for bad in (0, 100, 5.5, True):
        with pytest.raises(ValueError, match="realtime_priority"):
            TrialSpec(realtime_priority=bad)
    assert TrialSpec(realtime_priority=10).realtime_priority == 10


def test_reference_tracking_known_answer_and_staleness():
    """``T_image_robot = T_image_ref @ inv(T_tracker_ref) @ T_tracker_robot`` from the latest
    pose; a pose that is not ok, or older than ``stale_s``, gives None and the reason."""
    from console.frames import axis_angle_to_matrix, invert, make_transform
    from console.loop import ReferenceTracking
    from console.tracking.base import MarkerPose, invalid_pose

    class FakeTracker:
        stale_after_s = 0.1

        def __init__(self):
            self.now, self.latest = 10.0, None

        def now_s(self):
            return self.now

        def pose(self, name):
            return self.latest

    T_image_ref = make_transform(axis_angle_to_matrix([0.3, 0.1, 1.0], 0.7), [5.0, -2.0, 30.0])
    T_tracker_robot = make_transform(axis_angle_to_matrix([1.0, 0.0, 0.2], -1.1),
                                     [100.0, 20.0, -900.0])
    T_tracker_ref = make_transform(axis_angle_to_matrix([0.0, 1.0, 0.3], 2.0),
                                   [-40.0, 10.0, -850.0])
    trk = FakeTracker()
    ref = ReferenceTracking(trk, "ref", T_image_ref, T_tracker_robot)
    trk.latest = MarkerPose("ref", 9.95, T_tracker_ref)
    T, why = ref.T_image_robot()
    np.testing.assert_allclose(T, T_image_ref @ invert(T_tracker_ref) @ T_tracker_robot,
                               atol=1e-9)
    assert why == ""
    trk.now = 10.051                      # 101 ms old
    T, why = ref.T_image_robot()
    assert T is None and "stale" in why
    trk.latest = invalid_pose("ref", "OUT_OF_VIEW", 10.05)
    T, why = ref.T_image_robot()
    assert T is None and "OUT_OF_VIEW" in why
    with pytest.raises(ValueError, match="finite"):
        ReferenceTracking(trk, "ref", np.full((4, 4), np.nan), T_tracker_robot)

    # Motion the anatomy cannot make: a jump in one frame, a drift beyond the verified place,
    # a bad device fit. Each is refused with the reason; small steps are followed.
    trk.now = 10.0
    ref = ReferenceTracking(trk, "ref", T_image_ref, T_tracker_robot)
    for k in range(5):                                   # 5 × 0.3 mm: followed
        moved = T_tracker_ref.copy()
        moved[:3, 3] += [0.3 * k, 0.0, 0.0]
        trk.latest = MarkerPose("ref", 9.99, moved)
        assert ref.T_image_robot()[0] is not None
    jump = moved.copy()
    jump[:3, 3] += [1.0, 0.0, 0.0]
    trk.latest = MarkerPose("ref", 9.99, jump)
    T, why = ref.T_image_robot()
    assert T is None and "jumped" in why
    far = moved.copy()
    far[:3, 3] += [0.45, 0.0, 0.0]                        # 1.65 mm: still within 2 mm
    trk.latest = MarkerPose("ref", 9.99, far)
    assert ref.T_image_robot()[0] is not None
    far[:3, 3] += [0.45, 0.0, 0.0]                        # 2.1 mm from where it was applied
    trk.latest = MarkerPose("ref", 9.99, far)
    T, why = ref.T_image_robot()
    assert T is None and "since the registration was applied" in why
    trk.latest = MarkerPose("ref", 9.99, T_tracker_ref, fit_error_mm=0.8)
    T, why = ref.T_image_robot()
    assert T is None and "fit error" in why
    with pytest.raises(ValueError, match="max_step_mm"):
        ReferenceTracking(trk, "ref", T_image_ref, T_tracker_robot, max_step_mm=0.0)

    class Broken(FakeTracker):
        def pose(self, name):
            raise KeyError(name)

    T, why = ReferenceTracking(Broken(), "ref", T_image_ref, T_tracker_robot).T_image_robot()
    assert T is None and "tracker error" in why  # a hold, not a dead loop thread


class _LaggyState(SimulatedREMS):
    """A robot whose operating_state reports a resume ``lag`` reads late (a robot over ROS)."""

    def __init__(self, lag: int):
        super().__init__()
        self.lag, self._stale_reads = lag, 0

    def state_command(self, command):
        super().state_command(command)
        if command == "resume":
            self._stale_reads = self.lag

    def operating_state(self):
        rep = super().operating_state()
        if self._stale_reads > 0:
            self._stale_reads -= 1
            return type(rep)(OperatingState.PAUSED, rep.is_homed, rep.is_busy, rep.t_s)
        return rep


@pytest.mark.parametrize("lag, aborts", [(20, False), (10**9, True)])
def test_calibration_motion_waits_for_its_own_resume_to_show(phantom, lag, aborts):
    """Entering calibration motion resumes the robot the loop had paused; a robot that still
    reads PAUSED for a while after (its state message on the way) is not "paused by someone
    else" for RESUME_GRACE_S; one still paused after that aborts the mode with that reason."""
    from console.loop import RESUME_GRACE_S

    seg, fields = phantom
    sim = _LaggyState(lag)
    now = [0.0]
    loop = ControlLoop(sim, fields, ParamStore(LiveParams.from_preset(fields.names)),
                       LoopConfig(p_ee_tip=sim.T_ee_tip[:3, 3]), clock=lambda: now[0])
    sim.state_command("enable")

    def tick():
        now[0] += loop.dt
        return loop.tick()

    for _ in range(5):
        tick()  # idle: the loop pauses the robot
    assert sim.operating_state().state is OperatingState.PAUSED
    loop.begin_calibration_motion()
    for _ in range(int(1.5 * RESUME_GRACE_S / loop.dt)):
        tick()
        if not loop.calibration_motion:
            break
    if aborts:
        assert not loop.calibration_motion
        assert "still paused" in loop.calibration_motion_aborted
    else:
        assert loop.calibration_motion and loop.calibration_motion_aborted is None
        assert sim.operating_state().state is OperatingState.ENABLED


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dying_loop_thread_pauses_the_robot(phantom):
    """An exception in a tick stops the loop thread: a zero wrench is not zero motion on the
    compliance path, so the robot is paused too, and the error is kept for the console."""
    from console.loop import LoopThread

    seg, fields = phantom
    sim, loop = sim_loop(fields)
    sent = []
    real = sim.state_command
    sim.state_command = lambda c: (sent.append(c), real(c))[1]

    def boom(k):
        if k == 20:
            raise RuntimeError("kernel bug")

    loop.pre_tick = boom
    thread = LoopThread(loop)
    thread.start()
    deadline = time.monotonic() + 5
    while thread.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(thread.error, RuntimeError) and loop.hold
    assert sent[-1] == "pause"
    thread.stop()
