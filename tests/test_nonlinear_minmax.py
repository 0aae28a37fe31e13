"""The built-in nonlinear example (the Chen–Allgöwer model file) and the scenario-based min-max MPC (ours).

The oracles here are written by hand from the Chen–Allgöwer equations (``_step`` and
``_jacobians`` below), a route independent of the model file's parser, sympy's derivatives and
the generated numba kernel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.registry import build_controller
from controller.scenario import builtin, scenario_from_mapping
from controller.settings import PARAMETER_STREAM
from plant.nonlinear import NonlinearPlant
from plant.simulation import make_plant, simulate
from recordings.metrics import summarize

T = 0.2  # the model file's Euler step


def _step(x, u, mu, T=T):
    """The Euler step of the Chen–Allgöwer system, by hand (batch over the leading axes)."""
    x = np.asarray(x, float)
    u = np.asarray(u, float).reshape(x.shape[:-1])
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([x1 + T * (x2 + u * (mu + (1 - mu) * x1)), x2 + T * (x1 + u * (mu - 4 * (1 - mu) * x2))], axis=-1)


def _jacobians(x, u, mu, T=T):
    """(df/dx, df/du) of :func:`_step`, differentiated by hand."""
    x = np.asarray(x, float)
    batch = x.shape[:-1]
    u = np.asarray(u, float).reshape(batch)
    mu = np.broadcast_to(np.asarray(mu, float), batch)
    fx = np.empty(batch + (2, 2))
    fx[..., 0, 0] = 1 + T * u * (1 - mu)
    fx[..., 0, 1] = T
    fx[..., 1, 0] = T
    fx[..., 1, 1] = 1 - T * u * 4 * (1 - mu)
    fu = T * np.stack([mu + (1 - mu) * x[..., 0], mu - 4 * (1 - mu) * x[..., 1]], axis=-1)
    return fx, fu


def _scenario(name: str, law: str = "uniform", disturbance: str = "uniform", **changes):
    data = builtin(name).to_dict()
    data["options"]["parameter_law"] = law
    return scenario_from_mapping({**data, "disturbance": disturbance, **changes})


@pytest.fixture(scope="module")
def ctrl():
    return build_controller(builtin("ch3-nonlinear-self"))


def _plant(law="uniform", seed=0):
    return NonlinearPlant(builtin("ch3-nonlinear-self").model, np.zeros(2), parameter_law=law, seed=seed)


def test_plant_step_is_the_euler_discretisation():
    """Route: the hand-written Euler step against the model file's f as the plant interprets it."""
    f = builtin("ch3-nonlinear-self").model.evaluator()
    x, u, mu, v = np.array([0.3, -0.2]), 1.5, 0.47, np.array([1e-4, -2e-4])
    np.testing.assert_array_equal(f(x, [u], [mu], v), _step(x, u, mu) + v)


def test_the_linearisation_is_the_hand_derivative_at_the_origin():
    """Route: df/dx and df/du by hand at x = 0, u = 0, mu = 0.5 against the scenario's A, B (sympy)."""
    scn = builtin("ch3-nonlinear-self")
    fx, fu = _jacobians(np.zeros(2), 0.0, 0.5)
    np.testing.assert_allclose(scn.A, fx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(scn.B, fu[:, None], rtol=0, atol=1e-15)


def test_the_compiled_jacobians_are_the_hand_derivatives(ctrl):
    """Route: the hand-written Jacobians against the generated kernel's (sympy, then numba) at random points."""
    rng = np.random.default_rng(2)
    out, fx, fu = np.empty(2), np.empty((2, 2)), np.empty((2, 1))
    for _ in range(20):
        x, u, mu, v = rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 1), rng.uniform(0.45, 0.55), rng.uniform(-1e-3, 1e-3, 2)
        ctrl.kernel.model_jac(x, u, np.array([mu]), v, out, fx, fu)
        hx, hu = _jacobians(x, u[0], mu)
        np.testing.assert_allclose(fx, hx, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(fu[:, 0], hu, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(out, _step(x, u[0], mu) + v, rtol=1e-15, atol=1e-16)


def test_parameter_sequence_is_reproducible_from_the_seed_and_independent_of_the_inputs():
    a, b = _plant(seed=4), _plant(seed=4)
    for t in range(20):
        a.step(np.array([0.1 * t]), np.zeros(2))
        b.step(np.array([-1.0]), np.zeros(2))
    assert np.array_equal(a.parameter_history, b.parameter_history)
    assert all(0.45 <= p[0] <= 0.55 for p in a.parameter_history)
    c = _plant(seed=5)
    c.step(np.zeros(1), np.zeros(2))
    assert c.parameter_history[0][0] != a.parameter_history[0][0]


def test_vertex_law_draws_only_the_interval_ends():
    p = _plant("vertices", seed=1)
    for _ in range(30):
        p.step(np.zeros(1), np.zeros(2))
    assert {float(q[0]) for q in p.parameter_history} == {0.45, 0.55}


def test_simulation_reseeds_the_parameters_with_the_run_seed():
    """Route: the mu stream of a seed drawn with numpy's generator directly (module docstring of
    plant/nonlinear.py: one uniform per parameter and step from SeedSequence([seed, 0x6D75]),
    the stream the hand-written Chen–Allgöwer plant drew, so the built-in's runs are unchanged)."""
    scn = builtin("ch3-nonlinear-periodic")
    lo, hi = 0.45, 0.55
    assert PARAMETER_STREAM == 0x6D75
    for seed in (0, 3):
        plant = make_plant(scn, seed)
        assert isinstance(plant, NonlinearPlant)
        for _ in range(20):
            plant.step(np.zeros(1), np.zeros(2))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6D75]))
        np.testing.assert_array_equal(np.ravel(plant.parameter_history), lo + rng.uniform(size=20) * (hi - lo))
    assert scn.plant == "model" and scn.to_dict()["model"]["parameters"] == {"mu": [0.45, 0.55]}


