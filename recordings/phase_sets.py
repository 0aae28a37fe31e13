"""What the phase plane of a replay or a live view draws, besides the run: the sets of its design.

Pure geometry (no Rerun): the scenario's state set X and, where the controller family defines
them, the feasible region, the terminal set (chapter 2: Z_f projected onto x; chapter 3:
X_f) and an RPI set (the minimal RPI set of the closed loop under the terminal gain, outer
approximation), each as 2-D polygons in a chosen plane of two states ``(i, j)``; and the
frame of the plane (bounds, ticks, the place of the legend), so that the blueprint's view
bounds and the axes drawn into the plane are computed once, from the same numbers.

The design is the controller's own (:func:`network.design_cache.cached_controller`: the
chapter 2 design from its cache), so the sets are those the controller uses.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field

import numpy as np

from controller.polytope import Polytope, SetError, Zonotope, box_as_zonotope

# one colour per kind of set, shared by the sets' strips and their legend entries
SET_COLORS = {
    "X": (200, 200, 200),
    "feasible": (110, 200, 110),
    "terminal": (240, 150, 40),
    "rpi": (200, 110, 230),
}
# the legend's entries for what the run itself draws (colours of recordings.replay_rerun)
RUN_COLORS = {
    "trajectory": (90, 130, 200),
    "state": (255, 255, 255),
    "nominal": (255, 200, 60),
    "thresholds": (0, 225, 255),
    "tube": (0, 225, 255),
}

# the feasible and terminal regions of a chapter 2 design: unions over a grid of λ of fixed-λ sets
LAMBDA_GRID = 41
RADIAL_DIRECTIONS = 720
FEASIBLE_DIRECTIONS = 72  # support LPs per horizon of a chapter 3 feasible set


@dataclass(frozen=True)
class PhaseSet:
    """One set drawn in the phase plane.

    Parameters
    ----------
    key : str
        Entity leaf: ``X`` (``phase/X``), else ``phase/sets/<key>`` (``feasible``,
        ``terminal``, ``rpi``).
    label : str
        The legend's text.
    polygons : list of ndarray
        Each (k, 2), counter-clockwise, in the plane's coordinates (not closed).
    color : tuple of int
    """

    key: str
    label: str
    polygons: list
    color: tuple


@dataclass(frozen=True)
class PhaseFrame:
    """The phase plane's frame: what the view shows and where its axes and legend go.

    Parameters
    ----------
    plane : (int, int)
        The states drawn (0-based): x_i across, x_j up.
    names : (str, str)
        Their names (the model's, else ``x1``, ``x2``, ...).
    box : (ndarray, ndarray)
        Lower and upper corners of the axes' frame (X's bounds in the plane).
    bounds : (ndarray, ndarray)
        Lower and upper corners of the view (the frame with room for tick labels and legend).
    ticks : (ndarray, ndarray)
        Tick positions along x_i and x_j.
    legend_at : ndarray, shape (2,)
        The first legend entry's place (the others below it, ``legend_step`` apart).
    legend_step : float
    px : float
        One pixel of the nominal view in data units (offsets of the labels).
    """

    plane: tuple
    names: tuple
    box: tuple
    bounds: tuple
    ticks: tuple
    legend_at: np.ndarray
    legend_step: float
    px: float = 0.0


@dataclass
class DesignSets:
    """The sets of one run's phase plane (:func:`design_sets`) and what could not be drawn."""

    sets: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    tube: list = field(default_factory=list)  # R_1..R_N (tube_sections), each (k, 2), about the origin


def state_names(scenario: dict) -> list[str]:
    """The states' names: the model's (``[model] states``), else ``x1``, ``x2``, ..."""
    n = len(scenario["A"])
    names = (scenario.get("model") or {}).get("states") if isinstance(scenario.get("model"), dict) else None
    return [str(s) for s in names] if names and len(names) == n else [f"x{i + 1}" for i in range(n)]


def input_names(scenario: dict) -> list[str]:
    """The inputs' names: the model's (``[model] inputs``), else ``u1``, ``u2``, ..."""
    m = len(scenario["B"][0])
    names = (scenario.get("model") or {}).get("inputs") if isinstance(scenario.get("model"), dict) else None
    return [str(s) for s in names] if names and len(names) == m else [f"u{j + 1}" for j in range(m)]


