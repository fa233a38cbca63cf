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
def chromium_page(url: str, before_goto=None):
    """A Chromium page on ``url``, connected (the console's page no longer says
    "Connecting"); ``before_goto(page)`` runs first (e.g. to route the websocket)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        unavailable("playwright is not installed (pip install -e '.[test]')")
    if not Path(CHROMIUM).exists():
        unavailable(f"{CHROMIUM} is missing (apt-get install chromium)")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport=VIEWPORT)
            pg.set_default_timeout(BROWSER_STEP_S * 1000)
            if before_goto is not None:
                before_goto(pg)
            pg.goto(url)
            pg.wait_for_function("() => document.body.innerText.includes('E-STOP') && "
                                 "!document.body.innerText.includes('Connecting')",
                                 timeout=180_000)
            yield pg
        finally:
            browser.close()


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
