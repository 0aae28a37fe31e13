"""A recording's messages sorted by role, as decoded: :class:`RunMessages`.

Part of the one decoder of a run (:mod:`recordings.run_data`, which re-exports these names).
Every message of ``ncs/<run>/...`` is routed by its topic (:func:`topic_parts`): sends and
deliveries of each link into packed columns (:class:`_Hops`, the plans into :class:`_Plans`),
the plant's telemetry into its join, metadata, design, events, reports and diagnostics kept as
they are; what :mod:`recordings.verify` checks field by field and what
:func:`recordings.run_data.run_data_from_messages` and :mod:`recordings.run_counts` build on.
A list of payloads of one link is decoded in one call (:func:`decode_group`,
:data:`LINK_DECODERS`).
"""

from __future__ import annotations

import math
from array import array
from typing import Any, Iterable, Literal, NotRequired, Optional, TypedDict

import msgspec
import numpy as np

from controller.plan import TRIGGER_EVENT
from network.messages import MessageError, encode
from recordings.run_columns import LINKS, PlanSeries, _every_row, _rows_of, check_plan_headers
from recordings.run_telemetry import TelemetryJoin


# -- from a recording's messages ----------------------------------------------------------------
def topic_parts(topic: str) -> tuple[str, list[str]]:
    """Split ``ncs/<run>/<rest...>`` into (run, rest); raises ValueError for foreign topics."""
    parts = topic.strip("/").split("/")
    if len(parts) < 3 or parts[0] != "ncs":
        raise ValueError(f"topic {topic!r} is not under ncs/<run>/")
    return parts[1], parts[2:]


def wire_size(msg: dict) -> int:
    """Bytes of a message on the wire: the length of :func:`network.messages.encode`'s output,
    the encoder that sends (orjson, which writes 3.369e-05 as ``0.00003369``: one byte more
    than :mod:`json`'s ``3.369e-05``)."""
    return len(encode(msg))


