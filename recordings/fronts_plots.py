"""Pictures of a sweep's fronts: PNG per metric and one self-contained HTML page.

Kept apart from :mod:`recordings.fronts` (pure) because it draws with matplotlib (Agg).
Each figure has one panel per network condition; in each, every controller's points (its
settings of the sweep's other keys; a colour per controller, a marker per system) with error
bars over the 90 % interval of both axes, the points on the Pareto front of that condition and
system ringed. A point whose Jp interval reaches past
:data:`JP_DRAWN_MAX` (a loop that diverged) is left off the picture, and the panel says so. The HTML page embeds the PNGs as base64 and
lists every point in a table, so it opens from anywhere with nothing beside it.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path
from typing import Sequence

from recordings.fronts import METRICS, conditions

LABELS = {"tx_per_step": "transmissions per step (uplink + downlink)",
          "bytes_per_step": "bytes per step (uplink + downlink)"}
# a loop that diverged has a Jp of 1e60 and more: it is listed in the table, not drawn, so that
# the other points keep a readable scale (the panel says how many were left off)
JP_DRAWN_MAX = 1e6
FILES = {"tx_per_step": "fronts_transmissions.png", "bytes_per_step": "fronts_bytes.png"}


def _drawable(p: dict, metric: str) -> bool:
    """Whether a point goes on the picture: finite, its Jp's 95 % bound within :data:`JP_DRAWN_MAX`."""
    values = [p[name][k] for name in ("Jp", metric) for k in ("mean", "median", "lo", "hi") if k in p[name]]
    return all(math.isfinite(v) for v in values) and p["Jp"]["hi"] <= JP_DRAWN_MAX


def _errors(pts: Sequence[dict], name: str, stat: str = "mean") -> list[list[float]]:
    # clipped at 0: with every seed equal, centre - lo can be -1e-16 and matplotlib refuses it
    return [[max(p[name][stat] - p[name]["lo"], 0.0) for p in pts],
            [max(p[name]["hi"] - p[name][stat], 0.0) for p in pts]]


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")  # one per system: Jp compares within a marker
JP_LABEL = "Jp = (1/T) Σ_{t<T} x(t)ᵀQ x(t) + u(t)ᵀR u(t)"
TITLE_CHARS_PER_INCH = 11  # what a line of the 9-point title holds per inch of figure, wrapped


def front_figure(points: Sequence[dict], metric: str, title: str = ""):
    """The figure of one metric: a panel per network condition, Jp on a log x axis.

    A colour per controller (scenario), a marker per ``system`` (runs of one system have Jp on
    one scale; two systems side by side are told apart, and the legend names them), the
    point's ``stat`` (mean or median) with the 90 % interval over seeds, and the title
    wrapped to the figure's width.

    Parameters
    ----------
    points : sequence of dict
        :func:`recordings.fronts.front_points`.
    metric : str
        One of :data:`recordings.fronts.METRICS`.
    title : str

    Returns
    -------
    matplotlib.figure.Figure
    """
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    conds = conditions(points)
    stat = next((p.get("stat", "mean") for p in points), "mean")
    scenarios = list(dict.fromkeys(p["scenario"] for p in points))
    systems = list(dict.fromkeys(p.get("system") for p in points))
    colors = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(scenarios)}
    markers = {s: MARKERS[i % len(MARKERS)] for i, s in enumerate(systems)}
    ncols = min(4, max(len(conds), 1))
    nrows = math.ceil(max(len(conds), 1) / ncols)
    width = 3.6 * ncols
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, 3.0 * nrows + 1.4), dpi=100,
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    for ax in axes.flat[len(conds):]:
        ax.set_visible(False)
    if not conds:
        axes.flat[0].set_visible(False)
    for ax, cond in zip(axes.flat, conds):
        hidden = 0
        for s in scenarios:
            for system in systems:
                here = [p for p in points if p["scenario"] == s and p.get("system") == system
                        and p["condition_label"] == cond and p["Jp"] is not None]
                pts = sorted((p for p in here if _drawable(p, metric)), key=lambda p: p["Jp"][stat])
                hidden += len(here) - len(pts)
                if not pts:
                    continue
                ax.errorbar([p["Jp"][stat] for p in pts], [p[metric][stat] for p in pts],
                            xerr=_errors(pts, "Jp", stat), yerr=_errors(pts, metric, stat), fmt=markers[system] + "-",
                            ms=4, lw=1, capsize=2, color=colors[s], label=s)
                front = [p for p in pts if p["front"].get(metric)]
                ax.scatter([p["Jp"][stat] for p in front], [p[metric][stat] for p in front], s=90,
                           facecolors="none", edgecolors="black", linewidths=0.8, zorder=4)
        if hidden:
            ax.text(0.02, 0.02, f"{hidden} point(s) not drawn: Jp > {JP_DRAWN_MAX:.0e} (a seed diverged)",
                    transform=ax.transAxes, fontsize=7, color="firebrick")
        ax.set_title(cond, fontsize=8)
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel(f"{JP_LABEL}\n({stat}, 90 % interval over seeds)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel(LABELS[metric], fontsize=8)
    legend = {}
    for ax in axes.flat:
        for h, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, Line2D([], [], color=h[0].get_color(), lw=1))
    if len(systems) > 1:  # the marker of each system, in the colour of none
        for system in systems:
            legend[f"system {system}"] = Line2D([], [], color="dimgray", marker=markers[system], lw=0)
    text = ((title + ": " if title else "") + f"{stat} and 90 % interval over seeds; ringed: on the Pareto "
            "front of its condition among controllers of the same system (plant, x(0), weights)"
            + ("; a marker per system: Jp compares within one marker only" if len(systems) > 1 else ""))
    fig.suptitle(textwrap.fill(text, int(width * TITLE_CHARS_PER_INCH)), fontsize=9)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="outside lower center", ncol=min(len(legend), 4),
                   fontsize=8)
    return fig


