"""Wire messages: declared once, validated fast, the same verdicts as jsonschema."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.plan import Plan
from controller.polytope import Zonotope
from controller.trigger_sets import trigger_tables
from network import messages as wire
from network.messages import MessageError

# small hand-made trigger tables (2-D, v = 1, N = 4): a facet route
_TABLES = trigger_tables(np.array([[1.1, 1.0], [0.0, 1.3]]),
                         [np.array([[0.6, 0.5], [-0.5, 0.3]]), np.array([[0.9, 0.6], [-0.1, 0.8]])],
                         Zonotope(np.diag([0.2, 0.1]), np.zeros(2)), 4)


def _plan() -> Plan:
    rng = np.random.default_rng(0)
    H = 4
    return Plan(t=7, inputs=rng.normal(size=(H, 1)), nominal=rng.normal(size=(H + 1, 2)), kind="event",
                trigger=_TABLES, lam=np.array([0.25]), cost=1.5, status="optimal", iterations=12, note="x-block")


def _tables_back() -> object:
    msg = wire.decode("design", wire.encode(wire.design_message("controller", _TABLES)))
    return wire.tables_from_design(msg, 2)


def test_plan_round_trips_bit_for_bit():
    p = _plan()
    msg = wire.decode("plan", wire.encode(wire.plan_message(3, 2, 7.0, p)), 2, 1)
    q = wire.plan_from_wire(msg["plan"], 2, 1, _tables_back())
    assert np.array_equal(q.inputs, p.inputs) and np.array_equal(q.nominal, p.nominal)
    assert np.array_equal(q.lam, p.lam)
    assert all(np.array_equal(a, b) for a, b in zip(q.G, p.G)) and all(np.array_equal(a, b) for a, b in zip(q.g, p.g))
    assert len(q.G) == 3
    assert (q.t, q.kind, q.cost, q.status, q.iterations, q.note) == (p.t, p.kind, p.cost, p.status, p.iterations, p.note)


def test_event_plan_carries_no_halfspaces():
    body = wire.plan_message(3, 2, 7.0, _plan())["plan"]
    assert "G" not in body and "g" not in body and body["lam"] == [0.25]


def test_design_message_round_trips_the_tables_exactly():
    T = _tables_back()
    assert T.route == _TABLES.route and T.floats == _TABLES.floats
    for a, b in zip(T.NA + T.S, _TABLES.NA + _TABLES.S):
        assert np.array_equal(a, b)
    wire.validate_strict("design", wire.design_message("controller", _TABLES))
    wire.validate_strict("design", wire.design_message("controller", None))
    assert wire.tables_from_design(wire.design_message("controller", None)) is None


def test_event_plan_without_tables_is_refused():
    body = wire.plan_message(3, 2, 7.0, _plan())["plan"]
    with pytest.raises(MessageError, match="design"):
        wire.plan_from_wire(body, 2, 1, None)


def test_design_of_another_dimension_is_refused():
    msg = wire.decode("design", wire.encode(wire.design_message("controller", _TABLES)))
    with pytest.raises(MessageError, match="tables.n"):
        wire.tables_from_design(msg, 3)


def test_forwarded_bytes_equal_reencoding():
    m = wire.plan_message(3, 2, 7.0, _plan())
    assert wire.forwarded_bytes(wire.encode(m), m, 2.5, 7.25, True) == wire.encode(wire.forwarded(m, 2.5, 7.25, True))


def _bad_variants():
    meas = wire.measurement(0, 0, 0.0, np.array([1.0, 2.0]), "initial")
    plan = wire.plan_message(0, 0, 0.0, _plan())
    yield "measurement", {**meas, "seq": "seven"}
    yield "measurement", {**meas, "reason": "bored"}
    yield "measurement", {**meas, "extra": 1}
    yield "measurement", {k: v for k, v in meas.items() if k != "x"}
    yield "measurement", {**meas, "x": [1.0, "2"]}
    yield "measurement", {**meas, "t": -1}
    bad = json.loads(json.dumps(plan))
    bad["plan"]["kind"] = "sometimes"
    yield "plan", bad
    bad = json.loads(json.dumps(plan))
    bad["plan"]["inputs"] = []
    yield "plan", bad
    bad = json.loads(json.dumps(plan))
    bad["plan"]["lam"] = [1.0, None]
    yield "plan", bad
    bad = json.loads(json.dumps(plan))
    bad["plan"]["G"] = []
    yield "plan", bad
    design = wire.design_message("controller", _TABLES)
    bad = json.loads(json.dumps(design))
    bad["tables"]["route"] = "vertices"
    yield "design", bad
    bad = json.loads(json.dumps(design))
    bad["tables"]["facets"][0]["NA"][0] = [1.0, "x"]
    yield "design", bad
    bad = json.loads(json.dumps(design))
    del bad["tables"]["N"]
    yield "design", bad


@pytest.mark.parametrize("kind,msg", list(_bad_variants()))
def test_fast_checker_refuses_what_jsonschema_refuses_on_hand_picked_messages(kind, msg):
    """Hand-picked corruptions; the property-based comparison is tests/test_validator_oracle.py."""
    with pytest.raises(MessageError):
        wire.validate_strict(kind, msg)
    with pytest.raises(MessageError):
        wire.validate(kind, msg)


def test_fast_checker_accepts_what_jsonschema_accepts_on_hand_picked_messages():
    """Hand-picked valid messages; real runs' messages are in tests/test_validator_oracle.py."""
    for kind, msg in (("measurement", wire.measurement(0, 0, 0.0, np.array([1.0, 2.0]), "initial")),
                      ("plan", wire.plan_message(0, 0, 0.0, _plan())),
                      ("design", wire.design_message("controller", _TABLES)),
                      ("event", wire.event("plant", 1.0, "fallback", rule="hold")),
                      ("drop", {"type": "drop", "link": "uplink", "seq": 1, "answers": 1, "vt": 2.0, "model": "x"})):
        wire.validate_strict(kind, msg)
        assert wire.validate(kind, msg) is msg


