"""Self-triggered min-max MPC for a user's nonlinear model x+ = f(x, u, w, v) (ours).

SPEC (chapter 3, nonlinear case): parameterise ``kappa_j(x) = K x + c_j`` around the
linearisation and handle the max by the vertices of D where f is affine in d, by sampling
otherwise. What this module does **(reconstructed / ours)**, for any model of
:mod:`controller.nonlinear_model` (the built-in Chen–Allgöwer example is one such file):

Policy
    As in the linear case: ``u_j = c_j`` (shared by every scenario: nothing is measured before
    t_k + H) for j < H, ``u_j = K x_j + c_j`` afterwards (K: LQR of the linearisation at the
    origin with the nominal parameters). ``c`` has N·m entries.
Max over the uncertainty: a scenario set
    The scenarios are the nominal one (nominal parameters, v = 0) and every vertex of the box
    D = W x V (each parameter and each disturbance at an end of its interval; a zero-width
    interval counts once), each held constant over the horizon: 1 + 2^(p+q) scenarios.
    What this covers: where f is affine in (w, v) for fixed (x, u), a one-step prediction's
    extremes are at those vertices, and so are those of any constraint linear in x+; where f
    is monotone in a parameter on its interval (m in ``b/(m l^2)``), its one-step extremes are
    at the ends too. What it does not cover: over several steps the prediction is not affine
    in the sequence (w enters with x and u), so time-varying sequences are not in the set; and
    where f is not monotone in a parameter on its interval, the worst case may lie inside it.
    This is sampling, not the exact max; the back-off ``margin`` and the tests in closed loop
    under random and vertex draws cover what it misses.
Min: sequential QPs
    Gauss-Newton SQP on ``min tau s.t. J_s(c) <= tau, constraints of every scenario`` with DAQP
    (a dense active-set QP solver; exit flag checked), one L-infinity slack with a large
    penalty (so every linearised QP is feasible), a trust region and a merit line search. The
    derivatives are exact: sympy's Jacobians of f, compiled with it by numba
    (:mod:`controller.nonlinear_codegen`). The decision is accepted for an H only if every
    scenario satisfies every constraint (evaluated on the nonlinear model, not the
    linearisation); its value is the exact scenario max of the returned decision.
Terminal ingredients
    P, sigma from the chapter 3 LMI for the linearisation (times ``terminal_scale``). X_f = the
    maximal RPI set of x+ = A_K x + w~ in {x in Omega : Kx in U}, where w~ covers the effect of
    v plus a *sampled* bound of the linearisation residual under the parameter vertices over
    the box Omega (:func:`terminal_design`; Omega chosen there unless ``options.omega`` is set).
Back-off
    State and input constraints are tightened by ``margin`` (a fraction of their bounds) to
    absorb what the scenarios miss.

What it guarantees: for the scenarios, the returned inputs satisfy every constraint over the
horizon and end in X_f, and H* follows the chapter 3 rule on their max. What it does not
guarantee: robust constraint satisfaction for time-varying parameters and disturbances (they
are not in the scenario set), recursive feasibility, or the ISpS bound; X_f's invariance rests
on a sampled residual bound. ``tests/test_nonlinear_minmax.py`` and ``tests/test_user_models.py``
check constraints in closed loop under random and extreme (vertex) uncertainty instead.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
import daqp

from controller.errors import DesignInputError
from controller.gains import check_stabilisable, lqr_gain, terminal_weight_lmi
from controller.invariant import InvariantSetError, maximal_rpi
from controller.minmax import choose_horizon
from controller.minmax_qp import HorizonSolution, MinMaxError
from controller.nonlinear_model import NonlinearModel
from controller.plan import TRIGGER_SCHEDULED, Decision, Plan
from controller.polytope import Polytope, SetError
from controller.protocols import SelfTriggeredBase, refuse_u_ahead
from controller.scenario import Scenario, check_x0_in_X
from controller.settings import NonlinearMinMaxOptions

OMEGA_FRACTIONS = (1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.125, 0.09, 0.0625, 0.045, 0.03, 0.02, 0.0125, 0.008)
"""Omega = fraction x the half-widths of X's bounding box: the candidates of :func:`terminal_design`."""
RESIDUAL_GRID_POINTS = 45_000
"""About this many grid points sample the linearisation residual over Omega (41^2 for n = 2)."""
RESIDUAL_MARGIN = 1.05
"""The sampled residual bound is the grid's largest residual times this."""


