"""Benchmark: how long the console's page holds its browser's main thread, full vs light scene.

A page drawn without a GPU (Chromium's software WebGL) waits on its main thread for every
frame it draws, and viser applies the panels' messages (the state banner among them) on that
thread: the page follows the console no faster than it draws (docs/architecture.md, the web
console). For each scene detail (``--scene full`` and ``--scene light``), side by side in one
run, this starts the real ``vfconsole run`` (phantom, simulator) in a child process, opens one
headless Chromium page on it (Playwright, Debian's chromium, 1280×800, as the browser tests)
and measures over ``--seconds``, ``--repeats`` times:

- **held**: the gaps of a 50 ms ``setInterval`` in the page (p50 and max, ms): how long the
  main thread was held at a time (50 ms: never held);
- **banner**: the intervals between new copies of the state banner in the page's DOM (p50 and
  max, ms); the console sends one every 200 ms, so 200 ms means the page keeps up;
- **script**: the time the page's own frame callbacks take (p50, ms), to tell the JavaScript
  from the rasteriser.

Prints each figure with the light/full ratio (medians over the repeats). Target: the banner's
copies arrive at the console's pace (p50 ≤ 250 ms) and the main thread is never held 1 s.

    python bench/page_frames.py [--seconds 10] [--repeats 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the package, not bench/console.py
sys.path.insert(0, str(ROOT / "tests"))  # browser_fixtures

from browser_fixtures import launch_browser, open_console  # noqa: E402

from console.app.launch import ConsoleProcess  # noqa: E402

#: Wraps requestAnimationFrame before the page loads to time the page's frame callbacks.
FRAME_TIMER = """(() => { const raf = window.requestAnimationFrame.bind(window);
  window.__vfFrames = [];
  window.requestAnimationFrame = (f) => raf((t) => { const a = performance.now(); f(t);
    window.__vfFrames.push(performance.now() - a); }); })()"""

#: Measures ``ms`` milliseconds in the page: timer gaps, banner copy intervals, frame scripts.
MEASURE = """ms => new Promise(done => {
  const t0 = performance.now(); let last = t0; const gaps = [], copies = [];
  window.__vfFrames = [];
  const timer = setInterval(() => { const n = performance.now(); gaps.push(n - last);
    last = n; }, 50);
  const seen = new MutationObserver(() => { const b = document.querySelector('.vf-banner');
    if (b && (copies.length === 0 || copies[copies.length - 1][1] !== b.dataset.seq))
      copies.push([performance.now(), b.dataset.seq]); });
  seen.observe(document.body, {subtree: true, childList: true, attributes: true});
  setTimeout(() => { clearInterval(timer); seen.disconnect();
    const iv = copies.slice(1).map((c, i) => c[0] - copies[i][0]);
    done({gaps, iv, frames: window.__vfFrames.slice()}); }, ms);
})"""


def _p50(xs):
    return statistics.median(xs) if xs else float("nan")


def measure(scene: str, seconds: float) -> dict:
    """One console with ``--scene scene``, one page: the figures of the module docstring."""
    with ConsoleProcess(["--scene", scene], ready_timeout_s=600) as proc:
        with launch_browser() as browser:
            page = open_console(browser, proc.viewer_url,
                                before_goto=lambda p: p.add_init_script(FRAME_TIMER))
            page.wait_for_timeout(5000)  # first frames of the scene (meshes arriving)
            r = page.evaluate(MEASURE, seconds * 1000)
            url = page.url
    return {"scene": scene, "url": url,
            "held_p50_ms": _p50(r["gaps"]), "held_max_ms": max(r["gaps"], default=float("nan")),
            "banner_p50_ms": _p50(r["iv"]), "banner_max_ms": max(r["iv"], default=float("nan")),
            "script_p50_ms": _p50(r["frames"]), "frames": len(r["frames"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring time per page (s)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each scene, alternated")
    ap.add_argument("--json", action="store_true", help="print the runs as JSON too")
    args = ap.parse_args(argv)
    runs = {"full": [], "light": []}
    for _ in range(args.repeats):
        for scene in ("full", "light"):  # alternated: a machine's load hits both alike
            runs[scene].append(measure(scene, args.seconds))
    keys = ("held_p50_ms", "held_max_ms", "banner_p50_ms", "banner_max_ms", "script_p50_ms")
    med = {s: {k: statistics.median(r[k] for r in rs) for k in keys} for s, rs in runs.items()}
    print(f"page main thread, 1280x800, {args.repeats} runs x {args.seconds:g} s per scene "
          "(medians):")
    print(f"{'':16}{'full':>10}{'light':>10}{'light/full':>12}")
    for k in keys:
        f, li = med["full"][k], med["light"][k]
        print(f"{k:16}{f:10.0f}{li:10.0f}{li / f if f else float('nan'):12.2f}")
    ok = med["light"]["banner_p50_ms"] <= 250 and med["light"]["held_max_ms"] < 1000
    print(f"target (light: banner p50 <= 250 ms, never held 1 s): {'met' if ok else 'MISSED'}")
    if args.json:
        print(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
