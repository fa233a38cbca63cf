"""``vfconsole run --backend rems`` end to end over real ROS 1 (docs/backends.md).

A real ``rosmaster`` on loopback, ``vfconsole sim-node`` as a subprocess, and ``vfconsole run
--backend rems --sim-ground-truth`` as a subprocess, driven through its REST API: the status
shows the backend's topics (age, rate), the robot's state follows the sim node's GUI enable,
the operator's enable makes the safety layer active, the virtual hand (``POST /api/hand``,
forwarded on ``<ns>/sim/control``) moves the burr and the fixture holds it off the anatomy,
drilling and metrics run, a killed sim node makes the console hold and latch a fault while
it keeps serving, and Ctrl-C exits 0. In-process: the calibration path (a stand-in store) has
no virtual hand (422); the start-up refusals (no calibration, no ROS) exit 2 with their
message. Without ROS the ROS tests skip with the reason (fail under ``CI``); the refusals
run everywhere.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from api_helpers import operator_client as _operator_client
from ros_fixtures import RATE_HZ, ROOT, Node, master_env, require_ros, robot_stalled
from test_calib_store import TOOL, _full_store, results  # noqa: F401  (a fixture)

from console.app.launch import ConsoleProcess, free_port
from console.cli import main
from console.rigs.calibration_file import NEEDS_CALIBRATION
from console.robots import ros1
from console.surface import SIM_GROUND_TRUTH_WARNING

LAB = "Bony Labyrinth"


@pytest.fixture(scope="module")
def rosmaster():
    """The process's real ``rosmaster`` on loopback (``ros_fixtures.master_env``)."""
    require_ros()
    return master_env()


@pytest.fixture(scope="module")
def phantom():
    from console.anatomy.phantom import make_phantom
    from console.anatomy.sdf import load_or_build

    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    return seg, fields


def _run_args(*extra: str) -> list[str]:
    return ["run", "--port", str(free_port()), "--api-port", str(free_port()),
            "--no-open-browser", *extra]


# ---------------------------------------------------------------------------- refusals
def test_rems_without_calibration_exits_2_with_the_message(capsys):
    assert main(_run_args("--backend", "rems")) == 2
    err = capsys.readouterr().err
    assert NEEDS_CALIBRATION in err and "--calibration FILE" in err
    assert "--sim-ground-truth" in err


def test_sim_ground_truth_and_calibration_are_rems_only(capsys):
    assert main(_run_args("--sim-ground-truth")) == 2
    assert "--backend rems" in capsys.readouterr().err
    assert main(_run_args("--backend", "rems", "--sim-ground-truth",
                          "--calibration", "x.json")) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_calibration_without_a_store_is_refused(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "console.calibration.store", None)  # not importable
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    assert main(_run_args("--backend", "rems", "--calibration", str(cal))) == 2
    err = capsys.readouterr().err
    assert "calibration store" in err and "cannot start" in err


def test_incomplete_or_foreign_calibration_is_refused(capsys, tmp_path):
    from console.calibration.store import CalibrationStore, Tool

    missing = tmp_path / "absent.json"
    assert main(_run_args("--backend", "rems", "--calibration", str(missing))) == 2
    assert "does not exist" in capsys.readouterr().err
    empty = tmp_path / "empty.json"
    CalibrationStore(empty, Tool("2 mm burr", 1.0)).save()
    assert main(_run_args("--backend", "rems", "--calibration", str(empty))) == 2
    err = capsys.readouterr().err
    assert "incomplete" in err and "no pivot" in err and "no gravity" in err
    # A file for another burr size than the console's --burr-radius (default 1.0 mm).
    other = tmp_path / "other.json"
    CalibrationStore(other, Tool("4 mm burr", 2.0)).save()
    assert main(_run_args("--backend", "rems", "--calibration", str(other))) == 2
    assert "other.json" in capsys.readouterr().err


