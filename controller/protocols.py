"""The two small typed interfaces every loop is written against (gymnasium's ``Env`` is the model).

A :class:`Controller` maps a measurement to a :class:`~controller.plan.Decision`; a
:class:`Plant` owns its state and its random streams and advances by one step. The
reference simulation, the nodes, verify and the benchmarks call only these methods, so a
wrapper (delay compensation) or a user's own controller slots in without any branching on
concrete types.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from controller.errors import InputError
from controller.plan import Decision
from controller.trigger_sets import TriggerTables


@runtime_checkable
class Controller(Protocol):
    """What the loop needs of a controller.

    A controller whose event plans carry trigger sets may also have a method
    ``trigger_tables() -> controller.trigger_sets.TriggerTables | None``: the offline tables
    from which the plant rebuilds those sets out of a plan's λ*. The controller node
    publishes them once at start-up (the ``design`` message); in process the plans carry
    them (:attr:`controller.plan.Plan.trigger`). It is optional: :func:`trigger_tables_of`
    gives None for controllers without it.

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


def trigger_tables_of(controller: object) -> TriggerTables | None:
    """The trigger tables a controller's event plans are rebuilt from, or None (the default).

    Looks through wrappers that keep the wrapped controller as ``inner`` (delay compensation).

    Parameters
    ----------
    controller : object

    Returns
    -------
    TriggerTables or None
    """
    seen = 0
    while controller is not None and seen < 8:
        method = getattr(controller, "trigger_tables", None)
        if callable(method):
            return method()
        controller = getattr(controller, "inner", None)
        seen += 1
    return None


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
        When ``obj`` lacks ``terminal_reading``, ``reset`` or ``step``.
    """
    if not isinstance(obj, Controller):
        missing = [a for a in ("terminal_reading", "reset", "step") if not hasattr(obj, a)]
        raise InputError(f"{origin}: {type(obj).__name__} is not a controller (controller.protocols.Controller): "
                         f"it lacks {', '.join(missing)}")
    return obj
