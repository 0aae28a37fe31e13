"""Trigger-timing analysis of recorded runs, from the recording alone.

:func:`recorded_summary` is what ``ncs run --json`` prints for a recorded run (the keys of
:func:`recordings.metrics.run_summary`, which ``ncs simulate --json`` prints too, and the
transmissions and network counts recounted from the messages). :func:`analyze` gives, for one
recording, that summary plus what only a recording shows: the inter-event time distribution,
transmissions and bytes per link, observed delays, drops and recoveries, fallbacks, and whether
the recording is intact. Both read a :class:`~recordings.run_counts.RunStats`, the recording
reduced in one streaming pass to counts and the per-solve lists they print
(:mod:`recordings.run_counts`), never its per-step columns.

:func:`comparison_table` lays several analyses side by side; :func:`recordings.analysis_plots.write_plots` draws
communication against performance and the inter-event histograms (matplotlib, Agg backend).
"""

from __future__ import annotations

from collections import Counter
from typing import Sequence

import numpy as np

from controller.scenario import CH2_FAMILIES
from recordings.metrics import summary_of
from recordings.run_counts import RunStats
from recordings.run_data import LINKS

# What a valid recording may lack without being damaged: ``ncs play`` does not play the
# ``/diag`` messages (wall-clock solve times), so a run recorded again from a play has none.
# These lines of ``RunStats.problems`` are notes (``notes``), and leave ``intact`` true.
NOT_DAMAGE = ("no solve times in the recording (controller diagnostics missing)",)

# The chapter-2 controllers' default reading of (2.13h) (controller/interpolation.py), used
# when neither the recording's metadata nor the scenario's options name one.
CH2_DEFAULT_TERMINAL_READING = "x-block"


def terminal_reading(run: RunStats) -> str | None:
    """Which reading of (2.13h) the run used, as far as the recording says."""
    if run.metadata.get("terminal_reading") is not None:
        return run.metadata["terminal_reading"]
    reported = run.reports.get("controller", {}).get("terminal_reading")
    if reported is not None:
        return reported
    opts = run.scenario.get("options", {}) or {}
    if "terminal_reading" in opts:
        return opts["terminal_reading"]
    if run.scenario.get("controller") in CH2_FAMILIES:
        return CH2_DEFAULT_TERMINAL_READING
    return None


def recorded_summary(run: RunStats) -> dict:
    """What ``ncs run --json`` prints, less its wall-clock keys, from the run's recording.

    The launcher prints this for the run it recorded, and :func:`analyze` starts from it, so
    ``ncs run --json`` and ``ncs analyze --json`` agree by construction.

    Parameters
    ----------
    run : RunStats
        The recording's counts (:func:`recordings.run_counts.run_counts`,
        :func:`recordings.mcap_io.run_counts_from_file`).

    Returns
    -------
    dict
        :func:`recordings.metrics.run_summary`'s keys for the intact steps (only ``scenario``,
        ``controller``, ``seed`` and ``steps`` = 0 when no step is intact), then
        ``transmissions`` (:func:`transmissions`), ``network`` (:func:`network_summary`) and
        ``recording_complete``.
    """
    scenario = run.scenario.get("name", run.metadata.get("scenario", ""))
    controller = run.scenario.get("controller", run.metadata.get("controller"))
    seed = int(run.metadata.get("seed", run.scenario.get("seed", 0)))
    if run.steps == 0:
        out = {"scenario": scenario, "controller": controller, "seed": seed, "steps": 0}
    else:
        out = summary_of(
            scenario=scenario, controller=controller, seed=seed, steps=run.steps, Jp=run.Jp,
            trigger_times=run.trigger_times, lambda_first=run.lambda_first,
            constraint_violations=run.constraint_violations, diverged=run.diverged,
            infeasible_solves=run.infeasible_solves, terminal_reading=terminal_reading(run),
            solve_times_s=run.solve_times_s, horizons=run.horizons)
    out["transmissions"] = transmissions(run)
    out["network"] = network_summary(run)
    if "deadline_misses" in run.reports.get("plant", {}):  # real time: answers after the actuation instant
        out["deadline_misses"] = run.reports["plant"]["deadline_misses"]
    out["recording_complete"] = run.complete
    return out


