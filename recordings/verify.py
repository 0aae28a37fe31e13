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
import orjson

from controller.errors import InputError
from controller.scenario import Scenario, ScenarioError, scenario_from_mapping
from controller.registry import build_controller
from network.messages import FORMAT_VERSION, design_message, plan_to_wire, schema_layout
from network.shim import links_from_network
from recordings.run_data import LINKS, RunMessages, SeqSet, Telemetry
from recordings.verify_triggers import TriggerCheck
from controller.settings import NetworkSettings
from plant.loop import fallback_input
from plant.simulation import disturbance_sequence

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
        The recording ends early (truncated file, or telemetry short of the run's steps
        without the recorder saying the run was stopped): only its intact prefix was verified.
    notes : list of str
        Facts worth a line that are not divergences (incomplete prefix, fallbacks unchecked).
    tolerance : float
        Tolerance on floats (0.0: exact; else absolute below 1, relative above: :func:`within`).
    stopped_at : int or None
        The step at which the run was stopped (a signal, a node that died or hung, its
        launcher gone), when the recorder said so in a file it finished whole; None otherwise.
    """

    divergences: list[Divergence] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    incomplete: bool = False
    notes: list[str] = field(default_factory=list)
    tolerance: float = 0.0
    stopped_at: int | None = None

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
def _same(recorded: Any, replayed: Any) -> bool:
    """Exactly equal as JSON: equal values of the same JSON types (C speed: ``==`` and orjson)."""
    try:
        return recorded == replayed and orjson.dumps(recorded) == orjson.dumps(replayed)
    except (TypeError, ValueError, orjson.JSONEncodeError):
        return False


def _numeric(values: list) -> np.ndarray | None:
    """A list of numbers (nested, rectangular) as an array, else None (bools, strings, ragged)."""
    try:
        a = np.asarray(values)
    except (ValueError, TypeError):
        return None
    return a if a.dtype.kind in "if" and a.size else None


def within(recorded: Any, replayed: Any, tol: float) -> Any:
    """Whether numbers (or arrays, elementwise) agree within ``tol``: ``|a - b| <= tol * max(1, |b|)``.

    Absolute below 1, relative above (``numpy.isclose`` with ``atol = rtol = tol``, symmetric in
    scale): one tolerance serves states near 0 and plan costs of 4e4 alike.
    """
    return np.abs(np.subtract(recorded, replayed)) <= tol * np.maximum(1.0, np.abs(replayed))


def first_difference(recorded: Any, replayed: Any, path: str, tol: float) -> tuple[str, Any, Any] | None:
    """The first ``(path, recorded, replayed)`` where two JSON-like values differ, or None.

    Numbers agree when equal (``tol == 0``) or when ``|a - b| <= tol * max(1, |b|)`` (:func:`within`:
    absolute below 1, relative above, as plan costs of 4e4 and states of 1e-3 both occur); integers, strings,
    booleans and the structure (keys, lengths) must agree exactly. Equal values are recognised
    at once (``==`` and their JSON); lists of numbers are compared as arrays; only where they
    differ is the structure walked to name the path.
    """
    if _same(recorded, replayed):
        return None
    return _walk(recorded, replayed, path, tol)


def _walk(recorded: Any, replayed: Any, path: str, tol: float) -> tuple[str, Any, Any] | None:
    if isinstance(recorded, dict) and isinstance(replayed, dict):
        for k in sorted(set(recorded) | set(replayed)):
            if k not in recorded or k not in replayed:
                return (f"{path}.{k}", recorded.get(k, "<absent>"), replayed.get(k, "<absent>"))
            if _same(recorded[k], replayed[k]):
                continue
            d = _walk(recorded[k], replayed[k], f"{path}.{k}", tol)
            if d:
                return d
        return None
    if isinstance(recorded, list) and isinstance(replayed, list):
        if len(recorded) != len(replayed):
            return (f"{path} (length)", len(recorded), len(replayed))
        a, b = _numeric(recorded), _numeric(replayed)
        if a is not None and b is not None and a.shape == b.shape \
                and not any(isinstance(v, bool) for v in _leaves(recorded, replayed)):
            ok = a == b
            if tol > 0:
                with np.errstate(invalid="ignore"):
                    ok |= np.isfinite(a) & np.isfinite(b) & within(a.astype(float), b.astype(float), tol)
            if ok.all():
                return None
            idx = tuple(int(i) for i in np.argwhere(~ok)[0])
            r, p = recorded, replayed
            for i in idx:
                r, p = r[i], p[i]
            return (path + "".join(f"[{i}]" for i in idx), r, p)
        for i, (a_i, b_i) in enumerate(zip(recorded, replayed)):
            if _same(a_i, b_i):
                continue
            d = _walk(a_i, b_i, f"{path}[{i}]", tol)
            if d:
                return d
        return None
    if isinstance(recorded, bool) or isinstance(replayed, bool) or isinstance(recorded, str) \
            or isinstance(replayed, str) or recorded is None or replayed is None:
        return None if recorded == replayed and type(recorded) is type(replayed) else (path, recorded, replayed)
    if isinstance(recorded, (int, float)) and isinstance(replayed, (int, float)):
        if recorded == replayed:
            return None
        if tol > 0 and math.isfinite(recorded) and math.isfinite(replayed) and within(recorded, replayed, tol):
            return None
        return (path, recorded, replayed)
    return (path, recorded, replayed)


def _leaves(*values: list):
    """The scalars of nested lists (to find booleans, which an array would turn into numbers)."""
    for v in values:
        if isinstance(v, list):
            if v and not isinstance(v[0], (list, bool)) and not any(isinstance(e, (bool, list)) for e in v):
                continue
            for e in v:
                if isinstance(e, list):
                    yield from _leaves(e)
                else:
                    yield e
        else:
            yield v


def _array_difference(rec: np.ndarray, rep: np.ndarray, tol: float) -> tuple[tuple[int, ...], float, float] | None:
    """First index (row-major) where two equal-shape arrays differ beyond ``tol``."""
    bad = ~within(rec, rep, tol) if tol > 0 else rec != rep
    if not np.any(bad):
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return idx, float(rec[idx]), float(rep[idx])


def _check_schemas(schemas: dict[str, dict]) -> None:
    """Refuse a recording whose embedded message schemas are not this ncs's (another format)."""
    from network.messages import SCHEMAS

    for name in sorted(schemas):
        ours = SCHEMAS.get(name)
        if ours is None:
            raise RecordingError(f"the recording has messages of type {name!r}, which this ncs does not know: "
                                 "it was written by another version of ncs; verify it with that version or re-record it")
        recorded = schema_layout(json.loads(json.dumps(schemas[name], sort_keys=True)))
        if not isinstance(schemas[name], dict) or recorded != schema_layout(json.loads(json.dumps(ours, sort_keys=True))):
            diff = first_difference(recorded, schema_layout(json.loads(json.dumps(ours))), name, 0.0)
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


