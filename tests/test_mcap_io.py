"""The MCAP writer orders by virtual time deterministically; the reader survives truncation."""

from __future__ import annotations

import json

import numpy as np

from network import messages as wire
from recordings.mcap_io import RecordingWriter, plant_trajectory, read_recording, vt_to_ns


def _write(path, order):
    w = RecordingWriter(path, {"run_id": "r1", "seed": 3})
    msgs = [
        ("ncs/r1/tx/uplink/measurement", wire.measurement(0, 0, 0.0, np.array([1.0, 2.0]), "initial")),
        ("ncs/r1/tx/uplink/measurement", wire.measurement(1, 5, 5.0, np.array([0.5, 0.1]), "threshold")),
        ("ncs/r1/plant/event", wire.event("plant", 5.0, "fallback", step=5)),
        ("ncs/r1/plant/diag", wire.diag("plant", 0.0, {"wall_s": 0.123})),
    ]
    for i in order:
        topic, m = msgs[i]
        w.add(topic, m["type"], wire.encode(m), vt_to_ns(m["vt"], 0.01))
    w.close()


def test_same_messages_in_any_arrival_order_give_identical_files(tmp_path):
    _write(tmp_path / "a.mcap", [0, 1, 2, 3])
    _write(tmp_path / "b.mcap", [3, 2, 1, 0])
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_reader_returns_messages_in_virtual_time_order_with_metadata_and_schemas(tmp_path):
    _write(tmp_path / "a.mcap", [1, 3, 0, 2])
    rec = read_recording(tmp_path / "a.mcap")
    assert rec.complete and rec.error is None
    assert [m.log_time_ns for m in rec.messages] == sorted(m.log_time_ns for m in rec.messages)
    assert rec.metadata == {"run_id": "r1", "seed": 3}
    assert rec.schemas["measurement"]["title"] == "measurement"
    assert rec.on("tx/uplink/measurement")[1].data["reason"] == "threshold"
    assert all("/diag" not in t for t, _, _ in rec.content())


def test_truncated_file_reads_up_to_last_complete_chunk_and_says_incomplete(tmp_path):
    w = RecordingWriter(tmp_path / "big.mcap", {"run_id": "r1"}, chunk_size=2048)
    for t in range(2000):
        m = wire.measurement(t, t, float(t), np.array([float(t), -float(t)]), "threshold")
        w.add("ncs/r1/tx/uplink/measurement", "measurement", wire.encode(m), vt_to_ns(t, 0.01))
    w.close()
    data = (tmp_path / "big.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    assert not rec.complete and rec.error
    got = [m.data["seq"] for m in rec.messages]
    assert 0 < len(got) < 2000
    assert got == list(range(len(got)))  # a prefix, nothing invented


def test_plant_trajectory_concatenates_telemetry_batches(tmp_path):
    w = RecordingWriter(tmp_path / "t.mcap", {})
    for t0 in (0, 2):
        b = {"type": "telemetry", "t0": t0, "t1": t0 + 2, "x": [[t0, 0.0], [t0 + 1, 0.0]],
             "x_next": [t0 + 2, 0.0], "u": [[0.0], [1.0]], "w": [[0.0, 0.0]] * 2,
             "trigger": ["initial" if t0 == 0 else None, None], "source": ["plan", "plan"],
             "plan_t": [0, 0], "meas_sent": 1, "answers": 1}
        w.add("ncs/r/plant/telemetry", "telemetry", json.dumps(b).encode(), vt_to_ns(t0, 0.01))
    w.close()
    tr = plant_trajectory(read_recording(tmp_path / "t.mcap"))
    assert tr["x"].shape == (5, 2) and tr["u"].shape == (4, 1)
    assert tr["x"][:, 0].tolist() == [0, 1, 2, 3, 4]
    assert tr["trigger_times"] == [0]


def test_plant_trajectory_stops_at_the_first_gap_in_the_telemetry(tmp_path):
    """The same reading as analysis and verify (recordings.run_data.telemetry_from_batches):
    steps after a missing batch are not glued onto the ones before it."""
    w = RecordingWriter(tmp_path / "t.mcap", {})
    for t0 in (0, 4):
        b = {"type": "telemetry", "t0": t0, "t1": t0 + 2, "x": [[t0, 0.0], [t0 + 1, 0.0]],
             "x_next": [t0 + 2, 0.0], "u": [[0.0], [1.0]], "w": [[0.0, 0.0]] * 2,
             "trigger": [None, None], "source": ["plan", "fallback"], "plan_t": [0, -1],
             "meas_sent": 0, "answers": 0}
        w.add("ncs/r/plant/telemetry", "telemetry", json.dumps(b).encode(), vt_to_ns(t0, 0.01))
    w.close()
    tr = plant_trajectory(read_recording(tmp_path / "t.mcap"))
    assert tr["x"][:, 0].tolist() == [0, 1, 2] and tr["u"].shape == (2, 1)
    assert tr["source"] == ["plan", "fallback"] and tr["plan_t"] == [0, -1]
