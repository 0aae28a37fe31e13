"""Chapter 2 by independent routes: tube tables by brute force, Jp by hand, Fig. 2.1's areas.

Each expected value here is computed without the project's set code: supports of Minkowski
sums as sums of maxima over W's vertices (the definition h_{S⊕T} = h_S + h_T with each term
a maximum over four vertices), invariant sets as the plain Kolmanovsky–Gilbert intersection
of a fixed number of preimages handed to qhull (no LP redundancy removal, no zonotope
formulas), areas by qhull's hull volume or by rasterising a union of slices.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection

from controller.interpolation_design import design
from controller.scenario import builtin
from recordings.metrics import performance_index
from recordings.report_ch2 import design_report

# The thesis' example (2.44): A, B, the gains and the sets, written out again by hand.
A = np.array([[1.1, 1.0], [0.0, 1.3]])
B = np.array([[1.0], [1.0]])
W_VERTICES = np.array(list(itertools.product([-0.2, 0.2], repeat=2)))
HX = np.vstack([np.eye(2), -np.eye(2)])
hX = np.array([30.0, 10.0, 30.0, 10.0])
HU = np.array([[1.0], [-1.0]])
hU = np.array([5.0, 5.0])
K1 = np.array([[-0.0333, -0.4527]])
# Enough preimages for the recursion to have converged: the slowest closed loop here has
# spectral radius 0.96, so 0.96^150 ≈ 2e-3 of the tightening is left out at worst and every
# row past about k = 60 is redundant (checked: 150 and 200 give the same sets to 1e-9).
DEPTH = 150


@pytest.fixture(scope="module")
def d():
    return design(builtin("ch2-event"))


@pytest.fixture(scope="module")
def ours(d):
    """Our areas of Fig. 2.1 (``ncs design``), computed once."""
    return design_report(d)["terminal_region_areas"]


def brute_support(Phi: np.ndarray, j: int, direction: np.ndarray) -> float:
    """h_{F_j}(a) for F_j = ⊕_{i<j} Φ^i W: the sum over i of the largest a'Φ^i w over W's vertices."""
    total, M = 0.0, np.eye(Phi.shape[0])
    for _ in range(j):
        total += float(np.max(W_VERTICES @ (M.T @ direction)))
        M = Phi @ M
    return total


def test_state_and_input_tube_tables_equal_brute_force_over_the_vertices_of_w(d):
    """Route: h_{F^p_j}(H_X[r]) and h_{F^p_j}(K_p' H_U[r]) as sums of vertex maxima (2.6)."""
    for p, K in enumerate(d.K):
        Phi = A + B @ K
        for j in range(d.N + 1):
            want_x = [brute_support(Phi, j, a) for a in HX]
            want_u = [brute_support(Phi, j, (a @ K).ravel()) for a in HU]
            assert np.allclose(d.hX[p, j], want_x, atol=1e-12), (p, j)
            assert np.allclose(d.hU[p, j], want_u, atol=1e-12), (p, j)


def test_the_newest_disturbance_term_is_in_the_state_tightening(d):
    """Route: F_j ⊕ Φ^j W = F_{j+1}, so each step adds exactly the support of Φ^j W.

    A table that lost its newest term would repeat the previous step's increment.
    """
    for p, K in enumerate(d.K):
        Phi = A + B @ K
        for j in range(d.N):
            step = [float(np.max(W_VERTICES @ (np.linalg.matrix_power(Phi, j).T @ a))) for a in HX]
            assert np.allclose(d.hX[p, j + 1] - d.hX[p, j], step, atol=1e-12)


def test_terminal_tightening_tables_equal_brute_force(d):
    """Route: the x-block (hZ0) and p-block (hZp) of every facet of Z_f, by vertex maxima."""
    Hf = d.Zf.H
    for p, K in enumerate(d.K):
        Phi = A + B @ K
        want0 = [brute_support(Phi, d.N, row[:2]) for row in Hf]
        assert np.allclose(d.hZ0[p], want0, atol=1e-12)
        if p:
            wantp = [brute_support(Phi, d.N, row[2 * p:2 * p + 2]) for row in Hf]
            assert np.allclose(d.hZp[p], wantp, atol=1e-12)


def test_jp_of_a_three_step_trajectory_by_hand():
    """Route: x'Qx + u'Ru summed by hand over t = 0, 1, 2 and divided by T = 3.

    x = [1, 2], [0, -1], [3, 0] (x(3) = [9, 9] is not counted), u = 1, -2, 0.5, Q = diag(1, 2),
    R = 4: (1 + 8 + 4) + (0 + 2 + 16) + (9 + 0 + 1) = 41, Jp = 41 / 3.
    """
    x = np.array([[1.0, 2.0], [0.0, -1.0], [3.0, 0.0], [9.0, 9.0]])
    u = np.array([[1.0], [-2.0], [0.5]])
    assert performance_index(x, u, np.diag([1.0, 2.0]), np.array([[4.0]])) == pytest.approx(41.0 / 3.0, abs=1e-12)


def kg_halfspaces(Phi: np.ndarray, H: np.ndarray, h: np.ndarray, dist_vertices: np.ndarray) -> np.ndarray:
    """Rows [H Φ^k, -(h - h_{F_k}(H'))] for k < DEPTH, as qhull's halfspaces (A x + b <= 0)."""
    rows, offs = [], []
    M = np.eye(Phi.shape[0])
    tight = np.zeros(H.shape[0])
    for _ in range(DEPTH):
        rows.append(H @ M)
        offs.append(h - tight)
        tight = tight + np.max((H @ M) @ dist_vertices.T, axis=1)
        M = Phi @ M
    return np.hstack([np.vstack(rows), -np.concatenate(offs)[:, None]])


def hull_volume(halfspaces: np.ndarray, dim: int) -> tuple[float, np.ndarray]:
    """Volume and vertices of {x : A x + b <= 0}, which contains the origin in its interior."""
    pts = HalfspaceIntersection(halfspaces, np.zeros(dim)).intersections
    hull = ConvexHull(pts)
    return float(hull.volume), pts


@pytest.mark.parametrize("p, readme", [(0, 260.0), (1, 502.7)])
def test_the_terminal_region_of_one_gain_has_the_area_readme_prints(d, ours, p, readme):
    """Route: maximal RPI set of x+ = (A + B K_p) x + w in {x ∈ X, K_p x ∈ U} as DEPTH preimages
    handed to qhull; its area by qhull. README rounds to 0.1 (tolerance 0.05); ours to 1e-6."""
    K = d.K[p]
    H = np.vstack([HX, HU @ K])
    h = np.concatenate([hX, hU])
    area, _ = hull_volume(kg_halfspaces(A + B @ K, H, h, W_VERTICES), 2)
    assert area == pytest.approx(readme, abs=0.05)
    assert area == pytest.approx(ours[f"K{p}"], abs=1e-6)


def augmented_oracle(d):
    """Z_f of (2.9) rebuilt from its definition: z = (x, x_1), z+ = Φ z + (w, λ_1 w)."""
    K0 = d.K[0]
    Phi = np.block([[A + B @ K0, B @ (K1 - K0)], [np.zeros((2, 2)), A + B @ K1]])
    Hy = np.block([[HX, np.zeros((4, 2))], [HU @ K0, HU @ (K1 - K0)]])
    hy = np.concatenate([hX, hU])
    dist = np.array([np.concatenate([a, b]) for a in W_VERTICES for b in W_VERTICES])  # W × W
    return kg_halfspaces(Phi, Hy, hy, dist)


def test_the_projection_of_zf_has_the_area_readme_prints(d, ours):
    """Route: Z_f ⊂ R^4 as DEPTH preimages to qhull, its vertices projected onto x, qhull's area.
    README rounds to 0.1 (tolerance 0.05); ours (vertex enumeration of our Z_f) to 1e-6."""
    _, V = hull_volume(augmented_oracle(d), 4)
    area = ConvexHull(V[:, :2]).volume
    assert area == pytest.approx(1048.3, abs=0.05)
    assert area == pytest.approx(ours["projection"], abs=1e-6)


def test_the_interpolation_region_has_the_area_readme_prints(d, ours):
    """Route: x is in {x : ∃ λ ∈ [0, 1], (x, λx) ∈ Z_f} iff the interval of λ that each facet
    of Z_f allows (a linear inequality in λ for fixed x) meets [0, 1]: decided exactly at the
    centres of a 0.1 grid over X, with Z_f's facets from qhull's hull of the oracle's vertices.

    Only the grid's boundary cells err (0.1, 0.05 and 0.025 grids give 801.58, 801.565 and
    801.58); README's 801.6 is checked to 0.1 and ours (the
    inner polygon of a radial LP in 1440 directions) to 0.5.
    """
    _, V = hull_volume(augmented_oracle(d), 4)
    # rows [a, c] with a'z + c <= 0 on the hull; qhull splits each facet into simplices
    eq = np.unique(np.round(ConvexHull(V).equations, 9), axis=0)
    H0, H1, b = eq[:, :2], eq[:, 2:4], eq[:, 4]
    step = 0.1
    xs, ys = np.meshgrid(np.arange(-30, 30, step) + step / 2, np.arange(-10, 10, step) + step / 2)
    P = np.stack([xs.ravel(), ys.ravel()], axis=1)
    s = -(P @ H0.T + b)          # facet r: (H1[r] x) λ <= s_r
    c = P @ H1.T
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = s / c
    lo = np.max(np.where(c < -1e-12, ratio, 0.0), axis=1).clip(min=0.0)
    hi = np.min(np.where(c > 1e-12, ratio, 1.0), axis=1).clip(max=1.0)
    flat_ok = np.all((np.abs(c) > 1e-12) | (s >= -1e-12), axis=1)
    area = np.count_nonzero((lo <= hi) & flat_ok) * step ** 2
    assert area == pytest.approx(801.6, abs=0.1)
    assert area == pytest.approx(ours["interpolated"], abs=0.5)
