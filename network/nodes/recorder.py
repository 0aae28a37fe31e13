"""The recorder node: everything under ``ncs/<run>/**`` into one MCAP file, in virtual-time order."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from network import messages as wire
from network.keys import NODES, Keys
from network.messages import LOG_TIME_MAX_NS, MessageError
from network.nodes.startup import STARTUP
from network.nodes.runtime import (EXIT_FAILED, Inbox, NodeError, announce_ready, control_verb, git_commit,
                                   hops_key, package_versions, resolve_run, run_limits_of,
                                   unpack_hops)
from network.zenoh_log import refusals_note
from recordings.mcap_io import RecordingWriter, vt_to_ns

# -- recorder --------------------------------------------------------------------------------------
_TYPE_OF = {"tx/uplink/measurement": "measurement", "rx/uplink/measurement": "measurement_rx",
            "tx/downlink/plan": "plan", "rx/downlink/plan": "plan_rx",
            "shim/uplink/drop": "drop", "shim/downlink/drop": "drop", "plant/telemetry": "telemetry",
            "meta": "meta", "controller/design": "design"}


def _node_kind(rel: str) -> str | None:
    """``event``, ``report`` or ``diag`` for ``<node>/<kind>`` of a node of the run, else None."""
    node, _, kind = rel.partition("/")
    return kind if node in NODES and kind in ("event", "report", "diag") else None


def message_vt(msg: dict) -> float:
    """The virtual time a message is logged at: delivery time on rx hops, else send time."""
    kind = msg.get("type")
    if kind in ("measurement_rx", "plan_rx"):
        return float(msg["hop"]["vt_delivered"])
    if kind == "telemetry":
        return float(msg["t1"])
    return float(msg.get("vt", 0.0))


def run_recorder(args: argparse.Namespace, session: zenoh.Session) -> int:
    """Everything under ``ncs/<run>/**`` into one MCAP file, in virtual-time order.

    With ``--links-via shim`` (what ``ncs run`` uses) the recorder is off the link keys (an
    extra subscriber there costs every put of the run): it subscribes to ``ncs/<run>/*/*``,
    the keys of two chunks (telemetry, design, events, reports, diagnostics, control), and the
    shim hands it both sides of every hop, eight transmissions' in one message
    (:class:`network.nodes.runtime.HopBatch`): the message it received (tx) and what it made
    of it (rx or drop notice), with the controller's diagnostic that rode on the plan, each
    recorded on its own key as if it had been heard there.
    What the shim validated is recorded as it is; what it rejected the recorder checks itself,
    as it checks every other message. With ``--links-via wire`` (the default: nodes started by
    hand, ``ncs play`` into a recorder) it hears everything under ``ncs/<run>/**``, the link
    keys included, and ignores the shim's hops messages.

    Messages are kept until the plant's telemetry says every transmission before a time has
    been answered and the recorder holds all hops of them; then they are written up to that
    time (so the file is readable up to a failure, and its order does not depend on arrival).
    """

    scn, seed, steps = resolve_run(args)
    keys = Keys(args.run_id)
    dt = scn.sampling_period_s
    path = Path(args.recording) if args.recording else Path(args.out) / f"{args.run_id}.mcap"
    meta = {"type": "meta", "run_id": args.run_id, "scenario": scn.to_dict(), "seed": seed, "steps": steps,
            "network": scn.to_dict()["network"], "mode": "realtime" if args.realtime else "virtual",
            "versions": package_versions(), "git_commit": git_commit()}
    # a controller from --controller-factory is named in the file's metadata record only (the
    # meta message's schema is the format's): verify then asks for it instead of re-solving
    # with the scenario's controller
    factory = {"controller_factory": args.controller_factory} if args.controller_factory else {}
    writer = RecordingWriter(path, {**{k: v for k, v in meta.items() if k != "type"},
                                    "format_version": wire.FORMAT_VERSION, **factory})
    live = None
    if getattr(args, "rerun", None):  # ncs run --rerun: the live view, in a thread of this process
        from recordings.live_rerun import LiveView

        live = LiveView(args.rerun, meta)
        writer = live.tee(writer)
    writer.add(keys.meta, "meta", wire.encode(meta), 0)
    # a FIFO large enough never to push back on the run (INBOX_CAPACITY, as every node's: at
    # about 10 messages per transmission it holds far more than a run produces between two
    # reads); its recv() is the cheapest receive path
    via_shim = getattr(args, "links_via", "wire") == "shim"
    inbox = Inbox(session, keys.root + ("/*/*" if via_shim else "/**"), keys.root + "/recorder/local", keys,
                  "recorder", args.idle_timeout_s, fold_control=False)
    hops = hops_key(keys)
    announce_ready(session, keys, "recorder", args)
    counts = {k: 0 for k in ("tx_up", "rx_up", "tx_down", "rx_down", "drop_up", "drop_down")}
    topic_count = {keys.tx_uplink: "tx_up", keys.rx_uplink: "rx_up", keys.tx_downlink: "tx_down",
                   keys.rx_downlink: "rx_down", keys.drop_uplink: "drop_up", keys.drop_downlink: "drop_down"}
    watermarks: list[tuple[int, int]] = []  # (t1, meas_sent) of telemetry batches not flushed yet
    reached = 0  # the last step of the plant's telemetry: where a stopped run ends
    reports: set[str] = set()
    awaited = {"plant", "controller", "shim"}
    rejected = 0
    validated_tx: dict[tuple[str, int], bytes] = {}
    abort_reason = None
    local_key = keys.root + "/recorder/local"
    limits = run_limits_of(scn, steps)
    hop_keys = set(topic_count) | {keys.diag("controller")}  # what a part of the shim's hops may be

    def try_flush() -> None:
        while watermarks:
            t1, S = watermarks[0]
            if t1 >= steps and not awaited <= reports:
                # the run's last batch waits for the nodes' reports: a report's time is the last
                # the node saw, inside that batch, so all are written in one sorted flush (the
                # file's order then does not depend on which node's report came first)
                return
            c = counts
            if (c["tx_up"] >= S and c["rx_up"] + c["drop_up"] >= S and c["tx_down"] + c["drop_up"] >= S
                    and c["rx_down"] + c["drop_down"] + c["drop_up"] >= S):
                writer.flush_before(vt_to_ns(t1, dt))
                watermarks.pop(0)
            else:
                return

    def reject(key: str, payload: bytes, exc: Exception) -> None:
        nonlocal rejected
        rejected += 1
        error = str(exc) if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}"
        ev = wire.event("recorder", 0.0, "rejected", key=key, error=error,
                        payload=payload[:2000].decode("utf-8", "replace"))
        writer.add(keys.event("recorder"), "event", wire.encode(ev), writer_time_hint(writer))

    design_kept = False

    def take(key: str, payload: bytes, part: bool) -> None:
        """Record one message (``part``: a side of a hop the shim handed over).

        Every message is checked as the nodes check theirs (size, schema and ranges, the
        scenario's n and m, the run's steps and the log time it would be written at), the
        shim's parts too: the shim is not trusted (issue 28). What fails is recorded as a
        ``rejected`` event, never on its channel (so never a send); what would make the
        recording unreadable -- a second design message, whose tables the readers would re-drive
        the run from -- is kept apart the same way. Nothing a message holds can stop the
        recorder: an error no check foresaw is a rejection too.
        """
        nonlocal design_kept, reached
        try:
            rel = key[len(keys.root) + 1:] if key.startswith(keys.root + "/") else key
            kind = _TYPE_OF.get(rel) or _node_kind(rel)
            if kind is None or not key.startswith(keys.root + "/"):
                raise MessageError(f"{rel} is not a key of the run")
            if kind == "meta" and not part:
                # the run's meta is the recorder's own, written first; under the run's access
                # control nobody can put one, and `ncs play` republishes a recording's: not kept
                return
            if part and key not in hop_keys:
                raise MessageError(f"the shim's hops hold a part on {rel}, which is no side of a hop")
            msg = wire.parse(payload)
            if msg.get("type") != kind:
                raise MessageError(f"expected a {kind} message on {rel}, got type {msg.get('type')!r}")
            seq = msg.get("seq") if type(msg.get("seq")) is int else None
            if not (kind.endswith("_rx") and wire.is_forwarded_copy(
                    payload, msg, validated_tx.pop((kind[:-3], seq), None))):
                wire.validate(kind, msg, scn.n, scn.m, limits)  # (an exact copy of a valid send: its hop only)
            elif msg["hop"]["vt_delivered"] > limits.vt_max:
                raise MessageError(f"{kind} message, field hop.vt_delivered: beyond the run's last loggable time")
            if kind in ("event", "report", "diag") and msg["node"] != rel.partition("/")[0]:
                raise MessageError(f"a {kind} of node {msg['node']!r} on {rel}")
            if kind == "design":
                if design_kept:
                    raise MessageError("a second design message mid-run: the recording keeps the run's first, "
                                       "from which its readers re-drive the plans")
                wire.tables_from_design(msg, scn.n)
            log_ns = vt_to_ns(message_vt(msg), dt)
            if not 0 <= log_ns <= LOG_TIME_MAX_NS:
                raise MessageError(f"log time {log_ns} ns does not fit MCAP's 64 bits")
        except Exception as exc:  # noqa: BLE001 -- the recorder never dies on a message: recorded, counted
            reject(key, payload, exc)
            return
        if kind in ("measurement", "plan"):
            validated_tx[(kind, msg["seq"])] = payload  # until its forwarded copy (or its drop) arrives
        elif kind == "drop":
            validated_tx.pop(("measurement" if msg["link"] == "uplink" else "plan", msg["seq"]), None)
        elif kind == "design":
            design_kept = True
        if key in topic_count:
            counts[topic_count[key]] += 1
        writer.add(key, kind, payload, log_ns)
        if kind == "telemetry":
            watermarks.append((int(msg["t1"]), int(msg["meas_sent"])))
            reached = max(reached, int(msg["t1"]))
        if kind == "report":
            reports.add(str(msg["node"]))

    # after an abort: a short wait for the plant's last telemetry and report, and the shim's
    # (it hands over the hops it still holds, an unanswered measurement's, before its report)
    grace = None
    last_words = {"plant", "shim"}
    while True:
        if grace is not None and (last_words <= reports or time.monotonic() > grace):
            break
        try:
            key, payload = inbox.recv()
        except NodeError as exc:
            abort_reason = str(exc)
            print(f"ncs node recorder: {abort_reason}{refusals_note()}", file=sys.stderr, flush=True)
            break
        if key == local_key:
            continue  # the grace timer's wake-up
        rel = key[len(keys.root) + 1:]
        if rel.startswith("control/"):
            try:
                verb, data = control_verb(payload, key)
            except MessageError:
                continue
            if verb == "abort":
                abort_reason = data.get("reason", "aborted")
                grace = time.monotonic() + 1.5
                threading.Timer(1.6, inbox.wake, args=(b"{}",)).start()
                continue
            if verb == "stop" and isinstance(data.get("await"), list):
                awaited = set(map(str, data["await"]))
            if awaited <= reports:
                break
            continue
        if key == hops and not via_shim:
            continue  # the hops are heard on the link keys themselves
        if key == hops:
            try:
                parts = unpack_hops(payload)
            except MessageError as exc:
                parts = []
                reject(key, payload, exc)
            for part_key, part_payload, _vt in parts:
                take(part_key, part_payload, True)  # logged at the time the message itself says
        else:
            take(key, payload, False)
        try_flush()
        if awaited <= reports and grace is None:
            break
    inbox.close()
    if STARTUP.parent_pid is not None and STARTUP.launcher_gone() is not None:
        _remove_stale_lock(path, STARTUP.parent_pid)
    if abort_reason is not None:
        # the run was stopped (a signal, a node that died or hung, the launcher gone): say so in
        # the file, at the last step the plant's telemetry reached, so that readers know where
        # and why it ends (ncs verify: "stopped at step N"), and the file is still finished whole
        ev = wire.event("recorder", float(reached), "stopped", step=reached, reason=str(abort_reason)[:500])
        writer.add(keys.event("recorder"), "event", wire.encode(ev), vt_to_ns(reached, dt))
    writer.close()
    if live is not None:
        live.close()
        if live.error:
            print(f"ncs node recorder: live view: {live.error} (the recording is whole)", file=sys.stderr)
    report = {"path": str(path), "messages": writer.written, "rejected": rejected,
              "aborted": abort_reason, "reports": sorted(reports)}
    if not session.is_closed():
        session.put(keys.report("recorder"), wire.encode(wire.report("recorder", 0.0, report)))
        session.put(keys.control_exit, wire.encode(wire.control("*", verb="exit")))
        time.sleep(0.05)  # let the exit reach the others before this session closes
    return 0 if abort_reason is None else EXIT_FAILED


def _remove_stale_lock(path: Path, launcher_pid: int) -> None:
    """Remove ``<recording>.lock`` when it holds the pid of this run's launcher, which is gone
    (killed with SIGKILL: it could not remove it itself)."""
    lock = path.with_name(path.name + ".lock")
    try:
        if lock.read_text().split()[:1] == [str(launcher_pid)]:
            lock.unlink()
    except (OSError, IndexError):
        pass


def writer_time_hint(writer: Any) -> int:
    """Log time for a recorder event: the earliest time still queued (keeps it near its cause)."""
    pending = getattr(writer, "_pending", [])
    return min((p[0] for p in pending), default=0)
