"""The API's front door: every request passes :class:`RequestGuard` before any route.

A pure ASGI middleware (cheap: a refused request costs no routing, no validation, no JSON
encoding), in this order (``docs/architecture.md``, the web console):

1. ``Host`` must name this console (:meth:`AccessPolicy.check_host`): **421** otherwise (DNS
   rebinding).
2. ``Origin`` must be one of the console's own origins and ``Sec-Fetch-Site`` not
   ``cross-site``: **403** otherwise.
3. The token, when the console has one (any bind beyond 127.0.0.1 and ::1): ``Authorization:
   Bearer``, ``X-API-Token`` or the page cookie; a browser may log in once with ``?token=``
   on a GET (a redirect without it, setting the HttpOnly, SameSite=Strict cookie): **401**
   otherwise, with a small login page for a browser.
4. A state-changing method (anything but GET, HEAD, OPTIONS) must carry
   ``Content-Type: application/json``: a cross-site "simple" request (a form, ``text/plain``)
   cannot, so none reaches a route: **415** otherwise. The one exception is the page's
   E-STOP form (``POST /api/estop`` as a form), which can only stop the robot.
5. Reads (GET, HEAD) are rate-limited per client address (:class:`RateLimiter`): **429** with
   ``Retry-After`` beyond the budget, so a flood of status requests cannot starve the loop.

Every answer carries ``X-Frame-Options: DENY`` and ``Content-Security-Policy:
frame-ancestors 'none'`` (no foreign page may frame the console and steer clicks).
"""

from __future__ import annotations

import json
import math

from ..surface.access import (
    AccessPolicy,
    RateLimiter,
    login_page,
    query_param,
    without_query_param,
)

SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
#: The one state change a plain HTML form may make: the page's E-STOP, which must work while
#: the page's websocket is stalled (docs/architecture.md). It can only stop the robot, and
#: Host, Origin and the token are checked as for every request.
ESTOP_PATH = "/api/estop"
ESTOP_FORM_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data", "")
FRAME_HEADERS = [(b"x-frame-options", b"DENY"),
                 (b"content-security-policy", b"frame-ancestors 'none'"),
                 (b"x-content-type-options", b"nosniff")]


def _headers(scope) -> dict[str, str]:
    """The request's headers, names lower case (the first of repeated ones)."""
    out: dict[str, str] = {}
    for k, v in scope.get("headers", ()):
        out.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
    return out


class RequestGuard:
    """ASGI middleware applying ``policy`` and ``reads`` (the per-client GET budget, None:
    unlimited) to ``app``."""

    def __init__(self, app, policy: AccessPolicy, reads: RateLimiter | None) -> None:
        self.app = app
        self.policy = policy
        self.reads = reads

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        method = scope.get("method", "GET")
        target = scope.get("path", "/") + (
            "?" + scope["query_string"].decode("latin-1") if scope.get("query_string") else "")
        query_token = query_param(target, "token") if scope.get("query_string") else None
        refusal = self.policy.check(headers, query_token=query_token)
        if refusal is not None:
            wants_page = method == "GET" and "text/html" in headers.get("accept", "")
            if refusal.status == 401 and wants_page:
                msg = "Wrong token." if query_token else ""
                await _send(send, 401, login_page(msg).encode(), "text/html")
            else:
                await _send_json(send, refusal.status, refusal.reason)
            return
        if query_token and self.policy.needs_token and method == "GET":
            # Logged in with ?token=: keep it out of the address bar and the history.
            await _send(send, 303, b"", "text/plain", [
                (b"location", without_query_param(target, "token").encode("latin-1")),
                (b"set-cookie", self.policy.set_cookie_header().encode("latin-1"))])
            return
        if method not in SAFE_METHODS:
            ctype = headers.get("content-type", "").split(";", 1)[0].strip().lower()
            estop_form = (method == "POST" and scope.get("path") == ESTOP_PATH
                          and ctype in ESTOP_FORM_TYPES)
            if ctype != "application/json" and not estop_form:
                await _send_json(send, 415, f"{method} needs Content-Type: application/json "
                                 f"(got {ctype or 'none'}): a cross-site form cannot send it")
                return
        elif self.reads is not None and method in ("GET", "HEAD"):
            client = scope.get("client") or ("?", 0)
            wait_s = self.reads.allow(str(client[0]))
            if wait_s > 0:
                await _send_json(send, 429, "too many reads from this client: the status is "
                                 "a snapshot refreshed a few times a second",
                                 [(b"retry-after", str(max(1, math.ceil(wait_s))).encode())])
                return

        async def send_with_frame_headers(message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": list(message.get("headers", []))
                           + FRAME_HEADERS}
            await send(message)

        await self.app(scope, receive, send_with_frame_headers)


async def _send(send, status: int, body: bytes, ctype: str, extra=()) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", ctype.encode()),
                            (b"content-length", str(len(body)).encode()),
                            *extra, *FRAME_HEADERS]})
    await send({"type": "http.response.body", "body": body})


async def _send_json(send, status: int, detail: str, extra=()) -> None:
    await _send(send, status, json.dumps({"detail": detail}).encode(), "application/json",
                extra)
