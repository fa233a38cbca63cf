"""A population of simulated surgeons: seeded, closed-loop hand-target controllers for trials.

``scenarios.py`` holds the fixed scripted surgeons (``novice``, ``expert``, CSV replay) whose
path is the same for every seed. Here a surgeon is *drawn*: a :class:`Population` (the
``novice`` or the ``expert`` distribution, docs/surgeons.md gives every value and where it
comes from) and a seed give a :class:`SurgeonParams` (approach direction and angle, speed
and force profile, grip, physiological tremor, pauses and repositioning, and the reaction
to the felt force), and :class:`PopulationSurgeon` turns it into a hand-target path that
reacts to what the surgeon feels.

What the surgeon does (image frame, mm; ``u`` the approach direction into the target, ``s``
the depth along ``u`` from the structure's surface, negative before it): ``passes`` strokes,
each descending to a deeper goal (the last at ``aim_mm``: > 0 past the surface, < 0 a
standoff) while sweeping sideways, dwelling there, retracting, maybe pausing, and moving to a
new lateral offset for the next stroke. Tremor is added to the hand target throughout.

How it moves the drill: it wants the burr at its plan point and pushes as a person steering
by sight does, ``F = K_P e + v_plan / G`` (``e`` the plan point minus the drill, mm; the
second term the push its planned speed needs), capped at its ``max_force_n``; its hand
target is the drill plus ``F`` over its grip stiffness, so the simulator's virtual hand
(``sim_physics.HandSpring``) pushes with that force. While the push
is at its cap the plan point waits (no one plans far ahead of a drill that does not move).

What it feels: every tick it is given the hand force it exerts on the drill and where the
drill is. A surgeon knows how the robot answers a push (the admittance: speed ≈ ``G`` ×
force, docs/virtual-fixture.md); when the drill moves along ``u`` at less than
``1 − resist_ratio`` of what the push would give, something resists (on the simulator only
the fixture does: it has no cutting force). After ``reaction_time_s`` of that, the
surgeon's ``reaction`` decides:

* ``back_off``: retracts ``retreat_mm`` and takes the drill's depth then as its limit for the
  rest of the trial;
* ``push_through``: keeps pushing, up to its ``max_force_n``;
* ``trusting``: keeps pushing, and once it has felt the fixture hold for
  ``trust_after_s`` in all, moves ``trust_gain`` times faster from then on.

Same seed, same surgeon, same path: the draws come from ``numpy.random.default_rng`` seeded
by ``(seed, population)``, and the controller is a deterministic function of what it is
given (tests/test_surgeons.py checks both).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..frames import perpendiculars
from .scenarios import _unit, clear_approach, structure_entry

REACTIONS = ("back_off", "push_through", "trusting")

#: Below this felt push along the approach (N) nothing reads as resistance (noise, a grip
#: at rest).
FELT_FLOOR_N = 0.5
#: A resistance that stops for this long (s) restarts the reaction timer.
RESIST_GAP_S = 0.1
#: Retraction between strokes (mm along −u) and the shortest dwell at a stroke's goal (s).
STROKE_RETRACT_MM = 2.0
MIN_DWELL_S = 1.5
#: The surgeon's steering gain (N/mm). With the robot's ``G`` = 1 mm/s per N the drill
#: follows the plan point with a 0.5 s time constant (a visuomotor bandwidth of about
#: 0.3 Hz; chosen, docs/surgeons.md).
STEER_KP_N_PER_MM = 2.0


@dataclass(frozen=True)
class SurgeonParams:
    """One drawn surgeon (every field a plain number or string; units in the names).

    See docs/surgeons.md for what each field does and the distributions it is drawn from.
    """

    population: str
    seed: int
    reaction: str
    approach_tilt_rad: float
    approach_azimuth_rad: float
    start_height_mm: float
    aim_mm: float
    passes: int
    speed_mm_s: float
    speed_cv: float
    sweep_mm: float
    grip_k_n_per_mm: float
    max_force_n: float
    tremor_mm: float
    tremor_hz: float
    pause_prob: float
    pause_s: float
    reposition_mm: float
    reaction_time_s: float
    resist_ratio: float
    retreat_mm: float
    trust_gain: float
    trust_after_s: float
    duration_s: float

    def as_dict(self) -> dict:
        """The fields as a flat dict (the sweep's ``surgeon_*`` columns)."""
        return asdict(self)


# ------------------------------------------------------------------ distributions
@dataclass(frozen=True)
class Dist:
    """A scalar distribution: ``uniform(a, b)``, ``normal(a = mean, b = sd)`` clipped to
    ``[lo, hi]``, ``lognormal(a = median, b = sigma of the log)`` clipped to ``[lo, hi]``, or
    ``integers(a, b)`` (both ends included)."""

    kind: str
    a: float
    b: float
    lo: float = -math.inf
    hi: float = math.inf
    deg: bool = False  # an angle in rad, written in degrees (docs/surgeons.md)

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        if self.kind == "normal":
            return float(np.clip(rng.normal(self.a, self.b), self.lo, self.hi))
        if self.kind == "lognormal":
            return float(np.clip(self.a * math.exp(rng.normal(0.0, self.b)), self.lo, self.hi))
        if self.kind == "integers":
            return int(rng.integers(int(self.a), int(self.b) + 1))
        raise ValueError(f"unknown distribution kind {self.kind!r}")


@dataclass(frozen=True)
class Population:
    """A surgeon distribution: one :class:`Dist` per drawn field, reaction probabilities,
    the trial length, and whose ``max_force_n`` depends on the reaction."""

    name: str
    code: int  # the second word of the seed, so two populations never share draws
    reaction_p: dict
    dists: dict
    max_force_push_through: Dist
    max_force_other: Dist
    duration_s: float = 15.0

    def draw(self, seed: int) -> SurgeonParams:
        """The surgeon of ``seed`` (an int ≥ 0): always the same for the same seed."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"surgeon seed must be an integer ≥ 0, got {seed!r}")
        rng = np.random.default_rng([int(seed), self.code])
        names = list(self.reaction_p)
        reaction = names[int(rng.choice(len(names), p=[self.reaction_p[n] for n in names]))]
        values = {k: d.draw(rng) for k, d in self.dists.items()}  # dict order: fixed
        force = self.max_force_push_through if reaction == "push_through" \
            else self.max_force_other
        values["max_force_n"] = force.draw(rng)
        return SurgeonParams(population=self.name, seed=int(seed), reaction=reaction,
                             duration_s=self.duration_s, **values)


def _deg(x: float) -> float:
    return math.radians(x)


def _angle(kind: str, a: float, b: float, lo: float = -math.inf, hi: float = math.inf) -> Dist:
    """A distribution of an angle given in degrees (drawn in rad)."""
    return Dist(kind, _deg(a), _deg(b), _deg(lo), _deg(hi), deg=True)


def _num(x: float, deg: bool) -> str:
    return f"{math.degrees(x):.4g}°" if deg else f"{x:.4g}"


def describe(d: Dist) -> str:
    """``d`` as written in docs/surgeons.md's table (a test compares the two)."""
    n = [_num(x, d.deg) for x in (d.a, d.b, d.lo, d.hi)]
    if d.kind == "uniform":
        return f"U({n[0]}, {n[1]})"
    if d.kind == "integers":
        return f"{int(d.a)}–{int(d.b)}"
    head = f"N({n[0]}, {n[1]})" if d.kind == "normal" else f"median {n[0]}, σ_log {n[1]}"
    return f"{head} in [{n[2]}, {n[3]}]"


def describe_force(p: Population) -> str:
    """``max_force_n``'s row: by reaction."""
    return (f"push_through {describe(p.max_force_push_through)}, others "
            f"{describe(p.max_force_other)}")


def describe_reactions(p: Population) -> str:
    """``reaction``'s row: the probabilities."""
    return ", ".join(f"{k} {v:.2g}" for k, v in p.reaction_p.items())


# The values and where each comes from: docs/surgeons.md (keep the two the same; a test
# reads the document's tables against these).
NOVICE = Population(
    name="novice", code=1,
    reaction_p={"back_off": 1 / 3, "push_through": 1 / 3, "trusting": 1 / 3},
    dists={
        "approach_tilt_rad": _angle("normal", 0.0, 15.0, 0.0, 35.0),
        "approach_azimuth_rad": _angle("uniform", 0.0, 360.0),
        "start_height_mm": Dist("uniform", 4.0, 8.0),
        "aim_mm": Dist("normal", 1.0, 1.5, -2.0, 4.0),
        "passes": Dist("integers", 2, 4),
        "speed_mm_s": Dist("lognormal", 1.5, 0.4, 0.5, 5.0),
        "speed_cv": Dist("uniform", 0.2, 0.4),
        "sweep_mm": Dist("uniform", 0.5, 1.5),
        "grip_k_n_per_mm": Dist("uniform", 0.2, 0.5),
        "tremor_mm": Dist("uniform", 0.05, 0.15),
        "tremor_hz": Dist("uniform", 8.0, 12.0),
        "pause_prob": Dist("uniform", 0.3, 0.7),
        "pause_s": Dist("uniform", 0.3, 1.5),
        "reposition_mm": Dist("uniform", 0.5, 1.5),
        "reaction_time_s": Dist("uniform", 0.15, 0.3),
        "resist_ratio": Dist("uniform", 0.3, 0.7),
        "retreat_mm": Dist("uniform", 0.5, 1.5),
        "trust_gain": Dist("uniform", 1.3, 2.0),
        "trust_after_s": Dist("uniform", 0.5, 2.0),
    },
    max_force_push_through=Dist("uniform", 8.0, 15.0),
    max_force_other=Dist("uniform", 3.0, 8.0),
)

EXPERT = Population(
    name="expert", code=2,
    reaction_p={"back_off": 0.6, "push_through": 0.1, "trusting": 0.3},
    dists={
        "approach_tilt_rad": _angle("normal", 0.0, 8.0, 0.0, 20.0),
        "approach_azimuth_rad": _angle("uniform", 0.0, 360.0),
        "start_height_mm": Dist("uniform", 4.0, 8.0),
        "aim_mm": Dist("normal", -1.5, 0.75, -4.0, 0.5),
        "passes": Dist("integers", 3, 6),
        "speed_mm_s": Dist("lognormal", 2.5, 0.25, 1.0, 6.0),
        "speed_cv": Dist("uniform", 0.1, 0.2),
        "sweep_mm": Dist("uniform", 1.0, 2.0),
        "grip_k_n_per_mm": Dist("uniform", 0.3, 0.8),
        "tremor_mm": Dist("uniform", 0.03, 0.08),
        "tremor_hz": Dist("uniform", 8.0, 12.0),
        "pause_prob": Dist("uniform", 0.1, 0.3),
        "pause_s": Dist("uniform", 0.3, 1.0),
        "reposition_mm": Dist("uniform", 0.25, 0.75),
        "reaction_time_s": Dist("uniform", 0.15, 0.3),
        "resist_ratio": Dist("uniform", 0.3, 0.7),
        "retreat_mm": Dist("uniform", 0.5, 1.5),
        "trust_gain": Dist("uniform", 1.2, 1.6),
        "trust_after_s": Dist("uniform", 0.5, 2.0),
    },
    max_force_push_through=Dist("uniform", 8.0, 15.0),
    max_force_other=Dist("uniform", 3.0, 8.0),
)

POPULATIONS: dict[str, Population] = {p.name: p for p in (NOVICE, EXPERT)}

#: The fields of :class:`SurgeonParams`, in order (the sweep's ``surgeon_*`` columns).
PARAM_NAMES = tuple(f.name for f in fields(SurgeonParams))


def population(name: str) -> Population:
    """The named population; ValueError listing the valid names otherwise."""
    try:
        return POPULATIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown surgeon population {name!r}; valid: "
                         f"{', '.join(POPULATIONS)}") from None


