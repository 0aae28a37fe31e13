"""Fuzz from the schemas, sent from each role's own credentials (issue 28, item 1).

Hypothesis builds messages from the declarations themselves (:data:`network.messages.SCHEMAS`,
:func:`messages_of`): every field as its schema declares it, numbers drawn from their range and
from its extremes -- the bounds, one past them, 2^64 - 1, -2^63 - 1, +-1e300, the largest and the
smallest floats -- and arrays of any small length. Each role (plant, controller, shim, recorder)
then puts its messages, mid-run, on the keys its role may put on (:func:`network.security.put_keys`),
from a session authenticated with its own credentials on a real secured ``ncs run``. The
shim's hops messages are packed from generated parts.

Messages the key's reader would accept are left out on the data keys (a node's well-formed lies
on its own keys are validation's limit, not its failure: README, Security); on the keys every role
may put on (``control/ready``, ``control/status``, ``control/where``) every generated message is
sent, the valid ones too: none of them is a verb there. The run must complete with its summary,
Jp must equal ``simulate``, ``ncs verify`` must pass, and each refused payload is counted by the
node that reads its key.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, assume, given, settings, strategies as st

from network import messages as wire
from network import security as sec
from network.keys import Keys
from network.nodes.runtime import pack_hops
from recordings.mcap_io import read_recording

sys.path.insert(0, str(Path(__file__).parent))
from test_insiders import RUN_ID, STEPS, insider_run, reference_jp  # noqa: E402,F401  (the fixture too)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

N, M = 2, 1  # ch2-event
KEYS = Keys(RUN_ID)
ROLES = ("plant", "controller", "shim", "recorder")
SHARED = {KEYS.control_ready, KEYS.root + "/control/status", KEYS.control_where}  # every role's, no verb


def _extremes(lo, hi, integer: bool) -> list:
    """The values a range is tried at: its bounds, one past each, and the far ends of JSON numbers."""
    out = [lo, hi, 0]
    if integer:
        out += [lo - 1, hi + 1, 2 ** 64 - 1, -2 ** 63 - 1, 2 ** 63]
    else:
        out += [-1.0, hi * 1.000001 if hi > 0 else 1.0, 1e300, -1e300, 5e-324, sys.float_info.max,
                -sys.float_info.max, wire.VT_MAX * 1.000001]
    return out


def messages_of(schema: dict) -> st.SearchStrategy:
    """Values of ``schema`` (the subset of JSON Schema in :data:`network.messages.SCHEMAS`),
    with every number drawn in its range or at its extremes (:func:`_extremes`)."""
    if "const" in schema:
        return st.just(schema["const"])
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    t = schema.get("type")
    if isinstance(t, list):
        return st.one_of([messages_of({**schema, "type": one}) for one in t])
    if t == "integer":
        lo, hi = schema.get("minimum", -2 ** 63), schema.get("maximum", 2 ** 63 - 1)
        return st.integers(lo, min(hi, lo + 10 ** 6)) | st.sampled_from(_extremes(lo, hi, True))
    if t == "number":
        lo, hi = schema.get("minimum", -sys.float_info.max), schema.get("maximum", sys.float_info.max)
        return (st.floats(lo, min(hi, 1e6), allow_nan=False, allow_infinity=False)
                | st.sampled_from(_extremes(lo, hi, False)))
    if t == "string":
        return st.text(max_size=8)
    if t == "boolean":
        return st.booleans()
    if t == "null":
        return st.none()
    if t == "array":
        return st.lists(messages_of(schema.get("items", {"type": "null"})), min_size=schema.get("minItems", 0),
                        max_size=3)
    if t == "object" and "properties" in schema:
        props = schema["properties"]
        required = list(schema.get("required", ()))
        optional = [k for k in props if k not in required]
        return st.fixed_dictionaries({k: messages_of(props[k]) for k in required},
                                     optional={k: messages_of(props[k]) for k in optional})
    if t == "object":
        return st.dictionaries(st.text(max_size=6), st.integers() | st.text(max_size=6), max_size=3)
    return st.none()


def _kind(key: str) -> str | None:
    """The message type read on ``key`` (None: none is)."""
    rel = key[len(KEYS.root) + 1:]
    if rel.startswith("control/"):
        return "control"
    by_key = {"tx/uplink/measurement": "measurement", "rx/uplink/measurement": "measurement_rx",
              "tx/downlink/plan": "plan", "rx/downlink/plan": "plan_rx", "shim/uplink/drop": "drop",
              "shim/downlink/drop": "drop", "controller/design": "design", "plant/telemetry": "telemetry"}
    if rel in by_key:
        return by_key[rel]
    last = rel.rpartition("/")[2]
    return last if last in ("event", "diag", "report") else None


def accepted(key: str, payload: bytes) -> bool:
    """Whether the reader of ``key`` takes ``payload`` (the checks every receiver makes)."""
    kind = _kind(key)
    try:
        msg = wire.decode(kind, payload, N, M, wire.run_limits(STEPS, 0.01))
        if kind == "design":
            wire.tables_from_design(msg, N)
    except wire.MessageError:
        return False
    return kind not in ("event", "diag", "report") or msg["node"] == key.rsplit("/", 2)[1]


def _role_keys(role: str) -> list[str]:
    keys = [k for k in sec.put_keys(KEYS, role) if "*" not in k and k != KEYS.control_exit]
    return sorted(keys)


def _hops() -> st.SearchStrategy:
    """A shim's hops message of one to three generated parts on the keys of a hop (or any key of the run)."""
    part_keys = [KEYS.tx_uplink, KEYS.rx_uplink, KEYS.tx_downlink, KEYS.rx_downlink, KEYS.drop_uplink,
                 KEYS.diag("controller"), KEYS.meta, KEYS.telemetry]
    part = st.sampled_from(part_keys).flatmap(
        lambda k: st.tuples(st.just(k), payload_for(k), st.none() | messages_of(wire.SCHEMAS["event"]["properties"]["vt"])))
    return st.lists(part, min_size=1, max_size=3).filter(
        lambda parts: not any(k != KEYS.meta and accepted(k, p) for k, p, _ in parts)).map(pack_hops)


