"""A run as analysed and replayed: per-step arrays, per-message link records, plans, diagnostics.

The one decoder of a recording's messages: :class:`RunMessages` sorts them by role, as decoded
(what :mod:`recordings.verify` checks field by field), :func:`telemetry_from_batches` joins
the plant's telemetry, and :class:`RunData`, built from both, is the typed form that the Rerun
export (:mod:`recordings.replay_rerun`), the trigger-timing analysis and the run's own summary
(:mod:`recordings.analysis`) read. A :class:`RunData` is built either

* from a recording: :func:`recordings.mcap_io.run_data_from_recording` (a file read back by
  :func:`recordings.mcap_io.read_recording`), :func:`run_data_from_messages` (``(topic,
  log_time_ns, message)``); or
* from a single-process simulation, :func:`run_data_from_trajectory`, which is what a run over
  a perfect network (no delay, no loss) records.

A damaged recording gives a :class:`RunData` of what is intact: per-step arrays are cut to the
longest prefix of steps that is complete, and every gap found is listed in
:attr:`RunData.problems` in words a user can act on. Shapes: ``T`` steps, ``n`` states, ``m``
inputs, ``v`` interpolation weights.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from controller.plan import TRIGGER_EVENT, Plan
from controller.polytope import Polytope
from network.messages import MessageError, plan_from_wire, tables_from_design, validate

LINKS = ("uplink", "downlink")

STATUS_DELIVERED = "delivered"
STATUS_DROPPED = "dropped"
STATUS_UNKNOWN = "unknown"  # sent, but neither delivery nor drop is in the recording


@dataclass(frozen=True)
class LinkMessage:
    """One message on one link, as the recorder saw both ends of its hop.

    Parameters
    ----------
    link : str
        ``"uplink"`` (plant to controller: a measurement) or ``"downlink"`` (a plan).
    seq : int
        Per-link sequence number.
    step : int
        Virtual step of the measurement the message carries (uplink) or answers (downlink).
    sent_s : float
        Virtual send time in seconds since the start of the run.
    delivered_s : float or None
        Virtual delivery time in seconds; None when dropped or unknown.
    status : str
        ``"delivered"``, ``"dropped"`` or ``"unknown"`` (the recording ends before the shim's
        verdict, or the verdict is missing).
    nbytes : int
        Payload size on the wire (compact JSON, as the shim counts it), in bytes.
    delay_ms : float or None
        The delay the shim applied (its own figure; equals delivered minus sent up to
        rounding). None unless delivered.
    late : bool
        Delivered after the link's deadline.
    answers : int
        Downlink only: the uplink sequence number of the measurement this plan answers
        (-1 on the uplink).
    reason : str
        Uplink only: why the sensor sent (``""`` on the downlink).
    """

    link: str
    seq: int
    step: int
    sent_s: float
    delivered_s: float | None
    status: str
    nbytes: int
    delay_ms: float | None = None
    late: bool = False
    answers: int = -1
    reason: str = ""

    @property
    def delay_s(self) -> float | None:
        """Observed delay, delivered minus sent (None unless delivered)."""
        if self.delivered_s is None:
            return None
        return self.delivered_s - self.sent_s

    @property
    def measured_delay_ms(self) -> float | None:
        """The delay in ms: the shim's own figure when recorded, else delivered minus sent."""
        if self.delay_ms is not None:
            return float(self.delay_ms)
        return None if self.delivered_s is None else (self.delivered_s - self.sent_s) * 1e3


