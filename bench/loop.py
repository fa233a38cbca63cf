"""Benchmark: the control loop at 1 kHz against the simulator with drilling, in a thread.

Runs the loop thread (absolute deadlines, sleep-then-spin, skipped missed slots,
``sys.setswitchinterval`` and ``gc.freeze`` as the console does) on the phantom with the novice
scenario and the drill on, for ``--seconds`` (default 30), three times side by side in one
run: alone, with a CPU-busy pure-Python thread beside it (as the web server will be), and
with the busy thread while the loop thread runs SCHED_FIFO 10 as the console asks (where the
OS permits; the scheduling granted is printed). Prints the
achieved rate, the lateness p50/p99/max and the missed ticks of both, and their ratio.
Target: p99 lateness ≤ 0.5 ms and ≤ 0.1 % missed ticks with the busy thread.

    python bench/loop.py [--seconds 30]
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.anatomy.sdf import load_or_build  # noqa: E402
from console.trial import TrialSpec, run_trial  # noqa: E402


def busy(stop: threading.Event, counter: list) -> None:
    """Pure-Python CPU work that holds the GIL as much as the interpreter lets it."""
    n = 0
    while not stop.is_set():
        for i in range(1000):
            n += i * i % 7
        counter[0] += 1


def run(seconds: float, with_busy: bool, seg, fields, realtime_priority=None) -> dict:
    stop = threading.Event()
    counter = [0]
    worker = threading.Thread(target=busy, args=(stop, counter), daemon=True)
    if with_busy:
        worker.start()
    try:
        doc = run_trial(seg, fields, TrialSpec(scenario="novice", seconds=seconds, fast=False,
                                               vf_on=True,
                                               realtime_priority=realtime_priority))
    finally:
        stop.set()
        if with_busy:
            worker.join()
    loop = doc["loop"]
    loop["busy_iterations"] = counter[0]
    loop["missed_pct"] = 100.0 * loop["missed"] / max(1, loop["ticks"] + loop["missed"])
    return loop


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    run_trial(seg, fields, TrialSpec(seconds=0.5))  # load every kernel before timing
    alone = run(args.seconds, False, seg, fields)
    loaded = run(args.seconds, True, seg, fields)
    rt = run(args.seconds, True, seg, fields, realtime_priority=10)
    for name, r in (("alone", alone), ("with busy thread", loaded),
                    ("busy + SCHED_FIFO", rt)):
        print(f"{name:>17}: {r['rate_hz']:7.1f} Hz, late p50 {r['late_p50_ms']:.3f} ms, "
              f"p99 {r['late_p99_ms']:.3f} ms, max {r['late_max_ms']:.2f} ms, missed "
              f"{r['missed']} ({r['missed_pct']:.3f} %) of {r['ticks'] + r['missed']} slots"
              f"  [{r.get('scheduling', 'normal')}]")
    print(f"busy thread iterations: {loaded['busy_iterations']} (normal), "
          f"{rt['busy_iterations']} (loop SCHED_FIFO)")
    for name, r in (("busy", loaded), ("busy + SCHED_FIFO", rt)):
        ratio = r["late_p99_ms"] / alone["late_p99_ms"] if alone["late_p99_ms"] else float("nan")
        print(f"p99 lateness {name}/alone: {ratio:.1f}x")
    print("target with busy thread: p99 <= 0.5 ms, missed <= 0.1 %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
