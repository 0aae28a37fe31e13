"""The Euler-discretised Chen–Allgöwer system with uncertain mu and additive disturbance (ours).

The maths of the model (dynamics, Jacobians, linearisation, the built-in example's numbers), shared by
the plant (:mod:`plant.chen_allgower`) and the nonlinear controller
(:mod:`controller.nonlinear_minmax`).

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
The plant with its mu stream is :class:`plant.chen_allgower.ChenAllgowerPlant`.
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


def chen_allgower_mapping(controller: str, **options) -> dict:
    """The built-in nonlinear chapter 3 scenario (ours) as a scenario mapping.

    ``controller`` is a ch3-nonlinear-* family; ``options`` override the scenario's options.
    :func:`controller.scenario.scenario_from_mapping` validates it.
    """
    T, mu0 = DEFAULTS["T"], DEFAULTS["mu_nominal"]
    A, B = linearisation(T, mu0)
    xb, ub, vb = DEFAULTS["x_bound"], DEFAULTS["u_bound"], DEFAULTS["v_bound"]
    opts = {"beta": 5.0, "h_rule": "min", "T": T, "mu_nominal": mu0, "mu_delta": DEFAULTS["mu_delta"],
            "mu_law": "uniform", "horizons": [1, 2, 3, 4, 5], "omega": DEFAULTS["omega"], **options}
    return {
        "name": controller, "controller": controller, "A": A.tolist(), "B": B.tolist(),
        "X": {"lower": [-xb, -xb], "upper": [xb, xb]}, "U": {"lower": [-ub], "upper": [ub]},
        "W": {"lower": [-vb, -vb], "upper": [vb, vb]}, "gains": ["lqr"], "N": DEFAULTS["N"], "Gamma": 0.0,
        "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "x0": DEFAULTS["x0"], "steps": 200, "seed": 0,
        "sampling_period_s": 0.01, "disturbance": "uniform", "options": opts, "plant": "chen-allgower",
    }
