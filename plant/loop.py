"""The plant's side of the loop, written once: which input to apply, whether to measure, what to count.

:class:`PlantLoop` is a pure state machine (no I/O, no clock). Its drivers tell it what
happens — a step begins, a plan or a drop notice arrives, the actuator acts — and publish or
record what it answers:

* :func:`plant.simulation.simulate` drives it over a perfect in-process network (each
  measurement is answered at once);
* :func:`network.nodes.plant.run_plant` drives it from the messages it receives over Zenoh,
  in virtual time or against the wall clock;
* :mod:`recordings.verify` checks recorded fallbacks with its rule, :func:`fallback_input`.

One step ``t`` of a driver::

    loop.begin_step(t)                  # a plan whose delivery step has come takes force
    meas = loop.measure(t, x)           # the sensor: a Measurement to send, or None
    while meas is not None:
        send(meas)                      # ... and feed what comes back to deliver_plan / deliver_drop
        meas = loop.measure_again(t, x) # start-up of the delay-aware loop: a lost first one
    act = loop.actuate(t)               # the input of step t (plan or declared fallback)
    events = loop.take_events()         # late_plan, loss, recovery, fallback, unexpected, rejected

Event plans arrive as λ* with the trigger tables attached (:class:`controller.plan.Plan`'s
``trigger``): in process from the controller's own plans, in the plant node from the
controller's ``design`` message, received once; the loop tests the sets they rebuild.
Relative plans (the classic rule ||x - x(t_k)|| > σ||x||, :mod:`controller.classic`) carry
their σ, norm and x(t_k) in the plan itself; the buffer tests that rule the same way.

What the network adds to the thesis' loop (2.14)-(2.18):

* one measurement outstanding at a time: while it is unanswered the trigger is not tested
  (there is nothing newer to compare with) and the plant continues the current plan;
* a plan delivered at virtual time ``vt`` takes force at step ``ceil(vt)`` and is applied
  from its index ``step - plan.t`` (a late plan starts in its middle; it has *expired* when
  none of its inputs is left);
* where no plan covers a step the declared fallback applies (``hold``: the last applied
  input; ``zero``); each fallback stretch is one event;
* a lost measurement or plan (a drop notice, standing for a timeout of
  ``resend_timeout_steps``) is recovered by a fresh measurement with reason ``recovery`` at
  the first step after the timeout;
* delay-aware loop (``lead = d >= 1``, :mod:`controller.delay`): each measurement after step
  0 carries ``u_ahead``, the d inputs the actuator will apply at t .. t+d-1; a plan that
  starts after its delivery waits in the buffer, and no measurement is sent while it waits;
  a plan's due measurement is sent d steps before its step H (:class:`PlanBuffer`). The loop
  is closed before the plant moves: the answer to the measurement of step 0 is applied from
  step 0 whatever its delay, and a loss at step 0 is re-sent at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.plan import Plan
from controller.settings import DEFAULT_FALLBACK, FALLBACKS
from plant.plan_buffer import REASON_RECOVERY, PlanBuffer


# The plant's counters, in the order its report lists them.
COUNTERS = ("meas_sent", "answers", "plans_applied", "late_plans", "expired_plans", "fallback_steps",
            "fallback_events", "resends", "losses_seen", "rejected", "unexpected")

SOURCE_PLAN = "plan"
SOURCE_FALLBACK = "fallback"


def fallback_input(rule: str, last_u: np.ndarray) -> np.ndarray:
    """The input the actuator applies where no plan covers a step: the declared fallback.

    Parameters
    ----------
    rule : str
        ``"hold"`` (repeat the last applied input) or ``"zero"``.
    last_u : ndarray, shape (m,)
        The input applied at the step before (zeros before step 0).

    Returns
    -------
    ndarray, shape (m,)

    Raises
    ------
    ValueError
        For a rule not in :data:`FALLBACKS`.
    """
    last_u = np.asarray(last_u, dtype=float)
    if rule == "hold":
        return last_u
    if rule == "zero":
        return np.zeros_like(last_u)
    raise ValueError(f"fallback rule {rule!r}: one of {', '.join(FALLBACKS)}")


@dataclass(frozen=True)
class Measurement:
    """A measurement the plant sends.

    Parameters
    ----------
    seq : int
        Uplink sequence number (0, 1, ... in sending order).
    t : int
        Step of the state.
    x : ndarray, shape (n,)
    reason : str
        Why it is sent (:mod:`plant.plan_buffer` reasons, or ``"recovery"``).
    resend : int
        How many recoveries in a row this one is (0 unless ``reason == "recovery"``).
    u_ahead : ndarray, shape (d, m)
        The inputs the actuator applies at t .. t+d-1 (empty without delay compensation and
        at step 0).
    """

    seq: int
    t: int
    x: np.ndarray
    reason: str
    resend: int
    u_ahead: np.ndarray


@dataclass(frozen=True)
class Actuation:
    """The input of one step and where it came from.

    Parameters
    ----------
    u : ndarray, shape (m,)
    source : str
        ``"plan"`` or ``"fallback"``.
    plan_t : int
        Start step of the plan the input is from (-1 for the fallback).
    """

    u: np.ndarray
    source: str
    plan_t: int


@dataclass(frozen=True)
class LoopEvent:
    """Something the plant node publishes on its event channel.

    Parameters
    ----------
    t : int
        Step at which it happened.
    kind : str
        ``late_plan``, ``loss``, ``recovery``, ``fallback``, ``unexpected`` or ``rejected``.
    detail : dict
        JSON-like detail (the event message's ``detail``).
    """

    t: int
    kind: str
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Outstanding:
    seq: int
    t: int


class PlantLoop:
    """The plant's side of the networked loop (see the module docstring for the rules).

    Parameters
    ----------
    m : int
        Input dimension.
    fallback : str
        The declared fallback rule, one of :data:`FALLBACKS`.
    lead : int
        Steps of delay compensation d (``network.compensate_steps``; 0: off).
    resend_timeout_steps : int
        Steps after a lost measurement's step at which it is recovered (>= 1).

    Raises
    ------
    ValueError
        For an unknown fallback rule, a negative lead or a timeout below one step.

    Attributes
    ----------
    buffer : PlanBuffer
        The plan in force and the plan waiting for its start step.
    counts : dict of str to int
        The counters of :data:`COUNTERS`.
    """

    def __init__(self, m: int, fallback: str = DEFAULT_FALLBACK, lead: int = 0,
                 resend_timeout_steps: int = 1) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback rule {fallback!r}: one of {', '.join(FALLBACKS)}")
        if isinstance(lead, bool) or not isinstance(lead, int) or lead < 0:
            raise ValueError(f"lead (compensate_steps) must be an integer >= 0, got {lead!r}")
        if int(resend_timeout_steps) < 1:
            raise ValueError(f"resend_timeout_steps must be >= 1, got {resend_timeout_steps!r}")
        self.m = int(m)
        self.fallback = fallback
        self.lead = lead
        self.timeout_steps = int(resend_timeout_steps)
        self.buffer = PlanBuffer(lead=lead)
        self.counts: dict[str, int] = {k: 0 for k in COUNTERS}
        self.last_u = np.zeros(self.m)
        self._seq = 0
        self._outstanding: _Outstanding | None = None
        self._pending: tuple[int, Plan] | None = None  # (install step, plan) of the answer known to come
        self._recovery_at: int | None = None
        self._resend_count = 0
        self._in_fallback = False
        self._events: list[LoopEvent] = []

    # -- what the driver asks ----------------------------------------------------------------
    @property
    def next_seq(self) -> int:
        """The sequence number the next measurement will carry."""
        return self._seq

    @property
    def awaiting_answer(self) -> bool:
        """A measurement is outstanding and neither its plan nor its loss is known yet."""
        return self._outstanding is not None and self._pending is None and self._recovery_at is None

    @property
    def starting_up(self) -> bool:
        """The delay-aware loop has no plan yet: the plant waits for one before it moves."""
        return bool(self.lead) and self.buffer.plan is None

    def take_events(self) -> list[LoopEvent]:
        """The events since the last call, oldest first (and forget them).

        Returns
        -------
        list of LoopEvent
        """
        out, self._events = self._events, []
        return out

    # -- one step ----------------------------------------------------------------------------
    def begin_step(self, t: int) -> None:
        """Step ``t`` begins: a waiting plan whose start has come, or a delivered one, takes force.

        Parameters
        ----------
        t : int
        """
        self._install_due(t)

    def measure(self, t: int, x: np.ndarray) -> Measurement | None:
        """The sensor at step ``t``: the measurement to send, or None.

        Tested only with no measurement outstanding and no plan waiting for its start step;
        with one outstanding whose loss is known, a ``recovery`` measurement once the resend
        timeout has passed.

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)
            The state x(t).

        Returns
        -------
        Measurement or None
        """
        reason = None
        if self._outstanding is None:
            reason = None if self.buffer.waiting else self.buffer.trigger_reason(t, x)
        elif self._recovery_at is not None and t >= self._recovery_at:
            reason = REASON_RECOVERY
            self._recover(t)
        return None if reason is None else self._send(t, x, reason)

    def measure_again(self, t: int, x: np.ndarray) -> Measurement | None:
        """After the answer to this step's measurement is known: a resend due at once, or None.

        Only at the start-up of the delay-aware loop: a lost first measurement (or its lost
        plan) is re-sent at the same step, since the plant waits for its first plan.

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)

        Returns
        -------
        Measurement or None
        """
        if not (self.starting_up and self._recovery_at is not None):
            return None
        self._recover(t)
        return self._send(t, x, REASON_RECOVERY)

    def actuate(self, t: int) -> Actuation:
        """The input of step ``t``: the plan's, or the declared fallback where none covers ``t``.

        A plan delivered for this step (the answer to its measurement) takes force first.

        Parameters
        ----------
        t : int

        Returns
        -------
        Actuation
        """
        self._install_due(t)
        u = self.buffer.input_at(t)
        if u is None:
            u = fallback_input(self.fallback, self.last_u)
            source, plan_t = SOURCE_FALLBACK, -1
            self.counts["fallback_steps"] += 1
            if not self._in_fallback:
                self.counts["fallback_events"] += 1
                self._event(t, "fallback", rule=self.fallback, u=np.asarray(u, float).tolist())
            self._in_fallback = True
        else:
            source, plan_t = SOURCE_PLAN, int(self.buffer.plan.t)
            self._in_fallback = False
        u = np.array(u, dtype=float)
        self.last_u = u
        return Actuation(u=u.copy(), source=source, plan_t=plan_t)

    def u_ahead(self, t: int) -> np.ndarray:
        """The ``lead`` inputs the actuator will apply at t .. t+lead-1 from what it holds.

        The plan in force where it covers a step, the declared fallback where it does not.

        Parameters
        ----------
        t : int

        Returns
        -------
        ndarray, shape (lead, m)
        """
        prev = np.asarray(self.last_u, dtype=float)
        out = []
        for k in range(self.lead):
            u = self.buffer.input_at(t + k)
            prev = fallback_input(self.fallback, prev) if u is None else np.asarray(u, dtype=float)
            out.append(prev)
        return np.array(out, dtype=float).reshape(self.lead, self.m)

    # -- what arrives ------------------------------------------------------------------------
    def deliver_plan(self, t: int, answers: int, plan: Plan, vt_delivered: float | None = None,
                     key: str = "") -> None:
        """A plan answering measurement ``answers`` arrives while the plant is at step ``t``.

        It takes force at step ``ceil(vt_delivered)`` (at ``t`` when that has passed, or with
        ``vt_delivered`` None: wall-clock time and the in-process simulation), and at ``t``
        for the answer to the start-up measurement of the delay-aware loop.

        Parameters
        ----------
        t : int
        answers : int
            Sequence number of the measurement it answers.
        plan : Plan
        vt_delivered : float, optional
            Virtual delivery time in steps.
        key : str
            Where it came from (for the ``unexpected`` event).
        """
        if not self._expected(t, answers, key):
            return
        at = t if vt_delivered is None else max(t, math.ceil(vt_delivered - 1e-9))
        if self.lead and self._outstanding.t == 0:
            at = t  # start-up of the delay-aware loop: the plant has not moved yet
        self._pending = (at, plan)

    def deliver_drop(self, t: int, answers: int, link: str, seq: int, key: str = "") -> None:
        """The network reports that the measurement ``answers`` or its plan was lost.

        Parameters
        ----------
        t : int
        answers : int
            Sequence number of the measurement the lost message belongs to.
        link : str
            ``"uplink"`` or ``"downlink"``.
        seq : int
            Sequence number of the lost message on its link.
        key : str
            Where the notice came from (for the ``unexpected`` event).
        """
        if not self._expected(t, answers, key):
            return
        self.counts["losses_seen"] += 1
        self._recovery_at = self._outstanding.t + self.timeout_steps
        self._event(t, "loss", link=link, seq=seq, answers=answers, resend_at=self._recovery_at)

    def reject(self, t: int, key: str, error: str) -> None:
        """A message that does not decode (counted and reported, otherwise ignored).

        Parameters
        ----------
        t : int
        key : str
        error : str
        """
        self.counts["rejected"] += 1
        self._event(t, "rejected", key=key, error=error)

    # -- inside ------------------------------------------------------------------------------
    def _event(self, t: int, kind: str, **detail: Any) -> None:
        self._events.append(LoopEvent(t, kind, detail))

    def _expected(self, t: int, answers: int, key: str) -> bool:
        if self._outstanding is None or answers != self._outstanding.seq:
            self.counts["unexpected"] += 1
            self._event(t, "unexpected", key=key, answers=answers,
                        outstanding=None if self._outstanding is None else self._outstanding.seq)
            return False
        self.counts["answers"] += 1
        return True

    def _install_due(self, t: int) -> None:
        self.buffer.advance(t)
        if self._pending is None or self._pending[0] > t:
            return
        at, plan = self._pending
        self._pending, self._outstanding = None, None
        self.counts["plans_applied"] += 1
        if at > plan.t:
            self.counts["late_plans"] += 1
            # a plan may carry inputs past its H (Plan.length): expired = none left to apply
            expired = at - plan.t >= plan.length
            self.counts["expired_plans"] += int(expired)
            self._event(t, "late_plan", plan_t=plan.t, applied_from=at - plan.t, expired=expired)
        self.buffer.install(plan, t)

    def _recover(self, t: int) -> None:
        self.counts["resends"] += 1
        self._resend_count += 1
        self._event(t, "recovery", lost=self._outstanding.seq, resend=self._resend_count)
        self._outstanding, self._recovery_at = None, None

    def _send(self, t: int, x: np.ndarray, reason: str) -> Measurement:
        ahead = self.u_ahead(t) if self.lead and t > 0 else np.zeros((0, self.m))
        resend = self._resend_count if reason == REASON_RECOVERY else 0
        if reason != REASON_RECOVERY:
            self._resend_count = 0
        meas = Measurement(seq=self._seq, t=t, x=np.array(x, dtype=float), reason=reason, resend=resend,
                           u_ahead=ahead)
        self._outstanding = _Outstanding(self._seq, t)
        self._seq += 1
        self.counts["meas_sent"] += 1
        return meas
