"""Tests of the safety state machine (docs/safety.md): each behaviour, then random input sequences
checked against invariants (same-tick hold, latching, no automatic recovery)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.control.safety import (
    ACTIVE,
    CONDITIONS,
    FAULT,
    FAULT_ACKED,
    IDLE,
    SafetyConfig,
    SafetyInputs,
    SafetyMonitor,
)

DT = 1e-3
NOMINAL = dict(
    enable=True,
    estop=False,
    force=(1.0, -2.0, 3.0, 10.0, 0.0, -5.0),
    force_age_s=0.002,
    pose_valid=True,
    pose_age_s=0.01,
)


def inputs(**kw) -> SafetyInputs:
    return SafetyInputs(**{**NOMINAL, **kw})


class Driver:
    """Feeds a monitor one tick at a time on a 1 kHz clock."""

    def __init__(self, config=None):
        self.mon = SafetyMonitor(config)
        self.t = 0.0

    def tick(self, **kw):
        self.t += DT
        return self.mon.evaluate(self.t, inputs(**kw))

    def activate(self):
        self.tick(enable=False)
        d = self.tick(enable=True)
        assert d.state == ACTIVE and not d.hold
        return d


#: One trigger per condition: input overrides and the code they must latch.
TRIGGERS = [
    ({"estop": True}, "estop"),
    ({"force": None}, "force_invalid"),
    ({"force": (math.nan, 0, 0, 0, 0, 0)}, "force_invalid"),
    ({"force": (0, 0, 0, 0, math.inf, 0)}, "force_invalid"),
    ({"force_valid": False}, "force_invalid"),
    ({"force_age_s": 0.101}, "force_invalid"),
    ({"force_age_s": math.nan}, "force_invalid"),
    ({"force_age_s": -0.01}, "force_invalid"),
    ({"force": (1.0, 2.0)}, "force_invalid"),
    ({"force": (0, -50.0, 0, 0, 0, 0)}, "force_saturated"),
    ({"force": (0, 0, 0, 0, 0, 500.0)}, "force_saturated"),
    ({"pose_valid": False}, "pose_invalid"),
    ({"pose_age_s": 0.1001}, "pose_invalid"),
    ({"pose_age_s": math.inf}, "pose_invalid"),
    ({"tracker_ok": False, "tracker_problem": "STALE"}, "tracker_invalid"),
    ({"distance_ok": False, "distance_problem": "Facial Nerve: distance nan"},
     "distance_invalid"),
    ({"measured_linear_speed": 25.5}, "overspeed"),
    ({"measured_angular_speed": 1.2}, "overspeed"),
    ({"loop_late_s": 0.15}, "overrun_stall"),
    ({"loop_late_s": math.nan}, "overrun_stall"),
    ({"cmd_linear_speed": math.nan}, "command_invalid"),
    ({"cmd_force": math.inf}, "command_invalid"),
    ({"cmd_linear_speed": 25.5}, "velocity_hard"),
    ({"cmd_angular_speed": -1.2}, "velocity_hard"),
    ({"cmd_force": 61.0}, "force_hard"),
]
TRIGGER_IDS = [f"{code}-{'-'.join(map(str, kw))}-{i}" for i, (kw, code) in enumerate(TRIGGERS)]


# --------------------------------------------------------------------------- enable


def test_starts_idle_and_ignores_an_enable_held_at_start():
    d = Driver()
    for _ in range(5):
        dec = d.tick(enable=True)
        assert dec.hold and dec.state == IDLE and dec.velocity_scale == 0.0
    assert d.tick(enable=False).hold
    dec = d.tick(enable=True)  # the rising edge
    assert not dec.hold and dec.state == ACTIVE and dec.velocity_scale == 1.0


def test_enable_released_holds_in_the_same_tick_and_needs_a_new_press():
    d = Driver()
    d.activate()
    dec = d.tick(enable=False)
    assert dec.hold and dec.state == IDLE and dec.fault is None  # not a fault
    assert d.tick(enable=False).hold
    dec = d.tick(enable=True)
    assert not dec.hold and dec.state == ACTIVE


def test_idle_conditions_refuse_enable_without_latching():
    d = Driver()
    d.tick(enable=False)
    dec = d.tick(enable=True, pose_valid=False)
    assert dec.hold and dec.state == IDLE and dec.fault is None
    assert not dec.ready and dec.conditions == ("pose_invalid",)
    events = d.mon.drain_events()
    assert [e.kind for e in events] == ["conditions", "enable_refused"]
    # The condition clears while the button is still held: no start (the edge was refused).
    for _ in range(3):
        dec = d.tick(enable=True)
        assert dec.hold and dec.ready
    d.tick(enable=False)
    assert not d.tick(enable=True).hold


def test_estop_in_idle_latches():
    d = Driver()
    dec = d.tick(enable=False, estop=True)
    assert dec.hold and dec.state == FAULT and dec.fault.code == "estop"


# --------------------------------------------------------------------------- faults


@pytest.mark.parametrize("trigger, code", TRIGGERS, ids=TRIGGER_IDS)
def test_each_trigger_holds_the_same_tick_and_latches(trigger, code):
    d = Driver()
    d.activate()
    dec = d.tick(**trigger)
    assert dec.hold and dec.velocity_scale == 0.0 and dec.force_scale == 0.0
    assert dec.state == FAULT and dec.fault.code == code
    assert dec.fault.t_s == d.t  # latched with the time of the tick the input arrived
    assert code in dec.conditions and code in dec.fault.message


@pytest.mark.parametrize("trigger, code", TRIGGERS, ids=TRIGGER_IDS)
def test_fault_needs_ack_and_clear_and_reenable(trigger, code):
    d = Driver()
    d.activate()
    d.tick(**trigger)
    # The condition goes away, the operator keeps enable pressed: no automatic recovery.
    for _ in range(50):
        dec = d.tick()
        assert dec.hold and dec.state == FAULT and dec.fault.code == code
    # Acknowledged: the condition has cleared, so → idle; but still holding...
    dec = d.tick(acknowledge=True)
    assert dec.hold and dec.state == IDLE and dec.fault is None
    # ...until enable is pressed anew (held through the fault, it does not count).
    for _ in range(10):
        assert d.tick().hold
    assert d.tick(enable=False).hold
    dec = d.tick(enable=True)
    assert not dec.hold and dec.state == ACTIVE


@pytest.mark.parametrize("trigger, code", TRIGGERS, ids=TRIGGER_IDS)
def test_ack_while_the_condition_persists_waits_for_it_to_clear(trigger, code):
    d = Driver()
    d.activate()
    d.tick(**trigger)
    dec = d.tick(acknowledge=True, **trigger)
    assert dec.hold and dec.state == FAULT_ACKED
    for _ in range(5):  # (a stall lasting 20 ticks would become a new condition: sustained)
        d.tick(enable=False, **trigger)
        dec = d.tick(enable=True, **trigger)  # edges while acknowledged: ignored
        assert dec.hold and dec.state == FAULT_ACKED
    dec = d.tick(enable=False)  # cleared
    assert dec.hold and dec.state == IDLE
    assert not d.tick(enable=True).hold


def test_new_condition_after_ack_latches_again():
    d = Driver()
    d.activate()
    d.tick(pose_valid=False)
    dec = d.tick(pose_valid=False, acknowledge=True)
    assert dec.state == FAULT_ACKED
    dec = d.tick(pose_valid=False, force=None)
    assert dec.state == FAULT and dec.fault.code == "force_invalid"
    dec = d.tick(acknowledge=True)
    assert dec.state == IDLE


def test_ack_without_fault_is_ignored():
    d = Driver()
    d.activate()
    dec = d.tick(acknowledge=True)
    assert dec.state == ACTIVE and not dec.hold
    assert not [e for e in d.mon.drain_events() if e.kind == "ack"]


def test_invalid_force_is_never_treated_as_zero():
    # A NaN sample with a zero command would be "no motion" if read as 0: it must be a fault.
    d = Driver()
    d.activate()
    dec = d.tick(force=(math.nan,) * 6)
    assert dec.hold and dec.fault.code == "force_invalid"
    # ...and it refuses enabling from idle.
    d2 = Driver()
    d2.tick(enable=False)
    dec = d2.tick(enable=True, force=np.full(6, np.nan))
    assert dec.hold and not dec.ready


def test_force_sample_of_three_components_and_numpy_arrays_accepted():
    d = Driver()
    d.tick(enable=False)
    assert not d.tick(force=np.array([1.0, 2.0, 3.0])).hold
    assert not d.tick(force=np.zeros(6), force_age_s=0.1).hold  # exactly at the bound: fresh


def test_first_condition_in_priority_order_names_the_fault():
    d = Driver()
    d.activate()
    dec = d.tick(pose_valid=False, estop=True, cmd_force=100.0)
    assert dec.fault.code == "estop"
    assert dec.conditions == ("estop", "pose_invalid", "force_hard")
    assert "pose_invalid" in dec.fault.message and "force_hard" in dec.fault.message


# --------------------------------------------------------------------------- commands


def test_soft_limits_clamp_without_fault():
    d = Driver()
    d.activate()
    dec = d.tick(cmd_linear_speed=20.0)
    assert not dec.hold and dec.clamped and math.isclose(dec.velocity_scale, 0.5)
    dec = d.tick(cmd_angular_speed=0.7)
    assert math.isclose(dec.velocity_scale, 0.5)
    dec = d.tick(cmd_linear_speed=12.5, cmd_angular_speed=0.7)  # one factor: the smaller
    assert math.isclose(dec.velocity_scale, 0.5)
    dec = d.tick(cmd_force=45.0)
    assert dec.velocity_scale == 1.0 and math.isclose(dec.force_scale, 30.0 / 45.0)
    dec = d.tick(cmd_linear_speed=10.0, cmd_force=30.0)  # at the soft limits: untouched
    assert (dec.velocity_scale, dec.force_scale, dec.clamped) == (1.0, 1.0, False)
    clamp = [(e.old, e.new) for e in d.mon.drain_events() if e.kind == "clamp"]
    assert clamp == [(False, True), (True, False)]
    assert d.mon.state == ACTIVE


def test_hard_limit_boundary():
    d = Driver()
    d.activate()
    assert not d.tick(cmd_linear_speed=25.0, cmd_angular_speed=1.0, cmd_force=60.0).hold
    assert d.tick(cmd_linear_speed=25.0 + 1e-9).fault.code == "velocity_hard"


def test_measured_speed_soft_limit_scales_and_hard_limit_latches():
    """The tip speed measured from the pose: above the soft limit one factor scales the motion
    (no fault), unknown (NaN) scales nothing, above the hard limit ``overspeed`` latches."""
    d = Driver()
    d.activate()
    dec = d.tick(measured_linear_speed=20.0, measured_angular_speed=0.1)
    assert not dec.hold and dec.clamped and math.isclose(dec.speed_scale, 0.5)
    assert dec.velocity_scale == 1.0 and dec.force_scale == 1.0
    dec = d.tick(measured_linear_speed=12.5, measured_angular_speed=0.7)  # the smaller factor
    assert math.isclose(dec.speed_scale, 0.5)
    dec = d.tick(measured_linear_speed=math.nan, measured_angular_speed=math.nan)
    assert dec.speed_scale == 1.0 and not dec.clamped and dec.ready
    assert not d.tick(measured_linear_speed=25.0, measured_angular_speed=1.0).hold
    dec = d.tick(measured_linear_speed=25.0 + 1e-9)
    assert dec.hold and dec.fault.code == "overspeed" and dec.speed_scale == 0.0
    assert "measured tip speed 25 mm/s" in dec.fault.message


# --------------------------------------------------------------------------- overruns


def test_isolated_overruns_are_only_counted():
    d = Driver()
    d.activate()
    for i in range(200):
        late = 2e-3 if i % 2 else 0.0
        dec = d.tick(loop_late_s=late, loop_missed=1 if late else 0)
        assert not dec.hold
    assert dec.overruns == 100 and d.mon.overruns == 100


@pytest.mark.parametrize("n", [1, 5, 20])
def test_sustained_overrun_latches_at_the_nth_consecutive_tick(n):
    d = Driver(SafetyConfig(overrun_consecutive=n))
    d.activate()
    for _ in range(3):  # streaks of n − 1 are reset by one on-time tick
        for _ in range(n - 1):
            assert not d.tick(loop_late_s=0.6e-3).hold
        assert not d.tick().hold
    for _ in range(n - 1):
        assert not d.tick(loop_missed=2).hold  # missed slots make a tick an overrun too
    dec = d.tick(loop_late_s=0.6e-3)
    assert dec.hold and dec.fault.code == "overrun_sustained"
    dec = d.tick(acknowledge=True)  # the next on-time tick clears it
    assert dec.state == IDLE


def test_overrun_budget_boundary():
    d = Driver(SafetyConfig(overrun_consecutive=1))
    d.activate()
    assert not d.tick(loop_late_s=0.5e-3).hold  # at the budget: on time
    assert d.tick(loop_late_s=0.5e-3 + 1e-9).hold


# --------------------------------------------------------------------------- events


def test_events_record_every_change():
    d = Driver()
    d.tick(enable=False)
    d.tick(enable=True)
    t_fault = d.t + DT
    d.tick(estop=True)
    d.tick(estop=False, acknowledge=True)
    events = d.mon.drain_events()
    kinds = [(e.kind, e.old, e.new) for e in events]
    assert kinds == [
        ("state", IDLE, ACTIVE),
        ("conditions", (), ("estop",)),
        ("fault", None, "estop"),
        ("state", ACTIVE, FAULT),
        ("conditions", ("estop",), ()),
        ("ack", "estop", ()),
        ("state", FAULT, FAULT_ACKED),
        ("fault", "estop", None),
        ("state", FAULT_ACKED, IDLE),
    ]
    assert all(isinstance(e.message, str) and e.message for e in events)
    assert [e.t_s for e in events if e.kind == "fault"][0] == t_fault
    assert d.mon.drain_events() == []  # drained


def test_event_queue_is_bounded_and_counts_drops():
    d = Driver(SafetyConfig(event_capacity=3))
    for _ in range(5):
        d.tick(enable=False)
        d.tick(enable=True)  # two state events per cycle
    assert len(d.mon.drain_events()) == 3
    assert d.mon.dropped_events == 6  # 9 state changes in 10 ticks, 3 kept


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"stale_s": 0.0}, "stale_s"),
        ({"force_saturation_n": math.nan}, "force_saturation_n"),
        ({"overrun_consecutive": 2.5}, "overrun_consecutive"),
        ({"overrun_consecutive": True}, "overrun_consecutive"),
        ({"linear_speed_soft": 30.0}, "linear_speed_soft"),
        ({"force_hard_n": 10.0}, "force_soft_n"),
        ({"overrun_stall_s": 1e-4}, "overrun_budget_s"),
        ({"event_capacity": -1}, "event_capacity"),
        ({"linear_speed_hard": 100.0}, "linear_speed_hard 100.0 is beyond its bound"),
        ({"angular_speed_hard": 1e9}, r"angular_speed_hard .* bound \[0.01, 2\]"),
        ({"force_hard_n": 1e300}, "force_hard_n"),
        ({"linear_speed_soft": 0.01}, "linear_speed_soft"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SafetyConfig(**kwargs)


def test_config_defaults():
    c = SafetyConfig()
    assert (c.stale_s, c.force_saturation_n, c.torque_saturation_nmm) == (0.1, 50.0, 500.0)
    assert (c.overrun_budget_s, c.overrun_consecutive, c.overrun_stall_s) == (5e-4, 20, 0.1)
    assert isinstance(c.overrun_consecutive, int)
    with pytest.raises(ValueError, match="config"):
        SafetyMonitor({"stale_s": 0.1})


# --------------------------------------------------------------------------- properties

CFG = SafetyConfig(overrun_consecutive=3)


def _bool(p_true):
    return st.sampled_from([True] * int(100 * p_true) + [False] * int(100 * (1 - p_true)))


ticks = st.fixed_dictionaries(
    {
        "enable": _bool(0.8),
        "estop": _bool(0.03),
        "force": st.sampled_from([NOMINAL["force"]] * 20 + [None, (math.nan,) * 6,
                                                            (0, 0, 60.0, 0, 0, 0)]),
        "force_age_s": st.sampled_from([0.001] * 20 + [0.2, math.nan]),
        "pose_valid": _bool(0.95),
        "pose_age_s": st.sampled_from([0.01] * 20 + [0.5]),
        "loop_late_s": st.sampled_from([0.0] * 6 + [1e-3, 1e-3, 0.2]),
        "cmd_linear_speed": st.sampled_from([0.0, 5.0, 15.0, 8.0, 30.0]),
        "cmd_angular_speed": st.sampled_from([0.0, 0.1, 0.5, 0.2]),
        "cmd_force": st.sampled_from([0.0, 10.0, 40.0, 5.0, 70.0]),
        "acknowledge": _bool(0.15),
    }
)


def oracle_bad(kw, streak) -> bool:
    """Whether any condition is present, computed independently of the monitor."""
    force_bad = (
        kw["force"] is None
        or not math.isfinite(kw["force_age_s"])
        or kw["force_age_s"] > CFG.stale_s
        or not all(math.isfinite(v) for v in kw["force"])
        or max(abs(v) for v in kw["force"][:3]) >= CFG.force_saturation_n
    )
    return (
        kw["estop"]
        or force_bad
        or not kw["pose_valid"]
        or kw["pose_age_s"] > CFG.stale_s
        or kw["loop_late_s"] > CFG.overrun_stall_s
        or streak >= CFG.overrun_consecutive
        or kw["cmd_linear_speed"] > CFG.linear_speed_hard
        or kw["cmd_angular_speed"] > CFG.angular_speed_hard
        or kw["cmd_force"] > CFG.force_hard_n
    )


@settings(max_examples=300)
@given(seq=st.lists(ticks, min_size=1, max_size=80))
def test_random_sequences_keep_the_invariants(seq):
    mon = SafetyMonitor(CFG)
    prev_state, prev_enable, streak = IDLE, True, 0
    acked_since_latch = False
    for i, kw in enumerate(seq):
        streak = streak + 1 if kw["loop_late_s"] > CFG.overrun_budget_s else 0
        bad = oracle_bad(kw, streak)
        dec = mon.evaluate(i * DT, SafetyInputs(**kw))
        edge = kw["enable"] and not prev_enable
        # Same-tick reaction: any trigger, e-stop or released enable holds this very tick.
        if bad or kw["estop"] or not kw["enable"]:
            assert dec.hold
        assert dec.hold == (dec.state != ACTIVE)
        assert dec.ready == (not bad)
        # Motion only continues, or starts from idle on a fresh edge with everything clear.
        if dec.state == ACTIVE:
            assert prev_state == ACTIVE or (prev_state == IDLE and edge)
            assert kw["enable"] and not bad
        # Faults latch while active, and leave only after an ack, with all clear, to idle.
        if prev_state == ACTIVE and bad:
            assert dec.state == FAULT and dec.fault is not None and dec.fault.t_s == i * DT
        if prev_state in (FAULT, FAULT_ACKED):
            assert dec.state in (FAULT, FAULT_ACKED, IDLE)
            acked_since_latch |= kw["acknowledge"]
            if dec.state == IDLE:
                assert acked_since_latch and not bad
        if dec.state == FAULT and prev_state != FAULT:
            acked_since_latch = False
        if dec.state == FAULT and prev_state == FAULT_ACKED:
            acked_since_latch = False  # a new condition: acknowledge again
        # Soft clamps: scaled commands within the soft limits, scales in [0, 1].
        assert 0.0 <= dec.velocity_scale <= 1.0 and 0.0 <= dec.force_scale <= 1.0
        assert dec.velocity_scale * kw["cmd_linear_speed"] <= CFG.linear_speed_soft + 1e-12
        assert dec.velocity_scale * kw["cmd_angular_speed"] <= CFG.angular_speed_soft + 1e-12
        assert dec.force_scale * kw["cmd_force"] <= CFG.force_soft_n + 1e-12
        prev_state, prev_enable = dec.state, kw["enable"]
    # Every state change left an event, in order.
    states = [IDLE] + [e.new for e in mon.drain_events() if e.kind == "state"]
    assert states[-1] == mon.state
    assert all(a != b for a, b in zip(states, states[1:], strict=False))


def test_conditions_constant_lists_every_code():
    assert len(set(CONDITIONS)) == len(CONDITIONS)
    assert {code for _, code in TRIGGERS} == set(CONDITIONS) - {"overrun_sustained"}
