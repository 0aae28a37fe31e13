"""What every node shares: run arguments, the inbox, the start-up handshake, fault injection.

The node programs (:mod:`network.nodes.plant`, ``controller``, ``shim``, ``recorder``) are
thin drivers of the pure core on this runtime. Every node:

* opens one Zenoh session with the options of :mod:`network.session`;
* reads its inbox with a FIFO subscriber (the fastest receive path: about 45 us for a round
  trip between two processes, against about 110 us through a Python callback and a queue);
  control messages and drop notices that arrive on other keys are re-put into the inbox with
  ``Locality.SESSION_LOCAL``, so they never go on the wire again and never reach the recording;
* starts when the others are up, however long that takes: during start-up (the controller
  designs itself before it says ready, which can take minutes for a user's system) no idle
  watchdog applies; the start-up is bounded by ``--startup-timeout-s`` instead (and, for a
  node started by the launcher, by the launcher being alive), and the node tells what it is
  doing on ``control/status`` about once a second (:mod:`network.nodes.startup`);
* stops by itself once the run has begun: an idle watchdog closes the session when nothing
  arrives for ``--idle-timeout-s`` seconds, which makes the blocked ``recv()`` raise (closing
  is the one safe way to interrupt ``recv()``, ECOSYSTEM.md);
* publishes a final ``report`` (its counters) and then waits for the recorder's ``exit``
  before closing, so the report is recorded.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import orjson
import zenoh

from controller.errors import RunError
from controller.delay import compensation_of
from controller.scenario import BUILTINS, Scenario, load_scenario
# the fallback's choices and default live with the [network] table (controller/settings.py);
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.security import verb_allowed
from network.session import add_security_args
# the start-up (handshake, waits, status) lives in network.nodes.startup; the node programs
# import it from here with the rest of the runtime
from network.nodes.startup import (EXIT_FAILED, STARTUP, STARTUP_TIMEOUT_S, announce_ready,  # noqa: F401
                                   start_status, wait_alive)

TELEMETRY_BATCH = 100
# A node's inbox (its subscriber's FIFO). Zenoh's receiving and sending share one thread
# (network.session.RUNTIME): when a FIFO is full that thread waits for the node to read, and
# sends nothing meanwhile, so a node blocked in a put waiting for room in the send queue would
# never read again. Zenoh's default of 256 can fill when a peer floods a node (`ncs play
# --fast` into a controller); this much cannot, and holds only what is waiting.
INBOX_CAPACITY = 1 << 20
EXIT_USAGE = 2


class NodeError(RunError):
    """A node cannot go on (peer gone, nothing received in time); the message says which."""


# -- run configuration shared by every node ------------------------------------------------------
def _cpu_list(text: str) -> frozenset[int]:
    try:
        cpus = frozenset(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated CPU ids, got {text!r}") from None
    if not cpus:
        raise argparse.ArgumentTypeError(f"no CPU id in {text!r}")
    allowed = os.sched_getaffinity(0)
    if not cpus <= allowed:
        raise argparse.ArgumentTypeError(f"CPUs {text!r}: not among those this process may use "
                                         f"({','.join(map(str, sorted(allowed)))})")
    return cpus


def place_process(cpus: frozenset[int] | None = None) -> None:
    """Keep every thread of this process on ``cpus`` (None: leave them where they are).

    Linux applies it to one thread at a time, and a thread inherits it from the one that starts
    it: set before the session opens, zenoh's threads get it, and each thread that exists
    already (numpy's BLAS starts one at import) is set here by its id.

    Raises
    ------
    ValueError
        When the kernel refuses (the CPUs are no longer this process's to use).
    """
    if not cpus:
        return
    for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:  # a thread that has ended
            continue
        except OSError as exc:
            raise ValueError(f"--cpus {','.join(map(str, sorted(cpus)))}: {exc.strerror}") from None


def node_cpus(allowed: set[int] | frozenset[int], pick: int) -> dict[str, frozenset[int]]:
    """Where ``ncs run`` places its nodes: the transmissions' path on one CPU, the recorder on the others.

    A transmission crosses the plant, the shim, the controller and the shim again, one after
    the other, and only one transmission is in flight: the path is serial. On one CPU each
    hop hands over to a process on a CPU that is running; spread over idle CPUs, each hop
    wakes one, which on these machines (virtual CPUs, the host's halt polling) costs more than
    the hop. Measured: the run's phase 0.83-0.89x, three alternated 10^4-step pairs (README,
    "Benchmarks"). The recorder, off the path, gets the other CPUs. With fewer than two CPUs
    nothing is placed.

    Parameters
    ----------
    allowed : set of int
        The CPUs the launcher may use (``os.sched_getaffinity(0)``).
    pick : int
        Chooses the path's CPU among them (``pick % len(allowed)`` of the sorted ids; the
        launcher's pid, so that runs started side by side tend to take different CPUs).

    Returns
    -------
    dict
        Node -> its CPUs; empty when nothing is placed.
    """
    cpus = sorted(allowed)
    if len(cpus) < 2:
        return {}
    path = cpus[pick % len(cpus)]
    rest = frozenset(cpus) - {path}
    return {"plant": frozenset({path}), "shim": frozenset({path}), "controller": frozenset({path}), "recorder": rest}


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
                   help="once the run has begun: give up when nothing arrives for this long "
                        "(the node never hangs)")
    p.add_argument("--startup-timeout-s", type=float, default=STARTUP_TIMEOUT_S,
                   help="give up when the run has not begun after this long: the controller's "
                        f"design, the other nodes, the launcher's go (default {STARTUP_TIMEOUT_S:g})")
    p.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    # set by the launcher: during start-up a node whose parent is no longer this PID gives up
    p.add_argument("--controller-factory", default=None,
                   help="MODULE:CALLABLE or FILE.py:CALLABLE building the controller from the scenario "
                        "(default: the registry's controller on the cached design, network.design_cache)")
    p.add_argument("--start-after", default="", metavar="NODES",
                   help="started by hand: the plant starts the run when these nodes are up, e.g. "
                        "recorder,shim,controller (without it the plant waits for the launcher's go); "
                        "another node declares itself up only once these are (the shim: "
                        "recorder,controller; the controller: recorder)")
    p.add_argument("--inject", action="append", default=[], metavar="STEP:KIND", help=argparse.SUPPRESS)
    # fault injection for tests: plant/controller publish a malformed message (KIND: type, dim,
    # nan, json) on their tx link at virtual step STEP; controller KIND 'die' kills itself
    # (SIGKILL) when it receives the measurement of STEP, 'hang' stops answering
    p.add_argument("--links-via", choices=("wire", "shim"), default="wire",
                   help="recorder: hear the link hops on the link keys themselves (wire, the default: "
                        "nodes by hand, ncs play) or from the shim, eight transmissions' hops in one "
                        "message (shim: what ncs run uses; no extra subscriber on the link keys); "
                        "controller: publish each diagnostic on its own key (wire) or attach it to "
                        "the plan for the shim to hand to the recorder with the hops (shim)")
    p.add_argument("--cpus", type=_cpu_list, default=None, metavar="LIST",
                   help="run every thread of this node on these CPUs only (comma-separated ids), set "
                        "before its session opens (ncs run --pin auto: node_cpus)")
    p.add_argument("--out", default="runs", help="recorder: directory of the MCAP file")
    p.add_argument("--recording", default=None, help="recorder: MCAP path (default: OUT/<run-id>.mcap)")
    p.add_argument("--rerun", default=None, metavar="spawn|connect[=ADDR]|save=FILE.rrd",
                   help="recorder: stream the run to Rerun as it is recorded (recordings.live_rerun)")
    add_security_args(p)  # --tls DIR (network.security), the launcher's --credentials DIR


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


def run_limits_of(scn: Scenario, steps: int) -> wire.RunLimits:
    """The run's limits on the steps and virtual times its messages name (:func:`network.messages.run_limits`)."""
    return wire.run_limits(steps, scn.sampling_period_s, compensation_of(scn))


# -- paths: resolved against the caller's working directory ---------------------------------------
def caller_path(path: str) -> str:
    """``path`` made absolute against this process's working directory (the caller's).

    The launcher starts the nodes in another directory, so every path is made absolute
    before it is handed to a child process; a node started by hand does the same.
    """
    return os.path.abspath(os.path.expanduser(path))


def caller_scenario(spec: str) -> str:
    """A scenario argument with a file path made absolute; a built-in name is left as it is.

    A name is a built-in one first, as in :func:`controller.scenario.load_scenario`.
    """
    if spec in BUILTINS:
        return spec
    return caller_path(spec)


def caller_factory(spec: str | None) -> str | None:
    """``FILE.py:CALLABLE`` with the file made absolute (``MODULE:CALLABLE`` unchanged)."""
    if spec is None:
        return None
    target, sep, name = spec.rpartition(":")
    if sep and target.endswith(".py"):
        return f"{caller_path(target)}:{name}"
    return spec


def absolute_node_paths(args: argparse.Namespace) -> None:
    """Make the path flags of a node's command line absolute, in place.

    ``--scenario`` (when a file), ``--controller-factory FILE.py:CALLABLE``, ``--out`` and
    ``--recording``, against the working directory of the caller.
    """
    args.scenario = caller_scenario(args.scenario)
    args.controller_factory = caller_factory(args.controller_factory)
    args.out = caller_path(args.out)
    if args.recording:
        args.recording = caller_path(args.recording)


def load_factory(spec: str | None) -> Callable[[Scenario], Any]:
    """The controller builder named by ``MODULE:CALLABLE`` or ``FILE.py:CALLABLE``.

    The builder returned marks the node's start-up as ``designing`` while it runs
    (:data:`STARTUP`), which the launcher shows and names if the start-up times out.
    """
    if spec is None:
        from network.design_cache import cached_controller  # the controller node's alone (scipy, cvxpy)

        return _designing(cached_controller)
    from controller.user_code import CallableSpecError, load_callable

    try:
        factory = load_callable(spec, module_prefix="_ncs_factory_")
    except CallableSpecError as exc:
        raise ValueError(f"--controller-factory {spec!r}: {exc}" if exc.kind == "malformed"
                         else f"--controller-factory: {exc}") from None
    return _designing(factory)


def _designing(factory: Callable[[Scenario], Any]) -> Callable[[Scenario], Any]:
    @functools.wraps(factory)
    def build(scn: Scenario) -> Any:
        with STARTUP.doing("designing"):
            return factory(scn)
    return build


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
        Once the run has begun: nothing received for this long closes the session. Before,
        the start-up's limits apply (:data:`STARTUP`), however long the others take to be
        ready. The run begins with the first message that is not a start-up control message
        (a measurement, a plan, telemetry; the launcher's ``go``) or with :meth:`touch`.
    side_keys : list of str
        Further keys whose messages are folded into the inbox (e.g. drop notices).
    fold_control : bool
        Fold the control messages addressed to this node (or ``*``) into the inbox.
    capacity : int or None
        Size of the subscriber's FIFO (None: :data:`INBOX_CAPACITY`).
    """

    def __init__(self, session: zenoh.Session, key: str, wake_key: str, keys: Keys, node: str,
                 idle_timeout_s: float, side_keys: tuple[str, ...] = (), fold_control: bool = True,
                 capacity: int | None = None) -> None:
        self.session, self.wake_key, self.node = session, wake_key, node
        self.idle_timeout_s = idle_timeout_s
        self.last = time.monotonic()
        self.running = False  # the run has begun: the idle watchdog counts from then on
        self._startup_ctl = (keys.root + "/control/ready", keys.root + "/control/status")
        self.timed_out = False
        self.gave_up: str | None = None
        self._stop = False
        # the node's hop counters, set by its main loop: answered on the launcher's ``where``
        # (from a thread of its own, so a node whose main loop hangs still answers)
        self.progress: dict = {}
        self.attachment: bytes | None = None  # the last message's attachment (not a side message's)
        self._keys = keys
        self._nonce = os.urandom(16).hex().encode() + b"|"  # marks this inbox's own side messages
        capacity = INBOX_CAPACITY if capacity is None else capacity
        self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._side = []
        if fold_control:
            self._side.append(session.declare_subscriber(keys.root + "/control/*", self._on_control))
        for k in side_keys:
            self._side.append(session.declare_subscriber(k, self._on_side))
        self._watch = threading.Thread(target=self._watchdog, daemon=True)
        self._watch.start()

    def _local(self, key: str, payload: bytes) -> None:
        # the original key travels in the attachment so the node can tell side messages apart,
        # after a nonce of this inbox: a put of another session on the wake key (which lies under
        # the node's subscription) cannot pass for a side message of another key (issue 28)
        self.session.put(self.wake_key, payload, attachment=self._nonce + key.encode(),
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _on_control(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            msg = wire.parse(payload)
        except MessageError:
            return
        if msg.get("node") not in (self.node, "*"):
            return
        if control_verb(payload, str(sample.key_expr))[0] == WHERE:
            # from a thread of its own: this callback runs on the thread that also sends and
            # receives (network.session.RUNTIME), which is kept free of anything that can wait
            threading.Thread(target=self._answer_where, daemon=True).start()
            return
        self._local(str(sample.key_expr), payload)

    def _answer_where(self) -> None:
        try:
            answer_where(self.session, self._keys, self.node, self.progress)
        except zenoh.ZError:  # closing: nothing to answer for
            pass

    def _on_side(self, sample: zenoh.Sample) -> None:
        self._local(str(sample.key_expr), sample.payload.to_bytes())

    def _watchdog(self) -> None:
        while not self._stop:
            time.sleep(0.05)
            if self._stop:
                return
            if not self.running:
                self.gave_up = STARTUP.given_up()
                if self.gave_up is not None:
                    self.session.close()
                    return
            elif (gone := STARTUP.launcher_gone()) is not None:
                self.gave_up = gone
                self.session.close()
                return
            elif time.monotonic() - self.last > self.idle_timeout_s:
                self.timed_out = True
                self.session.close()
                return

    def _arrived(self, key: str) -> None:
        self.last = time.monotonic()
        if not self.running and key not in self._startup_ctl:
            self.running = True

    def _closed(self) -> NodeError:
        if self.gave_up is not None:
            return NodeError(f"{self.node}: {self.gave_up}; giving up")
        if self.timed_out:
            return NodeError(f"{self.node}: nothing received for {self.idle_timeout_s:g} s "
                             "(a peer died or hung); giving up")
        return NodeError(f"{self.node}: zenoh session closed")

    def recv(self) -> tuple[str, bytes]:
        """(key, payload) of the next message; side messages come with their original key.

        A message's own attachment (a side message's is its key) is :attr:`attachment` until
        the next one: the controller's diagnostics ride on its plans to the shim.
        """
        try:
            sample = self.sub.recv()
        except zenoh.ZError:
            raise self._closed() from None
        return self._take(sample)

    def try_recv(self) -> tuple[str, bytes] | None:
        """(key, payload) of the next message if one is there, else None (never blocks)."""
        try:
            sample = self.sub.try_recv()
        except zenoh.ZError:
            raise self._closed() from None
        if sample is None:
            return None
        return self._take(sample)

    def _take(self, sample: zenoh.Sample) -> tuple[str, bytes]:
        att = sample.attachment
        key = str(sample.key_expr)
        raw = None if att is None else att.to_bytes()
        if raw is not None and key == self.wake_key and raw.startswith(self._nonce):
            key, self.attachment = raw[len(self._nonce):].decode(), None
        else:
            self.attachment = None if att is None else att.to_bytes()
        self._arrived(key)
        return key, sample.payload.to_bytes()

    def wake(self, payload: bytes) -> None:
        """Put ``payload`` into this inbox (from any thread): ends a blocked :meth:`recv`."""
        self._local(self.wake_key, payload)

    def touch(self) -> None:
        """Tell the idle watchdog the node is busy (long local work is not a hang).

        Touching also marks the run as begun (the plant touches at every step).
        """
        self.last = time.monotonic()
        self.running = True

    def close(self) -> None:
        self._stop = True


WHERE = "where"


def where_key(keys: Keys) -> str:
    """The key of the nodes' answers to the launcher's ``where`` (their hop counters)."""
    return keys.control_where


def answer_where(session: zenoh.Session, keys: Keys, node: str, progress: dict) -> None:
    """Answer the launcher's ``where``: ``node``'s hop counters (who holds a transmission)."""
    session.put(where_key(keys), wire.encode(wire.control("launcher", verb="here", who=node,
                                                          progress=dict(progress))))


# -- the shim's hops for the recorder: several transmissions' in one message ---------------------
def hops_key(keys: Keys) -> str:
    """The key on which the shim hands the recorder the sides of its hops (never recorded itself).

    The recorder and the launcher stay off the link keys (every extra subscriber on a link key
    costs its publisher, ECOSYSTEM.md): the shim, which sees every hop, sends the recorder the
    message it received (tx) with what it made of it (rx or drop notice): the two hops of
    several transmissions and the controller's diagnostics (attached to its plans) in one
    message (:class:`HopBatch`).
    """
    return keys.shim_hops


def pack_hops(parts: list[tuple[str, bytes, float | None]]) -> bytes:
    """``(key, payload, vt)`` parts in one message: a 4-byte header length, a JSON header, the payloads.

    ``vt`` is the virtual time the part is logged at (None: the shim did not accept it, the
    recorder checks it itself).
    """
    header = orjson.dumps([[k, len(p), vt] for k, p, vt in parts])
    return b"".join([len(header).to_bytes(4, "little"), header, *(p for _, p, _ in parts)])


class HopBatch:
    """The shim's hops on their way to the recorder: ``per`` transmissions' in one message.

    An uplink's parts (the measurement received, its forwarded copy or drop notice) wait for
    the answer's; a downlink's parts (the plan, its copy or drop notice, the controller's
    diagnostic) or a rejected message's complete a transmission, and every ``per``-th goes out
    with everything waiting. At most ``limit`` parts wait (uplinks that no plan answers: a
    controller that died, losses), and whatever waits goes out when the shim stops
    (:meth:`take`). Every message costs its publisher, its subscriber and both Zenoh runtimes
    (ECOSYSTEM.md), and the recorder's work, woken once for ``per`` transmissions, competes
    less often with the loop's. The recorder writes a time only once it holds every hop before
    it, so holding them delays its writing by at most ``per`` transmissions, never its content.

    Parameters
    ----------
    per : int
        Transmissions a message.
    limit : int
        Parts held at most.
    """

    def __init__(self, per: int = 1, limit: int = 16) -> None:
        self.per, self.limit = per, limit
        self._parts: list[tuple[str, bytes, float | None]] = []
        self._done = 0

    def add(self, parts: list[tuple[str, bytes, float | None]], link: str | None) -> bytes | None:
        """Hold ``parts`` of a message on ``link`` (None: a rejected one); the message to send now, or None."""
        self._parts.extend(parts)
        if link != "uplink":
            self._done += 1
        if self._done < self.per and len(self._parts) < self.limit:
            return None
        return self.take()

    def take(self) -> bytes | None:
        """Everything held, packed (:func:`pack_hops`), or None when nothing is."""
        self._done = 0
        if not self._parts:
            return None
        data, self._parts = pack_hops(self._parts), []
        return data


def unpack_hops(data: bytes) -> list[tuple[str, bytes, float | None]]:
    """The parts of :func:`pack_hops`; :class:`MessageError` when ``data`` is not in that shape."""
    try:
        size = int.from_bytes(data[:4], "little")
        header = orjson.loads(data[4:4 + size])
        out, pos = [], 4 + size
        for key, length, vt in header:
            out.append((str(key), data[pos:pos + int(length)], None if vt is None else float(vt)))
            pos += int(length)
    except (orjson.JSONDecodeError, TypeError, ValueError) as exc:
        raise MessageError(f"hops message: {exc}") from None
    if pos != len(data):
        raise MessageError(f"hops message: {len(data) - pos} bytes after the parts")
    return out


def control_verb(payload: bytes, key: str) -> tuple[str, dict]:
    """(verb, data) of a control message on ``key`` that is to be acted on, else ``("", {})``.

    A verb is acted on only on its own key (:data:`network.security.CONTROL_VERBS`; without a
    launcher, :data:`network.security.HAND_STARTED_VERBS`): an ``abort`` on ``control/status``,
    where every role may put, or a ``stop`` on ``control/ready``, is nothing (issue 28). ``("",
    {})`` too for a message that is not a valid control message.
    """
    chunk = key.rpartition("/control/")[2] if "/control/" in key else ""
    try:
        data = wire.validate("control", wire.parse(payload))["data"]
    except MessageError:
        return "", {}
    verb = data.get("verb", "")
    if not isinstance(verb, str) or not verb_allowed(verb, chunk, launcher=STARTUP.parent_pid is not None):
        return "", {}
    return verb, data


def await_subscriber(pub: Any, timeout_s: float = 10.0) -> bool:
    """Wait, bounded, until ``pub`` has a matching subscriber; whether it has one.

    A node says it is ready once its own subscribers are declared, but a peer learns of them
    asynchronously: a put made before the publishing session knows of a subscriber reaches
    nobody (seen in CI: the shim's first forward to a controller that had declared its
    subscriber, and the run hung at step 0). The first put on each link waits for its
    subscriber; after ``timeout_s`` it is made anyway (and the run's watchdog names the hang).
    """
    deadline = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.001)
    return True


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
            verb, _ = control_verb(payload, key)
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
