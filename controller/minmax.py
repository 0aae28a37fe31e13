"""Self-triggered min-max MPC, linear case (thesis chapter 3, section 3.5).

System (3.4) specialised to x+ = A x + B u + v, v in V (a polytope, the box W of the chapter 2
example). At a sampling instant t_k the controller solves, for every H in {1..N}, the min-max
problem P_N^H(x) and sends u*_0..u*_{H*-1}; the plant measures again after H* steps
(control law (3.5)-(3.6)).

**(reconstructed)** The decision and the policy (our copy of the thesis is cut off before
section 3.5 is complete; SPEC records the completion we use):

* policy ``u_j = c_j`` for j < H (open loop: nothing is measured before t_k + H) and
  ``u_j = K x_j + c_j`` for j >= H ("approximate closed-loop prediction");
* cost ``J_N^H = sum_{j<H} L/beta + sum_{H<=j<N} L + x_N' P x_N`` (thesis cost, beta >= 1);
* constraints ``x_j in X`` (1 <= j < N), ``u_j in U`` (j < N), ``x_N in X_f`` for every
  disturbance sequence;
* H* = minimiser over the feasible H of the optimal value, ties to the larger H (rule
  ``"min"``); alternative rule ``"threshold"``: the largest H whose value does not exceed the
  value of H = 1.

How the min-max is made a small exact QP (ours)
-----------------------------------------------
With the policy fixed, x_j = xbar_j(c) + e_j(v) where the error e obeys e_{j+1} = A e_j + v_j
(j < H) or A_K e_j + v_j (j >= H), independent of the decision c. Hence

* every constraint is tightened exactly by a support value of the error (tables per H,
  computed offline: ``h_V`` at the vertices of V);
* the cost splits as ``J(c, v) = Jnom(c) + g(c)'v + v'Psi v`` with g affine in (c, x) and
  Psi >= 0 independent of everything online. J is convex in v, so the max over V^N is at one of
  the |vert V|^N vertex sequences (4^5 = 1024 here): ``max_k a_k'c + b_k(x)`` with
  ``a_k = G_c' v_k`` and ``b_k = v_k'(G_x x) + v_k'Psi v_k``.

The worst case is therefore ``min Jnom(c) + tau  s.t.  tau >= a_k'c + b_k  (all k), linear
constraints on c`` — an epigraph QP in N*m + 1 variables. It is solved by constraint
generation: a small QP (DAQP, a dense active-set solver, by default; or OSQP, polished) on
the vertex rows found so far, then the exact
maximum over all k by one matrix-vector product, adding the most violated row, until the
exact worst case at the QP's solution matches its epigraph variable. The reported value is
the exact worst case of the returned decision (an upper bound that the loop brings within
``cg_tol`` of the lower bound). SPEC records that OSQP on all 1024 nearly parallel rows at
once returns wrong values: we never give it more than ``max_cuts`` rows.

Terminal ingredients **(reconstructed)**: P and sigma from the LMI
``[[P - Q - K'RK, 0, A_K'P], [0, sigma I, P], [P A_K, P, P]] >= 0`` for a given K (min sigma,
cvxpy + Clarabel), i.e. ``F(A_K x + v) - F(x) <= -L(x, Kx) + sigma |v|^2``; X_f = maximal RPI
set of x+ = A_K x + v inside ``{x in X : K x in U}``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.optimize import linprog

from controller.errors import RunError
from controller.invariant import maximal_rpi
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope
from controller.protocols import refuse_u_ahead

H_RULES = ("min", "threshold", "excess")
QP_BACKENDS = ("osqp", "daqp")


class MinMaxError(RunError):
    """The min-max design or an online solve failed; the message says what to change."""


# -- offline design ----------------------------------------------------------------------
def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete-time LQR gain K (u = K x, plus sign), shape (m, n)."""
    S = sla.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)


def terminal_weight_lmi(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: np.ndarray,
                        R: np.ndarray) -> tuple[np.ndarray, float]:
    """P and the minimal sigma of the chapter 3 terminal LMI for a fixed K **(reconstructed)**.

    ``[[P - Q - K'RK, 0, A_K'P], [0, sigma I, P], [P A_K, P, P]] >= 0``, P > 0, minimise sigma.
    By a Schur complement this is ``(A_K x + v)'P(A_K x + v) - x'Px <= -x'(Q + K'RK)x +
    sigma v'v`` for all x, v: the decrease condition of the terminal cost F(x) = x'Px with
    sigma(|v|) = sigma |v|^2 (SPEC, chapter 3 terminal ingredients).

    Returns
    -------
    P : ndarray, shape (n, n)
    sigma : float

    Raises
    ------
    MinMaxError
        If Clarabel does not return an optimal solution (e.g. A + BK not Schur).
    """
    import cvxpy as cp

    n = A.shape[0]
    AK = A + B @ K
    P = cp.Variable((n, n), symmetric=True)
    sigma = cp.Variable()
    Z = np.zeros((n, n))
    M = cp.bmat([[P - Q - K.T @ R @ K, Z, AK.T @ P],
                 [Z, sigma * np.eye(n), P],
                 [P @ AK, P, P]])
    prob = cp.Problem(cp.Minimize(sigma), [(M + M.T) / 2 >> 0, P >> 1e-6 * np.eye(n)])
    prob.solve(solver=cp.CLARABEL)
    if prob.status != cp.OPTIMAL:
        raise MinMaxError(f"terminal LMI not solved (status {prob.status}); is A + BK Schur?")
    Pv = (P.value + P.value.T) / 2
    return Pv, float(sigma.value)


