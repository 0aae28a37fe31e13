"""Convex polytopes in H-representation, and zonotopes, with the set operations the thesis uses.

A :class:`Polytope` is ``{x : H x <= h}``. A :class:`Zonotope` is ``{c + G t : |t|_inf <= 1}``;
images of boxes under linear maps and their Minkowski sums (the tubes F_j of (2.6)) are
zonotopes, whose support function ``h(a) = a'c + |G' a|_1`` is exact and needs no LP.

Every operation is exact:

* support functions by LP (HiGHS) for polytopes, closed form for zonotopes;
* Pontryagin difference ``X ⊖ S = {x : H x <= h - h_S(H_i)}`` by support functions;
* Minkowski sums by vertex sums and a convex hull (qhull), or generator concatenation for
  zonotopes;
* affine images (invertible maps: by substitution; otherwise by vertices) and preimages;
* redundancy removal by one LP per row;
* vertex enumeration through scipy's ``HalfspaceIntersection`` (qhull).

scipy's ``optimize`` and ``spatial`` are imported on first use: together about 0.8 s of every
process' start, and a node running from a cached design, or a reader of recordings, may
never solve an LP or build a hull.

Docstrings follow numpydoc. Shapes: ``n`` state dimension, ``r`` number of rows.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from controller.errors import SetError

TOL = 1e-9


def linprog(*args, **kwargs):
    """:func:`scipy.optimize.linprog`, imported on first use (module docstring)."""
    from scipy.optimize import linprog as _linprog

    return _linprog(*args, **kwargs)


def _lp_max(c: np.ndarray, H: np.ndarray, h: np.ndarray) -> float:
    """Return max c'x s.t. Hx <= h (raises SetError if infeasible or unbounded)."""
    res = linprog(-c, A_ub=H, b_ub=h, bounds=[(None, None)] * H.shape[1], method="highs")
    if res.status == 2:
        raise SetError("polytope is empty")
    if res.status == 3:
        raise SetError("polytope is unbounded in the requested direction")
    if res.status != 0:
        raise SetError(f"support LP failed: {res.message}")
    return float(-res.fun)


def _chain_order(H: np.ndarray, rows: np.ndarray) -> list[int]:
    """``rows`` ordered so that each normal is close to the previous one (greedy chain).

    Consecutive LPs of :meth:`Polytope.minimal` then have similar objectives, so each
    re-solve starts near its optimum. The order does not change which rows are kept.
    """
    if rows.size <= 2:
        return [int(i) for i in rows]
    N = H[rows] / np.maximum(np.linalg.norm(H[rows], axis=1), 1e-300)[:, None]
    left = np.ones(rows.size, dtype=bool)
    cur, order = 0, []
    for _ in range(rows.size):
        order.append(int(rows[cur]))
        left[cur] = False
        if not left.any():
            break
        sim = N @ N[cur]
        sim[~left] = -np.inf
        cur = int(np.argmax(sim))
    return order


