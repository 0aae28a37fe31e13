"""A recording reduced to what its summary prints, in one pass that keeps nothing per step.

:class:`RunCounts` reads a run's messages as :class:`recordings.run_data.RunMessages` sorts
them (one at a time, in any order, or a chunk's messages of one link topic at once:
:meth:`RunCounts.add_link_payloads`) and keeps no per-step column and no decoded message:

* per step (the plant's telemetry, joined from step 0): Jp's sum
  (:class:`recordings.metrics.CostSum`, one block of states), the counts of constraint
  violations and fallback steps, and the last :data:`recordings.metrics.DIVERGE_STEPS` states;
* per message on a link, packed: when sent its sequence number, step and size (the uplink's
  reason as a one-byte code; the downlink's answered measurement, horizon, length, λ's length
  and two flags); when delivered its sequence number, delay and flags; when dropped its
  sequence number. These are what the summary prints (trigger times, horizons) or takes
  exact order statistics of (delays, solve times): about 20 bytes a message, 100 a
  transmission with its five messages (tests/test_streaming.py measures it), where
  :class:`recordings.run_data.RunData` keeps about 75 a message and a copy while it is built;
* λ of the first plans only (:data:`LAMBDAS_KEPT`), the nodes' events as counters, their final
  reports as they are.

:meth:`RunCounts.finish` makes the joins of :func:`recordings.run_data.run_data_from_messages`
on the packed arrays (the last send of a sequence number counts; a delivery needs its hop; the
intact prefix of steps bounds the trigger instants and the plans) and returns the
:class:`RunStats` that :func:`recordings.analysis.recorded_summary` and
:func:`recordings.analysis.analyze` read (issue 11, item 3: the launcher's summary, ``ncs
analyze``).
"""

from __future__ import annotations

import math
from array import array
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from controller.plan import TRIGGER_EVENT
from controller.polytope import Polytope
from network.messages import MessageError, tables_from_design
from recordings.metrics import DIVERGE_STEPS, CostSum, diverged
from recordings.run_data import LINKS, BatchJoin, RunMessages, _last_rows, _np, check_plan_headers, decode_group

# λ is kept for this many plans of the lowest sequence numbers: the summary prints the first
# plan's (``lambda_first``); a few more cover plans of a damaged prefix left out.
LAMBDAS_KEPT = 8

_I32 = (-(1 << 31), (1 << 31) - 1)


def _i32(v: int) -> int:
    """``v`` clipped to a C int: a length or horizon, checked against a small L afterwards."""
    return min(max(int(v), _I32[0]), _I32[1])


REJECTIONS_KEPT = 20  # rejected messages a summary names (all are counted)


@dataclass
class RunStats:
    """What a recording's summary and analysis read: counts, and the per-solve lists they print.

    Parameters
    ----------
    label : str
    metadata, scenario, reports : dict
        As :class:`recordings.run_data.RunData` has them.
    steps : int
        T, the steps intact.
    Jp : float or None
        None when no step is intact.
    constraint_violations, fallback_steps : int
    diverged : bool
    trigger_times : ndarray of int
        Steps of the delivered measurements within the intact prefix, in uplink sequence order.
    trigger_reasons : Counter
        Their reasons, counted.
    lambda_first : list of float or None
    infeasible_solves : int
    horizons : ndarray of int
        Every plan's horizon, in downlink sequence order.
    solve_times_s : ndarray of float
        The plans' solve times that are in the recording.
    links : dict
        Per link, :func:`recordings.analysis.link_summary`'s keys.
    event_counts : Counter
        ``(node, kind)`` of the nodes' events.
    event_kinds : Counter
        Their kinds alone (``ncs analyze``'s ``events``).
    expired_plans : int
        The plant's ``late_plan`` events with ``expired``.
    rejected_by_link : Counter
        The shim's ``rejected`` events by link.
    rejections : list of dict
        The first :data:`REJECTIONS_KEPT` ``rejected`` events of any node: ``node``, ``key``
        and ``error`` (what ``ncs run`` names).
    problems : list of str
    complete : bool
        False when the file itself is truncated or damaged (set by the file reader).
    """

    label: str
    metadata: dict
    scenario: dict
    reports: dict
    steps: int
    Jp: float | None
    constraint_violations: int
    diverged: bool
    fallback_steps: int
    trigger_times: np.ndarray
    trigger_reasons: Counter
    lambda_first: list | None
    infeasible_solves: int
    horizons: np.ndarray
    solve_times_s: np.ndarray
    links: dict
    event_counts: Counter
    event_kinds: Counter
    expired_plans: int
    rejected_by_link: Counter
    rejections: list = field(default_factory=list)
    problems: list = field(default_factory=list)
    complete: bool = True


