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

These numbers (:data:`DEFAULTS`) are the only defaults of the model and of its controller
(:mod:`controller.settings` reads them; no constructor has its own): T = 0.2 and
omega = 0.08 (the half-width of the box in which X_f is computed) are what every run uses.
The constructors once defaulted to T = 0.1 and omega = 0.3, values no run used (every
scenario passes the built-in's): T = 0.1 is wrong for the reason above, and 0.08 is the box
in which the built-in's X_f = [-0.08, 0.08]^2 is computed.
"""

from __future__ import annotations

import numpy as np

MU_STREAM = 0x6D75  # "mu": keeps the mu draws independent of the additive-disturbance stream
MU_LAWS = ("uniform", "vertices", "nominal", "low", "high")

DEFAULTS = {"T": 0.2, "mu_nominal": 0.5, "mu_delta": 0.05, "v_bound": 0.0005, "x_bound": 1.0,
            "u_bound": 2.0, "x0": [-0.35, 0.25], "N": 8, "omega": 0.08}


def chen_allgower_step(x: np.ndarray, u: np.ndarray | float, mu: np.ndarray | float, T: float) -> np.ndarray:
    """The Euler step without the additive disturbance, for one state or a batch.

    Parameters
    ----------
    x : ndarray, shape (2,) or (S, 2)
        State(s).
    u : float or ndarray, shape (1,), (S,) or (S, 1)
        Input(s): one per state (the system has one input).
    mu : float or ndarray, shape (S,)
        The uncertain parameter, one per state or shared.
    T : float
        Euler step.

    Returns
    -------
    ndarray, shape of ``x``
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float).reshape(x.shape[:-1])
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([x1 + T * (x2 + u * (mu + (1 - mu) * x1)),
                     x2 + T * (x1 + u * (mu - 4 * (1 - mu) * x2))], axis=-1)


def chen_allgower_jacobians(x: np.ndarray, u: np.ndarray | float, mu: np.ndarray | float,
                            T: float) -> tuple[np.ndarray, np.ndarray]:
    """(df/dx, df/du) of the Euler step at (x, u, mu), for one state or a batch.

    Parameters
    ----------
    x : ndarray, shape (2,) or (S, 2)
    u : float or ndarray, shape (1,), (S,) or (S, 1)
    mu : float or ndarray, shape (S,)
    T : float

    Returns
    -------
    fx : ndarray, shape (2, 2) or (S, 2, 2)
    fu : ndarray, shape (2,) or (S, 2)
        The derivative in the (single) input.
    """
    x = np.asarray(x, dtype=float)
    batch = x.shape[:-1]
    u = np.asarray(u, dtype=float).reshape(batch)
    mu = np.broadcast_to(np.asarray(mu, dtype=float), batch)
    x1, x2 = x[..., 0], x[..., 1]
    fx = np.empty(batch + (2, 2))
    fx[..., 0, 0] = 1 + T * u * (1 - mu)
    fx[..., 0, 1] = T
    fx[..., 1, 0] = T
    fx[..., 1, 1] = 1 - T * u * 4 * (1 - mu)
    fu = T * np.stack([mu + (1 - mu) * x1, mu - 4 * (1 - mu) * x2], axis=-1)
    return fx, fu


def linearisation(T: float, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the Euler step at the origin with u = 0.

    Parameters
    ----------
    T : float
        Euler step.
    mu : float

    Returns
    -------
    A : ndarray, shape (2, 2)
    B : ndarray, shape (2, 1)
    """
    fx, fu = chen_allgower_jacobians(np.zeros(2), 0.0, mu, T)
    return fx, fu[:, None]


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
