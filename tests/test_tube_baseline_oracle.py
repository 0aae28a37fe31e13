"""The tube self-triggered baseline's region of attraction, from its own definition.

Route (independent of :mod:`controller.minmax_qp` and of the min-max class): the policy is
simulated step by step — u_j = c_j while open loop (j < H), u_j = K x_j + c_j afterwards,
x_{j+1} = A x_j + B u_j + v_j — to get each constraint as a linear function of (x, c, v);
"for every disturbance" is enforced by the largest disturbance term over all 4^N vertex
sequences of V (brute force, no support functions); the feasible set of each H is projected
onto x by support LPs in 360 directions, and the union over H = 1..N is rasterised. The
inputs taken from the controller are only what the definition is built on: K, X_f, the sets.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from controller.registry import build_controller
from controller.scenario import builtin
from recordings.report_ch3 import region_of_attraction_areas

DIRECTIONS = 360


@pytest.fixture(scope="module")
def tube():
    return build_controller(builtin("ch3-tube-self"))


def prediction_rows(A, B, K, N, H):
    """Affine maps of (x, c, v) -> x_j (j = 0..N) and u_j (j < N), by simulating unit inputs."""
    n, m = B.shape
    dim = n + N * m + N * n

    def simulate(z):
        x, c, v = z[:n], z[n:n + N * m].reshape(N, m), z[n + N * m:].reshape(N, n)
        xs, us = [x], []
        for j in range(N):
            u = c[j] + (K @ xs[-1] if j >= H else 0.0)
            us.append(u)
            xs.append(A @ xs[-1] + B @ u + v[j])
        return np.array(xs), np.array(us)

    basis = np.eye(dim)
    cols = [simulate(basis[k]) for k in range(dim)]  # linear (no constant term): columns of the map
    X = np.stack([c[0] for c in cols], axis=-1)  # (N+1, n, dim)
    U = np.stack([c[1] for c in cols], axis=-1)  # (N, m, dim)
    return X, U


def feasible_polygon(tube, H, vertex_sequences):
    A, B, K, N = tube.A, tube.B, tube.K, tube.N
    n, m = B.shape
    X, U = prediction_rows(A, B, K, N, H)
    rows, rhs = [], []

    def robust(a_xc, a_v, b):
        # a_xc (x, c) + a_v v <= b for every vertex sequence v: the worst one by brute force
        rows.append(a_xc)
        rhs.append(b - np.max(vertex_sequences @ a_v))

    split = n + N * m
    for j in range(1, N + 1):
        S = tube.X if j < N else tube.Xf
        for a, b in zip(S.H, S.h):
            row = a @ X[j]
            robust(row[:split], row[split:], b)
    for j in range(N):
        for a, b in zip(tube.U.H, tube.U.h):
            row = a @ U[j]
            robust(row[:split], row[split:], b)
    for a, b in zip(tube.X.H, tube.X.h):  # x_0 = x itself
        rows.append(np.concatenate([a, np.zeros(N * m)]))
        rhs.append(b)
    A_ub, b_ub = np.array(rows), np.array(rhs)
    pts = []
    for th in np.linspace(0, 2 * np.pi, DIRECTIONS, endpoint=False):
        obj = np.zeros(split)
        obj[:2] = -np.array([np.cos(th), np.sin(th)])
        res = linprog(obj, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * split, method="highs")
        if res.status == 2:
            return None
        assert res.status == 0, res.message
        pts.append(res.x[:2])
    return ConvexHull(np.array(pts))


def test_the_tube_baselines_region_is_the_union_over_h_of_its_robustly_feasible_sets(tube):
    """Route: module docstring. The union's area on a 0.05 grid against ours (1016.02 in
    docs/chapter3.md, printed to 0.01): both are inner polygons of support points (ours 180
    directions, the oracle 360) and the grid errs on boundary cells. Measured: 1016.025 on this
    grid, 1016.020 on a 0.025 grid, the same with 720 directions; ours 1016.0224. Tolerance 0.05
    (docs' rounding plus the grid's error)."""
    V = tube.V.vertices()
    seqs = np.array([np.concatenate(s) for s in itertools.product(V, repeat=tube.N)])  # (4^N, N n)
    hulls = [h for h in (feasible_polygon(tube, H, seqs) for H in tube.settings.horizons) if h is not None]
    assert hulls
    step = 0.05
    xs, ys = np.meshgrid(np.arange(-30, 30, step) + step / 2, np.arange(-10, 10, step) + step / 2)
    P = np.stack([xs.ravel(), ys.ravel()], axis=1)
    inside = np.zeros(len(P), dtype=bool)
    for h in hulls:
        inside |= np.all(P @ h.equations[:, :2].T + h.equations[:, 2] <= 1e-9, axis=1)
    area = inside.sum() * step ** 2
    ours = region_of_attraction_areas(tube)
    assert area == pytest.approx(1016.02, abs=0.05)
    assert area == pytest.approx(ours["tube_self"], abs=0.05)
