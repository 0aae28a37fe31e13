"""Property-based fuzzing of a live run (issue 12): hypothesis generates payloads -- arbitrary
JSON, arbitrary bytes, and valid messages with one field replaced or removed -- and a foreign
Zenoh peer puts each on a key that a node (or the launcher) subscribes to, while the run goes
on. Real processes, real sessions, a real MCAP file.

Valid messages are left out (``assume``): putting those is forging, which the access control of
issue 12 item 1 stops; here every payload must be rejected. The run must end normally, the
recording must verify, and every payload must be accounted for as a rejection.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, assume, given, settings, strategies as st

from network import messages as wire
from network.cli import main as ncs
from network.launcher import RunConfig
from recordings.mcap_io import read_recording

sys.path.insert(0, str(Path(__file__).parent))
from test_robustness import LiveRun  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

N, M = 2, 1  # ch2-event
_PLAN = {"t": 0, "inputs": [[0.0]], "nominal": [[0.0, 0.0], [0.0, 0.0]], "sample_after": 1, "kind": "scheduled",
         "lam": [], "cost": 0.0, "status": "optimal", "iterations": 0, "note": ""}
_HOP = {"delay_ms": 0.0, "vt_delivered": 0.0, "late": False}
_MEAS = wire.measurement(0, 0, 0.0, [0.0, 0.0], "initial")
_PLAN_MSG = {"type": "plan", "seq": 0, "answers": 0, "vt": 0.0, "plan": _PLAN}
# key (relative to ncs/<run>/) -> a valid message of that key, to be damaged
TEMPLATES = {
    "tx/uplink/measurement": _MEAS,
    "rx/uplink/measurement": {**_MEAS, "type": "measurement_rx", "hop": _HOP},
    "tx/downlink/plan": _PLAN_MSG,
    "rx/downlink/plan": {**_PLAN_MSG, "type": "plan_rx", "hop": _HOP},
    "shim/uplink/drop": {"type": "drop", "link": "uplink", "seq": 0, "answers": 0, "vt": 0.0, "model": "x"},
    "shim/downlink/drop": {"type": "drop", "link": "downlink", "seq": 0, "answers": 0, "vt": 0.0, "model": "x"},
    "controller/design": wire.design_message("controller", None),
    "plant/telemetry": {"type": "telemetry", "t0": 0, "t1": 1, "x": [[0.0, 0.0]], "x_next": [0.0, 0.0],
                        "u": [[0.0]], "w": [[0.0, 0.0]], "trigger": [None], "source": ["plan"], "plan_t": [0],
                        "meas_sent": 0, "answers": 0},
    "plant/report": wire.report("plant", 0.0, {}),
    "controller/event": wire.event("controller", 0.0, "x"),
    "control/go": wire.control("plant", verb="go"),
    "control/stop": wire.control("*", verb="stop"),
    "control/exit": wire.control("*", verb="exit"),
    "control/ready": wire.control("plant", verb="ready"),
    "control/status": wire.control("plant", verb="status", doing="x"),
}
_KIND = {"tx/uplink/measurement": "measurement", "rx/uplink/measurement": "measurement_rx",
         "tx/downlink/plan": "plan", "rx/downlink/plan": "plan_rx", "shim/uplink/drop": "drop",
         "shim/downlink/drop": "drop", "controller/design": "design", "plant/telemetry": "telemetry",
         "plant/report": "report", "controller/event": "event"}

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@st.composite
def damaged(draw, template: dict) -> bytes:
    """``template`` with one field (or one field of its plan) replaced by any JSON value, or removed."""
    msg = json.loads(json.dumps(template))
    target = msg["plan"] if "plan" in msg and draw(st.booleans()) else msg
    field = draw(st.sampled_from(sorted(target) + ["extra"]))
    if draw(st.booleans()) and field in target:
        del target[field]
    else:
        target[field] = draw(json_values)
    return json.dumps(msg).encode()


payloads = st.sampled_from(sorted(TEMPLATES)).flatmap(lambda rel: st.tuples(st.just(rel), st.one_of(
    damaged(TEMPLATES[rel]),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.binary(max_size=64),
)))


def _valid(rel: str, payload: bytes) -> bool:
    """Whether ``payload`` is a message the reader of ``rel`` would accept (a forgery, not a fault)."""
    try:
        if rel.startswith("control/"):
            wire.validate("control", wire.parse(payload))
            return True
        msg = wire.decode(_KIND[rel], payload, N, M)
        return msg.get("node", rel.split("/")[0]) == rel.split("/")[0]
    except wire.MessageError:
        return False


GENERATED: list[tuple[str, bytes]] = []


@settings(max_examples=40, deadline=None, database=None, phases=[Phase.generate],
          suppress_health_check=list(HealthCheck))
@given(item=payloads)
def test_generated_payloads_are_refused_by_the_readers_of_their_keys(item):
    """Each generated payload is refused by the checks of its key's reader (and kept for the run below)."""
    rel, payload = item
    assume(not _valid(rel, payload))
    GENERATED.append((rel, payload))


def test_a_live_run_with_the_generated_payloads_ends_normally_rejects_each_and_verifies(tmp_path):
    """Route: a real run of ch2-event (thesis controller, 2000 steps); once its first telemetry
    is out, the foreign peer puts every payload generated above on its key (open sessions, as in
    tests/test_robustness.py). The run completes; each node rejects and counts exactly the
    payloads on its keys, the recorder lists those on the other keys it reads, the launcher
    counts those on its keys, and ``ncs verify`` re-drives the recording exactly."""
    sent = list(GENERATED)
    assert len(sent) >= 30
    cfg = RunConfig(scenario="ch2-event", steps=2000, out=str(tmp_path), run_id="fuzz", watchdog_s=60.0)
    with LiveRun(cfg) as live:
        for rel, payload in sent:
            live.put(rel, payload)
    assert live.error is None, live.error
    got = live.summary
    assert got["steps"] == 2000
    rec = read_recording(got["recording"])
    rejected = [m.data["detail"]["key"].split("/", 2)[2] for m in rec.on("recorder/event")
                if m.data["kind"] == "rejected"]
    # link keys: their reader rejects and counts them (the recorder takes the links from the shim)
    readers = {"tx/uplink/measurement": "shim", "tx/downlink/plan": "shim", "rx/uplink/measurement": "controller",
               "rx/downlink/plan": "plant", "shim/uplink/drop": "plant", "shim/downlink/drop": "plant",
               "controller/design": "plant"}
    for node in ("plant", "controller", "shim"):
        assert got["network"]["rejected"][node] == sum(readers.get(rel) == node for rel, _ in sent), node
    others = [rel for rel, _ in sent if rel not in readers or rel == "controller/design"]
    others = [rel for rel in others if not rel.startswith("control/")]
    assert all(rejected.count(rel) >= others.count(rel) for rel in set(others))
    launcher_keys = ("control/ready", "control/status", "plant/report", "plant/telemetry")
    assert got.get("launcher_rejected", 0) == sum(rel in launcher_keys for rel, _ in sent)
    assert ncs(["verify", got["recording"]]) == 0
