"""The operator's view never lies, through a real browser (console/ui/banner.py,
console/ui/viser_patches.py): the banner follows every state change within 1 s for minutes on
end; a page whose stream stalls says NOT LIVE within a second, and its E-STOP still reaches
the server; the distance lines are on screen near an anatomy (the arrows: see that test).
A host that stalls the VM makes the loop latch an overrun fault (docs/architecture.md): the
banner test checks that the banner shows it, acknowledges it and goes on."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser_fixtures import BROWSER_STEP_S, chromium_page, press, screenshot, wait_until

from console.anatomy.phantom import make_phantom
from console.app.launch import ConsoleProcess

#: How long the banner test keeps the page open (s), and how late the banner may follow.
SOAK_S = 180.0
FOLLOW_S = 1.0


@pytest.fixture(scope="module")
def console_process(tmp_path_factory):
    proc = ConsoleProcess(env={"VFCONSOLE_CACHE": str(tmp_path_factory.mktemp("cache"))})
    proc.start()
    proc.take_control()  # the tests command through the API; the pages are observers
    yield proc
    assert proc.stop() == 0, proc.output[-3000:]


def _banner_state(page) -> str:
    return page.evaluate("() => (document.querySelector('.vf-banner') || {dataset: {}})"
                         ".dataset.state || ''")


#: Installed in the page once it is up: records (wall-clock ms, state) at the first frame
#: painted after each change of the banner's state, so a lag is the page's own (when the
#: operator could see it), not that plus Playwright's round trips to a busy page (those
#: alone took 0.1-0.3 s here with the page drawing its scene at 10 frames/s in software).
_RECORD_SHOWN = """() => {
    window.__vfShown = [];
    let last = null;
    new MutationObserver(() => {
        const b = document.querySelector('.vf-banner');
        const s = b === null ? '' : b.dataset.state;
        if (s === last) return;
        last = s;
        requestAnimationFrame(() =>
            window.__vfShown.push([performance.timeOrigin + performance.now(), s]));
    }).observe(document.body, {subtree: true, childList: true, attributes: true});
}"""


def _shown_count(page) -> int:
    """How many banner changes the page has recorded so far (``_RECORD_SHOWN``)."""
    return page.evaluate("() => window.__vfShown.length")


def _wait_shown(page, prefix: str, after: int, timeout_s: float) -> float | None:
    """Wall-clock time (s) of the first frame painted with the banner starting with
    ``prefix``, among the changes recorded after the first ``after`` (``_RECORD_SHOWN``);
    None: not within ``timeout_s``."""
    try:
        handle = page.wait_for_function(
            "([p, n]) => { const r = window.__vfShown.slice(n).find(e => e[1].startsWith(p));"
            " return r ? r[0] : null; }", arg=[prefix, after], timeout=timeout_s * 1000,
            polling=20)
    except Exception:  # playwright's TimeoutError
        return None
    return handle.json_value() / 1000


def _wait_banner(page, prefix: str, timeout_s: float) -> float | None:
    """Seconds until the page's banner starts with ``prefix`` (None: not within timeout)."""
    t0 = time.monotonic()
    try:
        page.wait_for_function(
            "p => { const b = document.querySelector('.vf-banner');"
            " return b !== null && b.dataset.state.startsWith(p); }",
            arg=prefix, timeout=timeout_s * 1000, polling=20)
    except Exception:  # playwright's TimeoutError
        return None
    return time.monotonic() - t0


def test_the_banner_follows_every_state_change_for_three_minutes(console_process):
    api = console_process
    cycle = [  # (API call, the banner's new state)
        (("POST", "/api/enable"), "ACTIVE"),
        (("POST", "/api/disable"), "HOLD"),
        (("POST", "/api/enable"), "ACTIVE"),
        (("POST", "/api/estop"), "E-STOP ENGAGED"),
        (("POST", "/api/estop/release"), "FAULT"),
        (("POST", "/api/faults/ack"), "HOLD"),
    ]
    lags: list[tuple[str, float]] = []  # (state, s from the API's answer to its frame)
    loop_faults: list[str] = []  # faults the loop latched by itself (a stalled machine)
    with chromium_page(api.viewer_url) as page:
        assert _wait_banner(page, "HOLD", 60) is not None, _banner_state(page)
        page.evaluate(_RECORD_SHOWN)
        # One cycle first, its lags not judged: the page is still loading the scene (with a
        # CPU-bound process beside it, its first HOLD once took 1.35 s; none after it).
        for (method, route), state in cycle:
            code, _ = api.send(method, route)
            if (code != 200 or _wait_banner(page, state, 30) is None) and \
                    _loop_fault_shown(api, page, loop_faults):
                break
            assert code == 200 and _banner_state(page).startswith(state), route
        t_end = time.monotonic() + SOAK_S
        while time.monotonic() < t_end:
            for (method, route), state in cycle:
                before = _shown_count(page)
                code, _ = api.send(method, route)
                sent = time.time()  # (the API answered: the console's state has changed)
                if code != 200 and _loop_fault_shown(api, page, loop_faults):
                    break  # (an enable refused: the loop had latched a fault just before)
                assert code == 200, route
                shown = _wait_shown(page, state, before, 5)
                if shown is None and _loop_fault_shown(api, page, loop_faults):
                    break  # acknowledged and back at HOLD: the cycle starts again
                if shown is None:  # (late for sure: the assertion below names it)
                    shown = _wait_shown(page, state, before, 25)
                assert shown is not None, (f"the banner never showed {state}; it says "
                                           f"{_banner_state(page)!r}")
                lags.append((state, max(0.0, shown - sent)))
        screenshot(page, "banner_after_soak.png")
    late = [(s, round(lag, 3)) for s, lag in lags if lag > FOLLOW_S]
    # (A machine that stalls the loop makes it latch an overrun fault: its safety layer's
    # job, docs/safety.md. The banner followed those too; they are named if this fails.)
    assert len(lags) >= 60 and not late, \
        f"{len(late)} of {len(lags)} changes late: {late}; the loop's own faults: {loop_faults}"


