"""The trigger sets of chapter 2 (2.14)-(2.17), rebuilt from offline tables and λ*.

The test of (2.17) at plan step i is, with ``y = A e`` and the weights
``w = (1 - Σ λ_p, λ_1, ..., λ_v)`` (controller/interpolation.py derives it):

* x-block: ``y ∈ ⊕_p w_p S_{p,i}``, with ``S_{p,i} = Φ_p F^p_i = ⊕_{l=1..i} Φ_p^l W``;
* p-blocks: ``y ∈ S_{p,i}`` for every p >= 1 with ``λ_p > 0``.

What depends on λ* is only the weights and which p-blocks are on, so the sets are fixed by
tables computed once offline (:func:`trigger_tables`) and λ*: the plant gets the tables once
(the ``design`` message, network/messages.py) and each event plan carries only λ*
(DESIGN.md, "What travels is what cannot be rebuilt").

Two routes, chosen per design and recorded in :attr:`TriggerTables.route`:

* ``"facets"``: the facet normals N_i of ``⊕_p S_{p,i}`` (the same for every positive
  scaling of the summands) and their supports on each S_{p,i}; the half-spaces are
  ``N_i A e <= Σ_p w_p h_{S_{p,i}}(N_i)`` and ``N^p_i A e <= h_{S_{p,i}}(N^p_i)``, exactly as
  the controller built them up to format 3, so the plant tests the very same numbers (same
  trigger instants). Used when W is not a zonotope, or when the sum has at most
  :data:`FACET_LIMIT` candidate facets (2·C(k, n-1) for k generators: always in 2-D, where
  the facets are 2k).
* ``"generators"``: beyond that size the facets are not enumerated at all. The tables hold
  the generators Φ_p^l G_W (l = 1..N-1) and A, and membership is **exact** (up to round-off):
  ``y ∈ ⊕_p w_p Z_p`` iff ``{ξ : [w_0 Z_0, w_1 Z_1, ...] ξ = y, |ξ|_∞ <= 1}`` is not empty.
  Cheap certificates decide most steps: alternating projections between {ξ : Z ξ = y} and
  the box, from the minimum-norm solution Z⁺ y; inside when an iterate is in both, outside
  when a residual direction r has h_Z(r) < r'y (a separating hyperplane). An undecided point
  gets the distance from y to Z by bounded-variable least squares (an active-set method,
  exact at termination): inside iff it is 0 (:data:`DIST_TOL`).

The facet route's tolerance is that of format 3 (``G e <= g + 1e-12``). Neither route is
conservative or liberal beyond its tolerance: both are the exact rule of (2.17)
(tests/test_trigger_sets.py checks both against vertex enumeration and an LP in 2-D and 3-D).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from controller.polytope import Polytope, Zonotope

ROUTE_FACETS = "facets"
ROUTE_GENERATORS = "generators"
ROUTES = (ROUTE_FACETS, ROUTE_GENERATORS)

# Largest number of candidate facets 2·C(k, n-1) of the x-block sum at step N-1 for which the
# facet tables are kept. The thesis' example has 32; n = 3, N = 5 has 240; n = 4, N = 5 has
# 9920 (the tables, and the design time, grow as C(k, n-1)).
FACET_LIMIT = 512

# Facet route: the tolerance of format 3's half-space test.
FACET_TOL = 1e-12
# Generator route: inside when the distance from y to Z is at most DIST_TOL times the
# zonotope's size (the sum of its generators' absolute entries).
DIST_TOL = 1e-10
# Generator route: rounds of the cheap certificates before the least-squares test decides.
CERTIFICATE_ROUNDS = 30


@dataclass(frozen=True)
class TriggerTables:
    """Offline tables from which the trigger sets (2.17) of any λ* are rebuilt.

    Shapes: n states, v low gains, steps i = 1..N-1 (index i-1 in every per-step tuple).

    Parameters
    ----------
    route : str
        ``"facets"`` or ``"generators"`` (module docstring).
    n, v, N : int
        States, low gains and horizon of the design.
    NA : tuple of ndarray, shape (r_i, n)
        Facet route: x-block normals N_i times A.
    S : tuple of ndarray, shape (v+1, r_i)
        Facet route: ``S[i-1][p] = h_{S_{p,i}}(N_i)``.
    NpA : tuple of tuple of ndarray, shape (r_pi, n)
        Facet route: ``NpA[i-1][p-1]``, the normals of S_{p,i} (p >= 1) times A.
    Sp : tuple of tuple of ndarray, shape (r_pi,)
        Facet route: their supports on S_{p,i}.
    A : ndarray, shape (n, n)
        Generator route: the deviation maps through A.
    gens : tuple of ndarray, shape (n, (N-1) k_W)
        Generator route: ``gens[p] = [Φ_p G_W, Φ_p² G_W, ...]``; S_{p,i} has the first
        ``i k_W`` columns.
    k_w : int
        Generator route: generators of W.
    """

    route: str
    n: int
    v: int
    N: int
    NA: tuple = ()
    S: tuple = ()
    NpA: tuple = ()
    Sp: tuple = ()
    A: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    gens: tuple = ()
    k_w: int = 0

    def __post_init__(self) -> None:
        if self.route not in ROUTES:
            raise ValueError(f"trigger tables: route must be one of {ROUTES}, got {self.route!r}")
        if self.route == ROUTE_FACETS and not (len(self.NA) == len(self.S) == len(self.NpA) == len(self.Sp)
                                               == self.N - 1):
            raise ValueError(f"trigger tables: the facet route needs N-1 = {self.N - 1} steps of NA, S, NpA, Sp")
        if self.route == ROUTE_GENERATORS and (len(self.gens) != self.v + 1 or self.A.shape != (self.n, self.n)):
            raise ValueError(f"trigger tables: the generator route needs A ({self.n}x{self.n}) and v+1 = "
                             f"{self.v + 1} generator matrices")

    def block(self, p: int, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Generator route: the generators of S_{p,i} and their pseudo-inverse (kept once computed).

        Parameters
        ----------
        p, i : int

        Returns
        -------
        tuple of ndarray
            Shapes (n, i k_w) and (i k_w, n).
        """
        cache = self.__dict__.setdefault("_blocks", {})
        got = cache.get((p, i))
        if got is None:
            Z = self.gens[p][:, :i * self.k_w]
            got = cache[(p, i)] = (Z, _min_norm_map(Z))
        return got

    @property
    def steps(self) -> int:
        """N - 1: the plan steps that have a trigger set."""
        return self.N - 1

    @property
    def floats(self) -> int:
        """How many numbers the tables hold (what the plant receives once)."""
        arrays = [*self.NA, *self.S, *itertools.chain(*self.NpA), *itertools.chain(*self.Sp), self.A, *self.gens]
        return int(sum(np.asarray(a).size for a in arrays))

    def step_halfspaces(self, i: int, lam: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The half-spaces of plan step ``i`` for many λ* at once (facet route).

        What :meth:`TriggerSets.halfspaces` gives one plan at step i, for each row of ``lam``:
        the plans are grouped by their active p-blocks (:func:`active_blocks`), which fix the
        normals, and the x-block's offsets ``w @ S_i`` of all plans are one matrix product. The
        normals are equal; an offset can differ from one plan's vector product by one step in
        its last bit (about 1e-16 relative): for drawing the sets (``ncs replay``), not for the
        plant's test, which must be format 3's numbers.

        Parameters
        ----------
        i : int
            1 <= i <= N - 1.
        lam : ndarray, shape (B, v)
            λ* of B plans.

        Returns
        -------
        list of (rows, G, g)
            ``rows`` (indices into ``lam``), ``G`` shape (r, n) the group's normals, ``g`` shape
            (len(rows), r) each plan's offsets.

        Raises
        ------
        ValueError
            On the generator route, or a step outside 1..N-1.
        """
        if self.route != ROUTE_FACETS:
            raise ValueError("trigger sets of the generator route have no half-space list (too many facets)")
        if not 1 <= i <= self.steps:
            raise ValueError(f"plan step {i} has no trigger set (1..{self.steps})")
        lam = np.asarray(lam, dtype=float)
        lam = lam.reshape(-1, self.v) if self.v else lam.reshape(len(lam), 0)
        k = i - 1
        weights = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
        x_block = weights @ self.S[k]  # (B, r_i)
        groups: dict[tuple[int, ...], list[int]] = {}
        for b, on in enumerate(lam > 1e-12):  # active_blocks, row by row
            groups.setdefault(tuple(int(p) + 1 for p in np.flatnonzero(on)), []).append(b)
        out = []
        for active, rows in groups.items():
            idx = np.asarray(rows, dtype=np.int64)
            G = np.vstack([self.NA[k]] + [self.NpA[k][p - 1] for p in active])
            g = np.hstack([x_block[idx]] + [np.broadcast_to(self.Sp[k][p - 1], (idx.size, len(self.Sp[k][p - 1])))
                                            for p in active])
            out.append((idx, G, g))
        return out

    def sets_of(self, lam: np.ndarray) -> TriggerSets:
        """The trigger sets of one plan, for the interpolation weights λ*.

        Parameters
        ----------
        lam : ndarray, shape (v,)

        Returns
        -------
        TriggerSets
        """
        return TriggerSets(self, np.asarray(lam, dtype=float))


def active_blocks(lam: np.ndarray, v: int) -> tuple[int, ...]:
    """The p >= 1 whose block of (2.17) is on: λ_p > 1e-12 (a zero λ_p gives a vacuous block).

    Parameters
    ----------
    lam : ndarray, shape (v,)
    v : int

    Returns
    -------
    tuple of int
    """
    return tuple(p for p in range(1, v + 1) if lam[p - 1] > 1e-12)


class TriggerSets:
    """The threshold sets of one event plan: tables and λ*, with what each test reuses cached.

    Parameters
    ----------
    tables : TriggerTables
    lam : ndarray, shape (v,)
    """

    def __init__(self, tables: TriggerTables, lam: np.ndarray) -> None:
        self.tables, self.lam = tables, lam
        self.weights = np.concatenate([[1.0 - lam.sum()], lam])
        self.active = active_blocks(lam, tables.v)
        self._halfspaces: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]] | None = None
        self._gen_cache: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._step_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def halfspaces(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """(G_i, g_i) for i = 1..N-1 (facet route only): the half-spaces of format 3, bit for bit.

        Returns
        -------
        tuple
            ``(G, g)``, tuples of ndarray, shapes (r_i, n) and (r_i,).

        Raises
        ------
        ValueError
            On the generator route (its facets are never enumerated).
        """
        T = self.tables
        if T.route != ROUTE_FACETS:
            raise ValueError("trigger sets of the generator route have no half-space list (too many facets)")
        if self._halfspaces is None:
            steps = [self._halfspace(i) for i in range(1, T.steps + 1)]
            self._halfspaces = (tuple(G for G, _ in steps), tuple(g for _, g in steps))
        return self._halfspaces

    def _halfspace(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(G_i, g_i) of plan step i alone, built on its first test (facet route).

        A plan is mostly tested at its first step or two before the next transmission replaces
        it, so the plant builds only the steps it tests (each the same arrays as in
        :meth:`halfspaces`).
        """
        got = self._step_cache.get(i)
        if got is None:
            T, k = self.tables, i - 1
            got = (np.vstack([T.NA[k]] + [T.NpA[k][p - 1] for p in self.active]),
                   np.concatenate([self.weights @ T.S[k]] + [T.Sp[k][p - 1] for p in self.active]))
            self._step_cache[i] = got
        return got

    def contains(self, i: int, e: np.ndarray) -> bool:
        """Whether the deviation ``e`` at plan step ``i`` (1 <= i < N) is inside the trigger set.

        Parameters
        ----------
        i : int
        e : ndarray, shape (n,)

        Returns
        -------
        bool
        """
        if self.tables.route == ROUTE_FACETS:
            G, g = self._halfspace(i)
            return bool((G @ e <= g + FACET_TOL).all())
        y = self.tables.A @ np.asarray(e, dtype=float)
        return all(zonotope_contains(Z, pinv, y) for Z, pinv in self._generators(i))

    def _generators(self, i: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The generator matrices to test at step i (x-block sum, then each active p) and their pinv."""
        got = self._gen_cache.get(i)
        if got is None:
            T = self.tables
            cols = i * T.k_w
            x_block = np.hstack([self.weights[p] * T.gens[p][:, :cols] for p in range(T.v + 1)
                                 if self.weights[p] > 0.0])
            got = [(x_block, _min_norm_map(x_block))] + [T.block(p, i) for p in self.active]
            self._gen_cache[i] = got
        return got


def _min_norm_map(Z: np.ndarray) -> np.ndarray:
    """Z⁺ (k, n): Z'(ZZ')⁻¹ when ZZ' is well conditioned (an n x n solve), else the SVD's pinv."""
    ZZ = Z @ Z.T
    ev = np.linalg.eigvalsh(ZZ)
    if ev[0] > 1e-10 * ev[-1] > 0.0:
        return np.linalg.solve(ZZ, Z).T
    return np.linalg.pinv(Z)


def zonotope_contains(Z: np.ndarray, pinv: np.ndarray, y: np.ndarray) -> bool:
    """Exact membership of ``y`` in the zonotope ``{Z ξ : |ξ|_∞ <= 1}`` (up to :data:`DIST_TOL`).

    Parameters
    ----------
    Z : ndarray, shape (n, k)
        Generators as columns.
    pinv : ndarray, shape (k, n)
        Its pseudo-inverse (the minimum-norm solution, where the certificates start).
    y : ndarray, shape (n,)

    Returns
    -------
    bool
    """
    # Alternating projections between the affine set {ξ : Z ξ = y} and the box: each iterate
    # on the affine set inside the box proves y ∈ Z; each residual r = y - Z clip(ξ) is a
    # candidate direction, and h_Z(r) < r'y proves y ∉ Z. Undecided after a few rounds: the distance.
    xi = pinv @ y
    scale = max(float(np.max(np.abs(y), initial=0.0)), 1e-300)
    for _ in range(CERTIFICATE_ROUNDS):
        if np.max(np.abs(xi), initial=0.0) <= 1.0 and np.max(np.abs(Z @ xi - y)) <= 1e-12 * scale:
            return True  # a feasible ξ (up to round-off): min |ξ|_∞ <= 1
        clipped = np.clip(xi, -1.0, 1.0)
        r = y - Z @ clipped
        if np.abs(r @ Z).sum() < float(r @ y) * (1.0 - 1e-8):
            return False  # r separates, h_Z(r) < r'y (by more than round-off)
        xi = clipped + pinv @ r
    # the nearest point of Z to y: min |Z ξ - y|² over the box, by bounded-variable least
    # squares (an active-set method, exact at termination); y ∈ Z iff that distance is 0
    from scipy.optimize import lsq_linear  # lazily (as controller.polytope.linprog)

    res = lsq_linear(Z, y, bounds=(-1.0, 1.0), method="bvls")
    if not res.success:
        raise RuntimeError(f"trigger test: the membership problem failed ({res.message})")
    return bool(np.linalg.norm(Z @ res.x - y) <= DIST_TOL * max(1.0, float(np.abs(Z).sum())))


# -- offline ---------------------------------------------------------------------------------
def _tube_set(Phi_p: np.ndarray, Wset: Polytope | Zonotope, i: int) -> Polytope | Zonotope:
    """S_{p,i} = Φ_p F^p_i = ⊕_{l=1..i} Φ_p^l W (exact: zonotope generators, or vertex sums)."""
    mats = [np.linalg.matrix_power(Phi_p, l) for l in range(1, i + 1)]
    if isinstance(Wset, Zonotope):
        return Zonotope(np.hstack([M @ Wset.G for M in mats]), np.zeros(Wset.dim))
    S = Wset.linear_map(mats[0])
    for M in mats[1:]:
        S = S.minkowski_sum(Wset.linear_map(M))
    return S


def _normals_of_sum(sets: list[Polytope | Zonotope]) -> np.ndarray:
    """Facet normals of ⊕ sets; valid for every positive scaling of the summands (same fan)."""
    if all(isinstance(S, Zonotope) for S in sets):
        G = np.hstack([S.G for S in sets])
        return Zonotope(G, np.zeros(G.shape[0])).facet_normals()
    total = sets[0] if isinstance(sets[0], Polytope) else sets[0].to_polytope()
    for S in sets[1:]:
        total = total.minkowski_sum(S if isinstance(S, Polytope) else S.to_polytope())
    return total.normalized().H


def candidate_facets(n: int, k: int) -> int:
    """2·C(k, n-1): the candidate facets of a sum of zonotopes with k generators in R^n.

    Parameters
    ----------
    n, k : int

    Returns
    -------
    int
    """
    return 2 * math.comb(k, n - 1) if n >= 1 else 0


def trigger_tables(A: np.ndarray, Phi_p: list[np.ndarray], Wset: Polytope | Zonotope, N: int,
                   facet_limit: int = FACET_LIMIT, route: str | None = None) -> TriggerTables:
    """The tables of the trigger sets (2.17) of a design, on the route its size calls for.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    Phi_p : list of ndarray, shape (n, n)
        A + B K_p for p = 0..v.
    Wset : Polytope or Zonotope
        W (a zonotope when it is one: exact sums, and the generator route is open).
    N : int
        Horizon.
    facet_limit : int
        Largest 2·C(k, n-1) kept on the facet route (:data:`FACET_LIMIT`).
    route : str, optional
        Force ``"facets"`` or ``"generators"`` (tests compare the two); by default the facet
        route in 2-D, for a W that is not a zonotope, and up to ``facet_limit``.

    Returns
    -------
    TriggerTables

    Raises
    ------
    ValueError
        For an unknown route, or the generator route with a W that is not a zonotope.
    """
    A = np.asarray(A, dtype=float)
    n, v = A.shape[0], len(Phi_p) - 1
    if route is not None and route not in ROUTES:
        raise ValueError(f"trigger tables: route must be one of {ROUTES}, got {route!r}")
    if route == ROUTE_GENERATORS and not isinstance(Wset, Zonotope):
        raise ValueError("trigger tables: the generator route needs W as a zonotope")
    if isinstance(Wset, Zonotope) and route != ROUTE_FACETS:
        Gw = Wset.G[:, np.linalg.norm(Wset.G, axis=0) > 0.0]
        k_last = (v + 1) * (N - 1) * Gw.shape[1]
        if route == ROUTE_GENERATORS or (n > 2 and candidate_facets(n, k_last) > facet_limit):
            gens = tuple(np.hstack([np.linalg.matrix_power(Ph, l) @ Gw for l in range(1, N)])
                         if N > 1 else np.zeros((n, 0)) for Ph in Phi_p)
            return TriggerTables(route=ROUTE_GENERATORS, n=n, v=v, N=N, A=A.copy(), gens=gens, k_w=Gw.shape[1])
    NA, S, NpA, Sp = [], [], [], []
    for i in range(1, N):
        sets = [_tube_set(Phi_p[p], Wset, i) for p in range(v + 1)]
        Ni = _normals_of_sum(sets)
        NA.append(Ni @ A)
        S.append(np.array([np.asarray(Si.support(Ni)) for Si in sets]))
        npa, sp = [], []
        for p in range(1, v + 1):
            Np = _normals_of_sum([sets[p]])
            npa.append(Np @ A)
            sp.append(np.asarray(sets[p].support(Np)))
        NpA.append(tuple(npa))
        Sp.append(tuple(sp))
    return TriggerTables(route=ROUTE_FACETS, n=n, v=v, N=N, NA=tuple(NA), S=tuple(S), NpA=tuple(NpA),
                         Sp=tuple(Sp))


# -- tables <-> JSON-ready lists (the design message) ----------------------------------------
def tables_to_dict(T: TriggerTables) -> dict:
    """The tables as plain lists (exact floats), the ``tables`` of a ``design`` message.

    Parameters
    ----------
    T : TriggerTables

    Returns
    -------
    dict
    """
    out: dict = {"route": T.route, "n": T.n, "v": T.v, "N": T.N}
    if T.route == ROUTE_FACETS:
        out["facets"] = [{"NA": T.NA[i].tolist(), "S": T.S[i].tolist(),
                          "NpA": [a.tolist() for a in T.NpA[i]], "Sp": [a.tolist() for a in T.Sp[i]]}
                         for i in range(T.steps)]
    else:
        out["A"] = T.A.tolist()
        out["gens"] = [G.tolist() for G in T.gens]
        out["k_w"] = T.k_w
    return out


def tables_from_dict(d: dict) -> TriggerTables:
    """:class:`TriggerTables` from :func:`tables_to_dict`'s lists (shapes checked).

    Parameters
    ----------
    d : dict

    Returns
    -------
    TriggerTables

    Raises
    ------
    ValueError
        When shapes do not fit n, v and N.
    """
    n, v, N = int(d["n"]), int(d["v"]), int(d["N"])

    def mat(rows: list, cols: int, what: str) -> np.ndarray:
        a = np.array(rows, dtype=float).reshape(-1, cols) if rows else np.zeros((0, cols))
        if a.size != sum(len(r) for r in rows) or any(len(r) != cols for r in rows):
            raise ValueError(f"trigger tables: {what} must have {cols} columns")
        return a

    if d["route"] == ROUTE_FACETS:
        steps = d.get("facets", [])
        if len(steps) != N - 1:
            raise ValueError(f"trigger tables: {len(steps)} facet steps for N-1 = {N - 1}")
        NA, S, NpA, Sp = [], [], [], []
        for i, s in enumerate(steps):
            na = mat(s["NA"], n, f"facets[{i}].NA")
            Si = mat(s["S"], na.shape[0], f"facets[{i}].S")
            if Si.shape[0] != v + 1 or len(s["NpA"]) != v or len(s["Sp"]) != v:
                raise ValueError(f"trigger tables: facets[{i}] needs v+1 = {v + 1} support rows and v p-blocks")
            npa = tuple(mat(a, n, f"facets[{i}].NpA") for a in s["NpA"])
            sp = tuple(np.array(b, dtype=float) for b in s["Sp"])
            if any(a.shape[0] != b.size for a, b in zip(npa, sp)):
                raise ValueError(f"trigger tables: facets[{i}]: one support per p-block normal")
            NA.append(na)
            S.append(Si)
            NpA.append(npa)
            Sp.append(sp)
        return TriggerTables(route=ROUTE_FACETS, n=n, v=v, N=N, NA=tuple(NA), S=tuple(S), NpA=tuple(NpA),
                             Sp=tuple(Sp))
    A = mat(d["A"], n, "A")
    k = (N - 1) * int(d["k_w"])
    gens = tuple(mat(G, k, "gens") for G in d["gens"])
    if any(G.shape[0] != n for G in gens):
        raise ValueError(f"trigger tables: generator matrices must have n = {n} rows")
    return TriggerTables(route=ROUTE_GENERATORS, n=n, v=v, N=N, A=A, gens=gens, k_w=int(d["k_w"]))
