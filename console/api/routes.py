"""The REST API (FastAPI), served in the console process beside the viser scene.

Every route calls the same :class:`~console.surface.Console` methods as the panels, so a change
through the API shows up in the sliders and vice versa. Parameter documents are validated
by :meth:`Console.update_params`; a refused value answers **422** with the message naming
the field (``{"detail": "..."}``). OpenAPI docs are served at ``/docs`` and ``/redoc`` from
files installed with the package (no CDN: an operating room has no internet; schema at
``/openapi.json``).

Every request passes :class:`~console.api.guard.RequestGuard` first: the console's own
``Host`` and ``Origin`` only, the token beyond 127.0.0.1 and ::1, ``application/json`` on
every state-changing route, and a per-client budget of reads (``docs/architecture.md``,
the web console).

One operator in control (:class:`~console.surface.access.OperatorControl`): an API client is
``api <X-Client-Id>`` from its address; it takes control with ``POST /api/control/take``
``{"confirm": true}``. Every state-changing route but ``/api/estop`` answers **409** to a
client that does not hold control, naming who does. ``/api/estop`` is always accepted.

Reads serve a snapshot (JSON encoded once per ``read_cache_s``, shared by every client; the
status, parameters, anatomies and trial are answered on the event loop, without a worker
thread), so a flood of ``GET /api/status`` costs the loop little beyond the budget's
refusals.

Routes::

    GET  /api/status       state, faults, loop stats, stream ages, nearest anatomy, control
    GET  /api/control      who holds control (and who you are); POST /api/control/take
                           {"confirm": true} | /api/control/release
    GET  /api/anatomies    segments: name, label, colour, drillable, critical
    GET  /api/params       live parameters (the Virtual fixture panel)
    PUT  /api/params       partial parameter document; 422 on bad values
    POST /api/enable | /api/disable | /api/estop | /api/estop/release | /api/faults/ack
    GET  /api/trial        trial metrics (drilled volume, damage, minimum distances)
    GET|POST /api/replay   replay position, play/pause, speed, seek (``--replay`` only)
    GET  /api/session      recording state; POST /api/session/start|stop|note
    GET  /api/sessions     recorded sessions; POST /api/sessions/report -> /reports/<file>
    POST /api/hand         {"p_image_mm": [x, y, z]} virtual-hand target; /api/hand/reset
    GET  /api/calibration  the wizard (every step), the calibration in force, fixture_allowed
    POST /api/calibration/<action>  start | accept | refuse | retry | finish | undo |
                           restart ({"step": name}) | simulate (simulator) | apply;
                           a refused action answers 422 with why

Sessions: ids are folder names (or unique prefixes) inside the sessions folder, never paths
(422 with the reason); a read-only sessions folder answers 409, a full one 507.
"""

from __future__ import annotations

import json
import re
import string
import threading
import time
from importlib import resources
from typing import Annotated, Any

from fastapi import Body, Depends, FastAPI, HTTPException, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

from ..surface import CommandError, Console
from ..surface.access import AccessPolicy, Client, NotInControl, RateLimiter
from ..surface.values import as_number
from .guard import RequestGuard

#: Reads each client may make per second (sustained) and at once.
READS_PER_S = 20.0
READS_BURST = 40.0
#: How old a read's snapshot may be (s): the status is encoded at most this often.
READ_CACHE_S = 0.1
#: A report's file name (written by POST /api/sessions/report).
REPORT_NAME = re.compile(r"report-[A-Za-z0-9_.-]{1,200}\.html")


def web_assets_dir():
    """The packaged ``web_assets`` folder (found through the installed package, not the
    working directory)."""
    return resources.files("console.web_assets")


def docs_assets_dir():
    """Swagger UI's and ReDoc's files, installed with the ``fastapi-offline`` package."""
    return resources.files("fastapi_offline") / "static"


def loopback_policy(ports=(), token: str | None = None) -> AccessPolicy:
    """The policy of a console on 127.0.0.1 (also what ``make_api`` uses when given none:
    tests' ``TestClient`` sends ``Host: testserver``, which it then allows too)."""
    return AccessPolicy.for_servers(["127.0.0.1", "localhost", "::1", "testserver"],
                                    ports or (80,), token=token)