#: The faults a loop latches when the machine stalls it (docs/safety.md): not the test's.
STALL_FAULTS = ("overrun_sustained", "overrun_stall")


def _stall_fault(status: dict) -> dict | None:
    """The fault in ``status`` if the loop latched it by itself (``STALL_FAULTS``)."""
    fault = status["fault"]
    return fault if fault is not None and fault["code"] in STALL_FAULTS else None


def _stall_acknowledged(api, status: dict, seen: list[str]) -> bool:
    """Whether ``status`` shows a fault the loop latched by itself (``STALL_FAULTS``); if so
    it is recorded in ``seen`` and acknowledged (the loop is then idle: enable again)."""
    fault = _stall_fault(status)
    if fault is None:
        return False
    seen.append(fault["message"])
    api.send("POST", "/api/disable")
    assert api.send("POST", "/api/faults/ack")[0] == 200
    return True


def _gist(status: dict) -> dict:
    """The part of a status that says why the burr is not where a test wants it."""
    return {k: status.get(k) for k in ("safety", "hold", "fault", "fault_history",
                                       "conditions", "nearest", "hand", "tip_image_mm")}


def _loop_fault_shown(api, page, seen: list[str]) -> bool:
    """Whether the loop latched a fault of its own (``STALL_FAULTS``) that the banner shows;
    if so it is recorded in ``seen``, acknowledged, and the banner follows back to HOLD."""
    status = api.get("/api/status")
    fault = _stall_fault(status)
    if fault is None:
        return False
    assert _wait_banner(page, "FAULT", 30) is not None, \
        f"the loop latched {fault}; the banner says {_banner_state(page)!r}"
    api.send("POST", "/api/estop/release")  # (if the cycle had just engaged it)
    assert _stall_acknowledged(api, status, seen)
    assert _wait_banner(page, "HOLD", 30) is not None, _banner_state(page)
    return True


def _stream_stall(page, on: bool) -> None:
    """Stop (or restart) the scene's stream reaching the page: viser's websocket lives in a
    Web Worker that hands each message to the page with ``postMessage``; the workers'
    ``postMessage`` is wrapped to drop them while stalled (the socket itself stays open,
    as in the stalls seen in the field)."""
    assert page.workers, "no Web Worker: viser's client changed; re-check this test"
    for worker in page.workers:  # (which one holds the socket is viser's business)
        _wrap_post(worker, on)


def _wrap_post(worker, on: bool) -> None:
    worker.evaluate("""on => {
        if (!self.__vfWrapped) {
            const post = self.postMessage.bind(self);
            self.postMessage = (...a) => { if (!self.__vfStall) post(...a); };
            self.__vfWrapped = true;
        }
        self.__vfStall = on;
    }""", on)


def test_a_stalled_page_says_not_live_and_its_estop_still_works(console_process):
    api = console_process
    stale_visible = ("() => { const s = document.querySelector('.vf-stale');"
                     " return s !== null && getComputedStyle(s).visibility === 'visible'; }")
    try:
        with chromium_page(api.viewer_url) as page:
            assert not page.evaluate(stale_visible)
            _stream_stall(page, True)
            # The page's own clock covers the banner 0.5 s after its last copy (CSS, no server);
            # a busy machine may delay our look at it, never the cover itself.
            page.wait_for_function(stale_visible, timeout=30_000, polling=50)
            assert "NOT LIVE" in page.inner_text("body")
            screenshot(page, "page_not_live.png")
            assert api.get("/api/status")["estop"] is False
            press(page.get_by_role("button", name="E-STOP", exact=True))
            assert wait_until(lambda: api.get("/api/status")["estop"], page=page), \
                "the E-STOP did not reach the server while the stream was stalled"
            _stream_stall(page, False)  # the stream comes back: live again, and says E-STOP
            # (how soon a slow page catches up is the banner test's business)
            page.wait_for_function(f"() => !({stale_visible})()",
                                   timeout=BROWSER_STEP_S * 1000)
            assert _wait_banner(page, "E-STOP ENGAGED", BROWSER_STEP_S) is not None
    finally:  # the next test starts from a released E-STOP, whatever happened here
        api.send("POST", "/api/estop/release")
        api.send("POST", "/api/faults/ack")


