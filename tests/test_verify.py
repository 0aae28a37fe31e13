"""`recordings.verify`: a recording re-drives a fresh controller and plant; divergences are named.

These tests use the messages a run over a perfect network records (built from the
single-process simulation by :func:`recordings.run_data.messages_from_trajectory`, with the
plant's ``plan_t`` and a shim report filled in as the plant and shim nodes write them), so
they need no processes; tests/test_golden.py verifies real ``ncs run`` recordings.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from controller.scenario import BUILTINS, builtin
from network.messages import FORMAT_VERSION
from plant.simulation import simulate
from recordings.run_data import messages_from_trajectory, wire_size
from recordings.verify import (
    RecordingError,
    first_difference,
    scenario_from_dict,
    verify_messages,
)


def _recording(name: str, steps: int = 60) -> list[tuple[str, int, dict]]:
    scn = builtin(name).replace(steps=steps)
    traj = simulate(scn)
    # each message its own object, as decoded from a file (the builder shares sent/delivered bodies)
    msgs = [(t, n, copy.deepcopy(m)) for t, n, m in messages_from_trajectory(scn, traj, scn.seed, run_id="t")]
    last, plan_t = 0, []
    triggers = set(traj.trigger_times)
    for t in range(steps):
        last = t if t in triggers else last
        plan_t.append(last)
    for _topic, _ns, m in msgs:
        if m["type"] == "telemetry":
            # perfect network: the plan in force is that of the last trigger (by hand, above)
            assert m["plan_t"] == plan_t[m["t0"]:m["t1"]]
    counts = {}
    for link, kind in (("uplink", "measurement"), ("downlink", "plan")):
        sent = [m for _t, _n, m in msgs if m["type"] == kind]
        counts[link] = {"sent": len(sent), "delivered": len(sent), "dropped": 0,
                        "bytes": sum(wire_size(m) for m in sent)}
    msgs.append(("ncs/t/shim/report", steps * 10_000_000, {"type": "report", "node": "shim", "vt": float(steps),
                                                           "data": counts}))
    return msgs


@pytest.fixture(scope="module")
def ch2_event() -> list[tuple[str, int, dict]]:
    return _recording("ch2-event")


def _first_plan(msgs: list, after_t: int) -> dict:
    return next(m for topic, _n, m in msgs if "/tx/downlink/" in topic and m["plan"]["t"] > after_t)


def test_a_faithful_recording_verifies_exactly(ch2_event):
    res = verify_messages(ch2_event, format_version=FORMAT_VERSION)
    assert res.ok, res.first.line()
    assert not res.incomplete
    assert res.counts["plans"] == sum(1 for t, _n, _m in ch2_event if "/tx/downlink/" in t)
    assert res.counts["states"] == 60


def test_one_altered_plan_value_fails_and_names_time_topic_field_and_values(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    plan = _first_plan(msgs, 10)
    recorded = plan["plan"]["inputs"][1][0] + 1e-9
    plan["plan"]["inputs"][1][0] = recorded
    res = verify_messages(msgs, format_version=FORMAT_VERSION)
    assert not res.ok
    d = next(d for d in res.divergences if d.check == "controller")
    assert d.topic == "ncs/t/tx/downlink/plan"
    assert d.field == f"seq={plan['seq']}:plan.inputs[1][0]"
    assert d.time == plan["plan"]["t"]
    assert d.recorded == recorded and d.replayed != recorded
    assert "plan.inputs[1][0]" in d.line() and f"t={plan['plan']['t']}" in d.line()


def test_a_tolerance_accepts_a_small_change_and_refuses_a_large_one(ch2_event):
    """``--tolerance`` is absolute below 1 and relative above: a cost moved by 1e-8 of itself
    (hand-computed) is within 1e-6 and beyond 1e-12."""
    msgs = copy.deepcopy(ch2_event)
    seq = _first_plan(msgs, 10)["seq"]
    for topic, _n, m in msgs:  # both hops, as a controller that decides differently would send it
        if "/downlink/" in topic and m.get("seq") == seq:
            m["plan"]["cost"] += 1e-8 * max(1.0, abs(m["plan"]["cost"]))
    assert verify_messages(msgs, format_version=FORMAT_VERSION, tolerance=1e-6).ok
    assert not verify_messages(msgs, format_version=FORMAT_VERSION, tolerance=1e-12).ok


def test_an_altered_state_fails_the_plant_check_at_that_step(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    tel = next(m for _t, _n, m in msgs if m["type"] == "telemetry")
    tel["x"][30][1] += 0.5
    res = verify_messages(msgs, format_version=FORMAT_VERSION)
    d = next(d for d in res.divergences if d.check == "plant")
    assert (d.time, d.field) == (30, "x[30][1]")


def test_an_altered_disturbance_is_not_the_seeds_realisation(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    tel = next(m for _t, _n, m in msgs if m["type"] == "telemetry")
    tel["w"][7][0] = 0.0
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "plant")
    assert (d.time, d.field) == (7, "w[7][0]")


def test_a_delivery_without_its_send_is_found(ch2_event):
    msgs = [item for item in ch2_event if not (item[0].endswith("tx/uplink/measurement") and item[2]["seq"] == 3)]
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "network")
    assert "without its send" in d.detail and d.field == "seq=3"


def test_a_delivery_that_differs_from_its_send_is_found(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    rx = next(m for t, _n, m in msgs if t.endswith("rx/uplink/measurement") and m["seq"] == 4)
    rx["x"][0] += 1.0
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "network")
    assert d.field == "seq=4.x[0]"


def test_a_delay_the_model_did_not_draw_is_found(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    rx = next(m for t, _n, m in msgs if t.endswith("rx/downlink/plan") and m["seq"] == 2)
    rx["hop"]["delay_ms"] = 3.0
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "network")
    assert d.field in ("seq=2.hop.vt_delivered", "seq=2.hop.delay_ms")


def test_log_times_going_backwards_on_a_channel_are_found(ch2_event):
    msgs = list(ch2_event)
    i, j = [k for k, item in enumerate(msgs) if item[0].endswith("tx/uplink/measurement")][5:7]
    msgs[i], msgs[j] = msgs[j], msgs[i]
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "recording")
    assert d.topic == "ncs/t/tx/uplink/measurement" and "backwards" in d.detail


def test_counts_that_differ_from_the_shims_counters_are_found(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    msgs[-1][2]["data"]["downlink"]["delivered"] += 1
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "recording")
    assert d.field == "data.downlink.delivered"


def test_a_recording_without_a_format_version_is_refused(ch2_event):
    with pytest.raises(RecordingError, match="format version"):
        verify_messages(ch2_event)


def test_a_recording_of_an_unknown_format_version_is_refused(ch2_event):
    with pytest.raises(RecordingError, match="format version 99"):
        verify_messages(ch2_event, format_version=99)


def test_a_recording_without_metadata_is_refused(ch2_event):
    with pytest.raises(RecordingError, match="no run metadata"):
        verify_messages([item for item in ch2_event if item[2]["type"] != "meta"], format_version=FORMAT_VERSION)


def test_the_scenario_comes_from_the_metadata_not_from_todays_defaults(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    meta = next(m for _t, _n, m in msgs if m["type"] == "meta")
    meta["scenario"]["Gamma"] = [[1.0]]  # a different design: its plans differ from the recorded ones
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "controller")
    assert d.time == 0


def test_a_truncated_recording_is_incomplete_and_its_prefix_verifies(ch2_event):
    msgs = [item for item in ch2_event if item[1] <= 40 * 10_000_000 and item[2]["type"] != "report"]
    msgs = [item for item in msgs if not (item[2]["type"] == "telemetry" and item[2]["t1"] > 40)]
    res = verify_messages(msgs, format_version=FORMAT_VERSION, truncated=True)
    assert res.incomplete and res.ok, res.first and res.first.line()


def test_a_chapter_3_recording_verifies():
    res = verify_messages(_recording("ch3-self", steps=40), format_version=FORMAT_VERSION)
    assert res.ok, res.first.line()


@pytest.mark.parametrize("name", sorted(BUILTINS))
def test_every_builtin_scenario_round_trips_through_its_recorded_metadata(name):
    scn = builtin(name)
    back = scenario_from_dict(json.loads(json.dumps(scn.to_dict())))
    assert back.to_dict() == scn.to_dict()
    assert set(back.options) == set(scn.options)


def test_first_difference_is_exact_by_default_and_names_the_path():
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, 2.0]}, "m", 0.0) is None
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, np.nextafter(2.0, 3.0)]}, "m", 0.0)[0] == "m.a[1]"
    assert first_difference({"a": "x"}, {"a": "y"}, "m", 1.0) == ("m.a", "x", "y")
    assert first_difference([1, 2], [1], "m", 0.0) == ("m (length)", 2, 1)


def test_a_recording_of_format_3_is_refused_with_what_to_do(ch2_event):
    with pytest.raises(RecordingError, match="format version 3.*re-record"):
        verify_messages(ch2_event, format_version=3)


def test_an_altered_trigger_table_fails_the_controller_check_and_names_the_field(ch2_event):
    msgs = copy.deepcopy(ch2_event)
    design = next(m for _t, _n, m in msgs if m["type"] == "design")
    design["tables"]["facets"][2]["S"][1][3] += 1e-12
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "controller")
    assert d.topic == "ncs/t/controller/design" and d.field == "tables.facets[2].S[1][3]"


def test_a_recording_without_its_design_message_fails_the_controller_check(ch2_event):
    msgs = [item for item in copy.deepcopy(ch2_event) if item[2]["type"] != "design"]
    d = next(d for d in verify_messages(msgs, format_version=FORMAT_VERSION).divergences if d.check == "controller")
    assert d.field == "tables" and "design message" in d.detail


def test_event_plans_carry_lambda_and_no_halfspaces(ch2_event):
    plans = [m["plan"] for t, _n, m in ch2_event if "/tx/downlink/" in t and m["plan"]["kind"] == "event"]
    assert plans and all("G" not in p and len(p["lam"]) == 1 for p in plans)


def test_a_run_whose_controller_came_from_a_factory_is_not_re_solved_with_the_scenarios(ch2_event):
    """A run made with ``--controller-factory`` names it in its metadata record: verify without
    one refuses in a line naming it, instead of re-driving the scenario's controller (which, for
    another law, "diverges" at its first design message, as ``ncs verify`` did before)."""
    with pytest.raises(RecordingError, match=r"--controller-factory /x/lqr\.py:gain.*ncs verify --controller-factory"):
        verify_messages(ch2_event, format_version=FORMAT_VERSION, recorded_factory=lambda: "/x/lqr.py:gain")


def test_a_factory_other_than_the_runs_is_noted_and_the_runs_own_is_not(ch2_event):
    """The note names both when the factory given is not the one the run recorded (here the
    scenario's own controller under a factory's name, so the plans still agree), and there is
    none when it is the same."""
    res = verify_messages(ch2_event, format_version=FORMAT_VERSION, factory="controller.registry:build_controller",
                          recorded_factory=lambda: None)
    assert res.ok, res.first.line()
    assert res.notes == ["re-solved with --controller-factory controller.registry:build_controller; "
                         "the run's controller was the scenario's"]
    same = verify_messages(ch2_event, format_version=FORMAT_VERSION, factory="/x/lqr.py:gain",
                           recorded_factory="/x/lqr.py:gain")
    assert same.ok and same.notes == []


def test_verify_file_loads_a_relative_factory_and_re_solves_with_it(monkeypatch):
    """``verify_file`` with ``FILE.py:CALLABLE`` relative to the working directory, on the event
    golden (recorded with the scenario's controller): the fixed gain of
    tests/test_run_multiprocess.py is another law, so the controller check diverges (its design
    message has no tables) and the note names both; the same golden with the registry's builder
    by module name agrees. The file's own error is bad input in one line."""
    from pathlib import Path

    from controller.errors import UsageError
    from network.cli.verify import verify_file
    from recordings.make_golden import GOLDEN_DIR, GOLDEN_TOLERANCE

    root = Path(__file__).resolve().parent.parent
    monkeypatch.chdir(root)
    other = verify_file(GOLDEN_DIR / "ch2-event.mcap", GOLDEN_TOLERANCE, factory="tests/test_run_multiprocess.py:fixed_gain")
    assert not other.ok and other.first.check == "controller" and other.first.time == 0
    assert other.notes == [f"re-solved with --controller-factory {root / 'tests/test_run_multiprocess.py'}:fixed_gain; "
                           "the run's controller was the scenario's"]
    same = verify_file(GOLDEN_DIR / "ch2-event.mcap", GOLDEN_TOLERANCE, factory="controller.registry:build_controller")
    assert same.ok, same.first.line()


def test_a_factory_file_that_does_not_load_is_bad_input(tmp_path):
    """A syntax error in the factory's file: a one-line UsageError (exit 2), not a traceback."""
    from controller.errors import UsageError
    from network.cli.verify import verify_file
    from recordings.make_golden import GOLDEN_DIR

    bad = tmp_path / "bad.py"
    bad.write_text("def f(:\n")
    with pytest.raises(UsageError, match=r"bad\.py:f: does not load: SyntaxError"):
        verify_file(GOLDEN_DIR / "ch2-event.mcap", factory=f"{bad}:f")
