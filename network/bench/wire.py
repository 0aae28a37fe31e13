"""What an event-triggered run sends on the downlink, and what the plant's trigger test costs.

``ncs bench wire [--steps 1000] [--seed 0] [--json]``. On ``ch2-event`` and ``ch2-periodic`` with
the same seed it prints the plan messages' bytes (format 4, as the controller node encodes
them, and what format 3 sent: the same plans with their half-spaces ``G``, ``g``), the
downlink totals and their ratios, the one-off ``design`` message, and the plant's trigger
test per step: the plans decoded as the plant decodes them (λ* and the tables), the sets
rebuilt on first use, each step's deviation tested. The same test on the generator route
(the exact test on the generators, used beyond the facet limit) runs on the same states for comparison.
Bytes are deterministic; times depend on the (shared) machine.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

TARGET_RATIO = 1.2  # issue 10: event bytes per plan at most 1.2x the periodic run's


def _format3_size(msg: dict, plan) -> int:
    """Bytes of the same plan message in format 3 (``G``, ``g`` in every plan body)."""
    from network import messages as wire

    body = dict(msg["plan"])
    body["G"] = [np.asarray(G, float).tolist() for G in plan.G]
    body["g"] = [np.asarray(g, float).tolist() for g in plan.g]
    return len(wire.encode({**msg, "plan": body}))


def _trigger_test_us(traj, plans, x: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-step trigger-test times (µs) of a run's plans on its own states, and per plan the first test."""
    per_step, first = [], []
    k = -1
    for t in range(x.shape[0] - 1):
        if k + 1 < len(traj.trigger_times) and traj.trigger_times[k + 1] == t:
            k += 1
            fresh = True
        plan = plans[k]
        i = t - plan.t
        if not 1 <= i < plan.horizon:
            continue
        t0 = time.perf_counter()
        plan.deviation_inside(i, x[t] - plan.nominal[i])
        dt = (time.perf_counter() - t0) * 1e6
        (first if fresh else per_step).append(dt)
        fresh = False
    return per_step, first