def parse_plane(text: str, n: int) -> tuple[int, int]:
    """``"i,j"`` (1-based state numbers, as ``--plane`` takes them) as 0-based ``(i, j)``.

    Raises
    ------
    ValueError
        Not two distinct numbers in 1..n.
    """
    try:
        i, j = (int(p) for p in text.split(","))
    except ValueError:
        raise ValueError(f"--plane: give two state numbers i,j (e.g. 1,2), got {text!r}") from None
    if not (1 <= i <= n and 1 <= j <= n) or i == j:
        raise ValueError(f"--plane: two distinct states in 1..{n}, got {text!r}")
    return i - 1, j - 1


def interval_bounds(P: Polytope) -> tuple[np.ndarray, np.ndarray]:
    """The smallest box around P: ``(lo, hi)``, each shape (n,) (inf where unbounded)."""
    n = P.dim
    box = box_as_zonotope(P)
    if box is not None:
        half = np.abs(box.G).sum(axis=1)
        return box.c - half, box.c + half
    hi = np.array([P.support(e) for e in np.eye(n)], float)
    lo = -np.array([P.support(-e) for e in np.eye(n)], float)
    return lo, hi


def polytope_in_plane(P: Polytope, plane: tuple[int, int]) -> np.ndarray:
    """Vertices (counter-clockwise) of the projection of P onto the states ``plane``."""
    from scipy.spatial import ConvexHull  # on first use

    i, j = plane
    if P.dim == 2 and plane == (0, 1):
        return _polygon_2d(P)
    V = P.vertices()[:, [i, j]]
    return V[ConvexHull(V).vertices]


def _polygon_2d(P: Polytope) -> np.ndarray:
    return P.polygon()


def zonotope_in_plane(Z: Zonotope, plane: tuple[int, int]) -> np.ndarray:
    """Vertices (counter-clockwise) of the projection of a zonotope onto ``plane`` (exact: the
    generators sorted by angle)."""
    G = np.asarray(Z.G, float)[list(plane)]
    c = np.asarray(Z.c, float)[list(plane)]
    G = G[:, np.linalg.norm(G, axis=0) > 1e-12]
    if G.shape[1] == 0:
        return c[None, :]
    G = np.where((G[1] < 0) | ((G[1] == 0) & (G[0] < 0)), -G, G)  # every generator in the upper half-plane
    G = G[:, np.argsort(np.arctan2(G[1], G[0]))]
    start = c - G.sum(axis=1)  # the lowest vertex
    steps = np.hstack([2 * G, -2 * G]).T
    V = start + np.vstack([np.zeros(2), np.cumsum(steps, axis=0)[:-1]])
    return V


def radial_union(sets: list[tuple[np.ndarray, np.ndarray]], directions: int = RADIAL_DIRECTIONS) -> np.ndarray | None:
    """The boundary of a union of 2-D convex sets ``{x : H x <= h}`` that contain the origin,
    along ``directions`` rays (exact on each ray: the union is star-shaped about the origin).

    Returns
    -------
    ndarray, shape (directions, 2), or None when no set contains the origin.
    """
    th = np.linspace(0.0, 2 * np.pi, directions, endpoint=False)
    U = np.stack([np.cos(th), np.sin(th)], axis=1)  # (d, 2)
    best = np.zeros(directions)
    found = False
    for H, h in sets:
        H, h = np.asarray(H, float), np.asarray(h, float)
        if np.any(h < 0):
            continue  # the origin is outside: not part of a star-shaped union
        a = U @ H.T  # (d, rows)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(a > 1e-12, h / a, np.inf).min(axis=1)
        if not np.all(np.isfinite(r)):
            continue  # unbounded
        best = np.maximum(best, r)
        found = True
    return (best[:, None] * U) if found else None


def minimal_rpi(Phi: np.ndarray, W: Zonotope, alpha: float = 0.05, max_terms: int = 200) -> Zonotope:
    """An RPI outer approximation of the minimal RPI set of ``x+ = Phi x + w``, w in W:
    ``(1 - alpha)^-1 (W ⊕ Phi W ⊕ ... ⊕ Phi^{s-1} W)`` with the first s such that
    ``Phi^s W ⊆ alpha W`` (Raković et al. 2005; the recipe of ``recordings.report_ch3.mayne_tube``).

    Raises
    ------
    SetError
        When W does not contain the origin in its interior, or s exceeds ``max_terms``.
    """
    n = Phi.shape[0]
    Wp = W.to_polytope()
    if np.any(Wp.h <= 0):
        raise SetError("the minimal RPI set's recipe needs the origin inside W")
    M = np.eye(n)
    gens = []
    for _ in range(max_terms):
        gens.append(M @ W.G)
        M = Phi @ M
        if np.all(Zonotope(M @ W.G, np.zeros(n)).support(Wp.H) <= alpha * Wp.h + 1e-12):
            return Zonotope(np.hstack(gens) / (1 - alpha), np.zeros(n))
    raise SetError(f"Phi^s W is not inside alpha W within {max_terms} terms")


