"""The nonlinear chapter 3 decision's inner loop, compiled: scenario rollouts and their costs.

:class:`controller.nonlinear_minmax.NonlinearMinMaxMPC` evaluates, for each SQP iterate of
each H, the model over S scenarios and N steps, with the sensitivities of states, inputs,
costs and constraint rows to the N·m offsets. In numpy that is hundreds of calls on small
arrays, about 0.9 ms of interpreter and dispatch overhead for a few thousand flops (issue 11);
here the same arithmetic runs as plain loops compiled by numba.

This file is a template, not a module that runs on its own: the functions below call
``model_f`` and ``model_jac``, which :mod:`controller.nonlinear_codegen` prints from a user's
model (its f as written, its Jacobians from sympy) and appends to a copy of this text. That
copy is one module per model, compiled by numba with ``cache=True`` into its own
``__pycache__`` (once per machine and model, then loaded).

For row s with parameters p_s, disturbance v_s, offsets c_s (N blocks of m) and horizon H_s::

    u_j = c_j (j < H_s),  u_j = K x_j + c_j (j >= H_s),  x_{j+1} = f(x_j, u_j, p_s, v_s)

with forward sensitivities d x_{j+1} = f_x d x_j + f_u d u_j, the weighted cost
``sum_j w_j (x_j'Q x_j + u_j'R u_j) + x_N' P x_N`` (w_j = 1/beta before H, 1 after) and its
gradient, the Gauss-Newton Hessian of the first row of each request (the nominal scenario),
and the constraint rows ``H x - h`` / ``H u - h`` with their Jacobians. No fast-math: IEEE
double arithmetic in the order written, the same on every run and process. A NaN cost or
constraint value makes its request's maximum NaN, and a NaN row is never left out of the QP.
"""

from __future__ import annotations

import math  # noqa: F401  (the generated model functions call math.*)

import numpy as np
from numba import njit


@njit(cache=True)
def rollout_rows(x, C, Hs, Ps, Vs, K, xs, us, dxs, dus):  # pragma: no cover - compiled
    """Fill the scenario predictions and their sensitivities to the offsets, row by row.

    Parameters
    ----------
    x : ndarray, shape (n,)
        The measured state (every row starts there).
    C : ndarray, shape (S, N*m)
        Offsets of each row (step-major: entry j*m + a is input a at step j).
    Hs : ndarray of int64, shape (S,)
        Horizon of each row (inputs before it are the offsets alone).
    Ps, Vs : ndarray, shapes (S, p), (S, q)
        Each row's parameters and disturbances, held over the horizon.
    K : ndarray, shape (m, n)
        The feedback gain after H.
    xs, us, dxs, dus : ndarray, shapes (S, N+1, n), (S, N, m), (S, N+1, n, N*m), (S, N, m, N*m)
        Outputs (overwritten).
    """
    S, NC = C.shape
    n = x.shape[0]
    m = K.shape[0]
    N = NC // m
    fx = np.empty((n, n))
    fu = np.empty((n, m))
    xn = np.empty(n)
    u = np.empty(m)
    for s in range(S):
        for i in range(n):
            xs[s, 0, i] = x[i]
            for c in range(NC):
                dxs[s, 0, i, c] = 0.0
        for j in range(N):
            for a in range(m):
                if j < Hs[s]:
                    val = C[s, j * m + a]
                    for c in range(NC):
                        dus[s, j, a, c] = 0.0
                else:
                    acc = 0.0
                    for i in range(n):
                        acc += K[a, i] * xs[s, j, i]
                    val = acc + C[s, j * m + a]
                    for c in range(NC):
                        d = 0.0
                        for i in range(n):
                            d += K[a, i] * dxs[s, j, i, c]
                        dus[s, j, a, c] = d
                dus[s, j, a, j * m + a] += 1.0
                us[s, j, a] = val
                u[a] = val
            model_jac(xs[s, j], u, Ps[s], Vs[s], xn, fx, fu)  # noqa: F821  (generated)
            for i in range(n):
                for c in range(NC):
                    acc = 0.0
                    for k in range(n):
                        acc += fx[i, k] * dxs[s, j, k, c]
                    for a in range(m):
                        acc += fu[i, a] * dus[s, j, a, c]
                    dxs[s, j + 1, i, c] = acc
                xs[s, j + 1, i] = xn[i]


