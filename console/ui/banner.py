"""The state banner and the E-STOP of the operator's page, as self-contained HTML.

**The page never shows a state older than it says.** The banner is re-sent a few times a
second with a sequence number, so each copy replaces the last; a CSS animation in it, which
the browser runs by itself, counts the seconds since that copy arrived and, past
:data:`STALE_S`, covers the banner with "NOT LIVE". If the stream stops for any reason — a
stalled websocket, a busy machine, a dead server — the browser itself says so within
:data:`STALE_S`, with no code of ours running.

**E-STOP does not depend on the stream.** It is a plain HTML form that POSTs to the REST API's
``/api/estop`` (another port, another server) into a hidden frame, so it works while the
scene's websocket is stalled. It sits fixed at the bottom left of the window, large and red,
always in view whatever the panel's scroll.
"""

from __future__ import annotations

import html
import time
from urllib.parse import urlsplit

#: A page whose newest state is older than this (s) says it is not live.
STALE_S = 0.5
#: The E-STOP's size on screen (CSS px).
ESTOP_WIDTH_PX = 230
ESTOP_HEIGHT_PX = 76

_CSS = f"""<style>
@property --vf-s {{ syntax: '<integer>'; initial-value: 0; inherits: false; }}
@property --vf-d {{ syntax: '<integer>'; initial-value: 0; inherits: false; }}
@keyframes vf-s {{ to {{ --vf-s: 3600; }} }}
@keyframes vf-d {{ to {{ --vf-d: 10; }} }}
@keyframes vf-stale {{ to {{ visibility: visible; }} }}
.vf-banner {{ position: relative; }}
.vf-age::after {{
  counter-reset: vfs var(--vf-s) vfd var(--vf-d);
  content: counter(vfs) "." counter(vfd) " s";
  animation: vf-s 3600s steps(3600) forwards, vf-d 1s steps(10) infinite;
}}
.vf-stale {{
  visibility: hidden; animation: vf-stale 0s linear {STALE_S}s forwards;
  position: absolute; inset: 0; background: #4a4a4a; color: #fff; border-radius: 4px;
  padding: 4px 8px; font-weight: 700; outline: 3px dashed #ffcc00;
}}
</style>"""


#: viser 1.1's slider disables its track but not the number box beside it: on a page that does
#: not hold control (its inputs disabled) that box must not look or act editable either (the
#: server drops such a page's changes all the same: ``ui/control.py``).
_INERT_CSS = """<style>
.mantine-Slider-root:has([data-disabled]) ~ * input {
  pointer-events: none; opacity: 0.6; background: #f1f3f5; }
</style>"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def banner_html(state_text: str, color: str, seq: int, state_time_s: float | None,
                warning: str | None = None) -> str:
    """The banner: ``state_text`` on ``color``, the wall-clock time of the state
    (``state_time_s``, Unix s; None: unknown), the age of this copy on the page, and the
    "NOT LIVE" cover that the browser shows past :data:`STALE_S`. ``seq`` makes each copy
    differ from the last (so it is re-sent, restarting the clocks)."""
    when = "—" if state_time_s is None else (
        time.strftime("%H:%M:%S", time.localtime(state_time_s))
        + f".{int((state_time_s % 1) * 10)}")
    live = (f"<div style='background:{color};color:#fff;padding:4px 8px;border-radius:4px;"
            f"font-weight:600'>{_e(state_text)}<div style='font-weight:400;font-size:0.8em;"
            f"opacity:0.9'>state of {when} · on this page for <span class=vf-age></span>"
            f"</div></div>")
    stale = (f"<div class=vf-stale>NOT LIVE — this display stopped updating "
             f"<span class=vf-age></span> ago. Last state shown: {_e(state_text)} "
             f"(of {when}). Use E-STOP if in doubt.</div>")
    extra = ""
    if warning:  # e.g. SIM GROUND TRUTH — not for a real robot
        extra = ("<div style='background:#6a1b9a;color:#fff;padding:4px 8px;margin-top:4px;"
                 f"border-radius:4px;font-weight:700'>{_e(warning)}</div>")
    return (f"{_CSS}<div class=vf-banner data-seq='{int(seq)}' data-state='{_e(state_text)}'>"
            f"{live}{stale}</div>{extra}")


def same_host_js(api_url: str, path: str) -> str:
    """A JavaScript expression: ``path`` on the port of ``api_url`` under the host name the
    page was loaded from (``location``), for a form or link of the page to the API: the
    console answers to several names, and a request from a page loaded under one name to
    another is cross-site, which the API refuses."""
    u = urlsplit(api_url)
    port = u.port or (443 if u.scheme == "https" else 80)
    return f"location.protocol+'//'+location.hostname+':{int(port)}{path}'"


def estop_html(api_url: str) -> str:
    """The E-STOP: a form POSTing to ``{api_url}/api/estop`` into a hidden frame, fixed at
    the window's bottom left (independent of the websocket; see the module docstring).

    On submit the browser first points the form at the API's port under the name the page
    itself was loaded from (``location``): the console answers to several names
    (``localhost`` and ``127.0.0.1``, a machine's name and address), and a post from a page
    loaded under one name to another is cross-site, which the API refuses (and a page
    opened from another machine must not post to its own ``localhost``). ``api_url`` is the
    action where the page runs no script at all."""
    action = _e(f"{api_url.rstrip('/')}/api/estop")
    retarget = _e(f"this.action={same_host_js(api_url, '/api/estop')}")
    return (f"{_INERT_CSS}<form method=post action='{action}' target=vfconsole-estop "
            f"onsubmit=\"{retarget}\" "
            "style='position:fixed;left:12px;bottom:12px;z-index:2147483647;margin:0'>"
            f"<button type=submit aria-label='E-STOP' title='Hold the robot at once and latch "
            f"a fault (works without the 3D stream)' style='width:{ESTOP_WIDTH_PX}px;"
            f"height:{ESTOP_HEIGHT_PX}px;background:#d00000;color:#fff;font-size:30px;"
            "font-weight:800;letter-spacing:2px;border:4px solid #600;border-radius:10px;"
            "box-shadow:0 2px 10px rgba(0,0,0,.45);cursor:pointer'>E-STOP</button></form>"
            "<iframe name=vfconsole-estop title='E-STOP answer' "
            "style='display:none'></iframe>")
