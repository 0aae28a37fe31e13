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

from controller.chen_allgower import chen_allgower_step, linearisation
from controller.gains import lqr_gain, terminal_weight_lmi
from controller.invariant import maximal_rpi
from controller.minmax import choose_horizon
from controller.minmax_qp import HorizonSolution, MinMaxError
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope
from controller.protocols import SelfTriggeredBase, refuse_u_ahead
from controller.scenario import Scenario
from controller.settings import NonlinearMinMaxOptions


def _kernel():
    """:mod:`controller.nonlinear_kernel`, imported on first use: numba's import costs about
    0.7 s, which only a process that runs this controller should pay."""
    from controller import nonlinear_kernel

    return nonlinear_kernel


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
        # numba's import and the kernel's compilation (or its load from numba's cache: 0.8 s, a
        # first compilation 7 s) belong to the design, not to the first decision's deadline:
        # each compiled function is called once here, with the argument types a decision uses
        J, gJ, Hgn, g, G, _, _ = self._evaluate(np.zeros(2), np.zeros(self.N), self.horizons[0])
        _kernel().sqp_qp(J, gJ, Hgn, g, G, 1.0, 1e4, 1e-6)
        self.rollout(np.zeros(2), np.zeros(self.N), self.horizons[0], self.scen_mu[:1], self.scen_v[:1])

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
    def rollout(self, x: np.ndarray, c: np.ndarray, H, mu: np.ndarray, v: np.ndarray):
        """Scenario predictions and their sensitivities to c.

        The Euler step and its Jacobians (:mod:`controller.chen_allgower`) written out for the two
        states, row by row, compiled (:func:`controller.nonlinear_kernel.rollout_rows`).

        Parameters
        ----------
        x : ndarray, shape (2,)
        c : ndarray, shape (N,) or (S, N)
            The offsets, shared or one row per scenario row.
        H : int or ndarray of int, shape (S,)
            Inputs before H are the offsets alone (shared or per row).
        mu : ndarray, shape (S,)
        v : ndarray, shape (S, 2)

        Returns
        -------
        xs : ndarray, shape (S, N+1, 2)
        us : ndarray, shape (S, N)
        dxs : ndarray, shape (S, N+1, 2, N)
            d xs / d c.
        dus : ndarray, shape (S, N, N)
            d us / d c.
        """
        S, N = len(mu), self.N
        xs, us = np.empty((S, N + 1, 2)), np.empty((S, N))
        dxs, dus = np.empty((S, N + 1, 2, N)), np.empty((S, N, N))
        _kernel().rollout_rows(*self._rows(x, c, H, mu, v), float(self.K[0, 0]), float(self.K[0, 1]), self.T,
                     xs, us, dxs, dus)
        return xs, us, dxs, dus

    def _rows(self, x, c, H, mu, v) -> tuple:
        """The kernel's row arguments: fresh writable C-ordered float64 (int64 for H), c and H
        broadcast to rows. Copies, so that one compiled version serves every call (numba types
        a read-only or a non-contiguous array apart, and would compile again in a decision)."""
        S = len(mu)
        return (np.array(x, float), np.array(np.broadcast_to(np.asarray(c, float), (S, self.N))),
                np.array(np.broadcast_to(np.asarray(H, np.int64), (S,))), np.array(mu, float), np.array(v, float))

    def _evaluate(self, x, c, H):
        """Scenario costs, cost gradients, GN Hessian (nominal), constraint rows and Jacobians."""
        return self._evaluate_many(x, [(c, H)])[0]

    def _evaluate_many(self, x, requests):
        """:meth:`_evaluate` of several ``(c, H)`` at once: one compiled pass over all their scenarios.

        Constraint rows, per request, in the order: the tightened X at steps 1..N-1, X_f at
        step N (each by step, scenario, facet), then U by step (one scenario for the shared
        inputs before H). The arithmetic is :func:`controller.nonlinear_kernel.evaluate_rows`.
        """
        return [p[:7] for p in self._evaluate_points(x, requests)]

    def _evaluate_points(self, x, requests):
        """:meth:`_evaluate_many`'s tuples, each followed by its largest cost and constraint value."""
        S0, K = len(self.scen_mu), len(requests)
        Hs = np.array([H for _, H in requests], np.int64)
        C = np.repeat(np.array([c for c, _ in requests], float), S0, axis=0)
        J, gJ, Hgn, vals, rows, counts, jmax, gmax, xs, us, _, _ = _kernel().evaluate_rows(
            np.array(x, float), C, np.repeat(Hs, S0), *self._kernel_args(K))
        out = []
        for i in range(K):
            sl, m = slice(i * S0, (i + 1) * S0), counts[i]
            out.append((J[sl], gJ[sl], Hgn[i], vals[i, :m], rows[i, :m], xs[sl], us[sl], float(jmax[i]),
                        float(gmax[i])))
        return out

    def _kernel_args(self, K: int) -> tuple:
        """The kernel's scenario rows for K requests and its fixed arguments, contiguous float64,
        built once per K."""
        cache = self.__dict__.setdefault("_kernel_cache", {})
        if K not in cache:
            f = lambda a: np.array(a, float)  # noqa: E731  (fresh: writable, C-ordered)
            cache[K] = (f(np.tile(self.scen_mu, K)), f(np.tile(self.scen_v, (K, 1))),
                        float(self.K[0, 0]), float(self.K[0, 1]), self.T, self.beta, f(self.Q), float(self.R[0, 0]),
                        f(self.P), f(self.Xt.H), f(self.Xt.h), f(self.Xf.H), f(self.Xf.h), f(self.Ut.H[:, 0]),
                        f(self.Ut.h), len(self.scen_mu))
        return cache[K]

    def solve_horizon(self, x: np.ndarray, H: int, c0: np.ndarray) -> HorizonSolution:
        """Gauss-Newton SQP for one H (module docstring); feasible iff every scenario is."""
        return self._solve_horizons(x, {H: c0})[H]

    def _solve_horizons(self, x: np.ndarray, starts: dict[int, np.ndarray]) -> dict[int, HorizonSolution]:
        """The SQP of every H in ``starts`` (H -> first guess), in lockstep.

        Each H runs its own iterations (:meth:`_sqp`); what they ask to evaluate at the same
        time is evaluated in one compiled pass (:meth:`_evaluate_points`), which costs little
        more than one.
        """
        runs = {H: self._sqp(x, H, c0) for H, c0 in starts.items()}
        asked = {H: next(g) for H, g in runs.items()}
        sols: dict[int, HorizonSolution] = {}
        while asked:
            got = self._evaluate_points(x, [(c, H) for H, c in asked.items()])
            for (H, _), result in zip(list(asked.items()), got):
                try:
                    asked[H] = runs[H].send(result)
                except StopIteration as done:
                    sols[H] = done.value
                    del asked[H]
        return sols

    def _sqp(self, x: np.ndarray, H: int, c0: np.ndarray):
        """The SQP of one H as a generator: it yields each c to evaluate and is sent the result."""
        N, rho, radius = self.N, 1e4, 1.0
        c = np.clip(c0.copy(), self.u_lo, self.u_hi)
        J, gJ, Hgn, g, G, _, _, jmax, gmax = yield c
        merit = jmax + rho * max(0.0, gmax)
        sol = HorizonSolution(H=H, feasible=False)
        qp = _kernel().sqp_qp
        for _ in range(self.max_sqp_iter):
            # Dense active-set QP (DAQP), without the rows that cannot bind in the trust region
            # (:func:`controller.nonlinear_kernel.sqp_qp`): small and dense, with a singular
            # Hessian in (tau, slack), so DAQP's automatic proximal regularisation is on.
            xq, _, flag, info = daqp.solve(*qp(J, gJ, Hgn, g, G, radius, rho, 1e-6), eps_prox=-1.0, iter_limit=2000)
            sol.qp_solves += 1
            sol.iterations += int(info["iterations"]) if isinstance(info, dict) and "iterations" in info else 0
            if flag != 1:
                sol.status = f"daqp exit {flag}"
                break
            dc = np.asarray(xq)[:N]
            dc_max = float(np.abs(dc).max())  # |step dc| = step |dc|: step is a power of 2
            step, accepted = 1.0, False
            for _ls in range(6):
                cn = c + step * dc
                Jn, gJn, Hn, gn, Gn, _, _, jn, gnm = yield cn
                mn = jn + rho * max(0.0, gnm)
                if mn <= merit - 1e-10 * max(1.0, abs(merit)) or step * dc_max < 1e-9:
                    accepted = True
                    break
                step *= 0.5
            if not accepted:
                radius *= 0.25
                if radius < 1e-6:
                    break
                continue
            gain = merit - mn
            c, J, gJ, Hgn, g, G, jmax, gmax, merit = cn, Jn, gJn, Hn, gn, Gn, jn, gnm, mn
            if self.trace is not None:
                self.trace.append((H, merit, step * dc_max))
            if step * dc_max < 1e-6 or (gmax <= 0 and gain <= self.sqp_rtol * max(1.0, abs(merit))):
                break
        if gmax <= 1e-9:
            sol.feasible, sol.c, sol.value, sol.lower_bound = True, c, jmax, jmax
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
        cold = np.array([float(np.clip(self.K @ x, self.u_lo, self.u_hi)[0])] * self.N)
        by_h = self._solve_horizons(x, {H: self._warm.get(H, cold) for H in self.horizons})
        sols = [by_h[H] for H in self.horizons]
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
