"""Play a recording back over Zenoh, and test a live controller against it (``ncs play``).

Playing republishes the recorded messages on their keys (optionally under another run id),
paced by their log times (virtual time times the sampling period) divided by a rate.
Testing a controller sends each measurement as the shim delivered it (the recorded
``rx/uplink/measurement`` payloads, in recorded order), waits for the controller's answer on
``tx/downlink/plan`` and compares it with the recorded plan field by field, as ``ncs verify``
does (:func:`recordings.verify.first_difference`); the ``design`` message the controller sends
before its first plan is compared with the recorded one. docs/wire-contract.md is the contract.
"""

from __future__ import annotations

import json
import math
import queue
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from controller.errors import InputError, RunError
from controller.scenario import BUILTINS
from network import messages as wire
from network.cli import recording_path
from network.keys import Keys, check_run_id
from network.messages import MessageError
from network.session import PEERS_TIMEOUT_S, free_port, open_session, publisher, tcp, wait_for_peers
from recordings.mcap_io import Recording, read_recording, stand_in_meta
from recordings.verify import Divergence, _check_format, factory_refusal, first_difference

KEY_SETS = ("uplink", "downlink", "all")
REPORT_PAUSE_S = 0.3  # between the last message of the run and the nodes' reports
SUBSCRIBE_GRACE_S = 0.5  # after the peer connects: its subscriptions reach this session


class PlayError(RunError):
    """A controller test that could not be carried out (no answer, node did not start)."""


@dataclass
class Loaded:
    """A recording ready to play: its messages, run id, sampling period, and whether it is whole."""

    rec: Recording
    run_id: str
    dt: float
    notes: list[str] = field(default_factory=list)


def load(path: str | Path) -> Loaded:
    """Read ``path`` and refuse another format; a damaged file keeps its intact prefix (noted).

    Raises
    ------
    InputError
        No such file, not a recording, or another format version (exit status 2).
    """
    p = recording_path(path)
    rec = read_recording(p)
    meta = dict(rec.metadata)
    metas = [m.data for m in rec.messages if isinstance(m.data, dict) and m.data.get("type") == "meta"]
    if not metas:
        stand_in_meta(meta, p, rec.complete)  # another program's ncs metadata record: refused, naming what it lacks
    if not meta:
        meta = metas[0] if metas else {}
    if not meta and not rec.messages:
        raise InputError(f"{p}: not a readable recording ({rec.error})")
    _check_format(meta, rec.metadata.get("format_version"), rec.schemas or None)
    run_id = str(meta.get("run_id", "run"))
    dt = float(meta.get("scenario", {}).get("sampling_period_s", 1.0) or 1.0)
    out = Loaded(rec, run_id, dt)
    if not rec.complete:
        out.notes.append(f"recording damaged ({rec.error}): playing its intact prefix of "
                         f"{len(rec.messages)} messages")
    return out


def _selected(topic: str, keys: str) -> bool:
    if keys == "all":
        return True
    return f"/{keys}/" in topic or (keys == "downlink" and topic.endswith("/controller/design"))


def retarget(topic: str, run_id: str, new_run_id: str | None) -> str:
    """``topic`` under ``ncs/<new_run_id>/`` (unchanged when ``new_run_id`` is None)."""
    prefix = f"ncs/{run_id}/"
    if new_run_id is None or not topic.startswith(prefix):
        return topic
    return f"ncs/{check_run_id(new_run_id)}/" + topic[len(prefix):]


