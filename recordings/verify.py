"""Recordings as regression tests: re-drive a fresh controller and plant from a recording.

:func:`verify_messages` takes the messages of one recording, ``(topic, log_time_ns, message)``
as :mod:`recordings.mcap_io` yields them in file order, and checks four things:

* ``controller``: the scenario is rebuilt from the recording's metadata
  (:func:`scenario_from_dict`, not today's defaults); every measurement the shim delivered to
  the controller is fed to a fresh controller in recorded order, and each plan it produces is
  compared with the plan recorded as sent on ``tx/downlink`` (exactly, or within a tolerance);
* ``plant``: the plant is re-simulated from the recorded initial state, inputs and
  disturbances and its states are compared with the telemetry; the recorded disturbances are
  compared with the seed's realisation, every applied input with the plan it came from, and
  every measurement with the state it claims to be;
* ``network``: every delivery and every drop has its send, the shim's verdicts (delivered or
  dropped, delay, delivery time, late) are those its seeded models draw, and no message is
  delivered before its delay;
* ``recording``: the counts of recorded messages equal the shim's counters, and log times are
  monotone per channel.

The result is a :class:`VerifyResult` holding the first divergence of each check; its
:attr:`~VerifyResult.first` is the earliest in virtual time: time, topic, field, recorded
value, replayed value. Pure: no I/O (the CLI, :mod:`network.cli.verify`, reads the file).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from controller.errors import InputError
from controller.scenario import Scenario, ScenarioError, scenario_from_mapping
from controller.registry import build_controller
from network.messages import FORMAT_VERSION, design_message, plan_to_wire
from network.shim import links_from_network
from recordings.run_data import LINKS, RunMessages, telemetry_from_batches
from recordings.verify_triggers import check_trigger_instants
from controller.settings import NetworkSettings
from plant.loop import fallback_input

# Recording format versions this verifier understands (docs/recording-format.md). A recording
# without a version is from before versioning (format 0) and is refused.
SUPPORTED_FORMAT_VERSIONS = (FORMAT_VERSION,)

CHECKS = ("recording", "network", "controller", "plant", "trigger")


class RecordingError(InputError):
    """A recording that cannot be verified at all (no metadata, unknown format version)."""


@dataclass(frozen=True)
class Divergence:
    """Where a recording and its replay first disagree.

    Parameters
    ----------
    check : str
        One of :data:`CHECKS`.
    time : float
        Virtual time in steps (the step of a state, the delivery time of a measurement).
    topic : str
        The recording's channel that holds the recorded value.
    field : str
        Path inside the message, e.g. ``plan.inputs[2][0]`` or ``x[41][1]``.
    recorded, replayed : Any
        The two values (JSON-like).
    detail : str
        One sentence of context.
    """

    check: str
    time: float
    topic: str
    field: str
    recorded: Any
    replayed: Any
    detail: str = ""

    def line(self) -> str:
        """The divergence in one line, for the CLI."""
        return (f"{self.check}: t={_fmt_time(self.time)} topic={self.topic} field={self.field} "
                f"recorded={_short(self.recorded)} replayed={_short(self.replayed)}"
                + (f" ({self.detail})" if self.detail else ""))


@dataclass
class VerifyResult:
    """What :func:`verify_messages` found.

    Parameters
    ----------
    divergences : list of Divergence
        The first divergence of each check that failed.
    counts : dict
        What was compared: ``plans``, ``states``, ``deliveries``, ``drops``, ``channels``, ...
    incomplete : bool
        The recording ends early (truncated file, or telemetry short of the run's steps):
        only its intact prefix was verified.
    notes : list of str
        Facts worth a line that are not divergences (incomplete prefix, fallbacks unchecked).
    tolerance : float
        Absolute tolerance used for floats (0.0: exact).
    """

    divergences: list[Divergence] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    incomplete: bool = False
    notes: list[str] = field(default_factory=list)
    tolerance: float = 0.0

    @property
    def ok(self) -> bool:
        """True when every check agrees (an incomplete recording can still be ok)."""
        return not self.divergences

    @property
    def first(self) -> Divergence | None:
        """The earliest divergence in virtual time (ties: in the order of :data:`CHECKS`)."""
        if not self.divergences:
            return None
        return min(self.divergences, key=lambda d: (d.time, CHECKS.index(d.check)))


def _fmt_time(t: float) -> str:
    return str(int(t)) if float(t).is_integer() else f"{t:.6g}"


def _short(v: Any, limit: int = 120) -> str:
    s = repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


# -- the scenario from the recording's metadata ---------------------------------------------------
def scenario_from_dict(d: dict) -> Scenario:
    """Rebuild a :class:`Scenario` from :meth:`Scenario.to_dict` output (recorded metadata).

    :func:`controller.scenario.scenario_from_mapping` does most of it; one thing does not
    round-trip through it, and is repaired here: ``Gamma`` of a controller without low gains
    is written as ``[]``, which the mapping reads as a 1x0 matrix; it is the 0x0 matrix.

    Raises
    ------
    RecordingError
        When the recorded scenario is not valid (the message names the field).
    """
    data = dict(d)
    if isinstance(data.get("Gamma"), list) and np.asarray(data["Gamma"], float).size == 0:
        data["Gamma"] = np.zeros((0, 0))
    try:
        scn = scenario_from_mapping(data)
    except ScenarioError as exc:
        raise RecordingError(f"the recorded scenario does not load: {exc}") from None
    return scn


# -- comparison of JSON-like values ----------------------------------------------------------------
def first_difference(recorded: Any, replayed: Any, path: str, tol: float) -> tuple[str, Any, Any] | None:
    """The first ``(path, recorded, replayed)`` where two JSON-like values differ, or None.

    Numbers agree when equal (``tol == 0``) or within ``tol`` absolutely; integers, strings,
    booleans and the structure (keys, lengths) must agree exactly.
    """
    if isinstance(recorded, dict) and isinstance(replayed, dict):
        for k in sorted(set(recorded) | set(replayed)):
            if k not in recorded or k not in replayed:
                return (f"{path}.{k}", recorded.get(k, "<absent>"), replayed.get(k, "<absent>"))
            d = first_difference(recorded[k], replayed[k], f"{path}.{k}", tol)
            if d:
                return d
        return None
    if isinstance(recorded, list) and isinstance(replayed, list):
        if len(recorded) != len(replayed):
            return (f"{path} (length)", len(recorded), len(replayed))
        for i, (a, b) in enumerate(zip(recorded, replayed)):
            d = first_difference(a, b, f"{path}[{i}]", tol)
            if d:
                return d
        return None
    if isinstance(recorded, bool) or isinstance(replayed, bool) or isinstance(recorded, str) \
            or isinstance(replayed, str) or recorded is None or replayed is None:
        return None if recorded == replayed and type(recorded) is type(replayed) else (path, recorded, replayed)
    if isinstance(recorded, (int, float)) and isinstance(replayed, (int, float)):
        if recorded == replayed:
            return None
        if tol > 0 and math.isfinite(recorded) and math.isfinite(replayed) and abs(recorded - replayed) <= tol:
            return None
        return (path, recorded, replayed)
    return (path, recorded, replayed)


def _array_difference(rec: np.ndarray, rep: np.ndarray, tol: float) -> tuple[tuple[int, ...], float, float] | None:
    """First index (row-major) where two equal-shape arrays differ beyond ``tol``."""
    bad = np.abs(rec - rep) > tol if tol > 0 else rec != rep
    if not np.any(bad):
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return idx, float(rec[idx]), float(rep[idx])


# -- the recording, sorted out ---------------------------------------------------------------------
# The messages of one run by role, as decoded (the one reading of a recording's messages, which
# analysis and replay build on too); the checks below compare them field by field.
_Recording = RunMessages


def _check_schemas(schemas: dict[str, dict]) -> None:
    """Refuse a recording whose embedded message schemas are not this ncs's (another format)."""
    from network.messages import SCHEMAS

    for name in sorted(schemas):
        ours = SCHEMAS.get(name)
        if ours is None:
            raise RecordingError(f"the recording has messages of type {name!r}, which this ncs does not know: "
                                 "it was written by another version of ncs; verify it with that version or re-record it")
        recorded = json.loads(json.dumps(schemas[name], sort_keys=True))
        if recorded != json.loads(json.dumps(ours, sort_keys=True)):
            diff = first_difference(recorded, json.loads(json.dumps(ours)), name, 0.0)
            where = diff[0] if diff else name
            raise RecordingError(f"the recording's schema of {name!r} messages differs from this ncs's (at {where}): "
                                 "it is of another format version; re-record it (`ncs golden regenerate` for the goldens)")


def _check_format(meta: dict, format_version: int | None, schemas: dict[str, dict] | None) -> None:
    if schemas is not None:
        _check_schemas(schemas)
    version = format_version if format_version is not None else meta.get("format_version")
    if version is None and schemas is not None:
        return  # unversioned, but its embedded schemas are exactly ours: format 1
    if version is None:
        raise RecordingError(
            "the recording states no format version (written before versioned recordings, format 0); "
            f"this ncs verifies formats {', '.join(map(str, SUPPORTED_FORMAT_VERSIONS))}: re-record it "
            "(`python -m recordings.make_golden` for the golden set)")
    try:
        v = int(version)
    except (TypeError, ValueError):
        raise RecordingError(f"the recording's format version {version!r} is not an integer") from None
    if v not in SUPPORTED_FORMAT_VERSIONS:
        raise RecordingError(
            f"the recording is format version {v}; this ncs verifies formats "
            f"{', '.join(map(str, SUPPORTED_FORMAT_VERSIONS))}: "
            + ("re-record it with this version" if v < max(SUPPORTED_FORMAT_VERSIONS)
               else "use the ncs that wrote it"))


# -- the checks --------------------------------------------------------------------------------------
def _check_recording(rec: _Recording, res: VerifyResult) -> Divergence | None:
    """Log times monotone per channel; counts of recorded messages equal the shim's counters."""
    res.counts["channels"] = len(rec.log_times)
    for topic, times in sorted(rec.log_times.items()):
        for i in range(1, len(times)):
            if times[i] < times[i - 1]:
                return Divergence("recording", times[i - 1] / 1e9 / _dt_or_one(rec), topic,
                                  f"log_time[{i}]", times[i - 1], times[i],
                                  "log times go backwards on this channel")
    for topic, seq, log_ns in rec.duplicates:
        return Divergence("recording", log_ns / 1e9 / _dt_or_one(rec), topic, f"seq={seq}", "one message",
                          "two messages", "a sequence number is recorded twice on this channel")
    shim = rec.reports.get("shim")
    if shim is None:
        res.notes.append("no shim report in the recording: counts not compared with the shim's counters")
        return None
    topic, data = shim
    for link in LINKS:
        counters = data.get(link, data.get("links", {}).get(link)) if isinstance(data, dict) else None
        if not isinstance(counters, dict):
            return Divergence("recording", math.inf, topic, f"data.{link}", "<absent>",
                              "per-link counters", "the shim report has no counters for this link")
        recorded = {"sent": len(rec.tx[link]), "delivered": len(rec.rx[link]), "dropped": len(rec.drops[link])}
        for name, count in recorded.items():
            if name in counters and int(counters[name]) != count:
                return Divergence("recording", math.inf, topic, f"data.{link}.{name}", int(counters[name]),
                                  count, "shim counter (recorded) vs messages in the recording (replayed)")
    return None


def _dt_or_one(rec: _Recording) -> float:
    try:
        return float(rec.meta["scenario"]["sampling_period_s"])  # type: ignore[index]
    except (TypeError, KeyError, ValueError):
        return 1.0


def _check_network(rec: _Recording, scn: Scenario, seed: int, network: dict, tol: float,
                   complete: bool, res: VerifyResult) -> Divergence | None:
    """Every delivery/drop has its send; the shim's verdicts are its seeded models' draws."""
    try:
        links = links_from_network(network, seed, scn.sampling_period_s)
    except ValueError as exc:
        raise RecordingError(f"the recorded network settings do not load: {exc}") from None
    eps = max(tol, 1e-9)
    res.counts["deliveries"] = sum(len(rec.rx[k]) for k in LINKS)
    res.counts["drops"] = sum(len(rec.drops[k]) for k in LINKS)
    for link in LINKS:
        model = links[link]
        last_tx_ns = max((item[1] for item in rec.tx[link].values()), default=-1)
        for table, what in ((rec.rx[link], "delivery"), (rec.drops[link], "drop")):
            for seq, (topic, log_ns, _msg) in sorted(table.items()):
                if seq not in rec.tx[link] and not (not complete and log_ns >= last_tx_ns):
                    # (a file cut at a chunk boundary may hold a delivery whose send, logged at
                    # the same virtual time, was in the lost chunk)
                    return Divergence("network", log_ns / 1e9 / scn.sampling_period_s, topic, f"seq={seq}",
                                      f"a {what}", "no send", f"a {link} {what} without its send on tx/{link}")
        for seq in sorted(rec.tx[link]):
            tx_topic, tx_ns, tx = rec.tx[link][seq]
            vt = float(tx["vt"])
            verdict = model.judge(seq, vt, 0)
            delivered = rec.rx[link].get(seq)
            dropped = rec.drops[link].get(seq)
            if delivered is None and dropped is None:
                if complete:
                    return Divergence("network", vt, tx_topic, f"seq={seq}", "neither delivered nor dropped",
                                      "delivered" if verdict.delivered else "dropped",
                                      "the shim's verdict on this message is missing")
                continue
            if delivered is not None and dropped is not None:
                return Divergence("network", vt, tx_topic, f"seq={seq}", "delivered and dropped",
                                  "delivered" if verdict.delivered else "dropped", "two verdicts for one message")
            if dropped is not None and verdict.delivered:
                return Divergence("network", vt, dropped[0], f"seq={seq}", "dropped", "delivered",
                                  "the loss model does not drop this message")
            if delivered is not None and not verdict.delivered:
                return Divergence("network", vt, delivered[0], f"seq={seq}", "delivered", "dropped",
                                  f"the loss model drops this message ({verdict.drop_model})")
            if delivered is None:
                continue
            rx_topic, rx_ns, rx = delivered
            body = {k: v for k, v in rx.items() if k not in ("type", "hop")}
            sent = {k: v for k, v in tx.items() if k != "type"}
            d = first_difference(sent, body, "", 0.0)
            if d:
                return Divergence("network", vt, rx_topic, f"seq={seq}{d[0]}", d[1], d[2],
                                  "the delivered message differs from the one sent")
            hop = rx["hop"]
            if float(hop["vt_delivered"]) < vt + float(hop["delay_ms"]) / model.step_ms - eps:
                return Divergence("network", vt, rx_topic, f"seq={seq}.hop.vt_delivered", hop["vt_delivered"],
                                  vt + float(hop["delay_ms"]) / model.step_ms, "delivered before its delay")
            if rx_ns < tx_ns:
                return Divergence("network", vt, rx_topic, f"seq={seq} log_time", rx_ns, tx_ns,
                                  "delivery logged before its send")
            expect = {"delay_ms": verdict.delay_ms, "vt_delivered": verdict.vt_delivered, "late": verdict.late}
            d = first_difference(hop, expect, f"seq={seq}.hop", tol)
            if d:
                return Divergence("network", vt, rx_topic, d[0], d[1], d[2], "not what the shim's delay model draws")
    return None


def _check_controller(rec: _Recording, scn: Scenario, tol: float, incomplete: bool,
                      res: VerifyResult, build: Callable[[Scenario], Any]) -> Divergence | None:
    """Feed the delivered measurements to a fresh controller; compare its plans with tx/downlink.

    The controller is called as in the controller node, ``ctrl.step(t, x, u_ahead)`` with the
    recorded ``u_ahead`` (wrapped as there when ``compensate_steps >= 1``,
    :func:`controller.delay.compensated`).
    """
    from controller.guard import protected

    try:
        ctrl = protected(scn, build(scn))
    except ScenarioError as exc:
        raise RecordingError(f"the recorded scenario does not load: {exc}") from None
    d = _check_design(rec, ctrl, tol)
    if d is not None:
        return d
    sent_by_answer: dict[int, tuple[str, int, dict]] = {}
    for seq, item in rec.tx["downlink"].items():
        sent_by_answer.setdefault(int(item[2]["answers"]), item)
    compared = 0
    order = rec.rx_order["uplink"]
    last_answered = max((i for i, seq in enumerate(order) if seq in sent_by_answer), default=-1)
    for pos, seq in enumerate(order):
        topic, _ns, meas = rec.rx["uplink"][seq]
        when = float(meas["hop"]["vt_delivered"])
        sent = sent_by_answer.get(seq)
        if sent is None and incomplete and pos > last_answered:
            break  # the recording ends before the controller's answer
        decision = ctrl.step(int(meas["t"]), np.asarray(meas["x"], dtype=float),
                             np.asarray(meas["u_ahead"], dtype=float).reshape(-1, scn.m))
        if sent is None:
            plan_topic = topic.replace("/rx/uplink/", "/tx/downlink/").replace("/measurement", "/plan")
            return Divergence("controller", when, plan_topic, f"answers={seq}", "no plan", "a plan",
                              f"no plan was recorded for the measurement of step {meas['t']}")
        plan_topic, _pns, plan_msg = sent
        replayed = {"vt": when, "plan": plan_to_wire(decision.plan)}
        d = first_difference({"vt": plan_msg["vt"], "plan": plan_msg["plan"]}, replayed, "", tol)
        compared += 1
        if d:
            d = (d[0].lstrip("."), d[1], d[2])
            return Divergence("controller", when, plan_topic, f"seq={plan_msg['seq']}:{d[0]}", d[1], d[2],
                              f"plan answering the measurement of step {meas['t']}")
    res.counts["plans"] = compared
    answered = set(rec.rx_order["uplink"])
    for seq, (topic, _ns, plan_msg) in sorted(rec.tx["downlink"].items()):
        if int(plan_msg["answers"]) not in answered:
            return Divergence("controller", float(plan_msg["vt"]), topic, f"seq={seq}.answers",
                              plan_msg["answers"], "no delivered measurement",
                              "a plan answers a measurement the controller never received")
    return None


def _check_design(rec: _Recording, ctrl: Any, tol: float) -> Divergence | None:
    """The recorded trigger tables (the design message) are the fresh controller's, field by field."""

    replayed = design_message("controller", ctrl.trigger_tables())["tables"]
    if rec.design is None:
        if not rec.tx["downlink"]:
            return None  # no plan was sent: neither was the design
        topic = f"ncs/{rec.runs[0]}/controller/design" if rec.runs else "controller/design"
        return Divergence("controller", 0.0, topic, "tables", "<absent>", "the trigger tables" if replayed else None,
                          "no design message: the plans' trigger sets cannot be rebuilt")
    d = first_difference(rec.design.get("tables"), replayed, "tables", tol)
    if d:
        return Divergence("controller", float(rec.design.get("vt", 0.0)), rec.design_topic, d[0], d[1], d[2],
                          "the trigger tables of the design message")
    return None


def _telemetry(rec: _Recording, n: int, m: int) -> dict[str, Any]:
    """The intact prefix of the plant's telemetry (:func:`recordings.run_data.telemetry_from_batches`)."""
    tel = telemetry_from_batches(rec.telemetry, n, m)
    return {"T": tel.steps, "x": tel.x, "u": tel.u, "w": tel.w, "source": tel.source, "plan_t": tel.plan_t}


def _check_plant(rec: _Recording, scn: Scenario, seed: int, network: dict, tel: dict, tol: float,
                 res: VerifyResult) -> Divergence | None:
    """Re-simulate the plant from the recorded x(0), u and w; check w, u and measurements.

    The states with the plant's own :meth:`~controller.protocols.Plant.transition`; the
    fallback steps with the loop's rule, :func:`plant.loop.fallback_input`.
    """
    from plant.simulation import disturbance_sequence, make_plant

    T, x, u, w = tel["T"], tel["x"], tel["u"], tel["w"]
    topic = rec.telemetry_topic or "plant/telemetry"
    res.counts["states"] = T
    if T == 0:
        return None
    d = _array_difference(x[0], np.asarray(scn.x0, float), tol)
    if d:
        return Divergence("plant", 0, topic, f"x[0][{d[0][0]}]", d[1], d[2], "initial state is not the scenario's x0")
    w_seed = disturbance_sequence(scn, seed, T)
    d = _array_difference(w, w_seed, tol)
    if d:
        return Divergence("plant", d[0][0], topic, f"w[{d[0][0]}][{d[0][1]}]", d[1], d[2],
                          f"disturbance is not the realisation of seed {seed}")
    plant = make_plant(scn, seed)
    for t in range(min(T, x.shape[0] - 1)):
        nxt = plant.transition(x[t], u[t], w[t])
        d = _array_difference(x[t + 1], np.asarray(nxt, float), tol)
        if d:
            return Divergence("plant", t + 1, topic, f"x[{t + 1}][{d[0][0]}]", d[1], d[2],
                              f"state after applying u[{t}] and w[{t}] to x[{t}]")
    plans = {int(msg["plan"]["t"]): msg["plan"] for _topic, _ns, msg in rec.rx["downlink"].values()}
    fallbacks = 0
    rule = NetworkSettings.from_mapping(network).fallback
    for t in range(T):
        if tel["source"][t] != "plan":
            fallbacks += 1
            # the plant's declared fallback, as plant.loop.PlantLoop applies it
            held = fallback_input(rule, u[t - 1] if t > 0 else np.zeros(scn.m))
            d = _array_difference(u[t], held, tol)
            if d:
                return Divergence("plant", t, topic, f"u[{t}][{d[0][0]}]", d[1], d[2],
                                  f"fallback {rule!r} applied at this step")
            continue
        p = int(tel["plan_t"][t])
        body = plans.get(p)
        i = t - p
        if body is None or not 0 <= i < len(body["inputs"]):
            return Divergence("plant", t, topic, f"plan_t[{t}]", p, "a delivered plan covering this step",
                              "the input applied is from a plan the plant never received")
        d = _array_difference(u[t], np.asarray(body["inputs"][i], float), tol)
        if d:
            return Divergence("plant", t, topic, f"u[{t}][{d[0][0]}]", d[1], d[2],
                              f"input {i} of the plan of step {p}")
    res.counts["fallback_steps"] = fallbacks
    for link_seq, (mtopic, _ns, meas) in sorted(rec.tx["uplink"].items()):
        t = int(meas["t"])
        if t >= x.shape[0]:
            continue
        d = _array_difference(np.asarray(meas["x"], float), x[t], tol)
        if d:
            return Divergence("plant", t, mtopic, f"seq={link_seq}.x[{d[0][0]}]", d[1], d[2],
                              f"measurement is not the state x[{t}] of the telemetry")
        # delay-aware loop: no plan answering this measurement (nor any other) can take force
        # before t + d, so u_ahead must be exactly the inputs then applied
        for k, ua in enumerate(meas.get("u_ahead", [])):
            if t + k >= T:
                break
            d = _array_difference(np.asarray(ua, float), u[t + k], tol)
            if d:
                return Divergence("plant", t + k, mtopic, f"seq={link_seq}.u_ahead[{k}][{d[0][0]}]", d[1], d[2],
                                  f"u_ahead is not the input u[{t + k}] the plant applied")
    return None


def verify_messages(
    messages: Iterable[tuple[str, int, Any]],
    *,
    tolerance: float = 0.0,
    truncated: bool = False,
    format_version: int | None = None,
    schemas: dict[str, dict] | None = None,
    build: Callable[[Scenario], Any] = build_controller,
) -> VerifyResult:
    """Verify one recording's messages (see the module docstring for what is checked).

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
        ``(topic, log_time_ns, decoded message[, payload bytes])`` in the order they are in
        the file (:meth:`recordings.mcap_io.Recording.stream`).
    tolerance : float
        Absolute tolerance on floats; 0.0 (the default) means exact equality.
    truncated : bool
        The reader found the file cut short (no footer / incomplete chunk).
    format_version : int, optional
        The version the file's own metadata states; else the meta message's ``format_version``.
    schemas : dict, optional
        The JSON schemas embedded in the file, by message type: each must equal today's
        declaration (:data:`network.messages.SCHEMAS`), else the recording is of another
        format. An unversioned recording is accepted only with its schemas.
    build : callable, optional
        Builds the fresh controller from the recorded scenario (the registry's
        :func:`~controller.registry.build_controller` by default; the CLI passes one that
        reuses the design cache).

    Raises
    ------
    RecordingError
        When the recording holds no metadata, an unsupported format version, or a scenario
        that does not load.
    """
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    rec = RunMessages(messages)
    if rec.meta is None or not isinstance(rec.meta.get("scenario"), dict):
        raise RecordingError("the recording has no run metadata (ncs/<run>/meta with the scenario): "
                             "was it written by `ncs run`, and is its beginning intact?")
    _check_format(rec.meta, format_version, schemas)
    scn = scenario_from_dict(rec.meta["scenario"])
    seed = int(rec.meta.get("seed", scn.seed))
    network = rec.meta.get("network", scn.network)
    res = VerifyResult(tolerance=float(tolerance))
    tel = _telemetry(rec, scn.n, scn.m)
    expected = int(rec.meta.get("steps", scn.steps))
    res.incomplete = bool(truncated) or tel["T"] < expected
    if res.incomplete:
        res.notes.append(f"recording incomplete: telemetry for {tel['T']} of {expected} steps"
                         + ("; the file is truncated" if truncated else "")
                         + ": verified the intact prefix")
    found = [
        _check_recording(rec, res),
        _check_network(rec, scn, seed, network, tolerance, not res.incomplete, res),
        _check_controller(rec, scn, tolerance, res.incomplete, res, build),
        _check_plant(rec, scn, seed, network, tel, tolerance, res),
        check_trigger_instants(rec, scn, network, tel, lambda *a: Divergence("trigger", *a)),
    ]
    res.divergences = [d for d in found if d is not None]
    return res
