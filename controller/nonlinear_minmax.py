"""Self-triggered min-max MPC for the Euler-discretised Chen–Allgöwer system (ours).

SPEC (chapter 3, nonlinear case): parameterise ``kappa_j(x) = K x + c_j`` around the
linearisation and handle the max by the vertices of D where f is affine in d, by sampling
otherwise. What this module does **(reconstructed / ours)**:

Policy
    As in the linear case: ``u_j = c_j`` (shared by every scenario: nothing is measured before
    t_k + H) for j < H, ``u_j = K x_j + c_j`` afterwards (K: LQR of the linearisation at the
    origin with mu = mu_nominal). ``c`` has N entries.
Max over the uncertainty: a scenario set, i.e. sampling
    The one-step map is affine in d = (mu, v), so for one step its extremes are at the 2 x 4
    vertices of D. Over a horizon the prediction is *not* affine in the sequence (mu enters
    bilinearly with u and x), and 8^N = 32768 vertex sequences are too many online, so the max
    is taken over 9 scenarios: the nominal one and the 8 vertices of D held constant over the
    horizon. This is sampling, not the exact max.
Min: sequential QPs
    Gauss-Newton SQP on ``min tau s.t. J_s(c) <= tau, constraints of every scenario`` with DAQP
    (a dense active-set QP solver; exit flag checked), one L-infinity slack with a large penalty (so every linearised QP is
    feasible), a trust region and a merit line search. The decision is accepted for an H only
    if every scenario satisfies every constraint (evaluated on the nonlinear model, not the
    linearisation); its value is the exact scenario max of the returned decision.
Terminal ingredients
    P, sigma from the chapter 3 LMI for the linearisation (times ``terminal_scale``). X_f = the
    maximal RPI set of x+ = A_K x + w~ in {x in Omega : Kx in U}, where w~ covers V plus a
    *sampled* bound of the linearisation residual and of the mu uncertainty over the box Omega.
Back-off
    State and input constraints are tightened by ``margin`` (a fraction of their bounds) to
    absorb what the 9 scenarios miss.

What it guarantees: for the 9 scenarios, the returned inputs satisfy every constraint over the
horizon and end in X_f, and H* follows the chapter 3 rule on their max. What it does not
guarantee: robust constraint satisfaction for time-varying mu and v (they are not in the
scenario set), recursive feasibility, or the ISpS bound; X_f's invariance rests on a sampled
residual bound. ``tests/test_nonlinear_minmax.py`` checks constraints in closed loop under
random and extreme (vertex) uncertainty instead.
"""

from __future__ import annotations

import time

import numpy as np
import daqp

from controller.chen_allgower import chen_allgower_jacobians, chen_allgower_step, linearisation
from controller.gains import lqr_gain, terminal_weight_lmi
from controller.invariant import maximal_rpi
from controller.minmax import choose_horizon
from controller.minmax_qp import HorizonSolution, MinMaxError
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope
from controller.protocols import SelfTriggeredBase, refuse_u_ahead
from controller.scenario import Scenario
from controller.settings import NonlinearMinMaxOptions


