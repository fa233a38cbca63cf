"""The viser scene and panels (console/ui) on the embedded phantom, without a browser.

The loop runs without its thread: ``console.loop.tick()`` makes the snapshots. A browser's
change of an input is reproduced as viser delivers it (``_gui_api._handle_gui_updates``):
the handle's value is set, then its callbacks run with the client in the event.
"""

from __future__ import annotations

import dataclasses
import socket

import numpy as np
import pytest
import viser

from console.control.params import ParamEvent
from console.surface import Console
from console.ui import FULL_DETAIL, LIGHT_DETAIL, TAB_NAMES, ConsoleUI, PortInUseError, open_server
from console.ui import scene as scene_mod


@pytest.fixture()
def console(phantom):
    seg, fields = phantom
    c = Console(seg, fields)
    c.loop.tick()
    return c


@pytest.fixture()
def server():
    srv = open_server("127.0.0.1", 0)
    yield srv
    srv.stop()


@pytest.fixture()
def ui(server, console):
    u = ConsoleUI(server, console)
    console.operator.take(u.panels.control.client_of(1), confirm=True)  # page 1 commands
    yield u
    u.close()


class FakeClient:
    """Stands in for the browser tab that made a change (records notifications); page 1
    holds control in the ``ui`` fixture, other ids are observers."""

    def __init__(self, client_id: int = 1) -> None:
        self.client_id = client_id
        self.notifications: list[tuple[str, str]] = []

    def add_notification(self, title, body, **kw):
        self.notifications.append((title, body))


def client_set(handle, value, client=None):
    """Apply a browser's change to a GUI input as viser does (value, then callbacks)."""
    client = client or FakeClient()
    handle._impl.value = type(handle._impl.value)(value)
    handle._impl.update_timestamp = 1e12  # "just now" (a browser edit, not stale)
    for cb in list(handle._impl.update_cb):
        cb(viser.GuiEvent(client=client, client_id=client.client_id, target=handle))
    return client


def click(button, client=None):
    client = client or FakeClient()
    for cb in list(button._impl.update_cb):
        cb(viser.GuiEvent(client=client, client_id=client.client_id, target=button))
    return client


def ui_events(console, via="page"):
    """Parameter events whose source is ``via`` (``page 1 ?``: the page; ``api``: a
    caller that passed the word)."""
    return [e for e in console.loop.events if isinstance(e, ParamEvent)
            and e.source.split()[0] == via]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------- server
def test_busy_port_is_refused_not_moved():
    first = open_server("127.0.0.1", free_port())
    try:
        port = first.get_port()
        with pytest.raises(PortInUseError, match=f"port {port} is in use.*--port"):
            open_server("127.0.0.1", port)
        assert issubclass(PortInUseError, OSError)
    finally:
        first.stop()


# ---------------------------------------------------------------------- scene
def test_every_critical_anatomy_is_a_mesh_in_image_mm(ui, console):
    assert set(ui.scene.anatomy) == set(console.fields.names)
    spacing = float(np.max(console.seg.spacing_mm))
    for name, handle in ui.scene.anatomy.items():
        assert handle.name == f"/anatomy/{name}"
        v = handle.vertices
        assert v.shape[0] > 100 and handle.faces.shape[0] > 100
        lo, hi = (np.asarray(b) for b in console.stats[name].bbox_mm)
        assert np.all(v.min(axis=0) >= lo - spacing) and np.all(v.max(axis=0) <= hi + spacing)
        seg_color = next(s.color for s in console.seg.segments if s.name == name)
        assert handle.color == scene_mod._rgb255(seg_color)
    # Drillable bone: chunks, semi-transparent, below /anatomy/bone.
    assert ui.scene.bone
    for key, h in ui.scene.bone.items():
        assert h.name == f"/anatomy/bone/{key[0]}_{key[1]}_{key[2]}"
        assert h.opacity == pytest.approx(scene_mod.BONE_OPACITY)
    assert not ui.scene.damage


