"""Trackers over CRTK topics (docs/backends.md) against the real sim node over a real rosmaster.

``console.tracking.crtk.TrackerTopics`` is the project's ``Tracker`` (``console/tracking/base``)
fed by ``/atracsys/<marker>/measured_cp`` (PoseStamped). Checked here, end to end over ROS:
the drill and reference marker poses equal the simulator's ground truth (``sim_node``'s
``T_TRACKER_ROBOT``, ``T_ROBOT_REF``, ``T_EE_MARKER`` and the true tip on ``<ns>/sim/stats``)
in mm, also from a tracker speaking m; the wire quaternion is x, y, z, w and is converted
(reading it w-first would be a different rotation); marker names and the prefix are
configurable, and a name nobody publishes reads ``NEVER_SEEN`` with a NaN matrix, never
zeros; a units setting that does not fit is refused; a stopped publisher reads ``STALE`` and
a killed one invalid within ``stale_after_s`` (0.1 s), measured.

Without ROS the tests skip with the reason, and fail when ``CI`` is set (like test_ros.py).
"""

from __future__ import annotations

import gc
import os
import signal
import time

import numpy as np
import pytest
from ros_fixtures import Node, master_env

from console.robots import ros1

_ok, _why = ros1.available()
if not _ok:
    if os.environ.get("CI"):
        pytest.fail(f"ROS 1 is required in CI: {_why}", pytrace=False)
    pytest.skip(f"ROS 1 not importable: {_why}", allow_module_level=True)

STALE_S = 0.1
#: Allowed beyond stale_after_s for the verdict: this test's 1 ms polling and scheduling.
POLL_MARGIN_S = 0.02


@pytest.fixture(scope="module")
def rosmaster():
    """The process's real ``rosmaster`` on loopback (``ros_fixtures.master_env``)."""
    return master_env()


@pytest.fixture(scope="module", autouse=True)
def realtime():
    """As in test_ros.py: without ``gc.freeze`` a full collection of this test process pauses
    the rospy threads longer than ``stale_s`` and a fresh pose would read STALE."""
    from console.control.timing import configure_realtime, restore_realtime

    gc.collect()
    previous = configure_realtime(switch_interval_s=5e-4)
    yield
    restore_realtime(previous)


@pytest.fixture(scope="module")
def node(rosmaster):
    """The sim node with its tracker on the default topics (/atracsys/{drill,ref}, mm)."""
    n = Node(rosmaster, "/TRK/Research")
    yield n
    n.close()


def _tracker(**kw):
    from console.tracking.crtk import TrackerConfig, TrackerTopics

    return TrackerTopics(TrackerConfig(**kw))


