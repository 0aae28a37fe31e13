"""A nonlinear model written in Python (``model = "my_plant.py:build"``, issue 27's option).

Routes: the module's pendulum against the TOML pendulum of tests/systems (the same model written
as data) and against f evaluated by hand with :mod:`math`; the trust rule by a module that
leaves a mark on disk when it runs; the refusals through the CLI, as a user meets them.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.model_code import expression_text
from controller.nonlinear_model import parse_model
from controller.scenario import load_scenario, scenario_from_mapping
from network.cli import main as ncs
from plant.simulation import simulate

ROOT = Path(__file__).resolve().parents[1]
PENDULUM_TOML = ROOT / "tests" / "systems" / "pendulum.toml"

# The head of tests/systems/pendulum.toml, without its [model] table.
HEAD = """name = "pendulum-code"
controller = "ch3-nonlinear-self"
x0 = [0.2, 0.0]
N = 8
X = { lower = [-0.5, -2.0], upper = [0.5, 2.0] }
U = { lower = [-2.0], upper = [2.0] }
Q = [[1, 0], [0, 1]]
R = [[0.1]]
sampling_period_s = 0.05
"""

MODULE = '''
from pathlib import Path
from sympy import sin

Path(__file__).with_suffix(".ran").write_text("ran")  # the mark: this module was executed


def f(theta, omega, tau, m, v1, v2, T, g, l, b):
    return [theta + T*omega + v1,
            omega + T*(g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)) + v2]


def build():
    return {"states": ["theta", "omega"], "inputs": ["tau"],
            "constants": {"T": 0.05, "g": 9.81, "l": 0.5, "b": 0.1},
            "parameters": {"m": [0.9, 1.1]},
            "disturbances": {"v1": [-0.002, 0.002], "v2": [-0.005, 0.005]},
            "f": f}
'''


def _write(tmp_path: Path, module: str = MODULE, spec: str = "my_plant.py:build") -> Path:
    (tmp_path / "my_plant.py").write_text(module)
    scn = tmp_path / "pendulum-code.toml"
    scn.write_text(HEAD + f'model = "{spec}"\n')
    return scn


def _hand_f(x, u, m, v):
    """The pendulum's f written out with math (the issue's formula, T, g, l, b = 0.05, 9.81, 0.5, 0.1)."""
    T, g, l, b = 0.05, 9.81, 0.5, 0.1
    th, om = x
    return [th + T * om + v[0], om + T * (g / l * math.sin(th) - b / (m * l ** 2) * om + u[0] / (m * l ** 2)) + v[1]]


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_python_model_is_the_same_model_as_its_table(tmp_path):
    """Route: the TOML pendulum (the same model as data) for A, B, W and the declared names; f
    at random points against :func:`_hand_f` (sympy may reorder a sum: 1e-15 relative is a
    few units of the last bit); and the closed loop of both against each other: with every
    draw the same, the trajectories agree to 1e-9 over 60 steps (the loop amplifies a last-bit
    difference by the SQP's tolerance at most)."""
    code = load_scenario(str(_write(tmp_path)))
    toml = load_scenario(str(PENDULUM_TOML))
    assert code.model.states == toml.model.states and code.model.parameters == toml.model.parameters
    np.testing.assert_array_equal(code.A, toml.A)
    np.testing.assert_array_equal(code.B, toml.B)
    np.testing.assert_array_equal(code.W.support(np.eye(2)), toml.W.support(np.eye(2)))
    assert all(isinstance(e, str) for e in code.model.table["f"])
    rng = np.random.default_rng(3)
    f = code.model.evaluator()
    for _ in range(200):
        x, u, m, v = rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 1), rng.uniform(0.9, 1.1), rng.uniform(-0.01, 0.01, 2)
        np.testing.assert_allclose(f(x, u, [m], v), _hand_f(x, u, m, v), rtol=1e-15, atol=1e-15)
    a = simulate(code.replace(steps=60), seed=2)
    b = simulate(toml.replace(steps=60), seed=2)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)


