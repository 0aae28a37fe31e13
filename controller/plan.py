"""The plan: what a controller sends to the plant at a sampling instant (one shape for all).

A plan answers one measurement taken at virtual step ``t``. It holds the inputs to apply from
``t`` on and the rule that says when the plant must send its next measurement:

* event-triggered (chapter 2): for each step i = 1..H-1 of the plan a polytope
  ``{e : G_i e <= g_i}`` on the deviation ``e = x(t+i) - nominal[i]``; the plant sends when
  the measured deviation leaves it, and at the latest at i = H (the plan is exhausted);
* self-triggered (chapter 3): "send again after H steps" (no half-spaces);
* periodic: H = 1.

The plant needs no MPC code: it applies inputs, measures, and tests half-spaces.
A plan is a deterministic function of the measurement the controller received; wall-clock
diagnostics (solve times) travel separately (:class:`Decision`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TRIGGER_EVENT = "event"
TRIGGER_SCHEDULED = "scheduled"


@dataclass(frozen=True)
class Plan:
    """A controller's answer to one measurement.

    Parameters
    ----------
    t : int
        Virtual step of the measurement this plan answers (the plan's step 0).
    inputs : ndarray, shape (H, m)
        ``inputs[i]`` is applied at step ``t + i``.
    nominal : ndarray, shape (H + 1, n)
        Nominal predicted states; ``nominal[0]`` is the measurement itself.
    kind : str
        ``"event"`` or ``"scheduled"``.
    G : tuple of ndarray, each shape (r_i, n)
        Event plans only: ``G[i-1]`` and ``g[i-1]`` bound the deviation at step i = 1..H-1.
    g : tuple of ndarray, each shape (r_i,)
    lam : ndarray, shape (v,)
        Interpolation weights lambda* (chapter 2); empty otherwise.
    cost : float
        Optimal value of the online problem (0.0 and meaningless when status is not
        ``"optimal"``: the wire format carries no NaN).
    status : str
        ``"optimal"`` or ``"fallback"`` (the optimisation failed; see ``note``).
    iterations : int
        Solver iterations (deterministic for a given input).
    note : str
        Human-readable remark (which fallback, which terminal reading, ...).
    """

    t: int
    inputs: np.ndarray
    nominal: np.ndarray
    kind: str = TRIGGER_SCHEDULED
    G: tuple[np.ndarray, ...] = ()
    g: tuple[np.ndarray, ...] = ()
    lam: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cost: float = 0.0
    status: str = "optimal"
    iterations: int = 0
    note: str = ""

    @property
    def horizon(self) -> int:
        """Number of steps the plan covers before a measurement is due at the latest."""
        return int(self.inputs.shape[0])

    def deviation_inside(self, i: int, e: np.ndarray) -> bool:
        """Whether deviation ``e`` at plan step ``i`` (1 <= i < H) is inside the threshold set."""
        if self.kind != TRIGGER_EVENT:
            return True
        Gi, gi = self.G[i - 1], self.g[i - 1]
        return bool(np.all(Gi @ e <= gi + 1e-12))


@dataclass(frozen=True)
class Decision:
    """A plan with the wall-clock diagnostics of producing it (kept apart from the plan)."""

    plan: Plan
    solve_time_s: float
    extra: dict = field(default_factory=dict)