@njit(cache=True)
def step_points(X, U, Ps, Vs, out):  # pragma: no cover - compiled
    """f at many points: ``out[k] = f(X[k], U[k], Ps[k], Vs[k])``.

    Parameters
    ----------
    X, U, Ps, Vs : ndarray, shapes (S, n), (S, m), (S, p), (S, q)
    out : ndarray, shape (S, n)
        Output (overwritten).
    """
    for k in range(X.shape[0]):
        model_f(X[k], U[k], Ps[k], Vs[k], out[k])  # noqa: F821  (generated)


@njit(cache=True)
def _rows(Hm, hm, y, dy, vals, rows, base):  # pragma: no cover - compiled
    """Constraint rows ``Hm y - hm`` and their Jacobians ``Hm dy`` into ``vals[base:]``, ``rows[base:]``.

    Parameters
    ----------
    Hm, hm : ndarray, shapes (r, d), (r,)
    y : ndarray, shape (d,)
        A predicted state or input.
    dy : ndarray, shape (d, NC)
        Its sensitivity to the offsets.
    vals, rows : ndarray, shapes (M,), (M, NC)
        One request's outputs (overwritten from ``base``).
    base : int
    """
    d = y.shape[0]
    for i in range(Hm.shape[0]):
        acc = 0.0
        for a in range(d):
            acc += Hm[i, a] * y[a]
        vals[base + i] = acc - hm[i]
        for c in range(dy.shape[1]):
            acc = 0.0
            for a in range(d):
                acc += Hm[i, a] * dy[a, c]
            rows[base + i, c] = acc