def test_rollout_sensitivities_match_finite_differences(ctrl):
    rng = np.random.default_rng(0)
    x = np.array([-0.2, 0.15])
    c = rng.normal(scale=0.3, size=ctrl.N)
    for H in (1, 3):
        xs, us, dxs, dus = ctrl.rollout(x, c, H, ctrl.scen_p, ctrl.scen_v)
        for i in range(ctrl.N):
            e = np.zeros(ctrl.N)
            e[i] = 1e-6
            xp, up, _, _ = ctrl.rollout(x, c + e, H, ctrl.scen_p, ctrl.scen_v)
            np.testing.assert_allclose((xp - xs) / 1e-6, dxs[..., i], atol=1e-4)
            np.testing.assert_allclose((up - us) / 1e-6, dus[..., i], atol=1e-4)


def test_terminal_set_is_invariant_for_the_nonlinear_map_on_samples(ctrl):
    """Route: the hand-written step at X_f's vertices and random points inside, every mu and v vertex."""
    rng = np.random.default_rng(1)
    Vf = ctrl.Xf.vertices()
    pts = np.vstack([Vf, rng.uniform(Vf.min(0), Vf.max(0), size=(200, 2))])
    pts = pts[ctrl.Xf.contains(pts)]
    vb = 0.0005
    for x in pts:
        u = float(np.clip(ctrl.K @ x, -2, 2)[0])
        for mu in (0.45, 0.55):
            for v in ((vb, vb), (vb, -vb), (-vb, vb), (-vb, -vb)):
                assert ctrl.Xf.contains(_step(x, u, mu) + np.array(v), tol=1e-9)


@pytest.mark.parametrize("law", ["uniform", "vertices"])
def test_periodic_closed_loop_satisfies_constraints_under_random_and_extreme_uncertainty(law):
    scn = _scenario("ch3-nonlinear-periodic", law, law)
    r = summarize(scn, simulate(scn, seed=0, steps=40), 0)
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0


def test_self_triggered_closed_loop_satisfies_constraints_and_samples_less_in_the_transient():
    scn = _scenario("ch3-nonlinear-self", "vertices", "vertices")
    r = summarize(scn, simulate(scn, seed=1, steps=30), 1)
    assert r["constraint_violations"] == 0 and r["infeasible_solves"] == 0
    assert r["solves"] < 30 and max(r["H"]) > 1
    print(f"nonlinear self-triggered: solves {r['solves']} in 30 steps, H = {r['H']}")


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("seed", [2, 3])
def test_self_triggered_closed_loop_over_seeds_and_initial_states(seed):
    rng = np.random.default_rng(seed)
    for law in ("uniform", "vertices"):
        x0 = rng.uniform([-0.4, -0.3], [0.4, 0.3])
        scn = _scenario("ch3-nonlinear-self", law, law, x0=x0.tolist())
        r = summarize(scn, simulate(scn, seed=seed, steps=60), seed)
        assert r["constraint_violations"] == 0, x0


