"""Chapter-2 design and decision over the thesis' system and user systems, at several horizons.

``ncs bench design [SCENARIO ...] [--horizons 5,10,20] [--repeats 300] [--json]``. Without
scenarios: the thesis' example (``ch2-event``) and every linear ``tests/systems/*.toml``. Per system
and horizon N: the design time (:func:`controller.interpolation_design.design`), the rows of
the QP (2.13), the decision time (median and p99 of ``step`` over closed-loop states), the
bytes of the plan at x(0) on the wire (:func:`network.messages.encode`) and the time of the
plant's trigger test (:meth:`plant.plan_buffer.PlanBuffer.trigger_reason`). A row that fails
says why.

The trigger sets (2.17) travel as λ* (wire format 4); the plant rebuilds them from tables,
by facets where those are few (the thesis' 2-D example) and from the generators beyond, so
no facet is enumerated for n >= 3 (:mod:`controller.trigger_sets`; the ``route`` column).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

SYSTEMS_DIR = Path(__file__).resolve().parents[2] / "tests" / "systems"


def bench_system(scn, repeats: int) -> dict:
    """One row: design, QP rows, decision median/p99, plan bytes, trigger-test time.

    Parameters
    ----------
    scn : Scenario
        A chapter-2 scenario (event-triggered).
    repeats : int
        Closed-loop states decided on.

    Returns
    -------
    dict
    """
    from controller import interpolation_design as idesign
    from controller.interpolation import InterpolationMPC
    from network.messages import encode, plan_message
    from plant.plan_buffer import PlanBuffer
    from plant.simulation import simulate

    row = {"system": scn.name, "n": scn.n, "m": scn.m, "N": scn.N}
    t0 = time.perf_counter()
    d = idesign.design(scn)
    row["design_s"] = time.perf_counter() - t0
    ctrl = InterpolationMPC.from_scenario(scn, design=d)
    # the (2.17) sets travel as λ* and are rebuilt by the plant: by facet tables where those
    # are small, by the generators beyond (controller/trigger_sets.py)
    row["route"] = d.trigger.route if d.trigger is not None else "-"
    row["qp_rows"] = int(ctrl._template.rows)
    row["zf_facets"] = int(d.Zf.H.shape[0])
    traj = simulate(scn.replace(steps=max(repeats, 30)), controller=ctrl)
    states = [traj.x[t] for t in range(repeats)]
    times = []
    for x in states:
        s = time.perf_counter()
        ctrl.step(0, x)
        times.append(time.perf_counter() - s)
    row["decision_median_us"] = float(np.median(times) * 1e6)
    row["decision_p99_us"] = float(np.percentile(times, 99) * 1e6)
    row["fallbacks"] = int(traj.fallback_steps)
    plan = ctrl.step(0, scn.x0).plan
    row["plan_bytes"] = len(encode(plan_message(0, 0, 0.0, plan)))
    buf = PlanBuffer()
    buf.install(plan, 0)
    x1 = plan.nominal[1] + 1e-6
    tt = []
    for _ in range(200):
        s = time.perf_counter()
        buf.trigger_reason(1, x1)
        tt.append(time.perf_counter() - s)
    row["trigger_test_us"] = float(np.median(tt) * 1e6)
    return row


def bench_design(specs: list[str], horizons: list[int], repeats: int = 300, progress=None) -> dict:
    """The table of ``ncs bench design``.

    Parameters
    ----------
    specs : list of str
        Built-in names or scenario files.
    horizons : list of int
    repeats : int, optional
    progress : callable, optional
        Called with a short label before each row.

    Returns
    -------
    dict
        ``rows`` (one dict per system and horizon) and ``lines`` (the printed table).
    """
    from controller.errors import NcsError
    from controller.scenario import load_scenario

    rows = []
    for spec in specs:
        for N in horizons:
            label = f"{Path(spec).stem} N={N}"
            if progress:
                progress(label)
            try:
                scn = load_scenario(spec)
                scn = scn.replace(N=N, controller="event")
                rows.append(bench_system(scn, repeats))
            except NcsError as exc:
                rows.append({"system": Path(spec).stem, "N": N, "error": str(exc)})
    head = (f"{'system':18s} {'n':>2s} {'m':>2s} {'N':>3s} {'design s':>9s} {'QP rows':>8s} "
            f"{'dec med us':>10s} {'dec p99 us':>10s} {'plan B':>8s} {'trig us':>8s} {'route':>10s}")
    lines = ["chapter-2 design and decision (one run on a shared machine: read ratios, not digits)", head]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['system']:18s} {'':>2s} {'':>2s} {r['N']:3d}  failed: {r['error']}")
            continue
        lines.append(f"{r['system']:18s} {r['n']:2d} {r['m']:2d} {r['N']:3d} {r['design_s']:9.2f} "
                     f"{r['qp_rows']:8d} {r['decision_median_us']:10.0f} {r['decision_p99_us']:10.0f} "
                     f"{r['plan_bytes']:8d} {r['trigger_test_us']:8.1f} {r['route']:>10s}")
    return {"rows": rows, "lines": lines}


def cli_design_cpu(spec: str = "ch2-event") -> dict:
    """CPU of ``ncs design SPEC --json`` in a fresh process, with an empty cache, then cached.

    Issue 32, item 8's aim (a cached call at most 1 s of CPU, interpreter start included),
    measured by the OS: ``getrusage`` of the children, user + system, one child per call,
    into a temporary ``NCS_CACHE_DIR`` so that the first call designs.

    Parameters
    ----------
    spec : str, optional
        A built-in name or a scenario file.

    Returns
    -------
    dict
        ``first_cpu_s``, ``cached_cpu_s`` and ``cached`` (what the second call's JSON said).
    """
    import os
    import resource
    import subprocess
    import sys
    import tempfile

    cmd = [sys.executable, "-m", "network.cli", "design", spec, "--json"]
    with tempfile.TemporaryDirectory(prefix="ncs-bench-design-") as cache:
        env = {**os.environ, "NCS_CACHE_DIR": cache}
        cpu, out = [], None
        for _ in range(2):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600, env=env)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu.append((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
    return {"first_cpu_s": cpu[0], "cached_cpu_s": cpu[1], "cached": json.loads(out.stdout)["design_cached"]}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench design``."""
    parser.add_argument("scenarios", nargs="*", help="built-in names or TOML files "
                        "(default: ch2-event and tests/systems/*.toml)")
    parser.add_argument("--horizons", default="5,10,20", help="comma-separated N (default 5,10,20)")
    parser.add_argument("--repeats", type=int, default=300, help="closed-loop states decided on (default 300)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its table; exit status 0."""
    import sys

    from controller.errors import UsageError

    try:
        horizons = [int(h) for h in args.horizons.split(",")]
    except ValueError:
        raise UsageError(f"--horizons: comma-separated integers, got {args.horizons!r}") from None
    if args.repeats < 1 or any(h < 1 for h in horizons):
        raise UsageError("--repeats and --horizons must be positive")
    # the linear systems: the [model] files are chapter 3's (``ncs bench minmax FILE``)
    linear = [p for p in sorted(SYSTEMS_DIR.glob("*.toml")) if "[model]" not in p.read_text()]
    specs = args.scenarios or ["ch2-event"] + [str(p) for p in linear]
    result = bench_design(specs, horizons, args.repeats,
                          progress=lambda label: print(f"bench design: {label}", file=sys.stderr))
    print("bench design: ncs design ch2-event --json, cold then cached", file=sys.stderr)
    cli = result["cli"] = cli_design_cpu("ch2-event")
    result["lines"].append(f"ncs design ch2-event --json in a fresh process: {cli['first_cpu_s']:.2f} s of CPU "
                           f"designing, {cli['cached_cpu_s']:.2f} s cached ({cli['first_cpu_s'] / cli['cached_cpu_s']:.1f}x; "
                           "issue 32's aim: cached <= 1 s)")
    if args.json:
        print(json.dumps(result))
    else:
        for line in result["lines"]:
            print(line)
    return 0
