"""Benchmark: ``vfconsole run`` start-up on the embedded phantom, first and cached, quiet and
beside a CPU-bound process.

Each start is the real command in a child process (``console.app.launch.ConsoleProcess``),
timed until it prints "vfconsole ready"; each run begins with an empty field cache
(``VFCONSOLE_CACHE``) and an empty numba cache (``NUMBA_CACHE_DIR``). Per run:

* *prepare*: ``vfconsole prepare``, the Quickstart's once-after-install step (compiles the
  kernels, caches the phantom's fields and meshes);
* *first*: the first start after it on an anatomy not seen before (the field and mesh
  caches emptied again, the compiled kernels kept): fields and meshes are built;
* *cached*: the next start (everything from the caches);
* *cold*: a first start with no ``prepare`` at all (both caches empty): the warm-up child
  compiles beside the start-up; reported, no target.

The baseline in the same run: the time to import the command (``python -c "import
console.cli"``), the floor any start pays. Targets: first ≤ 15 s and cached ≤ 5 s on a
quiet machine.

    python bench/startup.py [--runs 3] [--source phantom] [--labels CSV] [--quiet-only]
                            [--firsts K] [--no-cold]

A real CT: ``--source ../shared/data/anatomy/labelmaps/jhu_011.seg.nrrd --labels
../shared/data/anatomy/labels.csv`` (its issue target: first ≤ 15 s as well).
"""

from __future__ import annotations

import argparse
import shutil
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


def start_once(env: dict, args: list[str], kind: str = "") -> tuple[float, str]:
    """One start until it serves: (seconds, its output). Prints its steps' own durations."""
    proc = ConsoleProcess(args=args, env=env, ready_timeout_s=600)
    with proc:
        ready = proc.ready_s
    print(f"  {kind or 'start'} {ready:.1f} s, steps: {step_times(proc.output)}", flush=True)
    return ready, proc.output


def step_times(output: str) -> str:
    """"load 1.3, fields 5.8, ..." from a start's numbered steps and their "done in" lines."""
    import re

    names, out = [], []
    for line in output.splitlines():
        m = re.match(r"\[\d+/\d+\] (\S+)", line.strip())
        if m:
            names.append(m.group(1))
        m = re.match(r"done in ([\d.]+) s", line.strip())
        if m and names:
            out.append(f"{names[-1]} {m.group(1)}")
        m = re.match(r"vfconsole ready in ([\d.]+) s", line.strip())
        if m:
            out.append(f"(says ready in {m.group(1)})")
    return ", ".join(out)


def prepare_once(env: dict, args: list[str]) -> float:
    """``vfconsole prepare`` in ``env``: its wall time (s)."""
    import os

    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "console.cli", "prepare", *args], check=True,
                   env={**os.environ, **env}, cwd=str(HERE.parent),
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def burner() -> subprocess.Popen:
    """A CPU-bound process (one core's worth), for the 'busy' phases."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="starts per phase (medians reported)")
    ap.add_argument("--source", default="phantom", help="--anatomy SOURCE of the starts")
    ap.add_argument("--labels", default=None, help="--labels CSV of the source")
    ap.add_argument("--quiet-only", action="store_true",
                    help="skip the starts beside a CPU-bound process")
    ap.add_argument("--firsts", type=int, default=1,
                    help="first starts after each prepare (the caches emptied before each)")
    ap.add_argument("--no-cold", action="store_true", help="skip the starts without prepare")
    args = ap.parse_args()
    extra = ["--anatomy", args.source] + ([] if args.labels is None else
                                          ["--labels", args.labels])
    floor = statistics.median(import_floor() for _ in range(3))
    rows = []
    for busy in (False,) if args.quiet_only else (False, True):
        got = {"prepare": [], "first": [], "cached": [], "cold": []}
        for _ in range(args.runs):
            with tempfile.TemporaryDirectory() as d, tempfile.TemporaryDirectory() as cold:
                env = {"VFCONSOLE_CACHE": f"{d}/cache", "NUMBA_CACHE_DIR": f"{d}/numba",
                       "VFCONSOLE_SESSIONS": f"{d}/sessions"}
                burn = burner() if busy else None
                try:
                    got["prepare"].append(prepare_once(env, extra))
                    for _ in range(args.firsts):
                        for kind in ("sdf", "meshes"):  # a new anatomy: only the kernels kept
                            shutil.rmtree(f"{d}/cache/{kind}", ignore_errors=True)
                        got["first"].append(start_once(env, extra, "first")[0])
                    got["cached"].append(start_once(env, extra, "cached")[0])
                    if not args.no_cold:
                        got["cold"].append(start_once(
                            {"VFCONSOLE_CACHE": f"{cold}/cache",
                             "NUMBA_CACHE_DIR": f"{cold}/numba",
                             "VFCONSOLE_SESSIONS": f"{cold}/sessions"}, extra, "cold")[0])
                finally:
                    if burn is not None:
                        burn.kill()
                        burn.wait()
        rows.append(("busy" if busy else "quiet",
                     {k: statistics.median(v) if v else float("nan") for k, v in got.items()},
                     got))
    print(f"import floor (python -c 'import console.cli'): {floor:.2f} s")
    kinds = ("prepare", "first", "cached", "cold")
    print(f"{'machine':<8}" + "".join(f"{k + ' s':>11}{'x floor':>9}" for k in kinds))
    for name, med, got in rows:
        print(f"{name:<8}" + "".join(f"{med[k]:>11.1f}{med[k] / floor:>9.1f}" for k in kinds))
        print("        runs: " + "; ".join(f"{k} {[round(x, 1) for x in got[k]]}"
                                           for k in kinds))
    quiet = rows[0][1]
    print(f"targets (quiet): first after `vfconsole prepare` <= {TARGET_FIRST_S:g} s "
          f"{'met' if quiet['first'] <= TARGET_FIRST_S else 'MISSED'} ({quiet['first']:.1f} s, "
          f"{quiet['first'] / TARGET_FIRST_S:.2f} of the target); cached <= "
          f"{TARGET_CACHED_S:g} s {'met' if quiet['cached'] <= TARGET_CACHED_S else 'MISSED'} "
          f"({quiet['cached']:.1f} s, {quiet['cached'] / TARGET_CACHED_S:.2f} of the target); "
          f"no prepare (cold) {quiet['cold']:.1f} s, prepare itself {quiet['prepare']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
