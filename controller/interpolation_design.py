"""Chapter 2, offline: the design of the dynamic event-triggered tube MPC (interpolation).

:func:`design` computes, once per scenario: the gains K_0 (LQR by default) and K_1..K_v, the
augmented system (2.7)-(2.8), the terminal set Z_f (2.9) as the maximal robust positively
invariant set, the terminal weight P and sigma from the LMI (2.11)/(2.46)
(:mod:`controller.gains`), the support tables of the tubes (2.6) with which the online QP
(2.13) tightens its constraints, and the facet normals and supports of the trigger sets
(2.17). The online controller is :mod:`controller.interpolation`, which also records the
readings chosen where the thesis is ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.errors import DesignInputError
from controller.gains import check_stabilisable, lqr_gain, terminal_weight, uncontrollable_modes
from controller.invariant import maximal_rpi, spectral_radius
from controller.polytope import Polytope, SetError, Zonotope, cartesian_power
from controller.scenario import Scenario, ScenarioError
from controller.settings import InterpolationOptions
from controller.trigger_sets import ROUTE_FACETS, TriggerTables, trigger_tables

# The thesis' printed terminal weight (2.45) and sigma, for the option P_source = "thesis".
THESIS_P = np.array([
    [1980.1, 522.5, -1947.4, -398.4],
    [522.5, 1517.3, -494.9, -1368.3],
    [-1947.4, -494.9, 1953.3, 495.4],
    [-398.4, -1368.3, 495.4, 1842.4],
])
THESIS_SIGMA = 8186.2


def augmented_system(A: np.ndarray, B: np.ndarray, K: list[np.ndarray]) -> np.ndarray:
    """Φ of (2.7)-(2.8): first block row [Φ_0, B(K_1-K_0), ...], Φ_p on the rest of the diagonal."""
    n, v = A.shape[0], len(K) - 1
    Phi = np.zeros((n * (v + 1), n * (v + 1)))
    Phi[:n, :n] = A + B @ K[0]
    for p in range(1, v + 1):
        Phi[:n, p * n:(p + 1) * n] = B @ (K[p] - K[0])
        Phi[p * n:(p + 1) * n, p * n:(p + 1) * n] = A + B @ K[p]
    return Phi


def _support_sum(W: Polytope | Zonotope, mats: list[np.ndarray], D: np.ndarray) -> np.ndarray:
    """sum_k h_W(M_k' d) for each row d of D: the support of ⊕_k M_k W."""
    out = np.zeros(D.shape[0])
    for M in mats:
        out += np.asarray(W.support(D @ M))
    return out


@dataclass(frozen=True)
class Design:
    """The offline design of (2.4)-(2.13). Shapes: n states, m inputs, v low gains, nz = n(v+1).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    K : list of ndarray, shape (m, n)
        K_0 (performance) then K_1..K_v (low gain).
    Phi_p : list of ndarray, shape (n, n)
        A + B K_p.
    Phi : ndarray, shape (nz, nz)
        Augmented dynamics (2.7).
    P : ndarray, shape (nz, nz)
        Terminal weight (2.11).
    sigma : float
        Its sigma (2.46).
    Zf : Polytope
        Terminal set (2.9), in R^nz.
    X, U : Polytope
        State and input sets.
    W : Polytope or Zonotope
        The scenario's disturbance set as given (in R^q with E).
    Wset : Polytope or Zonotope
        The set in R^n the design uses (:func:`design_disturbance`): E·W as a zonotope when W
        is a box or a zonotope (exact Minkowski sums), else W.
    N : int
        Horizon.
    Gamma : ndarray, shape (v, v)
        Weight on Lambda in (2.13a).
    Q, R : ndarray
        Stage weights.
    terminal_reading : str
        Reading of (2.13h) (:data:`controller.settings.TERMINAL_READINGS`).
    P_source : str
        ``solve`` or ``thesis``.
    qp_solver : str
        Online solver, ``daqp`` or ``osqp``.
    hX, hU : ndarray, shapes (v+1, N+1, rows of X), (v+1, N+1, rows of U)
        Tube support tables: ``hX[p, j, r] = h_{F^p_j}(H_X[r])``,
        ``hU[p, j, r] = h_{F^p_j}(K_p' H_U[r])``.
    hZ0, hZp : ndarray, shape (v+1, rows of Z_f)
        ``hZ0[p, r] = h_{F^p_N}(x-block of H_f[r])`` and ``hZp[p, r] = h_{F^p_N}(p-block of
        H_f[r])`` (zero for p = 0): the tightenings of (2.13h) under its readings.
    trig_NA, trig_S : list
        For i = 1..N-1: x-block normals N_i times A, and the supports of Φ_p F^p_i on N_i
        (one row per p).
    trig_NpA, trig_Sp : list
        For i = 1..N-1 and p >= 1: normals (times A) and supports of Φ_p F^p_i (the p-block test).
        The four ``trig_*`` lists are empty on the generator route.
    trigger : TriggerTables
        The trigger tables the plans and the plant use (:mod:`controller.trigger_sets`).
    """

    A: np.ndarray
    B: np.ndarray
    K: list
    Phi_p: list
    Phi: np.ndarray
    P: np.ndarray
    sigma: float
    Zf: Polytope
    X: Polytope
    U: Polytope
    W: Polytope | Zonotope
    Wset: Polytope | Zonotope
    N: int
    Gamma: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    terminal_reading: str
    P_source: str
    qp_solver: str
    hX: np.ndarray
    hU: np.ndarray
    hZ0: np.ndarray
    hZp: np.ndarray
    trig_NA: list = field(default_factory=list)
    trig_S: list = field(default_factory=list)
    trig_NpA: list = field(default_factory=list)
    trig_Sp: list = field(default_factory=list)
    trigger: TriggerTables | None = None

    @property
    def n(self) -> int:
        """The number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """The number of inputs."""
        return self.B.shape[1]

    @property
    def v(self) -> int:
        """The number of low gains K_1..K_v."""
        return len(self.K) - 1


def design_disturbance(scn: Scenario, margin: float) -> Polytope | Zonotope:
    """The disturbance set of the chapter-2 design: E·W, inflated when it has no interior.

    A full-dimensional E·W that is not thin (every built-in) is used as it is, so today's
    numbers stay. When
    E·W is flat (``E`` with q < n, or a W with lower == upper somewhere) the exact design is
    sound but its trigger is useless: the tubes F^p_i = ⊕_{l<i} Φ_p^l E W lie in the Krylov
    subspaces of (Φ_p, E), while the open-loop deviation e(i) = Σ_l A^{i-1-l} E w(l) of
    (2.18) leaves them as soon as B K_p E ≠ 0, so the test A e ∈ ⊕_p λ_p Φ_p F^p_i of (2.17)
    fails at i = 1 and the trigger fires every step (a W of half-width 1e-6 in one axis
    gives an average period of 1.01). The thesis' guarantee is that the deviation stays
    inside the tubes the constraints were tightened for; it cannot hold in a flat tube.

    A thin E·W (smallest singular value of its generators below ``margin`` times the largest)
    behaves alike: its tubes are nearly flat, and the trigger fires nearly every step.

    Our reading (ours, not the thesis'), for a flat or thin E·W: design for ``W~ = E·W ⊕ δ B_inf`` with
    δ = ``margin`` × the largest half-width of E·W, a box in every state. W~ contains E·W, so
    every guarantee the thesis proves for W~ (constraint satisfaction, recursive
    feasibility, the trigger's guarantee) holds for the true disturbance; the price is a
    tighter constraint set, in proportion to δ. The trigger sets become full-dimensional
    and the test keeps its meaning. ``margin = 0`` gives the exact flat sets.

    Parameters
    ----------
    scn : Scenario
    margin : float
        ``options.flat_w_margin``.

    Returns
    -------
    Polytope or Zonotope
        In R^n.
    """
    D = scn.disturbance_set
    n = scn.n
    if not isinstance(D, Zonotope) or margin <= 0:
        return D
    sv = np.linalg.svd(D.G, compute_uv=False) if D.G.shape[1] else np.zeros(0)
    if sv.size >= n and sv[n - 1] >= margin * sv[0]:
        return D  # full-dimensional and not thin: the exact set
    half = np.abs(D.G).sum(axis=1)
    delta = margin * float(half.max()) if half.size and half.max() > 0 else margin
    return Zonotope(np.hstack([D.G, delta * np.eye(n)]), D.c)


def design(scn: Scenario) -> Design:
    """The offline design of a chapter-2 scenario (gains, Z_f, P, σ, tube and trigger tables).

    Parameters
    ----------
    scn : Scenario
        A chapter-2 scenario (its ``opts`` are :class:`~controller.settings.InterpolationOptions`).

    Returns
    -------
    Design

    Raises
    ------
    ScenarioError
        Fewer than two gains, a gain that is not stabilising, or the thesis' P for a system it
        does not fit.
    DesignInputError
        An unstabilisable pair (A, B), or no terminal set: W too large for X and U, or the
        recursion not converging within ``options.rpi_max_iter``.
    DesignError
        No terminal weight for these gains.
    """
    opts = scn.opts if isinstance(scn.opts, InterpolationOptions) else InterpolationOptions.from_mapping(
        scn.options, scn.controller)
    reading, source, solver = opts.terminal_reading, opts.P_source, opts.qp_solver
    A, B, N = scn.A, scn.B, scn.N
    n = A.shape[0]
    check_stabilisable(A, B)
    K = [lqr_gain(A, B, scn.Q, scn.R) if isinstance(g, str) else np.asarray(g, float) for g in scn.gains]
    if len(K) < 2:
        raise ScenarioError("field 'gains': interpolation needs K_0 and at least one low gain K_1")
    Phi_p = [A + B @ Kp for Kp in K]
    for p, Ph in enumerate(Phi_p):
        rho = spectral_radius(Ph)
        if rho >= 1:
            raise ScenarioError(f"field 'gains[{p}]': A + B K_{p} is not Schur (spectral radius {rho:.4f})")
    v = len(K) - 1
    Phi = augmented_system(A, B, K)
    Wset = design_disturbance(scn, opts.flat_w_margin)

    # (2.9) Z_f: maximal RPI of z+ = Φ z + d, d ∈ W^{v+1}, under x ∈ X, K_0 x + K̄ x̄ ∈ U.
    Kbar = np.hstack([Kp - K[0] for Kp in K[1:]])
    Hy = np.block([
        [scn.X.H, np.zeros((scn.X.H.shape[0], n * v))],
        [scn.U.H @ K[0], scn.U.H @ Kbar],
    ])
    Y = Polytope(Hy, np.concatenate([scn.X.h, scn.U.h]))
    try:
        Zf = maximal_rpi(Phi, Y, cartesian_power(Wset, v + 1), max_iter=opts.rpi_max_iter)
    except SetError as exc:
        stuck = uncontrollable_modes(A, B)
        if "unbounded" in str(exc) and stuck:
            lam, rank = stuck[0]
            raise DesignInputError(
                f"terminal set (2.9) is unbounded: the pair (A, B) is not controllable (the mode lambda = "
                f"{lam:.4g} is stable but B cannot move it; controllability rank {rank} < {n}), so the "
                f"partition states x_p are free along it and (2.9) bounds nothing there; remove the mode from "
                f"the model or make it reachable") from None
        raise DesignInputError(f"terminal set (2.9): {exc}") from None

    # (2.11) terminal weight.
    Sx = np.hstack([np.eye(n), np.zeros((n, n * v))])
    Qbar = Sx.T @ scn.Q @ Sx
    KK = np.hstack([K[0], Kbar])
    Rbar = KK.T @ scn.R @ KK
    if source == "thesis":
        if Phi.shape != THESIS_P.shape:
            raise ScenarioError("field 'options.P_source': the thesis' P is 4x4; it fits only n = 2, v = 1")
        P, sigma = THESIS_P.copy(), THESIS_SIGMA
    else:
        P, sigma = terminal_weight(Phi, Qbar, Rbar)

    # (2.6) tube support tables.
    powers = [[np.linalg.matrix_power(Ph, l) for l in range(N + 1)] for Ph in Phi_p]
    HX, HU = scn.X.H, scn.U.H
    hX = np.zeros((v + 1, N + 1, HX.shape[0]))
    hU = np.zeros((v + 1, N + 1, HU.shape[0]))
    for p in range(v + 1):
        for j in range(1, N + 1):
            hX[p, j] = _support_sum(Wset, powers[p][:j], HX)
            hU[p, j] = _support_sum(Wset, powers[p][:j], HU @ K[p])
    Hf = Zf.H
    Hf0 = Hf[:, :n]
    hZ0 = np.array([_support_sum(Wset, powers[p][:N], Hf0) for p in range(v + 1)])
    hZp = np.array([_support_sum(Wset, powers[p][:N], Hf[:, p * n:(p + 1) * n]) if p else np.zeros(Hf.shape[0])
                    for p in range(v + 1)])

    # (2.17) trigger directions, i = 1..N-1: facet tables where they are small, else the
    # generators (controller/trigger_sets.py says which route, and why).
    trigger = trigger_tables(A, Phi_p, Wset, N)
    facets = trigger.route == ROUTE_FACETS
    trig_NA, trig_S = (list(trigger.NA), list(trigger.S)) if facets else ([], [])
    trig_NpA, trig_Sp = ([list(a) for a in trigger.NpA], [list(a) for a in trigger.Sp]) if facets else ([], [])

    return Design(
        A=A, B=B, K=K, Phi_p=Phi_p, Phi=Phi, P=P, sigma=sigma, Zf=Zf, X=scn.X, U=scn.U, W=scn.W,
        Wset=Wset, N=N, Gamma=scn.Gamma, Q=scn.Q, R=scn.R, terminal_reading=reading,
        P_source=source, qp_solver=solver, hX=hX, hU=hU, hZ0=hZ0, hZp=hZp, trig_NA=trig_NA, trig_S=trig_S,
        trig_NpA=trig_NpA, trig_Sp=trig_Sp, trigger=trigger,
    )
