"""Chen–Allgöwer plant and the scenario-based nonlinear self-triggered min-max MPC (ours)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.chen_allgower import MU_STREAM, chen_allgower_step
from controller.registry import build_controller
from controller.scenario import builtin
from plant.chen_allgower import ChenAllgowerPlant, chen_allgower_scenario
from plant.simulation import make_plant, simulate
from recordings.metrics import summarize


@pytest.fixture(scope="module")
def ctrl():
    return build_controller(builtin("ch3-nonlinear-self"))


def test_plant_step_is_the_euler_discretisation():
    x, u, mu, T = np.array([0.3, -0.2]), 1.5, 0.47, 0.2
    x1, x2 = x
    expected = x + T * np.array([x2 + u * (mu + (1 - mu) * x1), x1 + u * (mu - 4 * (1 - mu) * x2)])
    np.testing.assert_allclose(chen_allgower_step(x, u, mu, T), expected)


def test_mu_sequence_is_reproducible_from_the_seed_and_independent_of_the_inputs():
    a = ChenAllgowerPlant(np.zeros(2), T=0.2, mu_lo=0.45, mu_hi=0.55, mu_law="uniform", seed=4)
    b = ChenAllgowerPlant(np.zeros(2), T=0.2, mu_lo=0.45, mu_hi=0.55, mu_law="uniform", seed=4)
    for t in range(20):
        a.step(np.array([0.1 * t]), np.zeros(2))
        b.step(np.array([-1.0]), np.zeros(2))
    assert a.mu_history == b.mu_history
    assert all(0.45 <= m <= 0.55 for m in a.mu_history)
    c = ChenAllgowerPlant(np.zeros(2), T=0.2, mu_lo=0.45, mu_hi=0.55, mu_law="uniform", seed=5)
    c.step(np.zeros(1), np.zeros(2))
    assert c.mu_history[0] != a.mu_history[0]


def test_vertex_law_draws_only_the_interval_ends():
    p = ChenAllgowerPlant(np.zeros(2), T=0.2, mu_lo=0.45, mu_hi=0.55, mu_law="vertices", seed=1)
    for _ in range(30):
        p.step(np.zeros(1), np.zeros(2))
    assert set(p.mu_history) == {0.45, 0.55}


def test_simulation_reseeds_mu_with_the_run_seed():
    """Route: the mu stream of a seed drawn with numpy's generator directly (module docstring of
    plant/chen_allgower.py: one uniform per step from SeedSequence([seed, MU_STREAM]))."""
    scn = builtin("ch3-nonlinear-periodic")
    lo, hi = 0.5 - 0.05, 0.5 + 0.05
    for seed in (0, 3):
        plant = make_plant(scn, seed)
        assert isinstance(plant, ChenAllgowerPlant)
        for _ in range(20):
            plant.step(np.zeros(1), np.zeros(2))
        rng = np.random.default_rng(np.random.SeedSequence([seed, MU_STREAM]))
        np.testing.assert_allclose(plant.mu_history, lo + rng.uniform(size=20) * (hi - lo), rtol=0, atol=1e-15)
    assert scn.plant == "chen-allgower" and scn.to_dict()["plant"] == "chen-allgower"


def test_rollout_sensitivities_match_finite_differences(ctrl):
    rng = np.random.default_rng(0)
    x = np.array([-0.2, 0.15])
    c = rng.normal(scale=0.3, size=ctrl.N)
    for H in (1, 3):
        xs, us, dxs, dus = ctrl.rollout(x, c, H, ctrl.scen_mu, ctrl.scen_v)
        for i in range(ctrl.N):
            e = np.zeros(ctrl.N)
            e[i] = 1e-6
            xp, up, _, _ = ctrl.rollout(x, c + e, H, ctrl.scen_mu, ctrl.scen_v)
            np.testing.assert_allclose((xp - xs) / 1e-6, dxs[..., i], atol=1e-4)
            np.testing.assert_allclose((up - us) / 1e-6, dus[..., i], atol=1e-4)


def test_terminal_set_is_invariant_for_the_nonlinear_map_on_samples(ctrl):
    rng = np.random.default_rng(1)
    Vf = ctrl.Xf.vertices()
    pts = np.vstack([Vf, rng.uniform(Vf.min(0), Vf.max(0), size=(200, 2))])
    pts = pts[ctrl.Xf.contains(pts)]
    for x in pts:
        u = float(np.clip(ctrl.K @ x, -2, 2)[0])
        for mu in (ctrl.mu_lo, ctrl.mu_hi):
            for v in ctrl.V.vertices():
                assert ctrl.Xf.contains(chen_allgower_step(x, u, mu, ctrl.T) + v, tol=1e-9)


@pytest.mark.parametrize("mu_law,dist", [("uniform", "uniform"), ("vertices", "vertices")])
def test_periodic_closed_loop_satisfies_constraints_under_random_and_extreme_uncertainty(mu_law, dist):
    scn = chen_allgower_scenario("ch3-nonlinear-periodic", beta=1.0, mu_law=mu_law).replace(disturbance=dist)
    r = summarize(scn, simulate(scn, seed=0, steps=40), 0)
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0


def test_self_triggered_closed_loop_satisfies_constraints_and_samples_less_in_the_transient():
    scn = chen_allgower_scenario("ch3-nonlinear-self", mu_law="vertices").replace(disturbance="vertices")
    r = summarize(scn, simulate(scn, seed=1, steps=30), 1)
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0
    assert r["solves"] < 30 and max(r["H"]) > 1
    print(f"nonlinear self-triggered: solves {r['solves']} in 30 steps, H = {r['H']}")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3])
def test_self_triggered_closed_loop_over_seeds_and_initial_states(seed):
    rng = np.random.default_rng(seed)
    for law in ("uniform", "vertices"):
        x0 = rng.uniform([-0.4, -0.3], [0.4, 0.3])
        scn = chen_allgower_scenario("ch3-nonlinear-self", mu_law=law).replace(disturbance=law, x0=x0)
        r = summarize(scn, simulate(scn, seed=seed, steps=60), seed)
        assert r["constraint_violations"] == 0, x0
