"""The REMS backend over real ROS 1: a rosmaster on loopback, the sim node, the real loop.

docs/backends.md: the loop follows the robot's pace, one compliance wrench for ≥ 95 % of the
robot's samples (judged against the samples the sim node says it published over the same
window: a host that stalls this VM slows the simulated robot too); a hand force in
the simulator moves the robot through its admittance law with the console's F_C applied and
the fixture holds the drill off the anatomy as in-process; units convert (a 1 mm move reads
1 mm, mm and SI robots); a killed sim node is detected, the loop holds and latches, and the
robot coming back is not re-enabled; no command is sent while the state is not ENABLED.

The sim node runs as a subprocess (a killable robot; rospy allows one node per process); the
console's backend runs in this process. Without ROS the tests skip with the reason, and fail
when ``CI`` is set (CI installs ROS: see README).
"""

from __future__ import annotations

import gc
import os
import time
from pathlib import Path

import numpy as np
import pytest
from ros_fixtures import Node, master_env, robot_stalled

from console.robots import ros1

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 200.0

_ok, _why = ros1.available()
if not _ok:
    if os.environ.get("CI"):
        pytest.fail(f"ROS 1 is required in CI: {_why}", pytrace=False)
    pytest.skip(f"ROS 1 not importable: {_why}", allow_module_level=True)


@pytest.fixture(scope="module")
def rosmaster():
    """The process's real ``rosmaster`` on loopback (``ros_fixtures.master_env``)."""
    return master_env()


@pytest.fixture(scope="module")
def phantom():
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import load_or_build

    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    return seg, fields


def _plan(seg, fields, target="Bony Labyrinth"):
    """Start 8 mm before the target's surface; the hand pulls 3 mm inside it (image mm)."""
    from console.robots import scenarios

    u = scenarios.clear_approach(seg, fields, target)
    entry = scenarios.structure_entry(seg, target, u)
    return entry - 8.0 * u, entry + 3.0 * u


def _params(fields):
    from console.control.params import LiveParams

    return LiveParams.from_preset(fields.names, vf_on=True, drill_on=False)


def ros_rig(seg, fields, backend, start_image):
    """The loop on the REMS backend, wired as ``trial.sim_rig`` (ground-truth load
    compensation from the same simulator model the node runs)."""
    from console.control.params import ParamStore
    from console.frames import invert
    from console.loop import ControlLoop, LoopConfig
    from console.rigs import place_anatomy
    from console.robots.sim_node import make_sim

    model = make_sim(seed=0)
    T_robot_image = place_anatomy(model, start_image)
    bias = model.sensor_bias()

    def compensate(T_robot_ee, w_ee):
        return w_ee - model.ground_truth_load(T_robot_ee) - bias

    cfg = LoopConfig(T_image_robot=invert(T_robot_image), p_ee_tip=model.T_ee_tip[:3, 3],
                     gravity=compensate, rate_hz=RATE_HZ)
    loop = ControlLoop(backend, fields, ParamStore(_params(fields)), cfg)
    for _ in range(3):  # load every compiled kernel before the timed thread runs
        backend.wait_for_data(0.1)
        loop.tick()
    return loop, T_robot_image


def start_thread(loop, backend):
    from console.loop import LoopThread
    from console.robots.rems import RobotPacedTimer

    th = LoopThread(loop, timer=RobotPacedTimer(backend, 1.0 / RATE_HZ))
    th.start()
    return th


@pytest.fixture(scope="module", autouse=True)
def realtime():
    """The interpreter settings the console runs its loop under (docs/architecture.md): without
    ``gc.freeze`` a full collection of this test process's heap pauses every thread for
    100-150 ms (measured), longer than ``stale_s``, and the loop rightly latches."""
    from console.control.timing import configure_realtime, restore_realtime

    gc.collect()
    previous = configure_realtime(switch_interval_s=5e-4)
    yield
    restore_realtime(previous)


