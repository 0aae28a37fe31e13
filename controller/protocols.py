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

from controller.plan import Decision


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

        ``u_ahead`` (shape (d, m)) are the inputs the plant applies at t .. t+d-1 before the
        answer can take force; only delay compensation uses them, and a plain controller
        refuses a non-empty one.
        """
        ...


@runtime_checkable
class Plant(Protocol):
    """What the loop needs of a plant model: x(t+1) = f(x(t), u(t), w(t)) with its own streams."""

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Back to x(0), with the parametric-uncertainty stream restarted from ``seed``."""
        ...

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Apply ``u`` under disturbance ``w``; the new state."""
        ...

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The successor of an arbitrary ``x`` (advances the parametric stream by one step)."""
        ...
