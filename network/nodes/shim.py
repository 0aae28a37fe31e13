"""The shim node: the network, the only path between plant and controller (delay, loss, counters)."""

from __future__ import annotations

import argparse
import heapq
import time
from typing import Any

import zenoh

from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.nodes.runtime import (HopBatch, Inbox, announce_ready, await_subscriber, control_verb, hops_key,
                                   resolve_run, run_limits_of, wait_exit)
from network.shim import links_from_network
from network.session import publisher

# -- shim ------------------------------------------------------------------------------------------
HOPS_PER_MESSAGE = 8  # transmissions whose hops go to the recorder in one message (HopBatch)
HOPS_HELD = 64  # parts the shim holds at most before it hands them over


def run_shim(args: argparse.Namespace, session: zenoh.Session) -> int:
    """The network: the only path between plant and controller (delay, loss, counters)."""
    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    n, m = scn.n, scn.m
    links = links_from_network(scn.net, seed, scn.sampling_period_s)
    limits = run_limits_of(scn, steps)
    realtime = bool(args.realtime)
    pub = {"uplink": publisher(session, keys.rx_uplink), "downlink": publisher(session, keys.rx_downlink)}
    pub_drop = {"uplink": publisher(session, keys.drop_uplink), "downlink": publisher(session, keys.drop_downlink)}
    pub_event = publisher(session, keys.event("shim"))
    pub_hops = publisher(session, hops_key(keys))  # the hops of transmissions, for the recorder alone
    diag_key = keys.diag("controller")
    inbox = Inbox(session, keys.root + "/tx/**", keys.root + "/tx/local", keys, "shim", args.idle_timeout_s)
    # hops passed on (delivered or dropped) per link: the launcher asks for them on a hang
    progress = inbox.progress
    progress.update({"uplink_out": 0, "uplink_delivered": 0, "downlink_out": 0, "downlink_delivered": 0})
    rx_key = {"uplink": keys.rx_uplink, "downlink": keys.rx_downlink}
    drop_key = {"uplink": keys.drop_uplink, "downlink": keys.drop_downlink}
    announce_ready(session, keys, "shim", args)
    held: list[tuple[float, int, str, bytes, list]] = []  # real time: (due wall time, order, link, bytes, hops)
    batch = HopBatch(HOPS_PER_MESSAGE, HOPS_HELD)  # the hops of transmissions, to the recorder
    matched: set = set()  # the publishers whose subscriber is known (await_subscriber before their first put)
    order = 0
    last_vt = 0.0
    stop_reason = None

    def put(tag: object, pub_: Any, data: bytes) -> None:
        """``pub_.put(data)``; the first put of each publisher waits (bounded) for its subscriber."""
        if tag not in matched:
            await_subscriber(pub_)
            matched.add(tag)
        pub_.put(data)

    def hand(parts: list, link: str | None) -> None:
        """Give the recorder ``parts`` of a message on ``link`` (None: rejected), batched (:class:`HopBatch`)."""
        data = batch.add(parts, link)
        if data is not None:
            put("hops", pub_hops, data)

    def diag_part(link: str, attachment: bytes | None) -> list:
        """The controller's diagnostic attached to a plan, as a part for the recorder (which checks it)."""
        return [] if attachment is None or link != "downlink" else [(diag_key, attachment, None)]

    def release_due() -> None:
        now = time.monotonic()
        while held and held[0][0] <= now:
            _, _, link, data, parts = heapq.heappop(held)
            put(link, pub[link], data)
            hand(parts, link)

    while True:
        if realtime:
            got = inbox.try_recv()
            if got is None:
                release_due()
                time.sleep(0.0002)
                continue
            key, payload = got
        else:
            key, payload = inbox.recv()
        if "/control/" in key:
            verb, _ = control_verb(payload, key)
            if verb in ("stop", "abort"):
                stop_reason = verb
                break
            continue
        link = "uplink" if key == keys.tx_uplink else "downlink" if key == keys.tx_downlink else None
        if link is None:
            continue
        try:
            if link == "uplink":
                msg = wire.decode("measurement", payload, n, m, limits)
                answers = msg["seq"]
            else:
                msg = wire.decode("plan", payload, n, m, limits)
                answers = msg["answers"]
        except MessageError as exc:
            links[link].counters.rejected += 1
            pub_event.put(wire.encode(wire.event("shim", last_vt, "rejected", link=link, key=key, error=str(exc))))
            hand([(key, payload, None)] + diag_part(link, inbox.attachment), None)  # the recorder checks it
            continue
        last_vt = vt = float(msg["vt"])
        verdict = links[link].judge(msg["seq"], msg["vt"], len(payload))
        if not verdict.delivered:
            drop = wire.encode({"type": "drop", "link": link, "seq": msg["seq"], "answers": answers,
                                "vt": vt, "model": verdict.drop_model})
            put(("drop", link), pub_drop[link], drop)
            progress[f"{link}_out"] += 1
            hand([(key, payload, vt), (drop_key[link], drop, vt)] + diag_part(link, inbox.attachment), link)
            continue
        data = wire.forwarded_bytes(payload, msg, verdict.delay_ms, verdict.vt_delivered, verdict.late)
        parts = [(key, payload, vt), (rx_key[link], data, float(verdict.vt_delivered))] + diag_part(
            link, inbox.attachment)
        if realtime and verdict.delay_ms > 0:
            heapq.heappush(held, (time.monotonic() + verdict.delay_ms / 1000.0, order, link, data, parts))
            order += 1
        else:
            put(link, pub[link], data)
            hand(parts, link)
        progress[f"{link}_out"] += 1
        progress[f"{link}_delivered"] += 1
    for _, _, link, data, parts in sorted(held):
        put(link, pub[link], data)
        hand(parts, link)
    if (rest := batch.take()) is not None:
        put("hops", pub_hops, rest)
    report = {"links": {k: v.counters.as_dict() for k, v in links.items()},
              "models": {k: {"delay": repr(v.delay), "loss": v.loss.kind} for k, v in links.items()}}
    publisher(session, keys.report("shim")).put(wire.encode(wire.report("shim", last_vt, report)))
    if stop_reason == "stop":
        wait_exit(inbox, "shim")
    inbox.close()
    return 0
