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

import signal
import sys
import threading
import time
from dataclasses import dataclass

from ..rigs import start_point
from ..surface.console import (
    SIM_GROUND_TRUTH_WARNING,
    Console,
    ConsoleOptions,
    build_rig,
    initial_params,
)
from .network import PortBusyError, bind_socket, is_loopback, port_free, url_host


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
    token: str | None = None  # required by the API on a non-loopback bind
    scene_hz: float = 30.0  # scene updates (poses, arrows, lines)
    panel_hz: float = 5.0  # panels (status, metrics, plots)
    mesh_hz: float = 2.0  # re-meshing of drilled bone
    #: SCHED_FIFO priority for the console's other threads (UI, servers), below the loop's;
    #: None (the default) leaves them normal: raised to FIFO 1 they starved a browser on the
    #: same 2-core machine (0.25 frames/s, clicks 10–100 s late; docs/architecture.md).
    threads_priority: int | None = None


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
            raise ValueError(f"--host {opt.host} is not loopback: the API then needs a token "
                             "(--token)")
        if opt.port == opt.api_port:
            raise ValueError(f"--port and --api-port are both {opt.port}: they must differ")
        self.viser = None
        self.ui = None
        self._uvicorn = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.ui_error: BaseException | None = None
        self.scheduling = "normal"  # of the threads other than the loop

    @property
    def viewer_url(self) -> str:
        return f"http://{url_host(self.options.host)}:{self.options.port}"

    @property
    def api_url(self) -> str:
        return f"http://{url_host(self.options.host)}:{self.options.api_port}"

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
            self.viser = ui.open_server(opt.host, opt.port)
            self.ui = ui.ConsoleUI(self.viser, self.console)
            self.ui.panels.session_tab.api_url = self.api_url  # reports open from the API
            self.log(f"scene ready in {time.perf_counter() - t0:.1f} s")
        except BaseException:
            api_sock.close()
            if self.viser is not None:
                self.viser.stop()
            raise
        app = make_api(self.console, token=opt.token, viewer_url=self.viewer_url)
        config = uvicorn.Config(app, log_level="warning", lifespan="off")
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
        deadline = time.monotonic() + 1.0
        while loop.scheduling == "normal" and time.monotonic() < deadline:
            time.sleep(0.01)  # the loop thread sets its own scheduling as it starts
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


def serve_until_interrupted(server, ready) -> int:
    """Start ``server``, call ``ready()``, block until Ctrl-C or SIGTERM, then stop cleanly
    (robot held, servers closed) — also when the signal comes during start-up."""
    def terminate(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    code = 0
    try:
        server.start()
        ready()
        while True:
            time.sleep(0.2)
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
    except KeyboardInterrupt:
        print("\nstopping: robot held ...", flush=True)
    finally:
        server.stop()
        signal.signal(signal.SIGTERM, previous)
    print("vfconsole stopped.", flush=True)
    return code


def run_console(options: ConsoleOptions, serve: ServeOptions, *, load, source: str,
                critical=None, margin: float, sessions_dir=None, open_browser: bool = False,
                t_start: float | None = None) -> int:
    """``vfconsole run``: the anatomy (``load()``), its distance fields (cache or build),
    the rig and console, the servers; serve until Ctrl-C or SIGTERM. The exit status:
    0, 1 when the loop or the UI thread failed, 2 when the backend could not start."""
    from ..anatomy.sdf import check_covers_critical, load_or_build
    from ..warmup import start_if_cold

    t_start = time.perf_counter() if t_start is None else t_start
    if start_if_cold() is not None:  # first start: compile kernels beside the field build
        print("first start: compiling the compiled kernels (cached for later starts)",
              flush=True)
    print(f"[1/4] loading anatomy {source} ...", flush=True)
    seg = load()
    print(f"[2/4] distance fields ({time.perf_counter() - t_start:.1f} s) ...", flush=True)
    fields, cached = load_or_build(seg, critical, margin)
    check_covers_critical(fields, seg, critical)  # no critical anatomy without its field
    print(f"      {', '.join(fields.names)}: {'from cache' if cached else 'built'}",
          flush=True)
    print(f"[3/4] loop against the {options.backend} backend "
          f"({time.perf_counter() - t_start:.1f} s) ...", flush=True)
    try:
        console = compose_console(seg, fields, options, source=source,
                                  sessions_dir=sessions_dir)
    except (ImportError, RuntimeError) as exc:  # ROS missing, no master/robot, units
        print(f"vfconsole: error: {options.backend} backend: {exc}", file=sys.stderr)
        return 2
    if options.sim_ground_truth:
        print(f"WARNING: {SIM_GROUND_TRUTH_WARNING}: the geometry (T_image_robot, p_ee_tip) "
              "and the load compensation are the simulator's own model, right only for "
              f"`vfconsole sim-node` on {options.ns}.", file=sys.stderr, flush=True)
    server = ConsoleServer(console, serve)
    print(f"[4/4] scene and servers ({time.perf_counter() - t_start:.1f} s) ...", flush=True)

    def ready() -> None:
        print(f"vfconsole ready in {time.perf_counter() - t_start:.1f} s\n"
              f"  console: {server.viewer_url}\n  REST API: {server.api_url}/docs\n"
              "Ctrl-C stops (the robot is held first).", flush=True)
        if open_browser:
            import webbrowser

            webbrowser.open(server.viewer_url)

    return serve_until_interrupted(server, ready)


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
              f"  console: {server.viewer_url}\n  REST API: {server.api_url}/docs\n"
              "Ctrl-C stops.", flush=True)

    return serve_until_interrupted(server, ready)
