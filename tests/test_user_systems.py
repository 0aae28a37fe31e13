"""A user's own linear system: the six scenario files of tests/systems, E and flat W, bad input.

Expected values come by routes other than the code's: invariance of Z_f by random samples of
Z_f pushed through the augmented dynamics with corner disturbances (the design uses the
Kolmanovsky-Gilbert LP recursion); constraints by checking the simulated trajectory against
X and U directly; the disturbance stream against numpy's generator called by hand; the
average period of the flat-W trigger measured on the closed loop.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.errors import DesignInputError, ScenarioError
from controller.interpolation import InterpolationMPC
from controller.interpolation_design import design
from controller.polytope import Polytope, Zonotope, cartesian_power
from controller.scenario import THESIS_CH2, load_scenario, scenario_from_mapping
from network.cli import main
from network.design_cache import cached_design
from plant.simulation import disturbance_sequence, simulate

SYSTEMS = Path(__file__).resolve().parent / "systems"
FAST = ["double-integrator", "triple-integrator", "two-carts", "stable-2d"]
SLOW = ["cart-pole", "mass-chain"]


def _closed_loop_ok(name: str, steps: int = 120) -> None:
    """The closed loop stays in X and U and regulates. The design comes through the design
    cache (``network.design_cache``; each pytest process has its own, empty at its start), so
    in one process the mass chain's 13 s design is made once for this test and the
    co-simulation's."""
    scn = load_scenario(str(SYSTEMS / f"{name}.toml")).replace(steps=steps)
    ctrl = InterpolationMPC.from_scenario(scn, design=cached_design(scn)[0])
    tr = simulate(scn, controller=ctrl)
    assert tr.fallback_steps == 0, "no infeasible solve"
    assert np.all(scn.X.contains(tr.x[:steps], tol=1e-7)), "x(t) in X"
    assert np.all(scn.U.contains(tr.u, tol=1e-7)), "u(t) in U"
    Jp = np.mean(np.einsum("ti,ij,tj->t", tr.x[:steps], scn.Q, tr.x[:steps])
                 + np.einsum("ti,ij,tj->t", tr.u, scn.R, tr.u))
    assert np.isfinite(Jp)
    assert np.linalg.norm(tr.x[steps]) < np.linalg.norm(scn.x0), "the state is regulated"


@pytest.mark.parametrize("name", FAST)
def test_user_system_designs_and_simulates_within_constraints(name):
    _closed_loop_ok(name)


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("name", SLOW)
def test_large_user_system_designs_and_simulates_within_constraints(name):
    _closed_loop_ok(name, steps=60)


def _samples_in(P: Polytope, k: int, rng: np.random.Generator) -> np.ndarray:
    """Points of P by rejection from its bounding box (the box by support LPs)."""
    n = P.dim
    hi = np.asarray(P.support(np.eye(n)))
    lo = -np.asarray(P.support(-np.eye(n)))
    out = []
    while sum(len(o) for o in out) < k:
        Z = rng.uniform(lo, hi, size=(20000, n))
        out.append(Z[P.contains(Z)])
    return np.vstack(out)[:k]


@pytest.mark.parametrize("name", ["double-integrator", "triple-integrator", "stable-2d"])
def test_terminal_set_is_robustly_invariant_on_samples(name):
    d = design(load_scenario(str(SYSTEMS / f"{name}.toml")))
    rng = np.random.default_rng(1)
    Z = _samples_in(d.Zf, 400, rng)
    D = cartesian_power(d.Wset, d.v + 1)
    # corners of the disturbance generators: the extreme points of D
    T = rng.choice([-1.0, 1.0], size=(len(Z), D.G.shape[1]))
    Znext = Z @ d.Phi.T + D.c + T @ D.G.T
    assert np.all(d.Zf.contains(Znext, tol=1e-7))
    # and the constraints: x in X, K_0 x + sum (K_p - K_0) x_p in U
    n = d.n
    assert np.all(d.X.contains(Z[:, :n], tol=1e-7))
    KK = np.hstack([d.K[0]] + [d.K[p] - d.K[0] for p in range(1, d.v + 1)])
    assert np.all(d.U.contains(Z @ KK.T, tol=1e-7))


def test_the_builtin_disturbance_stream_is_unchanged():
    # numpy's generator called by hand: one uniform draw per step on the box W
    scn = load_scenario("ch2-event")
    rng = np.random.default_rng(3)
    expected = np.array([rng.uniform([-0.2, -0.2], [0.2, 0.2]) for _ in range(50)])
    assert np.array_equal(disturbance_sequence(scn, 3, 50), expected)