@njit(cache=True)
def evaluate_rows(x, C, Hs, Ps, Vs, K, beta, Q, R, P, HX, hX, HF, hF, HU, hU, S0):  # pragma: no cover
    """Rollouts, costs, gradients, nominal Gauss-Newton Hessians and constraint rows of several requests.

    Rows come in blocks of ``S0`` (one block per request; the block's first row is its
    nominal scenario, whose Hessian is formed).

    Parameters
    ----------
    x, C, Hs, Ps, Vs, K
        As :func:`rollout_rows` (S = requests * S0 rows).
    beta : float
        The weights are 1/beta before each row's H, 1 after.
    Q, R, P : ndarray, shapes (n, n), (m, m), (n, n)
    HX, hX : ndarray, shapes (rx, n), (rx,)
        The tightened state constraints, at steps 1..N-1.
    HF, hF : ndarray, shapes (rf, n), (rf,)
        The terminal set, at step N.
    HU, hU : ndarray, shapes (ru, m), (ru,)
        The tightened input constraints.
    S0 : int
        Scenarios per request.

    Returns
    -------
    J : ndarray, shape (S,)
    gJ : ndarray, shape (S, N*m)
    Hgn : ndarray, shape (requests, N*m, N*m)
    vals : ndarray, shape (requests, M)
        The constraint rows' values, per request in the order: X at steps 1..N-1 (by step,
        scenario, facet), X_f at N (by scenario, facet), U by step (by step, scenario, facet;
        before the request's H only the first scenario's rows, as those inputs are shared).
        Request k's rows are the first ``counts[k]``.
    rows : ndarray, shape (requests, M, N*m)
        Their Jacobians.
    counts : ndarray of int64, shape (requests,)
    Jmax, gmax : ndarray, shape (requests,)
        Each request's largest scenario cost and largest constraint value.
    xs, us, dxs, dus
        The rollouts (:func:`rollout_rows`).
    """
    S, NC = C.shape
    n = x.shape[0]
    m = K.shape[0]
    N = NC // m
    KR = S // S0
    xs = np.empty((S, N + 1, n))
    us = np.empty((S, N, m))
    dxs = np.empty((S, N + 1, n, NC))
    dus = np.empty((S, N, m, NC))
    rollout_rows(x, C, Hs, Ps, Vs, K, xs, us, dxs, dus)
    J = np.zeros(S)
    gJ = np.zeros((S, NC))
    Hgn = np.zeros((KR, NC, NC))
    rx, rf, ru = hX.shape[0], hF.shape[0], hU.shape[0]
    n_x, n_f = (N - 1) * S0 * rx, S0 * rf
    M = n_x + n_f + N * S0 * ru
    vals = np.empty((KR, M))
    rows = np.empty((KR, M, NC))
    counts = np.empty(KR, np.int64)
    for k in range(KR):
        h = min(Hs[k * S0], N)
        counts[k] = n_x + n_f + ru * (h + (N - h) * S0)
    q = np.empty(n)
    r = np.empty(m)
    Wd = np.empty((n, NC))
    Wu = np.empty((m, NC))
    for s in range(S):
        k, sc = s // S0, s % S0
        h = min(Hs[s], N)
        nominal = sc == 0
        for j in range(N + 1):
            W = Q if j < N else P
            w = (1.0 / beta if j < Hs[s] else 1.0) if j < N else 1.0
            for b in range(n):  # q = x'W, as the gradient 2 x'W dx uses it
                acc = 0.0
                for a in range(n):
                    acc += xs[s, j, a] * W[a, b]
                q[b] = acc
            xWx = 0.0
            for b in range(n):
                xWx += q[b] * xs[s, j, b]
            uRu = 0.0
            if j < N:
                for b in range(m):
                    acc = 0.0
                    for a in range(m):
                        acc += us[s, j, a] * R[a, b]
                    r[b] = acc
                for b in range(m):
                    uRu += r[b] * us[s, j, b]
            J[s] += w * xWx + w * uRu
            for c in range(NC):
                g = 0.0
                for b in range(n):
                    g += q[b] * dxs[s, j, b, c]
                if j < N:
                    for b in range(m):
                        g += r[b] * dus[s, j, b, c]
                gJ[s, c] += 2.0 * w * g
            if nominal:
                for a in range(n):  # Wd = W dx
                    for c in range(NC):
                        acc = 0.0
                        for b in range(n):
                            acc += W[a, b] * dxs[s, j, b, c]
                        Wd[a, c] = acc
                if j < N:
                    for a in range(m):
                        for c in range(NC):
                            acc = 0.0
                            for b in range(m):
                                acc += R[a, b] * dus[s, j, b, c]
                            Wu[a, c] = acc
                for c1 in range(NC):
                    for c2 in range(NC):
                        acc = 0.0
                        for a in range(n):
                            acc += dxs[s, j, a, c1] * Wd[a, c2]
                        if j < N:
                            for a in range(m):
                                acc += dus[s, j, a, c1] * Wu[a, c2]
                        Hgn[k, c1, c2] += 2.0 * w * acc
            # constraint rows of this row: X at 1..N-1, X_f at N, U at 0..N-1
            if 1 <= j < N:
                _rows(HX, hX, xs[s, j], dxs[s, j], vals[k], rows[k], ((j - 1) * S0 + sc) * rx)
            elif j == N:
                _rows(HF, hF, xs[s, j], dxs[s, j], vals[k], rows[k], n_x + sc * rf)
            if j < h and sc == 0:  # a shared input: one scenario's rows
                _rows(HU, hU, us[s, j], dus[s, j], vals[k], rows[k], n_x + n_f + j * ru)
            elif j < N and j >= h:
                _rows(HU, hU, us[s, j], dus[s, j], vals[k], rows[k], n_x + n_f + (h + (j - h) * S0 + sc) * ru)
    Jmax = np.full(KR, -np.inf)
    gmax = np.full(KR, -np.inf)
    for s in range(S):  # NaN wins, as in numpy's max (``v > nan`` is False, so it stays)
        if J[s] != J[s] or J[s] > Jmax[s // S0]:
            Jmax[s // S0] = J[s]
    for k in range(KR):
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
    gJ : ndarray, shape (S, NC)
    Hgn : ndarray, shape (NC, NC)
    g : ndarray, shape (M,)
    G : ndarray, shape (M, NC)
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
