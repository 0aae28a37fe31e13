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


def test_a_forwarded_message_is_validated_in_full_unless_it_came_through_the_trust_boundary():
    """Route: hand-made copies of the shim's forwarding (``forwarded_bytes``). Without access
    control (``checked=False``) a plan_rx of the wrong dimension, or with a field of the wrong
    type, is refused as :func:`decode` refuses it; from the shim under access control
    (``checked=True``) the same bytes are only parsed, and a good copy reads back the same
    either way. A payload that is not JSON, has an infinity or another type is refused both ways."""
    good = wire.plan_message(0, 0, 7.0, _plan())
    payload = wire.encode(good)
    fwd = wire.forwarded_bytes(payload, good, 0.0, 7.0, False)
    assert wire.decode_forwarded("plan_rx", fwd, 2, 1, checked=True) == wire.decode_forwarded(
        "plan_rx", fwd, 2, 1, checked=False) == wire.decode("plan_rx", fwd, 2, 1)
    wrong_dim = wire.forwarded_bytes(payload, good, 0.0, 7.0, False)  # read as m = 2
    with pytest.raises(MessageError, match="inputs"):
        wire.decode_forwarded("plan_rx", wrong_dim, 2, 2, checked=False)
    assert wire.decode_forwarded("plan_rx", wrong_dim, 2, 2, checked=True)["seq"] == 0
    bad_type = fwd.replace(b'"seq":0', b'"seq":"zero"')
    with pytest.raises(MessageError, match="seq"):
        wire.decode_forwarded("plan_rx", bad_type, 2, 1, checked=False)
    for broken in (b'{"type":"plan_rx",', fwd.replace(b'"vt":7.0', b'"vt":1e999'),
                   fwd.replace(b'"type":"plan_rx"', b'"type":"measurement_rx"')):
        for checked in (False, True):
            with pytest.raises(MessageError):
                wire.decode_forwarded("plan_rx", broken, 2, 1, checked=checked)
