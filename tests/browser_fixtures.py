"""What the browser tests share: Debian's chromium driven by Playwright (never ``playwright
install``), generous deadlines for a busy machine, waiting on conditions, screenshots."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-quic",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 800}
#: How long one browser step (a click, a fill, a read) may take before it fails (s): on a
#: busy 2-core machine a software-rendered page can take tens of seconds to answer; each step
#: still waits on its condition, never a fixed time.
BROWSER_STEP_S = 120
ARTIFACTS = Path(os.environ.get("VFCONSOLE_ARTIFACTS",
                                Path(__file__).resolve().parents[1] / "test-artifacts"))


def unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"browser tests cannot run in CI: {reason}")
    pytest.skip(reason)


@contextlib.contextmanager
def launch_browser():
    """Debian's Chromium under Playwright (skips, or fails under CI, when either is missing)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        unavailable("playwright is not installed (pip install -e '.[test]')")
    if not Path(CHROMIUM).exists():
        unavailable(f"{CHROMIUM} is missing (apt-get install chromium)")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def new_page(browser):
    """A new page of ``browser`` at the tests' viewport whose every step may take
    :data:`BROWSER_STEP_S` (Playwright's own default, 30 s, is too short on a busy machine)."""
    pg = browser.new_page(viewport=VIEWPORT)
    pg.set_default_timeout(BROWSER_STEP_S * 1000)
    return pg


def open_console(browser, url: str, before_goto=None):
    """A new page of ``browser`` on ``url``, once the console's panel shows (connected);
    ``before_goto(page)`` runs first."""
    pg = new_page(browser)
    if before_goto is not None:
        before_goto(pg)
    pg.goto(url)
    pg.wait_for_function("() => document.body.innerText.includes('E-STOP') && "
                         "!document.body.innerText.includes('Connecting')", timeout=180_000)
    return pg


@contextlib.contextmanager
def chromium_page(url: str, before_goto=None):
    """One Chromium page on the console at ``url`` (see :func:`open_console`)."""
    with launch_browser() as browser:
        yield open_console(browser, url, before_goto)


#: The events a press sends, in a real click's order (viser's tabs act on pointer-down, its
#: buttons on click).
PRESS_EVENTS = ("pointerdown", "mousedown", "pointerup", "mouseup", "click")


def press(locator) -> None:
    """Press the element of ``locator`` (a button, a tab) by dispatching a click's DOM events
    to it, once it is attached.

    Not Playwright's ``click()``: that one moves a mouse through the compositor, one step per
    animation frame, and a software-rendered 3D page on a busy 2-core machine draws a frame
    every few seconds: the click stalled for minutes. The DOM events reach the page's handlers
    (and so the server) at once. A disabled button ignores them, as it ignores a click."""
    locator.wait_for(state="attached", timeout=BROWSER_STEP_S * 1000)
    for event in PRESS_EVENTS:
        locator.dispatch_event(event)


def take_control(pg) -> None:
    """Press Take control and confirm; wait until the page says it is in control."""
    press(pg.get_by_role("button", name="Take control", exact=True))
    press(pg.get_by_role("button", name="Take control now", exact=True))
    assert wait_until(lambda: "you are in control" in pg.inner_text("body"), page=pg,
                      timeout_s=BROWSER_STEP_S), pg.inner_text("body")[:2000]


def wait_until(predicate, timeout_s: float = 60.0, page=None):
    """Poll ``predicate`` (letting the page process events) until true; its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        if page is not None:
            page.wait_for_timeout(100)
        else:
            time.sleep(0.1)


def screenshot(page, name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path))
    return path