def link_summary(run: RunStats, link: str) -> dict:
    """Transmissions, bytes, delays and losses of one link.

    The counter names are those of the shim's own counters (``network.shim.LinkCounters``):
    ``sent``, ``delivered``, ``dropped``, ``late``, ``bytes``, ``bytes_delivered``,
    ``mean_delay_ms``; ``unknown`` counts messages whose fate the recording does not show,
    ``delayed`` those delivered with a positive delay, and ``delay_ms`` the observed
    delay's distribution (the shim's delay of each delivered message).
    """
    if link not in LINKS:
        raise ValueError(f"unknown link {link!r} (one of {', '.join(LINKS)})")
    return dict(run.links[link])


def transmissions(run: RunStats) -> dict:
    """Per link ``sent``, ``delivered``, ``dropped``, ``late``, ``rejected``, ``bytes``: the
    ``transmissions`` of ``ncs run --json``, counted from the recorded messages (``rejected``:
    the shim's rejection events, which have no message of their own on the link)."""
    out = {}
    for link in LINKS:
        s = run.links[link]
        out[link] = {"sent": s["sent"], "delivered": s["delivered"], "dropped": s["dropped"], "late": s["late"],
                     "rejected": run.rejected_by_link[link], "bytes": s["bytes"]}
    return out


def network_summary(run: RunStats) -> dict:
    """The ``network`` block of ``ncs run --json``, from the telemetry and the nodes' events.

    ``fallback`` (the rule) comes from the plant's report or the scenario; every count is
    recounted from the recording (fallback steps from the telemetry, the rest from the
    ``<node>/event`` messages).
    """
    count = run.event_counts
    fallback = run.reports.get("plant", {}).get("fallback", (run.scenario.get("network") or {}).get("fallback"))
    return {
        "fallback": fallback,
        "late_plans": count["plant", "late_plan"],
        "expired_plans": run.expired_plans,
        "fallback_steps": run.fallback_steps,
        "fallback_events": count["plant", "fallback"],
        "resends": count["plant", "recovery"],
        "losses_seen": count["plant", "loss"],
        "unexpected": count["plant", "unexpected"],
        "rejected": {node: count[node, "rejected"] for node in ("plant", "controller", "shim", "recorder")},
        "mode": run.metadata.get("mode"),
        "compensate_steps": int((run.scenario.get("network") or {}).get("compensate_steps", 0)),
    }


def _check_against_reports(run: RunStats, trans: dict, net: dict) -> list[str]:
    """Where the nodes' own final counters (recorded reports) disagree with the recount."""
    out = []
    shim = run.reports.get("shim", {}).get("links", {})
    for link, counts in trans.items():
        for k, v in counts.items():
            if link in shim and k in shim[link] and shim[link][k] != v:
                out.append(f"{link} {k}: the shim counted {shim[link][k]}, the recording holds {v}")
    plant = run.reports.get("plant", {})
    for k, v in net.items():
        if k in plant and not isinstance(v, dict) and k != "fallback" and plant[k] != v:
            out.append(f"{k}: the plant counted {plant[k]}, the recording holds {v}")
    return out


