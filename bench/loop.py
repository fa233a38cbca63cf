"""Benchmark: the control loop at 1 kHz against the simulator with drilling, in a thread.

Runs the loop thread (``LoopThread``: the console's loop, ``sys.setswitchinterval`` and
``gc.freeze`` as the console sets them) on the phantom with the novice scenario and the drill
on, for ``--seconds`` (default 30) per phase, ``--runs`` times (default 3), each run:

1. the machine's floor: an EMPTY tick on the same timer, SCHED_FIFO 10, no other thread;
2. the loop alone (normal scheduling);
3. with a CPU-busy pure-Python thread beside it (as the web server will be);
4. the same with the loop thread SCHED_FIFO 10: **the console's scheduling** (its other
   threads stay normal; docs/architecture.md);
5. the same with the trial recorded (``--record``: the session recorder's thread writing);
6. the same as 4 with the busy thread SCHED_FIFO 1 too (what the console once did);
7. the same as 4 with one compiled call per tick (the wait compiled too, but Python between
   every two ticks): what running many ticks per call adds (this tree only).

Prints per run each phase's rate, lateness p50/p99/max (over the whole phase) and missed
ticks beside that run's floor (the ratio of missed ticks to the floor's), then the medians
over the runs, and the targets: with the busy thread under the console's scheduling,
missed ≤ 2× the floor and p99 lateness ≤ 0.5 ms, the same with recording on, and
recording on/off within 1.2× missed.

``--gil``: the time per tick the loop thread runs Python (holds, or waits for, the GIL),
beside the time it runs compiled code without it, with the busy thread, for ``--gil-seconds``.
``--base REV``: the same phases (and ``--gil``) with the code of commit ``REV`` in the same
run (``git archive`` into a temporary folder, this script run there), beside these; and the
``--fast`` trials' results (``bench/trial_results.py``) compared bit for bit.

    python bench/loop.py [--seconds 30] [--runs 3] [--gil] [--base REV]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if os.environ.get("VFCONSOLE_BENCH_TREE"):  # run for another commit's tree (--base)
    sys.path.insert(0, os.environ["VFCONSOLE_BENCH_TREE"])
else:
    sys.path.insert(0, str(HERE.parent))

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.anatomy.sdf import load_or_build  # noqa: E402
from console.app.trial import TrialSpec, run_trial  # noqa: E402
from console.control.timing import LoopTimer, set_thread_realtime_priority  # noqa: E402

PHASES = [
    # (name, busy thread, loop priority, busy priority, record)
    ("alone", False, None, None, False),
    ("busy thread", True, None, None, False),
    ("busy, loop FIFO 10 (console)", True, 10, None, False),
    ("busy, loop FIFO 10, recording", True, 10, None, True),
    ("busy, both FIFO", True, 10, 1, False),
    ("busy, FIFO 10, 1 tick per call", True, 10, None, False),
]
PER_TICK = "busy, FIFO 10, 1 tick per call"
TARGET_PHASES = ("busy, loop FIFO 10 (console)", "busy, loop FIFO 10, recording")


def busy(stop: threading.Event, counter: list, priority=None) -> None:
    """Pure-Python CPU work that holds the GIL as much as the interpreter lets it;
    ``priority``: SCHED_FIFO for this thread."""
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
        out.update(dataclasses.asdict(timer.stats()))

    th = threading.Thread(target=body)
    th.start()
    th.join()
    out["missed_pct"] = 100.0 * out["missed"] / (out["ticks"] + out["missed"])
    return out


def run(seconds: float, seg, fields, with_busy: bool, realtime_priority=None,
        busy_priority=None, record=False, sessions=None, per_tick=False) -> dict:
    """One phase: a real-time novice trial of ``seconds``; ``per_tick``: the loop thread
    makes one compiled call per tick (Python between every two)."""
    from console.loop import ControlLoop
    from console.loop import thread as loop_thread

    saved = getattr(ControlLoop, "_run_in_kernel", None)
    if per_tick:
        ControlLoop._run_in_kernel = lambda self: False
    # The whole phase in the lateness statistics (the loop thread's timer keeps the last
    # 10 s by default; the missed count is the whole phase's either way).
    whole_phase = int(seconds * 1000) + 1000
    loop_thread.LoopTimer = lambda period_s, **kw: LoopTimer(period_s, history=whole_phase,
                                                             **kw)
    stop = threading.Event()
    counter = [0]
    worker = threading.Thread(target=busy, args=(stop, counter, busy_priority), daemon=True)
    if with_busy:
        worker.start()
    try:
        doc = run_trial(seg, fields, TrialSpec(scenario="novice", seconds=seconds, fast=False,
                                               vf_on=True, record=record,
                                               sessions_dir=sessions,
                                               realtime_priority=realtime_priority))
    finally:
        loop_thread.LoopTimer = LoopTimer
        if saved is not None:
            ControlLoop._run_in_kernel = saved
        stop.set()
        if with_busy:
            worker.join()
    loop = doc["loop"]
    loop["busy_iterations"] = counter[0]
    loop["missed_pct"] = 100.0 * loop["missed"] / max(1, loop["ticks"] + loop["missed"])
    if record:
        loop["recording"] = doc.get("recording")
    return loop


# --------------------------------------------------------------------------- GIL


def gil_held_per_tick(seconds: float, seg, fields) -> dict:
    """Python time per tick on the loop thread (it holds the GIL, or waits for it) and the
    compiled time without it, busy thread beside, the console's scheduling. The loop
    thread's Python is measured around what it calls: this tree's compiled runs of ticks
    (``tick_kernel.run_ticks``) or, in a tree that ticks in Python, the whole tick plus the
    timer's spin (its sleep excluded)."""
    from console.loop import ControlLoop

    acc = {"python": 0.0, "nogil": 0.0, "calls": 0, "inside": False}
    saved = []

    def patch(owner, name, wrapper):
        saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, wrapper(getattr(owner, name)))

    if hasattr(ControlLoop, "run"):  # the compiled tick: Python only at the edges
        from console.loop import tick_kernel as tk

        def timed_run(orig):
            def run_(self, *a, **k):
                acc["inside"] = True
                t = time.perf_counter()
                n = orig(self, *a, **k)
                acc["python"] += time.perf_counter() - t
                acc["inside"] = False
                return n
            return run_

        def timed_kernel(orig):
            def kernel(*a, **k):
                t = time.perf_counter()
                out = orig(*a, **k)
                if acc["inside"]:  # (the loop thread's calls, not the first direct tick)
                    acc["nogil"] += time.perf_counter() - t
                    acc["calls"] += 1
                return out
            return kernel

        patch(ControlLoop, "run", timed_run)
        patch(tk, "run_ticks" if hasattr(tk, "run_ticks") else "run_fused", timed_kernel)
    else:  # a tick in Python: all of it holds the GIL, and so does the timer's spin
        def timed_tick(orig):
            def tick(self, *a, **k):
                t = time.perf_counter()
                s = orig(self, *a, **k)
                acc["python"] += time.perf_counter() - t
                acc["calls"] += 1
                return s
            return tick

        def timed_wait(orig):
            def wait(self):
                if not getattr(self, "_bench_sleep", False):
                    sleep = self._sleep

                    def sleeping(s):
                        t = time.perf_counter()
                        sleep(s)
                        acc["nogil"] += time.perf_counter() - t
                    self._sleep, self._bench_sleep = sleeping, True
                t = time.perf_counter()
                r = orig(self)
                acc["python"] += time.perf_counter() - t
                return r
            return wait

        patch(ControlLoop, "tick", timed_tick)
        patch(LoopTimer, "wait", timed_wait)
    stop = threading.Event()
    worker = threading.Thread(target=busy, args=(stop, [0]), daemon=True)
    worker.start()
    try:
        doc = run_trial(seg, fields, TrialSpec(scenario="novice", seconds=seconds, fast=False,
                                               vf_on=True, realtime_priority=10))
    finally:
        stop.set()
        worker.join()
        for owner, name, orig in reversed(saved):
            setattr(owner, name, orig)
    ticks = doc["ticks"]
    python = acc["python"] - acc["nogil"]
    return {"ticks": ticks, "python_us_per_tick": 1e6 * python / ticks,
            "nogil_us_per_tick": 1e6 * acc["nogil"] / ticks,
            "python_calls_per_s": acc["calls"] / seconds,
            "gil_fraction_of_period": python / ticks / 1e-3,
            "missed": doc["loop"]["missed"]}


