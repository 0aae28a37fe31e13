"""The worst case of chapter 3's cost over V^N without materialising the vertex sequences (ours).

Used by :mod:`controller.minmax_qp` (the epigraph QP's cut oracle). With the policy fixed, the
disturbance part of the cost of P_N^H is ``f(v) = g'v + v'Psi v`` with ``g = Gc c + Gx x``
(:class:`controller.minmax_qp.HorizonTables`). Each stage's disturbance is written
``v_j = v0 + G t_j`` with ``t_j`` in a finite point set T whose convex hull parameterises V:

* V a :class:`~controller.polytope.Zonotope` ``{c + G t : |t|_inf <= 1}`` (also E W, or a W
  without interior): ``v0 = c``, T = the sign vectors {-1, 1}^q over its q generators;
* V a :class:`~controller.polytope.Polytope`: ``v0 = 0``, ``G = I``, T = its vertices (so a
  box keeps today's vertex order, and the enumerated tables stay bit for bit as before).

f is convex in t, so its maximum over conv(T)^N is at a point sequence ("vertex sequence").
Three oracles give, for a decision c at a state x, the maximising sequence and the cut row
``tau >= a'c + gx'x + q`` it defines:

* :class:`EnumeratedWorstCase` — every sequence tabulated (``|T|^N`` rows; one product);
* :class:`BranchBoundWorstCase` — exact, depth-first branch and bound over the stages, memory
  O(N |T|), no table of sequences. Bound at a node (stages < j fixed): the fixed part, plus
  the exact per-stage support of the remaining linear term, plus an offline bound of the
  remaining quadratic part (``t'Mt <= min(lambda_max(M) sum |t|^2, sum |M_ik| |t_i||t_k|)``);
* :class:`BoundWorstCase` — the ``"bound"`` route: an *upper bound* of the max, exact in the
  linear part (support functions of T, i.e. 1-norms for a zonotope) and bounding the quadratic
  part by an S-procedure: a diagonal ``D >= Gbar' Psi Gbar`` (min sum_i max_{p in T} p'D_i p,
  solved offline with cvxpy + Clarabel). Its maximiser is separable per stage, so the online
  problem stays the same small epigraph QP.

What the bound keeps of the thesis' guarantee: the constraints are untouched (exact support
tightenings), so robust constraint satisfaction and recursive feasibility are kept. The cost
is an upper bound ``Jbar >= J`` of the worst case and satisfies the same terminal decrease
argument (the bound of the shifted candidate is again bounded by the LMI's decrease plus a
disturbance term), so an ISpS-type statement holds for ``Jbar``; but the values, hence H*, may
differ from the exact scheme's.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from controller.errors import ScenarioError
from controller.polytope import Polytope, Zonotope

ROW_CACHE = 4096
"""Cut rows kept per horizon between decisions."""
MAX_GENERATORS = 16
"""Generators of a disturbance zonotope the stage points are built for (2^16 per stage)."""

def stage_points(V: Polytope | Zonotope) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stage parameterisation ``v = v0 + G t``, t in conv(T), of a disturbance set.

    Parameters
    ----------
    V : Polytope or Zonotope
        The disturbance set in R^n.

    Returns
    -------
    v0 : ndarray, shape (n,)
    G : ndarray, shape (n, q)
    T : ndarray, shape (k, q)
        The points (sign vectors of a zonotope's generators, or a polytope's vertices).
    """
    if isinstance(V, Zonotope):
        q = V.G.shape[1]
        if q > MAX_GENERATORS:
            raise ScenarioError(f"field 'W': the disturbance zonotope has {q} generators; the ch3 worst case "
                                f"takes at most {MAX_GENERATORS} per stage (2^q stage points)")
        T = np.array(list(itertools.product((-1.0, 1.0), repeat=q))).reshape(-1, q)
        return V.c.copy(), V.G.copy(), T
    Vv = V.vertices()
    n = Vv.shape[1]
    return np.zeros(n), np.eye(n), Vv


def stage_vertices(V: Polytope | Zonotope) -> np.ndarray:
    """The points ``v0 + G t`` (t in T) of one stage, shape (k, n): V's vertices, in today's order."""
    v0, G, T = stage_points(V)
    if isinstance(V, Zonotope):
        return v0 + T @ G.T
    return T


def stage_count(V: Polytope | Zonotope) -> int:
    """``|T|``: the stage points of V (``2^q`` for a zonotope, counted without building them)."""
    return 2 ** V.G.shape[1] if isinstance(V, Zonotope) else len(V.vertices())


def count_vertex_sequences(V: Polytope | Zonotope, N: int) -> int:
    """``|T|^N``: the vertex sequences of one horizon (an exact Python integer, never materialised)."""
    return stage_count(V) ** int(N)