def test_E_maps_the_disturbance_into_the_state():
    scn = load_scenario(str(SYSTEMS / "triple-integrator.toml"))
    assert scn.E.shape == (3, 1) and scn.W.dim == 1
    seq = disturbance_sequence(scn, 0, 40)
    rng = np.random.default_rng(0)
    w = np.array([rng.uniform([-0.02], [0.02]) for _ in range(40)])
    assert seq.shape == (40, 3)
    assert np.array_equal(seq, w @ scn.E.T)
    D = scn.disturbance_set
    assert isinstance(D, Zonotope) and np.allclose(D.G, scn.E * 0.02)


def test_flat_W_in_both_forms_and_as_a_zonotope_give_the_same_set():
    base = {**THESIS_CH2, "controller": "event"}
    box = scenario_from_mapping({**base, "W": {"lower": [0.0, -0.2], "upper": [0.0, 0.2]}})
    hform = scenario_from_mapping({**base, "W": {"H": [[1, 0], [-1, 0], [0, 1], [0, -1]], "h": [0, 0, 0.2, 0.2]}})
    zono = scenario_from_mapping({**base, "W": {"generators": [[0.0, 0.2]]}})
    dirs = np.random.default_rng(0).standard_normal((20, 2))
    for scn in (box, hform, zono):
        assert np.allclose(scn.disturbance_set.support(dirs), 0.2 * np.abs(dirs[:, 1]))


def test_a_W_that_misses_the_origin_is_refused():
    with pytest.raises(ScenarioError, match="origin"):
        scenario_from_mapping({**THESIS_CH2, "controller": "event",
                               "W": {"generators": [[0.1, 0.0]], "center": [0.5, 0.0]}})


def test_flat_W_keeps_the_trigger_meaningful():
    # measured: the exact flat sets fire every step; the inflated design (default margin) samples
    # about every 5 steps (N = 5) with no infeasible solve
    scn = load_scenario(str(SYSTEMS / "stable-2d.toml")).replace(steps=200)
    exact = scn.replace(options={"flat_w_margin": 0.0})
    tr0 = simulate(exact, controller=InterpolationMPC.from_scenario(exact))
    tr1 = simulate(scn, controller=InterpolationMPC.from_scenario(scn))
    assert 200 / len(tr0.trigger_times) < 1.05
    assert 200 / len(tr1.trigger_times) > 3.0
    assert tr1.fallback_steps == 0


def test_inflated_design_set_contains_E_W():
    scn = load_scenario(str(SYSTEMS / "triple-integrator.toml"))
    d = design(scn)
    dirs = np.random.default_rng(0).standard_normal((50, 3))
    assert np.all(np.asarray(d.Wset.support(dirs)) >= np.asarray(scn.disturbance_set.support(dirs)) - 1e-12)


# -- bad input: exit 2, one line, the cause and the number ---------------------------------
def _write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "s.toml"
    p.write_text('base = "ch2-event"\n' + text)
    return str(p)


