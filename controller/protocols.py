"""The two small typed interfaces every loop is written against (gymnasium's ``Env`` is the model).

A :class:`Controller` maps a measurement to a :class:`~controller.plan.Decision`; a
:class:`Plant` owns its state and its random streams and advances by one step. The
reference simulation, the nodes, verify and the benchmarks call only these methods, so a
wrapper (delay compensation) or a user's own controller slots in without any branching on
concrete types.
"""

from __future__ import annotations

from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from controller.errors import InputError
from controller.plan import Decision
from controller.trigger_sets import TriggerTables


@runtime_checkable
class Controller(Protocol):
    """What the loop needs of a controller.

    Attributes
    ----------
    terminal_reading : str or None
        The chapter-2 reading of (2.13h) the controller uses, reported in every run; None for
        controllers without one.
    """

    terminal_reading: str | None

    def reset(self) -> None:
        """Forget what earlier decisions left behind (warm starts), as at the start of a run."""
        ...

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """The plan answering the measurement ``x`` of step ``t``.

        Parameters
        ----------
        t : int
            Step of the measurement.
        x : ndarray, shape (n,)
        u_ahead : ndarray, shape (d, m), optional
            The inputs the plant applies at t .. t+d-1 before the answer can take force; only
            delay compensation uses them, and a plain controller refuses a non-empty one
            (:func:`refuse_u_ahead`).

        Returns
        -------
        Decision
        """
        ...

    def trigger_tables(self) -> TriggerTables | None:
        """The offline tables from which the plant rebuilds event plans' trigger sets, or None.

        The sets (2.17) of an event plan follow from its λ* and these tables; the controller
        node publishes them once, before its first plan (the recorded ``design`` message), and
        in process the plans carry them (:attr:`controller.plan.Plan.trigger`). None for
        controllers whose plans have no trigger sets (periodic and self-triggered ones).

        Returns
        -------
        TriggerTables or None
        """
        ...


@runtime_checkable
class Plant(Protocol):
    """What the loop needs of a plant model: x(t+1) = f(x(t), u(t), w(t)) with its own streams."""

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Back to x(0), with the parametric-uncertainty stream restarted from ``seed``.

        Parameters
        ----------
        seed : int, optional
            The run's seed; the plant's current one when None.

        Returns
        -------
        ndarray, shape (n,)
            x(0).
        """
        ...

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Apply ``u`` under disturbance ``w``.

        Parameters
        ----------
        u : ndarray, shape (m,)
        w : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n,)
            The new state.
        """
        ...

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The successor of an arbitrary ``x`` (advances the parametric stream by one step).

        Parameters
        ----------
        x : ndarray, shape (n,)
        u : ndarray, shape (m,)
        w : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n,)
        """
        ...


class Wrapper:
    """A controller around another (``inner``): what it does not change is the inner one's.

    The delay compensation and the guard both wrap a controller; the terminal reading, the
    trigger tables and the reset pass through (a subclass that keeps state of its own extends
    :meth:`reset`).
    """

    inner: Controller

    @property
    def terminal_reading(self) -> str | None:
        """The inner controller's reading of (2.13h) (reported by the controller node)."""
        return self.inner.terminal_reading

    def trigger_tables(self) -> TriggerTables | None:
        """The inner controller's trigger tables (a wrapper does not change the sets)."""
        return self.inner.trigger_tables()

    def reset(self) -> None:
        """Reset the inner controller."""
        self.inner.reset()

    @staticmethod
    def layers(ctrl: object) -> Iterator[object]:
        """``ctrl`` and each controller it wraps, outermost first (a :class:`Wrapper`'s ``inner``,
        down to the first controller that wraps none).

        Parameters
        ----------
        ctrl : object
            A controller, or None (no layers).

        Yields
        ------
        object
        """
        while ctrl is not None:
            yield ctrl
            ctrl = ctrl.inner if isinstance(ctrl, Wrapper) else None


class SelfTriggeredBase:
    """What the chapter-3 controllers share: no (2.13h) reading, no trigger sets, warm starts.

    Subclasses keep their warm starts in ``_warm`` and the last decision's per-horizon
    solutions in ``last_solutions``; :meth:`reset` forgets both.
    """

    terminal_reading: str | None = None  # the chapter 2 reading of (2.13h); none here

    def trigger_tables(self) -> None:
        """None: self-triggered plans carry no trigger sets (:class:`Controller`)."""
        return None

    def reset(self) -> None:
        """Forget the warm starts of earlier decisions, as at the start of a run."""
        self._warm.clear()
        self.last_solutions = []


def refuse_u_ahead(u_ahead: np.ndarray | list | None, controller: object) -> None:
    """Refuse inputs ahead given to a controller that does not compensate delay.

    Parameters
    ----------
    u_ahead : array_like, shape (d, m), or None
        What the measurement carried; None or empty is accepted.
    controller : object
        The controller refusing them (named in the message).

    Raises
    ------
    InputError
        When ``u_ahead`` holds any input: the plant compensates ``d`` steps of delay but the
        controller was not wrapped in :class:`controller.delay.DelayCompensated`.
    """
    if u_ahead is not None and np.asarray(u_ahead, dtype=float).size:
        d = len(u_ahead)
        raise InputError(f"{type(controller).__name__}.step got u_ahead with {d} input(s), but it does not "
                         "compensate delay: wrap it with controller.delay.compensated (network.compensate_steps)")


def check_controller(obj: object, origin: str) -> Controller:
    """``obj`` itself if it implements :class:`Controller`, else a clear error.

    Parameters
    ----------
    obj : object
        What a factory returned.
    origin : str
        Where it came from (named in the message), e.g. the ``--controller-factory`` spec.

    Returns
    -------
    Controller

    Raises
    ------
    InputError
        When ``obj`` lacks ``terminal_reading``, ``reset``, ``step`` or ``trigger_tables``.
    """
    if not isinstance(obj, Controller):
        missing = [a for a in ("terminal_reading", "reset", "step", "trigger_tables") if not hasattr(obj, a)]
        raise InputError(f"{origin}: {type(obj).__name__} is not a controller (controller.protocols.Controller): "
                         f"it lacks {', '.join(missing)}")
    return obj
