"""Secured sessions (issue 12, item 1): nobody else steers the plant.

Real node processes started by ``ncs run`` and real Zenoh sessions on loopback. The attackers
are sessions of this test process that know the nodes' ports (the test picks them), as a
foreign user reading ``ps`` would:

* a peer with no credentials, and one with a wrong password, connect to every node's port;
* a peer with valid credentials of one role (the recorder's, taken from the run's private
  directory) hears the measurements and answers each with a plan of u = 5 for 40 steps, on
  the shim's key and on the controller's.

The expected trajectory is the unattacked one (``plant.simulation.simulate`` with the same
controller, in this process: an independent route). TLS: two processes with certificates of
``ncs certs`` talk; a certificate of another CA is refused.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from controller.plan import Plan
from controller.scenario import load_scenario
from network import launcher
from network import messages as wire
from network import security as sec
from network.cli import main as ncs
from network.keys import Keys
from network.session import free_port, node_security, open_session, session_config, tcp
from plant.simulation import simulate
from recordings.mcap_io import plant_trajectory, read_recording

HERE = Path(__file__).resolve()
FACTORY = f"{HERE.parent / 'test_run_multiprocess.py'}:fixed_gain"
REPO = HERE.parent.parent
STEPS = 80

pytestmark = [pytest.mark.timeout(120)]


def _fixed_gain_reference(steps: int):
    """The unattacked trajectory: the multi-process tests' fixed gain, simulated in process."""
    sys.path.insert(0, str(HERE.parent))
    try:
        from test_run_multiprocess import FixedGain
    finally:
        sys.path.remove(str(HERE.parent))
    scn = load_scenario("ch2-event")
    return simulate(scn, seed=0, steps=steps, controller=FixedGain(scn))


def _forged_plan(n: int, m: int, seq: int, answers: int, t: int) -> dict:
    plan = Plan(t=t, inputs=np.full((40, m), 5.0), nominal=np.zeros((41, n)), kind="scheduled")
    return wire.plan_message(10_000 + seq, answers, float(t), plan)


def _thesis_reference(steps: int):
    """The unattacked trajectory: the thesis' controller (the nodes' cached design), in process."""
    from network.design_cache import cached_controller

    scn = load_scenario("ch2-event")
    return simulate(scn, seed=0, steps=steps, controller=cached_controller(scn))


class Attacker:
    """Foreign sessions on every node's port; the insider answers measurements with u = 5.

    The sessions without (or with wrong) credentials try from before the nodes are up; the
    insider connects once the nodes are ready (an authenticated extra peer would otherwise be
    counted by the nodes' ``--peers`` wait, which is not what is tested here).
    """

    def __init__(self, keys: Keys, ports: dict, n: int, m: int) -> None:
        self.keys, self.ports, self.n, self.m = keys, ports, n, m
        self.heard = {"none": [], "wrong": [], "insider": []}
        self.peers = {"none": 0, "wrong": 0, "insider": 0}
        self.forged = 0
        self.sessions: dict[str, zenoh.Session] = {}
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._count_peers, daemon=True)

    def _open(self, name: str, usrpwd: dict | None) -> zenoh.Session:
        conf = session_config([], [tcp(p) for p in self.ports.values()])
        if usrpwd is not None:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        s = self.sessions[name] = zenoh.open(conf)
        s.declare_subscriber(self.keys.all, lambda smp: self.heard[name].append(str(smp.key_expr)))
        return s

    def open_foreign(self) -> None:
        """The peers with no credentials and with a wrong password (the plant's user)."""
        self._open("none", None)
        self._open("wrong", {"user": "plant", "password": "guess"})
        self._watch.start()

    def open_insider(self, creds: sec.Credentials | None, timeout_s: float = 10.0) -> None:
        """The recorder's credentials (None: a run without security), a Zenoh id of its own."""
        k = self.keys
        insider = self._open("insider", None if creds is None else
                             {"user": "recorder", "password": creds.passwords["recorder"]})

        def answer(sample: zenoh.Sample) -> None:
            msg = json.loads(sample.payload.to_bytes())
            forged = _forged_plan(self.n, self.m, self.forged, msg["seq"], int(msg["t"]))
            insider.put(k.tx_downlink, wire.encode(forged))
            insider.put(k.rx_downlink, wire.encode(wire.forwarded(forged, 0.0, float(msg["t"]), False)))
            self.forged += 1

        insider.declare_subscriber(k.rx_uplink, answer)
        deadline = time.monotonic() + timeout_s
        while len(insider.info.peers_zid()) < len(self.ports) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # its subscribers reach the nodes

    def _count_peers(self) -> None:
        while not self._stop.wait(0.05):
            for name, s in list(self.sessions.items()):
                self.peers[name] = max(self.peers[name], len(s.info.peers_zid()))

    def close(self) -> None:
        self._stop.set()
        if self._watch.is_alive():
            self._watch.join(timeout=5)
        for s in self.sessions.values():
            s.close()


