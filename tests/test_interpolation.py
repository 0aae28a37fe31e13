"""Chapter 2 offline design and online problem, against the thesis and independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from controller.gains import lmi_residual
from controller.interpolation import InterpolationMPC, solve_qp_cvxpy
from controller.interpolation_design import THESIS_P, THESIS_SIGMA, augmented_system, design
from controller.polytope import Polytope, Zonotope


def test_k0_is_the_lqr_gain_printed_in_the_thesis(ch2_design, ch2_scenario):
    """Routes: the thesis' printed K_0 (2.44), to its 4 decimals (tolerance 5e-5); and the
    Riccati difference equation iterated to its fixed point in plain numpy (not scipy's
    solve_discrete_are, which lqr_gain uses), to 1e-9."""
    assert np.allclose(ch2_design.K[0], [[-0.4991, -0.9546]], atol=5e-5)
    s = ch2_scenario
    A, B, Q, R = s.A, s.B, s.Q, s.R
    P = Q.copy()
    for _ in range(10_000):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_next = Q + A.T @ P @ A + A.T @ P @ B @ K
        if np.max(np.abs(P_next - P)) < 1e-13 * np.max(np.abs(P)):
            break
        P = P_next
    assert np.allclose(ch2_design.K[0], K, atol=1e-9)


def test_sigma_reproduces_the_thesis(ch2_design):
    # (2.46): σ = 8186.2 printed to one decimal; σ is unique (P is not): 0.05 + solver accuracy.
    assert abs(ch2_design.sigma - THESIS_SIGMA) < 0.1


def test_solved_p_satisfies_the_lmi_and_the_printed_p_violates_it_by_rounding(ch2_design):
    d = ch2_design
    n = d.n
    Sx = np.hstack([np.eye(n), np.zeros((n, n * d.v))])
    Qbar = Sx.T @ d.Q @ Sx
    KK = np.hstack([d.K[0], d.K[1] - d.K[0]])
    Rbar = KK.T @ d.R @ KK
    assert lmi_residual(d.P, d.sigma, d.Phi, Qbar, Rbar) > -1e-6 * np.abs(d.P).max()
    # SPEC: the printed P (4-5 significant digits) makes the LMI slightly indefinite.
    assert lmi_residual(THESIS_P, THESIS_SIGMA, d.Phi, Qbar, Rbar) < 0


def test_augmented_system_reproduces_the_interpolated_closed_loop(ch2_scenario, ch2_design):
    d = ch2_design
    rng = np.random.default_rng(0)
    x, lam, w = rng.normal(size=2), 0.3, rng.normal(size=2) * 0.1
    z = np.concatenate([x, lam * x])
    z_next = augmented_system(d.A, d.B, d.K) @ z + np.concatenate([w, lam * w])
    u = (1 - lam) * d.K[0] @ x + lam * d.K[1] @ x  # (2.4)-(2.5)
    assert np.allclose(z_next[:2], d.A @ x + d.B @ u + w)


def random_states(design_, count, seed):
    rng = np.random.default_rng(seed)
    return [rng.uniform([-30, -10], [30, 10]) for _ in range(count)]


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_plumbing_qp_solution_equals_cvxpy_on_random_feasible_states(ch2_scenario, solver):
    """Plumbing: cvxpy is fed the same QP data, so this checks the solvers, not the formula;
    the formula's tables are checked by brute force in tests/test_oracles_ch2.py."""
    d = design(ch2_scenario.replace(options={"qp_solver": solver}))
    ctrl = InterpolationMPC(d)
    compared = 0
    for x in random_states(d, 150, 1):
        status, lam_ref, val_ref = solve_qp_cvxpy(ctrl._template.at(x))
        st, lam, val, _ = ctrl.solve(x)
        if lam_ref is None:
            assert lam is None, f"cvxpy says {status} at {x}, {solver} found a solution"
            continue
        compared += 1
        assert lam is not None, f"{solver} failed ({st}) where cvxpy solved at {x}"
        # Issue 2: equal to 1e-6 in λ (a scalar in [0, 1]); values relative to their size.
        assert abs(lam[0] - lam_ref[0]) < 1e-6
        assert abs(val - val_ref) <= 1e-6 * max(1.0, abs(val_ref))
    assert compared > 30


def test_literal_terminal_reading_makes_the_thesis_x0_infeasible(ch2_scenario):
    # SPEC: read literally, (2.13h) with the Cartesian tightening makes x(0) infeasible.
    literal = InterpolationMPC(design(ch2_scenario.replace(options={"terminal_reading": "literal"})))
    status, lam, _, _ = literal.solve(ch2_scenario.x0)
    assert lam is None and "infeasible" in status
    plan = literal.step(0, ch2_scenario.x0).plan
    assert plan.status == "fallback" and "literal" in plan.note
    default = InterpolationMPC(design(ch2_scenario))
    assert default.solve(ch2_scenario.x0)[1] is not None


