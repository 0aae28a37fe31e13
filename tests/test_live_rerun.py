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
