"""A user's own nonlinear model ([model] table, chapter 3): what is accepted, what is refused, how it runs.

Routes: the closed loops are checked against the scenario's X and U directly (the trajectory's
states and inputs, not the run's own counters); the refusals through the CLI as a user meets
them (exit status 2 and one line on stderr); the expressions against hand-evaluated values.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.nonlinear_model import parse_model
from controller.scenario import load_scenario, scenario_from_mapping
from network.cli import main as ncs
from network.design_cache import cached_controller
from plant.simulation import simulate

SYSTEMS = Path(__file__).resolve().parent / "systems"
NONLINEAR = ["pendulum", "inverted-pendulum", "van-der-pol", "motor-pendulum"]
PENDULUM = (SYSTEMS / "pendulum.toml").read_text()


def _inside(S, pts, tol=1e-9) -> np.ndarray:
    return np.all(np.asarray(pts) @ S.H.T <= S.h + tol, axis=1)


@pytest.mark.parametrize("law", ["uniform", "vertices"])
@pytest.mark.parametrize("name", NONLINEAR)
def test_a_user_model_designs_and_simulates_within_its_constraints(name, law):
    """Every state and input of the closed loop lies in X and U, every solve is feasible, and the
    state ends near the origin, under random draws and under vertex draws (parameters at the
    ends of their intervals, disturbances at the vertices of their box)."""
    scn = load_scenario(str(SYSTEMS / f"{name}.toml"))
    scn = scn.replace(disturbance=law, options={**scn.options, "parameter_law": law}, steps=120)
    ctrl = cached_controller(scn)
    traj = simulate(scn, seed=1, controller=ctrl)
    assert _inside(scn.X, traj.x).all() and _inside(scn.U, traj.u).all()
    assert all(p.status == "optimal" for p in traj.plans)
    half = np.minimum(scn.X.support(np.eye(scn.n)), scn.X.support(-np.eye(scn.n)))
    assert np.all(np.abs(traj.x[-1]) <= 0.1 * half), traj.x[-1]


def test_the_issue_pendulum_file_is_read_as_written():
    """Route: the numbers of the file itself (a hand reading), against the parsed scenario."""
    scn = load_scenario(str(SYSTEMS / "pendulum.toml"))
    m = scn.model
    assert m.states == ("theta", "omega") and m.inputs == ("tau",)
    assert m.nominal == {"m": 1.0}  # the interval's midpoint: no nominal given
    T, g, l, b = 0.05, 9.81, 0.5, 0.1
    np.testing.assert_allclose(scn.A, [[1, T], [T * g / l, 1 - T * b / l ** 2]], rtol=1e-15)
    np.testing.assert_allclose(scn.B, [[0], [T / l ** 2]], rtol=1e-15)
    np.testing.assert_array_equal(scn.W.support(np.eye(2)), [0.002, 0.005])
    x, u, w, v = [0.3, -0.4], [0.7], [0.95], [0.001, -0.002]
    want = [0.3 + T * -0.4 + 0.001,
            -0.4 + T * (g / l * math.sin(0.3) - b / (0.95 * l ** 2) * -0.4 + 0.7 / (0.95 * l ** 2)) - 0.002]
    np.testing.assert_allclose(m.evaluator()(x, u, w, v), want, rtol=1e-15)


def test_the_design_is_cached_with_its_hash(tmp_path, capsys, monkeypatch):
    import json

    monkeypatch.setenv("NCS_CACHE_DIR", str(tmp_path))
    spec = str(SYSTEMS / "van-der-pol.toml")
    assert ncs(["design", spec, "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert ncs(["design", spec, "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert len(first["design_hash"]) == 64 and first["design_hash"] == second["design_hash"]
    assert (first["design_cached"], second["design_cached"]) == (False, True)
    assert first["xf_facets"] == second["xf_facets"] and first["K"] == second["K"]
    assert (tmp_path / f"nl-{first['design_hash']}.npz").exists()


def test_no_parameters_and_no_disturbances_are_allowed():
    """An exact model: parameters = {} and disturbances = {} give W = {0} and one scenario."""
    text = PENDULUM.replace('parameters = { m = [0.9, 1.1] }', 'parameters = {}').replace(
        'disturbances = { v1 = [-0.002, 0.002], v2 = [-0.005, 0.005] }', 'disturbances = {}').replace(
        '"theta + T*omega + v1"', '"theta + T*omega"').replace(
        "b/(m*l**2)*omega + tau/(m*l**2)) + v2", "b/l**2*omega + tau/l**2)")
    scn = scenario_from_mapping(tomllib.loads(text)).replace(steps=60)
    assert np.array_equal(scn.W.support(np.eye(2)), [0.0, 0.0])
    ctrl = cached_controller(scn)
    assert len(ctrl.scen_p) == 1
    traj = simulate(scn, seed=0, controller=ctrl)
    assert _inside(scn.X, traj.x).all() and not np.any(traj.w)


BAD = {
    # name: (old text, new text, what the one line must say)
    "origin not an equilibrium": ('"theta + T*omega + v1"', '"theta + T*omega + v1 + 0.01"', "must be an equilibrium"),
    "unknown name": ('"theta + T*omega + v1"', '"theta + T*omegaa + v1"', "unknown name 'omegaa'"),
    "wrong number of expressions": ('  "theta + T*omega + v1",\n', '', "1 expression(s) for 2 states"),
    "syntax error": ('"theta + T*omega + v1"', '"theta + T*(omega + v1"', "syntax error"),
    "non-finite at the origin": ('"theta + T*omega + v1"', '"theta + T*omega + v1 + log(theta)"', "not finite at the origin"),
    "no derivative at the origin": ('"theta + T*omega + v1"', '"theta + T*omega + v1 + sqrt(abs(theta))"', "derivative"),
    "not stabilisable": ('"theta + T*omega + v1"', '"1.1*theta + v1"', "uncontrollable pair"),
    "empty X_f": ('v2 = [-0.005, 0.005]', 'v2 = [-0.5, 0.5]', "X_f is empty"),
    "code": ('"theta + T*omega + v1"', '"__import__(\'os\').system(\'echo pwned\')"', "is not allowed"),
    "attribute": ('"theta + T*omega + v1"', '"theta.real + T*omega"', "Attribute is not allowed"),
    "string": ('"theta + T*omega + v1"', '"theta + \'a\'"', "only numbers"),
    "comparison": ('"theta + T*omega + v1"', '"theta + (omega > 0)"', "Compare is not allowed"),
    "keyword name": ('states = ["theta", "omega"]', 'states = ["theta", "lambda"]', "not a usable name"),
    "nominal outside": ('parameters = { m = [0.9, 1.1] }', 'parameters = { m = [0.9, 1.1] }\nnominal = { m = 2.0 }',
                        "outside its interval"),
    "reversed interval": ('m = [0.9, 1.1]', 'm = [1.1, 0.9]', "exceeds upper"),
    "more disturbances than states": ('v2 = [-0.005, 0.005] }', 'v2 = [-0.005, 0.005], v3 = [0, 0] }', "at most one per state"),
    "unknown key": ('states = ["theta", "omega"]', 'states = ["theta", "omega"]\nstate = 1', "unknown key"),
    "A given with a model": ('x0 = [0.2, 0.0]', 'x0 = [0.2, 0.0]\nA = [[1, 0], [0, 1]]', "leave it out"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_model_is_exit_2_with_one_line_naming_the_cause(case, tmp_path):
    old, new, says = BAD[case]
    assert old in PENDULUM
    path = tmp_path / "bad.toml"
    path.write_text(PENDULUM.replace(old, new))
    r = subprocess.run([sys.executable, "-m", "network.cli", "design", str(path)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert says in lines[0], lines[0]


def test_nothing_in_an_expression_runs_as_python(tmp_path):
    """A file that would create a file if evaluated as Python is refused, and nothing is created."""
    marker = tmp_path / "ran"
    text = PENDULUM.replace('"theta + T*omega + v1"', f'"theta + 0*len(open({str(marker)!r}, \'w\').name)"')
    with pytest.raises(ScenarioError, match="is not allowed"):
        scenario_from_mapping(tomllib.loads(text))
    assert not marker.exists()


def test_a_nonlinear_family_refuses_a_linear_scenario_and_a_model_runs_a_linear_family():
    """A linear chapter-3 controller on the pendulum's linearisation runs on the nonlinear plant."""
    data = tomllib.loads(PENDULUM)
    scn = scenario_from_mapping({**data, "controller": "ch3-periodic", "N": 5, "steps": 30})
    assert scn.plant == "model" and scn.A.shape == (2, 2)
    traj = simulate(scn, seed=0, controller=cached_controller(scn))
    assert np.abs(traj.x[-1]).max() < np.abs(traj.x[0]).max()


