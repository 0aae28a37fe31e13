"""Chapter 2: dynamic event-triggered tube MPC by interpolation, and its periodic counterpart.

Offline (:func:`controller.interpolation_design.design`): the gains, the augmented system
(2.7)-(2.8), Z_f (2.9), P and sigma (2.11)/(2.46), the tube support tables (2.6) and the
directions of the trigger sets (2.17).

Online (:class:`InterpolationMPC`, this module): the QP (2.13) in the v interpolation weights
Lambda, assembled per state from a template built once per scenario (:class:`QPTemplate`) and
solved by DAQP, a dense dual active-set solver (exact up to round-off, no state between
solves); OSQP is selectable (``options.qp_solver = "osqp"``) for comparison. Then the plan:
an event plan carries λ* and the design's trigger tables (:mod:`controller.trigger_sets`),
from which the plant rebuilds its threshold sets.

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
  Hessian and the constraint matrix depend on x, so each solve assembles them anew (DAQP
  takes dense data; with OSQP the sparsity pattern is kept fixed and only values change).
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
from dataclasses import dataclass

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from controller.errors import DesignInputError
from controller.interpolation_design import Design
from controller.interpolation_design import design as _design
from controller.plan import TRIGGER_EVENT, TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import linprog
from controller.protocols import refuse_u_ahead
from controller.scenario import CH2_FAMILIES, Scenario, check_x0_in_X
from controller.trigger_sets import TriggerTables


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
        # the same terms laid out for a few whole-array products a state (numpy's per-call cost
        # dominates at these sizes): A_in = D x + ds with D[r, p] = dM[p, r]; b_in = (h - s0) - M0 x;
        # the quadratic forms x'P_pq x of all blocks at once
        self._D = np.ascontiguousarray(self.dM.transpose(1, 0, 2))  # (rows, v, n)
        self._hs = self.h - self.s0
        self._P4 = np.array(self.Pb)  # (v+1, v+1, n, n)
        self._G2 = 2 * self.Gamma

    @property
    def rows(self) -> int:
        """The number of inequality rows of (2.13)."""
        return self.h.size

    def at(self, x: np.ndarray) -> QPData:
        """The QP (2.13) at the state ``x``, shape (n,)."""
        Q = (self._P4 @ x) @ x  # Q[p, q] = x' P_pq x
        return QPData(H=2 * Q[1:, 1:] + self._G2, q=2 * Q[1:, 0], c=float(Q[0, 0]),
                      A_in=self._D @ x + self.ds, b_in=self._hs - self.M0 @ x)


def solve_qp_cvxpy(qp: QPData) -> tuple[str, np.ndarray | None, float | None]:
    """Reference solution of one (2.13) through cvxpy (Clarabel): status, Λ, value."""
    import cvxpy as cp  # lazily: about 1 s to import, for the reference route only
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
        if mode not in CH2_FAMILIES:
            raise ValueError(f"mode must be 'event' or 'periodic', got {mode!r}")
        self.design, self.mode = d, mode
        self.terminal_reading = d.terminal_reading
        v = d.v
        self._template = QPTemplate(d)
        # x*(j) = Σ_p w_p Φ_p^j x (j <= N) and u*(j) = Σ_p w_p K_p Φ_p^j x (j < N), w = (1 - Σλ, λ):
        # every Φ_p^j and K_p Φ_p^j stacked, so the plan is two products a state (:meth:`nominal`)
        pw = [[np.linalg.matrix_power(P, j) for j in range(d.N + 1)] for P in d.Phi_p]
        self._roll = np.array([np.vstack(pw[p] + [d.K[p] @ pw[p][j] for j in range(d.N)]) for p in range(v + 1)])
        self._nx = (d.N + 1) * d.n  # rows of the states in _roll, then the inputs
        rows = self._template.rows
        self._rows = rows
        # DAQP's bounds: Λ in [0, 1] (simple bounds first), A_in Λ <= b_in, 1'Λ <= 1; what does
        # not depend on x is written once, the x-rows into these buffers at each solve
        self._daqp_A = np.ones((rows + 1, v))
        self._daqp_bu = np.ones(v + rows + 1)
        self._daqp_bl = np.concatenate([np.zeros(v), np.full(rows + 1, -1e30)])
        self._daqp_sense = np.zeros(v + rows + 1, dtype=np.int32)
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
    def from_scenario(cls, scn: Scenario, design: Design | None = None) -> InterpolationMPC:
        """The controller of a chapter-2 scenario, refused when x(0) is not feasible.

        Parameters
        ----------
        scn : Scenario
        design : Design, optional
            The scenario's design when it is already at hand (a cache); computed here otherwise.

        Returns
        -------
        InterpolationMPC

        Raises
        ------
        DesignInputError
            When (2.13) is infeasible at x(0) (except under the ``literal`` reading, whose
            infeasibility at the thesis' x(0) is the documented finding: its runs start on
            the fallback).
        """
        ctrl = cls(_design(scn) if design is None else design, scn.controller)
        check_x0_in_X(scn)
        if ctrl.terminal_reading != "literal":
            status, lam, _, _ = ctrl.solve(scn.x0)
            if lam is None:
                x0 = ", ".join(f"{v:.4g}" for v in scn.x0)
                raise DesignInputError(f"field 'x0': [{x0}] is outside the feasible region of (2.13) "
                                       f"with N = {scn.N} (the QP at x(0) is {status})")
        return ctrl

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
        v, rows = self.design.v, self._rows
        A, bu = self._daqp_A, self._daqp_bu  # DAQP reads them and keeps nothing (not reentrant)
        A[:rows] = qp.A_in
        bu[v:v + rows] = qp.b_in
        lam, _, flag, info = daqp.solve(np.ascontiguousarray(qp.H), qp.q.copy(), A, bu, self._daqp_bl,
                                        self._daqp_sense.copy())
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

    def trigger_tables(self) -> TriggerTables | None:
        """The design's trigger tables (2.17), sent to the plant once; None for the periodic mode.

        Returns
        -------
        TriggerTables or None
        """
        return self.design.trigger if self.mode == "event" else None

    def trigger_halfspaces(self, lam: np.ndarray) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """(2.17) as half-spaces G_i e <= g_i on the deviation e, for i = 1..N-1 (facet route).

        Rows: ``N_i A e <= Σ_p λ_p h_{Φ_p F^p_i}(N_i)`` (x-block), then for each p >= 1 with
        λ_p > 0 the p-block rows ``N^p_i A e <= h_{Φ_p F^p_i}(N^p_i)``; a p with λ_p = 0 has a
        vacuous block (0 ∈ 0·T) and contributes no rows. Rebuilt from the trigger tables
        (:meth:`controller.trigger_sets.TriggerSets.halfspaces`), as the plant rebuilds them.

        Parameters
        ----------
        lam : ndarray, shape (v,)

        Returns
        -------
        tuple
            ``(G, g)``.
        """
        return self.design.trigger.sets_of(lam).halfspaces()

    def nominal(self, x: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal inputs u*(j), j < N, and states x*(j), j <= N, of (2.13c-e)."""
        d = self.design
        weights = np.empty(d.v + 1)
        weights[0] = 1.0 - lam.sum()
        weights[1:] = lam
        z = weights @ (self._roll @ x)
        return z[self._nx:].reshape(d.N, d.m), z[:self._nx].reshape(d.N + 1, d.n)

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
                # the sets travel as λ* alone: the plant rebuilds them from the trigger tables
                plan = Plan(t=t, inputs=us, nominal=xs, kind=TRIGGER_EVENT, trigger=d.trigger, lam=lam, cost=val,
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
