"""Figures of ``ncs analyze --plots``: communication against performance, inter-event times.

Kept apart from :mod:`recordings.analysis` (pure, part of the core) because it draws with
matplotlib.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def write_plots(analyses: Sequence[dict], out_dir: str | Path) -> list[Path]:
    """Communication vs performance and inter-event histograms, as PNG files in ``out_dir``.

    Returns the paths written: ``communication_vs_performance.png`` (Jp against the
    transmissions per step, both links) and ``inter_event_histogram.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for a in analyses:
        if "Jp" not in a:
            continue
        per_step = (a["links"]["uplink"]["sent"] + a["links"]["downlink"]["sent"]) / max(a["steps"], 1)
        ax.scatter([per_step], [a["Jp"]], s=40, zorder=3)
        ax.annotate(a["label"], (per_step, a["Jp"]), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.set_xlabel("transmissions per step (uplink + downlink)")
    ax.set_ylabel("Jp")
    jp = [a["Jp"] for a in analyses if a.get("Jp", 0) > 0]
    if jp and max(jp) / min(jp) > 100:
        ax.set_yscale("log")  # a diverged run would flatten all the others
    ax.set_title("communication vs performance")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    p = out / "communication_vs_performance.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    longest = max((max(a["inter_event_times"], default=1) for a in analyses), default=1)
    bins = np.arange(0.5, longest + 1.5, 1.0)
    k = max(len(analyses), 1)
    width = 0.8 / k
    for i, a in enumerate(analyses):
        counts, _ = np.histogram(a["inter_event_times"], bins=bins)
        share = counts / max(counts.sum(), 1)  # recordings of different lengths side by side
        centers = np.arange(1, longest + 1) - 0.4 + width * (i + 0.5)
        ax.bar(centers, share, width=width, label=f"{a['label']} ({counts.sum()})")
    ax.set_xlabel("inter-event time (steps)")
    ax.set_ylabel("share of inter-event intervals")
    ax.set_xticks(np.arange(1, longest + 1))
    ax.set_title("inter-event times")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    p = out / "inter_event_histogram.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)
    return paths