def _attacked_run(out: Path, secure: bool, factory: str | None):
    """One run of ``ncs run`` (80 steps) under the three attackers."""
    ports = {name: free_port() for name in ("launcher", *launcher.ORDER)}
    picked = iter(ports.values())
    keys = Keys("attacked")
    scn = load_scenario("ch2-event")
    attacker = Attacker(keys, ports, scn.n, scn.m)
    seen: list[Path] = []
    mp = pytest.MonkeyPatch()
    real_write, real_wait = launcher.write_credentials, launcher._Monitor.wait_ready

    def write_credentials(run_id: str) -> Path:
        d = real_write(run_id)
        seen.append(d)
        return d

    def wait_ready(self, *a, **kw):
        real_wait(self, *a, **kw)
        creds = sec.Credentials.from_json((seen[0] / sec.CREDENTIALS_FILE).read_text()) if seen else None
        attacker.open_insider(creds)  # before the launcher's go

    mp.setattr(launcher, "free_port", lambda: next(picked))
    mp.setattr(launcher, "write_credentials", write_credentials)
    mp.setattr(launcher._Monitor, "wait_ready", wait_ready)
    if secure:
        attacker.open_foreign()  # trying from before the nodes are up
    try:
        summary = launcher.run(launcher.RunConfig(scenario="ch2-event", steps=STEPS, out=str(out), run_id="attacked",
                                                  controller_factory=factory, watchdog_s=20.0, secure=secure))
    finally:
        mp.undo()
        attacker.close()
    return summary, attacker, seen


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """The attacked run, secured as ``ncs run`` is by default, with the thesis' controller."""
    return _attacked_run(tmp_path_factory.mktemp("attacked"), secure=True, factory=None)


@pytest.mark.slow
def test_without_security_the_same_attack_steers_the_plant(tmp_path):
    """The control experiment: the same attackers against a run with open sessions (``secure
    = False``, the state before issue 12). The forged plans are applied: the trajectory leaves
    the unattacked one. Independent route: the in-process simulation of the unattacked run.
    """
    summary, attacker, _ = _attacked_run(tmp_path, secure=False, factory=FACTORY)
    assert attacker.forged > 0
    x = plant_trajectory(read_recording(summary["recording"]))["x"]
    ref = _fixed_gain_reference(STEPS).x
    assert x.shape == ref.shape and not np.array_equal(x, ref)


def test_peers_without_or_with_wrong_credentials_never_connect_and_receive_nothing(attacked):
    """Independent route: the peers' own session info (no peer) and subscribers (no sample)."""
    _, attacker, _ = attacked
    assert attacker.peers["none"] == 0 and attacker.heard["none"] == []
    assert attacker.peers["wrong"] == 0 and attacker.heard["wrong"] == []


def test_forged_plans_from_a_credentialed_peer_of_another_role_are_not_applied(attacked):
    """The forged-plan attack of issue 12 by an authenticated peer of the recorder's role.

    It connected and heard the measurements (so it did answer them with u = 5); the plant's
    recorded trajectory equals the unattacked run (the thesis' controller simulated in process),
    and ``ncs verify`` re-drives the recording to the same values.
    """
    summary, attacker, _ = attacked
    assert attacker.peers["insider"] == 5  # the nodes' ports and the launcher's
    assert attacker.forged > 0  # it heard measurements and answered each
    rec = read_recording(summary["recording"])
    assert rec.complete
    traj = _thesis_reference(STEPS)
    assert np.array_equal(plant_trajectory(rec)["x"], traj.x)
    assert ncs(["verify", summary["recording"]]) == 0


def test_the_runs_credentials_are_private_and_removed_after_the_run(attacked):
    """Independent route: the file system (modes while in use are checked by the launcher's writer)."""
    _, _, dirs = attacked
    assert len(dirs) == 1 and not dirs[0].exists()


def test_credentials_files_are_written_owner_only(tmp_path):
    """Independent route: ``os.stat`` of what :func:`network.launcher.write_credentials` writes."""
    d = launcher.write_credentials("modes")
    try:
        assert d.stat().st_mode & 0o777 == 0o700
        for name in (sec.CREDENTIALS_FILE, sec.DICTIONARY_FILE):
            assert (d / name).stat().st_mode & 0o777 == 0o600
        creds = sec.Credentials.from_json((d / sec.CREDENTIALS_FILE).read_text())
        lines = (d / sec.DICTIONARY_FILE).read_text().splitlines()
        assert sorted(ln.split(":")[0] for ln in lines) == sorted(sec.ROLES)
        assert len(set(creds.passwords.values())) == len(sec.ROLES)  # one password per role
    finally:
        import shutil

        shutil.rmtree(d)