def _ticks(loop, n: int) -> None:
    k = loop.tick_index + n
    deadline = time.monotonic() + 5
    while loop.tick_index < k and time.monotonic() < deadline:
        time.sleep(0.002)


def press_enable(loop):
    """The operator presses enable: released for a few ticks, then pressed (an edge)."""
    loop.operator_enable = False
    _ticks(loop, 3)
    loop.operator_enable = True
    deadline = time.monotonic() + 2
    while loop.safety.state != "active" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert loop.safety.state == "active", (loop.decision, loop.faults)


@pytest.fixture(scope="module")
def rems(rosmaster):
    """The REMS sim node (mm, enables in its GUI) and the console's backend on it."""
    from console.robots.rems import make_rems_backend

    node = Node(rosmaster, "/REMS/Research")
    backend = make_rems_backend("/REMS/Research", RATE_HZ, "mm")
    yield node, backend
    backend.close()
    node.close()


def test_topic_age_is_never_negative_and_stale_past_stale_s():
    """A sample that a receiving thread records after the status read its clock is fresh
    (age 0), not from the future; past stale_s it is stale; none yet: NaN and stale."""
    from console.robots.rems import TopicStats

    st = TopicStats()
    assert np.isnan(st.status(1.0, 0.1)["age_ms"]) and st.status(1.0, 0.1)["stale"]
    st.hit(2.0)
    assert st.status(1.9996, 0.1)["age_ms"] == 0.0 and not st.status(1.9996, 0.1)["stale"]
    assert st.status(2.05, 0.1)["age_ms"] == pytest.approx(50.0)
    assert st.status(2.1001, 0.1)["stale"] and not st.status(2.0999, 0.1)["stale"]


def test_not_enabled_no_command_and_gui_enable(rems, phantom):
    node, backend = rems
    r = ros1.ros()
    seen = []
    sub = r.rospy.Subscriber("/REMS/Research/compliance/servo_cf", r.geometry_msgs.WrenchStamped,
                             lambda m: seen.append(m), queue_size=100)
    seg, fields = phantom
    start, _ = _plan(seg, fields)
    loop, _ = ros_rig(seg, fields, backend, start)
    th = start_thread(loop, backend)
    try:
        node.control(reset_stats=True)
        loop.operator_enable = True  # the console's operator presses enable: robot DISABLED
        backend.state_command("enable")  # the REMS enables in its GUI: a notice, no failure
        assert "GUI" in backend.notice
        # The loop has had its chances to command (0.4 s of ticks at the robot's rate; a
        # slow spell of the host may take longer to give them).
        deadline = time.monotonic() + 10
        while loop.tick_index <= 0.4 * RATE_HZ and time.monotonic() < deadline:
            time.sleep(0.05)
        s = node.fresh_stats()
        assert s["state"] == "DISABLED"
        assert loop.hold and loop.tick_index > 0.4 * RATE_HZ
        assert seen == [] and s["servo_cf_count"] == 0 and s["cmds_while_not_enabled"] == 0
        assert backend.topic_status()["suppressed"] > 0
    finally:
        th.stop()
        sub.unregister()
    assert th.error is None