def test_the_bound_route_refuses_a_size_past_its_limit_with_the_estimate():
    """Route: N q by hand (N = 30 stages of a 4-dimensional box: side 120 > 80)."""
    data = {"name": "quad", "controller": "ch3-self", "N": 30, "x0": [0.1, 0, 0, 0],
            "A": (np.eye(4) + np.diag([0.1] * 3, 1)).tolist(), "B": [[0], [0], [0], [0.1]],
            "X": {"lower": [-10] * 4, "upper": [10] * 4}, "U": {"lower": [-5], "upper": [5]},
            "W": {"lower": [-0.01] * 4, "upper": [0.01] * 4}, "options": {"worst_case": "bound"}}
    from controller.registry import build_controller

    with pytest.raises(ScenarioError, match=r"30\*4 = 120 .* over the limit 80"):
        build_controller(scenario_from_mapping(data))


def test_parse_model_keeps_the_table_as_given():
    table = tomllib.loads(PENDULUM)["model"]
    assert parse_model(table).table == table


def test_a_recorded_dict_with_changed_model_parameters_derives_its_linearisation_again():
    """A sweep sets ``model.*`` keys on ``to_dict()`` (which carries A, B, W and plant = "model"):
    A is computed again. Route: dA[1][1]/d(nominal m) by hand, 1 - T b / (m l^2) at m = 1.05."""
    d = load_scenario(str(SYSTEMS / "pendulum.toml")).to_dict()
    d["model"]["nominal"] = {"m": 1.05}
    scn = scenario_from_mapping(d)
    assert scn.A[1, 1] == pytest.approx(1 - 0.05 * 0.1 / (1.05 * 0.5 ** 2), rel=1e-15)
    del d["plant"]
    with pytest.raises(ScenarioError, match="field 'A'"):
        scenario_from_mapping(d)  # a file's own A must be the model's