def joint_terminal_design(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, float]:
    """K, P and sigma designed jointly **(reconstructed)**: the LMI in (S, Y) = (P^-1, K P^-1).

    Congruence of the fixed-K LMI with diag(S, I, S) and Schur complements of the Q and R
    terms give, linear in (S, Y, sigma)::

        [[S, 0, S A' + Y'B', S Q^1/2, Y'R^1/2],
         [0, sigma I, I, 0, 0],
         [A S + B Y, I, S, 0, 0],
         [Q^1/2 S, 0, 0, I, 0],
         [R^1/2 Y, 0, 0, 0, I]] >= 0,

    minimise sigma; then K = Y S^-1, P = S^-1. sigma is no larger than for any fixed K.

    Raises
    ------
    MinMaxError
        If Clarabel does not return an optimal solution.
    """
    import cvxpy as cp

    n, m = B.shape
    S = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    sigma = cp.Variable()
    Qh, Rh = sla.sqrtm(Q).real, sla.sqrtm(R).real
    Zn, Znm, Zmn = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    In = np.eye(n)
    M = cp.bmat([
        [S, Zn, S @ A.T + Y.T @ B.T, S @ Qh, Y.T @ Rh],
        [Zn, sigma * In, In, Zn, Znm],
        [A @ S + B @ Y, In, S, Zn, Znm],
        [Qh @ S, Zn, Zn, In, Znm],
        [Rh @ Y, Zmn, Zmn, Zmn, np.eye(m)],
    ])
    prob = cp.Problem(cp.Minimize(sigma), [(M + M.T) / 2 >> 0, S >> 1e-6 * In])
    prob.solve(solver=cp.CLARABEL)
    if prob.status != cp.OPTIMAL:
        raise MinMaxError(f"joint terminal LMI not solved (status {prob.status})")
    Sv = (S.value + S.value.T) / 2
    P = np.linalg.inv(Sv)
    return Y.value @ P, (P + P.T) / 2, float(sigma.value)


def terminal_set(A: np.ndarray, B: np.ndarray, K: np.ndarray, X: Polytope, U: Polytope,
                 V: Polytope) -> Polytope:
    """X_f: the maximal RPI set of x+ = (A + BK) x + v in {x in X : Kx in U} **(reconstructed)**.

    SPEC: an ellipsoidal sublevel set of x'Px is not RPI under persistent v, so the terminal set
    is this polytope (its facets are sent to the QP as linear constraints).
    """
    Y = X.intersect(U.preimage(K))
    return maximal_rpi(A + B @ K, Y, V)


def vertex_sequences(V: Polytope, N: int) -> np.ndarray:
    """All vertex sequences of V^N stacked as rows (v_0, ..., v_{N-1}), shape (|vert V|^N, N n)."""
    Vv = V.vertices()
    return np.array([np.concatenate(s) for s in itertools.product(Vv, repeat=N)])


@dataclass(frozen=True)
class HorizonTables:
    """Everything of P_N^H(x) that does not depend on x, for one H (offline).

    Shapes: n states, m inputs, d = N m decision entries, k vertex sequences.

    Attributes
    ----------
    H : int
    Sx, Su : ndarray, shapes ((N+1) n, n), ((N+1) n, d)
        Nominal states ``xbar = Sx x + Su c``.
    Ux, Uu : ndarray, shapes (N m, n), (N m, d)
        Nominal inputs ``ubar = Ux x + Uu c``.
    Ev : ndarray, shape ((N+1) n, N n)
        Error states ``e = Ev v``.
    Eu : ndarray, shape (N m, N n)
        Input errors ``K e_j`` for j >= H, zero before.
    Hc, Fc : ndarray, shapes (d, d), (d, n)
        ``Jnom(c) = c'Hc c/2 + (Fc x)'c + x'Cx x``.
    Cx : ndarray, shape (n, n)
    VGc, VGx, qv : ndarray, shapes (k, d), (k, n), (k,)
        Vertex rows: ``a_k = VGc[k]``, ``b_k = VGx[k] @ x + qv[k]``.
    Ac, Ax, bc : ndarray, shapes (r, d), (r, n), (r,)
        Tightened constraints ``Ac c <= bc - Ax x`` (exact, by support tables).
    weights : ndarray, shape (N,)
        Stage weights (1/beta before H, 1 after).
    """

    H: int
    Sx: np.ndarray
    Su: np.ndarray
    Ux: np.ndarray
    Uu: np.ndarray
    Ev: np.ndarray
    Eu: np.ndarray
    Hc: np.ndarray
    Fc: np.ndarray
    Cx: np.ndarray
    VGc: np.ndarray
    VGx: np.ndarray
    qv: np.ndarray
    Ac: np.ndarray
    Ax: np.ndarray
    bc: np.ndarray
    weights: np.ndarray


