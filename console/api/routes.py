"""The REST API (FastAPI), served in the console process beside the viser scene.

Every route calls the same :class:`~console.surface.Console` methods as the panels, so a change
through the API shows up in the sliders and vice versa. Parameter documents are validated
by :meth:`Console.update_params`; a refused value answers **422** with the message naming
the field (``{"detail": "..."}``). OpenAPI docs are served at ``/docs`` (schema at
``/openapi.json``).

Authentication: none on loopback (the default bind). When the console binds a
non-loopback address the app passes a ``token`` and every ``/api`` route then requires
``Authorization: Bearer <token>`` (or ``X-API-Token``), answering 401 otherwise.

Routes::

    GET  /api/status       state, faults, loop stats, stream ages, nearest anatomy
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
"""

from __future__ import annotations

import hmac
import string
from importlib import resources
from typing import Annotated, Any

from fastapi import Body, Depends, FastAPI, Header, HTTPException
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from ..surface import CommandError, Console


def web_assets_dir():
    """The packaged ``web_assets`` folder (found through the installed package, not the
    working directory)."""
    return resources.files("console.web_assets")


def _token_check(token: str | None):
    """Dependency: require the API token when one is configured."""

    def check(authorization: Annotated[str | None, Header()] = None,
              x_api_token: Annotated[str | None, Header()] = None) -> None:
        if token is None:
            return
        given = x_api_token
        if authorization and authorization.lower().startswith("bearer "):
            given = authorization[7:].strip()
        if not given or not hmac.compare_digest(given, token):
            raise HTTPException(status_code=401, detail="missing or wrong API token "
                                "(Authorization: Bearer <token>)")

    return check