def test_rate_hand_force_and_fixture_match_in_process(rems, phantom):
    """Hand pulls the burr into the labyrinth: the robot moves by its admittance, the
    console's F_C stops it short of the surface, as the in-process simulator does."""
    from console.rigs import sim_rig

    node, backend = rems
    seg, fields = phantom
    start, pull = _plan(seg, fields)
    k = fields.names.index("Bony Labyrinth")
    seconds = 4.0

    # In-process reference: the same simulator, the same hand target, 1 kHz stepped.
    rig = sim_rig(seg, fields, _params(fields), start)
    rig.sim.reset_hand()
    rig.sim.state_command("enable")
    T = rig.T_robot_image
    hand_robot = T[:3, :3] @ pull + T[:3, 3]

    def hand(tick):
        rig.loop.operator_enable = tick >= 1
        if tick == 2:
            rig.sim.set_hand_target(hand_robot)

    rig.loop.pre_tick = hand
    for _ in range(int(seconds * 1000)):
        snap = rig.loop.tick()
    ref_d, ref_fc = snap.distances_mm[k], snap.f_c.copy()
    assert not snap.hold and 0.0 < ref_d < 2.0

    # Over ROS. A window in which the machine stalled the robot past stale_s ends in a latched
    # fault, as it must (docs/safety.md): the operator acknowledges and goes on, and so does
    # this test, from where the robot stopped (the same equilibrium: the hand, the fixture).
    tip0, stalls = None, []
    for _ in range(3):
        loop, T2 = ros_rig(seg, fields, backend, start)
        np.testing.assert_allclose(T2, T)
        node.control(gui="enable", reset_hand=True)
        node.wait_for(lambda s: s["state"] == "ENABLED", 2, "GUI enable")
        th = start_thread(loop, backend)
        try:
            press_enable(loop)
            if tip0 is None:
                tip0 = np.array(node.fresh_stats()["tip_robot_mm"])
            node.control(reset_stats=True, hand_target=hand_robot.tolist())
            time.sleep(seconds)
            s = node.fresh_stats()
            snap = loop.snapshot
        finally:
            th.stop()
            node.control(hand_target=None, gui="disable")
        assert th.error is None
        if not robot_stalled(loop.faults, s):
            break
        stalls.append(loop.faults)
        print(f"\n{loop.faults} (the sim node's longest tick gap {s['node_max_gap_ms']:.0f} "
              "ms); measured again")
    assert not loop.faults, (loop.faults, stalls)
    # A compliance wrench answered (nearly) every sample the robot published over the window
    # (the loop is paced by the robot: docs/backends.md); the robot's own pace is the
    # machine's, but it must have run enough to say so.
    published = s["measured_cf_count"]
    print(f"\nrobot published {published} measured_cf in {seconds} s (nominal "
          f"{RATE_HZ * seconds:.0f}; its longest tick gap {s['node_max_gap_ms']:.1f} ms); "
          f"servo_cf arrived {s['servo_cf_count']}")
    assert published >= 0.25 * RATE_HZ * seconds, s
    assert s["servo_cf_count"] >= 0.95 * published - 2, s
    # The hand moved the robot (admittance), the fixture held it off the surface...
    moved = np.linalg.norm(np.array(s["tip_robot_mm"]) - tip0)
    assert moved > 5.0
    assert np.linalg.norm(s["f_hand_n"]) > 1.0  # the hand still pulls
    d = snap.distances_mm[k]
    assert 0.0 < d < 2.0
    # ...as in-process: same standoff, same F_C.
    assert abs(d - ref_d) < 0.15, (d, ref_d)
    np.testing.assert_allclose(snap.f_c, ref_fc, atol=0.3 + 0.05 * np.linalg.norm(ref_fc))
    assert np.linalg.norm(snap.f_c) > 1.0


def _move_reads(node, backend, dx_mm: float) -> tuple[float, float]:
    """move_cp by ``dx_mm`` along x: (the backend's reading of the move, the truth)."""
    node.control(hand_target=None)  # no hand pulling back after the move
    time.sleep(0.05)
    T0 = backend.measured_cp().T.copy()
    tip0 = np.array(node.fresh_stats()["tip_robot_mm"])
    T1 = T0.copy()
    T1[0, 3] += dx_mm
    backend.move_cp(T1)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        time.sleep(0.05)
        s = node.fresh_stats()
        if abs(np.linalg.norm(np.array(s["tip_robot_mm"]) - tip0) - abs(dx_mm)) < 1e-6:
            break
    # The backend's reading of the robot at rest there (a busy machine may deliver it late).
    deadline = time.monotonic() + 2
    while True:
        T2 = backend.measured_cp().T
        truth = np.array(node.fresh_stats()["tip_robot_mm"]) - tip0
        if abs(T2[0, 3] - T0[0, 3] - truth[0]) < 1e-6 or time.monotonic() > deadline:
            return float(T2[0, 3] - T0[0, 3]), float(truth[0])
        time.sleep(0.02)


