"""The plant's plan buffer: which input applies, and when the sensor must send."""

from __future__ import annotations

import numpy as np
import pytest

from controller.interpolation import InterpolationMPC
from controller.plan import Plan
from plant.plan_buffer import PlanBuffer


def scheduled(t: int, L: int, H: int) -> Plan:
    return Plan(t=t, inputs=np.arange(L, dtype=float)[:, None], nominal=np.zeros((L + 1, 1)),
                kind="scheduled", sample_after=H)


def test_no_plan_means_initial_measurement_and_no_input():
    b = PlanBuffer()
    assert b.trigger_reason(0, np.zeros(1)) == "initial" and b.input_at(0) is None


def test_scheduled_plan_asks_at_h_but_covers_its_whole_length():
    b = PlanBuffer()
    b.install(scheduled(10, L=5, H=2))
    assert b.trigger_reason(11, np.zeros(1)) is None
    assert b.trigger_reason(12, np.zeros(1)) == "scheduled"
    # a late answer: the prediction past H is still applied, from where it should be
    assert b.input_at(13)[0] == 3.0 and b.input_at(15) is None


def test_plan_rejects_inconsistent_shapes():
    with pytest.raises(ValueError, match="sample_after"):
        scheduled(0, L=3, H=4)
    with pytest.raises(ValueError, match="nominal"):
        Plan(t=0, inputs=np.zeros((2, 1)), nominal=np.zeros((2, 1)))


def test_event_plan_triggers_on_threshold_and_when_exhausted(ch2_design, ch2_scenario):
    plan = InterpolationMPC(ch2_design).step(0, ch2_scenario.x0).plan
    b = PlanBuffer()
    b.install(plan)
    assert b.trigger_reason(1, plan.nominal[1]) is None          # zero deviation: inside
    assert b.trigger_reason(1, plan.nominal[1] + 10.0) == "threshold"
    assert b.trigger_reason(plan.horizon, plan.nominal[plan.horizon]) == "exhausted"


def test_periodic_plan_samples_every_step_and_carries_its_prediction(ch2_design, ch2_scenario):
    plan = InterpolationMPC(ch2_design, "periodic").step(0, ch2_scenario.x0).plan
    assert plan.horizon == 1 and plan.length == ch2_design.N


def test_infeasible_state_gets_a_fallback_plan_with_inputs_inside_u(ch2_design):
    x = np.array([-23.0, 12.9])  # outside X: what a lost first input does to x(0) = [-30, 10]
    plan = InterpolationMPC(ch2_design).step(1, x).plan
    assert plan.status == "fallback" and plan.horizon == 1
    assert "least-violating" in plan.note
    assert np.all(ch2_design.U.contains(plan.inputs))
    # the fallback pushes x2 back towards X (x2+ = 1.3 x2 + u): the first input is negative
    assert plan.inputs[0, 0] < 0


def test_event_plan_decoded_from_lambda_and_tables_triggers_as_the_controllers(ch2_design, ch2_scenario):
    """The plant's plan (λ* on the wire, the sets rebuilt from the design message's tables)
    says exactly what the controller's plan says, at every step and deviation tried."""
    from network import messages as wire

    plan = InterpolationMPC(ch2_design).step(0, ch2_scenario.x0).plan
    tables = wire.tables_from_design(wire.decode("design", wire.encode(wire.design_message("c", ch2_design.trigger))))
    body = wire.decode("plan", wire.encode(wire.plan_message(0, 0, 0.0, plan)), 2, 1)["plan"]
    theirs = wire.plan_from_wire(body, 2, 1, tables)
    ours, plant = PlanBuffer(), PlanBuffer()
    ours.install(plan)
    plant.install(theirs)
    rng = np.random.default_rng(4)
    for t in range(1, plan.horizon + 1):
        for e in rng.normal(scale=0.5, size=(50, 2)):
            x = plan.nominal[t] + e
            assert plant.trigger_reason(t, x) == ours.trigger_reason(t, x)


def test_a_generator_route_event_plan_triggers_like_the_facet_route(ch2_design, ch2_scenario):
    from controller.trigger_sets import ROUTE_GENERATORS, trigger_tables

    d = ch2_design
    plan = InterpolationMPC(d).step(0, ch2_scenario.x0).plan
    gen = Plan(t=0, inputs=plan.inputs, nominal=plan.nominal, kind="event", lam=plan.lam,
               trigger=trigger_tables(d.A, d.Phi_p, d.Wset, d.N, route=ROUTE_GENERATORS))
    rng = np.random.default_rng(5)
    for i in range(1, plan.horizon):
        for e in rng.normal(scale=0.3, size=(40, 2)):
            assert gen.deviation_inside(i, e) == plan.deviation_inside(i, e)
