"""The delay-aware loop (ours, not the thesis): ``network.compensate_steps = d``.

Fast tests pin the pure pieces (prediction, wrapper, plan buffer, simulation, wire schema);
the slow ones run real processes over Zenoh on loopback: zero delay equals ``ncs simulate``,
and ``ncs verify`` re-drives a compensated run with delay and loss.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.delay import DelayCompensated, compensated, predict_state
from controller.settings import parse_compensate_steps
from controller.plan import Decision, Plan
from controller.scenario import ScenarioError, load_scenario
from controller.registry import build_controller
from network import messages as wire
from network.messages import MessageError
from plant.plan_buffer import PlanBuffer
from plant.simulation import simulate
from recordings.metrics import summarize
from recordings.make_golden import GOLDEN_TOLERANCE


def scheduled(t: int, L: int, H: int, offset: float = 0.0) -> Plan:
    return Plan(t=t, inputs=offset + np.arange(L, dtype=float)[:, None], nominal=np.zeros((L + 1, 1)),
                kind="scheduled", sample_after=H)


class Recorder:
    """An inner controller that records what it was asked and answers a 3-step zero plan."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, np.ndarray]] = []

    def step(self, t: int, x: np.ndarray) -> Decision:
        self.calls.append((t, np.asarray(x, float)))
        return Decision(Plan(t=t, inputs=np.zeros((3, 1)), nominal=np.vstack([x] * 4)), 0.0)


def with_compensation(name: str, d: int, **net):
    scn = load_scenario(name)
    return scn.replace(network={**scn.network, "compensate_steps": d, **net})


# -- prediction and wrapper ------------------------------------------------------------------------
def test_prediction_is_the_d_step_nominal_model():
    A = np.array([[1.1, 1.0], [0.0, 1.3]])
    B = np.array([[1.0], [1.0]])
    x = np.array([-3.0, 2.0])
    u = np.array([[0.5], [-1.0], [2.0]])
    expect = np.linalg.matrix_power(A, 3) @ x + sum(np.linalg.matrix_power(A, 2 - k) @ B @ u[k] for k in range(3))
    assert np.allclose(predict_state(A, B, x, u), expect, rtol=0, atol=1e-12)


def test_wrapper_answers_with_a_plan_starting_d_steps_later_from_the_predicted_state():
    scn = load_scenario("ch2-event")
    inner = Recorder()
    ctrl = DelayCompensated(inner, scn.A, scn.B, 2)
    x, u = np.array([1.0, -1.0]), np.array([[0.3], [0.1]])
    plan = ctrl.step(7, x, u).plan
    assert plan.t == 9 and inner.calls[-1][0] == 9
    assert np.array_equal(plan.nominal[0], predict_state(scn.A, scn.B, x, u))


def test_wrapper_answers_the_initial_measurement_at_step_zero_without_prediction():
    scn = load_scenario("ch2-event")
    inner = Recorder()
    plan = DelayCompensated(inner, scn.A, scn.B, 1).step(0, scn.x0, []).plan
    assert plan.t == 0 and np.array_equal(plan.nominal[0], scn.x0)


def test_wrapper_refuses_u_ahead_of_the_wrong_length():
    scn = load_scenario("ch2-event")
    with pytest.raises(ValueError, match="expected 2 inputs"):
        DelayCompensated(Recorder(), scn.A, scn.B, 2).step(3, scn.x0, [[0.0]])


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1"])
def test_compensate_steps_must_be_a_non_negative_integer(bad):
    with pytest.raises(ScenarioError, match="compensate_steps"):
        parse_compensate_steps(bad)


def test_compensation_of_the_nonlinear_plant_is_refused_with_a_clear_error():
    scn = with_compensation("ch3-nonlinear-self", 1)
    with pytest.raises(ScenarioError, match="nonlinear plant"):
        compensated(scn, object())


def test_zero_compensation_leaves_the_controller_unwrapped():
    scn = load_scenario("ch2-event")
    inner = object()
    assert compensated(scn, inner) is inner and scn.net.compensate_steps == 0


# -- plan buffer -------------------------------------------------------------------------------------
def test_a_plan_starting_later_waits_while_the_plan_in_force_is_applied():
    b = PlanBuffer(lead=2)
    b.install(scheduled(0, L=6, H=4), 0)
    b.install(scheduled(5, L=6, H=4, offset=100.0), 3)   # received at 3, starts at 5
    assert b.waiting and b.plan.t == 0
    assert b.input_at(3)[0] == 3.0 and b.input_at(4)[0] == 4.0
    b.advance(4)
    assert b.plan.t == 0
    b.advance(5)
    assert not b.waiting and b.plan.t == 5 and b.input_at(5)[0] == 100.0


def test_a_plan_received_after_its_start_is_in_force_at_once_from_its_middle():
    b = PlanBuffer(lead=1)
    b.install(scheduled(0, L=6, H=4), 0)
    b.install(scheduled(3, L=6, H=4, offset=100.0), 5)
    assert not b.waiting and b.input_at(5)[0] == 102.0


def test_the_due_measurement_comes_lead_steps_before_h():
    b = PlanBuffer(lead=1)
    b.install(scheduled(10, L=6, H=3), 10)
    assert b.trigger_reason(11, np.zeros(1)) is None
    assert b.trigger_reason(12, np.zeros(1)) == "scheduled"
    periodic = PlanBuffer(lead=1)
    periodic.install(scheduled(4, L=5, H=1), 4)
    assert periodic.trigger_reason(4, np.zeros(1)) == "scheduled"  # at its start: next answer starts at H


