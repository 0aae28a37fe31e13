"""Replay time of recordings of 10^3, 10^4 and 10^5 steps: write, read, analyse, export.

``ncs bench replay [--steps 1000 10000 100000] [--base 1000] [--json]``. Printed, not a
timed test.

A run of the thesis' event-triggered controller (``ch2-event``, seed 0) is simulated once for
``--base`` steps and tiled to each length (plans and trigger instants shifted), so every length
has the same trigger density as a real run without paying for 10^5 solves. For each length it
times, separately: writing the MCAP recording (the recorder's writer), reading it back into
:class:`~recordings.run_data.RunData`, the analysis, and the Rerun export (with the default
cap on drawn threshold polytopes, and without the phase-plane overlays).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from plant.simulation import Trajectory


def tiled(traj: Trajectory, steps: int) -> Trajectory:
    """``traj`` repeated (shifted in time) up to ``steps`` steps."""
    from plant.simulation import Trajectory

    T = traj.u.shape[0]
    reps = -(-steps // T)
    x = np.vstack([traj.x[:T]] * reps + [traj.x[T:T + 1]])[: steps + 1]
    u = np.vstack([traj.u] * reps)[:steps]
    w = np.vstack([traj.w] * reps)[:steps]
    out = Trajectory(x=x, u=u, w=w)
    for r in range(reps):
        for t, reason, plan, st in zip(traj.trigger_times, traj.trigger_reasons, traj.plans, traj.solve_times_s):
            k = t + r * T
            if k < steps:
                out.trigger_times.append(k)
                out.trigger_reasons.append(reason)
                out.plans.append(dataclasses.replace(plan, t=k))
                out.solve_times_s.append(st)
    return out


def _write_mcap(messages, path: Path) -> None:
    """Write through the recorder's MCAP writer, as ``ncs run`` does."""
    from network.messages import encode
    from recordings.mcap_io import RecordingWriter

    w = RecordingWriter(path, {"run_id": messages[0][2].get("run_id", "bench")})
    for topic, ts, msg in messages:
        w.add(topic, msg["type"], encode(msg), ts)
    w.close()


def _read_mcap(path: Path) -> list[tuple]:
    from recordings.mcap_io import read_recording

    return [(m.topic, m.log_time_ns, m.data, len(m.raw)) for m in read_recording(path).messages]


def bench(steps_list: list[int], base: int, echo: bool = True) -> list[dict]:
    """Time each stage of the replay for recordings of each length in ``steps_list``.

    Parameters
    ----------
    steps_list : list of int
        Lengths (steps) of the recordings.
    base : int
        Steps actually simulated, then tiled to each length.
    echo : bool
        Print progress and one line per length.

    Returns
    -------
    list of dict
        One row per length: sizes and the seconds of each stage.
    """
    from controller.scenario import builtin
    from plant.simulation import simulate
    from recordings.analysis import analyze
    from recordings.replay_rerun import MAX_PLAN_OVERLAYS, export_rrd
    from recordings.run_data import messages_from_trajectory, run_data_from_messages

    scn = builtin("ch2-event")
    t0 = time.perf_counter()
    traj = simulate(scn, seed=0, steps=base)
    if echo:
        print(f"simulated ch2-event for {base} steps in {time.perf_counter() - t0:.1f} s "
              f"({len(traj.trigger_times)} triggers); tiling to each length")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for steps in steps_list:
            tr = tiled(traj, steps)
            msgs = messages_from_trajectory(scn, tr, 0, run_id=f"bench{steps}")
            row = {"steps": steps, "triggers": len(tr.trigger_times), "messages": len(msgs)}
            mcap = Path(tmp) / f"bench{steps}.mcap"
            t = time.perf_counter()
            _write_mcap(msgs, mcap)
            row["write_mcap_s"] = time.perf_counter() - t
            row["mcap_MB"] = mcap.stat().st_size / 1e6
            t = time.perf_counter()
            msgs = _read_mcap(mcap)
            row["read_mcap_s"] = time.perf_counter() - t
            t = time.perf_counter()
            run = run_data_from_messages(msgs)
            row["build_s"] = time.perf_counter() - t
            t = time.perf_counter()
            analyze(run)
            row["analyze_s"] = time.perf_counter() - t
            rep = export_rrd(run, Path(tmp) / f"bench{steps}.rrd", max_plan_overlays=MAX_PLAN_OVERLAYS)
            row["export_rrd_s"] = rep.seconds
            row["rrd_MB"] = (Path(tmp) / f"bench{steps}.rrd").stat().st_size / 1e6
            rep = export_rrd(run, Path(tmp) / f"bench{steps}-plain.rrd", max_plan_overlays=0)
            row["export_rrd_no_overlays_s"] = rep.seconds
            rows.append(row)
            if echo:
                print("  " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                                       for k, v in row.items()), flush=True)
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench replay``."""
    parser.add_argument("--steps", type=int, nargs="+", default=[1000, 10_000, 100_000],
                        help="lengths of the recordings (default 1000 10000 100000)")
    parser.add_argument("--base", type=int, default=1000,
                        help="steps actually simulated, then tiled (default 1000)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    rows = bench(args.steps, args.base, echo=not args.json)
    if args.json:
        print(json.dumps({"base": args.base, "rows": rows}))
    return 0
