"""Chapter 3 closed loops (linear example, ours): constraints, ISpS decrease, sampling."""

from __future__ import annotations

import numpy as np
import pytest

from controller.minmax import MinMaxSettings, SelfTriggeredMinMaxMPC
from controller.scenario import builtin
from controller.registry import build_controller
from plant.simulation import simulate
from recordings.metrics import summarize


@pytest.fixture(scope="module")
def design() -> SelfTriggeredMinMaxMPC:
    return build_controller(builtin("ch3-self"))


def _like(design: SelfTriggeredMinMaxMPC, **settings) -> SelfTriggeredMinMaxMPC:
    d = design
    return SelfTriggeredMinMaxMPC(d.A, d.B, d.Q, d.R, d.X, d.U, d.V, d.N, d.K, d.P, d.sigma, d.Xf,
                                  MinMaxSettings(**settings))


@pytest.mark.parametrize("name", ["ch3-self", "ch3-periodic", "ch3-tube-self"])
@pytest.mark.parametrize("law", ["uniform", "vertices"])
def test_closed_loop_has_no_violations_and_no_infeasible_solves(name, law):
    scn = builtin(name).replace(disturbance=law)
    ctrl = build_controller(scn)
    for seed in (0, 1):
        traj = simulate(scn, seed=seed, steps=150, controller=ctrl)
        r = summarize(scn, traj, seed)
        assert r["constraint_violations"] == 0
        assert r["infeasible_solves"] == 0


def test_closed_loop_from_the_corner_of_x_is_feasible_with_short_h(design):
    # SPEC: x(0) = [-30, 10] is feasible only for short H with the LQR gain.
    scn = builtin("ch3-self").replace(x0=np.array([-30.0, 10.0]), disturbance="vertices")
    sols = design.solve_all(scn.x0)
    assert [s.feasible for s in sols] == [True, True, False, False, False]
    traj = simulate(scn, seed=3, steps=100, controller=_like(design, beta=5.0))
    r = summarize(scn, traj, 3)
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0


@pytest.mark.parametrize("beta", [1.0, 5.0, 20.0])
def test_optimal_value_decreases_along_triggering_instants_up_to_the_disturbance_term(design, beta):
    """ISpS at the triggering instants, measured: with the shifted candidate,
    V(t_{k+1}) <= V(t_k) - (1/beta) sum_{j<H*} L(x, u) + H* sigma max|v|^2."""
    scn = builtin("ch3-self").replace(disturbance="vertices")
    ctrl = _like(design, beta=beta)
    traj = simulate(scn, seed=2, steps=120, controller=ctrl)
    vmax2 = float(max(v @ v for v in design.V.vertices()))
    plans = traj.plans
    margins = []
    for p, q in zip(plans, plans[1:]):
        H = q.t - p.t
        assert H == p.horizon
        L = sum(traj.x[t] @ scn.Q @ traj.x[t] + traj.u[t] @ scn.R @ traj.u[t] for t in range(p.t, q.t))
        bound = p.cost - L / beta + H * design.sigma * vmax2
        margins.append(bound - q.cost)
        assert q.cost <= bound + 1e-6 * max(1.0, abs(bound))
    # the transient decreases strictly (far from the origin the disturbance term is negligible)
    assert plans[1].cost < plans[0].cost and plans[2].cost < plans[1].cost
    print(f"beta={beta}: min slack of the ISpS bound {min(margins):.4f}, V(0)={plans[0].cost:.2f}, "
          f"V(end)={plans[-1].cost:.3f}")


def test_self_triggered_never_samples_more_often_than_periodic_and_less_in_the_transient(design):
    scn = builtin("ch3-self")
    self_trig, periodic = _like(design, beta=5.0), _like(design, beta=1.0, horizons=(1,))
    for seed in (0, 1, 2):
        a = summarize(scn, simulate(scn, seed=seed, steps=200, controller=self_trig), seed)
        b = summarize(scn, simulate(scn, seed=seed, steps=200, controller=periodic), seed)
        assert a["solves"] <= b["solves"]
        assert a["avg_sampling_period"] >= b["avg_sampling_period"] == 1.0
        # where it samples less: the transient from [-10, 4]
        assert a["triggers_first_30"] < b["triggers_first_30"]
        print(f"seed {seed}: self-triggered solves {a['solves']} vs periodic {b['solves']}, "
              f"first 30 steps {a['triggers_first_30']} vs {b['triggers_first_30']}, H[:6]={a['H'][:6]}")


@pytest.mark.parametrize("beta", [2.0, 5.0, 50.0])
def test_near_the_origin_under_additive_disturbance_the_scheme_picks_h1(design, beta):
    """SPEC's finding, measured: the pure-disturbance part of the worst case grows with H
    (open loop propagates the error through A, not A + BK) and dominates the relaxation."""
    scn = builtin("ch3-self").replace(x0=np.array([0.3, -0.2]))
    traj = simulate(scn, seed=0, steps=100, controller=_like(design, beta=beta))
    r = summarize(scn, traj, 0)
    assert set(r["H"]) == {1}
    sols = design.solve_all(np.zeros(2))
    vals = [s.value for s in sols]
    assert all(a < b for a, b in zip(vals, vals[1:]))  # at the origin V_H grows with H


def test_self_triggered_plan_is_applied_open_loop_until_the_next_sampling_instant(design):
    scn = builtin("ch3-self")
    traj = simulate(scn, seed=0, steps=40, controller=_like(design, beta=5.0))
    for p, q in zip(traj.plans, traj.plans[1:]):
        assert q.t == p.t + p.horizon
        np.testing.assert_allclose(traj.u[p.t:q.t], p.inputs[:p.horizon])


def test_excess_rule_variant_samples_less_near_the_origin_and_keeps_constraints(design):
    """Ours: H* by value_H(x) - value_H(0) discounts the pure-disturbance level of each H."""
    scn = builtin("ch3-self").replace(x0=np.array([0.3, -0.2]), disturbance="vertices")
    r = summarize(scn, simulate(scn, seed=0, steps=100, controller=_like(design, beta=5.0, h_rule="excess")), 0)
    # measured: 5.0 (H* = N = 5 at every decision) on seeds 0-5 and in docs/chapter3.md's
    # table (5.0000 +- 0.0000 at beta = 5): the rule takes the longest horizon near the origin
    assert r["avg_sampling_period"] == 5.0
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0