def support_at_vertices(Vverts: np.ndarray, a: np.ndarray) -> np.ndarray:
    """h_V(a) for rows of ``a`` (shape (r, n)) from V's vertices (shape (q, n)): exact."""
    return np.max(np.atleast_2d(a) @ Vverts.T, axis=1)


def horizon_tables(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: np.ndarray, R: np.ndarray,
                   P: np.ndarray, X: Polytope, U: Polytope, Xf: Polytope, V: Polytope,
                   N: int, H: int, beta: float, Vseq: np.ndarray | None = None,
                   cost_disturbance: bool = True) -> HorizonTables:
    """Offline tables of P_N^H for one H (see :class:`HorizonTables`).

    ``cost_disturbance=False`` drops the disturbance from the cost (nominal cost: the tube
    baseline), keeping the same exactly tightened constraints.
    """
    n, m = B.shape
    d = N * m
    AK = A + B @ K
    Sx = np.zeros(((N + 1) * n, n))
    Su = np.zeros(((N + 1) * n, d))
    Ev = np.zeros(((N + 1) * n, N * n))
    Ux = np.zeros((N * m, n))
    Uu = np.zeros((N * m, d))
    Eu = np.zeros((N * m, N * n))
    Sx[:n] = np.eye(n)
    for j in range(N):
        xs, us, es = slice(j * n, (j + 1) * n), slice(j * m, (j + 1) * m), slice((j + 1) * n, (j + 2) * n)
        Kj = K if j >= H else np.zeros((m, n))  # feedback only once the state is measured again
        Ux[us] = Kj @ Sx[xs]
        Uu[us] = Kj @ Su[xs]
        Uu[us, us] += np.eye(m)
        Eu[us] = Kj @ Ev[xs]
        M = A + B @ Kj  # A while open loop, A_K afterwards
        Sx[es] = M @ Sx[xs]
        Su[es] = M @ Su[xs]
        Su[es, us] += B
        Ev[es] = M @ Ev[xs]
        Ev[es, j * n:(j + 1) * n] += np.eye(n)
    weights = np.array([1.0 / beta if j < H else 1.0 for j in range(N)])
    Qbar = sla.block_diag(*[w * Q for w in weights], P)
    Rbar = sla.block_diag(*[w * R for w in weights])
    Hc = 2 * (Su.T @ Qbar @ Su + Uu.T @ Rbar @ Uu)
    Fc = 2 * (Su.T @ Qbar @ Sx + Uu.T @ Rbar @ Ux)
    Cx = Sx.T @ Qbar @ Sx + Ux.T @ Rbar @ Ux
    Vverts = V.vertices()
    if Vseq is None:
        Vseq = vertex_sequences(V, N)
    if cost_disturbance:
        # g(c, x) = Gc c + Gx x, the coefficient of v in J; Psi the pure-disturbance part.
        Gc = 2 * (Ev.T @ Qbar @ Su + Eu.T @ Rbar @ Uu)
        Gx = 2 * (Ev.T @ Qbar @ Sx + Eu.T @ Rbar @ Ux)
        Psi = Ev.T @ Qbar @ Ev + Eu.T @ Rbar @ Eu
        VGc, VGx = Vseq @ Gc, Vseq @ Gx
        qv = np.einsum("ki,ij,kj->k", Vseq, Psi, Vseq)
    else:
        VGc, VGx, qv = np.zeros((1, d)), np.zeros((1, n)), np.zeros(1)
    # Exact tightening: row r of a constraint on x_j is tightened by sum_i h_V(M_{j,i}' a_r).
    rows_c, rows_x, rhs = [], [], []
    for j in range(N + 1):
        xs = slice(j * n, (j + 1) * n)
        Ej = Ev[xs]  # (n, N n)
        if 1 <= j < N:
            S, Hs, hs = Sx[xs], X.H, X.h
        elif j == N:
            S, Hs, hs = Sx[xs], Xf.H, Xf.h
        else:
            S = None
        if S is not None:
            tight = sum(support_at_vertices(Vverts, Hs @ Ej[:, i * n:(i + 1) * n]) for i in range(N))
            rows_c.append(Hs @ Su[xs]); rows_x.append(Hs @ S); rhs.append(hs - tight)
        if j < N:
            us = slice(j * m, (j + 1) * m)
            Euj = Eu[us]
            tight = sum(support_at_vertices(Vverts, U.H @ Euj[:, i * n:(i + 1) * n]) for i in range(N))
            rows_c.append(U.H @ Uu[us]); rows_x.append(U.H @ Ux[us]); rhs.append(U.h - tight)
    return HorizonTables(H=H, Sx=Sx, Su=Su, Ux=Ux, Uu=Uu, Ev=Ev, Eu=Eu, Hc=Hc, Fc=Fc, Cx=Cx,
                         VGc=VGc, VGx=VGx, qv=qv, Ac=np.vstack(rows_c), Ax=np.vstack(rows_x),
                         bc=np.concatenate(rhs), weights=weights)