def test_drill_pose_in_the_scene_tree(ui, console):
    ui.update()
    snap = console.snapshot
    assert np.allclose(ui.scene.robot.position, console.T_image_robot[:3, 3])
    assert np.allclose(ui.scene.ee.position, snap.T_robot_ee[:3, 3])
    assert np.allclose(ui.scene.burr.position, console.loop.config.p_ee_tip)
    # The burr in the image frame is where the loop says the tip is.
    T = console.T_image_robot @ snap.T_robot_ee
    tip = T[:3, :3] @ ui.scene.burr.position + T[:3, 3]
    assert np.allclose(tip, snap.p_image_tip, atol=1e-6)
    # Live burr radius.
    console.update_params({"burr_radius_mm": 1.5}, "api")
    console.loop.tick()
    ui.update()
    assert ui.scene.burr.radius == pytest.approx(1.5)


def test_updates_sent_counts_new_snapshots_only(ui, console):
    n = ui.updates_sent
    assert ui.update() is True
    assert ui.update() is False  # same tick: nothing sent
    console.loop.tick()
    assert ui.update() is True
    assert ui.updates_sent == n + 2


def _snap_with_forces(console, f_hand, f_sdf, f_c):
    return dataclasses.replace(console.snapshot, tick=console.snapshot.tick + 1000,
                               f_hand=np.asarray(f_hand, float), f_sdf=np.asarray(f_sdf, float),
                               f_c=np.asarray(f_c, float))


def test_force_arrows_scaled_in_image_frame_and_hidden_when_invalid(ui, console):
    snap = _snap_with_forces(console, [0, 0, -3.0], [0, 0, 1.0], [0.5, 0, 0])
    ui.scene.update(snap)
    arrows = ui.scene.arrows
    assert all(a.visible for a in arrows.values())
    R = console.T_image_robot[:3, :3]
    p = arrows["hand"].points[0]
    f = R @ snap.f_hand
    start = snap.p_image_tip + console.params.current.burr_radius_mm * f / np.linalg.norm(f)
    assert np.allclose(p[0], start, atol=1e-4)  # from the burr's surface
    assert np.allclose(p[1], start + scene_mod.FORCE_SCALE_MM_PER_N * f, atol=1e-4)
    # F_C equal to F_SDF (the usual case with the fixture pushing): drawn beside it, parallel,
    # as long, never on top of it (one colour would hide the other).
    ui.scene.update(dataclasses.replace(_snap_with_forces(console, [0, 0, -3.0], [0.3, 0, 1.0],
                                                          [0.3, 0, 1.0]), tick=snap.tick + 1))
    fix, comp = arrows["fixture"].points[0], arrows["compliance"].points[0]
    assert np.allclose(comp[1] - comp[0], fix[1] - fix[0], atol=1e-5)
    gap = comp[0] - fix[0]
    assert abs(gap @ (fix[1] - fix[0])) < 1e-4  # sideways, not along the push
    assert np.linalg.norm(gap) >= 2 * scene_mod.ARROW_HEAD_RADIUS_MM - 1e-4
    # An invalid tick (NaN): no arrow at all, never a zero-length one.
    nan = [np.nan] * 3
    ui.scene.update(dataclasses.replace(_snap_with_forces(console, nan, nan, [0, 0, 0]),
                                        tick=snap.tick + 2))
    assert not any(a.visible for a in arrows.values())


def _near(console, distances, far=None, tick_offset=2000):
    s = console.snapshot
    A = len(console.fields.names)
    dirs = np.tile([0.0, 0.0, 1.0], (A, 1))
    return dataclasses.replace(s, tick=s.tick + tick_offset,
                               distances_mm=np.asarray(distances, float),
                               directions_image=dirs,
                               far=np.zeros(A, bool) if far is None else np.asarray(far),
                               nearest=console.fields.names[int(np.argmin(distances))])