def play(loaded: Loaded, session: Any, *, run_id: str | None = None, keys: str = "all", rate: float = 1.0,
         fast: bool = False, loop: bool = False, progress: Callable[[int, int], None] | None = None,
         include_diag: bool = False) -> int:
    """Republish the recording's messages; the number put.

    Parameters
    ----------
    loaded : Loaded
    session : zenoh.Session
    run_id : str, optional
        Publish under ``ncs/<run_id>/`` instead of the recorded run id.
    keys : {"uplink", "downlink", "all"}
    rate : float
        Wall time = log time / rate (log time = virtual time x sampling period).
    fast : bool
        No pacing: as fast as the (blocking, reliable) publishers let the messages go.
    loop : bool
        Start over at the end, until interrupted.
    progress : callable, optional
        ``progress(done, total)`` after each message.
    include_diag : bool
        Also the wall-clock ``/diag`` messages (left out of comparisons).

    Returns
    -------
    int
    """
    if keys not in KEY_SETS:
        raise InputError(f"--keys: one of {', '.join(KEY_SETS)}, got {keys!r}")
    if not fast and not (rate > 0 and math.isfinite(rate)):
        raise InputError(f"--rate: must be a positive number, got {rate}")
    msgs = [m for m in loaded.rec.messages if _selected(m.topic, keys) and (include_diag or "/diag" not in m.topic)]
    # the nodes' final reports last: a recorder stops once it holds them (a recorder orders by log time)
    msgs = [m for m in msgs if not m.topic.endswith("/report")] + [m for m in msgs if m.topic.endswith("/report")]
    first_report = next((i for i, m in enumerate(msgs) if m.topic.endswith("/report")), len(msgs))
    pubs: dict[str, Any] = {}
    put = 0
    while True:
        t0 = time.monotonic()
        start_ns = msgs[0].log_time_ns if msgs else 0
        for i, m in enumerate(msgs):
            if not fast:
                due = t0 + (m.log_time_ns - start_ns) / 1e9 / rate
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            if i == first_report and i:
                time.sleep(REPORT_PAUSE_S)  # the run's messages are in before the reports end a recorder
            topic = retarget(m.topic, loaded.run_id, run_id)
            pub = pubs.get(topic)
            if pub is None:
                pub = pubs[topic] = publisher(session, topic)
            pub.put(m.raw)
            put += 1
            if progress is not None:
                progress(i + 1, len(msgs))
        if not loop or not msgs:
            return put


# -- testing a controller ---------------------------------------------------------------------------
@dataclass
class TestResult:
    """The outcome of a controller test (the ``--json`` output)."""

    measurements: int = 0
    answered: int = 0
    matched: int = 0
    rejected: int = 0
    first_divergence: Divergence | None = None
    max_abs_diff: float = 0.0
    timed_out: int = 0  # measurements left unanswered within --timeout-s (the first ends the test)
    timeout: str | None = None  # which, in words
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """A match: every measurement answered as recorded, nothing rejected."""
        return self.first_divergence is None and self.timed_out == 0 and self.rejected == 0

    def as_json(self) -> dict:
        """The counts of ``--json``."""
        d = self.first_divergence
        return {"measurements": self.measurements, "answered": self.answered, "matched": self.matched,
                "rejected": self.rejected, "timed_out": self.timed_out,
                "first_divergence": None if d is None else {
                    "line": d.line(), "time": d.time, "topic": d.topic, "field": d.field,
                    "recorded": d.recorded, "replayed": d.replayed},
                "max_abs_diff": self.max_abs_diff}


def max_abs_diff(a: Any, b: Any) -> float:
    """The largest absolute difference of the numbers two JSON-like values share by position."""
    if isinstance(a, dict) and isinstance(b, dict):
        return max((max_abs_diff(a[k], b[k]) for k in a.keys() & b.keys()), default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        return max((max_abs_diff(x, y) for x, y in zip(a, b)), default=0.0)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) \
            and not isinstance(b, bool):
        d = abs(float(a) - float(b))
        return d if math.isfinite(d) else 0.0
    return 0.0


def controller_command(loaded: Loaded, endpoint: str, run_id: str, timeout_s: float,
                       factory: str | None = None) -> list[str]:
    """``python -m network.nodes controller ...`` for the recording's scenario, connecting to ``endpoint``.

    ``factory``: the ``--controller-factory`` the node builds (default the scenario's
    controller). A recording whose controller came from a factory names it
    (``controller_factory`` in its ``ncs`` metadata record), and is self-tested only with one:
    the scenario's controller would "diverge" at its first design message, which says nothing
    about the run (as ``ncs verify``, :mod:`network.cli.verify`).
    """
    meta = loaded.rec.metadata
    recorded = meta.get("controller_factory")
    if recorded and factory is None:
        raise InputError(factory_refusal(recorded, "self-test it with `ncs play --test-controller"))
    name = str(meta.get("scenario", {}).get("name", ""))
    if name not in BUILTINS:
        raise InputError(f"the recording's scenario {name!r} is not a built-in one: start its controller "
                         "yourself and pass --connect")
    return [sys.executable, "-m", "network.nodes", "controller", "--run-id", run_id, "--scenario", name,
            "--seed", str(int(meta.get("seed", 0))), "--steps", str(int(meta.get("steps", 1))),
            "--network-json", json.dumps(meta.get("network", {})), "--connect", endpoint,
            "--idle-timeout-s", str(max(timeout_s, 5.0) + 5.0), "--startup-timeout-s", "600",
            *(["--controller-factory", factory] if factory else [])]


