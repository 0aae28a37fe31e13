"""Plant models: x(t+1) = f(x(t), u(t), w(t))."""

from __future__ import annotations

import numpy as np


class LinearPlant:
    """x(t+1) = A x(t) + B u(t) + w(t)  (2.1).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    x0 : ndarray, shape (n,)
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, x0: np.ndarray) -> None:
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.x0 = np.asarray(x0, float).copy()
        self.x = self.x0.copy()

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Back to x(0).

        Parameters
        ----------
        seed : int, optional
            Accepted for the :class:`~controller.protocols.Plant` protocol; this plant has no
            random stream of its own (its disturbance w is an input).

        Returns
        -------
        ndarray, shape (n,)
            x(0).
        """
        self.x = self.x0.copy()
        return self.x.copy()

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The successor A x + B u + w of an arbitrary state.

        Parameters
        ----------
        x : ndarray, shape (n,)
        u : ndarray, shape (m,)
        w : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n,)
        """
        return self.A @ x + self.B @ u + w

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Apply ``u`` under disturbance ``w``.

        Parameters
        ----------
        u : ndarray, shape (m,)
        w : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n,)
            The new state x(t+1).
        """
        self.x = self.transition(self.x, u, w)
        return self.x.copy()