def design_sets(scenario: dict, plane: tuple[int, int] = (0, 1)) -> DesignSets:
    """The sets of a run's phase plane, in the plane of the states ``plane`` (computed once
    per scenario and plane in a process: :func:`_design_sets` is kept for the next export).

    X always (projected for n > 2). Then, by controller family:

    - chapter 2 (``event``, ``periodic``): the feasible region of (2.13), the union over a grid
      of :data:`LAMBDA_GRID` values of λ of the sets where (2.13) holds for that λ (each a
      polytope in x, the λ-terms being fixed), so an inner approximation; the terminal region
      {x : ∃ λ, (x, λ_1 x, ..., λ_v x) ∈ Z_f} on the same grid; the minimal RPI set of
      x+ = (A + B K_0) x + w (outer approximation). Feasible and terminal regions: n = 2 only.
    - chapter 3, linear (``ch3-*`` min-max and tube): the feasible region, the union over the
      configured H of the feasible sets of P_N^H (n = 2 only: ``feasible_set``); X_f; the
      minimal RPI set of x+ = (A + B K) x + v; and the tube sections (``tube``,
      :func:`tube_sections`) that each plan's tube is drawn with.
    - chapter 3, nonlinear: X_f (its feasible region and an RPI set of the nonlinear loop are
      not computed).

    Anything not drawn is said in ``notes``.
    """
    found = _design_sets(json.dumps(scenario, sort_keys=True, default=_jsonable), tuple(plane))
    return DesignSets(sets=list(found.sets), notes=list(found.notes), tube=list(found.tube))


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@functools.lru_cache(maxsize=16)
def _design_sets(key: str, plane: tuple[int, int]) -> DesignSets:
    scenario = json.loads(key)
    out = DesignSets()
    n = len(scenario["A"])
    X = Polytope(np.asarray(scenario["X"]["H"], float), np.asarray(scenario["X"]["h"], float))
    try:
        out.sets.append(PhaseSet("X", "X (constraints)", [polytope_in_plane(X, plane)], SET_COLORS["X"]))
    except SetError as exc:
        out.notes.append(f"X not drawn ({exc})")
    family = str(scenario.get("controller", ""))
    if family not in ("event", "periodic") and not family.startswith("ch3-"):
        return out  # the classic baselines define no terminal set
    try:
        from controller.scenario import scenario_from_mapping
        from network.design_cache import cached_controller

        data = dict(scenario)
        if isinstance(data.get("Gamma"), list) and np.asarray(data["Gamma"], float).size == 0:
            data["Gamma"] = np.zeros((0, 0))  # as recordings.verify reads a recorded scenario
        ctrl = cached_controller(scenario_from_mapping(data))
    except Exception as exc:  # noqa: BLE001 -- a design that does not rebuild leaves the sets out, said
        out.notes.append(f"the design's sets are not drawn (the design does not rebuild: {exc})")
        return out
    if family in ("event", "periodic"):
        _ch2_sets(ctrl.design, plane, n, out)
    else:
        _ch3_sets(ctrl, plane, n, out)
    return out


