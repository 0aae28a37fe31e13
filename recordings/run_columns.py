"""A run's messages as columns: one table per link, the plans as a series, and their column helpers.

Part of the one decoder of a run (:mod:`recordings.run_data`, which re-exports these names):
:class:`LinkTable` (a link's messages, each item a :class:`LinkMessage` made on access) and
:class:`PlanSeries` (the plans, each a :class:`controller.plan.Plan` rebuilt on access) hold
a run of 10^5 steps in a few megabytes; :func:`check_plan_headers` refuses event plans their
design's tables cannot rebuild.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.plan import Plan, RelativeRule, TRIGGER_EVENT
from network.messages import MessageError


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


def is_event_plan(plan: Plan) -> bool:
    """Whether a plan carries threshold sets (an event-triggered plan with at least one)."""
    return plan.kind == TRIGGER_EVENT and plan.trigger is not None and plan.horizon > 1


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