class _Plans:
    """The plans sent on the downlink, packed as they arrive (one row per send)."""

    def __init__(self, keep: int | None) -> None:
        self.keep = keep  # sends kept whole (None: all)
        self.seq, self.answers, self.t, self.horizon, self.L = (array("q") for _ in range(5))
        self.cost, self.lam, self.inputs, self.nominal = (array("d") for _ in range(4))
        self.iterations = array("q")
        self.lam_at, self.inputs_at, self.nominal_at = array("q", [0]), array("q", [0]), array("q", [0])
        self.kind: list[str] = []
        self.status: list[str] = []
        self.note: list[str] = []
        self.relative: list[dict | None] = []  # kind relative: its rule (sigma, norm, ref), small
        self._strings: dict[str, str] = {}

    def _s(self, s: Any) -> str:
        s = str(s)
        return self._strings.setdefault(s, s)

    def add(self, seq: int, answers: int, body: dict) -> None:
        inputs = body["inputs"]
        self.seq.append(seq)
        self.answers.append(answers)
        self.t.append(int(body["t"]))
        self.horizon.append(int(body["sample_after"]))
        self.L.append(len(inputs))
        self.cost.append(float(body["cost"]))
        self.iterations.append(int(body["iterations"]))
        lam = body["lam"]
        self.lam.extend(float(v) for v in lam)
        self.lam_at.append(len(self.lam))
        if self.keep is None or len(self.seq) <= self.keep:
            for row in inputs:
                self.inputs.extend(row)
            for row in body["nominal"]:
                self.nominal.extend(row)
        self.inputs_at.append(len(self.inputs))
        self.nominal_at.append(len(self.nominal))
        self.kind.append(self._s(body["kind"]))
        self.status.append(self._s(body["status"]))
        self.note.append(self._s(body["note"]))
        self.relative.append(body.get("relative"))

    def add_headers(self, seq: array, answers: array, bodies: list) -> None:
        """:meth:`add` of plans past those kept whole: their scalars and λ (the bodies decoded
        without their inputs' values, :meth:`RunMessages.add_link_payloads`)."""
        self.seq.extend(seq)
        self.answers.extend(answers)
        self.t.extend(array("q", [b["t"] for b in bodies]))
        self.horizon.extend(array("q", [b["sample_after"] for b in bodies]))
        self.L.extend(array("q", [len(b["inputs"]) for b in bodies]))
        self.cost.extend(array("d", [b["cost"] for b in bodies]))
        self.iterations.extend(array("q", [b["iterations"] for b in bodies]))
        lam, lam_at = self.lam, self.lam_at
        for b in bodies:
            lam.extend(b["lam"])
            lam_at.append(len(lam))
        k = len(bodies)
        self.inputs_at.extend(array("q", [len(self.inputs)]) * k)
        self.nominal_at.extend(array("q", [len(self.nominal)]) * k)
        s = self._s
        self.kind.extend(s(b["kind"]) for b in bodies)
        self.status.extend(s(b["status"]) for b in bodies)
        self.note.extend(s(b["note"]) for b in bodies)
        self.relative.extend(b.get("relative") for b in bodies)

    def series(self, rows: np.ndarray, n: int, m: int, tables: Any) -> PlanSeries:
        """The plans of ``rows`` (indices of sends), checked as :func:`plan_from_wire` checks them."""
        rows = np.asarray(rows, np.int64)
        every = _every_row(rows, len(self.seq))  # then the columns are handed over, not copied

        def take(a: array) -> np.ndarray:
            return _rows_of(np.frombuffer(a, np.int64 if a.typecode == "q" else float), rows) if len(a) \
                else np.zeros(0)

        def pick(a: list) -> list:
            return a if every else [a[i] for i in rows]

        def flat(values: array, at: array) -> tuple[np.ndarray, np.ndarray]:
            at = np.frombuffer(at, np.int64)
            if every:
                return (np.frombuffer(values, float) if len(values) else np.zeros(0)), at
            sizes = (at[rows + 1] - at[rows]) if rows.size else np.zeros(0, np.int64)
            new_at = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
            src = np.frombuffer(values, float) if len(values) else np.zeros(0)
            idx = np.repeat(at[rows], sizes) + (np.arange(int(new_at[-1])) - np.repeat(new_at[:-1], sizes))
            return src[idx.astype(np.int64)], new_at

        L, horizon = take(self.L), take(self.horizon)
        cols = {"t": take(self.t), "horizon": horizon, "cost": take(self.cost), "iterations": take(self.iterations),
                "L": L, "kind": pick(self.kind), "status": pick(self.status),
                "note": pick(self.note), "relative": pick(self.relative)}
        cols["lam"], cols["lam_at"] = flat(self.lam, self.lam_at)
        full = rows < (len(self.seq) if self.keep is None else self.keep)
        cols["inputs"], cols["inputs_at"] = flat(self.inputs, self.inputs_at)
        cols["nominal"], cols["nominal_at"] = flat(self.nominal, self.nominal_at)
        # what plan_from_wire and Plan check, for every plan at once
        event = np.array([k == TRIGGER_EVENT for k in cols["kind"]], bool)
        if event.any() and tables is None:
            raise MessageError("an event plan arrived but no design message (trigger tables) did: the plant "
                               "cannot rebuild its threshold sets")
        check_plan_headers(tables, horizon, L, np.diff(cols["lam_at"]), event)
        if full.any():
            bad = np.flatnonzero(full & ((np.diff(cols["inputs_at"]) != L * m)
                                         | (np.diff(cols["nominal_at"]) != (L + 1) * n)))
            if len(bad):
                raise MessageError(f"plan message: the plan of step {int(cols['t'][bad[0]])} does not have "
                                   f"shapes ({int(L[bad[0]])}, {m}) and ({int(L[bad[0]]) + 1}, {n})")
        return PlanSeries(cols, n, m, tables, full=full)


class _Hops:
    """One link's sends, deliveries and drop notices, reduced to the fields a summary reads."""

    def __init__(self) -> None:
        self.tx_seq, self.tx_step, self.tx_nbytes, self.tx_answers = (array("q") for _ in range(4))
        self.tx_vt = array("d")
        self.tx_reason: list[str] = []
        self.rx_seq = array("q")
        self.rx_vt, self.rx_delay = array("d"), array("d")
        self.rx_late = bytearray()
        self.rx_hop = bytearray()  # 1 where the delivery carries a (non-empty) hop
        self.drop_seq = array("q")
        self.seen = {"tx": SeqSet(), "rx": SeqSet()}