def test_proximity_lines_coloured_by_zone(ui, console):
    r = console.params.current.burr_radius_mm
    tau0 = console.params.current.fixture[0].tau0_mm  # 1.0 (dental stone)
    tauf = console.params.current.fixture[0].tauf_mm  # 4.0
    # Inside τ0: red, ending on the anatomy's surface (p − (d + r) n).
    snap = _near(console, [0.5 * tau0, 20.0, 20.0])
    ui.scene.update(snap)
    lines = ui.scene.lines
    assert lines.visible and lines.points.shape == (1, 2, 3)
    assert tuple(lines.colors[0, 0]) == scene_mod.ZONE_RED
    end = snap.p_image_tip - (0.5 * tau0 + r) * np.array([0, 0, 1.0])
    assert np.allclose(lines.points[0, 1], end, atol=1e-4)
    assert ui.scene.label.visible and "Bony Labyrinth: 0.5 mm" in ui.scene.label.text
    # Between τ0 and τf: amber; two anatomies in range → two lines.
    ui.scene.update(_near(console, [(tau0 + tauf) / 2, 0.5 * tau0, 20.0], tick_offset=2001))
    cols = [tuple(c) for c in lines.colors[:, 0]]
    assert lines.points.shape[0] == 2 and cols == [scene_mod.ZONE_AMBER, scene_mod.ZONE_RED]
    # Beyond τf, or beyond the field (a lower bound): no line.
    ui.scene.update(_near(console, [tauf + 0.1, 2.0, 30.0], far=[False, True, True],
                          tick_offset=2002))
    assert not lines.visible


# ---------------------------------------------------------------------- panels
def _slider(ui, anatomy, field):
    return ui.panels.inputs[("anatomies", anatomy, field)]


def test_api_change_moves_slider_without_a_ui_request(ui, console):
    ui.refresh_panels()
    console.update_params({"anatomies": {"Bony Labyrinth": {"tau0_mm": 2.0}}}, "api")
    console.update_params({"vf_on": False}, "api")
    console.loop.tick()
    ui.refresh_panels()
    assert _slider(ui, "Bony Labyrinth", "tau0_mm").value == pytest.approx(2.0)
    assert ui.panels.inputs[("vf_on",)].value is False
    console.loop.tick()
    assert ui_events(console) == []
    assert len(ui_events(console, "api")) == 2


def test_slider_change_is_one_ui_request(ui, console):
    client_set(_slider(ui, "Facial Nerve", "tauf_mm"), 5.0)
    console.loop.tick()
    events = ui_events(console)
    assert [e.name for e in events] == ["fixture"]
    k = console.fields.names.index("Facial Nerve")
    assert console.params.current.fixture[k].tauf_mm == pytest.approx(5.0)
    # The refresh that follows shows the same value and sends nothing new.
    ui.refresh_panels()
    console.loop.tick()
    assert _slider(ui, "Facial Nerve", "tauf_mm").value == pytest.approx(5.0)
    assert len(ui_events(console)) == 1


def test_other_inputs_go_through_update_params(ui, console):
    client_set(ui.panels.inputs[("mode",)], "passive")
    client_set(ui.panels.inputs[("drill_on",)], True)
    client_set(ui.panels.inputs[("gains", "translation_gain_mm_s_per_n")], 2.0)
    client_set(ui.panels.inputs[("anatomies", "Sigmoid Sinus", "enabled")], False)
    console.loop.tick()
    p = console.params.current
    assert p.mode == "passive" and p.drill_on and p.gains.translation_gain == 2.0
    assert p.enabled[console.fields.names.index("Sigmoid Sinus")] is False
    assert {e.name for e in ui_events(console)} == {"mode", "drill_on", "gains", "enabled"}


def test_tau0_not_below_tauf_is_refused_and_snaps_back(ui, console):
    slider = _slider(ui, "Bony Labyrinth", "tau0_mm")
    before = slider.value
    client = client_set(slider, 4.5)  # τf is 4.0
    assert slider.value == pytest.approx(before)
    assert client.notifications and "tau" in client.notifications[0][1].lower()
    assert "Refused" in ui.panels.fixture_error.content
    console.loop.tick()
    assert ui_events(console) == []
    assert console.params.current.fixture[0].tau0_mm == pytest.approx(before)