def test_units_mm_robot_1mm_reads_1mm(rems):
    node, backend = rems
    assert backend.check_units() > 100
    node.control(gui="enable")
    node.wait_for(lambda s: s["state"] == "ENABLED", 2, "GUI enable")
    try:
        read, truth = _move_reads(node, backend, 1.0)
    finally:
        node.control(gui="disable")
    assert read == pytest.approx(1.0, abs=1e-6) and truth == pytest.approx(1.0, abs=1e-6)


def test_a_non_finite_command_goes_out_as_zero_and_is_counted(rems):
    """A servo command that is not finite (the loop holds before it would send one) never
    puts a NaN on the wire: servo_cf goes out as zero (plain compliance), servo_cv as zero
    (stop), and each is counted in the backend's status, not passed over in silence."""
    from console.robots.base import OperatingState

    node, backend = rems
    r = ros1.ros()
    seen = []
    sub = r.rospy.Subscriber("/REMS/Research/compliance/servo_cf", r.geometry_msgs.WrenchStamped,
                             lambda m: seen.append(m), queue_size=100)
    node.control(gui="enable")
    try:
        node.wait_for(lambda s: s["state"] == "ENABLED", 2, "GUI enable")
        deadline = time.monotonic() + 10
        while backend.operating_state().state is not OperatingState.ENABLED \
                and time.monotonic() < deadline:
            time.sleep(0.01)
        before = backend.topic_status()["nonfinite_commands"]
        # Sent until the test's subscriber has its connection (a message published before
        # a new subscriber is connected is not delivered to it).
        sent = 0
        deadline = time.monotonic() + 30
        while not seen and time.monotonic() < deadline:
            backend.servo_cf(np.full(6, np.nan))
            sent += 1
            time.sleep(0.05)
        assert seen, f"no servo_cf received in 30 s ({sent} sent)"
        w = seen[-1].wrench
        assert [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z] == [0.0] * 6
        backend.servo_cv(np.array([np.inf, 0, 0, 0, 0, 0]))
        assert backend.topic_status()["nonfinite_commands"] == before + sent + 1
    finally:
        node.control(gui="disable")
        sub.unregister()


def test_poses_carry_the_robots_sample_times(rems):
    """Each measured_cp carries its header stamp (the node's wall clock) as its sample time,
    a robot period apart from the next, beside its arrival time (the speed estimate uses
    both: docs/safety.md)."""
    _, backend = rems
    times = []
    deadline = time.monotonic() + 5
    while len(times) < 20 and time.monotonic() < deadline:
        p = backend.measured_cp()
        if not times or p.t_s != times[-1][0]:
            times.append((p.t_s, p.sample_t_s))
        time.sleep(0.001)
    arrived, samples = np.array(times)[:, 0], np.array(times)[:, 1]
    assert len(times) == 20 and abs(samples[-1] - time.time()) < 1.0
    steps = np.diff(samples) / (1.0 / RATE_HZ)  # in robot periods (some poses not seen)
    # Each a new sample, about a period after the last (a node that stalled for a moment
    # publishes the samples it owes close together: 2.1, 0.3, 0.6 periods), and over the
    # window the stamps advance as the arrivals do.
    assert np.all(steps > 0.0) and 0.8 < np.median(steps) < 3.0, steps
    assert abs((samples[-1] - samples[0]) - (arrived[-1] - arrived[0])) < 0.25, times


