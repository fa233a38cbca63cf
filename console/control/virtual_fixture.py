"""The SDF virtual-fixture law: per-anatomy fixture force ``F_SDF`` and compliance force ``F_C``.

Pure functions (numpy, and one numba kernel for the 1 kHz loop); no threads, no UI, no robot.
Implements docs/virtual-fixture.md exactly. Units: forces in **N**, distances in **mm**, ``λ``
in **1/mm**.
All vectors are in one frame, whichever the caller uses (the loop uses ``robot``): ``f_hand``
and the per-anatomy unit directions ``n_a`` must be expressed in the same axes.

The law
-------
For each anatomy ``a``, with ``d_a`` the distance from the **burr surface** (``d = SDF(burr
centre) − r_burr``; negative inside), ``n_a`` the unit direction pointing **away** from the
anatomy (the SDF gradient) and ``F_max = |F_H|``::

    F_a = F_max · n_a                       d < τ0
    F_a = F_max · exp(λ (τ0 − d)) · n_a     τ0 ≤ d < τf
    F_a = 0                                 d ≥ τf
    F_SDF = Σ_a F_a,   u = F_SDF / |F_SDF|,   F_H∥ = (F_H · u) u

Compliance force ``F_C`` (added to the hand force in the admittance law,
``argmin_dq |G (F_H + F_C) − J dq|``), two modes:

``paper`` (default)::

    if (F_H + F_SDF) · F_H∥ < 0:  F_C = −F_H∥      (the fixture would push the drill back:
                                                   cancel the approach, never push back)
    else:                         F_C = F_SDF      (approach reduced by |F_SDF|; moving
                                                   sideways or away, steered away)

``passive``::

    F_C = min(|F_SDF|, max(0, −F_H · u)) · u      (only the approach component is reduced)

``F_SDF = 0 ⇒ F_C = 0`` in both (``u`` is undefined there).

Why the cases are in this order
-------------------------------
Write ``a = F_H · u`` (negative while the hand approaches the anatomy) and ``s = |F_SDF|``.
Then ``(F_H + F_SDF) · F_H∥ = a (a + s)``, negative exactly when ``−s < a < 0``: the hand
approaches, but more weakly than the fixture pushes. Cancelling the approach component there
(``F_C = −F_H∥``) stops the drill without ever pushing it back at the surgeon; elsewhere
``F_C = F_SDF`` reduces a strong approach by ``s`` and nudges a sideways or retreating drill
away. The paper prints the two cases the other way round: that rule would cancel every
retreat (``a > 0`` gives ``F_C = −F_H∥``) and cancel every strong approach even far from the
anatomy where ``s`` is tiny, while pushing back (``F_C = F_SDF``) during a weak approach —
the opposite of what its τ0 ("distance where the unpreferred direction is fully
constrained") describes. The code evaluates the condition as ``a < 0 and a + s > 0``: equal
to ``a (a + s) < 0`` (``s ≥ 0``) but immune to underflow of the product.

While the hand approaches (``a < 0``) both modes give the same ``F_C = min(s, −a) u``, so the
total along ``u`` is ``min(a + s, 0) ≤ 0``: it never points back at the surgeon, and it is
continuous, also across the switch at ``a = −s`` (both cases give ``s u`` there). In both
modes ``F_C`` is parallel to ``u`` and ``|F_C| ≤ |F_SDF|``.

Known discontinuities (of the paper's law, kept on purpose)
-----------------------------------------------------------
1. At ``d = τf`` the force drops from ``F_max · exp(λ (τ0 − τf))`` to 0. Dental-stone preset
   (τ0 = 1, τf = 4, λ = 1): ``exp(−3) = 0.04979`` — a **4.98 %** of ``F_max`` step (the
   "5 %" of docs/virtual-fixture.md). Temporal-bone preset (τ0 = 0.5, τf = 4, λ = 2): ``exp(−7) =
   0.000912`` (0.09 %).
2. In mode ``paper`` ``F_C`` jumps from ``−F_H∥`` (→ 0 as ``a → 0⁻``) to ``F_SDF`` (magnitude
   ``s``) as the hand's component along ``u`` changes sign from approach to sideways/retreat.
   Mode ``passive`` is continuous there (``F_C → 0`` from both sides).

Hot path
--------
:func:`vf_force_into` is the same law as one numba kernel that writes into caller-owned
arrays and allocates nothing; the loop's compiled tick (``console/loop/tick_kernel.py``,
without the GIL) calls it with parameters prepared once by :func:`params_arrays` and a mode
from :func:`mode_to_int`. The numpy functions
validate their inputs (this is the module's API boundary); the kernel does not
(docs/architecture.md:
not inside the 1 kHz path) — the loop validates the force sensor and SDF query itself.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from .bounds import check_bounds

__all__ = [
    "F_SDF_ZERO_N",
    "MODES",
    "PRESET_SCHEMA",
    "FixturePreset",
    "load_preset_file",
    "preset_names",
    "preset_params",
    "register_preset",
    "resolve_preset",
    "MODE_PAPER",
    "MODE_PASSIVE",
    "PRESETS",
    "TAU_F_MAX_MM",
    "FixtureParams",
    "compliance_force",
    "fixture_magnitude_factor",
    "mode_to_int",
    "params_arrays",
    "preset",
    "sdf_force",
    "vf_force_into",
    "virtual_fixture_force",
]

#: Largest allowed τf (mm). Each anatomy's SDF is computed only inside a crop margin M ≥ τf +
#: burr radius (docs/distance-fields.md: M ≈ 10 mm) and reports "far" beyond it; 8 mm leaves
#: 2 mm for the
#: burr, so no τf can rely on distances the SDF never computed.
TAU_F_MAX_MM = 8.0

#: ``|F_SDF|`` at or below this (N) is treated as zero: ``u`` is undefined. Since always
#: ``|F_C| ≤ |F_SDF|``, this changes ``F_C`` by at most 1e-12 N (far below sensor noise) and
#: avoids dividing by an underflowed norm.
F_SDF_ZERO_N = 1e-12

MODE_PAPER = 0
MODE_PASSIVE = 1
#: Mode name → kernel integer.
MODES = {"paper": MODE_PAPER, "passive": MODE_PASSIVE}

# Directions must be unit vectors to this tolerance (checked only where the force is non-zero).
_UNIT_TOL = 1e-6


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class FixtureParams:
    """Fixture parameters of one anatomy (docs/virtual-fixture.md).

    ``tau0_mm``: distance (mm, from the burr surface) below which the approach is fully
    constrained, ``≥ 0``. ``tauf_mm``: distance (mm) from which the fixture is off,
    ``tau0_mm < tauf_mm ≤ TAU_F_MAX_MM``. ``lam``: decay λ (1/mm) of the force between them,
    ``> 0``. Hard bounds (:attr:`BOUNDS`, the console's sliders and API share them): τ0
    within [0, 7.9] mm, τf within [0.1, 8] mm, λ within [0.05, 10] 1/mm (beyond 10 the
    force falls to 0.005 % of ``F_max`` within 1 mm of τ0: a wall, not a fixture). Raises
    ValueError naming the field that is wrong (and the bound it is beyond).
    """

    tau0_mm: float
    tauf_mm: float
    lam: float

    #: ``field: (lowest, highest)`` accepted (inclusive).
    BOUNDS = {
        "tau0_mm": (0.0, TAU_F_MAX_MM - 0.1),
        "tauf_mm": (0.1, TAU_F_MAX_MM),
        "lam": (0.05, 10.0),
    }

    def __post_init__(self) -> None:
        for name in ("tau0_mm", "tauf_mm", "lam"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"FixtureParams.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"FixtureParams.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.tau0_mm < 0.0:
            raise ValueError(f"FixtureParams.tau0_mm must be ≥ 0 mm, got {self.tau0_mm}")
        if not self.tau0_mm < self.tauf_mm:
            raise ValueError(
                f"FixtureParams.tauf_mm ({self.tauf_mm}) must be > tau0_mm ({self.tau0_mm})"
            )
        if self.tauf_mm > TAU_F_MAX_MM:
            raise ValueError(
                f"FixtureParams.tauf_mm must be ≤ TAU_F_MAX_MM = {TAU_F_MAX_MM} mm, "
                f"got {self.tauf_mm}"
            )
        if not self.lam > 0.0:
            raise ValueError(f"FixtureParams.lam must be > 0 (1/mm), got {self.lam}")
        check_bounds(self, "FixtureParams", self.BOUNDS)


#: The paper's parameters (docs/virtual-fixture.md).
PRESETS: dict[str, FixtureParams] = {
    "dental_stone": FixtureParams(tau0_mm=1.0, tauf_mm=4.0, lam=1.0),
    "temporal_bone": FixtureParams(tau0_mm=0.5, tauf_mm=4.0, lam=2.0),
}


def preset(name: str) -> FixtureParams:
    """The named preset from :data:`PRESETS`; ValueError listing the valid names otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        valid = ", ".join(sorted(PRESETS))
        raise ValueError(f"unknown fixture preset {name!r}; valid: {valid}") from None


# --------------------------------------------------------------------------- preset files

#: ``schema`` of a preset file (docs/formats.md, "Preset files").
PRESET_SCHEMA = "vfconsole.preset"
PRESET_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class FixturePreset:
    """A preset read from a file: τ0/τf/λ per anatomy by name, and a ``default`` for the
    anatomies it does not name (None: every anatomy used must be named)."""

    name: str
    anatomies: dict
    default: FixtureParams | None
    path: str

    def for_anatomies(self, names: Sequence[str]) -> tuple[FixtureParams, ...]:
        """One :class:`FixtureParams` per name of ``names``; ValueError naming the file and
        the anatomy it lacks, or the anatomies it names that ``names`` does not have."""
        names = list(names)
        extra = sorted(set(self.anatomies) - set(names))
        if extra and names:
            raise ValueError(f"preset {self.path}: anatomies {extra} are not among this "
                             f"anatomy's fields ({', '.join(names)})")
        out = []
        for n in names:
            p = self.anatomies.get(n, self.default)
            if p is None:
                raise ValueError(f"preset {self.path}: no parameters for anatomy {n!r} and "
                                 "no 'default'")
            out.append(p)
        return tuple(out)


#: Presets read from files this process was given (``--preset FILE``), by name.
_FILE_PRESETS: dict[str, FixturePreset] = {}


def _fixture_from_doc(doc, where: str) -> FixtureParams:
    if isinstance(doc, str):
        try:
            return preset(doc)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    if not isinstance(doc, dict) or set(doc) != {"tau0_mm", "tauf_mm", "lam"}:
        raise ValueError(f"{where}: needs exactly tau0_mm, tauf_mm and lam (or a built-in "
                         f"preset's name), got {doc!r}")
    try:
        return FixtureParams(doc["tau0_mm"], doc["tauf_mm"], doc["lam"])
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_preset_file(path) -> FixturePreset:
    """Read and validate a preset file (JSON, docs/formats.md); every τ0/τf/λ goes through
    :class:`FixtureParams`, the validator of the sliders and the API. ValueError naming the
    file and the field otherwise."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"preset {path}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") != PRESET_SCHEMA:
        raise ValueError(f"preset {path}: schema must be {PRESET_SCHEMA!r}")
    if doc.get("schema_version") != PRESET_SCHEMA_VERSION:
        raise ValueError(f"preset {path}: schema_version must be {PRESET_SCHEMA_VERSION}, "
                         f"got {doc.get('schema_version')!r}")
    name = doc.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"preset {path}: name must be a non-empty string")
    if name in PRESETS:
        raise ValueError(f"preset {path}: name {name!r} is a built-in preset's")
    anatomies = doc.get("anatomies", {})
    if not isinstance(anatomies, dict):
        raise ValueError(f"preset {path}: anatomies must be an object {{name: {{...}}}}")
    per = {str(k): _fixture_from_doc(v, f"preset {path}: anatomies[{k!r}]")
           for k, v in anatomies.items()}
    default = doc.get("default")
    default = None if default is None else _fixture_from_doc(default,
                                                             f"preset {path}: default")
    if not per and default is None:
        raise ValueError(f"preset {path}: needs anatomies or a default")
    return FixturePreset(name, per, default, str(path))


def register_preset(p: FixturePreset) -> str:
    """Make a file preset known by its name (the console's preset list, ``--preset``)."""
    _FILE_PRESETS[p.name] = p
    return p.name


def resolve_preset(value: str) -> str:
    """``--preset VALUE``: a built-in preset's name as it is, or a preset file, loaded and
    registered; its name. ValueError otherwise (listing the built-in names)."""
    from pathlib import Path

    if value in PRESETS or value in _FILE_PRESETS:
        return value
    if Path(value).is_file():
        return register_preset(load_preset_file(value))
    raise ValueError(f"unknown fixture preset {value!r}: not a built-in preset "
                     f"({', '.join(sorted(PRESETS))}) nor a preset file")


def preset_names() -> tuple[str, ...]:
    """The built-in presets, then the file presets this process loaded."""
    return tuple(PRESETS) + tuple(n for n in _FILE_PRESETS if n not in PRESETS)


def preset_params(name: str, anatomy_names: Sequence[str]) -> tuple[FixtureParams, ...]:
    """Preset ``name`` (built-in or loaded from a file) for each of ``anatomy_names``."""
    if name in _FILE_PRESETS:
        return _FILE_PRESETS[name].for_anatomies(anatomy_names)
    return (preset(name),) * len(anatomy_names)


def mode_to_int(mode: str) -> int:
    """Kernel integer of a mode name (``"paper"`` or ``"passive"``); ValueError otherwise."""
    try:
        return MODES[mode]
    except (KeyError, TypeError):
        valid = ", ".join(MODES)
        raise ValueError(f"unknown fixture mode {mode!r}; valid: {valid}") from None


def params_arrays(
    params_per_anatomy: FixtureParams | Sequence[FixtureParams], n_anatomies: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-anatomy parameter arrays ``(tau0 (A,), tauf (A,), lam (A,))`` (mm, mm, 1/mm).

    ``params_per_anatomy``: one :class:`FixtureParams` per anatomy, or a single one applied
    to all ``n_anatomies``. Prepare these once (not per tick) for :func:`vf_force_into`.
    """
    if isinstance(params_per_anatomy, FixtureParams):
        if n_anatomies is None:
            raise ValueError("params_arrays: a single FixtureParams needs n_anatomies")
        params = [params_per_anatomy] * int(n_anatomies)
    else:
        params = list(params_per_anatomy)
        for i, p in enumerate(params):
            if not isinstance(p, FixtureParams):
                raise ValueError(f"params_per_anatomy[{i}] must be FixtureParams, got {p!r}")
        if n_anatomies is not None and len(params) != n_anatomies:
            raise ValueError(
                f"params_per_anatomy has {len(params)} entries for {n_anatomies} anatomies"
            )
    tau0 = np.array([p.tau0_mm for p in params], dtype=np.float64)
    tauf = np.array([p.tauf_mm for p in params], dtype=np.float64)
    lam = np.array([p.lam for p in params], dtype=np.float64)
    return tau0, tauf, lam


# --------------------------------------------------------------------------- numpy law


def fixture_magnitude_factor(d, tau0, tauf, lam):
    """``|F_a| / F_max`` at distance ``d`` (mm): 1 below τ0, ``exp(λ(τ0 − d))`` up to τf, 0 from τf.

    Scalars or broadcastable arrays (``tau0``, ``tauf`` mm, ``lam`` 1/mm); returns a float for
    scalar inputs. ``d = +inf`` (far) gives 0.
    """
    d, tau0, tauf, lam = (np.asarray(x, dtype=np.float64) for x in (d, tau0, tauf, lam))
    # exp argument clipped at 0 so that d < τ0 (where the value is unused) cannot overflow.
    decay = np.exp(lam * np.minimum(tau0 - d, 0.0))
    out = np.where(d < tau0, 1.0, np.where(d < tauf, decay, 0.0))
    return float(out) if out.ndim == 0 else out


def _check_inputs(f_hand, distances, directions, tau0, tauf, lam):
    """Validate and convert the law's inputs; see :func:`sdf_force` for shapes."""
    f_hand = np.asarray(f_hand, dtype=np.float64)
    if f_hand.shape != (3,) or not np.all(np.isfinite(f_hand)):
        raise ValueError(f"f_hand must be a finite (3,) force in N, got {f_hand!r}")
    distances = np.asarray(distances, dtype=np.float64)
    if distances.ndim != 1:
        raise ValueError(f"distances must have shape (A,), got {distances.shape}")
    n = distances.shape[0]
    if np.any(np.isnan(distances)) or np.any(distances == -np.inf):
        raise ValueError("distances must not be NaN or -inf (+inf means far)")
    directions = np.asarray(directions, dtype=np.float64)
    if directions.shape != (n, 3):
        raise ValueError(f"directions must have shape ({n}, 3), got {directions.shape}")
    arrays = []
    for name, x in (("tau0", tau0), ("tauf", tauf), ("lam", lam)):
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"{name} must be a finite array of shape ({n},), got {x!r}")
        arrays.append(x)
    tau0, tauf, lam = arrays
    if np.any(tau0 < 0) or np.any(tau0 >= tauf) or np.any(tauf > TAU_F_MAX_MM) or np.any(lam <= 0):
        raise ValueError(
            f"need 0 ≤ tau0 < tauf ≤ TAU_F_MAX_MM = {TAU_F_MAX_MM} and lam > 0 for every anatomy"
        )
    active = distances < tauf
    if not np.all(np.isfinite(directions[active])):
        raise ValueError("directions must be finite where d < tauf")
    norms = np.linalg.norm(directions[active], axis=1)
    if np.any(np.abs(norms - 1.0) > _UNIT_TOL):
        raise ValueError(f"directions must be unit vectors where d < tauf, norms {norms}")
    return f_hand, distances, directions, tau0, tauf, lam


def sdf_force(f_hand, distances, directions, tau0, tauf, lam) -> np.ndarray:
    """Fixture force ``F_SDF`` (3,) in N, ``Σ_a F_max · factor(d_a) · n_a`` with ``F_max = |F_H|``.

    ``f_hand`` (3,) N: the hand force ``F_H``. ``distances`` (A,) mm from the burr surface
    (``+inf`` = far). ``directions`` (A, 3): unit ``n_a`` away from each anatomy, same axes
    as ``f_hand`` (ignored, may be anything, where ``d ≥ τf``). ``tau0``, ``tauf`` (A,) mm,
    ``lam`` (A,) 1/mm. ``A = 0`` gives zero.
    """
    f_hand, d, n, tau0, tauf, lam = _check_inputs(f_hand, distances, directions, tau0, tauf, lam)
    return _sdf_force(f_hand, d, n, tau0, tauf, lam)


def _sdf_force(f_hand, d, n, tau0, tauf, lam) -> np.ndarray:
    factor = np.atleast_1d(fixture_magnitude_factor(d, tau0, tauf, lam))
    active = factor > 0.0  # skip inactive rows so their (arbitrary) directions never matter
    return np.linalg.norm(f_hand) * (factor[active] @ n[active]) if np.any(active) else np.zeros(3)


def compliance_force(f_hand, f_sdf, mode: str = "paper") -> np.ndarray:
    """Compliance force ``F_C`` (3,) in N from the hand force and the fixture force (3,) N.

    ``mode="paper"``: ``−F_H∥`` if ``(F_H + F_SDF)·F_H∥ < 0`` else ``F_SDF``.
    ``mode="passive"``: ``min(|F_SDF|, max(0, −F_H·u)) u``. Zero when ``|F_SDF| ≤ F_SDF_ZERO_N``.
    """
    mode_int = mode_to_int(mode)
    f_hand = np.asarray(f_hand, dtype=np.float64)
    f_sdf = np.asarray(f_sdf, dtype=np.float64)
    for name, x in (("f_hand", f_hand), ("f_sdf", f_sdf)):
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"{name} must be a finite (3,) force in N, got {x!r}")
    s = float(np.linalg.norm(f_sdf))
    if s <= F_SDF_ZERO_N:
        return np.zeros(3)
    u = f_sdf / s
    a = float(f_hand @ u)  # hand component along u; negative = approaching the anatomy
    if mode_int == MODE_PAPER:
        # (F_H + F_SDF)·F_H∥ = a (a + s) < 0  ⇔  −s < a < 0 (s > 0): weak approach.
        return -a * u if (a < 0.0 and a + s > 0.0) else f_sdf.copy()
    return min(s, max(0.0, -a)) * u


def virtual_fixture_force(
    f_hand,
    distances,
    directions,
    params_per_anatomy: FixtureParams | Sequence[FixtureParams],
    mode: str = "paper",
) -> tuple[np.ndarray, np.ndarray]:
    """The whole law: ``(F_SDF (3,), F_C (3,))`` in N.

    ``f_hand`` (3,) N; ``distances`` (A,) mm from the burr surface; ``directions`` (A, 3)
    unit, away from each anatomy, same axes as ``f_hand``; ``params_per_anatomy`` one
    :class:`FixtureParams` per anatomy (or one for all); ``mode`` ``"paper"`` | ``"passive"``.
    """
    mode_to_int(mode)  # fail on a bad mode before any work
    if np.ndim(distances) != 1:
        raise ValueError(f"distances must have shape (A,), got {np.shape(distances)}")
    tau0, tauf, lam = params_arrays(params_per_anatomy, len(distances))
    f_sdf = sdf_force(f_hand, distances, directions, tau0, tauf, lam)
    return f_sdf, compliance_force(f_hand, f_sdf, mode)


# --------------------------------------------------------------------------- numba kernel


# (No ``nogil``: the loop's compiled tick calls it without the GIL already; a microsecond
# call from Python that released the GIL would only hand it to a busy thread.)
@njit(cache=True)
def vf_force_into(f_hand, dist, dirs, tau0, tauf, lam, mode_int, out_f_sdf, out_f_c):
    """The law of :func:`virtual_fixture_force` for the 1 kHz loop; allocates nothing.

    ``f_hand`` (3,) N; ``dist`` (A,) mm; ``dirs`` (A, 3) unit; ``tau0``, ``tauf`` (A,) mm;
    ``lam`` (A,) 1/mm (from :func:`params_arrays`); ``mode_int`` from :func:`mode_to_int`.
    Writes ``F_SDF`` into ``out_f_sdf`` (3,) and ``F_C`` into ``out_f_c`` (3,), N. All float64.
    Inputs are not validated (the caller's job, outside the hot path); an unknown
    ``mode_int`` raises ValueError.
    """
    if mode_int != 0 and mode_int != 1:  # MODE_PAPER, MODE_PASSIVE (literals: numba globals)
        raise ValueError("vf_force_into: unknown mode_int")
    f_max = math.sqrt(f_hand[0] * f_hand[0] + f_hand[1] * f_hand[1] + f_hand[2] * f_hand[2])
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for i in range(dist.shape[0]):
        d = dist[i]
        if d < tau0[i]:
            m = 1.0
        elif d < tauf[i]:
            m = math.exp(lam[i] * (tau0[i] - d))
        else:
            continue  # inactive: its direction must not enter the sum (may be anything)
        sx += m * dirs[i, 0]
        sy += m * dirs[i, 1]
        sz += m * dirs[i, 2]
    sx *= f_max
    sy *= f_max
    sz *= f_max
    out_f_sdf[0] = sx
    out_f_sdf[1] = sy
    out_f_sdf[2] = sz
    s = math.sqrt(sx * sx + sy * sy + sz * sz)
    if s <= 1e-12:  # F_SDF_ZERO_N
        out_f_c[0] = 0.0
        out_f_c[1] = 0.0
        out_f_c[2] = 0.0
        return
    ux = sx / s
    uy = sy / s
    uz = sz / s
    a = f_hand[0] * ux + f_hand[1] * uy + f_hand[2] * uz
    if mode_int == 0:
        if not (a < 0.0 and a + s > 0.0):
            # Strong approach, sideways or retreat: F_C = F_SDF (copied, bit-exact).
            out_f_c[0] = sx
            out_f_c[1] = sy
            out_f_c[2] = sz
            return
        c = -a  # weak approach: F_C = -F_H∥ cancels it
    else:
        c = min(s, max(0.0, -a))
    out_f_c[0] = c * ux
    out_f_c[1] = c * uy
    out_f_c[2] = c * uz
