"""Wire messages: declared once, validated fast, the same verdicts as jsonschema."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.plan import Plan
from network import messages as wire
from network.messages import MessageError


def _plan() -> Plan:
    rng = np.random.default_rng(0)
    H = 4
    return Plan(t=7, inputs=rng.normal(size=(H, 1)), nominal=rng.normal(size=(H + 1, 2)), kind="event",
                G=tuple(rng.normal(size=(6, 2)) for _ in range(H - 1)),
                g=tuple(rng.random(6) for _ in range(H - 1)), lam=np.array([0.25]), cost=1.5,
                status="optimal", iterations=12, note="x-block")


def test_plan_round_trips_bit_for_bit():
    p = _plan()
    msg = wire.decode("plan", wire.encode(wire.plan_message(3, 2, 7.0, p)), 2, 1)
    q = wire.plan_from_wire(msg["plan"], 2, 1)
    assert np.array_equal(q.inputs, p.inputs) and np.array_equal(q.nominal, p.nominal)
    assert all(np.array_equal(a, b) for a, b in zip(q.G, p.G)) and all(np.array_equal(a, b) for a, b in zip(q.g, p.g))
    assert (q.t, q.kind, q.cost, q.status, q.iterations, q.note) == (p.t, p.kind, p.cost, p.status, p.iterations, p.note)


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
    bad["plan"]["G"][0][0] = [1.0, None]
    yield "plan", bad


@pytest.mark.parametrize("kind,msg", list(_bad_variants()))
def test_fast_checker_refuses_what_jsonschema_refuses(kind, msg):
    with pytest.raises(MessageError):
        wire.validate_strict(kind, msg)
    with pytest.raises(MessageError):
        wire.validate(kind, msg)


def test_fast_checker_accepts_what_jsonschema_accepts():
    for kind, msg in (("measurement", wire.measurement(0, 0, 0.0, np.array([1.0, 2.0]), "initial")),
                      ("plan", wire.plan_message(0, 0, 0.0, _plan())),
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
