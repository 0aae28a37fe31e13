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

The decoder is split by concern, and every name stays importable from here:
:mod:`recordings.run_messages` (the messages sorted by role, :class:`RunMessages`),
:mod:`recordings.run_columns` (a link's messages and the plans as columns),
:mod:`recordings.run_telemetry` (the plant's telemetry joined in step order) and
:mod:`recordings.trajectory_messages` (the messages of a simulated run); this module builds
:class:`RunData` from them.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from controller.plan import Plan, TRIGGER_EVENT
from controller.polytope import Polytope
from network.messages import MessageError, tables_from_design
# The names the other modules import from here (the decoder before it was split by concern):
# recordings.mcap_io, run_counts, verify, analysis, replay_rerun, the CLI and the tests.
from recordings.run_columns import (  # noqa: F401
    LINKS,
    LinkMessage,
    LinkTable,
    PlanHeader,
    PlanSeries,
    STATUS_DELIVERED,
    STATUS_DROPPED,
    STATUS_UNKNOWN,
    _every_row,
    _last_rows,
    _np,
    _rows_of,
    check_plan_headers,
    is_event_plan,
)
from recordings.run_telemetry import BatchJoin, Telemetry, TelemetryJoin, telemetry_from_batches  # noqa: F401
from recordings.run_messages import (  # noqa: F401
    LINK_DECODERS,
    RunMessages,
    SeqSet,
    _Hops,
    _Plans,
    decode_group,
    topic_parts,
    wire_size,
)
from recordings.trajectory_messages import messages_from_trajectory  # noqa: F401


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


def run_data_from_trajectory(scenario: Any, traj: Any, seed: int, *, label: str | None = None) -> RunData:
    """What a run over a perfect network records, from :func:`plant.simulation.simulate`."""
    return run_data_from_messages(messages_from_trajectory(scenario, traj, seed), label=label or scenario.name)