# --------------------------------------------------------------------------- runs


def measure(args) -> dict:
    """Every run's floor and phases (and the GIL figures): the document this script prints
    with ``--json`` (what ``--base`` reads from the other tree)."""
    from console.loop import ControlLoop

    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    run_trial(seg, fields, TrialSpec(seconds=0.5))  # load every kernel before timing
    run_trial(seg, fields, TrialSpec(seconds=0.5, fast=False))
    out: dict = {"runs": [], "gil": None}
    with tempfile.TemporaryDirectory(prefix="vf-bench-sessions-") as sessions:
        for r in range(args.runs):
            doc = {"floor": floor(args.seconds)}
            for name, b, lp, bp, rec in PHASES:
                if name == PER_TICK and not hasattr(ControlLoop, "_run_in_kernel"):
                    continue  # (a tree whose ticks are Python: nothing to compare)
                doc[name] = run(args.seconds, seg, fields, b, lp, bp, rec, sessions,
                                per_tick=name == PER_TICK)
                print(f"  [{args.label}] run {r + 1}: {name} done", file=sys.stderr, flush=True)
            out["runs"].append(doc)
    if args.gil:
        out["gil"] = gil_held_per_tick(args.gil_seconds, seg, fields)
    return out


def base_tree(rev: str) -> Path:
    """Commit ``rev``'s tree in a temporary folder (``git archive``)."""
    dest = Path(tempfile.mkdtemp(prefix="vf-bench-base-"))
    archive = subprocess.run(["git", "-C", str(HERE.parent), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "x", "-C", str(dest)], input=archive, check=True)
    return dest