def test_each_role_may_put_only_on_its_keys():
    """The table of issue 12, checked key by key against :func:`network.security.put_keys`.

    Independent route: the keys each node program publishes on (read from network/nodes),
    written out here by hand, matched with Zenoh's own key-expression inclusion.
    """
    k = Keys("r")
    own = {
        "plant": [k.tx_uplink, k.telemetry, k.event("plant"), k.diag("plant"), k.report("plant")],
        "controller": [k.tx_downlink, k.design, k.diag("controller"), k.event("controller"), k.report("controller")],
        "shim": [k.rx_uplink, k.rx_downlink, k.drop_uplink, k.drop_downlink, k.event("shim"), k.report("shim")],
        "recorder": [k.report("recorder"), k.control_exit],
        "launcher": [k.control_go, k.control_stop],  # the verbs' keys: go, stop (abort, where)
    }
    every = sorted({key for keys in own.values() for key in keys} | {k.meta})
    for role, mine in own.items():
        allowed = [zenoh.KeyExpr(e) for e in sec.put_keys(k, role)]
        for key in every:
            may = any(e.includes(zenoh.KeyExpr(key)) for e in allowed)
            assert may == (key in mine), (role, key)
        for common in (k.control_ready, k.root + "/control/status"):
            assert any(e.includes(zenoh.KeyExpr(common)) for e in allowed)
    # with no launcher (nodes started by hand) the plant ends the run itself, and no other
    # node may say stop
    assert k.control_stop in sec.put_keys(k, "plant", launcher=False)
    for role in ("controller", "shim", "recorder"):
        assert k.control_stop not in sec.put_keys(k, role, launcher=False)
    # nobody may put on a node's inbox wake keys (under the rx and tx subscriptions)
    for role in sec.ROLES:
        allowed = [zenoh.KeyExpr(e) for e in sec.put_keys(k, role)]
        for local in (k.root + "/rx/downlink/local", k.root + "/rx/uplink/local", k.root + "/tx/local"):
            assert not any(e.includes(zenoh.KeyExpr(local)) for e in allowed), (role, local)


def test_a_verb_is_acted_on_only_on_its_key_and_its_keys_are_its_senders_alone():
    """Issue 28 item 2. Route: the verb table (:data:`network.security.CONTROL_VERBS`) against
    :func:`network.nodes.runtime.control_verb` and :func:`network.security.put_keys`: an abort
    on ``control/status`` or a stop on ``control/ready`` (keys every role may put on) is no verb;
    each verb's key is put on by the roles that may say it and by no other role."""
    from network.nodes.runtime import STARTUP, control_verb

    k = Keys("r")
    abort = wire.encode(wire.control("*", verb="abort", reason="x"))
    stop = wire.encode(wire.control("*", verb="stop"))
    was = STARTUP.parent_pid
    try:
        STARTUP.parent_pid = os.getpid()  # a node of a launcher
        assert control_verb(abort, k.control_stop)[0] == "abort"
        assert control_verb(stop, k.control_stop)[0] == "stop"
        for key in (k.root + "/control/status", k.control_ready, k.control_where, k.control_go, k.control_exit):
            assert control_verb(abort, key) == ("", {}) and control_verb(stop, key) == ("", {}), key
        STARTUP.parent_pid = None  # started by hand: the plant's stop only
        assert control_verb(stop, k.control_stop)[0] == "stop"
        assert control_verb(abort, k.control_stop) == ("", {})
    finally:
        STARTUP.parent_pid = was
    for launcher in (True, False):
        verbs = sec.control_verbs(launcher)
        for chunk in {c for c, _ in verbs.values()}:
            senders = {r for c, roles in verbs.values() if c == chunk for r in roles}
            key = zenoh.KeyExpr(f"{k.root}/control/{chunk}")
            for role in sec.ROLES:
                may = any(zenoh.KeyExpr(e).includes(key) for e in sec.put_keys(k, role, launcher))
                assert may == (role in senders), (launcher, chunk, role)


_ECHO = r"""
import sys, time, zenoh
from network.session import node_security, open_session
heard = []
s = open_session([sys.argv[1]], [], security=node_security("t", "recorder", tls=sys.argv[2]))
def on(sample):
    key = str(sample.key_expr)
    if key != "ncs/t/control/exit":
        s.put("ncs/t/control/exit", key.encode())
s.declare_subscriber("ncs/t/**", on)
print("up", flush=True)
sys.stdin.readline()
s.close()
"""


