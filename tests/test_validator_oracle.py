"""The fast message checker agrees with ``jsonschema`` on corrupted messages (property-based).

Route: ``jsonschema``'s Draft 2020-12 validator on the same declaration is the oracle; the
fast checker (``network.messages.validate``: the generated code that decides, and the
interpreter that names the failing field) must accept exactly what it accepts. The valid
messages are those a real closed loop records (ch2-event and ch3-self, 40 steps, through
``recordings.run_data.messages_from_trajectory``); hypothesis corrupts one field at a time:
a wrong type, a non-integral float where an integer belongs, a negative number, a missing
key, an extra key, NaN.
"""

from __future__ import annotations

import copy
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.scenario import builtin
from network import messages as wire
from network.messages import MessageError
from plant.simulation import simulate
from recordings.run_data import messages_from_trajectory


def _samples() -> list[tuple[str, dict]]:
    out = []
    for name in ("ch2-event", "ch3-self"):
        scn = builtin(name).replace(steps=40)
        msgs = messages_from_trajectory(scn, simulate(scn, seed=0, steps=40), 0)
        seen: set[str] = set()
        for _topic, _ns, msg in msgs:
            kind = msg.get("type")
            if kind in wire.SCHEMAS and (kind, name) not in seen:
                seen.add((kind, name))
                out.append((kind, msg))
    return out


SAMPLES = _samples()


def _paths(v, prefix=()):
    """Every path to a dict key or list entry inside ``v``."""
    if isinstance(v, dict):
        for k, e in v.items():
            yield prefix + (k,)
            yield from _paths(e, prefix + (k,))
    elif isinstance(v, list):
        for i, e in enumerate(v[:3]):  # the first entries stand for the rest
            yield prefix + (i,)
            yield from _paths(e, prefix + (i,))


def _get(v, path):
    for p in path:
        v = v[p]
    return v


def _corrupt(msg: dict, path: tuple, how: str) -> dict | None:
    bad = copy.deepcopy(msg)
    parent, key = _get(bad, path[:-1]), path[-1]
    old = parent[key]
    if how == "type":
        parent[key] = "seven" if not isinstance(old, str) else 7
    elif how == "non-integral":
        if type(old) is not int or isinstance(old, bool):
            return None
        parent[key] = old + 0.5
    elif how == "negative":
        if type(old) not in (int, float) or isinstance(old, bool):
            return None
        parent[key] = -abs(old) - 1
    elif how == "missing":
        if not isinstance(parent, dict):
            return None
        del parent[key]
    elif how == "extra":
        if not isinstance(old, dict):
            return None
        old["zz_extra"] = 1
    elif how == "nan":
        if type(old) not in (int, float) or isinstance(old, bool):
            return None
        parent[key] = math.nan
    return bad


def _verdict(check, kind: str, msg: dict) -> bool:
    try:
        check(kind, msg)
    except MessageError:
        return False
    return True


def test_every_sample_is_valid_for_both_checkers():
    """Route: the oracle accepts what a real run sends; so must the fast checker."""
    kinds = {k for k, _ in SAMPLES}
    assert {"measurement", "plan", "telemetry"} <= kinds
    for kind, msg in SAMPLES:
        assert _verdict(wire.validate_strict, kind, msg) and _verdict(wire.validate, kind, msg), kind


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_fast_checker_refuses_exactly_what_jsonschema_refuses(data):
    """Route: jsonschema's verdict on the same corrupted message (module docstring)."""
    kind, msg = data.draw(st.sampled_from(SAMPLES), label="sample")
    paths = list(_paths(msg))
    path = data.draw(st.sampled_from(paths), label="path")
    how = data.draw(st.sampled_from(["type", "non-integral", "negative", "missing", "extra", "nan"]), label="how")
    bad = _corrupt(msg, path, how)
    if bad is None:
        return
    # NaN is not JSON: what a sloppy sender writes (Python's json emits the token NaN) must
    # not pass the receiving side's decode, whatever the field (the oracle knows no NaN)
    if how == "nan":
        with pytest.raises(MessageError):
            wire.decode(kind, json.dumps(bad).encode())
        return
    oracle = _verdict(wire.validate_strict, kind, bad)
    assert _verdict(wire.validate, kind, bad) == oracle, (kind, path, how)
    # validate() decides with the generated code and names the field with the interpreter: both agree
    assert wire._PASSES[kind](bad) == oracle == _verdict(_interpreted, kind, bad), (kind, path, how)


def _interpreted(kind: str, msg: dict) -> None:
    wire._CHECKERS[kind](msg, "")


def test_a_non_integral_float_is_not_an_integer():
    """Route: jsonschema refuses seq = 1.5 (1.5 is no integer; 1.0 is, in JSON Schema)."""
    kind, msg = next((k, m) for k, m in SAMPLES if k == "measurement")
    for value, ok in ((1.5, False), (1.0, True), (2, True)):
        bad = {**msg, "seq": value}
        assert _verdict(wire.validate_strict, kind, bad) is ok
        assert _verdict(wire.validate, kind, bad) is ok
