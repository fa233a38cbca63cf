"""Benchmark: the 1 kHz loop while the console serves 0, 1 and 2 headless browser clients.

Starts the real ``vfconsole run`` (phantom, simulator) in a child process, enables the robot
and moves the virtual hand on a slow circle through the REST API (so the drill moves and
every scene update carries a new pose), then, side by side in one run, measures phases with
0, 1 and 2 headless chromium pages open on the console (Playwright, Debian's chromium):

- the loop's wake-up lateness p50/p99 (last 10 s of ticks) and missed ticks in the phase,
- the scene update rate reaching each browser: decoded viser WebSocket frames, counting the
  position updates of the drill's frame ``/robot/ee`` per second, and frames per second,
- the console process's CPU (user + system, % of one core).

First, before the console starts, the **floor**: an empty tick on a 1 kHz absolute-deadline
timer in a thread of this process for the same time, with the scheduling the console's loop
asks for (SCHED_FIFO 10 where permitted) — what the machine itself misses. In every phase with
a page, **clicks**: the "Drill on" box is clicked on the first page and the time until the REST
API shows the change is measured (``--clicks`` per phase; p50/p95).

Ratios are against the floor (missed ticks) and the 0-client phase (lateness), same run.
Targets (docs/architecture.md, threads and timing): with one page, missed ticks ≤ 2× the floor
and clicks reach the server in ≤ 1 s at p95; ≥ 25 updates/s per browser.

``--flood`` first runs two phases without a browser (``--flood-seconds`` each, 10 s): quiet,
then a flood of ``GET /api/status`` at ``--flood-hz`` (200 requests/s in all, from 8
threads, one kept-alive connection each, as a hostile local page or script would). The
loop's missed ticks in the flood phase must stay within 2× of the quiet phase and no fault
may latch (docs/safety.md); the flood's answers (200, 429, errors) and its achieved rate
are printed beside it.

    python bench/console.py [--seconds 20] [--flood] [--json]
"""

from __future__ import annotations

import argparse
import collections
import http.client
import json
import math
import sys
import threading
import time
import urllib.parse
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))  # browser_fixtures: take_control

from console.app.launch import ConsoleProcess, cpu_seconds  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-quic",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
EE_NODE = "/robot/ee"


