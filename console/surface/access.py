"""Who may command the console: the operator in control, and which requests reach it at all.

Both faces (the viser page, ``console/ui``, and the REST API, ``console/api``) use this one
module, so the two servers apply the same rules (``docs/architecture.md``, the web console;
``docs/safety.md``):

* :class:`Client`: who sent a command — a page (its viser client id and address) or an API
  client (its address, and the name it gives in ``X-Client-Id``). Its :attr:`Client.source`
  is what the session records with every command and parameter change.
* :class:`OperatorControl`: exactly one client holds control. Every command from anyone
  else is refused (:class:`NotInControl`), except the e-stop, which is always accepted.
  Control is taken explicitly (``take(client, confirm=True)``); a change of holder releases
  Enable (the robot holds, no fault), so a new holder never inherits a moving robot.
* :class:`AccessPolicy`: the same-origin, Host and token rules for one console's servers,
  as pure functions of a request's headers (no server library here).
* :class:`RateLimiter`: a token bucket per client, for reads that must not disturb the loop.

Strings from the network are never trusted to be well formed: every check takes the raw
header value (or None) and answers a :class:`Refusal` (status and a reason) or None.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from .values import CommandError

#: Commands every client may send, in control or not (``docs/safety.md``).
ALWAYS_ALLOWED = frozenset({"estop"})


@dataclass(frozen=True)
class Client:
    """One client of the console.

    Attributes:
        via: ``"page"`` (a browser tab on the viser server) or ``"api"`` (the REST API).
        name: ``"page 3"`` (viser's client id) or ``"api"`` / ``"api <X-Client-Id>"``.
        address: the peer: ``"127.0.0.1:51234"`` for a page (its websocket), the host for an
            API client (each request comes from a new port).
    """

    via: str
    name: str
    address: str

    @property
    def source(self) -> str:
        """How a session records this client: ``"page 3 127.0.0.1:51234"``, ``"api 10.0.0.7"``
        (the first word says page or API)."""
        return f"{self.name} {self.address}"

    @property
    def label(self) -> str:
        """For people: ``"page 3 (127.0.0.1:51234)"``."""
        return f"{self.name} ({self.address})"

    @classmethod
    def page(cls, client_id: int, address: str) -> Client:
        return cls("page", f"page {int(client_id)}", address or "?")

    @classmethod
    def api(cls, host: str | None, client_name: str | None = None) -> Client:
        name = "api"
        if client_name:
            safe = "".join(c for c in str(client_name)[:40] if c.isalnum() or c in "-_.")
            name = f"api {safe}" if safe else "api"
        return cls("api", name, host or "?")


def source_name(source) -> str:
    """What a session records as the source: a :class:`Client`'s :attr:`~Client.source`, or
    the in-process caller's own word (``"trial"``, ``"shutdown"``, a test)."""
    return source.source if isinstance(source, Client) else str(source)


class NotInControl(CommandError):
    """A command from a client that does not hold control (the message says who does)."""


class OperatorControl:
    """Which client holds control; thread-safe.

    ``record(kind, **fields)``: called for every command decision and change of holder (the
    console writes them to the running session; None: nothing recorded). Listeners added
    with :meth:`subscribe` run after each change of holder as ``fn(previous, new)``, outside
    the lock.
    """

    def __init__(self, record: Callable | None = None, clock=time.time) -> None:
        self._lock = threading.Lock()
        self._holder: Client | None = None
        self._since: float | None = None
        self._clock = clock
        self.version = 0
        self.record = record
        self._listeners: list[Callable] = []

    @property
    def holder(self) -> Client | None:
        return self._holder

    def holds(self, client) -> bool:
        return isinstance(client, Client) and client == self._holder

    def subscribe(self, fn: Callable) -> None:
        self._listeners.append(fn)

    def doc(self, client: Client | None = None) -> dict:
        """``GET /api/control`` and the pages' control line: the holder (label, via) and
        since when (unix s); ``you`` when ``client`` is given."""
        h = self._holder
        out = {"holder": None if h is None else h.label,
               "holder_via": None if h is None else h.via,
               "since_unix_s": self._since if h is not None else None}
        if client is not None:
            out["you"] = client.label
            out["you_hold_control"] = client == h
        return out

    def take(self, client: Client, confirm: bool) -> bool:
        """``client`` takes control (``confirm`` must be True: taking control is a deliberate
        act). True when the holder changed; the previous holder becomes an observer."""
        if not isinstance(client, Client):
            raise CommandError("take control: only a page or an API client can hold control")
        if confirm is not True:
            raise CommandError("take control: confirm it ({\"confirm\": true}): the "
                               "current holder loses control and the robot holds")
        return self._set(client, "take")

    def release(self, client: Client) -> bool:
        """``client`` gives control up (nothing when it does not hold it)."""
        with self._lock:
            if client != self._holder:
                return False
        return self._set(None, "release", by=client)

    def gone(self, client: Client) -> bool:
        """``client`` went away (its page closed or lost its websocket): if it held control,
        nobody holds it now (and the robot holds)."""
        with self._lock:
            if client != self._holder:
                return False
        return self._set(None, "gone", by=client)

    def _set(self, new: Client | None, why: str, by: Client | None = None) -> bool:
        with self._lock:
            previous = self._holder
            if new == previous:
                return False
            self._holder = new
            self._since = self._clock() if new is not None else None
            self.version += 1
        self._record("control", reason=why, previous=None if previous is None
                     else previous.source, holder=None if new is None else new.source,
                     by=source_name(by) if by is not None else None)
        for fn in list(self._listeners):
            fn(previous, new)
        return True

    def authorize(self, source, command: str) -> None:
        """Refuse ``command`` unless ``source`` may send it now: the e-stop always, anything
        else only from the holder. An in-process caller (a plain string source: a script, a
        headless trial, the shutdown) passes. Every decision about a client is recorded."""
        if not isinstance(source, Client):
            return
        if command in ALWAYS_ALLOWED or source == self._holder:
            self._record("command", command=command, via=source.via, client=source.source,
                         accepted=True)
            return
        holder = self._holder
        why = (f"{command}: {holder.label} holds control" if holder is not None
               else f"{command}: nobody holds control")
        self._record("command", command=command, via=source.via, client=source.source,
                     accepted=False, reason=why)
        raise NotInControl(f"{why}; {source.label} is an observer (take control first)")

    def _record(self, kind: str, **fields) -> None:
        if self.record is not None:
            self.record(kind, **fields)


# ---------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class Refusal:
    """A request refused before it reaches the console: HTTP ``status`` and ``reason``."""

    status: int
    reason: str


def _hostname(host_header: str) -> str | None:
    """The host part of a ``Host`` header (``name``, ``1.2.3.4``, ``[::1]``; port dropped),
    lower case; None when it is not a plain host[:port]."""
    h = host_header.strip().lower()
    if not h or any(c in h for c in "/\\@ \t?#"):
        return None
    if h.startswith("["):
        end = h.find("]")
        if end < 0 or (len(h) > end + 1 and h[end + 1] != ":"):
            return None
        return h[:end + 1]
    if h.count(":") > 1:
        return None  # an IPv6 address without brackets is not a valid Host
    return h.split(":", 1)[0]


def cookie_value(token: str) -> str:
    """The page cookie for ``token``: HMAC-SHA256(token, "vfconsole page"), hex (the browser
    keeps this, not the token itself)."""
    return hmac.new(token.encode(), b"vfconsole page", hashlib.sha256).hexdigest()


def parse_cookies(header: str | None) -> dict[str, str]:
    """``name=value`` pairs of a ``Cookie`` header (malformed parts skipped)."""
    out: dict[str, str] = {}
    for part in (header or "").split(";"):
        name, sep, value = part.strip().partition("=")
        if sep and name:
            out.setdefault(name, value.strip().strip('"'))
    return out


@dataclass(frozen=True)
class AccessPolicy:
    """The request rules of one console's two servers.

    Attributes:
        hosts: the host names and addresses a ``Host`` header may carry (lower case, IPv6 in
            brackets): the bound address and its names.
        origins: the console's own origins (``scheme://host:port`` of the page and the API,
            for every allowed host); any other ``Origin`` is refused.
        token: when set, every request needs it: ``Authorization: Bearer``, ``X-API-Token``,
            the page cookie, or once ``?token=`` (which sets the cookie).
        cookie_name: the page cookie's name (per console: cookies ignore ports).
        secure: served over TLS (the cookie is then ``Secure``).
    """

    hosts: frozenset[str]
    origins: frozenset[str]
    token: str | None = None
    cookie_name: str = "vfconsole"
    secure: bool = False
    _cookie: str | None = field(default=None, compare=False)

    @classmethod
    def for_servers(cls, hosts: Iterable[str], ports: Iterable[int], *,
                    token: str | None = None, tls: bool = False,
                    cookie_name: str = "vfconsole") -> AccessPolicy:
        """The policy for servers on ``ports`` reached by the names ``hosts``."""
        names = frozenset(_norm_host(h) for h in hosts)
        scheme = "https" if tls else "http"
        origins = frozenset(f"{scheme}://{h}:{p}" for h in names for p in ports)
        return cls(names, origins, token, cookie_name, tls,
                   cookie_value(token) if token else None)

    @property
    def needs_token(self) -> bool:
        return self.token is not None

    def check_host(self, host_header: str | None) -> Refusal | None:
        """421 unless ``Host`` names this console (DNS rebinding sends a foreign name)."""
        name = _hostname(host_header or "")
        if name is None or name not in self.hosts:
            return Refusal(421, f"Host {host_header!r} is not this console's address "
                                f"(expected one of {', '.join(sorted(self.hosts))})")
        return None

    def check_origin(self, origin: str | None, fetch_site: str | None) -> Refusal | None:
        """403 for a foreign ``Origin`` (also ``null``) or ``Sec-Fetch-Site: cross-site``."""
        if (fetch_site or "").strip().lower() == "cross-site":
            return Refusal(403, "cross-site request refused (Sec-Fetch-Site: cross-site)")
        if origin is None:
            return None  # not sent by browsers for same-origin navigations; scripts
        o = origin.strip().lower().rstrip("/")
        if o not in self.origins:
            return Refusal(403, f"Origin {origin!r} is not this console: only its own pages "
                                "may command it")
        return None

    def token_ok(self, *, authorization: str | None = None, api_token: str | None = None,
                 cookie: str | None = None, query_token: str | None = None) -> bool:
        """Whether any of the credentials carries the token (constant-time compares)."""
        if self.token is None:
            return True
        given = []
        if authorization and authorization[:7].lower() == "bearer ":
            given.append(authorization[7:].strip())
        for g in (api_token, query_token):
            if g:
                given.append(g)
        if any(hmac.compare_digest(g.encode(), self.token.encode()) for g in given):
            return True
        c = parse_cookies(cookie).get(self.cookie_name)
        return bool(c) and hmac.compare_digest(c.encode(), (self._cookie or "").encode())

    def check(self, headers, *, query_token: str | None = None) -> Refusal | None:
        """Host, Origin and token checks of one request (``headers``: a case-insensitive
        mapping with ``.get``); the first refusal, or None."""
        return (self.check_host(headers.get("host"))
                or self.check_origin(headers.get("origin"), headers.get("sec-fetch-site"))
                or (None if self.token_ok(authorization=headers.get("authorization"),
                                          api_token=headers.get("x-api-token"),
                                          cookie=headers.get("cookie"),
                                          query_token=query_token)
                    else Refusal(401, "this console needs its token: log in with the link "
                                      "`vfconsole run` printed, or send Authorization: "
                                      "Bearer <token>")))

    def set_cookie_header(self) -> str:
        """The ``Set-Cookie`` value that logs a browser in (HttpOnly, SameSite=Strict)."""
        assert self._cookie is not None
        return (f"{self.cookie_name}={self._cookie}; Path=/; HttpOnly; SameSite=Strict"
                + ("; Secure" if self.secure else ""))


def login_page(message: str = "") -> str:
    """The login form both servers answer a browser without the token
    (``web_assets/login.html``): the token is sent once as ``?token=``, which sets the
    cookie and redirects to the same page without it."""
    import html
    import string
    from importlib import resources

    page = (resources.files("console.web_assets") / "login.html").read_text(encoding="utf-8")
    return string.Template(page).safe_substitute(message=html.escape(message))


def _norm_host(h: str) -> str:
    h = h.strip().lower()
    if ":" in h and not h.startswith("["):
        return f"[{h}]"
    return h


def query_param(target: str, name: str) -> str | None:
    """The first value of ``name`` in the query of a request target (``/?token=x``)."""
    from urllib.parse import parse_qs

    values = parse_qs(urlsplit(target).query).get(name)
    return values[0] if values else None


def without_query_param(target: str, name: str) -> str:
    """``target`` without ``name`` in its query (where a login redirects to)."""
    from urllib.parse import parse_qsl, urlencode

    parts = urlsplit(target)
    rest = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != name]
    path = parts.path or "/"
    return path + (f"?{urlencode(rest)}" if rest else "")


