"""Tube-based self-triggered baseline (Brunner et al. 2016, reconstructed, SPEC)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.settings import MinMaxSettings
from controller.scenario import builtin
from controller.registry import build_controller
from controller.tube_self import TubeSelfTriggeredMPC
from plant.simulation import simulate
from recordings.metrics import summarize


@pytest.fixture(scope="module")
def pair():
    mm = build_controller(builtin("ch3-self"))
    tube = TubeSelfTriggeredMPC(mm.A, mm.B, mm.Q, mm.R, mm.X, mm.U, mm.V, mm.N, mm.K, mm.P, mm.sigma,
                                mm.Xf, MinMaxSettings(beta=5.0, worst_case=False))
    return mm, tube


def test_plumbing_tube_and_min_max_are_built_on_the_same_constraint_tables(pair):
    """Plumbing, not an oracle: both classes build their tables with the same constructor.
    The tables themselves are checked by brute force in tests/test_minmax.py and the tube's
    region from its own definition in tests/test_tube_baseline_oracle.py."""
    mm, tube = pair
    for H in range(1, mm.N + 1):
        np.testing.assert_allclose(tube.tables[H].bc, mm.tables[H].bc)
        np.testing.assert_allclose(tube.tables[H].Ac, mm.tables[H].Ac)


def test_plumbing_feasible_sets_of_min_max_and_tube_coincide_for_the_same_k_and_xf(pair):
    """Plumbing (same tables, so the same sets; SPEC records that they coincide): the oracle of
    the tube's region is tests/test_tube_baseline_oracle.py."""
    mm, tube = pair
    for H in (1, 3, 5):
        a, b = mm.feasible_set(H, directions=90), tube.feasible_set(H, directions=90)
        assert a.volume() == pytest.approx(b.volume(), rel=1e-9)


def test_tube_nominal_value_ignores_the_disturbance_and_samples_at_the_longest_h(pair):
    _, tube = pair
    scn = builtin("ch3-tube-self")
    r = summarize(scn, simulate(scn, seed=0, steps=100, controller=tube), 0)
    assert set(r["H"]) == {5}
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0


def test_tube_sampling_rule_is_a_parameter(pair):
    mm, _ = pair
    t = TubeSelfTriggeredMPC(mm.A, mm.B, mm.Q, mm.R, mm.X, mm.U, mm.V, mm.N, mm.K, mm.P, mm.sigma, mm.Xf,
                             MinMaxSettings(beta=5.0, h_rule="threshold"))
    assert t.settings.h_rule == "threshold" and not t.settings.worst_case
    dec = t.step(0, np.array([-10.0, 4.0]))
    vals = dec.extra["values"]
    assert vals[dec.plan.horizon] <= vals[1] + 1e-9


def test_mayne_type_tube_region_is_strictly_smaller_and_inside_the_tightening_one(pair):
    from recordings.report_ch3 import mayne_feasible_set, mayne_tube

    mm, _ = pair
    Z = mayne_tube(mm)
    AK = mm.A + mm.B @ mm.K
    for v in mm.V.vertices():  # Z is RPI for e+ = A_K e + v
        assert np.all(Z.to_polytope().contains(Z.vertices() @ AK.T + v, tol=1e-9))
    for H in (1, 3):
        big, small = mm.feasible_set(H, directions=90), mayne_feasible_set(mm, H, Z, directions=90)
        assert small.volume() < big.volume()
        assert np.all(big.contains(small.vertices(), tol=1e-6))