def draw(name: str, seed: int) -> SurgeonParams:
    """The surgeon ``seed`` of population ``name``."""
    return population(name).draw(seed)


# ------------------------------------------------------------------ geometry
def tilted(u0, tilt_rad: float, azimuth_rad: float) -> np.ndarray:
    """``u0`` (unit) tilted by ``tilt_rad`` towards the perpendicular at ``azimuth_rad``."""
    u0 = _unit(u0)
    e1, e2 = perpendiculars(u0)
    side = math.cos(azimuth_rad) * e1 + math.sin(azimuth_rad) * e2
    return _unit(math.cos(tilt_rad) * u0 + math.sin(tilt_rad) * side)


# ------------------------------------------------------------------ the controller
class PopulationSurgeon:
    """A drawn surgeon's closed-loop hand target (image frame, mm).

    ``entry`` (3,): where the approach ``u`` meets the target structure's surface. Call
    :meth:`target` once per tick with increasing times; it returns the hand target. The
    tremor phases are drawn once here from the surgeon's seed.
    """

    def __init__(self, params: SurgeonParams, entry, u, gain_mm_s_per_n: float = 1.0,
                 start_back_mm: float = 0.0) -> None:
        if params.reaction not in REACTIONS:
            raise ValueError(f"reaction {params.reaction!r}: valid {', '.join(REACTIONS)}")
        self.params = p = params
        self.name = f"{p.population}#{p.seed}"
        self.u = _unit(u)
        self.e1, self.e2 = perpendiculars(self.u)
        self.entry = np.asarray(entry, dtype=np.float64).reshape(3)
        self.gain = float(gain_mm_s_per_n)
        rng = np.random.default_rng([p.seed, 1000 + POPULATIONS[p.population].code])
        n = p.passes
        self._speeds = p.speed_mm_s * np.exp(rng.normal(0.0, p.speed_cv, n))
        self._offsets = np.clip(rng.normal(0.0, p.reposition_mm, (n, 2)),
                                -2 * p.reposition_mm, 2 * p.reposition_mm)
        self._offsets[0] = 0.0
        self._pauses = rng.uniform(size=n) < p.pause_prob
        self._tremor_f = p.tremor_hz * (1.0 + rng.uniform(-0.05, 0.05, 3))
        self._tremor_phase = rng.uniform(0.0, 2 * math.pi, 3)
        #: How much farther back than drawn the strokes start (a start inside an anatomy
        #: moved out, :func:`make_surgeon`).
        self.start_back_mm = float(start_back_mm)
        s0 = -p.start_height_mm - self.start_back_mm
        self._goals = s0 + (p.aim_mm - s0) * np.arange(1, n + 1) / n
        # state
        self.s = s0                     # plan depth along u (mm)
        self.lateral = np.zeros(2)      # plan offset along e1, e2 (mm)
        self.sweep_phase = 0.0          # rad
        self.stroke = 0
        self.phase = "descend"
        self.phase_t = 0.0
        self.depth_limit = math.inf     # back_off: the depth it found resisted
        self.speed_factor = 1.0
        self.felt_s = 0.0               # total time the fixture was felt holding (s)
        self.resist_s = 0.0             # current resisted stretch (s)
        self.no_resist_s = 0.0
        self.trusting = False
        self.reactions = 0              # how many times the reaction fired
        self._t = None
        self._p_tip = None
        self._v_along = 0.0
        self._plan_prev: np.ndarray | None = None
        self._saturated = False

    @property
    def start_image(self) -> np.ndarray:
        """Where the drill starts: the first stroke's plan point (no tremor)."""
        return self._plan_point()

    @property
    def duration_s(self) -> float:
        return self.params.duration_s

    def _plan_point(self) -> np.ndarray:
        lat = self.lateral
        sweep = self.params.sweep_mm * math.sin(self.sweep_phase)
        return (self.entry + self.s * self.u + (lat[0] + sweep) * self.e1
                + lat[1] * self.e2)

    def _tremor(self, t: float) -> np.ndarray:
        a = self.params.tremor_mm * math.sqrt(2.0)  # rms a/√2 per axis = tremor_mm
        w = 2 * math.pi * self._tremor_f * t + self._tremor_phase
        return a * np.sin(w)

    def _sense(self, dt: float, f_hand, p_tip) -> bool:
        """Update the felt state from the hand force (3,) N and drill position (3,) mm, both
        image frame; True while the drill is resisted along ``u``."""
        p_tip = np.asarray(p_tip, dtype=np.float64)
        if self._p_tip is not None and dt > 0:
            v = float((p_tip - self._p_tip) @ self.u) / dt
            self._v_along += (v - self._v_along) * min(1.0, dt / 0.02)  # 20 ms smoothing
        self._p_tip = p_tip
        f_along = float(np.asarray(f_hand) @ self.u)
        if f_along <= FELT_FLOOR_N:
            return False
        expected = self.gain * f_along  # mm/s the push would give on a free robot
        return self._v_along < (1.0 - self.params.resist_ratio) * expected

    def target(self, t_s: float, f_hand_image=None, p_tip_image=None) -> np.ndarray:
        """The hand target (3,) image mm at ``t_s``, given what the surgeon feels now: the
        hand force (3,) N it exerts and where the drill is (3,) mm, both image frame. Without
        ``p_tip_image`` it cannot steer: the target is the plan point (plus tremor)."""
        dt = 0.0 if self._t is None else max(0.0, t_s - self._t)
        self._t = t_s
        f_hand = np.zeros(3) if f_hand_image is None else f_hand_image
        resisted = p_tip_image is not None and self._sense(dt, f_hand, p_tip_image)
        self._react(dt, resisted)
        self._advance(dt, hold=self._saturated)
        plan = self._plan_point()
        if p_tip_image is None:
            return plan + self._tremor(t_s)
        return self._p_tip + self._steer(dt, plan) / self.params.grip_k_n_per_mm \
            + self._tremor(t_s)

    def _steer(self, dt: float, plan: np.ndarray) -> np.ndarray:
        """The push (3,) N towards ``plan``: proportional to the drill's error plus the push
        the plan's own speed needs on a free robot, capped at ``max_force_n``."""
        f = STEER_KP_N_PER_MM * (plan - self._p_tip)
        if self._plan_prev is not None and dt > 0:
            f = f + (plan - self._plan_prev) / (dt * self.gain)
        self._plan_prev = plan
        n = math.sqrt(float(f @ f))
        cap = self.params.max_force_n
        self._saturated = n > cap
        return f * (cap / n) if self._saturated else f

    def _react(self, dt: float, resisted: bool) -> None:
        p = self.params
        if resisted and self.phase in ("descend", "dwell"):
            self.resist_s += dt
            self.felt_s += dt
            self.no_resist_s = 0.0
        else:
            self.no_resist_s += dt
            if self.no_resist_s > RESIST_GAP_S:
                self.resist_s = 0.0
        if self.resist_s < p.reaction_time_s:
            return
        if p.reaction == "back_off":
            tip_depth = float((self._p_tip - self.entry) @ self.u)
            self.depth_limit = min(self.depth_limit, tip_depth)
            self.reactions += 1
            self.resist_s = 0.0
            self._enter("retract", retract_mm=p.retreat_mm)
        elif p.reaction == "trusting" and not self.trusting and self.felt_s >= p.trust_after_s:
            self.trusting = True
            self.speed_factor = p.trust_gain
            self.reactions += 1
        elif p.reaction == "push_through" and self.resist_s - dt < p.reaction_time_s:
            self.reactions += 1  # noticed once per resisted stretch, and ignored

    def _enter(self, phase: str, retract_mm: float = STROKE_RETRACT_MM) -> None:
        self.phase, self.phase_t = phase, 0.0
        if phase == "retract":
            self._retract_to = self.s - retract_mm

    def _speed(self) -> float:
        k = min(self.stroke, len(self._speeds) - 1)
        return float(self._speeds[k]) * self.speed_factor

    def _advance(self, dt: float, hold: bool) -> None:
        """Move the plan point along the current phase (``hold``: the push is at its most)."""
        p = self.params
        v = self._speed()
        self.phase_t += dt
        if self.phase in ("descend", "dwell"):
            if not hold:
                # sideways at the stroke's speed: sweep_mm · dφ/dt = v at the crossing
                self.sweep_phase += dt * v / max(p.sweep_mm, 1e-6)
        if self.phase == "descend":
            goal = min(self._goals[self.stroke], self.depth_limit)
            if not hold:
                self.s = min(goal, self.s + v * dt) if self.s < goal else self.s
            if self.s >= goal:
                self._enter("dwell")
        elif self.phase == "dwell":
            half_period = math.pi * max(p.sweep_mm, 1e-6) / v  # one pass across
            if self.phase_t >= max(half_period, MIN_DWELL_S):
                self._enter("retract")
        elif self.phase == "retract":
            self.s = max(self._retract_to, self.s - v * dt)
            if self.s <= self._retract_to:
                pause = self.stroke < len(self._pauses) and self._pauses[self.stroke]
                self._enter("pause" if pause else "reposition")
        elif self.phase == "pause":
            if self.phase_t >= p.pause_s:
                self._enter("reposition")
        elif self.phase == "reposition":
            nxt = self.stroke + 1
            if nxt >= p.passes:
                self._enter("done")
                return
            goal = self._offsets[nxt]
            step = goal - self.lateral
            dist = float(np.linalg.norm(step))
            if dist <= v * dt:
                self.lateral = goal.copy()
                self.stroke = nxt
                self._enter("descend")
            else:
                self.lateral = self.lateral + step * (v * dt / dist)


