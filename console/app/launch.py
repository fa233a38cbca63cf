"""Start ``vfconsole run`` in a child process and wait until it serves (tests, benches, scripts).

The child is the real command a user runs (``python -m console.cli run ...``), on free
loopback ports, with its output captured; :meth:`ConsoleProcess.stop` sends SIGINT (Ctrl-C)
and returns the exit code, so callers also check the clean shutdown.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ConsoleProcess:
    """One ``vfconsole run`` child process on free ports.

    ``args``: extra ``vfconsole run`` arguments. ``env``: extra environment variables.
    ``host``: the address to bind (``--host``); ``token``: the console's token (``--token``,
    sent with every request of :meth:`get` and :meth:`send`). ``client_name``: the
    ``X-Client-Id`` of those requests (the API client that takes control with
    :meth:`take_control`).
    """

    def __init__(self, args: list[str] | None = None, env: dict | None = None,
                 ready_timeout_s: float = 180.0, host: str = "127.0.0.1",
                 token: str | None = None, client_name: str = "launcher") -> None:
        self.host = host
        self.token = token
        self.port = free_port(host)
        self.api_port = free_port(host)
        while self.api_port == self.port:
            self.api_port = free_port(host)
        extra = ["--host", host] if host != "127.0.0.1" else []
        extra += ["--token", token] if token else []
        self.headers = {"X-Client-Id": client_name}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"
        self.args = ["run", "--port", str(self.port), "--api-port", str(self.api_port),
                     "--no-open-browser", *extra, *(args or [])]
        self.env = {**os.environ, **(env or {})}
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.ready_s: float | None = None

    @property
    def viewer_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def api_url(self) -> str:
        return f"http://{self.host}:{self.api_port}"

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def spawn(self) -> ConsoleProcess:
        """Start the child (its output is collected in :attr:`lines`) without waiting."""
        self._t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, "-u", *(os.environ.get("VFCONSOLE_LAUNCH", "-m console.cli")
                                     .split()), *self.args], env=self.env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=str(Path(__file__).resolve().parents[2]))
        threading.Thread(target=self._read, daemon=True).start()
        return self

    def wait_for_line(self, prefix: str, timeout_s: float = 120.0) -> bool:
        """Whether the child printed a line starting with ``prefix`` (after stripping
        leading spaces) within ``timeout_s`` (False also when it exited first)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(line.lstrip().startswith(prefix) for line in list(self.lines)):
                return True
            if self.proc is None or self.proc.poll() is not None:
                return any(line.lstrip().startswith(prefix) for line in list(self.lines))
            time.sleep(0.05)
        return False

    def start(self) -> ConsoleProcess:
        """Start the child and block until it prints that it is ready (RuntimeError with its
        output if it exits or times out first)."""
        self.spawn()
        t0 = self._t0
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"vfconsole run did not become ready (exit "
                                   f"{self.proc.returncode}):\n{self.output}")
        self.ready_s = time.perf_counter() - t0
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith("vfconsole ready"):
                self._ready.set()

    def get(self, route: str, timeout_s: float = 5.0):
        """GET ``route`` of the REST API, parsed JSON (waits out a 429: reads are
        rate-limited per client)."""
        deadline = time.monotonic() + timeout_s
        while True:
            req = urllib.request.Request(self.api_url + route, headers=self.headers)
            try:
                with urllib.request.urlopen(req, timeout=timeout_s) as r:
                    return json.loads(r.read())
            except urllib.error.HTTPError as exc:
                if exc.code != 429 or time.monotonic() > deadline:
                    raise
                time.sleep(min(1.0, float(exc.headers.get("Retry-After") or 1.0)))

    def take_control(self) -> dict:
        """Take control as this launcher's API client (``POST /api/control/take``)."""
        status, doc = self.send("POST", "/api/control/take", {"confirm": True})
        if status != 200:
            raise RuntimeError(f"could not take control: {status} {doc}")
        return doc

    def send(self, method: str, route: str, doc=None, timeout_s: float = 5.0):
        """``method`` (PUT/POST) ``route`` with a JSON body; (status, parsed JSON)."""
        data = None if doc is None else json.dumps(doc).encode()
        req = urllib.request.Request(self.api_url + route, data=data, method=method,
                                     headers={"Content-Type": "application/json",
                                              **self.headers})
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def stop(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C the child; its exit code (it is killed after ``timeout_s``: then -9)."""
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return -9

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def __enter__(self) -> ConsoleProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks
