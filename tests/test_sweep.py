"""`vfconsole sweep` on a real Ray (console/app/sweep.py, docs/surgeons.md "Sweeps").

One embedded local Ray (the 2×2×2 sweep) and one Ray cluster the module starts itself: a
head on 127.0.0.1 with its own ports, 2 CPUs and its own temporary folder (``ray start
--head --block``), stopped at the end through the processes it started, never a
machine-wide ``ray stop``. Run under ``flock /tmp/vf-heavy.lock``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

# Every Ray of this module (embedded, and the cluster's head and drivers, which inherit the
# environment) stays on loopback: Ray's one-machine switch, read when ray is imported.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
ray = pytest.importorskip("ray")

from console.app import sweep  # noqa: E402
from console.cli import main  # noqa: E402
from console.robots.surgeons import draw  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ processes (/proc)
def _ppid(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


def descendants(root: int) -> set[int]:
    """Every living process whose parent chain reaches ``root``."""
    parents = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            p = _ppid(int(d.name))
            if p is not None:
                parents[int(d.name)] = p
    out, frontier = set(), {root}
    while frontier:
        kids = {c for c, p in parents.items() if p in frontier} - out
        out |= kids
        frontier = kids
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def wait_for(cond, timeout_s: float, what: str, step_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


#: How many ports the Ray head's workers get (``--min/max-worker-port``).
WORKER_PORTS = 150


def worker_port_range_start(*taken: int) -> int:
    """The first of :data:`WORKER_PORTS` + 1 worker ports for the Ray head: below the
    kernel's ephemeral range (``ip_local_port_range``), where ``free_ports`` and every other
    process's outgoing sockets get theirs (a range drawn among them once met one: Ray
    refused to start), and clear of ``taken``; varied by process so that two runs differ."""
    try:
        lo_eph = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        lo_eph = 32768
    rng = random.Random(os.getpid())
    while True:
        low = rng.randrange(10000, max(lo_eph - WORKER_PORTS - 1, 10200), 200)
        if not any(low <= t <= low + WORKER_PORTS for t in taken):
            return low


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["RAY_USAGE_STATS_ENABLED"] = "0"
    return e


def rows(path) -> list[dict]:
    return pq.read_table(path).to_pylist()


# ------------------------------------------------------------------ the cluster
class Cluster:
    def __init__(self, address: str, proc: subprocess.Popen, temp: str):
        self.address, self.proc, self.temp = address, proc, temp

    def processes(self) -> set[int]:
        return descendants(self.proc.pid) | {self.proc.pid}


@pytest.fixture(scope="module")
def cluster():
    temp = tempfile.mkdtemp(prefix="vfray-", dir="/tmp")  # short: Ray's socket paths
    gcs, nm, om, agent, agent_grpc, metrics, rtenv = free_ports(7)
    low = worker_port_range_start(gcs, nm, om, agent, agent_grpc, metrics, rtenv)
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block",
           "--node-ip-address", "127.0.0.1", "--port", str(gcs), "--num-cpus", "2",
           "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", temp,
           "--node-manager-port", str(nm), "--object-manager-port", str(om),
           "--dashboard-agent-listen-port", str(agent),
           "--dashboard-agent-grpc-port", str(agent_grpc),
           "--metrics-export-port", str(metrics), "--runtime-env-agent-port", str(rtenv),
           "--min-worker-port", str(low), "--max-worker-port", str(low + WORKER_PORTS)]
    log = open(Path(temp) / "head.log", "w")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen(cmd, env=env(), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    c = Cluster(f"127.0.0.1:{gcs}", proc, temp)

    def up():
        if proc.poll() is not None:
            raise AssertionError(f"ray start exited: {(Path(temp) / 'head.log').read_text()}")
        return any("raylet" in cmdline(p) for p in c.processes())

    try:
        wait_for(up, 120, "the Ray head's raylet")
        yield c
    finally:
        started = {p: cmdline(p) for p in c.processes()}
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)
        for pid, cl in started.items():  # what the head started and left behind
            if pid != proc.pid and cmdline(pid) == cl and cl:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        log.close()
        shutil.rmtree(temp, ignore_errors=True)


def spec_file(tmp_path, name: str, seeds: int, seconds: float, surgeons=("novice",),
              out: str = "r.parquet") -> Path:
    p = tmp_path / name
    p.write_text(f"""
