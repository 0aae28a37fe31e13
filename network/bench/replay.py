"""Reading recordings of 10^3, 10^4 and 10^5 steps: ``ncs analyze``, ``ncs replay``, ``ncs verify``.

``ncs bench replay [--steps 1000 10000 100000] [--scenario ch2-event] [--json]``. Printed, not
a timed test (issue 11, item 4: analyze and replay <= 5 s each at 10^5 steps, verify <= 2x
``ncs simulate`` of the same steps, all with bounded memory).

For each length the scenario is simulated once in this process (seed 0) and the messages a
run over a perfect network records (:func:`recordings.run_data.messages_from_trajectory`) are
written through the recorder's writer (:class:`recordings.mcap_io.RecordingWriter`, with the
run metadata and format version the recorder writes), so a 10^5-step recording costs no
co-simulated run. Then the four commands run one after another, each in its own fresh process
as a user runs them (start-up and imports included):

* ``ncs simulate SCENARIO --steps T --json`` (the baseline, measured in the same run);
* ``ncs analyze REC.mcap --json``;
* ``ncs replay REC.mcap --rrd OUT.rrd`` (plan overlays capped as by default);
* ``ncs verify REC.mcap`` (which must say OK: the recording is the simulation's).

Each is timed on the wall clock and in CPU seconds (in a small wrapper process), and its peak
resident memory is the kernel's (``ru_maxrss`` of the wrapper's one child).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def write_recording(scenario: str, steps: int, path: Path, seed: int = 0) -> dict:
    """Simulate ``scenario`` for ``steps`` steps and write what a perfect-network run records.

    Parameters
    ----------
    scenario : str
        A built-in scenario name.
    steps : int
    path : Path
        The ``.mcap`` file to write.
    seed : int

    Returns
    -------
    dict
        ``triggers``, ``messages``, ``simulate_inproc_s`` (this process's simulation),
        ``write_s``, ``mcap_MB``.
    """
    import dataclasses

    from controller.scenario import builtin
    from network.design_cache import cached_controller
    from network.messages import FORMAT_VERSION, encode
    from plant.simulation import simulate
    from recordings.mcap_io import RecordingWriter
    from recordings.run_data import messages_from_trajectory

    scn = dataclasses.replace(builtin(scenario), steps=steps)
    ctrl = cached_controller(scn)
    t = time.perf_counter()
    traj = simulate(scn, seed=seed, controller=ctrl)
    sim_s = time.perf_counter() - t
    t = time.perf_counter()
    msgs = messages_from_trajectory(scn, traj, seed, run_id=f"bench{steps}")
    meta = {k: v for k, v in msgs[0][2].items() if k != "type"}
    w = RecordingWriter(path, {**meta, "format_version": FORMAT_VERSION})
    for topic, ts, msg in msgs:
        w.add(topic, msg["type"], encode(msg), ts)
    w.close()
    return {"triggers": len(traj.trigger_times), "messages": len(msgs), "simulate_inproc_s": sim_s,
            "write_s": time.perf_counter() - t, "mcap_MB": path.stat().st_size / 1e6}


# Runs one command and prints its wall time and its peak RSS. The peak is read in this small
# wrapper, not in the benchmark: Linux carries a process's high-water RSS over fork and exec
# (the child of a 2 GB parent reports at least 2 GB), so the command's parent must be small.
_WRAPPER = """
import os, resource, subprocess, sys, time
t = time.perf_counter()
rc = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
wall = time.perf_counter() - t
r = resource.getrusage(resource.RUSAGE_CHILDREN)
print(wall, r.ru_maxrss / 1024, rc, r.ru_utime + r.ru_stime)
"""


def timed_command(argv: list[str]) -> dict:
    """Run ``python -m network.cli ARGV`` in a fresh process: wall time, peak RSS, exit status.

    Returns
    -------
    dict
        ``s`` (wall seconds), ``MB`` (the command's peak resident set, MB), ``rc``, ``cpu_s``
        (its user + system CPU seconds: steadier than the wall clock on a shared machine).
    """
    cmd = [sys.executable, "-c", _WRAPPER, sys.executable, "-m", "network.cli", *argv]
    out = subprocess.run(cmd, stdout=subprocess.PIPE, check=True).stdout.decode().split()
    return {"s": float(out[0]), "MB": float(out[1]), "rc": int(out[2]), "cpu_s": float(out[3])}


def bench(steps_list: list[int], scenario: str = "ch2-event", echo: bool = True) -> list[dict]:
    """Time ``simulate``, ``analyze``, ``replay`` and ``verify`` at each length in ``steps_list``.

    Parameters
    ----------
    steps_list : list of int
        Lengths (steps) of the recordings.
    scenario : str
        The built-in scenario simulated and recorded.
    echo : bool
        Print one line per length.

    Returns
    -------
    list of dict
        One row per length: the recording's size, and per command its seconds (``*_s``),
        peak RSS (``*_MB``) and exit status (``*_rc``); ``verify_over_simulate``.
    """
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for steps in steps_list:
            mcap = Path(tmp) / f"bench{steps}.mcap"
            row: dict = {"steps": steps, **write_recording(scenario, steps, mcap)}
            commands = {
                "simulate": ["simulate", scenario, "--steps", str(steps), "--seed", "0", "--json"],
                "analyze": ["analyze", str(mcap), "--json"],
                "replay": ["replay", str(mcap), "--rrd", str(Path(tmp) / f"bench{steps}.rrd"), "--no-audit"],
                "verify": ["verify", str(mcap)],
            }
            for name, argv in commands.items():
                r = timed_command(argv)
                row[f"{name}_s"], row[f"{name}_MB"], row[f"{name}_rc"] = r["s"], r["MB"], r["rc"]
                row[f"{name}_cpu_s"] = r["cpu_s"]
            row["verify_over_simulate"] = row["verify_s"] / row["simulate_s"]
            row["verify_over_simulate_cpu"] = row["verify_cpu_s"] / row["simulate_cpu_s"]
            rows.append(row)
            if echo:
                print(f"{steps:>7d} steps ({row['messages']} messages, {row['mcap_MB']:.1f} MB): "
                      + ", ".join(f"{name} {row[name + '_s']:.2f} s (cpu {row[name + '_cpu_s']:.2f} s) / {row[name + '_MB']:.0f} MB"
                                  + ("" if row[name + "_rc"] == 0 else f" (exit {row[name + '_rc']})")
                                  for name in commands)
                      + f"; verify/simulate {row['verify_over_simulate']:.2f}x (cpu {row['verify_over_simulate_cpu']:.2f}x)",
                      flush=True)
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench replay``."""
    parser.add_argument("--steps", type=int, nargs="+", default=[1000, 10_000, 100_000],
                        help="lengths of the recordings (default 1000 10000 100000)")
    parser.add_argument("--scenario", default="ch2-event", help="built-in scenario (default ch2-event)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    rows = bench(args.steps, args.scenario, echo=not args.json)
    if args.json:
        print(json.dumps({"scenario": args.scenario, "rows": rows}))
    return 0
