"""The four node programs: plant, controller, shim, recorder. Each is its own OS process.

Nodes are thin: they decode, call the pure core (plant model, plan buffer, controller, shim
models, MCAP writer), encode and publish. Every node:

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

Virtual time (default): the plant advances freely while no measurement is outstanding; when it
sends one it waits for the answer's fate (the plan, stamped by the shim with its virtual
delivery time, or a drop notice) and applies the plan from the step at which it arrives.
Real time (``--realtime``): the plant steps against the wall clock and the shim holds each
message for its delay.
"""

from __future__ import annotations

import argparse
import heapq
import importlib
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zenoh

from controller.delay import DelayCompensated, compensated, compensation_of
from controller.scenario import Scenario, build_controller, load_scenario
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.session import SessionError, add_session_args, publisher, session_from_args, wait_for_peers
from network.shim import links_from_network
from plant.plan_buffer import REASON_RECOVERY, PlanBuffer
from recordings.metrics import percentile_us

FALLBACKS = ("hold", "zero")
DEFAULT_FALLBACK = "hold"
TELEMETRY_BATCH = 100
EXIT_FAILED = 1
EXIT_USAGE = 2


class NodeError(RuntimeError):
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
    """The scenario with the network overrides applied, the seed and the number of steps."""
    scn = load_scenario(args.scenario)
    try:
        overrides = json.loads(args.network_json)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--network-json: not JSON ({exc})") from None
    if not isinstance(overrides, dict):
        raise ValueError("--network-json: must be a JSON object")
    if overrides:
        scn = scn.replace(network={**scn.network, **overrides})
    seed = scn.seed if args.seed is None else int(args.seed)
    steps = scn.steps if args.steps is None else int(args.steps)
    if steps < 1:
        raise ValueError(f"--steps: must be >= 1, got {steps}")
    fb = scn.network.get("fallback", DEFAULT_FALLBACK)
    if fb not in FALLBACKS:
        raise ValueError(f"network fallback {fb!r}: one of {', '.join(FALLBACKS)}")
    links_from_network(scn.network, seed, scn.sampling_period_s)  # validates the network table
    compensation_of(scn)  # compensate_steps: an integer >= 0, and a linear plant when >= 1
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