BAD = {
    "W too large": ('W = { lower = [-3, -3], upper = [3, 3] }\n', "empty"),
    "uncontrollable": ('A = [[1.2, 0.0], [0.0, 0.5]]\nB = [[0.0], [1.0]]\n', "uncontrollable pair"),
    "gain not stabilising": ('gains = ["lqr", [[0.0, 0.0]]]\n', "not Schur"),
    "recursion cap": ('[options]\nrpi_max_iter = 3\n', "within 3 steps"),
    "x0 infeasible": ('x0 = [-30, 10]\nN = 1\n', "x0"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_exits_2_with_one_line(case, tmp_path, capsys):
    text, needle = BAD[case]
    status = main(["design", _write(tmp_path, text)])
    err = capsys.readouterr().err.strip()
    assert status == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert needle in err
    assert any(ch.isdigit() for ch in err.split(":", 2)[-1]), "the message names the number"


def test_bad_design_input_is_an_input_error():
    scn = scenario_from_mapping({**THESIS_CH2, "controller": "event", "options": {"rpi_max_iter": 2}})
    with pytest.raises(DesignInputError):
        design(scn)


# -- files everywhere ------------------------------------------------------------------------
def test_bench_decision_takes_a_scenario_file(capsys):
    assert main(["bench", "decision", str(SYSTEMS / "stable-2d.toml"), "--repeats", "20", "--json"]) == 0
    import json

    r = json.loads(capsys.readouterr().out)
    assert r["ncs_daqp_us"] > 0


def test_reproduce_ch2_takes_a_scenario_file(capsys):
    spec = str(SYSTEMS / "stable-2d.toml")
    assert main(["reproduce", "ch2", "--scenario", spec, "--seeds", "0-1", "--json"]) == 0
    import json

    r = json.loads(capsys.readouterr().out)
    assert "table_markdown" in r


def test_bench_design_prints_a_row_per_horizon(capsys):
    """The printed table, parsed: a header and one row per horizon, in order. The N = 5 row's
    n, m and N are the thesis system's by hand (2, 1, 5), its plan bytes those of the first
    plan as orjson writes it here (the wire's encoder, called directly), its decision median
    at most its p99; the N = 10 row is the failure README describes (x(0) infeasible), with
    its message. Issue 32: the test read substrings only."""
    import orjson

    from network import messages as wire

    assert main(["bench", "design", "ch2-event", "--horizons", "5,10", "--repeats", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split() == ["system", "n", "m", "N", "design", "s", "QP", "rows", "dec", "med", "us", "dec",
                                "p99", "us", "plan", "B", "trig", "us", "route"]
    assert len(lines) == 5, lines
    assert lines[4].startswith("ncs design ch2-event --json in a fresh process: ") and lines[4].endswith(
        "issue 32's aim: cached <= 1 s)")  # its figures: tests/test_design_report_cache.py
    cells = lines[2].split()
    assert cells[:4] == ["ch2-event", "2", "1", "5"]
    design_s, qp_rows, med, p99, plan_b, trig = float(cells[4]), int(cells[5]), int(cells[6]), int(cells[7]), \
        int(cells[8]), float(cells[9])
    assert design_s > 0 and qp_rows > 0 and 0 < med <= p99 and trig > 0 and cells[10] in ("facets", "generators")
    scn = load_scenario("ch2-event").replace(N=5)
    plan = InterpolationMPC.from_scenario(scn).step(0, scn.x0).plan
    assert plan_b == len(orjson.dumps(wire.plan_message(0, 0, 0.0, plan)))
    assert lines[3].split()[:3] == ["ch2-event", "10", "failed:"]
    assert "failed: field 'x0': [-30, 10] is outside the feasible region of (2.13) with N = 10" in lines[3]


def test_a_thin_W_is_inflated_and_the_trigger_samples_less_often():
    # measured on the thesis' system with W = [-1e-6, 1e-6] x [-0.2, 0.2], seed 0, 300 steps:
    # exact sets 1.00, inflated (default margin 0.1) 1.12 (the full box W gives 1.2 in the thesis)
    def period(margin: float) -> float:
        scn = scenario_from_mapping({**THESIS_CH2, "controller": "event", "steps": 300,
                                     "W": {"lower": [-1e-6, -0.2], "upper": [1e-6, 0.2]},
                                     "options": {"flat_w_margin": margin}})
        tr = simulate(scn, controller=InterpolationMPC.from_scenario(scn))
        assert tr.fallback_steps == 0
        return 300 / len(tr.trigger_times)

    assert period(0.0) < 1.02
    assert period(0.1) > 1.08


def test_the_thesis_W_is_not_inflated():
    d = design(load_scenario("ch2-event"))
    assert isinstance(d.Wset, Zonotope) and np.array_equal(d.Wset.G, np.diag([0.2, 0.2]))


@pytest.mark.parametrize("W", [{"generators": [[0.0, 0.2], [0.1, 0.1]]}, {"lower": [0.0, -0.2], "upper": [0.0, 0.2]}])
def test_E_and_flat_W_round_trip_through_a_recording_s_metadata(W):
    # the route verify takes: Scenario.to_dict -> recordings.verify.scenario_from_dict
    from recordings.verify import scenario_from_dict

    for scn in (scenario_from_mapping({**THESIS_CH2, "controller": "event", "W": W}),
                load_scenario(str(SYSTEMS / "triple-integrator.toml"))):
        back = scenario_from_dict(scn.to_dict())
        dirs = np.random.default_rng(0).standard_normal((10, scn.n))
        assert np.array_equal(back.disturbance_set.support(dirs), scn.disturbance_set.support(dirs))
        assert np.array_equal(disturbance_sequence(back, 1, 20), disturbance_sequence(scn, 1, 20))
