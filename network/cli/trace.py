"""``ncs trace REC.mcap --out FILE.csv``: a recorded run's network, as a trace to replay.

The trace (docs/traces.md) gives, per link and message, the delay and whether it was lost; a
scenario replays it with ``network.trace = "FILE.csv"`` in virtual time, in ``ncs run`` and
in the in-process engine alike (:class:`network.shim.TraceModel`).

What the recording measured:

* a virtual-time run (one host or several): the shim's verdict on each message, its drawn
  delay (``hop.delay_ms``) or its loss. Replayed, the run is the same run.
* a ``--realtime`` run: losses are the shim's drop notices; delays are what the plant
  measured against the wall clock. The plant acts at its step instants, so what the recording
  resolves is the step at which each answer took force: on time (within 90 % of the period,
  the actuation instant) or ``k`` steps late (its ``late_plan`` event). The trace puts that
  round trip on the downlink, as ``k`` sampling periods of the scenario's time (0 when on
  time), and 0 on the uplink: replayed in virtual time, each plan takes force at the step it
  did. (The exact milliseconds within a step are not in the recording.) The answer to a last
  measurement still being computed at the run's end, which the recording does not hold at
  all, gets a downlink row past the end (as a plan still on its way). One thing a trace
  cannot carry: a loss whose drop notice reached the plant after its resend time (a slow round
  trip) makes the real-time plant recover late, where a virtual-time drop notice stands for
  the timeout itself; ``ncs trace`` names each such loss and the step from which a replay
  parts from the run (``exact_until_step``).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from controller.errors import UsageError
from network.cli import recording_path
from controller.settings import LINK_NAMES

BY = {"seq": "seq", "time": "t_s"}


def _late_plans(events: list[dict]) -> dict[int, list[int]]:
    """``{plan_t: [applied_from, ...]}`` of the plant's late_plan events, in recorded order."""
    out: dict[int, list[int]] = {}
    for e in events:
        if e.get("node") == "plant" and e.get("kind") == "late_plan":
            d = e.get("detail", {})
            out.setdefault(int(d["plan_t"]), []).append(int(d["applied_from"]))
    return out


def trace_rows(messages: list[tuple], by: str = "seq") -> tuple[list[dict], dict]:
    """The rows of the trace of a recording's messages, and what was found.

    Parameters
    ----------
    messages : list of tuple
        ``(topic, log_time_ns, message[, nbytes])`` (:meth:`recordings.mcap_io.Recording.stream`).
    by : str
        ``"seq"`` or ``"time"`` (the trace's index column ``seq`` or ``t_s``).

    Returns
    -------
    rows : list of dict
        ``{"link", "seq" | "t_s", "delay_ms", "lost"}``, uplink first, in sequence order.
    info : dict
        ``mode``, ``run_id``, ``scenario``, per link ``rows`` and ``lost``, ``late_plans``
        (realtime), ``exact_until_step`` (realtime: the first step at which a replay can part
        from the run, because a loss reached the plant after its resend time; None: nowhere),
        ``notes`` (messages left out, and such losses).

    Raises
    ------
    UsageError
        When the messages hold no run metadata.
    """
    from recordings.run_data import RunMessages, run_data_from_messages

    rm = RunMessages(messages)
    if rm.meta is None or not isinstance(rm.meta.get("scenario"), dict):
        raise UsageError("the recording has no run metadata (ncs/<run>/meta): not a recording of ncs run")
    meta = rm.meta
    scn = meta["scenario"]
    dt = float(scn.get("sampling_period_s", 0.01))
    step_ms = 1000.0 * dt
    realtime = meta.get("mode") == "realtime"
    n, m = len(scn["A"]), len(scn["B"][0])
    tel = rm.telemetry.result(n, m)
    events = list(rm.events)
    run = run_data_from_messages(rm)
    applied = set(int(p) for p in tel.plan_t)
    late = _late_plans(events)
    lead = int((scn.get("network") or {}).get("compensate_steps", 0))
    info: dict = {"mode": meta.get("mode"), "run_id": meta.get("run_id"), "scenario": scn.get("name"),
                  "by": BY[by], "notes": [], "late_plans": 0, "exact_until_step": None}
    if realtime:
        # a loss the plant learnt of after its resend time: in virtual time a drop notice stands
        # for the sender's timeout, so a replay recovers at the resend time, earlier than this run
        for e in events:
            d = e.get("detail", {})
            if e.get("node") == "plant" and e.get("kind") == "loss" and float(e["vt"]) > int(d["resend_at"]):
                info["notes"].append(f"{d['link']} seq {d['seq']}: its loss reached the plant at step "
                                     f"{float(e['vt']):g}, after its resend time {d['resend_at']}: a replay "
                                     f"recovers at step {d['resend_at']}")
                first = info["exact_until_step"]
                info["exact_until_step"] = int(d["resend_at"]) if first is None else min(first, int(d["resend_at"]))
    rows: list[dict] = []
    for link in LINK_NAMES:
        count = lost_count = 0
        seen_t: set[float] = set()
        for msg in sorted(run.messages(link), key=lambda lm: lm.seq):
            seq = msg.seq
            if msg.status not in ("delivered", "dropped"):
                info["notes"].append(f"{link}: the recording ends before the fate of seq {seq}; the trace "
                                     f"stops there")
                break
            lost = msg.status == "dropped"
            delay = 0.0
            if not lost and not realtime:
                delay = float(msg.delay_ms)
            elif not lost and link == "downlink":
                # the round trip the plant measured, in whole steps of the scenario's time
                t_meas = int(msg.step)
                p = t_meas + lead  # the step the plan is for (the delay-aware loop plans d ahead)
                if late.get(p):
                    delay = (p + late[p].pop(0) - t_meas) * step_ms
                    info["late_plans"] += 1
                elif lead == 0 and p not in applied:
                    delay = (tel.steps - t_meas) * step_ms  # still on its way when the run ended
                    info["notes"].append(f"downlink seq {seq}: took no force before the run's end "
                                         f"(step {tel.steps}); its delay is a lower bound")
            t_s = float(msg.sent_s)  # as network.shim.Link.judge indexes it (vt * step_ms / 1000)
            if by != "seq":
                if t_s in seen_t:
                    info["notes"].append(f"{link} seq {seq}: sent at the same time as the one before; a trace by "
                                         "time keeps the first")
                    continue
                seen_t.add(t_s)
            rows.append(_row(link, None if lost else delay, by, seq, t_s))
            count += 1
            lost_count += int(lost)
        if realtime and link == "downlink":
            count += _unanswered(run, tel.steps, step_ms, by, rows, info)
        info[link] = {"rows": count, "lost": lost_count}
    return rows, info