def test_wrong_dimension_is_refused_with_the_field_named():
    with pytest.raises(MessageError, match="x"):
        wire.decode("measurement", wire.encode(wire.measurement(0, 0, 0.0, np.zeros(3), "initial")), 2, 1)
    with pytest.raises(MessageError, match="inputs"):
        wire.decode("plan", wire.encode(wire.plan_message(0, 0, 0.0, _plan())), 2, 2)


def test_nan_and_infinity_are_refused_on_both_sides():
    with pytest.raises(MessageError):
        wire.encode(wire.measurement(0, 0, 0.0, np.array([np.nan, 1.0]), "initial"))
    with pytest.raises(MessageError, match="NaN"):
        wire.decode("measurement", b'{"type":"measurement","seq":0,"t":0,"vt":0.0,"x":[NaN,1.0],'
                                   b'"reason":"initial","resend":0}', 2, 1)
    with pytest.raises(MessageError):
        wire.validate("measurement", {**wire.measurement(0, 0, 0.0, np.ones(2), "initial"), "x": [float("inf"), 1.0]})


def test_message_of_another_type_or_not_json_is_refused():
    with pytest.raises(MessageError, match="expected a plan"):
        wire.decode("plan", wire.encode(wire.measurement(0, 0, 0.0, np.ones(2), "initial")))
    with pytest.raises(MessageError, match="not JSON"):
        wire.decode("plan", b'{"type": "plan", ')


