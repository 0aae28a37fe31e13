"""The classic baselines (controller/classic.py): etc-relative, stc-lqr, periodic-h.

The expected values come from routes independent of the plant loop: the closed-loop recursion
x+ = A x + B sat(K x(t_k)) written out in numpy with the norms written by hand, the w = 0
recursion for the self-triggered schedule, the real multi-process run, and the wire's own
JSON schema (jsonschema).
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.classic import SampledPeriodicMPC, relative_fire_step
from controller.errors import ScenarioError
from controller.interpolation import InterpolationMPC
from controller.plan import TRIGGER_RELATIVE, RelativeRule
from controller.registry import build_controller
from controller.scenario import builtin
from network import messages as wire
from plant.simulation import simulate
from recordings.metrics import summarize
from recordings.report_baselines import wire_bytes

# the norms written out by hand, not with np.linalg.norm (the plant's route)
HAND_NORMS = {"1": lambda v: float(np.abs(v).sum()), "2": lambda v: float(np.sqrt(v @ v)),
              "inf": lambda v: float(np.abs(v).max())}


def _zero_w(name: str, **options):
    base = builtin(name)
    return base.replace(disturbance="zero", options={**base.options, **options})


def _etc_by_hand(scn, steps: int) -> tuple[list[int], list[str]]:
    """Transmission instants and reasons of periodic ETC from the closed-loop recursion (w = 0)."""
    A, B, K = scn.A, scn.B, np.asarray(scn.gains[0])
    lo, hi = -5.0, 5.0  # U of the chapter-2 system
    sigma, norm, cap = scn.opts.sigma, HAND_NORMS[scn.opts.norm], scn.opts.max_interval
    x, xk, tk = scn.x0.astype(float), None, None
    times, reasons = [], []
    for t in range(steps):
        reason = None
        if xk is None:
            reason = "initial"
        elif t - tk >= cap:
            reason = "exhausted"
        elif norm(x - xk) > sigma * norm(x):
            reason = "relative"
        if reason is not None:
            xk, tk = x.copy(), t
            times.append(t)
            reasons.append(reason)
        u = np.clip(K @ xk, lo, hi)
        x = A @ x + B @ u
    return times, reasons


@pytest.mark.parametrize("norm, sigma", [("2", 0.3), ("1", 0.5), ("inf", 0.2)])
def test_relative_rule_instants_equal_the_closed_loop_recursion_under_zero_disturbance(norm, sigma):
    """Route: the recursion and the rule in plain numpy (norms by hand); the plant's loop tests
    the rule from the plan's (sigma, norm, x(t_k)) alone."""
    scn = _zero_w("etc-relative", sigma=sigma, norm=norm)
    traj = simulate(scn, steps=300)
    times, reasons = _etc_by_hand(scn, 300)
    assert traj.trigger_times == times
    assert traj.trigger_reasons == reasons
    assert "relative" in reasons and len(times) > 20


def test_the_self_triggered_schedule_never_waits_past_the_event_triggered_instant():
    """Route: under w = 0, from each of stc-lqr's sampling instants the relative rule is
    iterated in numpy on x+ = A x + B u; no step before the scheduled one fires it, and the
    scheduled one fires it unless it is the cap. The two controllers then sample alike."""
    stc = _zero_w("stc-lqr", sigma=0.3)
    traj = simulate(stc, steps=300)
    A, B, sigma, cap = stc.A, stc.B, stc.opts.sigma, stc.opts.max_interval
    norm = HAND_NORMS[stc.opts.norm]
    for t, plan in zip(traj.trigger_times, traj.plans):
        x, xk, u = traj.x[t], traj.x[t], plan.inputs[0]
        first = cap
        for i in range(1, cap):
            x = A @ x + B @ u
            if norm(x - xk) > sigma * norm(x):
                first = i
                break
        assert plan.horizon <= first, f"step {t}: scheduled after {plan.horizon}, the rule fires at {first}"
        assert plan.horizon == first
    etc = simulate(_zero_w("etc-relative", sigma=0.3), steps=300)
    assert traj.trigger_times == etc.trigger_times


def test_relative_fire_step_is_capped_and_at_least_one():
    """Route: hand cases. At the origin the rule never fires (0 > 0 is false): the cap; a
    tiny sigma fires at the first step of any moving state."""
    A, B = np.array([[1.1, 1.0], [0.0, 1.3]]), np.array([[1.0], [1.0]])
    rule0 = RelativeRule(sigma=0.5, norm="2", ref=np.zeros(2))
    assert relative_fire_step(A, B, np.zeros(2), np.zeros(1), rule0, 7) == 7
    x = np.array([1.0, -2.0])
    assert relative_fire_step(A, B, x, np.zeros(1), RelativeRule(1e-6, "2", x), 7) == 1


