"""The calibration wizard in the console (console/surface/calibration.py, the loop's
calibration motion, /api/calibration, the Calibration tab).

The loop is ticked by hand (no thread): each "UI tick" runs 33 loop ticks (33 ms of robot
time at 1 kHz) and then one ``Console.calibration.tick()``, as the console's UI thread does
at ≈30 Hz. The hand-driven steps use the Simulate action (the simulated user's code path).
The sweeps use faster motions than the console's defaults (speed 1, settle 50 ms) to keep
the test short; the thresholds are the console's. The solves run in the console's solver
process (its default): while a step solves, the UI ticks go on (the loop too) and poll it.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
import viser
from api_helpers import operator_client as _operator_client

from console.calibration.wizard import (
    GravitySweepSettings,
    HandEyePlanSettings,
    MotionSettings,
    WizardSettings,
)
from console.frames import apply, invert
from console.robots import kinematics as kin
from console.robots.base import OperatingState
from console.surface import Console

FAST = WizardSettings(
    gravity=GravitySweepSettings(motion=MotionSettings(
        speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.06)),
    hand_eye=HandEyePlanSettings(motion=MotionSettings(
        speed=1.0, speed_mm_s=500.0, settle_s=0.05, average_s=0.1)))
LOOP_TICKS_PER_UI = 33
LAB = "Bony Labyrinth"


def make_console(phantom, tmp_path):
    seg, fields = phantom
    c = Console(seg, fields, source="phantom", sessions_dir=tmp_path,
                calibration_settings=FAST)
    c.backend.reset_hand()
    c.backend.state_command("enable")
    for _ in range(5):
        c.loop.tick()
    return c


def ui_tick(c, n=1):
    worst = 0.0
    for _ in range(n):
        for _ in range(LOOP_TICKS_PER_UI):
            c.loop.tick()
        t0 = time.perf_counter()
        c.calibration.tick()
        worst = max(worst, time.perf_counter() - t0)
    return worst


def current(client):
    doc = client.get("/api/calibration").json()
    wiz = doc["wizard"]
    step = next((s for s in wiz["steps"] if s["name"] == wiz["current"]), None)
    return doc, step


def run_step(c, client, max_ui=3000, seen=None):
    """UI ticks until the current step stops collecting; (its view, worst tick s). While
    it solves (in the solver process) the UI ticks go on at a UI thread's pace; ``seen``
    collects the ``/api/calibration`` instruction then."""
    name = c.calibration.wizard.current.name
    worst = 0.0
    for _ in range(max_ui):
        worst = max(worst, ui_tick(c))
        step = c.calibration.wizard[name]
        if step.state.value != "collecting":
            return step, worst
        if step.solving:
            if seen is not None and not seen:
                doc, view = current(client)
                assert doc["solving"] and view["solving"]
                seen.append(view["instruction"])
            time.sleep(0.01)
    raise AssertionError(f"{name} still collecting: {step.instruction}")


def post(client, action, body=None, status=200):
    r = client.post(f"/api/calibration/{action}", json=body or {})
    assert r.status_code == status, r.text
    return r.json()


@pytest.fixture(scope="module")
def full(phantom, tmp_path_factory):
    c = make_console(phantom, tmp_path_factory.mktemp("cal"))
    client = _operator_client(c)
    log = {"worst_tick_s": {}, "solving": {}}
    doc, step = current(client)
    assert doc["available"] and doc["simulated"] and not doc["fixture_allowed"]
    assert step["name"] == "gravity" and step["state"] == "idle"
    # Accept of a step that has no result: refused.
    r = client.post("/api/calibration/accept")
    assert r.status_code == 422 and "cannot accept" in r.json()["detail"]
    for name in ("gravity", "hand_eye"):
        post(client, "start")
        ui_tick(c)
        assert c.loop.calibration_motion  # entered on the operator's Start
        assert c.loop.snapshot.hold  # no fixture acts during the sweep
        seen = []
        s, worst = run_step(c, client, seen=seen)
        assert seen and "solving…" in seen[0], seen  # solved in the process, polled
        log["solving"][name] = seen[0]
        log["worst_tick_s"][name] = worst
        assert s.state.value == "review", s.problems
        log[name] = dict(s.quality)
        post(client, "accept")
        for _ in range(300):  # the robot returns home, then the mode ends
            ui_tick(c)
            if not c.loop.calibration_motion:
                break
        assert not c.loop.calibration_motion
    # Pivot: a few simulated seconds, Finish: too few poses -> failed; Accept refused (422).
    post(client, "simulate")
    ui_tick(c, 15)
    post(client, "finish")
    for _ in range(3000):  # the solve runs in the solver process
        if not c.calibration.wizard.current.solving:
            break
        ui_tick(c)
        time.sleep(0.01)
    doc, step = current(client)
    assert step["state"] == "failed" and not step["quality"]["n_poses"]["ok"]
    r = client.post("/api/calibration/accept")
    assert r.status_code == 422 and "n_poses" in r.json()["detail"]
    assert c.calibration.store.current("pivot") is None
    post(client, "retry")
    post(client, "simulate")
    s, _ = run_step(c, client)
    assert s.state.value == "review", s.problems
    log["pivot"] = dict(s.quality)
    post(client, "accept")
    for name in ("registration", "verification"):
        post(client, "simulate")  # starts the step and plays the hand
        s, _ = run_step(c, client)
        assert s.state.value == "review", s.problems
        log[name] = dict(s.quality)
        post(client, "accept")
    doc = client.get("/api/calibration").json()
    assert doc["fixture_allowed"] and doc["wizard"]["complete"] and doc["can_apply"]
    n_events = len(c.loop.events)
    post(client, "apply")
    c.loop.tick()
    return c, client, log, n_events


def _err(T_est, T_true):
    d = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    R = T_est[:3, :3].T @ T_true[:3, :3]
    return d, math.degrees(math.acos(min(1.0, (np.trace(R) - 1) / 2)))


def test_wizard_in_console_recovers_ground_truth(full):
    c, client, log, _ = full
    cal = c.calibration
    cs = cal.wizard.calibration_set()
    tr = cal.tracker
    tip = float(np.linalg.norm(cs.p_marker_tip - tr.p_marker_tip))
    x_mm, x_deg = _err(cs.T_ee_marker, tr.T_ee_marker)
    p_ee = float(np.linalg.norm(cs.p_ee_tip - c.backend.T_ee_tip[:3, 3]))
    T_true = invert(c.rig.T_robot_image)
    T_cal = cs.T_image_robot()
    tre = {}
    for name, p_img in cal.points["targets"].items():
        p_robot = apply(c.rig.T_robot_image, p_img)
        tre[name] = float(np.linalg.norm(apply(T_cal, p_robot) - p_img))
    model = cs.gravity_model
    rng = np.random.default_rng(3)
    errs = []
    for r, t in zip(rng.uniform(-0.55, 0.55, 20), rng.uniform(-0.45, 0.45, 20), strict=True):
        T_ee = kin.forward(np.array([0.0, 0.0, 0.0, r, t]), c.backend.config.geometry)
        truth = c.backend.ground_truth_load(T_ee) + c.backend.sensor_bias()
        errs.append(model.predict(T_ee)[:3] - truth[:3])
    g_rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    print(f"\nconsole wizard: tip {tip:.4f} mm; hand-eye {x_mm:.4f} mm / {x_deg:.4f}°; "
          f"p_ee_tip {p_ee:.4f} mm; TRE {tre}; gravity vs truth {g_rms:.4f} N, held-out "
          f"{log['gravity']['heldout_rms_force_n'].value:.4f} N; worst UI tick (s) "
          f"{log['worst_tick_s']}")
    assert tip <= 0.05 and x_mm <= 0.2 and x_deg <= 0.1 and p_ee <= 0.1
    assert max(tre.values()) <= 0.3, tre
    assert all(log["registration"][f"tre_mm[{n}]"].value <= 0.3 for n in tre)
    assert log["gravity"]["heldout_rms_force_n"].value <= 0.05 and g_rms <= 0.05
    assert _err(T_cal, T_true)[0] <= 0.3


def test_applied_calibration_is_in_the_loop_and_recorded(full):
    c, client, _, n_events = full
    cs = c.calibration.wizard.calibration_set()
    cfg = c.loop.config
    assert np.allclose(cfg.T_image_robot, cs.T_image_robot())
    assert np.allclose(cfg.p_ee_tip, cs.p_ee_tip)
    assert cfg.gravity.__qualname__ == "GravityModel.compensate"
    ev = [e for e in c.loop.events[n_events:] if e.kind == "calibration_applied"]
    assert len(ev) == 1 and ev[0].new["ids"]["registration"] == cs.registration.id
    assert np.allclose(ev[0].new["T_image_robot"], cs.T_image_robot())
    doc = client.get("/api/calibration").json()
    assert doc["applied"] and doc["calibration_in_force"]["missing"] == []
    assert client.get("/api/status").json()["calibration"]["applied"]


def test_fixture_holds_off_the_anatomy_with_the_calibrated_geometry(full):
    c, _, _, _ = full
    k = c.fields.names.index(LAB)
    lo, hi = (np.array(v) for v in c.stats[LAB].bbox_mm)
    above = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 4.0])
    geom = c.backend.config.geometry  # (simulation: put the burr 4 mm above the labyrinth)
    c.backend.teleport(kin.inverse_tip(apply(c.rig.T_robot_image, above), 0.0, 0.0, geom))
    c.reset_hand()
    c.loop.tick()
    c.enable()
    c.set_hand_image(above - [0.0, 0.0, 7.0])  # a hand pulling 3 mm into the labyrinth
    T_true = invert(c.rig.T_robot_image)
    r = c.params.current.burr_radius_mm
    worst_err, true_min = 0.0, np.inf
    for i in range(8000):
        snap = c.loop.tick()
        if i % 50 == 0 and i:
            assert not snap.hold, (snap.safety, snap.conditions)
            p_true = apply(T_true, c.backend.tip_robot())
            d_true = float(c.fields.query(p_true, r).distance_mm[k])
            worst_err = max(worst_err, abs(float(snap.distances_mm[k]) - d_true))
            true_min = min(true_min, d_true)
    c.disable()
    c.reset_hand()
    for _ in range(5):
        c.loop.tick()
    tau0 = c.params.current.fixture[k].tau0_mm
    print(f"\nfixture with the calibrated geometry: true min distance {true_min:.3f} mm "
          f"(tau0 {tau0}), |loop - truth| ≤ {worst_err:.4f} mm")
    assert worst_err <= 0.3 and true_min > 0.0 and true_min >= tau0 - 0.5


def _sweeping(phantom, tmp_path):
    """A console whose operator (an API client in control) has started the gravity sweep,
    the robot moving: (console, client)."""
    c = make_console(phantom, tmp_path)
    client = _operator_client(c)
    post(client, "start")
    for _ in range(100):
        ui_tick(c)
        if c.backend.operating_state().is_busy:
            break
    assert c.backend.operating_state().is_busy and c.loop.calibration_motion
    return c, client


def test_estop_during_a_sweep_stops_the_robot_and_aborts_it(phantom, tmp_path):
    c, client = _sweeping(phantom, tmp_path)
    q_before = c.backend.measured_js().position.copy()
    c.estop("api")
    c.loop.tick()  # the very next tick stops the robot
    st = c.backend.operating_state()
    assert not st.is_busy and st.state is OperatingState.PAUSED
    assert not c.loop.calibration_motion and "estop" in c.loop.calibration_motion_aborted
    for _ in range(50):
        c.loop.tick()
    q_after = c.backend.measured_js().position
    assert np.abs(q_after - q_before).max() < 0.05  # it stopped where it was
    ui_tick(c)
    doc, step = current(client)
    assert step["name"] == "gravity" and step["state"] == "refused"
    assert any("estop" in p for p in step["problems"]), step["problems"]
    assert any(e.kind == "calibration_motion" and "aborted" in e.message
               for e in c.loop.events)
    # While the e-stop is engaged, Start of a sweep is refused; accept too.
    assert client.post("/api/calibration/retry").status_code == 422
    assert client.post("/api/calibration/accept").status_code == 422


@pytest.mark.parametrize("change", ["taken", "released"])
def test_a_change_of_holder_stops_a_sweep(phantom, tmp_path, change):
    """Nobody inherits a moving robot: a sweep the holder started stops at the next tick when
    another client takes control (or the holder releases it): the robot is paused where it
    was, calibration motion ends and the step is refused saying why."""
    from fastapi.testclient import TestClient

    c, client = _sweeping(phantom, tmp_path)
    if change == "taken":
        other = TestClient(client.app, headers={"Content-Type": "application/json",
                                                "X-Client-Id": "second"})
        r = other.post("/api/control/take", json={"confirm": True})
    else:
        r = client.post("/api/control/release")
    assert r.status_code == 200, r.text
    q_before = c.backend.measured_js().position.copy()
    c.loop.tick()
    c.loop.tick()
    st = c.backend.operating_state()
    assert not c.loop.calibration_motion
    assert not st.is_busy and st.state is OperatingState.PAUSED
    for _ in range(50):
        c.loop.tick()
    assert np.abs(c.backend.measured_js().position - q_before).max() < 0.05
    ui_tick(c)
    step = c.calibration.wizard.current
    assert step.name == "gravity" and step.state.value == "refused"
    assert any("control changed" in m for m in c.calibration.messages)


def test_retry_settings_are_checked_before_the_step_runs(phantom, tmp_path):
    """POST /api/calibration/retry's settings: a wrong kind or an absurd count is refused
    with 422 naming the setting (it used to pass, and the step then raised on the UI thread,
    which stops the console); a valid change, nested too, is applied and the step runs."""
    c = make_console(phantom, tmp_path)
    client = _operator_client(c)
    post(client, "start")
    post(client, "refuse", {"reason": "test"})
    for settings, match in (({"n_roll": 2.5}, "gravity settings.n_roll: 2.5"),
                            ({"n_roll": 10 ** 12}, "gravity settings.n_roll"),
                            ({"n_roll": True}, "gravity settings.n_roll"),
                            ({"roll_range_rad": [0.5, -0.5]}, "roll_range_rad.*ascending"),
                            ({"motion": {"speed_mm_s": "fast"}}, "motion.speed_mm_s"),
                            ({"motion": 3}, "gravity settings.motion: expected an object"),
                            ({"fit": {"degrees": [2.5]}}, "fit.degrees"),
                            ({"wobble": 1}, "wobble: no such setting"),
                            ([1, 2], "settings: .*expected an object")):
        r = client.post("/api/calibration/retry", json={"settings": settings})
        assert r.status_code == 422 and re.search(match, r.json()["detail"]), (settings, r.text)
        ui_tick(c, 3)  # the console keeps running
    assert c.calibration.wizard.current.settings.n_roll == 6
    post(client, "retry", {"settings": {"n_roll": 4, "motion": {"speed_mm_s": 15.0}}})
    step = c.calibration.wizard.current
    assert step.settings.n_roll == 4 and step.settings.motion.speed_mm_s == 15.0
    for _ in range(100):
        ui_tick(c)
        if c.backend.operating_state().is_busy:
            break
    assert c.loop.calibration_motion and c.backend.operating_state().is_busy


def test_enable_during_a_sweep_aborts_it(phantom, tmp_path):
    c = make_console(phantom, tmp_path)
    c.calibration.action("start")
    ui_tick(c, 10)
    assert c.loop.calibration_motion
    c.loop.operator_enable = True  # the operator's hands on the drill
    c.loop.tick()
    assert not c.loop.calibration_motion and not c.backend.operating_state().is_busy
    ui_tick(c)
    assert c.calibration.wizard.current.state.value == "refused"


def test_simulate_refused_for_a_robot_step_and_unknown_action(phantom, tmp_path):
    c = make_console(phantom, tmp_path)
    client = _operator_client(c)
    r = client.post("/api/calibration/simulate")
    assert r.status_code == 422 and "not performed by a hand" in r.json()["detail"]
    assert client.post("/api/calibration/explode").status_code == 404
    r = client.post("/api/calibration/apply")
    assert r.status_code == 422 and "not complete" in r.json()["detail"]


def test_tab_builds_and_shows_the_step(phantom, tmp_path):
    from console.ui import ConsoleUI, open_server
    from console.ui.calibration_tab import CALIBRATION_LABELS

    c = make_console(phantom, tmp_path)
    srv = open_server("127.0.0.1", 0)
    try:
        ui = ConsoleUI(srv, c, meshes=False)
        tab = ui.panels.calibration_tab
        ui.refresh_panels()
        assert "Gravity sweep" in tab.header_md.content
        assert "press Start" in tab.instruction_md.content
        assert set(tab.buttons) >= {"start", "accept", "refuse", "retry", "finish", "undo",
                                    "restart", "simulate", "apply"}
        assert tab.buttons["simulate"].label == CALIBRATION_LABELS["simulate"]
        assert "SIMULATION" in tab.buttons["simulate"].label
        assert not tab.buttons["start"].disabled and tab.buttons["apply"].disabled
        assert "Fixture allowed:** no" in tab.fixture_md.content
        def click_start():
            for cb in list(tab.buttons["start"]._impl.update_cb):
                cb(viser.GuiEvent(client=None, client_id=1, target=tab.buttons["start"]))

        # A page that does not hold control when its click is handled is refused (the click
        # was accepted on arrival; control changed before it ran).
        click_start()
        assert not c.loop.calibration_motion and c.calibration.wizard.current.state.value \
            == "idle"
        assert "nobody holds control" in tab.messages[-1]
        assert c.operator.take(ui.panels.control.client_of(1), True)
        click_start()
        for _ in range(20):
            for _ in range(LOOP_TICKS_PER_UI):
                c.loop.tick()
            ui.update()
        ui.refresh_panels()
        assert "collecting" in tab.header_md.content and "calibration motion" in \
            tab.header_md.content
        assert tab.progress.value >= 0.0 and "poses" in tab.counts_md.content
        ui.close()
    finally:
        srv.stop()


def test_a_recording_carries_the_calibration_in_force(full, tmp_path):
    """meta.json of a session started after Apply names each result in force with its
    metrics, and the transforms the loop uses."""
    from console.session import load_session
    from console.surface.recording import LiveSessions

    c, _, _, _ = full
    live = LiveSessions(c, tmp_path / "sessions")
    live.start("after-calibration")
    for _ in range(5):
        c.loop.tick()
    live.stop()
    cal = load_session(live.last_folder).meta["calibration"]
    assert set(cal["in_force"]) == {"pivot", "hand_eye", "registration", "gravity"}
    assert cal["in_force"]["pivot"]["metrics"]["rms_3d_mm"] >= 0.0
    assert cal["applied"]["ids"]["pivot"] == cal["in_force"]["pivot"]["id"]
    np.testing.assert_allclose(cal["T_image_robot"], c.loop.config.T_image_robot)


def test_registration_to_the_reference_marker_is_followed_live(full):
    """(Last in this module: it re-registers the shared console.) Registration redone in the
    anatomy's reference-marker frame and applied: the loop follows the marker every tick —
    the burr's image position stays right when the anatomy holder moves 5 mm against the
    robot (patient motion) — and a frozen tracker makes it hold and latch
    ``tracker_invalid`` within the 0.1 s staleness limit plus two ticks (docs/safety.md)."""
    import dataclasses

    c, client, _, _ = full
    cal = c.calibration
    wiz = cal.wizard
    cal.action("restart", "test", step="registration")
    reg = wiz["registration"]
    reg.settings = dataclasses.replace(reg.settings, frame="ref")  # --registration-frame ref
    for _step in ("registration", "verification"):
        post(client, "simulate")
        s, _ = run_step(c, client)
        assert s.state.value == "review", s.problems
        post(client, "accept")
    assert cal.store.current("registration").info["frame"] == "ref"
    post(client, "apply")
    c.loop.tick()
    assert c.loop.config.reference is not None and c.loop.config.reference.marker == "ref"
    tr = cal.tracker

    def image_error() -> float:
        for _ in range(40):  # a few tracker frames
            snap = c.loop.tick()
        truth = apply(tr.T_image_robot, c.backend.tip_robot())
        return float(np.linalg.norm(snap.p_image_tip - truth))

    assert image_error() <= 0.3
    before = c.loop.snapshot.p_image_tip.copy()
    home = tr.T_robot_ref
    for k in range(1, 16):  # the holder creeps 1.5 mm (0.1 mm per tracker frame or so)
        moved = home.copy()
        moved[:3, 3] += [0.1 * k, 0.0, 0.0]
        tr.move_reference(moved)
        assert image_error() <= 0.3  # the fixture moves with the anatomy
    assert 1.2 < np.linalg.norm(c.loop.snapshot.p_image_tip - before) < 1.8
    # A 3 mm jump cannot be the anatomy: not followed, the loop holds (idle: not ready).
    jump = moved.copy()
    jump[:3, 3] += [3.0, 0.0, 0.0]
    tr.move_reference(jump)
    for _ in range(40):
        snap = c.loop.tick()
    assert snap.hold and "tracker_invalid" in snap.conditions
    assert np.all(np.isnan(snap.p_image_tip))
    geo = c.status()["geometry"]
    assert geo["known"] is False and "jumped" in geo["reference_problem"]
    tr.move_reference(moved)  # back where it was: followed again
    assert image_error() <= 0.3
    # The tracker stops delivering while the operator is enabled: hold and latch.
    c.reset_hand()
    c.loop.tick()
    c.enable()
    for _ in range(10):  # the loop resumes the robot it had paused
        c.loop.tick()
    assert not c.loop.tick().hold, c.loop.snapshot.conditions
    tr.set_frozen(True)
    n = 0
    while not c.loop.snapshot.hold:
        c.loop.tick()
        n += 1
        assert n < 200
    assert n * c.loop.dt <= tr.stale_after_s + 0.002 + 2 * c.loop.dt + 1 / 60
    assert c.loop.decision.fault.code == "tracker_invalid"
    assert "reference marker" in c.loop.decision.fault.message
    tr.set_frozen(False)
    c.disable()