def _wait_all(tr, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        poses = tr.poses()
        if all(p.ok for p in poses.values()):
            return poses
        time.sleep(0.005)
    pytest.fail(f"tracker poses not all valid: {tr.topic_status()}")


def _truth(node):
    """Ground truth: T_tracker_drill, T_tracker_ref (mm) and the true tip in the tracker
    frame, from the sim node's constants and its stats (the robot rests at home while
    DISABLED: R_robot_ee = I, checked on the same model in-process)."""
    from console.frames import apply, make_transform
    from console.robots.sim_node import T_EE_MARKER, T_ROBOT_REF, T_TRACKER_ROBOT, make_sim

    model = make_sim(seed=0)
    model.reset_hand()
    T_robot_ee = model.measured_cp().T
    np.testing.assert_allclose(T_robot_ee[:3, :3], np.eye(3), atol=1e-12)
    s = node.fresh_stats()
    assert s["state"] == "DISABLED"
    tip_robot = np.array(s["tip_robot_mm"])
    # The node's robot is where the model says (its flange = tip − T_ee_tip offset).
    np.testing.assert_allclose(tip_robot, model.tip_robot(), atol=1e-9)
    T_robot_ee = make_transform(np.eye(3), tip_robot - model.T_ee_tip[:3, 3])
    return (T_TRACKER_ROBOT @ T_robot_ee @ T_EE_MARKER, T_TRACKER_ROBOT @ T_ROBOT_REF,
            apply(T_TRACKER_ROBOT, tip_robot), model.T_ee_tip)


def test_drill_and_ref_match_ground_truth_in_mm(node):
    from console.frames import apply, invert_rigid
    from console.robots.rems import RATE_WINDOW_S
    from console.robots.sim_node import T_EE_MARKER
    from console.tracking.base import Tracker

    T_drill, T_ref, tip_tracker, T_ee_tip = _truth(node)
    tr = _tracker()
    try:
        assert isinstance(tr, Tracker)
        assert tr.markers() == ("drill", "ref")
        assert tr.stale_after_s == STALE_S
        assert tr.topic("drill") == "/atracsys/drill/measured_cp"
        poses = _wait_all(tr)
        for name, T in (("drill", T_drill), ("ref", T_ref)):
            p = poses[name]
            assert p.status == "OK" and p.valid and p.visible and p.name == name
            assert p.T_tracker_marker.shape == (4, 4)
            np.testing.assert_allclose(p.T_tracker_marker, T, atol=1e-6)  # mm
            assert 0 <= tr.now_s() - p.t_s <= STALE_S
            assert p.device_time_s is not None and abs(p.device_time_s - time.time()) < 5
        # The burr centre through the tracker chain lands on the simulator's true tip.
        p_tip = apply(poses["drill"].T_tracker_marker @ invert_rigid(T_EE_MARKER), T_ee_tip[:3, 3])
        np.testing.assert_allclose(p_tip, tip_tracker, atol=1e-6)
        # mm for real: the reference marker is 1.34 m from the camera.
        assert 1300 < np.linalg.norm(poses["ref"].T_tracker_marker[:3, 3]) < 1400
        tr.check_units()
        # The rate shown is what arrived over the last second (rems.RATE_WINDOW_S): the
        # messages this test counts over the same second, whatever pace a busy machine
        # allows the node; never above the node's 100 Hz.
        topic = "/atracsys/drill/measured_cp"
        c0, t0 = tr.topic_status()[topic]["count"], tr.now_s()
        time.sleep(RATE_WINDOW_S)
        st, t1 = tr.topic_status()[topic], tr.now_s()
        arrived_hz = (st["count"] - c0) / (t1 - t0)
        assert st["publishers"] == 1 and st["status"] == "OK" and not st["stale"]
        assert arrived_hz > 10.0 and st["rate_hz"] <= 105.0, (arrived_hz, st)
        assert abs(st["rate_hz"] - arrived_hz) <= 0.1 * arrived_hz + 3.0, (arrived_hz, st)
    finally:
        tr.close()
    assert tr.pose("drill").status == "DISCONNECTED" and not tr.pose("drill").ok


def test_wire_quaternion_is_xyzw_and_converted(node):
    """The raw message carries (x, y, z, w) of the true rotation; the tracker's matrix is
    that rotation; the same four numbers read w-first would be a different rotation."""
    from console.frames import matrix_to_quat, quat_to_matrix, rotation_angle_between

    r = ros1.ros()
    _, T_ref, _, _ = _truth(node)
    got = []
    sub = r.rospy.Subscriber("/atracsys/ref/measured_cp", r.geometry_msgs.PoseStamped,
                             got.append, queue_size=1)
    tr = _tracker()
    try:
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.005)
        assert got, "no raw message on /atracsys/ref/measured_cp"
        o = got[-1].pose.orientation
        wire = np.array([o.x, o.y, o.z, o.w])
        q = matrix_to_quat(T_ref[:3, :3])  # w-first
        expected = np.array([q[1], q[2], q[3], q[0]])
        assert min(np.abs(wire - expected).max(), np.abs(wire + expected).max()) < 1e-9
        # This rotation (tracker axes permuted) has all four components 0.5 in magnitude:
        # a swapped order is a different rotation, so the check is sensitive.
        assert np.all(np.abs(np.abs(wire) - 0.5) < 1e-9)
        R_if_wxyz = quat_to_matrix(wire)  # misreading (x, y, z, w) as (w, x, y, z)
        assert np.degrees(rotation_angle_between(R_if_wxyz, T_ref[:3, :3])) > 30
        p = _wait_all(tr)["ref"]
        np.testing.assert_allclose(p.T_tracker_marker[:3, :3], T_ref[:3, :3], atol=1e-9)
        # A known rotation, by hand: robot x is the camera's z, robot z is the camera's −y.
        np.testing.assert_allclose(p.T_tracker_marker[:3, 0], [0, 0, 1], atol=1e-9)
        np.testing.assert_allclose(p.T_tracker_marker[:3, 2], [0, -1, 0], atol=1e-9)
    finally:
        sub.unregister()
        tr.close()


