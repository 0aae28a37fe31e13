"""``ncs verify``'s check of the plant's side of the trigger rule: when the sensor sent.

The plant loop (:class:`plant.loop.PlantLoop`, the same object the plant node drives) is
re-driven on the recorded states, with each recorded measurement's recorded fate (the plan
delivered at its recorded virtual time, or the drop notice). At every step the loop says
whether a measurement is due and why (initial, threshold, exhausted, scheduled, relative,
recovery);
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
from recordings.run_data import RunMessages


def _fates(rec: RunMessages) -> dict[int, tuple[str, Any]]:
    """For each uplink seq: ("drop", drop message) or ("plan", delivered plan message)."""
    out: dict[int, tuple[str, Any]] = {}
    for _seq, (_topic, _ns, drop) in rec.drops["uplink"].items():
        out[int(drop["seq"])] = ("drop", drop)
    for _seq, (_topic, _ns, drop) in rec.drops["downlink"].items():
        out.setdefault(int(drop["answers"]), ("drop", drop))
    for _seq, (_topic, _ns, msg) in rec.rx["downlink"].items():
        out.setdefault(int(msg["answers"]), ("plan", msg))
    return out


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


def check_trigger_instants(rec: RunMessages, scn: Scenario, network: dict, tel: dict,
                           divergence: Any) -> Any:
    """The first step at which the recorded measurements are not what the trigger rule sends.

    Parameters
    ----------
    rec : RunMessages
        The recording's messages.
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
    T, x = tel["T"], tel["x"]
    if T == 0 or (rec.meta or {}).get("mode") == "realtime":
        return None
    net = NetworkSettings.from_mapping(network)
    loop = PlantLoop(scn.m, fallback=net.fallback, lead=net.compensate_steps,
                     resend_timeout_steps=net.resend_timeout_steps(scn.sampling_period_s))
    try:
        tables = tables_from_design(rec.design, scn.n) if rec.design is not None else None
    except MessageError:
        return None  # the controller check names a damaged design message
    sent: dict[int, list[tuple[int, str, dict]]] = {}
    for seq, (topic, _ns, meas) in sorted(rec.tx["uplink"].items()):
        sent.setdefault(int(meas["t"]), []).append((int(seq), topic, meas))
    fates = _fates(rec)
    topic = next(iter(rec.tx["uplink"].values()))[0] if rec.tx["uplink"] else "tx/uplink/measurement"
    for t in range(T):
        loop.begin_step(t)
        expected = loop.measure(t, x[t])
        recorded = sent.get(t, [])
        k = 0
        while expected is not None:
            if k >= len(recorded):
                return divergence(t, topic, f"t={t}.reason", None, expected.reason,
                                  f"missing measurement: rule {expected.reason!r} fires at step {t}; "
                                  + _where(loop, t, x[t]))
            seq, mtopic, meas = recorded[k]
            if meas["reason"] != expected.reason or seq != expected.seq:
                field = f"seq={seq}.reason" if seq == expected.seq else f"t={t}.seq"
                got, want = (meas["reason"], expected.reason) if seq == expected.seq else (seq, expected.seq)
                return divergence(t, mtopic, field, got, want,
                                  f"the trigger rule gives {expected.reason!r} (seq {expected.seq}) at step {t}; "
                                  + _where(loop, t, x[t]))
            fate = fates.get(seq)
            if fate is None:
                return None  # the recording ends before this measurement's answer
            if fate[0] == "drop":
                loop.deliver_drop(t, seq, fate[1]["link"], int(fate[1]["seq"]))
            else:
                msg = fate[1]
                try:
                    plan = plan_from_wire(msg["plan"], scn.n, scn.m, tables)
                except MessageError:
                    return None  # named by the controller check
                loop.deliver_plan(t, seq, plan, float(msg["hop"]["vt_delivered"]))
            k += 1
            expected = loop.measure_again(t, x[t])
        if k < len(recorded):
            seq, mtopic, meas = recorded[k]
            rule = meas["reason"]
            why = ("its deviation is inside the trigger set" if rule == REASON_THRESHOLD
                   else "the relative rule does not fire" if rule == REASON_RELATIVE
                   else "no rule asks for a measurement")
            return divergence(t, mtopic, f"seq={seq}.reason", rule, None,
                              f"measurement sent without reason at step {t} ({why}); " + _where(loop, t, x[t]))
        loop.actuate(t)
        loop.take_events()
    return None
