"""Self-triggered min-max MPC, linear case (thesis chapter 3, section 3.5).

System (3.4) specialised to x+ = A x + B u + v, v in V (a polytope, the box W of the chapter 2
example, or a zonotope: E W, or a W without interior). At a sampling instant t_k the controller solves, for every H in {1..N}, the min-max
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

The worst-case QP behind each P_N^H is :mod:`controller.minmax_qp`; its cut oracle (the
vertex sequences tabulated when few, branch and bound above, or the ``"bound"`` route's
upper bound) is :mod:`controller.minmax_worst`. The size of the exact route is estimated
before any table is built and refused over ``options.max_vertex_sequences``.

Terminal ingredients **(reconstructed)**: P and sigma from the chapter 3 terminal LMI for a given
K (:func:`controller.gains.terminal_weight_lmi`), i.e. ``F(A_K x + v) - F(x) <= -L(x, Kx) +
sigma |v|^2``; X_f = maximal RPI set of x+ = A_K x + v inside ``{x in X : K x in U}``.
"""

from __future__ import annotations

import time

import numpy as np

from controller.gains import joint_terminal_design, lqr_gain, terminal_weight_lmi
from controller.invariant import maximal_rpi
from controller.minmax_qp import EpigraphQP, HorizonSolution, MinMaxError, horizon_tables, vertex_sequences
from controller.minmax_worst import (BoundWorstCase, BranchBoundWorstCase, check_bound_size, check_size,
                                     count_vertex_sequences)
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope, Zonotope, box_as_zonotope, linprog
from controller.errors import ScenarioError, SetError
from controller.protocols import SelfTriggeredBase, refuse_u_ahead
from controller.scenario import Scenario, check_x0_in_X
from controller.settings import H_RULES, MinMaxOptions, MinMaxSettings


def terminal_set(A: np.ndarray, B: np.ndarray, K: np.ndarray, X: Polytope, U: Polytope,
                 V: Polytope | Zonotope) -> Polytope:
    """X_f: the maximal RPI set of x+ = (A + BK) x + v in {x in X : Kx in U} **(reconstructed)**.

    SPEC: an ellipsoidal sublevel set of x'Px is not RPI under persistent v, so the terminal set
    is this polytope (its facets are sent to the QP as linear constraints).
    """
    Y = X.intersect(U.preimage(K))
    try:
        return maximal_rpi(A + B @ K, Y, V)
    except SetError as exc:
        n = A.shape[0]
        half = np.asarray(V.support(np.eye(n)), float)
        raise SetError(f"X_f (the maximal RPI set of A + BK in {{x in X : Kx in U}}): {exc}; "
                       f"the disturbance's half-widths are {np.round(half, 6).tolist()}") from None


def disturbance_set(scn: Scenario) -> Polytope | Zonotope:
    """The additive disturbance set V in R^n of a scenario: W, or E W when the scenario has E.

    E W with W a box is the zonotope with generators ``E diag(half-widths)`` (flat when E has
    fewer columns than rows); a zonotope W is mapped as it is. W is taken as it is when the
    scenario has no ``E``, when E is the identity, or when W's dimension is not E's number of
    columns (W already in R^n).

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    Polytope or Zonotope

    Raises
    ------
    ScenarioError
        For an E with a W that is neither a box nor a zonotope.
    """
    W = scn.W
    E = getattr(scn, "E", None)  # the disturbance input matrix, when scenarios carry one
    if E is None or W.dim != np.shape(E)[1] or (np.shape(E)[0] == np.shape(E)[1] and np.allclose(E, np.eye(W.dim))):
        return W  # no E, or W already given in R^n
    Wz = W if isinstance(W, Zonotope) else box_as_zonotope(W)
    if Wz is None:
        raise ScenarioError("field 'E': chapter 3 maps W through E only for a box or zonotope W")
    return Wz.linear_map(np.asarray(E, float))


def check_stabilisable(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> None:
    """Refuse a pair (A, B) with an uncontrollable mode on or outside the unit circle (PBH test).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    tol : float
        Relative rank tolerance.

    Raises
    ------
    ScenarioError
        Naming the eigenvalue and the rank of [A - lambda I, B].
    """
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if abs(lam) < 1.0 - 1e-12:
            continue
        sv = np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)
        rank = int(np.sum(sv > tol * max(1.0, sv[0])))
        if rank < n:
            raise ScenarioError(f"fields 'A', 'B': the pair is not stabilisable: the mode at eigenvalue "
                                f"{complex(lam).real:.4g}{complex(lam).imag:+.4g}j is uncontrollable "
                                f"(rank [A - lambda I, B] = {rank} < n = {n})")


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


