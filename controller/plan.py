"""The plan: what a controller sends to the plant at a sampling instant (one shape for all).

A plan answers one measurement taken at virtual step ``t``. It holds the inputs to apply from
``t`` on and the rule that says when the plant must send its next measurement:

* event-triggered (chapter 2): for each step i = 1..H-1 of the plan a polytope
  ``{e : G_i e <= g_i}`` on the deviation ``e = x(t+i) - nominal[i]``; the plant sends when
  the measured deviation leaves it, and at the latest at i = H (the plan is exhausted). The
  sets are not carried as half-spaces: they are fixed by the design's trigger tables
  (:class:`controller.trigger_sets.TriggerTables`, sent to the plant once) and the plan's
  λ* (``lam``), so an event plan holds ``trigger`` (the tables) and ``lam``;
* self-triggered (chapter 3): "send again after H steps" (no half-spaces);
* periodic: H = 1;
* relative threshold (the classic event-triggered rule of Tabuada 2007 in the periodic
  event-triggered form of Heemels, Donkers and Teel 2013, :mod:`controller.classic`): the
  plan carries ``relative`` = (σ, the norm, the reference state x(t_k)); the plant sends at
  plan step i >= 1 when ``||x(t_k + i) - x(t_k)|| > σ ||x(t_k + i)||``, and at the latest at
  i = H (``max_interval``).

The plant needs no MPC code: it applies inputs, measures, and tests the rebuilt sets.

``inputs`` may run past H (``sample_after``): the whole predicted input sequence travels with
the plan, so that when the network delays a plan the plant can apply it "from where it should
be" (index ``t_now - t``) even beyond H, and a periodic plan (H = 1) that arrives one step late
is still usable. Without delay, inputs past H are never applied: a new plan always answers
the measurement taken at step t + H at the latest.
A plan is a deterministic function of the measurement the controller received; wall-clock
diagnostics (solve times) travel separately (:class:`Decision`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from controller.trigger_sets import TriggerSets, TriggerTables

TRIGGER_EVENT = "event"
TRIGGER_SCHEDULED = "scheduled"
TRIGGER_RELATIVE = "relative"
TRIGGER_KINDS = (TRIGGER_EVENT, TRIGGER_SCHEDULED, TRIGGER_RELATIVE)
# the norms of the relative rule, as they travel ("1", "2", "inf") -> numpy's ord
RELATIVE_NORMS = {"1": 1, "2": 2, "inf": np.inf}


@dataclass(frozen=True)
class RelativeRule:
    """The relative threshold ``||x - ref|| > sigma ||x||`` (Tabuada 2007; Heemels et al. 2013).

    Parameters
    ----------
    sigma : float
        The threshold, > 0.
    norm : str
        ``"1"``, ``"2"`` or ``"inf"`` (:data:`RELATIVE_NORMS`).
    ref : ndarray, shape (n,)
        The state the rule is relative to: x(t_k), the measurement the plan answers.
    """

    sigma: float
    norm: str
    ref: np.ndarray

    def __post_init__(self) -> None:
        if self.norm not in RELATIVE_NORMS:
            raise ValueError(f"relative rule: norm must be one of {', '.join(RELATIVE_NORMS)}, got {self.norm!r}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"relative rule: sigma must be a finite number > 0, got {self.sigma!r}")

    def fires(self, x: np.ndarray) -> bool:
        """Whether the sensor must send at state ``x``: ``||x - ref|| > sigma ||x||``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        bool
        """
        ord_ = RELATIVE_NORMS[self.norm]
        x = np.asarray(x, dtype=float)
        return bool(np.linalg.norm(x - self.ref, ord=ord_) > self.sigma * np.linalg.norm(x, ord=ord_))


@dataclass(frozen=True)
class Plan:
    """A controller's answer to one measurement.

    Parameters
    ----------
    t : int
        Virtual step of the measurement this plan answers (the plan's step 0).
    inputs : ndarray, shape (L, m), L >= H
        ``inputs[i]`` is applied at step ``t + i``.
    nominal : ndarray, shape (L + 1, n)
        Nominal predicted states; ``nominal[0]`` is the measurement itself.
    kind : str
        ``"event"``, ``"scheduled"`` or ``"relative"`` (:data:`TRIGGER_KINDS`).
    trigger : TriggerTables or None
        Event plans only: the design's trigger tables; with ``lam`` they fix the threshold
        set of every step i = 1..H-1 (:attr:`sets`).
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
    sample_after : int or None
        H: the plant sends its next measurement at step ``t + H`` at the latest (plan
        exhausted / scheduled). None means H = L.
    relative : RelativeRule or None
        Relative plans only: the rule the plant tests at plan steps 1..H-1.
    """

    t: int
    inputs: np.ndarray
    nominal: np.ndarray
    kind: str = TRIGGER_SCHEDULED
    trigger: TriggerTables | None = field(default=None, compare=False)
    lam: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cost: float = 0.0
    status: str = "optimal"
    iterations: int = 0
    note: str = ""
    sample_after: int | None = None
    relative: RelativeRule | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        L = self.inputs.shape[0]
        if L < 1 or self.nominal.shape[0] != L + 1:
            raise ValueError(f"a plan needs L >= 1 inputs and L + 1 nominal states, got {L} and {self.nominal.shape[0]}")
        if self.sample_after is not None and not 1 <= self.sample_after <= L:
            raise ValueError(f"sample_after must be in 1..{L}, got {self.sample_after}")
        if self.kind not in TRIGGER_KINDS:
            raise ValueError(f"plan kind must be one of {', '.join(TRIGGER_KINDS)}, got {self.kind!r}")
        if (self.kind == TRIGGER_RELATIVE) != (self.relative is not None):
            raise ValueError("a relative plan needs its rule (relative=), and only a relative plan has one")
        if self.relative is not None and np.shape(self.relative.ref) != (self.nominal.shape[1],):
            raise ValueError(f"the relative rule's reference state must have {self.nominal.shape[1]} entries, "
                             f"got shape {np.shape(self.relative.ref)}")
        if self.kind == TRIGGER_EVENT:
            if self.trigger is None:
                raise ValueError("an event plan needs the design's trigger tables (trigger=)")
            if self.trigger.steps < self.horizon - 1 or np.asarray(self.lam).size != self.trigger.v:
                raise ValueError(f"an event plan needs H - 1 = {self.horizon - 1} threshold sets and "
                                 f"{self.trigger.v} weights; its tables have {self.trigger.steps} sets and "
                                 f"lam has {np.asarray(self.lam).size}")

    @property
    def horizon(self) -> int:
        """H: steps the plan covers before a measurement is due at the latest."""
        return int(self.inputs.shape[0] if self.sample_after is None else self.sample_after)

    @property
    def length(self) -> int:
        """L: steps for which the plan holds an input (L >= H)."""
        return int(self.inputs.shape[0])

    @cached_property
    def sets(self) -> TriggerSets | None:
        """The threshold sets of an event plan, rebuilt from its tables and λ* (None otherwise)."""
        if self.kind != TRIGGER_EVENT or self.trigger is None:
            return None
        return self.trigger.sets_of(self.lam)

    @property
    def G(self) -> tuple[np.ndarray, ...]:
        """Half-space normals ``G[i-1]``, shape (r_i, n), of steps i = 1..N-1 (facet route; () otherwise)."""
        return self._halfspaces()[0]

    @property
    def g(self) -> tuple[np.ndarray, ...]:
        """Half-space offsets ``g[i-1]``, shape (r_i,), of steps i = 1..N-1 (facet route; () otherwise)."""
        return self._halfspaces()[1]

    def _halfspaces(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        sets = self.sets
        if sets is None or sets.tables.route != "facets":
            return (), ()
        return sets.halfspaces()

    def deviation_inside(self, i: int, e: np.ndarray) -> bool:
        """Whether deviation ``e`` at plan step ``i`` (1 <= i < H) is inside the threshold set.

        Parameters
        ----------
        i : int
        e : ndarray, shape (n,)

        Returns
        -------
        bool
            True for plans without threshold sets.
        """
        sets = self.sets
        return True if sets is None else sets.contains(i, e)


@dataclass(frozen=True)
class Decision:
    """A plan with the wall-clock diagnostics of producing it (kept apart from the plan)."""

    plan: Plan
    solve_time_s: float
    extra: dict = field(default_factory=dict)
