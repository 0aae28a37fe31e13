"""The classic event- and self-triggered baselines beside the thesis' controllers.

Three controllers on the plant, shim, recording, analysis and replay the thesis' controllers
use, each answering a measurement with a :class:`~controller.plan.Plan` of the one shape:

* ``etc-relative``, periodic event-triggered control (Heemels, Donkers and Teel, IEEE TAC
  2013: the discrete-time form of Tabuada's relative threshold, IEEE TAC 2007). The input is
  ``u = sat_U(K x(t_k))``, held until the next transmission. The sensor checks at every step
  and sends when ``||x(t) - x(t_k)|| > σ ||x(t)||``, and at the latest ``max_interval`` steps
  after t_k. The plan is of kind ``relative`` and carries (σ, the norm, x(t_k)): the plant
  tests the rule (:meth:`plant.plan_buffer.PlanBuffer.trigger_reason`), with no controller code.
* ``stc-lqr``, self-triggered control (Anta and Tabuada 2010; Mazo, Anta and Tabuada 2010):
  the same law, but the controller predicts with w = 0 the first step i >= 1 at which the
  relative rule would fire and schedules the next measurement there (a ``scheduled`` plan
  with H = that step, capped at ``max_interval``); the sensor checks nothing in between.
* ``periodic-h``, the chapter-2 periodic MPC (:class:`controller.interpolation.InterpolationMPC`)
  sampled every h steps: the plant applies the plan's inputs u*(0..h-1) between two
  measurements. The naive way to save communication.

K is the LQR gain of (A, B, Q, R) by default (:func:`controller.gains.lqr_gain`), or the
scenario's first gain when ``gains`` gives a matrix. ``sat_U`` clips each input to its bounds
when U is a box, and otherwise scales u back into U along the ray from 0 (U contains 0).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from controller.errors import DesignInputError
from controller.gains import lqr_gain
from controller.plan import TRIGGER_RELATIVE, TRIGGER_SCHEDULED, Decision, Plan, RelativeRule
from controller.polytope import Polytope, box_as_zonotope
from controller.protocols import refuse_u_ahead
from controller.scenario import Scenario
from controller.settings import RelativeTriggerOptions, SampledInterpolationOptions


def saturation(U: Polytope) -> Callable[[np.ndarray], np.ndarray]:
    """sat_U: clip to U's bounds when U is a box, else scale back along the ray from 0 (U contains 0).

    The box test runs once here, not at every input.

    Parameters
    ----------
    U : Polytope
        The input set.

    Returns
    -------
    callable
        ``u (m,) -> sat_U(u) (m,)``.
    """
    Z = box_as_zonotope(U)
    if Z is not None and Z.G.shape[1] == U.dim:
        half = np.abs(Z.G).sum(axis=1)
        lo, hi = Z.c - half, Z.c + half
        return lambda u: np.clip(np.asarray(u, dtype=float), lo, hi)
    H, h = U.H.copy(), U.h.copy()

    def radial(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        return u / max(1.0, float(np.max((H @ u) / h)))
    return radial


def feedback_gain(scn: Scenario) -> np.ndarray:
    """K of the classic baselines: the scenario's first gain if it is a matrix, else the LQR gain.

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    ndarray, shape (m, n)
        u = K x (plus sign, as :func:`controller.gains.lqr_gain`).
    """
    first = scn.gains[0] if scn.gains else "lqr"
    if isinstance(first, str):
        return lqr_gain(scn.A, scn.B, scn.Q, scn.R)
    return np.asarray(first, dtype=float)


def relative_fire_step(A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray, rule: RelativeRule,
                       max_interval: int) -> int:
    """The first step i in 1..max_interval at which the relative rule fires on the w = 0 prediction.

    The prediction is x(i+1) = A x(i) + B u with u held (the plant's own recursion with zero
    disturbance), so under w = 0 the self-triggered schedule is exactly the event-triggered one.

    Parameters
    ----------
    A, B : ndarray, shapes (n, n), (n, m)
    x : ndarray, shape (n,)
        x(t_k).
    u : ndarray, shape (m,)
        The held input.
    rule : RelativeRule
    max_interval : int

    Returns
    -------
    int
        That step, or ``max_interval`` when the rule does not fire before it.
    """
    xi = np.asarray(x, dtype=float)
    for i in range(1, max_interval):
        xi = A @ xi + B @ u + np.zeros_like(xi)  # the plant's expression A x + B u + w, w = 0
        if rule.fires(xi):
            return i
    return max_interval


class RelativeTriggeredFeedback:
    """``etc-relative`` and ``stc-lqr``: u = sat_U(K x(t_k)) held, with the relative rule.

    Parameters
    ----------
    A, B : ndarray, shapes (n, n), (n, m)
    U : Polytope
        Input set (for sat_U).
    K : ndarray, shape (m, n)
    opts : RelativeTriggerOptions
        σ, the norm and ``max_interval``.
    self_triggered : bool
        False: ``etc-relative`` (the plant tests the rule every step, a ``relative`` plan).
        True: ``stc-lqr`` (the controller predicts the firing step, a ``scheduled`` plan).
    """

    terminal_reading: str | None = None  # no (2.13h) here

    def __init__(self, A: np.ndarray, B: np.ndarray, U: Polytope, K: np.ndarray, opts: RelativeTriggerOptions,
                 self_triggered: bool = False) -> None:
        self.A, self.B, self.U = np.asarray(A, float), np.asarray(B, float), U
        self.K = np.atleast_2d(np.asarray(K, dtype=float))
        if self.K.shape != (self.B.shape[1], self.A.shape[0]):
            raise DesignInputError(f"field 'gains[0]': K must be ({self.B.shape[1]}, {self.A.shape[0]}), "
                                   f"got {self.K.shape}")
        self.saturate = saturation(U)
        self.opts = opts
        self.self_triggered = bool(self_triggered)

    @classmethod
    def from_scenario(cls, scn: Scenario) -> RelativeTriggeredFeedback:
        """The controller of an ``etc-relative`` or ``stc-lqr`` scenario.

        Parameters
        ----------
        scn : Scenario

        Returns
        -------
        RelativeTriggeredFeedback
        """
        return cls(scn.A, scn.B, scn.U, feedback_gain(scn), scn.opts, self_triggered=scn.controller == "stc-lqr")

    def reset(self) -> None:
        """Nothing to forget: each plan depends on the measurement alone."""

    def trigger_tables(self) -> None:
        """None: the relative rule travels in each plan, there are no tables (:class:`Controller`)."""
        return None

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """The plan answering x(t): the held input and the relative rule (or its predicted step).

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)
        u_ahead : ndarray, shape (d, m), optional
            Must be empty (refused otherwise: no delay compensation here).

        Returns
        -------
        Decision
        """
        refuse_u_ahead(u_ahead, self)
        start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        L = self.opts.max_interval
        u = self.saturate(self.K @ x)
        inputs = np.tile(u, (L, 1))
        nominal = [x]
        for _ in range(L):
            nominal.append(self.A @ nominal[-1] + self.B @ u)
        rule = RelativeRule(sigma=self.opts.sigma, norm=self.opts.norm, ref=x.copy())
        if self.self_triggered:
            H = relative_fire_step(self.A, self.B, x, u, rule, L)
            plan = Plan(t=t, inputs=inputs, nominal=np.array(nominal), kind=TRIGGER_SCHEDULED, sample_after=H,
                        note=f"stc: relative rule (sigma={self.opts.sigma:g}, norm {self.opts.norm}) "
                             f"predicted to fire at step {H} (cap {L})")
        else:
            plan = Plan(t=t, inputs=inputs, nominal=np.array(nominal), kind=TRIGGER_RELATIVE, sample_after=L,
                        relative=rule,
                        note=f"etc: relative rule sigma={self.opts.sigma:g}, norm {self.opts.norm}, cap {L}")
        return Decision(plan=plan, solve_time_s=time.perf_counter() - start)


class SampledPeriodicMPC:
    """``periodic-h``: the chapter-2 periodic MPC measured every h steps.

    Each plan is the periodic controller's (the whole prediction u*(0..N-1) rides along) with
    H = h: the plant applies u*(0), ..., u*(h-1) and measures again at t + h. A fallback plan
    (the QP was infeasible) keeps its H = 1, as in the periodic controller.

    Parameters
    ----------
    inner : InterpolationMPC
        The chapter-2 controller in its ``periodic`` mode.
    h : int
        Steps between measurements (1 <= h <= N).
    """

    def __init__(self, inner, h: int) -> None:
        self.inner, self.h = inner, int(h)
        self.terminal_reading = inner.terminal_reading

    @classmethod
    def from_scenario(cls, scn: Scenario) -> SampledPeriodicMPC:
        """The controller of a ``periodic-h`` scenario (the periodic MPC's design and x(0) check).

        Parameters
        ----------
        scn : Scenario

        Returns
        -------
        SampledPeriodicMPC
        """
        from controller.interpolation import InterpolationMPC  # the chapter-2 controller imports scenario

        opts: SampledInterpolationOptions = scn.opts
        base = {k: v for k, v in scn.options.items() if k != "h"}
        inner = InterpolationMPC.from_scenario(scn.replace(controller="periodic", options=base))
        return cls(inner, opts.h)

    @property
    def design(self):
        """The chapter-2 design of the inner controller."""
        return self.inner.design

    def reset(self) -> None:
        """The inner controller keeps no state between decisions."""
        self.inner.reset()

    def trigger_tables(self) -> None:
        """None: periodic plans carry no trigger sets (:class:`Controller`)."""
        return None

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """The periodic controller's plan with the next measurement due after h steps.

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)
        u_ahead : ndarray, shape (d, m), optional
            Must be empty (refused by the inner controller otherwise).

        Returns
        -------
        Decision
        """
        dec = self.inner.step(t, x, u_ahead)
        plan = dec.plan
        if plan.status == "optimal":
            plan = dataclasses.replace(plan, sample_after=min(self.h, plan.length),
                                       note=f"{plan.note}; sampled every h={self.h}")
        return Decision(plan=plan, solve_time_s=dec.solve_time_s, extra=dec.extra)