class NonlinearMinMaxMPC(SelfTriggeredBase):
    """Scenario-based self-triggered min-max MPC for the Chen–Allgöwer system (see module doc).

    The settings have no defaults here: they are those of
    :class:`~controller.settings.NonlinearMinMaxOptions` (checked there), passed by
    :meth:`from_scenario`.

    Parameters
    ----------
    T : float
        Euler step of the model.
    mu_lo, mu_hi, mu_nominal : float
        Interval of mu and its nominal value (the linearisation's).
    V, X, U : Polytope
        Additive disturbance, state and input sets.
    Q, R : ndarray
    N : int
    beta : float
    horizons : tuple of int
        ``(1,)`` for the periodic baseline.
    h_rule : str
    margin : float
        Back-off of X and U as a fraction of their bounds.
    omega : float
        Half-width of the box Omega in which X_f is computed.
    terminal_scale : float
        Factor on the LMI's P (>= 1 adds margin for the nonlinearity).
    max_sqp_iter : int
        SQP iterations per H and decision.
    """

    family = "ch3-nonlinear-minmax"

    def __init__(self, T, mu_lo, mu_hi, mu_nominal, V, X, U, Q, R, N, *, beta, horizons, h_rule, margin,
                 omega, terminal_scale, max_sqp_iter=12) -> None:
        self.T, self.mu_lo, self.mu_hi, self.mu0 = float(T), float(mu_lo), float(mu_hi), float(mu_nominal)
        self.V, self.X, self.U = V, X, U
        self.Q, self.R, self.N, self.beta = np.asarray(Q, float), np.asarray(R, float), int(N), float(beta)
        self.horizons, self.h_rule, self.margin = tuple(horizons), h_rule, float(margin)
        self.max_sqp_iter = int(max_sqp_iter)
        self.sqp_rtol = 1e-6  # stop when a feasible iterate improves the merit by less (relative)
        self.trace: list | None = None  # set to [] to record (H, merit, step) per SQP iteration
        self.A, self.B = linearisation(self.T, self.mu0)
        self.K = lqr_gain(self.A, self.B, self.Q, self.R)
        P, self.sigma = terminal_weight_lmi(self.A, self.B, self.K, self.Q, self.R)
        self.P = terminal_scale * P
        self.Xf, self.residual_bound = self._terminal_set(omega)
        self.u_hi = float(U.support(np.ones(1)))
        self.u_lo = -float(U.support(-np.ones(1)))
        # scenarios: nominal plus the vertices of D = [mu_lo, mu_hi] x V held constant
        Vv = V.vertices()
        mus = [self.mu0] + [mu for mu in (self.mu_lo, self.mu_hi) for _ in Vv]
        vs = [np.zeros(2)] + [v for _ in (0, 1) for v in Vv]
        self.scen_mu = np.array(mus)
        self.scen_v = np.array(vs)
        self.Xt = Polytope(X.H, X.h * (1 - self.margin))
        self.Ut = Polytope(U.H, U.h * (1 - self.margin))
        self._warm: dict[int, np.ndarray] = {}
        self.last_solutions: list[HorizonSolution] = []

    @classmethod
    def from_scenario(cls, scn: Scenario) -> NonlinearMinMaxMPC:
        """From a nonlinear chapter 3 scenario (its :class:`~controller.settings.NonlinearMinMaxOptions`).

        Parameters
        ----------
        scn : Scenario

        Returns
        -------
        NonlinearMinMaxMPC

        Raises
        ------
        ScenarioError
            When the scenario's options are not those of a nonlinear chapter 3 controller.
        """
        o = scn.opts if isinstance(scn.opts, NonlinearMinMaxOptions) else NonlinearMinMaxOptions.from_mapping(
            scn.options, scn.controller, scn.N, scn.is_periodic)
        m = o.model
        return cls(m.T, m.mu_lo, m.mu_hi, m.mu_nominal, scn.W, scn.X, scn.U, scn.Q, scn.R, scn.N,
                   beta=o.beta, horizons=o.horizons, h_rule=o.h_rule, margin=o.margin, omega=o.omega,
                   terminal_scale=o.terminal_scale)

    # -- terminal set --------------------------------------------------------------------
    def _terminal_set(self, omega: float) -> tuple[Polytope, np.ndarray]:
        AK = self.A + self.B @ self.K
        g = np.linspace(-omega, omega, 41)
        G = np.array(np.meshgrid(g, g)).reshape(2, -1).T
        res = np.zeros(2)
        for mu in (self.mu_lo, self.mu_hi):
            u = (G @ self.K.T)[:, 0]
            r = chen_allgower_step(G, u, np.full(len(G), mu), self.T) - G @ AK.T
            res = np.maximum(res, np.abs(r).max(axis=0))
        res = 1.05 * res  # sampled bound: 5 % over the largest residual on the grid
        vb = np.asarray(self.V.support(np.eye(2)), float)
        Wt = Polytope.box(-(vb + res), vb + res)
        Om = Polytope.box([-omega, -omega], [omega, omega]).intersect(self.X)
        Y = Om.intersect(self.U.preimage(self.K))
        return maximal_rpi(AK, Y, Wt), res

    # -- prediction ------------------------------------------------------------------------
    def rollout(self, x: np.ndarray, c: np.ndarray, H: int, mu: np.ndarray, v: np.ndarray):
        """Scenario predictions and their sensitivities to c.

        Returns xs (S, N+1, 2), us (S, N), dxs (S, N+1, 2, N), dus (S, N, N).
        """
        S, N, T = len(mu), self.N, self.T
        xs = np.zeros((S, N + 1, 2))
        us = np.zeros((S, N))
        dxs = np.zeros((S, N + 1, 2, N))
        dus = np.zeros((S, N, N))
        xs[:, 0] = x
        k = self.K[0]
        for j in range(N):
            if j < H:
                uj = np.full(S, c[j])
                du = np.zeros((S, N))
            else:
                uj = xs[:, j] @ k + c[j]
                du = np.einsum("i,sin->sn", k, dxs[:, j])
            du[:, j] += 1.0
            us[:, j] = uj
            dus[:, j] = du
            fx, fu = chen_allgower_jacobians(xs[:, j], uj, mu, T)
            xs[:, j + 1] = chen_allgower_step(xs[:, j], uj, mu, T) + v
            dxs[:, j + 1] = np.einsum("sab,sbn->san", fx, dxs[:, j]) + fu[:, :, None] * du[:, None, :]
        return xs, us, dxs, dus

    def _weights(self, H: int) -> np.ndarray:
        return np.array([1.0 / self.beta if j < H else 1.0 for j in range(self.N)])

    def _evaluate(self, x, c, H):
        """Scenario costs, cost gradients, GN Hessian (nominal), constraint rows and Jacobians."""
        xs, us, dxs, dus = self.rollout(x, c, H, self.scen_mu, self.scen_v)
        w = self._weights(H)
        Q, R, P = self.Q, self.R[0, 0], self.P
        J = (np.einsum("j,sji,ik,sjk->s", w, xs[:, :-1], Q, xs[:, :-1]) + R * (us ** 2) @ w
             + np.einsum("si,ik,sk->s", xs[:, -1], P, xs[:, -1]))
        gJ = (2 * np.einsum("j,sji,ik,sjkn->sn", w, xs[:, :-1], Q, dxs[:, :-1])
              + 2 * R * np.einsum("j,sj,sjn->sn", w, us, dus)
              + 2 * np.einsum("si,ik,skn->sn", xs[:, -1], P, dxs[:, -1]))
        d0, u0 = dxs[0], dus[0]
        Hgn = 2 * (np.einsum("j,jin,ik,jkm->nm", w, d0[:-1], Q, d0[:-1]) + R * np.einsum("j,jn,jm->nm", w, u0, u0)
                   + d0[-1].T @ P @ d0[-1])
        rows, vals = [], []
        for j in range(1, self.N):
            vals.append((xs[:, j] @ self.Xt.H.T - self.Xt.h).reshape(-1))
            rows.append(np.einsum("ri,sin->srn", self.Xt.H, dxs[:, j]).reshape(-1, self.N))
        vals.append((xs[:, -1] @ self.Xf.H.T - self.Xf.h).reshape(-1))
        rows.append(np.einsum("ri,sin->srn", self.Xf.H, dxs[:, -1]).reshape(-1, self.N))
        for j in range(self.N):
            sl = slice(0, 1) if j < H else slice(None)  # shared inputs: one scenario suffices
            vals.append((us[sl, j][:, None] @ self.Ut.H.T - self.Ut.h).reshape(-1))
            rows.append(np.einsum("r,sn->srn", self.Ut.H[:, 0], dus[sl, j]).reshape(-1, self.N))
        return J, gJ, Hgn, np.concatenate(vals), np.vstack(rows), xs, us

    def solve_horizon(self, x: np.ndarray, H: int, c0: np.ndarray) -> HorizonSolution:
        """Gauss-Newton SQP for one H (module docstring); feasible iff every scenario is."""
        N, rho, radius = self.N, 1e4, 1.0
        c = np.clip(c0.copy(), self.u_lo, self.u_hi)
        J, gJ, Hgn, g, G, _, _ = self._evaluate(x, c, H)
        merit = J.max() + rho * max(0.0, g.max())
        sol = HorizonSolution(H=H, feasible=False)
        for _ in range(self.max_sqp_iter):
            S, r = len(J), len(g)
            nz = N + 2  # (dc, tau, slack)
            Pm = np.zeros((nz, nz))
            Pm[:N, :N] = Hgn + 1e-6 * np.eye(N)
            q = np.zeros(nz)
            q[N], q[N + 1] = 1.0, rho
            A = np.zeros((S + r + N + 1, nz))
            A[:S, :N], A[:S, N] = gJ, -1.0                     # J_s + gJ_s dc <= tau
            A[S:S + r, :N], A[S:S + r, N + 1] = G, -1.0        # g + G dc <= slack
            A[S + r:S + r + N, :N] = np.eye(N)                 # trust region
            A[-1, N + 1] = 1.0                                 # slack >= 0
            lo = np.concatenate([np.full(S + r, -np.inf), np.full(N, -radius), [0.0]])
            hi = np.concatenate([-J, -g, np.full(N, radius), [np.inf]])
            # Dense active-set QP (DAQP): small and dense, with a singular Hessian in
            # (tau, slack), so DAQP's automatic proximal regularisation is on.
            hi, lo = np.minimum(hi, 1e30), np.maximum(lo, -1e30)
            xq, _, flag, info = daqp.solve(np.ascontiguousarray(Pm), q, np.ascontiguousarray(A), hi, lo,
                                           np.zeros(len(hi), dtype=np.int32), eps_prox=-1.0,
                                           iter_limit=2000)
            sol.qp_solves += 1
            sol.iterations += int(info["iterations"]) if isinstance(info, dict) and "iterations" in info else 0
            if flag != 1:
                sol.status = f"daqp exit {flag}"
                break
            dc = np.asarray(xq)[:N]
            step, accepted = 1.0, False
            for _ls in range(6):
                cn = c + step * dc
                Jn, gJn, Hn, gn, Gn, _, _ = self._evaluate(x, cn, H)
                mn = Jn.max() + rho * max(0.0, gn.max())
                if mn <= merit - 1e-10 * max(1.0, abs(merit)) or np.abs(step * dc).max() < 1e-9:
                    accepted = True
                    break
                step *= 0.5
            if not accepted:
                radius *= 0.25
                if radius < 1e-6:
                    break
                continue
            gain = merit - mn
            c, J, gJ, Hgn, g, G, merit = cn, Jn, gJn, Hn, gn, Gn, mn
            if self.trace is not None:
                self.trace.append((H, merit, float(np.abs(step * dc).max())))
            if np.abs(step * dc).max() < 1e-6 or (g.max() <= 0 and gain <= self.sqp_rtol * max(1.0, abs(merit))):
                break
        if g.max() <= 1e-9:
            sol.feasible, sol.c, sol.value, sol.lower_bound = True, c, float(J.max()), float(J.max())
            sol.status = "optimal"
        elif not sol.status:
            sol.status = "infeasible"
        return sol

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        """Solve at sampling instant t over the scenario set; the plan's horizon is H*.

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
        t0 = time.perf_counter()
        sols = []
        for H in self.horizons:
            c0 = self._warm.get(H)
            if c0 is None:
                c0 = np.array([float(np.clip(self.K @ x, self.u_lo, self.u_hi)[0])] * self.N)
            s = self.solve_horizon(x, H, c0)
            sols.append(s)
        self.last_solutions = sols
        try:
            best = choose_horizon(sols, self.h_rule, 1e-9)
        except MinMaxError:
            best = None
        elapsed = time.perf_counter() - t0
        iters = sum(s.iterations for s in sols)
        values = {s.H: (s.value if s.feasible else None) for s in sols}
        if best is None:
            u0 = np.clip(self.K @ x, self.u_lo, self.u_hi)
            plan = Plan(t=t, inputs=u0[None, :], nominal=np.vstack([x, chen_allgower_step(x, u0, self.mu0, self.T)]),
                        kind=TRIGGER_SCHEDULED, cost=0.0, status="fallback", iterations=iters,
                        note="no H feasible for the scenario set: saturated Kx for one step")
            return Decision(plan=plan, solve_time_s=elapsed, extra={"values": values, "H": 1})
        H = best.H
        # warm starts for the next instant: shift by H* and pad with zeros
        for s in sols:
            if s.feasible:
                self._warm[s.H] = np.concatenate([best.c[H:], np.zeros(H)])
        xs, us, _, _ = self.rollout(x, best.c, H, self.scen_mu[:1], self.scen_v[:1])
        # the nominal scenario's whole sequence rides along (applied past H only under delay/loss)
        plan = Plan(t=t, inputs=us[0].reshape(self.N, 1).copy(), nominal=xs[0].copy(), sample_after=H,
                    kind=TRIGGER_SCHEDULED, cost=float(best.value), status="optimal", iterations=iters,
                    note=f"H*={H} rule={self.h_rule} beta={self.beta:g} (scenario max, 9 scenarios)")
        return Decision(plan=plan, solve_time_s=elapsed, extra={"values": values, "H": H})
