"""What a sweep costs: runs per second at 1 and 2 workers and on a local Ray cluster.

``ncs bench sweep [SCENARIO] [--runs R] [--steps T] [--no-ray] [--json]``. Printed, not a timed
test; all measured in the same invocation, on the same machine. The sweep is R configurations
of SCENARIO (default ch2-event), seeds 0..R-1, T steps each (default 1000 runs of 1000 steps,
the issue's size; ``--runs`` makes it smaller), perfect network:

* the baseline: the same R runs one by one in this process
  (:func:`recordings.virtual_run.in_process_summary`, each scenario built from its dict as a
  worker does), the sum of their wall times;
* ``ncs sweep`` of them (:func:`network.sweeps.runner.run_sweep`, a fresh folder each time, the
  journal and ``results.parquet`` written as in a real sweep) at 1 worker, at 2 workers and
  with ``--ray local`` (2 CPUs; the cluster's start-up is timed and printed apart);
* the overhead: the 1-worker sweep's wall time over the baseline (aim: <= 1.2x), and over the
  sum of its runs' own wall times in the worker (measured at the same moment, so a change in
  the machine's load between the baseline and the sweep does not enter); the scaling: the
  1-worker wall time over the 2-worker one (at most 2 on 2 free cores).

The three tables are compared with each other (they must be equal: the runs are deterministic).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def bench_sweep(scenario: str = "ch2-event", runs: int = 1000, steps: int = 1000, use_ray: bool = True) -> dict:
    """Measure the sweep at 1 and 2 workers and on Ray against the runs done one by one.

    Parameters
    ----------
    scenario : str
        Built-in name or TOML file.
    runs : int
        Number of configurations (seeds 0..runs-1).
    steps : int
        Steps per run.
    use_ray : bool
        Also measure ``--ray local`` (skipped, and said so, when Ray is not installed).

    Returns
    -------
    dict
        ``runs``, ``steps``, ``scenario``, ``baseline_s``, ``modes`` (name -> ``wall_s``,
        ``runs_per_s``, ``startup_s``, ``runs_own_s``), ``overhead_1_worker``,
        ``overhead_1_worker_same_time``, ``scaling_1_to_2``, ``tables_equal`` and the
        printed ``lines``.
    """
    from controller.scenario import scenario_from_mapping
    from network.sweeps.runner import run_sweep
    from network.sweeps.spec import SweepSpec, expand
    from recordings.virtual_run import in_process_summary

    spec = SweepSpec(path=Path(scenario).resolve() if Path(scenario).exists() else Path.cwd() / "bench.toml",
                     scenarios=[str(Path(scenario).resolve()) if Path(scenario).exists() else scenario],
                     seeds=list(range(runs)), steps=steps, grid={}, cases=[], optional=frozenset())
    configs = expand(spec)
    t0 = time.perf_counter()
    for c in configs:
        in_process_summary(scenario_from_mapping(c.scenario_dict), c.seed, c.steps, run_id=c.run_id)
    baseline = time.perf_counter() - t0

    modes: dict[str, dict] = {}
    tables = {}
    plan = [("1 worker", {"workers": 1}), ("2 workers", {"workers": 2})]
    ray_note = None
    if use_ray:
        try:
            import ray  # noqa: F401

            plan.append(("ray local (2 CPUs)", {"workers": 2, "ray": "local"}))
        except ImportError:
            ray_note = "ray local: not measured (Ray is not installed: pip install 'ncs-cosim[ray]')"
    for name, kwargs in plan:
        startup = None
        if kwargs.get("ray"):
            import os

            import ray

            # started here, so that its start-up is reported apart from the runs
            t_start = time.perf_counter()
            root = str(Path(__file__).resolve().parents[2])
            env = {"PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
            ray.init(num_cpus=kwargs["workers"], include_dashboard=False, log_to_driver=False,
                     logging_level="ERROR", runtime_env={"env_vars": env})
            startup = time.perf_counter() - t_start
        try:
            with tempfile.TemporaryDirectory(prefix="ncs-bench-sweep-") as d:
                result = run_sweep(configs, [], d, **kwargs)
        finally:
            if startup is not None:
                ray.shutdown()
        modes[name] = {"wall_s": result.wall_s, "runs_per_s": runs / result.wall_s,
                       "failed": result.failed, "startup_s": startup, "runs_own_s": sum(result.run_wall_s)}
        tables[name] = [{k: v for k, v in r.items() if k != "recording"} for r in result.rows]
    first = next(iter(tables.values()))
    equal = all(t == first for t in tables.values())
    overhead = modes["1 worker"]["wall_s"] / baseline
    # the same ratio against the runs' own times in the worker, measured at the same moment:
    # immune to the machine's load changing between the baseline and the sweep
    overhead_same_time = modes["1 worker"]["wall_s"] / modes["1 worker"]["runs_own_s"]
    scaling = modes["1 worker"]["wall_s"] / modes["2 workers"]["wall_s"]
    lines = [
        f"ncs bench sweep: {runs} runs of {scenario}, {steps} steps each (seeds 0-{runs - 1}, perfect network)",
        f"  one by one in process (baseline): {baseline:8.1f} s  {runs / baseline:6.2f} runs/s",
    ]
    for name, m in modes.items():
        lines.append(f"  ncs sweep, {name + ':':20s}  {m['wall_s']:8.1f} s  {m['runs_per_s']:6.2f} runs/s"
                     + (f"  (+ {m['startup_s']:.1f} s to start the cluster)" if m["startup_s"] is not None else "")
                     + (f"  ({m['failed']} failed)" if m["failed"] else ""))
    if ray_note:
        lines.append("  " + ray_note)
    lines += [
        f"  overhead at 1 worker: {overhead:.2f}x the baseline (aim <= 1.2x); "
        f"{overhead_same_time:.2f}x the sum of its runs' own times in the worker",
        f"  scaling 1 -> 2 workers: {scaling:.2f}x",
        f"  tables equal across modes: {'yes' if equal else 'NO'}",
    ]
    return {"scenario": scenario, "runs": runs, "steps": steps, "baseline_s": baseline, "modes": modes,
            "overhead_1_worker": overhead, "overhead_1_worker_same_time": overhead_same_time,
            "scaling_1_to_2": scaling, "tables_equal": equal, "lines": lines}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the benchmark."""
    parser.add_argument("scenario", nargs="?", default="ch2-event", help="built-in name or TOML file")
    parser.add_argument("--runs", type=int, default=1000, help="configurations (seeds 0..R-1; default 1000)")
    parser.add_argument("--steps", type=int, default=1000, help="steps per run (default 1000)")
    parser.add_argument("--no-ray", action="store_true", help="skip the --ray local measurement")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    from controller.errors import UsageError

    if args.runs < 1 or args.steps < 1:
        raise UsageError("--runs and --steps: must be >= 1")
    result = bench_sweep(args.scenario, runs=args.runs, steps=args.steps, use_ray=not args.no_ray)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "lines"}))
    else:
        for line in result["lines"]:
            print(line)
    return 0
