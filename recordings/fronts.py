"""Communication-performance fronts of a sweep: pure computation over its result rows.

A *point* is one controller (scenario) with one setting of the sweep's other keys under one
network condition, summarised over its seeds: the mean, the median and the 90 % interval (the
5th and 95th percentiles, numpy's default linear interpolation) of

* ``Jp``, the performance index of the run;
* ``tx_per_step``: messages sent on both links (uplink + downlink ``transmissions.*.sent``)
  per step, as ``ncs analyze --plots`` counts communication;
* ``bytes_per_step``: bytes sent on both links (``transmissions.*.bytes``) per step.

The network condition of a row is the values of its ``network.*`` grid keys; its remaining
grid keys (``options.beta``, ``N``, ...) tell the points of one controller apart. Within a
condition and a system (the row's ``system``: the same plant, sets, weights, x(0) and T, so
that Jp is on one scale) a point is on the *front* for a metric when no other point has both
a lower mean Jp and a lower mean of that metric (Pareto, both minimised); with ``stat="median"``
(``ncs sweep --stat median``) the medians stand for the means, so that one diverging seed
does not move a point (it moved a mean Jp from 25 to 43.7). Failed runs are counted, not
averaged. Drawn by :mod:`recordings.fronts_plots`.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

METRICS = ("tx_per_step", "bytes_per_step")
INTERVAL = (5.0, 95.0)  # percentiles of the 90 % interval over seeds
STATS = ("mean", "median")  # what stands for a point's seeds (ncs sweep --stat)
NETWORK_PREFIX = "network."


def row_metrics(row: dict) -> dict[str, float]:
    """``Jp``, ``tx_per_step`` and ``bytes_per_step`` of one successful row.

    Parameters
    ----------
    row : dict
        A row of ``results.parquet`` (``transmissions`` as a nested dict).

    Returns
    -------
    dict
    """
    t = row["transmissions"]
    steps = max(int(row["steps"]), 1)
    return {
        "Jp": float(row["Jp"]),
        "tx_per_step": (t["uplink"]["sent"] + t["downlink"]["sent"]) / steps,
        "bytes_per_step": (t["uplink"]["bytes"] + t["downlink"]["bytes"]) / steps,
    }


def _stat(values: Sequence[float]) -> dict:
    v = np.asarray(values, dtype=float)
    lo, hi = np.percentile(v, INTERVAL)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "lo": float(lo), "hi": float(hi)}


def condition_label(condition: dict[str, Any]) -> str:
    """``"loss 0.05, delay_ms 4"``; a key the sweep did not set reads ``default``."""
    if not condition:
        return "as in the scenario"
    return ", ".join(f"{k[len(NETWORK_PREFIX):]} {'default' if v is None else v}" for k, v in condition.items())


def params_label(params: dict[str, Any]) -> str:
    """``"options.beta 5"`` for the point's other keys (empty when there are none set)."""
    return ", ".join(f"{k} {v}" for k, v in params.items() if v is not None)


def _pareto(points: list[dict], metric: str, stat: str) -> None:
    for p in points:
        p["front"][metric] = not any(
            q is not p and q["Jp"][stat] <= p["Jp"][stat] and q[metric][stat] <= p[metric][stat]
            and (q["Jp"][stat] < p["Jp"][stat] or q[metric][stat] < p[metric][stat])
            for q in points)


def front_points(rows: Sequence[dict], keys: Sequence[str], stat: str = "mean") -> list[dict]:
    """The points of the fronts, one per (scenario, other keys, network condition).

    Parameters
    ----------
    rows : sequence of dict
        The rows of ``results.parquet`` (``pyarrow.parquet.read_table(...).to_pylist()``).
    keys : sequence of str
        The sweep's grid keys.
    stat : str
        ``mean`` or ``median`` (:data:`STATS`): what stands for a point's seeds on the front.

    Returns
    -------
    list of dict
        In first-seen order. Each: ``scenario``, ``controller``, ``condition`` (network key ->
        value), ``condition_label``, ``params`` (other key -> value), ``params_label``,
        ``system``, ``seeds`` (of the runs that finished), ``failed`` (count), ``Jp``,
        ``tx_per_step``, ``bytes_per_step`` (each ``{"mean", "median", "lo", "hi"}``; None
        without a finished run), ``stat`` and ``front`` (metric -> on the Pareto front of its
        condition and system, by ``stat``).

    Raises
    ------
    ValueError
        ``stat`` is not one of :data:`STATS`.
    """
    if stat not in STATS:
        raise ValueError(f"stat: one of {', '.join(STATS)}, got {stat!r}")
    net_keys = [k for k in keys if k.startswith(NETWORK_PREFIX)]
    other_keys = [k for k in keys if not k.startswith(NETWORK_PREFIX)]
    groups: dict[tuple, dict] = {}
    for row in rows:
        condition = {k: row.get(k) for k in net_keys}
        params = {k: row.get(k) for k in other_keys}
        gk = (row["scenario"], repr(sorted(params.items())), repr(sorted(condition.items())))
        g = groups.setdefault(gk, {"scenario": row["scenario"], "controller": row.get("controller"),
                                   "system": row.get("system"),
                                   "condition": condition, "params": params, "ok": [], "failed": 0})
        if row["status"] == "ok":
            g["ok"].append(row)
            g["controller"] = g["controller"] or row.get("controller")
        else:
            g["failed"] += 1
    points = []
    for g in groups.values():
        ms = [row_metrics(r) for r in g["ok"]]
        p = {"scenario": g["scenario"], "controller": g["controller"], "system": g["system"],
             "condition": g["condition"],
             "condition_label": condition_label(g["condition"]), "params": g["params"],
             "params_label": params_label(g["params"]), "seeds": [int(r["seed"]) for r in g["ok"]],
             "failed": g["failed"], "stat": stat, "front": {}}
        for name in ("Jp",) + METRICS:
            p[name] = _stat([m[name] for m in ms]) if ms else None
        points.append(p)
    by_condition: dict[tuple, list[dict]] = {}
    for p in points:
        by_condition.setdefault((p["condition_label"], p["system"]), []).append(p)
    for group in by_condition.values():
        finished = [p for p in group if p["Jp"] is not None]
        for metric in METRICS:
            _pareto(finished, metric, stat)
        for p in group:
            if p["Jp"] is None:
                p["front"] = {m: False for m in METRICS}
    return points


def conditions(points: Sequence[dict]) -> list[str]:
    """The network conditions' labels in first-seen order."""
    out: list[str] = []
    for p in points:
        if p["condition_label"] not in out:
            out.append(p["condition_label"])
    return out