def _old_rollout(ctrl, x, c, H, mu, v):
    """The rollout before the kernel: the hand-written step and Jacobians, einsum per step."""
    S, N = len(mu), ctrl.N
    mu, v = np.asarray(mu, float).reshape(S), np.asarray(v, float).reshape(S, 2)
    xs, us = np.zeros((S, N + 1, 2)), np.zeros((S, N))
    dxs, dus = np.zeros((S, N + 1, 2, N)), np.zeros((S, N, N))
    xs[:, 0] = x
    k = ctrl.K[0]
    for j in range(N):
        if j < H:
            uj, du = np.full(S, c[j]), np.zeros((S, N))
        else:
            uj, du = xs[:, j] @ k + c[j], np.einsum("i,sin->sn", k, dxs[:, j])
        du[:, j] += 1.0
        us[:, j], dus[:, j] = uj, du
        fx, fu = _jacobians(xs[:, j], uj, mu)
        xs[:, j + 1] = _step(xs[:, j], uj, mu) + v
        dxs[:, j + 1] = np.einsum("sab,sbn->san", fx, dxs[:, j]) + fu[:, :, None] * du[:, None, :]
    return xs, us, dxs, dus


def _old_evaluate(ctrl, x, c, H):
    """The evaluation before the rewrite (one H, loops over the steps for the constraint rows)."""
    xs, us, dxs, dus = _old_rollout(ctrl, x, c, H, ctrl.scen_p, ctrl.scen_v)
    w = np.array([1.0 / ctrl.beta if j < H else 1.0 for j in range(ctrl.N)])  # the stage weights
    Q, R, P = ctrl.Q, ctrl.R[0, 0], ctrl.P
    J = (np.einsum("j,sji,ik,sjk->s", w, xs[:, :-1], Q, xs[:, :-1]) + R * (us ** 2) @ w
         + np.einsum("si,ik,sk->s", xs[:, -1], P, xs[:, -1]))
    gJ = (2 * np.einsum("j,sji,ik,sjkn->sn", w, xs[:, :-1], Q, dxs[:, :-1])
          + 2 * R * np.einsum("j,sj,sjn->sn", w, us, dus) + 2 * np.einsum("si,ik,skn->sn", xs[:, -1], P, dxs[:, -1]))
    d0, u0 = dxs[0], dus[0]
    Hgn = 2 * (np.einsum("j,jin,ik,jkm->nm", w, d0[:-1], Q, d0[:-1]) + R * np.einsum("j,jn,jm->nm", w, u0, u0)
               + d0[-1].T @ P @ d0[-1])
    rows, vals = [], []
    for j in range(1, ctrl.N):
        vals.append((xs[:, j] @ ctrl.Xt.H.T - ctrl.Xt.h).reshape(-1))
        rows.append(np.einsum("ri,sin->srn", ctrl.Xt.H, dxs[:, j]).reshape(-1, ctrl.N))
    vals.append((xs[:, -1] @ ctrl.Xf.H.T - ctrl.Xf.h).reshape(-1))
    rows.append(np.einsum("ri,sin->srn", ctrl.Xf.H, dxs[:, -1]).reshape(-1, ctrl.N))
    for j in range(ctrl.N):
        sl = slice(0, 1) if j < H else slice(None)
        vals.append((us[sl, j][:, None] @ ctrl.Ut.H.T - ctrl.Ut.h).reshape(-1))
        rows.append(np.einsum("r,sn->srn", ctrl.Ut.H[:, 0], dus[sl, j]).reshape(-1, ctrl.N))
    return J, gJ, Hgn, np.concatenate(vals), np.vstack(rows), xs, us[:, :, None]


def test_the_fast_decision_equals_the_route_before_the_rewrite():
    """Route: the code before the compiled kernel (tests' _old_rollout/_old_evaluate: the
    hand-written step and Jacobians per scenario, one H at a time, in numpy). The generated
    kernel's evaluation of several (c, H) equals it request by request to 1e-12, and whole
    decisions -- the lockstep SQP on the compiled evaluation and QP assembly against the same
    SQP fed by the old evaluation one request at a time (its maxima by numpy) -- agree to
    solver tolerance (same H*, inputs to 1e-9) on closed-loop states."""
    scn = builtin("ch3-nonlinear-self")
    fast, slow = build_controller(scn), build_controller(scn)

    def old_points(x, reqs):
        out = [_old_evaluate(slow, x, c, H) for c, H in reqs]
        return [(*o, float(o[0].max()), float(o[3].max())) for o in out]

    slow._evaluate_points = old_points
    rng = np.random.default_rng(3)
    x = np.array([-0.3, 0.2])
    reqs = [(rng.normal(scale=0.4, size=fast.N), H) for H in (1, 3, 5)]
    for got, want in zip(fast._evaluate_many(x, reqs), [_old_evaluate(fast, x, c, H) for c, H in reqs]):
        for a, b in zip(got, want):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    traj = simulate(scn, steps=30, controller=build_controller(scn))
    calls = []
    slow._evaluate_points = lambda x, reqs, f=slow._evaluate_points: calls.append(1) or f(x, reqs)
    for t in traj.trigger_times[:6]:
        a, b = fast.step(int(t), traj.x[t]), slow.step(int(t), traj.x[t])
        assert a.plan.horizon == b.plan.horizon
        np.testing.assert_allclose(a.plan.inputs, b.plan.inputs, atol=1e-9)
        assert abs(a.plan.cost - b.plan.cost) <= 1e-9 * max(1.0, abs(b.plan.cost))
    assert calls  # the slow controller's SQP did run on the old evaluation


