"""The composition root of ``vfconsole run``: rig, command surface, viser UI, REST API, threads.

:func:`compose_console` builds the rig (:func:`~console.surface.console.build_rig`) and the
:class:`~console.surface.Console` over it; :class:`ConsoleServer` builds the viser scene and
panels (``console/ui``) and the FastAPI app (``console/api``) over that console and owns the
threads: the loop thread (started through :meth:`Console.start`), the UI thread that pushes
snapshots to the browser, and the API server's thread; :func:`serve_until_interrupted` runs
them until Ctrl-C or SIGTERM and stops them in order, the robot held first. This is the one
module that wires threads (``docs/architecture.md``).
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..rigs import start_point
from ..surface.access import AccessPolicy
from ..surface.console import (
    SIM_GROUND_TRUTH_WARNING,
    Console,
    ConsoleOptions,
    build_rig,
    initial_params,
)
from .network import PortBusyError, bind_socket, host_names, is_loopback, port_free, url_host
from .startup import EXIT_INTERRUPTED, StopSignals


def compose_console(seg, fields, options: ConsoleOptions, *, source: str = "",
                    sessions_dir=None) -> Console:
    """The rig ``options`` asks for over ``seg`` and its ``fields``, and the
    :class:`Console` that commands it (not started). Raises what
    :func:`~console.surface.console.build_rig` raises (ROS missing, no robot, no
    geometry)."""
    rig = build_rig(seg, fields, options, initial_params(fields.names, options),
                    start_point(seg))
    return Console(seg, fields, options, source=source, sessions_dir=sessions_dir, rig=rig)


@dataclass
class ServeOptions:
    """Where and how ``vfconsole run`` serves the console."""

    host: str = "127.0.0.1"
    port: int = 8080  # viser: the 3D scene and panels (page + WebSocket)
    api_port: int = 8081  # FastAPI: REST API and its docs
    #: Required by the page, its websocket and the API; needed on any bind but 127.0.0.1
    #: and ::1 (docs/architecture.md, the web console). Given on loopback: required too.
    token: str | None = None
    #: HTTPS and WSS on both ports (PEM files); without them a bind beyond loopback sends
    #: the token in clear (``vfconsole run`` warns).
    tls_cert: str | None = None
    tls_key: str | None = None
    #: More names a request's Host may carry (e.g. the DNS name in the TLS certificate).
    allow_hosts: tuple[str, ...] = ()
    #: Reads (GET) per second each API client may make, and at once (429 beyond).
    reads_per_s: float = 20.0
    reads_burst: float = 40.0
    scene_hz: float = 30.0  # scene updates (poses, arrows, lines)
    panel_hz: float = 5.0  # panels (status, metrics, plots)
    mesh_hz: float = 2.0  # re-meshing of drilled bone
    #: SCHED_FIFO priority for the console's other threads (UI, servers), below the loop's;
    #: None (the default) leaves them normal: raised to FIFO 1 they starved a browser on the
    #: same 2-core machine (0.25 frames/s, clicks 10–100 s late; docs/architecture.md).
    threads_priority: int | None = None
    #: The 3D scene's detail: "full", "light" (for pages drawn without a GPU), or "auto":
    #: light where this machine has no GPU device (:func:`choose_scene_detail`).
    scene: str = "auto"


#: Device nodes through which a browser on this machine can draw with a GPU (DRM render
#: nodes: Intel, AMD, Nouveau, virtio; the NVIDIA driver's own nodes).
GPU_DEVICE_GLOBS = ("dri/renderD*", "nvidia[0-9]*")
SCENE_CHOICES = ("auto", "full", "light")


def gpu_devices(dev: Path = Path("/dev")) -> list[str]:
    """The GPU device nodes under ``dev`` (:data:`GPU_DEVICE_GLOBS`), sorted."""
    return sorted(str(p) for g in GPU_DEVICE_GLOBS for p in Path(dev).glob(g))


def choose_scene_detail(choice: str, dev: Path = Path("/dev")):
    """(the :class:`~console.ui.scene.SceneDetail`, why, in words) for ``--scene choice``.

    "auto" judges the machine the console runs on (where its page is opened in the usual
    set-up, on localhost): without a GPU device node, Chromium draws the page with software
    WebGL, whose frames of the full scene held the page's main thread for seconds, the
    banner's updates with them (docs/architecture.md, the web console). A page opened from
    another machine is judged by this one; ``--scene`` overrides."""
    from ..ui import FULL_DETAIL, LIGHT_DETAIL, SCENE_DETAILS

    if choice not in SCENE_CHOICES:
        raise ValueError(f"--scene {choice!r}: use one of {', '.join(SCENE_CHOICES)}")
    if choice != "auto":
        return SCENE_DETAILS[choice], f"--scene {choice}"
    found = gpu_devices(dev)
    if found:
        return FULL_DETAIL, f"GPU device {found[0]} on this machine"
    return LIGHT_DETAIL, (f"no GPU device on this machine (none of /dev/"
                          f"{', /dev/'.join(GPU_DEVICE_GLOBS)}): a page here draws with "
                          "software WebGL; --scene full for the full scene")


class ConsoleServer:
    """The console's servers around a :class:`Console`: viser (scene + panels), the REST API
    (uvicorn), and the UI thread that pushes snapshots to the browser.

    ``start()`` binds both ports (PortBusyError naming the option), builds the scene, starts
    the servers, the UI thread and the loop; ``stop()`` holds the robot first, then stops
    everything (idempotent).
    """

    def __init__(self, console: Console, options: ServeOptions | None = None,
                 log=print) -> None:
        self.console = console
        self.options = opt = options or ServeOptions()
        self.log = log
        if not is_loopback(opt.host) and not opt.token:
            raise ValueError(f"--host {opt.host} is not 127.0.0.1 or ::1: the page, its "
                             "websocket and the API then need a token (--token)")
        if opt.port == opt.api_port:
            raise ValueError(f"--port and --api-port are both {opt.port}: they must differ")
        if bool(opt.tls_cert) != bool(opt.tls_key):
            raise ValueError("--tls-cert and --tls-key go together (PEM certificate and key)")
        self.tls = tls_context(opt.tls_cert, opt.tls_key) if opt.tls_cert else None
        self.policy = AccessPolicy.for_servers(
            host_names(opt.host, opt.allow_hosts), (opt.port, opt.api_port), token=opt.token,
            tls=self.tls is not None, cookie_name=f"vfconsole_{opt.port}")
        self.viser = None
        self.ui = None
        self._uvicorn = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.ui_error: BaseException | None = None
        self.scheduling = "normal"  # of the threads other than the loop

    @property
    def scheme(self) -> str:
        return "https" if self.tls is not None else "http"

    @property
    def viewer_url(self) -> str:
        return f"{self.scheme}://{url_host(self.options.host)}:{self.options.port}"

    @property
    def api_url(self) -> str:
        return f"{self.scheme}://{url_host(self.options.host)}:{self.options.api_port}"

    @property
    def login_url(self) -> str:
        """The page's URL that logs a browser in (the token once in the query)."""
        tok = self.options.token
        return f"{self.viewer_url}/?token={tok}" if tok else self.viewer_url

    def start(self) -> None:
        import uvicorn

        from .. import ui
        from ..api import make_api

        opt = self.options
        api_sock = bind_socket(opt.host, opt.api_port, "--api-port")
        try:
            if not port_free(opt.host, opt.port):
                raise PortBusyError(f"cannot listen on {opt.host}:{opt.port} (in use): pass "
                                    "--port with a free port")
            t0 = time.perf_counter()
            self.viser = ui.open_server(opt.host, opt.port, policy=self.policy, tls=self.tls)
            detail, why = choose_scene_detail(opt.scene)
            self.ui = ui.ConsoleUI(self.viser, self.console, detail=detail)
            self.ui.panels.set_api_url(self.api_url)  # E-STOP posts there, reports open
            self.log(f"scene ready in {time.perf_counter() - t0:.1f} s: {detail.name} "
                     f"detail ({why})")
        except BaseException:
            api_sock.close()
            if self.viser is not None:
                self.viser.stop()
            raise
        from ..surface.access import RateLimiter

        app = make_api(self.console, policy=self.policy, viewer_url=self.viewer_url,
                       reads=RateLimiter(opt.reads_per_s, opt.reads_burst))
        tls = {"ssl_certfile": opt.tls_cert, "ssl_keyfile": opt.tls_key} if self.tls else {}
        config = uvicorn.Config(app, log_level="warning", lifespan="off", **tls)
        self._uvicorn = uvicorn.Server(config)
        self._spawn("vfconsole-api", lambda: self._uvicorn.run(sockets=[api_sock]))
        self.console.start()
        self._spawn("vfconsole-ui", self._ui_loop)
        self.scheduling = self._raise_threads()
        self.console.status_sections["ui"] = self._ui_status

    def _ui_status(self) -> dict:
        """The ``ui`` section of ``GET /api/status``: browsers connected, scene updates."""
        return {"clients": len(self.viser.get_clients()) if self.viser is not None else 0,
                "scene_updates_sent": self.ui.updates_sent if self.ui is not None else 0,
                "threads_scheduling": self.scheduling}

    def _raise_threads(self) -> str:
        """The other threads just above normal scheduling, when the loop got real time."""
        from ..control.timing import raise_process_threads

        loop = self.console.thread
        if self.options.threads_priority is None or loop is None:
            return "normal"
        loop.scheduled.wait(5.0)  # the loop thread sets its own scheduling as it starts
        if not loop.scheduling.startswith("SCHED_FIFO"):
            return "normal"
        outcomes = raise_process_threads(self.options.threads_priority,
                                         exclude=(loop.native_id,))
        granted = sum(v.startswith("SCHED_FIFO") for v in outcomes.values())
        return f"SCHED_FIFO {self.options.threads_priority} ({granted} threads)"

    def _spawn(self, name: str, target) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _ui_loop(self) -> None:
        """Scene at ``scene_hz``, panels and meshes at their slower rates, on deadlines."""
        opt = self.options
        period = 1.0 / opt.scene_hz
        every_panel = max(1, round(opt.scene_hz / opt.panel_hz))
        every_mesh = max(1, round(opt.scene_hz / opt.mesh_hz))
        k = 0
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                # No browser: no scene to draw (a tab that connects gets the current state
                # on the next update); the panels keep refreshing (they also drive the
                # calibration wizard and the session list).
                viewers = bool(self.viser.get_clients())
                if viewers:
                    self.ui.update()
                if k % every_panel == 0:
                    self.ui.refresh_panels()
                else:
                    self.ui.refresh_banner()  # a state change is shown within one period
                if viewers and k % every_mesh == 0:
                    self.ui.update_meshes()
                k += 1
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:
                    next_t = time.monotonic()  # fell behind: skip, do not catch up
                self._stop.wait(max(0.0, delay))
        except BaseException as exc:  # surfaced by the owner; the loop keeps supervising
            self.ui_error = exc
            raise

    def stop(self) -> None:
        """Hold the robot and stop the loop first, then the UI and the servers."""
        self.console.stop()
        self._stop.set()
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        for t in self._threads:
            t.join(timeout=3.0)
        if self.ui is not None:
            self.ui.close()
        if self.viser is not None:
            self.viser.stop()
            self.viser = None