class _WarmLP:
    """max c'x s.t. H x <= h, re-solved from the last basis; solved as its dual.

    The dual, min h'y s.t. H'y = c, y >= 0, has n rows (a basis of size n instead of the
    number of rows of H), so each re-solve is a few cheap pivots; the maximiser x is the
    dual's row duals. ``relax`` lifts one row's bound by 1 for a solve (the redundancy test
    of :meth:`Polytope.minimal`); ``drop`` removes a row for good (its y fixed at 0).
    """

    def __init__(self, H: np.ndarray, h: np.ndarray) -> None:
        # HiGHS through scipy's own binding (the one linprog uses): the same solver, pinned
        # with scipy, and silent (the standalone highspy prints a banner on stdout)
        from scipy.optimize._highspy import _core as highspy

        r, n = H.shape
        self._inf = highspy.kHighsInf
        self._ok = highspy.HighsModelStatus.kOptimal
        hs = highspy._Highs()
        hs.setOptionValue("output_flag", False)
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = r, n
        lp.col_cost_ = np.asarray(h, dtype=float)
        lp.col_lower_ = np.zeros(r)
        lp.col_upper_ = np.full(r, self._inf)
        lp.row_lower_ = np.zeros(n)
        lp.row_upper_ = np.zeros(n)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = np.arange(0, r * n + 1, n, dtype=np.int32)
        lp.a_matrix_.index_ = np.tile(np.arange(n, dtype=np.int32), r)
        lp.a_matrix_.value_ = np.ascontiguousarray(H, dtype=float).reshape(-1)
        lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = r, n
        lp.sense_ = highspy.ObjSense.kMinimize
        hs.passModel(lp)
        self._hs, self._h, self._n = hs, np.asarray(h, dtype=float).copy(), n
        self._rows = np.arange(n, dtype=np.int32)
        self._c = None

    def _objective(self, c: np.ndarray) -> None:
        c = np.asarray(c, dtype=float)
        if self._c is None or not np.array_equal(c, self._c):
            for k in range(self._n):
                self._hs.changeRowBounds(k, c[k], c[k])
            self._c = c.copy()

    def _solve(self, c: np.ndarray, relax: int | None) -> bool:
        hs = self._hs
        self._objective(c)
        if relax is not None:
            hs.changeColCost(relax, self._h[relax] + 1.0)
        hs.run()
        if relax is not None:
            hs.changeColCost(relax, self._h[relax])
        return hs.getModelStatus() == self._ok

    def max(self, c: np.ndarray, relax: int | None = None) -> float:
        """The maximum of c'x (row ``relax`` lifted by 1 during this solve); +inf unless optimal."""
        if not self._solve(c, relax):
            return float(np.inf)
        return float(self._hs.getInfo().objective_function_value)

    def drop(self, row: int) -> None:
        """Remove row ``row`` for the remaining solves."""
        self._hs.changeColBounds(row, 0.0, 0.0)

    def add_row(self, a: np.ndarray, b: float) -> None:
        """Append the row ``a'x <= b``."""
        a = np.asarray(a, dtype=float)
        self._hs.addCols(1, np.array([float(b)]), np.array([0.0]), np.array([self._inf]), a.size,
                         np.array([0], dtype=np.int32), self._rows, a)
        self._h = np.append(self._h, float(b))

    def set_bound(self, row: int, b: float) -> None:
        """Set the bound of row ``row`` (``inf`` removes the row)."""
        if np.isfinite(b):
            self._h[row] = float(b)
            self._hs.changeColCost(row, float(b))
            self._hs.changeColBounds(row, 0.0, self._inf)
        else:
            self._hs.changeColBounds(row, 0.0, 0.0)

    def argmax(self, c: np.ndarray) -> tuple[float, np.ndarray]:
        """The maximum of c'x and a maximiser (raises SetError unless optimal)."""
        if not self._solve(c, None):
            hs = self._hs
            raise SetError(f"support LP not optimal: {hs.modelStatusToString(hs.getModelStatus())}")
        x = np.asarray(self._hs.getSolution().row_dual, dtype=float)
        return float(self._hs.getInfo().objective_function_value), x


