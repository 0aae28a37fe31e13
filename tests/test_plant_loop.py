"""The plant's loop (plant/loop.py): which input applies, when to measure, what is counted.

Fast and pure: no Zenoh, no controller. Plans are hand-made scheduled plans whose inputs are
``offset + 0, 1, 2, ...`` so that the input a step must get can be read off by hand: at step
s a plan of start t gives ``offset + (s - t)``. Each test's docstring says how its expected
values were worked out.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.plan import Plan
from controller.settings import NetworkSettings
from plant.loop import COUNTERS, PlantLoop, fallback_input

X = np.zeros(1)  # the state never matters to scheduled plans


def plan(t: int, L: int, H: int, offset: float = 0.0) -> Plan:
    """A scheduled plan starting at ``t``: inputs offset + 0 .. offset + L-1, measure at t + H."""
    return Plan(t=t, inputs=offset + np.arange(L, dtype=float)[:, None], nominal=np.zeros((L + 1, 1)),
                kind="scheduled", sample_after=H)


def started(first: Plan, **kw) -> PlantLoop:
    """A loop past step 0: its initial measurement answered at once with ``first``."""
    loop = PlantLoop(1, **kw)
    loop.begin_step(0)
    meas = loop.measure(0, X)
    loop.deliver_plan(0, meas.seq, first)
    loop.actuate(0)
    loop.take_events()
    return loop


def inputs(loop: PlantLoop, steps: range) -> list[float]:
    """Run ``steps`` with no measurement answered; the inputs applied."""
    out = []
    for t in steps:
        loop.begin_step(t)
        loop.measure(t, X)
        out.append(float(loop.actuate(t).u[0]))
    return out


# -- the perfect network ------------------------------------------------------------------------
def test_the_first_measurement_is_initial_and_its_answer_applies_at_once():
    """Hand count: one measurement (seq 0, initial), one answer, one plan; u(0) = input 0 = 7."""
    loop = PlantLoop(1)
    loop.begin_step(0)
    meas = loop.measure(0, X)
    assert (meas.seq, meas.t, meas.reason, meas.resend, meas.u_ahead.shape) == (0, 0, "initial", 0, (0, 1))
    loop.deliver_plan(0, 0, plan(0, L=3, H=3, offset=7.0))
    act = loop.actuate(0)
    assert (act.u.tolist(), act.source, act.plan_t) == ([7.0], "plan", 0)
    assert {k: loop.counts[k] for k in ("meas_sent", "answers", "plans_applied")} == \
        {"meas_sent": 1, "answers": 1, "plans_applied": 1}
    assert set(loop.counts) == set(COUNTERS) and loop.take_events() == []


def test_a_scheduled_plan_is_followed_until_its_step_h():
    """Hand reading of (2.14) with H = 3: no measurement at steps 1, 2; 'scheduled' at step 3."""
    loop = started(plan(0, L=5, H=3))
    sent = []
    for t in (1, 2, 3):
        loop.begin_step(t)
        m = loop.measure(t, X)
        sent.append(None if m is None else m.reason)
        loop.actuate(t)
    assert sent == [None, None, "scheduled"]


# -- one measurement outstanding -----------------------------------------------------------------
def test_no_second_measurement_is_sent_while_one_is_outstanding():
    """Hand schedule: H = 1 asks every step, but the measurement of step 1 is unanswered, so
    steps 2 and 3 send nothing and keep applying the plan of step 0 (inputs 2, 3)."""
    loop = started(plan(0, L=6, H=1))
    loop.begin_step(1)
    assert loop.measure(1, X).reason == "scheduled"
    loop.actuate(1)
    assert loop.awaiting_answer
    sent = []
    for t in (2, 3):
        loop.begin_step(t)
        sent.append(loop.measure(t, X))
        assert loop.actuate(t).u[0] == float(t)
    assert sent == [None, None] and loop.counts["meas_sent"] == 2


def test_a_late_plan_is_applied_from_its_middle():
    """Hand timing: the answer to step 1 (plan start 1) is delivered at vt 2.5, so it takes
    force at step ceil(2.5) = 3 from its index 3 - 1 = 2, i.e. input 100 + 2."""
    loop = started(plan(0, L=6, H=1))
    loop.begin_step(1)
    meas = loop.measure(1, X)
    loop.deliver_plan(1, meas.seq, plan(1, L=6, H=1, offset=100.0), vt_delivered=2.5)
    assert [loop.actuate(1).u[0]] + inputs(loop, range(2, 3)) == [1.0, 2.0]  # the plan of step 0 meanwhile
    loop.begin_step(3)
    events = loop.take_events()
    assert [(e.kind, e.detail) for e in events] == [("late_plan", {"plan_t": 1, "applied_from": 2, "expired": False})]
    assert loop.actuate(3).u[0] == 102.0
    assert (loop.counts["late_plans"], loop.counts["expired_plans"]) == (1, 0)


def test_a_late_plan_with_no_input_left_is_expired_and_the_fallback_applies():
    """Hand timing: plan start 1 of length 2 covers steps 1, 2; delivered at vt 3.2 it takes
    force at step 4, index 3 >= 2: expired; step 4 holds the last input (3, from step 3)."""
    loop = started(plan(0, L=6, H=1))
    loop.begin_step(1)
    meas = loop.measure(1, X)
    loop.deliver_plan(1, meas.seq, plan(1, L=2, H=1, offset=100.0), vt_delivered=3.2)
    loop.actuate(1)
    inputs(loop, range(2, 4))
    loop.begin_step(4)
    assert loop.take_events()[0].detail == {"plan_t": 1, "applied_from": 3, "expired": True}
    act = loop.actuate(4)
    assert (act.source, act.plan_t, act.u[0]) == ("fallback", -1, 3.0)
    assert (loop.counts["late_plans"], loop.counts["expired_plans"]) == (1, 1)


# -- losses and recovery -----------------------------------------------------------------------------
def test_a_lost_measurement_is_recovered_after_the_resend_timeout():
    """Hand timing: measurement seq 1 of step 2 is dropped; timeout 2 steps, so nothing at
    step 3 and a 'recovery' measurement (seq 2, first resend) at step 2 + 2 = 4."""
    loop = started(plan(0, L=8, H=2), resend_timeout_steps=2)
    assert inputs(loop, range(1, 2)) == [1.0]
    loop.begin_step(2)
    meas = loop.measure(2, X)
    assert (meas.seq, meas.reason) == (1, "scheduled")
    loop.deliver_drop(2, answers=1, link="uplink", seq=1)
    loop.actuate(2)
    loop.begin_step(3)
    assert loop.measure(3, X) is None
    loop.actuate(3)
    loop.begin_step(4)
    again = loop.measure(4, X)
    assert (again.seq, again.reason, again.resend) == (2, "recovery", 1)
    kinds = [(e.t, e.kind, e.detail) for e in loop.take_events()]
    assert kinds == [(2, "loss", {"link": "uplink", "seq": 1, "answers": 1, "resend_at": 4}),
                     (4, "recovery", {"lost": 1, "resend": 1})]
    assert (loop.counts["losses_seen"], loop.counts["resends"], loop.counts["answers"]) == (1, 1, 2)


def test_a_lost_plan_is_recovered_and_the_resend_count_restarts_after_an_answer():
    """Hand timing (timeout 1): the plan answering step 2 is lost; the recovery at step 3
    (resend 1) is answered by a plan of start 3, offset 50 (u(3) = 50, u(4) = 51), whose due
    measurement at step 3 + H = 5 is a plain 'scheduled' one with resend 0."""
    loop = started(plan(0, L=8, H=2))
    inputs(loop, range(1, 2))
    loop.begin_step(2)
    meas = loop.measure(2, X)
    loop.deliver_drop(2, answers=meas.seq, link="downlink", seq=1)
    loop.actuate(2)
    loop.begin_step(3)
    again = loop.measure(3, X)
    assert (again.reason, again.resend) == ("recovery", 1)
    loop.deliver_plan(3, again.seq, plan(3, L=4, H=2, offset=50.0), vt_delivered=3.0)
    assert loop.actuate(3).u[0] == 50.0
    loop.begin_step(4)
    assert loop.measure(4, X) is None and loop.actuate(4).u[0] == 51.0
    loop.begin_step(5)
    due = loop.measure(5, X)
    assert (due.reason, due.resend, loop.counts["resends"]) == ("scheduled", 0, 1)


def test_an_answer_to_a_measurement_not_outstanding_is_counted_and_ignored():
    """Hand count: nothing is outstanding after the first answer, so a second plan answering
    seq 0 is 'unexpected' and the plan of step 0 stays (u(1) = input 1 = 1)."""
    loop = started(plan(0, L=4, H=4))
    loop.deliver_plan(1, 0, plan(0, L=4, H=4, offset=100.0), key="k")
    assert [(e.kind, e.detail) for e in loop.take_events()] == \
        [("unexpected", {"key": "k", "answers": 0, "outstanding": None})]
    assert loop.counts["unexpected"] == 1 and loop.counts["answers"] == 1
    assert inputs(loop, range(1, 2)) == [1.0]


def test_a_message_that_does_not_decode_is_counted_as_rejected():
    """Hand count: one rejection, one event naming the key and the error."""
    loop = PlantLoop(1)
    loop.reject(0, "ncs/r/rx/downlink/plan", "bad")
    assert loop.counts["rejected"] == 1
    assert loop.take_events()[0].detail == {"key": "ncs/r/rx/downlink/plan", "error": "bad"}


@pytest.mark.parametrize("timeout_ms, steps", [(None, 1), (10.0, 1), (25.0, 3), (1.0, 1), (30.0, 3)])
def test_the_resend_timeout_rounds_up_to_whole_periods_of_at_least_one(timeout_ms, steps):
    """Hand arithmetic with a 10 ms period: ceil(ms / 10), at least 1, one period by default."""
    net = {} if timeout_ms is None else {"resend_timeout_ms": timeout_ms}
    assert NetworkSettings.from_mapping(net).resend_timeout_steps(0.01) == steps


# -- the declared fallback ---------------------------------------------------------------------------
@pytest.mark.parametrize("rule, held", [("hold", [1.0, 1.0]), ("zero", [0.0, 0.0])])
def test_where_no_plan_covers_a_step_the_declared_fallback_applies_as_one_event(rule, held):
    """Hand reading: a plan of length 2 covers steps 0, 1 (inputs 0, 1); its measurement at
    step 2 is lost, so steps 2, 3 get the fallback: hold repeats u(1) = 1, zero gives 0; one
    stretch, one event, two fallback steps."""
    loop = started(plan(0, L=2, H=2), fallback=rule, resend_timeout_steps=5)
    assert inputs(loop, range(1, 2)) == [1.0]
    loop.begin_step(2)
    loop.deliver_drop(2, loop.measure(2, X).seq, "uplink", 1)
    got = [float(loop.actuate(2).u[0])] + inputs(loop, range(3, 4))
    assert got == held
    events = [e for e in loop.take_events() if e.kind == "fallback"]
    assert [(e.t, e.detail) for e in events] == [(2, {"rule": rule, "u": [held[0]]})]
    assert (loop.counts["fallback_steps"], loop.counts["fallback_events"]) == (2, 1)


def test_the_fallback_rule_holds_or_zeroes_and_refuses_others():
    """Hand values: hold of (1, -2) is (1, -2), zero is (0, 0)."""
    last = np.array([1.0, -2.0])
    assert fallback_input("hold", last).tolist() == [1.0, -2.0]
    assert fallback_input("zero", last).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="hold, zero"):
        fallback_input("last", last)
    with pytest.raises(ValueError, match="fallback"):
        PlantLoop(1, fallback="last")


# -- delay compensation ------------------------------------------------------------------------------
def test_the_due_measurement_comes_lead_steps_early_and_carries_the_inputs_ahead():
    """Hand schedule with H = 3, d = 2: due at step 3 - 2 = 1, carrying the inputs of steps 1
    and 2 of the plan (1, 2)."""
    loop = started(plan(0, L=5, H=3), lead=2)
    loop.begin_step(1)
    meas = loop.measure(1, X)
    assert meas.reason == "scheduled" and meas.u_ahead.tolist() == [[1.0], [2.0]]


@pytest.mark.parametrize("rule, ahead", [("hold", [[1.0], [1.0]]), ("zero", [[1.0], [0.0]])])
def test_inputs_ahead_past_the_plan_are_the_declared_fallback(rule, ahead):
    """Hand reading: a plan of length 2 covers steps 0, 1; at step 1 with d = 2 the inputs
    ahead are u(1) = 1 and, for step 2, the fallback (hold: 1, zero: 0)."""
    loop = started(plan(0, L=2, H=2), lead=2, fallback=rule)
    loop.begin_step(1)
    assert loop.measure(1, X).u_ahead.tolist() == ahead


def test_no_measurement_is_sent_while_an_answer_waits_for_its_start_step():
    """Hand schedule (d = 2, H = 1: due every step): the answer to step 1 starts at 3 and is
    in at once; at step 2 it waits, so nothing is sent although the old plan asks; at step 3
    it takes force (input 100) and the loop measures again."""
    loop = started(plan(0, L=6, H=1), lead=2)
    loop.begin_step(1)
    meas = loop.measure(1, X)
    loop.deliver_plan(1, meas.seq, plan(3, L=4, H=1, offset=100.0), vt_delivered=1.0)
    assert loop.actuate(1).u[0] == 1.0 and loop.buffer.waiting
    loop.begin_step(2)
    assert loop.measure(2, X) is None and loop.actuate(2).u[0] == 2.0
    loop.begin_step(3)
    assert loop.measure(3, X).reason == "scheduled" and loop.actuate(3).u[0] == 100.0
    assert loop.counts["late_plans"] == 0


def test_at_start_up_the_first_answer_applies_from_step_zero_whatever_its_delay():
    """Hand timing: delivered at vt 0.7 the plan would take force at step 1 (as it does with
    d = 0: step 0 falls back); with d = 1 the loop is closed before the plant moves: u(0) = 5."""
    for lead, source in ((1, "plan"), (0, "fallback")):
        loop = PlantLoop(1, lead=lead)
        loop.begin_step(0)
        meas = loop.measure(0, X)
        assert loop.starting_up == bool(lead)
        loop.deliver_plan(0, meas.seq, plan(0, L=3, H=3, offset=5.0), vt_delivered=0.7)
        assert loop.actuate(0).source == source


def test_at_start_up_a_lost_first_measurement_is_resent_at_once():
    """Hand count (d = 1): seq 0 lost at step 0, so seq 1 'recovery' (resend 1) at step 0 too;
    with d = 0 the loss waits for the timeout (nothing more at step 0)."""
    loop = PlantLoop(1, lead=1, resend_timeout_steps=3)
    loop.begin_step(0)
    loop.deliver_drop(0, loop.measure(0, X).seq, "uplink", 0)
    again = loop.measure_again(0, X)
    assert (again.seq, again.t, again.reason, again.resend, again.u_ahead.shape) == (1, 0, "recovery", 1, (0, 1))
    plain = PlantLoop(1, resend_timeout_steps=3)
    plain.begin_step(0)
    plain.deliver_drop(0, plain.measure(0, X).seq, "uplink", 0)
    assert plain.measure_again(0, X) is None