# -- single-process reference --------------------------------------------------------------------------
def test_simulation_applies_the_first_plan_from_step_zero_and_later_plans_from_t_plus_d():
    scn = with_compensation("ch2-event", 1)
    traj = simulate(scn, steps=80)
    first = traj.plans[0]
    assert traj.trigger_times[0] == 0 and first.t == 0 and np.array_equal(traj.u[0], first.inputs[0])
    for tk, plan, ahead in zip(traj.trigger_times[1:], traj.plans[1:], traj.u_ahead[1:]):
        assert plan.t == tk + 1
        assert np.array_equal(ahead, traj.u[tk:tk + 1])      # u_ahead is what was then applied
        assert np.allclose(plan.nominal[0], scn.A @ traj.x[tk] + scn.B @ traj.u[tk], rtol=0, atol=1e-12)
        if plan.t < 80:
            assert np.array_equal(traj.u[plan.t], plan.inputs[0])  # every input of the plan is applied


def test_simulation_without_the_key_and_with_zero_compensation_are_identical():
    a = simulate(load_scenario("ch2-event"), steps=120)
    b = simulate(with_compensation("ch2-event", 0), steps=120)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u) and a.trigger_times == b.trigger_times


def test_simulation_with_compensation_keeps_the_thesis_start_inside_the_constraints():
    scn = with_compensation("ch2-event", 2)
    s = summarize(scn, simulate(scn, steps=300), scn.seed)
    assert s["constraint_violations"] == 0 and s["infeasible_solves"] == 0


# -- wire ----------------------------------------------------------------------------------------------
def test_measurements_carry_u_ahead_and_the_format_is_version_3():
    assert wire.FORMAT_VERSION >= 3  # u_ahead since format 3 (format 4: compact event plans)
    msg = wire.measurement(0, 5, 5.0, np.ones(2), "threshold", 0, np.array([[0.5], [1.0]]))
    assert wire.decode("measurement", wire.encode(msg), 2, 1)["u_ahead"] == [[0.5], [1.0]]
    wire.validate_strict("measurement", msg)
    no_field = {k: v for k, v in msg.items() if k != "u_ahead"}
    with pytest.raises(MessageError, match="u_ahead"):
        wire.validate("measurement", no_field)
    with pytest.raises(MessageError, match="u_ahead"):
        wire.validate("measurement", {**msg, "u_ahead": [[0.5, 1.0]]}, 2, 1)


# -- real processes ------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_run_without_delay_equals_simulate_with_the_same_compensation(tmp_path):
    from network.launcher import RunConfig, run
    from recordings.mcap_io import plant_trajectory, read_recording

    scn = with_compensation("ch2-event", 1)
    ctrl = build_controller(scn)
    traj = simulate(scn, seed=1, steps=150, controller=ctrl)
    ref = summarize(scn, traj, seed=1, controller=ctrl)
    got = run(RunConfig(scenario="ch2-event", seed=1, steps=150, out=str(tmp_path), watchdog_s=30.0,
                        network={"compensate_steps": 1}))
    for key in ("Jp", "solves", "trigger_times", "avg_sampling_period", "constraint_violations",
                "infeasible_solves"):
        assert got[key] == ref[key], key
    tr = plant_trajectory(read_recording(got["recording"]))
    assert np.array_equal(tr["x"], traj.x) and np.array_equal(tr["u"], traj.u)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_verify_re_drives_a_compensated_run_with_delay_and_loss(tmp_path):
    from network.launcher import RunConfig, run
    from network.cli.verify import verify_file

    got = run(RunConfig(scenario="ch2-event", seed=1, steps=300, out=str(tmp_path), watchdog_s=30.0,
                        network={"compensate_steps": 1, "delay_ms": 4.0, "jitter_ms": 12.0, "loss": 0.1}))
    assert got["network"]["losses_seen"] > 0 and got["network"]["late_plans"] > 0
    res = verify_file(got["recording"])
    assert res.ok, [d.line() for d in res.divergences]
    assert res.counts["plans"] == got["solves"]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_one_step_of_compensation_keeps_the_loop_bounded_under_a_4_ms_delay(tmp_path):
    from network.launcher import RunConfig, run

    base = dict(scenario="ch2-event", seed=0, steps=300, watchdog_s=30.0)
    off = run(RunConfig(out=str(tmp_path / "off"), network={"delay_ms": 4.0}, **base))
    on = run(RunConfig(out=str(tmp_path / "on"), network={"delay_ms": 4.0, "compensate_steps": 1}, **base))
    assert off["constraint_violations"] > 100            # today's loop diverges (measured)
    assert on["constraint_violations"] == 0 and on["Jp"] < 100.0 and off["Jp"] > 1e6


# -- verify ----------------------------------------------------------------------------------------------
def _golden(name: str) -> tuple[list, dict]:
    import copy

    from network.cli.verify import recording_format_version
    from recordings.make_golden import GOLDEN_DIR
    from recordings.mcap_io import read_recording

    rec = read_recording(GOLDEN_DIR / f"{name}.mcap")
    msgs = [(m.topic, m.log_time_ns, copy.deepcopy(m.data)) for m in rec.messages]
    return msgs, {"format_version": recording_format_version(rec.metadata), "schemas": rec.schemas}


def test_the_compensated_golden_verifies_and_a_forged_u_ahead_is_caught():
    from recordings.verify import verify_messages

    msgs, fmt = _golden("ch2-event-comp-delay-loss")
    assert verify_messages(msgs, tolerance=GOLDEN_TOLERANCE, **fmt).ok
    for topic, _ns, msg in msgs:
        if topic.endswith("/tx/uplink/measurement") and msg["u_ahead"]:
            msg["u_ahead"][0][0] += 0.5
            break
    res = verify_messages(msgs, tolerance=GOLDEN_TOLERANCE, **fmt)
    assert not res.ok and any("u_ahead" in d.field for d in res.divergences)
