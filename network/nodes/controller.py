"""The controller node: a measurement in, ``ctrl.step``, a plan out."""

from __future__ import annotations

import argparse
import os
import signal
import time

import numpy as np
import zenoh

from controller.errors import InputError
from controller.guard import controller_class, guard_of, protected
from controller.protocols import check_controller
from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.nodes.runtime import (await_subscriber, EXIT_FAILED, MALFORMED, Inbox, announce_ready, control_verb, load_factory,
                                   malformed, parse_injections, resolve_run, run_limits_of, wait_exit)
from network.session import publisher

# -- controller ------------------------------------------------------------------------------------
def run_controller(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The controller process: a measurement in, ``ctrl.step(t, x, u_ahead)``, a plan out.

    Parameters
    ----------
    args : argparse.Namespace
        The node's command line (:mod:`network.nodes.runtime`).
    session : zenoh.Session

    Returns
    -------
    int
        The exit status (0 when stopped, :data:`EXIT_FAILED` after an injected hang).
    """
    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    injections = parse_injections(args.inject)
    origin = f"--controller-factory {args.controller_factory}" if args.controller_factory else scn.controller
    # guarded: a state it cannot solve on (non-finite, huge, infeasible) gets the fallback plan
    try:
        factory = load_factory(args.controller_factory)
    except (ValueError, ImportError) as exc:  # a bad --controller-factory: the user's input
        raise InputError(str(exc)) from None
    ctrl = protected(scn, check_controller(factory(scn), origin))
    guard = guard_of(ctrl)
    # the trigger tables go out once, just before the first plan: by then the plant has sent a
    # measurement, so it and the recorder (ready before the plant's go) are subscribed
    tables = ctrl.trigger_tables()
    design_sent = False
    pub_plan = publisher(session, keys.tx_downlink)
    pub_diag = publisher(session, keys.diag("controller"))
    pub_event = publisher(session, keys.event("controller"))
    inbox = Inbox(session, keys.root + "/rx/uplink/**", keys.root + "/rx/uplink/local", keys, "controller",
                  args.idle_timeout_s)
    inbox.progress["plans_sent"] = 0
    diag_via_shim = getattr(args, "links_via", "wire") == "shim"
    limits = run_limits_of(scn, steps)  # every message is checked in full, the shim's too
    announce_ready(session, keys, "controller", args)
    seq = solves = rejected = infeasible = 0
    lam_first = None
    last_vt = 0.0
    stop_reason = None
    while True:
        key, payload = inbox.recv()
        if "/control/" in key:
            verb, data = control_verb(payload, key)
            if verb in ("stop", "abort"):
                stop_reason = verb
                break
            continue
        try:
            msg = wire.decode("measurement_rx", payload, n, m, limits)
        except MessageError as exc:
            rejected += 1
            pub_event.put(wire.encode(wire.event("controller", last_vt, "rejected", key=key, error=str(exc))))
            continue
        vt = float(msg["hop"]["vt_delivered"])
        last_vt = vt
        faults = injections.get(int(msg["t"]), ())
        if "die" in faults:
            os.kill(os.getpid(), signal.SIGKILL)
        if "hang" in faults:
            time.sleep(args.idle_timeout_s + 5.0)
            return EXIT_FAILED
        decision = ctrl.step(int(msg["t"]), np.array(msg["x"], dtype=float),
                             np.array(msg["u_ahead"], dtype=float).reshape(-1, m))
        inbox.touch()
        for ev in guard.take_events():
            pub_event.put(wire.encode(wire.event("controller", vt, "fallback_plan", **ev)))
        plan = decision.plan
        if not design_sent:
            session.put(keys.design, wire.encode(wire.design_message("controller", tables, vt)))
            design_sent = True
        if seq == 0:
            await_subscriber(pub_plan)  # the shim's subscriber, before the first plan
        diag = wire.encode(wire.diag("controller", vt, {
            "t": int(msg["t"]), "seq": seq, "answers": msg["seq"], "solve_time_s": float(decision.solve_time_s),
            "wall_ns": time.time_ns()}))
        if diag_via_shim:  # one message fewer a transmission: the shim hands it to the recorder
            pub_plan.put(wire.encode(wire.plan_message(seq, msg["seq"], vt, plan)), attachment=diag)
        else:
            pub_plan.put(wire.encode(wire.plan_message(seq, msg["seq"], vt, plan)))
            pub_diag.put(diag)
        for kind in (k for k in faults if k in MALFORMED):
            pub_plan.put(malformed(wire.plan_message(seq, msg["seq"], vt, plan), kind))
        seq += 1
        inbox.progress["plans_sent"] = seq  # what the launcher asks for on a hang
        solves += 1
        infeasible += int(plan.status != "optimal")
        if lam_first is None:
            lam_first = [float(v) for v in plan.lam]
    report = {"solves": solves, "plans_sent": seq, "rejected": rejected, "infeasible_solves": infeasible,
              "fallback_plans": guard.fallbacks,
              "lambda_first": lam_first, "controller_class": controller_class(ctrl),
              "terminal_reading": ctrl.terminal_reading}
    publisher(session, keys.report("controller")).put(
        wire.encode(wire.report("controller", last_vt, report)))
    if stop_reason == "stop":
        wait_exit(inbox, "controller")
    inbox.close()
    return 0