def analyze(run: RunStats) -> dict:
    """Everything ``ncs analyze --json`` prints for one recording.

    The keys of :func:`recordings.metrics.run_summary` come first and equal the run's own
    summary; so do ``transmissions``, ``network``, ``recording_complete``, ``recording`` and
    ``run_id`` (recounted from the messages; a disagreement with the nodes' own recorded
    counters is listed under ``problems``). Then ``inter_event`` (distribution),
    ``trigger_reasons`` (counts), ``links`` (per link, :func:`link_summary`), ``recoveries``,
    ``fallback_steps``, ``events`` (counts by kind), ``label``, ``intact``, ``problems``
    (what is damaged or missing) and ``notes`` (what a valid recording lacks, :data:`NOT_DAMAGE`:
    the controller's diagnostics of a recording made again from ``ncs play``). Only the wall-clock keys of ``ncs run`` (``pids``,
    ``wall_s``, ``peak_rss_MB``, ``cpu_ms``) are not in a recording.
    """
    out = recorded_summary(run)
    counted = {k: out.pop(k) for k in ("transmissions", "network", "recording_complete")}
    gaps = out.setdefault("inter_event_times", [])  # none when no step is intact
    hist = Counter(int(g) for g in gaps)
    out["inter_event"] = {
        "histogram": {str(k): hist[k] for k in sorted(hist)},
        "mean": float(np.mean(gaps)) if gaps else None,
        "median": float(np.median(gaps)) if gaps else None,
        "min": int(min(gaps)) if gaps else None,
        "max": int(max(gaps)) if gaps else None,
    }
    out["trigger_reasons"] = dict(run.trigger_reasons)
    out["links"] = {link: link_summary(run, link) for link in LINKS}
    out["recoveries"] = run.trigger_reasons.get("recovery", 0)
    out["fallback_steps"] = run.fallback_steps
    out["events"] = dict(run.event_kinds)
    out.update(counted)
    if "recording" in run.metadata:
        out["recording"] = run.metadata["recording"]
    out["run_id"] = run.metadata.get("run_id")
    problems = [p for p in run.problems if p not in NOT_DAMAGE]
    problems += _check_against_reports(run, out["transmissions"], out["network"])
    out["label"] = run.label
    out["intact"] = not problems
    out["problems"] = problems
    out["notes"] = [p for p in run.problems if p in NOT_DAMAGE]
    return out


# -- several recordings -------------------------------------------------------------------------
TABLE_COLUMNS = (
    ("recording", lambda a: a["label"]),
    ("controller", lambda a: a["controller"]),
    ("steps", lambda a: a["steps"]),
    ("Jp", lambda a: f"{a['Jp']:.4f}" if abs(a["Jp"]) < 1e6 else f"{a['Jp']:.3e}"),
    ("solves", lambda a: a["solves"]),
    ("avg period", lambda a: "-" if a["avg_sampling_period"] is None else f"{a['avg_sampling_period']:.4f}"),
    ("trig<30", lambda a: a["triggers_first_30"]),
    ("up sent", lambda a: a["links"]["uplink"]["sent"]),
    ("up bytes", lambda a: a["links"]["uplink"]["bytes"]),
    ("down sent", lambda a: a["links"]["downlink"]["sent"]),
    ("down bytes", lambda a: a["links"]["downlink"]["bytes"]),
    ("dropped", lambda a: a["links"]["uplink"]["dropped"] + a["links"]["downlink"]["dropped"]),
    ("delay ms", lambda a: _fmt(a["links"]["uplink"]["delay_ms"]["max"], a["links"]["downlink"]["delay_ms"]["max"])),
    ("recov", lambda a: a["recoveries"]),
    ("viol", lambda a: a["constraint_violations"]),
    ("infeas", lambda a: a["infeasible_solves"]),
    ("solve us", lambda a: "-" if a["solve_time_us"]["median"] is None else f"{a['solve_time_us']['median']:.0f}"),
    ("intact", lambda a: "yes" if a["intact"] else "NO"),
)


def _fmt(*maxima: float | None) -> str:
    vals = [m for m in maxima if m is not None]
    return "-" if not vals else f"{max(vals):.2f}"


def comparison_table(analyses: Sequence[dict]) -> str:
    """One row per recording: performance against communication, as aligned text.

    Recordings that are not intact are listed under the table with what is wrong.
    """
    def cell(f, a) -> str:
        try:
            return str(f(a))
        except (KeyError, TypeError):  # a recording with no intact step has no Jp, ...
            return "-"

    header = [name for name, _ in TABLE_COLUMNS]
    rows = [[cell(f, a) for _, f in TABLE_COLUMNS] for a in analyses]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
    for a in analyses:
        for p in a["problems"]:
            lines.append(f"{a['label']}: {p}")
        for note in a.get("notes", ()):
            lines.append(f"{a['label']}: note: {note}")
    return "\n".join(lines)