def test_preset_button_applies_to_every_anatomy_and_syncs(ui, console):
    ui.panels.preset.value = "temporal_bone"
    click(ui.panels.buttons["apply_preset"])
    console.loop.tick()
    ui.refresh_panels()
    for name in console.fields.names:
        assert _slider(ui, name, "tau0_mm").value == pytest.approx(0.5)
        assert _slider(ui, name, "lam").value == pytest.approx(2.0)
    assert [e.source for e in console.loop.events if isinstance(e, ParamEvent)] == [
        "page 1 ?"]  # the page that clicked (no websocket here: address unknown)


def test_estop_posts_to_the_api_and_latches_a_fault(ui, console):
    # The page's E-STOP is a form to the REST API, not a websocket message (ui/banner.py).
    assert ui.panels.estop.content == ""  # before the API serves, nothing to post to
    ui.panels.set_api_url("http://127.0.0.1:8081")
    html = ui.panels.estop.content
    assert "action='http://127.0.0.1:8081/api/estop'" in html and "method=post" in html
    assert "position:fixed" in html and "E-STOP" in html
    console.estop("ui")  # what that POST calls
    assert console.loop.operator_estop is True
    console.loop.tick()
    assert console.snapshot.safety == "fault"
    ui.refresh_panels()
    assert "E-STOP" in ui.panels.banner.content
    # The fault in words, its code not repeated ("estop: estop: ...").
    assert "E-STOP: e-stop engaged" in ui.panels.faults_md.content
    assert "estop: estop" not in ui.panels.faults_md.content + ui.panels.banner.content


def test_fault_text_and_plain_words():
    from console.surface.values import fault_text, plain_words

    assert fault_text("estop: e-stop engaged") == "E-STOP: e-stop engaged"
    assert fault_text("overrun_sustained: 10 overruns in a row; force_invalid: stale "
                      "(130 ms)") == ("control loop overrunning: 10 overruns in a row; "
                                      "force sensor invalid: stale (130 ms)")
    assert fault_text("something else") == "something else"
    assert plain_words("FixtureParams.tauf_mm (3.0) must be > tau0_mm (4.0)") == \
        "tauf_mm (3.0) must be > tau0_mm (4.0)"


def test_labels_and_tabs_for_the_browser(ui, console):
    assert tuple(ui.tabs) == TAB_NAMES
    for name in console.fields.names:
        assert ui.panels.anatomy_folders[name].label == name
        assert _slider(ui, name, "tau0_mm").label == "τ0 (mm)"
        assert _slider(ui, name, "tauf_mm").label == "τf (mm)"
        assert _slider(ui, name, "lam").label == "λ (1/mm)"


# ---------------------------------------------------------------------- hand
def test_hand_gizmo_pulls_and_resets(ui, console):
    h = ui.scene.hand
    target = console.tip_image() + np.array([1.0, -2.0, -3.0])
    for phase in ("start", "update", "end"):
        h._impl.position = target
        for cb in list(h._impl_aux.update_cb):
            cb(viser.TransformControlsEvent(client=None, client_id=1, target=h, phase=phase))
    assert np.allclose(console.hand_target_image(), target)
    assert not ui.scene.dragging
    console.loop.tick()
    ui.update()
    assert np.allclose(h.position, target)  # left where the operator put it
    click(ui.panels.buttons["reset_hand"])
    assert console.hand_target_image() is None
    assert np.allclose(h.position, console.tip_image())


# ---------------------------------------------------------------------- plots
def test_plots_show_the_last_seconds(ui, console):
    times = []
    for _ in range(5):
        for _ in range(40):
            console.loop.tick()
        ui.update()
        times.append(console.snapshot.t_s)
    ui.refresh_panels()
    t, *series = ui.panels.distance_plot.data
    A = len(console.fields.names)
    dist, (tau0, tauf) = series[:A], series[A:]
    assert t.shape == (5,) and t[-1] == 0.0 and np.all(np.diff(t) > 0)
    assert np.allclose(t, np.array(times) - times[-1])  # seconds before the newest sample
    assert len(series) == A + 2
    assert np.all(np.concatenate(dist) <= 10.0)
    # τ0/τf lines: the nearest anatomy's thresholds wherever it is within the plotted range.
    k = console.fields.names.index(console.snapshot.nearest)
    f = console.params.current.fixture[k]
    near = dist[k] < 10.0
    assert np.allclose(tau0[near], f.tau0_mm) and np.allclose(tauf[near], f.tauf_mm)
    assert np.all(np.isnan(tau0[~near]))
    # The force plot spans at least 0..2 N, so 0.1 N of sensor noise is not magnified.
    y = ui.panels.force_plot.scales["y"]
    assert not y["auto"] and y["range"][0] == 0.0 and y["range"][1] >= 2.0