def test_a_complete_calibration_gives_the_loop_its_chain(tmp_path, results):  # noqa: F811
    """A real store file (simulated pivot, hand-eye, gravity, registration; the store
    tests' ``results``): the loop's T_robot_image, p_ee_tip and load compensation are the
    calibration's, near the simulator's truth."""
    from console.frames import apply
    from console.rigs.calibration_file import load_rig_calibration

    res = results
    path = tmp_path / "setup.json"
    _full_store(path, res).save()
    T_robot_image, p_ee_tip, compensate, source = load_rig_calibration(
        str(path), TOOL.burr_radius_mm)
    robot, tr = res["robot"], res["tr"]
    assert source == f"calibration {path}"
    assert np.linalg.norm(p_ee_tip - robot.T_ee_tip[:3, 3]) <= 0.1
    p = robot.tip_robot()
    assert np.linalg.norm(apply(np.linalg.inv(T_robot_image), p)
                          - apply(tr.T_image_robot, p)) <= 0.2
    T = robot.measured_cp().T
    w = robot.ground_truth_load(T) + robot.sensor_bias()
    assert np.linalg.norm(compensate(T, w)[:3]) <= 0.1
    with pytest.raises(ValueError, match="burr|tool"):
        load_rig_calibration(str(path), TOOL.burr_radius_mm + 1.0)


def test_rems_without_ros_exits_2_with_the_install_hint(capsys, monkeypatch):
    monkeypatch.setattr(ros1, "available",
                        lambda: (False, f"{ros1.INSTALL_HINT}\n(import error: simulated)"))
    assert main(_run_args("--backend", "rems", "--sim-ground-truth")) == 2
    err = capsys.readouterr().err
    assert "apt-get install" in err and "python3-rospy" in err