def run_base(args, tree: Path) -> dict:
    env = {**os.environ, "VFCONSOLE_BENCH_TREE": str(tree), "PYTHONPATH": str(tree)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--label", "base",
           "--seconds", str(args.seconds), "--runs", str(args.runs),
           "--gil-seconds", str(args.gil_seconds)] + (["--gil"] if args.gil else [])
    done = subprocess.run(cmd, env=env, cwd=tree, check=True, stdout=subprocess.PIPE)
    return json.loads(done.stdout)


def identity(tree: Path) -> list[tuple[list, bool]]:
    """The --fast trials' exact results in this tree and in ``tree``: [(spec, same)]."""
    def results(root: Path) -> list:
        env = {**os.environ, "PYTHONPATH": str(root)}
        done = subprocess.run([sys.executable, str(HERE / "trial_results.py")], env=env,
                              cwd=root, check=True, stdout=subprocess.PIPE)
        return json.loads(done.stdout)

    mine, theirs = results(HERE.parent), results(tree)
    return [(a["spec"], a == b) for a, b in zip(mine, theirs, strict=True)]


def _row(name: str, r: dict, fl: dict) -> str:
    ratio = r["missed"] / fl["missed"] if fl["missed"] else float("inf") if r["missed"] else 1.0
    return (f"{name:>30}: {r['rate_hz']:7.1f} Hz, late p50 {r['late_p50_ms']:.3f} ms, "
            f"p99 {r['late_p99_ms']:.3f} ms, max {r['late_max_ms']:7.2f} ms, missed "
            f"{r['missed']:5d} ({r['missed_pct']:.3f} %) = {ratio:5.2f}x floor  "
            f"[{r.get('scheduling', 'normal')}]")


