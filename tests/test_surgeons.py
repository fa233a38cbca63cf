"""The surgeon population (console/robots/surgeons.py, docs/surgeons.md).

The draws are checked against their distributions and the document; the controller against
a ground-truth point robot (the admittance ``v = G F`` with a wall where something resists),
where each reaction's behaviour has a known answer; trials on the phantom for the seed's
meaning (same seed: the same trial, bit for bit; another seed: another trial).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.app.trial import TrialSpec, run_trial
from console.robots import surgeons
from console.robots.surgeons import (
    EXPERT,
    NOVICE,
    POPULATIONS,
    REACTIONS,
    PopulationSurgeon,
    SurgeonParams,
    draw,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "surgeons.md"


# ------------------------------------------------------------------ draws
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), name=st.sampled_from(sorted(POPULATIONS)))
def test_draws_repeat_and_stay_in_their_distributions(seed, name):
    a, b = draw(name, seed), draw(name, seed)
    assert a == b
    pop = POPULATIONS[name]
    assert a.reaction in REACTIONS and pop.reaction_p[a.reaction] > 0
    for key, d in pop.dists.items():
        v = getattr(a, key)
        if d.kind == "uniform":
            assert d.a <= v <= d.b
        elif d.kind == "integers":
            assert isinstance(v, int) and d.a <= v <= d.b
        else:
            assert d.lo <= v <= d.hi
    force = pop.max_force_push_through if a.reaction == "push_through" else pop.max_force_other
    assert force.a <= a.max_force_n <= force.b


def test_seeds_draw_different_surgeons_and_populations_differ():
    many = [draw("novice", s) for s in range(40)]
    for key in NOVICE.dists:
        values = {getattr(p, key) for p in many}
        assert len(values) > 1, key  # every field varies with the seed
    assert {p.reaction for p in many} == set(REACTIONS)
    assert draw("novice", 3) != draw("expert", 3)
    aims_n = np.array([p.aim_mm for p in many])
    aims_e = np.array([draw("expert", s).aim_mm for s in range(40)])
    assert aims_n.mean() > 0 > aims_e.mean()  # novices aim past the surface, experts short


def test_bad_seed_and_population_are_refused():
    with pytest.raises(ValueError, match="seed"):
        draw("novice", -1)
    with pytest.raises(ValueError, match="valid: novice, expert"):
        draw("surgeon", 0)


def _doc_rows(text: str) -> dict[str, tuple[str, str]]:
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\|\s*`(\w+)`\s*\|([^|]*)\|([^|]*)\|", line)
        if m:
            rows[m.group(1)] = (m.group(2).strip(), m.group(3).strip())
    return rows


def test_docs_give_every_value_the_code_draws():
    """docs/surgeons.md's table lists each field with the code's distribution, both
    populations (so the document cannot drift from the model)."""
    rows = _doc_rows(DOC.read_text())
    for key in NOVICE.dists:
        assert key in rows, f"docs/surgeons.md lacks {key}"
        assert rows[key] == (surgeons.describe(NOVICE.dists[key]),
                             surgeons.describe(EXPERT.dists[key])), key
    assert rows["max_force_n"] == (surgeons.describe_force(NOVICE),
                                   surgeons.describe_force(EXPERT))
    assert rows["reaction"] == (surgeons.describe_reactions(NOVICE),
                                surgeons.describe_reactions(EXPERT))


# ------------------------------------------------------------------ the controller
def point_robot(surgeon: PopulationSurgeon, seconds: float, wall_s: float = math.inf,
                gain: float = 1.0, dt: float = 1e-3):
    """Ground truth: a point drill moved by the admittance ``v = G F`` with the grip spring
    ``F = k (target − tip)``; at depth ``wall_s`` along ``u`` something stops it (the
    velocity's component along ``u`` is removed there). Returns the tip's depth over time."""
    k = surgeon.params.grip_k_n_per_mm
    u, entry = surgeon.u, surgeon.entry
    tip = surgeon.start_image.copy()
    depths, forces = [], []
    for i in range(int(seconds / dt)):
        f = k * (surgeon.target(i * dt, forces[-1] if forces else np.zeros(3), tip) - tip)
        v = gain * f
        depth = float((tip - entry) @ u)
        if depth >= wall_s and v @ u > 0:
            v = v - (v @ u) * u
        tip = tip + v * dt
        forces.append(f)
        depths.append(float((tip - entry) @ u))
    return np.array(depths), np.array(forces)


def _params(**kw) -> SurgeonParams:
    base = dict(population="novice", seed=0, reaction="push_through", approach_tilt_rad=0.0,
                approach_azimuth_rad=0.0, start_height_mm=5.0, aim_mm=1.0, passes=2,
                speed_mm_s=2.0, speed_cv=0.0, sweep_mm=0.5, grip_k_n_per_mm=0.3,
                max_force_n=6.0, tremor_mm=0.0, tremor_hz=10.0, pause_prob=0.0, pause_s=0.5,
                reposition_mm=0.0, reaction_time_s=0.2, resist_ratio=0.5, retreat_mm=1.0,
                trust_gain=1.5, trust_after_s=0.5, duration_s=15.0)
    base.update(kw)
    return SurgeonParams(**base)


def _surgeon(**kw) -> PopulationSurgeon:
    return PopulationSurgeon(_params(**kw), np.zeros(3), [0.0, 0.0, -1.0])


def test_free_robot_reaches_the_aim_and_never_reacts():
    """Nothing resists: the drill follows the plan to ``aim_mm`` past the surface, and no
    reaction fires (whatever the kind)."""
    for reaction in REACTIONS:
        s = _surgeon(reaction=reaction)
        depth, _ = point_robot(s, 15.0)
        assert depth.max() == pytest.approx(1.0, abs=0.1)
        assert s.reactions == 0 and not s.trusting and s.depth_limit == math.inf


def test_back_off_retreats_from_a_resisting_wall_and_keeps_the_limit():
    s = _surgeon(reaction="back_off", passes=3)
    depth, force = point_robot(s, 15.0, wall_s=-1.0)
    assert s.reactions >= 1
    assert s.depth_limit == pytest.approx(-1.0, abs=0.05)  # where the wall held it
    first = int(np.argmax(depth >= -1.0 - 1e-3))
    later = depth[first + 1500:]  # after the reaction (0.2 s) and the retreat
    assert later.min() < -1.0 - 0.5 * s.params.retreat_mm
    assert np.abs(force @ s.u).max() < s.params.max_force_n + 1e-6


def test_push_through_keeps_pushing_up_to_its_most():
    s = _surgeon(reaction="push_through", max_force_n=5.0)
    depth, force = point_robot(s, 10.0, wall_s=-1.0)
    along = force @ s.u
    assert depth.max() == pytest.approx(-1.0, abs=0.01)
    assert along.max() == pytest.approx(5.0, rel=0.05)  # pressed at its cap, not beyond
    assert s.reactions >= 1 and s.depth_limit == math.inf


def test_trusting_goes_faster_once_it_has_felt_the_fixture_hold():
    s = _surgeon(reaction="trusting", trust_gain=1.8, trust_after_s=0.5, passes=4)
    point_robot(s, 15.0, wall_s=-1.0)
    assert s.trusting and s.speed_factor == 1.8 and s.felt_s >= 0.5
    free = _surgeon(reaction="trusting", trust_gain=1.8, trust_after_s=0.5, passes=4)
    point_robot(free, 15.0)
    assert not free.trusting and free.speed_factor == 1.0


def test_tremor_has_its_amplitude_and_frequency():
    s = _surgeon(tremor_mm=0.1, tremor_hz=10.0, speed_mm_s=1e-9, sweep_mm=1e-9)
    t = np.arange(0, 2.0, 1e-3)
    p = np.array([s.target(x) for x in t])  # no feedback: the plan point plus tremor
    dev = p - p.mean(axis=0)
    rms = np.sqrt((dev ** 2).mean(axis=0))
    np.testing.assert_allclose(rms, 0.1, rtol=0.05)
    spec = np.abs(np.fft.rfft(dev[:, 0]))
    f = np.fft.rfftfreq(len(t), 1e-3)[np.argmax(spec)]
    assert 9.0 <= f <= 11.0


def test_controller_is_a_deterministic_function_of_its_inputs():
    a, b = (PopulationSurgeon(draw("novice", 7), np.zeros(3), [0, 0, -1]) for _ in range(2))
    da, fa = point_robot(a, 3.0, wall_s=-2.0)
    db, fb = point_robot(b, 3.0, wall_s=-2.0)
    assert np.array_equal(da, db) and np.array_equal(fa, fb)


# ------------------------------------------------------------------ trials
def test_same_seed_same_trial_other_seed_other_trial(phantom):
    """Bit for bit for one seed; without the fixture too, other seeds give other trials
    (the scripted surgeons' only differed by 0.02 N of sensor noise)."""
    seg, fields = phantom
    runs = [run_trial(seg, fields, TrialSpec(surgeon="novice", seed=s, vf_on=False,
                                             seconds=3.0)) for s in (5, 5, 6)]
    a, b, c = runs
    assert a == b
    assert a["surgeon"] != c["surgeon"]
    assert a["drilled_mm3"] != c["drilled_mm3"] or a["min_distance_mm"] != c["min_distance_mm"]


def test_a_start_inside_an_anatomy_moves_back_until_clear(phantom):
    """Every drawn novice and expert of a few seeds starts its burr clear of every anatomy."""
    seg, fields = phantom
    for name in POPULATIONS:
        for seed in range(6):
            s = surgeons.make_surgeon(seg, fields, "Bony Labyrinth", draw(name, seed))
            d, _, _, _ = fields.query_batch(s.start_image[None, :])
            assert d.min() >= surgeons.START_CLEARANCE_MM