def test_rems_without_ros_subprocess_exits_2(tmp_path):
    """The real command where ROS is absent (its folder replaced by an empty one)."""
    probe = subprocess.run([sys.executable, "-c", "import rospy"], capture_output=True)
    if probe.returncode == 0:
        pytest.skip("rospy is importable without the Debian folder: cannot hide ROS here")
    env = dict(os.environ, VFCONSOLE_ROS_PYTHONPATH=str(tmp_path))
    p = subprocess.run([sys.executable, "-m", "console.cli", *_run_args(
        "--backend", "rems", "--sim-ground-truth")], env=env, cwd=ROOT, capture_output=True,
        text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "ROS 1 is not importable" in p.stderr and "apt-get install" in p.stderr


# ---------------------------------------------------------------------------- over ROS
def _wait_status(proc: ConsoleProcess, pred, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    s = {}
    while time.monotonic() < deadline:
        s = proc.get("/api/status")
        if pred(s):
            return s
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}; status {s}\n{proc.output}")


def test_console_over_ros_end_to_end(rosmaster):
    ns = "/REMS/Console"
    node = Node(rosmaster, ns, command=("-m", "console.cli", "sim-node"))
    proc = ConsoleProcess(["--backend", "rems", "--sim-ground-truth", "--rate", str(RATE_HZ),
                           "--ns", ns], env=rosmaster, ready_timeout_s=90)
    try:
        proc.start()
        proc.take_control()  # the test commands through the API (docs/architecture.md)
        assert SIM_GROUND_TRUTH_WARNING in proc.output
        # Topics and loop follow the robot's 200 Hz; the robot is DISABLED (its GUI).
        # (Loose bounds: this machine may be shared; test_ros.py checks >= 95 % alone.)
        s = _wait_status(proc, lambda s: (s["loop"]["rate_hz"] or 0) > 0.7 * RATE_HZ
                         and all(s["backend_topics"][t]["rate_hz"] > 0.7 * RATE_HZ
                                 for t in ("measured_cp", "measured_cf")),
                         60, "topics at the robot's rate")  # (a slow spell of the host passes)
        assert s["backend"] == "rems" and s["running"]
        assert s["geometry"] == {"source": "sim-ground-truth",
                                 "known": True, "warning": SIM_GROUND_TRUTH_WARNING}
        bt = s["backend_topics"]
        assert bt["connected"] and bt["ns"] == ns and bt["units"] == "mm"
        for topic in ("measured_cp", "measured_cf"):
            assert bt[topic]["rate_hz"] > 0.7 * RATE_HZ and not bt[topic]["stale"]
            assert 0 <= bt[topic]["age_ms"] < 50
        assert s["robot_state"] == "DISABLED" and "GUI" in bt["enable_hint"]

        # The operator's enable alone does not command a DISABLED robot.
        proc.send("POST", "/api/enable")
        s = _wait_status(proc, lambda s: "GUI" in s["backend_topics"]["notice"], 10,
                         "the enable-in-its-GUI notice")
        assert s["hold"] and s["robot_state"] == "DISABLED"
        assert s["backend_topics"]["compliance/servo_cf"]["sent"] == 0
        assert "GUI" in s["backend_topics"]["notice"]
        proc.send("POST", "/api/disable")

        # The robot enabled in its GUI: the console sees it (and, holding, pauses it).
        node.control(gui="enable", reset_stats=True)
        _wait_status(proc, lambda s: s["robot_state"] in ("ENABLED", "PAUSED"), 30,
                     "the GUI enable")
        assert proc.send("POST", "/api/enable")[0] == 200
        s = _wait_status(proc, lambda s: s["safety"] == "active" and not s["hold"]
                         and s["robot_state"] == "ENABLED", 30, "safety active")
        assert proc.send("PUT", "/api/params", {"drill_on": True})[0] == 200

        # The virtual hand pulls the burr 20 mm down onto the labyrinth; the fixture holds.
        tip0 = np.array(s["tip_image_mm"])
        target = (tip0 + [0.0, 0.0, -20.0]).tolist()
        code, doc = proc.send("POST", "/api/hand", {"p_image_mm": target})
        assert code == 200, doc
        seconds = 4.0
        stalls = []  # windows a stall of the machine spoilt, by the robot's own clock
        for _ in range(3):
            sent0 = proc.get("/api/status")["backend_topics"]["compliance/servo_cf"]["sent"]
            node.control(reset_stats=True)
            time.sleep(seconds)
            stats = node.fresh_stats()  # (first: the console's count below spans its window)
            s = proc.get("/api/status")
            if s["fault"] is None or not robot_stalled([s["fault"]["message"]], stats):
                break
            # The robot's stream stopped past stale_s because the machine stopped the robot:
            # the console held and latched, as it must, and will not re-enable a robot it
            # lost (docs/backends.md). As the operator would: enable it in its GUI,
            # acknowledge, enable; measure again.
            stalls.append(s["fault"]["message"])
            print(f"\n{s['fault']['message']} (the sim node's longest tick gap "
                  f"{stats['node_max_gap_ms']:.0f} ms); acknowledged, measured again")
            proc.send("POST", "/api/disable")
            node.control(gui="enable")
            _wait_status(proc, lambda s: s["robot_state"] in ("ENABLED", "PAUSED")
                         and s["backend_topics"]["connected"], 30, "the GUI enable again")
            assert proc.send("POST", "/api/faults/ack")[0] == 200
            assert proc.send("POST", "/api/enable")[0] == 200
            _wait_status(proc, lambda s: s["safety"] == "active" and not s["hold"]
                         and s["robot_state"] == "ENABLED", 30, "safety active again")
        trial = proc.get("/api/trial")
        assert s["fault"] is None and set(s["fault_history"]) <= set(stalls), \
            (s["fault_history"], stalls)
        assert not s["hold"] and s["hand"]["target_image_mm"] == target
        tip = np.array(s["tip_image_mm"])
        assert tip0[2] - tip[2] > 5.0  # the hand moved it (the robot's admittance)
        assert s["nearest"]["name"] == LAB and 0.0 < s["nearest"]["distance_mm"] < 3.0
        assert trial["min_distance_mm"][LAB] > 0.0  # never reached the labyrinth
        assert trial["damage_mm3"][LAB] == 0.0 and trial["drilled_mm3"] > 1.0
        sent = s["backend_topics"]["compliance/servo_cf"]["sent"] - sent0
        published = stats["measured_cf_count"]  # the robot's samples over the window
        print(f"\nconsole over ROS: loop {s['loop']['rate_hz']:.1f} Hz (missed "
              f"{s['loop']['missed']} of {s['loop']['ticks']}), the robot published "
              f"{published} measured_cf in {seconds} s (its longest tick gap "
              f"{stats['node_max_gap_ms']:.1f} ms), servo_cf sent {sent}, at the node "
              f"{stats['servo_cf_count']} ({stats['servo_cf_rate_hz']:.1f} Hz), "
              f"measured_cf -> servo_cf latency p50 {stats['latency_ms_p50']:.2f} ms, "
              f"p99 {stats['latency_ms_p99']:.2f} ms")
        # One wrench per robot sample (the loop follows the robot's pace; a host that stalls
        # this VM slows the simulated robot, which is not the console's to keep), all of
        # them sent by the console (its count spans the node's window).
        assert published >= 0.25 * RATE_HZ * seconds, stats
        assert stats["servo_cf_count"] >= 0.9 * published - 5, stats
        assert sent >= stats["servo_cf_count"] - 2, (sent, stats)
        assert stats["latency_ms_p50"] < 1e3 / RATE_HZ  # under one robot period
        assert proc.send("POST", "/api/hand/reset")[0] == 200

        # The robot dies: the console holds and latches a fault, and keeps serving.
        t_kill = time.monotonic()
        node.kill()
        s = _wait_status(proc, lambda s: s["fault"] is not None and s["hold"], 10,
                         "the fault after the sim node died")
        detect_s = time.monotonic() - t_kill
        assert detect_s < 0.5, detect_s  # (stale_s 0.1 s + this polling)
        assert s["safety"] == "fault" and s["robot_state"] == "FAULT"
        time.sleep(0.5)
        s = proc.get("/api/status")
        assert s["running"] and s["fault"] is not None and s["hold"]
        assert not s["backend_topics"]["connected"]
        assert s["backend_topics"]["measured_cf"]["stale"]
    finally:
        code = proc.stop()
        node.close()
    assert code == 0, proc.output
    assert "vfconsole stopped." in proc.output


def test_calibrated_rems_has_no_virtual_hand(rosmaster, phantom, monkeypatch):
    """With a calibration (a stand-in for the store's file: the ground-truth chain) the
    console refuses the virtual hand (422, the UI hides the gizmo and the reset button) and
    shows no ground-truth warning."""
    from console.rigs import place_anatomy, start_point
    from console.robots.sim_node import make_sim
    from console.surface import Console, ConsoleOptions
    from console.ui import ConsoleUI, open_server

    seg, fields = phantom
    model = make_sim()
    T_robot_image = place_anatomy(model, start_point(seg))
    bias = model.sensor_bias()
    from console.rigs import calibration_file

    loaded = []

    def load(path, burr_radius_mm):
        loaded.append((path, burr_radius_mm))
        return (T_robot_image, model.T_ee_tip[:3, 3],
                lambda T, w: w - model.ground_truth_load(T) - bias, f"calibration {path}")

    monkeypatch.setattr(calibration_file, "load_rig_calibration", load)

    ns = "/REMS/Calibrated"
    node = Node(rosmaster, ns)
    console = None
    try:
        console = Console(seg, fields, ConsoleOptions(backend="rems", ns=ns, rate_hz=RATE_HZ,
                                                      calibration="setup.json"))
        assert not console.has_virtual_hand and loaded == [("setup.json", 1.0)]
        np.testing.assert_allclose(console.T_image_robot, np.linalg.inv(T_robot_image))
        client = _operator_client(console)
        r = client.post("/api/hand", json={"p_image_mm": [0.0, 0.0, 0.0]})
        assert r.status_code == 422 and "no virtual hand" in r.json()["detail"]
        assert client.post("/api/hand/reset").status_code == 200
        s = client.get("/api/status").json()
        assert s["geometry"] == {"source": "calibration setup.json", "known": True, "warning": None}
        assert s["backend_topics"]["connected"]
        server = open_server("127.0.0.1", 0)
        try:
            ui = ConsoleUI(server, console, meshes=False)
            assert not ui.panels.buttons["reset_hand"].visible
            assert not ui.scene.hand.visible
            ui.panels.refresh()
            assert "Robot link" in ui.panels.backend_md.content
            assert SIM_GROUND_TRUTH_WARNING not in ui.panels.banner.content
            gt = ui.panels._banner_html({"hold": True, "geometry": {
                "source": "sim-ground-truth", "warning": SIM_GROUND_TRUTH_WARNING}})
            assert SIM_GROUND_TRUTH_WARNING in gt  # the banner --sim-ground-truth shows
            ui.close()
        finally:
            server.stop()
    finally:
        if console is not None:
            console.stop()
        node.close()


def _markups(path, points, labels) -> str:
    doc = {"@schema": "markups-schema-v1.0.3.json#", "markups": [{
        "type": "Fiducial", "coordinateSystem": "LPS", "controlPoints": [
            {"id": str(i), "label": lab, "position": [float(v) for v in p],
             "positionStatus": "defined"}
            for i, (p, lab) in enumerate(zip(points, labels, strict=True))]}]}
    path.write_text(json.dumps(doc))
    return str(path)


#: How many aborted sweeps the calibration test retries (in the slowest spell seen, 4 in a row).
RETRIES = 8


def test_calibrate_on_the_rems_over_ros(rosmaster, phantom, tmp_path):
    """``--backend rems --calibrate`` against the sim node over a real rosmaster: the console
    starts without a calibration file (UNCALIBRATED: no distances, the fixture refused), the
    wizard runs on the robot's CRTK topics and the tracker's (``/atracsys/<marker>/
    measured_cp``): the gravity sweep and the hand-eye pose plan move the robot by
    ``move_cp`` over ROS, and the hand-eye recovers the sim node's ground truth; an
    incomplete set cannot be applied."""
    from console.calibration.errors import CalibrationError
    from console.calibration.wizard import (
        GravitySweepSettings,
        HandEyePlanSettings,
        MotionSettings,
        WizardSettings,
    )
    from console.robots import sim_node
    from console.surface import UNCALIBRATED_WARNING, CommandError, Console, ConsoleOptions
    from console.surface.calibration import default_points

    seg, fields = phantom
    stats = {s.name: s for s in seg.stats()}
    pts = default_points(stats, fields.names)
    fid = _markups(tmp_path / "pins.mrk.json", pts["pins"], pts["labels"])
    mark = _markups(tmp_path / "landmark.mrk.json", [pts["landmark"]], ["L1"])
    store = tmp_path / "setup.json"
    fast = WizardSettings(
        gravity=GravitySweepSettings(motion=MotionSettings(
            speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.06)),
        hand_eye=HandEyePlanSettings(motion=MotionSettings(
            speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.1)))
    ns = "/REMS/Calibrate"
    node = Node(rosmaster, ns, "--move-speed", "500")
    console = None
    try:
        console = Console(seg, fields, ConsoleOptions(
            backend="rems", ns=ns, rate_hz=RATE_HZ, calibration=str(store), calibrate=True,
            fiducials=fid, landmark=mark), sessions_dir=tmp_path, calibration_settings=fast)
        console.start()
        node.control(gui="enable", hand_target=None)  # hands off for the sweeps
        deadline = time.monotonic() + 10
        # Enabled in its GUI, then paused by the holding loop (no operator Enable).
        while console.loop.snapshot is None or console.loop.snapshot.state not in (
                "ENABLED", "PAUSED"):
            assert time.monotonic() < deadline, "the robot never read ENABLED"
            time.sleep(0.02)
        s = console.status()
        assert s["geometry"]["known"] is False
        assert s["geometry"]["warning"] == UNCALIBRATED_WARNING
        assert not console.params.current.vf_on
        with pytest.raises(CommandError, match="no calibration is applied"):
            console.update_params({"vf_on": True}, "test")
        snap = console.loop.snapshot
        assert np.all(np.isnan(snap.distances_mm)) and np.all(snap.f_c == 0.0)
        cal = console.calibration
        doc = cal.snapshot()
        assert doc["available"] and not doc["simulated"] and not doc["can_simulate"]
        assert doc["points"]["labels"] == pts["labels"]

        def collect(step: str, action: str) -> None:
            cal.action(action, "test")
            deadline = time.monotonic() + 180
            while cal.wizard[step].state.value in ("collecting", "idle") or \
                    cal.wizard[step].solving:
                assert time.monotonic() < deadline, cal.wizard[step].instruction
                cal.tick()
                time.sleep(1 / 30)

        def run(step: str) -> None:
            node.control(reset_stats=True)
            collect(step, "start")
            st = cal.wizard[step]
            # A sweep aborts at the first tick a stream is stale (the loop's safety layer,
            # docs/safety.md; a robot whose stream was lost reads DISABLED until it speaks
            # again): a host that stalls this VM for 0.1 s does that now and then, and in a
            # slow spell of the host (the sim node's own ticks 100+ ms apart) sweep after
            # sweep. The operator's answer is Retry once the condition has cleared; so is
            # ours, each abort printed with the robot's longest pause over its sweep.
            for _ in range(RETRIES):
                if not (st.state.value == "refused" and st.problems
                        and "sweep aborted: " in st.problems[-1]):
                    break
                gap_ms = node.fresh_stats()["node_max_gap_ms"]
                print(f"\n{step}: {st.problems[-1]} (the sim node's longest tick gap "
                      f"{gap_ms:.0f} ms); retried")
                node.control(reset_stats=True)
                deadline = time.monotonic() + 10
                while (console.loop.decision.conditions or console.loop.snapshot.state
                       not in ("ENABLED", "PAUSED")) and time.monotonic() < deadline:
                    time.sleep(0.02)
                if console.loop.decision.state == "fault":
                    console.acknowledge("test")
                collect(step, "retry")
            assert st.state.value == "review", (st.state, st.problems, st.quality)
            cal.action("accept", "test")

        run("gravity")
        run("hand_eye")
        he = cal.store.current("hand_eye").metrics
        X = np.array(he["T_ee_marker"])
        assert np.linalg.norm(X[:3, 3] - sim_node.T_EE_MARKER[:3, 3]) < 0.2
        Y = np.array(he["T_robot_tracker"])
        np.testing.assert_allclose(Y, np.linalg.inv(sim_node.T_TRACKER_ROBOT), atol=0.2)
        assert store.exists()
        assert cal.wizard.current.name == "pivot"   # by hand: Enable moves the robot
        assert "Press Enable" in cal.snapshot()["hand_hint"]
        with pytest.raises(CalibrationError, match="cannot apply"):
            cal.action("apply", "test")
        assert not console.loop.config.geometry_known
    finally:
        if console is not None:
            console.stop()
        node.close()


def test_calibrate_option_checks(capsys, tmp_path):
    assert main(_run_args("--backend", "rems", "--calibration", str(tmp_path / "x.json"),
                          "--calibrate")) == 2
    assert "--fiducials MARKUPS" in capsys.readouterr().err
    assert main(_run_args("--fiducials", "pins.mrk.json")) == 2
    assert "--backend rems --calibrate" in capsys.readouterr().err
    bad = tmp_path / "pins.mrk.json"
    bad.write_text("{")
    assert main(_run_args("--backend", "rems", "--calibration", str(tmp_path / "x.json"),
                          "--calibrate", "--fiducials", str(bad), "--landmark", str(bad))) == 2
    assert "pins.mrk.json" in capsys.readouterr().err
    mark = _markups(tmp_path / "l.mrk.json", [[0.0, 0.0, 0.0]], ["L1"])
    square = [[0, 0, 5.0], [40, 0, 5.0], [40, 30, 5.0], [0, 30, 5.0], [20, 10, 5.0]]
    planar = _markups(tmp_path / "planar.mrk.json", square, list("ABCDE"))
    assert main(_run_args("--backend", "rems", "--calibration", str(tmp_path / "x.json"),
                          "--calibrate", "--fiducials", planar, "--landmark", mark)) == 2
    err = capsys.readouterr().err
    assert "planar.mrk.json" in err and "planar" in err and "off the plane" in err
    three = _markups(tmp_path / "three.mrk.json", square[:3], list("ABC"))
    assert main(_run_args("--backend", "rems", "--calibration", str(tmp_path / "x.json"),
                          "--calibrate", "--fiducials", three, "--landmark", mark)) == 2
    assert "needs ≥ 4" in capsys.readouterr().err


def test_options_that_would_be_ignored_are_refused():
    from console.surface import ConsoleOptions

    with pytest.raises(ValueError, match="--tracker-prefix.*--backend rems --calibrate"):
        ConsoleOptions(tracker_prefix="/ndi")
    with pytest.raises(ValueError, match="--registration-frame applies"):
        ConsoleOptions(backend="rems", calibration="setup.json", registration_frame="ref")
    with pytest.raises(ValueError, match="two distinct names"):
        ConsoleOptions(backend="rems", calibration="setup.json", calibrate=True,
                       fiducials="p.mrk.json", landmark="l.mrk.json",
                       tracker_markers=("drill", "drill"))
    assert ConsoleOptions(registration_frame="ref").registration_frame == "ref"  # simulator