@dataclass
class RunData:
    """Everything the replay and the analysis read from one run.

    Parameters
    ----------
    label : str
        Short name used for entity prefixes and table rows (default: the run id).
    metadata : dict
        What the recording says about itself: ``run`` (id), ``controller``, ``seed``,
        ``terminal_reading``, ``source`` (``"mcap"`` or ``"simulation"``), ...
    scenario : dict
        The scenario as resolved (:meth:`controller.scenario.Scenario.to_dict`).
    t : ndarray, shape (T,)
        Steps 0..T-1 that are intact.
    x : ndarray, shape (T + 1, n) or (T, n)
        States; ``x[T]`` (the state after the last input) when the recording has it.
    u : ndarray, shape (T, m)
        Applied inputs.
    w : ndarray, shape (T, n)
        Disturbances (NaN where the recording does not carry them).
    trigger_times : list of int
        Steps of the measurements delivered to the controller, i.e. solved on (t = 0
        included), in uplink sequence order.
    trigger_reasons : list of str
        Why each was sent (:mod:`plant.plan_buffer` reasons), aligned with ``trigger_times``.
    plans : list of Plan
        Every plan the controller sent, in downlink sequence order (one per solve).
    solve_times_s : list of float
        Wall-clock solve time of each plan (diagnostics channel; NaN where missing),
        aligned with ``plans``.
    uplink, downlink : list of LinkMessage
    fallback_steps : list of int
        Steps at which the plant applied its fallback instead of a plan input.
    events : list of dict
        Nodes' non-routine events (fallback, late plan, recovery, rejected message).
    reports : dict
        Each node's final report (counters), by node name.
    problems : list of str
        What is not intact (empty for a complete recording).
    complete : bool
        False when the file itself is truncated or damaged (set by the file reader).
    """

    label: str
    metadata: dict
    scenario: dict
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    trigger_times: list[int] = field(default_factory=list)
    trigger_reasons: list[str] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    solve_times_s: list[float] = field(default_factory=list)
    uplink: list[LinkMessage] = field(default_factory=list)
    downlink: list[LinkMessage] = field(default_factory=list)
    fallback_steps: list[int] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    reports: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    complete: bool = True

    @property
    def steps(self) -> int:
        """Number of steps T (inputs applied)."""
        return int(self.u.shape[0])

    @property
    def n(self) -> int:
        """State dimension n."""
        return int(self.x.shape[1])

    @property
    def m(self) -> int:
        """Input dimension m."""
        return int(self.u.shape[1])

    @property
    def dt(self) -> float:
        """Sampling period in seconds (the scenario's ``sampling_period_s``)."""
        return float(self.scenario.get("sampling_period_s", 0.01))

    @property
    def intact(self) -> bool:
        """Whether nothing is missing (``problems`` is empty)."""
        return not self.problems

    def messages(self, link: str) -> list[LinkMessage]:
        """The messages of one link, ``"uplink"`` or ``"downlink"``, in sequence order."""
        if link not in LINKS:
            raise ValueError(f"unknown link {link!r} (one of {', '.join(LINKS)})")
        return self.uplink if link == "uplink" else self.downlink

    def polytope(self, name: str) -> Polytope:
        """A set of the scenario (``"X"``, ``"U"``, ``"W"``) as a :class:`Polytope`."""
        if name not in self.scenario:
            raise KeyError(f"the recording's scenario has no set {name!r}")
        s = self.scenario[name]
        return Polytope(np.asarray(s["H"], float), np.asarray(s["h"], float))

    def matrix(self, name: str) -> np.ndarray:
        """A matrix of the scenario (``"Q"``, ``"R"``, ``"A"``, ...) as a 2-D array."""
        if name not in self.scenario:
            raise KeyError(f"the recording's scenario has no matrix {name!r}")
        return np.atleast_2d(np.asarray(self.scenario[name], float))


# -- from a recording's messages ----------------------------------------------------------------
def topic_parts(topic: str) -> tuple[str, list[str]]:
    """Split ``ncs/<run>/<rest...>`` into (run, rest); raises ValueError for foreign topics."""
    parts = topic.strip("/").split("/")
    if len(parts) < 3 or parts[0] != "ncs":
        raise ValueError(f"topic {topic!r} is not under ncs/<run>/")
    return parts[1], parts[2:]


def wire_size(msg: dict) -> int:
    """Bytes of a message on the wire (the compact JSON of :func:`network.messages.encode`)."""
    return len(json.dumps(msg, separators=(",", ":"), allow_nan=False))


