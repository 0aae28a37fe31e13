"""Chapter 2: dynamic event-triggered tube MPC by interpolation, and its periodic counterpart.

Offline (:func:`design`): the gains K_0 (LQR by default) and K_1..K_v, the augmented system
(2.7)-(2.8), the terminal set Z_f (2.9) as the maximal robust positively invariant set, the
terminal weight P and sigma from the LMI (2.11)/(2.46), support tables of the tubes (2.6),
and the directions of the trigger sets (2.17).

Online (:class:`InterpolationMPC`): the QP (2.13) in the v interpolation weights Lambda,
built once per scenario for OSQP and updated per solve, and the plan with its trigger
half-spaces.

Readings chosen where the thesis is ambiguous (SPEC, "What we know from working the
example"):

* Terminal constraint (2.13h), ``z(N) in Z_f ⊖ F0_N(Lambda)``. Read literally, F0_N is the
  Cartesian product ``(⊕_p lambda_p F^p_N) × lambda_1 F^1_N × ... × lambda_v F^v_N``; with it
  x(0) = [-30, 10] of the thesis' example is infeasible (the state rows at j = 1 need a large
  lambda_1 that the terminal input rows forbid). The default reading ``"x-block"`` tightens
  only the x-block of z(N) by ``⊕_p lambda_p F^p_N`` (the error that actually enters x(N); the
  partition errors are an artefact of the augmented description), which is feasible and
  gives the closed loop the thesis reports. ``"literal"`` and ``"none"`` are selectable;
  every plan and run reports which one was used. The x-block reading does not guarantee that
  the true z(N) lies in Z_f, so recursive feasibility under it is shown by measurement for
  this example (no violation or infeasible solve over seeds, vertex and adversarial
  disturbances, random feasible x(0)), not proved; "none" gives the same closed loop here.
* Trigger sets (2.17): ``T_i = 𝒜^{-1}(F0_{i+1}(Λ*) ⊖ (W × λ_1* W × ...))``. Since
  F^p_{i+1} = W ⊕ Φ_p F^p_i, ⊕_p λ_p W = W (Σ λ_p = 1, W convex) and (S ⊕ W) ⊖ W = S, the
  test "(e, λ_1 e, ..., λ_v e) ∈ T_i" is exactly: ``A e ∈ ⊕_p λ_p Φ_p F^p_i`` and, for each
  p >= 1 with λ_p > 0, ``A e ∈ Φ_p F^p_i``. Both are half-space lists on e.
* The cost (2.13a) is ``z(t_k)' P z(t_k) + Λ' Γ Λ`` with z(t_k) = (x, λ_1 x, ..., λ_v x): the
  Hessian and the constraint matrix depend on x, so each solve updates OSQP's matrix values
  (same sparsity pattern, no new factorisation structure) and its vectors.
* When the QP is infeasible (x outside the feasible region: a lost or late message, a
  disturbance beyond W) the controller does not hide it: the plan has status ``"fallback"``
  and asks for a new measurement at the next step (H = 1). Its input is that of the
  least-violating interpolation: first an LP finds the smallest total relaxation s* >= 0 of
  (2.13f-h) (rows scaled to unit norm), then the QP is solved with the constraints relaxed by
  s*; the inputs are saturated into U. This is ours (the thesis assumes feasibility); it lets
  the loop recover when the state re-enters the feasible region, and the run counts it as an
  infeasible solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import daqp
import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp
from scipy.optimize import linprog

from controller.errors import DesignError
from controller.invariant import maximal_rpi, spectral_radius
from controller.plan import TRIGGER_EVENT, TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope, SetError, Zonotope, box_as_zonotope, cartesian_power
from controller.protocols import refuse_u_ahead
from controller.scenario import Scenario, ScenarioError

TERMINAL_READINGS = ("x-block", "literal", "none")
QP_SOLVERS = ("daqp", "osqp")
P_SOURCES = ("solve", "thesis")

# The thesis' printed terminal weight (2.45) and sigma, for the option P_source = "thesis".
THESIS_P = np.array([
    [1980.1, 522.5, -1947.4, -398.4],
    [522.5, 1517.3, -494.9, -1368.3],
    [-1947.4, -494.9, 1953.3, 495.4],
    [-398.4, -1368.3, 495.4, 1842.4],
])
THESIS_SIGMA = 8186.2


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQR gain K (u = K x, plus sign) from scipy's Riccati solver."""
    Pr = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ Pr @ B, B.T @ Pr @ A)


