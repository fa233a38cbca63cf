"""Networking for the console's servers: loopback checks, binding, free ports, URLs."""

from __future__ import annotations

import ipaddress
import socket

LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds only the loopback interface (127.0.0.0/8, ::1, localhost)."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: assume it reaches the network


class PortBusyError(OSError):
    """A port the console needs is taken (the message names it and the option to change)."""


def bind_socket(host: str, port: int, option: str):
    """A listening TCP socket on ``host:port``; :class:`PortBusyError` naming ``option``."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise PortBusyError(f"cannot listen on {host}:{port} ({exc.strerror}); another "
                            f"program (another vfconsole?) uses it: pass {option} "
                            "with a free port") from None
    sock.listen(128)
    return sock


def port_free(host: str, port: int) -> bool:
    """Whether ``host:port`` can be bound now (checked before the slow start-up steps)."""
    try:
        bind_socket(host, port, "").close()
    except PortBusyError:
        return False
    return True


def url_host(host: str) -> str:
    """``host`` as it goes in a URL (a wildcard bind is reached as localhost)."""
    if host in ("0.0.0.0", "::"):
        return "localhost"
    return f"[{host}]" if ":" in host else host
