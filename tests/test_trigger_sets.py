"""The trigger sets (2.17) rebuilt from tables and λ*: the same sets as the full half-spaces, and
a membership test that is the exact rule in 2-D and 3-D."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from controller.gains import lqr_gain
from controller.plan import TRIGGER_EVENT
from controller.polytope import Zonotope
from controller.trigger_sets import (ROUTE_FACETS, ROUTE_GENERATORS, TriggerTables, candidate_facets,
                                     tables_from_dict, tables_to_dict, trigger_tables, zonotope_contains)
from network import messages as wire


# -- the independent routes --------------------------------------------------------------------
def full_halfspaces_format3(A, Phi_p, Wz, N, lam):
    """The half-spaces G_i, g_i as the controller built and sent them up to format 3 (test only).

    A copy of the former design block (2.17) and ``InterpolationMPC.trigger_halfspaces``.
    """
    v = len(Phi_p) - 1
    trig_NA, trig_S, trig_NpA, trig_Sp = [], [], [], []
    for i in range(1, N):
        sets = []
        for p in range(v + 1):
            mats = [np.linalg.matrix_power(Phi_p[p], l) for l in range(1, i + 1)]
            sets.append(Zonotope(np.hstack([M @ Wz.G for M in mats]), np.zeros(Wz.dim)))
        G = np.hstack([S.G for S in sets])
        Ni = Zonotope(G, np.zeros(G.shape[0])).facet_normals()
        trig_NA.append(Ni @ A)
        trig_S.append(np.array([np.asarray(S.support(Ni)) for S in sets]))
        NpA, Sp = [], []
        for p in range(1, v + 1):
            Np = Zonotope(sets[p].G, np.zeros(Wz.dim)).facet_normals()
            NpA.append(Np @ A)
            Sp.append(np.asarray(sets[p].support(Np)))
        trig_NpA.append(NpA)
        trig_Sp.append(Sp)
    weights = np.concatenate([[1.0 - lam.sum()], lam])
    active = tuple(p for p in range(1, v + 1) if lam[p - 1] > 1e-12)
    G = tuple(np.vstack([trig_NA[i]] + [trig_NpA[i][p - 1] for p in active]) for i in range(N - 1))
    g = tuple(np.concatenate([weights @ trig_S[i]] + [trig_Sp[i][p - 1] for p in active]) for i in range(N - 1))
    return G, g


_HULLS: dict[bytes, tuple[np.ndarray, float]] = {}


def hull_contains(Z: np.ndarray, y: np.ndarray, tol: float = 1e-9) -> bool:
    """Exact membership by vertex enumeration: the convex hull of all 2^k corners (2-D, 3-D)."""
    key = Z.tobytes() + bytes(Z.shape)
    if key not in _HULLS:
        corners = np.array(list(itertools.product([-1.0, 1.0], repeat=Z.shape[1]))) @ Z.T
        _HULLS[key] = (ConvexHull(corners).equations, max(1.0, float(np.abs(corners).max())))
    eq, scale = _HULLS[key]
    return bool(np.all(eq[:, :-1] @ y + eq[:, -1] <= tol * scale))


def lp_feasible(Z: np.ndarray, y: np.ndarray) -> bool:
    """Exact membership in another LP formulation: is {ξ ∈ [-1, 1]^k : Z ξ = y} non-empty."""
    res = linprog(np.zeros(Z.shape[1]), A_eq=Z, b_eq=y, bounds=[(-1.0, 1.0)] * Z.shape[1], method="highs")
    return res.status == 0


def exact_rule(A, Phi_p, Wz, i, lam, e, inside=hull_contains) -> bool:
    """(2.17) by its definition: A e in ⊕_p w_p S_{p,i}, and A e in S_{p,i} for each active p."""
    v = len(Phi_p) - 1
    w = np.concatenate([[1.0 - lam.sum()], lam])
    S = [np.hstack([np.linalg.matrix_power(Phi_p[p], l) @ Wz.G for l in range(1, i + 1)]) for p in range(v + 1)]
    y = A @ e
    x_block = np.hstack([w[p] * S[p] for p in range(v + 1) if w[p] > 0])
    return inside(x_block, y) and all(inside(S[p], y) for p in range(1, v + 1) if lam[p - 1] > 1e-12)


def _points(rng, Z: np.ndarray, count: int) -> np.ndarray:
    """Random points around a zonotope's boundary: on rays through it, scaled 0.5 .. 1.5 of the way out."""
    n = Z.shape[0]
    dirs = rng.normal(size=(count, n))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    reach = np.abs(dirs @ Z).sum(axis=1)  # h_Z(d) for unit d: beyond it along d is outside
    return dirs * (reach * rng.uniform(0.3, 1.3, size=count))[:, None]