def test_missed_ticks_are_a_share_coloured_above_normal():
    from console.ui.panels import Panels

    def html(missed, ticks):
        return Panels._loop_md({"loop": {"missed": missed, "ticks": ticks}})

    assert "0.10 %" in html(10, 9990) and "above normal" not in html(10, 9990)
    assert "#b36b00" in html(100, 9900) and "1.00 % — above normal" in html(100, 9900)
    assert "#c00000" in html(500, 9500)


def test_views_frame_the_anatomy_and_follow_the_drill(ui, console):
    from console.ui.scene import CAMERA_FOV_RAD, VIEWS, framing_distance

    scene = ui.scene
    for _ in range(3):
        console.loop.tick()
    snap = console.snapshot
    for name in VIEWS:
        pos, look = scene.view(name, snap)
        assert np.all(np.isfinite(pos)) and np.all(np.isfinite(look))
    # Framed: the whole box's bounding sphere fits the vertical field of view.
    pos, look = scene.camera_pose()
    r = scene.extent_mm * np.sqrt(3) / 2
    dist = np.linalg.norm(pos - look)
    assert np.isclose(dist, framing_distance(scene.extent_mm))
    assert np.arcsin(r / dist) < CAMERA_FOV_RAD / 2
    top, _ = scene.view("Top", snap)
    assert top[2] - look[2] > 0.99 * dist  # from superior
    pos, look = scene.view("Along the drill", snap)
    assert np.allclose(look, snap.p_image_tip)
    shaft = scene._shaft_axis_image(snap)
    assert np.dot((pos - look) / np.linalg.norm(pos - look), shaft) > 0.9  # behind the burr
    # Every critical anatomy has a name label above its box, and they can be hidden.
    assert set(scene.name_labels) == set(console.fields.names)
    scene.show_name_labels(False)
    assert not any(h.visible for h in scene.name_labels.values())


# ---------------------------------------------------------------------- drilling
def test_drilling_re_meshes_only_the_touched_bone_chunks(ui, console):
    assert ui.update_meshes() == 0  # nothing drilled yet
    before = dict(ui.scene.bone)
    p = console.tip_image() - np.array([0.0, 0.0, 7.0])  # 2 mm into the top of the block
    console.update_params({"drill_on": True}, "ui")
    res = console.rig.drill.remove_sphere(p, 2.0)
    assert res.removed_mm3 > 1.0
    n = ui.update_meshes()
    after = ui.scene.bone
    changed = [k for k in after if after[k] is not before.get(k)]
    assert 0 < n == len(changed) < len(before)
    # The second pass (re-mesh of the same chunks) finds nothing new to send.
    assert ui.update_meshes() == 0
    assert ui.update_meshes() == 0


def test_damage_shows_as_red_chunks(ui, console):
    drill = console.rig.drill
    ijk = np.argwhere(np.asarray(drill.critical_index) == 1)[0]  # a Bony Labyrinth voxel
    p = (drill.T_image_ijk @ np.append(ijk, 1.0))[:3]
    drill.remove_sphere(p, 1.0)
    assert drill.damage_mm3()["Bony Labyrinth"] > 0
    assert ui.update_meshes() > 0
    assert ui.scene.damage
    for key, h in ui.scene.damage.items():
        assert h.name == f"/anatomy/damage/{key[0]}_{key[1]}_{key[2]}"
        assert h.color == scene_mod.DAMAGE_COLOR
        assert np.min(np.linalg.norm(h.vertices - p, axis=1)) < 1.5


