"""The in-process engine: one configuration in virtual time, in one process, without Zenoh.

:func:`run_in_process` runs what ``ncs run`` runs, the same pure pieces wired in one loop
instead of over four processes:

* the plant's side is :class:`plant.loop.PlantLoop` with the plant model and disturbance of
  :mod:`plant.simulation` (as :func:`network.nodes.plant.run_plant` drives them);
* the controller is built by ``controller_factory`` (default
  :func:`controller.registry.build_controller`), checked and wrapped for delay compensation
  as the controller node does (:func:`controller.guard.protected`);
* the network is the shim's seeded links (:func:`network.shim.links_from_network`), each
  message judged by :meth:`network.shim.Link.judge` with its sequence number, virtual send
  time and size on the wire;
* every message is built with :mod:`network.messages`, on the keys of :mod:`network.keys`,
  and encoded, so sizes and bytes are those the real nodes put on the wire.

In virtual time the real run is a deterministic function of (scenario, seed, steps): the
plant waits after each measurement until its answer's fate is known, the shim forwards at
once stamped with the delivery time its models draw, the controller answers at once. That
chain is what this module executes, in the same order; what the four processes add is only
waiting. So the messages returned are those the recorder would write, in its order (see
:func:`run_in_process`), with the wall-clock diagnostics (``/diag`` topics) as the only
content that differs.

Pure: no zenoh, no MCAP, no files. :mod:`recordings.virtual_run` turns the messages into the
summary of ``ncs run --json`` and, if asked, into an MCAP recording.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from controller.delay import compensation_of
from controller.guard import controller_class, guard_of, protected
from controller.errors import InputError
from controller.protocols import check_controller
from controller.registry import build_controller
from controller.scenario import Scenario
from network import messages as wire
from network.keys import Keys, check_run_id
from network.shim import links_from_network
from plant.loop import PlantLoop
from plant.simulation import disturbance_sequence, make_plant

# The plant node's telemetry batch (network.nodes.runtime.TELEMETRY_BATCH; a test holds them equal).
TELEMETRY_BATCH = 100


def log_time_ns(vt_steps: float, sampling_period_s: float) -> int:
    """Virtual time in steps -> the recording's log time in ns (as ``recordings.mcap_io.vt_to_ns``).

    Parameters
    ----------
    vt_steps : float
    sampling_period_s : float

    Returns
    -------
    int
    """
    return int(round(float(vt_steps) * float(sampling_period_s) * 1e9))


def message_vt(msg: dict) -> float:
    """The virtual time the recorder logs a message at: delivery time on rx hops, else send time.

    Parameters
    ----------
    msg : dict

    Returns
    -------
    float
    """
    kind = msg.get("type")
    if kind in ("measurement_rx", "plan_rx"):
        return float(msg["hop"]["vt_delivered"])
    if kind == "telemetry":
        return float(msg["t1"])
    return float(msg.get("vt", 0.0))


@dataclass
class VirtualRun:
    """The messages of one in-process run, as the recorder would log them.

    Parameters
    ----------
    messages : list of (str, int, dict, int)
        ``(topic, log_time_ns, message, nbytes)`` in the order the recorder writes them
        (:func:`run_in_process`); ``nbytes`` is the payload's size as recorded.
    metadata : dict
        The run metadata the recorder stores in the MCAP ``ncs`` record (the meta message's
        fields, without ``type``).
    payloads : list of bytes
        The encoded payload of each message, aligned with ``messages`` (what a recording holds).
    """

    messages: list[tuple[str, int, dict, int]]
    metadata: dict = field(default_factory=dict)
    payloads: list[bytes] = field(default_factory=list, repr=False)


class _Recorder:
    """The recorder's write order: buffered, flushed up to each telemetry batch's end.

    The recorder node writes, at each telemetry batch ``[t0, t1)`` once every hop of the
    transmissions before it is in, the messages logged before ``t1``, sorted by (log time,
    topic, payload); what is left (and what arrives after, the controller's and the shim's
    final reports) is written sorted at the end. Here every message arrives in causal order,
    so each batch is complete when its telemetry arrives.
    """

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.pending: list[tuple[int, str, bytes, dict]] = []
        self.out: list[tuple[int, str, bytes, dict]] = []

    def add(self, topic: str, msg: dict, payload: bytes | None = None) -> bytes:
        data = wire.encode(msg) if payload is None else payload
        self.pending.append((log_time_ns(message_vt(msg), self.dt), topic, data, msg))
        return data

    def flush_before(self, limit_ns: int | None) -> None:
        if limit_ns is None:
            ready, self.pending = self.pending, []
        else:
            ready = [p for p in self.pending if p[0] < limit_ns]
            self.pending = [p for p in self.pending if p[0] >= limit_ns]
        ready.sort(key=lambda p: (p[0], p[1], p[2]))
        self.out.extend(ready)


def _meta(scn: Scenario, run_id: str, seed: int, steps: int) -> dict:
    d = scn.to_dict()
    return {"type": "meta", "run_id": run_id, "scenario": d, "seed": int(seed), "steps": int(steps),
            "network": d["network"], "mode": "virtual", "versions": {"engine": "in-process"},
            "git_commit": None}


def run_in_process(scn: Scenario, seed: int, steps: int, *, run_id: str | None = None,
                   controller_factory: Callable[[Scenario], Any] | None = None) -> VirtualRun:
    """Run one configuration in virtual time in this process: the messages ``ncs run`` records.

    The steps are those of the plant node in virtual time (:func:`network.nodes.plant.run_plant`):
    at each step the loop's trigger test; each measurement goes through the uplink's
    verdict (dropped: the drop notice reaches the plant; delivered: the controller answers,
    and the plan goes through the downlink's verdict), and the plant takes the answer's fate
    before it actuates; telemetry every 100 steps; the nodes' reports at the end.

    Parameters
    ----------
    scn : Scenario
        With the network table to run (``scn.net``).
    seed : int
        Seed of the disturbance and of the network models.
    steps : int
        Number of steps (>= 1).
    run_id : str, optional
        The key space ``ncs/<run_id>/``; default ``<scenario name>-s<seed>``, as ``ncs run``.
    controller_factory : callable, optional
        ``Scenario -> Controller`` (the plain controller; compensation is wrapped around it
        here); default :func:`controller.registry.build_controller`.

    Returns
    -------
    VirtualRun
        The messages in the recorder's write order: sorted by (log time, topic, payload)
        within each telemetry batch, the controller's and the shim's final reports (which
        reach the recorder after the plant's last telemetry) in the last.

    Raises
    ------
    InputError
        ``steps`` below 1, a bad run id, or a factory that does not build a controller.
    ScenarioError
        Compensation asked of a nonlinear plant.
    """
    steps = int(steps)
    if steps < 1:
        raise InputError(f"steps: must be >= 1, got {steps}")
    try:
        run_id = check_run_id(run_id or f"{scn.name}-s{seed}")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    keys = Keys(run_id)
    m, dt = scn.m, scn.sampling_period_s
    rec = _Recorder(dt)
    meta = _meta(scn, run_id, seed, steps)
    rec.add(keys.meta, meta)

    # -- the controller node's set-up
    factory = build_controller if controller_factory is None else controller_factory
    origin = getattr(factory, "__name__", "controller factory") if controller_factory else scn.controller
    ctrl = protected(scn, check_controller(factory(scn), origin))  # guarded, as the controller node
    guard = guard_of(ctrl)
    tables = ctrl.trigger_tables()
    c_seq = solves = infeasible = 0
    lam_first = None
    c_last_vt = 0.0
    design_sent = False

    # -- the shim node's set-up
    links = links_from_network(scn.net, seed, dt)
    s_last_vt = 0.0

    # -- the plant node's set-up
    fallback = scn.net.fallback
    timeout_steps = scn.net.resend_timeout_steps(dt)
    loop = PlantLoop(m, fallback=fallback, lead=compensation_of(scn), resend_timeout_steps=timeout_steps)
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = plant.reset()
    counts = loop.counts
    rows: dict[str, list] = {k: [] for k in ("x", "u", "w", "trigger", "source", "plan_t")}
    t0 = 0
    wall0 = time.monotonic()
    ev_topic = keys.event("plant")

    def publish_events() -> None:
        for ev in loop.take_events():
            rec.add(ev_topic, wire.event("plant", ev.t, ev.kind, **ev.detail))

    def publish_telemetry(t1: int, x_next: np.ndarray) -> None:
        nonlocal t0, rows
        msg = {"type": "telemetry", "t0": t0, "t1": t1, "x": rows["x"], "x_next": x_next.tolist(),
               "u": rows["u"], "w": rows["w"], "trigger": rows["trigger"], "source": rows["source"],
               "plan_t": rows["plan_t"], "meas_sent": counts["meas_sent"], "answers": counts["answers"]}
        rec.add(keys.telemetry, msg)
        rec.flush_before(log_time_ns(t1, dt))
        t0 = t1
        rows = {k: [] for k in rows}

    def drop(link: str, msg: dict, answers: int, model: str) -> dict:
        notice = {"type": "drop", "link": link, "seq": msg["seq"], "answers": answers, "vt": float(msg["vt"]),
                  "model": model}
        rec.add(keys.drop_uplink if link == "uplink" else keys.drop_downlink, notice)
        return notice

    def transmit(t: int, meas_msg: dict) -> None:
        """One measurement's round trip: uplink verdict, controller, downlink verdict, plant."""
        nonlocal c_seq, solves, infeasible, lam_first, c_last_vt, design_sent, s_last_vt
        payload = rec.add(keys.tx_uplink, meas_msg)
        s_last_vt = float(meas_msg["vt"])
        v = links["uplink"].judge(meas_msg["seq"], meas_msg["vt"], len(payload))
        if not v.delivered:
            notice = drop("uplink", meas_msg, meas_msg["seq"], v.drop_model)
            loop.deliver_drop(t, notice["answers"], "uplink", notice["seq"], key=keys.drop_uplink)
            return
        rx = wire.forwarded(meas_msg, v.delay_ms, v.vt_delivered, v.late)
        rec.add(keys.rx_uplink, rx, wire.forwarded_bytes(payload, meas_msg, v.delay_ms, v.vt_delivered, v.late))
        # the controller node
        vt = float(v.vt_delivered)
        c_last_vt = vt
        decision = ctrl.step(int(meas_msg["t"]), np.array(meas_msg["x"], dtype=float),
                             np.array(meas_msg["u_ahead"], dtype=float).reshape(-1, m))
        for ev in guard.take_events():
            rec.add(keys.event("controller"), wire.event("controller", vt, "fallback_plan", **ev))
        plan = decision.plan
        if not design_sent:
            rec.add(keys.design, wire.design_message("controller", tables, vt))
            design_sent = True
        plan_msg = wire.plan_message(c_seq, meas_msg["seq"], vt, plan)
        plan_payload = rec.add(keys.tx_downlink, plan_msg)
        rec.add(keys.diag("controller"), wire.diag("controller", vt, {
            "t": int(meas_msg["t"]), "seq": c_seq, "answers": meas_msg["seq"],
            "solve_time_s": float(decision.solve_time_s), "wall_ns": time.time_ns()}))
        c_seq += 1
        solves += 1
        infeasible += int(plan.status != "optimal")
        if lam_first is None:
            lam_first = [float(x_) for x_ in plan.lam]
        # the shim, downlink
        s_last_vt = vt
        v = links["downlink"].judge(plan_msg["seq"], plan_msg["vt"], len(plan_payload))
        if not v.delivered:
            notice = drop("downlink", plan_msg, plan_msg["answers"], v.drop_model)
            loop.deliver_drop(t, notice["answers"], "downlink", notice["seq"], key=keys.drop_downlink)
            return
        rx = wire.forwarded(plan_msg, v.delay_ms, v.vt_delivered, v.late)
        rec.add(keys.rx_downlink, rx,
                wire.forwarded_bytes(plan_payload, plan_msg, v.delay_ms, v.vt_delivered, v.late))
        # the plant: the plan as it arrives (its floats survive the wire exactly, network.messages)
        loop.deliver_plan(t, plan_msg["answers"], plan, v.vt_delivered, key=keys.rx_downlink)

    for t in range(steps):
        loop.begin_step(t)
        publish_events()
        meas = loop.measure(t, x)
        reason = None if meas is None else meas.reason
        while meas is not None:
            reason = meas.reason
            publish_events()
            transmit(t, wire.measurement(meas.seq, t, float(t), meas.x, meas.reason, meas.resend, meas.u_ahead))
            publish_events()
            meas = loop.measure_again(t, x)
        act = loop.actuate(t)
        publish_events()
        for k, val in (("x", x.tolist()), ("u", act.u.tolist()), ("w", w[t].tolist()), ("trigger", reason),
                       ("source", act.source), ("plan_t", act.plan_t)):
            rows[k].append(val)
        x = plant.step(act.u, w[t])
        if t + 1 - t0 >= TELEMETRY_BATCH:
            publish_telemetry(t + 1, x)
    t_end = t0 + len(rows["x"])
    if rows["x"]:
        publish_telemetry(t_end, x)
    report = {"steps": t_end, "planned_steps": steps, "x_final": x.tolist(), "fallback": fallback,
              "resend_timeout_steps": timeout_steps, "aborted": None, **counts}
    rec.add(keys.diag("plant"), wire.diag("plant", float(t_end), {
        "wall_s": time.monotonic() - wall0, "steps": t_end, "engine": "in-process"}))
    rec.add(keys.report("plant"), wire.report("plant", float(t_end), report))
    # the launcher stops the controller and the shim after the plant's report: theirs come last
    rec.add(keys.report("controller"), wire.report("controller", c_last_vt, {
        "solves": solves, "plans_sent": c_seq, "rejected": 0, "infeasible_solves": infeasible,
        "fallback_plans": guard.fallbacks, "lambda_first": lam_first, "controller_class": controller_class(ctrl),
        "terminal_reading": ctrl.terminal_reading}))
    rec.add(keys.report("shim"), wire.report("shim", s_last_vt, {
        "links": {k: v.counters.as_dict() for k, v in links.items()},
        "models": {k: {"delay": repr(v.delay), "loss": v.loss.kind} for k, v in links.items()}}))
    rec.flush_before(None)
    metadata = {k: v for k, v in meta.items() if k != "type"}
    return VirtualRun(messages=[(topic, t_ns, msg, len(data)) for t_ns, topic, data, msg in rec.out],
                      metadata=metadata, payloads=[data for _, _, data, _ in rec.out])