def _ch2_sets(d, plane: tuple[int, int], n: int, out: DesignSets) -> None:
    from controller.interpolation import QPTemplate

    if n == 2:
        qp = QPTemplate(d)
        v = qp.v
        grid = _simplex_grid(v, LAMBDA_GRID)
        sets = []
        for lam in grid:  # (2.13) for a fixed λ: (M_0 + Σ λ_p dM_p) x <= h - s_0 - Σ λ_p ds_p
            H = qp.M0 + np.tensordot(lam, qp.dM, axes=1)
            h = qp._hs - qp.ds @ lam
            sets.append((H, h))
        region = radial_union(sets)
        if region is None:
            out.notes.append("feasible region not drawn (no λ of the grid admits the origin)")
        else:
            out.sets.append(PhaseSet("feasible", "feasible region", [region], SET_COLORS["feasible"]))
    else:
        out.notes.append("feasible region not drawn for n > 2")
    if n == 2:
        # the terminal region of the interpolation, {x : ∃ λ, (x, λ_1 x, ..., λ_v x) ∈ Z_f}
        # (Fig. 2.1's "interpolated"; Z_f's plain projection onto x is larger than it): for a
        # fixed λ the set (H_f0 + Σ λ_p H_fp) x <= h_f, its union over the grid of λ
        Hf, hf = np.asarray(d.Zf.H, float), np.asarray(d.Zf.h, float)
        blocks = [Hf[:, p * n:(p + 1) * n] for p in range(d.v + 1)]
        region = radial_union([(blocks[0] + sum(lam[p - 1] * blocks[p] for p in range(1, d.v + 1)), hf)
                               for lam in _simplex_grid(d.v, LAMBDA_GRID)])
        if region is None:
            out.notes.append("terminal region not drawn (Z_f does not hold the origin)")
        else:
            out.sets.append(PhaseSet("terminal", "terminal region (Z_f)", [region],
                                     SET_COLORS["terminal"]))
    else:
        out.notes.append("terminal region not drawn for n > 2")
    W = d.Wset if isinstance(d.Wset, Zonotope) else box_as_zonotope(d.Wset)
    _rpi(d.Phi_p[0], W, plane, "A + B K_0", out)


def _ch3_sets(ctrl, plane: tuple[int, int], n: int, out: DesignSets) -> None:
    nonlinear = str(getattr(ctrl, "family", "")).startswith("ch3-nonlinear")
    if n == 2 and not nonlinear and hasattr(ctrl, "feasible_set"):
        found = []
        for H in ctrl.settings.horizons:
            S = ctrl.feasible_set(H, directions=FEASIBLE_DIRECTIONS)
            if S is not None:
                found.append((S.H, S.h))
        region = radial_union(found)
        if region is None:
            out.notes.append("feasible region not drawn (empty)")
        else:
            out.sets.append(PhaseSet("feasible", "feasible region", [region], SET_COLORS["feasible"]))
    else:
        out.notes.append("feasible region not drawn" + (" (nonlinear model)" if nonlinear else " for n > 2"))
    try:
        out.sets.append(PhaseSet("terminal", "X_f (terminal set)", [polytope_in_plane(ctrl.Xf, plane)],
                                 SET_COLORS["terminal"]))
    except (SetError, ValueError) as exc:
        out.notes.append(f"X_f not drawn ({exc})")
    if nonlinear:
        out.notes.append("RPI set not drawn (nonlinear model)")
        return
    V = ctrl.V if isinstance(ctrl.V, Zonotope) else box_as_zonotope(ctrl.V)
    _rpi(ctrl.A + ctrl.B @ ctrl.K, V, plane, "A + B K", out)
    if V is not None:
        out.tube = tube_sections(ctrl.A, V, ctrl.N, plane)


def tube_sections(A: np.ndarray, V: Zonotope, N: int, plane: tuple[int, int]) -> list[np.ndarray]:
    """``R_j = V ⊕ A V ⊕ ... ⊕ A^{j-1} V``, j = 1..N, in the plane (exact polygons): where
    the disturbance takes the state in j steps of a self-triggered plan's open-loop inputs
    (u_j = c_j before the next sample), so the plan's tube is ``nominal[j] ⊕ R_j``."""
    n = A.shape[0]
    out, M, gens = [], np.eye(n), []
    for _ in range(N):
        gens.append(M @ V.G)
        M = A @ M
        out.append(zonotope_in_plane(Zonotope(np.hstack(gens), np.zeros(n)), plane))
    return out


def _rpi(Phi: np.ndarray, W: Zonotope | None, plane: tuple[int, int], gain: str, out: DesignSets) -> None:
    if W is None:
        out.notes.append("RPI set not drawn (the disturbance set is neither a box nor a zonotope)")
        return
    try:
        Z = minimal_rpi(Phi, W)
    except SetError as exc:
        out.notes.append(f"RPI set not drawn ({exc})")
        return
    out.sets.append(PhaseSet("rpi", "minimal RPI set", [zonotope_in_plane(Z, plane)], SET_COLORS["rpi"]))