@dataclass(frozen=True)
class Polytope:
    """The polytope ``{x : H x <= h}``.

    Parameters
    ----------
    H : ndarray, shape (r, n)
    h : ndarray, shape (r,)
    """

    H: np.ndarray
    h: np.ndarray

    def __post_init__(self) -> None:
        H = np.atleast_2d(np.asarray(self.H, dtype=float))
        h = np.asarray(self.h, dtype=float).reshape(-1)
        if H.shape[0] != h.shape[0]:
            raise SetError(f"H has {H.shape[0]} rows but h has {h.shape[0]} entries")
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(h))):
            raise SetError("polytope data must be finite")
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "h", h)

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def box(cls, lower: np.ndarray, upper: np.ndarray) -> Polytope:
        """The box ``{x : lower <= x <= upper}``."""
        lo = np.asarray(lower, dtype=float).reshape(-1)
        up = np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != up.shape or np.any(lo > up):
            raise SetError(f"box needs lower <= upper of equal length, got {lo} and {up}")
        n = lo.size
        return cls(np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([up, -lo]))

    @classmethod
    def from_vertices(cls, V: np.ndarray) -> Polytope:
        """Convex hull of the rows of ``V`` (must be full-dimensional)."""
        from scipy.spatial import ConvexHull, QhullError  # on first use (module docstring)
        V = np.atleast_2d(np.asarray(V, dtype=float))
        if V.shape[1] == 1:
            return cls.box(V.min(axis=0), V.max(axis=0))
        try:
            hull = ConvexHull(V)
        except QhullError as exc:
            raise SetError(f"convex hull failed (set not full-dimensional?): {exc}") from exc
        eq = hull.equations  # rows [a, b] with a'x + b <= 0, |a| = 1
        return cls(eq[:, :-1], -eq[:, -1]).without_duplicate_rows()

    # -- basic queries ------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Dimension n of the space."""
        return self.H.shape[1]

    def contains(self, x: np.ndarray, tol: float = 1e-9) -> np.ndarray | bool:
        """Membership of a point (shape (n,)) or of points (shape (k, n))."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            return bool(np.all(self.H @ x <= self.h + tol))
        return np.all(x @ self.H.T <= self.h + tol, axis=1)

    def support(self, a: np.ndarray) -> np.ndarray | float:
        """Support function ``h_P(a) = max_{x in P} a'x`` of one direction or rows of directions."""
        a = np.asarray(a, dtype=float)
        if a.ndim == 1:
            return _lp_max(a, self.H, self.h)
        return np.array([_lp_max(row, self.H, self.h) for row in a])

    def is_empty(self) -> bool:
        """Whether no point satisfies ``H x <= h`` (an LP)."""
        res = linprog(np.zeros(self.dim), A_ub=self.H, b_ub=self.h,
                      bounds=[(None, None)] * self.dim, method="highs")
        return res.status == 2

    def chebyshev_center(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the largest inscribed ball (radius <= 0 means no interior)."""
        norms = np.linalg.norm(self.H, axis=1)
        n = self.dim
        c = np.zeros(n + 1)
        c[-1] = -1.0
        res = linprog(c, A_ub=np.hstack([self.H, norms[:, None]]), b_ub=self.h,
                      bounds=[(None, None)] * n + [(None, None)], method="highs")
        if res.status == 3:
            raise SetError("polytope is unbounded")
        if res.status != 0:
            raise SetError("polytope is empty")
        return res.x[:n], float(res.x[-1])

    # -- operations ---------------------------------------------------------------------
    def pontryagin_diff(self, S: Polytope | Zonotope) -> Polytope:
        """``self ⊖ S = {x : x + s in self for all s in S}`` (exact, by support functions)."""
        return Polytope(self.H, self.h - np.asarray(S.support(self.H)))

    def minkowski_sum(self, other: Polytope | Zonotope) -> Polytope:
        """``self ⊕ other`` by vertex sums and a convex hull."""
        Va, Vb = self.vertices(), other.vertices()
        sums = (Va[:, None, :] + Vb[None, :, :]).reshape(-1, self.dim)
        return Polytope.from_vertices(sums)

    def linear_map(self, M: np.ndarray) -> Polytope:
        """Image ``{M x : x in self}``; by substitution when M is square and invertible."""
        M = np.atleast_2d(np.asarray(M, dtype=float))
        if M.shape[0] == M.shape[1] and np.linalg.cond(M) < 1e12:
            return Polytope(self.H @ np.linalg.inv(M), self.h)
        return Polytope.from_vertices(self.vertices() @ M.T)

    def preimage(self, M: np.ndarray) -> Polytope:
        """``{x : M x in self}``."""
        return Polytope(self.H @ np.atleast_2d(M), self.h)

    def intersect(self, other: Polytope) -> Polytope:
        """``self ∩ other``: the two systems of inequalities stacked."""
        return Polytope(np.vstack([self.H, other.H]), np.concatenate([self.h, other.h]))

    def cartesian(self, other: Polytope) -> Polytope:
        """``self × other``."""
        n1, n2 = self.dim, other.dim
        H = np.block([[self.H, np.zeros((self.H.shape[0], n2))],
                      [np.zeros((other.H.shape[0], n1)), other.H]])
        return Polytope(H, np.concatenate([self.h, other.h]))

    def scaled(self, s: float) -> Polytope:
        """``s * self`` for s > 0."""
        if s <= 0:
            raise SetError("scaling factor must be positive")
        return Polytope(self.H, s * self.h)

    def normalized(self) -> Polytope:
        """Rows scaled to unit norm (zero rows with h >= 0 dropped)."""
        norms = np.linalg.norm(self.H, axis=1)
        zero = norms < TOL
        if np.any(self.h[zero] < -TOL):
            raise SetError("polytope is empty (0 <= negative)")
        keep = ~zero
        return Polytope(self.H[keep] / norms[keep, None], self.h[keep] / norms[keep])

    def without_duplicate_rows(self, tol: float = 1e-9) -> Polytope:
        """The same set with rows equal up to ``tol`` (after normalisation) kept once.

        Row i is dropped when an earlier kept row j has ``|d_i - d_j| <= tol + 1e-5 |d_j|``
        entrywise (numpy's ``allclose`` rule, ``d = [H, h]``), the first of each group kept.
        Candidate pairs come from a vectorised comparison of each block of rows against all
        earlier rows; only rows with an earlier near-equal row enter the greedy pass.
        """
        P = self.normalized()
        data = np.hstack([P.H, P.h[:, None]])
        r = data.shape[0]
        close_to: dict[int, np.ndarray] = {}
        block = max(1, 2_000_000 // max(1, r * data.shape[1]))
        for start in range(1, r, block):
            stop = min(r, start + block)
            diff = np.abs(data[start:stop, None, :] - data[None, :stop, :])
            close = np.all(diff <= tol + 1e-5 * np.abs(data[None, :stop, :]), axis=2)
            for off in np.flatnonzero(close.any(axis=1)):
                i = start + off
                earlier = np.flatnonzero(close[off, :i])
                if earlier.size:
                    close_to[i] = earlier
        keep = np.ones(r, dtype=bool)
        for i in sorted(close_to):
            if np.any(keep[close_to[i]]):
                keep[i] = False
        return Polytope(P.H[keep], P.h[keep])

    def minimal(self, tol: float = 1e-9) -> Polytope:
        """Remove redundant rows (a row is redundant if relaxing it changes nothing).

        The rule is that of one LP per row (row i is kept when the maximum of its left side
        over the other rows exceeds its bound by more than ``tol``), computed in Clarkson's
        manner: each row is tested against a growing subset I of the rows (plus the bounding
        box), which contains the set, so a row redundant for I is redundant; a row whose
        maximiser over I violates another row adds the first row hit on the segment from an
        interior point to that maximiser, and is tested again. Rows that rays from an
        interior point hit first with a clear margin are facets and need no LP.
        """
        P = self.without_duplicate_rows()
        H, h = P.H, P.h
        r, n = H.shape
        known = self._ray_facets(H, h, tol)
        if known.all():
            return P
        if self.is_empty():
            raise SetError("polytope is empty")
        c, rad = P.chebyshev_center()
        hi = np.array([_lp_max(e, H, h) for e in np.eye(n)])
        lo = -np.array([_lp_max(-e, H, h) for e in np.eye(n)])
        width = np.maximum(hi - lo, 1e-9)
        box = Polytope.box(lo - width, hi + width)  # contains the set: a bounded start for the LPs
        lp = _WarmLP(box.H, box.h)
        pos = np.full(r, -1)  # row of i in the LP model (-1: not in I)
        in_model = 0

        def add(i: int) -> None:
            nonlocal in_model
            lp.add_row(H[i], h[i])
            pos[i] = 2 * n + in_model
            in_model += 1

        for i in np.flatnonzero(known):
            add(int(i))
        keep = np.ones(r, dtype=bool)
        slack_c = h - H @ c
        for i in _chain_order(H, np.flatnonzero(~known)):
            while True:
                if pos[i] >= 0:
                    lp.set_bound(int(pos[i]), np.inf)
                val, x = lp.argmax(H[i])
                if pos[i] >= 0:
                    lp.set_bound(int(pos[i]), h[i] if keep[i] else np.inf)
                if not val > h[i] + tol:
                    keep[i] = False
                    if pos[i] >= 0:
                        lp.set_bound(int(pos[i]), np.inf)
                    break
                viol = H @ x - h
                viol[i] = -np.inf
                viol[pos >= 0] = -np.inf  # rows of I hold at x (or were dropped as redundant)
                if np.all(viol <= tol):
                    if pos[i] < 0:
                        add(i)
                    break
                # first row (other than i) hit on the segment c -> x: a row that cuts x off
                d = x - c
                Ad = H @ d
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(Ad > 1e-15, slack_c / Ad, np.inf)
                t[i] = np.inf
                t[pos >= 0] = np.inf
                k = int(np.argmin(t))
                if not np.isfinite(t[k]) or viol[k] == -np.inf:
                    k = int(np.argmax(viol))
                add(k)
        return Polytope(H[keep], h[keep])

    @staticmethod
    def _ray_facets(H: np.ndarray, h: np.ndarray, tol: float, rays: int = 4000) -> np.ndarray:
        """Rows certainly non-redundant: the unique first hit of a ray from an interior point."""
        r, n = H.shape
        found = np.zeros(r, dtype=bool)
        try:
            c, rad = Polytope(H, h).chebyshev_center()
        except SetError:
            return found
        if rad <= 1e-9:
            return found
        slack = h - H @ c
        rng = np.random.default_rng(0)
        D = np.vstack([H, rng.standard_normal((rays, n))])
        for start in range(0, D.shape[0], 2048):
            Ad = D[start:start + 2048] @ H.T                     # (rays, r)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(Ad > 1e-12, slack[None, :] / Ad, np.inf)
            order = np.argpartition(t, 1, axis=1)[:, :2] if r > 1 else np.zeros((len(t), 1), int)
            rows = np.arange(len(t))
            first = t[rows, order[:, 0]]
            second = t[rows, order[:, 1]] if r > 1 else np.full(len(t), np.inf)
            swap = second < first
            best = np.where(swap, order[:, 1], order[:, 0])
            t1, t2 = np.minimum(first, second), np.maximum(first, second)
            # a clear margin to the second hit: the facet has positive measure around the hit
            clear = np.isfinite(t1) & (t2 > t1 * (1 + 1e-6) + 1e-9)
            found[best[clear]] = True
        return found

    def vertices(self) -> np.ndarray:
        """Vertices (shape (k, n)) through qhull's half-space intersection."""
        from scipy.spatial import HalfspaceIntersection  # on first use (module docstring)
        if self.dim == 1:
            lo = -self.support(np.array([-1.0]))
            hi = self.support(np.array([1.0]))
            return np.array([[lo], [hi]])
        c, r = self.chebyshev_center()
        if r <= 1e-10:
            raise SetError("polytope has no interior; vertex enumeration needs a full-dimensional set")
        hs = HalfspaceIntersection(np.hstack([self.H, -self.h[:, None]]), c)
        V = hs.intersections
        # qhull reports a vertex once per facet set meeting there: merge near-duplicates.
        V = V[np.all(np.isfinite(V), axis=1)]
        return np.unique(np.round(V, 10), axis=0)

    def volume(self) -> float:
        """Lebesgue measure (area in 2-D)."""
        from scipy.spatial import ConvexHull  # on first use (module docstring)
        V = self.vertices()
        if self.dim == 1:
            return float(V.max() - V.min())
        return float(ConvexHull(V).volume)

    def polygon(self) -> np.ndarray:
        """2-D vertices in counter-clockwise order (for plotting)."""
        from scipy.spatial import ConvexHull  # on first use (module docstring)
        if self.dim != 2:
            raise SetError("polygon() needs a 2-D polytope")
        V = self.vertices()
        hull = ConvexHull(V)
        return V[hull.vertices]


@dataclass(frozen=True)
class Zonotope:
    """The zonotope ``{c + G t : |t|_inf <= 1}``.

    Parameters
    ----------
    G : ndarray, shape (n, q)
        Generators as columns.
    c : ndarray, shape (n,)
    """

    G: np.ndarray
    c: np.ndarray

    def __post_init__(self) -> None:
        G = np.asarray(self.G, dtype=float)
        if G.ndim == 1:
            G = G[:, None]
        object.__setattr__(self, "G", G)
        object.__setattr__(self, "c", np.asarray(self.c, dtype=float).reshape(-1))

    @classmethod
    def from_box(cls, lower: np.ndarray, upper: np.ndarray) -> Zonotope:
        """The box ``lower <= x <= upper`` as a zonotope (one generator per axis)."""
        lo = np.asarray(lower, dtype=float)
        up = np.asarray(upper, dtype=float)
        return cls(np.diag((up - lo) / 2.0), (up + lo) / 2.0)

    @classmethod
    def point(cls, c: np.ndarray) -> Zonotope:
        """The single point ``c`` (no generators)."""
        c = np.asarray(c, dtype=float).reshape(-1)
        return cls(np.zeros((c.size, 0)), c)

    @property
    def dim(self) -> int:
        """Dimension n of the space."""
        return self.c.size

    def support(self, a: np.ndarray) -> np.ndarray | float:
        """Support function ``h_Z(a) = a'c + |G'a|_1`` of one direction or rows of directions."""
        a = np.asarray(a, dtype=float)
        if a.ndim == 1:
            return float(a @ self.c + np.abs(self.G.T @ a).sum())
        return a @ self.c + np.abs(a @ self.G).sum(axis=1)

    def linear_map(self, M: np.ndarray) -> Zonotope:
        """Image ``{M x : x in self}`` (exact: generators and centre mapped)."""
        M = np.atleast_2d(np.asarray(M, dtype=float))
        return Zonotope(M @ self.G, M @ self.c)

    def minkowski_sum(self, other: Zonotope) -> Zonotope:
        """``self ⊕ other``: generators concatenated, centres added."""
        return Zonotope(np.hstack([self.G, other.G]), self.c + other.c)

    def scaled(self, s: float) -> Zonotope:
        """``s * self``."""
        return Zonotope(s * self.G, s * self.c)

    def vertices(self) -> np.ndarray:
        """All corner images ``c + G t``, t in {-1, 1}^q, reduced to the hull's vertices."""
        from scipy.spatial import ConvexHull  # on first use (module docstring)
        q = self.G.shape[1]
        if q == 0:
            return self.c[None, :]
        if q > 16:
            # 2^q corners would be too many: go through the H-representation.
            return self.to_polytope().vertices()
        T = np.array(list(itertools.product([-1.0, 1.0], repeat=q)))
        P = self.c + T @ self.G.T
        if self.dim == 1:
            return np.array([[P.min()], [P.max()]])
        hull = ConvexHull(P)
        return P[hull.vertices]

    def facet_normals(self) -> np.ndarray:
        """Unit normals (both signs) of every candidate facet: one per (n-1)-subset of generators.

        For a full-dimensional zonotope these include every facet normal, so
        ``{x : N x <= h_Z(N)}`` equals the zonotope exactly (extra rows are redundant, not wrong).
        """
        n = self.dim
        G = self.G[:, np.linalg.norm(self.G, axis=0) > TOL]
        if n == 1:
            return np.array([[1.0], [-1.0]])
        rows = []
        for idx in itertools.combinations(range(G.shape[1]), n - 1):
            sub = G[:, idx]
            # the normal is orthogonal to the n-1 generators: last left-singular vector
            u, s, _ = np.linalg.svd(sub, full_matrices=True)
            if s.size and s[-1] < 1e-12 * max(1.0, s[0]):
                continue
            nrm = u[:, -1]
            rows.append(nrm)
            rows.append(-nrm)
        if not rows:
            raise SetError("zonotope is not full-dimensional")
        N = np.array(rows)
        # merge parallel duplicates
        N = np.unique(np.round(N, 12), axis=0)
        return N

    def to_polytope(self) -> Polytope:
        """Exact H-representation."""
        N = self.facet_normals()
        return Polytope(N, self.support(N)).without_duplicate_rows()


def box_as_zonotope(P: Polytope, tol: float = 1e-12) -> Zonotope | None:
    """The zonotope equal to ``P`` when ``P`` is an axis-aligned box, else None."""
    n = P.dim
    Q = P.without_duplicate_rows()
    if Q.H.shape[0] != 2 * n:
        return None
    up = np.full(n, np.nan)
    lo = np.full(n, np.nan)
    for row, val in zip(Q.H, Q.h):
        k = int(np.argmax(np.abs(row)))
        if np.sum(np.abs(row) > tol) != 1:
            return None
        if row[k] > 0:
            up[k] = val / row[k]
        else:
            lo[k] = val / row[k]
    if np.any(np.isnan(up)) or np.any(np.isnan(lo)):
        return None
    return Zonotope.from_box(lo, up)


def cartesian_power(S: Polytope | Zonotope, k: int) -> Polytope | Zonotope:
    """``S × S × ... × S`` (k factors)."""
    if isinstance(S, Zonotope):
        return Zonotope(np.kron(np.eye(k), S.G), np.tile(S.c, k))
    out = S
    for _ in range(k - 1):
        out = out.cartesian(S)
    return out
