"""``ncs verify``'s check of the plant's side of the trigger rule: when the sensor sent.

The plant loop (:class:`plant.loop.PlantLoop`, the same object the plant node drives) is
re-driven on the recorded states, with each recorded measurement's recorded fate (the plan
delivered at its recorded virtual time, or the drop notice). At every step the loop says
whether a measurement is due and why (initial, threshold, relative, exhausted, scheduled, recovery);
that must be exactly what the recording holds. A measurement sent although no rule asked
for it, a missing one, or one sent for another reason is a divergence, named with the step,
the rule, the state and the trigger set (the plan and its step). Pure: no I/O.

Recordings in real time (``--realtime``) are not checked: there the plant acts on the wall
clock, so when a plan took force is not a function of the recording's virtual times.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controller.plan import RELATIVE_NORMS
from controller.scenario import Scenario
from controller.settings import NetworkSettings
from network.messages import MessageError, plan_from_wire, tables_from_design
from plant.loop import PlantLoop
from plant.plan_buffer import REASON_RELATIVE, REASON_THRESHOLD


def _where(loop: PlantLoop, t: int, x: np.ndarray) -> str:
    """The trigger set in force at step ``t``, and whether the state is inside it."""
    plan = loop.buffer.plan
    if plan is None:
        return f"no plan in force; x = {np.round(x, 6).tolist()}"
    i = t - plan.t
    where = f"plan of step {plan.t} ({plan.kind}, H = {plan.horizon}), plan step {i}; x = {np.round(x, 6).tolist()}"
    if plan.kind == "event" and 1 <= i < plan.horizon:
        inside = plan.deviation_inside(i, x - plan.nominal[i])
        where += f", deviation {'inside' if inside else 'outside'} its trigger set T_{i}"
    rule = plan.relative
    if rule is not None and 1 <= i < plan.horizon:
        ord_ = RELATIVE_NORMS[rule.norm]
        gap = float(np.linalg.norm(x - rule.ref, ord=ord_))
        where += (f", relative rule ||x - x(t_k)|| = {gap:.6g} {'>' if rule.fires(x) else '<='} "
                  f"sigma ||x|| = {rule.sigma * float(np.linalg.norm(x, ord=ord_)):.6g}")
    return where


class TriggerCheck:
    """The trigger check fed one message at a time (``ncs verify`` reads the file once).

    The plant loop is re-driven step by step as soon as a step's state is in the telemetry and
    the fate of every measurement sent at that step (the plan delivered, or the drop notice)
    has been read; what it waits for is the few messages in flight, never the whole run.

    Parameters
    ----------
    scn : Scenario
        The recorded scenario.
    network : dict
        The recorded ``[network]`` table (the run's, flags included).
    mode : str or None
        The recording's ``mode``: a ``"realtime"`` recording is not checked.
    divergence : callable
        ``divergence(time, topic, field, recorded, replayed, detail)`` makes the result.
    """

    def __init__(self, scn: Scenario, network: dict, mode: str | None, divergence: Any) -> None:
        self.scn, self.divergence = scn, divergence
        net = NetworkSettings.from_mapping(network)
        self.loop = PlantLoop(scn.m, fallback=net.fallback, lead=net.compensate_steps,
                              resend_timeout_steps=net.resend_timeout_steps(scn.sampling_period_s))
        self.done = mode == "realtime"  # nothing (more) to check
        self.result: Any = None
        self.tables: Any = None
        self.sent: dict[int, list[tuple[int, str, dict]]] = {}  # step -> measurements sent then
        self.up_drop: dict[int, dict] = {}  # uplink seq -> its drop notice
        self.down_drop: dict[int, dict] = {}  # uplink seq answered -> the plan's drop notice
        self.plan: dict[int, dict] = {}  # uplink seq answered -> the delivered plan message
        self.topic: str | None = None
        self.t = 0

    def design(self, msg: dict) -> None:
        """The design message (the trigger tables the plans' sets are rebuilt from)."""
        try:
            self.tables = tables_from_design(msg, self.scn.n)
        except MessageError:
            self.done = True  # the controller check names a damaged design message

    def measurement(self, seq: int, topic: str, meas: dict) -> None:
        """A measurement sent (``tx/uplink``)."""
        if self.done:
            return
        if self.topic is None:
            self.topic = topic
        self.sent.setdefault(int(meas["t"]), []).append((int(seq), topic, {"reason": meas["reason"]}))

    def drop(self, msg: dict) -> None:
        """A drop notice of the shim (either link)."""
        if self.done:
            return
        if msg["link"] == "uplink":
            self.up_drop[int(msg["seq"])] = msg
        else:
            self.down_drop.setdefault(int(msg["answers"]), msg)

    def delivered_plan(self, msg: dict) -> None:
        """A plan the shim delivered (``rx/downlink``)."""
        if not self.done:
            self.plan.setdefault(int(msg["answers"]), {"plan": msg["plan"], "hop": msg["hop"]})

    def _fate(self, seq: int) -> tuple[str, Any] | None:
        if seq in self.up_drop:
            return ("drop", self.up_drop[seq])
        if seq in self.down_drop:
            return ("drop", self.down_drop[seq])
        if seq in self.plan:
            return ("plan", self.plan[seq])
        return None

    def advance(self, x: np.ndarray, known: int, final: bool = False) -> None:
        """Re-drive the loop over the steps before ``known`` whose measurements' fates are known
        (all of them when ``final``: the recording has nothing more)."""
        while not self.done and self.t < known:
            t = self.t
            recorded = sorted(self.sent.get(t, []))
            if not final and any(self._fate(seq) is None for seq, _tp, _m in recorded):
                return  # an answer still in flight
            self.result = self._step(t, x[t], recorded)
            if self.result is not None or self.done:
                self.done = True
                return
            for seq, _tp, _m in self.sent.pop(t, []):
                for table in (self.up_drop, self.down_drop, self.plan):
                    table.pop(seq, None)
            self.t += 1

    def _step(self, t: int, xt: np.ndarray, recorded: list) -> Any:
        loop, scn, divergence, topic = self.loop, self.scn, self.divergence, self.topic or "tx/uplink/measurement"
        loop.begin_step(t)
        expected = loop.measure(t, xt)
        k = 0
        while expected is not None:
            if k >= len(recorded):
                return divergence(t, topic, f"t={t}.reason", None, expected.reason,
                                  f"missing measurement: rule {expected.reason!r} fires at step {t}; "
                                  + _where(loop, t, xt))
            seq, mtopic, meas = recorded[k]
            if meas["reason"] != expected.reason or seq != expected.seq:
                field = f"seq={seq}.reason" if seq == expected.seq else f"t={t}.seq"
                got, want = (meas["reason"], expected.reason) if seq == expected.seq else (seq, expected.seq)
                return divergence(t, mtopic, field, got, want,
                                  f"the trigger rule gives {expected.reason!r} (seq {expected.seq}) at step {t}; "
                                  + _where(loop, t, xt))
            fate = self._fate(seq)
            if fate is None:
                self.done = True
                return None  # the recording ends before this measurement's answer
            if fate[0] == "drop":
                loop.deliver_drop(t, seq, fate[1]["link"], int(fate[1]["seq"]))
            else:
                msg = fate[1]
                try:
                    plan = plan_from_wire(msg["plan"], scn.n, scn.m, self.tables)
                except MessageError:
                    self.done = True
                    return None  # named by the controller check
                loop.deliver_plan(t, seq, plan, float(msg["hop"]["vt_delivered"]))
            k += 1
            expected = loop.measure_again(t, xt)
        if k < len(recorded):
            seq, mtopic, meas = recorded[k]
            rule = meas["reason"]
            why = ("its deviation is inside the trigger set" if rule == REASON_THRESHOLD
                   else "the relative rule does not fire" if rule == REASON_RELATIVE
                   else "no rule asks for a measurement")
            return divergence(t, mtopic, f"seq={seq}.reason", rule, None,
                              f"measurement sent without reason at step {t} ({why}); " + _where(loop, t, xt))
        loop.actuate(t)
        loop.take_events()
        return None


def check_trigger_instants(messages: Any, scn: Scenario, network: dict, tel: dict, divergence: Any) -> Any:
    """The first step at which the recorded measurements are not what the trigger rule sends.

    Parameters
    ----------
    messages : iterable of (str, int, dict)
        The recording's messages (``(topic, log_time_ns, message)``, any order).
    scn : Scenario
        The recorded scenario.
    network : dict
        The recorded ``[network]`` table (the run's, flags included).
    tel : dict
        The recorded telemetry (``x`` of shape (T+1, n), ``T``).
    divergence : callable
        ``divergence(time, topic, field, recorded, replayed, detail)`` makes the result.

    Returns
    -------
    object or None
        What ``divergence`` made for the first disagreement, or None.
    """
    items = list(messages)
    meta = next((m for _t, _n, m, *_ in items if isinstance(m, dict) and m.get("type") == "meta"), {})
    check = TriggerCheck(scn, network, meta.get("mode"), divergence)
    for topic, _ns, msg, *_ in items:
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind == "design":
            check.design(msg)
    for topic, _ns, msg, *_ in items:
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind == "measurement" and "/tx/uplink/" in topic:
            check.measurement(int(msg["seq"]), topic, msg)
        elif kind == "drop":
            check.drop(msg)
        elif kind == "plan_rx":
            check.delivered_plan(msg)
    if tel["T"]:
        check.advance(tel["x"], tel["T"], final=True)
    return check.result