def tls_context(cert: str, key: str):
    """A server TLS context from PEM ``cert`` and ``key`` (ValueError naming the file that
    cannot be read)."""
    import ssl

    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        raise ValueError(f"--tls-cert {cert} / --tls-key {key}: cannot load them ({exc})") \
            from None
    return ctx


def serve_until_interrupted(server, ready, starting=contextlib.nullcontext,
                            signals: StopSignals | None = None) -> int:
    """Start ``server`` (inside ``starting()``, e.g. a start-up step), call ``ready()``,
    block until Ctrl-C or SIGTERM, then stop cleanly (robot held, servers closed) — also when
    the signal comes while it starts (the start is finished first: :class:`StopSignals`).
    ``signals``: the caller's installed :class:`~console.app.startup.StopSignals` (None:
    installed here for the call)."""
    own = signals is None
    signals = StopSignals().install() if own else signals
    code = 0
    try:
        with starting():
            server.start()
        signals.check()
        ready()
        while not signals.wait(0.2):
            loop_thread = server.console.thread
            if loop_thread is not None and not loop_thread.is_alive():
                print(f"vfconsole: the control loop stopped: {loop_thread.error!r}",
                      file=sys.stderr)
                code = 1
                break
            if server.ui_error is not None:
                print(f"vfconsole: the UI thread failed: {server.ui_error!r}", file=sys.stderr)
                code = 1
                break
        else:
            print("\nstopping: robot held ...", flush=True)
    except BaseException as exc:
        if not signals.caused(exc):
            raise
        print("\nstopping: robot held ...", flush=True)
    finally:
        server.stop()
        if own:
            signals.restore()
    print("vfconsole stopped.", flush=True)
    return code


