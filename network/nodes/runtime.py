"""What every node shares: run arguments, the inbox, the start-up handshake, fault injection.

The node programs (:mod:`network.nodes.plant`, ``controller``, ``shim``, ``recorder``) are
thin drivers of the pure core on this runtime. Every node:

* opens one Zenoh session with the options of :mod:`network.session`;
* reads its inbox with a FIFO subscriber (the fastest receive path: about 45 us for a round
  trip between two processes, against about 110 us through a Python callback and a queue);
  control messages and drop notices that arrive on other keys are re-put into the inbox with
  ``Locality.SESSION_LOCAL``, so they never go on the wire again and never reach the recording;
* stops by itself: an idle watchdog closes the session when nothing arrives for
  ``--idle-timeout-s`` seconds, which makes the blocked ``recv()`` raise (closing is the one
  safe way to interrupt ``recv()``, ECOSYSTEM.md);
* publishes a final ``report`` (its counters) and then waits for the recorder's ``exit``
  before closing, so the report is recorded.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import zenoh

from controller.errors import RunError
from controller.delay import compensation_of
from controller.scenario import Scenario, load_scenario
from controller.registry import build_controller
# the fallback's choices and default live with the [network] table (controller/settings.py);
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.session import SessionError, wait_for_peers

TELEMETRY_BATCH = 100
EXIT_FAILED = 1
EXIT_USAGE = 2


class NodeError(RunError):
    """A node cannot go on (peer gone, nothing received in time); the message says which."""


# -- run configuration shared by every node ------------------------------------------------------
def add_run_args(p: argparse.ArgumentParser) -> None:
    """What every node must agree on: run id, scenario, seed, steps, network, time mode."""
    p.add_argument("--run-id", required=True, help="key-space of the run: ncs/<run-id>/...")
    p.add_argument("--scenario", required=True, help="built-in scenario name or TOML file")
    p.add_argument("--seed", type=int, default=None, help="disturbance and network seed (default: the scenario's)")
    p.add_argument("--steps", type=int, default=None, help="number of steps (default: the scenario's)")
    p.add_argument("--network-json", default="{}", help="JSON object merged over the scenario's [network] table")
    p.add_argument("--realtime", action="store_true", help="run against the wall clock")
    p.add_argument("--period-ms", type=float, default=None,
                   help="real-time step period (default: the scenario's sampling period)")
    p.add_argument("--peers", type=int, default=0,
                   help="wait until this many zenoh peers are connected before declaring ready")
    p.add_argument("--idle-timeout-s", type=float, default=30.0,
                   help="give up when nothing arrives for this long (the node never hangs)")
    p.add_argument("--controller-factory", default=None,
                   help="MODULE:CALLABLE or FILE.py:CALLABLE building the controller from the scenario "
                        "(default: controller.scenario.build_controller)")
    p.add_argument("--start-after", default="", metavar="NODES",
                   help="plant started by hand: start when these nodes are up, e.g. recorder,shim,controller "
                        "(without it the plant waits for the launcher's go)")
    p.add_argument("--inject", action="append", default=[], metavar="STEP:KIND", help=argparse.SUPPRESS)
    # fault injection for tests: plant/controller publish a malformed message (KIND: type, dim,
    # nan, json) on their tx link at virtual step STEP; controller KIND 'die' kills itself
    # (SIGKILL) when it receives the measurement of STEP, 'hang' stops answering
    p.add_argument("--out", default="runs", help="recorder: directory of the MCAP file")
    p.add_argument("--recording", default=None, help="recorder: MCAP path (default: OUT/<run-id>.mcap)")


def resolve_run(args: argparse.Namespace) -> tuple[Scenario, int, int]:
    """The scenario with the network overrides applied, the seed and the number of steps.

    Parameters
    ----------
    args : argparse.Namespace
        ``scenario``, ``seed``, ``steps`` and ``network_json`` (a JSON object merged over the
        scenario's ``[network]`` table).

    Returns
    -------
    scn : Scenario
        With the merged table, parsed again (``scn.net``).
    seed : int
    steps : int

    Raises
    ------
    ScenarioError
        A bad scenario or network table (the merged one included), or compensation asked of
        a nonlinear plant.
    ValueError
        ``--network-json`` that is not a JSON object, or ``--steps`` below 1.
    """
    scn = load_scenario(args.scenario)
    try:
        overrides = json.loads(args.network_json)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--network-json: not JSON ({exc})") from None
    if not isinstance(overrides, dict):
        raise ValueError("--network-json: must be a JSON object")
    if overrides:
        scn = scn.replace(network={**scn.network, **overrides})  # replace() parses the merged table
    seed = scn.seed if args.seed is None else int(args.seed)
    steps = scn.steps if args.steps is None else int(args.steps)
    if steps < 1:
        raise ValueError(f"--steps: must be >= 1, got {steps}")
    compensation_of(scn)  # compensate_steps >= 1 needs a linear plant
    return scn, seed, steps


def load_factory(spec: str | None) -> Callable[[Scenario], Any]:
    """The controller builder named by ``MODULE:CALLABLE`` or ``FILE.py:CALLABLE``."""
    if spec is None:
        return build_controller
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name:
        raise ValueError(f"--controller-factory {spec!r}: expected MODULE:CALLABLE or FILE.py:CALLABLE")
    if target.endswith(".py"):
        path = Path(target)
        if not path.exists():
            raise ValueError(f"--controller-factory: no file {path}")
        spec_ = importlib.util.spec_from_file_location(f"_ncs_factory_{path.stem}", path)
        module = importlib.util.module_from_spec(spec_)
        spec_.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    factory = getattr(module, name, None)
    if not callable(factory):
        raise ValueError(f"--controller-factory: {target} has no callable {name!r}")
    return factory


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for pkg in ("ncs-cosim", "numpy", "scipy", "eclipse-zenoh", "mcap", "osqp", "clarabel", "cvxpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                           cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


# -- the inbox: one FIFO subscriber, control and side channels folded into it ----------------------
class Inbox:
    """A node's receive side.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression of the FIFO subscriber (a ``**`` wildcard under the node's rx keys).
    wake_key : str
        A key matched by ``key`` on which side messages are re-put locally.
    keys : Keys
    node : str
        This node's name (control messages name their target node or ``*``).
    idle_timeout_s : float
    side_keys : list of str
        Further keys whose messages are folded into the inbox (e.g. drop notices).
    """

    def __init__(self, session: zenoh.Session, key: str, wake_key: str, keys: Keys, node: str,
                 idle_timeout_s: float, side_keys: tuple[str, ...] = (), fold_control: bool = True,
                 capacity: int | None = None) -> None:
        self.session, self.wake_key, self.node = session, wake_key, node
        self.idle_timeout_s = idle_timeout_s
        self.last = time.monotonic()
        self.timed_out = False
        self._stop = False
        if capacity is None:
            self.sub = session.declare_subscriber(key)
        else:
            self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._side = []
        if fold_control:
            self._side.append(session.declare_subscriber(keys.root + "/control/*", self._on_control))
        for k in side_keys:
            self._side.append(session.declare_subscriber(k, self._on_side))
        self._watch = threading.Thread(target=self._watchdog, daemon=True)
        self._watch.start()

    def _local(self, key: str, payload: bytes) -> None:
        # the original key travels in the attachment so the node can tell side messages apart
        self.session.put(self.wake_key, payload, attachment=key.encode(),
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _on_control(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            msg = wire.parse(payload)
        except MessageError:
            return
        if msg.get("node") in (self.node, "*"):
            self._local(str(sample.key_expr), payload)

    def _on_side(self, sample: zenoh.Sample) -> None:
        self._local(str(sample.key_expr), sample.payload.to_bytes())

    def _watchdog(self) -> None:
        while not self._stop:
            time.sleep(0.05)
            if time.monotonic() - self.last > self.idle_timeout_s and not self._stop:
                self.timed_out = True
                self.session.close()
                return

    def recv(self) -> tuple[str, bytes]:
        """(key, payload) of the next message; side messages come with their original key."""
        try:
            sample = self.sub.recv()
        except zenoh.ZError:
            if self.timed_out:
                raise NodeError(f"{self.node}: nothing received for {self.idle_timeout_s:g} s "
                                "(a peer died or hung); giving up") from None
            raise NodeError(f"{self.node}: zenoh session closed") from None
        self.last = time.monotonic()
        att = sample.attachment
        key = att.to_bytes().decode() if att is not None else str(sample.key_expr)
        return key, sample.payload.to_bytes()

    def try_recv(self) -> tuple[str, bytes] | None:
        try:
            sample = self.sub.try_recv()
        except zenoh.ZError:
            raise NodeError(f"{self.node}: zenoh session closed") from None
        if sample is None:
            return None
        self.last = time.monotonic()
        att = sample.attachment
        key = att.to_bytes().decode() if att is not None else str(sample.key_expr)
        return key, sample.payload.to_bytes()

    def wake(self, payload: bytes) -> None:
        """Put ``payload`` into this inbox (from any thread): ends a blocked :meth:`recv`."""
        self._local(self.wake_key, payload)

    def touch(self) -> None:
        """Tell the idle watchdog the node is busy (long local work is not a hang)."""
        self.last = time.monotonic()

    def close(self) -> None:
        self._stop = True


def control_verb(payload: bytes) -> tuple[str, dict]:
    msg = wire.parse(payload)
    data = msg.get("data", {})
    return str(data.get("verb", "")), data


_TOKENS: list = []  # liveliness tokens live as long as the node's session


def announce_ready(session: zenoh.Session, keys: Keys, node: str, args: argparse.Namespace) -> None:
    """Say ``ready`` (to the launcher) and hold a liveliness token (for nodes started by hand)."""
    if args.peers:
        wait_for_peers(session, args.peers, 10.0, node)
    _TOKENS.append(session.liveliness().declare_token(f"{keys.root}/alive/{node}"))
    session.put(keys.control_ready, wire.encode(wire.control(node, verb="ready", pid=os.getpid())))


def wait_alive(session: zenoh.Session, keys: Keys, nodes: list[str], timeout_s: float) -> None:
    """Block until every node in ``nodes`` holds its liveliness token (already or later)."""
    seen: set[str] = set()
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cond:
                seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
                cond.notify_all()

    sub = session.liveliness().declare_subscriber(f"{keys.root}/alive/*", on_token, history=True)
    deadline = time.monotonic() + timeout_s
    with cond:
        while not set(nodes) <= seen:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = ", ".join(sorted(set(nodes) - seen))
                raise SessionError(f"plant: {missing} not reachable after {timeout_s:g} s "
                                   "(start them first, or check --connect endpoints and --run-id)")
            cond.wait(min(left, 0.1))
    sub.undeclare()


def wait_exit(inbox: Inbox, node: str, timeout_s: float = 10.0) -> None:
    """After the report: wait for the recorder's ``exit`` (so the report is recorded)."""
    inbox.idle_timeout_s = timeout_s
    inbox.touch()
    while True:
        try:
            key, payload = inbox.recv()
        except NodeError:
            return
        if key.endswith("/control/exit") or key.endswith("/control/stop"):
            verb, _ = control_verb(payload)
            if verb in ("exit", "abort"):
                return


MALFORMED = ("type", "dim", "nan", "json")


def parse_injections(items: list[str]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for item in items:
        step, _, kind = item.partition(":")
        if kind not in ("type", "dim", "nan", "json", "die", "hang"):
            raise ValueError(f"--inject {item!r}: KIND one of type, dim, nan, json, die, hang")
        out.setdefault(int(step), []).append(kind)
    return out


def malformed(valid: dict, kind: str) -> bytes:
    """A corrupted copy of a valid message (what a buggy or hostile sender might put)."""
    bad = json.loads(json.dumps(valid))
    if kind == "type":
        bad["seq"] = "seven"
    elif kind == "dim":
        if "x" in bad:
            bad["x"] = bad["x"] + [0.0]
        else:
            bad["plan"]["inputs"][0] = bad["plan"]["inputs"][0] + [0.0]
    elif kind == "nan":
        if "x" in bad:
            bad["x"][0] = float("nan")
        else:
            bad["plan"]["inputs"][0][0] = float("nan")
        return json.dumps(bad).encode()  # json writes NaN: not JSON, but what a sloppy sender emits
    elif kind == "json":
        return b'{"type": "measurement", "seq": '
    return json.dumps(bad).encode()