# -- exact cost evaluation -------------------------------------------------------------------
def nominal_cost(tab: HorizonTables, x: np.ndarray, c: np.ndarray) -> float:
    """Jnom(c) at state x: the cost of the disturbance-free prediction."""
    return float(0.5 * c @ tab.Hc @ c + (tab.Fc @ x) @ c + x @ tab.Cx @ x)


def worst_case_cost(tab: HorizonTables, x: np.ndarray, c: np.ndarray) -> tuple[float, int]:
    """Exact max over V^N of J_N^H(x, c, v) by the split cost; returns (value, argmax row)."""
    vals = tab.VGc @ c + tab.VGx @ x + tab.qv
    k = int(np.argmax(vals))
    return nominal_cost(tab, x, c) + float(vals[k]), k


def cost_of_sequence(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: np.ndarray, R: np.ndarray,
                     P: np.ndarray, N: int, H: int, beta: float, x: np.ndarray, c: np.ndarray,
                     v: np.ndarray) -> float:
    """J_N^H by direct simulation of the policy for one disturbance sequence v (shape (N, n)).

    The brute-force reference of the tests: no tables, no split.
    """
    m = B.shape[1]
    J, xj = 0.0, np.asarray(x, float)
    for j in range(N):
        cj = c[j * m:(j + 1) * m]
        uj = cj if j < H else K @ xj + cj
        w = 1.0 / beta if j < H else 1.0
        J += w * (xj @ Q @ xj + uj @ R @ uj)
        xj = A @ xj + B @ uj + v[j]
    return float(J + xj @ P @ xj)


# -- online solver ---------------------------------------------------------------------------
@dataclass
class HorizonSolution:
    """Result of P_N^H(x) for one H."""

    H: int
    feasible: bool
    value: float = np.inf
    lower_bound: float = np.inf
    c: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cuts: int = 0
    qp_solves: int = 0
    iterations: int = 0
    status: str = ""


# Loose ADMM tolerances followed by polishing (an exact active-set solve of the small KKT
# system); when polishing does not succeed the same QP is re-solved at tight tolerances.
# Chosen by measurement against Clarabel on all vertex rows (tests/test_minmax.py).
OSQP_SETTINGS = dict(verbose=False, eps_abs=1e-4, eps_rel=1e-4, polishing=True,
                     max_iter=20000, polish_refine_iter=5)
OSQP_TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10)
POLISH_SUCCESS = 1