class _Ints:
    """Integers packed 4 bytes each, 8 once one does not fit (sequence numbers, steps)."""

    __slots__ = ("a",)

    def __init__(self) -> None:
        self.a = array("i")

    def append(self, v: int) -> None:
        """Append ``v``."""
        try:
            self.a.append(v)
        except OverflowError:
            self.a = array("q", self.a)
            self.a.append(v)

    def extend(self, values: array) -> None:
        """Append packed integers (an ``array`` of either size)."""
        if values.typecode == "q" and self.a.typecode == "i":
            self.a = array("q", self.a)
        self.a.extend(values if values.typecode == self.a.typecode else array(self.a.typecode, values))

    def __len__(self) -> int:
        return len(self.a)

    def np(self) -> np.ndarray:
        """The integers as an array (no copy)."""
        if not len(self.a):
            return np.zeros(0, np.int64)
        return np.frombuffer(self.a, np.int32 if self.a.typecode == "i" else np.int64)


class _Sends:
    """One link's sends, deliveries and drop notices, packed."""

    def __init__(self) -> None:
        self.seq, self.step, self.answers = _Ints(), _Ints(), _Ints()
        self.nbytes = array("i")
        self.code = bytearray()  # uplink: reason code; downlink: 1 optimal | 2 event plan
        self.horizon, self.L, self.nlam = array("i"), array("i"), array("i")
        self.rx_seq, self.rx_delay, self.rx_flags = _Ints(), array("d"), bytearray()  # flags: 1 hop | 2 late
        self.drop_seq = _Ints()


class _Steps(BatchJoin):
    """The telemetry batches in step order, each handed to its :class:`RunCounts` and let go."""

    def __init__(self, owner: "RunCounts") -> None:
        super().__init__()
        self.owner = owner

    def take(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, plan_t: np.ndarray, trigger: list, source: list,
             x_next: np.ndarray) -> None:
        """Count the batch's steps (:meth:`recordings.run_data.BatchJoin.take`)."""
        self.owner._batch(x, u, source, x_next)