class ReadCache:
    """JSON bodies of reads, encoded at most once per ``max_age_s`` and shared: concurrent
    requests for a stale entry wait for one computation instead of each doing it.

    :meth:`clear` (after every command, before its answer is sent: ``make_api``'s
    middleware) starts a new generation: a body computed in an older one (also a read that
    raced the command) is never served again, so no read after a command's answer shows the
    state from before it."""

    def __init__(self, max_age_s: float) -> None:
        self.max_age_s = float(max_age_s)
        self._entries: dict[str, tuple[float, bytes, int]] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self._gen = 0
        self.computed = 0

    def _fresh(self, hit) -> bool:
        return (hit is not None and hit[2] == self._gen
                and time.monotonic() - hit[0] <= self.max_age_s)

    def get(self, key: str, compute) -> tuple[bytes, float]:
        """(the body, when it was computed: ``time.monotonic()``)."""
        hit = self._entries.get(key)
        if self._fresh(hit):
            return hit[1], hit[0]
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            hit = self._entries.get(key)
            if self._fresh(hit):
                return hit[1], hit[0]
            gen, t = self._gen, time.monotonic()
            body = json.dumps(compute(), allow_nan=False).encode()
            self.computed += 1
            self._entries[key] = (t, body, gen)
            return body, t

    def clear(self) -> None:
        """A command changes something: the next read computes afresh."""
        self._gen += 1
        self._entries.clear()


def api_client(request: Request) -> Client:
    """The API client of ``request``: its address and the name it gives in X-Client-Id."""
    host = request.client.host if request.client is not None else None
    return Client.api(host, request.headers.get("x-client-id"))


#: A route's API client (a module-level alias: route annotations are read from here).
ClientDep = Annotated[Client, Depends(api_client)]


#: What the docs pages may load: this server only (ReDoc's bundle links its logo from a CDN; an
#: operator's console must work, and must not call out, without the internet). Inline styles
#: and the pages' own inline start-up scripts are theirs; ReDoc searches in a blob: worker.
DOCS_CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
            "script-src 'self' 'unsafe-inline'; worker-src 'self' blob:; font-src 'self' data:; "
            "connect-src 'self'; frame-ancestors 'none'")


def _offline(page: HTMLResponse) -> HTMLResponse:
    """``page`` with :data:`DOCS_CSP`: the browser requests nothing from another host."""
    page.headers["Content-Security-Policy"] = DOCS_CSP
    return page