def _row(link: str, delay_ms: float | None, by: str, seq: int, t_s: float) -> dict:
    """One trace row: a delay (None: lost), indexed by ``seq`` or by the send time ``t_s`` (``by``)."""
    row = {"link": link, "delay_ms": "" if delay_ms is None else repr(delay_ms), "lost": int(delay_ms is None)}
    if by == "seq":
        row["seq"] = seq
    else:
        row["t_s"] = repr(t_s)
    return row


def _unanswered(run, steps: int, step_ms: float, by: str, rows: list[dict], info: dict) -> int:
    """Real time: a row for the answer still being computed when the run ended (rows added).

    The last measurement the controller was given may have no plan in the recording at all
    (seen: a decision at a state far outside the feasible region, a least-violation solve
    longer than what was left of a 2 ms-period run). A replay's controller answers it, and
    without a row that answer would take the trace's first row (a trace repeats past its
    end) and take force at once; its row is a delay to past the run's end, as for a plan still
    on its way (the next downlink seq; by time, the measurement's send time, when the replay's
    controller sends it). Only the last measurements can be so: the controller answers in order.
    """
    answered = {int(msg.answers) for msg in run.messages("downlink")}
    delivered = [msg for msg in run.messages("uplink") if msg.status == "delivered"]
    last = max(answered, default=-1)
    added = 0
    for msg in delivered:
        if int(msg.seq) in answered:
            continue
        if int(msg.seq) < last:
            first = info["exact_until_step"]
            info["exact_until_step"] = int(msg.step) if first is None else min(first, int(msg.step))
            info["notes"].append(f"uplink seq {msg.seq}: delivered but never answered, before later answers: a "
                                 f"replay parts from the run at step {msg.step}")
            continue
        seq = len(run.messages("downlink")) + added
        rows.append(_row("downlink", (steps - int(msg.step)) * step_ms, by, seq, float(msg.sent_s)))
        added += 1
        info["notes"].append(f"uplink seq {msg.seq}: not answered before the run's end (step {steps}); its answer's "
                             f"row (downlink seq {seq}) is a delay past the end")
    return added


def write_trace(path: str | Path, rows: list[dict], info: dict, source: str) -> Path:
    """Write the rows as a trace file (CSV with a header and ``#`` comment lines).

    Parameters
    ----------
    path : str or Path
    rows : list of dict
    info : dict
        As :func:`trace_rows` returns it (named in the comment lines).
    source : str
        The recording it was taken from.

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["link", info["by"], "delay_ms", "lost"]
    how = ("the shim's delays and losses" if info["mode"] != "realtime" else
           "losses from the shim; delays: the measured round trip on the downlink, in whole steps")
    with open(path, "w", newline="", encoding="utf-8") as fh:
        fh.write(f"# ncs trace of {source}: run {info['run_id']} ({info['mode']}), scenario {info['scenario']}\n")
        fh.write(f"# {how}; delays in ms of the scenario's time; replay with network.trace (docs/traces.md)\n")
        w = csv.DictWriter(fh, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return path


def cmd_trace(args: argparse.Namespace) -> int:
    """``ncs trace``: read the recording, write the trace, say what it holds (exit 0; 2 for bad input)."""
    from recordings.mcap_io import read_recording

    src = recording_path(args.recording)
    try:
        rec = read_recording(src)
    except (OSError, ValueError) as exc:
        raise UsageError(f"{src}: cannot read the recording: {exc}") from None
    rows, info = trace_rows(rec.stream(), args.by)
    if not rows:
        raise UsageError(f"{src}: no message on either link: nothing to trace")
    if not rec.complete:
        info["notes"].insert(0, f"the recording is truncated ({rec.error}); traced what is intact")
    out = write_trace(args.out, rows, info, src.name)
    info["out"] = str(out)
    if args.json:
        print(json.dumps(info))
    else:
        for note in info["notes"]:
            print(f"ncs trace: note: {note}", file=sys.stderr)
        up, down = info["uplink"], info["downlink"]
        print(f"{out}: {up['rows']} uplink rows ({up['lost']} lost), {down['rows']} downlink rows "
              f"({down['lost']} lost) from a {info['mode']} run" +
              (f", {info['late_plans']} late plans" if info["mode"] == "realtime" else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``trace`` verb to the ``ncs`` command's sub-parsers."""
    p = sub.add_parser("trace", help="a recording's per-message delays and losses as a trace file (network.trace)",
                       description="Extract the delays and losses a run's network gave each message into a CSV "
                                   "trace that network.trace replays deterministically (docs/traces.md).")
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="the trace file to write")
    p.add_argument("--by", choices=sorted(BY), default="seq",
                   help="index the rows by sequence number (default) or by send time (column t_s)")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=cmd_trace)