def make_api(console: Console, *, token: str | None = None, viewer_url: str = "") -> FastAPI:
    """The FastAPI application over ``console``.

    ``token``: required on every ``/api`` route when given. ``viewer_url``: the viser page,
    linked from the landing page ``/``.
    """
    app = FastAPI(title="vfconsole API",
                  description="Operator console for SDF virtual-fixture robot drilling. "
                              "Units: mm, N, s, rad; image frame LPS.",
                  version="0.1.0")
    auth = [Depends(_token_check(token))]

    def command(fn, *args) -> dict:
        try:
            fn(*args, source="api")
        except CommandError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        return console.status()

    @app.get("/api/status", dependencies=auth)
    def get_status() -> dict:
        """Operating and safety state, faults, loop statistics, stream ages, nearest anatomy."""
        return console.status()

    @app.get("/api/anatomies", dependencies=auth)
    def get_anatomies() -> list[dict]:
        """Every segment with its colour and whether it has a distance field (critical)."""
        return console.anatomies()

    @app.get("/api/params", dependencies=auth)
    def get_params() -> dict:
        """The live parameters (as applied by the loop)."""
        return console.params_doc()

    @app.put("/api/params", dependencies=auth)
    def put_params(doc: Annotated[Any, Body(examples=[{"anatomies": {
            "Facial Nerve": {"tau0_mm": 1.0, "tauf_mm": 4.0, "lam": 1.0}}}])]) -> dict:
        """Change parameters (partial document, same schema as GET). Validated as a whole:
        a bad value changes nothing and answers 422 naming the field."""
        try:
            return console.update_params(doc, source="api")
        except CommandError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    @app.post("/api/enable", dependencies=auth)
    def post_enable() -> dict:
        """Press enable (refused by the safety layer while a condition is present)."""
        return command(console.enable)

    @app.post("/api/disable", dependencies=auth)
    def post_disable() -> dict:
        """Release enable: the robot holds at once."""
        return command(console.disable)

    @app.post("/api/estop", dependencies=auth)
    def post_estop() -> dict:
        """Engage the e-stop: hold and latch a fault."""
        return command(console.estop)

    @app.post("/api/estop/release", dependencies=auth)
    def post_estop_release() -> dict:
        """Release the e-stop button (the fault stays latched until acknowledged)."""
        return command(console.release_estop)

    @app.post("/api/faults/ack", dependencies=auth)
    def post_ack() -> dict:
        """Acknowledge the latched fault."""
        return command(console.acknowledge)

    @app.get("/api/trial", dependencies=auth)
    def get_trial() -> dict:
        """Trial metrics so far."""
        return console.trial()

    @app.post("/api/hand", dependencies=auth)
    def post_hand(doc: Annotated[Any, Body(examples=[{"p_image_mm": [0.0, 0.0, 10.0]}])]
                  ) -> dict:
        """Virtual hand (simulator): pull the burr toward ``p_image_mm`` (image frame, mm)."""
        p = doc.get("p_image_mm") if isinstance(doc, dict) else None
        if (not isinstance(p, list) or len(p) != 3
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)):
            raise HTTPException(status_code=422, detail="p_image_mm must be [x, y, z] in mm")
        try:
            console.set_hand_image(p)
        except CommandError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        return {"p_image_mm": p}

    @app.post("/api/hand/reset", dependencies=auth)
    def post_hand_reset() -> dict:
        """Put the virtual hand on the burr (no pull)."""
        console.reset_hand()
        return {"p_image_mm": None}

    def calibration():
        cal = getattr(console, "calibration", None)
        if cal is None:
            raise HTTPException(status_code=404, detail="this console has no calibration "
                                "wizard (a replay)")
        return cal

    @app.get("/api/calibration", dependencies=auth)
    def get_calibration() -> dict:
        """The calibration wizard's snapshot (every step: state, instruction, progress,
        counts, quality, problems, live numbers), the calibration in force and
        ``fixture_allowed``."""
        return calibration().snapshot()

    @app.post("/api/calibration/{action}", dependencies=auth)
    def post_calibration(action: str, doc: Annotated[Any, Body(examples=[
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
        doc = doc if isinstance(doc, dict) else {}
        kw = {k: doc[k] for k in ("reason", "step") if k in doc}
        if isinstance(doc.get("settings"), dict):
            kw["settings"] = doc["settings"]
        try:
            return cal.action(action, "api", **kw)
        except (CalibrationError, ValueError, TypeError) as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    @app.get("/api/replay", dependencies=auth)
    def get_replay() -> dict:
        """The replay's position, length, play state and speed (404 when not a replay)."""
        if not hasattr(console, "replay_status"):
            raise HTTPException(status_code=404, detail="not a replay (vfconsole run --replay)")
        return console.replay_status()

    @app.post("/api/replay", dependencies=auth)
    def post_replay(doc: Annotated[Any, Body(examples=[{"playing": True, "speed": 2.0}])]
                    ) -> dict:
        """Play/pause, speed (0.1..16) and seek (``t_s`` from the start) of a replay."""
        if not hasattr(console, "control"):
            raise HTTPException(status_code=404, detail="not a replay (vfconsole run --replay)")
        try:
            return console.control(doc)
        except CommandError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    def sessions():
        live = getattr(console, "sessions", None)
        if live is None:
            raise HTTPException(status_code=404, detail="this console does not record "
                                "(a replay)")
        return live

    def session_call(fn, *args):
        from ..session import SessionError

        try:
            return fn(*args)
        except (SessionError, ValueError) as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None

    @app.get("/api/session", dependencies=auth)
    def get_session() -> dict:
        """Whether a session is being recorded, its folder, samples and drops."""
        return sessions().status()

    @app.post("/api/session/start", dependencies=auth)
    def post_session_start(doc: Annotated[Any, Body(examples=[{"name": "cadaver-3-left",
                                                                "subject": "surgeon A",
                                                                "notes": "VF on"}])]) -> dict:
        """Start recording a session (``name``, optional ``subject`` (default: the name) and
        ``notes``)."""
        doc = doc if isinstance(doc, dict) else {}
        folder = session_call(sessions().start, str(doc.get("name", "session")),
                              str(doc.get("notes", "")), "api",
                              str(doc["subject"]) if doc.get("subject") else None)
        return {"folder": str(folder), **sessions().status()}

    @app.post("/api/session/stop", dependencies=auth)
    def post_session_stop() -> dict:
        """Stop the recording (the end marker and final meta are written)."""
        session_call(sessions().stop, "api")
        return sessions().status()

    @app.post("/api/session/note", dependencies=auth)
    def post_session_note(doc: Annotated[Any, Body(examples=[{"text": "bleeding"}])]) -> dict:
        """An operator note in the running session (fsynced before the answer)."""
        text = doc.get("text") if isinstance(doc, dict) else None
        if not isinstance(text, str):
            raise HTTPException(status_code=422, detail="text must be a string")
        session_call(sessions().note, text, "api")
        return sessions().status()

    @app.get("/api/sessions", dependencies=auth)
    def get_sessions() -> list[dict]:
        """The recorded sessions, newest first."""
        return sessions().list()

    @app.post("/api/sessions/report", dependencies=auth)
    def post_report(doc: Annotated[Any, Body(examples=[{"ids": ["20261215-101500-a"]}])]
                    ) -> dict:
        """Write the HTML report of sessions ``ids``; its path and URL (``/reports/...``)."""
        ids = doc.get("ids") if isinstance(doc, dict) else None
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise HTTPException(status_code=422, detail="ids must be a list of session ids")
        path = session_call(sessions().report, ids)
        return {"path": str(path), "url": f"/reports/{path.name}"}

    @app.get("/reports/{name}", response_class=HTMLResponse, dependencies=auth)
    def get_report(name: str) -> str:
        """A report written by ``POST /api/sessions/report`` (self-contained HTML)."""
        live = sessions()
        path = (live.root / name).resolve()
        if (path.parent != live.root.resolve() or not name.startswith("report-")
                or path.suffix != ".html" or not path.is_file()):
            raise HTTPException(status_code=404, detail=f"no report {name!r}")
        return path.read_text(encoding="utf-8")

    assets = web_assets_dir()

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> str:
        page = string.Template((assets / "index.html").read_text(encoding="utf-8"))
        return page.safe_substitute(viewer_url=viewer_url or "#", source=console.source,
                                    backend=console.options.backend)

    app.mount("/assets", StaticFiles(directory=str(assets)), name="assets")
    return app
