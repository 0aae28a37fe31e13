"""The network shim's models: delay, jitter, loss, counters. Pure: no I/O, no global state.

Every draw is keyed by ``(seed, link, seq, purpose)`` (a fresh ``numpy`` generator seeded by
that tuple), so what happens to a message does not depend on the order in which messages
reach the shim, on wall-clock timing, or on what happened on the other link. The bursty loss
model is a Markov chain over the sequence numbers; its state at ``seq`` is computed from the
keyed draws of all earlier sequence numbers (memoised), so it is order-independent too.

Delay semantics: a message sent at virtual time ``vt`` (steps) with delay ``d`` ms is
delivered at ``vt + d / (1000 * sampling_period_s)``. A message is *late* when its delay
exceeds the link's ``deadline_ms`` (default 0: any positive delay makes a message miss the
sampling instant it was sent in).

Trace replay: with ``network.trace`` (:class:`controller.settings.NetworkTrace`, a CSV file
read when the scenario is loaded) each link the file names takes its delay and its loss from
the file's rows instead, by sequence number or by send time (:class:`TraceModel`); the real
shim node and the in-process engine (:mod:`network.virtual`) build their links here, so both
replay it alike. Format and end-of-trace rule: docs/traces.md.

The ``[network]`` table itself (its keys, defaults and checks, including the Gilbert–Elliott
chain given by its mean loss rate) is parsed in :class:`controller.settings.NetworkSettings`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from controller.settings import LinkTrace, NetworkSettings

LINK_IDS = {"uplink": 1, "downlink": 2}
_DELAY, _LOSS, _STATE = 1, 2, 3


def keyed_uniform(seed: int, link: str, seq: int, purpose: int) -> float:
    """One uniform draw in [0, 1) determined by ``(seed, link, seq, purpose)`` alone."""
    return float(np.random.default_rng([int(seed), LINK_IDS[link], int(seq), purpose]).random())


@dataclass(frozen=True)
class DelayModel:
    """Delay of one link in milliseconds: constant + uniform jitter, or a per-message list.

    Parameters
    ----------
    delay_ms : float
        Constant part, >= 0.
    jitter_ms : float
        Width of a uniform jitter added to it: the delay is in ``[delay_ms, delay_ms + jitter_ms]``
        (one-sided, so a delay is never negative).
    per_message_ms : tuple of float
        If given, message ``seq`` gets ``per_message_ms[seq]`` (plus jitter); sequence numbers
        beyond the list get ``delay_ms`` (plus jitter).
    deadline_ms : float
        A delivered message whose delay exceeds this is counted late.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    per_message_ms: tuple[float, ...] = ()
    deadline_ms: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "deadline_ms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"network {name}: must be a finite number >= 0, got {v!r}")
        for i, v in enumerate(self.per_message_ms):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"network per_message_ms[{i}]: must be a finite number >= 0, got {v!r}")

    def delay(self, seed: int, link: str, seq: int, t_s: float | None = None) -> float:
        """Delay of message ``seq`` on ``link`` in ms (``t_s``, its send time, is not used)."""
        base = self.per_message_ms[seq] if seq < len(self.per_message_ms) else self.delay_ms
        if self.jitter_ms > 0:
            base += self.jitter_ms * keyed_uniform(seed, link, seq, _DELAY)
        return float(base)


