"""The console beyond loopback in a real browser (Debian's chromium under Playwright): the page
asks for the token, and once it is given the page connects and can take control.

Its own module: the other browser tests' page (module scope) is closed by then, so this
console and its page do not share the 2 cores with another rendering page."""

from __future__ import annotations

from browser_fixtures import BROWSER_STEP_S, launch_browser, new_page, press, take_control

from console.app.launch import ConsoleProcess


def test_beyond_loopback_the_page_needs_the_token():
    token = "browser-test-token-0123456789"
    proc = ConsoleProcess(host="127.0.0.2", token=token)
    proc.start()
    try:
        with launch_browser() as browser:
            pg = new_page(browser)
            pg.goto(proc.viewer_url)
            assert "needs its token" in pg.inner_text("body") and "E-STOP" not in \
                pg.inner_text("body")
            pg.fill("input[name=token]", token)
            press(pg.locator("button[type=submit]"))
            pg.wait_for_function("() => document.body.innerText.includes('E-STOP') && "
                                 "!document.body.innerText.includes('Connecting')",
                                 timeout=BROWSER_STEP_S * 1000)
            assert "token" not in pg.url  # the token left the address bar
            take_control(pg)
            pg.close()
    finally:
        assert proc.stop() == 0, proc.output[-3000:]
