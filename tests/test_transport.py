"""The transport of ``ncs run``: who hears which hop, and the real-time deadline count.

The recorder and the launcher are off the link keys (network/nodes/recorder.py): the shim hands
the recorder the hops of each transmission, and the controller's diagnostic attached to its
plan, in one message. These tests check, with real processes
and real Zenoh sessions, that the recording still holds both sides of every hop, and that
``--realtime`` counts the answers that arrive after their actuation instant.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from controller.plan import Decision, Plan
from network import messages as wire
from network.launcher import RunConfig, run
from network.messages import MessageError
from network.nodes.runtime import HopBatch, pack_hops, unpack_hops
from recordings.mcap_io import read_recording

HERE = Path(__file__).resolve()
SLOW_CALLS = (2, 4)  # the decisions (1-based) the slow controller takes longer than a period over
PERIOD_MS = 150.0  # long, so that on a loaded machine an ordinary answer is still in time
SLOW_S = 0.25  # > 0.9 x 150 ms: its answer arrives after the actuation instant, before the 10-step resend


class SlowSometimes:
    """u = sat(K x) over 3-step scheduled plans; decisions number 2 and 4 sleep 250 ms first."""

    K = np.array([[-0.4991, -0.9546]])
    terminal_reading = None

    def __init__(self, scn) -> None:
        self.A, self.B = scn.A, scn.B
        self.calls = 0

    def reset(self) -> None:
        pass

    def trigger_tables(self) -> None:
        return None

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        self.calls += 1
        if self.calls in SLOW_CALLS:
            time.sleep(SLOW_S)
        xs, us = [np.asarray(x, float)], []
        for _ in range(3):
            u = np.clip(self.K @ xs[-1], -5.0, 5.0)
            us.append(u)
            xs.append(self.A @ xs[-1] + self.B @ u)
        return Decision(Plan(t=t, inputs=np.array(us), nominal=np.array(xs), kind="scheduled"), 0.0)


def slow_sometimes(scn) -> SlowSometimes:
    return SlowSometimes(scn)


def test_hops_pack_and_unpack_to_the_same_parts_and_refuse_a_torn_message():
    """Route: the parts put in come out unchanged; a truncated message is refused."""
    parts = [("ncs/r/tx/uplink/measurement", b'{"a":1}', 3.0), ("ncs/r/rx/uplink/measurement", b"xyz" * 50, 3.25),
             ("ncs/r/tx/downlink/plan", b"", None)]
    data = pack_hops(parts)
    assert unpack_hops(data) == parts
    with pytest.raises(MessageError):
        unpack_hops(data[:-5])


def test_transmissions_hops_go_to_the_recorder_together():
    """Route: by hand. An uplink's parts wait; the downlink's (or a rejected message's) go out
    with them in one message, in the order given; a long run of uplinks with no answer goes out
    at the limit; what waits at the end is taken; nothing held, nothing sent; with ``per`` = 3,
    three transmissions go in one message."""
    up = [("tx/up", b"m", 1.0), ("rx/up", b"mm", 1.0)]
    down = [("tx/down", b"p", 1.0), ("rx/down", b"pp", 1.0), ("diag", b"d", None)]
    batch = HopBatch(limit=5)
    assert batch.add(up, "uplink") is None
    assert unpack_hops(batch.add(down, "downlink")) == up + down
    assert batch.take() is None
    assert batch.add(up, "uplink") is None
    assert unpack_hops(batch.add([("tx/up", b"x", None)], None)) == up + [("tx/up", b"x", None)]
    assert batch.add(up, "uplink") is None and batch.add(up, "uplink") is None
    third = batch.add(up, "uplink")  # 6 parts >= 5: out
    assert unpack_hops(third) == up * 3
    assert batch.add(up, "uplink") is None and unpack_hops(batch.take()) == up and batch.take() is None
    # three transmissions a message: the third answer sends all three, in order
    batch = HopBatch(per=3, limit=100)
    assert all(batch.add(p, link) is None for p, link in ((up, "uplink"), (down, "downlink")) * 2)
    assert batch.add(up, "uplink") is None
    assert unpack_hops(batch.add(down, "downlink")) == (up + down) * 3
    assert batch.take() is None


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_recording_holds_both_sides_of_every_hop_under_delay_and_loss(tmp_path):
    """Route: the shim's own counters (its report) and the forwarded copy rebuilt from each tx.

    Every uplink measurement sent is recorded on tx and, delivered or dropped, on rx or as a
    drop notice; every plan likewise; each rx payload is the shim's copy of its tx payload.
    """
    got = run(RunConfig(scenario="ch2-event", steps=80, out=str(tmp_path), controller_factory=f"{HERE}:slow_sometimes",
                        network={"delay_ms": 4.0, "jitter_ms": 3.0, "loss": 0.15}, watchdog_s=10.0))
    rec = read_recording(got["recording"])
    shim = next(m.data["data"] for m in rec.on("shim/report"))["links"]
    for link, tx, rx in (("uplink", "tx/uplink/measurement", "rx/uplink/measurement"),
                         ("downlink", "tx/downlink/plan", "rx/downlink/plan")):
        sent = {m.data["seq"]: m.data for m in rec.on(tx)}
        delivered = {m.data["seq"]: m.data for m in rec.on(rx)}
        dropped = {m.data["seq"] for m in rec.on(f"shim/{link}/drop")}
        assert len(sent) == shim[link]["sent"] > 0
        assert len(delivered) == shim[link]["delivered"] and len(dropped) == shim[link]["dropped"]
        assert set(delivered) | dropped == set(sent) and not set(delivered) & dropped
        for seq, msg in delivered.items():
            hop = msg["hop"]
            assert msg == wire.forwarded(sent[seq], hop["delay_ms"], hop["vt_delivered"], hop["late"])
    assert shim["uplink"]["dropped"] + shim["downlink"]["dropped"] > 0  # the loss path was exercised
    # the controller's diagnostics ride on its plans through the shim: one for each plan it
    # sent (its report's count), the plans lost on the downlink included
    plans_sent = next(m.data["data"] for m in rec.on("controller/report"))["plans_sent"]
    assert sorted(m.data["data"]["seq"] for m in rec.on("controller/diag")) == list(range(plans_sent))
    assert plans_sent == shim["downlink"]["sent"]


@pytest.mark.slow
@pytest.mark.wallclock
@pytest.mark.timeout(120)
def test_realtime_counts_the_answers_that_arrive_after_the_actuation_instant(tmp_path):
    """Route: by hand -- the controller sleeps 250 ms (over 0.9 of the 150 ms period) in exactly two
    of its decisions, every other answer takes about a millisecond; the resend timeout
    (10 steps) is longer than the sleep, so no resend is answered late. Two misses; and the
    plant's loop counts the same two plans late (its late-plan events, another route)."""
    got = run(RunConfig(scenario="ch2-event", steps=15, out=str(tmp_path), realtime=True, period_ms=PERIOD_MS,
                        controller_factory=f"{HERE}:slow_sometimes", network={"resend_timeout_ms": 100.0},
                        watchdog_s=10.0))
    assert got["solves"] >= max(SLOW_CALLS)
    assert got["deadline_misses"] == len(SLOW_CALLS)
    assert got["network"]["late_plans"] == len(SLOW_CALLS)


_THREADS = """
import os, time
from network.session import open_session, free_port, tcp, wait_for_peers
port = free_port()
a = open_session([tcp(port)], [])
b = open_session([], [tcp(port)])
wait_for_peers(b, 1, 20.0, "b")
got = []
b.declare_subscriber("t/x", lambda s: got.append(1))
deadline = time.monotonic() + 20.0
while not got and time.monotonic() < deadline:  # a put received: every runtime has done its work
    a.put("t/x", b"1")
    time.sleep(0.05)
names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
print(sorted({n.rsplit("-", 1)[0] for n in names if n != "python"}))
b.close()
a.close()
"""


@pytest.mark.parametrize("env,expected", [({}, ["app"]),
                                          ({"ZENOH_RUNTIME": "(app: (worker_threads: 2))"},
                                           ["acc", "app", "net", "rx", "tx"])])
def test_a_session_runs_zenoh_on_the_threads_it_is_given(env, expected):
    """Route: the kernel's list of the process's threads (/proc/self/task, named by zenoh's
    runtimes) in a fresh process whose two sessions are connected and have passed a sample: by
    default the send, receive, accept and network runtimes are handed over to the
    application's one thread; a ZENOH_RUNTIME of the user's is kept (the runtimes on threads
    of their own, as zenoh has them)."""
    import os
    import subprocess
    import sys

    run_env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"} | env
    out = subprocess.run([sys.executable, "-c", _THREADS], capture_output=True, text=True, timeout=60,
                         env=run_env, cwd=HERE.parent.parent)
    assert out.returncode == 0, out.stderr
    assert eval(out.stdout.strip()) == expected  # noqa: S307 -- our own child's printed list



_FLOOD_PEER = """
import sys, time
from network.session import open_session, publisher, tcp, wait_for_peers
s = open_session([], [tcp(int(sys.argv[1]))])
back = s.declare_subscriber("f/back")
flood, status = publisher(s, "f/flood"), publisher(s, "f/status")
wait_for_peers(s, 1, 20.0, "peer")
time.sleep(0.5)
for i in range(int(sys.argv[2])):
    flood.put(b"x" * 100)
status.put(b"flooded")
deadline, got = time.monotonic() + 5.0, None
while got is None and time.monotonic() < deadline:
    got = back.try_recv()
    time.sleep(0.01)
print("ping" if got is not None else "none", flush=True)
time.sleep(1.0)
s.close()
"""

_FLOOD_NODE = """
import os, queue, subprocess, sys
from network.keys import Keys
from network.nodes.runtime import Inbox
from network.session import open_session, free_port, publisher, tcp
port, count = free_port(), int(sys.argv[1])
s = open_session([tcp(port)], [])
inbox = Inbox(s, "f/flood", "f/local", Keys("flood"), "node", 60.0, fold_control=False)
inbox.touch()
seen = queue.Queue()
s.declare_subscriber("f/status", lambda sample: seen.put(1))
back = publisher(s, "f/back")
peer = subprocess.Popen([sys.executable, "-c", os.environ["FLOOD_PEER"], str(port), str(count)],
                        stdout=subprocess.PIPE, text=True)
try:
    seen.get(timeout=20.0)  # the node's session took the whole flood in (its inbox not read yet)
    flooded = True
except queue.Empty:
    flooded = False
back.put(b"ping")  # the node sends while its inbox holds the flood
answer = peer.stdout.readline().strip()
n = 0
while inbox.try_recv() is not None:
    n += 1
peer.wait(timeout=20)
print(flooded, answer, n, flush=True)
inbox.close()
s.close()
os._exit(0)  # as a node ends (network.nodes.exit_node_process): no finalisation with Zenoh's threads
"""


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_node_flooded_past_zenohs_fifo_default_still_sends():
    """Route: a real peer process floods a node's inbox (not read) with 2000 messages, more than
    Zenoh's default FIFO of 256, then waits for the node's put. Zenoh's receiving and sending
    share the node's one application thread (network.session.RUNTIME): had the FIFO filled,
    that thread would wait for the node to read, the status after the flood would not be heard
    and the put would not go out. With the node's inbox (INBOX_CAPACITY) all three happen, and
    the 2000 are all there afterwards."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"} | {"FLOOD_PEER": _FLOOD_PEER}
    out = subprocess.run([sys.executable, "-c", _FLOOD_NODE, "2000"], capture_output=True, text=True,
                         timeout=90, env=env, cwd=HERE.parent.parent)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "ping", "2000"], out.stdout + out.stderr
