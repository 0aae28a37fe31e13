"""A scenario's settings: parsed once at load, one default each, one-line errors naming the field."""

from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.nonlinear_minmax import NonlinearMinMaxMPC
from controller.scenario import (
    BUILTINS,
    CH2_FAMILIES,
    CH3_LINEAR_FAMILIES,
    CH3_NONLINEAR_FAMILIES,
    CLASSIC_FAMILIES,
    CONTROLLER_FAMILIES,
    RELATIVE_FAMILIES,
    builtin,
    load_scenario,
    scenario_from_mapping,
)
from controller.settings import (
    DEFAULT_FALLBACK,
    InterpolationOptions,
    MinMaxOptions,
    NetworkSettings,
    NonlinearMinMaxOptions,
    RelativeTriggerOptions,
    SampledInterpolationOptions,
)
from network.cli import main
from network.shim import links_from_network

ONE_PER_FAMILY = {"event": "ch2-event", "periodic": "ch2-periodic", "ch3-self": "ch3-self",
                  "ch3-periodic": "ch3-periodic", "ch3-tube-self": "ch3-tube-self",
                  "ch3-nonlinear-self": "ch3-nonlinear-self", "ch3-nonlinear-periodic": "ch3-nonlinear-periodic",
                  "etc-relative": "etc-relative", "stc-lqr": "stc-lqr", "periodic-h": "periodic-h2"}


def test_the_families_partition_the_controller_names():
    assert CH2_FAMILIES + CH3_LINEAR_FAMILIES + CH3_NONLINEAR_FAMILIES + CLASSIC_FAMILIES == CONTROLLER_FAMILIES
    assert set(ONE_PER_FAMILY) == set(CONTROLLER_FAMILIES)


@pytest.mark.parametrize("name", sorted(BUILTINS))
def test_every_builtin_carries_its_parsed_settings(name):
    scn = builtin(name)
    want = (InterpolationOptions if scn.controller in CH2_FAMILIES else
            RelativeTriggerOptions if scn.controller in RELATIVE_FAMILIES else
            SampledInterpolationOptions if scn.controller in CLASSIC_FAMILIES else
            MinMaxOptions if scn.controller in CH3_LINEAR_FAMILIES else NonlinearMinMaxOptions)
    assert isinstance(scn.opts, want)
    assert scn.net == NetworkSettings.from_mapping({})
    assert "net" not in scn.to_dict() and "opts" not in scn.to_dict()


@pytest.mark.parametrize("family, name", sorted(ONE_PER_FAMILY.items()))
def test_an_unknown_option_is_a_scenario_error_for_every_family(family, name):
    scn = builtin(name)
    with pytest.raises(ScenarioError, match="options.betta"):
        scn.replace(options={**scn.options, "betta": 1})