def test_controller(loaded: Loaded, *, connect: list[str] | None = None, run_id: str | None = None,
                    tolerance: float = 0.0, timeout_s: float = 10.0, startup_timeout_s: float = 300.0,
                    cfg: list[str] = (), peers_timeout_s: float = PEERS_TIMEOUT_S,
                    factory: str | None = None) -> TestResult:
    """Send the recorded deliveries to a live controller and compare its answers with the recording.

    Parameters
    ----------
    loaded : Loaded
    connect : list of str, optional
        Endpoints of the controller under test; None starts ``ncs node controller`` for the
        recording's scenario (the self-test).
    run_id : str, optional
        Key space of the test (default: the recording's run id).
    tolerance : float
        Tolerance on floats (0: exact), as ``ncs verify --tolerance`` (absolute below 1, relative above).
    timeout_s : float
        Per answer: no plan within this long ends the test (``timed_out``).
    startup_timeout_s : float
        The controller's ``ready`` (its design included) within this long.
    cfg : list of str
        ``--cfg KEY:VALUE`` entries of the test's Zenoh session.
    peers_timeout_s : float
        With ``connect``: the controller's endpoint reachable within this long.
    factory : str, optional
        Self-test: the ``--controller-factory`` the controller node builds
        (:func:`controller_command`).

    Returns
    -------
    TestResult

    Raises
    ------
    SessionError
        The controller's endpoint is not reachable (exit status 2).
    PlayError
        The self-test's controller node did not start.
    InputError
        A self-test of a run made with a controller factory, without one.
    """
    rid = check_run_id(run_id or loaded.run_id)
    if not connect:  # the self-test's command, checked before any session opens (InputError)
        controller_command(loaded, "", rid, timeout_s, factory)
    keys = Keys(rid)
    proc = None
    if connect:
        session = open_session([], connect, extra=cfg)
    else:
        port = free_port()
        session = open_session([tcp(port)], [], extra=cfg)
    q: queue.Queue = queue.Queue()
    subs = [session.declare_subscriber(k, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
            for k in (keys.tx_downlink, keys.design, keys.control_ready)]
    try:
        if connect:
            wait_for_peers(session, 1, peers_timeout_s, "ncs play")
            time.sleep(SUBSCRIBE_GRACE_S)
        else:
            proc = subprocess.Popen(controller_command(loaded, tcp(port), rid, timeout_s, factory),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            _wait_ready(q, proc, startup_timeout_s)
            time.sleep(SUBSCRIBE_GRACE_S)
        return _exchange(loaded, session, keys, q, tolerance, timeout_s)
    finally:
        try:
            for verb in ("stop", "exit"):
                session.put(keys.control_stop if verb == "stop" else keys.control_exit,
                            wire.encode(wire.control("controller" if verb == "stop" else "*", verb=verb)))
                time.sleep(0.05)
        finally:
            if proc is not None:
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            for s in subs:
                s.undeclare()
            session.close()


def _wait_ready(q: queue.Queue, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = (proc.stderr.read() or b"").decode(errors="replace").strip().splitlines()
            raise PlayError(f"the controller node exited ({proc.returncode}) before it was ready"
                            + (f": {err[-1]}" if err else ""))
        try:
            key, payload = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if key.endswith("/control/ready"):
            return
    raise PlayError(f"the controller node was not ready within {timeout_s:g} s")


def _recorded(loaded: Loaded) -> tuple[list[Any], dict[int, Any], Any]:
    rec = loaded.rec
    deliveries = [m for m in rec.messages if m.topic.endswith("/rx/uplink/measurement")]
    plans: dict[int, Any] = {}
    for m in rec.messages:
        if m.topic.endswith("/tx/downlink/plan"):
            plans.setdefault(int(m.data["answers"]), m)
    design = next((m for m in rec.messages if m.topic.endswith("/controller/design")), None)
    return deliveries, plans, design


def _exchange(loaded: Loaded, session: Any, keys: Keys, q: queue.Queue, tol: float,
              timeout_s: float) -> TestResult:
    res = TestResult()
    deliveries, plans, design = _recorded(loaded)
    n = m = None
    scn = loaded.rec.metadata.get("scenario", {})
    if deliveries:
        n = len(deliveries[0].data["x"])
    if scn.get("B") is not None:
        m = len(scn["B"][0]) if scn["B"] else None
    pub = publisher(session, keys.rx_uplink)
    design_seen = False
    for meas in deliveries:
        seq = int(meas.data["seq"])
        recorded = plans.get(seq)
        if recorded is None:
            break  # the recording ends before the controller's answer (or it was not recorded)
        res.measurements += 1
        pub.put(meas.raw)
        when = float(meas.data["hop"]["vt_delivered"])
        deadline = time.monotonic() + timeout_s
        answer = None
        while answer is None:
            left = deadline - time.monotonic()
            if left <= 0:
                res.timed_out += 1
                res.timeout = (f"no answer to the measurement of step {meas.data['t']} (seq {seq}) "
                               f"within {timeout_s:g} s")
                return res
            try:
                key, payload = q.get(timeout=left)
            except queue.Empty:
                continue
            if key.endswith("/control/ready"):
                continue
            if key.endswith("/controller/design"):
                design_seen = True
                d = _compare_design(payload, design, tol, res)
                if d is not None and res.first_divergence is None:
                    res.first_divergence = d
                continue
            try:
                msg = wire.decode("plan", payload, n, m)
            except MessageError as exc:
                res.rejected += 1
                res.notes.append(f"rejected: {exc}")
                continue
            if int(msg["answers"]) != seq:
                res.rejected += 1
                res.notes.append(f"rejected: a plan answering seq {msg['answers']} while seq {seq} was asked")
                continue
            answer = msg
        res.answered += 1
        rec_body = {"vt": recorded.data["vt"], "plan": recorded.data["plan"]}
        rep_body = {"vt": answer["vt"], "plan": answer["plan"]}
        res.max_abs_diff = max(res.max_abs_diff, max_abs_diff(rec_body, rep_body))
        diff = first_difference(rec_body, rep_body, "", tol)
        if diff is None:
            res.matched += 1
        elif res.first_divergence is None:
            res.first_divergence = Divergence(
                "controller", when, recorded.topic, f"seq={recorded.data['seq']}:{diff[0].lstrip('.')}",
                diff[1], diff[2], f"plan answering the measurement of step {meas.data['t']}")
        if res.first_divergence is not None:
            break
    if res.first_divergence is None and res.answered and not design_seen:
        # the design goes out just before the first plan: it may still be in the queue
        while True:
            try:
                key, payload = q.get(timeout=0.2)
            except queue.Empty:
                break
            if key.endswith("/controller/design"):
                design_seen = True
                res.first_divergence = _compare_design(payload, design, tol, res)
                break
        if not design_seen and design is not None:
            res.first_divergence = Divergence("controller", 0.0, design.topic, "tables", "the design message",
                                              "<absent>", "the controller sent no design message")
    return res


def _compare_design(payload: bytes, design: Any, tol: float, res: TestResult) -> Divergence | None:
    try:
        msg = wire.decode("design", payload)
    except MessageError as exc:
        res.rejected += 1
        res.notes.append(f"rejected: {exc}")
        return None
    if design is None:
        return None
    diff = first_difference(design.data.get("tables"), msg.get("tables"), "tables", tol)
    if diff is None:
        return None
    return Divergence("controller", float(design.data.get("vt", 0.0)), design.topic, diff[0], diff[1], diff[2],
                      "the trigger tables of the design message")