def trigger_set_by_definition(d, lam: float, i: int) -> Polytope:
    """T_i of (2.17), built with general polytope operations (vertex sums, support functions).

    T_i = 𝒜^{-1}(F0_{i+1}(Λ) ⊖ (W × λ W)),  F0_{i+1} = (⊕_p λ_p F^p_{i+1}) × λ F^1_{i+1}.
    """
    W = d.Wset

    def F(p, j, scale):
        Z = Zonotope(np.hstack([np.linalg.matrix_power(d.Phi_p[p], l) @ W.G for l in range(j)]), np.zeros(2))
        return Polytope.from_vertices(scale * Z.vertices())

    x_block = F(0, i + 1, 1 - lam).minkowski_sum(F(1, i + 1, lam))
    p_block = F(1, i + 1, lam)
    prod = x_block.cartesian(p_block)
    Wprod = Polytope.from_vertices(W.vertices()).cartesian(Polytope.from_vertices(lam * W.vertices()))
    diff = prod.pontryagin_diff(Wprod)
    calA = np.kron(np.eye(2), d.A)
    return diff.preimage(calA)


def test_trigger_halfspaces_agree_with_the_set_definition(ch2_design, ch2_scenario):
    d = ch2_design
    ctrl = InterpolationMPC(d)
    plan = ctrl.step(0, ch2_scenario.x0).plan
    lam = float(plan.lam[0])
    rng = np.random.default_rng(3)
    agree = inside = 0
    for i in range(1, d.N):
        T = trigger_set_by_definition(d, lam, i)
        scale = np.abs(np.linalg.inv(d.A) @ Zonotope(d.Wset.G, np.zeros(2)).vertices().T).max() * i
        for e in rng.uniform(-scale, scale, size=(300, 2)):
            by_definition = T.contains(np.concatenate([e, lam * e]), tol=1e-9)
            assert plan.deviation_inside(i, e) == by_definition, (i, e)
            agree += 1
            inside += by_definition
    assert 0 < inside < agree  # both outcomes were exercised


def test_trigger_needs_no_mpc_code_only_halfspaces(ch2_design, ch2_scenario):
    plan = InterpolationMPC(ch2_design).step(0, ch2_scenario.x0).plan
    assert plan.kind == "event" and plan.horizon == ch2_design.N
    assert len(plan.G) == len(plan.g) == ch2_design.N - 1
    assert all(G.shape[1] == 2 and G.shape[0] == g.shape[0] for G, g in zip(plan.G, plan.g))


def test_plans_are_a_deterministic_function_of_the_measurement(ch2_design, ch2_scenario):
    a, b = InterpolationMPC(ch2_design), InterpolationMPC(ch2_design)
    for x in random_states(ch2_design, 20, 5):
        a.step(0, x)
    pa, pb = a.step(7, ch2_scenario.x0).plan, b.step(7, ch2_scenario.x0).plan
    assert np.array_equal(pa.inputs, pb.inputs) and np.array_equal(pa.lam, pb.lam)


def test_thesis_p_option_uses_the_printed_matrix(ch2_scenario):
    d = design(ch2_scenario.replace(options={"P_source": "thesis"}))
    assert np.array_equal(d.P, THESIS_P) and d.sigma == THESIS_SIGMA


def _two_low_gains(tmp_path):
    """ch2-event with a second low gain (v = 2): the template's stacking over p is exercised."""
    from controller.scenario import load_scenario

    f = tmp_path / "two-low-gains.toml"
    f.write_text('base = "ch2-event"\ngains = ["lqr", [[-0.0333, -0.4527]], [[-0.2, -0.6]]]\n'
                 'Gamma = 20000.0\n')
    return load_scenario(str(f))


