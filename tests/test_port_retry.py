"""ncs run starts again on fresh ports when a picked port was taken before a node bound it.

Route: the port picked for the shim is held by a listening socket of this test, so the shim's
Zenoh session cannot bind it (as when another process takes the port in between); the run
must still complete, on new ports, and record the same closed loop as a run that never met a
taken port.
"""

from __future__ import annotations

import socket

import pytest

from network import launcher
from network.launcher import RunConfig, run
from network.session import free_port

pytestmark = pytest.mark.slow


def test_a_port_taken_before_a_node_binds_it_is_replaced(tmp_path, monkeypatch):
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    held.bind(("127.0.0.1", 0))
    held.listen()
    calls = {"n": 0}

    def first_shim_port_taken(host: str = "127.0.0.1") -> int:
        calls["n"] += 1
        # the first start picks ports for launcher, recorder, shim, ...: the shim's is held
        return held.getsockname()[1] if calls["n"] == 3 else free_port(host)

    monkeypatch.setattr(launcher, "free_port", first_shim_port_taken)
    try:
        got = run(RunConfig(scenario="ch2-event", seed=0, steps=30, out=str(tmp_path), watchdog_s=60.0))
    finally:
        held.close()
    assert calls["n"] > len(launcher.ORDER) + 1  # a second start picked fresh ports
    monkeypatch.setattr(launcher, "free_port", free_port)
    ref = run(RunConfig(scenario="ch2-event", seed=0, steps=30, out=str(tmp_path / "ref"), watchdog_s=60.0))
    assert got["trigger_times"] == ref["trigger_times"] and got["Jp"] == ref["Jp"]