#: The burr's centre starts at least this far (mm) from every anatomy's surface.
START_CLEARANCE_MM = 3.0
START_STEP_MM = 0.5
START_MAX_BACK_MM = 20.0


def make_surgeon(seg: Segmentation, fields, target: str, params: SurgeonParams,
                 gain_mm_s_per_n: float = 1.0) -> PopulationSurgeon:
    """The drawn surgeon ``params`` heading for ``target``: the clearest approach
    (:func:`~console.robots.scenarios.clear_approach`) tilted by the drawn angle.

    A tilted approach can start inside or against an anatomy (the target's own other lobes
    included): the start moves back along the approach, ``START_STEP_MM`` at a time, until
    its centre is ``START_CLEARANCE_MM`` from every anatomy (ValueError beyond
    ``START_MAX_BACK_MM``)."""
    u0 = clear_approach(seg, fields, target)
    u = tilted(u0, params.approach_tilt_rad, params.approach_azimuth_rad)
    entry = structure_entry(seg, target, u)
    back = 0.0
    while True:
        start = entry - (params.start_height_mm + back) * u
        d, _, _, _ = fields.query_batch(start[None, :])
        if float(d.min()) >= START_CLEARANCE_MM:
            break
        back += START_STEP_MM
        if back > START_MAX_BACK_MM:
            raise ValueError(f"surgeon {params.population}#{params.seed}: no start within "
                             f"{START_MAX_BACK_MM} mm behind {target!r} along its approach "
                             f"is {START_CLEARANCE_MM} mm clear of every anatomy")
    return PopulationSurgeon(params, entry, u, gain_mm_s_per_n, start_back_mm=back)
