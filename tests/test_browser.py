"""End to end through a real browser: ``vfconsole run`` in a child process, Debian's chromium
driven by Playwright (``executable_path=/usr/bin/chromium``; never ``playwright install``).

One console process and one page serve the whole module, in the order an operator would
work: connect, take control (with its confirmation), see the anatomies, tune τ0 with the
slider (seen by the API), change a parameter through the API (seen in the slider), drag
the virtual hand (a hand force), press E-STOP (state changes, the loop holds); then a
second page, an observer (its inputs disabled, Enable and the sliders dead, E-STOP
working), that takes control over (the first page becomes the observer); the docs load
with every non-local request blocked; then Ctrl-C (clean exit, robot held). A console on
127.0.0.2 shows its login page until the token is given once in the URL.
Screenshots go to ``test-artifacts/`` (or ``$VFCONSOLE_ARTIFACTS``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from browser_fixtures import (
    ARTIFACTS,
    BROWSER_STEP_S,
    VIEWPORT,
    launch_browser,
    new_page,
    open_console,
    press,
    take_control,
    wait_until,
)

from console.anatomy.phantom import make_phantom
from console.app.launch import ConsoleProcess

LAB = "Bony Labyrinth"


@pytest.fixture(scope="module")
def console_process(tmp_path_factory):
    proc = ConsoleProcess(env={"VFCONSOLE_CACHE": str(tmp_path_factory.mktemp("cache"))})
    proc.start()
    yield proc
    proc.kill()  # normally stopped (and checked) by test_ctrl_c_stops_cleanly


@pytest.fixture(scope="module")
def browser():
    with launch_browser() as b:
        yield b


@pytest.fixture(scope="module")
def page(browser, console_process):
    pg = open_console(browser, console_process.viewer_url)
    assert "nobody" in pg.inner_text("body")  # nobody holds control at the start
    take_control(pg)
    yield pg


def fixture_input(page, anatomy: str, label: str):
    """The number box of slider ``label`` in the folder of ``anatomy`` (Virtual fixture tab).

    viser's slider labels point at a div, not at the input, so ``get_by_label`` cannot find
    them: take the folder by its title, then the input beside the label."""
    folder = page.locator("div[data-with-border='true']").filter(
        has=page.locator(":scope > div", has_text=anatomy))
    return folder.locator(f"xpath=.//label[normalize-space()='{label}']"
                          "/ancestor::div[.//input[@inputmode='decimal']][1]"
                          ).locator("input[inputmode='decimal']").first


def test_page_connects_and_lists_the_anatomies(page, console_process):
    text = page.inner_text("body")
    for name in console_process.get("/api/params")["anatomies"]:
        assert name in text, f"{name} missing from the Live panel"
    assert "sim" in text and "E-STOP" in text


def test_tau0_slider_reaches_the_api(page, console_process):
    press(page.get_by_role("tab", name="Virtual fixture"))
    box = fixture_input(page, LAB, "τ0 (mm)")
    box.fill("2.5")
    box.press("Enter")
    got = wait_until(lambda: console_process.get("/api/params")["anatomies"][LAB]["tau0_mm"]
                     == 2.5, page=page)
    assert got, console_process.get("/api/params")["anatomies"][LAB]


def test_api_change_moves_the_slider(page, console_process):
    status, _ = console_process.send("PUT", "/api/params",
                                     {"anatomies": {LAB: {"tau0_mm": 0.5}}})
    assert status == 409  # the page holds control: the API client is an observer
    console_process.take_control()
    status, doc = console_process.send("PUT", "/api/params",
                                       {"anatomies": {LAB: {"tau0_mm": 0.5}}})
    assert status == 200 and doc["anatomies"][LAB]["tau0_mm"] == 0.5
    box = fixture_input(page, LAB, "τ0 (mm)")
    assert wait_until(lambda: _as_float(box.input_value()) == 0.5, page=page), \
        box.input_value()


def test_bad_value_from_the_slider_is_refused(page, console_process):
    press(page.get_by_role("tab", name="Live"))
    take_control(page)  # back from the API client
    press(page.get_by_role("tab", name="Virtual fixture"))
    box = fixture_input(page, LAB, "τ0 (mm)")
    assert wait_until(lambda: box.is_enabled(), page=page)
    box.fill("6")  # above τf = 4 mm: must be refused, the slider snaps back
    box.press("Enter")
    assert wait_until(lambda: "Refused" in page.inner_text("body"), page=page)
    assert console_process.get("/api/params")["anatomies"][LAB]["tau0_mm"] == 0.5
    assert wait_until(lambda: _as_float(box.input_value()) == 0.5, page=page)


def test_dragging_the_virtual_hand_makes_a_hand_force(page, console_process):
    press(page.get_by_role("tab", name="Live"))
    status = console_process.get("/api/status")
    assert status["hand"]["target_image_mm"] is None
    tip = np.array(status["tip_image_mm"])
    x, y = _hand_on_screen(page, tip)
    dragged = False
    # The gizmo's arrows are thin on screen: try points along the projected axes until one
    # grabs it (each try is a real mouse drag in the canvas). A short drag (≈3 mm): the
    # simulated hand pulls at the burr, 150 mm below the sensor, whose moment range
    # (500 N·mm) a lateral pull above ≈3 N saturates.
    for px, py in _candidate_points(x, y, tip, page):
        page.mouse.move(px, py)
        page.mouse.down()
        for k in range(1, 6):
            page.mouse.move(px + 2 * k, py + 1.5 * k)
            page.wait_for_timeout(20)
        page.mouse.up()
        page.wait_for_timeout(150)
        if console_process.get("/api/status")["hand"]["target_image_mm"] is not None:
            dragged = True
            break
    assert dragged, "no drag of the hand gizmo reached the console"
    target = np.array(console_process.get("/api/status")["hand"]["target_image_mm"])
    assert np.linalg.norm(target - tip) > 0.5
    force = wait_until(lambda: (console_process.get("/api/status")["hand"]["force_n"] or 0.0)
                       > 0.2, page=page)
    assert force, console_process.get("/api/status")
    assert console_process.get("/api/status")["conditions"] == []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "console_hand.png"))


def test_estop_button_holds_the_loop(page, console_process):
    press(page.get_by_role("button", name="Enable", exact=True))
    assert wait_until(lambda: console_process.get("/api/status")["safety"] == "active",
                      page=page), console_process.get("/api/status")
    press(page.get_by_role("button", name="E-STOP", exact=True))
    doc = wait_until(lambda: (d := console_process.get("/api/status"))["estop"] and d,
                     page=page)
    assert doc and doc["hold"] is True and "estop" in doc["conditions"]
    assert doc["safety"] == "fault"
    assert wait_until(lambda: console_process.get("/api/status")["robot_state"] != "ENABLED",
                      page=page)
    assert wait_until(lambda: "E-STOP ENGAGED" in page.inner_text("body"), page=page)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "console_estop.png"))


def _reset_safety(proc, pg) -> None:
    proc.take_control()
    for route in ("/api/estop/release", "/api/faults/ack"):
        proc.send("POST", route, {})
    assert wait_until(lambda: proc.get("/api/status")["safety"] == "idle", page=pg)


def test_an_observer_page_can_neither_enable_nor_move_a_slider_but_can_estop(
        page, browser, console_process):
    _reset_safety(console_process, page)
    take_control(page)
    observer = open_console(browser, console_process.viewer_url)
    try:
        text = observer.inner_text("body")
        assert "observer" in text and "In control: page" in text
        enable = observer.get_by_role("button", name="Enable", exact=True)
        assert wait_until(lambda: enable.is_disabled(), page=observer)
        press(enable)  # a press of the disabled button does nothing
        press(observer.get_by_role("tab", name="Virtual fixture"))
        box = fixture_input(observer, LAB, "τ0 (mm)")
        # viser disables the slider's track; its number box beside it is made inert
        # (ui/banner.py): neither takes a pointer.
        inert = ("b => { const row = b.closest('div:has(.mantine-Slider-root)');"
                 " const thumb = row && row.querySelector('[role=slider]');"
                 " return thumb !== null && thumb.getAttribute('aria-disabled') === 'true'"
                 " && getComputedStyle(b).pointerEvents === 'none'; }")
        assert wait_until(lambda: box.evaluate(inert), page=observer), box.evaluate(
            "b => (b.closest('div:has(.mantine-Slider-root)') || b.parentElement).outerHTML")
        # (A message the observer's page might send all the same is dropped by the server:
        # tests/test_ui.py::test_observers_messages_are_dropped_before_viser_handles_them.)
        st = console_process.get("/api/status")
        assert st["safety"] == "idle" and not st["operator_enable"]
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        observer.screenshot(path=str(ARTIFACTS / "console_observer.png"))
        press(observer.get_by_role("tab", name="Live"))
        press(observer.get_by_role("button", name="E-STOP", exact=True))  # always works
        assert wait_until(lambda: console_process.get("/api/status")["estop"], page=observer)
        # Take control hands over: the observer commands, the first page becomes one.
        take_control(observer)
        assert wait_until(lambda: "observer" in page.inner_text("body"), page=page)
        assert wait_until(lambda: page.get_by_role("button", name="Enable",
                                                   exact=True).is_disabled(), page=page)
        press(observer.get_by_role("button", name="Release emergency stop", exact=True))
        assert wait_until(lambda: not console_process.get("/api/status")["estop"],
                          page=observer)
        holder = console_process.get("/api/control")["holder"]
        assert holder.startswith("page ")
    finally:
        observer.close()
    # The holder's page closed: nobody holds control (and the robot holds).
    assert wait_until(lambda: console_process.get("/api/control")["holder"] is None,
                      page=page)


def test_estop_works_from_a_page_opened_by_another_name_of_the_console(
        page, browser, console_process):
    """The console on 127.0.0.1 opened as http://localhost:PORT (a name it answers to): its
    E-STOP form posts to the API under the name the page was loaded from (a post to
    127.0.0.1 from a localhost page is cross-site, which the API refuses), so it engages
    the e-stop; a report link of its Session tab opens the same way. (Both went to the
    address the console was bound to, and were refused.)"""
    _reset_safety(console_process, page)
    url = console_process.viewer_url
    assert "127.0.0.1" in url
    # A short recording to make a report of (its link must open from this page too).
    assert console_process.send("POST", "/api/session/start", {"name": "link"})[0] == 200
    assert wait_until(lambda: (console_process.get("/api/session").get("samples") or 0) > 0,
                      page=page)
    assert console_process.send("POST", "/api/session/stop", {})[0] == 200
    other = open_console(browser, url.replace("127.0.0.1", "localhost"))
    try:
        assert not console_process.get("/api/status")["estop"]
        press(other.get_by_role("button", name="E-STOP", exact=True))
        assert wait_until(lambda: console_process.get("/api/status")["estop"], page=other), \
            other.evaluate("() => document.querySelector('form[target=vfconsole-estop]')"
                           ".action")
        take_control(other)
        press(other.get_by_role("tab", name="Session"))
        press(other.get_by_role("button", name="Make report", exact=True))
        link = other.locator("a[href*='/reports/']")
        assert wait_until(lambda: link.count() > 0, page=other), other.inner_text("body")[-800:]
        with other.context.expect_page(timeout=BROWSER_STEP_S * 1000) as opened:
            press(link.first)
        report = opened.value
        try:
            report.wait_for_load_state(timeout=BROWSER_STEP_S * 1000)
            assert report.url.startswith("http://localhost:"), report.url
            assert "vfconsole trial report" in report.content()
        finally:
            report.close()
    finally:
        other.close()
    _reset_safety(console_process, page)


def test_the_docs_work_offline(browser, console_process):
    """/docs and /redoc render with every request to another host blocked."""
    pg = new_page(browser)
    foreign: list[str] = []
    local = (f"127.0.0.1:{console_process.api_port}",)

    def route(r):
        if any(h in r.request.url for h in local):
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    pg.route("**/*", route)
    try:
        pg.goto(console_process.api_url + "/docs")
        # (a "text=/.../" selector is a regular expression: the text is matched literally)
        pg.get_by_text("/api/status").first.wait_for(timeout=BROWSER_STEP_S * 1000)
        assert pg.locator(".opblock").count() > 10  # the operations, rendered
        pg.goto(console_process.api_url + "/redoc")
        pg.get_by_text("/api/control/take").first.wait_for(timeout=BROWSER_STEP_S * 1000)
        assert foreign == [], foreign
    finally:
        pg.close()


def test_ctrl_c_stops_cleanly(page, console_process):
    code = console_process.stop()
    out = console_process.output
    assert code == 0, out[-2000:]
    assert "robot held" in out and "vfconsole stopped." in out
    assert "Traceback" not in out, out[-3000:]


# ---------------------------------------------------------------------- screen geometry
def _as_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _camera():
    """The console's initial camera for the embedded phantom (the UI's own functions)."""
    from console.ui.scene import anatomy_box, camera_pose

    center, extent = anatomy_box(make_phantom().stats())
    return camera_pose(center, extent)


def _project(p, page) -> tuple[float, float]:
    """Screen pixel of image point ``p`` for the initial camera (three.js perspective, vertical
    fov 75°, +z up, the canvas filling the viewport)."""
    pos, look = _camera()
    f = (look - pos) / np.linalg.norm(look - pos)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(p) - pos
    w, h = VIEWPORT["width"], VIEWPORT["height"]
    t = math.tan(math.radians(75.0) / 2)
    nx = (d @ r) / ((d @ f) * t * (w / h))
    ny = (d @ u) / ((d @ f) * t)
    return (nx + 1) / 2 * w, (1 - ny) / 2 * h


def _hand_on_screen(page, tip) -> tuple[float, float]:
    return _project(tip, page)


def _candidate_points(x, y, tip, page):
    """Points along the gizmo's projected x, y, z arrows (10 mm long), nearest first."""
    from console.ui.scene import HAND_SCALE_MM

    pts = []
    for frac in (0.6, 0.75, 0.45, 0.9, 0.3):
        for axis in np.eye(3):
            pts.append(_project(tip + frac * HAND_SCALE_MM * axis, page))
    return pts
