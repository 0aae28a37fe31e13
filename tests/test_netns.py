"""Across hosts for real (issue 12, item 6): two network namespaces, TLS, ``ncs node``.

Two network namespaces joined by a veth pair stand for two hosts: plant and shim in one,
controller and recorder in the other, each started by hand with ``ncs node ... --tls DIR``
(certificates of ``ncs certs``) on ``tls/ADDRESS:PORT`` endpoints, in real time. Where the
kernel has netem, each end of the pair gets ``tc netem delay 5ms loss 1%``; an observer
session in the plant's namespace (the launcher's certificate: it may read everything) takes
the controller's wall-clock diagnostics (``controller/diag``: ``wall_ns`` when a plan left) as
they arrive, and the one-way delay they show is the netem delay.

Needs root and ``ip netns``; skipped with the reason elsewhere. The delay test is skipped
where the kernel has no netem qdisc (``sch_netem``), and the run then crosses the veth without
it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from network.cli import main as ncs
from recordings.mcap_io import read_recording

REPO = Path(__file__).resolve().parent.parent
STEPS = 150
PERIOD_MS = 30.0
NETEM_DELAY_MS = 5.0

pytestmark = [pytest.mark.slow, pytest.mark.wallclock, pytest.mark.timeout(240)]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def _why_not() -> str | None:
    """Why network namespaces cannot be used here, or None."""
    if os.name != "posix" or os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"ncs-probe-{os.getpid()}"
    r = _ip("netns", "add", probe)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


_OBSERVER = r"""
import json, sys, threading, time
from network.session import node_security, open_session
run_id, tls, *endpoints = sys.argv[1:]
root = f"ncs/{run_id}"
lag_ms, done = [], threading.Event()
s = open_session([], endpoints, security=node_security(run_id, "launcher", tls=tls))
def on_diag(sample):
    now = time.time_ns()
    d = json.loads(sample.payload.to_bytes())["data"]
    lag_ms.append((now - d["wall_ns"]) / 1e6)
def on_control(sample):
    if json.loads(sample.payload.to_bytes())["data"].get("verb") == "exit":
        done.set()
