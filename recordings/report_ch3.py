"""Chapter 3 design report, regions of attraction, figures and the reproduce table.

Everything in the chapter 3 example is ours (SPEC: the thesis' section 3.6 is missing from our
copy): the system is the chapter 2 one with V = W, Q = I, R = 1, N = 5, x(0) = [-10, 4].

* :func:`design_report` — K, P, sigma, X_f facets, and ``region_of_attraction_areas`` with
  ``minmax_self`` (union over the configured H of the feasible sets of P_N^H; n = 2 only), ``tube_self`` (the
  constraint-tightening tube baseline), ``minmax_periodic`` (H = 1 only) and
  ``tube_mayne_self`` (the Mayne-type variant with a fixed tube, ours: region only).
* :func:`design_figures` — Fig. 3.1 (regions of attraction), PNG.
* :func:`simulation_figures` — Figs. 3.2-3.4 (x1, x2, u with the sampling instants), PNG.
* :func:`reproduce_ch3` — average sampling period and Jp over seeds for a sweep of beta.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Callable

import numpy as np

from controller.polytope import Polytope, SetError


def union_area(sets: list[Polytope]) -> float:
    """Exact area of a union of convex polygons by inclusion-exclusion (intersections are convex)."""
    sets = [S for S in sets if S is not None]
    total = 0.0
    for k in range(1, len(sets) + 1):
        for combo in itertools.combinations(sets, k):
            inter = combo[0]
            for S in combo[1:]:
                inter = inter.intersect(S)
            try:
                _, r = inter.chebyshev_center()
            except SetError:
                continue
            if r <= 1e-9:
                continue
            total += (-1) ** (k + 1) * inter.volume()
    return float(total)


def feasible_sets(ctrl, horizons=None) -> dict[int, Polytope | None]:
    """The feasible set of P_N^H (projection onto x) for each H of the controller."""
    horizons = ctrl.settings.horizons if horizons is None else horizons
    return {H: ctrl.feasible_set(H) for H in horizons}


def mayne_tube(ctrl, alpha: float = 0.05, max_terms: int = 200):
    """An RPI outer approximation Z of the minimal RPI set of e+ = A_K e + v (ours).

    ``Z = (1 - alpha)^-1 (V ⊕ A_K V ⊕ ... ⊕ A_K^{s-1} V)`` with the first s such that
    ``A_K^s V ⊆ alpha V`` (Raković et al. 2005), as a zonotope (V must be a box).
    """
    from controller.polytope import Zonotope

    if not isinstance(ctrl.V, Polytope):
        raise SetError("the Mayne-type tube needs a box V")
    n = ctrl.A.shape[0]
    hi = np.asarray(ctrl.V.support(np.eye(n)), float)
    lo = -np.asarray(ctrl.V.support(-np.eye(n)), float)
    Vz = Zonotope.from_box(lo, hi)
    if not np.allclose(Vz.to_polytope().volume(), ctrl.V.volume()):
        raise SetError("the Mayne-type tube needs a box V")
    AK = ctrl.A + ctrl.B @ ctrl.K
    M = np.eye(n)
    gens = []
    for s in range(1, max_terms + 1):
        gens.append(M @ Vz.G)
        M = AK @ M
        img = Zonotope(M @ Vz.G, np.zeros(n))
        H = ctrl.V.H
        if np.all(img.support(H) <= alpha * ctrl.V.h + 1e-12):
            return Zonotope(np.hstack(gens) / (1 - alpha), np.zeros(n))
    raise SetError(f"A_K^s V not inside alpha V within {max_terms} terms")


def mayne_feasible_set(ctrl, H: int, Z, directions: int = 180) -> Polytope | None:
    """Region of the Mayne-type tube variant for open-loop phase H (ours, SPEC baseline note).

    Nominal z_0 with x - z_0 in the fixed tube Z; the known initial error is fed back through
    the open-loop phase (u_j = c_j + K A_K^j e_0, j < H), so x_j - z_j = A_K^j e_0 + e_j(v) with
    e_j(v) the exact error of the min-max tables. The nominal constraints are therefore the
    min-max tables tightened further by the support of A_K^j Z (states, X_f) and K A_K^j Z
    (inputs). Without the feedback of e_0 the open-loop phase would propagate Z through A.
    """
    from scipy.optimize import linprog

    tab = ctrl.tables[H]
    n, d, N = ctrl.A.shape[0], tab.Ac.shape[1], ctrl.N
    AK = ctrl.A + ctrl.B @ ctrl.K
    extra = []
    M = np.eye(n)
    nX, nU, nF = len(ctrl.X.h), len(ctrl.U.h), len(ctrl.Xf.h)
    # row order of horizon_tables: for j = 0..N: [X rows (1 <= j < N) | Xf rows (j = N)], then U rows (j < N)
    for j in range(N + 1):
        if 1 <= j < N:
            extra.append(Z.support(ctrl.X.H @ M))
        elif j == N:
            extra.append(Z.support(ctrl.Xf.H @ M))
        if j < N:
            extra.append(Z.support(ctrl.U.H @ ctrl.K @ M))
        M = AK @ M
    tight = np.concatenate(extra)
    assert tight.size == tab.bc.size == (N - 1) * nX + nF + N * nU
    Zp = Z.to_polytope()
    # variables (x, z0, c)
    A_ub = np.vstack([
        np.hstack([np.zeros((len(tab.bc), n)), tab.Ax, tab.Ac]),
        np.hstack([Zp.H, -Zp.H, np.zeros((len(Zp.h), d))]),
        np.hstack([ctrl.X.H, np.zeros((nX, n + d))]),
    ])
    b_ub = np.concatenate([tab.bc - tight, Zp.h, ctrl.X.h])
    pts = []
    for th in np.linspace(0, 2 * np.pi, directions, endpoint=False):
        obj = np.zeros(2 * n + d)
        obj[:2] = -np.array([np.cos(th), np.sin(th)])
        res = linprog(obj, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * (2 * n + d), method="highs")
        if res.status == 2:
            return None
        if res.status != 0:
            raise SetError(f"Mayne feasible-set LP failed for H={H}: {res.message}")
        pts.append(res.x[:2])
    pts = np.unique(np.round(np.array(pts), 9), axis=0)
    return Polytope.from_vertices(pts) if len(pts) >= 3 else None


def _comparison_controllers(ctrl):
    """The min-max and tube controllers over the configured horizons, sharing K, P and X_f.

    The min-max and tube constraint tables are the same for the same K and X_f (the cost does
    not enter feasibility), so each scheme's sets come from its own tables, to measure SPEC's
    statement that they coincide rather than assume it.
    """
    from dataclasses import replace

    from controller.minmax import SelfTriggeredMinMaxMPC
    from controller.tube_self import TubeSelfTriggeredMPC

    shared = (ctrl.A, ctrl.B, ctrl.Q, ctrl.R, ctrl.X, ctrl.U, ctrl.V, ctrl.N, ctrl.K, ctrl.P, ctrl.sigma, ctrl.Xf)
    # only its constraint tables are used here, so the exact route's size limit does not apply
    mm = ctrl if ctrl.settings.worst_case else SelfTriggeredMinMaxMPC(
        *shared, replace(ctrl.settings, worst_case=True,
                         max_vertex_sequences=max(ctrl.settings.max_vertex_sequences, ctrl.vertex_sequences)))
    tube = ctrl if isinstance(ctrl, TubeSelfTriggeredMPC) else TubeSelfTriggeredMPC(*shared, ctrl.settings)
    return mm, tube


def region_of_attraction_areas(ctrl) -> dict:
    """Areas of the regions of attraction (n = 2) over the controller's configured ``horizons``.

    ``minmax_self`` is the union over the configured H of the feasible sets of P_N^H (the
    periodic scheme, horizons (1,), gets its H = 1 set), ``tube_self`` the same for the tube
    baseline, ``minmax_periodic`` the H = 1 set when 1 is configured, ``tube_mayne_self`` the
    Mayne-type variant (ours; None when its tube is not defined: V not a box).
    """
    horizons = tuple(ctrl.settings.horizons)
    mm, tube = _comparison_controllers(ctrl)
    F_mm = feasible_sets(mm, horizons)
    F_tube = feasible_sets(tube, horizons)
    per_h = {str(H): (S.volume() if S is not None else 0.0) for H, S in F_mm.items()}
    try:
        Z = mayne_tube(mm)
    except SetError:
        Z = None
    F_mayne = {H: mayne_feasible_set(mm, H, Z) for H in horizons} if Z is not None else {}
    return {
        "horizons": list(horizons),
        "minmax_self": union_area(list(F_mm.values())),
        "tube_self": union_area(list(F_tube.values())),
        "minmax_periodic": per_h.get("1"),
        "minmax_per_H": per_h,
        "tube_mayne_self": union_area(list(F_mayne.values())) if Z is not None else None,
        "tube_mayne_per_H": {str(H): (S.volume() if S is not None else 0.0) for H, S in F_mayne.items()},
        "terminal_set": ctrl.Xf.volume(),
        "state_set": ctrl.X.volume(),
        "_sets": {"minmax": F_mm, "tube": F_tube, "mayne": F_mayne},
    }


NOT_DEFINED_ABOVE_2D = ("region-of-attraction areas, their nesting in H and Fig. 3.1 are computed for n = 2 "
                        "only (each region is a projection onto x); reported instead: the terminal "
                        "ingredients, X_f's facets and the horizons feasible from x0")


def design_report(ctrl) -> dict:
    """``ncs design ch3-* --json``: terminal ingredients, the worst-case route and, for n = 2, areas.

    For any n: K, P, sigma, X_f's facets (and their count), the worst-case route with its size
    estimate (vertex sequences per horizon) and the horizons feasible from the scenario's x0
    (when the controller was built from a scenario). For n = 2 also the region-of-attraction
    areas over the configured horizons; for n > 2 ``not_defined`` says what is left out.

    Parameters
    ----------
    ctrl : SelfTriggeredMinMaxMPC or NonlinearMinMaxMPC
        The controller built from the scenario.

    Returns
    -------
    dict
    """
    if ctrl.family.startswith("ch3-nonlinear"):
        return nonlinear_design_report(ctrl)
    n = ctrl.A.shape[0]
    out = {
        "family": ctrl.family,
        "reconstructed": ("policy u_j = c_j (j < H), K x_j + c_j (j >= H); H* rule; terminal LMI "
                          "and X_f (SPEC chapter 3, reconstructed); the example is ours"),
        "n": n,
        "beta": ctrl.settings.beta,
        "h_rule": ctrl.settings.h_rule,
        "horizons": list(ctrl.settings.horizons),
        "N": ctrl.N,
        "K": ctrl.K.tolist(),
        "P": ctrl.P.tolist(),
        "sigma": ctrl.sigma,
        "xf_facets": {"H": ctrl.Xf.H.tolist(), "h": ctrl.Xf.h.tolist()},
        "xf_facets_count": int(len(ctrl.Xf.h)),
        "xf_vertices": ctrl.Xf.polygon().tolist() if ctrl.Xf.dim == 2 else None,
        "worst_case": ctrl.worst_case_route,
        "vertex_sequences": int(ctrl.vertex_sequences),
        "max_vertex_sequences": int(ctrl.settings.max_vertex_sequences),
        "x0_feasible_horizons": ctrl.x0_feasible_horizons,
    }
    if n != 2:
        out.update(region_of_attraction_areas=None, feasible_sets_nested_in_H=None, not_defined=NOT_DEFINED_ABOVE_2D)
        return out
    areas = region_of_attraction_areas(ctrl)
    sets = areas.pop("_sets")
    hs = list(ctrl.settings.horizons)
    nested = all(
        sets["minmax"][H] is None or sets["minmax"][H2] is None
        or np.all(sets["minmax"][H2].contains(sets["minmax"][H].vertices(), tol=1e-6))
        for H, H2 in zip(hs, hs[1:])
    )
    out.update(region_of_attraction_areas=areas, feasible_sets_nested_in_H=bool(nested))
    return out


def design_figures(ctrl, out_dir) -> list[Path]:
    """Fig. 3.1: regions of attraction of the min-max (union over H), tube and periodic schemes (n = 2)."""
    if ctrl.family.startswith("ch3-nonlinear"):
        return nonlinear_design_figures(ctrl, out_dir)
    if ctrl.A.shape[0] != 2:
        return []  # no picture above 2-D (design_report's not_defined says so)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    areas = region_of_attraction_areas(ctrl)
    sets = areas["_sets"]
    fig, ax = plt.subplots(figsize=(10, 4.5))

    def draw(S: Polytope | None, **kw) -> None:
        if S is None:
            return
        V = S.polygon()
        V = np.vstack([V, V[:1]])
        ax.plot(V[:, 0], V[:, 1], **kw)

    draw(ctrl.X, color="k", lw=1, label="X")
    cmap = plt.get_cmap("viridis")
    for H, S in sets["minmax"].items():
        draw(S, color=cmap(H / (ctrl.N + 1)), lw=1.5, label=f"min-max feasible set, H={H}")
    for H, S in sets["tube"].items():
        draw(S, color="tab:red", lw=0.8, ls="--", label="tube baseline" if H == 1 else None)
    for H, S in sets["mayne"].items():
        draw(S, color="tab:gray", lw=0.8, ls=":", label="Mayne-type tube (ours)" if H == 1 else None)
    draw(ctrl.Xf, color="tab:orange", lw=2, label="X_f")
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    def fmt(a):
        return "-" if a is None else f"{a:.1f}"

    ax.set_title(f"Fig. 3.1 (ours): regions of attraction; areas: min-max {fmt(areas['minmax_self'])}, "
                 f"tube {fmt(areas['tube_self'])}, periodic {fmt(areas['minmax_periodic'])}, "
                 f"Mayne-type tube {fmt(areas['tube_mayne_self'])}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    path = out / "fig3_1_regions_of_attraction.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [path]


def simulation_figures(scn, traj, out_dir, steps: int = 50) -> list[Path]:
    """Figs. 3.2-3.4: x1, x2 and u over the first ``steps`` steps, sampling instants marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    T = min(steps, traj.u.shape[0])
    t = np.arange(T + 1)
    samples = [k for k in traj.trigger_times if k <= T]
    paths = []
    series = [("fig3_2_x1.png", "x1", traj.x[:T + 1, 0], t),
              ("fig3_3_x2.png", "x2", traj.x[:T + 1, 1], t),
              ("fig3_4_u.png", "u", traj.u[:T, 0], t[:T])]
    for fname, label, y, tt in series:
        fig, ax = plt.subplots(figsize=(7, 3))
        if label == "u":
            ax.step(tt, y, where="post", lw=1.2)
        else:
            ax.plot(tt, y, lw=1.2)
        ys = [y[k] for k in samples if k < len(y)]
        ax.plot([k for k in samples if k < len(y)], ys, "o", ms=4, label="sampling instants")
        ax.set_xlabel("t (steps)")
        ax.set_ylabel(label)
        ax.set_title(f"{scn.name}: {label} (ours)", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / fname
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(p)
    return paths


def _stats(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def reproduce_ch3(seeds: list[int], betas: list[float], progress: Callable[[int], None] | None = None,
                  steps: int | None = None, h_rules: tuple[str, ...] = ("min", "threshold", "excess")) -> dict:
    """Average sampling period and Jp over seeds for the self-triggered, periodic and tube schemes.

    For each beta: the self-triggered min-max MPC with each H* rule, the tube baseline, and once
    the periodic min-max MPC with beta = 1 (the standard min-max; SPEC). Every run of a seed
    uses the same disturbance realisation (i.i.d. uniform on W). ``progress(1)`` is called
    after each run (``1 + len(betas) * (len(h_rules) + 1)`` configurations times the seeds).

    Returns
    -------
    dict
        ``{"table_markdown": str, "rows": [...], "areas": {...}}``.
    """
    from controller.minmax import MinMaxSettings, SelfTriggeredMinMaxMPC
    from controller.scenario import builtin
    from controller.tube_self import TubeSelfTriggeredMPC
    from plant.simulation import simulate
    from recordings.metrics import summarize

    base = builtin("ch3-self")
    steps = base.steps if steps is None else steps
    design = SelfTriggeredMinMaxMPC.from_scenario(base)
    shared = (design.A, design.B, design.Q, design.R, design.X, design.U, design.V, design.N,
              design.K, design.P, design.sigma, design.Xf)

    configs: list[tuple[str, float, str, object]] = [
        ("periodic min-max", 1.0, "-", SelfTriggeredMinMaxMPC(*shared, MinMaxSettings(beta=1.0, horizons=(1,))))]
    for beta in betas:
        for rule in h_rules:
            configs.append(("self-triggered min-max", beta, rule,
                            SelfTriggeredMinMaxMPC(*shared, MinMaxSettings(beta=beta, h_rule=rule))))
        configs.append(("tube self-triggered", beta, "min",
                        TubeSelfTriggeredMPC(*shared, MinMaxSettings(beta=beta, worst_case=False))))
    rows = []
    for label, beta, rule, ctrl in configs:
        scn = base.replace(options={**base.options, "beta": beta})
        per = []
        for seed in seeds:
            traj = simulate(scn, seed=seed, steps=steps, controller=ctrl)
            r = summarize(scn, traj, seed)
            per.append(r)
            if progress is not None:
                progress(1)  # one run done (the CLI passes a progress bar's update)
        aps, jps = _stats([r["avg_sampling_period"] for r in per]), _stats([r["Jp"] for r in per])
        first30 = _stats([r["triggers_first_30"] for r in per])
        rows.append({
            "controller": label, "beta": beta, "h_rule": rule, "seeds": list(seeds), "steps": steps,
            "avg_sampling_period_mean": aps[0], "avg_sampling_period_std": aps[1],
            "Jp_mean": jps[0], "Jp_std": jps[1], "solves_first_30_mean": first30[0],
            "constraint_violations": int(sum(r["constraint_violations"] for r in per)),
            "infeasible_solves": int(sum(r["infeasible_solves"] for r in per)),
            "H_histogram": {str(h): int(sum(r["H"].count(h) for r in per)) for h in range(1, base.N + 1)},
        })
    areas = region_of_attraction_areas(design)
    areas.pop("_sets")
    lines = ["| controller | beta | H* rule | avg sampling period | Jp | solves in first 30 steps | violations | infeasible |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['beta']:g} | {r['h_rule']} | "
                     f"{r['avg_sampling_period_mean']:.4f} ± {r['avg_sampling_period_std']:.4f} | "
                     f"{r['Jp_mean']:.4f} ± {r['Jp_std']:.4f} | {r['solves_first_30_mean']:.1f} | "
                     f"{r['constraint_violations']} | {r['infeasible_solves']} |")
    lines.append("")
    lines.append(f"Region-of-attraction areas: min-max self-triggered {areas['minmax_self']:.2f}, "
                 f"tube self-triggered {areas['tube_self']:.2f}, periodic min-max "
                 f"{areas['minmax_periodic']:.2f}, Mayne-type fixed tube (ours) {areas['tube_mayne_self']:.2f} "
                 f"(X: {areas['state_set']:.0f}, X_f: {areas['terminal_set']:.2f}).")
    return {"table_markdown": "\n".join(lines), "rows": rows, "areas": areas}


def reproduce_ch3_nonlinear(seeds: list[int], steps: int = 80, v_bounds: tuple[float, ...] = (5e-4, 1e-6),
                            beta: float = 5.0, progress: Callable[[int], None] | None = None) -> dict:
    """The nonlinear example (ours): self-triggered vs periodic min-max on the Chen–Allgöwer system.

    ``v_bounds`` sweeps the additive disturbance (1e-6: practically only the parametric
    uncertainty in mu, which vanishes with u near the origin). mu is i.i.d. uniform.
    """
    from controller.scenario import builtin, scenario_from_mapping
    from plant.simulation import simulate
    from recordings.metrics import summarize

    rows = []
    for vb in v_bounds:
        for name, b in (("ch3-nonlinear-periodic", 1.0), ("ch3-nonlinear-self", beta)):
            data = builtin(name).to_dict()
            for key in ("A", "B", "W"):
                del data[key]  # f's linearisation and the disturbances' box: the model gives them
            data["model"]["disturbances"] = {k: [-vb, vb] for k in data["model"]["disturbances"]}
            data["options"]["beta"], data["steps"] = b, steps
            scn = scenario_from_mapping(data)
            per = []
            for seed in seeds:
                per.append(summarize(scn, simulate(scn, seed=seed), seed))
                if progress is not None:
                    progress(1)
            aps, jps = _stats([r["avg_sampling_period"] for r in per]), _stats([r["Jp"] for r in per])
            rows.append({"controller": name, "beta": b, "v_bound": vb, "steps": steps, "seeds": list(seeds),
                         "avg_sampling_period_mean": aps[0], "avg_sampling_period_std": aps[1],
                         "Jp_mean": jps[0], "Jp_std": jps[1],
                         "constraint_violations": int(sum(r["constraint_violations"] for r in per)),
                         "infeasible_solves": int(sum(r["infeasible_solves"] for r in per)),
                         "solve_time_median_ms": float(np.median([r["solve_time_us"]["median"] for r in per]) / 1e3)})
    lines = ["| controller | beta | additive bound | avg sampling period | Jp | violations | infeasible | median solve (ms) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['beta']:g} | {r['v_bound']:g} | "
                     f"{r['avg_sampling_period_mean']:.3f} ± {r['avg_sampling_period_std']:.3f} | "
                     f"{r['Jp_mean']:.5f} ± {r['Jp_std']:.5f} | {r['constraint_violations']} | "
                     f"{r['infeasible_solves']} | {r['solve_time_median_ms']:.1f} |")
    return {"table_markdown": "\n".join(lines), "rows": rows}


def nonlinear_design_report(ctrl) -> dict:
    """``ncs design ch3-nonlinear-* --json``: the model and the terminal ingredients of the nonlinear design."""
    model = ctrl.model
    return {
        "family": ctrl.family,
        "reconstructed": f"scenario-based min-max over {len(ctrl.scen_p)} constant vertex scenarios, SQP (ours)",
        "beta": ctrl.beta, "h_rule": ctrl.h_rule, "horizons": list(ctrl.horizons), "N": ctrl.N,
        "states": list(model.states), "inputs": list(model.inputs),
        "parameters": {k: list(v) for k, v in model.parameters.items()}, "nominal": dict(model.nominal),
        "disturbances": {k: list(v) for k, v in model.disturbances.items()},
        "scenarios": len(ctrl.scen_p), "A": ctrl.design_A.tolist(), "B": ctrl.design_B.tolist(),
        "K": ctrl.K.tolist(), "P": ctrl.P.tolist(), "sigma": ctrl.sigma,
        "omega": ctrl.design.omega.tolist(),
        "xf_facets": {"H": ctrl.Xf.H.tolist(), "h": ctrl.Xf.h.tolist()}, "xf_facet_count": int(len(ctrl.Xf.h)),
        **({"xf_area": ctrl.Xf.volume()} if model.n == 2 else {}),
        "residual_bound": ctrl.residual_bound.tolist(),
        "disturbance_bound": ctrl.design.disturbance_bound.tolist(), "margin": ctrl.margin,
    }


def nonlinear_design_figures(ctrl, out_dir) -> list[Path]:
    """X_f and the nominal/scenario predictions of the first decision from the scenario's x(0) (ours).

    No region of attraction is computed for the nonlinear case. The decision is taken by a
    copy of ``ctrl``, so the controller the caller holds keeps its warm start.
    """
    import copy

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if ctrl.model.n != 2:
        return []  # the picture is of the plane
    probe = copy.deepcopy(ctrl)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    x0 = np.asarray(ctrl.x0, float)
    dec = probe.step(0, x0)
    H = dec.plan.horizon
    best = next(s for s in probe.last_solutions if s.H == H)
    xs, _, _, _ = probe.rollout(x0, best.c, H, probe.scen_p, probe.scen_v)
    fig, ax = plt.subplots(figsize=(6, 5))
    V = probe.Xf.polygon()
    V = np.vstack([V, V[:1]])
    ax.plot(V[:, 0], V[:, 1], color="tab:orange", lw=2, label="X_f")
    for s in range(xs.shape[0]):
        ax.plot(xs[s, :, 0], xs[s, :, 1], lw=1 if s else 2, color="k" if s == 0 else "tab:blue",
                label="nominal" if s == 0 else ("vertex scenarios" if s == 1 else None))
    ax.set_title(f"{ctrl.name}: scenario predictions from x(0), H*={H}", fontsize=9)
    ax.set_xlabel(ctrl.model.states[0])
    ax.set_ylabel(ctrl.model.states[1])
    ax.legend(fontsize=7)
    path = out / "fig3_nonlinear_terminal_set.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [path]