# -- a 3-D system with real gains: a triple integrator, LQR and a low gain -------------------------
def _triple_integrator():
    A = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    B = np.array([[1 / 6], [0.5], [1.0]])
    K0 = lqr_gain(A, B, np.eye(3), np.eye(1))
    K1 = lqr_gain(A, B, np.eye(3), 100.0 * np.eye(1))
    return A, [A + B @ K0, A + B @ K1], Zonotope(np.diag([0.05, 0.02, 0.01]), np.zeros(3))


# -- the compact plan is the full plan ----------------------------------------------------------
def test_compact_event_plans_rebuild_the_format3_halfspaces_bit_for_bit(ch2_design, ch2_scenario):
    from controller.interpolation import InterpolationMPC
    from plant.simulation import simulate

    d = ch2_design
    traj = simulate(ch2_scenario, seed=0, steps=120, controller=InterpolationMPC(d, "event"))
    event_plans = [p for p in traj.plans if p.kind == TRIGGER_EVENT]
    assert len(event_plans) > 50 and d.trigger.route == ROUTE_FACETS
    tables = wire.tables_from_design(wire.decode("design", wire.encode(wire.design_message("controller", d.trigger))), 2)
    for p in event_plans:
        G_ref, g_ref = full_halfspaces_format3(d.A, d.Phi_p, d.Wset, d.N, p.lam)
        body = wire.decode("plan", wire.encode(wire.plan_message(0, 0, 0.0, p)), 2, 1)["plan"]
        q = wire.plan_from_wire(body, 2, 1, tables)  # the plant's side: λ* and the tables it got once
        for plan in (p, q):
            assert len(plan.G) == len(G_ref) == d.N - 1
            for a, b in zip(plan.G + plan.g, G_ref + g_ref):
                assert a.shape == b.shape and np.array_equal(a, b)


def test_lambda_zero_and_one_rebuild_the_format3_halfspaces(ch2_design):
    d = ch2_design
    for lam in (np.zeros(1), np.ones(1), np.array([0.3])):
        G_ref, g_ref = full_halfspaces_format3(d.A, d.Phi_p, d.Wset, d.N, lam)
        G, g = d.trigger.sets_of(lam).halfspaces()
        assert all(np.array_equal(a, b) for a, b in zip(G + g, G_ref + g_ref))


def test_tables_round_trip_through_their_dict_exactly():
    A, Phi, Wz = _triple_integrator()
    for route in (ROUTE_FACETS, ROUTE_GENERATORS):
        T = trigger_tables(A, Phi, Wz, 4, route=route)
        back = tables_from_dict(tables_to_dict(T))
        assert back.route == route and back.floats == T.floats
        for a, b in zip([*T.NA, *T.S, T.A, *T.gens], [*back.NA, *back.S, back.A, *back.gens]):
            assert np.array_equal(a, b)


# -- the route -----------------------------------------------------------------------------------
def test_the_facet_route_is_kept_in_2d_and_left_beyond_the_limit():
    A, Phi, Wz = _triple_integrator()
    assert trigger_tables(A, Phi, Wz, 4).route == ROUTE_FACETS  # 2·C(18, 2) = 306 candidates
    assert candidate_facets(3, 2 * 4 * 3) > 512
    assert trigger_tables(A, Phi, Wz, 5).route == ROUTE_GENERATORS


def test_the_generator_route_does_not_enumerate_facets():
    # n = 4, N = 10: 2·C(72, 3) = 119280 candidate facets; the tables are the generators
    rng = np.random.default_rng(3)
    A = np.eye(4) + 0.1 * rng.normal(size=(4, 4))
    Phi = [0.6 * np.eye(4) + 0.05 * rng.normal(size=(4, 4)) for _ in range(2)]
    T = trigger_tables(A, Phi, Zonotope(0.1 * np.eye(4), np.zeros(4)), 10)
    assert T.route == ROUTE_GENERATORS and T.floats == 16 + 2 * 4 * 9 * 4
    sets = T.sets_of(np.array([0.4]))
    assert sets.contains(3, np.zeros(4)) and not sets.contains(3, np.full(4, 10.0))


# -- the membership test against the exact rule -------------------------------------------------
def test_zonotope_membership_equals_vertex_enumeration_on_hand_made_zonotopes():
    rng = np.random.default_rng(0)
    for n, k in ((2, 3), (2, 7), (3, 4), (3, 9)):
        for _ in range(3):
            Z = rng.normal(size=(n, k))
            pinv = np.linalg.pinv(Z)
            for y in _points(rng, Z, 150):
                assert zonotope_contains(Z, pinv, y) == hull_contains(Z, y), (n, k, y)