@pytest.mark.parametrize("base", ["ch2-event", "ch3-self", "ch3-nonlinear-self"])
def test_cli_refuses_an_unknown_option_with_one_line_and_exit_2(tmp_path, capsys, base):
    f = tmp_path / "typo.toml"
    f.write_text(f'base = "{base}"\n[options]\nbetta = 1\n')
    assert main(["simulate", str(f)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "options.betta" in lines[0]


def test_the_periodic_min_max_has_only_h_1_whatever_the_options_say():
    scn = builtin("ch3-periodic")
    assert scn.replace(options={**scn.options, "horizons": [1, 2, 3]}).opts.settings.horizons == (1,)


@pytest.mark.parametrize("bad, field", [
    ({"horizons": [0, 1]}, "horizons"), ({"horizons": [1, 9]}, "horizons"), ({"beta": 0.5}, "beta"),
    ({"h_rule": "max"}, "h_rule"), ({"qp_backend": "cplex"}, "qp_backend"), ({"K": [[1.0, 2.0, 3.0]]}, "K"),
    ({"K": "pole-placement"}, "K"),
])
def test_bad_chapter_3_options_name_the_field(bad, field):
    scn = builtin("ch3-self")
    with pytest.raises(ScenarioError, match=f"options.{field}"):
        scn.replace(options={**scn.options, **bad})


@pytest.mark.parametrize("bad, field", [({"parameter_law": "gaussian"}, "parameter_law"), ({"omega": -1.0}, "omega"),
                                        ({"omega": [0.1, 0.2, 0.3]}, "omega"), ({"margin": "wide"}, "margin"),
                                        ({"mu_delta": 0.1}, "mu_delta")])
def test_bad_nonlinear_options_name_the_field(bad, field):
    scn = builtin("ch3-nonlinear-self")
    with pytest.raises(ScenarioError, match=f"options.{field}"):
        scn.replace(options={**scn.options, **bad})


def test_the_network_defaults_are_written_once():
    net = NetworkSettings.from_mapping({})
    assert net.fallback == DEFAULT_FALLBACK == "hold"
    assert net.compensate_steps == 0 and net.resend_timeout_ms is None
    assert net.resend_timeout_steps(0.01) == 1
    assert NetworkSettings.from_mapping({"resend_timeout_ms": 25.0}).resend_timeout_steps(0.01) == 3


def test_a_replaced_network_table_is_parsed_again():
    scn = load_scenario("ch2-event")
    assert scn.replace(network={"delay_ms": 4.0}).net.uplink.delay_ms == 4.0
    with pytest.raises(ScenarioError, match="network.fallback"):
        scn.replace(network={"fallback": "freeze"})


@pytest.mark.parametrize("net, field", [
    ({"delay_ms": -1.0}, "network.delay_ms"), ({"downlink": {"jitter_ms": "lots"}}, "network.downlink.jitter_ms"),
    ({"loss": 1.5}, "network.loss"), ({"delays_ms": [1.0, -2.0]}, "network.delays_ms[1]"),
    ({"compensate_steps": 1.5}, "compensate_steps"), ({"resend_timeout_ms": -3}, "network.resend_timeout_ms"),
    ({"uplink": {"fallback": "zero"}}, "network.uplink"), ({"downlink": 3}, "network.downlink"),
])
def test_bad_network_values_name_the_key(net, field):
    with pytest.raises(ScenarioError, match=field.replace("[", r"\[").replace("]", r"\]")):
        NetworkSettings.from_mapping(net)


def test_the_shim_takes_the_parsed_settings_or_a_raw_table_alike():
    table = {"delay_ms": 2.0, "loss": 0.2, "loss_model": "gilbert-elliott", "downlink": {"delay_ms": 7.0}}
    a = links_from_network(NetworkSettings.from_mapping(table), 3, 0.01)
    b = links_from_network(table, 3, 0.01)
    for name in ("uplink", "downlink"):
        assert a[name].delay == b[name].delay
        assert (a[name].loss.p_gb, a[name].loss.p_bg) == (b[name].loss.p_gb, b[name].loss.p_bg)
    assert a["downlink"].delay.delay_ms == 7.0 and a["uplink"].loss.p_bg == pytest.approx(0.25)


def test_the_chen_allgower_example_is_a_model_file_with_no_code_of_its_own():
    """Route: the shipped file read as plain TOML, against the built-in scenario."""
    import tomllib

    from controller.scenario import MODELS_DIR

    data = tomllib.loads((MODELS_DIR / "chen-allgower.toml").read_text())
    scn = builtin("ch3-nonlinear-self")
    assert scn.model.table == data["model"] and scn.plant == "model"
    assert scn.opts.omega == data["options"]["omega"] == 0.08
    assert builtin("ch3-nonlinear-periodic").opts.beta == 1.0 and scn.opts.beta == 5.0
    params = inspect.signature(NonlinearMinMaxMPC.__init__).parameters
    assert all(params[p].default is inspect.Parameter.empty for p in ("beta", "horizons", "margin"))


def test_a_nonlinear_family_without_a_model_is_refused_by_name():
    scn = builtin("ch3-self")
    with pytest.raises(ScenarioError, match=r"needs a \[model\] table"):
        scn.replace(controller="ch3-nonlinear-self", options={})


@pytest.mark.parametrize("name", sorted(BUILTINS))
def test_every_builtin_reads_back_from_its_dict_form(name):
    """``scenario_from_mapping(scn.to_dict())`` is the same scenario for every built-in (what a
    sweep and a recording's metadata rely on). Expected value: the original's own dict form;
    the chapter-3 built-ins, which have no low gains, once read their 0 x 0 ``Gamma`` back as
    1 x 0 and were refused."""
    scn = load_scenario(name)
    again = scenario_from_mapping(scn.to_dict())
    assert json.dumps(again.to_dict(), sort_keys=True) == json.dumps(scn.to_dict(), sort_keys=True)


@pytest.mark.parametrize("lower,upper,ok", [([-1.0, -2.0], [3.0, 0.5], True), ([-1.0, 0.0], [1.0, 0.0], False),
                                            ([-1.0, -1e-13], [1.0, 1e-13], False), ([-1.0, -1e-6], [1.0, 1e-6], True)])
def test_a_box_needs_an_interior_as_its_chebyshev_lp_says(lower, upper, ok):
    """Route: the Chebyshev ball's LP (``Polytope.chebyshev_center``, scipy's HiGHS) on the same
    box as {H, h}, which the scenario's X goes through; a box given as {lower, upper} is judged
    without the LP (half its shortest side), and both must agree: accepted, or refused with the
    same one-line error."""
    base = dict(builtin("ch2-event").to_dict())
    H = np.vstack([np.eye(2), -np.eye(2)])
    h = np.concatenate([upper, -np.asarray(lower)])
    verdicts = []
    for X in ({"lower": lower, "upper": upper}, {"H": H.tolist(), "h": h.tolist()}):
        try:
            scenario_from_mapping({**base, "X": X})
            verdicts.append("ok")
        except ScenarioError as exc:
            verdicts.append(str(exc))
    assert verdicts[0] == verdicts[1]
    assert (verdicts[0] == "ok") == ok, verdicts