# -- plant ---------------------------------------------------------------------------------------
def run_plant(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The plant process: model, disturbance, sensor trigger, plan buffer, actuator.

    The step logic is that of :func:`plant.simulation.simulate`; what the network adds:

    * one measurement outstanding at a time: while it is unanswered the trigger is not tested
      (there is nothing newer to compare with) and the plant continues the current plan;
    * a plan delivered at virtual time ``vt`` is installed at step ``ceil(vt)`` and applied
      from its index ``step - plan.t`` (late plans start in their middle);
    * when no plan covers a step, the declared fallback applies (``hold``: the last applied
      input, ``zero``); each fallback stretch is an event;
    * a lost measurement or plan (drop notice, standing for a timeout of
      ``resend_timeout_ms``, default one sampling period) is recovered by sending a fresh
      measurement with reason ``recovery`` at the first step after the timeout;
    * delay-aware loop (``network.compensate_steps = d >= 1``, :mod:`controller.delay`): each
      measurement after step 0 carries ``u_ahead``, the d inputs the actuator will apply at
      t .. t+d-1 from the plan in force (else the fallback); a plan that starts later than its
      delivery waits in the buffer, and no measurement is sent while it waits; a plan's due
      measurement is sent d steps before its step H (:class:`PlanBuffer`). The run starts
      when the first plan is in: the answer to the measurement of step 0 is applied from step 0
      whatever its delay, and a loss at step 0 is re-sent at once (the loop is closed before
      the plant starts moving, as at a real commissioning).
    """
    from plant.simulation import disturbance_sequence, make_plant

    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    step_ms = 1000.0 * scn.sampling_period_s
    fallback = scn.network.get("fallback", DEFAULT_FALLBACK)
    d_comp = compensation_of(scn)
    timeout_steps = max(1, math.ceil(float(scn.network.get("resend_timeout_ms", step_ms)) / step_ms - 1e-9))
    realtime = bool(args.realtime)
    period_s = (args.period_ms if args.period_ms else step_ms) / 1000.0

    injections = parse_injections(args.inject)
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = plant.reset()
    buffer = PlanBuffer(lead=d_comp)
    pub_meas = publisher(session, keys.tx_uplink)
    pub_tel = publisher(session, keys.telemetry)
    pub_event = publisher(session, keys.event("plant"))
    inbox = Inbox(session, keys.root + "/rx/downlink/**", keys.root + "/rx/downlink/local", keys, "plant",
                  args.idle_timeout_s, side_keys=(keys.drop_uplink, keys.drop_downlink))
    announce_ready(session, keys, "plant", args)
    if args.start_after:
        # started by hand: begin when the named nodes are up (their subscribers are declared
        # before their liveliness tokens)
        wait_alive(session, keys, [n for n in args.start_after.split(",") if n], args.idle_timeout_s)
    else:
        # wait for the launcher's go: every other node has declared its subscribers by then
        while True:
            key, payload = inbox.recv()
            if key.endswith("/control/go"):
                break
            if key.endswith("/control/stop"):
                return EXIT_FAILED

    counts = {"meas_sent": 0, "answers": 0, "plans_applied": 0, "late_plans": 0, "expired_plans": 0,
              "fallback_steps": 0, "fallback_events": 0, "resends": 0, "losses_seen": 0,
              "rejected": 0, "unexpected": 0}
    seq = 0
    outstanding: dict | None = None   # the measurement in flight: seq, t, resend
    pending: tuple[int, Any] | None = None  # (install step, Plan) of the answer known to come
    recovery_at: int | None = None
    resend_count = 0
    last_u = np.zeros(m)
    in_fallback = False
    rows: dict[str, list] = {k: [] for k in ("x", "u", "w", "trigger", "source", "plan_t")}
    t0 = 0
    aborted = None
    t_start = time.monotonic()

    def event(vt: float, kind: str, **detail: Any) -> None:
        pub_event.put(wire.encode(wire.event("plant", vt, kind, **detail)))

    def handle(key: str, payload: bytes, t: int) -> None:
        """One received message; updates outstanding/pending/recovery."""
        nonlocal outstanding, pending, recovery_at, aborted
        if "/control/" in key:
            verb, data = control_verb(payload)
            if verb == "abort":
                aborted = data.get("reason", "aborted by the launcher")
            return
        try:
            if key.endswith("/drop"):
                msg = wire.decode("drop", payload)
            else:
                msg = wire.decode("plan_rx", payload, n, m)
        except MessageError as exc:
            counts["rejected"] += 1
            event(t, "rejected", key=key, error=str(exc))
            return
        if outstanding is None or msg["answers"] != outstanding["seq"]:
            counts["unexpected"] += 1
            event(t, "unexpected", key=key, answers=msg["answers"],
                  outstanding=None if outstanding is None else outstanding["seq"])
            return
        counts["answers"] += 1
        if msg["type"] == "drop":
            counts["losses_seen"] += 1
            recovery_at = outstanding["t"] + timeout_steps
            event(t, "loss", link=msg["link"], seq=msg["seq"], answers=msg["answers"],
                  resend_at=recovery_at)
            return
        plan = wire.plan_from_wire(msg["plan"], n, m)
        at = t if realtime else max(t, math.ceil(msg["hop"]["vt_delivered"] - 1e-9))
        if d_comp and outstanding["t"] == 0:
            at = t  # start-up of the delay-aware loop: the plant has not moved yet
        pending = (at, plan)

    def wait_answer(t: int) -> None:
        while outstanding is not None and pending is None and recovery_at is None and aborted is None:
            key, payload = inbox.recv()
            handle(key, payload, t)

    def publish_telemetry(t1: int, x_next: np.ndarray) -> None:
        nonlocal t0, rows
        msg = {"type": "telemetry", "t0": t0, "t1": t1, "x": rows["x"], "x_next": x_next.tolist(),
               "u": rows["u"], "w": rows["w"], "trigger": rows["trigger"], "source": rows["source"],
               "plan_t": rows["plan_t"], "meas_sent": counts["meas_sent"], "answers": counts["answers"]}
        pub_tel.put(wire.encode(msg))
        t0 = t1
        rows = {k: [] for k in rows}

    step_wall = {"with": [], "without": []}  # wall time per step, by whether it transmitted
    answer_wall: list[float] = []  # from sending a measurement to knowing its answer
    for t in range(steps):
        t_step = time.perf_counter()
        if realtime:
            # take what has arrived, until this step's wall-clock instant
            due = t_start + t * period_s
            while True:
                got = inbox.try_recv()
                if got is not None:
                    handle(*got, t)
                    continue
                if time.monotonic() >= due:
                    break
                time.sleep(min(0.0005, max(0.0, due - time.monotonic())))
        else:
            inbox.touch()
        if aborted is not None:
            break
        if realtime and d_comp and outstanding is not None and pending is None:
            # delay-aware loop in real time: an answer due to start at this step may still be on
            # its way; take it until the actuation instant, else it would be read only at the
            # next step's start and be late by construction
            act_at = t_start + (t + 0.9) * period_s
            while (pending is None and recovery_at is None and aborted is None
                   and time.monotonic() < act_at):
                got = inbox.try_recv()
                if got is not None:
                    handle(*got, t)
                else:
                    time.sleep(0.0002)
            if aborted is not None:
                break
        # 1. a plan whose delivery step has come is installed (late: applied from its middle;
        # starting later, with compensate_steps >= 1: it waits for its start step)
        buffer.advance(t)
        if pending is not None and pending[0] <= t:
            at, plan = pending
            pending, outstanding = None, None
            counts["plans_applied"] += 1
            if at > plan.t:
                counts["late_plans"] += 1
                # a plan may carry inputs past its H (Plan.length): expired = none left to apply
                expired = at - plan.t >= plan.length
                counts["expired_plans"] += int(expired)
                event(t, "late_plan", plan_t=plan.t, applied_from=at - plan.t, expired=expired)
            buffer.install(plan, t)
        # 2. the sensor: one measurement outstanding at a time (and none while an answer waits
        # for its start step)
        reason = None
        if outstanding is None:
            reason = None if buffer.waiting else buffer.trigger_reason(t, x)
        elif recovery_at is not None and t >= recovery_at:
            reason = REASON_RECOVERY
            counts["resends"] += 1
            resend_count += 1
            event(t, "recovery", lost=outstanding["seq"], resend=resend_count)
            outstanding, recovery_at = None, None
        # start-up of the delay-aware loop: wait for the first plan, re-sending lost ones at once
        startup = bool(d_comp) and buffer.plan is None
        while reason is not None:
            ahead = buffer.inputs_ahead(t, d_comp, last_u, fallback) if d_comp and t > 0 else ()
            msg = wire.measurement(seq, t, float(t), x, reason, resend_count if reason == REASON_RECOVERY else 0,
                                   ahead)
            if reason != REASON_RECOVERY:
                resend_count = 0
            outstanding = {"seq": seq, "t": t}
            seq += 1
            counts["meas_sent"] += 1
            pub_meas.put(wire.encode(msg))
            if realtime:
                # the actuator acts at 90 % of the period: a plan that arrives before then is
                # applied at this step, as with zero delay; later ones are late
                act_at = t_start + (t + 0.9) * period_s
                while (pending is None and recovery_at is None and aborted is None
                       and (startup or time.monotonic() < act_at)):
                    got = inbox.try_recv()
                    if got is not None:
                        handle(*got, t)
                    else:
                        time.sleep(0.0002)
            else:
                t_wait = time.perf_counter()
                wait_answer(t)
                answer_wall.append(time.perf_counter() - t_wait)
            if startup and recovery_at is not None and aborted is None:
                reason = REASON_RECOVERY
                counts["resends"] += 1
                resend_count += 1
                event(t, "recovery", lost=outstanding["seq"], resend=resend_count)
                outstanding, recovery_at = None, None
                continue
            break
        if aborted is not None:
            break
        if reason is not None:
            if pending is not None and pending[0] <= t:
                _, plan = pending
                pending, outstanding = None, None
                counts["plans_applied"] += 1
                buffer.install(plan, t)
            if startup and realtime:
                t_start = time.monotonic()  # the wall-clock schedule starts with the first plan
        for kind in (k for k in injections.get(t, ()) if k in MALFORMED):
            pub_meas.put(malformed(wire.measurement(seq, t, float(t), x, "threshold"), kind))
        # 3. the actuator
        u = buffer.input_at(t)
        if u is None:
            u = last_u if fallback == "hold" else np.zeros(m)
            source, plan_t = "fallback", -1
            counts["fallback_steps"] += 1
            if not in_fallback:
                counts["fallback_events"] += 1
                event(t, "fallback", rule=fallback, u=np.asarray(u, float).tolist())
            in_fallback = True
        else:
            source, plan_t = "plan", int(buffer.plan.t)
            in_fallback = False
        u = np.asarray(u, dtype=float)
        rows["x"].append(x.tolist()); rows["u"].append(u.tolist()); rows["w"].append(w[t].tolist())
        rows["trigger"].append(reason); rows["source"].append(source); rows["plan_t"].append(plan_t)
        last_u = u
        x = plant.step(u, w[t])
        if t + 1 - t0 >= TELEMETRY_BATCH:
            publish_telemetry(t + 1, x)
        step_wall["with" if reason is not None else "without"].append(time.perf_counter() - t_step)
    t_end = t0 + len(rows["x"])
    if rows["x"]:
        publish_telemetry(t_end, x)
    report = {"steps": t_end, "planned_steps": steps, "x_final": x.tolist(), "fallback": fallback,
              "resend_timeout_steps": timeout_steps, "aborted": aborted, **counts}
    publisher(session, keys.diag("plant")).put(wire.encode(wire.diag(
        "plant", float(t_end), {"wall_s": time.monotonic() - t_start, "steps": t_end,
                                "step_us": {k: percentile_us(v) for k, v in step_wall.items()},
                                "steps_with_transmission": len(step_wall["with"]),
                                "answer_wait_us": percentile_us(answer_wall)})))
    publisher(session, keys.report("plant")).put(wire.encode(wire.report("plant", float(t_end), report)))
    if args.start_after and aborted is None:
        # no launcher: the plant itself tells the others that the run is over
        for node in ("controller", "shim"):
            session.put(keys.control_stop, wire.encode(wire.control(node, verb="stop")))
    if aborted is None:
        wait_exit(inbox, "plant")
    inbox.close()
    return 0 if aborted is None else EXIT_FAILED


# -- controller ------------------------------------------------------------------------------------
def run_controller(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The controller process: a measurement in, ``ctrl.step(t, x)``, a plan out."""
    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    injections = parse_injections(args.inject)
    ctrl = compensated(scn, load_factory(args.controller_factory)(scn))
    pub_plan = publisher(session, keys.tx_downlink)
    pub_diag = publisher(session, keys.diag("controller"))
    pub_event = publisher(session, keys.event("controller"))
    inbox = Inbox(session, keys.root + "/rx/uplink/**", keys.root + "/rx/uplink/local", keys, "controller",
                  args.idle_timeout_s)
    announce_ready(session, keys, "controller", args)
    seq = solves = rejected = infeasible = 0
    lam_first = None
    last_vt = 0.0
    stop_reason = None
    while True:
        key, payload = inbox.recv()
        if "/control/" in key:
            verb, data = control_verb(payload)
            if verb in ("stop", "abort"):
                stop_reason = verb
                break
            continue
        try:
            msg = wire.decode("measurement_rx", payload, n, m)
        except MessageError as exc:
            rejected += 1
            pub_event.put(wire.encode(wire.event("controller", last_vt, "rejected", key=key, error=str(exc))))
            continue
        vt = float(msg["hop"]["vt_delivered"])
        last_vt = vt
        faults = injections.get(int(msg["t"]), ())
        if "die" in faults:
            os.kill(os.getpid(), signal.SIGKILL)
        if "hang" in faults:
            time.sleep(args.idle_timeout_s + 5.0)
            return EXIT_FAILED
        if isinstance(ctrl, DelayCompensated):
            decision = ctrl.step(int(msg["t"]), np.array(msg["x"], dtype=float),
                                 np.array(msg["u_ahead"], dtype=float).reshape(-1, m))
        else:
            decision = ctrl.step(int(msg["t"]), np.array(msg["x"], dtype=float))
        inbox.touch()
        plan = decision.plan
        pub_plan.put(wire.encode(wire.plan_message(seq, msg["seq"], vt, plan)))
        pub_diag.put(wire.encode(wire.diag("controller", vt, {
            "t": int(msg["t"]), "seq": seq, "answers": msg["seq"], "solve_time_s": float(decision.solve_time_s),
            "wall_ns": time.time_ns()})))
        for kind in (k for k in faults if k in MALFORMED):
            pub_plan.put(malformed(wire.plan_message(seq, msg["seq"], vt, plan), kind))
        seq += 1
        solves += 1
        infeasible += int(plan.status != "optimal")
        if lam_first is None:
            lam_first = [float(v) for v in plan.lam]
    report = {"solves": solves, "plans_sent": seq, "rejected": rejected, "infeasible_solves": infeasible,
              "lambda_first": lam_first, "controller_class": type(ctrl).__name__,
              "terminal_reading": getattr(ctrl, "terminal_reading", scn.options.get("terminal_reading"))}
    publisher(session, keys.report("controller")).put(
        wire.encode(wire.report("controller", last_vt, report)))
    if stop_reason == "stop":
        wait_exit(inbox, "controller")
    inbox.close()
    return 0


# -- shim ------------------------------------------------------------------------------------------
def run_shim(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The network: the only path between plant and controller (delay, loss, counters)."""
    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    links = links_from_network(scn.network, seed, scn.sampling_period_s)
    realtime = bool(args.realtime)
    pub = {"uplink": publisher(session, keys.rx_uplink), "downlink": publisher(session, keys.rx_downlink)}
    pub_drop = {"uplink": publisher(session, keys.drop_uplink), "downlink": publisher(session, keys.drop_downlink)}
    pub_event = publisher(session, keys.event("shim"))
    inbox = Inbox(session, keys.root + "/tx/**", keys.root + "/tx/local", keys, "shim", args.idle_timeout_s)
    announce_ready(session, keys, "shim", args)
    held: list[tuple[float, int, str, bytes]] = []  # real time: (due wall time, order, link, bytes)
    order = 0
    last_vt = 0.0
    stop_reason = None

    def release_due() -> None:
        now = time.monotonic()
        while held and held[0][0] <= now:
            _, _, link, data = heapq.heappop(held)
            pub[link].put(data)

    while True:
        if realtime:
            got = inbox.try_recv()
            if got is None:
                release_due()
                time.sleep(0.0002)
                continue
            key, payload = got
        else:
            key, payload = inbox.recv()
        if "/control/" in key:
            verb, _ = control_verb(payload)
            if verb in ("stop", "abort"):
                stop_reason = verb
                break
            continue
        link = "uplink" if key == keys.tx_uplink else "downlink" if key == keys.tx_downlink else None
        if link is None:
            continue
        try:
            if link == "uplink":
                msg = wire.decode("measurement", payload, n, m)
                answers = msg["seq"]
            else:
                msg = wire.decode("plan", payload, n, m)
                answers = msg["answers"]
        except MessageError as exc:
            links[link].counters.rejected += 1
            pub_event.put(wire.encode(wire.event("shim", last_vt, "rejected", link=link, key=key, error=str(exc))))
            continue
        last_vt = float(msg["vt"])
        verdict = links[link].judge(msg["seq"], msg["vt"], len(payload))
        if not verdict.delivered:
            pub_drop[link].put(wire.encode({"type": "drop", "link": link, "seq": msg["seq"], "answers": answers,
                                            "vt": float(msg["vt"]), "model": verdict.drop_model}))
            continue
        data = wire.forwarded_bytes(payload, msg, verdict.delay_ms, verdict.vt_delivered, verdict.late)
        if realtime and verdict.delay_ms > 0:
            heapq.heappush(held, (time.monotonic() + verdict.delay_ms / 1000.0, order, link, data))
            order += 1
        else:
            pub[link].put(data)
    for _, _, link, data in sorted(held):
        pub[link].put(data)
    report = {"links": {k: v.counters.as_dict() for k, v in links.items()},
              "models": {k: {"delay": repr(v.delay), "loss": v.loss.kind} for k, v in links.items()}}
    publisher(session, keys.report("shim")).put(wire.encode(wire.report("shim", last_vt, report)))
    if stop_reason == "stop":
        wait_exit(inbox, "shim")
    inbox.close()
    return 0


# -- recorder --------------------------------------------------------------------------------------
_TYPE_OF = {"tx/uplink/measurement": "measurement", "rx/uplink/measurement": "measurement_rx",
            "tx/downlink/plan": "plan", "rx/downlink/plan": "plan_rx",
            "shim/uplink/drop": "drop", "shim/downlink/drop": "drop", "plant/telemetry": "telemetry",
            "meta": "meta"}


def message_vt(msg: dict) -> float:
    """The virtual time a message is logged at: delivery time on rx hops, else send time."""
    kind = msg.get("type")
    if kind in ("measurement_rx", "plan_rx"):
        return float(msg["hop"]["vt_delivered"])
    if kind == "telemetry":
        return float(msg["t1"])
    return float(msg.get("vt", 0.0))


def run_recorder(args: argparse.Namespace, session: zenoh.Session) -> int:
    """Everything under ``ncs/<run>/**`` into one MCAP file, in virtual-time order.

    Messages are kept until the plant's telemetry says every transmission before a time has
    been answered and the recorder holds all hops of them; then they are written up to that
    time (so the file is readable up to a failure, and its order does not depend on arrival).
    """
    from recordings.mcap_io import RecordingWriter, vt_to_ns

    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    dt = scn.sampling_period_s
    path = Path(args.recording) if args.recording else Path(args.out) / f"{args.run_id}.mcap"
    meta = {"type": "meta", "run_id": args.run_id, "scenario": scn.to_dict(), "seed": seed, "steps": steps,
            "network": scn.to_dict()["network"], "mode": "realtime" if args.realtime else "virtual",
            "versions": package_versions(), "git_commit": git_commit()}
    writer = RecordingWriter(path, {**{k: v for k, v in meta.items() if k != "type"},
                                    "format_version": wire.FORMAT_VERSION})
    writer.add(keys.meta, "meta", wire.encode(meta), 0)
    # a FIFO large enough never to push back on the run (at about 10 messages per transmission
    # it holds far more than a run produces between two reads); its recv() is the cheapest
    # receive path, and on two shared cores the recorder's CPU is the run's CPU
    inbox = Inbox(session, keys.all, keys.root + "/recorder/local", keys, "recorder", args.idle_timeout_s,
                  fold_control=False, capacity=1 << 20)
    announce_ready(session, keys, "recorder", args)
    counts = {k: 0 for k in ("tx_up", "rx_up", "tx_down", "rx_down", "drop_up", "drop_down")}
    topic_count = {keys.tx_uplink: "tx_up", keys.rx_uplink: "rx_up", keys.tx_downlink: "tx_down",
                   keys.rx_downlink: "rx_down", keys.drop_uplink: "drop_up", keys.drop_downlink: "drop_down"}
    watermarks: list[tuple[int, int]] = []  # (t1, meas_sent) of telemetry batches not flushed yet
    reports: set[str] = set()
    awaited = {"plant", "controller", "shim"}
    rejected = 0
    abort_reason = None
    local_key = keys.root + "/recorder/local"

    def try_flush() -> None:
        while watermarks:
            t1, S = watermarks[0]
            c = counts
            if (c["tx_up"] >= S and c["rx_up"] + c["drop_up"] >= S and c["tx_down"] + c["drop_up"] >= S
                    and c["rx_down"] + c["drop_down"] + c["drop_up"] >= S):
                writer.flush_before(vt_to_ns(t1, dt))
                watermarks.pop(0)
            else:
                return

    grace = None  # after an abort: a short wait for the plant's last telemetry and report
    while True:
        if grace is not None and ("plant" in reports or time.monotonic() > grace):
            break
        try:
            key, payload = inbox.recv()
        except NodeError as exc:
            abort_reason = str(exc)
            break
        if key == local_key:
            continue  # the grace timer's wake-up
        rel = key[len(keys.root) + 1:]
        if rel.startswith("control/"):
            try:
                verb, data = control_verb(payload)
            except MessageError:
                continue
            if verb == "abort":
                abort_reason = data.get("reason", "aborted")
                grace = time.monotonic() + 1.5
                threading.Timer(1.6, inbox.wake, args=(b"{}",)).start()
                continue
            if verb == "stop" and "await" in data:
                awaited = set(data["await"])
            if awaited <= reports:
                break
            continue
        kind = _TYPE_OF.get(rel)
        try:
            msg = wire.parse(payload)
            kind = kind or str(msg.get("type"))
            if msg.get("type") != kind:
                raise MessageError(f"expected a {kind} message on {rel}, got type {msg.get('type')!r}")
            # the shim's forwarded copies are built from messages it validated: checking them
            # again would only cost CPU that the run's processes share
            if not kind.endswith("_rx"):
                wire.validate(kind, msg)
        except MessageError as exc:
            rejected += 1
            ev = wire.event("recorder", 0.0, "rejected", key=key, error=str(exc),
                            payload=payload[:2000].decode("utf-8", "replace"))
            writer.add(keys.event("recorder"), "event", wire.encode(ev), writer_time_hint(writer))
            continue
        if key in topic_count:
            counts[topic_count[key]] += 1
        writer.add(key, kind, payload, vt_to_ns(message_vt(msg), dt))
        if kind == "telemetry":
            watermarks.append((int(msg["t1"]), int(msg["meas_sent"])))
        if kind == "report":
            reports.add(str(msg["node"]))
        try_flush()
        if awaited <= reports and grace is None:
            break
    inbox.close()
    writer.close()
    report = {"path": str(path), "messages": writer.written, "rejected": rejected,
              "aborted": abort_reason, "reports": sorted(reports)}
    if not session.is_closed():
        session.put(keys.report("recorder"), wire.encode(wire.report("recorder", 0.0, report)))
        session.put(keys.control_exit, wire.encode(wire.control("*", verb="exit")))
        time.sleep(0.05)  # let the exit reach the others before this session closes
    return 0 if abort_reason is None else EXIT_FAILED


def writer_time_hint(writer: Any) -> int:
    """Log time for a recorder event: the earliest time still queued (keeps it near its cause)."""
    pending = getattr(writer, "_pending", [])
    return min((p[0] for p in pending), default=0)


# -- entry point -----------------------------------------------------------------------------------
NODE_MAINS: dict[str, Callable[[argparse.Namespace, zenoh.Session], int]] = {
    "plant": run_plant, "controller": run_controller, "shim": run_shim, "recorder": run_recorder,
}


def build_node_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="ncs node", description="run one node of a co-simulation")
    p.add_argument("node", choices=sorted(NODE_MAINS), help="which node")
    add_run_args(p)
    add_session_args(p)
    return p


def node_main(args: argparse.Namespace) -> int:
    """Run one node; one-line errors: exit 2 for bad input or endpoints, 1 for a failed run."""
    from controller.scenario import ScenarioError

    try:
        resolve_run(args)  # bad scenario or network table: fail before touching the network
        session = session_from_args(args)
    except (ScenarioError, ValueError, SessionError) as exc:
        print(f"ncs node {args.node}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return NODE_MAINS[args.node](args, session)
    except SessionError as exc:
        print(f"ncs node {args.node}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except NodeError as exc:
        print(f"ncs node {args.node}: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if not session.is_closed():
            session.close()


def exit_node_process(code: int) -> None:
    """End a node process at once, once its session is closed and its output flushed.

    Interpreter finalisation with Zenoh's native threads and the inbox watchdog still alive
    aborted a node now and then under load ("FATAL: exception not rethrown", SIGABRT) after
    it had finished its work; ``os._exit`` skips that finalisation (nothing is left to clean
    up: the recording is closed and the session too).
    """
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    exit_node_process(node_main(build_node_parser().parse_args()))
