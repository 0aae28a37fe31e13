"""Disturbance generators, each seeded explicitly and owning its random generator."""

from __future__ import annotations

import numpy as np

from controller.polytope import Polytope


class Disturbance:
    """Draws w(t) in W, one vector per step, reproducibly from ``seed``.

    Parameters
    ----------
    W : Polytope
        The disturbance set.
    law : str
        ``"uniform"`` (uniform on W, by rejection from its bounding box), ``"vertices"``
        (a vertex of W drawn uniformly: the extreme disturbances), or ``"zero"``.
    seed : int
    """

    def __init__(self, W: Polytope, law: str = "uniform", seed: int = 0) -> None:
        if law not in ("uniform", "vertices", "zero"):
            raise ValueError(f"unknown disturbance law {law!r}")
        self.W, self.law, self.seed = W, law, seed
        n = W.dim
        self._hi = np.asarray(W.support(np.eye(n)), dtype=float)
        self._lo = -np.asarray(W.support(-np.eye(n)), dtype=float)
        self._vertices = W.vertices() if law == "vertices" else None
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the stream (from ``seed`` when given)."""
        if seed is not None:
            self.seed = seed
        self._rng = np.random.default_rng(self.seed)

    def sample(self) -> np.ndarray:
        """One draw, shape (n,)."""
        if self.law == "zero":
            return np.zeros(self.W.dim)
        if self.law == "vertices":
            return self._vertices[self._rng.integers(len(self._vertices))].copy()
        for _ in range(10_000):
            w = self._rng.uniform(self._lo, self._hi)
            if self.W.contains(w):
                return w
        raise RuntimeError("rejection sampling of W failed: W is too thin inside its bounding box")

    def sequence(self, steps: int) -> np.ndarray:
        """``steps`` draws, shape (steps, n): the realisation shared by controllers for a seed."""
        return np.array([self.sample() for _ in range(steps)])