def test_robot_frame_follows_an_applied_calibration(ui, console):
    """After a calibration changes T_image_robot, /robot and the arrows' rotation follow."""
    from console.frames import axis_angle_to_matrix, make_transform

    cfg = console.loop.config
    before = cfg.T_image_robot.copy()
    T = make_transform(axis_angle_to_matrix([0.0, 0.0, 1.0], 0.3),
                       before[:3, 3] + [1.0, 2.0, 3.0])
    try:
        console.loop.request_calibration(T, cfg.p_ee_tip, cfg.gravity)  # as Apply does
        console.loop.tick()
        ui.update()
        np.testing.assert_allclose(ui.scene.robot.position, T[:3, 3])
        np.testing.assert_allclose(ui.scene._R_image_robot, T[:3, :3])
    finally:
        console.loop.request_calibration(before, cfg.p_ee_tip, cfg.gravity)
        console.loop.tick()


def test_drill_hidden_where_the_loop_cannot_place_it(ui, console):
    """No burr position in the image (no calibration, a lost reference marker): no drill."""
    cfg = console.loop.config
    console.loop.tick()
    ui.update()
    assert ui.scene.ee.visible
    cfg.geometry_known = False
    try:
        console.loop.tick()
        ui.update()
        assert not ui.scene.ee.visible
    finally:
        cfg.geometry_known = True
    console.loop.tick()
    ui.update()
    assert ui.scene.ee.visible


# ---------------------------------------------------------------------- control
def test_an_observer_page_can_neither_enable_nor_move_a_slider_but_can_estop(ui, console):
    """Page 2 is an observer (page 1 holds control): its commands are refused by the command
    surface, its slider snaps back, its E-STOP works."""
    observer = FakeClient(2)
    click(ui.panels.buttons["enable"], observer)
    assert console.loop.operator_enable is False
    assert observer.notifications and "page 1" in observer.notifications[-1][1]
    slider = _slider(ui, "Bony Labyrinth", "tau0_mm")
    before = slider.value
    client_set(slider, 2.5, observer)
    console.loop.tick()
    assert slider.value == pytest.approx(before) and ui_events(console) == []
    # The page's E-STOP is a form to the API (not a websocket message): what it calls takes
    # the observer's command.
    console.estop(observer)
    assert console.loop.operator_estop is True


def test_observers_messages_are_dropped_before_viser_handles_them(ui, console):
    from viser import _messages as vmsg

    control = ui.panels.control
    enable = ui.panels.buttons["enable"]._impl.uuid
    take = control.take_button._impl.uuid
    press = vmsg.GuiUpdateMessage(enable, {"value": True})
    assert control.accept(7, press) is False  # page 7: not in control
    assert control.accept(7, vmsg.GuiUpdateMessage(take, {"value": True})) is True
    assert control.accept(7, vmsg.GuiUpdateMessage(take, {"disabled": True})) is False
    views = ui.panels.views._impl.uuid  # a view preset moves that page's camera only
    assert control.accept(7, vmsg.GuiUpdateMessage(views, {"value": "Top"})) is True
    camera = vmsg.ViewerCameraMessage((1, 0, 0, 0), (0, 0, 1), 1.0, 0.1, 10.0, 8, 8,
                                      (0, 0, 0), (0, 0, 1))
    assert control.accept(7, camera) is True
    hand = vmsg.TransformControlsUpdateMessage("/hand", (1.0, 0, 0, 0), (0.0, 0, 0))
    assert control.accept(7, hand) is False
    assert control.dropped == 3


def test_inputs_are_shown_disabled_to_every_page_but_the_holder(ui, console, server):
    from viser import _messages as vmsg

    def disabled_broadcasts(uuid):
        buf = server._websock_server._broadcast_buffer
        return [m for m in buf.message_from_id.values() if isinstance(m, vmsg.GuiUpdateMessage)
                and m.uuid == uuid and "disabled" in m.updates]

    enable = ui.panels.buttons["enable"]._impl.uuid
    (msg,) = disabled_broadcasts(enable)  # one kept message: the latest
    assert msg.updates == {"disabled": True}
    assert msg.excluded_self_client is None  # page 1 has no websocket here: nobody excepted
    # The E-STOP is an HTML form, never a disabled input (ui/banner.py).
    assert "disabled" not in ui.panels.estop.content
    ui.panels.buttons["enable"].disabled = True  # a panel disabling its own button ...
    (msg,) = disabled_broadcasts(enable)
    assert msg.updates == {"disabled": True}  # ... still goes out as the control's message
    assert ui.panels.buttons["enable"]._impl.props.disabled is True
    assert "page 1" in ui.panels.control.line.content


