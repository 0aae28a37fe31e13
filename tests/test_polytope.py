"""Set operations against brute force (sampling, vertices)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.polytope import Polytope, Zonotope, box_as_zonotope

floats = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)


def random_zonotope(seed: int, n: int = 2, q: int = 3) -> Zonotope:
    rng = np.random.default_rng(seed)
    return Zonotope(rng.normal(size=(n, q)), rng.normal(size=n) * 0.1)


def directions(seed: int, k: int = 40, n: int = 2) -> np.ndarray:
    D = np.random.default_rng(seed).normal(size=(k, n))
    return D / np.linalg.norm(D, axis=1, keepdims=True)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_zonotope_support_equals_max_over_its_vertices(seed):
    Z = random_zonotope(seed)
    D = directions(seed)
    V = Z.vertices()
    assert np.allclose(Z.support(D), (D @ V.T).max(axis=1), atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_zonotope_h_representation_is_exact(seed):
    Z = random_zonotope(seed)
    P = Z.to_polytope()
    D = directions(seed + 1)
    assert np.allclose(P.support(D), Z.support(D), atol=1e-7)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_minkowski_sum_support_is_sum_of_supports(seed):
    A = random_zonotope(seed).to_polytope()
    B = random_zonotope(seed + 7).to_polytope()
    S = A.minkowski_sum(B)
    D = directions(seed + 2)
    assert np.allclose(S.support(D), A.support(D) + B.support(D), atol=1e-7)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_pontryagin_difference_by_sampling(seed):
    rng = np.random.default_rng(seed)
    X = Polytope.box([-3, -2], [3, 2])
    S = Zonotope(rng.normal(size=(2, 2)) * 0.3, np.zeros(2))
    D = X.pontryagin_diff(S)
    Vs = S.vertices()
    for x in rng.uniform([-3, -2], [3, 2], size=(200, 2)):
        inside_all = all(X.contains(x + s, tol=1e-9) for s in Vs)
        # x ∈ X ⊖ S iff x + s ∈ X for every s ∈ S (enough: every vertex of S, X convex)
        assert D.contains(x, tol=1e-9) == inside_all


def test_pontryagin_difference_of_an_asymmetric_set_by_hand():
    """Issue 32's blind spot: S centred at 0 is symmetric, so S.support(-H) passed for S.support(H).
    Route: by hand, X = [-3, 3] x [-2, 2] and S the triangle (0, 0), (1, 0), (0, 1): x + s stays
    in X for every s in S iff x1 + 1 <= 3, x1 >= -3, x2 + 1 <= 2 and x2 >= -2, so X ⊖ S is the
    box [-3, 2] x [-2, 1] (with -S it would be [-2, 3] x [-1, 2])."""
    X = Polytope.box([-3, -2], [3, 2])
    S = Polytope.from_vertices(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    D = X.pontryagin_diff(S)
    E = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    assert np.allclose(D.support(E), [2.0, 3.0, 1.0, 2.0], atol=1e-9)
    assert D.contains(np.array([-2.9, -1.9])) and not D.contains(np.array([2.5, 0.0]))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_pontryagin_difference_of_an_off_centre_zonotope_by_sampling(seed):
    """Route: the definition checked point by point with numpy (x + every vertex of S in X),
    for zonotopes whose centre is off the origin (not symmetric about 0)."""
    rng = np.random.default_rng(seed)
    X = Polytope.box([-3, -2], [3, 2])
    S = Zonotope(rng.normal(size=(2, 2)) * 0.3, rng.uniform(0.2, 0.8, size=2) * rng.choice([-1, 1], size=2))
    D = X.pontryagin_diff(S)
    Vs = S.vertices()
    for x in rng.uniform([-3, -2], [3, 2], size=(200, 2)):
        inside_all = bool(np.all(X.H @ (x[:, None] + Vs.T) <= X.h[:, None] + 1e-9))
        assert D.contains(x, tol=1e-9) == inside_all


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_preimage_and_image_membership(seed):
    rng = np.random.default_rng(seed)
    P = random_zonotope(seed).to_polytope()
    M = rng.normal(size=(2, 2)) + 2 * np.eye(2)
    pre = P.preimage(M)
    img = P.linear_map(M)
    for x in rng.normal(size=(100, 2)) * 2:
        assert pre.contains(x) == P.contains(M @ x)
        assert img.contains(M @ x, tol=1e-7) or not P.contains(x, tol=-1e-7)


def test_redundancy_removal_keeps_the_set():
    P = Polytope.box([-1, -1], [1, 1])
    extra = Polytope(np.array([[1.0, 1.0], [1.0, 0.0]]), np.array([5.0, 2.0]))
    Q = P.intersect(extra).minimal()
    assert Q.H.shape[0] == 4
    assert np.isclose(Q.volume(), 4.0)


def test_box_detected_as_zonotope():
    Z = box_as_zonotope(Polytope.box([-0.2, -0.1], [0.2, 0.1]))
    assert Z is not None and np.allclose(np.abs(Z.G).sum(axis=1), [0.2, 0.1])
    tilted = Polytope(np.array([[1.0, 1.0], [-1, -1], [1, -1], [-1, 1]]), np.ones(4))
    assert box_as_zonotope(tilted) is None


def test_vertices_and_volume_of_a_triangle():
    T = Polytope.from_vertices(np.array([[0, 0], [2, 0], [0, 1]]))
    assert np.isclose(T.volume(), 1.0)
    assert len(T.vertices()) == 3


def _duplicates_by_loop(P: Polytope, tol: float = 1e-9) -> Polytope:
    """The former O(r²) loop of np.allclose: the reference for the vectorised version."""
    Q = P.normalized()
    data = np.hstack([Q.H, Q.h[:, None]])
    keep: list[int] = []
    for i, row in enumerate(data):
        if not any(np.allclose(row, data[j], atol=tol) for j in keep):
            keep.append(i)
    return Polytope(Q.H[keep], Q.h[keep])


def test_vectorised_duplicate_removal_equals_the_loop():
    rng = np.random.default_rng(5)
    H = rng.standard_normal((60, 3))
    H = np.vstack([H, H[:20] * 2.0, H[5:9] + 1e-12])  # scaled and nearly equal copies
    P = Polytope(H, np.ones(len(H)) * np.concatenate([np.ones(60), 2 * np.ones(20), np.ones(4)]))
    a, b = P.without_duplicate_rows(), _duplicates_by_loop(P)
    assert np.array_equal(a.H, b.H) and np.array_equal(a.h, b.h)


def test_minimal_equals_one_lp_per_row():
    # reference: scipy's linprog on every row with that row relaxed (the textbook test)
    from scipy.optimize import linprog

    rng = np.random.default_rng(7)
    for n in (2, 3, 5):
        H = rng.standard_normal((80, n))
        h = rng.uniform(0.5, 2.0, 80)
        P = Polytope(H, h).without_duplicate_rows()
        keep = []
        for i in range(len(P.h)):
            hi = P.h.copy()
            hi[i] += 1.0
            res = linprog(-P.H[i], A_ub=P.H, b_ub=hi, bounds=[(None, None)] * n, method="highs")
            keep.append(res.status != 0 or -res.fun > P.h[i] + 1e-9)
        M = P.minimal()
        # minimal() normalises the rows once more: equal up to the last bit of that division
        assert M.H.shape == P.H[keep].shape
        assert np.allclose(M.H, P.H[keep], rtol=0, atol=1e-14) and np.allclose(M.h, P.h[keep], rtol=0, atol=1e-14)