@pytest.mark.parametrize("which", ["ch2-event", "two-low-gains", "triple-integrator"])
def test_the_qp_at_a_state_is_2_13_written_out_term_by_term(ch2_scenario, tmp_path, which):
    """Route: (2.13) transcribed row by row in plain loops -- x_p(j) = Φ_p^j x stepped one
    matrix at a time, each constraint family (2.13f-h) summed over p with λ_0 = 1 - Σλ, the
    cost z'Pz + Λ'ΓΛ with z = (x, λ_1 x, ..., λ_v x) -- against the template's stacked products
    (``QPTemplate.at``), compared as values of the objective and of every constraint row at
    random Λ. Tolerance 1e-9 relative: the same sums in another order."""
    from pathlib import Path

    from controller.interpolation import QPTemplate
    from controller.scenario import load_scenario

    scn = {"ch2-event": lambda: ch2_scenario, "two-low-gains": lambda: _two_low_gains(tmp_path),
           "triple-integrator": lambda: load_scenario(str(Path(__file__).parent / "systems" / "triple-integrator.toml"))}[which]()
    d = design(scn)
    tpl = QPTemplate(d)
    n, v, N = d.n, d.v, d.N
    tight = d.terminal_reading != "none"
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(size=n) * 3.0  # the QP is compared as a function of x: feasible or not
        qp = tpl.at(x)
        for _ in range(5):
            lam = rng.dirichlet(np.ones(v + 1))[1:] * rng.uniform(0.2, 1.0)
            w = np.concatenate([[1 - lam.sum()], lam])  # λ_0, λ_1..λ_v
            xp = [[x] for _ in range(v + 1)]
            for p in range(v + 1):
                for _ in range(N):
                    xp[p].append(d.Phi_p[p] @ xp[p][-1])
            lhs, rhs = [], []
            for j in range(N):
                lhs.append(sum(w[p] * (d.X.H @ xp[p][j] + d.hX[p, j]) for p in range(v + 1)))
                rhs.append(d.X.h)
                lhs.append(sum(w[p] * (d.U.H @ (d.K[p] @ xp[p][j]) + d.hU[p, j]) for p in range(v + 1)))
                rhs.append(d.U.h)
            term = np.zeros(d.Zf.H.shape[0])
            for p in range(v + 1):
                zN = d.Zf.H[:, :n] @ xp[p][N] + (d.Zf.H[:, p * n:(p + 1) * n] @ xp[p][N] if p else 0.0)
                t_p = (d.hZ0[p] if tight else 0.0) + (d.hZp[p] if d.terminal_reading == "literal" and p else 0.0)
                term = term + w[p] * (zN + t_p)
            lhs.append(term)
            rhs.append(d.Zf.h)
            direct = np.concatenate(lhs) - np.concatenate(rhs)  # <= 0 when Λ is feasible
            assert np.allclose(qp.A_in @ lam - qp.b_in, direct, rtol=1e-9, atol=1e-9 * np.abs(direct).max())
            z = np.concatenate([x] + [lam[p - 1] * x for p in range(1, v + 1)])
            cost = z @ d.P @ z + lam @ d.Gamma @ lam
            assert np.isclose(0.5 * lam @ qp.H @ lam + qp.q @ lam + qp.c, cost, rtol=1e-9)


@pytest.mark.parametrize("which", ["ch2-event", "two-low-gains", "two-carts"])
def test_the_nominal_plan_is_the_interpolated_closed_loop_stepped_one_step_at_a_time(ch2_scenario, tmp_path, which):
    """Route: x_p(j+1) = Φ_p x_p(j) stepped one step at a time from x, then x*(j) = Σ_p λ_p
    x_p(j) and u*(j) = Σ_p λ_p K_p x_p(j) (2.13c-e), against ``nominal``'s stacked powers; and
    the plan obeys x*(j+1) = A x*(j) + B u*(j). v = 1 and 2, and m = 2 inputs (two-carts).
    Tolerance 1e-9 relative (another summation order)."""
    from pathlib import Path

    from controller.scenario import load_scenario

    scn = {"ch2-event": lambda: ch2_scenario, "two-low-gains": lambda: _two_low_gains(tmp_path),
           "two-carts": lambda: load_scenario(str(Path(__file__).parent / "systems" / "two-carts.toml"))}[which]()
    d = design(scn)
    ctrl = InterpolationMPC(d)
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = rng.normal(size=d.n) * 3.0
        lam = rng.dirichlet(np.ones(d.v + 1))[1:]
        w = np.concatenate([[1 - lam.sum()], lam])
        xp = [x.copy() for _ in range(d.v + 1)]
        xs, us = [], []
        for j in range(d.N + 1):
            xs.append(sum(w[p] * xp[p] for p in range(d.v + 1)))
            if j < d.N:
                us.append(sum(w[p] * (d.K[p] @ xp[p]) for p in range(d.v + 1)))
            xp = [d.Phi_p[p] @ xp[p] for p in range(d.v + 1)]
        got_u, got_x = ctrl.nominal(x, lam)
        assert np.allclose(got_x, np.array(xs), rtol=1e-9, atol=1e-9)
        assert np.allclose(got_u, np.array(us), rtol=1e-9, atol=1e-9)
        assert np.allclose(got_x[1:], got_x[:-1] @ d.A.T + got_u @ d.B.T, rtol=1e-9, atol=1e-9)
