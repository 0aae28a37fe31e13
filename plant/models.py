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

    def reset(self, x0: np.ndarray | None = None) -> np.ndarray:
        if x0 is not None:
            self.x0 = np.asarray(x0, float).copy()
        self.x = self.x0.copy()
        return self.x.copy()

    def next_state(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return self.A @ x + self.B @ u + w

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        self.x = self.next_state(self.x, u, w)
        return self.x.copy()