def test_what_is_kept_is_the_table_and_a_mapping_naming_code_is_refused_without_running_it(tmp_path):
    """The scenario's mapping (what a recording carries) holds the traced strings: read back with
    the module gone, it is the same scenario. A mapping that names the module (a recording or
    a sweep row someone wrote) is refused by name, and the module leaves no mark: it did not run."""
    scn = load_scenario(str(_write(tmp_path)))
    mark = tmp_path / "my_plant.ran"
    assert mark.exists()  # loading the caller's file ran it
    mapping = scn.to_dict()
    mark.unlink()
    (tmp_path / "my_plant.py").unlink()
    again = scenario_from_mapping(mapping)
    np.testing.assert_array_equal(again.A, scn.A)
    assert again.model.table["f"] == scn.model.table["f"]

    _write(tmp_path)
    mark.unlink(missing_ok=True)
    with pytest.raises(ScenarioError, match="names Python code, which runs only from a scenario file"):
        scenario_from_mapping({**mapping, "model": str(tmp_path / "my_plant.py") + ":build"})
    assert not mark.exists()


@pytest.mark.parametrize("body, expected", [
    ("import math\ndef f(theta, omega, tau, T):\n    return [theta + T*omega, omega + math.sin(theta) + tau]\n",
     "from sympy import sin"),
    ("def f(theta, omega, tau, speed):\n    return [theta, omega + tau]\n",
     "argument 'speed' is not a declared name"),
    ("from sympy import atan\ndef f(theta, omega, tau):\n    return [theta, atan(omega) + tau]\n",
     "atan"),
    ("def f(theta, omega, tau):\n    return theta\n", "one expression per state"),
    ("def f(theta, omega, tau):\n    return [theta, 'omega']\n", "not an expression"),
])
def test_a_bad_python_model_is_exit_2_with_one_line(tmp_path, body, expected, capsys):
    """Route: the CLI as a user meets it (``ncs design FILE``): exit 2, one line, naming the cause."""
    module = body + ('\ndef build():\n    return {"states": ["theta", "omega"], "inputs": ["tau"],'
                     ' "constants": {"T": 0.05}, "f": f}\n')
    scn = _write(tmp_path, module)
    assert ncs(["design", str(scn)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


@pytest.mark.parametrize("spec, expected", [
    ("missing.py:build", "no file"), ("my_plant.py:nothing", "has no callable 'nothing'"),
    ("no_such_module_here:build", "failed to load"), ("my_plant.py", "neither a table nor"),
])
def test_a_model_spec_that_names_nothing_is_exit_2_with_one_line(tmp_path, spec, expected, capsys):
    """Route: the CLI, with a spec whose target is missing or malformed."""
    scn = _write(tmp_path, spec=spec)
    assert ncs(["design", str(scn)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


def test_expression_text_reads_back_to_the_same_number():
    """Route: Python's own float arithmetic. Each printed expression, parsed and checked by the
    table's grammar and evaluated by its interpreter, equals the value computed directly
    (exactly: floats are printed by repr, pi and E as math's)."""
    import sympy

    x = sympy.Symbol("x")
    cases = [(sympy.Float(1 / 3) * x, lambda v: (1 / 3) * v), (sympy.Abs(x) + sympy.pi, lambda v: abs(v) + math.pi),
             (sympy.exp(x) * sympy.E, lambda v: math.exp(v) * math.e), (sympy.sqrt(x ** 2 + 1), lambda v: math.sqrt(v * v + 1)),
             (x / 7 - sympy.Rational(2, 3), lambda v: v / 7 - 2 / 3)]
    for expr, direct in cases:
        text = expression_text(expr)
        model = parse_model({"states": ["x"], "inputs": ["u"], "f": [f"({text}) - ({expression_text(expr.subs(x, 0))}) + u"]})
        for v in (0.3, -1.7, 2.5):
            got = model.evaluator()([v], [0.0], [], [])[0]
            want = direct(v) - direct(0.0)
            assert got == pytest.approx(want, rel=1e-15, abs=1e-15), (text, v)


@pytest.mark.slow
def test_a_python_model_runs_over_processes_and_verifies_from_the_file_alone(tmp_path):
    """Route: ``ncs run`` over real processes (each node loads the caller's file), then the module
    deleted and ``ncs verify`` on the recording: it re-drives the loop from the table the
    recording carries, with nothing to import."""
    scn = _write(tmp_path)
    cmd = [sys.executable, "-m", "network.cli"]
    run = subprocess.run([*cmd, "run", str(scn), "--steps", "40", "--out", str(tmp_path), "--run-id", "code"],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr
    (tmp_path / "my_plant.py").unlink()
    verify = subprocess.run([*cmd, "verify", str(tmp_path / "code.mcap")], cwd=ROOT, capture_output=True, text=True,
                            timeout=240)
    assert verify.returncode == 0 and "OK" in verify.stdout, verify.stdout + verify.stderr