class SeqSet:
    """A set of sequence numbers: one bit each for 0 <= seq < 2^26, a set for the others."""

    LIMIT = 1 << 26

    def __init__(self) -> None:
        self.bits = bytearray()
        self.other: set[int] = set()

    def __contains__(self, seq: int) -> bool:
        if 0 <= seq < self.LIMIT:
            i = seq >> 3
            return i < len(self.bits) and bool(self.bits[i] >> (seq & 7) & 1)
        return seq in self.other

    def add(self, seq: int) -> None:
        """Add ``seq``."""
        if 0 <= seq < self.LIMIT:
            i = seq >> 3
            if i >= len(self.bits):
                self.bits.extend(bytes(max(i + 1 - len(self.bits), len(self.bits))))
            self.bits[i] |= 1 << (seq & 7)
        else:
            self.other.add(seq)


# -- the bulk decoders of add_link_payloads (RunMessages' and RunCounts'): the fields their
# handlers read, the type pinned to the link's (a payload that differs fails the whole list,
# which is then added one message at a time)
class _HopCols(TypedDict):
    delay_ms: float
    vt_delivered: float
    late: bool


class _MeasurementRxCols(TypedDict):
    type: Literal["measurement_rx"]
    seq: int
    hop: Optional[_HopCols]


class _PlanRxCols(TypedDict):
    type: Literal["plan_rx"]
    seq: int
    hop: Optional[_HopCols]


class _MeasurementCols(TypedDict):
    type: Literal["measurement"]
    seq: int
    t: int
    vt: float
    reason: NotRequired[Any]
    answers: NotRequired[int]


class _PlanBodyCols(TypedDict):
    t: int
    sample_after: int
    inputs: list[msgspec.Raw]  # counted, not parsed
    lam: list[float]
    cost: float
    iterations: int
    kind: Any
    status: Any
    note: Any
    relative: NotRequired[Any]


class _PlanCols(TypedDict):
    type: Literal["plan"]
    seq: int
    answers: int
    vt: float
    plan: _PlanBodyCols


class _SolveTimeCols(TypedDict):
    seq: int
    solve_time_s: float


class _DiagCols(TypedDict):
    type: Literal["diag"]
    node: Literal["controller"]
    data: _SolveTimeCols


LINK_DECODERS = {("diag", "controller"): msgspec.json.Decoder(list[_DiagCols]).decode,
                 ("tx", "uplink"): msgspec.json.Decoder(list[_MeasurementCols]).decode,
                 ("rx", "uplink"): msgspec.json.Decoder(list[_MeasurementRxCols]).decode,
                 ("tx", "downlink"): msgspec.json.Decoder(list[_PlanCols]).decode,
                 ("rx", "downlink"): msgspec.json.Decoder(list[_PlanRxCols]).decode}