@dataclass(frozen=True)
class NonlinearDesign:
    """The offline design of :class:`NonlinearMinMaxMPC` (what the design cache keeps).

    Attributes
    ----------
    K : ndarray, shape (m, n)
        LQR gain of the linearisation.
    P : ndarray, shape (n, n)
        Terminal weight (the LMI's, times ``terminal_scale``).
    sigma : float
    Xf : Polytope
        Terminal set.
    residual_bound : ndarray, shape (n,)
        The sampled bound of the linearisation residual over Omega (per coordinate).
    disturbance_bound : ndarray, shape (n,)
        The largest effect of v on f over Omega (per coordinate).
    omega : ndarray, shape (n,)
        Half-widths of Omega.
    """

    K: np.ndarray
    P: np.ndarray
    sigma: float
    Xf: Polytope
    residual_bound: np.ndarray
    disturbance_bound: np.ndarray
    omega: np.ndarray


def _vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Every vertex of the box [lo, hi] (a zero-width side counts once), shape (2^k, len(lo))."""
    sides = [(a,) if a == b else (a, b) for a, b in zip(lo.tolist(), hi.tolist())]
    points = list(itertools.product(*sides))  # [()] for an empty box: one point in R^0
    return np.array(points, float).reshape(len(points), len(lo))


def bounding_half_widths(S: Polytope) -> np.ndarray:
    """min(h_S(e_i), h_S(-e_i)) per coordinate: the half-widths of the largest centred box in S's bounding box."""
    n = S.dim
    return np.minimum(np.asarray(S.support(np.eye(n)), float), np.asarray(S.support(-np.eye(n)), float))


def _grid(omega: np.ndarray) -> np.ndarray:
    n = len(omega)
    k = 41 if n <= 2 else max(5, int(round(RESIDUAL_GRID_POINTS ** (1.0 / n))) | 1)
    axes = [np.linspace(-w, w, k) for w in omega]
    return np.array(np.meshgrid(*axes, indexing="xy")).reshape(n, -1).T


