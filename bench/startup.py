"""Benchmark: ``vfconsole run`` start-up on the embedded phantom, first and cached, quiet and
beside a CPU-bound process.

Each start is the real command in a child process (``console.app.launch.ConsoleProcess``),
timed until it prints "vfconsole ready". *First* starts get an empty field cache
(``VFCONSOLE_CACHE``) and an empty numba cache (``NUMBA_CACHE_DIR``): everything is built and
compiled, the warm-up child included. *Cached* starts reuse both. The baseline in the same
run: the time to import the command (``python -c "import console.cli"``), the floor any
start pays. Targets: first ≤ 15 s and cached ≤ 5 s on a quiet machine.

    python bench/startup.py [--runs 3] [--source phantom]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.app.launch import ConsoleProcess  # noqa: E402

TARGET_FIRST_S = 15.0
TARGET_CACHED_S = 5.0


def import_floor() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import console.cli"], check=True,
                   cwd=str(HERE.parent))
    return time.perf_counter() - t0


def start_once(env: dict, args: list[str]) -> tuple[float, str]:
    proc = ConsoleProcess(args=args, env=env, ready_timeout_s=600)
    with proc:
        ready = proc.ready_s
    return ready, proc.output


def burner() -> subprocess.Popen:
    """A CPU-bound process (one core's worth), for the 'busy' phases."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="starts per phase (medians reported)")
    ap.add_argument("--source", default="phantom", help="--anatomy SOURCE of the starts")
    args = ap.parse_args()
    extra = ["--anatomy", args.source]
    floor = statistics.median(import_floor() for _ in range(3))
    rows = []
    for busy in (False, True):
        firsts, cached = [], []
        for _ in range(args.runs):
            with tempfile.TemporaryDirectory() as d:
                env = {"VFCONSOLE_CACHE": f"{d}/cache", "NUMBA_CACHE_DIR": f"{d}/numba",
                       "VFCONSOLE_SESSIONS": f"{d}/sessions"}
                burn = burner() if busy else None
                try:
                    firsts.append(start_once(env, extra)[0])
                    cached.append(start_once(env, extra)[0])
                finally:
                    if burn is not None:
                        burn.kill()
                        burn.wait()
        rows.append(("busy" if busy else "quiet", statistics.median(firsts),
                     statistics.median(cached), firsts, cached))
    print(f"import floor (python -c 'import console.cli'): {floor:.2f} s")
    print(f"{'machine':<8}{'first s':>9}{'x floor':>9}{'cached s':>10}{'x floor':>9}  runs")
    for name, f, c, fs, cs in rows:
        print(f"{name:<8}{f:>9.1f}{f / floor:>9.1f}{c:>10.1f}{c / floor:>9.1f}  "
              f"first {[round(x, 1) for x in fs]}, cached {[round(x, 1) for x in cs]}")
    quiet = rows[0]
    print(f"targets (quiet): first <= {TARGET_FIRST_S:g} s "
          f"{'met' if quiet[1] <= TARGET_FIRST_S else 'MISSED'} ({quiet[1]:.1f} s, "
          f"{quiet[1] / TARGET_FIRST_S:.2f} of the target); cached <= {TARGET_CACHED_S:g} s "
          f"{'met' if quiet[2] <= TARGET_CACHED_S else 'MISSED'} ({quiet[2]:.1f} s, "
          f"{quiet[2] / TARGET_CACHED_S:.2f} of the target)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