class EpigraphQP:
    """Constraint generation for ``min Jnom(c) + tau s.t. tau >= a_k'c + b_k, Ac c <= bc - Ax x``.

    OSQP is set up once with ``max_cuts`` epigraph slots as structurally dense rows; a slot not
    in use gets bounds (-inf, inf). A new cut changes the matrix values (``update(Ax=...)``),
    so OSQP refactors, but the problem stays small (SPEC: never all vertex rows at once).
    """

    def __init__(self, tab: HorizonTables, max_cuts: int = 24, cg_tol: float = 1e-8,
                 worst_case: bool = True, backend: str = "osqp") -> None:
        if backend not in QP_BACKENDS:
            raise MinMaxError(f"QP backend must be one of {', '.join(QP_BACKENDS)}, got {backend!r}")
        self.tab, self.max_cuts, self.cg_tol, self.worst_case = tab, max_cuts, cg_tol, worst_case
        self.backend = backend
        d = tab.Hc.shape[0]
        self.d = d
        r = tab.Ac.shape[0]
        self.r = r
        Pm = np.zeros((d + 1, d + 1))
        Pm[:d, :d] = tab.Hc
        self.P = sp.csc_matrix(np.triu(Pm))
        # Dense slot rows: [a_k', -1]; store the constraint matrix column-major with every entry.
        self.nslots = max_cuts if worst_case else 0
        nrow = r + self.nslots
        Adense = np.zeros((nrow, d + 1))
        Adense[:r, :d] = tab.Ac
        Adense[r:, :d] = 1.0  # placeholder values: structural nonzeros for later updates
        Adense[r:, d] = -1.0
        if not worst_case:
            Adense = Adense[:r]
            nrow = r
        rows, cols = np.meshgrid(np.arange(nrow), np.arange(d + 1), indexing="ij")
        # keep every slot entry structural; constraint rows keep their own pattern
        mask = np.ones_like(Adense, dtype=bool)
        mask[:r] = Adense[:r] != 0
        mask[:r, d] = False
        data = Adense[mask]
        self.A = sp.csc_matrix((data, (rows[mask], cols[mask])), shape=(nrow, d + 1))
        self.A.sort_indices()
        # index of each slot entry in A.data (column-major order of csc)
        self._slot_index = np.zeros((self.nslots, d + 1), dtype=int)
        for col in range(d + 1):
            start, end = self.A.indptr[col], self.A.indptr[col + 1]
            for pos in range(start, end):
                row = self.A.indices[pos]
                if row >= r:
                    self._slot_index[row - r, col] = pos
        self.l = np.full(nrow, -np.inf)
        self.u = np.full(nrow, np.inf)
        self.solver = osqp.OSQP()
        q = np.zeros(d + 1)
        q[d] = 1.0 if worst_case else 0.0
        self.solver.setup(self.P, q, self.A, self.l, self.u, **OSQP_SETTINGS)
        self.active: list[int] = []

    def solve(self, x: np.ndarray, warm_cuts: list[int] | None = None) -> HorizonSolution:
        tab, d, r = self.tab, self.d, self.r
        q = np.zeros(d + 1)
        q[:d] = tab.Fc @ x
        q[d] = 1.0 if self.worst_case else 0.0
        u = self.u.copy()
        u[:r] = tab.bc - tab.Ax @ x
        b = tab.VGx @ x + tab.qv
        cuts: list[int] = []
        if self.worst_case:
            seeds = list(warm_cuts or [])
            if not seeds:
                seeds = [int(np.argmax(b))]
            cuts = list(dict.fromkeys(seeds))[: self.nslots]
        data = self.A.data.copy()
        sol = HorizonSolution(H=tab.H, feasible=False)
        if self.worst_case and self.backend == "daqp":
            return self._solve_daqp(x, q, u[:r], b, cuts, sol)
        if not self.worst_case:
            # Nominal cost: when the unconstrained minimiser is feasible it is the exact optimum
            # (and OSQP would have no active set to polish on).
            c = -np.linalg.solve(tab.Hc, tab.Fc @ x)
            if np.all(tab.Ac @ c <= u[:r]):
                sol.feasible, sol.c, sol.status = True, c, "optimal"
                sol.value = sol.lower_bound = nominal_cost(tab, x, c)
                return sol
        while True:
            for s, k in enumerate(cuts):
                data[self._slot_index[s, :d]] = tab.VGc[k]
                u[r + s] = -b[k]
            if self.worst_case:
                self.solver.update(q=q, u=u, Ax=data)
            else:
                self.solver.update(q=q, u=u)
            res = self.solver.solve(raise_error=False)
            sol.qp_solves += 1
            sol.iterations += int(res.info.iter)
            status = res.info.status_val
            if status == osqp.SolverStatus.OSQP_SOLVED and res.info.status_polish != POLISH_SUCCESS:
                self.solver.update_settings(**OSQP_TIGHT)
                res = self.solver.solve(raise_error=False)
                self.solver.update_settings(eps_abs=OSQP_SETTINGS["eps_abs"], eps_rel=OSQP_SETTINGS["eps_rel"])
                sol.qp_solves += 1
                sol.iterations += int(res.info.iter)
                status = res.info.status_val
            if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
                          osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
                # Confirm with an LP: infeasibility of P_N^H depends only on the linear rows.
                if self._linear_rows_feasible(u[:r]):
                    raise MinMaxError(f"OSQP reported H={tab.H} infeasible but an LP finds a "
                                      "feasible point; tighten OSQP_SETTINGS")
                sol.status = "infeasible"
                return sol
            if status != osqp.SolverStatus.OSQP_SOLVED:
                raise MinMaxError(f"OSQP status '{res.info.status}' for H={tab.H}: the QP is "
                                  "badly scaled or the tolerances are too tight")
            c = res.x[:d]
            if not self.worst_case:
                sol.feasible, sol.c, sol.status = True, c, "optimal"
                sol.value = sol.lower_bound = nominal_cost(tab, x, c)
                return sol
            tau = res.x[d]
            value, k = worst_case_cost(tab, x, c)
            lb = nominal_cost(tab, x, c) + tau
            if value - lb <= self.cg_tol * max(1.0, abs(value)) or k in cuts:
                sol.feasible, sol.c, sol.value, sol.lower_bound = True, c, value, lb
                sol.cuts, sol.status = len(cuts), "optimal"
                self.active = cuts
                return sol
            if len(cuts) >= self.nslots:
                # Drop the slot whose cut is least active (smallest multiplier).
                y = res.y[r:r + len(cuts)]
                cuts.pop(int(np.argmin(np.abs(y))))
            cuts.append(k)

    def _solve_daqp(self, x, q, rhs, b, cuts, sol) -> HorizonSolution:
        """The same constraint generation with DAQP (dense dual active set, warm-started)."""
        import daqp

        tab, d = self.tab, self.d
        Hm = np.zeros((d + 1, d + 1))
        Hm[:d, :d] = tab.Hc
        base = np.hstack([tab.Ac, np.zeros((self.r, 1))])
        while True:
            A = np.vstack([base, np.hstack([tab.VGc[cuts], -np.ones((len(cuts), 1))])])
            bu = np.concatenate([rhs, -b[cuts]])
            bl = np.full(bu.size, -1e30)
            z, _, flag, info = daqp.solve(Hm, q.copy(), A, bu, bl, np.zeros(bu.size, dtype=np.int32),
                                          eps_prox=-1.0)
            sol.qp_solves += 1
            sol.iterations += int(info.get("iterations", 0)) if isinstance(info, dict) else 0
            if flag == -1:
                if self._linear_rows_feasible(rhs):
                    raise MinMaxError(f"DAQP reported H={tab.H} infeasible but an LP finds a feasible point")
                sol.status = "infeasible"
                return sol
            if flag != 1:
                raise MinMaxError(f"DAQP exit flag {flag} for H={tab.H}")
            z = np.asarray(z)
            c, tau = z[:d], z[d]
            value, k = worst_case_cost(tab, x, c)
            lb = nominal_cost(tab, x, c) + tau
            if value - lb <= self.cg_tol * max(1.0, abs(value)) or k in cuts:
                sol.feasible, sol.c, sol.value, sol.lower_bound = True, c, value, lb
                sol.cuts, sol.status = len(cuts), "optimal"
                self.active = list(cuts)
                return sol
            cuts = cuts + [k]

    def _linear_rows_feasible(self, rhs: np.ndarray) -> bool:
        res = linprog(np.zeros(self.d), A_ub=self.tab.Ac, b_ub=rhs,
                      bounds=[(None, None)] * self.d, method="highs")
        return res.status == 0


