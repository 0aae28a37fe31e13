"""Chapter 3 past the thesis' 2-D example: n = 3, 4 and long horizons (issue 10, item 5).

The exact worst case is never materialised above ``MinMaxSettings.enumerate_up_to`` sequences
(branch and bound, :mod:`controller.minmax_worst`); its size is estimated at design time and
refused over ``options.max_vertex_sequences`` with exit 2 and one line; ``options.worst_case =
"bound"`` keeps the online problem a small QP for any n and N; ``ncs design`` works for any n.
Scenario files are written by the tests (a triple and a quadruple integrator, dt = 0.1).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.minmax import SelfTriggeredMinMaxMPC
from controller.minmax_qp import nominal_cost
from controller.polytope import Polytope
from controller.settings import MinMaxSettings
from network.bench.minmax import chain_integrator as chain
from network.cli import main


def write_scenario(path, n: int, N: int, x0, **options) -> str:
    A, B = chain(n)
    opts = "".join(f"{k} = {json.dumps(v)}\n" for k, v in options.items())
    path.write_text(
        f'name = "chain{n}"\ncontroller = "ch3-self"\n'
        f"A = {json.dumps(A.tolist())}\nB = {json.dumps(B.tolist())}\n"
        f"X = {{ lower = {[-5] * n}, upper = {[5] * n} }}\nU = {{ lower = [-2], upper = [2] }}\n"
        f"W = {{ lower = {[-0.01] * n}, upper = {[0.01] * n} }}\n"
        f"N = {N}\nx0 = {json.dumps(list(x0))}\nsteps = 50\n[options]\n{opts}")
    return str(path)


def design_json(capsys, path) -> dict:
    assert main(["design", "--json", path]) == 0
    return json.loads(capsys.readouterr().out)


def test_design_works_for_a_triple_integrator(tmp_path, capsys):
    r = design_json(capsys, write_scenario(tmp_path / "t.toml", 3, 5, [1.0, -0.5, 0.2]))
    assert r["n"] == 3 and r["region_of_attraction_areas"] is None and "n = 2 only" in r["not_defined"]
    assert r["worst_case"] == "branch and bound" and r["vertex_sequences"] == 8 ** 5
    assert r["x0_feasible_horizons"] == [1, 2, 3, 4, 5] and r["xf_facets_count"] > 0


@pytest.mark.slow
@pytest.mark.inprocess
def test_design_works_for_a_quadruple_integrator_with_the_bound(tmp_path, capsys):
    path = write_scenario(tmp_path / "q.toml", 4, 5, [0.5, -0.2, 0.1, 0.0], worst_case="bound")
    r = design_json(capsys, path)
    assert r["n"] == 4 and r["worst_case"] == "bound (S-procedure)" and r["x0_feasible_horizons"]
    assert len(r["P"]) == 4 and r["region_of_attraction_areas"] is None


def test_the_reported_region_follows_the_configured_horizons(tmp_path, capsys):
    path = tmp_path / "h.toml"
    path.write_text('base = "ch3-self"\n[options]\nhorizons = [2, 4]\n')
    r = design_json(capsys, str(path))
    areas = r["region_of_attraction_areas"]
    assert areas["horizons"] == [2, 4] and set(areas["minmax_per_H"]) == {"2", "4"}
    assert areas["minmax_periodic"] is None


def test_a_size_estimate_over_the_limit_is_refused_with_exit_2_and_one_line(tmp_path, capsys):
    path = write_scenario(tmp_path / "big.toml", 4, 10, [0.5, -0.2, 0.1, 0.0])
    t0 = time.perf_counter()
    assert main(["design", path]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "options.max_vertex_sequences" in err and "16^10" in err and "1048576" in err
    assert time.perf_counter() - t0 < 30  # refused before any table is built


def test_the_limit_is_configurable(tmp_path, capsys):
    path = write_scenario(tmp_path / "lim.toml", 2, 5, [0.5, -0.2], max_vertex_sequences=100)
    assert main(["design", path]) == 2
    assert "4^5 = 1.02e+03" in capsys.readouterr().err
    with pytest.raises(ScenarioError, match="max_vertex_sequences"):
        MinMaxSettings(max_vertex_sequences=-1)


def test_x0_outside_the_feasible_region_is_refused_at_design_time(tmp_path, capsys):
    path = tmp_path / "x0.toml"
    path.write_text('base = "ch3-self"\nx0 = [29.9, 9.9]\n')
    assert main(["design", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "x0" in err and "outside the feasible region" in err


def _chain_ctrl(n: int, N: int, method: str, **kw) -> SelfTriggeredMinMaxMPC:
    A, B = chain(n)
    return SelfTriggeredMinMaxMPC.from_data(
        A, B, np.eye(n), np.eye(1), Polytope.box([-5] * n, [5] * n), Polytope.box([-2], [2]),
        Polytope.box([-0.01] * n, [0.01] * n), N,
        settings=MinMaxSettings(beta=5.0, horizons=tuple(range(1, N + 1)), worst_case_method=method, **kw))


def test_bound_gap_to_the_exact_worst_case_in_3d_is_reported(capsys):
    ex, bd = _chain_ctrl(3, 5, "exact"), _chain_ctrl(3, 5, "bound")
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(10):
        x = rng.uniform(-1, 1, 3)
        for H in (1, 3, 5):
            c = rng.normal(scale=0.3, size=5)
            nom = nominal_cost(ex.tables[H], x, c)
            exact = nom + ex.oracles[H].maximise(c, x)[0]
            bound = nom + bd.oracles[H].maximise(c, x)[0]
            assert bound >= exact - 1e-9 * abs(exact)
            gaps.append((bound - exact) / exact)
    with capsys.disabled():
        print(f"\n  bound vs exact (n=3, N=5, box V): relative gap median {np.median(gaps):.2e}, max {max(gaps):.2e}")


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_decision_at_n4_n10_completes_with_the_bound(capsys):
    t0 = time.perf_counter()
    ctrl = _chain_ctrl(4, 10, "bound")
    build = time.perf_counter() - t0
    times = []
    for x in (np.array([0.5, -0.2, 0.1, 0.0]), np.array([-1.0, 0.3, 0.0, 0.1])):
        t0 = time.perf_counter()
        dec = ctrl.step(0, x)
        times.append(time.perf_counter() - t0)
        assert dec.plan.status == "optimal"
    with capsys.disabled():
        print(f"\n  n=4, N=10, bound: design {build:.1f} s, decision (H = 1..10) {1e3 * np.median(times):.1f} ms")
    with pytest.raises(ScenarioError, match="16\\^10"):
        _chain_ctrl(4, 10, "exact")


def test_branch_and_bound_gives_the_built_in_closed_loop_of_the_tabulated_route():
    from controller.registry import build_controller
    from controller.scenario import builtin
    from plant.simulation import simulate

    scn = builtin("ch3-self")
    tab = build_controller(scn)
    bb = SelfTriggeredMinMaxMPC(tab.A, tab.B, tab.Q, tab.R, tab.X, tab.U, tab.V, tab.N, tab.K, tab.P, tab.sigma,
                                tab.Xf, MinMaxSettings(beta=scn.opts.settings.beta, enumerate_up_to=0))
    assert tab.worst_case_route == "enumerated" and bb.worst_case_route == "branch and bound"
    a = simulate(scn, seed=0, steps=150, controller=tab)
    b = simulate(scn, seed=0, steps=150, controller=bb)
    assert list(a.trigger_times) == list(b.trigger_times)  # the same H* at every sampling instant
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)


@pytest.mark.parametrize("body, words", [
    ('A = [[1.1, 0.0], [0.0, 1.3]]\nB = [[1.0], [0.0]]\n', ["not stabilisable", "1.3", "rank"]),
    ('[options]\nK = [[0.1, 0.1]]\n', ["options.K", "does not stabilise", "1.646"]),
    ('W = { lower = [-3, -3], upper = [3, 3] }\n', ["X_f", "empty", "[3.0, 3.0]"]),
])
def test_bad_ch3_input_exits_2_with_one_line_naming_cause_and_number(tmp_path, capsys, body, words):
    path = tmp_path / "bad.toml"
    path.write_text('base = "ch3-self"\n' + body)
    assert main(["design", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    for w in words:
        assert w in err