def payload_for(key: str) -> st.SearchStrategy:
    kind = "meta" if key == KEYS.meta else _kind(key)
    return messages_of(wire.SCHEMAS[kind]).map(lambda m: json.dumps(m).encode())


PER_KEY = 6  # generated messages per key of each role


def _collect(role: str, key: str) -> list[tuple[str, str, bytes]]:
    """:data:`PER_KEY` generated messages of ``role`` on ``key`` (refused ones, but on the shared keys)."""
    mine: list = []

    @settings(max_examples=PER_KEY, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(payload=_hops() if key == KEYS.shim_hops else payload_for(key))
    def collect(payload):
        assume(key in SHARED or key == KEYS.shim_hops or not accepted(key, payload))
        mine.append((role, key, payload))

    collect()
    return mine


@pytest.fixture(scope="module")
def generated() -> list[tuple[str, str, bytes]]:
    """:data:`PER_KEY` messages per key of each role: refused ones on its data keys, any on the
    shared control keys."""
    out: list[tuple[str, str, bytes]] = []
    for role in ROLES:
        for key in _role_keys(role):
            out += _collect(role, key)
    return out


def test_the_generated_messages_reach_every_role_and_every_key_and_hold_extremes(generated):
    """Route: the generated list itself: each role sent on every key it may put on, and the
    extremes (beyond int64, beyond the virtual-time range) are among them."""
    for role in ROLES:
        assert {k for r, k, _ in generated if r == role} == set(_role_keys(role)), role
    text = b" ".join(p for _, _, p in generated)
    assert b"18446744073709551615" in text or b"9223372036854775808" in text
    assert b"1e+300" in text or b"1.8446744" in text


def test_a_live_run_with_each_roles_generated_messages_completes_equals_simulate_and_verifies(
        generated, tmp_path, capsys, reference_jp):
    code, summary, err = insider_run(tmp_path, generated, capsys)
    assert code == 0, err
    assert summary["steps"] == STEPS and summary["Jp"] == reference_jp
    rejected = summary["network"]["rejected"]
    sent = [(k, p) for _, k, p in generated if k not in SHARED]
    on = lambda *keys: sum(k in keys for k, _ in sent)  # noqa: E731
    # the readers of the link keys reject and count what they cannot take
    assert rejected["controller"] == on(KEYS.rx_uplink)
    assert rejected["plant"] == on(KEYS.rx_downlink, KEYS.drop_uplink, KEYS.drop_downlink, KEYS.design)
    assert summary["transmissions"]["uplink"]["rejected"] == on(KEYS.tx_uplink)
    assert summary["transmissions"]["downlink"]["rejected"] == on(KEYS.tx_downlink)
    rec = read_recording(summary["recording"])
    by_recorder = [m.data["detail"]["key"] for m in rec.on("recorder/event") if m.data["kind"] == "rejected"]
    for key in {k for k, _ in sent if k.rsplit("/", 1)[1] in ("event", "diag", "report", "telemetry", "design")}:
        assert by_recorder.count(key) >= on(key), key
    assert len(rec.on("controller/design")) == 1
    from network.cli import main as ncs

    assert ncs(["verify", summary["recording"]]) == 0