def make_api(console: Console, *, policy: AccessPolicy | None = None,
             token: str | None = None, viewer_url: str = "",
             reads: RateLimiter | None | bool = True,
             read_cache_s: float = READ_CACHE_S) -> FastAPI:
    """The FastAPI application over ``console``, behind :class:`RequestGuard`.

    ``policy``: the Host/Origin/token rules (None: :func:`loopback_policy` with ``token``).
    ``viewer_url``: the viser page, linked from the landing page ``/``. ``reads``: the
    per-client read budget (True: :data:`READS_PER_S`, burst :data:`READS_BURST`; None or
    False: unlimited). ``read_cache_s``: how old a read's snapshot may be (0: fresh).
    """
    policy = policy or loopback_policy(token=token)
    if reads is True:
        reads = RateLimiter(READS_PER_S, READS_BURST)
    app = FastAPI(title="vfconsole API",
                  description="Operator console for SDF virtual-fixture robot drilling. "
                              "Units: mm, N, s, rad; image frame LPS. One client holds "
                              "control (POST /api/control/take); E-STOP always works.",
                  version="0.1.0", docs_url=None, redoc_url=None)
    cache = ReadCache(read_cache_s)
    app.state.read_cache = cache
    app.state.policy = policy
    operator = console.operator

    def read(key: str, compute) -> Response:
        body, at = cache.get(key, compute)
        # How long ago this body was composed (its ages, e.g. streams.snapshot_age_ms, are
        # as of then): the snapshot is that much older now.
        cached_ms = max(0.0, (time.monotonic() - at) * 1e3)
        return Response(content=body, media_type="application/json",
                        headers={"X-Cached-Ms": f"{cached_ms:.1f}"})

    @app.middleware("http")
    async def clear_after_changes(request: Request, call_next):
        response = await call_next(request)
        if request.method not in ("GET", "HEAD", "OPTIONS"):
            cache.clear()  # before the answer reaches the client (see ReadCache)
        return response

    def refused(exc: CommandError) -> HTTPException:
        status = 409 if isinstance(exc, NotInControl) else 422
        return HTTPException(status_code=status, detail=str(exc))

    def authorize(client: Client, command_name: str) -> None:
        try:
            operator.authorize(client, command_name)
        except NotInControl as exc:
            raise refused(exc) from None

    def command(fn, client: Client) -> dict:
        try:
            fn(client)
        except CommandError as exc:
            raise refused(exc) from None
        return console.status()

    @app.get("/api/status")
    async def get_status() -> Response:
        """Operating and safety state, faults, loop statistics, stream ages, nearest anatomy,
        who holds control (a snapshot at most ``read_cache_s`` old)."""
        return read("status", console.status)

    @app.get("/api/control")
    def get_control(client: ClientDep) -> dict:
        """Who holds control, and who you are (``you``, ``you_hold_control``)."""
        return operator.doc(client)

    @app.post("/api/control/take")
    def post_control_take(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"confirm": True}])] = None) -> dict:
        """Take control (``{"confirm": true}``): the holder, a page or another client,
        becomes an observer; Enable is released (the robot holds, no fault)."""
        confirm = doc.get("confirm") if isinstance(doc, dict) else None
        try:
            operator.take(client, confirm)
        except CommandError as exc:
            raise refused(exc) from None
        return operator.doc(client)

    @app.post("/api/control/release")
    def post_control_release(client: ClientDep) -> dict:
        """Give control up (nobody holds it then; the robot holds)."""
        operator.release(client)
        return operator.doc(client)

    @app.get("/api/anatomies")
    async def get_anatomies() -> Response:
        """Every segment with its colour and whether it has a distance field (critical)."""
        return read("anatomies", console.anatomies)

    @app.get("/api/params")
    async def get_params() -> Response:
        """The live parameters (as applied by the loop)."""
        return read("params", console.params_doc)

    @app.put("/api/params")
    def put_params(client: ClientDep, doc: Annotated[Any, Body(examples=[{"anatomies": {
            "Facial Nerve": {"tau0_mm": 1.0, "tauf_mm": 4.0, "lam": 1.0}}}])]) -> dict:
        """Change parameters (partial document, same schema as GET). Validated as a whole:
        a bad value changes nothing and answers 422 naming the field. Only the fields given
        change: a concurrent change of another field is kept."""
        try:
            return console.update_params(doc, source=client)
        except CommandError as exc:
            raise refused(exc) from None

    @app.post("/api/enable")
    def post_enable(client: ClientDep) -> dict:
        """Press enable (refused by the safety layer while a condition is present)."""
        return command(console.enable, client)

    @app.post("/api/disable")
    def post_disable(client: ClientDep) -> dict:
        """Release enable: the robot holds at once."""
        return command(console.disable, client)

    @app.post("/api/estop")
    def post_estop(client: ClientDep) -> dict:
        """Engage the e-stop: hold and latch a fault. Accepted from every client."""
        return command(console.estop, client)

    @app.post("/api/estop/release")
    def post_estop_release(client: ClientDep) -> dict:
        """Release the e-stop button (the fault stays latched until acknowledged)."""
        return command(console.release_estop, client)

    @app.post("/api/faults/ack")
    def post_ack(client: ClientDep) -> dict:
        """Acknowledge the latched fault."""
        return command(console.acknowledge, client)

    @app.get("/api/trial")
    async def get_trial() -> Response:
        """Trial metrics so far."""
        return read("trial", console.trial)

    @app.post("/api/hand")
    def post_hand(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"p_image_mm": [0.0, 0.0, 10.0]}])]) -> dict:
        """Virtual hand (simulator): pull the burr toward ``p_image_mm`` (image frame, mm)."""
        authorize(client, "hand")
        p = doc.get("p_image_mm") if isinstance(doc, dict) else None
        if not isinstance(p, list) or len(p) != 3:
            raise HTTPException(status_code=422, detail="p_image_mm must be [x, y, z] in mm")
        try:
            p = [as_number(v, f"p_image_mm[{i}]") for i, v in enumerate(p)]
            console.set_hand_image(p)
        except CommandError as exc:
            raise refused(exc) from None
        return {"p_image_mm": p}

    @app.post("/api/hand/reset")
    def post_hand_reset(client: ClientDep) -> dict:
        """Put the virtual hand on the burr (no pull)."""
        authorize(client, "hand_reset")
        console.reset_hand()
        return {"p_image_mm": None}

    def calibration():
        cal = getattr(console, "calibration", None)
        if cal is None:
            raise HTTPException(status_code=404, detail="this console has no calibration "
                                "wizard (a replay)")
        return cal

    @app.get("/api/calibration")
    def get_calibration() -> Response:
        """The calibration wizard's snapshot (every step: state, instruction, progress,
        counts, quality, problems, live numbers), the calibration in force and
        ``fixture_allowed``."""
        cal = calibration()
        return read("calibration", cal.snapshot)

    @app.post("/api/calibration/{action}")
    def post_calibration(action: str, client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"reason": "the drill slipped"}])] = None) -> dict:
        """A wizard action (``start``, ``accept``, ``refuse`` {reason}, ``retry``
        {settings}, ``finish``, ``undo``, ``restart`` {step}, ``simulate``, ``apply``);
        the snapshot after it. Refused (a failing step's accept, a wrong state): 422."""
        from ..calibration.errors import CalibrationError
        from ..surface.calibration import ACTIONS

        cal = calibration()
        if action not in ACTIONS:
            raise HTTPException(status_code=404, detail=f"no calibration action {action!r}; "
                                f"valid: {', '.join(ACTIONS)}")
        authorize(client, f"calibration_{action}")
        doc = doc if isinstance(doc, dict) else {}
        kw = {k: doc[k] for k in ("reason", "step") if k in doc}
        if "settings" in doc:
            if not isinstance(doc["settings"], dict):
                raise HTTPException(status_code=422, detail=f"settings: {doc['settings']!r}: "
                                    "expected an object of the step's settings")
            kw["settings"] = doc["settings"]
        try:
            return cal.action(action, client.source, **kw)
        except (CalibrationError, ValueError, TypeError) as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    @app.get("/api/replay")
    def get_replay() -> dict:
        """The replay's position, length, play state and speed (404 when not a replay)."""
        if not hasattr(console, "replay_status"):
            raise HTTPException(status_code=404, detail="not a replay (vfconsole run --replay)")
        return console.replay_status()

    @app.post("/api/replay")
    def post_replay(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"playing": True, "speed": 2.0}])]) -> dict:
        """Play/pause, speed (0.1..16) and seek (``t_s`` from the start) of a replay."""
        if not hasattr(console, "replay_status"):
            raise HTTPException(status_code=404, detail="not a replay (vfconsole run --replay)")
        authorize(client, "replay")
        try:
            return console.control(doc)
        except CommandError as exc:
            raise refused(exc) from None

    def sessions():
        live = getattr(console, "sessions", None)
        if live is None:
            raise HTTPException(status_code=404, detail="this console does not record "
                                "(a replay)")
        return live

    def session_call(fn, *args):
        from ..session import SessionError
        from ..surface.recording import StorageError

        try:
            return fn(*args)
        except NotInControl as exc:
            raise refused(exc) from None
        except StorageError as exc:
            raise HTTPException(status_code=409 if exc.kind == "not_writable" else 507,
                                detail=str(exc)) from None
        except (SessionError, ValueError) as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    @app.get("/api/session")
    def get_session() -> dict:
        """Whether a session is being recorded, its folder, samples and drops."""
        return sessions().status()

    @app.post("/api/session/start")
    def post_session_start(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"name": "cadaver-3-left", "subject": "surgeon A", "notes": "VF on"}])] = None
                           ) -> dict:
        """Start recording a session (``name``, optional ``subject`` (who drills, for the
        report's per-subject rows; default: the name) and ``notes``). A bad name: 422 with
        the reason; a read-only sessions folder: 409; a full one: 507."""
        doc = doc if isinstance(doc, dict) else {}
        for key in ("name", "notes", "subject"):
            if key in doc and not (isinstance(doc[key], str)
                                   or (key == "subject" and doc[key] is None)):
                raise HTTPException(status_code=422, detail=f"{key}: expected a text, got "
                                    f"{str(doc[key])[:40]}")
        folder = session_call(sessions().start, doc.get("name", "session"),
                              doc.get("notes", ""), client, doc.get("subject") or None)
        return {"folder": str(folder), **sessions().status()}

    @app.post("/api/session/stop")
    def post_session_stop(client: ClientDep) -> dict:
        """Stop the recording (the end marker and final meta are written)."""
        session_call(sessions().stop, client)
        return sessions().status()

    @app.post("/api/session/note")
    def post_session_note(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"text": "bleeding"}])]) -> dict:
        """An operator note in the running session (fsynced before the answer)."""
        text = doc.get("text") if isinstance(doc, dict) else None
        if not isinstance(text, str):
            raise HTTPException(status_code=422, detail="text must be a string")
        session_call(sessions().note, text, client)
        return sessions().status()

    @app.get("/api/sessions")
    def get_sessions() -> Response:
        """The recorded sessions, newest first."""
        live = sessions()
        return read("sessions", live.list)

    @app.post("/api/sessions/report")
    def post_report(client: ClientDep, doc: Annotated[Any, Body(examples=[
            {"ids": ["20261215-101500-a"]}])]) -> dict:
        """Write the HTML report of sessions ``ids`` (folder names or unique prefixes in the
        sessions folder; never paths: 422); its path and URL (``/reports/...``)."""
        ids = doc.get("ids") if isinstance(doc, dict) else None
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise HTTPException(status_code=422, detail="ids must be a list of session ids")
        path = session_call(sessions().report, ids, client)
        return {"path": str(path), "url": f"/reports/{path.name}"}

    @app.get("/reports/{name}", response_class=HTMLResponse)
    def get_report(name: str) -> str:
        """A report written by ``POST /api/sessions/report`` (self-contained HTML)."""
        live = sessions()
        if not REPORT_NAME.fullmatch(name):
            raise HTTPException(status_code=404, detail=f"no report {name[:80]!r}")
        path = (live.root / name).resolve()
        if path.parent != live.root.resolve() or not path.is_file():
            raise HTTPException(status_code=404, detail=f"no report {name!r}")
        return path.read_text(encoding="utf-8")

    assets = web_assets_dir()

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> str:
        page = string.Template((assets / "index.html").read_text(encoding="utf-8"))
        return page.safe_substitute(viewer_url=viewer_url or "#", source=console.source,
                                    backend=console.options.backend)

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return _offline(get_swagger_ui_html(openapi_url="/openapi.json", title="vfconsole API",
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/assets/favicon.svg",
                                   swagger_ui_parameters={"validatorUrl": None}))

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return _offline(get_redoc_html(
            openapi_url="/openapi.json", title="vfconsole API",
            redoc_js_url="/docs-assets/redoc.standalone.js",
            redoc_favicon_url="/assets/favicon.svg", with_google_fonts=False))

    app.mount("/assets", StaticFiles(directory=str(assets)), name="assets")
    app.mount("/docs-assets", StaticFiles(directory=str(docs_assets_dir())), name="docs-assets")
    app.add_middleware(RequestGuard, policy=policy, reads=reads or None)
    return app
