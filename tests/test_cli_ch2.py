"""The CLI as a user meets it: JSON keys, malformed scenarios, exit statuses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

NCS = [sys.executable, "-m", "network.cli"]
ROOT = Path(__file__).resolve().parents[1]


def ncs(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([*NCS, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_scenarios_lists_the_thesis_examples():
    out = ncs("scenarios")
    assert out.returncode == 0
    assert "ch2-event" in out.stdout and "ch2-periodic" in out.stdout


def test_simulate_json_has_the_documented_keys():
    out = ncs("simulate", "ch2-event", "--seed", "2", "--steps", "60", "--json")
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    for key in ("scenario", "controller", "seed", "steps", "Jp", "solves", "avg_sampling_period",
                "triggers_first_30", "trigger_times", "lambda_first", "constraint_violations",
                "infeasible_solves", "terminal_reading", "solve_time_us"):
        assert key in r, key
    assert r["seed"] == 2 and r["steps"] == 60
    assert r["avg_sampling_period"] == pytest.approx(60 / r["solves"])


def test_simulate_seed_range_prints_runs():
    out = ncs("simulate", "ch2-periodic", "--seeds", "0-1", "--steps", "20", "--json")
    runs = json.loads(out.stdout)["runs"]
    assert [r["seed"] for r in runs] == [0, 1] and all(r["solves"] == 20 for r in runs)


def test_design_json_reports_sigma_gains_and_region_areas():
    out = ncs("design", "ch2-event", "--json")
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert abs(r["sigma"] - 8186.2) < 0.1
    areas = r["terminal_region_areas"]
    # Fig. 2.1: the interpolation's region is much larger than either gain's alone.
    assert areas["interpolated"] > 1.5 * max(areas["K0"], areas["K1"])
    assert areas["projection"] >= areas["interpolated"]


def test_simulate_out_writes_figures(tmp_path):
    out = ncs("simulate", "ch2-event", "--steps", "40", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["fig2_2_state.png", "fig2_3_input.png", "fig2_4_lambda.png"]
    assert all((tmp_path / p).stat().st_size > 5000 for p in pngs)


@pytest.mark.parametrize("content, field", [
    ('base = "ch2-event"\nN = 0\n', "N"),
    ('base = "ch2-event"\nA = [[1.1, 1.0]]\n', "A"),
    ('base = "ch2-event"\nx0 = [1, 2, 3]\n', "x0"),
    ('base = "ch2-event"\nW = { lower = [0.1, 0.1], upper = [0.2, 0.2] }\n', "W"),
    ('base = "ch2-event"\nbogus = 1\n', "bogus"),
    ('base = "ch2-event"\ndisturbance = "gaussian"\n', "disturbance"),
    ('base = "ch2-event"\n[options]\nterminal_reading = "sideways"\n', "terminal_reading"),
    ('base = "ch2-event"\ngains = ["lqr", [[0.0, 0.0]]]\n', "gains[1]"),
    ("A = [[1, \n", "TOML"),
])
def test_malformed_scenario_is_one_line_and_exit_2(tmp_path, content, field):
    f = tmp_path / "bad.toml"
    f.write_text(content)
    out = ncs("simulate", str(f), "--steps", "5")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in out.stderr


def test_missing_scenario_is_exit_2():
    out = ncs("simulate", "no-such-scenario")
    assert out.returncode == 2 and "no built-in scenario or file" in out.stderr


def test_user_toml_scenario_runs(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('base = "ch2-event"\nname = "mine"\nx0 = [-10, 4]\nsteps = 30\ncontroller = "periodic"\n')
    out = ncs("simulate", str(f), "--json")
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["scenario"] == "mine" and r["solves"] == 30


def test_every_declared_plant_model_has_a_constructor():
    from controller.scenario import PLANT_MODELS
    from plant.simulation import PLANTS

    assert set(PLANTS) == set(PLANT_MODELS)


def test_unknown_plant_model_is_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('base = "ch2-event"\nplant = "pendulum"\n')
    out = ncs("simulate", str(f), "--steps", "5")
    assert out.returncode == 2 and "field 'plant'" in out.stderr