def test_the_qp_without_the_rows_that_cannot_bind_has_the_full_qps_minimiser():
    """Route: the full QP of an SQP iteration (every constraint row, built here with numpy) solved
    by Clarabel through cvxpy, an interior-point method, against DAQP on the QP of
    ``nonlinear_kernel.sqp_qp``, which leaves out the rows with ``g + |G|_1 radius <= 0``. The
    minimisers agree to 1e-6 (Clarabel's default tolerances are about 1e-8 relative; the
    costs are O(1)), at two trust-region radii, and some rows are in fact left out."""
    import cvxpy as cp
    import daqp

    scn = builtin("ch3-nonlinear-self")
    ctrl = build_controller(scn)
    sqp_qp = ctrl.kernel.sqp_qp
    rng = np.random.default_rng(5)
    rho, N = 1e4, ctrl.N
    dropped = 0
    for trial in range(4):
        x = rng.uniform([-0.4, -0.3], [0.4, 0.3])
        H = (1, 3, 5, 2)[trial]
        c = np.clip(rng.normal(scale=0.3, size=N), ctrl.u_lo, ctrl.u_hi)
        J, gJ, Hgn, g, G, _, _ = ctrl._evaluate(x, c, H)
        for radius in (1.0, 0.1):
            P, q, A, hi, lo, sense = sqp_qp(J, gJ, Hgn, g, G, radius, rho, 1e-6)
            dropped += len(g) + len(J) + N + 1 - len(hi)
            xq, _, flag, _ = daqp.solve(P, q, A, hi, lo, sense, eps_prox=-1.0, iter_limit=2000)
            assert flag == 1
            dc, tau, slack = cp.Variable(N), cp.Variable(), cp.Variable()
            cons = [J + gJ @ dc <= tau, g + G @ dc <= slack, cp.abs(dc) <= radius, slack >= 0]
            prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(dc, cp.psd_wrap(Hgn + 1e-6 * np.eye(N))) + tau + rho * slack),
                              cons)
            prob.solve(solver=cp.CLARABEL)
            np.testing.assert_allclose(np.asarray(xq)[:N], dc.value, atol=1e-6)
    assert dropped > 0


def test_a_decision_compiles_nothing_the_design_did_not():
    """Route: numba's own record of what each compiled function has been compiled for
    (``Dispatcher.signatures``). Building the controller compiles (or loads) every kernel with
    the argument types a decision uses, so closed-loop decisions, from a cold start and warm,
    add no signature: the first decision's deadline does not pay a compilation."""
    scn = builtin("ch3-nonlinear-self")
    ctrl = build_controller(scn)
    nk = ctrl.kernel
    kernels = (nk.evaluate_rows, nk.sqp_qp, nk.rollout_rows)
    before = [len(k.signatures) for k in kernels]
    assert all(n >= 1 for n in before)
    simulate(scn, steps=12, controller=ctrl)
    assert [len(k.signatures) for k in kernels] == before


def test_a_recording_of_the_hand_written_example_verifies_on_the_model_file(capsys):
    """Route: a recording made over real processes by the code before models were data (the
    hand-written Chen–Allgöwer plant, Jacobians and kernel; ``tests/data/legacy-chen-allgower.mcap``,
    the golden of that code, in its retired ``plant = "chen-allgower"`` form). Re-driven by the
    model file's plant and the generated kernel, every state, plan and trigger agrees to 1e-14
    (relative, ``|a - b| <= 1e-14 max(1, |b|)``): the plans differ from the old ones in the last
    bit or two (sympy's Jacobians round differently from the hand-written ones), the states and
    the mu draws not at all."""
    from network.cli import main as ncs

    path = Path(__file__).resolve().parent / "data" / "legacy-chen-allgower.mcap"
    assert ncs(["verify", "--tolerance", "1e-14", str(path)]) == 0
    assert "OK" in capsys.readouterr().out
