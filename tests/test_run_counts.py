"""The streamed counts (recordings/run_counts.py) against the columns held in memory.

``ncs run``'s summary and ``ncs analyze`` read a recording through
:class:`recordings.run_counts.RunCounts`, which keeps no per-step column. The expected values
here come by the other route: :class:`recordings.run_data.RunData` holds the whole run as
columns (every state and input, every link message with its status), and the summary is
:func:`recordings.metrics.run_summary` over those arrays, the link counts numpy over the
:class:`~recordings.run_data.LinkTable` columns, written out in :func:`column_route` below.
The two share the message sorting (:class:`recordings.run_data.RunMessages`), not the joins
or the sums.
"""

from __future__ import annotations

import math
import random
from collections import Counter

import numpy as np
import pytest

from recordings.analysis import analyze
from recordings.make_golden import GOLDEN_DIR
from recordings.metrics import COST_BLOCK, CostSum, performance_index, run_summary
from recordings.mcap_io import read_recording, run_counts_from_file, run_data_from_file
from recordings.run_counts import run_counts
from recordings.run_data import LINKS, RunData, run_data_from_messages

GOLDENS = sorted(GOLDEN_DIR.glob("*.mcap"))


def _stats(v: np.ndarray) -> dict:
    if v.size == 0:
        return {"mean": None, "median": None, "p99": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def column_route(run: RunData) -> dict:
    """What analyze should say, from the run's columns in memory."""
    out = {}
    if run.steps:
        reading = run.metadata.get("terminal_reading") or run.reports.get("controller", {}).get("terminal_reading") \
            or (run.scenario.get("options") or {}).get("terminal_reading") \
            or ("x-block" if run.scenario.get("controller") in ("event", "periodic") else None)
        out = run_summary(
            scenario=run.scenario["name"], controller=run.scenario["controller"],
            seed=int(run.metadata.get("seed", run.scenario.get("seed", 0))), x=run.x, u=run.u,
            trigger_times=run.trigger_times, plans=run.plans, Q=run.matrix("Q"), R=run.matrix("R"),
            X=run.polytope("X"), U=run.polytope("U"), terminal_reading=reading,
            solve_times_s=[s for s in run.solve_times_s if np.isfinite(s)])
    out["steps"] = run.steps
    links = {}
    for link in LINKS:
        t = run.messages(link)
        d = t.status == 0
        delays = t.measured_delay_ms()
        links[link] = {"sent": len(t), "delivered": int(d.sum()), "dropped": int((t.status == 1).sum()),
                       "unknown": int((t.status == 2).sum()), "late": int((t.late & d).sum()),
                       "delayed": int((delays > 0).sum()), "bytes": int(t.nbytes.sum()),
                       "bytes_delivered": int(t.nbytes[d].sum()),
                       "mean_delay_ms": float(delays.mean()) if delays.size else 0.0, "delay_ms": _stats(delays)}
    out["links"] = links
    out["trigger_reasons"] = dict(Counter(run.trigger_reasons))
    out["fallback_steps"] = len(run.fallback_steps)
    out["events"] = dict(Counter(str(e.get("kind", "?")) for e in run.events))
    out["late_plans"] = sum(1 for e in run.events if e.get("node") == "plant" and e.get("kind") == "late_plan")
    out["problems"] = list(run.problems)
    return out


def _agree(a: dict, ref: dict) -> None:
    for key, want in ref.items():
        got = a["network"][key] if key == "late_plans" else a[key]
        if key == "problems":
            got = [p for p in got if ": the shim counted" not in p and ": the plant counted" not in p]
        assert got == want, key


@pytest.mark.parametrize("path", GOLDENS, ids=lambda p: p.stem)
def test_the_counts_of_every_golden_equal_the_columns_in_memory(path):
    """Every golden (perfect network, loss, delay, delay compensation, chapter 3, baselines):
    the streamed analysis equals the column route's numbers and problems."""
    _agree(analyze(run_counts_from_file(path)), column_route(run_data_from_file(path)))


def _damaged(kind: str) -> list[tuple]:
    """The lossy, delayed golden with one kind of damage (``(topic, log_ns, msg, nbytes)``)."""
    msgs = list(read_recording(GOLDEN_DIR / "ch2-event-delay-loss.mcap").stream())
    rnd = random.Random(7)
    if kind == "shuffled":
        rnd.shuffle(msgs)
    elif kind == "truncated":  # the second telemetry batch lost: T = 100, a step the sensor sent
        cut = 100  # on, so a plan answers step T itself (it is left out)
        assert any(m[2]["type"] == "measurement" and m[2]["t"] == cut for m in msgs)
        msgs = [m for m in msgs if not (m[2]["type"] == "telemetry" and m[2]["t0"] >= cut)
                and not (m[2]["type"] == "measurement_rx" and m[2]["t"] >= cut - 7)]
    elif kind == "duplicates":  # a send and a delivery recorded twice, a plan resent with a new status
        sends = [i for i, m in enumerate(msgs) if m[2]["type"] in ("measurement", "measurement_rx")]
        for i in sorted(rnd.sample(sends, 6), reverse=True):
            msgs.insert(i + 1, msgs[i])
        i = next(i for i, m in enumerate(msgs) if m[2]["type"] == "plan")
        topic, ts, msg, nb = msgs[i]
        msgs.append((topic, ts + 1, {**msg, "plan": {**msg["plan"], "status": "infeasible"}}, nb + 3))
    elif kind == "orphans":  # sends whose record is lost, diagnostics missing
        drop = set(rnd.sample([i for i, m in enumerate(msgs) if m[2]["type"] == "plan"], 4))
        drop |= set(rnd.sample([i for i, m in enumerate(msgs) if m[2]["type"] == "diag"], 5))
        msgs = [m for i, m in enumerate(msgs) if i not in drop]
    elif kind == "no-deliveries":
        msgs = [m for m in msgs if m[2]["type"] not in ("measurement_rx", "plan_rx", "drop")]
    return msgs


@pytest.mark.parametrize("kind", ["shuffled", "truncated", "duplicates", "orphans", "no-deliveries"])
def test_the_counts_of_a_damaged_recording_equal_the_columns_in_memory(kind):
    """Damage the reader must join around: messages in any order, telemetry cut short,
    sends recorded twice (the last counts), sends or diagnostics missing, no delivery at all.
    Both routes must give the same numbers and the same problems."""
    msgs = _damaged(kind)
    ref = column_route(run_data_from_messages(msgs))
    if kind == "duplicates":  # the plan resent last (3 bytes longer) is the one that counts
        base = column_route(run_data_from_messages(_damaged("none")))["links"]["downlink"]["bytes"]
        assert ref["links"]["downlink"]["bytes"] == base + 3
    elif kind != "shuffled":
        assert ref["problems"], "the damage shows"
    _agree(analyze(run_counts(msgs)), ref)


def test_jp_is_the_same_float_however_the_steps_come():
    """Jp's sum runs in blocks of COST_BLOCK steps, so the same steps fed in any batches give
    the same float (what lets a streamed summary equal ``ncs simulate``'s to the bit); the
    value is the definition (1/T) sum x'Qx + u'Ru, summed here with math.fsum (rel 1e-12:
    the blocked float sum against an exact one, over 10^4 terms of one sign)."""
    rng = np.random.default_rng(3)
    T = 2 * COST_BLOCK + 1234
    x, u = rng.normal(size=(T + 1, 3)), rng.normal(size=(T, 2))
    Q, R = np.diag([1.0, 2.0, 0.5]), np.array([[3.0, 0.5], [0.5, 1.0]])
    whole = performance_index(x, u, Q, R)
    for cut in (1, 7, COST_BLOCK - 1, COST_BLOCK, 5000):
        acc, t = CostSum(Q, R), 0
        while t < T:
            acc.add(x[t:t + cut], u[t:t + cut])
            t += cut
        assert acc.total() / T == whole
    exact = math.fsum(float(x[t] @ Q @ x[t] + u[t] @ R @ u[t]) for t in range(T)) / T
    assert whole == pytest.approx(exact, rel=1e-12)


def _corrupted_file(tmp_path):
    """The lossy golden rewritten with link payloads the head decoders must refuse: a float
    sequence number, a boolean step, a null hop, a string horizon, a boolean answered
    measurement, a diagnostic of another node, and a payload that is a JSON list, not an
    object."""
    import orjson

    from network.messages import FORMAT_VERSION
    from recordings.mcap_io import RecordingWriter

    rec = read_recording(GOLDEN_DIR / "ch2-event-delay-loss.mcap")
    meta = dict(rec.metadata)
    w = RecordingWriter(tmp_path / "corrupt.mcap", {**meta, "format_version": FORMAT_VERSION})
    spoil = {
        "measurement": [lambda m: {**m, "seq": float(m["seq"])}, lambda m: {**m, "t": True}],
        "measurement_rx": [lambda m: {k: v for k, v in m.items() if k != "hop"} | {"hop": None}],
        "plan": [lambda m: {**m, "plan": {**m["plan"], "sample_after": "3"}},
                 lambda m: {**m, "answers": True}],
        "plan_rx": [lambda m: {**m, "seq": -1.5}],
        "diag": [lambda m: {**m, "node": "plant"}],  # on the controller's topic: not its solve time
    }
    seen: Counter = Counter()
    for m in rec.messages:
        payload = m.raw
        kind = m.data.get("type") if isinstance(m.data, dict) else None
        fixes = spoil.get(kind, [])
        k = seen[kind]
        seen[kind] += 1
        if k in (20, 40) and k // 20 - 1 < len(fixes):
            payload = orjson.dumps(fixes[k // 20 - 1](m.data))
        elif kind == "measurement_rx" and k == 60:
            payload = b"[1, 2]"
        w.add(m.topic, kind or "x", payload, m.log_time_ns)
    w.close()
    return tmp_path / "corrupt.mcap"


@pytest.mark.parametrize("path", [*GOLDENS[:3], "corrupt"], ids=lambda p: getattr(p, "stem", p))
def test_the_file_readers_read_what_decoding_each_message_whole_reads(path, tmp_path):
    """The file readers (recordings.mcap_io.feed_by_topic) decode a chunk's link messages per
    topic in one msgspec call, only the fields they read; the other route decodes every payload
    whole (orjson) and adds the messages one at a time, in file order. The counts, and the
    columns with the first 50 plans whole, must come to the same summary, columns and problems,
    including on payloads the bulk decoders refuse (a float seq, a bool step, a null hop, a
    string horizon, a bool answered measurement, another node's diagnostic, a list), whose
    group must fall back to one message at a time and be judged as before. The problems are
    the same; their order within a chunk may differ."""
    from recordings.mcap_io import RecordingStream, feed_by_topic
    from recordings.run_counts import RunCounts
    from recordings.run_data import RunMessages

    path = _corrupted_file(tmp_path) if path == "corrupt" else path

    def one_by_one(reader):
        reader.feed(RecordingStream(path))
        return reader

    def by_topic(reader):
        feed_by_topic(RecordingStream(path), reader)
        return reader

    def counts(feed):
        a = analyze(feed(RunCounts()).finish())
        return {**a, "problems": sorted(a["problems"])}

    def columns(feed):
        run = run_data_from_messages(feed(RunMessages(plans=50, bookkeeping=False)))
        ref = column_route(run)
        return {**ref, "problems": sorted(ref["problems"])}, \
            [(p.t, p.horizon, p.lam.tolist(), p.status, p.inputs.tolist() if i < 50 else None)
             for i, p in enumerate(run.plans[:60])]

    assert counts(by_topic) == counts(one_by_one)
    assert columns(by_topic) == columns(one_by_one)
    bulk = analyze(run_counts_from_file(path))
    assert bulk.pop("recording") == str(path)
    assert {**bulk, "problems": sorted(bulk["problems"])} == counts(one_by_one)
    if path.stem == "corrupt":
        assert sum("not a" in p for p in bulk["problems"]) >= 3
        assert any("solve times missing" in p for p in bulk["problems"])
