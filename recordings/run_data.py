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

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Iterable, Literal, NotRequired, Optional, TypedDict

import msgspec
import numpy as np

from controller.plan import TRIGGER_EVENT, Plan, RelativeRule
from controller.polytope import Polytope
from network.messages import MessageError, encode, tables_from_design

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
    plans : sequence of Plan
        Every plan the controller sent, in downlink sequence order (one per solve). Read from
        a recording it is a :class:`PlanSeries` (packed; items made on access; with
        ``plans="headers"`` its items are :class:`PlanHeader`).
    solve_times_s : list of float
        Wall-clock solve time of each plan (diagnostics channel; NaN where missing),
        aligned with ``plans``.
    uplink, downlink : sequence of LinkMessage
        Read from a recording, a :class:`LinkTable` each (columns; items made on access).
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
    """Bytes of a message on the wire: the length of :func:`network.messages.encode`'s output,
    the encoder that sends (orjson, which writes 3.369e-05 as ``0.00003369``: one byte more
    than :mod:`json`'s ``3.369e-05``)."""
    return len(encode(msg))


_STATUSES = (STATUS_DELIVERED, STATUS_DROPPED, STATUS_UNKNOWN)


class _Rows(Sequence):
    """A sequence whose items are made when read, from row ``i`` (:meth:`_item`) of columns."""

    def _item(self, i: int) -> Any:
        raise NotImplementedError

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._item(k) for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._item(i)

    def __iter__(self):
        return (self._item(i) for i in range(len(self)))


class LinkTable(_Rows):
    """The messages of one link as columns; each item is a :class:`LinkMessage`, made on access.

    A run of 10^5 steps sends about 10^5 messages per link: as columns they take a few
    megabytes, as objects a few tens. Read the columns (``seq``, ``step``, ``sent_s``,
    ``delivered_s`` (NaN unless delivered), ``status`` (index into ``("delivered", "dropped",
    "unknown")``), ``nbytes``, ``delay_ms`` (NaN unless delivered), ``late``, ``answers``) for
    vectorised work, or iterate for :class:`LinkMessage` objects.

    Parameters
    ----------
    link : str
    columns : dict
        The columns above, equal lengths, in sequence order; ``reason`` a list of str.
    """

    def __init__(self, link: str, columns: dict) -> None:
        self.link = link
        self.seq = np.asarray(columns["seq"], np.int64)
        self.step = np.asarray(columns["step"], np.int64)
        self.sent_s = np.asarray(columns["sent_s"], float)
        self.delivered_s = np.asarray(columns["delivered_s"], float)
        self.status = np.asarray(columns["status"], np.int8)
        self.nbytes = np.asarray(columns["nbytes"], np.int64)
        self.delay_ms = np.asarray(columns["delay_ms"], float)
        self.late = np.asarray(columns["late"], bool)
        self.answers = np.asarray(columns["answers"], np.int64)
        self.reason = list(columns["reason"])

    @classmethod
    def empty(cls, link: str) -> "LinkTable":
        """A link with no message."""
        return cls(link, {k: [] for k in ("seq", "step", "sent_s", "delivered_s", "status", "nbytes",
                                         "delay_ms", "late", "answers", "reason")})

    def __len__(self) -> int:
        return int(self.seq.size)

    def _item(self, i: int) -> LinkMessage:
        status = _STATUSES[int(self.status[i])]
        delivered = status == STATUS_DELIVERED
        return LinkMessage(self.link, int(self.seq[i]), int(self.step[i]), float(self.sent_s[i]),
                           float(self.delivered_s[i]) if delivered else None, status, int(self.nbytes[i]),
                           float(self.delay_ms[i]) if delivered else None, bool(self.late[i]),
                           int(self.answers[i]), self.reason[i])


    def __eq__(self, other: object) -> bool:
        if isinstance(other, (LinkTable, list, tuple)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other))
        return NotImplemented

    def measured_delay_ms(self) -> np.ndarray:
        """:attr:`LinkMessage.measured_delay_ms` of every delivered message, in sequence order."""
        d = self.status == 0
        own = self.delay_ms[d]
        return np.where(np.isnan(own), (self.delivered_s[d] - self.sent_s[d]) * 1e3, own)