def report(doc: dict, label: str) -> dict:
    """Print each run beside its floor, then medians; return the medians by phase."""
    print(f"\n== {label} ==")
    for i, run_doc in enumerate(doc["runs"], 1):
        fl = run_doc["floor"]
        print(f"run {i}: floor (empty tick, {fl['scheduling']}): missed {fl['missed']} "
              f"({fl['missed_pct']:.3f} %), p99 {fl['late_p99_ms']:.3f} ms, max "
              f"{fl['late_max_ms']:.2f} ms")
        for name, *_ in PHASES:
            if name in run_doc:
                print(_row(name, run_doc[name], fl))
    med: dict = {}
    for name in ["floor"] + [p[0] for p in PHASES if p[0] in doc["runs"][0]]:
        rs = [d[name] for d in doc["runs"]]
        med[name] = {k: statistics.median(r[k] for r in rs)
                     for k in ("missed", "missed_pct", "late_p99_ms", "late_max_ms")}
        med[name]["ratio"] = statistics.median(
            (d[name]["missed"] / d["floor"]["missed"]) if d["floor"]["missed"] else
            (float("inf") if d[name]["missed"] else 1.0) for d in doc["runs"])
    print(f"medians over {len(doc['runs'])} runs (missed; p99 lateness; missed / that run's "
          "floor):")
    for name, m in med.items():
        print(f"{name:>30}: missed {m['missed']:6.0f} ({m['missed_pct']:.3f} %), p99 "
              f"{m['late_p99_ms']:.3f} ms, max {m['late_max_ms']:.2f} ms, "
              f"{m['ratio']:.2f}x floor")
    g = doc.get("gil")
    if g:
        print(f"GIL: the loop thread runs Python (holds the GIL or waits for it) "
              f"{g['python_us_per_tick']:.1f} µs per tick "
              f"({100 * g['gil_fraction_of_period']:.2f} % of the 1 ms period); without the "
              f"GIL (compiled, or asleep) {g['nogil_us_per_tick']:.1f} µs per tick; "
              f"{g['python_calls_per_s']:.1f} compiled calls (or Python ticks) per s; missed "
              f"{g['missed']} of {g['ticks']}")
    return med


def targets(med: dict, runs: list) -> None:
    print("\ntargets (busy Python thread, the console's scheduling):")
    for name in TARGET_PHASES:
        m = med[name]
        ok = m["ratio"] <= 2.0 and m["late_p99_ms"] <= 0.5
        print(f"  {name}: missed {m['ratio']:.2f}x floor (≤ 2x), p99 {m['late_p99_ms']:.3f} "
              f"ms (≤ 0.5 ms): {'MET' if ok else 'MISSED'}")
    on = [d["busy, loop FIFO 10, recording"]["missed"] for d in runs]
    off = [d["busy, loop FIFO 10 (console)"]["missed"] for d in runs]
    r = [(a + 1) / (b + 1) for a, b in zip(on, off, strict=True)]
    print(f"  recording on/off, missed ticks per run: {on} / {off} -> (on+1)/(off+1) median "
          f"{statistics.median(r):.2f} (≤ 1.2): "
          f"{'MET' if statistics.median(r) <= 1.2 else 'MISSED'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--gil", action="store_true", help="measure the GIL-held time per tick")
    ap.add_argument("--gil-seconds", type=float, default=10.0)
    ap.add_argument("--base", metavar="REV", help="the same, beside, for commit REV")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--label", default="this tree", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.json:
        json.dump(measure(args), sys.stdout)
        return 0
    tree = base_tree(args.base) if args.base else None
    if tree is not None:
        same = identity(tree)
        print(f"--fast trial results, this tree vs {args.base} (bit for bit):")
        for spec, ok in same:
            print(f"  {spec}: {'identical' if ok else 'DIFFERENT'}")
        base = run_base(args, tree)
    mine = measure(args)
    med = report(mine, "this tree")
    targets(med, mine["runs"])
    if tree is not None:
        bmed = report(base, f"base {args.base}")
        print("\nthis tree / base (medians): missed, p99 lateness")
        for name in ["floor"] + [p[0] for p in PHASES if p[0] in bmed]:
            a, b = med[name], bmed[name]
            print(f"{name:>30}: missed {a['missed']:.0f} / {b['missed']:.0f}, p99 "
                  f"{a['late_p99_ms']:.3f} / {b['late_p99_ms']:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