def solve_all_rows_cvxpy(tab: HorizonTables, x: np.ndarray, worst_case: bool = True) -> HorizonSolution:
    """Reference: P_N^H(x) through cvxpy + Clarabel with every vertex row at once.

    Slow (rebuilds the problem, tens of milliseconds): for the tests' exactness checks and the
    benchmark (``controller/bench_minmax.py``), never in the loop.
    """
    import cvxpy as cp

    d = tab.Hc.shape[0]
    c = cp.Variable(d)
    tau = cp.Variable()
    Hs = (tab.Hc + tab.Hc.T) / 2
    obj = 0.5 * cp.quad_form(c, cp.psd_wrap(Hs)) + (tab.Fc @ x) @ c + float(x @ tab.Cx @ x)
    cons = [tab.Ac @ c <= tab.bc - tab.Ax @ x]
    if worst_case:
        obj = obj + tau
        cons.append(tab.VGc @ c + tab.VGx @ x + tab.qv <= tau)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return HorizonSolution(H=tab.H, feasible=False, status="infeasible")
    if prob.status != cp.OPTIMAL:
        raise MinMaxError(f"cvxpy/Clarabel status {prob.status} for H={tab.H}")
    cv = np.asarray(c.value)
    val = worst_case_cost(tab, x, cv)[0] if worst_case else nominal_cost(tab, x, cv)
    return HorizonSolution(H=tab.H, feasible=True, value=val, lower_bound=float(prob.value), c=cv,
                           status="optimal")


# -- controller ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MinMaxSettings:
    """Settings of the linear self-triggered min-max MPC (frozen once built).

    Attributes
    ----------
    beta : float
        Relaxation factor beta >= 1 of the first H stage costs (thesis cost J_N^H).
    horizons : tuple of int
        Candidate H (``(1,)`` is the periodic min-max baseline).
    h_rule : str
        ``"min"`` (default, SPEC), ``"threshold"`` (largest H with value <= value of H = 1), or
        ``"excess"`` (ours: value minus the value at the origin; see :func:`choose_horizon`).
    tie_tol : float
        Relative tolerance under which two optimal values tie (ties go to the larger H).
    worst_case : bool
        True: min-max cost (this module). False: nominal cost (tube baseline).
    qp_backend : str
        ``"daqp"`` (default: dense dual active set, about 4x faster here) or ``"osqp"``
        (polished ADMM); both are checked against Clarabel on all vertex rows in the tests.
    """

    beta: float = 5.0
    horizons: tuple[int, ...] = (1, 2, 3, 4, 5)
    h_rule: str = "min"
    tie_tol: float = 1e-9
    worst_case: bool = True
    qp_backend: str = "daqp"


def choose_horizon(solutions: list[HorizonSolution], rule: str, tie_tol: float,
                   offsets: dict[int, float] | None = None) -> HorizonSolution:
    """H* from the optimal values of the feasible H (SPEC, chapter 3 decision rule).

    ``"min"``: minimiser of the value, ties to the larger H. ``"threshold"``: the largest H
    whose value does not exceed that of H = 1. ``"excess"`` (ours, a variant SPEC invites):
    minimiser of ``value_H(x) - offsets[H]`` with ``offsets[H] = value_H(0)``, the optimal
    worst case at the origin, i.e. the pure-disturbance level of each H; it does not change the
    constraints (so robust feasibility is kept) but the ISpS argument no longer applies to it.
    """
    feas = [s for s in solutions if s.feasible]
    if not feas:
        raise MinMaxError("no H is feasible")
    if rule == "excess":
        if offsets is None:
            raise MinMaxError("rule 'excess' needs the origin values (offsets)")
        shifted = [HorizonSolution(H=s.H, feasible=True, value=s.value - offsets[s.H]) for s in feas]
        pick = choose_horizon(shifted, "min", tie_tol)
        return next(s for s in feas if s.H == pick.H)
    if rule == "min":
        best = min(s.value for s in feas)
        tied = [s for s in feas if s.value <= best + tie_tol * max(1.0, abs(best))]
        return max(tied, key=lambda s: s.H)
    if rule == "threshold":
        one = next((s for s in feas if s.H == 1), None)
        if one is None:
            return min(feas, key=lambda s: s.value)
        ok = [s for s in feas if s.value <= one.value + tie_tol * max(1.0, abs(one.value))]
        return max(ok, key=lambda s: s.H)
    raise MinMaxError(f"unknown H rule {rule!r} (one of {', '.join(H_RULES)})")