@dataclass(frozen=True)
class PlanHeader:
    """What a summary reads of a plan, without its inputs and prediction (:class:`PlanSeries`)."""

    t: int
    horizon: int
    kind: str
    lam: np.ndarray
    cost: float
    status: str
    iterations: int
    note: str


class PlanSeries(_Rows):
    """Every plan of a run, packed in flat arrays; each item is a :class:`~controller.plan.Plan`.

    Built by :class:`RunMessages`; an item is made when it is read (the event plans share the
    design's trigger tables). Where only the plans' scalars and λ were kept (what
    :func:`recordings.metrics.run_summary` reads), items are :class:`PlanHeader`.

    Parameters
    ----------
    cols : dict
        ``t``, ``horizon``, ``cost``, ``iterations`` (arrays); ``kind``, ``status``, ``note``
        (lists); ``lam``, ``inputs``, ``nominal`` (flat float arrays) with ``lam_at``,
        ``inputs_at``, ``nominal_at`` (their offsets, one more than plans); ``L`` (inputs per plan).
    n, m : int
    tables : TriggerTables or None
    full : ndarray of bool
        Per plan, whether its inputs and prediction were kept (else its item is a :class:`PlanHeader`).
    """

    def __init__(self, cols: dict, n: int, m: int, tables: Any, full: np.ndarray) -> None:
        self.cols, self.n, self.m, self.tables = cols, n, m, tables
        self.full = np.asarray(full, bool)
        self.t = np.asarray(cols["t"], np.int64)
        self.horizon = np.asarray(cols["horizon"], np.int64)
        self.cost = np.asarray(cols["cost"], float)

    def __len__(self) -> int:
        return int(self.t.size)

    def lam(self, i: int) -> np.ndarray:
        """λ of plan ``i`` (a copy)."""
        a, b = self.cols["lam_at"][i], self.cols["lam_at"][i + 1]
        return np.array(self.cols["lam"][a:b], float)

    def _item(self, i: int):
        c = self.cols
        if not self.full[i]:
            return PlanHeader(int(self.t[i]), int(self.horizon[i]), c["kind"][i], self.lam(i), float(self.cost[i]),
                              c["status"][i], int(c["iterations"][i]), c["note"][i])
        L = int(c["L"][i])
        a, b = c["inputs_at"][i], c["inputs_at"][i + 1]
        p, q = c["nominal_at"][i], c["nominal_at"][i + 1]
        kind = c["kind"][i]
        rule = c.get("relative", [None] * len(self))[i]
        return Plan(t=int(self.t[i]), inputs=np.array(c["inputs"][a:b], float).reshape(L, self.m),
                    nominal=np.array(c["nominal"][p:q], float).reshape(L + 1, self.n),
                    sample_after=int(self.horizon[i]), kind=kind,
                    trigger=self.tables if kind == TRIGGER_EVENT else None, lam=self.lam(i),
                    cost=float(self.cost[i]), status=c["status"][i], iterations=int(c["iterations"][i]),
                    note=c["note"][i],
                    relative=None if rule is None else RelativeRule(
                        sigma=float(rule["sigma"]), norm=rule["norm"],
                        ref=np.array(rule["ref"], dtype=float).reshape(self.n)))


    def lam_matrix(self) -> np.ndarray:
        """λ of every plan as rows, NaN-padded to the longest (shape (plans, v))."""
        at = np.asarray(self.cols["lam_at"], np.int64)
        sizes = np.diff(at)
        v = int(sizes.max()) if sizes.size else 0
        out = np.full((len(self), v), np.nan)
        if v and sizes.size:
            lam = np.asarray(self.cols["lam"], float)
            rows = np.repeat(np.arange(len(self)), sizes)
            within = np.arange(lam.size) - np.repeat(at[:-1], sizes)
            out[rows, within] = lam
        return out

    @property
    def statuses(self) -> list[str]:
        """Each plan's solver status."""
        return list(self.cols["status"])

    @property
    def notes(self) -> list[str]:
        """Each plan's note."""
        return list(self.cols["note"])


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