class SelfTriggeredMinMaxMPC(SelfTriggeredBase):
    """Self-triggered min-max MPC for x+ = Ax + Bu + v (chapter 3, linear case).

    Build with :meth:`from_scenario` or :meth:`from_data`. ``step(t, x)`` solves P_N^H(x) for
    every candidate H, picks H* and returns a scheduled plan with u*_0..u*_{H*-1} and the
    nominal states; the plant measures again at t + H*.

    Parameters
    ----------
    A, B : ndarray, shapes (n, n), (n, m)
    Q, R : ndarray
    X, U : Polytope
    V : Polytope or Zonotope
        Disturbance set in R^n (a zonotope may be flat: E W, or a W without interior).
    N : int
    K : ndarray, shape (m, n)
    P : ndarray, shape (n, n)
    sigma : float
    Xf : Polytope
    settings : MinMaxSettings
    """

    family = "ch3-minmax"
    x0_feasible_horizons: list[int] | None = None  # set by from_scenario (design-time check of x0)

    def __init__(self, A, B, Q, R, X, U, V, N, K, P, sigma, Xf, settings: MinMaxSettings) -> None:
        # beta, h_rule and the backend are checked by MinMaxSettings itself; H needs N
        if not all(1 <= H <= N for H in settings.horizons):
            raise MinMaxError(f"horizons must lie in 1..N={N}, got {settings.horizons}")
        self.A, self.B, self.Q, self.R = (np.asarray(M, float) for M in (A, B, Q, R))
        self.X, self.U, self.V, self.N = X, U, V, int(N)
        self.K, self.P, self.sigma, self.Xf = np.asarray(K, float), np.asarray(P, float), float(sigma), Xf
        self.settings = settings
        # The size of the exact worst case is estimated (and refused over the limit) before any
        # table is built: never a MemoryError (ours).
        exact = settings.worst_case and settings.worst_case_method == "exact"
        self.vertex_sequences = count_vertex_sequences(V, self.N)
        if exact:
            check_size(V, self.N, settings.max_vertex_sequences)
        elif settings.worst_case:
            check_bound_size(V, self.N, len(settings.horizons), settings.max_sdp_size)
        enumerate_rows = exact and self.vertex_sequences <= settings.enumerate_up_to
        self.worst_case_route = ("nominal cost" if not settings.worst_case else "bound (S-procedure)"
                                 if not exact else "enumerated" if enumerate_rows else "branch and bound")
        Vseq = vertex_sequences(V, N) if enumerate_rows else None
        self.tables = {H: horizon_tables(self.A, self.B, self.K, self.Q, self.R, self.P, X, U, Xf, V,
                                         self.N, H, settings.beta, Vseq, settings.worst_case)
                       for H in settings.horizons}
        oracle = (None if not settings.worst_case or enumerate_rows else
                  BranchBoundWorstCase if exact else BoundWorstCase)
        self.oracles = {H: oracle(tab, V) for H, tab in self.tables.items()} if oracle else {}
        self.qps = {H: EpigraphQP(tab, worst_case=settings.worst_case, backend=settings.qp_backend,
                                  oracle=self.oracles.get(H))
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
                  P=None, sigma=None) -> SelfTriggeredMinMaxMPC:
        """Design the terminal ingredients and build the controller.

        Parameters
        ----------
        A, B : ndarray, shapes (n, n), (n, m)
        Q, R : ndarray
        X, U : Polytope
            State and input sets.
        V : Polytope or Zonotope
            Disturbance set in R^n (vertex sequences of a zonotope are sign sequences over its
            generators).
        N : int
        K : ndarray of shape (m, n), ``"joint"`` or None
            None: the LQR gain; ``"joint"``: K and P from one LMI
            (:func:`controller.gains.joint_terminal_design`).
        settings : MinMaxSettings, optional
            Default :class:`~controller.settings.MinMaxSettings()`.
        P : ndarray, shape (n, n), optional
            Terminal weight (default: the LMI's for K).
        sigma : float, optional
            Its sigma (with ``P``).

        Returns
        -------
        SelfTriggeredMinMaxMPC

        Raises
        ------
        ScenarioError
            When (A, B) is not stabilisable (LQR or joint design), K does not stabilise, or the
            size of the exact worst case is over the limit.
        DesignError
            When the terminal LMI has no solution.
        """
        A, B = np.asarray(A, float), np.asarray(B, float)
        if K is None or isinstance(K, str):
            check_stabilisable(A, B)
        if isinstance(K, str) and K == "joint":
            K, P, sigma = joint_terminal_design(A, B, np.asarray(Q, float), np.asarray(R, float))
        K = lqr_gain(A, B, Q, R) if K is None else np.asarray(K, float)
        rho = float(np.max(np.abs(np.linalg.eigvals(A + B @ K))))
        if rho >= 1.0:
            raise ScenarioError(f"field 'options.K': the gain does not stabilise, spectral radius of "
                                f"A + BK = {rho:.4g} >= 1")
        if P is None:
            P, sigma = terminal_weight_lmi(A, B, K, Q, R)
        Xf = terminal_set(A, B, K, X, U, V)
        return cls(A, B, Q, R, X, U, V, N, K, P, sigma, Xf, settings or MinMaxSettings())

    @classmethod
    def from_scenario(cls, scn: Scenario) -> SelfTriggeredMinMaxMPC:
        """From a linear chapter 3 scenario (its :class:`~controller.settings.MinMaxOptions`).

        Parameters
        ----------
        scn : Scenario

        Returns
        -------
        SelfTriggeredMinMaxMPC

        Raises
        ------
        ScenarioError
            When the scenario's options are not those of a linear chapter 3 controller.
        """
        opts = scn.opts if isinstance(scn.opts, MinMaxOptions) else MinMaxOptions.from_mapping(
            scn.options, scn.controller, scn.N, scn.n, scn.m, scn.is_periodic)
        K = None if isinstance(opts.K, str) and opts.K == "lqr" else opts.K
        ctrl = cls.from_data(scn.A, scn.B, scn.Q, scn.R, scn.X, scn.U, disturbance_set(scn), scn.N, K,
                             opts.settings)
        x0 = np.asarray(scn.x0, float)
        check_x0_in_X(scn)
        ctrl.x0_feasible_horizons = ctrl.feasible_horizons(x0)
        if not ctrl.x0_feasible_horizons:
            # found at design time rather than as fallback steps in the run (issue 10, bad input)
            if not any(ctrl._some_state_feasible(H) for H in opts.settings.horizons):
                raise ScenarioError(f"field 'W': too large for X: the tightened constraints of P_N^H are empty "
                                    f"for every H in {list(opts.settings.horizons)} (disturbance half-widths "
                                    f"{np.round(np.asarray(ctrl.V.support(np.eye(scn.n)), float), 6).tolist()})")
            raise ScenarioError(f"field 'x0': {np.round(x0, 6).tolist()} is outside the feasible region: "
                                f"P_N^H is infeasible for every H in {list(opts.settings.horizons)}")
        return ctrl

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
        """The disturbance-free predicted states x_0..x_N of horizon ``H`` from ``x`` under the offsets ``c``."""
        tab = self.tables[H]
        n = self.A.shape[0]
        return (tab.Sx @ x + tab.Su @ c).reshape(self.N + 1, n)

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
    def feasible_horizons(self, x: np.ndarray) -> list[int]:
        """The candidate H whose P_N^H is feasible at ``x`` (one LP each; any n).

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        list of int
        """
        x = np.asarray(x, float)
        out = []
        for H in self.settings.horizons:
            tab = self.tables[H]
            res = linprog(np.zeros(tab.Ac.shape[1]), A_ub=tab.Ac, b_ub=tab.bc - tab.Ax @ x,
                          bounds=[(None, None)] * tab.Ac.shape[1], method="highs")
            if res.status == 0 and bool(np.all(self.X.contains(x, tol=1e-9))):
                out.append(int(H))
        return out

    def _some_state_feasible(self, H: int) -> bool:
        """Whether P_N^H is feasible at some x in X (one LP over (x, c))."""
        tab = self.tables[H]
        n, d = self.A.shape[0], tab.Ac.shape[1]
        A_ub = np.vstack([np.hstack([tab.Ax, tab.Ac]), np.hstack([self.X.H, np.zeros((len(self.X.h), d))])])
        res = linprog(np.zeros(n + d), A_ub=A_ub, b_ub=np.concatenate([tab.bc, self.X.h]),
                      bounds=[(None, None)] * (n + d), method="highs")
        return res.status == 0

    def feasible_set(self, H: int, directions: int = 180) -> Polytope | None:
        """Projection onto x of {(x, c) : P_N^H feasible}, 2-D, by support LPs (inner hull of
        the support points; exact up to the direction grid). None if empty.

        For n > 2 the region is not computed (its facets would need a projection in n
        dimensions); :meth:`feasible_horizons` answers membership of one state instead.

        Parameters
        ----------
        H : int
        directions : int
            Support directions on the circle.

        Returns
        -------
        Polytope or None

        Raises
        ------
        MinMaxError
            For n != 2, or when an LP fails.
        """
        tab = self.tables[H]
        n, d = self.A.shape[0], tab.Ac.shape[1]
        if n != 2:
            raise MinMaxError(f"feasible_set() computes 2-D regions; this system has n = {n} "
                              "(use feasible_horizons(x))")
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