def bench_wire(steps: int = 1000, seed: int = 0) -> dict:
    """Downlink bytes of ch2-event vs ch2-periodic, and the plant's trigger-test time.

    Parameters
    ----------
    steps : int
        Run length.
    seed : int

    Returns
    -------
    dict
        Per scenario ``plans``, ``bytes_per_plan`` and ``downlink_bytes`` (format 4) and the
        same in format 3; ``ratio_per_plan`` and ``ratio_downlink`` (event / periodic, format
        4 and 3), ``design_bytes``, ``table_floats``, ``route``, trigger-test medians and p99
        in µs (``test_us``, ``first_test_us`` with the rebuild, ``generator_test_us``), and
        ``lines``, the printed report.
    """
    from controller.interpolation import InterpolationMPC
    from controller.interpolation_design import design
    from controller.scenario import load_scenario
    from controller.trigger_sets import ROUTE_GENERATORS, trigger_tables
    from network import messages as wire
    from plant.simulation import simulate

    out: dict = {"steps": steps, "seed": seed}
    trajs = {}
    for name in ("ch2-event", "ch2-periodic"):
        scn = load_scenario(name)
        d = design(scn)
        traj = simulate(scn, seed=seed, steps=steps, controller=InterpolationMPC(d, scn.controller))
        trajs[name] = (scn, d, traj)
        msgs = [wire.plan_message(k, k, float(p.t), p) for k, p in enumerate(traj.plans)]
        sizes = [len(wire.encode(m)) for m in msgs]
        old = [_format3_size(m, p) for m, p in zip(msgs, traj.plans)]
        out[name] = {"plans": len(sizes), "bytes_per_plan": float(np.mean(sizes)), "downlink_bytes": int(sum(sizes)),
                     "format3_bytes_per_plan": float(np.mean(old)), "format3_downlink_bytes": int(sum(old))}
    ev, pe = out["ch2-event"], out["ch2-periodic"]
    out["ratio_per_plan"] = ev["bytes_per_plan"] / pe["bytes_per_plan"]
    out["ratio_downlink"] = ev["downlink_bytes"] / pe["downlink_bytes"]
    out["format3_ratio_per_plan"] = ev["format3_bytes_per_plan"] / pe["format3_bytes_per_plan"]
    out["format3_ratio_downlink"] = ev["format3_downlink_bytes"] / pe["format3_downlink_bytes"]

    scn, d, traj = trajs["ch2-event"]
    n, m = scn.n, scn.m
    design_msg = wire.design_message("controller", d.trigger)
    out["design_bytes"] = len(wire.encode(design_msg))
    out["table_floats"] = d.trigger.floats
    out["route"] = d.trigger.route
    tables = wire.tables_from_design(wire.decode("design", wire.encode(design_msg)), n)
    # the plant's side: each plan decoded from its bytes with the tables it got once
    plant_plans = [wire.plan_from_wire(wire.decode("plan", wire.encode(wire.plan_message(k, k, float(p.t), p)),
                                                   n, m)["plan"], n, m, tables) for k, p in enumerate(traj.plans)]
    per_step, first = _trigger_test_us(traj, plant_plans, traj.x)
    out["test_us"] = {"median": float(np.median(per_step)), "p99": float(np.percentile(per_step, 99))}
    out["first_test_us"] = {"median": float(np.median(first)), "p99": float(np.percentile(first, 99))}
    gen = trigger_tables(d.A, d.Phi_p, d.Wset, d.N, route=ROUTE_GENERATORS)
    gen_plans = [wire.plan_from_wire(wire.plan_to_wire(p), n, m, gen) for p in traj.plans]
    g_step, g_first = _trigger_test_us(traj, gen_plans, traj.x)
    every = g_step + g_first
    out["generator_test_us"] = {"median": float(np.median(every)), "p99": float(np.percentile(every, 99))}
    out["lines"] = [
        f"ch2-event vs ch2-periodic, seed {seed}, {steps} steps (plan messages as the controller node sends them)",
        f"{'':14}{'plans':>7}{'bytes/plan':>12}{'downlink B':>12}{'fmt 3 B/plan':>14}{'fmt 3 downlink':>16}",
        *(f"{name:14}{out[name]['plans']:>7}{out[name]['bytes_per_plan']:>12.1f}{out[name]['downlink_bytes']:>12}"
          f"{out[name]['format3_bytes_per_plan']:>14.1f}{out[name]['format3_downlink_bytes']:>16}"
          for name in ("ch2-event", "ch2-periodic")),
        f"event / periodic: bytes per plan {out['ratio_per_plan']:.2f}x (target <= {TARGET_RATIO}x: "
        f"{'met' if out['ratio_per_plan'] <= TARGET_RATIO else 'NOT met'}), downlink {out['ratio_downlink']:.2f}x"
        f" (format 3: {out['format3_ratio_per_plan']:.2f}x and {out['format3_ratio_downlink']:.2f}x)",
        f"design message, once: {out['design_bytes']} bytes ({out['table_floats']} floats, route {out['route']})",
        f"plant trigger test per step: median {out['test_us']['median']:.1f} us, p99 {out['test_us']['p99']:.1f} us; "
        f"first test of a plan (rebuilding its sets): median {out['first_test_us']['median']:.1f} us",
        f"  same states on the generator route (exact test on the generators, used beyond the facet limit): median "
        f"{out['generator_test_us']['median']:.1f} us, p99 {out['generator_test_us']['p99']:.1f} us",
    ]
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the benchmark."""
    parser.add_argument("--steps", type=int, default=1000, help="run length (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    result = bench_wire(steps=args.steps, seed=args.seed)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "lines"}))
    else:
        for line in result["lines"]:
            print(line)
    return 0

