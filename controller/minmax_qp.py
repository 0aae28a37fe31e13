"""The exact worst case of chapter 3's P_N^H(x), linear case: offline tables and the epigraph QP.

Used by :mod:`controller.minmax` (the self-triggered min-max MPC) and :mod:`controller.tube_self`
(its tube baseline, nominal cost). Shapes: n states, m inputs, horizon N, d = N m decisions.

How the min-max is made a small exact QP (ours)
-----------------------------------------------
With the policy fixed, x_j = xbar_j(c) + e_j(v) where the error e obeys e_{j+1} = A e_j + v_j
(j < H) or A_K e_j + v_j (j >= H), independent of the decision c. Hence

* every constraint is tightened exactly by a support value of the error (tables per H,
  computed offline: ``h_V`` at the vertices of V);
* the cost splits as ``J(c, v) = Jnom(c) + g(c)'v + v'Psi v`` with g affine in (c, x) and
  Psi >= 0 independent of everything online. J is convex in v, so the max over V^N is at one of
  the |vert V|^N vertex sequences (4^5 = 1024 here; sign sequences over the generators for a
  zonotope V): ``max_k a_k'c + b_k(x)`` with
  ``a_k = G_c' v_k`` and ``b_k = v_k'(G_x x) + v_k'Psi v_k``.

The worst case is therefore ``min Jnom(c) + tau  s.t.  tau >= a_k'c + b_k  (all k), linear
constraints on c`` — an epigraph QP in N*m + 1 variables. It is solved by constraint
generation: a small QP (DAQP, a dense active-set solver, by default; or OSQP, polished) on
the vertex rows found so far, then the exact
maximum over all k (by one matrix-vector product when the rows are tabulated, by branch and
bound over the vertex sequences otherwise: :mod:`controller.minmax_worst`), adding the most
violated row, until the exact worst case at the QP's solution matches its epigraph variable.
With ``worst_case = "bound"`` the same loop minimises an upper bound of the worst case
(:class:`controller.minmax_worst.BoundWorstCase`), and the value reported is that bound. Otherwise it is
the exact worst case of the returned decision (an upper bound that the loop brings within
``cg_tol`` of the lower bound). SPEC records that OSQP on all 1024 nearly parallel rows at
once returns wrong values: we never give it more than ``max_cuts`` rows.

"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import daqp
import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from controller.errors import RunError
from controller.minmax_worst import EnumeratedWorstCase, stage_vertices
from controller.polytope import Polytope, Zonotope, linprog
from controller.settings import QP_BACKENDS


class MinMaxError(RunError):
    """The min-max design or an online solve failed; the message says what to change."""


def vertex_sequences(V: Polytope | Zonotope, N: int) -> np.ndarray:
    """All vertex sequences of V^N stacked as rows (v_0, ..., v_{N-1}), shape (|T|^N, N n).

    Only for the small cases that :class:`~controller.minmax_worst.EnumeratedWorstCase` tabulates
    (``MinMaxSettings.enumerate_up_to``); a zonotope's stage points are its generators' sign
    corners (:func:`controller.minmax_worst.stage_vertices`).
    """
    Vv = stage_vertices(V)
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
    Gc, Gx : ndarray, shapes (N n, d), (N n, n)
        The disturbance's linear coefficient in the cost, ``g = Gc c + Gx x``.
    Psi : ndarray, shape (N n, N n)
        The pure-disturbance part of the cost, ``v'Psi v``.
    VGc, VGx, qv : ndarray or None, shapes (k, d), (k, n), (k,)
        Vertex rows, when the k sequences are tabulated: ``a_k = VGc[k]``,
        ``b_k = VGx[k] @ x + qv[k]``; None otherwise (branch and bound or bound,
        :mod:`controller.minmax_worst`).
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
    Gc: np.ndarray
    Gx: np.ndarray
    Psi: np.ndarray
    VGc: np.ndarray | None
    VGx: np.ndarray | None
    qv: np.ndarray | None
    Ac: np.ndarray
    Ax: np.ndarray
    bc: np.ndarray
    weights: np.ndarray


def support_at_vertices(Vverts: np.ndarray, a: np.ndarray) -> np.ndarray:
    """h_V(a) for rows of ``a`` (shape (r, n)) from V's vertices (shape (q, n)): exact."""
    return np.max(np.atleast_2d(a) @ Vverts.T, axis=1)