class SelfTriggeredMinMaxMPC:
    """Self-triggered min-max MPC for x+ = Ax + Bu + v (chapter 3, linear case).

    Build with :meth:`from_scenario` or :meth:`from_data`. ``step(t, x)`` solves P_N^H(x) for
    every candidate H, picks H* and returns a scheduled plan with u*_0..u*_{H*-1} and the
    nominal states; the plant measures again at t + H*.

    Parameters
    ----------
    A, B : ndarray, shapes (n, n), (n, m)
    Q, R : ndarray
    X, U, V : Polytope
    N : int
    K : ndarray, shape (m, n)
    P : ndarray, shape (n, n)
    sigma : float
    Xf : Polytope
    settings : MinMaxSettings
    """

    family = "ch3-minmax"
    terminal_reading: str | None = None  # the chapter 2 reading of (2.13h); none here

    def __init__(self, A, B, Q, R, X, U, V, N, K, P, sigma, Xf, settings: MinMaxSettings) -> None:
        if settings.beta < 1.0:
            raise MinMaxError(f"beta must be >= 1 (thesis cost), got {settings.beta}")
        if settings.h_rule not in H_RULES:
            raise MinMaxError(f"h_rule must be one of {', '.join(H_RULES)}, got {settings.h_rule!r}")
        if not all(1 <= H <= N for H in settings.horizons):
            raise MinMaxError(f"horizons must lie in 1..N={N}, got {settings.horizons}")
        self.A, self.B, self.Q, self.R = (np.asarray(M, float) for M in (A, B, Q, R))
        self.X, self.U, self.V, self.N = X, U, V, int(N)
        self.K, self.P, self.sigma, self.Xf = np.asarray(K, float), np.asarray(P, float), float(sigma), Xf
        self.settings = settings
        Vseq = vertex_sequences(V, N) if settings.worst_case else None
        self.tables = {H: horizon_tables(self.A, self.B, self.K, self.Q, self.R, self.P, X, U, Xf, V,
                                         self.N, H, settings.beta, Vseq, settings.worst_case)
                       for H in settings.horizons}
        self.qps = {H: EpigraphQP(tab, worst_case=settings.worst_case, backend=settings.qp_backend)
                    for H, tab in self.tables.items()}
        self._warm: dict[int, list[int]] = {}
        self.last_solutions: list[HorizonSolution] = []
        self.origin_values: dict[int, float] | None = None
        if settings.h_rule == "excess":
            zero = np.zeros(self.A.shape[0])
            sols = {H: self.qps[H].solve(zero) for H in settings.horizons}
            self.origin_values = {H: (s.value if s.feasible else 0.0) for H, s in sols.items()}

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_data(cls, A, B, Q, R, X, U, V, N, K=None, settings: MinMaxSettings | None = None,
                  P=None, sigma=None):
        A, B = np.asarray(A, float), np.asarray(B, float)
        if isinstance(K, str) and K == "joint":
            K, P, sigma = joint_terminal_design(A, B, np.asarray(Q, float), np.asarray(R, float))
        K = lqr_gain(A, B, Q, R) if K is None else np.asarray(K, float)
        if P is None:
            P, sigma = terminal_weight_lmi(A, B, K, Q, R)
        Xf = terminal_set(A, B, K, X, U, V)
        return cls(A, B, Q, R, X, U, V, N, K, P, sigma, Xf, settings or MinMaxSettings())

    @classmethod
    def from_scenario(cls, scn, **overrides):
        """From a chapter 3 scenario: options ``beta``, ``h_rule``, ``horizons``, ``K``."""
        opts = dict(scn.options)
        known = {"beta", "h_rule", "horizons", "K", "qp_backend"}
        unknown = {k for k in opts if k not in known}
        if unknown:
            raise MinMaxError(f"unknown option(s) {sorted(unknown)} for a chapter 3 scenario "
                              f"(known: {', '.join(sorted(known))})")
        horizons = tuple(int(h) for h in opts.get("horizons", range(1, scn.N + 1)))
        if scn.controller in ("ch3-periodic",):
            horizons = (1,)
        settings = MinMaxSettings(beta=float(opts.get("beta", 5.0)), horizons=horizons,
                                  h_rule=str(opts.get("h_rule", "min")),
                                  qp_backend=str(opts.get("qp_backend", "daqp")), **overrides)
        K = opts.get("K")  # "lqr" (default), "joint" (joint LMI design of K and P), or a matrix
        if isinstance(K, str) and K not in ("lqr", "joint"):
            raise MinMaxError(f"option K must be 'lqr', 'joint' or an (m, n) matrix, got {K!r}")
        K = None if K in (None, "lqr") else K if K == "joint" else np.atleast_2d(np.asarray(K, float))
        return cls.from_data(scn.A, scn.B, scn.Q, scn.R, scn.X, scn.U, scn.W, scn.N, K, settings)

    # -- online ----------------------------------------------------------------------------
    def solve_all(self, x: np.ndarray) -> list[HorizonSolution]:
        """P_N^H(x) for every candidate H."""
        x = np.asarray(x, float)
        out = []
        for H in self.settings.horizons:
            s = self.qps[H].solve(x, self._warm.get(H))
            if s.feasible:
                self._warm[H] = list(self.qps[H].active)
            out.append(s)
        self.last_solutions = out
        return out

    def nominal_states(self, H: int, x: np.ndarray, c: np.ndarray) -> np.ndarray:
        tab = self.tables[H]
        n = self.A.shape[0]
        return (tab.Sx @ x + tab.Su @ c).reshape(self.N + 1, n)

    def reset(self) -> None:
        """Forget the warm starts (active sets) of earlier decisions, as at the start of a run."""
        self._warm.clear()
        self.last_solutions = []

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """Solve at sampling instant t; the plan's horizon is H* (inputs u*_0..u*_{H*-1}).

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
        x = np.asarray(x, float)
        m = self.B.shape[1]
        t0 = time.perf_counter()
        sols = self.solve_all(x)
        try:
            best = choose_horizon(sols, self.settings.h_rule, self.settings.tie_tol, self.origin_values)
        except MinMaxError:
            best = None
        elapsed = time.perf_counter() - t0
        iters = sum(s.iterations for s in sols)
        values = {s.H: (s.value if s.feasible else None) for s in sols}
        if best is None:
            # No H feasible (x outside the region of attraction): saturated K x, re-measure next step.
            u0 = np.clip(self.K @ x, -self.U.support(-np.eye(m)), self.U.support(np.eye(m)))
            plan = Plan(t=t, inputs=u0[None, :], nominal=np.vstack([x, self.A @ x + self.B @ u0]),
                        kind=TRIGGER_SCHEDULED, cost=0.0, status="fallback",
                        iterations=iters, note="no H feasible: saturated Kx for one step")
            return Decision(plan=plan, solve_time_s=elapsed, extra={"values": values, "H": 1})
        H = best.H
        tab = self.tables[H]
        # The whole nominal sequence rides along (u_j = c_j before H, K xbar_j + c_j after): only
        # the first H are applied unless the next plan is delayed or lost (controller/plan.py).
        inputs = (tab.Ux @ x + tab.Uu @ best.c).reshape(self.N, m)
        nominal = self.nominal_states(H, x, best.c)
        plan = Plan(t=t, inputs=inputs.copy(), nominal=nominal.copy(), kind=TRIGGER_SCHEDULED,
                    cost=float(best.value), status="optimal", iterations=iters, sample_after=H,
                    note=f"H*={H} rule={self.settings.h_rule} beta={self.settings.beta:g}")
        return Decision(plan=plan, solve_time_s=elapsed,
                        extra={"values": values, "H": H, "qp_solves": sum(s.qp_solves for s in sols)})

    # -- design report ---------------------------------------------------------------------
    def feasible_set(self, H: int, directions: int = 180) -> Polytope | None:
        """Projection onto x of {(x, c) : P_N^H feasible}, 2-D, by support LPs (inner hull of
        the support points; exact up to the direction grid). None if empty."""
        tab = self.tables[H]
        n, d = self.A.shape[0], tab.Ac.shape[1]
        if n != 2:
            raise MinMaxError("feasible_set() is for 2-D systems")
        # variables (x, c): Ax x + Ac c <= bc, and x in X
        A_ub = np.vstack([np.hstack([tab.Ax, tab.Ac]), np.hstack([self.X.H, np.zeros((len(self.X.h), d))])])
        b_ub = np.concatenate([tab.bc, self.X.h])
        pts = []
        for th in np.linspace(0, 2 * np.pi, directions, endpoint=False):
            obj = np.zeros(n + d)
            obj[:2] = -np.array([np.cos(th), np.sin(th)])
            res = linprog(obj, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * (n + d), method="highs")
            if res.status == 2:
                return None
            if res.status != 0:
                raise MinMaxError(f"feasible-set LP failed for H={H}: {res.message}")
            pts.append(res.x[:2])
        pts = np.unique(np.round(np.array(pts), 9), axis=0)
        if len(pts) < 3:
            return None
        return Polytope.from_vertices(pts)