@dataclass
class LossModel:
    """Loss of one link: Bernoulli, or the two-state Gilbert–Elliott bursty model.

    Parameters
    ----------
    kind : str
        ``"none"``, ``"bernoulli"`` or ``"gilbert-elliott"``.
    p : float
        Bernoulli: probability that a message is lost.
    p_gb, p_bg : float
        Gilbert–Elliott: probabilities of going good -> bad and bad -> good between two
        consecutive messages (the chain starts in the good state at seq 0).
    loss_good, loss_bad : float
        Gilbert–Elliott: loss probability in each state (the Gilbert model is 0 and 1).
    """

    kind: str = "none"
    p: float = 0.0
    p_gb: float = 0.0
    p_bg: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0
    _states: list[bool] = field(default_factory=list, repr=False, init=False)  # memo: True = bad

    def __post_init__(self) -> None:
        if self.kind not in ("none", "bernoulli", "gilbert-elliott"):
            raise ValueError(f"network loss model {self.kind!r}: one of none, bernoulli, gilbert-elliott")
        for name in ("p", "p_gb", "p_bg", "loss_good", "loss_bad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"network loss {name}: must be a probability in [0, 1], got {v!r}")

    def bad_state(self, seed: int, link: str, seq: int) -> bool:
        """Gilbert–Elliott: whether the channel is in the bad state for message ``seq``."""
        while len(self._states) <= seq:
            k = len(self._states)
            if k == 0:
                self._states.append(False)
                continue
            prev = self._states[-1]
            r = keyed_uniform(seed, link, k, _STATE)
            self._states.append((r >= self.p_bg) if prev else (r < self.p_gb))
        return self._states[seq]

    def lost(self, seed: int, link: str, seq: int, t_s: float | None = None) -> str | None:
        """Why message ``seq`` is lost (``"bernoulli"``, ``"gilbert-elliott/bad"``, ...), or None.

        ``t_s`` (the message's send time) is not used by these models.
        """
        if self.kind == "none":
            return None
        r = keyed_uniform(seed, link, seq, _LOSS)
        if self.kind == "bernoulli":
            return "bernoulli" if r < self.p else None
        bad = self.bad_state(seed, link, seq)
        if r < (self.loss_bad if bad else self.loss_good):
            return f"gilbert-elliott/{'bad' if bad else 'good'}"
        return None


@dataclass(frozen=True)
class TraceModel:
    """Delay and loss of one link replayed from a trace: both models of a traced link.

    Parameters
    ----------
    trace : LinkTrace
        The link's rows (:class:`controller.settings.LinkTrace`; past the end it repeats).
    deadline_ms : float
        A delivered message whose delay exceeds this is counted late.
    """

    trace: LinkTrace
    deadline_ms: float = 0.0
    kind = "trace"

    def __repr__(self) -> str:
        return f"TraceModel({self.trace.source!r}, by={self.trace.by}, rows={len(self.trace)})"

    def delay(self, seed: int, link: str, seq: int, t_s: float | None = None) -> float:
        """The delay in ms of the row that holds for message ``seq`` sent at ``t_s`` s (seed unused)."""
        return float(self.trace.delays_ms[self.trace.row(seq, t_s)])

    def lost(self, seed: int, link: str, seq: int, t_s: float | None = None) -> str | None:
        """``"trace"`` when the row that holds for message ``seq`` (sent at ``t_s`` s) is lost, else None."""
        return "trace" if self.trace.lost[self.trace.row(seq, t_s)] else None


@dataclass
class LinkCounters:
    """What happened on one link (messages and bytes)."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    late: int = 0
    rejected: int = 0
    bytes: int = 0
    bytes_delivered: int = 0
    delay_ms_total: float = 0.0

    def as_dict(self) -> dict:
        """The counters as a JSON-ready dict."""
        return {
            "sent": self.sent, "delivered": self.delivered, "dropped": self.dropped,
            "late": self.late, "rejected": self.rejected, "bytes": self.bytes,
            "bytes_delivered": self.bytes_delivered,
            "mean_delay_ms": self.delay_ms_total / self.delivered if self.delivered else 0.0,
        }


@dataclass(frozen=True)
class Verdict:
    """What the shim does with one message: deliver at ``vt_delivered`` or drop."""

    delivered: bool
    delay_ms: float
    vt_delivered: float
    late: bool
    drop_model: str | None


class Link:
    """One direction of the network: its models, its seed and its counters.

    Parameters
    ----------
    name : str
        ``"uplink"`` or ``"downlink"``.
    delay : DelayModel or TraceModel
    loss : LossModel or TraceModel
    seed : int
    sampling_period_s : float
        Converts ms delays to virtual steps.
    """

    def __init__(self, name: str, delay: DelayModel | TraceModel, loss: LossModel | TraceModel, seed: int,
                 sampling_period_s: float) -> None:
        if name not in LINK_IDS:
            raise ValueError(f"link {name!r}: one of {', '.join(LINK_IDS)}")
        self.name, self.delay, self.loss, self.seed = name, delay, loss, int(seed)
        self.step_ms = 1000.0 * float(sampling_period_s)
        self.counters = LinkCounters()

    def judge(self, seq: int, vt_sent: float, size: int) -> Verdict:
        """The fate of message ``seq`` sent at ``vt_sent`` (steps), ``size`` bytes; counted."""
        c = self.counters
        c.sent += 1
        c.bytes += size
        t_s = float(vt_sent) * self.step_ms / 1000.0  # a trace by time is indexed by the send time
        why = self.loss.lost(self.seed, self.name, seq, t_s)
        d = self.delay.delay(self.seed, self.name, seq, t_s)
        if why is not None:
            c.dropped += 1
            return Verdict(False, d, math.inf, False, why)
        late = d > self.delay.deadline_ms
        c.delivered += 1
        c.bytes_delivered += size
        c.delay_ms_total += d
        c.late += int(late)
        return Verdict(True, d, float(vt_sent) + d / self.step_ms, late, None)


def links_from_network(network: NetworkSettings | Mapping[str, Any], seed: int,
                       sampling_period_s: float) -> dict[str, Link]:
    """Both links of a scenario's network settings.

    Parameters
    ----------
    network : NetworkSettings or mapping
        The parsed settings (``Scenario.net``), or a raw ``[network]`` table, which is parsed
        here (:meth:`controller.settings.NetworkSettings.from_mapping`; e.g. a recording's).
    seed : int
        Seed of the delay and loss draws.
    sampling_period_s : float
        Converts ms delays to virtual steps.

    Returns
    -------
    dict
        ``{"uplink": Link, "downlink": Link}``.

    Raises
    ------
    ScenarioError
        When a raw table does not parse (the message names the key).
    """
    net = network if isinstance(network, NetworkSettings) else NetworkSettings.from_mapping(network)
    out = {}
    for name in LINK_IDS:
        cfg = getattr(net, name)
        traced = None if net.trace is None else net.trace.link(name)
        if traced is not None:
            model = TraceModel(traced, deadline_ms=cfg.deadline_ms)
            out[name] = Link(name, model, model, seed, sampling_period_s)
            continue
        delay = DelayModel(delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, per_message_ms=cfg.delays_ms,
                           deadline_ms=cfg.deadline_ms)
        loss = LossModel(kind=cfg.loss_model, p=cfg.loss, p_gb=cfg.p_gb, p_bg=cfg.p_bg,
                         loss_good=cfg.loss_good, loss_bad=cfg.loss_bad)
        out[name] = Link(name, delay, loss, seed, sampling_period_s)
    return out