def disturbance_support(V: Polytope | Zonotope, Vverts: np.ndarray | None, a: np.ndarray) -> np.ndarray:
    """h_V(a) for rows of ``a``: closed form for a zonotope (flat ones too), by vertices otherwise."""
    if isinstance(V, Zonotope):
        return np.asarray(V.support(np.atleast_2d(a)), float)
    return support_at_vertices(Vverts, a)


def horizon_tables(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: np.ndarray, R: np.ndarray,
                   P: np.ndarray, X: Polytope, U: Polytope, Xf: Polytope, V: Polytope | Zonotope,
                   N: int, H: int, beta: float, Vseq: np.ndarray | None = None,
                   cost_disturbance: bool = True) -> HorizonTables:
    """Offline tables of P_N^H for one H (see :class:`HorizonTables`).

    Parameters
    ----------
    A, B, K, Q, R, P : ndarray
        System, gain after H, weights and terminal weight.
    X, U, Xf : Polytope
        State, input and terminal sets.
    V : Polytope or Zonotope
        Disturbance set in R^n (a zonotope may be flat: E W, or W without interior).
    N, H : int
        Horizon and open-loop phase.
    beta : float
        Relaxation of the first H stages.
    Vseq : ndarray, shape (k, N n), optional
        Vertex sequences to tabulate (:func:`vertex_sequences`); None: no vertex rows.
    cost_disturbance : bool
        False drops the disturbance from the cost (nominal cost: the tube baseline), keeping
        the same exactly tightened constraints.

    Returns
    -------
    HorizonTables
    """
    n, m = B.shape
    d = N * m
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
    Vverts = None if isinstance(V, Zonotope) else V.vertices()
    # g(c, x) = Gc c + Gx x, the coefficient of v in J; Psi the pure-disturbance part.
    Gc = 2 * (Ev.T @ Qbar @ Su + Eu.T @ Rbar @ Uu)
    Gx = 2 * (Ev.T @ Qbar @ Sx + Eu.T @ Rbar @ Ux)
    Psi = Ev.T @ Qbar @ Ev + Eu.T @ Rbar @ Eu
    if not cost_disturbance:
        VGc, VGx, qv = np.zeros((1, d)), np.zeros((1, n)), np.zeros(1)
    elif Vseq is not None:
        VGc, VGx = Vseq @ Gc, Vseq @ Gx
        qv = np.einsum("ki,ij,kj->k", Vseq, Psi, Vseq)
    else:
        VGc = VGx = qv = None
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
            tight = sum(disturbance_support(V, Vverts, Hs @ Ej[:, i * n:(i + 1) * n]) for i in range(N))
            rows_c.append(Hs @ Su[xs]); rows_x.append(Hs @ S); rhs.append(hs - tight)
        if j < N:
            us = slice(j * m, (j + 1) * m)
            Euj = Eu[us]
            tight = sum(disturbance_support(V, Vverts, U.H @ Euj[:, i * n:(i + 1) * n]) for i in range(N))
            rows_c.append(U.H @ Uu[us]); rows_x.append(U.H @ Ux[us]); rhs.append(U.h - tight)
    return HorizonTables(H=H, Sx=Sx, Su=Su, Ux=Ux, Uu=Uu, Ev=Ev, Eu=Eu, Hc=Hc, Fc=Fc, Cx=Cx,
                         Gc=Gc, Gx=Gx, Psi=Psi, VGc=VGc, VGx=VGx, qv=qv, Ac=np.vstack(rows_c), Ax=np.vstack(rows_x),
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

    Parameters
    ----------
    tab : HorizonTables
        The tables of one H.
    backend : str
        ``daqp`` or ``osqp`` (no default here: the scenario's ``qp_backend``,
        :class:`controller.settings.MinMaxSettings`).
    worst_case : bool
        True: the min-max cost; False: the nominal cost (no epigraph rows).
    max_cuts : int
        Epigraph slots of the OSQP problem.
    cg_tol : float
        Relative gap between the exact worst case and the epigraph variable at which
        constraint generation stops.
    oracle : object, optional
        The most violating vertex sequence for a decision (:mod:`controller.minmax_worst`:
        enumerated rows, branch and bound, or the ``"bound"`` route's upper bound); default:
        the tables' enumerated vertex rows.

    Raises
    ------
    MinMaxError
        For an unknown backend.
    """

    def __init__(self, tab: HorizonTables, *, backend: str, worst_case: bool = True, max_cuts: int = 24,
                 cg_tol: float = 1e-8, oracle=None) -> None:
        if backend not in QP_BACKENDS:
            raise MinMaxError(f"QP backend must be one of {', '.join(QP_BACKENDS)}, got {backend!r}")
        self.tab, self.max_cuts, self.cg_tol, self.worst_case = tab, max_cuts, cg_tol, worst_case
        if oracle is None and worst_case:
            if tab.VGc is None:
                raise MinMaxError("the tables hold no vertex rows: pass a worst-case oracle "
                                  "(controller.minmax_worst)")
            oracle = EnumeratedWorstCase(tab)
        self.oracle = oracle
        self.enumerated = isinstance(oracle, EnumeratedWorstCase)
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
        """The exact worst-case solution at ``x``, starting from the vertex sequences ``warm_cuts``."""
        tab, d, r = self.tab, self.d, self.r
        q = np.zeros(d + 1)
        q[:d] = tab.Fc @ x
        q[d] = 1.0 if self.worst_case else 0.0
        u = self.u.copy()
        u[:r] = tab.bc - tab.Ax @ x
        self._b = tab.VGx @ x + tab.qv if self.enumerated else None
        b = self._b
        cuts: list = []
        if self.worst_case:
            seeds = list(warm_cuts or [])
            if not seeds:
                seeds = [int(np.argmax(b))] if self.enumerated else [self.oracle.maximise(np.zeros(d), x)[1]]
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
            Acut, bcut = self._cut_rows(cuts, x)
            for s, k in enumerate(cuts):
                data[self._slot_index[s, :d]] = Acut[s]
                u[r + s] = -bcut[s]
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
            value, k = self._worst(x, c, cuts, Acut, bcut)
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
        tab, d = self.tab, self.d
        Hm = np.zeros((d + 1, d + 1))
        Hm[:d, :d] = tab.Hc
        base = np.hstack([tab.Ac, np.zeros((self.r, 1))])
        while True:
            Acut, bcut = self._cut_rows(cuts, x)
            A = np.vstack([base, np.hstack([Acut, -np.ones((len(cuts), 1))])])
            bu = np.concatenate([rhs, -bcut])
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
            value, k = self._worst(x, c, cuts, Acut, bcut)
            lb = nominal_cost(tab, x, c) + tau
            if value - lb <= self.cg_tol * max(1.0, abs(value)) or k in cuts:
                sol.feasible, sol.c, sol.value, sol.lower_bound = True, c, value, lb
                sol.cuts, sol.status = len(cuts), "optimal"
                self.active = list(cuts)
                return sol
            cuts = cuts + [k]

    def _cut_rows(self, cuts: list, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The epigraph rows ``a_k`` and offsets ``b_k(x)`` of the cuts (enumerated: table rows)."""
        if self.enumerated:
            return self.tab.VGc[cuts], self._b[cuts]
        rows = [self.oracle.row(k) for k in cuts]
        return (np.array([rw.a for rw in rows]).reshape(len(cuts), self.d),
                np.array([rw.gx @ x + rw.q for rw in rows]))

    def _worst(self, x: np.ndarray, c: np.ndarray, cuts: list, Acut: np.ndarray,
               bcut: np.ndarray) -> tuple[float, object]:
        """The worst case (exact, or the bound) of decision c and its sequence key."""
        if self.enumerated:
            return worst_case_cost(self.tab, x, c)
        warm = cuts[int(np.argmax(Acut @ c + bcut))] if cuts else None
        val, k = self.oracle.maximise(c, x, warm)
        return nominal_cost(self.tab, x, c) + val, k

    def _linear_rows_feasible(self, rhs: np.ndarray) -> bool:
        res = linprog(np.zeros(self.d), A_ub=self.tab.Ac, b_ub=rhs,
                      bounds=[(None, None)] * self.d, method="highs")
        return res.status == 0


def solve_all_rows_cvxpy(tab: HorizonTables, x: np.ndarray, worst_case: bool = True) -> HorizonSolution:
    """Reference: P_N^H(x) through cvxpy + Clarabel with every vertex row at once.

    Slow (rebuilds the problem, tens of milliseconds): for the tests' exactness checks and the
    benchmark (``network/bench/minmax.py``), never in the loop.
    """
    import cvxpy as cp  # lazily: about 1 s to import, for the reference route only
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