def check_plan_headers(tables: Any, horizon: np.ndarray, L: np.ndarray, nlam: np.ndarray, event: np.ndarray) -> None:
    """What :func:`network.messages.plan_from_wire` checks of plans' headers, for many at once.

    Parameters
    ----------
    tables : TriggerTables or None
        The design's tables (needed when ``event`` has a True).
    horizon, L, nlam : ndarray of int
        Each plan's H (``sample_after``), its number of inputs and the length of its λ.
    event : ndarray of bool
        Which are event plans.

    Raises
    ------
    MessageError
        The first plan that breaks a rule: L >= 1, 1 <= H <= L, and for an event plan H - 1
        threshold sets in the tables and as many weights in λ as the tables have.
    """
    bad = np.flatnonzero(L < 1)
    if bad.size:
        raise MessageError(f"plan message: a plan needs L >= 1 inputs, got {int(L[bad[0]])}")
    bad = np.flatnonzero((horizon < 1) | (horizon > L))
    if bad.size:
        raise MessageError(f"plan message: sample_after must be in 1..{int(L[bad[0]])}, got {int(horizon[bad[0]])}")
    if event.any():
        bad = np.flatnonzero(event & ((nlam != tables.v) | (horizon - 1 > tables.steps)))
        if bad.size:
            raise MessageError(f"plan message: an event plan needs H - 1 = {int(horizon[bad[0]]) - 1} threshold "
                               f"sets and {tables.v} weights; its tables have {tables.steps} sets and lam has "
                               f"{int(nlam[bad[0]])}")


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


class BatchJoin:
    """The plant's telemetry batches ``[t0, t1)`` taken in step order from step 0.

    A batch that arrives before its predecessor waits (a sound recording has them in order, so
    nothing waits); a batch of steps already taken is ignored. Each batch is parsed and checked
    here (the state and input dimensions are the first batch's) and handed to :meth:`take`.
    """

    def __init__(self) -> None:
        self.T = 0
        self.n = self.m = None
        self.waiting: dict[int, dict] = {}

    def add(self, b: dict) -> None:
        """One telemetry batch (any order; duplicates of a joined batch are ignored)."""
        t0 = int(b["t0"])
        if t0 != self.T:
            if t0 > self.T:
                self.waiting[t0] = b
            return
        self._join(b)
        while self.T in self.waiting:
            self._join(self.waiting.pop(self.T))

    def _join(self, b: dict) -> None:
        t1 = int(b["t1"])
        k = t1 - self.T
        if self.n is None:
            self.n = len(b["x_next"]) if b.get("x_next") is not None else (len(b["x"][0]) if b["x"] else 0)
            self.m = len(b["u"][0]) if b["u"] else 0
        x = np.asarray(b["x"], float).reshape(k, self.n)
        u = np.asarray(b["u"], float).reshape(k, self.m)
        w = np.asarray(b["w"], float).reshape(k, self.n)
        plan_t = np.asarray(b["plan_t"], np.int64).reshape(k)
        trig, src = b["trigger"], b["source"]
        if len(trig) != k or len(src) != k:
            raise ValueError(f"telemetry batch [{self.T}, {t1}) holds {len(trig)} triggers and {len(src)} sources")
        self.take(x, u, w, plan_t, trig, src, np.asarray(b["x_next"], float))
        self.T = t1

    def take(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, plan_t: np.ndarray, trigger: list, source: list,
             x_next: np.ndarray) -> None:
        """The next batch's steps ``T..T+k-1``: shapes (k, n), (k, m), (k, n), (k,), then lists of
        k, and the state after the batch's last input."""
        raise NotImplementedError