def decode_viser_frame(payload: bytes) -> list[dict]:
    """The messages of one viser WebSocket frame (viser 1.1 wire format: two little-endian
    uint64 sizes, zstd-compressed msgpack ``{"messages": [...]}``, then binary buffers)."""
    import msgspec
    import zstandard

    n_inner = int.from_bytes(payload[0:8], "little")
    n_comp = int.from_bytes(payload[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(payload[16:16 + n_comp],
                                                    max_output_size=n_inner)
    return msgspec.msgpack.decode(inner)["messages"]


class FrameCounter:
    """Counts frames and ``/robot/ee`` position updates a page receives."""

    def __init__(self) -> None:
        self.frames = 0
        self.ee_updates = 0
        self.lock = threading.Lock()

    def attach(self, page) -> None:
        page.on("websocket", lambda ws: ws.on("framereceived", self._frame))

    def _frame(self, payload) -> None:
        if isinstance(payload, str):
            return
        try:
            msgs = decode_viser_frame(payload)
        except Exception:  # a frame we cannot read is counted, not fatal
            msgs = []
        n = sum(1 for m in msgs if m.get("type") == "SetPositionMessage"
                and m.get("name") == EE_NODE)
        with self.lock:
            self.frames += 1
            self.ee_updates += n

    def read(self) -> tuple[int, int]:
        with self.lock:
            return self.frames, self.ee_updates


def move_hand(proc: ConsoleProcess, stop: threading.Event, centre, radius_mm: float = 3.0,
              period_s: float = 4.0) -> None:
    """Pull the burr around a horizontal circle (20 Hz hand targets through the API)."""
    t0 = time.monotonic()
    while not stop.is_set():
        a = 2 * math.pi * (time.monotonic() - t0) / period_s
        p = [centre[0] + radius_mm * math.cos(a), centre[1] + radius_mm * math.sin(a),
             centre[2]]
        proc.send("POST", "/api/hand", {"p_image_mm": p})
        stop.wait(0.05)


def wait(pages: list, seconds: float) -> None:
    """Sleep ``seconds`` while Playwright dispatches the pages' events (its sync API only
    delivers them inside its own calls, never during ``time.sleep``)."""
    if pages:
        pages[0].wait_for_timeout(seconds * 1e3)
    else:
        time.sleep(seconds)


def phase(proc: ConsoleProcess, pages: list, counters: list[FrameCounter],
          seconds: float, during: Flood | None = None) -> dict:
    """Measure one phase of ``seconds`` with the pages already open (``during``: a flood
    running through the phase, stopped at its end; its counts go in ``flood``)."""
    s0 = proc.get("/api/status", timeout_s=30.0)
    c0 = cpu_seconds(proc.pid())
    f0 = [c.read() for c in counters]
    t0 = time.monotonic()
    wait(pages, seconds)
    flood = during.stop() if during is not None else None
    dt = time.monotonic() - t0
    s1 = proc.get("/api/status", timeout_s=30.0)
    c1 = cpu_seconds(proc.pid())
    f1 = [c.read() for c in counters]
    ticks = s1["loop"]["ticks"] - s0["loop"]["ticks"]
    missed = s1["loop"]["missed"] - s0["loop"]["missed"]
    return {
        "clients": len(counters),
        "late_p50_ms": s1["loop"]["late_p50_ms"],
        "late_p99_ms": s1["loop"]["late_p99_ms"],
        "late_max_ms": s1["loop"]["late_max_ms"],
        "missed_pct": 100.0 * missed / max(1, ticks + missed),
        "rate_hz": s1["loop"]["rate_hz"],
        "cpu_pct": 100.0 * (c1 - c0) / dt,
        "updates_per_s": [(b[1] - a[1]) / dt for a, b in zip(f0, f1, strict=True)],
        "frames_per_s": [(b[0] - a[0]) / dt for a, b in zip(f0, f1, strict=True)],
        "safety": s1["safety"],
        "faults": s1["fault_history"],
        "scheduling": s1["loop"]["scheduling"],
        "threads_scheduling": s1["ui"]["threads_scheduling"],
        "missed": missed,
        "ticks": ticks,
        "seconds": dt,
        "flood": flood,
    }


class Flood:
    """``GET route`` at ``rate_hz`` in all from ``threads`` threads (each on its own absolute
    schedule, one kept-alive connection each, as a browser's page would) until
    :meth:`stop`; counts the answers."""

    def __init__(self, url: str, rate_hz: float, threads: int = 8, headers=None) -> None:
        parts = urllib.parse.urlsplit(url)
        self.host, self.port, self.path = parts.hostname, parts.port, parts.path
        self.period_s = threads / rate_hz
        self.headers = headers or {}
        self.codes: collections.Counter = collections.Counter()
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(k,), daemon=True)
                         for k in range(threads)]
        self.t0 = self.t1 = 0.0

    def start(self) -> Flood:
        self.t0 = time.monotonic()
        for t in self._threads:
            t.start()
        return self

    def _run(self, k: int) -> None:
        n = 0
        conn = None
        start = self.t0 + k * self.period_s / len(self._threads)
        while not self._stop.is_set():
            delay = start + n * self.period_s - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            n += 1
            try:
                if conn is None:
                    conn = http.client.HTTPConnection(self.host, self.port, timeout=5.0)
                conn.request("GET", self.path, headers=self.headers)
                r = conn.getresponse()
                r.read()
                code = r.status
            except (OSError, http.client.HTTPException):
                code = "error"
                conn.close()
                conn = None
            with self.lock:
                self.codes[code] += 1
        if conn is not None:
            conn.close()

    def stop(self) -> dict:
        self._stop.set()
        for t in self._threads:
            t.join(10.0)
        self.t1 = time.monotonic()
        sent = sum(self.codes.values())
        return {"sent": sent, "rate_hz": sent / max(1e-9, self.t1 - self.t0),
                "answers": {str(k): v for k, v in sorted(self.codes.items(), key=str)}}


def flood_phases(proc: ConsoleProcess, seconds: float, rate_hz: float,
                 repeats: int = 3) -> list[dict]:
    """``repeats`` pairs of phases, ``seconds`` each: quiet, then flooded (``GET
    /api/status`` at ``rate_hz``); alternated so that the machine's own load, which drifts,
    weighs on both alike."""
    out = []
    for k in range(repeats):
        quiet = phase(proc, [], [], seconds)
        quiet["phase"] = f"quiet {k + 1}"
        flood = Flood(proc.api_url + "/api/status", rate_hz, headers=proc.headers).start()
        flooded = phase(proc, [], [], seconds, during=flood)
        flooded["phase"] = f"flood {k + 1}"
        out += [quiet, flooded]
    return out