def test_a_page_that_takes_control_is_told_so_and_gets_its_inputs(ui, console, server,
                                                                   monkeypatch):
    """Page 5, with a websocket of its own, takes control: its "this page" line says it is in
    control, and every input (a display-only one such as the calibration's progress bar is
    never gated) goes to it with its own ``disabled`` state."""
    from viser import _messages as vmsg

    from console.surface.access import Client

    control = ui.panels.control
    control.refresh()  # every input built so far is gated now
    assert control._gated and all(hasattr(h._impl.props, "disabled")
                                  for h in control._gated.values())
    assert ui.panels.calibration_tab.progress._impl.uuid not in control._gated
    sent: list = []

    class Page:
        client_id = 5
        _websock_connection = type("Conn", (), {"queue_message": staticmethod(sent.append)})

    class Line:
        content = ""

    monkeypatch.setattr(server, "get_clients", lambda: {5: Page})
    control._clients[5] = me = Client.page(5, "127.0.0.1:5555")
    control._lines[5] = line = Line()
    console.operator.take(me, confirm=True)
    assert "you are in control" in line.content and "page 5" in control.line.content
    own = {m.uuid: m.updates["disabled"] for m in sent if isinstance(m, vmsg.GuiUpdateMessage)}
    assert set(own) == set(control._gated)
    assert own[ui.panels.buttons["enable"]._impl.uuid] is False


def _faces(handles) -> int:
    return sum(int(h.faces.shape[0]) for h in handles.values())


def test_the_light_scene_asks_far_less_of_the_page(server, console, monkeypatch):
    lighting = []
    monkeypatch.setattr(server.scene, "configure_environment_map",
                        lambda **kw: lighting.append(kw))
    full = ConsoleUI(server, console, detail=FULL_DETAIL)
    full_crit, full_bone = _faces(full.scene.anatomy), _faces(full.scene.bone)
    assert server.vf_gate.page_pixel_ratio is None and lighting == []
    full.close()
    light = ConsoleUI(server, console, detail=LIGHT_DETAIL)
    try:
        assert lighting == [{"hdri": None}]  # no image-based lighting
        assert server.vf_gate.page_pixel_ratio == LIGHT_DETAIL.page_pixel_ratio
        assert set(light.scene.anatomy) == set(full.scene.anatomy)  # every anatomy still shown
        assert _faces(light.scene.anatomy) <= LIGHT_DETAIL.anatomy_faces < full_crit
        assert light.scene._mesher.step == LIGHT_DETAIL.bone_step
        assert 0 < _faces(light.scene.bone) < full_bone / 4
    finally:
        light.close()


def _page_request(path: str, port: int, upgrade: bool = False, host: str = "127.0.0.1"):
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    headers = Headers({"Host": f"{host}:{port}"})
    if upgrade:
        headers["Upgrade"] = "websocket"
        headers["Origin"] = f"http://127.0.0.1:{port}"
    return Request(path, headers)


def test_a_pixel_ratio_is_put_on_the_page_url_only():
    from console.ui.server import PIXEL_RATIO_PARAM, PageGate, loopback_policy

    gate = PageGate(loopback_policy(8080))
    assert gate.check(_page_request("/", 8080)) is None  # no ratio: the page as it is
    gate.page_pixel_ratio = 0.5
    r = gate.check(_page_request("/", 8080))
    assert r.status_code == 303 and r.headers["Location"] == f"/?{PIXEL_RATIO_PARAM}=0.5"
    r = gate.check(_page_request("/?x=1", 8080))
    assert r.headers["Location"] == f"/?x=1&{PIXEL_RATIO_PARAM}=0.5"  # the query kept
    assert gate.check(_page_request(f"/?{PIXEL_RATIO_PARAM}=1", 8080)) is None  # one chosen
    assert gate.check(_page_request("/", 8080, upgrade=True)) is None  # the websocket
    assert gate.check(_page_request("/favicon.svg", 8080)) is None
    assert gate.check(_page_request("/", 8080, host="evil.example")).status_code == 421