def write_front_pngs(points: Sequence[dict], out_dir: str | Path, title: str = "") -> list[Path]:
    """One PNG per metric (:data:`FILES`), each :func:`front_figure`.

    Parameters
    ----------
    points : sequence of dict
        :func:`recordings.fronts.front_points`.
    out_dir : str or Path
    title : str
        A line over the panels (the spec, say).

    Returns
    -------
    list of Path
    """
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for metric in METRICS:
        fig = front_figure(points, metric, title)
        path = out / FILES[metric]
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def _cell(s: dict | None, digits: int, stat: str = "mean") -> str:
    if s is None:
        return "&ndash;"
    return f"{s[stat]:.{digits}f} [{s['lo']:.{digits}f}, {s['hi']:.{digits}f}]"


def write_front_html(points: Sequence[dict], pngs: Sequence[Path], path: str | Path, title: str = "") -> Path:
    """One HTML page: the PNGs embedded as base64, then a table of every point.

    Parameters
    ----------
    points : sequence of dict
    pngs : sequence of Path
        Written by :func:`write_front_pngs`.
    path : str or Path
        The page to write.
    title : str

    Returns
    -------
    Path
    """
    path = Path(path)
    stat = next((p.get("stat", "mean") for p in points), "mean")
    images = "\n".join(
        f'<figure><img alt="{html.escape(p.name)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"><figcaption>{html.escape(p.name)}</figcaption></figure>'
        for p in pngs)
    head = ("<tr><th>controller</th><th>system</th><th>network</th><th>other keys</th><th>seeds</th><th>failed</th>"
            f"<th>Jp {stat} [5 %, 95 %]</th><th>transmissions / step</th><th>bytes / step</th>"
            "<th>front (tx, bytes)</th></tr>")
    body = "\n".join(
        f"<tr><td>{html.escape(p['scenario'])}</td><td>{html.escape(str(p.get('system') or ''))}</td>"
        f"<td>{html.escape(p['condition_label'])}</td>"
        f"<td>{html.escape(p['params_label'])}</td><td>{len(p['seeds'])}</td><td>{p['failed']}</td>"
        f"<td>{_cell(p['Jp'], 4, stat)}</td><td>{_cell(p['tx_per_step'], 3, stat)}</td>"
        f"<td>{_cell(p['bytes_per_step'], 1, stat)}</td>"
        f"<td>{'yes' if p['front'].get('tx_per_step') else 'no'}, {'yes' if p['front'].get('bytes_per_step') else 'no'}"
        f"</td></tr>"
        for p in points)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title or 'ncs sweep fronts')}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
img {{ max-width: 100%; }}
table {{ border-collapse: collapse; font-size: 0.85em; }}
td, th {{ border: 1px solid #ccc; padding: 2px 6px; text-align: left; }}
</style></head><body>
<h1>{html.escape(title or 'ncs sweep fronts')}</h1>
<p>Per controller and network condition: {stat} and 90 % interval (5th to 95th percentile) over
seeds. Transmissions and bytes count both links (uplink + downlink) per step; {html.escape(JP_LABEL)}.</p>
{images}
<h2>Points</h2>
<table>{head}
{body}
</table></body></html>
"""
    path.write_text(page, encoding="utf-8")
    return path


def write_fronts(points: Sequence[dict], out_dir: str | Path, title: str = "") -> list[Path]:
    """The PNGs and ``fronts.html`` in ``out_dir``; the paths written.

    Parameters
    ----------
    points : sequence of dict
    out_dir : str or Path
    title : str

    Returns
    -------
    list of Path
    """
    pngs = write_front_pngs(points, out_dir, title)
    return [*pngs, write_front_html(points, pngs, Path(out_dir) / "fronts.html", title)]