def test_marker_names_configurable_wrong_name_never_seen(node):
    tr = _tracker(markers=("drill", "ref", "drll"))
    try:
        deadline = time.monotonic() + 10
        while not tr.pose("drill").ok and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.5)  # 50 tracker frames: "drll" still has none
        p = tr.pose("drll")
        assert tr.pose("drill").ok and tr.pose("ref").ok
        assert p.status == "NEVER_SEEN" and not p.valid and not p.ok and not p.visible
        assert p.t_s == 0 and np.isnan(p.T_tracker_marker).all()  # never zeros
        assert p.as_dict()["T_tracker_marker"] is None and p.as_dict()["t_s"] is None
        with pytest.raises(KeyError, match="drill, ref, drll"):
            tr.pose("tool")  # a name not configured is a configuration error
    finally:
        tr.close()


def test_si_tracker_converted_and_wrong_units_refused(node, rosmaster):
    """A second sim node whose tracker speaks m under its own prefix and marker names."""
    from console.robots.rems import UnitsError

    T_drill, T_ref, _, _ = _truth(node)
    si = Node(rosmaster, "/TRK/SI", "--tracker-units", "m", "--tracker-prefix", "/trk_si",
              "--markers", "tool", "anatomy")
    tr_m = _tracker(prefix="/trk_si", markers=("tool", "anatomy"), units="m")
    tr_mm = _tracker(prefix="/trk_si", markers=("tool", "anatomy"), units="mm")
    tr_default = _tracker(prefix="/trk_si")
    try:
        poses = _wait_all(tr_m)
        np.testing.assert_allclose(poses["tool"].T_tracker_marker, T_drill, atol=1e-6)
        np.testing.assert_allclose(poses["anatomy"].T_tracker_marker, T_ref, atol=1e-6)
        tr_m.check_units()
        wrong = _wait_all(tr_mm)
        np.testing.assert_allclose(wrong["anatomy"].T_tracker_marker[:3, 3], T_ref[:3, 3] / 1e3,
                                   atol=1e-9)
        with pytest.raises(UnitsError, match="units='m' would fit"):
            tr_mm.check_units()
        time.sleep(0.2)
        for name in ("drill", "ref"):  # the default names are not published there
            assert tr_default.pose(name).status == "NEVER_SEEN"
    finally:
        for t in (tr_m, tr_mm, tr_default):
            t.close()
        si.close()


def _time_to_invalid(tr, t_event: float, timeout_s: float = 2.0):
    """Poll every 1 ms from ``t_event``: (seconds from the event, seconds from the last
    sample's arrival, the first invalid poses)."""
    last = {m: tr.pose(m).t_s for m in tr.markers()}
    while time.monotonic() - t_event < timeout_s:
        poses = tr.poses()
        for m, p in poses.items():
            if p.ok:
                last[m] = p.t_s
        if not any(p.ok for p in poses.values()):
            now = time.monotonic()
            return now - t_event, now - max(last.values()), poses
        time.sleep(0.001)
    pytest.fail(f"poses still valid {timeout_s} s after the publisher stopped")