def test_a_pose_whose_quaternion_is_not_a_rotation_is_invalid(rosmaster):
    """measured_cp / setpoint_cp samples (real ROS messages through the backend's callbacks)
    whose quaternion's norm is off 1 by more than quat_norm_tol (a drifting orientation, a
    w-first quaternion in x, y, z, w fields scaled, zeros, NaN) are invalid readings (the
    loop holds), not normalised into a rotation; a unit one within the tolerance is valid."""
    from console.robots import ros1
    from console.robots.rems import make_rems_backend

    gm = ros1.ros().geometry_msgs
    backend = make_rems_backend("/NoRobot/Here", RATE_HZ, "mm", start=False)
    try:
        def sample(x, y, z, w):
            msg = gm.PoseStamped()
            msg.header.stamp = ros1.ros().rospy.Time.now()
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = x, y, z, w
            msg.pose.position.x = 12.0
            return msg

        s = 1.0 / np.sqrt(2.0)
        for q, valid in (((0.0, 0.0, 0.0, 1.0), True), ((0.0, 0.0, s, s), True),
                         ((0.0, 0.0, 0.0, 1.0 + 5e-4), True), ((0.0, 0.0, 0.0, 2.0), False),
                         ((0.5, 0.0, 0.0, 1e-4), False), ((0.0, 0.0, 0.0, 1.0 + 2e-3), False),
                         ((0.0, 0.0, 0.0, 0.0), False), ((np.nan, 0.0, 0.0, 1.0), False)):
            backend._on_cp(sample(*q))
            backend._on_sp(sample(*q))
            assert backend.measured_cp().ok is valid, q
            assert backend.setpoint_cp().ok is valid, q
    finally:
        backend.close()


def test_joints_are_read_by_their_names(rosmaster):
    """measured_js (real ROS messages through the callback, an SI robot in metres): joints
    named in another order are read by name (the prismatic ones scaled to mm, in the
    configured order); unknown names make the reading invalid (NaN), never joints taken by
    position; unnamed joints are taken in the configured order."""
    from console.robots import ros1
    from console.robots.rems import REMS_JOINTS, make_rems_backend

    sm = ros1.ros().sensor_msgs
    backend = make_rems_backend("/NoRobot/Joints", RATE_HZ, "m", start=False)
    try:
        def sample(names, position):
            msg = sm.JointState()
            msg.header.stamp = ros1.ros().rospy.Time.now()
            msg.name, msg.position = list(names), list(position)
            return msg

        truth = np.array([0.01, 0.02, 0.03, 0.4, 0.5])  # m, m, m, rad, rad
        want = truth * [1000, 1000, 1000, 1, 1]
        backend._on_js(sample(REMS_JOINTS, truth))
        np.testing.assert_allclose(backend.measured_js().position, want)
        order = [4, 3, 0, 2, 1]  # tilt, roll, carriage1, carriage3, carriage2
        backend._on_js(sample([REMS_JOINTS[i] for i in order], truth[order]))
        js = backend.measured_js()
        assert js.valid and js.names == REMS_JOINTS
        np.testing.assert_allclose(js.position, want)
        backend._on_js(sample(["a", "b", "c", "d", "e"], truth))
        js = backend.measured_js()
        assert not js.valid and np.isnan(js.position).all()
        backend._on_js(sample([], truth))
        np.testing.assert_allclose(backend.measured_js().position, want)
    finally:
        backend.close()


def test_units_si_robot_converted_and_wrong_setting_refused(rosmaster):
    from console.robots.rems import UnitsError, make_rems_backend

    node = Node(rosmaster, "/SI/arm", "--units", "m", "--remote-enable")
    try:
        b = make_rems_backend("/SI/arm", RATE_HZ, "m", remote_enable=True)
        try:
            # (Refused while b holds the topics: rospy shares one topic per process, and
            # tearing a topic down and re-creating it at once races its reconnection.)
            with pytest.raises(UnitsError, match="units='m'"):
                make_rems_backend("/SI/arm", RATE_HZ, "mm")  # never guessed silently
            from console.robots.sim_node import make_sim

            np.testing.assert_allclose(b.measured_cp().T, make_sim().measured_cp().T,
                                       atol=1e-6)  # the flange in mm, as in-process
            b.state_command("enable")  # an SI CRTK robot enables over state_command
            node.wait_for(lambda s: s["state"] == "ENABLED", 2, "remote enable")
            read, truth = _move_reads(node, b, 1.0)
            assert read == pytest.approx(1.0, abs=1e-6) and truth == pytest.approx(1.0, abs=1e-6)
            w = b.measured_cf().wrench  # moments in N·mm (N·m on the wire)
            assert np.abs(w[3:]).max() > 1.0
        finally:
            b.close()
    finally:
        node.close()