class RunMessages:
    """The messages of one run sorted by role (network/keys.py layout), as recorded.

    The one reading of a recording's messages: :class:`RunData` (analysis, replay, the run's
    summary) is built from it, and :mod:`recordings.verify` checks it field by field, so it
    keeps each message as decoded, with its topic and log time (all of them, in memory).

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
        ``(topic, log_time_ns, message)`` in file order; an optional fourth item is the
        payload's size in bytes as recorded.

    Attributes
    ----------
    runs : list of str
        Run ids in the topics, in order of appearance (one for a sound recording).
    meta, meta_topic : dict or None, str
        The run metadata message and its topic.
    design, design_topic : dict or None, str
        The controller's ``design`` message (the trigger tables of its event plans) and its topic.
    tx, rx, drops : dict
        Per link, ``{seq: (topic, log_time_ns, message)}`` of the sends, the shim's deliveries
        and its drop notices; ``rx_order`` per link the delivered seqs in file order, and
        ``tx_size`` the recorded payload size of the sends.
    telemetry, telemetry_topic : dict, str
        The plant's telemetry batches by first step ``t0``, and their topic.
    diags, events, reports
        ``<node>/diag`` and ``<node>/event`` messages, and ``{node: (topic, data)}`` of the
        nodes' final reports.
    log_times, duplicates
        ``{topic: [log_time_ns, ...]}`` of every message; ``(topic, seq, log_time_ns)`` of each
        send or delivery whose seq was already recorded (the last one is kept).
    foreign, problems
        Messages outside ``ncs/<run>/`` (ignored); messages not readable at all. Messages of
        no known role are ignored.
    """

    def __init__(self, messages: Iterable[tuple] = ()) -> None:
        self.runs: list[str] = []
        self.meta: dict | None = None
        self.meta_topic = ""
        self.design: dict | None = None
        self.design_topic = ""
        self.tx: dict[str, dict[int, tuple[str, int, dict]]] = {link: {} for link in LINKS}
        self.rx: dict[str, dict[int, tuple[str, int, dict]]] = {link: {} for link in LINKS}
        self.drops: dict[str, dict[int, tuple[str, int, dict]]] = {link: {} for link in LINKS}
        self.rx_order: dict[str, list[int]] = {link: [] for link in LINKS}
        self.tx_size: dict[str, dict[int, int]] = {link: {} for link in LINKS}
        self.telemetry: dict[int, dict] = {}
        self.telemetry_topic = ""
        self.diags: list[dict] = []
        self.events: list[dict] = []
        self.reports: dict[str, tuple[str, dict]] = {}
        self.log_times: dict[str, list[int]] = {}
        self.duplicates: list[tuple[str, int, int]] = []
        self.foreign = 0
        self.problems: list[str] = []
        for item in messages:
            self.add(*item)

    def add(self, topic: str, log_time_ns: int, msg: Any, nbytes: int | None = None) -> None:
        """Sort one message in.

        Parameters
        ----------
        topic : str
        log_time_ns : int
        msg : dict
            As decoded (anything else is listed under ``problems``).
        nbytes : int, optional
        """
        log_ns = int(log_time_ns)
        self.log_times.setdefault(topic, []).append(log_ns)
        try:
            run, rest = topic_parts(topic)
        except ValueError:
            self.foreign += 1
            return
        if run not in self.runs:
            self.runs.append(run)
        if not isinstance(msg, dict):
            self.problems.append(f"{topic}: message logged at {log_ns} ns is not a JSON object; skipped")
            return
        kind = msg.get("type")
        head = rest[0]
        if kind == "meta" or rest == ["meta"]:
            self.meta, self.meta_topic = msg, topic
        elif kind == "design":
            self.design, self.design_topic = msg, topic
        elif kind == "telemetry":
            self.telemetry[int(msg["t0"])] = msg
            self.telemetry_topic = topic
        elif head in ("tx", "rx") and len(rest) > 1 and rest[1] in LINKS:
            expected = ("measurement" if rest[1] == "uplink" else "plan") + ("_rx" if head == "rx" else "")
            try:  # a message that is not what its link carries is no send (a recorder rejects it too)
                if kind != expected:
                    raise MessageError(f"a {kind!r} message where a {expected} belongs")
                validate(expected, msg)
            except MessageError as exc:
                self.problems.append(f"{topic}: message logged at {log_ns} ns is not a valid {expected} ({exc}); "
                                     "not counted as a send")
                return
            link, seq = rest[1], int(msg["seq"])
            table = self.tx if head == "tx" else self.rx
            if seq in table[link]:
                self.duplicates.append((topic, seq, log_ns))
            table[link][seq] = (topic, log_ns, msg)
            if head == "rx":
                self.rx_order[link].append(seq)
            elif nbytes is not None:
                self.tx_size[link][seq] = int(nbytes)
        elif kind == "drop" and msg.get("link") in LINKS:
            self.drops[msg["link"]][int(msg["seq"])] = (topic, log_ns, msg)
        elif kind == "diag":
            self.diags.append(msg)
        elif kind == "event":
            self.events.append(msg)
        elif kind == "report":
            self.reports[str(msg.get("node", head))] = (topic, msg.get("data", {}))