def scheduling_line(console) -> str:
    """One line: the scheduling the loop thread got and, when real time was refused, why and
    what to do (README, "Scheduling")."""
    thread = console.thread
    if thread is None:
        return "loop scheduling: no loop thread"
    if not thread.scheduled.wait(5.0):  # the thread sets its own scheduling as it starts
        return "loop scheduling: not known yet (the loop thread has not started)"
    got = thread.scheduling
    if got.startswith("SCHED_FIFO") or thread.realtime_priority is None:
        return f"loop scheduling: {got} (other threads normal)"
    return (f"loop scheduling: normal — real-time {got}. The loop may miss ticks when the "
            "machine is busy: run as root, or give this Python CAP_SYS_NICE (sudo setcap "
            "cap_sys_nice+ep <python>) or an rtprio limit (limits.conf: <user> - rtprio 20)")


def run_console(options: ConsoleOptions, serve: ServeOptions, *, load, source: str,
                critical=None, margin: float, sessions_dir=None, open_browser: bool = False,
                t_start: float | None = None) -> int:
    """``vfconsole run``: the anatomy (``load()``), its distance fields (cache or build),
    the rig and console, the servers; serve until Ctrl-C or SIGTERM. The exit status:
    0, 1 when the loop or the UI thread failed, 2 when the backend could not start,
    :data:`EXIT_INTERRUPTED` when Ctrl-C or SIGTERM came during start-up.

    Start-up is four numbered steps, each printed with its own duration and a progress line
    every 2 s while it runs (``startup.Steps``); the URLs are printed once the console
    serves. At the first start of an installation a second process compiles the numba
    kernels meanwhile (``console/warmup.py``); it is reaped when it ends and stopped with
    the console, whatever stops it.
    """
    from ..anatomy.sdf import check_covers_critical, load_or_build, store_in_cache
    from ..warmup import start_if_cold
    from .startup import BackgroundTask, Steps, WarmupChild

    signals = StopSignals().install()
    signals.quit_on_second = True  # until the loop (or a REMS backend) starts
    steps = Steps(4, t_start=t_start, stop_requested=signals.stop_note)
    warmup = WarmupChild(start_if_cold())
    console = None
    caching = None  # the fields' cache write, when they were built here
    try:
        if warmup.running:
            steps.say("first start of this installation: compiling the numba kernels in a "
                      "second process (cached for later starts)")
        with steps.step(f"loading anatomy {source}"):
            seg = load()
        signals.check()  # a stop acts between steps (StopSignals says why)
        with steps.step("distance fields"):
            fields, cached = load_or_build(seg, critical, margin, store=False)
            check_covers_critical(fields, seg, critical)  # no critical anatomy unguarded
            where = (f"loaded from the cache ({fields.info.get('cache_key', '?')[:12]})"
                     if cached else "built (cached once the console serves)")
            steps.say(f"      {', '.join(fields.names)}: {where}")
        signals.check()
        if options.backend == "rems":  # it registers ROS topics: a stop unregisters them
            signals.quit_on_second = False
        with steps.step(f"loop against the {options.backend} backend"):
            try:
                console = compose_console(seg, fields, options, source=source,
                                          sessions_dir=sessions_dir)
            except (ImportError, RuntimeError) as exc:  # ROS missing, no master/robot
                print(f"vfconsole: error: {options.backend} backend: {exc}", file=sys.stderr)
                warmup.stop()
                signals.restore()
                return 2
        signals.check()
        if options.sim_ground_truth:
            print(f"WARNING: {SIM_GROUND_TRUTH_WARNING}: the geometry (T_image_robot, "
                  "p_ee_tip) and the load compensation are the simulator's own model, right "
                  f"only for `vfconsole sim-node` on {options.ns}.", file=sys.stderr,
                  flush=True)
        server = ConsoleServer(console, serve)
    except BaseException as exc:
        warmup.stop()
        signals.restore()
        if not signals.caused(exc):
            raise
        print(f"\nstart-up interrupted after {steps.elapsed_s:.1f} s; nothing was served",
              flush=True)
        if console is not None:
            console.stop()
        return EXIT_INTERRUPTED

    def starting():
        signals.quit_on_second = False  # the loop starts in this step: a stop holds it
        return steps.step("scene and servers")

    def ready() -> None:
        nonlocal caching
        if not cached:  # written while the console serves: not part of the start's wait
            caching = BackgroundTask("vfconsole-sdf-cache", lambda: store_in_cache(fields))
        if not warmup.running:
            warmup.stop()  # (reaps it)
        print(scheduling_line(console), flush=True)
        print(f"vfconsole ready in {steps.elapsed_s:.1f} s\n"
              f"  console: {server.login_url}\n  REST API: {server.api_url}/docs\n"
              "Take control on the page (or POST /api/control/take) to command; "
              "Ctrl-C stops (the robot is held first).", flush=True)
        if open_browser:
            import webbrowser

            webbrowser.open(server.login_url)

    try:
        return serve_until_interrupted(server, ready, signals=signals, starting=starting)
    finally:
        warmup.stop()
        _finish_caching(caching)
        signals.restore()