def floor(seconds: float, priority: int | None = 10) -> dict:
    """An empty tick at 1 kHz for ``seconds`` in a thread (the console loop's scheduling):
    missed % and p99 lateness of the machine itself."""
    from console.control.timing import LoopTimer, set_thread_realtime_priority

    out: dict = {}

    def run() -> None:
        out["scheduling"] = (set_thread_realtime_priority(priority) if priority is not None
                             else "normal")
        timer = LoopTimer(1e-3)
        timer.start()
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            timer.wait()
        st = timer.stats()
        out.update(missed_pct=100.0 * st.missed / max(1, st.ticks + st.missed),
                   late_p99_ms=st.late_p99_ms)

    th = threading.Thread(target=run, name="floor")
    th.start()
    th.join()
    return out


def click_latency(proc: ConsoleProcess, page, clicks: int) -> list[float]:
    """Seconds from each click on the page's "Drill on" box to the API showing the change.

    Only the client in control may command, so the page takes control first (Take control,
    confirmed) and hands it back to the bench afterwards (which releases Enable: the bench
    presses it again)."""
    from browser_fixtures import press, take_control

    take_control(page)
    press(page.get_by_role("tab", name="Live"))
    box = page.get_by_role("checkbox", name="Drill on")
    out = []
    for _ in range(clicks):
        before = proc.get("/api/params")["drill_on"]
        t0 = time.monotonic()
        box.dispatch_event("click")
        while proc.get("/api/params")["drill_on"] == before:
            if time.monotonic() - t0 > 30:
                out.append(math.inf)
                break
            time.sleep(0.005)
        else:
            out.append(time.monotonic() - t0)
        page.wait_for_timeout(200)
    proc.take_control()
    proc.send("POST", "/api/enable")
    return out


def open_page(browser, url: str) -> tuple:
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    counter = FrameCounter()
    counter.attach(page)
    page.goto(url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')",
                           timeout=60_000)
    return page, counter


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--clicks", type=int, default=20, help="clicks timed per page phase")
    ap.add_argument("--clients", type=int, nargs="*", default=[0, 1, 2],
                    help="browser pages open in each phase, in order (default 0 1 2; pages "
                         "are opened or closed between phases; none: no browser phase)")
    ap.add_argument("--flood", action="store_true",
                    help="first a quiet and a GET-flood phase (see the module docstring)")
    ap.add_argument("--flood-hz", type=float, default=200.0, help="flood requests per second")
    ap.add_argument("--flood-seconds", type=float, default=10.0, help="each flood phase's length")
    ap.add_argument("--flood-repeats", type=int, default=3,
                    help="quiet/flood pairs (medians over them)")
    args = ap.parse_args()

    results = []
    floods: list[dict] = []
    base_floor = floor(args.seconds)
    print(f"floor: {base_floor}", file=sys.stderr)
    with ConsoleProcess(client_name="bench") as proc:
        print(f"console ready in {proc.ready_s:.1f} s (pid {proc.pid()})", file=sys.stderr)
        time.sleep(1.0)
        proc.take_control()  # the bench is the operator (an API client)
        proc.send("POST", "/api/enable")
        time.sleep(0.5)
        status = proc.get("/api/status")
        if status["safety"] != "active":
            raise SystemExit(f"could not enable the robot: {status['safety']} "
                             f"{status['conditions']}")
        centre = status["tip_image_mm"]  # circle around where the burr starts
        stop = threading.Event()
        hand = threading.Thread(target=move_hand, args=(proc, stop, centre), daemon=True)
        hand.start()
        try:
            if args.flood:
                floods = flood_phases(proc, args.flood_seconds, args.flood_hz,
                                      args.flood_repeats)
                print("flood phases done", file=sys.stderr)
            if args.clients:
                results = browser_phases(proc, args.clients, args.seconds, args.clicks)
        finally:
            stop.set()
            hand.join(2)
            proc.send("POST", "/api/disable")
    if floods:
        report_flood(floods, args.json)
    if results:
        report(results, args.json, base_floor)
    return 0


def browser_phases(proc: ConsoleProcess, clients: list[int], seconds: float,
                   clicks: int) -> list[dict]:
    """One phase per entry of ``clients``, with that many chromium pages open; with pages,
    then ``clicks`` clicks timed on the first."""
    from playwright.sync_api import sync_playwright

    results = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        pages: list = []
        for n in clients:
            while len(pages) < n:
                pages.append(open_page(browser, proc.viewer_url))
            while len(pages) > n:
                pages.pop()[0].close()
            wait([p for p, _ in pages], 2.0)  # settle after the page load
            r = phase(proc, [p for p, _ in pages], [c for _, c in pages], seconds)
            r["clicks_s"] = click_latency(proc, pages[0][0], clicks) if pages else []
            results.append(r)
            print(f"phase {n} clients done", file=sys.stderr)
        browser.close()
    return results