def test_a_forwarded_message_is_validated_in_full_the_shims_copies_too():
    """Route: hand-made copies of the shim's forwarding (``forwarded_bytes``). The shim is not
    trusted (issue 28): its copy of a plan of the wrong dimension, with a field of the wrong
    type, without its fields or beyond a range is refused as any message is; a good copy reads
    back as the sender's message with its hop."""
    good = wire.plan_message(0, 0, 7.0, _plan())
    payload = wire.encode(good)
    fwd = wire.forwarded_bytes(payload, good, 0.0, 7.0, False)
    assert wire.decode("plan_rx", fwd, 2, 1) == {**good, "type": "plan_rx",
                                                  "hop": {"delay_ms": 0.0, "vt_delivered": 7.0, "late": False}}
    with pytest.raises(MessageError, match="inputs"):
        wire.decode("plan_rx", fwd, 2, 2)  # read as m = 2
    for broken, field in ((fwd.replace(b'"seq":0', b'"seq":"zero"'), "seq"), (b'{"type":"plan_rx"}', "seq"),
                          (fwd.replace(b'"vt":7.0', b'"vt":-1'), "vt"),
                          (fwd.replace(b'"seq":0', b'"seq":18446744073709551615'), "seq"),
                          (fwd.replace(b'"vt_delivered":7.0', b'"vt_delivered":1e300'), "vt_delivered")):
        with pytest.raises(MessageError, match=field):
            wire.decode("plan_rx", broken, 2, 1)
    for broken in (b'{"type":"plan_rx",', fwd.replace(b'"vt":7.0', b'"vt":1e999'),
                   fwd.replace(b'"type":"plan_rx"', b'"type":"measurement_rx"')):
        with pytest.raises(MessageError):
            wire.decode("plan_rx", broken, 2, 1)


def test_every_number_of_every_schema_has_a_minimum_and_a_maximum():
    """Route: a walk of :data:`network.messages.SCHEMAS` (the declarations, not the checker):
    every ``number`` and ``integer`` field declares both bounds; integers stay within int64;
    virtual times start at 0 and end where MCAP's log time (2^64 ns) ends at a 1 s period."""
    found = []

    def walk(sc, path):
        if isinstance(sc, dict):
            types = sc.get("type")
            types = (types,) if isinstance(types, str) else tuple(types or ())
            if {"number", "integer"} & set(types):
                found.append(path)
                assert "minimum" in sc and "maximum" in sc, path
                if "integer" in types:
                    assert -2 ** 63 <= sc["minimum"] and sc["maximum"] <= 2 ** 63 - 1, path
                if path.endswith(("vt", "vt_delivered")):
                    assert sc["minimum"] == 0 and sc["maximum"] * 1e9 <= 2 ** 64, path
            for k, v in sc.items():
                walk(v, f"{path}.{k}")
        elif isinstance(sc, list):
            for i, v in enumerate(sc):
                walk(v, f"{path}[{i}]")

    for name, schema in wire.SCHEMAS.items():
        walk(schema, name)
    assert len(found) > 40


def test_the_runs_limits_refuse_a_step_or_a_time_beyond_the_run():
    """Route: :func:`network.messages.run_limits` of a 100-step run at 10 s with d = 2, against
    hand-picked messages: step 102 is the last a plan may start at (99 + d, with t1 = 100 the
    last telemetry end); a vt whose log time at 10 s passes 2^64 ns is refused, one below is not
    (the schemas' own bound, at 1 s, is ten times higher)."""
    lim = wire.run_limits(100, 10.0, 2)
    assert lim.t_max == 102 and lim.vt_max == pytest.approx(2 ** 64 / 1e9 / 10.0, rel=1e-9)
    assert wire.run_limits(100, 0.01).vt_max == wire.VT_MAX
    meas = wire.measurement(0, 99, 99.0, np.zeros(2), "initial")
    wire.validate("measurement", meas, 2, 1, lim)
    with pytest.raises(MessageError, match="field t: 103 is beyond the run's last step 102"):
        wire.validate("measurement", {**meas, "t": 103}, 2, 1, lim)
    with pytest.raises(MessageError, match="beyond the run's last loggable time"):
        wire.validate("measurement", {**meas, "vt": 2e9}, 2, 1, lim)
    wire.validate("measurement", {**meas, "vt": 1.8e9}, 2, 1, lim)
    wire.validate("measurement", {**meas, "vt": 2e9}, 2, 1)
    ev = wire.event("plant", 1e300, "x")
    with pytest.raises(MessageError, match="maximum"):
        wire.validate("event", ev)
