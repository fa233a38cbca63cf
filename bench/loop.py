"""Benchmark: the control loop at 1 kHz against the simulator with drilling, in a thread.

Runs the loop thread (absolute deadlines, sleep-then-spin, skipped missed slots,
``sys.setswitchinterval`` and ``gc.freeze`` as the console does) on the phantom with the novice
scenario and the drill on, for ``--seconds`` (default 30) each, side by side in one run:

1. the machine's floor: an EMPTY tick on the same timer, SCHED_FIFO 10, no other thread;
2. the loop alone (normal scheduling);
3. with a CPU-busy pure-Python thread beside it (as the web server will be);
4. the same with the loop thread SCHED_FIFO 10, as the console asks (where the OS permits;
   the scheduling granted is printed);
5. the same with the busy thread SCHED_FIFO 1 too, as the console raises its other threads
   (a thread holding the GIL is then not preempted by other processes while the loop waits).

Prints the achieved rate, lateness p50/p99/max and missed ticks of each, and the ratios.
Target: p99 lateness ≤ 0.5 ms and ≤ 0.1 % missed ticks with the busy thread.

    python bench/loop.py [--seconds 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.anatomy.sdf import load_or_build  # noqa: E402
from console.app.trial import TrialSpec, run_trial  # noqa: E402
from console.control.timing import LoopTimer, set_thread_realtime_priority  # noqa: E402


def busy(stop: threading.Event, counter: list, priority=None) -> None:
    """Pure-Python CPU work that holds the GIL as much as the interpreter lets it;
    ``priority``: SCHED_FIFO for this thread (the console raises its other threads to 1)."""
    if priority is not None:
        set_thread_realtime_priority(priority)
    n = 0
    while not stop.is_set():
        for i in range(1000):
            n += i * i % 7
        counter[0] += 1


def floor(seconds: float, realtime_priority=10) -> dict:
    """The environment's floor: an EMPTY 1 kHz tick (LoopTimer alone, no work, no other
    thread) on a thread at ``realtime_priority``. Missed slots here are the machine's (host
    preemption of the virtual CPU, kernel work), not the loop's."""
    out: dict = {}

    def body() -> None:
        out["scheduling"] = (set_thread_realtime_priority(realtime_priority)
                             if realtime_priority is not None else "normal")
        n = int(seconds * 1000)
        timer = LoopTimer(1e-3, history=n)  # the whole run in the statistics, as the loop's
        timer.start()
        for _ in range(n):
            timer.wait()
        out.update(dataclasses.asdict(timer.stats()), busy_iterations=0,
                   missed_pct=100.0 * timer.missed / (timer.ticks + timer.missed))

    th = threading.Thread(target=body)
    th.start()
    th.join()
    return out


def run(seconds: float, with_busy: bool, seg, fields, realtime_priority=None,
        busy_priority=None) -> dict:
    stop = threading.Event()
    counter = [0]
    worker = threading.Thread(target=busy, args=(stop, counter, busy_priority), daemon=True)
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
    empty = floor(args.seconds)
    alone = run(args.seconds, False, seg, fields)
    loaded = run(args.seconds, True, seg, fields)
    rt = run(args.seconds, True, seg, fields, realtime_priority=10)
    rt_all = run(args.seconds, True, seg, fields, realtime_priority=10, busy_priority=1)
    for name, r in (("empty tick (floor)", empty), ("alone", alone),
                    ("with busy thread", loaded), ("busy + SCHED_FIFO", rt),
                    ("both SCHED_FIFO", rt_all)):
        print(f"{name:>18}: {r['rate_hz']:7.1f} Hz, late p50 {r['late_p50_ms']:.3f} ms, "
              f"p99 {r['late_p99_ms']:.3f} ms, max {r['late_max_ms']:.2f} ms, missed "
              f"{r['missed']} ({r['missed_pct']:.3f} %) of {r['ticks'] + r['missed']} slots"
              f"  [{r.get('scheduling', 'normal')}]")
    print(f"busy thread iterations: {loaded['busy_iterations']} (normal), "
          f"{rt['busy_iterations']} (loop SCHED_FIFO)")
    for name, r in (("busy", loaded), ("busy + SCHED_FIFO", rt), ("both SCHED_FIFO", rt_all)):
        ratio = r["late_p99_ms"] / alone["late_p99_ms"] if alone["late_p99_ms"] else float("nan")
        print(f"p99 lateness {name}/alone: {ratio:.1f}x")
    for name, r in (("both SCHED_FIFO", rt_all),):
        print(f"missed ticks {name} / empty-tick floor: {r['missed']} / {empty['missed']}")
    print("target with busy thread: p99 <= 0.5 ms, missed <= 0.1 %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