def test_auto_scene_is_light_without_a_gpu_device(tmp_path):
    from console.app.server import choose_scene_detail

    detail, why = choose_scene_detail("auto", dev=tmp_path)
    assert detail is LIGHT_DETAIL and "no GPU" in why and "--scene full" in why
    (tmp_path / "dri").mkdir()
    (tmp_path / "dri" / "card0").touch()  # a display node only: no rendering for a page
    assert choose_scene_detail("auto", dev=tmp_path)[0] is LIGHT_DETAIL
    (tmp_path / "dri" / "renderD128").touch()
    detail, why = choose_scene_detail("auto", dev=tmp_path)
    assert detail is FULL_DETAIL and "renderD128" in why
    assert choose_scene_detail("light", dev=tmp_path)[0] is LIGHT_DETAIL
    assert choose_scene_detail("full", dev=tmp_path / "none")[0] is FULL_DETAIL
    with pytest.raises(ValueError, match="--scene 'fast'"):
        choose_scene_detail("fast")


def test_the_banner_is_sent_at_once_when_the_state_changes_only(ui, console):
    before = ui.panels.banner.content
    assert ui.refresh_banner() is False and ui.panels.banner.content == before  # no change
    console.estop()
    console.loop.tick()
    assert ui.refresh_banner() is True
    assert "E-STOP ENGAGED" in ui.panels.banner.content
    assert ui.refresh_banner() is False  # sent once per change
    ui.refresh_panels()  # the periodic copy: the same state, a new sequence number
    assert "E-STOP ENGAGED" in ui.panels.banner.content


def test_name_labels_give_way_near_the_burr_and_follow_the_switch(ui, console):
    names = list(console.fields.names)
    tauf = console.params.current.fixture[0].tauf_mm
    labels = ui.scene.name_labels
    assert set(labels) == set(names) and all(h.visible for h in labels.values())
    ui.scene.update(_near(console, [0.5, 20.0, 20.0]))  # within τf of the first only
    assert not labels[names[0]].visible and all(labels[n].visible for n in names[1:])
    ui.scene.show_name_labels(False)
    assert not any(h.visible for h in labels.values())
    ui.scene.update(_near(console, [tauf + 1, 20.0, 20.0], tick_offset=2001))  # none near
    assert not any(h.visible for h in labels.values())  # the switch still says off
    ui.scene.show_name_labels(True)
    assert all(h.visible for h in labels.values())


@pytest.mark.parametrize("p1", [(3.0, -2.0, 40.0), (0.0, 0.0, -7.5), (12.0, 0.0, 0.0)])
def test_the_drill_shaft_is_a_closed_outward_cylinder(p1):
    """scene.cylinder_mesh: watertight, wound outward (positive volume: the inscribed
    16-gon prism's), every rim vertex at the radius from the axis, the caps at the ends."""
    import trimesh

    r, n = 1.5, 16
    v, f = scene_mod.cylinder_mesh(r, np.zeros(3), p1, sections=n)
    assert v.dtype == np.float32 and f.dtype == np.int32 and f.shape == (4 * n, 3)
    tm = trimesh.Trimesh(v, f, process=True)
    assert tm.is_watertight and tm.is_winding_consistent
    length = float(np.linalg.norm(p1))
    prism = 0.5 * n * r * r * np.sin(2 * np.pi / n) * length
    assert tm.volume == pytest.approx(prism, rel=1e-5)
    axis = np.asarray(p1) / length
    rim = v[:2 * n].astype(np.float64)
    radial = rim - np.outer(rim @ axis, axis)
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), r, rtol=1e-5)
    np.testing.assert_allclose(v[2 * n:], [np.zeros(3), p1], atol=1e-5)