def augmented_system(A: np.ndarray, B: np.ndarray, K: list[np.ndarray]) -> np.ndarray:
    """Φ of (2.7)-(2.8): first block row [Φ_0, B(K_1-K_0), ...], Φ_p on the rest of the diagonal."""
    n, v = A.shape[0], len(K) - 1
    Phi = np.zeros((n * (v + 1), n * (v + 1)))
    Phi[:n, :n] = A + B @ K[0]
    for p in range(1, v + 1):
        Phi[:n, p * n:(p + 1) * n] = B @ (K[p] - K[0])
        Phi[p * n:(p + 1) * n, p * n:(p + 1) * n] = A + B @ K[p]
    return Phi


def terminal_weight(
    Phi: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray, E: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """(2.46): min σ s.t. the LMI (2.11) holds and P ≻ 0, by cvxpy with Clarabel.

    Returns P and σ. P is not unique; σ is (SPEC). SCS is not used: it is inaccurate here.
    """
    nz = Phi.shape[0]
    E = np.eye(nz) if E is None else E
    nd = E.shape[1]
    P = cp.Variable((nz, nz), symmetric=True)
    sigma = cp.Variable()
    Z = np.zeros((nz, nd))
    M = cp.bmat([
        [P - Qbar - Rbar, Z, Phi.T @ P],
        [Z.T, sigma * np.eye(nd), E.T @ P],
        [P @ Phi, P @ E, P],
    ])
    # M is symmetric by construction; cvxpy needs to be told through (M + M')/2.
    cons = [(M + M.T) / 2 >> 0, P >> 1e-6 * np.eye(nz)]
    prob = cp.Problem(cp.Minimize(sigma), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise DesignError(f"LMI (2.46) solver failed: {exc}") from None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or P.value is None:
        raise DesignError(f"LMI (2.46) is {prob.status}: no quadratic terminal weight for these gains")
    Pv = (P.value + P.value.T) / 2
    return Pv, float(sigma.value)


def lmi_residual(P: np.ndarray, sigma: float, Phi: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray) -> float:
    """Minimum eigenvalue of the LMI matrix of (2.11) (>= 0 means the LMI holds)."""
    nz = Phi.shape[0]
    E = np.eye(nz)
    Z = np.zeros((nz, nz))
    M = np.block([[P - Qbar - Rbar, Z, Phi.T @ P], [Z, sigma * E, E.T @ P], [P @ Phi, P @ E, P]])
    return float(np.min(np.linalg.eigvalsh((M + M.T) / 2)))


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
    A, B : system matrices.
    K : list of ndarray (m, n)
        K_0 (performance) then K_1..K_v (low gain).
    Phi_p : list of ndarray (n, n)
        A + B K_p.
    Phi : ndarray (nz, nz)
        Augmented dynamics (2.7).
    P : ndarray (nz, nz), sigma : float
        Terminal weight (2.11).
    Zf : Polytope in R^nz
        Terminal set (2.9).
    X, U, W : the constraint and disturbance sets; ``Wset`` is W as a zonotope when it is a box.
    N : horizon; Gamma : (v, v); Q, R : stage weights.
    terminal_reading : str
    P_source : str
    hX, hU, hZ : ndarray
        Tube support tables: ``hX[p, j, r] = h_{F^p_j}(H_X[r])``,
        ``hU[p, j, r] = h_{F^p_j}(K_p' H_U[r])``, ``hZ[p, r] = h_{F^p_N}(block of H_f[r])``
        (x-block for p = 0.., see :meth:`terminal_tightening`).
    trig_N, trig_S : list
        For i = 1..N-1: x-block normals N_i (times A) and support tables of Φ_p F^p_i on N_i.
    trig_Np, trig_Sp : list
        For i = 1..N-1 and p >= 1: normals and supports of Φ_p F^p_i (the p-block test).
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
    W: Polytope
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

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def v(self) -> int:
        return len(self.K) - 1


def _tube_sets(Phi_p: np.ndarray, Wset: Polytope | Zonotope, i: int) -> Polytope | Zonotope:
    """Φ_p F^p_i = ⊕_{l=1..i} Φ_p^l W (exact: zonotope generators, or vertex sums)."""
    mats = [np.linalg.matrix_power(Phi_p, l) for l in range(1, i + 1)]
    if isinstance(Wset, Zonotope):
        G = np.hstack([M @ Wset.G for M in mats])
        return Zonotope(G, np.zeros(Wset.dim))
    S = Wset.linear_map(mats[0])
    for M in mats[1:]:
        S = S.minkowski_sum(Wset.linear_map(M))
    return S


def _normals_of_sum(sets: list[Polytope | Zonotope]) -> np.ndarray:
    """Facet normals of ⊕ sets; valid for every positive scaling of the summands (same fan)."""
    if all(isinstance(S, Zonotope) for S in sets):
        G = np.hstack([S.G for S in sets])
        return Zonotope(G, np.zeros(G.shape[0])).facet_normals()
    total = sets[0] if isinstance(sets[0], Polytope) else sets[0].to_polytope()
    for S in sets[1:]:
        total = total.minkowski_sum(S if isinstance(S, Polytope) else S.to_polytope())
    return total.normalized().H


def _options(scn: Scenario) -> tuple[str, str, str]:
    opts = dict(scn.options)
    reading = opts.pop("terminal_reading", "x-block")
    source = opts.pop("P_source", "solve")
    solver = opts.pop("qp_solver", "daqp")
    if opts:
        raise ScenarioError(f"field 'options.{sorted(opts)[0]}': unknown option for controller '{scn.controller}' "
                            "(known: terminal_reading, P_source, qp_solver)")
    if solver not in QP_SOLVERS:
        raise ScenarioError(f"field 'options.qp_solver': one of {', '.join(QP_SOLVERS)}, got {solver!r}")
    if reading not in TERMINAL_READINGS:
        raise ScenarioError(f"field 'options.terminal_reading': one of {', '.join(TERMINAL_READINGS)}, got {reading!r}")
    if source not in P_SOURCES:
        raise ScenarioError(f"field 'options.P_source': one of {', '.join(P_SOURCES)}, got {source!r}")
    return reading, source, solver


def design(scn: Scenario) -> Design:
    """The offline design of a chapter-2 scenario (gains, Z_f, P, σ, tube and trigger tables)."""
    reading, source, solver = _options(scn)
    A, B, N = scn.A, scn.B, scn.N
    n = A.shape[0]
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
    Wz = box_as_zonotope(scn.W)
    Wset: Polytope | Zonotope = Wz if Wz is not None else scn.W

    # (2.9) Z_f: maximal RPI of z+ = Φ z + d, d ∈ W^{v+1}, under x ∈ X, K_0 x + K̄ x̄ ∈ U.
    Kbar = np.hstack([Kp - K[0] for Kp in K[1:]])
    Hy = np.block([
        [scn.X.H, np.zeros((scn.X.H.shape[0], n * v))],
        [scn.U.H @ K[0], scn.U.H @ Kbar],
    ])
    Y = Polytope(Hy, np.concatenate([scn.X.h, scn.U.h]))
    try:
        Zf = maximal_rpi(Phi, Y, cartesian_power(Wset, v + 1))
    except SetError as exc:
        raise DesignError(f"terminal set (2.9): {exc}") from None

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

    # (2.17) trigger directions, i = 1..N-1.
    trig_NA, trig_S, trig_NpA, trig_Sp = [], [], [], []
    for i in range(1, N):
        sets = [_tube_sets(Phi_p[p], Wset, i) for p in range(v + 1)]
        Ni = _normals_of_sum(sets)
        trig_NA.append(Ni @ A)
        trig_S.append(np.array([np.asarray(S.support(Ni)) for S in sets]))
        NpA, Sp = [], []
        for p in range(1, v + 1):
            Np = _normals_of_sum([sets[p]])
            NpA.append(Np @ A)
            Sp.append(np.asarray(sets[p].support(Np)))
        trig_NpA.append(NpA)
        trig_Sp.append(Sp)

    return Design(
        A=A, B=B, K=K, Phi_p=Phi_p, Phi=Phi, P=P, sigma=sigma, Zf=Zf, X=scn.X, U=scn.U, W=scn.W,
        Wset=Wset, N=N, Gamma=scn.Gamma, Q=scn.Q, R=scn.R, terminal_reading=reading,
        P_source=source, qp_solver=solver, hX=hX, hU=hU, hZ0=hZ0, hZp=hZp, trig_NA=trig_NA, trig_S=trig_S,
        trig_NpA=trig_NpA, trig_Sp=trig_Sp,
    )


# -- the online problem (2.13) ------------------------------------------------------------
@dataclass(frozen=True)
class QPData:
    """(2.13) for one state x as  min ½ Λ'HΛ + q'Λ + c  s.t.  A_in Λ <= b_in, Λ >= 0, 1'Λ <= 1."""

    H: np.ndarray
    q: np.ndarray
    c: float
    A_in: np.ndarray
    b_in: np.ndarray


class QPTemplate:
    """(2.13) with everything that does not depend on x computed once.

    Every row of (2.13f-h) reads ``a_r' x_p(j)``-terms plus support values, with
    x_p(j) = Φ_p^j λ_p x and λ_0 = 1 - Σ λ_p (2.13c-e). Stacking the row maps
    ``M_p = [H_X Φ_p^j; H_U K_p Φ_p^j; ...]`` and the support constants ``s_p`` turns the
    assembly at a state x into a few matrix-vector products:
    ``A_in[:, p] = (M_p - M_0) x + s_p - s_0``, ``b_in = h - M_0 x - s_0``.
    """

    def __init__(self, d: Design) -> None:
        n, v, N = d.n, d.v, d.N
        HX, HU = d.X.H, d.U.H
        Hf = d.Zf.H
        Hf0 = Hf[:, :n]
        tight = d.terminal_reading != "none"
        M, S = [], []
        for p in range(v + 1):
            pw = [np.linalg.matrix_power(d.Phi_p[p], j) for j in range(N + 1)]
            blocks, consts = [], []
            for j in range(N):
                blocks.append(HX @ pw[j])          # (2.13f) x(j) ∈ X ⊖ ⊕ λ_p F^p_j
                consts.append(d.hX[p, j])
                blocks.append(HU @ d.K[p] @ pw[j])  # (2.13g) u(j) ∈ U ⊖ ⊕ λ_p K_p F^p_j
                consts.append(d.hU[p, j])
            # (2.13h) z(N) ∈ Z_f ⊖ F0_N(Λ): x-block plus the p-th partition block
            term = Hf0 @ pw[N]
            if p >= 1:
                term = term + Hf[:, p * n:(p + 1) * n] @ pw[N]
            blocks.append(term)
            tz = d.hZ0[p] if tight else np.zeros(Hf.shape[0])
            if d.terminal_reading == "literal" and p >= 1:
                tz = tz + d.hZp[p]
            consts.append(tz)
            M.append(np.vstack(blocks))
            S.append(np.concatenate(consts))
        self.M0, self.s0 = M[0], S[0]
        self.dM = np.stack([M[p] - M[0] for p in range(1, v + 1)])       # (v, rows, n)
        self.ds = np.stack([S[p] - S[0] for p in range(1, v + 1)], axis=1)  # (rows, v)
        self.h = np.concatenate([np.concatenate([d.X.h, d.U.h]) for _ in range(N)] + [d.Zf.h])
        # cost z'Pz + Λ'ΓΛ with z = (x, λ_1 x, ..., λ_v x): blocks of P
        self.Pb = [[d.P[p * n:(p + 1) * n, q * n:(q + 1) * n] for q in range(v + 1)] for p in range(v + 1)]
        self.Gamma = d.Gamma
        self.v = v

    @property
    def rows(self) -> int:
        return self.h.size

    def at(self, x: np.ndarray) -> QPData:
        v, Pb = self.v, self.Pb
        A_in = np.einsum("prn,n->rp", self.dM, x) + self.ds
        b_in = self.h - self.M0 @ x - self.s0
        Hq = np.array([[2 * x @ Pb[p][q] @ x for q in range(1, v + 1)] for p in range(1, v + 1)]) + 2 * self.Gamma
        qv = np.array([2 * x @ Pb[p][0] @ x for p in range(1, v + 1)])
        return QPData(H=Hq, q=qv, c=float(x @ Pb[0][0] @ x), A_in=A_in, b_in=b_in)


def qp_data(d: Design, x: np.ndarray) -> QPData:
    """(2.13) at state x (builds the template; controllers keep theirs)."""
    return QPTemplate(d).at(np.asarray(x, dtype=float))


def solve_qp_cvxpy(qp: QPData) -> tuple[str, np.ndarray | None, float | None]:
    """Reference solution of one (2.13) through cvxpy (Clarabel): status, Λ, value."""
    v = qp.q.size
    lam = cp.Variable(v)
    Hs = (qp.H + qp.H.T) / 2
    obj = 0.5 * cp.quad_form(lam, cp.psd_wrap(Hs)) + qp.q @ lam + qp.c
    prob = cp.Problem(cp.Minimize(obj), [qp.A_in @ lam <= qp.b_in, lam >= 0, cp.sum(lam) <= 1])
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        return prob.status, None, None
    return prob.status, np.asarray(lam.value), float(prob.value)


class InterpolationMPC:
    """The chapter-2 controller: a step function from a measurement to a plan.

    Parameters
    ----------
    d : Design
    mode : str
        ``"event"``: solve at trigger instants, plan of N steps with trigger half-spaces
        (2.14)-(2.17); ``"periodic"``: solve every step, apply the first input (H = 1).
    """

    # OSQP's initial step size. Adaptive rho changes it during a solve and OSQP keeps the
    # changed value; it is reset before every solve so that a plan depends on x alone.
    RHO0 = 0.1

    def __init__(self, d: Design, mode: str = "event") -> None:
        if mode not in ("event", "periodic"):
            raise ValueError(f"mode must be 'event' or 'periodic', got {mode!r}")
        self.design, self.mode = d, mode
        self.terminal_reading = d.terminal_reading
        v = d.v
        self._template = QPTemplate(d)
        self._Phi_pow = np.array([[np.linalg.matrix_power(P, j) for j in range(d.N + 1)] for P in d.Phi_p])
        self._KPhi_pow = np.array([[d.K[p] @ self._Phi_pow[p, j] for j in range(d.N)] for p in range(d.v + 1)])
        self._trigger_G: dict[tuple[int, ...], tuple[np.ndarray, ...]] = {}
        rows = self._template.rows
        self._rows = rows
        # Dense sparsity patterns kept fixed, so per-solve updates change values only.
        self._Ppat = sp.csc_matrix(np.triu(np.ones((v, v))))
        self._Apat = sp.csc_matrix(np.ones((rows + v + 1, v)))
        self._A_full = np.vstack([np.zeros((rows, v)), np.eye(v), np.ones((1, v))])
        self._u_full = np.concatenate([np.ones(rows), np.full(v, np.inf), [1.0]])
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=self._Ppat, q=np.zeros(v), A=self._Apat,
            l=np.concatenate([np.full(rows, -np.inf), np.zeros(v), [-np.inf]]),
            u=np.concatenate([np.ones(rows), np.full(v, np.inf), [1.0]]),
            verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=False, max_iter=20000,
            warm_starting=False, rho=self.RHO0,
        )
        # CSC order of the upper triangle: column by column, rows 0..j.
        self._triu = (np.array([i for j in range(v) for i in range(j + 1)]),
                      np.array([j for j in range(v) for i in range(j + 1)]))

    @classmethod
    def from_scenario(cls, scn: Scenario) -> InterpolationMPC:
        return cls(design(scn), scn.controller)

    def reset(self) -> None:
        """The controller keeps no state between decisions (each plan depends on x only)."""

    def solve(self, x: np.ndarray) -> tuple[str, np.ndarray | None, float | None, int]:
        """Solve (2.13) at x: status, Λ*, optimal value, iterations."""
        return self._solve_qp(self._template.at(np.asarray(x, dtype=float)))

    def _solve_qp(self, qp: QPData) -> tuple[str, np.ndarray | None, float | None, int]:
        if self.design.qp_solver == "daqp":
            return self._solve_daqp(qp)
        return self._solve_osqp(qp)

    def _solve_daqp(self, qp: QPData) -> tuple[str, np.ndarray | None, float | None, int]:
        """Dense dual active-set solve (DAQP): exact up to round-off, no state between solves."""
        v = self.design.v
        A = np.vstack([qp.A_in, np.ones((1, v))])
        bu = np.concatenate([np.ones(v), qp.b_in, [1.0]])
        bl = np.concatenate([np.zeros(v), np.full(qp.b_in.size, -1e30), [-1e30]])
        sense = np.zeros(bu.size, dtype=np.int32)
        lam, _, flag, info = daqp.solve(np.ascontiguousarray(qp.H), qp.q.copy(), np.ascontiguousarray(A), bu, bl, sense)
        iters = int(info["iterations"])
        if flag != 1:
            return {-1: "primal infeasible"}.get(flag, f"daqp exit {flag}"), None, None, iters
        lam = np.asarray(lam, dtype=float)
        return "optimal", lam, float(0.5 * lam @ qp.H @ lam + qp.q @ lam + qp.c), iters

    def least_violation(self, qp: QPData) -> tuple[np.ndarray | None, float]:
        """The least-violating Λ of an infeasible (2.13) and the total relaxation (see module doc)."""
        v, rows = self.design.v, qp.b_in.size
        scale = np.maximum(np.linalg.norm(qp.A_in, axis=1), 1e-9)
        A, b = qp.A_in / scale[:, None], qp.b_in / scale
        # variables (Λ, s): min 1's  s.t.  A Λ - s <= b, 1'Λ <= 1, 0 <= Λ, 0 <= s
        c = np.concatenate([np.zeros(v), np.ones(rows)])
        A_ub = np.vstack([np.hstack([A, -np.eye(rows)]), np.concatenate([np.ones(v), np.zeros(rows)])[None, :]])
        res = linprog(c, A_ub=A_ub, b_ub=np.concatenate([b, [1.0]]),
                      bounds=[(0, 1)] * v + [(0, None)] * rows, method="highs")
        if res.status != 0:
            return None, float("inf")
        s_star = res.x[v:] * scale
        relaxed = QPData(H=qp.H, q=qp.q, c=qp.c, A_in=qp.A_in, b_in=qp.b_in + s_star * (1 + 1e-9) + 1e-9)
        _, lam, _, _ = self._solve_qp(relaxed)
        return (lam if lam is not None else res.x[:v]), float(res.fun)

    def _solve_osqp(self, qp: QPData) -> tuple[str, np.ndarray | None, float | None, int]:
        """OSQP on the prebuilt problem, updating values only (kept for comparison; see module doc)."""
        v = self.design.v
        # CSC stores column-major: the values in the pattern's order are A_full' flattened.
        self._A_full[: self._rows] = qp.A_in
        self._u_full[: self._rows] = qp.b_in
        self._solver.update(Px=qp.H[self._triu], Ax=self._A_full.T.reshape(-1), q=qp.q, u=self._u_full)
        self._solver.update_settings(rho=self.RHO0)
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        if status not in ("solved",):
            return status, None, None, int(res.info.iter)
        # snap OSQP's near-zero weights to 0: a λ_p of 1e-11 would switch on the p-block of
        # the trigger test (2.17) and make trigger times depend on the solver's round-off
        lam = np.clip(res.x, 0.0, 1.0)
        lam[lam < 1e-9] = 0.0
        # Guard against a polished point that is infeasible beyond tolerance.
        viol = np.max(np.concatenate([qp.A_in @ lam - qp.b_in, [lam.sum() - 1.0]]))
        if viol > 1e-6 * max(1.0, np.max(np.abs(qp.b_in))):
            return "inaccurate", None, None, int(res.info.iter)
        val = float(0.5 * lam @ qp.H @ lam + qp.q @ lam + qp.c)
        return "optimal", lam, val, int(res.info.iter)

    def trigger_halfspaces(self, lam: np.ndarray) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """(2.17) as half-spaces G_i e <= g_i on the deviation e, for i = 1..N-1.

        Rows: ``N_i A e <= Σ_p λ_p h_{Φ_p F^p_i}(N_i)`` (x-block), then for each p >= 1 with
        λ_p > 0 the p-block rows ``N^p_i A e <= h_{Φ_p F^p_i}(N^p_i)``; a p with λ_p = 0 has a
        vacuous block (0 ∈ 0·T) and contributes no rows.
        """
        d = self.design
        weights = np.concatenate([[1.0 - lam.sum()], lam])
        active = tuple(p for p in range(1, d.v + 1) if lam[p - 1] > 1e-12)
        G = self._trigger_G.get(active)
        if G is None:
            G = tuple(np.vstack([d.trig_NA[i]] + [d.trig_NpA[i][p - 1] for p in active]) for i in range(d.N - 1))
            self._trigger_G[active] = G
        g = tuple(np.concatenate([weights @ d.trig_S[i]] + [d.trig_Sp[i][p - 1] for p in active])
                  for i in range(d.N - 1))
        return G, g

    def nominal(self, x: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal inputs u*(j), j < N, and states x*(j), j <= N, of (2.13c-e)."""
        weights = np.concatenate([[1.0 - lam.sum()], lam])
        xs = np.einsum("p,pjab,b->ja", weights, self._Phi_pow, x)
        us = np.einsum("p,pjab,b->ja", weights, self._KPhi_pow, x)
        return us, xs

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """One decision: measurement x(t) in, plan out.

        Parameters
        ----------
        t : int
            Step of the measurement.
        x : ndarray, shape (n,)
        u_ahead : ndarray, shape (d, m), optional
            Must be empty: this controller does not compensate delay (refused otherwise).

        Returns
        -------
        Decision

        Raises
        ------
        InputError
            For a non-empty ``u_ahead`` (:func:`controller.protocols.refuse_u_ahead`).
        """
        refuse_u_ahead(u_ahead, self)
        start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        qp = self._template.at(x)
        status, lam, val, iters = self._solve_qp(qp)
        d = self.design
        if lam is None:
            lam_r, violation = self.least_violation(qp)
            if lam_r is None:
                lam_r, how = np.zeros(d.v), "the performance gain K_0"
            else:
                how = f"least-violating interpolation (relaxation {violation:.4g})"
            us, xs = self._saturated_rollout(x, np.clip(lam_r, 0.0, 1.0))
            plan = Plan(t=t, inputs=us, nominal=xs, kind=TRIGGER_SCHEDULED, lam=np.clip(lam_r, 0.0, 1.0),
                        cost=0.0, status="fallback", iterations=iters, sample_after=1,
                        note=f"QP {status}; applied {how}, saturated; reading={d.terminal_reading}")
        else:
            us, xs = self.nominal(x, lam)
            if self.mode == "event":
                G, g = self.trigger_halfspaces(lam)
                plan = Plan(t=t, inputs=us, nominal=xs, kind=TRIGGER_EVENT, G=G, g=g, lam=lam, cost=val,
                            status="optimal", iterations=iters, note=f"reading={d.terminal_reading}")
            else:
                # periodic: measure again after one step; the rest of the prediction rides along
                # for the steps a delayed or lost answer leaves uncovered
                plan = Plan(t=t, inputs=us, nominal=xs, kind=TRIGGER_SCHEDULED, lam=lam, cost=val,
                            status="optimal", iterations=iters, note=f"reading={d.terminal_reading}",
                            sample_after=1)
        return Decision(plan=plan, solve_time_s=time.perf_counter() - start)

    def _saturated_rollout(self, x: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs and states of the interpolation policy from x, each input saturated into U."""
        d = self.design
        us, _ = self.nominal(x, lam)
        us = np.array([self._saturate(u) for u in us])
        xs = [x]
        for u in us:
            xs.append(d.A @ xs[-1] + d.B @ u)
        return us, np.array(xs)

    def _saturate(self, u: np.ndarray) -> np.ndarray:
        """Scale u back into U along the ray from 0 (U contains 0)."""
        U = self.design.U
        ratios = (U.H @ u) / U.h
        s = max(1.0, float(np.max(ratios)))
        return u / s
