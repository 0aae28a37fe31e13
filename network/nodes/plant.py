"""The plant node: the plant model, its disturbance, the sensor trigger and the actuator."""

from __future__ import annotations

import argparse
import time
from array import array

import numpy as np
import zenoh

from controller.delay import compensation_of
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.nodes.runtime import (await_subscriber, EXIT_FAILED, MALFORMED, TELEMETRY_BATCH, Inbox, announce_ready,
                                   control_verb, malformed, parse_injections, resolve_run, run_limits_of, wait_alive,
                                   wait_exit)
from network.nodes.startup import RUNNING, STARTUP, status_message
from network.session import publisher
from plant.loop import PlantLoop
from plant.simulation import disturbance_sequence, make_plant
from recordings.metrics import percentile_us

# -- plant ---------------------------------------------------------------------------------------
def run_plant(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The plant process: receive, decode, drive :class:`plant.loop.PlantLoop`, publish.

    The step logic (one measurement outstanding, late plans, the declared fallback, recovery
    of losses, delay compensation and its start-up) is the loop's, the same as in
    :func:`plant.simulation.simulate`; this node adds the waiting. In virtual time it waits,
    after each measurement, until its answer's delivery time (or its loss) is known. With
    ``--realtime`` it takes what has arrived at each step's wall-clock instant, and after a
    measurement waits for the answer until the actuation instant at 90 % of the period (a
    plan that arrives before then is applied at this step, as with zero delay; later ones are
    late). The run's first measurement (and every start-up measurement of the delay-aware
    loop) is waited for without a deadline, and the wall-clock schedule starts with the first
    plan: the first answer pays one-time costs (the controller's first decision, its design
    message, the first put on each link) that are no part of the loop's timing, and a first
    plan missed by more than a step left the plant on its fallback from x(0) (seen: the
    chapter-2 state left the controller's feasible region at step 2 and the run diverged).

    Parameters
    ----------
    args : argparse.Namespace
        The node's command line (:mod:`network.nodes.runtime`).
    session : zenoh.Session

    Returns
    -------
    int
        The exit status: 0, or :data:`EXIT_FAILED` when the launcher stopped or aborted the run.
    """
    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    fallback = scn.net.fallback
    timeout_steps = scn.net.resend_timeout_steps(scn.sampling_period_s)
    loop = PlantLoop(m, fallback=fallback, lead=compensation_of(scn), resend_timeout_steps=timeout_steps)
    realtime = bool(args.realtime)
    period_s = (args.period_ms if args.period_ms else 1000.0 * scn.sampling_period_s) / 1000.0

    injections = parse_injections(args.inject)
    limits = run_limits_of(scn, steps)  # every message is checked in full, the shim's too
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = plant.reset()
    pub_meas = publisher(session, keys.tx_uplink)
    pub_tel = publisher(session, keys.telemetry)
    tel_matched: list[bool] = []  # set once the first telemetry waited for its subscriber
    pub_event = publisher(session, keys.event("plant"))
    inbox = Inbox(session, keys.root + "/rx/downlink/**", keys.root + "/rx/downlink/local", keys, "plant",
                  args.idle_timeout_s, side_keys=(keys.drop_uplink, keys.drop_downlink, keys.design))
    announce_ready(session, keys, "plant", args)
    if args.start_after:
        # started by hand: begin when the named nodes are up (their subscribers are declared
        # before their liveliness tokens)
        wait_alive(session, keys, [n for n in args.start_after.split(",") if n])  # --startup-timeout-s
    else:
        # wait for the launcher's go: every other node has declared its subscribers by then
        while True:
            key, payload = inbox.recv()
            verb, _ = control_verb(payload, key)
            if verb == "go":
                break
            if verb in ("stop", "abort"):
                return EXIT_FAILED
        # say so: the launcher repeats its go until it hears this (a go put before the
        # launcher's session knew this node's subscriber reaches nobody); a repeated go that
        # arrives later is a control message the loop ignores
        STARTUP.phase = RUNNING
        session.put(keys.root + "/control/status", status_message("plant"))

    counts = loop.counts
    inbox.progress = counts  # meas_sent, answers: what the launcher asks for on a hang
    rows: dict[str, list] = {k: [] for k in ("x", "u", "w", "trigger", "source", "plan_t")}
    t0 = 0
    aborted = None
    diverged = None  # the plant's own reason to end the run (aborted: the launcher's too)
    t_start = time.monotonic()

    def publish_events() -> None:
        for ev in loop.take_events():
            pub_event.put(wire.encode(wire.event("plant", ev.t, ev.kind, **ev.detail)))

    design: dict = {"tables": None, "received": False, "early": []}

    def handle(key: str, payload: bytes, t: int) -> None:
        """One received message, handed to the loop (decoded) or, for control, noted here.

        The trigger tables come once, in the controller's design message, just before its
        first plan (over another path than the shim's): a plan that overtakes them waits here
        for them.
        """
        nonlocal aborted
        if "/control/" in key:
            verb, data = control_verb(payload, key)
            if verb == "abort":
                aborted = data.get("reason", "aborted by the launcher")
            return
        try:
            if key == keys.design:
                if design["received"]:  # the tables come once; the recorder keeps the first too
                    raise MessageError("a second design message mid-run: the run's trigger tables came once")
                design["tables"] = wire.tables_from_design(wire.decode("design", payload, limits=limits), n)
                design["received"] = True
                early, design["early"] = design["early"], []
                for item in early:
                    handle(*item, t)
                return
            if key.endswith("/drop"):
                msg = wire.decode("drop", payload, limits=limits)
            else:
                msg = wire.decode("plan_rx", payload, n, m, limits)
                if not design["received"]:
                    design["early"].append((key, payload))
                    return
                plan = wire.plan_from_wire(msg["plan"], n, m, design["tables"])
        except MessageError as exc:
            loop.reject(t, key, str(exc))
        else:
            if msg["type"] == "drop":
                loop.deliver_drop(t, msg["answers"], msg["link"], msg["seq"], key=key)
            else:
                loop.deliver_plan(t, msg["answers"], plan, None if realtime else msg["hop"]["vt_delivered"],
                                  key=key)
        publish_events()

    def take_until(deadline: float | None, t: int) -> None:
        """Real time: hand over what arrives while the answer is awaited, until ``deadline``."""
        while loop.awaiting_answer and aborted is None and (deadline is None or time.monotonic() < deadline):
            got = inbox.try_recv()
            if got is not None:
                handle(*got, t)
            else:
                time.sleep(0.0002)

    def publish_telemetry(t1: int, x_next: np.ndarray) -> None:
        nonlocal t0, rows
        msg = {"type": "telemetry", "t0": t0, "t1": t1, "x": rows["x"], "x_next": x_next.tolist(),
               "u": rows["u"], "w": rows["w"], "trigger": rows["trigger"], "source": rows["source"],
               "plan_t": rows["plan_t"], "meas_sent": counts["meas_sent"], "answers": counts["answers"]}
        if not tel_matched:
            await_subscriber(pub_tel)  # the recorder's subscriber, before the first telemetry
            tel_matched.append(True)
        pub_tel.put(wire.encode(msg))
        t0 = t1
        rows = {k: [] for k in rows}

    # real time: answers that had not arrived by the actuation instant of the step that needs
    # them (90 % of the period; for the delay-aware loop, of the step lead steps later)
    deadline_misses = 0
    due_at: tuple[int, int] | None = None  # (seq, step) of the answer awaited, not yet judged
    # wall time per step, by whether it transmitted; from sending a measurement to knowing its
    # answer: packed, 8 bytes a step (issue 11, item 3)
    step_wall = {"with": array("d"), "without": array("d")}
    answer_wall = array("d")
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
        if realtime and loop.lead and loop.awaiting_answer:
            # delay-aware loop in real time: an answer due to start at this step may still be on
            # its way; take it until the actuation instant, else it would be read only at the
            # next step's start and be late by construction
            take_until(t_start + (t + 0.9) * period_s, t)
            if aborted is not None:
                break
        if due_at is not None and t >= due_at[1]:
            deadline_misses += int(loop.awaiting_answer and loop.next_seq == due_at[0] + 1)
            due_at = None
        loop.begin_step(t)
        publish_events()
        # no deadline for the first answer (real time): see the docstring
        startup = loop.starting_up or loop.next_seq == 0
        meas = loop.measure(t, x)
        reason = None if meas is None else meas.reason
        while meas is not None:
            reason = meas.reason  # the last one sent at this step (a start-up resend: recovery)
            publish_events()
            if meas.seq == 0:
                await_subscriber(pub_meas)  # the shim's subscriber, before the run's first send
            pub_meas.put(wire.encode(wire.measurement(meas.seq, t, float(t), meas.x, meas.reason, meas.resend,
                                                      meas.u_ahead)))
            if realtime:
                take_until(None if startup else t_start + (t + 0.9) * period_s, t)
                if not startup:
                    if loop.lead:
                        due_at = (loop.next_seq - 1, t + loop.lead)  # judged at that step's instant
                    else:
                        deadline_misses += int(loop.awaiting_answer and aborted is None)
            else:
                t_wait = time.perf_counter()
                while loop.awaiting_answer and aborted is None:
                    handle(*inbox.recv(), t)
                answer_wall.append(time.perf_counter() - t_wait)
            if aborted is not None:
                break
            meas = loop.measure_again(t, x)
        if aborted is not None:
            break
        if reason is not None and startup and realtime:
            t_start = time.monotonic()  # the wall-clock schedule starts with the first plan
        for kind in (k for k in injections.get(t, ()) if k in MALFORMED):
            pub_meas.put(malformed(wire.measurement(loop.next_seq, t, float(t), x, "threshold"), kind))
        act = loop.actuate(t)
        publish_events()
        with np.errstate(all="ignore"):
            x_next = plant.step(act.u, w[t])
        if not np.isfinite(x_next).all():
            # the state overflowed: nothing after this step can be simulated (or sent: JSON has no
            # infinity); the run ends with step t-1, its last finite state recorded
            aborted = diverged = f"the state is not finite after step {t} (the run diverged)"
            break
        for k, v in (("x", x.tolist()), ("u", act.u.tolist()), ("w", w[t].tolist()), ("trigger", reason),
                     ("source", act.source), ("plan_t", act.plan_t)):
            rows[k].append(v)
        x = x_next
        if t + 1 - t0 >= TELEMETRY_BATCH:
            publish_telemetry(t + 1, x)
        step_wall["with" if reason is not None else "without"].append(time.perf_counter() - t_step)
    t_end = t0 + len(rows["x"])
    if rows["x"]:
        publish_telemetry(t_end, x)
    report = {"steps": t_end, "planned_steps": steps, "x_final": x.tolist(), "fallback": fallback,
              "resend_timeout_steps": timeout_steps, "aborted": aborted, **counts}
    if realtime:
        report["deadline_misses"] = deadline_misses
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
    elif diverged is not None and not args.start_after:
        # the launcher answers the report of a run that ends here with its abort: waiting for
        # it keeps the session open until the report is out (closed at once, a report queued on
        # Zenoh's sending thread was seen lost, and the launcher named an exit of status 1)
        wait_exit(inbox, "plant", timeout_s=5.0)
    inbox.close()
    return 0 if aborted is None else EXIT_FAILED
