"""Benchmark: headless phantom trials in a plain serial loop and as Ray tasks, in one run.

The same trials (population novice, seeds 0.., fixture on, ``--seconds`` of simulated time,
``--fast``) three ways, side by side:

1. **serial**: ``run_trial`` in this process, one after another (the baseline); the median
   per-trial time is a phantom trial's time;
2. **Ray, 1 worker**: an embedded local Ray with ``num_cpus=1``, the trials as the sweep's
   own task (``console.app.sweep.trial_task``, fields put in the object store once);
3. **Ray, 2 workers**: the same with ``num_cpus=2``.

Ray's workers run at the serial loop's priority here (Ray nices them to 15 by default, the
sweep's setting, so that a sweep yields to the rest of the machine). Each Ray set first
runs one task per worker (its imports, the compiled kernels from numba's
cache, the anatomy from the object store: once per worker process, not per trial) and then
``--batches`` timed batches of ``--per-worker`` trials per worker; trials/s is the median over
the batches. Prints trials/s of each, Ray's overhead per trial against the serial median
(target ≤ 10 %), and the scaling from 1 to 2 workers (target ≥ 1.7×), with the machine's
load before and after and the busiest other processes (the machine has 2 cores and is
shared: run it under ``flock /tmp/vf-heavy.lock``).

    python bench/sweep.py [--seconds 5] [--serial 6] [--per-worker 3] [--batches 3]
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.anatomy.sdf import load_or_build  # noqa: E402
from console.app import sweep  # noqa: E402
from console.app.trial import run_trial  # noqa: E402


def jobs(seg, fields, n: int, seconds: float, first_seed: int = 0) -> list[dict]:
    spec = sweep.SweepSpec(anatomies=(sweep.AnatomySpec("phantom"),), surgeons=("novice",),
                           params=(sweep.ParamSet("global", 1.0, 4.0, 1.0),), vf=(True,),
                           seeds=tuple(range(first_seed, first_seed + n)), out="-",
                           seconds=seconds)
    info = {"source": "phantom", "hash": seg.content_hash(), "names": list(fields.names)}
    return sweep.expand(spec, [info])


def machine_state() -> str:
    load = os.getloadavg()
    top = subprocess.run(["ps", "-eo", "pcpu,pid,args", "--sort=-pcpu"], capture_output=True,
                         text=True).stdout.splitlines()[1:6]
    others = "\n".join("    " + line[:110] for line in top)
    return f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; busiest:\n{others}"


def serial(seg, fields, js: list[dict]) -> list[float]:
    times = []
    for job in js:
        t = time.perf_counter()
        run_trial(seg, fields, sweep.job_spec(job))
        times.append(time.perf_counter() - t)
    return times


def ray_rate(seg, fields, workers: int, per_worker: int, batches: int,
             seconds: float) -> tuple[list[float], list[float]]:
    """(trials/s of each timed batch, wall of each warm-up task) on ``workers`` workers."""
    import ray

    # Ray nices its workers to 15 by default (a sweep yields to the rest of the machine);
    # here they get the serial loop's priority, so that on a shared machine the comparison
    # is of the same work at the same priority.
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
             configure_logging=False, _system_config={"worker_niceness": 0})
    try:
        task = ray.remote(max_retries=0)(sweep.trial_task)
        holder = [seg.content_hash(), ray.put(pickle.dumps((seg, fields), protocol=5))]
        warm = ray.get([task.remote(holder, j) for j in jobs(seg, fields, workers, seconds,
                                                             1000)])
        rates = []
        for b in range(batches):
            js = jobs(seg, fields, workers * per_worker, seconds, 100 * b)
            t = time.perf_counter()
            ray.get([task.remote(holder, j) for j in js])
            rates.append(len(js) / (time.perf_counter() - t))
        return rates, [r["wall_s"] for r in warm]
    finally:
        ray.shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds a trial")
    ap.add_argument("--serial", type=int, default=6, help="serial trials")
    ap.add_argument("--per-worker", type=int, default=3, help="trials per worker per batch")
    ap.add_argument("--batches", type=int, default=3, help="timed batches per Ray set")
    args = ap.parse_args()

    sweep.import_ray(local=True)  # the embedded Ray on loopback, as the sweep's own
    print(f"machine: {os.cpu_count()} cores; before: {machine_state()}")
    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    run_trial(seg, fields, sweep.job_spec(jobs(seg, fields, 1, 0.05, 999)[0]))  # kernels
    t_serial = serial(seg, fields, jobs(seg, fields, args.serial, args.seconds))
    med = statistics.median(t_serial)
    r1, w1 = ray_rate(seg, fields, 1, args.per_worker, args.batches, args.seconds)
    r2, w2 = ray_rate(seg, fields, 2, args.per_worker, args.batches, args.seconds)
    rate_serial, rate1, rate2 = 1 / med, statistics.median(r1), statistics.median(r2)
    overhead = 1 / rate1 - med
    scaling = rate2 / rate1
    print(f"\nphantom trial: novice population, fixture on, {args.seconds} s simulated "
          f"({int(args.seconds * 1000)} ticks)")
    print(f"serial loop   : median {med:.3f} s/trial over {len(t_serial)} trials "
          f"(min {min(t_serial):.3f}, max {max(t_serial):.3f}) -> {rate_serial:.3f} trials/s")
    print(f"ray, 1 worker : {rate1:.3f} trials/s (median of {args.batches} batches of "
          f"{args.per_worker}: {', '.join(f'{r:.3f}' for r in r1)}); warm-up task "
          f"{max(w1):.1f} s")
    print(f"ray, 2 workers: {rate2:.3f} trials/s (median of {args.batches} batches of "
          f"{2 * args.per_worker}: {', '.join(f'{r:.3f}' for r in r2)}); warm-up tasks "
          f"{max(w2):.1f} s")
    print(f"ray overhead per trial (1 worker vs serial): {overhead * 1000:+.1f} ms = "
          f"{overhead / med:+.1%} of a trial (target <= 10 %)")
    print(f"scaling 1 -> 2 workers: {scaling:.2f}x (target >= 1.7x); ray-2 / serial "
          f"{rate2 / rate_serial:.2f}x")
    print(f"after: {machine_state()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