class TelemetryJoin(BatchJoin):
    """The plant's telemetry batches joined from step 0 as they arrive (:class:`BatchJoin`).

    Batches are written into preallocated arrays. :meth:`result` is the :class:`Telemetry` of
    the intact prefix.
    """

    def __init__(self) -> None:
        super().__init__()
        self.x = self.u = self.w = None
        self.plan_t = None
        self.trigger: list = []
        self.source: list = []
        self.x_next = None
        self._capacity = 0
        self._reserve = 0
        self._strings: dict[Any, Any] = {}

    def reserve(self, steps: int) -> None:
        """Expect ``steps`` steps (the arrays are sized once)."""
        self._reserve = max(self._reserve, int(steps))

    def _grow(self, need: int) -> None:
        cap = max(need, self._reserve, 2 * self._capacity, 64)
        for name, width, dtype in (("x", self.n, float), ("u", self.m, float), ("w", self.n, float),
                                   ("plan_t", None, np.int64)):
            old = getattr(self, name)
            new = np.empty((cap,) if width is None else (cap, width), dtype)
            if old is not None:
                new[: self.T] = old[: self.T]
            setattr(self, name, new)
        self._capacity = cap

    def take(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, plan_t: np.ndarray, trigger: list, source: list,
             x_next: np.ndarray) -> None:
        """Write the batch into the arrays (:meth:`BatchJoin.take`)."""
        t1 = self.T + len(plan_t)
        if t1 > self._capacity:
            self._grow(t1)
        s = slice(self.T, t1)
        self.x[s], self.u[s], self.w[s], self.plan_t[s] = x, u, w, plan_t
        strings = self._strings
        self.trigger.extend(strings.setdefault(r, r) for r in trigger)
        self.source.extend(strings.setdefault(r, r) for r in source)
        self.x_next = x_next

    def result(self, n: int, m: int, release: bool = False) -> "Telemetry":
        """The intact prefix as a :class:`Telemetry` (``n``, ``m``: the scenario's dimensions).

        With ``release`` the join hands its arrays over instead of copying them (and is then
        empty): one run's telemetry is in memory once, not twice.
        """
        T = self.T
        if T and (self.n, self.m) != (n, m):
            raise ValueError(f"telemetry of dimensions n={self.n}, m={self.m}; the scenario has n={n}, m={m}")
        keep = (lambda a: a) if release else np.copy
        x = self.x[:T].reshape(T, n) if T else np.zeros((0, n))
        if self.x_next is not None:
            x = np.vstack([x, self.x_next.reshape(1, n)])
        else:
            x = keep(x)
        out = Telemetry(x=x, u=keep((self.u[:T] if T else np.zeros((0, m))).reshape(T, m)),
                        w=keep((self.w[:T] if T else np.zeros((0, n))).reshape(T, n)),
                        trigger=self.trigger[:T] if not release else self.trigger,
                        source=self.source[:T] if not release else self.source,
                        plan_t=(self.plan_t[:T].tolist() if T else []) if not release else [],
                        ignored=sum(1 for t0 in self.waiting if t0 > T))
        if release:
            del out.trigger[T:], out.source[T:]
            self.__init__()
        return out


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


def telemetry_from_batches(batches: dict[int, dict] | Iterable[dict], n: int, m: int) -> Telemetry:
    """The plant's telemetry batches ``[t0, t1)`` joined from step 0 to the first gap.

    Parameters
    ----------
    batches : dict or iterable
        ``{t0: telemetry message}``, or the messages themselves in any order.
    n, m : int
        State and input dimensions (the shapes of empty arrays).

    Returns
    -------
    Telemetry
    """
    join = TelemetryJoin()
    for b in (batches.values() if isinstance(batches, dict) else batches):
        join.add(b)
    if join.n is None:
        join.n, join.m = n, m
    return join.result(n, m)


def _last_rows(seq: np.ndarray) -> np.ndarray:
    """Row indices of the last occurrence of each distinct ``seq``, in ascending seq order."""
    if seq.size == 0:
        return np.zeros(0, np.int64)
    if seq.size == 1 or bool(np.all(seq[1:] > seq[:-1])):  # a sound recording: each seq once, in order
        return np.arange(seq.size, dtype=np.int64)
    rev = seq[::-1]
    _u, first_in_rev = np.unique(rev, return_index=True)
    return (seq.size - 1 - first_in_rev).astype(np.int64)


def _every_row(rows: np.ndarray, n: int) -> bool:
    """Whether ``rows`` is ``0..n-1`` in order (a sound recording: each seq once, in order)."""
    return rows.size == n and bool(np.array_equal(rows, np.arange(n)))


