"""Networking for the console's servers: loopback checks, binding, free ports, URLs, the
names a ``Host`` header may carry."""

from __future__ import annotations

import errno
import ipaddress
import socket

#: The binds that need no token (docs/architecture.md, the web console): 127.0.0.1, ::1 and
#: their name. Every other address does, 127.0.0.2 included: another user of the machine
#: (or another machine) is then meant to reach the console.
LOOPBACK_BINDS = ("127.0.0.1", "::1", "localhost")
WILDCARD_BINDS = ("0.0.0.0", "::", "")


def is_loopback(host: str) -> bool:
    """Whether ``host`` is one of :data:`LOOPBACK_BINDS` (the binds that need no token)."""
    if host in LOOPBACK_BINDS:
        return True
    try:
        return ipaddress.ip_address(host) in (ipaddress.ip_address("127.0.0.1"),
                                              ipaddress.ip_address("::1"))
    except ValueError:
        return False  # another host name: assume it reaches the network


def host_names(host: str, extra=()) -> list[str]:
    """The names a request's ``Host`` header may carry for a server bound to ``host``: the
    address itself, ``localhost`` for a loopback bind, the machine's names and addresses
    for a wildcard bind, and ``extra`` (``--allow-host``: e.g. the DNS name of a TLS
    certificate). IPv6 addresses in brackets, all lower case."""
    names = {host.lower()}
    if host in ("127.0.0.1", "::1", "localhost"):
        names |= {"localhost", "127.0.0.1", "::1"}
    if host in WILDCARD_BINDS:
        names.discard(host)
        names |= {"localhost", "127.0.0.1", "::1"}
        hostname = socket.gethostname()
        names |= {hostname.lower(), socket.getfqdn().lower()}
        try:
            names |= {str(info[4][0]).lower() for info in socket.getaddrinfo(hostname, None)}
        except OSError:
            pass  # no resolvable address: the names above and --allow-host
    names |= {str(e).strip().lower() for e in extra if str(e).strip()}
    return sorted(f"[{n}]" if ":" in n and not n.startswith("[") else n for n in names if n)


class BindError(OSError):
    """The console cannot listen where it was asked (a bad port or host); the message says
    which option to change."""


class PortBusyError(BindError):
    """A port the console needs is taken (the message names it and the option to change)."""


def bind_socket(host: str, port: int, option: str):
    """A listening TCP socket on ``host:port``; :class:`PortBusyError` naming ``option``."""
    check_port(port, option)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except socket.gaierror as exc:
        sock.close()
        raise BindError(f"--host {host}: cannot resolve it ({exc.strerror}); pass an address "
                        "of this machine, e.g. 127.0.0.1") from None
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortBusyError(f"cannot listen on {host}:{port} ({exc.strerror}); another "
                                f"program (another vfconsole?) uses it: pass {option} "
                                "with a free port") from None
        if exc.errno == errno.EADDRNOTAVAIL:
            raise BindError(f"--host {host}: not an address of this machine "
                            f"({exc.strerror})") from None
        if exc.errno == errno.EACCES:
            raise BindError(f"cannot listen on {host}:{port} ({exc.strerror}): ports below "
                            f"1024 need root; pass {option} with a port of 1024 or more") \
                from None
        raise BindError(f"cannot listen on {host}:{port} ({exc.strerror})") from None
    sock.listen(128)
    return sock


def check_port(port, option: str = "--port") -> int:
    """``port`` if it is a TCP port (0..65535; 0: the OS picks one), else BindError naming
    ``option``."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise BindError(f"{option} {port!r}: a TCP port is an integer in 1..65535")
    return port


def port_free(host: str, port: int) -> bool:
    """Whether ``host:port`` can be bound now (checked before the slow start-up steps);
    BindError when it never could (a bad port, an unknown host)."""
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
