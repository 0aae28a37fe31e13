"""Export runs to a Rerun recording (.rrd), laid out for trigger-timing analysis.

Everything is logged in bulk with ``send_columns`` on two timelines: ``step`` (the virtual
step, a sequence) and ``sim_time`` (virtual time, a duration of ``step * dt`` seconds, or the
exact virtual send / delivery time of a message). Entity paths read like the system::

    plant/state/x1..        plant/input/u1..        plant/disturbance/w1..
    controller/lambda/lambda1..   controller/solve_time_us   controller/cost   controller/H
    controller/status       (text: fallback plans only)
    network/uplink/{sent,delivered,dropped}      cumulative counts, at send / delivery time
    network/uplink/{delay_ms,bytes}              per message
    network/downlink/...                         likewise
    trigger/reason          (text: initial, threshold, exhausted, scheduled, recovery)
    trigger/<reason>        inter-event time ending at each trigger, one series per reason
    trigger/on_state/x1..   the state at each trigger instant (marks the state plot)
    trigger/on_input/u1..   the input at each trigger instant (marks the input plot)
    phase/X                 the constraint set (static)
    phase/trajectory        the whole state trajectory (static)
    phase/state             the current state (per step)
    phase/triggers          states at the trigger instants, coloured by reason (static)
    phase/plan/nominal      at each trigger, the nominal prediction of its plan
    phase/plan/thresholds   at each trigger, nominal[i] + {e : G_i e <= g_i}, i = 1..H-1

Several runs go into one recording under an entity prefix each (``<label>/plant/...``), and
the blueprint overlays their time series and puts their phase planes side by side.

Memory does not grow with the run beyond the run itself: the value ranges the blueprint needs
are computed first, then each column is built, sent in pieces of :data:`PIECE_ROWS` rows with
a wait for Rerun's file writer, and let go; ``ncs replay`` also gives its runs up to the
export (``release=True``), which empties each column of the run once it is sent.
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from controller.errors import RunError
from controller.plan import TRIGGER_EVENT
from controller.polytope import Polytope, SetError
from controller.trigger_sets import ROUTE_FACETS
from recordings.phase_sets import (RUN_COLORS, DesignSets, PhaseFrame, design_sets, input_names,
                                   interval_bounds, phase_frame, state_names)
from recordings.run_data import (LINKS, STATUS_DELIVERED, STATUS_DROPPED, LinkTable, PlanSeries, RunData,
                                 is_event_plan)

APPLICATION_ID = "ncs-replay"

REASON_COLORS = {
    "initial": (160, 160, 160),
    "threshold": (230, 80, 60),
    "exhausted": (240, 180, 40),
    "scheduled": (70, 140, 230),
    "recovery": (190, 90, 220),
    "periodic": (70, 200, 200),
}
OTHER_REASON_COLOR = (120, 200, 120)
TRIGGER_MARK_COLOR = (200, 200, 200)
LINK_COLORS = {"uplink": (70, 160, 230), "downlink": (240, 140, 50)}
DROP_COLORS = {"uplink": (225, 60, 60), "downlink": (160, 40, 120)}
X_BOUND_COLOR = (235, 90, 90)
U_BOUND_COLOR = (235, 90, 90)
AXES_COLOR = (170, 170, 170)
AXIS_NAME_COLOR = (230, 230, 230)

# Default cap on the plans whose prediction and threshold polytopes are drawn in the phase
# plane: each costs a vertex enumeration per plan step, and beyond a few thousand nobody
# scrubs through them one by one.
MAX_PLAN_OVERLAYS = 2000

# The timeline the views open on: virtual time in seconds (``step`` is the other one)
TIMELINE = "sim_time"

# Memory that does not grow with the run: each entity's rows go to Rerun in pieces of at most
# PIECE_ROWS rows (its encoder's buffers scale with the chunk), and the export waits for the
# file writer after every FLUSH_ROWS rows sent (Rerun queues up to ~100 MB before pushing back).
PIECE_ROWS = 8192
FLUSH_ROWS = 32768


@dataclass
class ExportReport:
    """What :func:`export_rrd` wrote.

    Parameters
    ----------
    path : Path
    entities : dict
        Entity path -> number of rows logged (static entities count 1).
    seconds : float
        Wall-clock time of the export (logging and flushing).
    notes : list of str
        Things left out, and why (e.g. plan overlays beyond the cap).
    ranges : dict
        Entity path -> (min, max) of the scalars logged there (sets the plots' y ranges).
    views : dict
        View name -> its id in the blueprint (:func:`screenshot` of one view).
    layouts : list of PhaseLayout
        Each run's phase plane (bounds, sets, legend), in the order of the runs.
    """

    path: Path
    entities: dict[str, int] = field(default_factory=dict)
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)
    views: dict[str, str] = field(default_factory=dict)
    layouts: list = field(default_factory=list)


def view_ids(bp: rrb.Blueprint) -> dict[str, str]:
    """Every view of a blueprint by name: ``{name: id}`` (walks its containers)."""
    out: dict[str, str] = {}

    def walk(item) -> None:
        if isinstance(item, rrb.View):
            out[str(item.name)] = str(item.id)
        for child in getattr(item, "contents", None) or []:
            if isinstance(child, (rrb.View, rrb.Container)):
                walk(child)

    for part in bp.root_container.contents if hasattr(bp.root_container, "contents") else []:
        walk(part)
    return out


def entity_prefix(label: str) -> str:
    """An entity-path-safe prefix for a run label (letters, digits, ``_`` and ``-``)."""
    safe = re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_")
    return safe or "run"


def _path(prefix: str, rest: str) -> str:
    return f"{prefix}/{rest}" if prefix else rest


AUDIT_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def guarantee_slug(name: str) -> str:
    """An entity-path name for a guarantee (``"trigger rule (2.17)"`` -> ``"trigger_rule_2_17"``)."""
    out = "".join(c if c.isalnum() else "_" for c in name.lower())
    while "__" in out:
        out = out.replace("__", "_")
    return out.strip("_")


def threshold_polygon(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Vertices (counter-clockwise) of the 2-D threshold set ``{e : G e <= g}``.

    The same polygon as ``Polytope(G, g).polygon()``; when ``g > 0`` the origin (no deviation)
    is an interior point, so qhull runs directly without the Chebyshev-centre LP, which is
    most of the cost when thousands of plans are drawn. Otherwise it defers to
    :meth:`controller.polytope.Polytope.polygon`.
    """
    from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError  # the rare route: on first use

    G, g = np.asarray(G, float), np.asarray(g, float)
    if G.shape[1] != 2:
        raise SetError("threshold_polygon() needs 2-D threshold sets")
    if np.all(g > 1e-9 * max(1.0, float(np.abs(g).max()))):
        try:
            hs = HalfspaceIntersection(np.hstack([G, -g[:, None]]), np.zeros(2))
            V = hs.intersections
            V = np.unique(np.round(V[np.all(np.isfinite(V), axis=1)], 10), axis=0)
            return V[ConvexHull(V).vertices]
        except QhullError:
            pass  # degenerate (e.g. unbounded): the exact route below says what is wrong
    return Polytope(G, g).polygon()


def threshold_polygons(sets: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray | None]:
    """:func:`threshold_polygon` of many 2-D sets at once; None where a set needs the exact route.

    Sets with the same number of rows are done together, in O(rows^2) each: every line
    ``G_i e = g_i`` is clipped by the other rows to its segment ``[lo_i, hi_i]`` (the interval
    of the parameter ``s`` of ``e = t_i + s d_i``, ``d_i`` the normal turned a quarter
    counter-clockwise, that all rows admit). A row is a facet iff its segment has positive
    length, and the segment's end ``t_i + hi_i d_i`` is the vertex shared with the next facet
    counter-clockwise, so the facets' ends in the order of their normals' angles are the
    polygon's vertices. A set with a non-positive ``g`` (the origin not inside), a zero row, an
    unbounded facet or fewer than three vertices is left to :func:`threshold_polygon`.
    (This replaces intersecting every pair of lines and testing each point against every row,
    O(rows^3), which confined the batches to 16 rows: the thresholds of a plan reach 48.)
    """
    out: list[np.ndarray | None] = [None] * len(sets)
    groups: dict[int, list[int]] = {}
    for idx, (G, g) in enumerate(sets):
        if G.ndim == 2 and G.shape[1] == 2 and g.shape == (G.shape[0],) and G.shape[0] >= 3:
            groups.setdefault(G.shape[0], []).append(idx)
    for k, ms in groups.items():
        size = max(1, 200_000 // (k * k))  # (size, k, k) arrays of a few MB
        for s0 in range(0, len(ms), size):
            members = ms[s0:s0 + size]
            G = np.stack([sets[m][0] for m in members]).astype(float)  # (B, k, 2)
            g = np.stack([sets[m][1] for m in members]).astype(float)  # (B, k)
            for r, V in zip(members, _polygons_by_facets(G, g)):
                out[r] = V
    return out


def _polygons_by_facets(G: np.ndarray, g: np.ndarray) -> list[np.ndarray | None]:
    """The vertices of ``{e : G[b] e <= g[b]}`` for each b (:func:`threshold_polygons`)."""
    scale = np.maximum(1.0, np.abs(g).max(axis=1))  # (B,)
    nrm = np.linalg.norm(G, axis=2)  # (B, k)
    good = np.all(g > 1e-9 * scale[:, None], axis=1) & np.all(nrm > 0, axis=1)
    nrm = np.where(nrm > 0, nrm, 1.0)
    t = G * (g / nrm ** 2)[..., None]  # the point of each line nearest the origin
    d = np.stack([-G[..., 1], G[..., 0]], axis=2) / nrm[..., None]  # along the line, counter-clockwise
    Gt = G.transpose(0, 2, 1)
    a = np.matmul(d, Gt)  # a[b, i, j] = G_j . d_i
    c = g[:, None, :] - np.matmul(t, Gt)  # row j on line i: a s <= c
    tiny = 1e-12 * nrm[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = c / a
    hi = np.where(a > tiny, ratio, np.inf).min(axis=2)
    lo = np.where(a < -tiny, ratio, -np.inf).max(axis=2)
    blocked = np.any((np.abs(a) <= tiny) & (c < -1e-9 * scale[:, None, None]), axis=2)  # a parallel row cuts it off
    facet = (hi - lo > 1e-9 * scale[:, None]) & ~blocked
    ends = t + np.where(np.isfinite(hi), hi, 0.0)[..., None] * d
    order = np.argsort(np.arctan2(G[..., 1], G[..., 0]), axis=1, kind="stable")
    # every set at once, its rows in the order of their normals' angles: the facets' ends are
    # the vertices, each compared with the previous facet's (cyclically) so that a vertex
    # where three or more lines meet is kept once
    F = np.take_along_axis(facet, order, axis=1)  # (B, k)
    E = np.round(np.take_along_axis(ends, order[..., None], axis=1), 10)  # (B, k, 2)
    finite = np.take_along_axis(np.isfinite(hi) & np.isfinite(lo), order, axis=1)
    k = F.shape[1]
    idx = np.where(F, np.arange(k), -1)
    prev = np.concatenate([np.full((len(F), 1), -1), np.maximum.accumulate(idx, axis=1)[:, :-1]], axis=1)
    prev = np.where(prev < 0, idx.max(axis=1)[:, None], prev)  # the first facet's previous is the last
    fresh = np.any(E != np.take_along_axis(E, np.maximum(prev, 0)[..., None], axis=1), axis=2)
    keep = F & fresh
    ok = good & (F.sum(axis=1) >= 3) & ~np.any(F & ~finite, axis=1) & (keep.sum(axis=1) >= 3)
    return [E[b][keep[b]] if ok[b] else None for b in range(len(F))]


def set_polygon(P: Polytope) -> np.ndarray:
    """Vertices (counter-clockwise) of a 2-D set: :func:`threshold_polygons`' clipping when the
    origin is inside (a constraint set about the equilibrium), else
    :meth:`controller.polytope.Polytope.polygon` (an LP and qhull, and scipy's import)."""
    V = threshold_polygons([(np.asarray(P.H, float), np.asarray(P.h, float))])[0] if P.dim == 2 else None
    return P.polygon() if V is None else V


def _closed(V: np.ndarray) -> np.ndarray:
    return np.vstack([V, V[:1]])


_STRIPS_TYPE = rr.components.LineStrip2DBatch([np.zeros((1, 2))]).as_arrow_array().type


def _strips(strips: Sequence[np.ndarray]) -> pa.Array:
    """Line strips (each an (k, 2) array) as one Arrow list array of Rerun's ``LineStrip2D``
    type: the points joined once with numpy. (Rerun converts a list of strips one strip at a
    time, in Python: a quarter of a second for the 10^4 strips of 2000 plan overlays.)"""
    sizes = np.fromiter((len(s) for s in strips), np.int32, len(strips))
    offsets = np.zeros(len(strips) + 1, np.int32)
    np.cumsum(sizes, out=offsets[1:])
    points = (np.concatenate(strips).astype(np.float32, copy=False).reshape(-1) if len(strips)
              else np.zeros(0, np.float32))
    inner = pa.FixedSizeListArray.from_arrays(pa.array(points), type=_STRIPS_TYPE.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=_STRIPS_TYPE)


def _plan_columns(plans) -> tuple:
    """``(t, lam (plans, v) NaN-padded, cost, H, status, note)`` of a run's plans."""
    if isinstance(plans, PlanSeries):
        return plans.t, plans.lam_matrix(), plans.cost, plans.horizon, plans.statuses, plans.notes
    tk = np.array([p.t for p in plans], dtype=np.int64)
    v = max((p.lam.size for p in plans), default=0)
    lam = np.array([[pl.lam[p] if pl.lam.size > p else np.nan for p in range(v)] for pl in plans], float)
    return (tk, lam.reshape(len(plans), v), np.array([p.cost for p in plans], float),
            np.array([p.horizon for p in plans], np.int64), [p.status for p in plans], [p.note for p in plans])


def _link_columns(msgs) -> tuple | None:
    """``(seq, sent_s, nbytes, status (0 delivered, 1 dropped, 2 unknown), delivered_s, delay_ms)``."""
    if not len(msgs):
        return None
    if isinstance(msgs, LinkTable):
        return (msgs.seq, msgs.sent_s, msgs.nbytes, msgs.status.astype(np.int64), msgs.delivered_s,
                np.where(msgs.status == 0, np.where(np.isnan(msgs.delay_ms),
                                                    (msgs.delivered_s - msgs.sent_s) * 1e3, msgs.delay_ms), np.nan))
    code = {STATUS_DELIVERED: 0, STATUS_DROPPED: 1}
    return (np.array([m.seq for m in msgs], np.int64), np.array([m.sent_s for m in msgs], float),
            np.array([m.nbytes for m in msgs], np.int64), np.array([code.get(m.status, 2) for m in msgs], np.int64),
            np.array([np.nan if m.delivered_s is None else m.delivered_s for m in msgs], float),
            np.array([np.nan if m.measured_delay_ms is None else m.measured_delay_ms for m in msgs], float))


def series_names(scenario: dict) -> tuple[list[str], list[str]]:
    """The legend's names of the states and inputs: ``theta (x1)`` where the model names them,
    else ``x1`` (the entity paths stay ``x1``, ``u1``, ...)."""
    xs, us = state_names(scenario), input_names(scenario)
    return ([x if x == f"x{i + 1}" else f"{x} (x{i + 1})" for i, x in enumerate(xs)],
            [u if u == f"u{j + 1}" else f"{u} (u{j + 1})" for j, u in enumerate(us)])


def _tick_text(value: float, ticks: np.ndarray) -> str:
    step = float(np.min(np.diff(ticks))) if len(ticks) > 1 else 1.0
    digits = max(0, -int(np.floor(np.log10(step) + 1e-9))) if step > 0 else 0
    return f"{value:.{digits}f}"


@dataclass
class PhaseLayout:
    """What one run's phase plane shows and where: the plane ``(i, j)``, the design's sets
    (:func:`recordings.phase_sets.design_sets`), the frame (view bounds, ticks, legend place:
    :func:`recordings.phase_sets.phase_frame`) and the legend's entries ``(text, colour)``.

    Computed once per run and read by both the blueprint (the view's bounds) and the logger
    (the axes and legend drawn into the plane): the replay and the live view build it the same
    way (:meth:`of`), so their phase planes are one layout.
    """

    plane: tuple
    sets: DesignSets
    frame: PhaseFrame | None
    legend: list

    @classmethod
    def of(cls, run_or_scenario: RunData | dict, plane: tuple[int, int] = (0, 1), *, compute_sets: bool = True,
           views: int = 1) -> "PhaseLayout":
        """The layout of a run (or of a scenario, for a live view before any data).

        Parameters
        ----------
        run_or_scenario : RunData or dict
            A run, or its scenario as resolved (:meth:`controller.scenario.Scenario.to_dict`).
        plane : (int, int)
            The states drawn, 0-based.
        compute_sets : bool
            Build the design's sets (False: X only; the sizing pass of :func:`export_rrd`).
        views : int
            Phase planes stacked in the column (their nominal height shrinks with it).
        """
        from recordings.phase_sets import VIEW_PX

        scenario = run_or_scenario.scenario if isinstance(run_or_scenario, RunData) else run_or_scenario
        n = len(scenario["A"])
        if n < 2:
            return cls(plane=tuple(plane), sets=DesignSets(), frame=None, legend=[])
        sets = design_sets(scenario, plane) if compute_sets else DesignSets()
        legend = [(ps.label, ps.color) for ps in sets.sets]
        legend += [("trajectory", RUN_COLORS["trajectory"]), ("state (time cursor)", RUN_COLORS["state"]),
                   ("prediction (plan in force)", RUN_COLORS["nominal"])]
        if n == 2 and str(scenario.get("controller")) == "event":
            legend.append(("threshold sets (plan in force)", RUN_COLORS["thresholds"]))
        if sets.tube:
            legend.append(("tube to next sample (plan in force)", RUN_COLORS["tube"]))
        # one entry for the trigger states: their colours are the reasons', named in the
        # inter-event lane's legend (and a live view does not know the reasons to come)
        legend.append(("trigger states (colour: reason)", TRIGGER_MARK_COLOR))
        # the sizing pass has no sets: room for those a design defines (X and three)
        rows = len(legend) + (0 if compute_sets else 3)
        frame = phase_frame(scenario, plane, rows, (VIEW_PX[0], VIEW_PX[1] / max(views, 1)))
        return cls(plane=tuple(plane), sets=sets, frame=frame, legend=legend)

    def visual_bounds(self) -> rrb.VisualBounds2D | None:
        """The view's bounds, in the view's coordinates (the plane's y flipped)."""
        if self.frame is None:
            return None
        (x0, y0), (x1, y1) = self.frame.bounds
        return rrb.VisualBounds2D(x_range=(float(x0), float(x1)), y_range=(float(-y1), float(-y0)))


class _Sender:
    """Passes ``log`` / ``send_columns`` calls on to a recording stream, waiting for the file
    writer after every ``flush_rows`` rows sent.

    Rerun's batcher and file sink queue up to about 100 MB of chunks before they push back
    (``ChunkBatcherConfig.max_bytes_in_flight``, which the Python API does not expose), so
    columns sent faster than the writer compresses them pile up in memory in proportion to the
    run. A blocking ``flush`` every ``flush_rows`` rows bounds what is queued to the last few
    columns.
    """

    def __init__(self, rec: rr.RecordingStream, flush_rows: int) -> None:
        self.rec, self.flush_rows, self.pending = rec, flush_rows, 0

    def log(self, *args, **kwargs) -> None:
        self.rec.log(*args, **kwargs)

    def send_columns(self, entity: str, *, indexes: list, columns, rows: int) -> None:
        self.rec.send_columns(entity, indexes=indexes, columns=columns)
        self.pending += rows
        if self.pending >= self.flush_rows:
            self.rec.flush()
            self.pending = 0


class _Logger:
    """Sends the columns of one run, remembering what it sent (for the report).

    With ``rec=None`` nothing is built or sent: only the scalars' entities and value ranges
    go into ``report`` (the pass that gives the blueprint its y axes before any data). With
    ``release``, each of the run's columns is dropped from it once sent for the last time
    (:meth:`drop`).
    """

    def __init__(self, rec: _Sender | None, run: RunData, prefix: str, report: ExportReport,
                 max_plan_overlays: int, title: str, release: bool = False,
                 layout: "PhaseLayout | None" = None) -> None:
        self.rec, self.run, self.prefix, self.report = rec, run, prefix, report
        self.max_plan_overlays = max_plan_overlays
        self.title = title
        self.dt = run.dt
        self.layout = layout if layout is not None else PhaseLayout.of(run, compute_sets=False)
        self.plane = self.layout.plane
        self.styled: set[str] = set()
        self.release = release and rec is not None
        # what the phase plane draws of the plans (the first few, whole), and how many there were
        self.overlays = _overlays(run.plans, max_plan_overlays if rec is not None else 0, self.plane)
        self.plan_count = len(run.plans)

    def drop(self, *names: str) -> None:
        """With ``release``: replace the run's columns ``names`` by empty ones, so that what
        they held can go (the caller gave the run up: :func:`export_rrd`)."""
        if not self.release:
            return
        run = self.run
        for name in names:
            old = getattr(run, name)
            if isinstance(old, np.ndarray):
                new = np.zeros((0,) + old.shape[1:], old.dtype)
            elif isinstance(old, LinkTable):
                new = LinkTable.empty(old.link)
            else:
                new = []
            setattr(run, name, new)

    # -- low level -------------------------------------------------------------------------
    def path(self, rest: str) -> str:
        return _path(self.prefix, rest)

    def send(self, entity: str, steps: np.ndarray, build: Callable[[slice], Any],
             sim_s: np.ndarray | None = None) -> None:
        """Send the rows of an entity at ``steps`` (virtual times ``sim_s``, default
        ``steps * dt``) in pieces of at most :data:`PIECE_ROWS` rows; ``build(rows)`` gives
        the component columns of the rows ``rows`` (a slice)."""
        steps = np.asarray(steps, dtype=np.int64)
        sim = steps * self.dt if sim_s is None else np.asarray(sim_s, float)
        for a in range(0, len(steps), PIECE_ROWS):
            rows = slice(a, a + PIECE_ROWS)
            self.rec.send_columns(entity, indexes=[rr.TimeColumn("step", sequence=steps[rows]),
                                                   rr.TimeColumn("sim_time", duration=sim[rows])],
                                  columns=build(rows), rows=len(steps[rows]))

    def scalars(self, rest: str, steps: np.ndarray, values: np.ndarray, name: str,
                color: tuple[int, int, int] | None = None, points: bool = False,
                sim_s: np.ndarray | None = None, marker_size: float = 3.0, shared: bool = False) -> None:
        """One scalar entity (non-finite values left out), its style and its rows. ``shared``:
        its legend name is the same for every run of a recording (not prefixed with the run's
        label), so that equal names make one legend entry (the sets' bounds, the trigger dots)."""
        values = np.asarray(values, float)
        keep = np.isfinite(values)
        if not np.any(keep):
            return
        steps = np.asarray(steps)[keep]
        sim = None if sim_s is None else np.asarray(sim_s, float)[keep]
        entity = self.path(rest)
        self.report.entities[entity] = int(keep.sum())
        self.report.ranges[entity] = (float(values[keep].min()), float(values[keep].max()))
        if self.rec is None:
            return
        if entity not in self.styled:  # static: once (a live view sends an entity's rows in many calls)
            label = f"{self.title}: {name}" if self.title and not shared else name
            style = (rr.SeriesPoints(names=label, colors=color, marker_sizes=marker_size) if points
                     else rr.SeriesLines(names=label, colors=color))
            self.rec.log(entity, style, static=True)
            self.styled.add(entity)
        values = values[keep]
        self.send(entity, steps, lambda rows: rr.Scalars.columns(scalars=values[rows]), sim)

    # -- groups ----------------------------------------------------------------------------
    def guarantees(self, audit: dict | None) -> None:
        """One lane per guarantee of ``ncs audit`` (0 held, 1 a premise broken, 2 broken), and a
        text marker at the step where each breaks (:func:`recordings.audit.lanes`)."""
        if audit is None:
            return
        from recordings.audit import lanes

        for i, (name, lane) in enumerate(lanes(audit).items()):
            steps = np.arange(len(lane))
            self.scalars(f"audit/{guarantee_slug(name)}", steps, lane.astype(float), name,
                         color=AUDIT_COLORS[i % len(AUDIT_COLORS)], shared=True)
        if self.rec is None:
            return
        for g in audit["guarantees"]:
            if g["first_broken_step"] is None:
                continue
            why = f"explained by {g['explained_by']}" if g["explained_by"] else "UNEXPLAINED: no premise broke"
            text = f"{g['name']} broke at step {g['first_broken_step']} ({why})"
            level = "WARN" if g["explained_by"] else "ERROR"
            self.send(self.path("audit/broken"), np.array([int(g["first_broken_step"])]),
                      lambda rows, text=text, level=level: rr.TextLog.columns(text=[text], level=[level]))

    def plant(self) -> None:
        run = self.run
        T = run.steps
        kx = np.arange(run.x.shape[0])
        xs, us = series_names(run.scenario)
        for i in range(run.n):
            self.scalars(f"plant/state/x{i + 1}", kx, run.x[:, i], xs[i])
        for j in range(run.m):
            self.scalars(f"plant/input/u{j + 1}", np.arange(T), run.u[:, j], us[j])
        for i in range(run.w.shape[1]):
            self.scalars(f"plant/disturbance/w{i + 1}", np.arange(T), run.w[:, i], f"w{i + 1}")

    def constraints(self) -> None:
        """The bounds of X and U on the state and input lanes: each component's interval over
        the set, a line from step 0 to the run's last step (its expected length: a live view
        draws them before the run)."""
        run = self.run
        last = int(run.metadata.get("steps") or 0) or max(run.steps, 1)
        k = np.array([0, last], np.int64)
        for name, comp, color in (("X", "x", X_BOUND_COLOR), ("U", "u", U_BOUND_COLOR)):
            if name not in run.scenario:
                continue
            lo, hi = interval_bounds(run.polytope(name))
            names = (state_names if comp == "x" else input_names)(run.scenario)
            for i in range(lo.size):
                # both lines of a component under one name: one legend entry, with the numbers
                # (a short lane shows few ticks)
                label = f"{name}: {names[i]} in [{lo[i]:.4g}, {hi[i]:.4g}]"
                for side, value in (("min", lo[i]), ("max", hi[i])):
                    if np.isfinite(value):
                        self.scalars(f"constraints/{name}/{comp}{i + 1}_{side}", k, np.full(2, value),
                                     label, color=color, shared=True)

    def controller(self) -> None:
        run = self.run
        if not run.plans:
            return
        tk, lam, cost, H, status, note = _plan_columns(run.plans)
        for p in range(lam.shape[1]):
            self.scalars(f"controller/lambda/lambda{p + 1}", tk, lam[:, p], f"lambda{p + 1}", points=False)
        st = np.asarray(run.solve_times_s, float) * 1e6
        self.scalars("controller/solve_time_us", tk, st, "solve time (us)", points=True)
        self.scalars("controller/cost", tk, cost, "cost", points=True)
        self.scalars("controller/H", tk, H.astype(float), "H", points=True)
        if self.rec is None:
            return
        bad = [(int(t), f"{s}: {n}".rstrip(": ")) for t, s, n in zip(tk, status, note) if s != "optimal"]
        if bad:
            entity = self.path("controller/status")
            text = [b[1] for b in bad]
            self.send(entity, np.array([b[0] for b in bad]),
                      lambda rows: rr.TextLog.columns(text=text[rows], level=["WARN"] * len(text[rows])))
            self.report.entities[entity] = len(bad)

    def network(self) -> None:
        for link in LINKS:
            cols = _link_columns(self.run.messages(link))
            if cols is None:
                continue
            seq, sent_s, nbytes, status, delivered_s, delay = cols
            order = np.lexsort((seq, sent_s))  # by (sent_s, seq)
            seq, sent_s, nbytes, status = seq[order], sent_s[order], nbytes[order], status[order]
            delivered_s, delay = delivered_s[order], delay[order]
            color = LINK_COLORS[link]
            sent_k = self.step_of(sent_s)
            self.scalars(f"network/{link}/sent", sent_k, np.arange(1, len(seq) + 1), f"{link} sent",
                         color=color, sim_s=sent_s)
            self.scalars(f"network/{link}/bytes", sent_k, nbytes.astype(float),
                         f"{link} bytes", color=color, points=True, sim_s=sent_s)
            d = np.flatnonzero(status == 0)
            if d.size:
                d = d[np.lexsort((seq[d], delivered_s[d]))]  # by (delivered_s, seq)
                d_s = delivered_s[d]
                d_k = self.step_of(d_s)
                self.scalars(f"network/{link}/delivered", d_k, np.arange(1, d.size + 1),
                             f"{link} delivered", color=color, sim_s=d_s)
                self.scalars(f"network/{link}/delay_ms", d_k, delay[d],
                             f"{link} delay (ms)", color=color, points=True, sim_s=d_s)
            x = np.flatnonzero(status == 1)
            if x.size:
                x_s = sent_s[x]
                self.scalars(f"network/{link}/dropped", self.step_of(x_s), np.arange(1, x.size + 1),
                             f"{link} dropped", color=DROP_COLORS[link], sim_s=x_s)

    def step_of(self, seconds: np.ndarray) -> np.ndarray:
        """The step during which a virtual time falls (a delivery at 3.4 dt is seen at step 3)."""
        return np.floor(np.asarray(seconds, float) / self.dt + 1e-9).astype(np.int64)

    def triggers(self) -> None:
        run = self.run
        if not run.trigger_times:
            return
        tk = np.array(run.trigger_times, dtype=np.int64)
        gaps = np.diff(tk, prepend=tk[0]).astype(float)  # 0 for the first trigger
        reasons = np.array(run.trigger_reasons, dtype=object)
        entity = self.path("trigger/reason")
        if self.rec is not None:
            self.send(entity, tk, lambda rows: rr.TextLog.columns(text=list(reasons[rows]),
                                                                   level=["INFO"] * len(reasons[rows])))
            self.report.entities[entity] = len(tk)
        for reason in dict.fromkeys(reasons):
            sel = reasons == reason
            self.scalars(f"trigger/{entity_prefix(str(reason))}", tk[sel], gaps[sel], str(reason),
                         color=REASON_COLORS.get(reason, OTHER_REASON_COLOR), points=True)
        # The trigger instants marked on the state and input plots as well.
        kx = tk[tk < run.x.shape[0]]
        for i in range(run.n):
            self.scalars(f"trigger/on_state/x{i + 1}", kx, run.x[kx, i], "trigger instants",
                         color=TRIGGER_MARK_COLOR, points=True, marker_size=1.5, shared=True)
        ku = tk[tk < run.steps]
        for j in range(run.m):
            self.scalars(f"trigger/on_input/u{j + 1}", ku, run.u[ku, j], "trigger instants",
                         color=TRIGGER_MARK_COLOR, points=True, marker_size=1.5, shared=True)

    def phase(self) -> None:
        """The phase plane: y up (a flip of the plane's y under ``phase``), X and the design's
        sets, axes with ticks and the states' names, a legend, the trajectory, the current
        state, the trigger states, and each plan's prediction and threshold sets."""
        run = self.run
        if self.rec is None:
            return
        if run.n < 2:
            self.report.notes.append(f"{run.label}: no phase plane (the state has one component)")
            return
        rec, lay = self.rec, self.layout
        i, j = self.plane
        # Rerun's 2-D views have y down: the plane's entities sit under a transform that turns
        # it up, so that they hold the states themselves (the view's bounds are flipped with it)
        rec.log(self.path("phase"), rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        self.report.entities[self.path("phase")] = 1
        if run.n > 2:
            names = lay.frame.names if lay.frame else (f"x{i + 1}", f"x{j + 1}")
            self.report.notes.append(f"{run.label}: phase plane of ({names[0]}, {names[1]}) of {run.n} states "
                                     "(--plane i,j chooses); threshold sets are drawn for n = 2 only")
        for ps in lay.sets.sets:
            entity = self.path("phase/X" if ps.key == "X" else f"phase/sets/{ps.key}")
            rec.log(entity, rr.LineStrips2D([_closed(V) for V in ps.polygons], colors=[ps.color],
                                            radii=[-1.5 if ps.key == "X" else -1.0]), static=True)
            self.report.entities[entity] = 1
        self.report.notes.extend(f"{run.label}: {note}" for note in lay.sets.notes)
        self.axes()
        xy = run.x[:, [i, j]]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if xy.shape[0] == 0:
            return
        rec.log(self.path("phase/trajectory"), rr.LineStrips2D([xy], colors=[RUN_COLORS["trajectory"]],
                                                               radii=[-0.75]), static=True)
        self.report.entities[self.path("phase/trajectory")] = 1
        k = np.arange(xy.shape[0])
        # the state at the time cursor over every set and line of the plane
        rec.log(self.path("phase/state"), rr.Points2D.from_fields(draw_order=100.0), static=True)
        self.send(self.path("phase/state"), k,
                  lambda rows: rr.Points2D.columns(positions=xy[rows], radii=np.full(len(k[rows]), -5.0),
                                                   colors=np.tile(RUN_COLORS["state"], (len(k[rows]), 1))))
        self.report.entities[self.path("phase/state")] = len(k)
        if run.trigger_times:
            tk = np.array(run.trigger_times)
            tk = tk[tk < run.x.shape[0]]
            colors = [REASON_COLORS.get(r, OTHER_REASON_COLOR) for r in run.trigger_reasons[: len(tk)]]
            rec.log(self.path("phase/triggers"), rr.Points2D(run.x[tk][:, [i, j]], colors=colors, radii=-3.0,
                                                             labels=None), static=True)
            self.report.entities[self.path("phase/triggers")] = 1
        self.plan_overlays()

    def axes(self) -> None:
        """The plane's axes (a frame at X's bounds, ticks, their values, the states' names) and
        its legend (one coloured entry per thing drawn), static, in the plane's coordinates."""
        lay, rec = self.layout, self.rec
        f = lay.frame
        if f is None:
            self.report.notes.append(f"{self.run.label}: no axes in the phase plane (X is unbounded in it)")
        else:
            (x0, y0), (x1, y1) = f.box
            px = f.px
            tick = 6 * px
            strips = [np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])]
            strips += [np.array([[t, y0], [t, y0 - tick]]) for t in f.ticks[0]]
            strips += [np.array([[x0, y], [x0 - tick, y]]) for y in f.ticks[1]]
            rec.log(self.path("phase/axes/frame"), rr.LineStrips2D(strips, colors=[AXES_COLOR], radii=[-0.75]),
                    static=True)
            # a label is drawn centred under its point: the x ticks' under the frame, the y ticks'
            # left of it, raised by half a label's height to sit level with its tick
            pos = [[t, y0 - tick] for t in f.ticks[0]] + [[x0 - 30 * px, y + 8 * px] for y in f.ticks[1]]
            text = [_tick_text(t, f.ticks[0]) for t in f.ticks[0]] + [_tick_text(y, f.ticks[1]) for y in f.ticks[1]]
            rec.log(self.path("phase/axes/ticks"), rr.Points2D(pos, labels=text, colors=[AXES_COLOR], radii=[-0.5],
                                                              show_labels=True), static=True)
            rec.log(self.path("phase/axes/names"),
                    rr.Points2D([[0.5 * (x0 + x1), y0 - 24 * px], [x0 - 30 * px, y1 + 34 * px]],
                                labels=[f"{f.names[0]} →", f"↑ {f.names[1]}"], colors=[AXIS_NAME_COLOR],
                                radii=[-0.5], show_labels=True), static=True)
            for e in ("phase/axes/frame", "phase/axes/ticks", "phase/axes/names"):
                self.report.entities[self.path(e)] = 1
            entries = lay.legend
            if entries:
                at = f.legend_at
                pos = [at - np.array([0.0, r * f.legend_step]) for r in range(len(entries))]
                rec.log(self.path("phase/legend"),
                        rr.Points2D(pos, labels=[e[0] for e in entries], colors=[e[1] for e in entries],
                                    radii=[-2.5], show_labels=True), static=True)
                self.report.entities[self.path("phase/legend")] = 1

    def plan_overlays(self) -> None:
        run = self.run
        ov, self.overlays = self.overlays, _overlays([], 0, self.plane)
        if self.plan_count > len(ov.t):
            self.report.notes.append(
                f"{run.label}: prediction and threshold polytopes drawn for the first {len(ov.t)} of "
                f"{self.plan_count} plans " + ("(the run was read with only these plans whole)" if ov.cut
                                               else "(raise max_plan_overlays to draw more)"))
        if not len(ov.t):
            return
        drawn: dict[int, list[np.ndarray]] = {}  # plan -> its threshold strips, by step
        failed = 0
        if run.n == 2:
            where, sets = _threshold_sets(ov)
            for (b, i), (G, g), poly in zip(where, sets, threshold_polygons(sets)):
                if poly is None:  # the exact route: an empty or unbounded set has no polygon
                    try:
                        poly = threshold_polygon(G, g)
                    except (SetError, ValueError):
                        failed += 1
                        continue
                drawn.setdefault(b, []).append(_closed(ov.nominal[b][i] + poly))
        counts = [len(drawn.get(b, ())) for b in range(len(ov.t))]
        threshold_strips = [strip for b in range(len(ov.t)) for strip in drawn.get(b, ())]
        nominal_strips, tk = ov.nominal, ov.t
        self.send(self.path("phase/plan/nominal"), tk,
                  lambda rows: rr.LineStrips2D.columns(strips=_strips(nominal_strips[rows]),
                                                       colors=np.tile(RUN_COLORS["nominal"], (len(tk[rows]), 1)),
                                                       radii=np.full(len(tk[rows]), -1.0)))
        self.report.entities[self.path("phase/plan/nominal")] = len(tk)
        if threshold_strips:
            # one colour for every strip (a single instance is applied to all), as in the legend
            self.rec.log(self.path("phase/plan/thresholds"),
                         rr.LineStrips2D.from_fields(colors=[RUN_COLORS["thresholds"]]), static=True)
            # Rows with no polytope (scheduled plans) clear the previous plan's polytopes.
            ends = np.concatenate([[0], np.cumsum(counts)])
            self.send(self.path("phase/plan/thresholds"), tk,
                      lambda rows: rr.LineStrips2D.columns(
                          strips=_strips(threshold_strips[ends[rows.start]:ends[min(rows.stop, len(counts))]])
                      ).partition(counts[rows]))
            self.report.entities[self.path("phase/plan/thresholds")] = len(tk)
        if failed:
            self.report.notes.append(f"{run.label}: {failed} threshold set(s) empty or unbounded, not drawn")
        tube = self.layout.sets.tube
        if tube and ov.horizon is not None:
            # the tube of each plan until its next sample: nominal[j] + R_j, j = 1..H, R_j the
            # set the disturbance reaches in j open-loop steps (recordings.phase_sets.tube_sections)
            tcounts = [min(int(ov.horizon[b]), ov.nominal[b].shape[0] - 1, len(tube)) for b in range(len(ov.t))]
            tube_strips = [_closed(ov.nominal[b][j] + tube[j - 1]) for b in range(len(ov.t))
                           for j in range(1, tcounts[b] + 1)]
            tends = np.concatenate([[0], np.cumsum(tcounts)])
            entity = self.path("phase/plan/tube")
            self.rec.log(entity, rr.LineStrips2D.from_fields(colors=[RUN_COLORS["tube"]]), static=True)
            self.send(entity, tk, lambda rows: rr.LineStrips2D.columns(
                strips=_strips(tube_strips[tends[rows.start]:tends[min(rows.stop, len(tcounts))]])
            ).partition(tcounts[rows]))
            self.report.entities[entity] = len(tk)


@dataclass
class _Overlays:
    """What the phase plane draws of a run's first plans (:func:`_overlays`).

    ``t`` (B,) their steps; ``nominal`` their nominal predictions' (x1, x2), each (L+1, 2);
    ``event`` (B,) whether a plan has threshold sets (:func:`recordings.run_data.is_event_plan`);
    ``lam`` and ``tables`` its λ* and trigger tables; ``cut``: fewer than asked, because the
    run was read with only its first plans whole; ``horizon`` (B,) each plan's H.
    """

    t: np.ndarray
    nominal: list
    event: np.ndarray
    lam: list
    tables: list
    cut: bool = False
    horizon: np.ndarray | None = None  # (B,) H of each plan (its tube's steps)


def _overlays(plans, count: int, plane: tuple[int, int] = (0, 1)) -> _Overlays:
    """The first ``count`` plans' overlays: from a :class:`PlanSeries`' columns (no
    :class:`~controller.plan.Plan` is built; the plans kept whole, up to the first that was
    not), or from the plans of a simulated run."""
    count = max(0, int(count))
    if isinstance(plans, PlanSeries):
        c = min(count, len(plans))
        whole = np.flatnonzero(~plans.full[:c])
        c, cut = (int(whole[0]), True) if whole.size else (c, False)
        cols, n = plans.cols, plans.n
        # copies of the drawn plans' part of the flat columns, so that the run's columns can go
        # once sent (export_rrd's release) while the overlays wait for the phase plane
        at, lam_at = np.asarray(cols["nominal_at"][:c + 1], np.int64), np.asarray(cols["lam_at"][:c + 1], np.int64)
        flat = np.array(np.asarray(cols["nominal"], float)[at[0]:at[-1]]) if c else np.zeros(0)
        lam = np.array(np.asarray(cols["lam"], float)[lam_at[0]:lam_at[-1]]) if c else np.zeros(0)
        at, lam_at = at - at[0], lam_at - lam_at[0]
        event = np.array([plans.tables is not None and cols["kind"][b] == TRIGGER_EVENT and plans.horizon[b] > 1
                          for b in range(c)], bool)
        return _Overlays(t=plans.t[:c].copy(), nominal=[flat[at[b]:at[b + 1]].reshape(-1, n)[:, list(plane)]
                                                                for b in range(c)],
                         event=event, lam=[lam[lam_at[b]:lam_at[b + 1]] for b in range(c)],
                         tables=[plans.tables] * c, cut=cut, horizon=np.asarray(plans.horizon[:c], np.int64))
    chosen = list(plans[:count])
    return _Overlays(t=np.array([p.t for p in chosen], np.int64),
                     nominal=[np.asarray(p.nominal, float)[:, list(plane)] for p in chosen],
                     event=np.array([is_event_plan(p) for p in chosen], bool),
                     lam=[np.asarray(p.lam, float) for p in chosen], tables=[p.trigger for p in chosen],
                     horizon=np.array([p.horizon for p in chosen], np.int64))


def _threshold_sets(ov: _Overlays) -> tuple[list[tuple[int, int]], list[tuple[np.ndarray, np.ndarray]]]:
    """Every threshold set the overlays draw: ``(plan, step)`` and ``(G, g)``, by plan and step.

    A plan's steps i = 1, 2, ... while its prediction reaches them (i < L + 1) and its tables
    have them (i <= N - 1), as :attr:`controller.plan.Plan.G` lists them; the half-spaces of
    many plans at once (:meth:`controller.trigger_sets.TriggerTables.step_halfspaces`). Tables
    of the generator route have no half-space list: their sets are not drawn.
    """
    found: list[tuple[tuple[int, int], tuple[np.ndarray, np.ndarray]]] = []
    groups: dict[int, tuple[Any, list[int]]] = {}
    for b in np.flatnonzero(ov.event):
        T = ov.tables[b]
        groups.setdefault(id(T), (T, []))[1].append(int(b))
    for T, members in groups.values():
        if T.route != ROUTE_FACETS:
            continue
        members_a = np.asarray(members, np.int64)
        lam = np.array([ov.lam[b] for b in members], float).reshape(len(members), T.v)
        reach = np.array([ov.nominal[b].shape[0] for b in members])
        for i in range(1, T.steps + 1):
            live = np.flatnonzero(reach > i)
            if not live.size:
                break
            for rows, G, g in T.step_halfspaces(i, lam[live]):
                for j, r in enumerate(rows):
                    found.append(((int(members_a[live[r]]), i), (G, g[j])))
    found.sort(key=lambda item: item[0])
    return [w for w, _ in found], [gs for _, gs in found]


def _lane_range(ranges: dict[str, tuple[float, float]], contents: list[str]) -> rrb.ScalarAxis | None:
    """A y axis covering every entity a lane shows (the viewer's own fit can lag behind
    data that streams in, which leaves headless screenshots with empty-looking plots)."""
    def matches(path: str, c: str) -> bool:
        return path == c or (c.endswith("/**") and path.startswith(c[:-2]))

    include = [c for c in contents if not c.startswith("- ")]
    exclude = [c[2:] for c in contents if c.startswith("- ")]
    lo, hi = np.inf, -np.inf
    for entity, (a, b) in ranges.items():
        path = f"/{entity}"
        if any(matches(path, c) for c in include) and not any(matches(path, c) for c in exclude):
            lo, hi = min(lo, a), max(hi, b)
    if not np.isfinite(lo):
        return None
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
    return rrb.ScalarAxis(range=(lo - pad, hi + pad))


def blueprint(runs: Sequence[RunData], prefixes: Sequence[str],
              ranges: dict[str, tuple[float, float]] | None = None,
              layouts: Sequence[PhaseLayout] | None = None,
              guarantees: Sequence[str] = ()) -> rrb.Blueprint:
    """The trigger-timing layout: a grid of time series on one linked time axis (state with
    X's bounds, input with U's, λ* or H, transmissions, inter-event times by reason, the
    trigger log), the phase plane beside, y up.

    With several runs, each time series view overlays all of them, and each run has its own
    trigger lane and phase plane. ``ranges`` (entity -> (min, max)) fixes the y axes;
    ``layouts`` (one :class:`PhaseLayout` per run) the phase planes' bounds. The replay
    (:func:`export_rrd`) and the live view (:mod:`recordings.live_rerun`) both call this.
    The time axis is virtual time in seconds (``sim_time``); ``step`` is the other timeline.
    ``guarantees`` (the names of ``ncs audit``'s guarantees) adds a tab with a lane per
    guarantee (0 held, 1 a premise broken, 2 broken) and the log of the steps where they broke.
    """
    link = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)
    ranges = ranges or {}
    layouts = list(layouts) if layouts is not None else [PhaseLayout.of(r, compute_sets=False, views=len(runs))
                                                         for r in runs]

    def series(name: str, *rests: str, only: Sequence[str] | None = None) -> rrb.TimeSeriesView:
        # "- path" excludes (Rerun's query syntax)
        contents = [f"- /{_path(p, r[2:])}" if r.startswith("- ") else f"/{_path(p, r)}"
                    for p in (prefixes if only is None else only) for r in rests]
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=link,
                                  axis_y=_lane_range(ranges, contents),
                                  plot_legend=rrb.PlotLegend(corner="RightTop", visible=True))

    has_lambda = any(str(r.scenario.get("controller")) in ("event", "periodic") for r in runs)
    controller_lane = (series("λ* (interpolation)", "controller/lambda/**") if has_lambda
                       else series("H (steps to next sample)", "controller/H"))
    xs, us = state_names(runs[0].scenario), input_names(runs[0].scenario)
    state_lane = series(f"state {', '.join(xs)} and X", "plant/state/**", "trigger/on_state/**", "constraints/X/**")
    input_lane = series(f"input {', '.join(us)} and U", "plant/input/**", "trigger/on_input/**", "constraints/U/**")
    # sent and dropped: the deliveries are in the details tab (four entries fit a lane's legend)
    transmissions = series("transmissions (cumulative count)", *(f"network/{lk}/{what}" for lk in LINKS
                                                                 for what in ("sent", "dropped")))
    trigger_lanes = []
    for p, run in zip(prefixes, runs):
        title = f"{run.label + ': ' if len(runs) > 1 else ''}inter-event time (steps) by reason"
        # the initial trigger has no inter-event time (its 0 is a placeholder): in the log only
        trigger_lanes.append(series(title, "trigger/**", "- trigger/on_state/**", "- trigger/on_input/**",
                                    "- trigger/initial", only=[p]))
    log = rrb.TextLogView(name="trigger reasons", origin="/",
                          contents=[f"/{_path(p, 'trigger/reason')}" for p in prefixes]
                          + [f"/{_path(p, 'controller/status')}" for p in prefixes])
    phase_views = []
    for p, run, lay in zip(prefixes, runs, layouts):
        names = lay.frame.names if lay.frame is not None else ()
        what = f" ({names[0]}, {names[1]})" if names else ""
        phase_views.append(rrb.Spatial2DView(
            name=f"phase plane{what}{' ' + run.label if len(runs) > 1 else ''}", origin="/",
            contents=[f"/{_path(p, 'phase')}/**"], visual_bounds=lay.visual_bounds()))
    # three columns at 1280 px: state and input tall enough for their ticks; the controller,
    # the links and the triggers; the trigger log above the phase plane
    main = rrb.Horizontal(rrb.Vertical(state_lane, input_lane),
                          rrb.Vertical(controller_lane, transmissions, *trigger_lanes,
                                       row_shares=[2, 4] + [2] * len(trigger_lanes)),
                          rrb.Vertical(log, *phase_views, row_shares=[1] + [4] * len(phase_views)),
                          column_shares=[3, 3, 4], name="trigger timing")
    details = rrb.Vertical(
        series("disturbance w", "plant/disturbance/**"),
        series("solve time (µs)", "controller/solve_time_us"),
        series("optimal cost", "controller/cost"),
        series("deliveries (cumulative count)", *(f"network/{lk}/delivered" for lk in LINKS)),
        series("observed delay (ms)", *(f"network/{lk}/delay_ms" for lk in LINKS)),
        series("message size (bytes)", *(f"network/{lk}/bytes" for lk in LINKS)),
        name="details",
    )
    tabs = [main, details]
    if guarantees:
        lanes_ = [rrb.TimeSeriesView(name=f"{name}: 0 held, 1 premise broken, 2 broken", origin="/",
                                     contents=[f"/{_path(p, 'audit/' + guarantee_slug(name))}" for p in prefixes],
                                     axis_x=link, axis_y=rrb.ScalarAxis(range=(-0.2, 2.2)),
                                     plot_legend=rrb.PlotLegend(corner="RightTop", visible=len(prefixes) > 1))
                  for name in guarantees]
        broken = rrb.TextLogView(name="where a guarantee broke", origin="/",
                                 contents=[f"/{_path(p, 'audit/broken')}" for p in prefixes])
        tabs.append(rrb.Vertical(*lanes_, broken, name="guarantees (ncs audit)"))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def export_rrd(
    runs: RunData | Sequence[RunData],
    path: str | Path,
    *,
    max_plan_overlays: int = MAX_PLAN_OVERLAYS,
    recording_id: str | None = None,
    flush_rows: int = FLUSH_ROWS,
    release: bool = False,
    plane: tuple[int, int] = (0, 1),
    audits: Sequence[dict | None] | None = None,
) -> ExportReport:
    """Write one or several runs to a .rrd file with the trigger-timing blueprint.

    Parameters
    ----------
    runs : RunData or sequence of RunData
        One run is logged at the root; several are logged under ``<label>/`` each (labels
        must then be distinct).
    path : str or Path
        Output file (overwritten).
    max_plan_overlays : int
        Draw the prediction and thresholds of at most this many plans per run.
    recording_id : str, optional
        Fixed recording id (default: derived from the labels, so re-exports compare equal).
    flush_rows : int
        Wait for the file writer after every this many rows sent (bounds what Rerun queues).
    release : bool
        Give the runs up: each column of a run is emptied once it has been sent for the last
        time, so that the export does not hold the run and its Rerun columns at once (the runs
        keep their label, metadata, scenario and problems; their steps, plans and messages
        are left empty). For a caller that reads nothing of them afterwards (``ncs replay``).
    plane : (int, int)
        The two states of the phase plane, 0-based (``ncs replay --plane i,j``, 1-based).
    audits : sequence of dict or None, optional
        ``ncs audit``'s result of each run (:func:`recordings.audit.audit_recording`): a lane
        per guarantee in the "guarantees" tab.

    Returns
    -------
    ExportReport
    """
    runs = [runs] if isinstance(runs, RunData) else list(runs)
    if not runs:
        raise ValueError("export_rrd: give at least one run")
    if len(runs) == 1:
        prefixes = [""]
    else:
        prefixes = [entity_prefix(r.label) for r in runs]
        if len(set(prefixes)) != len(prefixes):
            raise ValueError(f"runs need distinct labels to share one recording, got {[r.label for r in runs]}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    report = ExportReport(path=path)
    start = time.perf_counter()
    # The blueprint's y axes need every scalar's value range, and Rerun wants the blueprint
    # before any data: a first pass computes only the ranges, then each column is built,
    # sent and dropped in turn (nothing of the run is held twice).
    sizing = ExportReport(path=path)
    for run in runs:
        if not (0 <= plane[0] < run.n and 0 <= plane[1] < run.n) and run.n >= 2:
            raise ValueError(f"plane {plane[0] + 1},{plane[1] + 1}: {run.label} has states 1..{run.n}")
    layouts = [PhaseLayout.of(run, plane, views=len(runs)) for run in runs]
    audits = list(audits) if audits is not None else [None] * len(runs)
    for run, prefix, lay in zip(runs, prefixes, layouts):
        dry = _Logger(None, run, prefix, sizing, max_plan_overlays, run.label if len(runs) > 1 else "", layout=lay)
        dry.plant()
        dry.constraints()
        dry.controller()
        dry.network()
        dry.triggers()
    names = list(dict.fromkeys(g["name"] for a in audits if a is not None for g in a["guarantees"]))
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or "+".join(p or runs[0].label
                                                                                   for p in prefixes))
    bp = blueprint(runs, prefixes, sizing.ranges, layouts, guarantees=names)
    report.views, report.layouts = view_ids(bp), layouts
    rec.save(path, default_blueprint=bp)
    try:
        sender = _Sender(rec, flush_rows)
        for run, prefix, lay, audit in zip(runs, prefixes, layouts, audits):
            log = _Logger(sender, run, prefix, report, max_plan_overlays, run.label if len(runs) > 1 else "",
                          release=release, layout=lay)
            log.guarantees(audit)
            log.plant()
            log.constraints()
            log.drop("w")
            log.controller()
            log.drop("plans", "solve_times_s")
            log.network()
            log.drop("uplink", "downlink")
            log.triggers()
            log.drop("u")
            log.phase()
            log.drop("x", "t", "trigger_times", "trigger_reasons", "fallback_steps", "events")
            if run.problems:
                report.notes.extend(f"{run.label}: {p}" for p in run.problems)
        rec.flush()
    finally:
        rec.disconnect()
    report.seconds = time.perf_counter() - start
    return report