class RunMessages:
    """The messages of one run sorted by role (network/keys.py layout), reduced as they arrive.

    The one reading of a recording's messages: :class:`RunData` (analysis, replay, the run's
    summary) is built from it, and :mod:`recordings.verify` extends it with its checks. It
    reads one message at a time (:meth:`add`) and keeps what a summary needs in compact
    columns: per-step arrays of the telemetry, a few numbers per link message, the plans
    packed in flat arrays (or only their scalars), never the decoded messages themselves; so
    its memory is a few tens of bytes per message, and reading a recording is one pass.

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
        ``(topic, log_time_ns, message)`` in file order; an optional fourth item is the
        payload's size in bytes as recorded.
    plans : str or int
        ``"full"`` (every plan's inputs and prediction, ``RunData.plans`` as
        :class:`~controller.plan.Plan`), ``"headers"`` (only their scalars and λ: what the
        run's summary reads), or N: the first N plans whole, the others' headers (what the
        replay draws: its overlays are capped).
    bookkeeping : bool
        Keep ``channels`` and ``duplicates`` (what ``ncs verify`` checks; a summary, an
        analysis or a replay reads neither, and skips them).

    Attributes
    ----------
    runs : list of str
        Run ids in the topics, in order of appearance (one for a sound recording).
    meta, meta_topic : dict or None, str
        The run metadata message and its topic.
    design, design_topic : dict or None, str
        The controller's ``design`` message (the trigger tables of its event plans) and its topic.
    telemetry : TelemetryJoin
        The plant's telemetry batches joined from step 0; ``telemetry_topic`` their topic.
    hops : dict
        Per link, the sends, deliveries and drop notices, reduced.
    diags, events, reports
        Solve times by downlink seq (from the controller's ``diag`` messages), ``<node>/event``
        messages, and ``{node: (topic, data)}`` of the nodes' final reports.
    channels, duplicates
        ``{topic: [count, last log time, first backwards step or None]}``; ``(topic, seq,
        log_time_ns)`` of each send or delivery whose seq was already recorded (the last one
        is kept).
    foreign, problems
        Messages outside ``ncs/<run>/`` (ignored); messages not readable at all. Messages of
        no known role are ignored.
    """

    def __init__(self, messages: Iterable[tuple] = (), plans: str | int = "full", bookkeeping: bool = True) -> None:
        if plans not in ("full", "headers") and not (isinstance(plans, int) and plans >= 0):
            raise ValueError(f"plans must be 'full', 'headers' or a count >= 0, got {plans!r}")
        self.bookkeeping = bookkeeping
        self.runs: list[str] = []
        self.meta: dict | None = None
        self.meta_topic = ""
        self.design: dict | None = None
        self.design_topic = ""
        self.telemetry = TelemetryJoin()
        self.telemetry_topic = ""
        self.hops: dict[str, _Hops] = {link: _Hops() for link in LINKS}
        self.plans = _Plans(None if plans == "full" else 0 if plans == "headers" else int(plans))
        self.solve_seq, self.solve_s = array("q"), array("d")
        self.events: list[dict] = []
        self.reports: dict[str, tuple[str, dict]] = {}
        self.channels: dict[str, list] = {}
        self.duplicates: list[tuple[str, int, int]] = []
        self.foreign = 0
        self.count = 0
        self.problems: list[str] = []
        self._reasons: dict[str, str] = {}
        self._topics: dict[str, tuple] = {}
        self.feed(messages)

    def feed(self, messages: Iterable[tuple]) -> "RunMessages":
        """:meth:`add` every item of ``messages``; returns self."""
        add = self.add
        for item in messages:
            add(*item)
        return self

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
        log_ns = log_time_ns if type(log_time_ns) is int else int(log_time_ns)
        self.count += 1
        if self.bookkeeping:
            ch = self.channels.get(topic)
            if ch is None:
                self.channels[topic] = [1, log_ns, None]
            else:
                if log_ns < ch[1] and ch[2] is None:
                    ch[2] = (ch[0], ch[1], log_ns)
                ch[0] += 1
                ch[1] = log_ns
        route = self._topics.get(topic)
        if route is None:  # each topic is split once
            route = self._topics[topic] = self._route(topic)
            if route and route[0] not in self.runs:
                self.runs.append(route[0])
        if not route:
            self.foreign += 1
            return
        if not isinstance(msg, dict):
            self.problems.append(f"{topic}: message logged at {log_ns} ns is not a JSON object; skipped")
            return
        kind = msg.get("type")
        _run, rest, head, link, expected = route
        if link is not None and kind == expected:  # a send or a delivery: most of a recording
            seq = msg.get("seq")
            if type(seq) is int:
                if self.bookkeeping:
                    seen = self.hops[link].seen[head]
                    if seq in seen:
                        self.duplicates.append((topic, seq, log_ns))
                    seen.add(seq)
                if head == "tx":
                    self.on_send(link, seq, topic, log_ns, msg, int(nbytes) if nbytes is not None else wire_size(msg))
                else:
                    self.on_delivery(link, seq, topic, log_ns, msg)
                return
        if kind == "meta" or rest == ["meta"]:
            self.on_meta(topic, msg)
        elif kind == "design":
            self.on_design(topic, msg)
        elif kind == "telemetry":
            self.telemetry_topic = topic
            self.on_telemetry(topic, log_ns, msg)
        elif link is not None:
            # a message that is not what its link carries is no send (the recorder rejects it
            # too); the full schema check is ncs verify's, not every reader's (it would triple
            # the cost of reading a long run)
            self.problems.append(f"{topic}: message logged at {log_ns} ns is not a {expected} "
                                 f"(type {kind!r}, seq {msg.get('seq')!r}); not counted as a send")
        elif kind == "drop" and msg.get("link") in LINKS:
            self.on_drop(msg["link"], int(msg["seq"]), topic, log_ns, msg)
        elif kind == "diag":
            self.on_diag(msg)
        elif kind == "event":
            self.on_event(msg)
        elif kind == "report":
            self.reports[str(msg.get("node", head))] = (topic, msg.get("data", {}))

    @staticmethod
    def _route(topic: str) -> tuple:
        """``(run, rest, head, link, expected type)`` of a topic (``link`` None off the links), ``()`` if foreign."""
        try:
            run, rest = topic_parts(topic)
        except ValueError:
            return ()
        head = rest[0]
        if head in ("tx", "rx") and len(rest) > 1 and rest[1] in LINKS:
            link = rest[1]
            return (run, rest, head, link, ("measurement" if link == "uplink" else "plan") + ("_rx" if head == "rx" else ""))
        return (run, rest, head, None, None)

    # -- a chunk's messages of one topic at once (the file readers: recordings.mcap_io) ----------
    def link_of(self, topic: str) -> tuple | None:
        """``(head, link)`` of a link topic (``tx``/``rx``, ``uplink``/``downlink``), ``("diag",
        "controller")`` of the controller's diagnostics, else None: the topics
        :meth:`add_link_payloads` takes."""
        route = self._topics.get(topic)
        if route is None:
            route = self._topics[topic] = self._route(topic)
            if route and route[0] not in self.runs:
                self.runs.append(route[0])
        if not route:
            return None
        if route[3] is not None:
            return route[2], route[3]
        return ("diag", "controller") if route[1] == ["controller", "diag"] else None

    def add_link_payloads(self, topic: str, payloads: list) -> bool:
        """Sort in the payloads of one topic of :meth:`link_of` at once (a chunk's, in file order).

        One msgspec call decodes them all (the fields the handlers read, the type pinned to the
        link's) and the columns are extended once: what :meth:`add` does one message at a time,
        for a reader without ``bookkeeping`` (verify keeps it, and adds one at a time) and past
        the plans kept whole. When any payload is not such a message, nothing is added and
        False is returned: the caller adds them one at a time, where each is judged.

        Parameters
        ----------
        topic : str
        payloads : list of bytes

        Returns
        -------
        bool
        """
        where = self.link_of(topic)
        if where is None or self.bookkeeping or (where == ("tx", "downlink") and
                                                 (self.plans.keep is None or len(self.plans.seq) < self.plans.keep)):
            return False
        msgs = decode_group(where, payloads)
        if msgs is None:
            return False
        head, link = where
        try:
            if head == "diag":
                seq = array("q", [m["data"]["seq"] for m in msgs])
                self.solve_seq.extend(seq)
                self.solve_s.extend(array("d", [m["data"]["solve_time_s"] for m in msgs]))
            elif head == "rx":
                h = self.hops[link]
                seq = array("q", [m["seq"] for m in msgs])
                hops = [m["hop"] for m in msgs]
                h.rx_seq.extend(seq)
                h.rx_hop.extend(bytes([1 if hop else 0 for hop in hops]))
                h.rx_vt.extend(array("d", [hop["vt_delivered"] if hop else math.nan for hop in hops]))
                h.rx_delay.extend(array("d", [hop["delay_ms"] if hop else math.nan for hop in hops]))
                h.rx_late.extend(bytes([1 if hop and hop["late"] else 0 for hop in hops]))
            else:
                h = self.hops[link]
                seq = array("q", [m["seq"] for m in msgs])
                reasons = self._reasons
                if link == "uplink":
                    step = array("q", [m["t"] for m in msgs])
                    answers = array("q", [m.get("answers", -1) for m in msgs])
                    reason = [m.get("reason", "") for m in msgs]
                else:
                    bodies = [m["plan"] for m in msgs]
                    step = array("q", [b["t"] for b in bodies])
                    answers = array("q", [m["answers"] for m in msgs])
                    reason = [""] * len(msgs)
                vt = array("d", [m["vt"] for m in msgs])
                nbytes = array("q", [len(p) for p in payloads])
                h.tx_seq.extend(seq)
                h.tx_step.extend(step)
                h.tx_vt.extend(vt)
                h.tx_nbytes.extend(nbytes)
                h.tx_answers.extend(answers)
                h.tx_reason.extend(reasons.setdefault(r, r) if isinstance(r, str) else r for r in reason)
                if link == "downlink":
                    self.plans.add_headers(seq, answers, bodies)
        except OverflowError:  # a number beyond 64 bits (a damaged recording): one at a time
            return False
        self.count += len(msgs)
        return True

    # -- the roles (a subclass, recordings.verify's, checks them as they arrive) ------------------
    def on_meta(self, topic: str, msg: dict) -> None:
        """The run metadata."""
        self.meta, self.meta_topic = msg, topic
        scn = msg.get("scenario")
        if isinstance(scn, dict):
            try:
                self.telemetry.reserve(int(msg.get("steps", scn.get("steps", 0))))
            except (TypeError, ValueError):
                pass

    def on_design(self, topic: str, msg: dict) -> None:
        """The controller's trigger tables."""
        self.design, self.design_topic = msg, topic

    def on_telemetry(self, topic: str, log_ns: int, msg: dict) -> None:
        """One telemetry batch."""
        self.telemetry.add(msg)

    def on_send(self, link: str, seq: int, topic: str, log_ns: int, msg: dict, nbytes: int) -> None:
        """A message sent on ``link`` (a measurement or a plan), as its sender published it."""
        h = self.hops[link]
        h.tx_seq.append(seq)
        h.tx_step.append(int(msg["t"]) if link == "uplink" else int(msg["plan"]["t"]))
        h.tx_vt.append(float(msg["vt"]))
        h.tx_nbytes.append(nbytes)
        h.tx_answers.append(int(msg.get("answers", -1)))
        reason = msg.get("reason", "")
        h.tx_reason.append(self._reasons.setdefault(reason, reason) if isinstance(reason, str) else reason)
        if link == "downlink":
            self.plans.add(seq, int(msg["answers"]), msg["plan"])

    def on_delivery(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        """The shim's delivery of a message (its copy with the ``hop``)."""
        hop = msg["hop"]
        h = self.hops[link]
        h.rx_seq.append(seq)
        h.rx_hop.append(1 if hop else 0)
        h.rx_vt.append(float(hop["vt_delivered"]) if hop else math.nan)
        h.rx_delay.append(float(hop["delay_ms"]) if hop else math.nan)
        h.rx_late.append(1 if hop and hop["late"] else 0)

    def on_drop(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        """The shim's notice that it dropped a message."""
        self.hops[link].drop_seq.append(seq)

    def on_event(self, msg: dict) -> None:
        """A node's event (``<node>/event``)."""
        self.events.append(msg)

    def on_diag(self, msg: dict) -> None:
        """A node's diagnostics: the controller's solve time of each plan is kept."""
        data = msg.get("data", {})
        if msg.get("node", "controller") == "controller" and isinstance(data, dict) \
                and {"solve_time_s", "seq"} <= set(data):
            self.solve_seq.append(int(data["seq"]))
            self.solve_s.append(float(data["solve_time_s"]))


def decode_group(where: tuple, payloads: list) -> list | None:
    """The payloads of one topic of :meth:`RunMessages.link_of` decoded in one call
    (:data:`LINK_DECODERS`), or None when one of them is not such a message."""
    try:
        return LINK_DECODERS[where](b"[" + b",".join(payloads) + b"]")
    except msgspec.MsgspecError:
        return None
