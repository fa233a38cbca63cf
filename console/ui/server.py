"""The viser server of the console: bound where asked, same-origin only, authenticated.

viser 1.1 serves its page and WebSocket on one port (``websockets.asyncio.server.serve``
with its own ``process_request`` for the page's files) and passes no ``origins=``, no
Host check and no TLS context to it. :func:`open_server` starts viser with
:func:`_guarded_serve` in place of ``websockets.asyncio.server.serve`` for the duration of
viser's start only (under a lock; viser's start returns once its server listens): the same
call with :class:`PageGate` in front of viser's ``process_request`` and, when given, the
TLS context. So every HTTP request for the page **and** every WebSocket upgrade is checked
at the handshake, before viser sees it: the console's own ``Host`` only (421), its own
``Origin`` only (403), the token where the console has one (401: the login page, or a
``?token=`` redirect that sets the cookie). Why this way (``docs/architecture.md``, the
web console): viser builds its ``serve(...)`` call inside a closure of its server thread,
so a subclass would have to copy that thread's code; a front server (a proxy) would leave
viser's own port open on loopback to any local process and double every frame. The wrapper
changes nothing else of the call, is checked (``open_server`` refuses to start when viser
no longer calls it) and is tested against a raw WebSocket client; ``pyproject.toml`` pins
viser to the minor version it was tested with.

viser also quietly moves to the next free port when its port is busy (an operator opening
``http://127.0.0.1:8080`` would then see another program — or another console).
:func:`open_server` compares the port viser bound with the one asked for and refuses with
:class:`PortInUseError` instead.
"""

from __future__ import annotations

import contextlib
import http
import ssl
import threading
from urllib.parse import urlsplit

import viser
import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.http11 import Response

from ..surface.access import (
    AccessPolicy,
    login_page,
    query_param,
    with_query_param,
    without_query_param,
)
from .viser_patches import apply_viser_patches, quiet_viser_banner

#: Name shown in the browser tab and the title bar.
TITLE = "vfconsole"
#: Brand colour (RGB 0..255) of the panels' buttons and sliders: a surgical teal.
BRAND_COLOR = (0, 110, 130)
#: Headers on every page response: no foreign page may frame the console and steer clicks.
FRAME_HEADERS = (("X-Frame-Options", "DENY"),
                 ("Content-Security-Policy", "frame-ancestors 'none'"),
                 ("X-Content-Type-Options", "nosniff"))

#: The page's query parameter that fixes its canvas pixel ratio (viser's dev setting).
PIXEL_RATIO_PARAM = "fixedDpr"

_START_LOCK = threading.Lock()


class PortInUseError(OSError):
    """The requested port is taken; the message names it and the ``--port`` option."""


class GuardNotInstalledError(RuntimeError):
    """viser did not start through ``websockets.asyncio.server.serve``: the Origin, Host and
    token checks could not be put in front of it, so the console does not start."""


def loopback_policy(port: int, token: str | None = None) -> AccessPolicy:
    """The policy of a page on 127.0.0.1:``port`` (tests and the default bind)."""
    return AccessPolicy.for_servers(["127.0.0.1", "localhost", "::1"], [port], token=token)


class PageGate:
    """``process_request`` for viser's server: ``policy`` first, then viser's own handler.

    Counts what it refused (``refused``: status → count) for tests and the status.
    ``page_pixel_ratio`` (set by the scene, :class:`~console.ui.scene.SceneDetail`): a request
    for the page without :data:`PIXEL_RATIO_PARAM` is redirected to the same page with it, so
    every page draws its canvas at that ratio (None: the browser's own).
    """

    def __init__(self, policy: AccessPolicy) -> None:
        self.policy = policy
        self.refused: dict[int, int] = {}
        self.page_pixel_ratio: float | None = None

    def wrap(self, viser_handler):
        def process_request(connection, request):
            response = self.check(request)
            if response is not None:
                return response
            response = viser_handler(connection, request) if viser_handler else None
            if response is not None:
                for k, v in FRAME_HEADERS:
                    response.headers[k] = v
            return response

        return process_request

    def check(self, request) -> Response | None:
        """The refusal (or the login redirect) of ``request``, or None to let it through."""
        headers = request.headers
        upgrade = headers.get("Upgrade", "").lower() == "websocket"
        path = request.path
        token = query_param(path, "token") if "?" in path else None
        refusal = self.policy.check(headers, query_token=token)
        if refusal is not None:
            self.refused[refusal.status] = self.refused.get(refusal.status, 0) + 1
            if refusal.status == 401 and not upgrade:
                return _response(401, login_page("Wrong token." if token else "").encode(),
                                 "text/html; charset=utf-8")
            return _response(refusal.status, (refusal.reason + "\n").encode(),
                             "text/plain; charset=utf-8")
        if token and self.policy.needs_token and not upgrade:
            # Logged in with ?token=: the cookie, and the page without the token in its URL.
            return _response(303, b"", "text/plain", [
                ("Location", without_query_param(path, "token")),
                ("Set-Cookie", self.policy.set_cookie_header())])
        if (self.page_pixel_ratio is not None and not upgrade and urlsplit(path).path == "/"
                and query_param(path, PIXEL_RATIO_PARAM) is None):
            return _response(303, b"", "text/plain", [("Location", with_query_param(
                path, PIXEL_RATIO_PARAM, f"{self.page_pixel_ratio:g}"))])
        return None


