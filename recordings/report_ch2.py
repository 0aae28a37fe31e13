"""Chapter 2 reports: the design summary, terminal-region areas (Fig. 2.1), Figs. 2.2-2.4, Table 2.1.

Pure computations return dicts and arrays; the figure functions write PNG files (matplotlib,
Agg backend) into a directory the caller names.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from controller.interpolation import InterpolationMPC
from controller.interpolation_design import Design, design
from controller.invariant import maximal_rpi
from controller.polytope import Polytope
from controller.scenario import Scenario

RADIAL_ANGLES = 1440
# The version of design_report's contents: a report kept beside a cached design (ncs design)
# is reused only under the same number, so a change to what it computes or how bumps it.
REPORT_FORMAT = 1


def gain_terminal_region(d: Design, p: int) -> Polytope:
    """Maximal RPI set of x+ = (A + B K_p) x + w in {x ∈ X, K_p x ∈ U} (Fig. 2.1, one gain)."""
    Y = d.X.intersect(d.U.preimage(d.K[p]))
    return maximal_rpi(d.Phi_p[p], Y, d.Wset)


def interpolated_boundary(d: Design, angles: int = RADIAL_ANGLES) -> np.ndarray:
    """Boundary of {x : ∃ λ ∈ [0,1]^v, Σλ <= 1, (x, λ_1 x, ..., λ_v x) ∈ Z_f}, shape (angles, 2).

    The set is a union of convex slices that all contain 0, hence star-shaped: along each ray
    x = r·u its extent is the LP  max r  s.t.  H_f0 r u + Σ_p H_fp μ_p u <= h_f,
    0 <= μ_p, Σ μ_p <= r  (μ_p = λ_p r), which is exact per direction.
    """
    n, v = d.n, d.v
    Hf, hf = d.Zf.H, d.Zf.h
    pts = []
    for th in np.linspace(0, 2 * np.pi, angles, endpoint=False):
        u = np.zeros(n)
        u[0], u[1] = np.cos(th), np.sin(th)
        cols = [Hf[:, :n] @ u] + [Hf[:, p * n:(p + 1) * n] @ u for p in range(1, v + 1)]
        A_ub = np.vstack([np.stack(cols, axis=1), np.concatenate([[-1.0], np.ones(v)])[None, :]])
        b_ub = np.concatenate([hf, [0.0]])
        c = np.zeros(v + 1)
        c[0] = -1.0
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(0, None)] * (v + 1), method="highs")
        pts.append(res.x[0] * u[:2])
    return np.array(pts)


def polygon_area(P: np.ndarray) -> float:
    """Shoelace area of a closed polygon given by its vertices in order."""
    x, y = P[:, 0], P[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def projection_onto_x(d: Design) -> np.ndarray:
    """Vertices (counter-clockwise) of Z_f projected onto x (exact: vertex enumeration + hull)."""
    V = d.Zf.vertices()[:, : d.n]
    hull = ConvexHull(V)
    return V[hull.vertices]


def terminal_regions(d: Design) -> dict[str, np.ndarray]:
    """The regions of Fig. 2.1 as 2-D polygons."""
    if d.n != 2:
        raise ValueError("terminal-region plots and areas need a 2-state system")
    regions = {f"K{p}": gain_terminal_region(d, p).polygon() for p in range(d.v + 1)}
    regions["interpolated"] = interpolated_boundary(d)
    regions["projection"] = projection_onto_x(d)
    return regions


def design_report(d: Design) -> dict:
    """``ncs design --json`` for chapter 2."""
    out = {
        "sigma": d.sigma,
        "K": [K.tolist() for K in d.K],
        "P": d.P.tolist(),
        "P_source": d.P_source,
        "zf_facets": int(d.Zf.H.shape[0]),
        "terminal_reading": d.terminal_reading,
        "qp_solver": d.qp_solver,
    }
    if d.n == 2:
        out["terminal_region_areas"] = {k: polygon_area(v) for k, v in terminal_regions(d).items()}
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def design_figures(d: Design, out_dir: Path) -> list[Path]:
    """Fig. 2.1: the terminal regions of K_0, K_1..K_v, the interpolation, and Z_f's projection."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    regions = terminal_regions(d)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    styles = {"interpolated": ("tab:green", "interpolation (∃λ: (x, λx) ∈ Z_f)"),
              "projection": ("tab:gray", "projection of Z_f onto x")}
    for name, P in regions.items():
        color, label = styles.get(name, (None, f"{name} alone (maximal RPI)"))
        closed = np.vstack([P, P[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color=color, label=f"{label}: area {polygon_area(P):.1f}",
                linestyle="--" if name == "projection" else "-")
    X = d.X.polygon()
    Xc = np.vstack([X, X[:1]])
    ax.plot(Xc[:, 0], Xc[:, 1], color="black", linewidth=0.8, label="X")
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.set_title("Fig. 2.1: terminal regions")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    path = out_dir / "fig2_1_terminal_regions.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [path]


def simulation_figures(scn: Scenario, traj, out_dir: Path, first: int = 30) -> list[Path]:
    """Figs. 2.2-2.4: state, input and λ_1* over the first ``first`` steps, trigger instants marked."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    T = min(first, traj.u.shape[0])
    t = np.arange(T + 1)
    trig = [k for k in traj.trigger_times if k < T]
    paths = []

    def mark(ax):
        for k in trig:
            ax.axvline(k, color="tab:red", alpha=0.25, linewidth=0.8)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i in range(traj.x.shape[1]):
        ax.plot(t, traj.x[: T + 1, i], marker=".", label=f"x{i + 1}")
    mark(ax)
    ax.set_xlabel("step")
    ax.set_title(f"Fig. 2.2: state ({scn.name}; red: sampling instants, {len(trig)} in {T} steps)")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig2_2_state.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i in range(traj.u.shape[1]):
        ax.step(t[:-1], traj.u[:T, i], where="post", label=f"u{i + 1}")
    mark(ax)
    ax.set_xlabel("step")
    ax.set_title("Fig. 2.3: input")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig2_3_input.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    times = [p.t for p in traj.plans if p.t < T]
    lams = [p.lam[0] if p.lam.size else np.nan for p in traj.plans if p.t < T]
    ax.step(times + [T], lams + lams[-1:], where="post", label="λ1* (held between triggers)")
    ax.plot(times, lams, "o", color="tab:red", label="trigger instants")
    ax.set_xlabel("step")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("Fig. 2.4: interpolation variable λ1*")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig2_4_lambda.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


# -- Table 2.1 ------------------------------------------------------------------------------
THESIS_TABLE_2_1 = {
    "periodic": {"avg_sampling_period": 1.0000, "Jp": 3.8873},
    "event": {"avg_sampling_period": 1.2019, "Jp": 3.8599},
}


def is_thesis_system(scn: Scenario) -> bool:
    """Whether ``scn`` is the thesis' example (2.44) in every field that Table 2.1 depends on."""
    from controller.scenario import builtin

    ref, got = builtin("ch2-event").to_dict(), scn.to_dict()
    keys = ("A", "B", "X", "U", "W", "gains", "N", "Gamma", "Q", "R", "x0", "steps", "disturbance", "plant")
    return all(ref.get(k) == got.get(k) for k in keys)


def reproduce_ch2(
    scn: Scenario, seeds: list[int], progress: Callable[[int], None] | None = None
) -> dict:
    """Table 2.1 over seeds: both controllers on the same disturbance realisation per seed."""
    from plant.simulation import simulate
    from recordings.metrics import summarize

    d = design(scn)
    rows = {"periodic": [], "event": []}
    for seed in seeds:
        for mode in ("periodic", "event"):
            s = scn.replace(controller=mode)
            ctrl = InterpolationMPC(d, mode)
            traj = simulate(s, seed=seed, controller=ctrl)
            rows[mode].append(summarize(s, traj, seed, ctrl))
            if progress is not None:
                progress(1)

    def stat(mode: str, key: str) -> dict:
        vals = np.array([r[key] for r in rows[mode]], dtype=float)
        return {"mean": float(vals.mean()), "min": float(vals.min()), "max": float(vals.max())}

    table = {
        mode: {k: stat(mode, k) for k in ("avg_sampling_period", "Jp", "triggers_first_30",
                                           "constraint_violations", "infeasible_solves")}
        for mode in rows
    }
    jp_diff = np.array([e["Jp"] - p["Jp"] for e, p in zip(rows["event"], rows["periodic"])])
    thesis = is_thesis_system(scn)  # the thesis' columns only beside the thesis' own example
    lines = [
        f"{'Table 2.1' if thesis else 'Event vs periodic'} ({scn.name} system, T_sim = {scn.steps}, "
        f"seeds {seeds[0]}-{seeds[-1]}, {scn.disturbance} disturbance, terminal reading {d.terminal_reading}, "
        f"P {d.P_source}, sigma {d.sigma:.1f})",
        "",
        ("| controller | thesis avg period | ours avg period mean [min, max] | thesis Jp | ours Jp mean [min, max] | "
         "triggers t<30 mean [min, max] | violations | infeasible |") if thesis else
        "| controller | avg period mean [min, max] | Jp mean [min, max] | triggers t<30 mean [min, max] | violations | infeasible |",
        "|---|---|---|---|---|---|---|---|" if thesis else "|---|---|---|---|---|---|",
    ]
    for mode in ("periodic", "event"):
        t = table[mode]
        th = THESIS_TABLE_2_1[mode]
        f = lambda s, k=3: f"{s['mean']:.{k}f} [{s['min']:.{k}f}, {s['max']:.{k}f}]"  # noqa: E731
        ours = (f"{f(t['Jp'], 4)} | {f(t['triggers_first_30'], 1)} | {int(t['constraint_violations']['max'])} | "
                f"{int(t['infeasible_solves']['max'])} |")
        lines.append(f"| {mode} | {th['avg_sampling_period']:.4f} | {f(t['avg_sampling_period'], 4)} | {th['Jp']:.4f} | "
                     + ours if thesis else f"| {mode} | {f(t['avg_sampling_period'], 4)} | " + ours)
    lines += [
        "",
        f"Jp(event) - Jp(periodic) per seed: mean {jp_diff.mean():+.4f}, min {jp_diff.min():+.4f}, "
        f"max {jp_diff.max():+.4f}; event below periodic on {int(np.sum(jp_diff < 0))} of {len(seeds)} seeds.",
    ]
    if thesis:
        lines.append("Thesis: 17 triggers in the first 30 steps (event-triggered).")
    return {"table": table, "runs": rows, "jp_event_minus_periodic": jp_diff.tolist(),
            "table_markdown": "\n".join(lines), "thesis": THESIS_TABLE_2_1}