class RunCounts(RunMessages):
    """A run's messages reduced to counters as they arrive (see the module's docstring).

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
        As :class:`recordings.run_data.RunMessages` takes them; more can be fed later
        (:meth:`feed`).
    label : str, optional
        Defaults to the run id in the topics.
    """

    def __init__(self, messages: Iterable[tuple] = (), label: str | None = None) -> None:
        super().__init__((), plans="headers", bookkeeping=False)
        self.label = label
        self.steps = _Steps(self)
        self._early: list[tuple[np.ndarray, np.ndarray]] = []  # steps joined before the metadata
        self._sets: tuple | None = None  # (CostSum, X, U) from the scenario
        self._sets_error: Exception | None = None
        self.violations = 0
        self.fallback = 0
        self._tail = np.zeros((0, 0))
        self.x_next: np.ndarray | None = None
        self.sends = {link: _Sends() for link in LINKS}
        self._reason_codes: dict[Any, int] = {}
        self._lams: dict[int, list[float]] = {}
        self.event_counts: Counter = Counter()
        self.event_kinds: Counter = Counter()
        self.expired_plans = 0
        self.rejected_by_link: Counter = Counter()
        self.rejections: list[dict] = []
        self.stopped: dict | None = None
        self.feed(messages)

    # -- a chunk's link messages at once ------------------------------------------------------------
    def add_link_payloads(self, topic: str, payloads: list) -> bool:
        """Sort in the payloads of one link topic at once (a chunk's, in file order).

        As :meth:`recordings.run_data.RunMessages.add_link_payloads` does for the columns
        (:func:`recordings.run_data.decode_group`), into the packed arrays: True when taken,
        False (nothing added) when the caller must add them one at a time.

        Parameters
        ----------
        topic : str
        payloads : list of bytes

        Returns
        -------
        bool
        """
        where = self.link_of(topic)
        msgs = None if where is None else decode_group(where, payloads)
        if msgs is None:
            return False
        head, link = where
        if head == "diag":
            try:
                seq = array("q", [m["data"]["seq"] for m in msgs])
            except OverflowError:
                return False
            self.solve_seq.extend(seq)
            self.solve_s.extend(array("d", [m["data"]["solve_time_s"] for m in msgs]))
            self.count += len(msgs)
            return True
        s = self.sends[link]
        try:
            seq = array("q", [m["seq"] for m in msgs])
            if head == "rx":
                delay = array("d", [m["hop"]["delay_ms"] if m["hop"] else math.nan for m in msgs])
                flags = bytes([(1 | (2 if m["hop"]["late"] else 0)) if m["hop"] else 0 for m in msgs])
                s.rx_seq.extend(seq)
                s.rx_delay.extend(delay)
                s.rx_flags.extend(flags)
            elif link == "uplink":
                step = array("q", [m["t"] for m in msgs])
                nbytes = array("i", [len(p) for p in payloads])
                codes = self._reason_codes
                code = bytes([min(codes.setdefault(r if isinstance(r, str) else str(r), len(codes)), 255)
                              for r in (m.get("reason", "") for m in msgs)])
                s.seq.extend(seq)
                s.step.extend(step)
                s.nbytes.extend(nbytes)
                s.code.extend(code)
            else:
                plans = [m["plan"] for m in msgs]
                step = array("q", [p["t"] for p in plans])
                answers = array("q", [m["answers"] for m in msgs])
                nbytes = array("i", [len(p) for p in payloads])
                horizon = array("i", [p["sample_after"] for p in plans])
                L = array("i", [len(p["inputs"]) for p in plans])
                nlam = array("i", [len(p["lam"]) for p in plans])
                code = bytes([(1 if p["status"] == "optimal" else 0) | (2 if str(p["kind"]) == TRIGGER_EVENT else 0)
                              for p in plans])
                for m in msgs[:LAMBDAS_KEPT] if not self._lams else msgs:
                    self._keep_lam(m["seq"], m["plan"]["lam"])
                s.seq.extend(seq)
                s.step.extend(step)
                s.answers.extend(answers)
                s.nbytes.extend(nbytes)
                s.horizon.extend(horizon)
                s.L.extend(L)
                s.nlam.extend(nlam)
                s.code.extend(code)
        except OverflowError:  # a number beyond what the packed arrays take: one at a time
            return False
        self.count += len(msgs)
        return True

    def _keep_lam(self, seq: int, lam: list) -> None:
        lams = self._lams
        if seq in lams or len(lams) < LAMBDAS_KEPT or seq < max(lams):
            lams[seq] = [float(v) for v in lam]
            if len(lams) > LAMBDAS_KEPT:
                del lams[max(lams)]

    # -- the roles ------------------------------------------------------------------------------
    def on_meta(self, topic: str, msg: dict) -> None:
        """The run metadata: the weights and sets the steps are summed and checked against."""
        super().on_meta(topic, msg)
        scn = msg.get("scenario")
        if self._sets is not None or self._sets_error is not None or not isinstance(scn, dict):
            return
        try:
            mat = lambda k: np.atleast_2d(np.asarray(scn[k], float))  # noqa: E731
            poly = lambda k: Polytope(np.asarray(scn[k]["H"], float), np.asarray(scn[k]["h"], float))  # noqa: E731
            self._sets = (CostSum(mat("Q"), mat("R")), poly("X"), poly("U"))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            self._sets_error = exc
            return
        for x, u in self._early:
            self._steps(x, u)
        self._early = []

    def on_telemetry(self, topic: str, log_ns: int, msg: dict) -> None:
        """One telemetry batch, joined in step order (:class:`recordings.run_data.BatchJoin`)."""
        self.steps.add(msg)

    def _batch(self, x: np.ndarray, u: np.ndarray, source: list, x_next: np.ndarray) -> None:
        self.fallback += sum(1 for s in source if s == "fallback")
        self.x_next = x_next
        self._tail = np.vstack([self._tail, x])[-DIVERGE_STEPS:] if self._tail.size else x[-DIVERGE_STEPS:]
        if self._sets is None:
            self._early.append((x, u))
        else:
            self._steps(x, u)

    def _steps(self, x: np.ndarray, u: np.ndarray) -> None:
        cost, X, U = self._sets
        if x.shape[1] != cost.Q.shape[0] or u.shape[1] != cost.R.shape[0]:
            raise ValueError(f"telemetry of dimensions n={x.shape[1]}, m={u.shape[1]}; the scenario has "
                             f"n={cost.Q.shape[0]}, m={cost.R.shape[0]}")
        cost.add(x, u)
        self.violations += int(np.count_nonzero(~X.contains(x, tol=1e-7) | ~U.contains(u, tol=1e-7)))

    def on_send(self, link: str, seq: int, topic: str, log_ns: int, msg: dict, nbytes: int) -> None:
        """A measurement or a plan as its sender published it."""
        s = self.sends[link]
        s.seq.append(seq)
        s.nbytes.append(nbytes if 0 <= nbytes < _I32[1] else _i32(nbytes))
        if link == "uplink":
            s.step.append(int(msg["t"]))
            reason = msg.get("reason", "")
            code = self._reason_codes.setdefault(reason if isinstance(reason, str) else str(reason),
                                                 len(self._reason_codes))
            s.code.append(code if code < 256 else 255)
            return
        plan = msg["plan"]
        s.step.append(int(plan["t"]))
        s.answers.append(int(msg["answers"]))
        h = plan["sample_after"]
        s.horizon.append(h if type(h) is int and -_I32[1] < h < _I32[1] else _i32(h))
        s.L.append(len(plan["inputs"]))
        lam = plan["lam"]
        s.nlam.append(len(lam))
        s.code.append((1 if plan["status"] == "optimal" else 0) | (2 if str(plan["kind"]) == TRIGGER_EVENT else 0))
        self._keep_lam(seq, lam)

    def on_delivery(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        """The shim's delivery of a message (its copy with the ``hop``)."""
        hop = msg["hop"]
        s = self.sends[link]
        s.rx_seq.append(seq)
        s.rx_delay.append(float(hop["delay_ms"]) if hop else math.nan)
        s.rx_flags.append((1 | (2 if hop["late"] else 0)) if hop else 0)

    def on_drop(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        """The shim's notice that it dropped a message."""
        self.sends[link].drop_seq.append(seq)

    def on_event(self, msg: dict) -> None:
        """A node's event, counted."""
        node, kind = msg.get("node"), msg.get("kind")
        detail = msg.get("detail", {})
        detail = detail if isinstance(detail, dict) else {}
        self.event_counts[(node, kind)] += 1
        self.event_kinds[str(msg.get("kind", "?"))] += 1
        if node == "plant" and kind == "late_plan" and detail.get("expired") == True:  # noqa: E712 (as ==)
            self.expired_plans += 1
        if node == "shim" and kind == "rejected":
            self.rejected_by_link[detail.get("link")] += 1
        if node == "recorder" and kind == "stopped":
            self.stopped = detail  # where and why the run was stopped (the recorder finished the file)
        if kind == "rejected" and len(self.rejections) < REJECTIONS_KEPT:
            self.rejections.append({"node": str(node), "key": str(detail.get("key", "?")),
                                    "error": str(detail.get("error", "?"))[:300]})

    # -- the end --------------------------------------------------------------------------------
    def _link(self, link: str, problems: list[str]) -> tuple[dict, dict]:
        """One link's summary, and the columns (in sequence order) the other joins read.

        A sound recording has each sequence number once and in order, and a delivery or drop
        for each: then the arrays are read as they are, without the index copies a damaged one
        needs (the last send of a seq counts, as in :func:`recordings.run_data.run_data_from_messages`).
        """
        s = self.sends[link]
        tx_seq = s.seq.np()
        rows = _unique_rows(tx_seq)
        seq = _pick(tx_seq, rows)
        rx_seq = s.rx_seq.np()
        rx_rows = _unique_rows(rx_seq)
        rx_u = _pick(rx_seq, rx_rows)
        flags_all = np.frombuffer(s.rx_flags, np.uint8) if len(s.rx_flags) else np.zeros(0, np.uint8)
        if rx_u.size == seq.size and np.array_equal(rx_u, seq):  # each send has its delivery record
            flags = _pick(flags_all, rx_rows)
            delay_of = _pick(_np(s.rx_delay), rx_rows)
            delivered = (flags & 1).astype(bool)
        elif rx_u.size:
            pos = np.searchsorted(rx_u, seq)
            pos_c = np.minimum(pos, rx_u.size - 1)
            has_rx = (pos < rx_u.size) & (rx_u[pos_c] == seq)
            rx_row = pos_c if rx_rows is None else rx_rows[pos_c]
            flags = flags_all[rx_row]
            delay_of = _np(s.rx_delay)[rx_row]
            delivered = has_rx & (flags & 1).astype(bool)
        else:
            flags = np.zeros(seq.size, np.uint8)
            delay_of = np.zeros(seq.size)
            delivered = np.zeros(seq.size, bool)
        late = delivered & ((flags & 2) != 0)
        delays = delay_of[delivered]
        drop_u = np.unique(s.drop_seq.np())
        dropped = ~delivered & np.isin(seq, drop_u) if drop_u.size else np.zeros(seq.size, bool)
        unknown = ~delivered & ~dropped
        nbytes = _pick(np.frombuffer(s.nbytes, np.int32), rows) if len(s.nbytes) else np.zeros(0, np.int32)
        out = {
            "sent": int(seq.size),
            "delivered": int(np.count_nonzero(delivered)),
            "dropped": int(np.count_nonzero(dropped)),
            "unknown": int(np.count_nonzero(unknown)),
            "late": int(np.count_nonzero(late)),
            "delayed": int(np.count_nonzero(delays > 0)),
            "bytes": int(nbytes.sum(dtype=np.int64)),
            "bytes_delivered": int(nbytes[delivered].sum(dtype=np.int64)),
            "mean_delay_ms": float(np.mean(delays)) if delays.size else 0.0,
            "delay_ms": _stats(delays),
        }
        if out["unknown"]:
            problems.append(f"{link}: {out['unknown']} message(s) sent with neither delivery nor drop recorded")
        orphans = np.setdiff1d(np.union1d(rx_u, drop_u), seq) if rx_u.size != seq.size or drop_u.size \
            or not np.array_equal(rx_u, seq) else ()
        if len(orphans):
            problems.append(f"{link}: {len(orphans)} delivery/drop record(s) for messages never recorded as sent")
        cols = {"rows": rows, "seq": seq, "step": _pick(s.step.np(), rows), "delivered": delivered}
        s.rx_seq, s.rx_delay, s.rx_flags, s.drop_seq = _Ints(), array("d"), bytearray(), _Ints()
        return out, cols

    def finish(self) -> RunStats:
        """The run's :class:`RunStats`; what is not intact is listed in its ``problems``.

        Raises
        ------
        ValueError
            When the messages hold no run metadata, mix runs, or hold event plans with no
            design message (as :func:`recordings.run_data.run_data_from_messages` does).
        recordings.run_data.MessageError
            A plan that breaks what :func:`network.messages.plan_from_wire` checks.
        """
        if len(self.runs) > 1:
            raise ValueError(f"the recording mixes runs {self.runs[0]!r} and {self.runs[1]!r}; analyse one run at a time")
        problems = list(self.problems)
        if self.meta is None or not isinstance(self.meta.get("scenario"), dict):
            raise ValueError(
                "the recording has no run metadata (ncs/<run>/meta with the scenario): it cannot be "
                "analysed. Was it written by `ncs run`, and is its beginning intact?")
        meta = {k: v for k, v in self.meta.items() if k not in ("type", "scenario")}
        scenario = self.meta["scenario"]
        n, m = len(scenario["A"]), len(scenario["B"][0])
        expected = int(self.meta.get("steps", scenario.get("steps", 0)))
        T = self.steps.T
        if T and (self.steps.n, self.steps.m) != (n, m):
            raise ValueError(f"telemetry of dimensions n={self.steps.n}, m={self.steps.m}; the scenario has n={n}, m={m}")
        if expected and T == 0:
            problems.append(f"no plant telemetry is intact (0 of {expected} steps): the recording is "
                            "truncated or damaged before its first batch; nothing per step to analyse")
        elif expected and T < expected and self.stopped is not None:
            problems.append(f"the run was stopped at step {T} of {expected} "
                            f"({self.stopped.get('reason', 'no reason given')}); analysed the steps it ran")
        elif expected and T < expected:
            problems.append(
                f"plant telemetry is intact for steps 0..{T - 1} of {expected} ({expected - T} missing:"
                " the recording is truncated or damaged); analysed the intact prefix")
        ignored = sum(1 for t0 in self.steps.waiting if t0 > T)
        if ignored:
            problems.append(f"{ignored} telemetry batch(es) after the first gap (step {T}) were ignored")
        up_sum, up = self._link("uplink", problems)
        down_sum, down = self._link("downlink", problems)
        # trigger instants: delivered measurements within the intact prefix, in sequence order
        trig = np.flatnonzero(up["delivered"] & (up["step"] >= 0) & (up["step"] < T))
        codes = np.frombuffer(self.sends["uplink"].code, np.uint8)[trig if up["rows"] is None else up["rows"][trig]]
        names = {c: r for r, c in self._reason_codes.items()}
        reasons = Counter({names[int(c)]: int(k) for c, k in zip(*np.unique(codes, return_counts=True))})
        # plans: every downlink send whose answered measurement is within the prefix
        d = self.sends["downlink"]
        prow = down["rows"]
        p_seq, p_t = down["seq"], down["step"]
        p_answers = _pick(d.answers.np(), prow)
        at = np.searchsorted(up["seq"], p_answers)
        at_c = np.minimum(at, max(up["seq"].size - 1, 0))
        known = (at < up["seq"].size) & (up["seq"][at_c] == p_answers) if up["seq"].size else np.zeros(p_seq.size, bool)
        answered_step = np.where(known, up["step"][at_c] if up["seq"].size else 0, p_t)
        keep = answered_step < T
        del at, at_c, known, answered_step
        kept = np.flatnonzero(keep) if prow is None else prow[keep]
        code = np.frombuffer(d.code, np.uint8)[kept] if kept.size else np.zeros(0, np.uint8)
        horizon = np.frombuffer(d.horizon, np.int32)[kept] if kept.size else np.zeros(0, np.int32)
        L = np.frombuffer(d.L, np.int32)[kept] if kept.size else np.zeros(0, np.int32)
        nlam = np.frombuffer(d.nlam, np.int32)[kept] if kept.size else np.zeros(0, np.int32)
        try:
            tables = None if self.design is None else tables_from_design(self.design, n)
        except MessageError as exc:
            raise ValueError(f"the recording's design message does not load: {exc}") from None
        event = (code & 2).astype(bool)
        if tables is None and event.any():
            raise ValueError("the recording holds event plans but no design message (ncs/<run>/controller/design, "
                             "the trigger tables their sets are rebuilt from): re-record it with this ncs")
        check_plan_headers(tables, horizon, L, nlam, event)
        kept_seq = p_seq[keep]
        solve_seq = _np(self.solve_seq)
        srows = _unique_rows(solve_seq)
        solve_u, solve_v = _pick(solve_seq, srows), _pick(_np(self.solve_s), srows)
        if solve_u.size == kept_seq.size and np.array_equal(solve_u, kept_seq):  # a solve time for each plan
            st = solve_v
        else:
            sp = np.searchsorted(solve_u, kept_seq)
            sp_c = np.minimum(sp, max(solve_u.size - 1, 0))
            has_st = (sp < solve_u.size) & (solve_u[sp_c] == kept_seq) if solve_u.size else np.zeros(kept_seq.size, bool)
            st = np.where(has_st, solve_v[sp_c] if solve_u.size else math.nan, math.nan)
            del sp, sp_c, has_st
        del solve_seq, srows, solve_u
        beyond = int(np.count_nonzero(up["step"] >= T)) + int(np.count_nonzero(~keep))
        if beyond:
            problems.append(f"{beyond} measurement(s) and plan(s) after the intact prefix were left out")
        answered = p_answers if _unique_rows(p_answers) is None else np.unique(p_answers)
        delivered_seq = up["seq"][up["delivered"]]
        unanswered = delivered_seq[:0] if answered.size == delivered_seq.size and np.array_equal(answered, delivered_seq) \
            else delivered_seq[~np.isin(delivered_seq, answered)]
        del answered, delivered_seq
        if unanswered.size:
            problems.append(f"{unanswered.size} delivered measurement(s) have no plan in the recording "
                            f"(first: uplink seq {int(unanswered[0])})")
        if kept.size and np.all(np.isnan(st)):
            problems.append("no solve times in the recording (controller diagnostics missing)")
        elif np.any(np.isnan(st)):
            problems.append(f"solve times missing for {int(np.count_nonzero(np.isnan(st)))} plan(s)")
        if self.foreign:
            problems.append(f"{self.foreign} message(s) on topics outside ncs/<run>/ were ignored")
        run = self.runs[0] if self.runs else str(self.meta.get("run_id", "run"))
        meta.setdefault("run_id", run)
        meta["scenario"] = scenario.get("name")
        meta["controller"] = scenario.get("controller")
        meta["source"] = "mcap"
        jp = viol = div = None
        if T:
            if self._sets is None:
                raise self._sets_error if self._sets_error is not None else ValueError("the scenario has no Q, R, X, U")
            cost, X, _U = self._sets
            jp = float(np.float64(cost.total()) / T)
            viol = self.violations
            x_end = self._tail if self.x_next is None else np.vstack([self._tail.reshape(-1, n), self.x_next.reshape(1, n)])
            div = diverged(x_end, X)
        first = int(kept_seq[0]) if kept_seq.size else None
        return RunStats(
            label=self.label or run, metadata=meta, scenario=scenario,
            reports={node: data for node, (_topic, data) in self.reports.items()},
            steps=T, Jp=jp, constraint_violations=viol, diverged=div, fallback_steps=self.fallback,
            trigger_times=up["step"][trig], trigger_reasons=reasons,
            lambda_first=(self._lams.get(first) or None) if first is not None else None,
            infeasible_solves=int(np.count_nonzero((code & 1) == 0)), horizons=horizon,
            solve_times_s=st[np.isfinite(st)],
            links={"uplink": up_sum, "downlink": down_sum}, event_counts=self.event_counts,
            event_kinds=self.event_kinds, expired_plans=self.expired_plans,
            rejected_by_link=self.rejected_by_link, rejections=self.rejections, problems=problems)

def _unique_rows(seq: np.ndarray) -> np.ndarray | None:
    """:func:`recordings.run_data._last_rows` of ``seq``, or None when those rows are all of
    them in order (each seq once, ascending: a sound recording)."""
    if seq.size <= 1 or bool(np.all(seq[1:] > seq[:-1])):
        return None
    return _last_rows(seq)


def _pick(a: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
    return a if rows is None else a[rows]


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, float)
    if v.size == 0:
        return {"mean": None, "median": None, "p99": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def run_counts(messages: Iterable[tuple], *, label: str | None = None) -> RunStats:
    """:class:`RunStats` of a recording's ``(topic, log_time_ns, message[, nbytes])`` stream.

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
    label : str, optional
        Defaults to the run id in the topics.

    Returns
    -------
    RunStats
    """
    return RunCounts(messages, label=label).finish()