def _beyond(rec: np.ndarray, rep: np.ndarray, tol: float) -> tuple[int, int] | None:
    """First (row, column) where two (k, d) arrays differ beyond ``tol`` (as :func:`_array_difference`)."""
    bad = ~within(rec, rep, tol) if tol > 0 else rec != rep
    if not bad.any():
        return None
    r, c = np.argwhere(bad)[0]
    return int(r), int(c)


def _value(v: Any) -> Any:
    """``v()`` for a callable (what a streaming reader knows only as it reads), else ``v``."""
    return v() if callable(v) else v


class _Candidate:
    """The first divergence of one check, by a key (a sequence number, a step, a position)."""

    def __init__(self) -> None:
        self.key: Any = None
        self.div: Divergence | None = None

    def offer(self, key: Any, div: Divergence) -> None:
        if self.div is None or key < self.key:
            self.key, self.div = key, div


class _Verifier(RunMessages):
    """The checks of :func:`verify_messages`, run as the messages are read (one pass).

    Built on :class:`recordings.run_data.RunMessages`'s sorting of messages by role; what is
    kept is the telemetry's arrays, a bit per sequence number, and the messages in flight (a
    measurement until its plan and its state are read, a send until its delivery or drop),
    never the whole recording. Messages read before the run metadata wait for it.
    """

    def __init__(self, *, tolerance: float, truncated: bool, format_version: Any,
                 schemas: Any, build: Callable[[Scenario], Any], factory: str | None = None,
                 recorded_factory: Any = None) -> None:
        self.tol, self.truncated, self.format_version, self.schemas, self.build = (
            tolerance, truncated, format_version, schemas, build)
        self.factory, self.recorded_factory = factory, recorded_factory
        self.factory_note: str | None = None
        self.ready = False
        self.early: list[tuple] = []  # messages before the metadata
        super().__init__(plans="headers")

    # -- start: the metadata ------------------------------------------------------------------
    def add(self, topic: str, log_time_ns: int, msg: Any, nbytes: int | None = None) -> None:
        """Sort one message in (before the metadata: kept until it arrives)."""
        if not self.ready:
            if isinstance(msg, dict) and msg.get("type") == "meta" and isinstance(msg.get("scenario"), dict):
                self._start(msg)
                self.ready = True
                early, self.early = self.early, []
                super().add(topic, log_time_ns, msg, nbytes)
                for item in early:
                    super().add(*item)
                return
            self.early.append((topic, log_time_ns, msg, nbytes))
            return
        super().add(topic, log_time_ns, msg, nbytes)

    def _check_factory(self, recorded: str | None) -> None:
        """Refuse to re-solve a run whose controller came from ``--controller-factory`` with another.

        Without this the scenario's controller is re-driven and the recording "diverges" at its
        first design message, which says nothing about the run. The factory a recording names
        is not run by itself (a file names code, it does not get to run it): the caller passes
        the one to verify with, and a different one than the run's is said in a note.
        """
        if recorded and self.factory is None:
            raise RecordingError(factory_refusal(recorded, "verify it with `ncs verify"))
        if self.factory is not None and self.factory != recorded:
            self.factory_note = (f"re-solved with --controller-factory {self.factory}; the run's controller was "
                                 + (recorded if recorded else "the scenario's"))

    def _start(self, meta: dict) -> None:
        from controller.guard import protected
        from plant.simulation import make_plant

        self.meta = meta
        _check_format(meta, _value(self.format_version), _value(self.schemas))
        self._check_factory(_value(self.recorded_factory))
        self.scn = scn = scenario_from_dict(meta["scenario"])
        self.seed = int(meta.get("seed", scn.seed))
        self.network = meta.get("network", scn.network)
        self.dt = float(scn.sampling_period_s)
        try:
            self.models = links_from_network(self.network, self.seed, scn.sampling_period_s)
        except ValueError as exc:
            raise RecordingError(f"the recorded network settings do not load: {exc}") from None
        self.rule = NetworkSettings.from_mapping(self.network).fallback
        try:
            self.ctrl = protected(scn, self.build(scn))
        except ScenarioError as exc:
            raise RecordingError(f"the recorded scenario does not load: {exc}") from None
        self.plant = make_plant(scn, self.seed)
        self.triggers = TriggerCheck(scn, self.network, meta.get("mode"), lambda *a: Divergence("trigger", *a))
        # recording: distinct seqs per link and table; network: sends and verdicts in flight
        self.n_tx = {k: 0 for k in LINKS}
        self.n_rx = {k: 0 for k in LINKS}
        self.n_drop = {k: 0 for k in LINKS}
        self.drop_seen = {k: SeqSet() for k in LINKS}
        self.tx_distinct = {k: SeqSet() for k in LINKS}
        self.last_tx_ns = {k: -1 for k in LINKS}
        self.tx_wait: dict[str, dict[int, tuple]] = {k: {} for k in LINKS}  # seq -> (topic, ns, msg) awaiting its fate
        self.rx_wait: dict[str, dict[int, tuple]] = {k: {} for k in LINKS}  # deliveries before their send
        self.drop_wait: dict[str, dict[int, tuple]] = {k: {} for k in LINKS}  # drops before their send
        self.fate: dict[str, dict[int, str]] = {k: {} for k in LINKS}  # "rx"/"drop" of a send not yet seen
        self.delivered_seen = {k: SeqSet() for k in LINKS}
        self.net_orphan = _Candidate()  # (table, seq)
        self.net_tx = _Candidate()  # seq order (per link: uplink first)
        # controller: measurements delivered, their replayed plan until the recorded one
        self.pos = 0
        self.replayed: dict[int, tuple] = {}  # uplink seq -> (pos, replayed plan, rx topic, step, vt)
        self.answered: dict[int, tuple] = {}  # uplink seq -> the first plan sent answering it (before its delivery)
        self.answered_seen = SeqSet()
        self.plan_orphans: list[tuple] = []  # plans whose measurement was not (yet) delivered
        self.last_answered = -1
        self.compared = 0
        self.ctrl_first = _Candidate()  # by position of the measurement
        # plant: delivered plans' inputs by plan step, measurements until their states are read
        self.inputs: dict[int, np.ndarray] = {}
        self.inputs_end: list[tuple[int, int]] = []
        self.meas_wait: list[tuple] = []  # (seq, t, x, u_ahead, topic)
        self.last_meas_step = -1  # the step of the last measurement recorded (where a cut-short run's hops end)
        self.stopped: dict | None = None  # the recorder's "stopped" event: where and why the run was stopped
        self.meas_first = _Candidate()
        self.x_first = _Candidate()
        self.u_first = _Candidate()
        self.fallbacks = 0
        self.checked = 0  # steps whose transition and input are checked
        self.w_seed = disturbance_sequence(scn, self.seed, max(int(meta.get("steps", scn.steps)), 1))

    # -- the roles --------------------------------------------------------------------------------
    def on_send(self, link: str, seq: int, topic: str, log_ns: int, msg: dict, nbytes: int) -> None:
        self.last_tx_ns[link] = max(self.last_tx_ns[link], log_ns)
        if seq in self.tx_distinct[link]:
            return  # a repeat: the recording check names it (RunMessages.add lists it as a duplicate)
        self.n_tx[link] += 1
        self.tx_distinct[link].add(seq)
        if link == "uplink":
            self.last_meas_step = max(self.last_meas_step, int(msg["t"]))
            self.triggers.measurement(seq, topic, msg)
            self.meas_wait.append((seq, int(msg["t"]), np.asarray(msg["x"], float),
                                   np.asarray(msg.get("u_ahead", []), float), topic))
        else:
            self._plan_sent(seq, topic, log_ns, msg)
        if seq in self.rx_wait[link]:
            self._judge(link, seq, (topic, log_ns, msg), self.rx_wait[link].pop(seq), None)
        elif seq in self.drop_wait[link]:
            self._judge(link, seq, (topic, log_ns, msg), None, self.drop_wait[link].pop(seq))
        else:
            self.tx_wait[link][seq] = (topic, log_ns, msg)

    def on_delivery(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        if seq in self.delivered_seen[link]:
            return  # a repeat: the recording check names it
        self.n_rx[link] += 1
        self.delivered_seen[link].add(seq)
        item = (topic, log_ns, msg)
        if seq in self.drop_seen[link]:
            self._two_verdicts(link, seq, topic)
        if seq in self.tx_wait[link]:
            self._judge(link, seq, self.tx_wait[link].pop(seq), item, None)
        else:
            self.rx_wait[link][seq] = item
        if link == "uplink":
            self._measurement_delivered(seq, topic, msg)
        else:
            self.triggers.delivered_plan(msg)
            self._plan_delivered(msg)

    def on_drop(self, link: str, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        if seq not in self.drop_seen[link]:
            self.n_drop[link] += 1
        self.drop_seen[link].add(seq)
        self.triggers.drop(msg)
        item = (topic, log_ns, msg)
        if seq in self.delivered_seen[link]:
            self._two_verdicts(link, seq, topic)
        if seq in self.tx_wait[link]:
            self._judge(link, seq, self.tx_wait[link].pop(seq), None, item)
        else:
            self.drop_wait[link].setdefault(seq, item)

    def on_event(self, msg: dict) -> None:
        """The recorder's ``stopped`` event (a run stopped by a signal, a failure, its launcher
        gone): the run ends there, and the file was finished whole."""
        detail = msg.get("detail")
        if msg.get("node") == "recorder" and msg.get("kind") == "stopped" and isinstance(detail, dict):
            self.stopped = detail
        super().on_event(msg)

    def on_design(self, topic: str, msg: dict) -> None:
        super().on_design(topic, msg)
        self.triggers.design(msg)

    def on_diag(self, msg: dict) -> None:
        pass  # solve times are not checked

    def on_telemetry(self, topic: str, log_ns: int, msg: dict) -> None:
        before = self.telemetry.T
        self.telemetry.add(msg)
        if self.telemetry.T > before:
            self._steps(before, self.telemetry.T)

    # -- network ------------------------------------------------------------------------------------
    def _two_verdicts(self, link: str, seq: int, topic: str) -> None:
        tx = self.tx_wait[link].get(seq)
        vt = float(tx[2]["vt"]) if tx else math.inf
        verdict = self.models[link].judge(seq, vt, 0) if tx else None
        self.net_tx.offer((LINKS.index(link), seq), Divergence(
            "network", vt, tx[0] if tx else topic, f"seq={seq}", "delivered and dropped",
            ("delivered" if verdict.delivered else "dropped") if verdict else "?", "two verdicts for one message"))

    def _judge(self, link: str, seq: int, sent: tuple, delivered: tuple | None, dropped: tuple | None) -> None:
        """A send and its fate: the shim's verdict is its seeded models' draw."""
        key = (LINKS.index(link), seq)
        if self.net_tx.div is not None and key > self.net_tx.key:
            return
        model, tol, eps = self.models[link], self.tol, max(self.tol, 1e-9)
        tx_topic, tx_ns, tx = sent
        vt = float(tx["vt"])
        verdict = model.judge(seq, vt, 0)
        offer = self.net_tx.offer
        if dropped is not None:
            if verdict.delivered:
                offer(key, Divergence("network", vt, dropped[0], f"seq={seq}", "dropped", "delivered",
                                      "the loss model does not drop this message"))
            return
        rx_topic, rx_ns, rx = delivered
        if not verdict.delivered:
            offer(key, Divergence("network", vt, rx_topic, f"seq={seq}", "delivered", "dropped",
                                  f"the loss model drops this message ({verdict.drop_model})"))
            return
        body = {k: v for k, v in rx.items() if k not in ("type", "hop")}
        sent_body = {k: v for k, v in tx.items() if k != "type"}
        d = first_difference(sent_body, body, "", 0.0)
        if d:
            offer(key, Divergence("network", vt, rx_topic, f"seq={seq}{d[0]}", d[1], d[2],
                                  "the delivered message differs from the one sent"))
            return
        hop = rx["hop"]
        if float(hop["vt_delivered"]) < vt + float(hop["delay_ms"]) / model.step_ms - eps:
            offer(key, Divergence("network", vt, rx_topic, f"seq={seq}.hop.vt_delivered", hop["vt_delivered"],
                                  vt + float(hop["delay_ms"]) / model.step_ms, "delivered before its delay"))
            return
        if rx_ns < tx_ns:
            offer(key, Divergence("network", vt, rx_topic, f"seq={seq} log_time", rx_ns, tx_ns,
                                  "delivery logged before its send"))
            return
        expect = {"delay_ms": verdict.delay_ms, "vt_delivered": verdict.vt_delivered, "late": verdict.late}
        d = first_difference(hop, expect, f"seq={seq}.hop", tol)
        if d:
            offer(key, Divergence("network", vt, rx_topic, d[0], d[1], d[2], "not what the shim's delay model draws"))

    def _network_end(self, complete: bool) -> Divergence | None:
        for i, (table, what) in enumerate(((self.rx_wait, "delivery"), (self.drop_wait, "drop"))):
            for link in LINKS:
                for seq, (topic, log_ns, _msg) in sorted(table[link].items()):
                    if not (not complete and log_ns >= self.last_tx_ns[link]):
                        # (a file cut at a chunk boundary may hold a delivery whose send, logged at
                        # the same virtual time, was in the lost chunk)
                        self.net_orphan.offer((LINKS.index(link), i, seq), Divergence(
                            "network", log_ns / 1e9 / self.dt, topic, f"seq={seq}", f"a {what}", "no send",
                            f"a {link} {what} without its send on tx/{link}"))
                        break
        if self.net_orphan.div is not None:
            return self.net_orphan.div
        if complete:
            for link in LINKS:
                for seq, (tx_topic, _ns, tx) in sorted(self.tx_wait[link].items()):
                    verdict = self.models[link].judge(seq, float(tx["vt"]), 0)
                    self.net_tx.offer((LINKS.index(link), seq), Divergence(
                        "network", float(tx["vt"]), tx_topic, f"seq={seq}", "neither delivered nor dropped",
                        "delivered" if verdict.delivered else "dropped", "the shim's verdict on this message is missing"))
                    break
        return self.net_tx.div

    # -- controller ---------------------------------------------------------------------------------
    def _measurement_delivered(self, seq: int, topic: str, meas: dict) -> None:
        """Feed the delivered measurement to the fresh controller (as the controller node does)."""
        pos, self.pos = self.pos, self.pos + 1
        if self.ctrl_first.div is not None:
            return
        when = float(meas["hop"]["vt_delivered"])
        decision = self.ctrl.step(int(meas["t"]), np.asarray(meas["x"], dtype=float),
                                  np.asarray(meas["u_ahead"], dtype=float).reshape(-1, self.scn.m))
        replayed = {"vt": when, "plan": plan_to_wire(decision.plan)}
        entry = (pos, replayed, topic, int(meas["t"]), when)
        sent = self.answered.pop(seq, None)
        if sent is not None:
            self._compare(entry, sent)
        else:
            self.replayed[seq] = entry

    def _plan_sent(self, seq: int, topic: str, log_ns: int, msg: dict) -> None:
        answers = int(msg["answers"])
        if answers in self.answered_seen:
            return  # the first plan answering a measurement is the one compared
        self.answered_seen.add(answers)
        if answers not in self.delivered_seen["uplink"]:
            self.plan_orphans.append((seq, topic, float(msg["vt"]), msg["answers"], answers))
        sent = (topic, {"vt": msg["vt"], "plan": msg["plan"]}, int(msg["seq"]))
        entry = self.replayed.pop(answers, None)
        if entry is not None:
            self._compare(entry, sent)
        else:
            self.answered[answers] = sent

    def _compare(self, entry: tuple, sent: tuple) -> None:
        pos, replayed, _topic, t, when = entry
        self.last_answered = max(self.last_answered, pos)
        if self.ctrl_first.div is not None and pos > self.ctrl_first.key:
            return
        plan_topic, recorded, plan_seq = sent
        d = first_difference(recorded, replayed, "", self.tol)
        self.compared += 1
        if d:
            self.ctrl_first.offer(pos, Divergence("controller", when, plan_topic, f"seq={plan_seq}:{d[0].lstrip('.')}",
                                                  d[1], d[2], f"plan answering the measurement of step {t}"))

    def _controller_end(self, incomplete: bool, res: VerifyResult) -> Divergence | None:
        d = self._check_design()
        if d is not None:
            return d
        for _seq, (pos, _rep, topic, t, when) in self.replayed.items():
            if incomplete and pos > self.last_answered:
                continue  # the recording ends before the controller's answer
            plan_topic = topic.replace("/rx/uplink/", "/tx/downlink/").replace("/measurement", "/plan")
            self.ctrl_first.offer(pos, Divergence("controller", when, plan_topic, f"answers={_seq}", "no plan",
                                                  "a plan", f"no plan was recorded for the measurement of step {t}"))
        if self.ctrl_first.div is not None:
            return self.ctrl_first.div
        res.counts["plans"] = self.compared
        for seq, topic, vt, answers_raw, answers in sorted(self.plan_orphans):
            if answers not in self.delivered_seen["uplink"]:
                return Divergence("controller", vt, topic, f"seq={seq}.answers", answers_raw,
                                  "no delivered measurement",
                                  "a plan answers a measurement the controller never received")
        return None

    def _check_design(self) -> Divergence | None:
        """The recorded trigger tables (the design message) are the fresh controller's, field by field."""
        replayed = design_message("controller", self.ctrl.trigger_tables())["tables"]
        if self.design is None:
            if not self.n_tx["downlink"]:
                return None  # no plan was sent: neither was the design
            topic = f"ncs/{self.runs[0]}/controller/design" if self.runs else "controller/design"
            return Divergence("controller", 0.0, topic, "tables", "<absent>", "the trigger tables" if replayed else None,
                              "no design message: the plans' trigger sets cannot be rebuilt")
        d = first_difference(self.design.get("tables"), replayed, "tables", self.tol)
        if d:
            return Divergence("controller", float(self.design.get("vt", 0.0)), self.design_topic, d[0], d[1], d[2],
                              "the trigger tables of the design message")
        return None

    # -- plant --------------------------------------------------------------------------------------
    def _plan_delivered(self, msg: dict) -> None:
        body = msg["plan"]
        p = int(body["t"])
        inputs = body["inputs"]
        self.inputs[p] = np.asarray(inputs, float)
        self.inputs_end.append((p + len(inputs), p))

    def _steps(self, a: int, b: int) -> None:
        """Steps [a, b) of the telemetry are in: check their transitions and inputs, the
        measurements they cover, and re-drive the trigger loop."""
        tel, tol, scn = self.telemetry, self.tol, self.scn
        x, u, w = tel.x, tel.u, tel.w
        topic = self.telemetry_topic or "plant/telemetry"
        if self.x_first.div is None and b - 1 > max(a - 1, 0):
            lo, hi = max(a - 1, 0), b - 1  # x[t + 1] is known for t + 1 < b
            nxt = np.array([self.plant.transition(x[t], u[t], w[t]) for t in range(lo, hi)], float)
            bad = _beyond(x[lo + 1:hi + 1], nxt.reshape(hi - lo, -1), tol)
            if bad is not None:
                r, c = bad
                t = lo + r
                self.x_first.offer(t, Divergence("plant", t + 1, topic, f"x[{t + 1}][{c}]", float(x[t + 1][c]),
                                                 float(nxt[r].reshape(-1)[c]),
                                                 f"state after applying u[{t}] and w[{t}] to x[{t}]"))
        if self.u_first.div is None:
            source, plan_t = tel.source, tel.plan_t
            expect = np.empty((b - a, scn.m))
            why: list[str] = []
            stop, missing = b, None
            fallbacks = 0
            for t in range(a, b):
                if source[t] != "plan":
                    fallbacks += 1
                    expect[t - a] = fallback_input(self.rule, u[t - 1] if t > 0 else np.zeros(scn.m))
                    why.append(f"fallback {self.rule!r} applied at this step")
                    continue
                p = int(plan_t[t])
                inputs = self.inputs.get(p)
                i = t - p
                if inputs is None or not 0 <= i < inputs.shape[0]:
                    stop, missing = t, p
                    break
                expect[t - a] = inputs[i].reshape(-1)
                why.append(f"input {i} of the plan of step {p}")
            bad = _beyond(u[a:stop], expect[: stop - a], tol) if stop > a else None
            if bad is not None:
                r, c = bad
                t = a + r
                self.u_first.offer(t, Divergence("plant", t, topic, f"u[{t}][{c}]", float(u[t][c]),
                                                 float(expect[r][c]), why[r]))
            elif missing is not None:
                self.u_first.offer(stop, Divergence("plant", stop, topic, f"plan_t[{stop}]", missing,
                                                    "a delivered plan covering this step",
                                                    "the input applied is from a plan the plant never received"))
            self.fallbacks += fallbacks
            # plans that no step from b on can use
            keep = [(end, p) for end, p in self.inputs_end if end > b or p >= b]
            for end, p in self.inputs_end:
                if not (end > b or p >= b) and p in self.inputs and self.inputs[p].shape[0] + p == end:
                    del self.inputs[p]
            self.inputs_end = keep
        self._measurements(x, b, final=False)
        self.triggers.advance(x, b)

    def _measurements(self, x: np.ndarray, known: int, final: bool) -> None:
        """Measurements whose states (and the inputs they announce) are read: compared."""
        tol, T = self.tol, self.telemetry.T
        rest = []
        for seq, t, xm, ahead, mtopic in self.meas_wait:
            k_need = t + max(len(ahead), 1)
            if not final and (t >= known or k_need > known):
                rest.append((seq, t, xm, ahead, mtopic))
                continue
            if self.meas_first.div is not None and seq > self.meas_first.key:
                continue
            if t >= x.shape[0]:
                continue
            d = _array_difference(xm, x[t], tol)
            if d:
                self.meas_first.offer(seq, Divergence("plant", t, mtopic, f"seq={seq}.x[{d[0][0]}]", d[1], d[2],
                                                      f"measurement is not the state x[{t}] of the telemetry"))
                continue
            # delay-aware loop: no plan answering this measurement (nor any other) can take force
            # before t + d, so u_ahead must be exactly the inputs then applied
            for k, ua in enumerate(ahead):
                if t + k >= T:
                    break
                d = _array_difference(np.asarray(ua, float).reshape(-1), self.telemetry.u[t + k], tol)
                if d:
                    self.meas_first.offer(seq, Divergence(
                        "plant", t + k, mtopic, f"seq={seq}.u_ahead[{k}][{d[0][0]}]", d[1], d[2],
                        f"u_ahead is not the input u[{t + k}] the plant applied"))
                    break
        self.meas_wait = rest

    def _plant_end(self, tel: Telemetry, res: VerifyResult) -> Divergence | None:
        T, x, w = tel.steps, tel.x, tel.w
        topic = self.telemetry_topic or "plant/telemetry"
        res.counts["states"] = T
        if T == 0:
            return None
        d = _array_difference(x[0], np.asarray(self.scn.x0, float), tol := self.tol)
        if d:
            return Divergence("plant", 0, topic, f"x[0][{d[0][0]}]", d[1], d[2], "initial state is not the scenario's x0")
        w_seed = self.w_seed if self.w_seed.shape[0] >= T else disturbance_sequence(self.scn, self.seed, T)
        d = _array_difference(w, w_seed[:T], tol)
        if d:
            return Divergence("plant", d[0][0], topic, f"w[{d[0][0]}][{d[0][1]}]", d[1], d[2],
                              f"disturbance is not the realisation of seed {self.seed}")
        # the last state, x[T] (the last batch's x_next), after the last input
        if self.x_first.div is None and x.shape[0] > T:
            nxt = self.plant.transition(x[T - 1], tel.u[T - 1], w[T - 1])
            d = _array_difference(x[T], np.asarray(nxt, float), tol)
            if d:
                self.x_first.offer(T - 1, Divergence("plant", T, topic, f"x[{T}][{d[0][0]}]", d[1], d[2],
                                                     f"state after applying u[{T - 1}] and w[{T - 1}] to x[{T - 1}]"))
        if self.x_first.div is not None:
            return self.x_first.div
        if self.u_first.div is not None:
            return self.u_first.div
        res.counts["fallback_steps"] = self.fallbacks
        self._measurements(x, T, final=True)
        return self.meas_first.div

    # -- recording ----------------------------------------------------------------------------------
    def _recording_end(self, res: VerifyResult) -> Divergence | None:
        """Log times monotone per channel; counts of recorded messages equal the shim's counters."""
        res.counts["channels"] = len(self.channels)
        for topic in sorted(self.channels):
            back = self.channels[topic][2]
            if back is not None:
                i, prev, cur = back
                return Divergence("recording", prev / 1e9 / self.dt, topic, f"log_time[{i}]", prev, cur,
                                  "log times go backwards on this channel")
        for topic, seq, log_ns in self.duplicates:
            return Divergence("recording", log_ns / 1e9 / self.dt, topic, f"seq={seq}", "one message",
                              "two messages", "a sequence number is recorded twice on this channel")
        shim = self.reports.get("shim")
        if shim is None:
            res.notes.append("no shim report in the recording: counts not compared with the shim's counters")
            return None
        topic, data = shim
        for link in LINKS:
            counters = data.get(link, data.get("links", {}).get(link)) if isinstance(data, dict) else None
            if not isinstance(counters, dict):
                return Divergence("recording", math.inf, topic, f"data.{link}", "<absent>",
                                  "per-link counters", "the shim report has no counters for this link")
            recorded = {"sent": self.n_tx[link], "delivered": self.n_rx[link], "dropped": self.n_drop[link]}
            for name, count in recorded.items():
                if name in counters and int(counters[name]) != count:
                    return Divergence("recording", math.inf, topic, f"data.{link}.{name}", int(counters[name]),
                                      count, "shim counter (recorded) vs messages in the recording (replayed)")
        return None

    def finish(self, res: VerifyResult) -> None:
        """The stream has ended: the checks' first divergences, into ``res``."""
        if not self.ready:
            raise RecordingError("the recording has no run metadata (ncs/<run>/meta with the scenario): "
                                 "was it written by `ncs run`, and is its beginning intact?")
        _check_format(self.meta, _value(self.format_version), _value(self.schemas))  # every schema read
        tel = self.telemetry.result(self.scn.n, self.scn.m)
        expected = int(self.meta.get("steps", self.scn.steps))
        stopped = self.stopped is not None and not self.truncated and tel.steps < expected
        res.incomplete = bool(self.truncated) or (tel.steps < expected and not stopped)
        if stopped:
            res.stopped_at = tel.steps
            res.notes.append(f"the run was stopped at step {tel.steps} of {expected} "
                             f"({self.stopped.get('reason', 'no reason given')}); the file is whole: verified to there")
        elif res.incomplete:
            res.notes.append(f"recording incomplete: telemetry for {tel.steps} of {expected} steps"
                             + ("; the file is truncated" if self.truncated else "")
                             + ": verified the intact prefix")
        partial = res.incomplete or stopped
        recording = self._recording_end(res)
        res.counts["deliveries"] = sum(self.n_rx.values())
        res.counts["drops"] = sum(self.n_drop.values())
        network = self._network_end(not partial)
        controller = self._controller_end(partial, res)
        plant = self._plant_end(tel, res)
        if tel.steps:
            self.triggers.advance(self.telemetry.x, tel.steps, final=True)
        trigger = self.triggers.result
        if partial and self.last_meas_step < tel.steps:
            # a run cut short by a node that died holding hops (the shim hands the recorder eight
            # transmissions' at a time): the plant's telemetry goes on past the last transmission
            # recorded, and what it applied or sent there cannot be replayed from the recording.
            # Those steps are not verified; what the file holds up to there is (issue 28).
            cut = self.last_meas_step
            past = [d for d in (plant, trigger) if d is not None and d.time > cut]
            if past:
                plant, trigger = (None if d in past else d for d in (plant, trigger))
                res.notes.append(f"steps after {cut}, the last with a recorded measurement, not verified: the "
                                 "recording holds no hops of the transmissions after it (the node that held them "
                                 "stopped before handing them over)")
        found = [recording, network, controller, plant, trigger]
        res.divergences = [d for d in found if d is not None]


def factory_refusal(recorded: str, how: str) -> str:
    """Why a run whose controller came from ``--controller-factory recorded`` is not re-solved
    with the scenario's controller, and ``how`` to re-solve it (``ncs verify``, ``ncs play``)."""
    return (f"this run's controller came from --controller-factory {recorded}, not from the scenario: "
            f"{how} --controller-factory {recorded}` (a recording names the code that made it; it does not run it)")


def verify_messages(
    messages: Iterable[tuple[str, int, Any]],
    *,
    tolerance: float = 0.0,
    truncated: bool | Callable[[], bool] = False,
    format_version: int | None | Callable[[], int | None] = None,
    schemas: dict[str, dict] | None | Callable[[], dict[str, dict]] = None,
    build: Callable[[Scenario], Any] = build_controller,
    factory: str | None = None,
    recorded_factory: str | None | Callable[[], str | None] = None,
) -> VerifyResult:
    """Verify one recording's messages (see the module docstring for what is checked).

    One pass: each message is checked when what it is compared with has been read, and is then
    let go (:class:`_Verifier`); memory holds the telemetry's arrays and the messages in flight.

    Parameters
    ----------
    messages : iterable of (str, int, dict) or (str, int, dict, int)
        ``(topic, log_time_ns, decoded message[, payload bytes])`` in the order they are in
        the file (:class:`recordings.mcap_io.RecordingStream`).
    tolerance : float
        Tolerance on floats (:func:`within`: absolute below 1, relative above); 0.0 (the
        default) means exact equality.
    truncated : bool or callable
        The reader found the file cut short (no footer / incomplete chunk); a callable is asked
        after the last message (a streaming reader knows only then).
    format_version : int or callable, optional
        The version the file's own metadata states; else the meta message's ``format_version``.
    schemas : dict or callable, optional
        The JSON schemas embedded in the file, by message type: each must equal today's
        declaration (:data:`network.messages.SCHEMAS`), else the recording is of another
        format. An unversioned recording is accepted only with its schemas. A callable is
        asked when the metadata arrives and again after the last message.
    build : callable, optional
        Builds the fresh controller from the recorded scenario (the registry's
        :func:`~controller.registry.build_controller` by default; the CLI passes one that
        reuses the design cache).
    factory : str, optional
        The ``--controller-factory`` that ``build`` loads, when it is not the scenario's
        controller (named in the result's notes when the run used another).
    recorded_factory : str or callable, optional
        The ``--controller-factory`` the run's controller came from (its file's ``ncs``
        metadata record, ``controller_factory``); a callable is asked when the metadata
        arrives. A run that names one is verified only with a ``factory``.

    Raises
    ------
    RecordingError
        When the recording holds no metadata, an unsupported format version, or a scenario
        that does not load, or when its controller came from a factory and none is given.
    """
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    v = _Verifier(tolerance=float(tolerance), truncated=False, format_version=format_version,
                  schemas=schemas, build=build, factory=factory, recorded_factory=recorded_factory)
    v.feed(messages)
    v.truncated = truncated() if callable(truncated) else bool(truncated)
    res = VerifyResult(tolerance=float(tolerance))
    v.finish(res)
    if v.factory_note:
        res.notes.append(v.factory_note)
    order = ("channels", "deliveries", "drops", "plans", "states", "fallback_steps")
    res.counts = {k: res.counts[k] for k in order if k in res.counts}
    return res