@dataclass
class Telemetry:
    """The plant's record of every step: its telemetry batches from step 0 up to the first gap.

    Parameters
    ----------
    x, u, w : ndarray, shapes (T + 1, n), (T, m), (T, n)
        States (``x[T]`` after the last input; (0, n) when no batch is intact), inputs, disturbances.
    trigger, source, plan_t : list
        Per step: why the sensor sent (None: it did not), where the input came from (``"plan"``
        or ``"fallback"``), the step of that plan (-1 for the fallback).
    ignored : int
        Batches after the first gap, left out.
    """

    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    trigger: list
    source: list
    plan_t: list
    ignored: int = 0

    @property
    def steps(self) -> int:
        """T, the steps intact."""
        return int(self.u.shape[0])


def telemetry_from_batches(batches: dict[int, dict], n: int, m: int) -> Telemetry:
    """The plant's telemetry batches ``[t0, t1)`` joined from step 0 to the first gap.

    Parameters
    ----------
    batches : dict
        ``{t0: telemetry message}``.
    n, m : int
        State and input dimensions (the shapes of empty arrays).

    Returns
    -------
    Telemetry
    """
    xs, us, ws, trig, src, plan_t = [], [], [], [], [], []
    T, x_next = 0, None
    while T in batches:
        b = batches[T]
        xs.extend(b["x"]); us.extend(b["u"]); ws.extend(b["w"])
        trig.extend(b["trigger"]); src.extend(b["source"]); plan_t.extend(b["plan_t"])
        x_next = b["x_next"]
        T = int(b["t1"])
    x = np.array(xs, float).reshape(T, n)
    if x_next is not None:
        x = np.vstack([x, np.asarray(x_next, float).reshape(1, n)])
    return Telemetry(x=x, u=np.array(us, float).reshape(T, m), w=np.array(ws, float).reshape(T, n),
                     trigger=trig, source=src, plan_t=plan_t, ignored=sum(1 for t0 in batches if t0 > T))


def _links(rm: RunMessages, dt: float, problems: list[str]) -> dict[str, list[LinkMessage]]:
    out: dict[str, list[LinkMessage]] = {}
    for link in LINKS:
        msgs = []
        for seq in sorted(rm.tx[link]):
            tx = rm.tx[link][seq][2]
            hop = rm.rx[link][seq][2]["hop"] if seq in rm.rx[link] else None
            status = STATUS_DELIVERED if hop else STATUS_DROPPED if seq in rm.drops[link] else STATUS_UNKNOWN
            msgs.append(LinkMessage(
                link, seq, int(tx["t"]) if link == "uplink" else int(tx["plan"]["t"]), float(tx["vt"]) * dt,
                float(hop["vt_delivered"]) * dt if hop else None, status,
                rm.tx_size[link][seq] if seq in rm.tx_size[link] else wire_size(tx),
                float(hop["delay_ms"]) if hop else None, bool(hop and hop["late"]),
                int(tx.get("answers", -1)), tx.get("reason", "")))
        unknown = sum(1 for msg in msgs if msg.status == STATUS_UNKNOWN)
        if unknown:
            problems.append(f"{link}: {unknown} message(s) sent with neither delivery nor drop recorded")
        orphans = (set(rm.rx[link]) | set(rm.drops[link])) - set(rm.tx[link])
        if orphans:
            problems.append(f"{link}: {len(orphans)} delivery/drop record(s) for messages never recorded as sent")
        out[link] = msgs
    return out