def check_size(V: Polytope | Zonotope, N: int, limit: int) -> int:
    """Refuse, before any table is built, an exact worst case over more than ``limit`` sequences.

    Parameters
    ----------
    V : Polytope or Zonotope
    N : int
    limit : int
        ``options.max_vertex_sequences``.

    Returns
    -------
    int
        The estimate (number of vertex sequences per horizon).

    Raises
    ------
    ScenarioError
        When the estimate exceeds the limit (one line naming both).
    """
    k = stage_count(V)
    count = k ** int(N)
    if count > limit:
        raise ScenarioError(f"field 'options.max_vertex_sequences': the exact ch3 worst case needs up to "
                            f"{k}^{N} = {float(count):.3g} vertex sequences per horizon, over the limit {limit}; "
                            f"set options.worst_case = \"bound\" or raise the limit")
    return count


SDP_SECONDS_PER_SIDE4 = 3.7e-7
"""Measured cost of one S-procedure SDP (:func:`diagonal_bound`, cvxpy + Clarabel) of side p,
in seconds per p^4 (2-core machine, December 2026: p = 60: 5.6 s, p = 80: 15 s and 0.66 GB;
the time grows about as p^4)."""
SDP_MB_PER_SIDE4 = 1.6e-5
"""The same SDP's peak memory, in MB per p^4 (p = 80: 0.66 GB)."""


def check_bound_size(V: Polytope | Zonotope, N: int, horizons: int, limit: int) -> int:
    """Refuse, before any SDP is built, a ``"bound"`` worst case whose offline SDPs are too large.

    The bound route solves one SDP per candidate horizon, with a PSD constraint of side
    p = N q (q: the dimension of a stage point of V: n for a polytope, its generators for a
    zonotope). Its cost grows about as p^4 (:data:`SDP_SECONDS_PER_SIDE4`).

    Parameters
    ----------
    V : Polytope or Zonotope
    N : int
    horizons : int
        How many SDPs (one per candidate H).
    limit : int
        ``options.max_sdp_size``: the largest side p admitted.

    Returns
    -------
    int
        The side p.

    Raises
    ------
    ScenarioError
        When p exceeds the limit (one line with the estimate of time and memory).
    """
    q = V.G.shape[1] if isinstance(V, Zonotope) else V.dim
    side = int(N) * q
    if side > limit:
        secs = SDP_SECONDS_PER_SIDE4 * side ** 4
        mb = SDP_MB_PER_SIDE4 * side ** 4
        raise ScenarioError(f"field 'options.max_sdp_size': the \"bound\" worst case solves {horizons} SDP(s) of "
                            f"side N*q = {N}*{q} = {side} (about {secs:.3g} s and {mb / 1024:.3g} GB each, "
                            f"offline), over the limit {limit}; shorten N or raise the limit")
    return side


def _blocks(tab, v0: np.ndarray, G: np.ndarray):
    """t-space data of a horizon: Gbar, v0bar, and the quadratic Mt = Gbar' Psi Gbar."""
    N = tab.weights.size
    Gbar = np.kron(np.eye(N), G)
    v0bar = np.tile(v0, N)
    return Gbar, v0bar, Gbar.T @ tab.Psi @ Gbar


@dataclass
class SequenceRow:
    """One cut ``tau >= a'c + gx'x + q`` of a vertex sequence (key: its stage point indices)."""

    a: np.ndarray
    gx: np.ndarray
    q: float


class _SequenceOracle:
    """Shared part: rows of a sequence from its stage indices, cached by key."""

    def __init__(self, tab, V: Polytope | Zonotope) -> None:
        self.tab = tab
        self.v0, self.G, self.T = stage_points(V)
        self.k, self.qdim = self.T.shape
        self.N = tab.weights.size
        self.Gbar, self.v0bar, self.Mt = _blocks(tab, self.v0, self.G)
        # t-space linear coefficient beta(c, x) = Bc c + Bx x + b0 and constant part
        self.Bc = self.Gbar.T @ tab.Gc
        self.Bx = self.Gbar.T @ tab.Gx
        self.b0 = 2 * self.Gbar.T @ tab.Psi @ self.v0bar
        self._rows: dict[tuple, SequenceRow] = {}

    def sequence(self, key: tuple) -> np.ndarray:
        """The disturbance sequence of ``key``, shape (N n,)."""
        t = self.T[list(key)].reshape(-1)
        return self.v0bar + self.Gbar @ t

    def _quad(self, key: tuple) -> float:
        v = self.sequence(key)
        return float(v @ self.tab.Psi @ v)

    def row(self, key: tuple) -> SequenceRow:
        """The cut of sequence ``key``."""
        r = self._rows.get(key)
        if r is None:
            v = self.sequence(key)
            r = SequenceRow(a=v @ self.tab.Gc, gx=v @ self.tab.Gx, q=self._quad(key))
            self._remember(key, r)
        return r

    def _remember(self, key: tuple, r: SequenceRow) -> None:
        if len(self._rows) >= ROW_CACHE:
            self._rows.clear()  # a long run meets many sequences; the cache only saves rebuilding rows
        self._rows[key] = r

    def _linear(self, c: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray]:
        g = self.tab.Gc @ c + self.tab.Gx @ x
        const = float(g @ self.v0bar + self.v0bar @ self.tab.Psi @ self.v0bar)
        return const, self.Bc @ c + self.Bx @ x + self.b0


