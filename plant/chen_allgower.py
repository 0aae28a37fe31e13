"""The Euler-discretised Chen–Allgöwer system with uncertain mu and additive disturbance (ours).

Continuous time (Chen and Allgöwer, Automatica 1998)::

    x1' = x2 + u (mu + (1 - mu) x1)
    x2' = x1 + u (mu - 4 (1 - mu) x2)

Discretised by explicit Euler with step T, plus an additive disturbance v in V::

    x(t+1) = x(t) + T f(x(t), u(t), mu(t)) + v(t)

For fixed (x, u) the map is affine in (mu, v); the parametric term ``mu u [1 - x1, 1 + 4 x2]``
vanishes with u, i.e. near the origin of the closed loop.

The example (SPEC, chapter 3 example) is ours: the thesis' section 3.6 is missing from our copy.
Our numbers: T = 0.2, mu in [0.45, 0.55] around 0.5, V = [-0.0005, 0.0005]^2, X = [-1, 1]^2,
U = [-2, 2] (Chen and Allgöwer's input bound), Q = I, R = 1, N = 8 with candidate H = 1..5,
x(0) = [-0.35, 0.25]. Why these: the linearisation has an uncontrollable mode along [1, -1]
with eigenvalue 1 - T (B is parallel to [1, 1]), so the terminal set's RPI margin is at most
T times its size; with T = 0.1 a nonempty X_f (with the sampled nonlinear residual) is tiny and
5 steps barely move the slow mode. T = 0.2, N = 8 give X_f = [-0.08, 0.08]^2 and a usable region.

Reproducibility of mu
---------------------
The additive disturbance v(t) is drawn by :func:`plant.simulation.disturbance_sequence` from
the scenario's W and seed, as for the linear plants. The parameter mu(t) is drawn inside the
plant, once per :meth:`ChenAllgowerPlant.step` call, from its own generator
``numpy.random.default_rng(SeedSequence([seed, MU_STREAM]))``: the t-th step of a run with a
given seed always uses the same mu, whatever the controller does. ``mu_law`` is ``"uniform"``
(i.i.d. uniform on [mu_lo, mu_hi]), ``"vertices"`` (mu_lo or mu_hi with probability 1/2 each:
extreme uncertainty), ``"nominal"``, ``"low"`` or ``"high"`` (constant).
"""

from __future__ import annotations

import numpy as np

MU_STREAM = 0x6D75  # "mu": keeps the mu draws independent of the additive-disturbance stream
MU_LAWS = ("uniform", "vertices", "nominal", "low", "high")

DEFAULTS = {"T": 0.2, "mu_nominal": 0.5, "mu_delta": 0.05, "v_bound": 0.0005, "x_bound": 1.0,
            "u_bound": 2.0, "x0": [-0.35, 0.25], "N": 8, "omega": 0.08}


def chen_allgower_step(x: np.ndarray, u: np.ndarray | float, mu: float, T: float) -> np.ndarray:
    """One Euler step without the additive disturbance, shape (2,)."""
    u = float(np.asarray(u).reshape(-1)[0])
    x1, x2 = float(x[0]), float(x[1])
    return np.array([x1 + T * (x2 + u * (mu + (1.0 - mu) * x1)),
                     x2 + T * (x1 + u * (mu - 4.0 * (1.0 - mu) * x2))])


def chen_allgower_jacobians(x: np.ndarray, u: float, mu: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(df/dx, df/du) of the Euler step at (x, u, mu), shapes (2, 2), (2, 1)."""
    x1, x2 = float(x[0]), float(x[1])
    fx = np.array([[1.0 + T * u * (1.0 - mu), T], [T, 1.0 - T * u * 4.0 * (1.0 - mu)]])
    fu = T * np.array([[mu + (1.0 - mu) * x1], [mu - 4.0 * (1.0 - mu) * x2]])
    return fx, fu


def linearisation(T: float, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the Euler step at the origin with u = 0."""
    return chen_allgower_jacobians(np.zeros(2), 0.0, mu, T)


class ChenAllgowerPlant:
    """x(t+1) = x + T f(x, u, mu(t)) + v(t), mu(t) drawn per step (see the module docstring).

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
        Seed of the mu generator (the run's seed; reseed with :meth:`seed_uncertainty`).
    """

    def __init__(self, x0: np.ndarray, T: float = 0.1, mu_lo: float = 0.45, mu_hi: float = 0.55,
                 mu_law: str = "uniform", seed: int = 0) -> None:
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
        """Restart the mu generator from ``seed`` (the simulation calls this with the run's seed)."""
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, MU_STREAM]))
        self.mu_history = []

    def reset(self, x0: np.ndarray | None = None) -> np.ndarray:
        if x0 is not None:
            self.x0 = np.asarray(x0, float).copy()
        self.x = self.x0.copy()
        self.seed_uncertainty(self.seed)
        return self.x.copy()

    def draw_mu(self) -> float:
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

    def next_state(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, mu: float) -> np.ndarray:
        return chen_allgower_step(x, u, mu, self.T) + np.asarray(w, float)

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        mu = self.draw_mu()
        self.mu_history.append(mu)
        self.x = self.next_state(self.x, u, w, mu)
        return self.x.copy()


def plant_from_scenario(scn) -> ChenAllgowerPlant:
    """The plant of the scenarios with ``plant = "chen-allgower"`` (plant/simulation.PLANTS)."""
    o = scn.options
    mu0, dmu = float(o.get("mu_nominal", DEFAULTS["mu_nominal"])), float(o.get("mu_delta", DEFAULTS["mu_delta"]))
    return ChenAllgowerPlant(scn.x0, T=float(o.get("T", DEFAULTS["T"])), mu_lo=mu0 - dmu, mu_hi=mu0 + dmu,
                             mu_law=str(o.get("mu_law", "uniform")), seed=scn.seed)


def chen_allgower_scenario(controller: str, **options):
    """The built-in nonlinear chapter 3 scenario (ours), ``controller`` a ch3-nonlinear-* family."""
    from controller.scenario import scenario_from_mapping

    T, mu0 = DEFAULTS["T"], DEFAULTS["mu_nominal"]
    A, B = linearisation(T, mu0)
    xb, ub, vb = DEFAULTS["x_bound"], DEFAULTS["u_bound"], DEFAULTS["v_bound"]
    opts = {"beta": 5.0, "h_rule": "min", "T": T, "mu_nominal": mu0, "mu_delta": DEFAULTS["mu_delta"],
            "mu_law": "uniform", "horizons": [1, 2, 3, 4, 5], "omega": DEFAULTS["omega"], **options}
    return scenario_from_mapping({
        "name": controller, "controller": controller, "A": A.tolist(), "B": B.tolist(),
        "X": {"lower": [-xb, -xb], "upper": [xb, xb]}, "U": {"lower": [-ub], "upper": [ub]},
        "W": {"lower": [-vb, -vb], "upper": [vb, vb]}, "gains": ["lqr"], "N": DEFAULTS["N"], "Gamma": 0.0,
        "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "x0": DEFAULTS["x0"], "steps": 200, "seed": 0,
        "sampling_period_s": 0.01, "disturbance": "uniform", "options": opts, "plant": "chen-allgower",
    })