def run_data_from_messages(messages: Iterable[tuple] | RunMessages, *, label: str | None = None) -> RunData:
    """Build a :class:`RunData` from a recording's ``(topic, log_time_ns, message)`` stream.

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int), or RunMessages
        Decoded messages in any order (everything is keyed by step and sequence number); an
        optional fourth item is the payload's size in bytes as recorded (otherwise the size
        of its compact JSON is computed, which is what the shim counts).
    label : str, optional
        Defaults to the run id in the topics.

    Returns
    -------
    RunData
        What is intact, with every gap found listed in ``problems``.

    Raises
    ------
    ValueError
        When the stream holds no run metadata, or messages of more than one run.
    """
    rm = messages if isinstance(messages, RunMessages) else RunMessages(messages)
    if len(rm.runs) > 1:
        raise ValueError(f"the recording mixes runs {rm.runs[0]!r} and {rm.runs[1]!r}; analyse one run at a time")
    problems = list(rm.problems)
    if rm.meta is None or not isinstance(rm.meta.get("scenario"), dict):
        raise ValueError(
            "the recording has no run metadata (ncs/<run>/meta with the scenario): it cannot be "
            "analysed. Was it written by `ncs run`, and is its beginning intact?")
    meta = {k: v for k, v in rm.meta.items() if k not in ("type", "scenario")}
    scenario = rm.meta["scenario"]
    dt = float(scenario.get("sampling_period_s", 0.01))
    n, m = len(scenario["A"]), len(scenario["B"][0])
    expected = int(rm.meta.get("steps", scenario.get("steps", 0)))
    tel = telemetry_from_batches(rm.telemetry, n, m)
    T = tel.steps
    if expected and T == 0:
        problems.append(f"no plant telemetry is intact (0 of {expected} steps): the recording is "
                        "truncated or damaged before its first batch; nothing per step to analyse")
    elif expected and T < expected:
        problems.append(
            f"plant telemetry is intact for steps 0..{T - 1} of {expected} ({expected - T} missing:"
            " the recording is truncated or damaged); analysed the intact prefix")
    if tel.ignored:
        problems.append(f"{tel.ignored} telemetry batch(es) after the first gap (step {T}) were ignored")
    links = _links(rm, dt, problems)
    # A trigger instant is one measurement delivered to the controller (each one a solve)
    # and the plan it sends back (SPEC, "What every run reports"): instants are the delivered
    # measurements in sequence order, and plans are all plans sent, in sequence order.
    delivered = [msg for msg in links["uplink"] if msg.status == STATUS_DELIVERED and 0 <= msg.step < T]
    # solve time (s) by the downlink seq of the plan it produced (the controller's diagnostics)
    solve_times = {int(d["data"]["seq"]): float(d["data"]["solve_time_s"]) for d in rm.diags
                   if d.get("node", "controller") == "controller" and {"solve_time_s", "seq"} <= set(d.get("data", {}))}
    sent_plans = {seq: item[2] for seq, item in rm.tx["downlink"].items()}
    # A plan belongs to the run when the measurement it answers does: with the delay-aware
    # loop (network.compensate_steps) a plan starts after its measurement, possibly at T.
    measured_at = {msg.seq: msg.step for msg in links["uplink"]}

    def answered_step(tx: dict) -> int:
        return measured_at.get(int(tx["answers"]), int(tx["plan"]["t"]))

    try:
        tables = None if rm.design is None else tables_from_design(rm.design, n)
    except MessageError as exc:
        raise ValueError(f"the recording's design message does not load: {exc}") from None
    plans, st = [], []
    for seq in sorted(sent_plans):
        tx = sent_plans[seq]
        if answered_step(tx) >= T:
            continue
        if tx["plan"]["kind"] == TRIGGER_EVENT and tables is None:
            raise ValueError("the recording holds event plans but no design message (ncs/<run>/controller/design, "
                             "the trigger tables their sets are rebuilt from): re-record it with this ncs")
        plans.append(plan_from_wire(tx["plan"], n, m, tables))
        st.append(solve_times.get(seq, math.nan))
    beyond = sum(1 for msg in links["uplink"] if msg.step >= T) + \
        sum(1 for tx in sent_plans.values() if answered_step(tx) >= T)
    if beyond:
        problems.append(f"{beyond} measurement(s) and plan(s) after the intact prefix were left out")
    answered = {int(tx["answers"]) for tx in sent_plans.values()}
    unanswered = [msg.seq for msg in delivered if msg.seq not in answered]
    if unanswered:
        problems.append(f"{len(unanswered)} delivered measurement(s) have no plan in the recording "
                        f"(first: uplink seq {unanswered[0]})")
    if plans and all(math.isnan(s) for s in st):
        problems.append("no solve times in the recording (controller diagnostics missing)")
    elif any(math.isnan(s) for s in st):
        problems.append(f"solve times missing for {sum(1 for s in st if math.isnan(s))} plan(s)")
    if rm.foreign:
        problems.append(f"{rm.foreign} message(s) on topics outside ncs/<run>/ were ignored")
    run = rm.runs[0] if rm.runs else str(rm.meta.get("run_id", "run"))
    meta.setdefault("run_id", run)
    meta["scenario"] = scenario.get("name")
    meta["controller"] = scenario.get("controller")
    meta["source"] = "mcap"
    return RunData(
        label=label or run, metadata=meta, scenario=scenario, t=np.arange(T), x=tel.x, u=tel.u, w=tel.w,
        trigger_times=[msg.step for msg in delivered], trigger_reasons=[msg.reason for msg in delivered],
        plans=plans, solve_times_s=st, uplink=links["uplink"], downlink=links["downlink"],
        fallback_steps=[k for k, s in enumerate(tel.source) if s == "fallback"], events=rm.events,
        reports={node: data for node, (_topic, data) in rm.reports.items()}, problems=problems)