def test_killed_node_holds_latches_and_is_not_reenabled(rosmaster, phantom):
    from console.robots.rems import make_rems_backend

    seg, fields = phantom
    start, _ = _plan(seg, fields)
    node = Node(rosmaster, "/REMS/Kill")
    backend = make_rems_backend("/REMS/Kill", RATE_HZ, "mm")
    loop, _ = ros_rig(seg, fields, backend, start)
    node.control(gui="enable", reset_hand=True)
    node.wait_for(lambda s: s["state"] == "ENABLED", 2, "GUI enable")
    th = start_thread(loop, backend)
    node2 = None
    try:
        press_enable(loop)
        time.sleep(0.2)
        assert not loop.hold
        t_kill = time.monotonic()
        node.kill()
        while not (loop.hold and loop.faults) and time.monotonic() - t_kill < 2:
            time.sleep(0.002)
        t_detect = time.monotonic()
        assert loop.hold and loop.faults, loop.decision
        # The same budget as the simulator's faults: stale_s (0.1 s) + a few robot periods,
        # counted from the robot's last pose to arrive (messages in flight at the kill may
        # be read a little later on a busy machine), plus however late the loop's own ticks
        # were over that time (a host that stalls this VM delays the tick that sees it).
        age_s = backend.topic_status()["measured_cp"]["age_ms"] / 1e3
        last_pose = max(t_kill, time.monotonic() - age_s)
        late_s = th.timer.stats().late_max_ms / 1e3
        detect_s = t_detect - last_pose
        assert detect_s < 0.1 + 0.05 + late_s, (detect_s, t_detect - t_kill, late_s)
        assert loop.safety.state == "fault"
        assert backend.operating_state().state.value == "FAULT"
        assert "lost" in backend.notice
        # The fault came from measured_cp going stale; measured_cf's last message may have
        # been delivered later (rospy's reader threads drain what was in flight), so it goes
        # stale up to stale_s after that: wait for it, nothing more can arrive.
        deadline = time.monotonic() + 2.0
        st = backend.topic_status()
        while not (st["measured_cf"]["stale"] and not st["connected"]) and \
                time.monotonic() < deadline:
            time.sleep(0.01)
            st = backend.topic_status()
        assert st["measured_cf"]["stale"] and not st["connected"], st
        # The robot comes back (enabled in its GUI again): reconnected, never re-enabled by
        # the console: the fault stays latched until the operator acknowledges and enables.
        node2 = Node(rosmaster, "/REMS/Kill")
        node2.control(gui="enable")
        # (the holding loop pauses it as soon as it reads ENABLED)
        node2.wait_for(lambda s: s["state"] in ("ENABLED", "PAUSED"), 3,
                       "GUI enable after restart")
        deadline = time.monotonic() + 3
        while not backend.connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        assert backend.connected()
        assert backend.operating_state().state.value in ("ENABLED", "PAUSED")
        assert loop.hold and loop.safety.state == "fault"
        s = node2.wait_for(lambda s: s["state"] == "PAUSED", 2, "the loop's pause")
        assert s["state"] == "PAUSED"  # the holding loop paused it (the REMS path's hold)
        assert backend.topic_status()["state_command"]["sent"] >= 1
    finally:
        th.stop()
        backend.close()
        if node2 is not None:
            node2.close()
        node.close()
    assert th.error is None