def report_flood(floods: list[dict], as_json: bool) -> None:
    """The quiet and flood phases side by side, and the medians; the target: the median
    missed ticks of the flood phases ≤ 2× the quiet ones', no fault latched."""
    import statistics

    quiet = [r for r in floods if r["phase"].startswith("quiet")]
    flooded = [r for r in floods if r["phase"].startswith("flood")]
    if as_json:
        print(json.dumps({"flood_phases": floods}, indent=1))
        return
    print(f"{'phase':>8}{'s':>7}{'ticks':>8}{'missed':>8}{'missed %':>10}{'p99 ms':>9}"
          f"{'max ms':>9}{'CPU %':>7}{'GET/s':>7}{'200':>6}{'429':>6}  faults")
    for r in floods:
        f = r["flood"] or {"rate_hz": 0.0, "answers": {}}
        print(f"{r['phase']:>8}{r['seconds']:>7.1f}{r['ticks']:>8}{r['missed']:>8}"
              f"{r['missed_pct']:>10.3f}{r['late_p99_ms']:>9.3f}{r['late_max_ms']:>9.2f}"
              f"{r['cpu_pct']:>7.0f}{f['rate_hz']:>7.0f}{f['answers'].get('200', 0):>6}"
              f"{f['answers'].get('429', 0):>6}  {r['faults'] or '-'}")
    mq = statistics.median(r["missed"] for r in quiet)
    mf = statistics.median(r["missed"] for r in flooded)
    faults = sorted({f for r in flooded for f in r["faults"]})
    ok = (mf <= 2 * mq or mf == 0) and not faults and all(r["safety"] == "active"
                                                          for r in flooded)
    print(f"median missed ticks flood / quiet: {mf:g} / {mq:g} = {_ratio(mf, mq)}x; "
          f"faults {faults or 'none'}; target (<= 2x, no fault) {'met' if ok else 'MISSED'}")


def report(results: list[dict], as_json: bool, base_floor: dict) -> None:
    import numpy as np

    for r in results:
        c = [x for x in r["clicks_s"] if math.isfinite(x)]
        r["click_p50_s"] = float(np.median(c)) if c else None
        r["click_p95_s"] = float(np.percentile(c, 95)) if c else None
        r["clicks_lost"] = len(r["clicks_s"]) - len(c)
    if as_json:
        print(json.dumps({"floor": base_floor, "phases": results}, indent=1))
        return
    base = results[0]
    print(f"floor (empty 1 kHz tick, {base_floor['scheduling']}): missed "
          f"{base_floor['missed_pct']:.3f} %, p99 {base_floor['late_p99_ms']:.3f} ms")
    print(f"{'clients':>8}{'p50 ms':>9}{'p99 ms':>9}{'x base':>8}{'missed %':>10}"
          f"{'x floor':>8}{'CPU %':>8}{'click p50/p95 s':>17}{'updates/s per browser':>24}")
    for r in results:
        ups = ", ".join(f"{u:.1f}" for u in r["updates_per_s"]) or "-"
        clk = (f"{r['click_p50_s']:.3f}/{r['click_p95_s']:.3f}" if r["click_p50_s"] is not None
               else "-")
        print(f"{r['clients']:>8}{r['late_p50_ms']:>9.3f}{r['late_p99_ms']:>9.3f}"
              f"{r['late_p99_ms'] / base['late_p99_ms']:>8.2f}{r['missed_pct']:>10.3f}"
              f"{_ratio(r['missed_pct'], base_floor['missed_pct']):>8}{r['cpu_pct']:>8.0f}"
              f"{clk:>17}{ups:>24}")
    for r in results:
        if r["faults"]:
            print(f"{r['clients']} clients: safety {r['safety']}, faults {r['faults']}")
    print(f"loop thread scheduling: {results[0]['scheduling']}; other threads: "
          f"{results[0]['threads_scheduling']}")
    one = [r for r in results if r["clients"] == 1]
    if one:
        r = one[0]
        ok_missed = r["missed_pct"] <= 2 * max(base_floor["missed_pct"], 1e-9)
        ok_click = (r["click_p95_s"] is not None and r["click_p95_s"] <= 1.0
                    and not r["clicks_lost"])
        print(f"targets, one page: missed <= 2x floor {'met' if ok_missed else 'MISSED'} "
              f"({r['missed_pct']:.3f} % vs {base_floor['missed_pct']:.3f} %); clicks p95 "
              f"<= 1 s {'met' if ok_click else 'MISSED'} ({r['click_p95_s']}, lost "
              f"{r['clicks_lost']})")
    ok_rate = all(u >= 25 for r in results for u in r["updates_per_s"])
    print(f">= 25 updates/s per browser: {'met' if ok_rate else 'MISSED'}")


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b > 0 else ("1.00" if a == 0 else "inf")


if __name__ == "__main__":
    sys.exit(main())