def test_tls_sessions_with_certificates_of_ncs_certs_talk_and_another_cas_cannot(tmp_path):
    """Two processes with certificates of one ``ncs certs`` set exchange messages; a session
    with a certificate of a second set (another CA) never connects; a put of the plant on a
    key of the shim's role is dropped by access control by certificate common name.

    Independent route: what the far process (the recorder's role) says it heard, echoed back on
    its own key; the denied key is never echoed while the plant's own keys are.
    """
    assert ncs(["certs", str(tmp_path / "a")]) == 0 and ncs(["certs", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "plant.key").stat().st_mode & 0o777 == 0o600
    ep = f"tls/127.0.0.1:{free_port()}"
    far = subprocess.Popen([sys.executable, "-c", _ECHO, ep, str(tmp_path / "a")], cwd=REPO, text=True,
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert far.stdout.readline().strip() == "up"
        echoed = {"a": [], "b": []}
        sessions = {}
        for ca in ("a", "b"):
            s = open_session([], [ep], security=node_security("t", "plant", tls=str(tmp_path / ca)))
            s.declare_subscriber("ncs/t/control/*", lambda smp, ca=ca: echoed[ca].append(smp.payload.to_bytes().decode()))
            sessions[ca] = s
        deadline = time.monotonic() + 10
        while not sessions["a"].info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)  # declarations settle
        for s in sessions.values():
            s.put("ncs/t/rx/downlink/plan", b"forged")
            s.put("ncs/t/tx/uplink/measurement", b"m")
        deadline = time.monotonic() + 5
        while "ncs/t/tx/uplink/measurement" not in echoed["a"] and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        assert echoed["a"] == ["ncs/t/tx/uplink/measurement"]
        assert sessions["b"].info.peers_zid() == [] and echoed["b"] == []
        for s in sessions.values():
            s.close()
    finally:
        far.stdin.close()
        far.wait(timeout=10)


def test_tls_needs_tls_endpoints_and_readable_certificates(tmp_path):
    """A node given --tls and a plain tcp endpoint, or a directory without its certificate,
    fails in one line (exit status 2) before opening anything. Independent route: the CLI."""
    from network.session import SessionError

    assert ncs(["certs", str(tmp_path / "c")]) == 0
    with pytest.raises(SessionError, match="tls/HOST:PORT"):
        open_session([tcp(free_port())], [], security=node_security("t", "plant", tls=str(tmp_path / "c")))
    (tmp_path / "c" / "shim.key").unlink()
    with pytest.raises(SessionError, match="shim.key"):
        node_security("t", "shim", tls=str(tmp_path / "c"))
    assert ncs(["certs", str(tmp_path / "c")]) == 2  # a set is there already: --force replaces it


# Three lines of Zenoh's own log (1.x, as this machine's runs printed them, colours kept): a
# connection attempt before the peer listens, a handshake the peer's certificate fails, an alert.
_ZENOH_NOT_LISTENING = (
    "\x1b[2m2026-12-24T10:31:04.592078Z\x1b[0m \x1b[34mDEBUG\x1b[0m app-0 ThreadId(02) "
    "\x1b[2mzenoh::net::runtime::orchestrator\x1b[0m\x1b[2m:\x1b[0m Unable to connect to configured peer "
    "tls/127.0.0.1:45997! Can not create a new TLS link bound to IpAddress(V4(Ipv4Addr([127, 0, 0, 1]))): "
    "[127.0.0.1:45997: Connection refused (os error 111) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/"
    "cc83980/io/zenoh-link-commons/src/tcp.rs:105.] at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/"
    "io/zenoh-link-commons/src/tcp.rs:133. at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/"
    "zenoh-links/zenoh-link-tls/src/unicast.rs:366.. Retry in 20ms.\n")
_ZENOH_BAD_CERT = (
    "\x1b[2m2026-12-24T10:31:11.586335Z\x1b[0m \x1b[34mDEBUG\x1b[0m app-0 ThreadId(02) "
    "\x1b[2mzenoh::net::runtime::orchestrator\x1b[0m\x1b[2m:\x1b[0m Unable to connect to configured peer "
    "tls/127.0.0.1:45997! Can not create a new TLS link bound to IpAddress(V4(Ipv4Addr([127, 0, 0, 1]))): "
    "invalid peer certificate: BadSignature at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/"
    "zenoh-links/zenoh-link-tls/src/unicast.rs:378.. Retry in 100ms.\n")
_ZENOH_ALERT = ("\x1b[2m2026-12-24T10:31:08.831161Z\x1b[0m \x1b[33m WARN\x1b[0m app-1 ThreadId(03) "
                "\x1b[2mzenoh_link_tls::unicast\x1b[0m\x1b[2m:\x1b[0m received fatal alert: DecryptError. "
                "Hint: increase the system open file limit.\n")


def test_a_peer_not_yet_listening_is_not_a_refused_handshake():
    """CI once failed here: a plant that tried before the recorder listened kept Zenoh's
    "Connection refused" as the endpoint's TLS refusal, and the real one (seen a moment later)
    was dropped as a repeat. Route: Zenoh's own log lines, as real runs printed them, read by a
    fresh watch in the order the plant met them; the expected lines are written by hand."""
    from network.zenoh_log import HandshakeWatch

    watch = HandshakeWatch()
    assert watch.take(_ZENOH_NOT_LISTENING) is None and watch.note() == ""
    assert watch.take(_ZENOH_BAD_CERT) == "TLS handshake with tls/127.0.0.1:45997 refused: invalid peer certificate: BadSignature"
    assert watch.take(_ZENOH_BAD_CERT) is None  # once per endpoint
    watch.listen = ["tls/127.0.0.1:45997"]
    assert watch.take(_ZENOH_ALERT).startswith("a peer's TLS handshake on tls/127.0.0.1:45997 was refused: "
                                              "received fatal alert: DecryptError")
    assert watch.note() == ("; TLS handshake with tls/127.0.0.1:45997 refused: invalid peer certificate: BadSignature; "
                            "a peer's TLS handshake on tls/127.0.0.1:45997 was refused: received fatal alert: "
                            "DecryptError (Zenoh does not say from which address)")


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    """Until a socket on 127.0.0.1:port is in LISTEN state (/proc/net/tcp, state 0A), without
    connecting to it: a probe connection would itself be a failed handshake on the listener's side."""
    want = f"0100007F:{port:04X}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
        if any(r.split()[1] == want and r.split()[3] == "0A" for r in rows):
            return
        if proc.poll() is not None:
            raise AssertionError(f"the recorder exited ({proc.returncode}) before it listened: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"nothing listened on 127.0.0.1:{port} within {timeout_s} s")


@pytest.mark.slow
@pytest.mark.wallclock
def test_a_refused_tls_handshake_is_named_by_both_nodes_with_the_endpoint_and_zenohs_reason(tmp_path):
    """Issue 28, item 6. Route: two real node processes started by hand with --tls: a recorder
    with the certificates of one ``ncs certs`` set, a plant with those of another (another CA)
    waiting for it (--start-after recorder). The plant names the endpoint and Zenoh's reason
    (its certificate check of the recorder) as soon as it is refused, and again in the one line
    it exits 2 with; the recorder, whose side Zenoh reports without the peer's address, names
    its listening endpoint and the TLS alert, and exits 1 saying why."""
    assert ncs(["certs", str(tmp_path / "a")]) == 0 and ncs(["certs", str(tmp_path / "b")]) == 0
    ep = f"tls/127.0.0.1:{free_port()}"
    node = [sys.executable, "-m", "network.nodes"]
    common = ["--run-id", "tls", "--scenario", "ch2-event"]
    recorder = subprocess.Popen([*node, "recorder", *common, "--tls", str(tmp_path / "a"), "--listen", ep,
                                 "--out", str(tmp_path), "--startup-timeout-s", "6"],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_listening(int(ep.rsplit(":", 1)[1]), recorder, timeout_s=30.0)
        plant = subprocess.run([*node, "plant", *common, "--tls", str(tmp_path / "b"), "--connect", ep,
                                "--start-after", "recorder", "--startup-timeout-s", "3"],
                               cwd=REPO, capture_output=True, text=True, timeout=60)
        _, rec_err = recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    refused = f"TLS handshake with {ep} refused: invalid peer certificate"
    lines = plant.stderr.strip().splitlines()
    assert plant.returncode == 2 and lines[-1].startswith("ncs node plant: error:"), plant.stderr
    assert refused in lines[-1] and "not up after 3 s" in lines[-1]
    assert any(ln.startswith(f"ncs node plant: {refused}") for ln in lines[:-1]), plant.stderr
    assert "Traceback" not in plant.stderr + rec_err
    assert recorder.returncode == 1
    assert f"a peer's TLS handshake on {ep} was refused: received fatal alert" in rec_err, rec_err
    assert "the run did not begin within 6 s" in rec_err.strip().splitlines()[-1]
