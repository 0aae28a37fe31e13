"""Chapter 2 closed loops: constraints hold, the event trigger saves samples, runs are reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from controller.interpolation import InterpolationMPC
from plant.simulation import simulate
from recordings.metrics import summarize


@pytest.mark.parametrize("law", ["uniform", "vertices"])
@pytest.mark.parametrize("mode", ["event", "periodic"])
def test_no_constraint_violation_over_seeds(ch2_scenario, ch2_design, law, mode):
    scn = ch2_scenario.replace(controller=mode, disturbance=law, steps=300)
    ctrl = InterpolationMPC(ch2_design, mode)
    for seed in range(5):
        s = summarize(scn, simulate(scn, seed=seed, controller=ctrl), seed, ctrl)
        assert s["constraint_violations"] == 0
        assert s["infeasible_solves"] == 0


def test_event_trigger_samples_less_than_periodic_on_the_same_disturbance(ch2_scenario, ch2_design):
    ev = InterpolationMPC(ch2_design, "event")
    s = summarize(ch2_scenario, simulate(ch2_scenario, seed=0, controller=ev), 0, ev)
    # README Table 2.1: over seeds 0-9 (1000 steps) the average period spans [1.2255, 1.3004];
    # a change that moves seed 0 out of that spread changed the trigger rule, not the noise
    assert 1.2255 <= s["avg_sampling_period"] <= 1.3004
    assert s["trigger_times"][0] == 0 and s["solves"] == len(s["trigger_times"])
    # at most N steps between triggers (T_N = empty set)
    assert max(s["inter_event_times"]) <= ch2_design.N


def test_same_seed_same_trigger_instants(ch2_scenario, ch2_design):
    ctrl = InterpolationMPC(ch2_design, "event")
    a = simulate(ch2_scenario, seed=4, steps=200, controller=ctrl)
    b = simulate(ch2_scenario, seed=4, steps=200, controller=InterpolationMPC(ch2_design, "event"))
    assert a.trigger_times == b.trigger_times
    assert np.array_equal(a.x, b.x)


def test_first_solve_reports_lambda_and_the_terminal_reading(ch2_scenario, ch2_design):
    ctrl = InterpolationMPC(ch2_design, "event")
    s = summarize(ch2_scenario, simulate(ch2_scenario, seed=0, steps=30, controller=ctrl), 0, ctrl)
    assert s["terminal_reading"] == "x-block"
    assert 0 <= s["lambda_first"][0] <= 1