# -- from the single-process simulation -------------------------------------------------------
def messages_from_trajectory(
    scenario: Any, traj: Any, seed: int, run_id: str = "sim", batch: int = 100
) -> list[tuple[str, int, dict]]:
    """The messages a run over a perfect network (no delay, no loss) records for ``traj``.

    Built with the wire declarations of :mod:`network.messages`, on the keys of
    :mod:`network.keys`: one measurement and one plan per trigger instant, delivered at once;
    telemetry in batches of ``batch`` steps; one controller diagnostic per solve.

    Parameters
    ----------
    scenario : controller.scenario.Scenario
    traj : plant.simulation.Trajectory
    seed : int
    run_id : str
    batch : int
        Telemetry batch length in steps.
    """
    from network import messages as wire
    from network.keys import Keys

    keys = Keys(run_id)
    dt_ns = int(round(scenario.sampling_period_s * 1e9))
    scn = scenario.to_dict()
    T = int(traj.u.shape[0])
    out: list[tuple[str, int, dict]] = [(keys.meta, 0, {
        "type": "meta", "run_id": run_id, "scenario": scn, "seed": int(seed), "steps": T,
        "network": scn.get("network", {}), "mode": "virtual", "versions": {}, "git_commit": None})]
    # the controller's trigger tables, once before its first plan (as the controller node sends them)
    tables = next((p.trigger for p in traj.plans if p.trigger is not None), None)
    if traj.plans:
        t_first = int(traj.trigger_times[0])
        out.append((keys.design, t_first * dt_ns, wire.design_message("controller", tables, float(t_first))))
    reasons: list[str | None] = [None] * T
    for k, r in zip(traj.trigger_times, traj.trigger_reasons):
        reasons[k] = r
    for seq, (tk, reason, plan, st) in enumerate(
            zip(traj.trigger_times, traj.trigger_reasons, traj.plans, traj.solve_times_s)):
        ts = int(tk) * dt_ns
        # the delay-aware loop's measurements carry the inputs the plant was about to apply
        ahead = traj.u_ahead[seq] if seq < len(getattr(traj, "u_ahead", ())) else ()
        meas = wire.measurement(seq, int(tk), float(tk), traj.x[tk], reason, 0, ahead)
        out.append((keys.tx_uplink, ts, meas))
        out.append((keys.rx_uplink, ts, wire.forwarded(meas, 0.0, float(tk), False)))
        pm = wire.plan_message(seq, seq, float(tk), plan)
        out.append((keys.diag("controller"), ts, wire.diag("controller", float(tk),
                                                           {"t": int(tk), "seq": seq, "answers": seq,
                                                            "solve_time_s": float(st)})))
        out.append((keys.tx_downlink, ts, pm))
        out.append((keys.rx_downlink, ts, wire.forwarded(pm, 0.0, float(tk), False)))
    for t0 in range(0, T, batch):
        t1 = min(T, t0 + batch)
        out.append((keys.telemetry, t1 * dt_ns, {
            "type": "telemetry", "t0": t0, "t1": t1, "x": traj.x[t0:t1].tolist(),
            "x_next": traj.x[t1].tolist(), "u": traj.u[t0:t1].tolist(), "w": traj.w[t0:t1].tolist(),
            "trigger": reasons[t0:t1], "source": list(traj.sources[t0:t1]),
            "plan_t": [int(p) for p in traj.plan_t[t0:t1]], "meas_sent": 0, "answers": 0}))
    out.sort(key=lambda item: item[1])
    return out


def run_data_from_trajectory(scenario: Any, traj: Any, seed: int, *, label: str | None = None) -> RunData:
    """What a run over a perfect network records, from :func:`plant.simulation.simulate`."""
    return run_data_from_messages(messages_from_trajectory(scenario, traj, seed), label=label or scenario.name)


def is_event_plan(plan: Plan) -> bool:
    """Whether a plan carries threshold sets (an event-triggered plan with at least one)."""
    return plan.kind == TRIGGER_EVENT and plan.trigger is not None and plan.horizon > 1
