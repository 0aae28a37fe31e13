"""The actuator's plan buffer and the sensor-side trigger test (no MPC code here)."""

from __future__ import annotations

import numpy as np

from controller.plan import TRIGGER_EVENT, Plan

REASON_INITIAL = "initial"
REASON_THRESHOLD = "threshold"
REASON_EXHAUSTED = "exhausted"
REASON_SCHEDULED = "scheduled"
REASON_RECOVERY = "recovery"


class PlanBuffer:
    """Holds the current plan; says which input to apply and whether to measure now."""

    def __init__(self) -> None:
        self.plan: Plan | None = None

    def install(self, plan: Plan) -> None:
        self.plan = plan

    def trigger_reason(self, t: int, x: np.ndarray) -> str | None:
        """Why the plant must send a measurement at step ``t`` with state ``x`` (None: it need not).

        (2.14): at plan step i = t - t_k >= 1 the sensor sends when the deviation from the
        nominal prediction leaves {e : G_i e <= g_i}; at i = H the plan is exhausted
        (T_N = empty set), or, for a self-triggered plan, the scheduled instant has come.
        """
        if self.plan is None:
            return REASON_INITIAL
        i = t - self.plan.t
        if i >= self.plan.horizon:
            return REASON_EXHAUSTED if self.plan.kind == TRIGGER_EVENT else REASON_SCHEDULED
        if i >= 1 and not self.plan.deviation_inside(i, x - self.plan.nominal[i]):
            return REASON_THRESHOLD
        return None

    def input_at(self, t: int) -> np.ndarray | None:
        """The plan's input for step ``t``, or None when no plan covers ``t``.

        Steps past H are covered too (up to the plan's length L): they are reached only while
        the answer to a measurement is delayed or lost.
        """
        if self.plan is None:
            return None
        i = t - self.plan.t
        if 0 <= i < self.plan.length:
            return self.plan.inputs[i]
        return None
