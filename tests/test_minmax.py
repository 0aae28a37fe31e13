"""Linear self-triggered min-max MPC (chapter 3): exactness of the fast worst case and tables."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.gains import joint_terminal_design, terminal_weight_lmi
from controller.minmax import SelfTriggeredMinMaxMPC, choose_horizon
from controller.minmax_qp import HorizonSolution, cost_of_sequence, solve_all_rows_cvxpy, worst_case_cost
from controller.polytope import Polytope
from controller.settings import MinMaxSettings

A = np.array([[1.1, 1.0], [0.0, 1.3]])
B = np.array([[1.0], [1.0]])
Q, R = np.eye(2), np.eye(1)
X = Polytope.box([-30, -10], [30, 10])
U = Polytope.box([-5], [5])
V = Polytope.box([-0.2, -0.2], [0.2, 0.2])
N = 5


@pytest.fixture(scope="module")
def ctrl() -> SelfTriggeredMinMaxMPC:
    return SelfTriggeredMinMaxMPC.from_data(A, B, Q, R, X, U, V, N, settings=MinMaxSettings(beta=5.0))


def _vertex_sequences() -> list[np.ndarray]:
    Vv = V.vertices()
    return [np.array(s) for s in itertools.product(Vv, repeat=N)]


def test_fast_worst_case_equals_brute_force_over_all_vertex_sequences(ctrl):
    rng = np.random.default_rng(0)
    seqs = _vertex_sequences()
    assert len(seqs) == 4 ** N
    for _ in range(4):
        x = rng.uniform([-12, -5], [12, 5])
        for H in range(1, N + 1):
            c = rng.normal(scale=2.0, size=N)
            fast, _ = worst_case_cost(ctrl.tables[H], x, c)
            brute = max(cost_of_sequence(A, B, ctrl.K, Q, R, ctrl.P, N, H, 5.0, x, c, v) for v in seqs)
            assert fast == pytest.approx(brute, rel=1e-10, abs=1e-9)


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_optimal_worst_case_matches_clarabel_on_all_vertex_rows(ctrl, backend):
    c = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, V, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                               MinMaxSettings(beta=5.0, qp_backend=backend))
    rng = np.random.default_rng(1)
    for _ in range(6):
        x = rng.uniform([-15, -6], [15, 6])
        for sol in c.solve_all(x):
            ref = solve_all_rows_cvxpy(ctrl.tables[sol.H], x)
            assert sol.feasible == ref.feasible, (x, sol.H)
            if sol.feasible:
                assert sol.value == pytest.approx(ref.value, rel=1e-6, abs=1e-6)
                # the returned value is the exact worst case of the returned decision
                assert sol.value == pytest.approx(worst_case_cost(ctrl.tables[sol.H], x, sol.c)[0])


def test_tightened_constraints_equal_sampled_worst_cases(ctrl):
    rng = np.random.default_rng(2)
    seqs = np.array(_vertex_sequences())
    x = np.array([-8.0, 3.0])
    for H in range(1, N + 1):
        tab = ctrl.tables[H]
        c = rng.normal(size=N)
        # brute force: simulate every vertex sequence, collect states and inputs
        worst_rows = []
        states = np.zeros((len(seqs), N + 1, 2))
        inputs = np.zeros((len(seqs), N))
        for s, v in enumerate(seqs):
            xj = x.copy()
            states[s, 0] = xj
            for j in range(N):
                uj = c[j] if j < H else float((ctrl.K @ xj)[0]) + c[j]
                inputs[s, j] = uj
                xj = A @ xj + B[:, 0] * uj + v[j]
                states[s, j + 1] = xj
        for j in range(N + 1):
            if 1 <= j < N:
                worst_rows.append((states[:, j] @ X.H.T).max(axis=0) - X.h)
            elif j == N:
                worst_rows.append((states[:, j] @ ctrl.Xf.H.T).max(axis=0) - ctrl.Xf.h)
            if j < N:
                worst_rows.append((inputs[:, j:j + 1] @ U.H.T).max(axis=0) - U.h)
        brute = np.concatenate(worst_rows)
        tabled = tab.Ac @ c + tab.Ax @ x - tab.bc
        np.testing.assert_allclose(tabled, brute, atol=1e-9)


def test_terminal_lmi_gives_the_decrease_condition(ctrl):
    rng = np.random.default_rng(3)
    AK = A + B @ ctrl.K
    for _ in range(500):
        x = rng.normal(size=2) * 5
        v = rng.normal(size=2)
        lhs = (AK @ x + v) @ ctrl.P @ (AK @ x + v) - x @ ctrl.P @ x
        rhs = -(x @ Q @ x + (ctrl.K @ x) @ R @ (ctrl.K @ x)) + ctrl.sigma * v @ v
        assert lhs <= rhs + 1e-6 * (1 + abs(rhs))
    assert ctrl.sigma > 0


def test_terminal_set_is_robust_positively_invariant_and_admissible(ctrl):
    AK = A + B @ ctrl.K
    Vf = ctrl.Xf.vertices()
    for vf in Vf:
        for v in V.vertices():
            assert ctrl.Xf.contains(AK @ vf + v, tol=1e-7)
        assert U.contains(ctrl.K @ vf, tol=1e-7)
        assert X.contains(vf, tol=1e-7)


def test_h_rule_min_breaks_ties_towards_the_larger_h():
    sols = [HorizonSolution(H=1, feasible=True, value=3.0), HorizonSolution(H=2, feasible=True, value=2.0),
            HorizonSolution(H=3, feasible=True, value=2.0), HorizonSolution(H=4, feasible=False)]
    assert choose_horizon(sols, "min", 1e-9).H == 3


def test_h_rule_threshold_takes_the_largest_h_not_worse_than_h1():
    sols = [HorizonSolution(H=1, feasible=True, value=3.0), HorizonSolution(H=2, feasible=True, value=1.0),
            HorizonSolution(H=3, feasible=True, value=2.9), HorizonSolution(H=4, feasible=True, value=3.1)]
    assert choose_horizon(sols, "threshold", 1e-9).H == 3
    assert choose_horizon(sols, "min", 1e-9).H == 2


def test_unknown_h_rule_is_rejected_with_the_known_ones():
    with pytest.raises(ScenarioError, match="min, threshold, excess"):
        MinMaxSettings(h_rule="max")


def test_unknown_qp_backend_is_rejected():
    with pytest.raises(ScenarioError, match="daqp"):
        MinMaxSettings(qp_backend="cplex")


def test_beta_below_one_is_rejected():
    with pytest.raises(ScenarioError, match="beta"):
        MinMaxSettings(beta=0.5)


def test_plan_carries_h_star_inputs_and_nominal_states(ctrl):
    x = np.array([-10.0, 4.0])
    dec = ctrl.step(0, x)
    H = dec.plan.horizon
    N = ctrl.N
    assert dec.plan.kind == "scheduled" and dec.plan.status == "optimal"
    # H* open-loop inputs, then the nominal feedback part (applied only under delay or loss)
    assert dec.plan.inputs.shape == (N, 1) and dec.plan.nominal.shape == (N + 1, 2)
    np.testing.assert_allclose(dec.plan.nominal[0], x)
    for i in range(N):
        np.testing.assert_allclose(dec.plan.nominal[i + 1], A @ dec.plan.nominal[i] + B @ dec.plan.inputs[i])
    assert dec.extra["H"] == H
    assert H > 1  # a transient from [-10, 4]: the scheme skips samples here


def test_joint_design_of_k_and_p_gives_no_larger_sigma_and_the_decrease_condition(ctrl):
    K, P, sigma = joint_terminal_design(A, B, Q, R)
    assert sigma <= ctrl.sigma + 1e-6
    assert np.max(np.abs(np.linalg.eigvals(A + B @ K))) < 1
    _, sigma_fixed = terminal_weight_lmi(A, B, K, Q, R)
    assert sigma == pytest.approx(sigma_fixed, rel=1e-5)
    rng = np.random.default_rng(5)
    AK = A + B @ K
    for _ in range(300):
        x, v = rng.normal(size=2) * 5, rng.normal(size=2)
        lhs = (AK @ x + v) @ P @ (AK @ x + v) - x @ P @ x
        rhs = -(x @ Q @ x + (K @ x) @ R @ (K @ x)) + sigma * v @ v
        assert lhs <= rhs + 1e-5 * (1 + abs(rhs))


# -- the worst case without materialising V^N (branch and bound, bound, zonotopes) -------------
# Brute force is the independent route: every vertex (or sign) sequence simulated by
# cost_of_sequence, with no tables and no split of the cost.
TRIPLE_A = np.array([[1, .1, .005], [0, 1, .1], [0, 0, 1]])
TRIPLE_B = np.array([[.0001667], [.005], [.1]])


def _brute_force(ctrl, H, x, c, points):
    seqs = itertools.product(points, repeat=ctrl.N)
    return max(cost_of_sequence(ctrl.A, ctrl.B, ctrl.K, ctrl.Q, ctrl.R, ctrl.P, ctrl.N, H, ctrl.settings.beta,
                                x, c, np.array(v)) for v in seqs)


def _triple(V, N, **kw):
    X3 = Polytope.box([-5, -5, -5], [5, 5, 5])
    U3 = Polytope.box([-2], [2])
    return SelfTriggeredMinMaxMPC.from_data(TRIPLE_A, TRIPLE_B, np.eye(3), np.eye(1), X3, U3, V, N,
                                            settings=MinMaxSettings(beta=5.0, horizons=tuple(range(1, N + 1)), **kw))


def test_branch_and_bound_worst_case_equals_brute_force_in_2d(ctrl):
    bb = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, V, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                                MinMaxSettings(beta=5.0, enumerate_up_to=0))
    assert bb.worst_case_route == "branch and bound" and bb.tables[1].VGc is None
    rng = np.random.default_rng(10)
    for _ in range(3):
        x = rng.uniform([-12, -5], [12, 5]) * rng.choice([1.0, 0.02])
        for H in (1, 3, 5):
            c = rng.normal(scale=2.0, size=N) * rng.choice([1.0, 0.01])
            value, key = bb.oracles[H].maximise(c, x)
            exact = nominal(bb, H, x, c) + value
            assert exact == pytest.approx(_brute_force(bb, H, x, c, V.vertices()), rel=1e-10, abs=1e-9)


def nominal(ctrl, H, x, c):
    from controller.minmax_qp import nominal_cost

    return nominal_cost(ctrl.tables[H], x, c)


def test_branch_and_bound_worst_case_equals_brute_force_in_3d():
    V3 = Polytope.box([-0.01] * 3, [0.01] * 3)
    c3 = _triple(V3, 4, enumerate_up_to=0)
    rng = np.random.default_rng(11)
    for _ in range(2):
        x = rng.uniform(-1, 1, 3)
        for H in (1, 2, 4):
            c = rng.normal(scale=0.5, size=4)
            value, _ = c3.oracles[H].maximise(c, x)
            brute = _brute_force(c3, H, x, c, V3.vertices())
            assert nominal(c3, H, x, c) + value == pytest.approx(brute, rel=1e-10, abs=1e-12)


def test_bound_is_above_the_exact_worst_case_and_its_gap_is_reported(ctrl, capsys):
    bd = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, V, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                                MinMaxSettings(beta=5.0, worst_case_method="bound"))
    rng = np.random.default_rng(12)
    gaps = []
    for _ in range(20):
        x = rng.uniform([-12, -5], [12, 5]) * rng.choice([1.0, 0.05])
        for H in range(1, N + 1):
            c = rng.normal(scale=1.0, size=N) * rng.choice([1.0, 0.05])
            exact = worst_case_cost(ctrl.tables[H], x, c)[0]
            bound = nominal(bd, H, x, c) + bd.oracles[H].maximise(c, x)[0]
            assert bound >= exact - 1e-9 * max(1.0, abs(exact))
            gaps.append((bound - exact) / abs(exact))
    with capsys.disabled():
        print(f"\n  bound vs exact worst case (n=2, N=5): relative gap median {np.median(gaps):.2e}, max {max(gaps):.2e}")


def test_bound_route_keeps_the_exact_constraint_tightening(ctrl):
    bd = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, V, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                                MinMaxSettings(beta=5.0, worst_case_method="bound"))
    for H in range(1, N + 1):
        np.testing.assert_array_equal(bd.tables[H].bc, ctrl.tables[H].bc)
    dec = bd.step(0, np.array([-10.0, 4.0]))
    assert dec.plan.status == "optimal"
    # the reported value is the bound of the returned decision, never below its exact worst case
    H = dec.plan.horizon
    best = next(s for s in bd.last_solutions if s.H == H)
    assert best.value >= worst_case_cost(ctrl.tables[H], np.array([-10.0, 4.0]), best.c)[0] - 1e-9


def test_flat_zonotope_disturbance_worst_case_and_tightening_equal_brute_force(ctrl):
    from controller.polytope import Zonotope

    Vz = Zonotope(np.array([[0.2], [0.1]]), np.zeros(2))  # no interior: a segment
    zc = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, Vz, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                                MinMaxSettings(beta=5.0, enumerate_up_to=0))
    assert zc.vertex_sequences == 2 ** N
    corners = np.array([[0.2, 0.1], [-0.2, -0.1]])
    rng = np.random.default_rng(13)
    x = np.array([-8.0, 3.0])
    for H in (1, 3, 5):
        c = rng.normal(size=N)
        value, _ = zc.oracles[H].maximise(c, x)
        assert nominal(zc, H, x, c) + value == pytest.approx(_brute_force(zc, H, x, c, corners), rel=1e-10)
        # tightening: the worst constraint value over the sign sequences, simulated
        tab = zc.tables[H]
        worst = np.full(tab.bc.size, -np.inf)
        for v in itertools.product(corners, repeat=N):
            xj, rows = x.copy(), []
            for j in range(N):
                uj = c[j] if j < H else float((zc.K @ xj)[0]) + c[j]
                if j >= 1:
                    rows.append(X.H @ xj - X.h)
                rows.append(U.H @ [uj] - U.h)
                xj = A @ xj + B[:, 0] * uj + v[j]
            rows.append(zc.Xf.H @ xj - zc.Xf.h)
            worst = np.maximum(worst, np.concatenate(rows))
        np.testing.assert_allclose(tab.Ac @ c + tab.Ax @ x - tab.bc, worst, atol=1e-9)


def test_mapped_disturbance_e_w_as_a_zonotope_in_3d_is_exact_and_decides():
    from controller.polytope import Zonotope

    E = np.array([[0.0, 0.01], [0.0, 0.0], [0.02, 0.0]])  # E W, W a box in R^2: flat in R^3
    Vz = Zonotope(E, np.zeros(3))
    c3 = _triple(Vz, 4, enumerate_up_to=0)
    corners = np.array([E @ s for s in itertools.product((-1.0, 1.0), repeat=2)])
    x = np.array([0.5, -0.3, 0.2])
    rng = np.random.default_rng(14)
    for H in (1, 4):
        c = rng.normal(scale=0.5, size=4)
        value, _ = c3.oracles[H].maximise(c, x)
        assert nominal(c3, H, x, c) + value == pytest.approx(_brute_force(c3, H, x, c, corners), rel=1e-10)
    dec = c3.step(0, x)
    assert dec.plan.status == "optimal"


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_branch_and_bound_route_optimum_matches_clarabel_on_all_vertex_rows(ctrl, backend):
    bb = SelfTriggeredMinMaxMPC(A, B, Q, R, X, U, V, N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf,
                                MinMaxSettings(beta=5.0, qp_backend=backend, enumerate_up_to=0))
    rng = np.random.default_rng(15)
    for _ in range(3):
        x = rng.uniform([-15, -6], [15, 6])
        for sol in bb.solve_all(x):
            ref = solve_all_rows_cvxpy(ctrl.tables[sol.H], x)
            assert sol.feasible == ref.feasible
            if sol.feasible:
                assert sol.value == pytest.approx(ref.value, rel=1e-6, abs=1e-6)


def test_worst_case_option_is_parsed_once_and_checked():
    from controller.settings import MinMaxOptions

    opts = MinMaxOptions.from_mapping({"worst_case": "bound", "max_vertex_sequences": 5000}, "ch3-self", 5, 2, 1, False)
    assert opts.settings.worst_case_method == "bound" and opts.settings.max_vertex_sequences == 5000
    with pytest.raises(ScenarioError, match="options.worst_case"):
        MinMaxOptions.from_mapping({"worst_case": "sampled"}, "ch3-self", 5, 2, 1, False)
    with pytest.raises(ScenarioError, match="options.max_vertex_sequences"):
        MinMaxSettings(max_vertex_sequences=1.5)


def test_a_box_w_through_e_is_the_zonotope_with_generators_e_diag_half_widths():
    from types import SimpleNamespace

    from controller.minmax import disturbance_set
    from controller.polytope import Zonotope

    E = np.array([[1.0], [0.5]])
    Vz = disturbance_set(SimpleNamespace(W=Polytope.box([-0.1], [0.3]), E=E))
    assert isinstance(Vz, Zonotope)
    np.testing.assert_allclose(Vz.G, [[0.2], [0.1]])
    np.testing.assert_allclose(Vz.c, [0.1, 0.05])
    assert disturbance_set(SimpleNamespace(W=V)) is V