#: Hue bands (HSV degrees) of scene.FORCES / ZONE_* (magenta 300°, teal 176°, amber 40°,
#: red 0°), narrow enough to leave out the phantom's facial nerve (51°) and sigmoid sinus
#: (196°) and the hand gizmo's pink x axis (343°).
HUES = {"distance line (amber or red)": ((33, 46), (0, 12), (352, 360)),
        "F_SDF arrow (magenta)": ((285, 325),),
        "F_C arrow (teal)": ((166, 186),)}


def _hue_pixels(png: bytes, box: dict, holes: list[dict]) -> dict[str, int]:
    """Vivid pixels of each of :data:`HUES` inside the 3D canvas ``box`` (Playwright bounding
    boxes, CSS px), page elements drawn over it (``holes``: the E-STOP) left out. By hue, not
    exact colour: the arrows are shaded meshes (a lit face goes towards white)."""
    from io import BytesIO

    from PIL import Image

    hsv = np.asarray(Image.open(BytesIO(png)).convert("RGB").convert("HSV"), dtype=float)
    hue, sat, val = hsv[..., 0] * 360 / 255, hsv[..., 1] / 255, hsv[..., 2] / 255
    inside = np.zeros(hue.shape, bool)

    def rows_cols(b):
        return (slice(max(0, int(b["y"])), int(b["y"] + b["height"]) + 1),
                slice(max(0, int(b["x"])), int(b["x"] + b["width"]) + 1))

    inside[rows_cols(box)] = True
    for h in holes:
        inside[rows_cols(h)] = False
    vivid = inside & (sat > 0.3) & (val > 0.3)
    return {name: sum(int(np.count_nonzero(vivid & (hue >= lo) & (hue <= hi)))
                      for lo, hi in bands) for name, bands in HUES.items()}


LINE = "distance line (amber or red)"
FIXTURE_ARROW = "F_SDF arrow (magenta)"
COMPLIANCE_ARROW = "F_C arrow (teal)"


def _until_on_screen(page, least: dict[str, int]) -> dict[str, int]:
    """Counts of screenshots until every hue of ``least`` has at least that many pixels in
    the canvas, or BROWSER_STEP_S (the camera's move and the frames after it take their time
    without a GPU): the last counts."""
    t_end = time.monotonic() + BROWSER_STEP_S
    while True:
        box = page.locator("canvas").first.bounding_box()
        holes = [page.get_by_role("button", name="E-STOP", exact=True).bounding_box()]
        counts = _hue_pixels(page.screenshot(), box, [h for h in holes if h])
        if all(counts[h] >= n for h, n in least.items()) or time.monotonic() > t_end:
            return counts


def test_distance_lines_are_on_screen_near_an_anatomy(console_process):
    api = console_process
    lab = next(s for s in make_phantom().stats() if s.name == "Bony Labyrinth")
    lo, hi = (np.asarray(v) for v in lab.bbox_mm)
    params = api.get("/api/params")
    burr_r = params["burr_radius_mm"]
    tauf = params["anatomies"]["Bony Labyrinth"]["tauf_mm"]
    # The hand pulls the burr 1 mm into the labyrinth's top: the fixture stops it near τ0,
    # with the hand still pulling (F_H, hence F_SDF and F_C, stay non-zero).
    target = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + burr_r - 1.0]
    assert api.send("POST", "/api/enable")[0] == 200
    with chromium_page(api.viewer_url) as page:
        assert api.send("POST", "/api/hand", {"p_image_mm": target})[0] == 200

        stalls: list[str] = []

        def near():
            s = api.get("/api/status")
            if _stall_acknowledged(api, s, stalls):  # (the host stalled the loop: again)
                assert api.send("POST", "/api/enable")[0] == 200
                return False
            n = s.get("nearest") or {}
            return (n.get("name") == "Bony Labyrinth" and n["distance_mm"] < tauf
                    and (s["hand"]["force_n"] or 0) > 0.2 and s)

        assert wait_until(near, page=page), (_gist(api.get("/api/status")), stalls)
        press(page.get_by_role("tab", name="Live"))
        # The close view that follows the burr (surgical scale; 19° off the shaft's axis).
        press(page.get_by_role("button", name="Along the drill"))
        least = {LINE: 40, FIXTURE_ARROW: 40, COMPLIANCE_ARROW: 40}
        counts = _until_on_screen(page, least)
        screenshot(page, "fixture_near_labyrinth.png")
    api.send("POST", "/api/hand/reset")
    api.send("POST", "/api/disable")
    # The fixture's push on a burr resting on the labyrinth's top points up the shaft: its
    # arrow shows through the see-through shaft (scene.SHAFT_OPACITY), and F_C, equal to it
    # here, beside it (scene.ARROW_SIDE_MM).
    assert all(counts[h] >= n for h, n in least.items()), counts
