"""The viser server of the console: bound where asked, or refused (never silently moved).

viser 1.1 serves its page and WebSocket on one port and, when that port is busy, quietly
moves to the next free one (docs/architecture.md). An operator who opens ``http://127.0.0.1:8080``
would then see another program — or another console. :func:`open_server` compares the
port viser bound with the one asked for and refuses with :class:`PortInUseError` instead.

viser has no Origin check and no authentication: the caller binds loopback by default
(``host`` is passed through unchanged).
"""

from __future__ import annotations

import contextlib

import viser

from .viser_patches import apply_viser_patches, quiet_viser_banner

#: Name shown in the browser tab and the title bar.
TITLE = "vfconsole"
#: Brand colour (RGB 0..255) of the panels' buttons and sliders: a surgical teal.
BRAND_COLOR = (0, 110, 130)


class PortInUseError(OSError):
    """The requested port is taken; the message names it and the ``--port`` option."""


def open_server(host: str, port: int, *, verbose: bool = False) -> viser.ViserServer:
    """Start viser on exactly ``host:port`` and apply the console's theme.

    Args:
        host: interface to bind, kept as given (``"127.0.0.1"`` is the console's default).
        port: TCP port; 0 lets the OS pick one (tests).
        verbose: let viser print its banner and connection messages.
    Returns:
        The running server (stop it with ``server.stop()``).
    Raises:
        PortInUseError: viser could not bind ``port`` (it bound another one, now stopped).
    """
    apply_viser_patches()  # before the server makes its first message buffer
    with contextlib.nullcontext() if verbose else quiet_viser_banner():
        server = viser.ViserServer(host=host, port=port, label=TITLE, verbose=verbose)
    bound = server.get_port()
    if port != 0 and bound != port:
        server.stop()
        raise PortInUseError(f"port {port} is in use on {host}; pass --port with a free port")
    configure_theme(server)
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
