"""Issue 32, items 1-3: Gamma is checked, fields a family does not read are refused, and two
design errors name their cause. Route: the CLI as a user meets it (exit status and the one
line), on files written here; the causes by hand (the mode 0.9 of diag(1.1, 0.9) that B = [1; 0]
cannot reach; x(0) = [-31, 10] against X = [-30, 30] x [-10, 10])."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _design(tmp_path, text: str) -> tuple[int, list[str]]:
    path = tmp_path / "s.toml"
    path.write_text(text)
    r = subprocess.run([sys.executable, "-m", "network.cli", "design", str(path)], capture_output=True, text=True,
                       timeout=300)
    return r.returncode, r.stderr.strip().splitlines()


@pytest.mark.parametrize("gamma", ["-5", "nan", "[[1.0]]\ngains = [\"lqr\", [[-0.0333, -0.4527]]]\n#", "[[-1.0]]"])
def test_a_bad_gamma_is_refused(gamma, tmp_path):
    code, err = _design(tmp_path, f'base = "ch2-event"\nGamma = {gamma}\n')
    if gamma.startswith("[[1.0]]"):
        assert code == 0, err  # a positive weight designs
        return
    assert code == 2 and len(err) == 1 and "field 'Gamma'" in err[0] and "positive semidefinite" in err[0], err


@pytest.mark.parametrize("base, field, value", [("ch3-self", "gains", "[[[5, 5]]]"), ("ch3-self", "Gamma", "-5"),
                                                ("ch3-periodic", "Gamma", "[[2.0]]"), ("etc-relative", "Gamma", "1.0"),
                                                ("ch3-nonlinear-self", "gains", '[[[1, 1]]]')])
def test_a_field_the_family_does_not_read_is_refused_naming_both(base, field, value, tmp_path):
    code, err = _design(tmp_path, f'base = "{base}"\n{field} = {value}\n')
    assert code == 2 and len(err) == 1, err
    assert f"field '{field}'" in err[0] and "does not read it" in err[0], err


def test_a_stabilisable_uncontrollable_pair_names_the_mode(tmp_path):
    code, err = _design(tmp_path, 'base = "ch2-event"\nA = [[1.1, 0.0], [0.0, 0.9]]\nB = [[1.0], [0.0]]\n'
                                  'gains = ["lqr", [[-0.3, 0.0]]]\nx0 = [1.0, 1.0]\n')
    assert code == 2 and len(err) == 1, err
    assert "not controllable" in err[0] and "lambda = 0.9" in err[0] and "rank 1 < 2" in err[0], err


@pytest.mark.parametrize("base", ["ch2-event", "ch3-self"])
def test_an_x0_outside_x_says_outside_x(base, tmp_path):
    code, err = _design(tmp_path, f'base = "{base}"\nx0 = [-31.0, 10.0]\n')
    assert code == 2 and len(err) == 1 and "outside X" in err[0] and "feasible region" not in err[0], err


def test_neutral_values_are_accepted_and_a_base_s_unread_fields_are_not_inherited(tmp_path):
    """gains = ["lqr"] and Gamma = 0 are what a chapter-3 scenario writes (to_dict): accepted. A
    ch3 file over the ch2 base takes neither the base's two gains nor its Gamma of 20000, so
    its dict form reads back to the same scenario."""
    from controller.scenario import load_scenario, scenario_from_mapping

    code, err = _design(tmp_path, 'base = "ch3-self"\ngains = ["lqr"]\nGamma = 0.0\n')
    assert code == 0, err
    path = tmp_path / "over-ch2.toml"
    path.write_text('base = "ch2-event"\ncontroller = "ch3-self"\nx0 = [-10.0, 4.0]\n')
    scn = load_scenario(str(path))
    assert scn.gains == ("lqr",) and scn.Gamma.shape == (0, 0)
    assert scenario_from_mapping(scn.to_dict()).to_dict() == scn.to_dict()