def test_flat_zonotope_membership_is_exact():
    # W on one state only: the sets have no interior; points off their span are outside
    Z = np.array([[1.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
    pinv = np.linalg.pinv(Z)
    assert zonotope_contains(Z, pinv, np.array([1.2, 0.0, 0.0]))
    assert not zonotope_contains(Z, pinv, np.array([1.6, 0.0, 0.0]))
    assert not zonotope_contains(Z, pinv, np.array([0.1, 1e-6, 0.0]))


def test_both_routes_follow_the_exact_rule_on_the_thesis_design(ch2_design):
    d = ch2_design
    gen = trigger_tables(d.A, d.Phi_p, d.Wset, d.N, route=ROUTE_GENERATORS)
    rng = np.random.default_rng(1)
    for lam in (np.array([0.0]), np.array([0.37]), np.array([1.0])):
        facets, gens = d.trigger.sets_of(lam), gen.sets_of(lam)
        for i in range(1, d.N):
            S = np.hstack([np.linalg.matrix_power(d.Phi_p[0], l) @ d.Wset.G for l in range(1, i + 1)])
            for e in np.linalg.solve(d.A, _points(rng, S, 60).T).T:
                want = exact_rule(d.A, d.Phi_p, d.Wset, i, lam, e)
                assert facets.contains(i, e) == want and gens.contains(i, e) == want, (lam, i, e)


def test_both_routes_follow_the_exact_rule_in_3d():
    A, Phi, Wz = _triple_integrator()
    N = 4
    facets = trigger_tables(A, Phi, Wz, N, route=ROUTE_FACETS)
    gens = trigger_tables(A, Phi, Wz, N, route=ROUTE_GENERATORS)
    rng = np.random.default_rng(2)
    for lam in (np.array([0.0]), np.array([0.6]), np.array([1.0])):
        fs, gs = facets.sets_of(lam), gens.sets_of(lam)
        for i in range(1, N):
            S = np.hstack([np.linalg.matrix_power(Phi[1], l) @ Wz.G for l in range(1, i + 1)])
            for e in np.linalg.solve(A, _points(rng, S, 40).T).T:
                inside = hull_contains if i <= 2 else lp_feasible
                want = exact_rule(A, Phi, Wz, i, lam, e, inside)
                assert fs.contains(i, e) == want and gs.contains(i, e) == want, (lam, i, e)


def test_plan_tables_must_fit_the_plan():
    A, Phi, Wz = _triple_integrator()
    T = trigger_tables(A, Phi, Wz, 3)
    from controller.plan import Plan

    with pytest.raises(ValueError, match="threshold sets"):
        Plan(t=0, inputs=np.zeros((5, 1)), nominal=np.zeros((6, 3)), kind=TRIGGER_EVENT, trigger=T,
             lam=np.array([0.5]))
    with pytest.raises(ValueError, match="trigger tables"):
        Plan(t=0, inputs=np.zeros((3, 1)), nominal=np.zeros((4, 3)), kind=TRIGGER_EVENT, lam=np.array([0.5]))
    assert isinstance(T, TriggerTables)


def test_many_plans_half_spaces_at_once_are_each_plan_s_format3_half_spaces():
    """TriggerTables.step_halfspaces (the replay's overlays: every plan's set of one step at
    once, grouped by active blocks). Route: the former design block's half-spaces, plan by plan
    (full_halfspaces_format3). Two low gains on a 2-D double integrator, λ* drawn with blocks
    on and off (every active set occurs, λ = 0 and a λ at the 1e-12 threshold among them): the
    normals equal exactly, the offsets within 1e-15 of their scale (one matrix product against
    one vector product per plan: the last bit may differ)."""
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    gains = [lqr_gain(A, B, np.eye(2), r * np.eye(1)) for r in (1.0, 30.0, 500.0)]
    Phi = [A + B @ K for K in gains]
    Wz = Zonotope(np.diag([0.1, 0.05]), np.zeros(2))
    N = 4
    T = trigger_tables(A, Phi, Wz, N)
    assert T.route == ROUTE_FACETS and T.v == 2
    rng = np.random.default_rng(5)
    lam = rng.uniform(0.0, 0.5, (40, 2)) * rng.integers(0, 2, (40, 2))
    lam[:3] = [[0.0, 0.0], [1e-12, 0.2], [0.5, 0.5]]
    refs = [full_halfspaces_format3(A, Phi, Wz, N, row) for row in lam]
    seen = set()
    for i in range(1, N):
        covered = []
        for rows, G, g in T.step_halfspaces(i, lam):
            assert g.shape == (len(rows), G.shape[0])
            for j, b in enumerate(rows):
                G_ref, g_ref = refs[b]
                assert np.array_equal(G, G_ref[i - 1])
                assert np.allclose(g[j], g_ref[i - 1], rtol=0, atol=1e-15 * max(1.0, np.abs(g_ref[i - 1]).max()))
                seen.add(tuple(lam[b] > 1e-12))
            covered.extend(rows.tolist())
        assert sorted(covered) == list(range(len(lam)))
    assert seen == {(False, False), (True, False), (False, True), (True, True)}
    with pytest.raises(ValueError, match="no trigger set"):
        T.step_halfspaces(N, lam)
