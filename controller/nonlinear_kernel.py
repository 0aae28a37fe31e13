"""The nonlinear chapter 3 decision's inner loop, compiled: scenario rollouts and their costs.

:class:`controller.nonlinear_minmax.NonlinearMinMaxMPC` evaluates, for each SQP iterate of
each H, the Euler-discretised Chen–Allgöwer model over 9 scenarios and 8 steps, with the
sensitivities of states, inputs, costs and constraint rows to the 8 offsets. In numpy that is
a few hundred calls on arrays of 45 x 8 per evaluation, about 0.9 ms of interpreter and
dispatch overhead for a few thousand flops (issue 11, item 5: the decision took 4.1-6.3 ms
median against a 2 ms target; the profile is in README, "Benchmarks"). Here the same
arithmetic runs as plain loops compiled by numba (``cache=True``: compiled once per machine
into ``__pycache__``, then loaded).

The formulas are those of the numpy code they replace; the tests check them against an
independent numpy route, the model's own step and Jacobians one scenario at a time
(``tests/test_nonlinear_minmax.py``). For row s with multiplier mu_s, offsets c_s and horizon
H_s,

    u_j = c_j (j < H_s),  u_j = K x_j + c_j (j >= H_s)
    x1+ = x1 + T (x2 + u (mu + (1 - mu) x1)) + v1
    x2+ = x2 + T (x1 + u (mu - 4 (1 - mu) x2)) + v2

with forward sensitivities to c, the weighted cost ``sum_j w_j (x_j'Q x_j + R u_j^2) +
x_N' P x_N`` (w_j = 1/beta before H, 1 after) and its gradient, the Gauss-Newton Hessian of the
first row of each request (the nominal scenario), and the constraint rows ``H x - h`` /
``H u - h`` with their Jacobians. No fast-math: the results are IEEE double arithmetic in the
order written, the same on every run and process. A NaN cost or constraint value makes its
request's maximum NaN (as numpy's ``max`` did), and a NaN row is never left out of the QP.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def rollout_rows(x, C, Hs, mu, v, k0, k1, T, xs, us, dxs, dus):  # pragma: no cover - compiled
    """Fill the scenario predictions and their sensitivities to the offsets, row by row.

    Parameters
    ----------
    x : ndarray, shape (2,)
        The measured state (every row starts there).
    C : ndarray, shape (S, N)
        Offsets of each row.
    Hs : ndarray of int64, shape (S,)
        Horizon of each row (inputs before it are the offsets alone).
    mu : ndarray, shape (S,)
    v : ndarray, shape (S, 2)
        Each row's parameter and additive disturbance, held over the horizon.
    k0, k1 : float
        The feedback gain K.
    T : float
        The Euler step.
    xs, us, dxs, dus : ndarray, shapes (S, N+1, 2), (S, N), (S, N+1, 2, N), (S, N, N)
        Outputs (overwritten).
    """
    S, N = C.shape
    for s in range(S):
        om = 1.0 - mu[s]
        om2 = -4.0 * om
        x1, x2 = x[0], x[1]
        xs[s, 0, 0], xs[s, 0, 1] = x1, x2
        for n in range(N):
            dxs[s, 0, 0, n] = 0.0
            dxs[s, 0, 1, n] = 0.0
        for j in range(N):
            if j < Hs[s]:
                u = C[s, j]
                for n in range(N):
                    dus[s, j, n] = 0.0
            else:
                u = k0 * x1 + k1 * x2 + C[s, j]
                for n in range(N):
                    dus[s, j, n] = k0 * dxs[s, j, 0, n] + k1 * dxs[s, j, 1, n]
            dus[s, j, j] += 1.0
            us[s, j] = u
            a = mu[s] + om * x1
            b = mu[s] + om2 * x2
            Tu = T * u
            f1, f2 = 1.0 + Tu * om, 1.0 + Tu * om2
            for n in range(N):
                d1, d2, du = dxs[s, j, 0, n], dxs[s, j, 1, n], dus[s, j, n]
                dxs[s, j + 1, 0, n] = f1 * d1 + T * d2 + T * a * du
                dxs[s, j + 1, 1, n] = f2 * d2 + T * d1 + T * b * du
            x1, x2 = x1 + T * (x2 + u * a) + v[s, 0], x2 + T * (x1 + u * b) + v[s, 1]
            xs[s, j + 1, 0], xs[s, j + 1, 1] = x1, x2


@njit(cache=True)
def evaluate_rows(x, C, Hs, mu, v, k0, k1, T, beta, Q, R, P, HX, hX, HF, hF, hu, hU, S0):  # pragma: no cover
    """Rollouts, costs, gradients, nominal Gauss-Newton Hessians and constraint rows of K requests.

    Rows come in K blocks of ``S0`` (one block per request; the block's first row is its
    nominal scenario, whose Hessian is formed).

    Parameters
    ----------
    x, C, Hs, mu, v, k0, k1, T
        As :func:`rollout_rows` (S = K * S0 rows).
    beta : float
        The weights are 1/beta before each row's H, 1 after.
    Q : ndarray, shape (2, 2)
    R : float
    P : ndarray, shape (2, 2)
    HX, hX : ndarray, shapes (rx, 2), (rx,)
        The tightened state constraints, at steps 1..N-1.
    HF, hF : ndarray, shapes (rf, 2), (rf,)
        The terminal set, at step N.
    hu, hU : ndarray, shapes (ru,), (ru,)
        The tightened input constraints ``hu * u <= hU`` (one input).
    S0 : int
        Scenarios per request.

    Returns
    -------
    J : ndarray, shape (S,)
    gJ : ndarray, shape (S, N)
    Hgn : ndarray, shape (K, N, N)
    vals : ndarray, shape (K, M)
        The kept constraint rows' values, per request in the order: X at steps 1..N-1 (by
        step, scenario, facet), X_f at N (by scenario, facet), U by step (by step, scenario,
        facet; before the request's H only the first scenario's rows, as those inputs are
        shared). Request k's rows are the first ``counts[k]``.
    rows : ndarray, shape (K, M, N)
        Their Jacobians.
    counts : ndarray of int64, shape (K,)
    Jmax, gmax : ndarray, shape (K,)
        Each request's largest scenario cost and largest kept constraint value.
    xs, us, dxs, dus
        The rollouts (:func:`rollout_rows`).
    """
    S, N = C.shape
    K = S // S0
    xs = np.empty((S, N + 1, 2))
    us = np.empty((S, N))
    dxs = np.empty((S, N + 1, 2, N))
    dus = np.empty((S, N, N))
    rollout_rows(x, C, Hs, mu, v, k0, k1, T, xs, us, dxs, dus)
    J = np.zeros(S)
    gJ = np.zeros((S, N))
    Hgn = np.zeros((K, N, N))
    rx, rf, ru = hX.shape[0], hF.shape[0], hU.shape[0]
    n_x, n_f = (N - 1) * S0 * rx, S0 * rf
    M = n_x + n_f + N * S0 * ru
    vals = np.empty((K, M))
    rows = np.empty((K, M, N))
    counts = np.empty(K, np.int64)
    for k in range(K):
        h = min(Hs[k * S0], N)
        counts[k] = n_x + n_f + ru * (h + (N - h) * S0)
    q = np.empty(2)
    for s in range(S):
        k, sc = s // S0, s % S0
        h = min(Hs[s], N)
        nominal = sc == 0
        for j in range(N + 1):
            x1, x2 = xs[s, j, 0], xs[s, j, 1]
            if j < N:
                w = 1.0 / beta if j < Hs[s] else 1.0
                q[0] = x1 * Q[0, 0] + x2 * Q[1, 0]  # x'Q, as the gradient 2 x'Q dx uses it
                q[1] = x1 * Q[0, 1] + x2 * Q[1, 1]
                u = us[s, j]
                J[s] += w * (q[0] * x1 + q[1] * x2) + R * w * u * u
                for n in range(N):
                    gJ[s, n] += 2.0 * w * (q[0] * dxs[s, j, 0, n] + q[1] * dxs[s, j, 1, n]) \
                        + 2.0 * R * w * u * dus[s, j, n]
                if nominal:
                    for n in range(N):
                        a1, a2, an = dxs[s, j, 0, n], dxs[s, j, 1, n], dus[s, j, n]
                        for m in range(N):
                            b1, b2 = dxs[s, j, 0, m], dxs[s, j, 1, m]
                            Hgn[k, n, m] += 2.0 * w * (a1 * (Q[0, 0] * b1 + Q[0, 1] * b2)
                                                      + a2 * (Q[1, 0] * b1 + Q[1, 1] * b2)
                                                      + R * an * dus[s, j, m])
            else:
                q[0] = x1 * P[0, 0] + x2 * P[1, 0]
                q[1] = x1 * P[0, 1] + x2 * P[1, 1]
                J[s] += q[0] * x1 + q[1] * x2
                for n in range(N):
                    gJ[s, n] += 2.0 * (q[0] * dxs[s, j, 0, n] + q[1] * dxs[s, j, 1, n])
                if nominal:
                    for n in range(N):
                        a1, a2 = dxs[s, j, 0, n], dxs[s, j, 1, n]
                        for m in range(N):
                            b1, b2 = dxs[s, j, 0, m], dxs[s, j, 1, m]
                            Hgn[k, n, m] += 2.0 * (a1 * (P[0, 0] * b1 + P[0, 1] * b2)
                                                  + a2 * (P[1, 0] * b1 + P[1, 1] * b2))
            # constraint rows of this row: X at 1..N-1, X_f at N, U at 0..N-1
            if 1 <= j < N:
                base = ((j - 1) * S0 + sc) * rx
                for r in range(rx):
                    vals[k, base + r] = HX[r, 0] * x1 + HX[r, 1] * x2 - hX[r]
                    for n in range(N):
                        rows[k, base + r, n] = HX[r, 0] * dxs[s, j, 0, n] + HX[r, 1] * dxs[s, j, 1, n]
            elif j == N:
                base = n_x + sc * rf
                for r in range(rf):
                    vals[k, base + r] = HF[r, 0] * x1 + HF[r, 1] * x2 - hF[r]
                    for n in range(N):
                        rows[k, base + r, n] = HF[r, 0] * dxs[s, j, 0, n] + HF[r, 1] * dxs[s, j, 1, n]
            if j < h and sc == 0:  # a shared input: one scenario's rows
                base = n_x + n_f + j * ru
            elif j < N and j >= h:
                base = n_x + n_f + (h + (j - h) * S0 + sc) * ru
            else:
                base = -1
            if base >= 0:
                for r in range(ru):
                    vals[k, base + r] = us[s, j] * hu[r] - hU[r]
                    for n in range(N):
                        rows[k, base + r, n] = dus[s, j, n] * hu[r]
    Jmax = np.full(K, -np.inf)
    gmax = np.full(K, -np.inf)
    for s in range(S):  # NaN wins, as in numpy's max (``v > nan`` is False, so it stays)
        if J[s] != J[s] or J[s] > Jmax[s // S0]:
            Jmax[s // S0] = J[s]
    for k in range(K):
        for i in range(counts[k]):
            if vals[k, i] != vals[k, i] or vals[k, i] > gmax[k]:
                gmax[k] = vals[k, i]
    return J, gJ, Hgn, vals, rows, counts, Jmax, gmax, xs, us, dxs, dus


@njit(cache=True)
def sqp_qp(J, gJ, Hgn, g, G, radius, rho, reg):  # pragma: no cover - compiled
    """The QP of one SQP iteration, in DAQP's dense form, without the rows that cannot bind.

    Variables ``(dc, tau, slack)``; minimise ``dc'(Hgn + reg I)dc / 2 + tau + rho slack``
    subject to ``J_s + gJ_s dc <= tau`` (every scenario), ``g_i + G_i dc <= slack`` (the
    constraint rows that can bind), ``|dc| <= radius`` and ``slack >= 0``. A row with
    ``g_i + |G_i|_1 radius <= 0`` holds for every dc of the trust region with the slack at 0,
    so leaving it out changes neither the feasible set nor the (unique: the objective is
    strictly convex in dc, and tau and the slack then follow) minimiser. Bounds are clipped at
    +-1e30, as DAQP wants them finite.

    Parameters
    ----------
    J : ndarray, shape (S,)
    gJ : ndarray, shape (S, N)
    Hgn : ndarray, shape (N, N)
    g : ndarray, shape (M,)
    G : ndarray, shape (M, N)
    radius, rho, reg : float

    Returns
    -------
    P, q, A, upper, lower, sense
        ``daqp.solve``'s arguments (fresh arrays: DAQP may work in them).
    """
    S, N = gJ.shape
    M = g.shape[0]
    live = np.empty(M, np.bool_)
    r = 0
    for i in range(M):
        a = 0.0
        for n in range(N):
            a += abs(G[i, n])
        live[i] = not (g[i] + a * radius <= 0.0)  # a NaN row stays
        if live[i]:
            r += 1
    nz, nr = N + 2, S + r + N + 1
    A = np.zeros((nr, nz))
    hi = np.empty(nr)
    lo = np.empty(nr)
    for s in range(S):
        for n in range(N):
            A[s, n] = gJ[s, n]
        A[s, N] = -1.0
        hi[s], lo[s] = min(-J[s], 1e30), -1e30
    k = S
    for i in range(M):
        if live[i]:
            for n in range(N):
                A[k, n] = G[i, n]
            A[k, N + 1] = -1.0
            hi[k], lo[k] = min(-g[i], 1e30), -1e30
            k += 1
    for n in range(N):
        A[k, n] = 1.0
        hi[k], lo[k] = radius, -radius
        k += 1
    A[k, N + 1] = 1.0
    hi[k], lo[k] = 1e30, 0.0
    P = np.zeros((nz, nz))
    for n in range(N):
        for m in range(N):
            P[n, m] = Hgn[n, m]
        P[n, n] += reg
    q = np.zeros(nz)
    q[N], q[N + 1] = 1.0, rho
    return P, q, A, hi, lo, np.zeros(nr, np.int32)
