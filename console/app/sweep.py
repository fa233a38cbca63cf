"""Parameter sweeps on Ray: many headless ``--fast`` trials, one Parquet row each.

A sweep is a grid (docs/surgeons.md, "Sweeps"): anatomy sources × surgeon populations ×
fixture parameter sets (a grid or random samples, for every anatomy or one structure) ×
fixture on/off × compliance mode × seeds. Each trial is a Ray task running
:func:`console.app.trial.run_trial`; Ray schedules them (locally, embedded, by default; on an
existing cluster with ``address``). The segmentation and its distance fields are loaded or
built once per anatomy here, in the driver, and put in Ray's object store once; every worker
process takes them from there once and keeps them (:func:`_shared`), never rebuilding them.

Results stream to one Parquet file (:class:`ResultsFile`): every finished trial is a row,
and the file is rewritten atomically (temporary file, rename) at most once a second, so
what is on disk is always a whole table of finished rows, also after Ctrl-C or a crash of
the driver. A re-run of the same sweep reads the file and skips every finished row (rows
that failed are tried again). A trial that raises, or whose worker process dies, is
submitted once more; if it fails again its row records the error and the sweep goes on.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import pickle
import socket
import sys
import time
import tomllib
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..control.virtual_fixture import MODES, FixtureParams, preset_params
from ..robots.surgeons import POPULATIONS
from ..session.schema import anatomy_slugs

RAY_MISSING = ("vfconsole sweep needs Ray: pip install 'vfconsole[sweep]' (or pip install "
               "'ray>=2.40,<3')")

#: How often (s) at most the results file is rewritten while trials finish.
FLUSH_EVERY_S = 1.0


class SweepError(ValueError):
    """A sweep spec or a results file that cannot be used (the message names the field)."""


# ------------------------------------------------------------------ the spec
@dataclass(frozen=True)
class AnatomySpec:
    """One anatomy source of a sweep (the ``SOURCE`` arguments of every command)."""

    source: str
    labels: str | None = None
    spacing: tuple | None = None
    header: str | None = None
    margin_mm: float | None = None


@dataclass(frozen=True)
class ParamSet:
    """One fixture parameter set: ``scope`` ``global`` (every anatomy) or one anatomy's
    name (only its τ0/τf/λ; the others keep the sweep's preset)."""

    scope: str
    tau0_mm: float
    tauf_mm: float
    lam: float

    def __post_init__(self) -> None:
        FixtureParams(self.tau0_mm, self.tauf_mm, self.lam)  # the sliders' validator


@dataclass(frozen=True)
class SweepSpec:
    """A whole sweep: what to run, where the rows go, which Ray to use."""

    anatomies: tuple[AnatomySpec, ...]
    surgeons: tuple[str, ...]
    params: tuple[ParamSet, ...]
    vf: tuple[bool, ...]
    seeds: tuple[int, ...]
    out: str
    modes: tuple[str, ...] = ("paper",)
    target: str = "Bony Labyrinth"
    preset: str = "dental_stone"
    seconds: float | None = None
    burr_radius_mm: float = 1.0
    address: str | None = None
    num_cpus: int | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("anatomies", "surgeons", "params", "vf", "seeds", "modes"):
            if not getattr(self, name):
                raise SweepError(f"sweep: {name} is empty")
        for s in self.surgeons:
            if s not in POPULATIONS:
                raise SweepError(f"sweep: surgeon {s!r}: valid {', '.join(POPULATIONS)}")
        for m in self.modes:
            if m not in MODES:
                raise SweepError(f"sweep: mode {m!r}: valid {', '.join(MODES)}")
        for s in self.seeds:
            if isinstance(s, bool) or not isinstance(s, int) or s < 0:
                raise SweepError(f"sweep: seed {s!r} must be an integer ≥ 0")
        if self.seconds is not None and not (math.isfinite(self.seconds) and self.seconds > 0):
            raise SweepError(f"sweep: seconds {self.seconds!r} must be > 0")
        if self.num_cpus is not None and (isinstance(self.num_cpus, bool)
                                          or not isinstance(self.num_cpus, int)
                                          or self.num_cpus < 1):
            raise SweepError(f"sweep: ray.num_cpus {self.num_cpus!r} must be an integer ≥ 1")
        preset_params(self.preset, ())  # ValueError naming the valid presets


def _floats(v, where: str) -> list[float]:
    vals = v if isinstance(v, list) else [v]
    out = []
    for x in vals:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise SweepError(f"{where}: {x!r} is not a finite number")
        out.append(float(x))
    if not out:
        raise SweepError(f"{where}: empty list")
    return out


def grid_params(scope: str, tau0, tauf, lam) -> list[ParamSet]:
    """Every combination of the τ0, τf and λ lists (the product), each checked."""
    out = []
    for t0, tf, la in itertools.product(tau0, tauf, lam):
        try:
            out.append(ParamSet(scope, t0, tf, la))
        except ValueError as exc:
            raise SweepError(f"params ({scope}): tau0 {t0}, tauf {tf}, lam {la}: {exc}") \
                from None
    return out


def random_params(scope: str, n: int, seed: int, tau0, tauf, lam) -> list[ParamSet]:
    """``n`` sets drawn uniformly in the ``[min, max]`` of each of τ0, τf, λ (seeded);
    draws with τ0 ≥ τf are drawn again."""
    for name, r in (("tau0_mm", tau0), ("tauf_mm", tauf), ("lam", lam)):
        if len(r) != 2 or r[0] > r[1]:
            raise SweepError(f"params ({scope}): random needs {name} = [min, max], got {r}")
    rng = np.random.default_rng(seed)
    out: list[ParamSet] = []
    for _ in range(1000 * n):
        if len(out) == n:
            break
        t0, tf, la = (float(rng.uniform(*r)) for r in (tau0, tauf, lam))
        try:
            out.append(ParamSet(scope, round(t0, 4), round(tf, 4), round(la, 4)))
        except ValueError:
            continue
    if len(out) < n:
        raise SweepError(f"params ({scope}): the ranges give no valid τ0 < τf")
    return out


def _params_table(doc: dict, k: int) -> list[ParamSet]:
    where = f"params[{k}]"
    known = {"scope", "tau0_mm", "tauf_mm", "lam", "random", "random_seed"}
    if not isinstance(doc, dict) or set(doc) - known:
        raise SweepError(f"{where}: keys among {sorted(known)}")
    scope = doc.get("scope", "global")
    lists = [_floats(doc[key], f"{where}.{key}") if key in doc else None
             for key in ("tau0_mm", "tauf_mm", "lam")]
    if any(v is None for v in lists):
        raise SweepError(f"{where}: needs tau0_mm, tauf_mm and lam")
    if "random" in doc:
        n = doc["random"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise SweepError(f"{where}.random must be an integer ≥ 1")
        return random_params(scope, n, int(doc.get("random_seed", 0)), *lists)
    return grid_params(scope, *lists)


def _anatomy(doc, k: int) -> AnatomySpec:
    if isinstance(doc, str):
        return AnatomySpec(doc)
    known = {"source", "labels", "spacing", "header", "margin_mm"}
    if not isinstance(doc, dict) or "source" not in doc or set(doc) - known:
        raise SweepError(f"anatomy[{k}]: a SOURCE string or a table with source (and "
                         f"optionally {sorted(known - {'source'})})")
    spacing = doc.get("spacing")
    if spacing is not None:
        spacing = tuple(_floats(spacing, f"anatomy[{k}].spacing"))
    return AnatomySpec(str(doc["source"]), doc.get("labels"), spacing, doc.get("header"),
                       doc.get("margin_mm"))


def load_spec(path) -> SweepSpec:
    """A sweep spec from a TOML file (docs/surgeons.md, "Sweeps"); relative paths in it
    (``out``, anatomy files) are relative to the file's folder."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SweepError(f"sweep spec {path}: {exc}") from None
    known = {"out", "anatomy", "surgeons", "params", "vf", "modes", "seeds", "target",
             "preset", "seconds", "burr_radius_mm", "ray"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise SweepError(f"sweep spec {path}: unknown keys {unknown}; known: {sorted(known)}")
    base = path.parent

    def rel(p):
        return None if p is None else str(p if Path(p).is_absolute() or p == "phantom"
                                          else base / p)

    try:
        anat = doc.get("anatomy", ["phantom"])
        anat = [anat] if isinstance(anat, (str, dict)) else anat
        anatomies = []
        for k, a in enumerate(anat):
            a = _anatomy(a, k)
            anatomies.append(AnatomySpec(rel(a.source), rel(a.labels), a.spacing,
                                         rel(a.header), a.margin_mm))
        tables = doc.get("params", {"tau0_mm": [1.0], "tauf_mm": [4.0], "lam": [1.0]})
        tables = [tables] if isinstance(tables, dict) else tables
        params = [p for k, t in enumerate(tables) for p in _params_table(t, k)]
        seeds = doc.get("seeds", 1)
        seeds = list(range(seeds)) if isinstance(seeds, int) and not isinstance(seeds, bool) \
            else seeds
        vf = doc.get("vf", [True, False])
        ray_doc = doc.get("ray", {})
        if not isinstance(ray_doc, dict) or set(ray_doc) - {"address", "num_cpus"}:
            raise SweepError("ray: a table with address and/or num_cpus")
        if "out" not in doc:
            raise SweepError("out: the results file (.parquet) is required")
        seconds = doc.get("seconds")
        return SweepSpec(
            anatomies=tuple(anatomies), surgeons=tuple(doc.get("surgeons", ["novice"])),
            params=tuple(params), vf=tuple(bool(v) for v in vf), seeds=tuple(seeds),
            out=rel(doc["out"]), modes=tuple(doc.get("modes", ["paper"])),
            target=str(doc.get("target", "Bony Labyrinth")),
            preset=str(doc.get("preset", "dental_stone")),
            seconds=None if seconds is None else float(seconds),
            burr_radius_mm=float(doc.get("burr_radius_mm", 1.0)),
            address=ray_doc.get("address"), num_cpus=ray_doc.get("num_cpus"))
    except (SweepError, ValueError, TypeError) as exc:
        raise SweepError(f"sweep spec {path}: {exc}") from None


def split_list(text: str, what: str) -> list[str]:
    """``a,b,c`` → ``["a", "b", "c"]`` (the quick form's comma-separated lists)."""
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(not s for s in items):
        raise SweepError(f"--{what} {text!r}: a comma-separated list without empty items")
    return items


def quick_spec(anatomy: str, surgeon: str, tau0: str, tauf: str, lam: str, vf: str,
               seeds: int, out: str, address: str | None = None, labels=None, spacing=None,
               header=None) -> SweepSpec:
    """The quick form's options as a spec (every list is comma-separated; the grid is their
    product)."""
    def nums(text, what):
        try:
            return [float(s) for s in split_list(text, what)]
        except ValueError:
            raise SweepError(f"--{what} {text!r}: comma-separated numbers") from None

    vfs = []
    for v in split_list(vf, "vf"):
        if v not in ("on", "off"):
            raise SweepError(f"--vf {vf!r}: on, off or on,off")
        vfs.append(v == "on")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise SweepError(f"--seeds {seeds!r}: an integer ≥ 1")
    params = grid_params("global", nums(tau0, "tau0"), nums(tauf, "tauf"), nums(lam, "lam"))
    return SweepSpec(anatomies=(AnatomySpec(anatomy, labels, spacing, header),),
                     surgeons=tuple(split_list(surgeon, "surgeon")), params=tuple(params),
                     vf=tuple(vfs), seeds=tuple(range(seeds)), out=out, address=address)


# ------------------------------------------------------------------ the trials
def trial_key(job: dict) -> str:
    """What identifies a trial across runs: its parameters, the anatomy's content and the
    software version (rows of another version are not taken as finished)."""
    keep = {"version": __version__}
    keep |= {k: job[k] for k in ("anatomy_hash", "target", "surgeon", "seed", "vf", "mode",
                                "param_scope", "tau0_mm", "tauf_mm", "lam", "preset",
                                "seconds", "burr_radius_mm", "fixtures")}
    return hashlib.sha1(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:20]


def expand(spec: SweepSpec, anatomies: list[dict]) -> list[dict]:
    """The trials of ``spec``, one JSON-ready job each. ``anatomies``: per anatomy source
    ``{"source", "hash", "names"}``. ``fixtures``: the τ0/τf/λ of every anatomy, in the
    fields' order, so a worker needs no preset file."""
    jobs = []
    for a, surgeon, ps, vf, mode, seed in itertools.product(
            range(len(spec.anatomies)), spec.surgeons, spec.params, spec.vf, spec.modes,
            spec.seeds):
        info = anatomies[a]
        names = info["names"]
        base = list(preset_params(spec.preset, names))
        if ps.scope == "global":
            per = [FixtureParams(ps.tau0_mm, ps.tauf_mm, ps.lam)] * len(names)
        elif ps.scope in names:
            per = base
            per[names.index(ps.scope)] = FixtureParams(ps.tau0_mm, ps.tauf_mm, ps.lam)
        else:
            raise SweepError(f"params scope {ps.scope!r}: no such field in "
                             f"{info['source']} ({', '.join(names)})")
        if spec.target not in names:
            raise SweepError(f"target {spec.target!r}: no such field in {info['source']} "
                             f"({', '.join(names)})")
        job = {"anatomy": a, "anatomy_source": info["source"], "anatomy_hash": info["hash"],
               "target": spec.target, "surgeon": surgeon, "seed": seed, "vf": vf,
               "mode": mode, "param_scope": ps.scope, "tau0_mm": ps.tau0_mm,
               "tauf_mm": ps.tauf_mm, "lam": ps.lam, "preset": spec.preset,
               "seconds": spec.seconds, "burr_radius_mm": spec.burr_radius_mm,
               "fixtures": [[n, p.tau0_mm, p.tauf_mm, p.lam]
                            for n, p in zip(names, per, strict=True)]}
        job["trial_key"] = trial_key(job)
        jobs.append(job)
    return jobs


def job_spec(job: dict):
    """The :class:`~console.app.trial.TrialSpec` of a job (``--fast``)."""
    from .trial import TrialSpec

    return TrialSpec(surgeon=job["surgeon"], target=job["target"], vf_on=job["vf"],
                     mode=job["mode"], seed=job["seed"], seconds=job["seconds"], fast=True,
                     burr_radius_mm=job["burr_radius_mm"], preset="dental_stone",
                     anatomy_fixtures=tuple((n, FixtureParams(t0, tf, la))
                                            for n, t0, tf, la in job["fixtures"]))


def job_columns(job: dict) -> dict:
    """A row's parameter columns: the job's, with the anatomies' names (JSON list, the
    fields' order) and their τ0/τf/λ (JSON ``{name: [τ0, τf, λ]}``)."""
    row = {k: v for k, v in job.items() if k not in ("fixtures", "anatomy")}
    row["anatomy_names"] = json.dumps([f[0] for f in job["fixtures"]])
    row["fixtures"] = json.dumps({f[0]: f[1:] for f in job["fixtures"]})
    return row


def result_row(job: dict, result: dict, names) -> dict:
    """One Parquet row: the job's parameters, the trial's metrics, the surgeon's draw."""
    row = job_columns(job)
    damage = result["damage_mm3"]
    mind = result["min_distance_mm"]
    row["drilled_mm3"] = float(result["drilled_mm3"])
    row["damage_mm3"] = float(sum(damage.values()))
    row["breach"] = row["damage_mm3"] > 0.0
    finite = [v for v in mind.values() if v is not None]
    row["min_distance_mm"] = float(min(finite)) if finite else math.nan
    row["duration_s"] = float(result["duration_s"])
    row["ticks"] = int(result["ticks"])
    row["faults"] = "; ".join(result["faults"])
    row["n_faults"] = len(result["faults"])
    for n, s in zip(names, anatomy_slugs(names), strict=True):
        row[f"damage_{s}_mm3"] = float(damage[n])
        row[f"min_distance_{s}_mm"] = math.nan if mind[n] is None else float(mind[n])
    for k, v in result.get("surgeon", {}).items():
        row[f"surgeon_{k}"] = v
    for k, v in result.get("surgeon_state", {}).items():
        row[f"surgeon_{k}"] = math.nan if v is None else v
    return row


#: The anatomy each worker process took from the object store, by content hash.
_SHARED: dict = {}


def _shared(holder: list):
    """``(seg, fields)`` of an anatomy: from this process's cache, or once from the object
    store (``holder`` is ``[content hash, ObjectRef]``, a list so that Ray passes the
    reference instead of the value)."""
    import ray

    key, ref = holder
    if key not in _SHARED:
        # Unpickled here, so the arrays are this process's own and writable: the object
        # store's zero-copy arrays are read-only, a type numba compiles every kernel anew for.
        _SHARED[key] = pickle.loads(ray.get(ref))
    return _SHARED[key]


def trial_task(holder: list, job: dict) -> dict:
    """A Ray task: one trial of ``job`` on the shared anatomy; its row."""
    import ray

    from .trial import run_trial

    t0 = time.perf_counter()
    seg, fields = _shared(holder)
    result = run_trial(seg, fields, job_spec(job))
    row = result_row(job, result, fields.names)
    row.update(version=__version__, node_id=ray.get_runtime_context().get_node_id(),
               pid=os.getpid(), host=socket.gethostname(),
               wall_s=time.perf_counter() - t0, error=None)
    return row


def failed_row(job: dict, error: str) -> dict:
    """The row of a trial that failed twice: its parameters and the error, no metrics."""
    row = job_columns(job)
    row.update(version=__version__, error=error)
    return row


def describe_error(exc: BaseException) -> str:
    """One line for a failed task: the trial's own exception, or why its worker died."""
    cause = getattr(exc, "cause", None)
    if cause is not None and not isinstance(cause, type(exc)):
        return f"{type(cause).__name__}: {cause}"
    first = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0] if first else ''}"


# ------------------------------------------------------------------ the results file
class ResultsFile:
    """The sweep's Parquet file: rows kept in memory, rewritten atomically on flush."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.rows: list[dict] = []
        self._dirty = False
        self._flushed_at = 0.0
        if self.path.exists():
            import pyarrow.parquet as pq

            try:
                self.rows = pq.read_table(self.path).to_pylist()
            except Exception as exc:  # pyarrow raises several types for a bad file
                raise SweepError(f"results {self.path}: not a readable Parquet file "
                                 f"({exc}); move it away to start afresh") from None
            if self.rows and "trial_key" not in self.rows[0]:
                raise SweepError(f"results {self.path}: no trial_key column: not a sweep's")

    def finished(self) -> set[str]:
        return {r["trial_key"] for r in self.rows if r.get("error") is None}

    def drop_failed(self) -> int:
        """Forget the failed rows (they are tried again); how many there were."""
        before = len(self.rows)
        self.rows = [r for r in self.rows if r.get("error") is None]
        self._dirty = self._dirty or len(self.rows) != before
        return before - len(self.rows)

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._dirty = True

    def flush(self, force: bool = False) -> None:
        """Write every row (a temporary file, fsync, rename) if anything changed and the
        last write is ``FLUSH_EVERY_S`` old, or ``force``."""
        now = time.monotonic()
        if not self._dirty or (not force and now - self._flushed_at < FLUSH_EVERY_S):
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist(_uniform(self.rows))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
        self._dirty = False
        self._flushed_at = now


def _uniform(rows: list[dict]) -> list[dict]:
    """Every row with every column (missing ones None), columns in first-seen order."""
    cols: dict[str, None] = {}
    for r in rows:
        cols.update(dict.fromkeys(r))
    return [{c: r.get(c) for c in cols} for r in rows]


# ------------------------------------------------------------------ Ray
#: Ray's switch for a cluster of one machine only: with it off, Ray resolves its own node's
#: address to loopback (127.0.0.1) instead of the machine's network address. Read once, when
#: ``ray`` is imported.
RAY_LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray(local: bool = False):
    """``ray``, or SweepError with the install hint (exit 2 on the command line).

    ``local``: the sweep starts its own embedded Ray, which then stays on loopback like the
    console (no port of it on the network), if ``ray`` is not imported yet."""
    if local and "ray" not in sys.modules:
        os.environ.setdefault(RAY_LOCAL_ONLY_ENV, "0")
    try:
        import ray
    except ImportError:
        raise SweepError(RAY_MISSING) from None
    return ray


def connect(address: str | None, num_cpus: int | None):
    """Join the cluster at ``address`` (``HOST:PORT`` or ``auto``) or start an embedded
    local Ray (``num_cpus`` workers, default every core); ``ray``."""
    ray = import_ray()
    # Workers import the same console as the driver (an editable install, or PYTHONPATH).
    kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise SweepError(f"cannot start or join {where}: {exc}") from None
    return ray


def ray_info(ray) -> dict:
    """``{address, nodes}``: the cluster's GCS address and the ids of its alive nodes."""
    nodes = [n["NodeID"] for n in ray.nodes() if n.get("Alive")]
    return {"address": ray.get_runtime_context().gcs_address, "nodes": nodes}


def load_anatomies(spec: SweepSpec, log=None) -> list[tuple]:
    """``(seg, fields, info)`` per anatomy source (fields from the cache or built once)."""
    from ..anatomy.sdf import DEFAULT_MARGIN_MM, load_or_build
    from ..anatomy.sources import load_source

    out = []
    for a in spec.anatomies:
        if log:
            log(f"anatomy {a.source}: loading and building its distance fields ...")
        seg = load_source(a.source, a.labels, a.spacing, a.header)
        margin = a.margin_mm if a.margin_mm is not None else DEFAULT_MARGIN_MM
        fields, _ = load_or_build(seg, None, margin, progress=False)
        out.append((seg, fields, {"source": a.source, "hash": seg.content_hash(),
                                  "names": list(fields.names)}))
    return out


@dataclass
class SweepOutcome:
    """What a sweep did (``--json``: ``{rows, failed, out, ray}``)."""

    rows: int
    failed: int
    out: str
    ray: dict
    ran: int = 0
    skipped: int = 0
    retried: int = 0
    interrupted: bool = False

    def doc(self) -> dict:
        return {"rows": self.rows, "failed": self.failed, "out": self.out, "ray": self.ray}


def run_sweep(spec: SweepSpec, progress: bool = True, log=None) -> SweepOutcome:
    """Run ``spec`` on Ray (see the module docstring). Ctrl-C (KeyboardInterrupt) stops
    waiting for the trials still running (they end with the driver), writes every finished
    row and returns ``interrupted``."""
    ray = import_ray()
    from tqdm import tqdm

    results = ResultsFile(spec.out)
    loaded = load_anatomies(spec, log)
    jobs = expand(spec, [info for _, _, info in loaded])
    retry_failed = results.drop_failed()
    done = results.finished()
    todo = [j for j in jobs if j["trial_key"] not in done]
    skipped = len(jobs) - len(todo)
    if log and (skipped or retry_failed):
        log(f"resuming {results.path}: {skipped} finished trials skipped, "
            f"{retry_failed} failed ones tried again")
    run_id = uuid.uuid4().hex[:12]
    own_ray = not ray.is_initialized()
    if own_ray:
        connect(spec.address, spec.num_cpus)
    outcome = SweepOutcome(rows=0, failed=0, out=str(results.path), ray=ray_info(ray),
                           skipped=skipped)
    task = ray.remote(max_retries=0, retry_exceptions=False)(trial_task)
    holders = [[info["hash"], ray.put(pickle.dumps((seg, fields), protocol=5))]
               for seg, fields, info in loaded]
    pending: dict = {}

    def submit(job: dict, attempt: int, first_error: str | None = None) -> None:
        ref = task.remote(holders[job["anatomy"]], job)
        pending[ref] = (job, attempt, first_error)

    bar = tqdm(total=len(jobs), initial=skipped, unit="trial", desc="sweep",
               file=sys.stderr, disable=not progress, dynamic_ncols=True)
    try:
        for job in todo:
            submit(job, 1)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                job, attempt, first_error = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    err = describe_error(exc)
                    if attempt == 1:
                        outcome.retried += 1
                        submit(job, 2, err)
                        continue
                    row = failed_row(job, err)
                    outcome.failed += 1
                    bar.set_postfix(failed=outcome.failed)
                row.update(run_id=run_id, attempts=attempt, first_error=first_error)
                results.add(row)
                outcome.ran += 1
                bar.update(1)
            results.flush()
    except KeyboardInterrupt:
        # The trials still running are left to end with this driver (Ray stops a job's
        # tasks when its driver exits, and ray.shutdown() does for an embedded Ray), not
        # cancelled: ray.cancel() racing a task's completion aborts the driver inside Ray
        # ("Check failed: it != submissible_tasks_.end() Tried to complete task that was not
        # pending", Ray 2.61), which exited 1 instead of 130 with the rows unflushed.
        outcome.interrupted = True
    finally:
        bar.close()
        results.flush(force=True)
        if own_ray:
            ray.shutdown()
    outcome.rows = len(results.rows)
    outcome.failed = sum(1 for r in results.rows if r.get("error") is not None)
    return outcome