def with_query_param(target: str, name: str, value: str) -> str:
    """``target`` with ``name=value`` in its query (replacing any ``name`` there)."""
    from urllib.parse import urlencode

    rest = without_query_param(target, name)
    return rest + ("&" if "?" in rest else "?") + urlencode([(name, value)])


class RateLimiter:
    """A token bucket per key (a client): ``rate_hz`` sustained, ``burst`` at once."""

    def __init__(self, rate_hz: float, burst: float, clock=time.monotonic,
                 max_keys: int = 4096) -> None:
        if not (rate_hz > 0 and burst >= 1):
            raise ValueError(f"rate {rate_hz}/s, burst {burst}: both must be positive")
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()
        self._max_keys = max_keys
        self.refused = 0

    def allow(self, key: str) -> float:
        """0.0 when the request may go now, else the seconds until it could (Retry-After)."""
        now = self._clock()
        with self._lock:
            level, t = self._buckets.get(key, (self.burst, now))
            level = min(self.burst, level + (now - t) * self.rate_hz)
            if level >= 1.0:
                self._store(key, level - 1.0, now)
                return 0.0
            self._store(key, level, now)
            self.refused += 1
            return (1.0 - level) / self.rate_hz

    def _store(self, key: str, level: float, now: float) -> None:
        if key not in self._buckets and len(self._buckets) >= self._max_keys:
            self._buckets.clear()  # many distinct clients: start over rather than grow
        self._buckets[key] = (level, now)