# -- headless screenshots ----------------------------------------------------------------------
class ScreenshotError(RunError):
    """The headless viewer could not render (usually: no Vulkan driver installed)."""


def viewer_binary() -> str:
    """The real Rerun viewer binary shipped in the rerun-sdk wheel (not the Python wrapper)."""
    try:
        import rerun_cli

        candidate = Path(rerun_cli.__file__).parent / "rerun"
        if candidate.is_file():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ScreenshotError("no Rerun viewer binary found (is rerun-sdk installed in this environment?)")
    return found


def free_loopback_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def screenshot(rrd: str | Path, out_png: str | Path, *, width: int = 1280, height: int = 720,
               port: int | None = None, settle_s: float = 1.0, timeout_s: float = 30.0,
               at_s: float | None = None, view: str | None = None) -> Path:
    """Render a .rrd headless (with its blueprint) and save a PNG of the whole viewer.

    Starts its own viewer process bound to 127.0.0.1 on its own port, opens the file, waits
    until the viewer reports nothing left to load (the command line's ``--screenshot-to``
    can fire before lazily loaded chunks arrive and leave empty plots), lets it draw for
    ``settle_s`` and saves the screenshot; the process is ended before returning.

    ``at_s`` (virtual seconds) puts the time cursor there first, paused, on the ``sim_time``
    timeline: the phase plane then shows the state, the plan and the threshold sets of that
    moment (``ncs replay --at-step K`` passes the step's time; without it the cursor follows
    to the end, where no plan's sets are drawn). ``view`` (a view's id,
    :attr:`ExportReport.views`) saves that view alone.

    Raises
    ------
    ScreenshotError
        When the viewer does not start (without a Vulkan driver it panics: install Debian's
        ``mesa-vulkan-drivers``) or does not answer within ``timeout_s``.
    """
    from rerun.experimental import ViewerClient

    rrd, out_png = Path(rrd).resolve(), Path(out_png).resolve()
    if not rrd.is_file():
        raise ScreenshotError(f"{rrd}: no such recording")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    port = free_loopback_port() if port is None else port
    cmd = [viewer_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
           "--window-size", f"{width}x{height}", "--hide-welcome-screen"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout_s
    try:
        client = None
        while client is None:
            if proc.poll() is not None:
                err = (proc.stderr.read() if proc.stderr else "")[-600:]
                hint = " (no Vulkan driver? `apt-get install -y mesa-vulkan-drivers`)" if "adapter" in err.lower() \
                    or "vulkan" in err.lower() or "panic" in err.lower() else ""
                raise ScreenshotError(f"the headless viewer exited with status {proc.returncode}{hint}: {err.strip()}")
            if time.monotonic() > deadline:
                raise ScreenshotError(f"the headless viewer did not answer on 127.0.0.1:{port} within {timeout_s:.0f} s")
            try:
                candidate = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                candidate.get_state()
                client = candidate
            except (RuntimeError, ConnectionError, OSError, ValueError):
                time.sleep(0.1)
        client.open(str(rrd))
        while client.get_state().loading:
            if time.monotonic() > deadline:
                raise ScreenshotError(f"the viewer was still loading {rrd.name} after {timeout_s:.0f} s")
            time.sleep(0.1)
        if at_s is not None:
            client.set_time(TIMELINE, duration=float(at_s), play_state="paused")
        time.sleep(settle_s)
        client.save_screenshot(str(out_png), view_id=view)
        while not out_png.is_file():
            if time.monotonic() > deadline:
                raise ScreenshotError(f"the viewer did not write {out_png} within {timeout_s:.0f} s")
            time.sleep(0.05)
        return out_png
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
