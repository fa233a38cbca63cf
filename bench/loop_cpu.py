"""Benchmark: how much of a core each thread of a running console takes, held and active.

Starts the real ``vfconsole run`` (phantom, simulator, no browser) in a child process and,
``top``-like, reads every thread's user + system time from ``/proc/<pid>/task/*/stat`` at the
start and the end of a ``--seconds`` window (5 s), in two phases:

- **hold**: the console idle after start-up, nobody pressed Enable (the loop ticks and
  holds the robot);
- **active**: control taken and Enable pressed through the REST API (the safety layer
  ``active``), the virtual hand at rest.

The loop thread is the one running ``SCHED_FIFO`` (the console asks for it; where the OS
refuses, the busiest thread is taken and the line says so). Printed per phase: the loop
thread's share of one core, the rest of the process, and the loop's missed ticks in the
window (``GET /api/status``).

``--base DIR``: the same phases, in the same run, for the checkout in ``DIR`` (its own
``console`` package on ``PYTHONPATH`` and its own cache folder, ``$VFCONSOLE_CACHE-base``):
its figures beside this tree's, with the ratio (this / base) of the medians over
``--runs`` (3) alternating runs.

    python bench/loop_cpu.py [--base /tmp/wt-main] [--seconds 5] [--runs 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.app.launch import ConsoleProcess  # noqa: E402

#: ``/proc/<pid>/task/<tid>/stat`` fields after the ``(comm)``: utime, stime, policy.
_UTIME, _STIME, _POLICY = 11, 12, 38
_SCHED_FIFO = 1


def thread_times(pid: int) -> dict[int, tuple[float, int]]:
    """{tid: (user + system CPU seconds, scheduling policy)} of every thread of ``pid``."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            f = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the thread ended meanwhile
        out[int(tid)] = ((int(f[_UTIME]) + int(f[_STIME])) / tick, int(f[_POLICY]))
    return out


def window(proc: ConsoleProcess, seconds: float) -> dict:
    """Per-thread CPU share (cores) over ``seconds`` of ``proc``; the loop's missed ticks."""
    missed0 = proc.get("/api/status")["loop"]["missed"]
    a = thread_times(proc.pid())
    t0 = time.monotonic()
    time.sleep(seconds)  # (a measurement window, not a wait for a condition)
    b = thread_times(proc.pid())
    dt = time.monotonic() - t0
    missed = proc.get("/api/status")["loop"]["missed"] - missed0
    share = {tid: (b[tid][0] - a[tid][0]) / dt for tid in b if tid in a}
    fifo = [tid for tid in share if b[tid][1] == _SCHED_FIFO]
    loop_tid = fifo[0] if len(fifo) == 1 else max(share, key=share.get)
    return {"loop_core": share[loop_tid], "loop_is_fifo": len(fifo) == 1,
            "rest_core": sum(share.values()) - share[loop_tid],
            "threads": len(share), "missed": missed, "seconds": dt}


def run_once(tree: Path, cache: str, seconds: float) -> dict:
    """Both phases on one console of ``tree``."""
    env = {"PYTHONPATH": str(tree), "VFCONSOLE_CACHE": cache}
    with ConsoleProcess(env=env, ready_timeout_s=300) as proc:
        return _phases(proc, tree, seconds)


def _phases(proc: ConsoleProcess, tree: Path, seconds: float) -> dict:
    time.sleep(2.0)  # start-up's last allocations and the first status reads settle
    hold = window(proc, seconds)
    proc.take_control()
    status, doc = proc.send("POST", "/api/enable")
    if status != 200:
        raise SystemExit(f"{tree}: enable refused: {status} {doc}")
    deadline = time.monotonic() + 10
    while (st := proc.get("/api/status"))["safety"] != "active":
        if time.monotonic() > deadline:
            raise SystemExit(f"{tree}: the safety layer never read active: safety "
                             f"{st['safety']!r}, conditions {st['conditions']}, fault "
                             f"{st['fault']}, robot {st['robot_state']!r}")
        time.sleep(0.05)
    active = window(proc, seconds)
    if proc.get("/api/status")["safety"] != "active":
        raise SystemExit(f"{tree}: the console left active during the window")
    return {"hold": hold, "active": active}


def _median(runs: list[dict], phase: str, key: str) -> float:
    return statistics.median(r[phase][key] for r in runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, help="a checkout to measure beside this tree")
    ap.add_argument("--seconds", type=float, default=5.0, help="each phase's window (s)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cache = os.environ.get("VFCONSOLE_CACHE", "/tmp/vfcache-bench")
    # The child starts in this checkout (ConsoleProcess): -P keeps its working folder off
    # sys.path, so PYTHONPATH alone says which tree's console it runs.
    os.environ["VFCONSOLE_LAUNCH"] = "-P -m console.cli"
    trees = {"this": (HERE.parent, cache)}
    if args.base is not None:
        trees["base"] = (args.base.resolve(), cache + "-base")
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for i in range(args.runs):
        for name, (tree, c) in trees.items():
            r = run_once(tree, c, args.seconds)
            runs[name].append(r)
            print(f"run {i + 1} {name}: " + "; ".join(
                f"{ph} loop {r[ph]['loop_core']:.3f} core"
                f"{'' if r[ph]['loop_is_fifo'] else ' (busiest thread: no FIFO thread)'}, "
                f"rest {r[ph]['rest_core']:.3f}, missed {r[ph]['missed']}"
                for ph in ("hold", "active")), flush=True)
    print(f"medians over {args.runs} runs, {args.seconds:g} s windows:")
    for ph in ("hold", "active"):
        line = f"  {ph:6s}"
        for name in trees:
            line += (f"  {name}: loop {_median(runs[name], ph, 'loop_core'):.3f} core, "
                     f"rest {_median(runs[name], ph, 'rest_core'):.3f}, "
                     f"missed {_median(runs[name], ph, 'missed'):g}")
        if "base" in trees:
            base = _median(runs["base"], ph, "loop_core")
            line += f"  loop this/base {_median(runs['this'], ph, 'loop_core') / base:.2f}"
        print(line)
    if args.json:
        print(json.dumps({k: [{"tree": str(trees[k][0]), **r} for r in v]
                          for k, v in runs.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