def test_stopped_and_killed_publisher_invalid_within_stale_budget(rosmaster):
    node = Node(rosmaster, "/TRK/Kill", "--tracker-prefix", "/trk_kill")
    tr = _tracker(prefix="/trk_kill")
    try:
        _wait_all(tr)
        # Stopped (SIGSTOP: the connection stays, no data): STALE by age alone.
        t0 = time.monotonic()
        node.proc.send_signal(signal.SIGSTOP)
        try:
            dt_stop, age_stop, poses = _time_to_invalid(tr, t0)
        finally:
            node.proc.send_signal(signal.SIGCONT)
        assert {p.status for p in poses.values()} == {"STALE"}, poses
        assert all(np.isnan(p.T_tracker_marker).all() for p in poses.values())
        assert age_stop <= STALE_S + POLL_MARGIN_S
        assert dt_stop <= STALE_S + POLL_MARGIN_S
        _wait_all(tr, 5.0)  # resumes: OK again (the safety layer decides about resuming)
        # Killed (SIGKILL): invalid (STALE, or DISCONNECTED once rospy drops the link).
        t0 = time.monotonic()
        node.kill()
        dt_kill, age_kill, poses = _time_to_invalid(tr, t0)
        assert {p.status for p in poses.values()} <= {"STALE", "DISCONNECTED"}, poses
        assert dt_kill <= STALE_S + POLL_MARGIN_S
        time.sleep(0.3)
        for p in tr.poses().values():  # stays invalid, never zeros or the last good value
            assert not p.ok and np.isnan(p.T_tracker_marker).all()
            assert p.status in ("STALE", "DISCONNECTED")
        print(f"\ntracker staleness: SIGSTOP → STALE after {dt_stop * 1e3:.1f} ms "
              f"(last sample {age_stop * 1e3:.1f} ms old); SIGKILL → "
              f"{sorted({p.status for p in poses.values()})} after {dt_kill * 1e3:.1f} ms "
              f"(last sample {age_kill * 1e3:.1f} ms old); stale_after_s = {STALE_S}")
    finally:
        tr.close()
        node.close()


def test_bad_samples_invalid_and_resent_frames_go_stale(rosmaster):
    """Fabricated messages over the wire (a publisher in this process): header stamp 0 →
    INVALID, a quaternion that is not unit or a NaN position → NOT_RIGID, and a republisher
    re-sending the same frame (same stamp) does not keep the pose fresh → STALE."""
    r = ros1.ros()
    gm = r.geometry_msgs
    pub = r.rospy.Publisher("/trk_fab/drill/measured_cp", gm.PoseStamped, queue_size=10)
    tr = _tracker(prefix="/trk_fab", markers=("drill",))
    topic = "/trk_fab/drill/measured_cp"

    def send(stamp, q=(0.0, 0.0, 0.0, 1.0), p=(0.0, 0.0, 1000.0)):
        n = tr.topic_status()[topic]["count"]
        m = gm.PoseStamped()
        m.header.stamp = stamp
        m.pose.position.x, m.pose.position.y, m.pose.position.z = p
        o = m.pose.orientation
        o.x, o.y, o.z, o.w = q
        pub.publish(m)
        deadline = time.monotonic() + 5
        while tr.topic_status()[topic]["count"] == n and time.monotonic() < deadline:
            time.sleep(0.001)
        assert tr.topic_status()[topic]["count"] == n + 1, "message not received"
        return tr.pose("drill")

    try:
        deadline = time.monotonic() + 5
        while pub.get_num_connections() < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert tr.pose("drill").status == "NEVER_SEEN"
        now = r.rospy.Time.now
        p = send(now())
        assert p.ok and p.T_tracker_marker[2, 3] == 1000.0
        p = send(r.rospy.Time(0))
        assert p.status == "INVALID" and np.isnan(p.T_tracker_marker).all()
        assert send(now(), q=(0.0, 0.0, 0.0, 0.5)).status == "NOT_RIGID"
        assert send(now(), p=(float("nan"), 0.0, 1000.0)).status == "NOT_RIGID"
        stamp = now()
        first = send(stamp)
        assert first.ok
        t_end = time.monotonic() + 3 * STALE_S
        while time.monotonic() < t_end:  # the same frame again and again, at ~50 Hz
            p = send(stamp)
            time.sleep(0.02)
        assert p.status == "STALE" and p.t_s == first.t_s
        assert tr.topic_status()[topic]["repeats"] >= 5
        assert send(now()).ok  # a new frame is fresh again
    finally:
        tr.close()
        pub.unregister()
