"""The live view (``ncs run --rerun``): what it streams is the replay of the same recording."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from controller.scenario import builtin
from network.messages import encode
from plant.simulation import simulate
from recordings.live_rerun import LiveView, parse_target
from recordings.replay_rerun import export_rrd
from recordings.run_data import messages_from_trajectory, run_data_from_messages
from tests.test_replay_rerun import read_back


def _recorded(name: str, steps: int = 60):
    scn = builtin(name)
    msgs = messages_from_trajectory(scn, simulate(scn, seed=0, steps=steps), 0, run_id="r", batch=10)
    # in the order the recorder writes them: (log time, topic, payload)
    return msgs, sorted((ts, topic, encode(m)) for topic, ts, m in msgs)


def _content(path: Path) -> dict:
    data = read_back(path)
    data.pop("__properties", None)
    return data


@pytest.mark.parametrize("name", ["ch2-event", "ch3-self"])
def test_live_stream_fed_as_recorded_holds_what_the_replay_of_the_recording_holds(name, tmp_path):
    """Route: the replay's export of the same messages (run_data_from_messages, export_rrd),
    read back through Rerun's RrdReader; the live view is fed them a few at a time, in the
    file's order, and its save= file must hold the same entities with the same rows."""
    msgs, items = _recorded(name)
    export_rrd(run_data_from_messages(msgs, label="r"), tmp_path / "replay.rrd")
    live = LiveView(f"save={tmp_path / 'live.rrd'}", msgs[0][2])
    for a in range(0, len(items), 7):
        live.feed(items[a:a + 7])
    live.close()
    assert live.error is None
    replay, streamed = _content(tmp_path / "replay.rrd"), _content(tmp_path / "live.rrd")
    assert set(streamed) == set(replay)
    for entity in replay:
        assert streamed[entity] == replay[entity], entity


def test_live_targets_are_spawn_connect_and_save():
    assert parse_target("spawn").kind == "spawn"
    assert parse_target("connect").where == "rerun+http://127.0.0.1:9876/proxy"
    assert parse_target("connect=rerun+http://127.0.0.1:9000/proxy").where.endswith(":9000/proxy")
    assert parse_target("save=out/run.rrd").where == "out/run.rrd"
    for bad in ("save=run.mcap", "save=", "open", "spawn=x"):
        with pytest.raises(ValueError, match="--rerun"):
            parse_target(bad)


@pytest.mark.wallclock
def test_feeding_returns_at_once_and_a_viewer_that_is_not_there_stops_nothing(tmp_path):
    """connect= to a loopback port where no viewer listens (as after a viewer went away): every
    feed returns at once (it only queues), close ends within seconds, saying the viewer did
    not take the stream's end (Rerun's sink drops what it cannot send)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    msgs, items = _recorded("ch2-event", 40)
    live = LiveView(f"connect=rerun+http://127.0.0.1:{port}/proxy", msgs[0][2])
    start = time.perf_counter()
    for a in range(0, len(items), 5):
        live.feed(items[a:a + 5])
    fed = time.perf_counter() - start
    live.close(timeout_s=5.0)
    assert fed < 0.5, f"feeding took {fed:.2f} s"
    assert time.perf_counter() - start < 10  # Rerun's connect waits 5 s for an absent viewer
    assert live.error is not None and "viewer" in live.error


# -- over processes: ncs run --rerun ------------------------------------------------------------
def _ncs_run(tmp_path, *extra: str) -> dict:
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "network.cli", "run", "ch2-event", "--out", str(tmp_path),
                          "--json", *extra], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


@pytest.mark.slow
def test_ncs_run_rerun_save_streams_what_the_replay_of_its_recording_holds(tmp_path):
    """A lossy, delayed run over processes with the live view saved: its .rrd holds the
    entities of ncs replay of the run's recording, each with the same rows (route: the replay
    of the recording, read back through Rerun's RrdReader)."""
    from network.cli.replay import load_run

    live = tmp_path / "live.rrd"
    summary = _ncs_run(tmp_path, "--steps", "200", "--delay-ms", "13", "--jitter-ms", "8", "--loss", "0.15",
                       "--rerun", f"save={live}")
    assert summary["transmissions"]["uplink"]["dropped"] > 0 and summary["network"]["late_plans"] > 0
    export_rrd(load_run(summary["recording"]), tmp_path / "replay.rrd")
    replay, streamed = _content(tmp_path / "replay.rrd"), _content(live)
    assert set(streamed) == set(replay)
    for entity in replay:
        assert streamed[entity] == replay[entity], entity


def _row_times_s(path: Path, entity: str) -> np.ndarray:
    """When each row of ``entity`` was logged: the wall-clock time in its Rerun row id (a TUID,
    nanoseconds since the epoch in its first 8 bytes, big-endian)."""
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == f"/{entity}" and not chunk.is_static:
            ids = chunk.to_record_batch().column("rerun.controls.RowId").to_pylist()
            out += [int.from_bytes(b[:8], "big") * 1e-9 for b in ids]
    return np.sort(np.array(out))


@pytest.mark.slow
@pytest.mark.wallclock
def test_a_realtime_run_streams_in_real_time(tmp_path):
    """--realtime at 10 ms a step, 300 steps (3 s): the state's rows were logged as the run
    went (the wall-clock times in their row ids), a batch of the plant's telemetry (100
    steps, 1 s) at a time: step 99's rows about 2 s before step 299's, step 199's about 1 s."""
    live = tmp_path / "live.rrd"
    summary = _ncs_run(tmp_path, "--steps", "300", "--realtime", "--period-ms", "10", "--rerun", f"save={live}")
    times = _row_times_s(live, "plant/state/x1")
    assert len(times) == 301 and summary["wall_s"]["run"] >= 2.7
    assert 1.5 <= times[299] - times[99] <= 2.6, times[[0, 99, 199, 299]] - times[0]
    assert 0.6 <= times[299] - times[199] <= 1.4, times[[0, 99, 199, 299]] - times[0]


@pytest.mark.slow
@pytest.mark.wallclock
def test_a_viewer_that_goes_away_does_not_stop_the_run(tmp_path):
    """A Rerun gRPC server on a loopback port (the viewer's receiving end, no window), ended
    by its PID a second into a 3 s real-time run with --rerun connect= to it: the run
    completes, its recording is whole (verify)."""
    import subprocess

    from network.cli import main
    from recordings.replay_rerun import free_loopback_port, viewer_binary

    port = free_loopback_port()
    server = subprocess.Popen([viewer_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import threading

        killer = threading.Timer(4.0, server.terminate)  # start-up (about 2 s), then a second of the run
        killer.start()
        summary = _ncs_run(tmp_path, "--steps", "150", "--realtime", "--period-ms", "20",
                           "--rerun", f"connect=rerun+http://127.0.0.1:{port}/proxy")
        killer.join()
        assert server.wait(timeout=10) is not None
        assert summary["steps"] == 150
        assert main(["verify", summary["recording"]]) == 0
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(timeout=10)


def test_ncs_run_refuses_a_rerun_target_it_does_not_know(tmp_path, capsys):
    from network.cli import main

    for bad in ("save=run.mcap", "open"):
        assert main(["run", "ch2-event", "--steps", "5", "--out", str(tmp_path), "--rerun", bad]) == 2
        assert "--rerun" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