def residual_bounds(kernel, model: NonlinearModel, K: np.ndarray, AK: np.ndarray,
                    omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sampled bounds, over the box Omega, of f's departure from x+ = A_K x (per coordinate).

    Parameters
    ----------
    kernel : module
        The model's compiled kernel (:func:`controller.nonlinear_codegen.load_kernel`).
    model : NonlinearModel
    K : ndarray, shape (m, n)
    AK : ndarray, shape (n, n)
        A + B K.
    omega : ndarray, shape (n,)
        Half-widths of Omega.

    Returns
    -------
    residual : ndarray, shape (n,)
        ``RESIDUAL_MARGIN`` x max |f(x, Kx, w, 0) - A_K x| over a grid of Omega and the
        vertices of the parameter box (the nominal parameters where there are none).
    disturbance : ndarray, shape (n,)
        max |f(x, Kx, w, v) - f(x, Kx, w, 0)| over the same points and the vertices of V.
    """
    G = _grid(omega)
    U = G @ K.T
    lo, hi = model.parameter_box
    Pv = _vertices(lo, hi) if len(lo) else np.zeros((1, 0))
    vlo, vhi = model.disturbance_box
    q = len(model.disturbances)
    Vv = _vertices(vlo[:q], vhi[:q])
    res, dv = np.zeros(model.n), np.zeros(model.n)
    out = np.empty_like(G)
    for p in Pv:
        Ps = np.ascontiguousarray(np.broadcast_to(p, (len(G), len(p))))
        kernel.step_points(G, U, Ps, np.zeros((len(G), q)), out)
        base = out.copy()
        res = np.maximum(res, np.abs(base - G @ AK.T).max(axis=0))
        for v in Vv:
            kernel.step_points(G, U, Ps, np.ascontiguousarray(np.broadcast_to(v, (len(G), q))), out)
            dv = np.maximum(dv, np.abs(out - base).max(axis=0))
    return RESIDUAL_MARGIN * res, dv


def _inner_box_scale(S: Polytope, half_widths: np.ndarray) -> float:
    """The largest a with a x Box(half_widths) inside S (closed form: a = min_i h_i / |H_i| half_widths)."""
    reach = np.abs(S.H) @ half_widths
    return float(np.min(S.h / np.maximum(reach, 1e-300)))


def terminal_design(kernel, model: NonlinearModel, A: np.ndarray, B: np.ndarray, K: np.ndarray,
                    X: Polytope, U: Polytope, omega) -> tuple[Polytope, np.ndarray, np.ndarray, np.ndarray]:
    """X_f: the maximal RPI set of x+ = A_K x + w~ in {x in Omega ∩ X : Kx in U}.

    w~ is the box of the disturbance's effect plus the sampled residual (:func:`residual_bounds`)
    over Omega. With ``omega`` None, Omega is chosen among :data:`OMEGA_FRACTIONS` times X's
    half-widths: the candidate whose X_f holds the largest scaled copy of X's box (a larger
    Omega admits more of X but has a larger residual; the residual shrinks quadratically, Omega
    linearly, so the best lies in between).

    Parameters
    ----------
    kernel : module
    model : NonlinearModel
    A, B, K : ndarray
    X, U : Polytope
    omega : float, sequence of float, or None
        Half-widths of Omega (one for all states, or one each), or None to choose.

    Returns
    -------
    Xf : Polytope
    residual : ndarray, shape (n,)
    disturbance : ndarray, shape (n,)
    omega : ndarray, shape (n,)

    Raises
    ------
    DesignInputError
        When no candidate Omega gives a nonempty X_f (one line naming the cause).
    """
    AK = A + B @ K
    xhw = bounding_half_widths(X)
    if omega is None:
        candidates = [f * xhw for f in OMEGA_FRACTIONS]
    else:
        candidates = [np.broadcast_to(np.asarray(omega, float), (model.n,)).copy()]
    best, best_scale, last_error, falling = None, 0.0, "", 0
    for om in candidates:
        res, dv = residual_bounds(kernel, model, K, AK, om)
        Wt = Polytope.box(-(dv + res), dv + res)
        Y = Polytope.box(-om, om).intersect(X).intersect(U.preimage(K))
        try:
            Xf = maximal_rpi(AK, Y, Wt)
            if Xf.is_empty():
                raise InvariantSetError("maximal RPI set is empty")
        except (InvariantSetError, SetError) as exc:
            last_error = str(exc)
            if best is not None:
                falling += 1
                if falling >= 2:
                    break
            continue
        scale = _inner_box_scale(Xf, xhw)
        if scale > best_scale:
            best, best_scale, falling = (Xf, res, dv, om), scale, 0
        elif best is not None:
            falling += 1
            if falling >= 2:
                break
    if best is None:
        where = (f"omega = {np.round(candidates[0], 6).tolist()}" if omega is not None
                 else f"any Omega from {OMEGA_FRACTIONS[0]:g} to {OMEGA_FRACTIONS[-1]:g} of X")
        raise DesignInputError(f"terminal set X_f is empty for {where}: the disturbances and the linearisation's "
                               f"residual are too large for X and U near the origin ({last_error})")
    return best


def nonlinear_design(scn: Scenario, kernel=None) -> NonlinearDesign:
    """The offline design of a nonlinear chapter-3 scenario (K, P, sigma, X_f).

    Parameters
    ----------
    scn : Scenario
        With a ``model``.
    kernel : module, optional
        The model's compiled kernel (loaded when not given).

    Returns
    -------
    NonlinearDesign

    Raises
    ------
    DesignInputError
        For an unstabilisable linearisation or an empty X_f.
    """
    from controller.nonlinear_codegen import load_kernel

    o = _options(scn)
    kernel = kernel or load_kernel(scn.model)
    check_stabilisable(scn.A, scn.B)
    K = lqr_gain(scn.A, scn.B, scn.Q, scn.R)
    P, sigma = terminal_weight_lmi(scn.A, scn.B, K, scn.Q, scn.R)
    Xf, res, dv, om = terminal_design(kernel, scn.model, scn.A, scn.B, K, scn.X, scn.U, o.omega)
    return NonlinearDesign(K=K, P=o.terminal_scale * P, sigma=float(sigma), Xf=Xf, residual_bound=res,
                           disturbance_bound=dv, omega=np.asarray(om, float))


def _options(scn: Scenario) -> NonlinearMinMaxOptions:
    if isinstance(scn.opts, NonlinearMinMaxOptions):
        return scn.opts
    return NonlinearMinMaxOptions.from_mapping(scn.options, scn.controller, scn.N, scn.is_periodic, scn.n)


class NonlinearMinMaxMPC(SelfTriggeredBase):
    """Scenario-based self-triggered min-max MPC for a nonlinear model (see module doc).

    Build it with :meth:`from_scenario`; the settings are those of
    :class:`~controller.settings.NonlinearMinMaxOptions` (checked there).

    Parameters
    ----------
    model : NonlinearModel
    design : NonlinearDesign
    X, U : Polytope
        State and input sets.
    Q, R : ndarray
    N : int
    beta : float
    horizons : tuple of int
        ``(1,)`` for the periodic baseline.
    h_rule : str
    margin : float
        Back-off of X and U as a fraction of their bounds.
    kernel : module
        The model's compiled kernel (:func:`controller.nonlinear_codegen.load_kernel`).
    max_sqp_iter : int
        SQP iterations per H and decision.
    """

    family = "ch3-nonlinear-minmax"
    x0: np.ndarray | None = None  # set by from_scenario (the design report's figure starts there)
    name = "nonlinear model"

    def __init__(self, model: NonlinearModel, design: NonlinearDesign, X: Polytope, U: Polytope, Q, R, N, *,
                 beta, horizons, h_rule, margin, kernel, max_sqp_iter=12) -> None:
        self.model, self.kernel = model, kernel
        self.n, self.m = model.n, model.m
        self.X, self.U = X, U
        self.Q, self.R, self.N, self.beta = np.asarray(Q, float), np.asarray(R, float), int(N), float(beta)
        self.horizons, self.h_rule, self.margin = tuple(horizons), h_rule, float(margin)
        self.max_sqp_iter = int(max_sqp_iter)
        self.sqp_rtol = 1e-6  # stop when a feasible iterate improves the merit by less (relative)
        self.trace: list | None = None  # set to [] to record (H, merit, step) per SQP iteration
        self.design = design
        self.K, self.P, self.sigma, self.Xf = design.K, design.P, design.sigma, design.Xf
        self.residual_bound = design.residual_bound
        self.u_hi = np.asarray(U.support(np.eye(self.m)), float)
        self.u_lo = -np.asarray(U.support(-np.eye(self.m)), float)
        # scenarios: nominal, then every vertex of the parameter box x the disturbance box
        lo, hi = model.parameter_box
        q = len(model.disturbances)
        vlo, vhi = model.disturbance_box
        Pv = _vertices(lo, hi) if len(lo) else np.zeros((1, 0))
        Vv = _vertices(vlo[:q], vhi[:q])
        rows, seen = [], set()
        for p, v in [(model.nominal_parameters, np.zeros(q))] + [(p, v) for p in Pv for v in Vv]:
            if (key := (tuple(p), tuple(v))) not in seen:  # a vertex that is the nominal point counts once
                seen.add(key)
                rows.append((p, v))
        self.scen_p = np.array([p for p, _ in rows], float).reshape(len(rows), len(lo))
        self.scen_v = np.array([v for _, v in rows], float).reshape(len(rows), q)
        self.Xt = Polytope(X.H, X.h * (1 - self.margin))
        self.Ut = Polytope(U.H, U.h * (1 - self.margin))
        self._warm: dict[int, np.ndarray] = {}
        self.last_solutions: list[HorizonSolution] = []
        # the kernel's compilation (or its load from numba's cache) belongs to the design, not to
        # the first decision's deadline: each compiled function is called once here, with the
        # argument types a decision uses
        J, gJ, Hgn, g, G, _, _ = self._evaluate(np.zeros(self.n), np.zeros(self.N * self.m), self.horizons[0])
        kernel.sqp_qp(J, gJ, Hgn, g, G, 1.0, 1e4, 1e-6)
        self.rollout(np.zeros(self.n), np.zeros(self.N * self.m), self.horizons[0], self.scen_p[:1], self.scen_v[:1])

    @classmethod
    def from_scenario(cls, scn: Scenario, design: NonlinearDesign | None = None) -> NonlinearMinMaxMPC:
        """From a nonlinear chapter 3 scenario (its :class:`~controller.settings.NonlinearMinMaxOptions`).

        Parameters
        ----------
        scn : Scenario
            With a ``model``.
        design : NonlinearDesign, optional
            The offline design (from the design cache); computed when not given.

        Returns
        -------
        NonlinearMinMaxMPC

        Raises
        ------
        ScenarioError
            When the scenario has no model or its options are not a nonlinear controller's.
        DesignInputError
            For an unstabilisable linearisation or an empty X_f.
        """
        from controller.nonlinear_codegen import load_kernel

        if scn.model is None:
            raise DesignInputError(f"controller '{scn.controller}' needs a [model] table")
        o = _options(scn)
        check_x0_in_X(scn)
        kernel = load_kernel(scn.model)
        design = design or nonlinear_design(scn, kernel)
        ctrl = cls(scn.model, design, scn.X, scn.U, scn.Q, scn.R, scn.N, beta=o.beta, horizons=o.horizons,
                   h_rule=o.h_rule, margin=o.margin, kernel=kernel)
        ctrl.x0, ctrl.name, ctrl.design_A, ctrl.design_B = np.asarray(scn.x0, float), scn.name, scn.A, scn.B
        return ctrl

    # -- prediction ------------------------------------------------------------------------
    def rollout(self, x: np.ndarray, c: np.ndarray, H, Ps: np.ndarray, Vs: np.ndarray):
        """Scenario predictions and their sensitivities to c (:func:`controller.nonlinear_kernel.rollout_rows`).

        Parameters
        ----------
        x : ndarray, shape (n,)
        c : ndarray, shape (N*m,) or (S, N*m)
            The offsets (step-major), shared or one row per scenario row.
        H : int or ndarray of int, shape (S,)
            Inputs before H are the offsets alone (shared or per row).
        Ps : ndarray, shape (S, p)
        Vs : ndarray, shape (S, q)

        Returns
        -------
        xs : ndarray, shape (S, N+1, n)
        us : ndarray, shape (S, N, m)
        dxs : ndarray, shape (S, N+1, n, N*m)
            d xs / d c.
        dus : ndarray, shape (S, N, m, N*m)
            d us / d c.
        """
        S, N, n, m = len(Ps), self.N, self.n, self.m
        xs, us = np.empty((S, N + 1, n)), np.empty((S, N, m))
        dxs, dus = np.empty((S, N + 1, n, N * m)), np.empty((S, N, m, N * m))
        self.kernel.rollout_rows(*self._rows(x, c, H, Ps, Vs), np.array(self.K, float), xs, us, dxs, dus)
        return xs, us, dxs, dus

    def _rows(self, x, c, H, Ps, Vs) -> tuple:
        """The kernel's row arguments: fresh writable C-ordered float64 (int64 for H), c and H
        broadcast to rows. Copies, so that one compiled version serves every call (numba types
        a read-only or a non-contiguous array apart, and would compile again in a decision)."""
        S = len(Ps)
        return (np.array(x, float), np.array(np.broadcast_to(np.asarray(c, float), (S, self.N * self.m))),
                np.array(np.broadcast_to(np.asarray(H, np.int64), (S,))), np.array(Ps, float).reshape(S, -1),
                np.array(Vs, float).reshape(S, -1))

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
        S0, K = len(self.scen_p), len(requests)
        Hs = np.array([H for _, H in requests], np.int64)
        C = np.repeat(np.array([c for c, _ in requests], float), S0, axis=0)
        J, gJ, Hgn, vals, rows, counts, jmax, gmax, xs, us, _, _ = self.kernel.evaluate_rows(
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
            cache[K] = (f(np.tile(self.scen_p, (K, 1))), f(np.tile(self.scen_v, (K, 1))), f(self.K), self.beta,
                        f(self.Q), f(self.R), f(self.P), f(self.Xt.H), f(self.Xt.h), f(self.Xf.H), f(self.Xf.h),
                        f(self.Ut.H), f(self.Ut.h), len(self.scen_p))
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
        N, rho, radius = self.N * self.m, 1e4, 1.0
        c = np.clip(c0.copy(), np.tile(self.u_lo, self.N), np.tile(self.u_hi, self.N))
        J, gJ, Hgn, g, G, _, _, jmax, gmax = yield c
        merit = jmax + rho * max(0.0, gmax)
        sol = HorizonSolution(H=H, feasible=False)
        qp = self.kernel.sqp_qp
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
        cold = np.tile(np.clip(self.K @ x, self.u_lo, self.u_hi), self.N)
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
            nxt = np.empty(self.n)
            self.kernel.model_f(x, u0, self.scen_p[0].copy(), self.scen_v[0].copy(), nxt)
            plan = Plan(t=t, inputs=u0[None, :], nominal=np.vstack([x, nxt]),
                        kind=TRIGGER_SCHEDULED, cost=0.0, status="fallback", iterations=iters,
                        note="no H feasible for the scenario set: saturated Kx for one step")
            return Decision(plan=plan, solve_time_s=elapsed, extra={"values": values, "H": 1})
        H = best.H
        # warm starts for the next instant: shift by H* and pad with zeros
        for s in sols:
            if s.feasible:
                self._warm[s.H] = np.concatenate([best.c[H * self.m:], np.zeros(H * self.m)])
        xs, us, _, _ = self.rollout(x, best.c, H, self.scen_p[:1], self.scen_v[:1])
        # the nominal scenario's whole sequence rides along (applied past H only under delay/loss)
        plan = Plan(t=t, inputs=us[0].copy(), nominal=xs[0].copy(), sample_after=H,
                    kind=TRIGGER_SCHEDULED, cost=float(best.value), status="optimal", iterations=iters,
                    note=f"H*={H} rule={self.h_rule} beta={self.beta:g} (scenario max, {len(self.scen_p)} scenarios)")
        return Decision(plan=plan, solve_time_s=elapsed, extra={"values": values, "H": H})
