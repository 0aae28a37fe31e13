"""The Chen–Allgöwer plant (ours): the model of :mod:`controller.chen_allgower` with its mu stream.

Reproducibility of mu
---------------------
The additive disturbance v(t) is drawn by :func:`plant.simulation.disturbance_sequence` from
the scenario's W and seed, as for the linear plants. The parameter mu(t) is drawn inside the
plant, once per step, from its own generator
``numpy.random.default_rng(SeedSequence([seed, MU_STREAM]))``: the t-th step of a run with a
given seed always uses the same mu, whatever the controller does. ``mu_law`` is ``"uniform"``
(i.i.d. uniform on [mu_lo, mu_hi]), ``"vertices"`` (mu_lo or mu_hi with probability 1/2 each:
extreme uncertainty), ``"nominal"``, ``"low"`` or ``"high"`` (constant).
"""

from __future__ import annotations

import numpy as np

from controller.chen_allgower import MU_LAWS, MU_STREAM, chen_allgower_mapping, chen_allgower_step
from controller.scenario import Scenario, scenario_from_mapping


class ChenAllgowerPlant:
    """x(t+1) = x + T f(x, u, mu(t)) + v(t), mu(t) drawn per step (see the module docstring).

    The model's parameters have no defaults here: a scenario's come from
    :class:`controller.settings.ChenAllgowerSettings` (:func:`plant_from_scenario`), whose
    defaults are the built-in example's (T = 0.2, see :mod:`controller.chen_allgower`).

    Parameters
    ----------
    x0 : ndarray, shape (2,)
    T : float
        Euler step.
    mu_lo, mu_hi : float
        Interval of the uncertain parameter.
    mu_law : str
        One of :data:`MU_LAWS`.
    seed : int
        Seed of the mu generator (the run's seed; reseed with :meth:`reset`).

    Raises
    ------
    ValueError
        For an unknown ``mu_law`` or ``mu_lo > mu_hi``.
    """

    def __init__(self, x0: np.ndarray, T: float, mu_lo: float, mu_hi: float, mu_law: str,
                 seed: int = 0) -> None:
        if mu_law not in MU_LAWS:
            raise ValueError(f"mu_law must be one of {', '.join(MU_LAWS)}, got {mu_law!r}")
        if not mu_lo <= mu_hi:
            raise ValueError(f"need mu_lo <= mu_hi, got {mu_lo} > {mu_hi}")
        self.T, self.mu_lo, self.mu_hi, self.mu_law = float(T), float(mu_lo), float(mu_hi), mu_law
        self.x0 = np.asarray(x0, float).copy()
        self.x = self.x0.copy()
        self.mu_history: list[float] = []
        self.seed_uncertainty(seed)

    def seed_uncertainty(self, seed: int) -> None:
        """Restart the mu generator from ``seed`` (:meth:`reset` with a seed does this).

        Parameters
        ----------
        seed : int
        """
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, MU_STREAM]))
        self.mu_history = []

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Back to x(0), with the mu stream restarted (from ``seed`` when given).

        Parameters
        ----------
        seed : int, optional
            The run's seed; the current one when None.

        Returns
        -------
        ndarray, shape (2,)
            x(0).
        """
        self.x = self.x0.copy()
        self.seed_uncertainty(self.seed if seed is None else seed)
        return self.x.copy()

    def draw_mu(self) -> float:
        """The next mu of the stream (advances it by one step).

        Returns
        -------
        float
        """
        # One uniform draw per step whatever the law, so the stream stays aligned across laws.
        r = float(self._rng.uniform())
        if self.mu_law == "uniform":
            return self.mu_lo + r * (self.mu_hi - self.mu_lo)
        if self.mu_law == "vertices":
            return self.mu_lo if r < 0.5 else self.mu_hi
        if self.mu_law == "low":
            return self.mu_lo
        if self.mu_law == "high":
            return self.mu_hi
        return 0.5 * (self.mu_lo + self.mu_hi)

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The successor of an arbitrary ``x`` under the next mu of the stream (drawn and kept).

        Parameters
        ----------
        x : ndarray, shape (2,)
        u : ndarray, shape (1,)
        w : ndarray, shape (2,)
            The additive disturbance v(t).

        Returns
        -------
        ndarray, shape (2,)
        """
        mu = self.draw_mu()
        self.mu_history.append(mu)
        return chen_allgower_step(x, u, mu, self.T) + np.asarray(w, float)

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Apply ``u`` under disturbance ``w``.

        Parameters
        ----------
        u : ndarray, shape (1,)
        w : ndarray, shape (2,)

        Returns
        -------
        ndarray, shape (2,)
            The new state.
        """
        self.x = self.transition(self.x, u, w)
        return self.x.copy()


def plant_from_scenario(scn: Scenario) -> ChenAllgowerPlant:
    """The plant of the scenarios with ``plant = "chen-allgower"`` (plant/simulation.PLANTS).

    Parameters
    ----------
    scn : Scenario
        Its model parameters are ``scn.model`` (parsed with the scenario's options).

    Returns
    -------
    ChenAllgowerPlant
    """
    m = scn.model
    return ChenAllgowerPlant(scn.x0, T=m.T, mu_lo=m.mu_lo, mu_hi=m.mu_hi, mu_law=m.mu_law, seed=scn.seed)


def chen_allgower_scenario(controller: str, **options) -> Scenario:
    """The built-in nonlinear chapter 3 scenario (ours), ``controller`` a ch3-nonlinear-* family."""
    return scenario_from_mapping(chen_allgower_mapping(controller, **options))