class BranchBoundWorstCase(_SequenceOracle):
    """Exact ``max_v f(v)`` over V^N by depth-first branch and bound (see the module docstring).

    Parameters
    ----------
    tab : HorizonTables
        The tables of one H (``Gc``, ``Gx``, ``Psi``).
    V : Polytope or Zonotope
        The disturbance set.
    """

    def __init__(self, tab, V: Polytope | Zonotope) -> None:
        super().__init__(tab, V)
        N, q, T, Mt = self.N, self.qdim, self.T, self.Mt
        tmax = np.max(np.abs(T), axis=0)  # |t_i| <= tmax_i on conv(T)
        self.quad_pts = [np.einsum("kq,qr,kr->k", T, Mt[j * q:(j + 1) * q, j * q:(j + 1) * q], T)
                         for j in range(N)]
        self.cross = [2 * Mt[(j + 1) * q:, j * q:(j + 1) * q] @ T.T for j in range(N)]
        # offline bound of max t_F' M_FF t_F over the free stages F = j..N-1 (suffixes)
        self.tail = np.zeros(N + 1)
        for j in range(N):
            M = Mt[j * q:, j * q:]
            w = np.tile(tmax, N - j)
            lam = max(float(np.linalg.eigvalsh(M)[-1]), 0.0) * float(w @ w)
            self.tail[j] = min(lam, float(w @ np.abs(M) @ w))
        self.is_signs = bool(np.all(np.abs(np.abs(T) - 1.0) == 0)) and len(T) == 2 ** q
        self.nodes = 0

    def _support(self, h: np.ndarray) -> np.ndarray:
        """Sum over stages of h_T of each stage's coefficients; h shape (stages * q, cols)."""
        if h.shape[0] == 0:
            return np.zeros(h.shape[1])
        if self.is_signs:
            return np.abs(h).sum(axis=0)
        hs = h.reshape(-1, self.qdim, h.shape[1])
        return np.einsum("kq,sqc->skc", self.T, hs).max(axis=1).sum(axis=0)

    def maximise(self, c: np.ndarray, x: np.ndarray, warm: tuple | None = None) -> tuple[float, tuple]:
        """The exact max of the disturbance part at (c, x) and its maximising sequence key.

        Parameters
        ----------
        c : ndarray, shape (d,)
        x : ndarray, shape (n,)
        warm : tuple, optional
            A sequence key whose value starts the incumbent.

        Returns
        -------
        value : float
            ``max_v g'v + v'Psi v``.
        key : tuple
            Stage point indices of a maximiser.
        """
        const, beta = self._linear(c, x)
        q, N, T = self.qdim, self.N, self.T
        best = [-np.inf, None]
        if warm is not None:
            t = T[list(warm)].reshape(-1)
            best = [float(beta @ t + t @ self.Mt @ t), tuple(warm)]
        choice = [0] * N

        def node(j: int, fval: float, h: np.ndarray) -> None:
            self.nodes += 1
            child = fval + T @ h[:q] + self.quad_pts[j]
            if j == N - 1:
                i = int(np.argmax(child))
                if child[i] > best[0]:
                    choice[j] = i
                    best[0], best[1] = float(child[i]), tuple(choice)
                return
            hrest = h[q:, None] + self.cross[j]
            bound = child + self._support(hrest) + self.tail[j + 1]
            for i in np.argsort(-bound, kind="stable"):
                if bound[i] <= best[0]:
                    break
                choice[j] = int(i)
                node(j + 1, float(child[i]), hrest[:, i])

        node(0, 0.0, beta)
        return const + best[0], best[1]