s.declare_subscriber(root + "/controller/diag", on_diag)
s.declare_subscriber(root + "/control/*", on_control)
token = s.liveliness().declare_token(root + "/alive/launcher")  # the plant starts after it
done.wait(120)
lag_ms.sort()
print(json.dumps({"plans": len(lag_ms), "median_ms": lag_ms[len(lag_ms) // 2] if lag_ms else None}), flush=True)
s.close()
"""


@pytest.fixture(scope="module")
def two_hosts(tmp_path_factory):
    """The run across two namespaces; its outcome, and whether netem was on."""
    why = _why_not()
    if why is not None:
        pytest.skip(why)
    tmp = tmp_path_factory.mktemp("netns")
    tag = os.getpid() % 100000
    ns = {"a": f"ncs-a-{tag}", "b": f"ncs-b-{tag}"}
    addr = {"a": f"10.213.{tag % 250}.1", "b": f"10.213.{tag % 250}.2"}
    veth = {"a": f"ncsa{tag}", "b": f"ncsb{tag}"}
    procs: list[subprocess.Popen] = []
    try:
        for side in ("a", "b"):
            assert _ip("netns", "add", ns[side]).returncode == 0
        r = _ip("link", "add", veth["a"], "type", "veth", "peer", "name", veth["b"])
        assert r.returncode == 0, r.stderr
        netem = None
        for side in ("a", "b"):
            for cmd in (("link", "set", veth[side], "netns", ns[side]),
                        ("-n", ns[side], "addr", "add", f"{addr[side]}/24", "dev", veth[side]),
                        ("-n", ns[side], "link", "set", veth[side], "up"),
                        ("-n", ns[side], "link", "set", "lo", "up")):
                r = _ip(*cmd)
                assert r.returncode == 0, (cmd, r.stderr)
            tc = subprocess.run(["ip", "netns", "exec", ns[side], "tc", "qdisc", "add", "dev", veth[side], "root",
                                 "netem", "delay", f"{NETEM_DELAY_MS:g}ms", "loss", "1%"],
                                capture_output=True, text=True, timeout=20)
            if tc.returncode != 0:
                netem = f"no netem here (`tc qdisc add ... netem` said: {tc.stderr.strip()})"
        assert ncs(["certs", str(tmp / "certs")]) == 0
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        ep = {"recorder": f"tls/{addr['b']}:7451", "controller": f"tls/{addr['b']}:7452",
              "shim": f"tls/{addr['a']}:7453", "plant": f"tls/{addr['a']}:7454"}
        common = ["--run-id", "netns", "--scenario", "ch2-event", "--steps", str(STEPS), "--realtime",
                  "--period-ms", str(PERIOD_MS), "--tls", str(tmp / "certs"), "--idle-timeout-s", "30"]

        def start(side: str, *args: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
            name = args[3] if args[:3] == ("-m", "network.cli", "node") else "observer"
            with open(tmp / f"{name}.err", "w") as err:
                p = subprocess.Popen(["ip", "netns", "exec", ns[side], sys.executable, *args], cwd=REPO, env=env,
                                     stdout=stdout, stderr=err, text=True, stdin=subprocess.DEVNULL)
            procs.append(p)
            return p

        node = ["-m", "network.cli", "node"]
        rec = start("b", *node, "recorder", *common, "--listen", ep["recorder"], "--out", str(tmp))
        # each node says it is up only once it knows the nodes it sends to (--start-after)
        ctrl = start("b", *node, "controller", *common, "--listen", ep["controller"], "--connect", ep["recorder"],
                     "--start-after", "recorder")
        shim = start("a", *node, "shim", *common, "--listen", ep["shim"], "--connect", ep["recorder"],
                     "--connect", ep["controller"], "--start-after", "recorder,controller")
        # the plant listens too: the observer's liveliness token reaches it only over a link of its own
        plant = start("a", *node, "plant", *common, "--listen", ep["plant"], "--connect", ep["recorder"],
                      "--connect", ep["shim"],
                      "--connect", ep["controller"], "--start-after", "recorder,shim,controller,launcher")
        obs = start("a", "-c", _OBSERVER, "netns", str(tmp / "certs"), *ep.values(), stdout=subprocess.PIPE)
        codes, errs = {}, {}
        deadline = time.monotonic() + 150
        for name, p in (("plant", plant), ("shim", shim), ("controller", ctrl), ("recorder", rec)):
            try:
                p.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            codes[name] = p.poll()
            errs[name] = (tmp / f"{name}.err").read_text()[-2000:]
        try:
            out, _ = obs.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            out = ""
        lag = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        yield {"codes": codes, "errs": errs, "recording": tmp / "netns.mcap", "lag": lag, "netem": netem,
               "ping": _ping(ns["a"], addr["b"])}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        for side in ("a", "b"):
            _ip("netns", "del", ns[side])  # takes its end of the veth pair with it


def _ping(ns: str, addr: str) -> float | None:
    """The median round trip across the veth, by ping (None if ping is not there)."""
    if shutil.which("ping") is None:
        return None
    r = subprocess.run(["ip", "netns", "exec", ns, "ping", "-c", "5", "-i", "0.2", "-q", addr],
                       capture_output=True, text=True, timeout=30)
    for line in r.stdout.splitlines():
        if "min/avg/max" in line:
            return float(line.split("=")[1].split("/")[1])
    return None


def test_a_run_across_two_namespaces_with_tls_completes_and_verifies(two_hosts):
    """Every node exits 0, the recording is complete and ``ncs verify`` re-drives it exactly.

    Independent route: ``ncs verify`` (a fresh controller and plant re-driven from the
    recording), and the nodes' own exit statuses.
    """
    assert two_hosts["codes"] == {"plant": 0, "shim": 0, "controller": 0, "recorder": 0}, two_hosts["errs"]
    rec = read_recording(two_hosts["recording"])
    assert rec.complete
    assert ncs(["verify", str(two_hosts["recording"])]) == 0
    assert two_hosts["lag"]["plans"] > 0  # the observer (launcher's certificate) heard the plans


def test_the_controllers_wall_clock_diagnostics_show_the_netem_delay(two_hosts):
    """The plans cross the veth once to reach the plant's namespace: the controller's
    ``wall_ns`` stamps, read there on arrival, lag by at least netem's 5 ms.

    Independent route: netem's configured delay, and ``ping``'s round trip across the same
    veth (two crossings: at least 10 ms).
    """
    if two_hosts["netem"] is not None:
        pytest.skip(two_hosts["netem"])
    lag = two_hosts["lag"]["median_ms"]
    assert NETEM_DELAY_MS <= lag < NETEM_DELAY_MS + 0.5 * PERIOD_MS
    if two_hosts["ping"] is not None:
        assert two_hosts["ping"] >= 2 * NETEM_DELAY_MS