def test_periodic_h_samples_every_h_steps_and_applies_the_plans_inputs_between(ch2_design):
    """Route: the periodic MPC (h = 1) decides at each of periodic-h2's instants exactly what
    periodic-h2 decides; between them the plant applies the plan's second input."""
    scn = builtin("periodic-h2").replace(steps=40)
    traj = simulate(scn, controller=SampledPeriodicMPC(InterpolationMPC(ch2_design, "periodic"), scn.opts.h))
    assert traj.trigger_times == list(range(0, 40, 2))
    assert set(traj.trigger_reasons[1:]) == {"scheduled"}
    ref = InterpolationMPC(ch2_design, "periodic")
    for t, plan in zip(traj.trigger_times, traj.plans):
        again = ref.step(t, traj.x[t]).plan
        assert np.array_equal(again.inputs, plan.inputs)
        assert np.array_equal(traj.u[t:t + 2], plan.inputs[:2])


def test_a_relative_plan_travels_the_wire_and_meets_its_schema():
    """Route: jsonschema on the message, and the decoded rule fires where the sent one does."""
    scn = builtin("etc-relative")
    plan = build_controller(scn).step(0, scn.x0).plan
    assert plan.kind == TRIGGER_RELATIVE
    msg = wire.plan_message(0, 0, 0.0, plan)
    wire.validate_strict("plan", msg)
    back = wire.plan_from_wire(wire.decode("plan", wire.encode(msg), 2, 1)["plan"], 2, 1)
    assert back.relative.sigma == plan.relative.sigma and back.relative.norm == plan.relative.norm
    assert np.array_equal(back.relative.ref, scn.x0)
    body = dict(msg["plan"])
    del body["relative"]
    with pytest.raises(wire.MessageError):
        wire.plan_from_wire(body, 2, 1)


@pytest.mark.parametrize("options, field", [
    ({"sigma": 0.0}, "options.sigma"), ({"norm": 3}, "options.norm"), ({"max_interval": 0}, "options.max_interval"),
    ({"gamma": 1}, "options.gamma"),
])
def test_bad_relative_options_are_one_line_scenario_errors(options, field):
    """Route: the settings' rules (sigma > 0, norm in 1, 2, inf, max_interval >= 1, no unknown key)."""
    base = builtin("etc-relative")
    with pytest.raises(ScenarioError, match=field):
        base.replace(options={**base.options, **options})


def test_periodic_h_refuses_an_h_beyond_the_horizon():
    """Route: a plan holds N = 5 inputs, so h = 6 cannot be applied."""
    with pytest.raises(ScenarioError, match="options.h"):
        builtin("periodic-h2").replace(options={"h": 6})


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ncs_run_equals_simulate_for_etc_relative_bytes_included(tmp_path):
    """Route: a real run over Zenoh (plant, shim, controller, recorder processes); the summary
    equals the in-process one, and the shim's byte counts equal :func:`wire_bytes` (the
    perfect-network bytes of the README's baselines table). stc-lqr and periodic-h2 are
    compared with their real runs by the goldens' verify (tests/test_golden.py)."""
    from network.launcher import RunConfig, run

    scn = builtin("etc-relative")
    ctrl = build_controller(scn)
    traj = simulate(scn, seed=3, steps=50, controller=ctrl)
    ref = summarize(scn, traj, seed=3, controller=ctrl)
    got = run(RunConfig(scenario="etc-relative", seed=3, steps=50, out=str(tmp_path), watchdog_s=30.0))
    for key in ("Jp", "solves", "trigger_times", "avg_sampling_period", "constraint_violations", "H"):
        assert got[key] == ref[key], key
    tx = got["transmissions"]
    assert tx["uplink"]["bytes"] + tx["downlink"]["bytes"] == wire_bytes(traj)


def test_etc_relatives_h_is_the_interval_the_rule_realised_not_its_cap():
    """Issue 32, item 11: for etc-relative the summary's ``H`` was the cap (10) on every plan.
    Route: the trigger instants of the run, differenced with numpy up to the run's end, and
    the same summary recounted from the run's recording (``ncs analyze``'s path)."""
    import json

    from recordings.analysis import analyze
    from recordings.run_counts import run_counts
    from recordings.run_data import messages_from_trajectory

    scn = builtin("etc-relative")
    ctrl = build_controller(scn)
    T = 200
    traj = simulate(scn, seed=0, steps=T, controller=ctrl)
    summary = summarize(scn, traj, 0, ctrl)
    times = np.asarray(traj.trigger_times)
    expected = np.diff(np.append(times, T))
    assert summary["H"] == expected.tolist()
    assert len(set(summary["H"])) > 1 and max(summary["H"]) <= 10  # the built-in's cap, max_interval = 10
    msgs = [(t, ns, json.loads(wire.encode(m))) for t, ns, m in messages_from_trajectory(scn, traj, 0, run_id="r")]
    assert analyze(run_counts(msgs))["H"] == expected.tolist()
