"""The plant node: the plant model, its disturbance, the sensor trigger and the actuator."""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np
import zenoh

from controller.delay import compensation_of
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.nodes.runtime import (DEFAULT_FALLBACK, EXIT_FAILED, MALFORMED, TELEMETRY_BATCH, Inbox, announce_ready,
                                   control_verb, malformed, parse_injections, resolve_run, wait_alive, wait_exit)
from network.session import publisher
from plant.plan_buffer import REASON_RECOVERY, PlanBuffer
from plant.simulation import disturbance_sequence, make_plant
from recordings.metrics import percentile_us

# -- plant ---------------------------------------------------------------------------------------
def run_plant(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The plant process: model, disturbance, sensor trigger, plan buffer, actuator.

    The step logic is that of :func:`plant.simulation.simulate`; what the network adds:

    * one measurement outstanding at a time: while it is unanswered the trigger is not tested
      (there is nothing newer to compare with) and the plant continues the current plan;
    * a plan delivered at virtual time ``vt`` is installed at step ``ceil(vt)`` and applied
      from its index ``step - plan.t`` (late plans start in their middle);
    * when no plan covers a step, the declared fallback applies (``hold``: the last applied
      input, ``zero``); each fallback stretch is an event;
    * a lost measurement or plan (drop notice, standing for a timeout of
      ``resend_timeout_ms``, default one sampling period) is recovered by sending a fresh
      measurement with reason ``recovery`` at the first step after the timeout;
    * delay-aware loop (``network.compensate_steps = d >= 1``, :mod:`controller.delay`): each
      measurement after step 0 carries ``u_ahead``, the d inputs the actuator will apply at
      t .. t+d-1 from the plan in force (else the fallback); a plan that starts later than its
      delivery waits in the buffer, and no measurement is sent while it waits; a plan's due
      measurement is sent d steps before its step H (:class:`PlanBuffer`). The run starts
      when the first plan is in: the answer to the measurement of step 0 is applied from step 0
      whatever its delay, and a loss at step 0 is re-sent at once (the loop is closed before
      the plant starts moving, as at a real commissioning).
    """

    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    step_ms = 1000.0 * scn.sampling_period_s
    fallback = scn.network.get("fallback", DEFAULT_FALLBACK)
    d_comp = compensation_of(scn)
    timeout_steps = max(1, math.ceil(float(scn.network.get("resend_timeout_ms", step_ms)) / step_ms - 1e-9))
    realtime = bool(args.realtime)
    period_s = (args.period_ms if args.period_ms else step_ms) / 1000.0

    injections = parse_injections(args.inject)
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = plant.reset()
    buffer = PlanBuffer(lead=d_comp)
    pub_meas = publisher(session, keys.tx_uplink)
    pub_tel = publisher(session, keys.telemetry)
    pub_event = publisher(session, keys.event("plant"))
    inbox = Inbox(session, keys.root + "/rx/downlink/**", keys.root + "/rx/downlink/local", keys, "plant",
                  args.idle_timeout_s, side_keys=(keys.drop_uplink, keys.drop_downlink))
    announce_ready(session, keys, "plant", args)
    if args.start_after:
        # started by hand: begin when the named nodes are up (their subscribers are declared
        # before their liveliness tokens)
        wait_alive(session, keys, [n for n in args.start_after.split(",") if n], args.idle_timeout_s)
    else:
        # wait for the launcher's go: every other node has declared its subscribers by then
        while True:
            key, payload = inbox.recv()
            if key.endswith("/control/go"):
                break
            if key.endswith("/control/stop"):
                return EXIT_FAILED

    counts = {"meas_sent": 0, "answers": 0, "plans_applied": 0, "late_plans": 0, "expired_plans": 0,
              "fallback_steps": 0, "fallback_events": 0, "resends": 0, "losses_seen": 0,
              "rejected": 0, "unexpected": 0}
    seq = 0
    outstanding: dict | None = None   # the measurement in flight: seq, t, resend
    pending: tuple[int, Any] | None = None  # (install step, Plan) of the answer known to come
    recovery_at: int | None = None
    resend_count = 0
    last_u = np.zeros(m)
    in_fallback = False
    rows: dict[str, list] = {k: [] for k in ("x", "u", "w", "trigger", "source", "plan_t")}
    t0 = 0
    aborted = None
    t_start = time.monotonic()

    def event(vt: float, kind: str, **detail: Any) -> None:
        pub_event.put(wire.encode(wire.event("plant", vt, kind, **detail)))

    def handle(key: str, payload: bytes, t: int) -> None:
        """One received message; updates outstanding/pending/recovery."""
        nonlocal outstanding, pending, recovery_at, aborted
        if "/control/" in key:
            verb, data = control_verb(payload)
            if verb == "abort":
                aborted = data.get("reason", "aborted by the launcher")
            return
        try:
            if key.endswith("/drop"):
                msg = wire.decode("drop", payload)
            else:
                msg = wire.decode("plan_rx", payload, n, m)
        except MessageError as exc:
            counts["rejected"] += 1
            event(t, "rejected", key=key, error=str(exc))
            return
        if outstanding is None or msg["answers"] != outstanding["seq"]:
            counts["unexpected"] += 1
            event(t, "unexpected", key=key, answers=msg["answers"],
                  outstanding=None if outstanding is None else outstanding["seq"])
            return
        counts["answers"] += 1
        if msg["type"] == "drop":
            counts["losses_seen"] += 1
            recovery_at = outstanding["t"] + timeout_steps
            event(t, "loss", link=msg["link"], seq=msg["seq"], answers=msg["answers"],
                  resend_at=recovery_at)
            return
        plan = wire.plan_from_wire(msg["plan"], n, m)
        at = t if realtime else max(t, math.ceil(msg["hop"]["vt_delivered"] - 1e-9))
        if d_comp and outstanding["t"] == 0:
            at = t  # start-up of the delay-aware loop: the plant has not moved yet
        pending = (at, plan)

    def wait_answer(t: int) -> None:
        while outstanding is not None and pending is None and recovery_at is None and aborted is None:
            key, payload = inbox.recv()
            handle(key, payload, t)

    def publish_telemetry(t1: int, x_next: np.ndarray) -> None:
        nonlocal t0, rows
        msg = {"type": "telemetry", "t0": t0, "t1": t1, "x": rows["x"], "x_next": x_next.tolist(),
               "u": rows["u"], "w": rows["w"], "trigger": rows["trigger"], "source": rows["source"],
               "plan_t": rows["plan_t"], "meas_sent": counts["meas_sent"], "answers": counts["answers"]}
        pub_tel.put(wire.encode(msg))
        t0 = t1
        rows = {k: [] for k in rows}

    step_wall = {"with": [], "without": []}  # wall time per step, by whether it transmitted
    answer_wall: list[float] = []  # from sending a measurement to knowing its answer
    for t in range(steps):
        t_step = time.perf_counter()
        if realtime:
            # take what has arrived, until this step's wall-clock instant
            due = t_start + t * period_s
            while True:
                got = inbox.try_recv()
                if got is not None:
                    handle(*got, t)
                    continue
                if time.monotonic() >= due:
                    break
                time.sleep(min(0.0005, max(0.0, due - time.monotonic())))
        else:
            inbox.touch()
        if aborted is not None:
            break
        if realtime and d_comp and outstanding is not None and pending is None:
            # delay-aware loop in real time: an answer due to start at this step may still be on
            # its way; take it until the actuation instant, else it would be read only at the
            # next step's start and be late by construction
            act_at = t_start + (t + 0.9) * period_s
            while (pending is None and recovery_at is None and aborted is None
                   and time.monotonic() < act_at):
                got = inbox.try_recv()
                if got is not None:
                    handle(*got, t)
                else:
                    time.sleep(0.0002)
            if aborted is not None:
                break
        # 1. a plan whose delivery step has come is installed (late: applied from its middle;
        # starting later, with compensate_steps >= 1: it waits for its start step)
        buffer.advance(t)
        if pending is not None and pending[0] <= t:
            at, plan = pending
            pending, outstanding = None, None
            counts["plans_applied"] += 1
            if at > plan.t:
                counts["late_plans"] += 1
                # a plan may carry inputs past its H (Plan.length): expired = none left to apply
                expired = at - plan.t >= plan.length
                counts["expired_plans"] += int(expired)
                event(t, "late_plan", plan_t=plan.t, applied_from=at - plan.t, expired=expired)
            buffer.install(plan, t)
        # 2. the sensor: one measurement outstanding at a time (and none while an answer waits
        # for its start step)
        reason = None
        if outstanding is None:
            reason = None if buffer.waiting else buffer.trigger_reason(t, x)
        elif recovery_at is not None and t >= recovery_at:
            reason = REASON_RECOVERY
            counts["resends"] += 1
            resend_count += 1
            event(t, "recovery", lost=outstanding["seq"], resend=resend_count)
            outstanding, recovery_at = None, None
        # start-up of the delay-aware loop: wait for the first plan, re-sending lost ones at once
        startup = bool(d_comp) and buffer.plan is None
        while reason is not None:
            ahead = buffer.inputs_ahead(t, d_comp, last_u, fallback) if d_comp and t > 0 else ()
            msg = wire.measurement(seq, t, float(t), x, reason, resend_count if reason == REASON_RECOVERY else 0,
                                   ahead)
            if reason != REASON_RECOVERY:
                resend_count = 0
            outstanding = {"seq": seq, "t": t}
            seq += 1
            counts["meas_sent"] += 1
            pub_meas.put(wire.encode(msg))
            if realtime:
                # the actuator acts at 90 % of the period: a plan that arrives before then is
                # applied at this step, as with zero delay; later ones are late
                act_at = t_start + (t + 0.9) * period_s
                while (pending is None and recovery_at is None and aborted is None
                       and (startup or time.monotonic() < act_at)):
                    got = inbox.try_recv()
                    if got is not None:
                        handle(*got, t)
                    else:
                        time.sleep(0.0002)
            else:
                t_wait = time.perf_counter()
                wait_answer(t)
                answer_wall.append(time.perf_counter() - t_wait)
            if startup and recovery_at is not None and aborted is None:
                reason = REASON_RECOVERY
                counts["resends"] += 1
                resend_count += 1
                event(t, "recovery", lost=outstanding["seq"], resend=resend_count)
                outstanding, recovery_at = None, None
                continue
            break
        if aborted is not None:
            break
        if reason is not None:
            if pending is not None and pending[0] <= t:
                _, plan = pending
                pending, outstanding = None, None
                counts["plans_applied"] += 1
                buffer.install(plan, t)
            if startup and realtime:
                t_start = time.monotonic()  # the wall-clock schedule starts with the first plan
        for kind in (k for k in injections.get(t, ()) if k in MALFORMED):
            pub_meas.put(malformed(wire.measurement(seq, t, float(t), x, "threshold"), kind))
        # 3. the actuator
        u = buffer.input_at(t)
        if u is None:
            u = last_u if fallback == "hold" else np.zeros(m)
            source, plan_t = "fallback", -1
            counts["fallback_steps"] += 1
            if not in_fallback:
                counts["fallback_events"] += 1
                event(t, "fallback", rule=fallback, u=np.asarray(u, float).tolist())
            in_fallback = True
        else:
            source, plan_t = "plan", int(buffer.plan.t)
            in_fallback = False
        u = np.asarray(u, dtype=float)
        rows["x"].append(x.tolist()); rows["u"].append(u.tolist()); rows["w"].append(w[t].tolist())
        rows["trigger"].append(reason); rows["source"].append(source); rows["plan_t"].append(plan_t)
        last_u = u
        x = plant.step(u, w[t])
        if t + 1 - t0 >= TELEMETRY_BATCH:
            publish_telemetry(t + 1, x)
        step_wall["with" if reason is not None else "without"].append(time.perf_counter() - t_step)
    t_end = t0 + len(rows["x"])
    if rows["x"]:
        publish_telemetry(t_end, x)
    report = {"steps": t_end, "planned_steps": steps, "x_final": x.tolist(), "fallback": fallback,
              "resend_timeout_steps": timeout_steps, "aborted": aborted, **counts}
    publisher(session, keys.diag("plant")).put(wire.encode(wire.diag(
        "plant", float(t_end), {"wall_s": time.monotonic() - t_start, "steps": t_end,
                                "step_us": {k: percentile_us(v) for k, v in step_wall.items()},
                                "steps_with_transmission": len(step_wall["with"]),
                                "answer_wait_us": percentile_us(answer_wall)})))
    publisher(session, keys.report("plant")).put(wire.encode(wire.report("plant", float(t_end), report)))
    if args.start_after and aborted is None:
        # no launcher: the plant itself tells the others that the run is over
        for node in ("controller", "shim"):
            session.put(keys.control_stop, wire.encode(wire.control(node, verb="stop")))
    if aborted is None:
        wait_exit(inbox, "plant")
    inbox.close()
    return 0 if aborted is None else EXIT_FAILED