def _finish_caching(task) -> None:
    """Wait for the fields' cache write (saying so if it still runs), and warn if it failed:
    the console ran on the fields in memory; only the next start's cache entry is missing."""
    if task is None:
        return
    if task.running:
        print("writing the distance-field cache entry before exiting ...", flush=True)
    error = task.finish()
    if error is not None:
        print(f"vfconsole: warning: the distance fields were not cached ({error}); the next "
              "start builds them again", file=sys.stderr, flush=True)


def run_replay(session_id: str, sessions_dir, serve: ServeOptions, *, load,
               t_start: float | None = None) -> int:
    """``vfconsole run --replay SESSION``: the recorded session through the console, no
    robot. ``load(session)``: its segmentation."""
    from ..session import load_session, resolve
    from ..surface.replay import ReplayConsole

    t_start = time.perf_counter() if t_start is None else t_start
    session = load_session(resolve(session_id, sessions_dir))
    for problem in session.problems:
        print(f"warning: {session.id}: {problem}", file=sys.stderr)
    console = ReplayConsole(session, load(session))
    server = ConsoleServer(console, serve)
    print(f"[2/2] scene and servers ({time.perf_counter() - t_start:.1f} s) ...", flush=True)

    def ready() -> None:
        print(f"vfconsole ready in {time.perf_counter() - t_start:.1f} s (REPLAY of "
              f"{session.id}: no robot)\n"
              f"  console: {server.login_url}\n  REST API: {server.api_url}/docs\n"
              "Ctrl-C stops.", flush=True)

    return serve_until_interrupted(server, ready)
