"""The guard: a controller that answers every measurement, whatever the state.

A controller's solve can fail on a state it was never designed for: a non-finite state (the
plant's state overflowed), a huge one (the LP's data overflow: ``linprog`` refuses ``b_ub``
holding ``inf``), or an infeasible or raising solve (a solver's own failure, e.g.
:class:`controller.minmax_qp.MinMaxError` when OSQP ends a chapter-3 QP as "problem non convex"
on a state far outside the region the tube baseline was designed for: seen under 10 % loss). :class:`GuardedController` wraps any
:class:`~controller.protocols.Controller` and answers such a measurement with a *fallback
plan* instead of an exception: one step of the scenario's declared fallback input
(``network.fallback``, :data:`controller.settings.DEFAULT_FALLBACK`; ``hold``: the input the
controller's last plan gives for that step, ``zero``: zeros), ``sample_after = 1`` (the plant
measures again at the next step), status ``"fallback"`` (so it counts as an infeasible solve)
and the reason in ``note``. Each fallback is counted (:attr:`GuardedController.fallbacks`) and
kept as an event (:meth:`GuardedController.take_events`).

The controller node, :func:`plant.simulation.simulate` and ``ncs verify`` all wrap their
controller with :func:`protected` (the guard inside the delay compensation), so they answer the
same measurements with the same plans.
"""

from __future__ import annotations

import math
import time

import numpy as np

from controller.delay import compensated
from controller.errors import InputError
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.protocols import Wrapper
from controller.settings import DEFAULT_FALLBACK, FALLBACKS

# A state with an entry beyond this is answered with the fallback without solving: above about
# 1e154 the quadratic forms x'Px of the online problems overflow to inf (and the solvers refuse
# inf in their data). Below it the controllers' own least-violating fallbacks are kept, so runs
# that diverge without overflowing (README's network table) are answered as before.
HUGE_STATE = 1e150


class GuardedController(Wrapper):
    """``inner`` with a fallback plan wherever it cannot give a finite plan.

    Parameters
    ----------
    inner : Controller
    n, m : int
        State and input dimensions.
    fallback : str
        The declared fallback rule, one of :data:`controller.settings.FALLBACKS`.
    limit : float
        States with an entry of magnitude above this get the fallback without a solve.

    Attributes
    ----------
    fallbacks : int
        Fallback plans given so far.
    """

    def __init__(self, inner, n: int, m: int, fallback: str = DEFAULT_FALLBACK, limit: float = HUGE_STATE) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback rule {fallback!r}: one of {', '.join(FALLBACKS)}")
        self.inner, self.n, self.m, self.fallback, self.limit = inner, n, m, fallback, limit
        self.fallbacks = 0
        self._last: Plan | None = None
        self._events: list[dict] = []

    def reset(self) -> None:
        """Reset the inner controller and forget the last plan (the ``hold`` input) and the counts."""
        super().reset()
        self._last = None
        self.fallbacks = 0
        self._events = []

    def take_events(self) -> list[dict]:
        """The fallbacks since the last call, oldest first: ``{"t", "reason"}`` each.

        Returns
        -------
        list of dict
        """
        out, self._events = self._events, []
        return out

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """The inner controller's decision, or a fallback plan (see the module docstring).

        Parameters
        ----------
        t : int
        x : ndarray, shape (n,)
        u_ahead : ndarray, shape (d, m), optional

        Returns
        -------
        Decision

        Raises
        ------
        InputError
            What the inner controller raises on purpose (e.g. ``u_ahead`` it cannot use): a
            configuration error, not a state it cannot handle.
        """
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        # on the list of a state's few entries: numpy's reductions cost microseconds each per call
        entries = x.ravel().tolist()
        size = max(map(abs, entries), default=0.0)
        if not all(map(math.isfinite, entries)):
            reason = "the state is not finite"
        elif size > self.limit:
            reason = f"the state is huge (max |x_i| = {size:.3g} > {self.limit:g})"
        else:
            try:
                with np.errstate(all="ignore"):
                    decision = self.inner.step(t, x, u_ahead)
            except InputError:
                raise  # a configuration the controller refuses on purpose (e.g. u_ahead it cannot use)
            except Exception as exc:  # noqa: BLE001 -- any failure of the solve becomes the fallback
                reason = f"the solve failed: {type(exc).__name__}: {exc}"
            else:
                p = decision.plan
                if _finite_plan(p):
                    self._last = p
                    return decision
                reason = "the solve gave a plan that is not finite"
        self.fallbacks += 1
        self._events.append({"t": int(t), "reason": reason})
        return Decision(self._fallback_plan(int(t), x, reason), time.perf_counter() - t0)

    def _fallback_plan(self, t: int, x: np.ndarray, reason: str) -> Plan:
        u = np.zeros(self.m)
        if self.fallback == "hold" and self._last is not None:
            i = t - self._last.t
            if i >= 0:
                u = np.asarray(self._last.inputs[min(i, self._last.length - 1)], dtype=float)
        x0 = x if np.all(np.isfinite(x)) else np.zeros(self.n)
        return Plan(t=t, inputs=u.reshape(1, self.m).copy(), nominal=np.vstack([x0, x0]), kind=TRIGGER_SCHEDULED,
                    status="fallback", note=f"fallback {self.fallback}: {reason}", sample_after=1)


def _finite_plan(p: Plan) -> bool:
    # on lists, as for the state: a plan is tens of entries, and numpy's isfinite + all cost
    # microseconds a call (a decision is about 50 us)
    return bool(math.isfinite(p.cost) and all(map(math.isfinite, np.ravel(p.inputs).tolist()))
                and all(map(math.isfinite, np.ravel(p.nominal).tolist()))
                and all(map(math.isfinite, np.ravel(np.asarray(p.lam, dtype=float)).tolist())))


def protected(scn, inner):
    """``inner`` guarded (:class:`GuardedController`) and then delay-compensated as the scenario says.

    Parameters
    ----------
    scn : Scenario
    inner : Controller

    Returns
    -------
    Controller
        A :class:`GuardedController`, or a :class:`controller.delay.DelayCompensated` around one.
    """
    return compensated(scn, GuardedController(inner, scn.n, scn.m, scn.net.fallback))


def guard_of(ctrl) -> GuardedController | None:
    """The :class:`GuardedController` in ``ctrl`` (itself or inside a delay compensation), or None."""
    return next((c for c in Wrapper.layers(ctrl) if isinstance(c, GuardedController)), None)


def controller_class(ctrl) -> str:
    """The class name a run reports for ``ctrl``: the guarded controller's, not the guard's.

    ``DelayCompensated`` for a compensated controller (as before the guard), else the class of
    the controller the guard wraps.
    """
    guard = guard_of(ctrl)
    if guard is None or ctrl is not guard:
        return type(ctrl).__name__
    return type(guard.inner).__name__

