"""The actuator's plan buffer and the sensor-side trigger test (no MPC code here).

An event plan's threshold sets are rebuilt from its λ* and the design's trigger tables
(:mod:`controller.trigger_sets`: half-spaces where they are few, an exact test on the
generators beyond), not received as half-spaces. A relative plan
(:class:`controller.plan.RelativeRule`, the classic event-triggered rule) carries its
threshold σ, its norm and its reference state; the test is one comparison of two norms.
"""

from __future__ import annotations

import numpy as np

from controller.plan import TRIGGER_SCHEDULED, Plan

REASON_INITIAL = "initial"
REASON_THRESHOLD = "threshold"
REASON_EXHAUSTED = "exhausted"
REASON_SCHEDULED = "scheduled"
REASON_RECOVERY = "recovery"
REASON_RELATIVE = "relative"


class PlanBuffer:
    """Holds the plan in force (and at most one plan that starts later); says which input to
    apply and whether to measure now.

    A plan that starts in the future (``plan.t`` after the step at which it is installed:
    the delay-aware loop, :mod:`controller.delay`) waits as :attr:`next_plan` while the plan
    in force keeps being applied; :meth:`advance` switches at its start step.

    Parameters
    ----------
    lead : int
        Steps of delay compensation d (``network.compensate_steps``). The measurement that an
        exhausted or scheduled plan asks for is due ``lead`` steps before its step H (but not
        before its step 0), so that its answer, which starts d steps after it, takes over at
        step H as in the thesis' schedule. 0 (the default): at step H, the thesis' rule.
    """

    def __init__(self, lead: int = 0) -> None:
        self.plan: Plan | None = None
        self.next_plan: Plan | None = None
        self.lead = int(lead)

    def install(self, plan: Plan, t: int | None = None) -> None:
        """Take ``plan``, received at step ``t``.

        With ``t`` None, or ``plan.t <= t`` (a plan for now, or a late one applied from its
        middle), it is in force at once; otherwise it replaces any waiting plan and takes
        force at step ``plan.t``.

        Parameters
        ----------
        plan : Plan
        t : int, optional
            The step at which it is received.
        """
        if t is not None:
            self.advance(t)
        if t is None or plan.t <= t:
            self.plan, self.next_plan = plan, None
        else:
            self.next_plan = plan

    def advance(self, t: int) -> None:
        """Put the waiting plan in force when step ``t`` reaches its start.

        Parameters
        ----------
        t : int
        """
        if self.next_plan is not None and self.next_plan.t <= t:
            self.plan, self.next_plan = self.next_plan, None

    @property
    def waiting(self) -> bool:
        """A plan has been received that is not in force yet (no measurement is due then)."""
        return self.next_plan is not None

    def trigger_reason(self, t: int, x: np.ndarray) -> str | None:
        """Why the plant must send a measurement at step ``t`` with state ``x`` (None: it need not).

        (2.14): at plan step i = t - t_k >= 1 the sensor sends when the deviation from the
        nominal prediction leaves the threshold set T_i (:meth:`controller.plan.Plan.deviation_inside`,
        the sets rebuilt from λ* and the trigger tables); at i = H the plan is exhausted
        (T_N = empty set), or, for a self-triggered plan, the scheduled instant has come
        (``lead`` steps earlier with delay compensation: ours, not the thesis). A relative
        plan fires at i >= 1 when ``||x - x(t_k)|| > σ ||x||`` (reason ``relative``) and is
        exhausted at i = H (its ``max_interval``).

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)
            The measured state x(t).

        Returns
        -------
        str or None
            ``initial``, ``exhausted``, ``scheduled``, ``threshold``, ``relative``, or None.
        """
        plan = self.plan
        if plan is None:
            return REASON_INITIAL
        i = t - plan.t
        if i >= max(plan.horizon - self.lead, 0):
            return REASON_SCHEDULED if plan.kind == TRIGGER_SCHEDULED else REASON_EXHAUSTED
        if i < 1:
            return None
        if plan.relative is not None:
            return REASON_RELATIVE if plan.relative.fires(x) else None
        if not plan.deviation_inside(i, x - plan.nominal[i]):
            return REASON_THRESHOLD
        return None

    def input_at(self, t: int) -> np.ndarray | None:
        """The plan's input for step ``t``, or None when no plan covers ``t``.

        Steps past H are covered too (up to the plan's length L): they are reached only while
        the answer to a measurement is delayed or lost.

        Parameters
        ----------
        t : int

        Returns
        -------
        ndarray, shape (m,), or None
        """
        if self.plan is None:
            return None
        i = t - self.plan.t
        if 0 <= i < self.plan.length:
            return self.plan.inputs[i]
        return None