class BoundWorstCase(_SequenceOracle):
    """Upper bound of ``max_v f(v)``: exact linear part, S-procedure bound of the quadratic part.

    ``f(v0 + Gbar t) <= const + sum_j h_T(beta_j) + kappa`` with ``kappa = sum_j max_{p in T}
    p' D_j p`` and a diagonal ``D >= Gbar' Psi Gbar`` from ``min kappa`` (cvxpy + Clarabel, offline;
    D is then shifted by the SDP's residual so that the inequality holds exactly). For a
    zonotope, ``t'Dt`` is constant on the sign vectors, so the bound equals
    ``max_t (beta't + t'Dt)``: nothing is lost beyond ``Psi -> D``.

    Parameters
    ----------
    tab : HorizonTables
        The tables of one H.
    V : Polytope or Zonotope
        The disturbance set.

    Raises
    ------
    DesignError
        When the SDP fails.
    """

    def __init__(self, tab, V: Polytope | Zonotope) -> None:
        super().__init__(tab, V)
        self.D = diagonal_bound(self.Mt, self.T, self.N)
        Dq = self.D.reshape(self.N, self.qdim)
        self.kappa = float(sum(np.max((self.T ** 2) @ Dq[j]) for j in range(self.N)))

    def row(self, key: tuple) -> SequenceRow:
        """The bound's cut of ``key``: the exact row with ``t'Mt`` replaced by ``kappa``."""
        r = self._rows.get(key)
        if r is None:
            v = self.sequence(key)
            t = self.T[list(key)].reshape(-1)
            r = SequenceRow(a=v @ self.tab.Gc, gx=v @ self.tab.Gx,
                            q=float(v @ self.tab.Psi @ v - t @ self.Mt @ t + self.kappa))
            self._remember(key, r)
        return r

    def maximise(self, c: np.ndarray, x: np.ndarray, warm: tuple | None = None) -> tuple[float, tuple]:
        """The bound at (c, x) and the sequence attaining it (per stage argmax of ``p'beta_j``).

        Parameters
        ----------
        c : ndarray, shape (d,)
        x : ndarray, shape (n,)
        warm : tuple, optional
            Ignored (the maximiser is closed form).

        Returns
        -------
        value : float
        key : tuple
        """
        const, beta = self._linear(c, x)
        scores = beta.reshape(self.N, self.qdim) @ self.T.T  # (N, k)
        key = tuple(int(i) for i in np.argmax(scores, axis=1))
        return const + float(scores.max(axis=1).sum()) + self.kappa, key


def diagonal_bound(M: np.ndarray, T: np.ndarray, N: int) -> np.ndarray:
    """Diagonal D (as a vector) with ``diag(D) >= M`` minimising ``sum_j max_{p in T} p'D_j p``.

    Parameters
    ----------
    M : ndarray, shape (N q, N q)
        Symmetric positive semidefinite.
    T : ndarray, shape (k, q)
        Stage points.
    N : int
        Stages.

    Returns
    -------
    ndarray, shape (N q,)

    Raises
    ------
    DesignError
        When Clarabel does not solve the SDP.
    """
    import cvxpy as cp

    from controller.errors import DesignError

    M = (M + M.T) / 2
    p = M.shape[0]
    q = T.shape[1]
    scale = max(float(np.max(np.abs(np.diag(M)))), 1e-300)
    Ms = M / scale
    d = cp.Variable(p)
    s = cp.Variable(N)
    T2 = T ** 2
    cons = [cp.diag(d) - Ms >> 0]
    cons += [T2 @ d[j * q:(j + 1) * q] <= s[j] for j in range(N)]
    prob = cp.Problem(cp.Minimize(cp.sum(s)), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or d.value is None:
        raise DesignError(f"the S-procedure bound of the ch3 worst case failed: {prob.status}")
    D = np.asarray(d.value, float)
    shift = -float(np.linalg.eigvalsh(np.diag(D) - Ms)[0])
    D = D + max(shift, 0.0) + 1e-12 * max(1.0, float(np.max(D)))
    return D * scale


class EnumeratedWorstCase:
    """Every vertex sequence tabulated (today's route, kept for small |T|^N: one product).

    Keys are row indices into the tables' ``VGc``, ``VGx``, ``qv``.

    Parameters
    ----------
    tab : HorizonTables
        Tables with the vertex rows.
    """

    def __init__(self, tab) -> None:
        self.tab = tab

    def maximise(self, c: np.ndarray, x: np.ndarray, warm: int | None = None) -> tuple[float, int]:
        """The max over the tabulated rows and its row index.

        Parameters
        ----------
        c : ndarray, shape (d,)
        x : ndarray, shape (n,)
        warm : int, optional
            Ignored.

        Returns
        -------
        value : float
        key : int
        """
        vals = self.tab.VGc @ c + self.tab.VGx @ x + self.tab.qv
        k = int(np.argmax(vals))
        return float(vals[k]), k

    def row(self, key: int) -> SequenceRow:
        """The cut of row ``key``."""
        return SequenceRow(a=self.tab.VGc[key], gx=self.tab.VGx[key], q=float(self.tab.qv[key]))
