"""The plant of a scenario's ``[model]`` table: x(t+1) = f(x(t), u(t), w(t), v(t)), w drawn per step.

Reproducibility of the parameters
---------------------------------
The additive disturbance v(t) is drawn by :func:`plant.simulation.disturbance_sequence` from
the scenario's W and seed, as for the linear plants. The parameters w(t) are drawn inside the
plant, once per step, from their own generator
``numpy.random.default_rng(SeedSequence([seed, PARAMETER_STREAM]))``: one uniform draw per
declared parameter and step, in the order declared, whatever the law and whatever the
controller does, so the t-th step of a run with a given seed always uses the same w.
``parameter_law`` (:data:`PARAMETER_LAWS`) is ``"uniform"`` (i.i.d. uniform on each
interval), ``"vertices"`` (each parameter at its lower or upper end with probability 1/2:
extreme uncertainty), ``"nominal"``, ``"low"`` or ``"high"`` (constant).

With one parameter this is the stream the built-in Chen–Allgöwer plant drew its mu from
(same seed sequence, one draw a step, the same affine map), so its runs are unchanged.
"""

from __future__ import annotations

import numpy as np

from controller.nonlinear_model import NonlinearModel
from controller.settings import PARAMETER_LAWS, PARAMETER_STREAM


class NonlinearPlant:
    """x(t+1) = f(x, u, w(t), v(t)) with w(t) drawn per step (see the module docstring).

    Parameters
    ----------
    model : NonlinearModel
    x0 : ndarray, shape (n,)
    parameter_law : str
        One of :data:`PARAMETER_LAWS`.
    seed : int
        Seed of the parameter generator (the run's seed; reseed with :meth:`reset`).

    Raises
    ------
    ValueError
        For an unknown ``parameter_law``.
    """

    def __init__(self, model: NonlinearModel, x0: np.ndarray, parameter_law: str = "uniform", seed: int = 0) -> None:
        if parameter_law not in PARAMETER_LAWS:
            raise ValueError(f"parameter_law must be one of {', '.join(PARAMETER_LAWS)}, got {parameter_law!r}")
        self.model, self.parameter_law = model, parameter_law
        self.f = model.evaluator()
        self.lo, self.hi = model.parameter_box
        self.nominal = model.nominal_parameters
        self.x0 = np.asarray(x0, float).copy()
        self.x = self.x0.copy()
        self.parameter_history: list[np.ndarray] = []
        self.seed_uncertainty(seed)

    def seed_uncertainty(self, seed: int) -> None:
        """Restart the parameter generator from ``seed`` (:meth:`reset` with a seed does this).

        Parameters
        ----------
        seed : int
        """
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, PARAMETER_STREAM]))
        self.parameter_history = []

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Back to x(0), with the parameter stream restarted (from ``seed`` when given).

        Parameters
        ----------
        seed : int, optional
            The run's seed; the current one when None.

        Returns
        -------
        ndarray, shape (n,)
            x(0).
        """
        self.x = self.x0.copy()
        self.seed_uncertainty(self.seed if seed is None else seed)
        return self.x.copy()

    def draw_parameters(self) -> np.ndarray:
        """The next parameter vector of the stream (advances it by one step).

        Returns
        -------
        ndarray, shape (p,)
        """
        if not len(self.lo):
            return self.nominal
        # one uniform draw per parameter and step whatever the law: the stream stays aligned across laws
        r = self._rng.uniform(size=len(self.lo))
        law = self.parameter_law
        if law == "uniform":
            return self.lo + r * (self.hi - self.lo)
        if law == "vertices":
            return np.where(r < 0.5, self.lo, self.hi)
        if law == "low":
            return self.lo.copy()
        if law == "high":
            return self.hi.copy()
        return self.nominal.copy()

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The successor of an arbitrary ``x`` under the next parameters of the stream (drawn and kept).

        Parameters
        ----------
        x : ndarray, shape (n,)
        u : ndarray, shape (m,)
        w : ndarray, shape (n,)
            The disturbance stream's w(t) (its first entries are the model's declared disturbances).

        Returns
        -------
        ndarray, shape (n,)

        Raises
        ------
        ModelEvaluationError
            Where f cannot be evaluated (a math domain error, a division by zero).
        """
        p = self.draw_parameters()
        self.parameter_history.append(p)
        return self.f(x, u, p, w)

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
        self.x = self.transition(self.x, u, w)
        return self.x.copy()
