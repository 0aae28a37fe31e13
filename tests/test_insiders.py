"""Trust within the run (issue 28): a node that holds its own credentials and puts schema-valid
messages on its own keys cannot kill another node, stop the run or lose data.

Each test is one case of the issue's table, on a real secured ``ncs run ch2-event`` (five
processes, per-run credentials, the run's access control) started through the CLI in this
process. Once the run's first telemetry is out (mid-run), a session of this test process that
authenticates with the credentials of the sender's role (read from the run's private
directory, as a buggy node holding them would have them) puts the case's messages on the keys
that role may put on; the access control lets them through. Then, for every case:

* the run completes and its summary prints (``ncs run --json``, exit status 0), naming what
  was rejected;
* Jp equals ``simulate`` (the thesis' controller run in this process: an independent route);
* ``ncs verify`` passes on the recording.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from controller.scenario import load_scenario
from controller.trigger_sets import tables_to_dict
from network import launcher
from network import messages as wire
from network import security as sec
from network.cli import main as ncs
from network.keys import Keys
from network.nodes.runtime import pack_hops
from network.session import free_port, session_config, tcp
from plant.simulation import simulate
from recordings.mcap_io import read_recording
from recordings.metrics import summarize

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

STEPS = 1500
RUN_ID = "insider"


class Insiders:
    """Sessions with the credentials of given roles on every port of a run, and an observer.

    The observer (the recorder's credentials: it may subscribe to everything) signals the run's
    first telemetry; :meth:`inject` then puts each ``(role, key, payload)`` from the session of
    that role. The sessions connect once every node is ready (an authenticated extra peer would
    otherwise count in the nodes' ``--peers`` wait), before the launcher's go.
    """

    def __init__(self, ports: dict, creds: sec.Credentials, roles: set[str]) -> None:
        self.sessions: dict[str, zenoh.Session] = {}
        self.first_telemetry = threading.Event()
        for role in sorted(roles | {"recorder"}):
            conf = session_config([], [tcp(p) for p in ports.values()])
            conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": role, "password": creds.passwords[role]}))
            self.sessions[role] = zenoh.open(conf)
        self.sessions["recorder"].declare_subscriber(Keys(RUN_ID).telemetry, lambda s: self.first_telemetry.set())
        deadline = time.monotonic() + 10.0
        while any(len(s.info.peers_zid()) < len(ports) for s in self.sessions.values()):
            assert time.monotonic() < deadline, "the insiders did not reach every node"
            time.sleep(0.01)
        time.sleep(0.3)  # their declarations reach the nodes

    def inject(self, items: list[tuple[str, str, bytes]]) -> None:
        assert self.first_telemetry.wait(60.0), "no telemetry"
        for role, key, payload in items:
            self.sessions[role].put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.injected = time.monotonic()

    def close(self) -> None:
        for s in self.sessions.values():
            s.close()


def insider_run(out: Path, items: list[tuple[str, str, bytes]], capsys) -> tuple[int, dict | None, str]:
    """``ncs run ch2-event --json`` with ``items`` put by insiders mid-run: (exit status, summary, stderr)."""
    ports = {name: free_port() for name in ("launcher", *launcher.ORDER)}
    picked = iter(ports.values())
    seen: list[Path] = []
    insiders: list[Insiders] = []
    threads: list[threading.Thread] = []
    mp = pytest.MonkeyPatch()
    real_write, real_wait = launcher.write_credentials, launcher._Monitor.wait_ready

    def write_credentials(run_id: str) -> Path:
        d = real_write(run_id)
        seen.append(d)
        return d

    def wait_ready(self, *a, **kw):
        real_wait(self, *a, **kw)
        creds = sec.Credentials.from_json((seen[-1] / sec.CREDENTIALS_FILE).read_text())
        ins = Insiders(ports, creds, {role for role, _, _ in items})
        insiders.append(ins)
        threads.append(threading.Thread(target=ins.inject, args=(items,), daemon=True))
        threads[-1].start()

    mp.setattr(launcher, "free_port", lambda: next(picked))
    mp.setattr(launcher, "write_credentials", write_credentials)
    mp.setattr(launcher._Monitor, "wait_ready", wait_ready)
    try:
        code = ncs(["run", "ch2-event", "--steps", str(STEPS), "--run-id", RUN_ID, "--out", str(out), "--json",
                    "--pin", "off", "--watchdog-s", "30"])
    finally:
        mp.undo()
        for t in threads:
            t.join(timeout=30)
        for ins in insiders:
            ins.close()
    cap = capsys.readouterr()
    assert threads and not threads[0].is_alive(), "the insiders' messages were not all put"
    assert getattr(insiders[0], "injected", None) is not None
    summary = json.loads(cap.out) if code == 0 and cap.out.strip() else None
    return code, summary, cap.err


@pytest.fixture(scope="module")
def reference_jp() -> float:
    """Jp of the unattacked run: the thesis' controller (the nodes' cached design) simulated in process."""
    from network.design_cache import cached_controller

    scn = load_scenario("ch2-event")
    ctrl = cached_controller(scn)
    return summarize(scn, simulate(scn, seed=0, steps=STEPS, controller=ctrl), 0, controller=ctrl)["Jp"]


def _keys() -> Keys:
    return Keys(RUN_ID)


def _enc(msg: dict) -> bytes:
    """JSON as a sloppy sender writes it (no range checks: :func:`network.messages.encode` refuses nothing here)."""
    return json.dumps(msg).encode()


def _measurement(**over) -> dict:
    return {**wire.measurement(3, 120, 120.0, np.array([1.0, 0.5]), "threshold"), **over}


def _node_msgs(role: str) -> list[tuple[str, str, bytes]]:
    """Row 1 for one sender: a diag and a report with vt = -1, an event with vt = 1e300 (and, for
    the plant, a measurement with vt = 1e300; for the shim, a hops part with vt = -1 and a
    measurement part with vt = 1e300)."""
    k = _keys()
    items = [(role, k.diag(role), _enc(wire.diag(role, -1.0, {"x": 1}))),
             (role, k.report(role), _enc(wire.report(role, -1.0, {}))),
             (role, k.event(role), _enc(wire.event(role, 1e300, "fallback")))]
    if role == "plant":
        items.append((role, k.tx_uplink, _enc(_measurement(vt=1e300))))
    if role == "shim":
        diag = _enc(wire.diag("controller", -1.0, {"seq": 0}))
        meas = _enc(_measurement(vt=1e300))
        items.append((role, k.shim_hops, pack_hops([(k.diag("controller"), diag, -1.0),
                                                    (k.tx_uplink, meas, 1e300)])))
    return items


def _design_mid_run() -> list[tuple[str, str, bytes]]:
    """Row 3: the thesis controller's own design message with one facet step cut off (tables
    that do not fit together), and then the same design unaltered (a second design)."""
    from network.design_cache import cached_controller

    scn = load_scenario("ch2-event")
    tables = tables_to_dict(cached_controller(scn).trigger_tables())
    bad = json.loads(json.dumps(tables))
    bad["facets"] = bad["facets"][:-1]
    msg = {"type": "design", "node": "controller", "vt": 120.0, "tables": bad}
    wire.validate("design", msg)  # schema-valid ...
    with pytest.raises(wire.MessageError):
        wire.tables_from_design(msg, scn.n)  # ... but inconsistent, as in the issue
    k = _keys()
    return [("controller", k.design, _enc(msg)),
            ("controller", k.design, _enc({"type": "design", "node": "controller", "vt": 121.0, "tables": tables}))]


def _verbs(role: str) -> list[tuple[str, str, bytes]]:
    """Row 4 for one role: abort on control/status, stop on control/ready (to everyone and to
    the controller by name)."""
    k = _keys()
    status = k.root + "/control/status"
    return [(role, status, _enc({"type": "control", "node": "*", "data": {"verb": "abort", "reason": "x"}})),
            (role, status, _enc({"type": "control", "node": "*", "data": {"verb": "abort"}})),
            (role, k.control_ready, _enc({"type": "control", "node": "*", "data": {"verb": "stop"}})),
            (role, k.control_ready, _enc({"type": "control", "node": "controller", "data": {"verb": "stop"}}))]


def _shim_garbage() -> list[tuple[str, str, bytes]]:
    """Row 5: bare rx types on the rx keys, and a hops part keyed .../meta."""
    k = _keys()
    meta = _enc({"type": "meta", "run_id": RUN_ID})
    return [("shim", k.rx_downlink, b'{"type":"plan_rx"}'), ("shim", k.rx_uplink, b'{"type":"measurement_rx"}'),
            ("shim", k.shim_hops, pack_hops([(k.meta, meta, 5.0)]))]


CASES = {
    "plant: diag/report vt=-1, event/measurement vt=1e300": lambda: _node_msgs("plant"),
    "controller: diag/report vt=-1, event vt=1e300": lambda: _node_msgs("controller"),
    "shim: diag/report/hops part vt=-1, event/measurement part vt=1e300": lambda: _node_msgs("shim"),
    "plant: measurement seq=2^64-1": lambda: [("plant", _keys().tx_uplink, _enc(_measurement(seq=2 ** 64 - 1)))],
    "controller: design with inconsistent tables mid-run": _design_mid_run,
    **{f"{role}: abort on control/status, stop on control/ready": (lambda role=role: _verbs(role))
       for role in ("plant", "controller", "shim", "recorder")},
    "shim: bare plan_rx, bare measurement_rx, hops part on meta": _shim_garbage,
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_nodes_own_messages_cannot_kill_stop_or_lose_the_run(case, tmp_path, capsys, reference_jp):
    items = CASES[case]()
    code, summary, err = insider_run(tmp_path, items, capsys)
    assert code == 0, err
    assert summary is not None and summary["steps"] == STEPS and summary["recording_complete"]
    assert summary["Jp"] == reference_jp
    rec = read_recording(summary["recording"])
    assert rec.complete
    # what reached a node and was refused is named in the summary (verbs on the wrong key are
    # no messages to refuse: they are valid control messages that carry no verb there)
    if "control/" not in items[0][1]:
        assert summary["rejections"], summary["network"]["rejected"]
    # nothing forged is on a channel the readers trust
    assert all(m.data.get("vt", 0) >= 0 and m.data.get("vt", 0) < 1e12 for m in rec.messages
               if isinstance(m.data, dict))
    assert len(rec.on("controller/design")) == 1 and not rec.on("/meta")[1:]
    assert ncs(["verify", summary["recording"]]) == 0, capsys.readouterr()
    capsys.readouterr()
    assert ncs(["analyze", summary["recording"]]) == 0, capsys.readouterr().err
    assert ncs(["trace", summary["recording"], "--out", str(tmp_path / "trace.csv")]) == 0, capsys.readouterr().err