def _rows_of(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``a[rows]``; ``a`` itself, not a copy, when ``rows`` is every row in order (the columns
    of a sound recording are handed over rather than held twice while the result is built)."""
    return a if _every_row(rows, a.shape[0]) else a[rows]


def _np(a: array, dtype=None) -> np.ndarray:
    if isinstance(a, np.ndarray):
        return a
    if len(a) == 0:
        return np.zeros(0, dtype or (np.int64 if a.typecode == "q" else float))
    return np.frombuffer(a, np.int64 if a.typecode == "q" else float)


def _links(rm: RunMessages, dt: float, problems: list[str]) -> dict[str, LinkTable]:
    out: dict[str, LinkTable] = {}
    for link in LINKS:
        h = rm.hops[link]
        tx_seq = _np(h.tx_seq)
        rows = _last_rows(tx_seq)
        seq = _rows_of(tx_seq, rows)
        rx_seq = _np(h.rx_seq)
        rx_rows = _last_rows(rx_seq)
        rx_u = rx_seq[rx_rows]
        pos = np.searchsorted(rx_u, seq)
        pos_c = np.minimum(pos, max(rx_u.size - 1, 0))
        has_rx = (pos < rx_u.size) & (rx_u[pos_c] == seq) if rx_u.size else np.zeros(seq.size, bool)
        rx_row = rx_rows[pos_c] if rx_u.size else np.zeros(seq.size, np.int64)
        hop_ok = np.frombuffer(bytes(h.rx_hop), np.uint8).astype(bool) if len(h.rx_hop) else np.zeros(0, bool)
        delivered = has_rx & (hop_ok[rx_row] if rx_u.size else False)
        drop_u = np.unique(_np(h.drop_seq))
        dropped = np.isin(seq, drop_u)
        status = np.where(delivered, 0, np.where(dropped, 1, 2)).astype(np.int8)
        nan = np.full(seq.size, np.nan)
        rx_vt, rx_delay = _np(h.rx_vt), _np(h.rx_delay)
        late = np.frombuffer(bytes(h.rx_late), np.uint8).astype(bool) if len(h.rx_late) else np.zeros(0, bool)
        cols = {
            "seq": seq, "step": _rows_of(_np(h.tx_step), rows), "sent_s": _rows_of(_np(h.tx_vt), rows) * dt,
            "delivered_s": np.where(delivered, rx_vt[rx_row] * dt if rx_u.size else nan, nan),
            "status": status, "nbytes": _rows_of(_np(h.tx_nbytes), rows),
            "delay_ms": np.where(delivered, rx_delay[rx_row] if rx_u.size else nan, nan),
            "late": delivered & (late[rx_row] if rx_u.size else False),
            "answers": _rows_of(_np(h.tx_answers), rows),
            "reason": h.tx_reason if _every_row(rows, len(h.tx_reason)) else [h.tx_reason[i] for i in rows],
        }
        table = LinkTable(link, cols)
        unknown = int(np.count_nonzero(status == 2))
        if unknown:
            problems.append(f"{link}: {unknown} message(s) sent with neither delivery nor drop recorded")
        orphans = np.setdiff1d(np.union1d(rx_u, drop_u), seq)
        if orphans.size:
            problems.append(f"{link}: {orphans.size} delivery/drop record(s) for messages never recorded as sent")
        out[link] = table
        rm.hops[link] = _Hops()  # reduced into the table: let the columns go
    return out


def run_data_from_messages(messages: Iterable[tuple] | RunMessages, *, label: str | None = None,
                           plans: str | int = "full") -> RunData:
    """Build a :class:`RunData` from a recording's ``(topic, log_time_ns, message)`` stream.

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int), or RunMessages
        Decoded messages in any order (everything is keyed by step and sequence number); an
        optional fourth item is the payload's size in bytes as recorded (otherwise the size
        of its compact JSON is computed, which is what the shim counts). Read once, one
        message at a time (:class:`RunMessages`); a :class:`RunMessages` given is consumed (its
        columns are handed over to the result).
    label : str, optional
        Defaults to the run id in the topics.
    plans : str or int
        ``"full"``: ``RunData.plans`` holds every plan; ``"headers"``: only their scalars and λ
        (:class:`PlanHeader`; what the run's summary reads); N: the first N whole
        (:class:`RunMessages`).

    Returns
    -------
    RunData
        What is intact, with every gap found listed in ``problems``.

    Raises
    ------
    ValueError
        When the stream holds no run metadata, or messages of more than one run.
    """
    rm = messages if isinstance(messages, RunMessages) else RunMessages(messages, plans=plans)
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
    tel = rm.telemetry.result(n, m, release=True)  # (plan_t is not read here)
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
    up, down = links["uplink"], links["downlink"]
    # A trigger instant is one measurement delivered to the controller (each one a solve)
    # and the plan it sends back (SPEC, "What every run reports"): instants are the delivered
    # measurements in sequence order, and plans are all plans sent, in sequence order.
    delivered = np.flatnonzero((up.status == 0) & (up.step >= 0) & (up.step < T))
    # solve time (s) by the downlink seq of the plan it produced (the controller's diagnostics)
    solve_seq = _np(rm.solve_seq)
    srows = _last_rows(solve_seq)
    solve_u, solve_v = _rows_of(solve_seq, srows), _rows_of(_np(rm.solve_s), srows)
    rm.solve_seq, rm.solve_s = array("q"), array("d")  # handed over
    # A plan belongs to the run when the measurement it answers does: with the delay-aware
    # loop (network.compensate_steps) a plan starts after its measurement, possibly at T.
    prow = _last_rows(_np(rm.plans.seq))  # the downlink sends, in seq order (the last of a seq kept)
    p_seq = _np(rm.plans.seq)[prow]
    p_answers = _np(rm.plans.answers)[prow]
    p_t = _np(rm.plans.t)[prow]
    at = np.searchsorted(up.seq, p_answers)
    at_c = np.minimum(at, max(up.seq.size - 1, 0))
    known = (at < up.seq.size) & (up.seq[at_c] == p_answers) if up.seq.size else np.zeros(p_seq.size, bool)
    answered_step = np.where(known, up.step[at_c] if up.seq.size else 0, p_t)
    keep = answered_step < T
    try:
        tables = None if rm.design is None else tables_from_design(rm.design, n)
    except MessageError as exc:
        raise ValueError(f"the recording's design message does not load: {exc}") from None
    kinds = [rm.plans.kind[i] for i in prow[keep]]
    if tables is None and TRIGGER_EVENT in kinds:
        raise ValueError("the recording holds event plans but no design message (ncs/<run>/controller/design, "
                         "the trigger tables their sets are rebuilt from): re-record it with this ncs")
    plans = rm.plans.series(prow[keep], n, m, tables)
    rm.plans = _Plans(rm.plans.keep)  # handed over to the series: let the rest go
    kept_seq = p_seq[keep]
    sp = np.searchsorted(solve_u, kept_seq)
    sp_c = np.minimum(sp, max(solve_u.size - 1, 0))
    has_st = (sp < solve_u.size) & (solve_u[sp_c] == kept_seq) if solve_u.size else np.zeros(kept_seq.size, bool)
    st = np.where(has_st, solve_v[sp_c] if solve_u.size else math.nan, math.nan)
    beyond = int(np.count_nonzero(up.step >= T)) + int(np.count_nonzero(~keep))
    if beyond:
        problems.append(f"{beyond} measurement(s) and plan(s) after the intact prefix were left out")
    answered = np.unique(_np(down.answers)) if len(down) else np.zeros(0, np.int64)
    unanswered = up.seq[delivered][~np.isin(up.seq[delivered], answered)]
    if unanswered.size:
        problems.append(f"{unanswered.size} delivered measurement(s) have no plan in the recording "
                        f"(first: uplink seq {int(unanswered[0])})")
    if len(plans) and np.all(np.isnan(st)):
        problems.append("no solve times in the recording (controller diagnostics missing)")
    elif np.any(np.isnan(st)):
        problems.append(f"solve times missing for {int(np.count_nonzero(np.isnan(st)))} plan(s)")
    if rm.foreign:
        problems.append(f"{rm.foreign} message(s) on topics outside ncs/<run>/ were ignored")
    run = rm.runs[0] if rm.runs else str(rm.meta.get("run_id", "run"))
    meta.setdefault("run_id", run)
    meta["scenario"] = scenario.get("name")
    meta["controller"] = scenario.get("controller")
    meta["source"] = "mcap"
    return RunData(
        label=label or run, metadata=meta, scenario=scenario, t=np.arange(T), x=tel.x, u=tel.u, w=tel.w,
        trigger_times=up.step[delivered].tolist(), trigger_reasons=[up.reason[i] for i in delivered],
        plans=plans, solve_times_s=st.tolist(), uplink=up, downlink=down,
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