out = "{out}"
surgeons = {json.dumps(list(surgeons))}
vf = [true, false]
seeds = {seeds}
seconds = {seconds}
[params]
tau0_mm = [1.0]
tauf_mm = [4.0]
lam = [1.0]
""")
    return p


class SweepRun:
    """``vfconsole sweep ARGS`` in a subprocess (stdout and stderr to files in ``folder``)."""

    def __init__(self, args: list[str], folder: Path):
        folder.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = folder / "stdout.txt", folder / "stderr.txt"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "console.cli", "sweep", *args],
                                         env=env(), cwd=REPO, stdout=out, stderr=err)
        self.pid = self.proc.pid

    def wait(self, timeout_s: float, watch=None) -> tuple[int, str, str]:
        """Wait for the exit, calling ``watch()`` every 50 ms meanwhile; (rc, out, err)."""
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None:
            if time.monotonic() > deadline:
                self.proc.kill()
                raise AssertionError(f"sweep still running after {timeout_s} s")
            if watch is not None:
                watch()
            time.sleep(0.05)
        return self.proc.returncode, self.out_path.read_text(), self.err_path.read_text()


# ------------------------------------------------------------------ tests
def test_sweep_without_ray_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    code = main(["sweep", "--anatomy", "phantom", "--out", str(tmp_path / "r.parquet")])
    assert code == 2
    assert "pip install" in capsys.readouterr().err


def single_trial(capsys, surgeon: str, vf: bool, seed: int, seconds: float) -> dict:
    """``vfconsole trial --surgeon ... --fast --json`` of the same trial."""
    capsys.readouterr()
    code = main(["trial", "--surgeon", surgeon, "--vf", "on" if vf else "off", "--seed",
                 str(seed), "--seconds", str(seconds), "--tau0", "1", "--tauf", "4", "--lam",
                 "1", "--fast", "--json"])
    assert code == 0
    return json.loads(capsys.readouterr().out)


def test_2x2x2_sweep_on_local_ray_matches_single_trials(tmp_path, capsys):
    """novice, expert × fixture on, off × seeds 0, 1 on an embedded local Ray: every row,
    the metrics of a single ``vfconsole trial`` of the same seed, and seeds giving different
    trials."""
    spec = sweep.load_spec(spec_file(tmp_path, "s.toml", 2, 3.0, ("novice", "expert")))
    out = sweep.run_sweep(dataclasses.replace(spec, num_cpus=2), progress=False)
    assert not ray.is_initialized()  # the sweep's own Ray is shut down
    assert (out.rows, out.failed, out.ran) == (8, 0, 8)
    got = rows(tmp_path / "r.parquet")
    combos = {(r["surgeon"], r["vf"], r["seed"]) for r in got}
    assert combos == {(s, v, n) for s in ("novice", "expert") for v in (True, False)
                      for n in (0, 1)}
    assert all(r["error"] is None and r["attempts"] == 1 for r in got)
    assert {r["node_id"] for r in got} == set(out.ray["nodes"])
    assert all(r["pid"] != os.getpid() and r["wall_s"] > 0 for r in got)
    assert len({r["anatomy_hash"] for r in got}) == 1 == len({r["version"] for r in got})
    for r in got:  # the drawn parameters are the population's for that seed
        assert r["surgeon_aim_mm"] == draw(r["surgeon"], r["seed"]).aim_mm
        assert (r["tau0_mm"], r["tauf_mm"], r["lam"]) == (1.0, 4.0, 1.0)
    by = {(r["surgeon"], r["vf"], r["seed"]): r for r in got}
    for key in (("novice", True, 1), ("expert", False, 0)):
        single = single_trial(capsys, *key, 3.0)
        r = by[key]
        assert r["drilled_mm3"] == single["drilled_mm3"]
        assert r["damage_mm3"] == sum(single["damage_mm3"].values())
        assert r["damage_bony_labyrinth_mm3"] == single["damage_mm3"]["Bony Labyrinth"]
        assert r["min_distance_facial_nerve_mm"] == single["min_distance_mm"]["Facial Nerve"]
        assert r["ticks"] == single["ticks"] == 3000
    for s in ("novice", "expert"):
        for v in (True, False):
            a, b = by[(s, v, 0)], by[(s, v, 1)]
            assert a["surgeon_speed_mm_s"] != b["surgeon_speed_mm_s"]
            assert (a["drilled_mm3"], a["min_distance_mm"]) != \
                (b["drilled_mm3"], b["min_distance_mm"])


def test_cluster_mode_runs_in_that_clusters_workers(cluster, tmp_path):
    """The quick form with --address: the rows' node id is the cluster's one node and every
    pid is a worker process of the head this test started."""
    out = tmp_path / "c.parquet"
    p = SweepRun(["--anatomy", "phantom", "--surgeon", "novice,expert", "--tau0", "1",
                  "--tauf", "4", "--lam", "1", "--vf", "on", "--seeds", "1", "--out",
                  str(out), "--address", cluster.address, "--json"], tmp_path / "run")
    workers: set[int] = set()  # the head's processes running a trial, seen while it runs

    def watch():
        workers.update(q for q in cluster.processes()
                       if cmdline(q).startswith("ray::trial_task"))

    rc, stdout, stderr = p.wait(400, watch)
    assert rc == 0, stderr[-3000:]
    doc = json.loads(stdout)
    assert doc["rows"] == 2 and doc["failed"] == 0 and doc["out"] == str(out)
    assert doc["ray"]["address"] == cluster.address and len(doc["ray"]["nodes"]) == 1
    got = rows(out)
    assert {r["node_id"] for r in got} == set(doc["ray"]["nodes"])
    for r in got:  # each ran in a worker process of the head this test started
        assert r["pid"] in workers and r["pid"] != p.pid, (r["pid"], sorted(workers))
    print(f"cluster {cluster.address} head pid {cluster.proc.pid}; its trial workers seen: "
          f"{sorted(workers)}; rows: {[(r['node_id'][:12], r['pid']) for r in got]}; "
          f"driver pid {p.pid}")


def test_worker_killed_mid_sweep_is_retried(cluster, tmp_path):
    spec = spec_file(tmp_path, "k.toml", 2, 5.0)
    p = SweepRun([str(spec), "--address", cluster.address, "--json"], tmp_path / "run")

    def running_worker():
        for pid in cluster.processes():
            if cmdline(pid).startswith("ray::trial_task"):
                return pid
        return None

    victim = wait_for(running_worker, 240, "a worker running a trial", step_s=0.05)
    os.kill(victim, signal.SIGKILL)
    rc, stdout, stderr = p.wait(400)
    assert rc == 0, stderr[-3000:]
    got = rows(tmp_path / "r.parquet")
    assert len(got) == 4 and len({r["trial_key"] for r in got}) == 4
    retried = [r for r in got if r["attempts"] == 2]
    assert retried, [(r["attempts"], r["first_error"], r["error"]) for r in got]
    for r in retried:
        assert r["first_error"] and r["pid"] != victim
    assert all(r["error"] is None or r["attempts"] == 2 for r in got)
    print(f"killed worker {victim}; rows (attempts, pid, first_error, error): "
          f"{[(r['attempts'], r['pid'], r['first_error'], r['error']) for r in got]}")


def test_resume_after_an_interrupt_skips_the_finished_rows(cluster, tmp_path):
    spec = spec_file(tmp_path, "i.toml", 4, 3.0)
    path = tmp_path / "r.parquet"
    p = SweepRun([str(spec), "--address", cluster.address], tmp_path / "run1")
    wait_for(lambda: path.exists() and len(rows(path)) >= 1, 300, "the first finished row")
    p.proc.send_signal(signal.SIGINT)
    rc, _, stderr = p.wait(120)
    assert rc == 130, stderr[-3000:]
    assert "resume" in stderr
    first = rows(path)
    assert 1 <= len(first) < 8 and all(r["error"] is None for r in first)
    q = SweepRun([str(spec), "--address", cluster.address, "--json"], tmp_path / "run2")
    rc, stdout, stderr = q.wait(400)
    assert rc == 0, stderr[-3000:]
    assert json.loads(stdout)["rows"] == 8
    final = rows(path)
    assert len(final) == 8 and len({r["trial_key"] for r in final}) == 8
    kept = {r["trial_key"]: json.dumps(r, sort_keys=True) for r in final
            if r["run_id"] == first[0]["run_id"]}  # (JSON: NaN equal to NaN)
    assert kept == {r["trial_key"]: json.dumps(r, sort_keys=True) for r in first}
    assert len({r["run_id"] for r in final}) == 2
