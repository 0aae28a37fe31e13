"""Disturbance generators, each seeded explicitly and owning its random generator."""

from __future__ import annotations

import numpy as np

from controller.polytope import Polytope, Zonotope


class Disturbance:
    """Draws w(t) in W, one vector per step, reproducibly from ``seed``.

    Parameters
    ----------
    W : Polytope or Zonotope
        The disturbance set, in R^q.
    law : str
        ``"uniform"`` (uniform on W, by rejection from its bounding box; for a zonotope
        c + G t, t uniform on the cube [-1, 1]^k), ``"vertices"`` (a vertex of W drawn
        uniformly: the extreme disturbances; for a zonotope, a corner c + G t, t in {-1, 1}^k,
        and for a box without interior, a corner of the box), or ``"zero"``.
    seed : int
    E : ndarray, shape (n, q), optional
        Disturbance input: each draw is E w ∈ R^n (w itself without E). The random stream is
        that of W alone, so E = None reproduces the draws of (2.1) bit for bit.
    """

    def __init__(self, W: Polytope | Zonotope, law: str = "uniform", seed: int = 0,
                 E: np.ndarray | None = None) -> None:
        if law not in ("uniform", "vertices", "zero"):
            raise ValueError(f"unknown disturbance law {law!r}")
        self.W, self.law, self.seed = W, law, seed
        self.E = None if E is None else np.asarray(E, dtype=float)
        n = W.dim
        self._out_dim = n if self.E is None else self.E.shape[0]
        self._hi = np.asarray(W.support(np.eye(n)), dtype=float)
        self._lo = -np.asarray(W.support(-np.eye(n)), dtype=float)
        self._hi = np.maximum(self._hi, self._lo)  # a flat axis: the LP's round-off may cross
        self._vertices = None
        if law == "vertices" and isinstance(W, Polytope):
            flat = np.any(self._hi - self._lo <= 1e-12)
            self._vertices = (np.array(np.meshgrid(*zip(self._lo, self._hi))).reshape(n, -1).T if flat
                              else W.vertices())
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the stream (from ``seed`` when given)."""
        if seed is not None:
            self.seed = seed
        self._rng = np.random.default_rng(self.seed)

    def sample(self) -> np.ndarray:
        """One draw, shape (n,): E w, or w without E."""
        w = self._draw()
        return w if self.E is None else self.E @ w

    def _draw(self) -> np.ndarray:
        if self.law == "zero":
            return np.zeros(self.W.dim)
        if isinstance(self.W, Zonotope):
            k = self.W.G.shape[1]
            t = (self._rng.choice([-1.0, 1.0], size=k) if self.law == "vertices"
                 else self._rng.uniform(-1.0, 1.0, size=k))
            return self.W.c + self.W.G @ t
        if self.law == "vertices":
            return self._vertices[self._rng.integers(len(self._vertices))].copy()
        for _ in range(10_000):
            w = self._rng.uniform(self._lo, self._hi)
            if self.W.contains(w):
                return w
        raise RuntimeError("rejection sampling of W failed: W is too thin inside its bounding box")

    def sequence(self, steps: int) -> np.ndarray:
        """``steps`` draws, shape (steps, n): the realisation shared by controllers for a seed."""
        return np.array([self.sample() for _ in range(steps)]).reshape(steps, self._out_dim)