def _simplex_grid(v: int, points: int) -> np.ndarray:
    """λ in {λ >= 0, Σ λ <= 1} on a grid: ``points`` values per axis for v = 1, fewer above."""
    if v == 0:
        return np.zeros((1, 0))
    k = max(2, int(round((points - 1) ** (1.0 / v)))) if v > 1 else points - 1
    axes = np.linspace(0.0, 1.0, k + 1)
    mesh = np.stack(np.meshgrid(*([axes] * v), indexing="ij"), axis=-1).reshape(-1, v)
    return mesh[mesh.sum(axis=1) <= 1 + 1e-12]


def nice_ticks(lo: float, hi: float, target: int = 5) -> np.ndarray:
    """Round tick positions in [lo, hi], about ``target`` of them (steps of 1, 2 or 5 x 10^k)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if math.isfinite(lo) else np.zeros(0)
    raw = (hi - lo) / max(target - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    steps = sorted({s * mag * f for s in (1, 2, 5) for f in (0.1, 1, 10)})
    step = min((s for s in steps if s >= raw), default=steps[-1])
    while True:  # at least two ticks: a scale (a smaller step where one round step is too wide)
        first = math.ceil(lo / step - 1e-9) * step
        ticks = np.arange(first, hi + step * 1e-9, step)
        smaller = [s for s in steps if s < step]
        if len(ticks) > max(target, 2) + 1:  # no round step fits: the two ends
            return np.round(np.array([lo, hi]), 12)
        if len(ticks) >= 2 or not smaller:
            return np.round(ticks, 12)
        step = smaller[-1]


# the phase plane's nominal size in pixels at 1280x720 (the right column of the layout), and the
# room its tick labels, axis names and legend take (pixels; converted to data units per view)
VIEW_PX = (500.0, 470.0)
MARGIN_PX = {"left": 62.0, "bottom": 44.0, "top": 36.0, "right": 12.0}
LEGEND_ROW_PX = 19.0
LEGEND_WIDTH_PX = 200.0


def phase_frame(scenario: dict, plane: tuple[int, int], legend_rows: int,
                view_px: tuple[float, float] = VIEW_PX) -> PhaseFrame | None:
    """The frame of a run's phase plane: X's bounds in the plane, ticks, and room around it
    for the tick labels (left and below), the axis names and the legend (below the frame
    when X is wide, to its right when it is tall: whichever leaves the frame larger, at the
    view's nominal size ``view_px``; Rerun keeps one scale for both axes). None when X is
    unbounded in the plane."""
    X = Polytope(np.asarray(scenario["X"]["H"], float), np.asarray(scenario["X"]["h"], float))
    lo, hi = interval_bounds(X)
    lo, hi = lo[list(plane)], hi[list(plane)]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi <= lo):
        return None
    span = hi - lo
    names = tuple(state_names(scenario)[k] for k in plane)
    W, H = view_px
    m = MARGIN_PX
    legend_h = legend_rows * LEGEND_ROW_PX + 8.0
    w0, h0 = W - m["left"] - m["right"], H - m["bottom"] - m["top"]
    below = min(w0 / span[0], (h0 - legend_h) / span[1])  # px per unit, legend below
    right = min((w0 - LEGEND_WIDTH_PX) / span[0], h0 / span[1])  # legend to the right
    s = max(below, right, 1e-12)
    # a tick label every 55 px across (five characters) and every 40 px up, at most 7
    ticks = (nice_ticks(lo[0], hi[0], int(np.clip(span[0] * s / 55.0, 2, 7))),
             nice_ticks(lo[1], hi[1], int(np.clip(span[1] * s / 40.0, 2, 7))))
    view_lo = lo - np.array([m["left"], m["bottom"] + (legend_h if below >= right else 0.0)]) / s
    view_hi = hi + np.array([m["right"] + (LEGEND_WIDTH_PX if below < right else 0.0), m["top"]]) / s
    if below >= right:
        legend_at = np.array([lo[0] + 0.5 * span[0], lo[1] - (m["bottom"] + 6.0) / s])
    else:
        legend_at = np.array([hi[0] + (m["right"] + LEGEND_WIDTH_PX / 2) / s, hi[1] - 4.0 / s])
        # a legend taller than the frame: the view reaches down to its last entry
        view_lo = np.array([view_lo[0], min(view_lo[1], legend_at[1] - (legend_h + 12.0) / s)])
    return PhaseFrame(plane=tuple(plane), names=names, box=(lo, hi), bounds=(view_lo, view_hi), ticks=ticks,
                      legend_at=legend_at, legend_step=LEGEND_ROW_PX / s, px=1.0 / s)