def _response(status: int, body: bytes, ctype: str, extra=()) -> Response:
    headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                       *extra, *FRAME_HEADERS])
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


@contextlib.contextmanager
def _guarded_serve(gate: PageGate, tls: ssl.SSLContext | None):
    """``websockets.asyncio.server.serve`` replaced, for the ``with`` block, by the same call
    with ``gate`` in front of its ``process_request`` and ``ssl=tls``; yields the list of
    calls made (viser retries on the next port when one is busy: one entry per try)."""
    original = websockets.asyncio.server.serve
    calls: list[tuple] = []

    def serve(handler, host=None, port=None, *, process_request=None, **kwargs):
        calls.append((host, port))
        if tls is not None:
            kwargs["ssl"] = tls
        return original(handler, host, port, process_request=gate.wrap(process_request),
                        **kwargs)

    websockets.asyncio.server.serve = serve
    try:
        yield calls
    finally:
        websockets.asyncio.server.serve = original


def open_server(host: str, port: int, *, policy: AccessPolicy | None = None,
                tls: ssl.SSLContext | None = None, verbose: bool = False) -> viser.ViserServer:
    """Start viser on exactly ``host:port`` behind the page gate and apply the theme.

    Args:
        host: interface to bind, kept as given (``"127.0.0.1"`` is the console's default).
        port: TCP port; 0 lets the OS pick one (tests).
        policy: Host/Origin/token rules (None: :func:`loopback_policy` of the bound port).
        tls: serve HTTPS and WSS with this context (``--tls-cert``/``--tls-key``).
        verbose: let viser print its banner and connection messages.
    Returns:
        The running server (stop it with ``server.stop()``); ``server.vf_gate`` is its gate.
    Raises:
        PortInUseError: viser could not bind ``port`` (it bound another one, now stopped).
        GuardNotInstalledError: this viser does not start through the call the gate wraps.
    """
    apply_viser_patches()  # before the server makes its first message buffer
    gate = PageGate(policy or loopback_policy(port))
    if gate.policy.needs_token:
        login_page()  # the login form must be installed: fail now, not at a browser's visit
    with (_START_LOCK, _guarded_serve(gate, tls) as calls,
          contextlib.nullcontext() if verbose else quiet_viser_banner()):
        server = viser.ViserServer(host=host, port=port, label=TITLE, verbose=verbose)
    if not calls:
        server.stop()
        raise GuardNotInstalledError(
            f"viser {viser.__version__} did not start through websockets.asyncio.server."
            "serve: the Origin/Host/token checks cannot be installed (vfconsole is tested "
            "with viser 1.1.x; see pyproject.toml)")
    bound = server.get_port()
    if port != 0 and bound != port:
        server.stop()
        raise PortInUseError(f"port {port} is in use on {host}; pass --port with a free port")
    if policy is None and port == 0:
        gate.policy = loopback_policy(bound)
    server.vf_gate = gate
    configure_theme(server)
    # No shadow maps: no node casts a shadow, and each shadow-casting light re-draws the whole
    # scene per frame, which a page without a GPU (software WebGL) pays in seconds.
    server.scene.configure_default_lights(enabled=True, cast_shadow=False)
    return server


def configure_theme(server: viser.ViserServer) -> None:
    """Light theme, console brand colour, no viser logo or share button, wide panel."""
    server.gui.configure_theme(
        titlebar_content=None,
        control_width="large",
        dark_mode=False,
        show_logo=False,
        show_share_button=False,
        brand_color=BRAND_COLOR,
    )
