"""One self-triggered min-max decision (all H) against cvxpy.

``ncs bench minmax [--samples N] [--seed S] [--backend daqp|osqp] [--json]``. Printed, not a
timed test. Compares, in the same run and on the same states,

* the online solver of :mod:`controller.minmax` (constraint generation on small dense QPs,
  DAQP by default or OSQP with ``--backend osqp``, exact worst case by the split cost), and
* the same problem through cvxpy + Clarabel with every vertex row at once
  (:func:`controller.minmax_qp.solve_all_rows_cvxpy`),

and prints the median time per decision, the ratio, and the largest value difference.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def bench_minmax(samples: int = 20, seed: int = 0, backend: str = "daqp", echo: bool = True) -> dict:
    """Time one ``ch3-self`` decision (every horizon) by our solver and by cvxpy + Clarabel.

    Parameters
    ----------
    samples : int
        Number of random states (uniform in the box [-12, 12] x [-5, 5]).
    seed : int
        Seed of the states.
    backend : {"daqp", "osqp"}
        The QP solver of the constraint generation.
    echo : bool
        Print the report.

    Returns
    -------
    dict
        Median and p99 times (ms), their ratio, and the largest relative value difference.

    Raises
    ------
    RuntimeError
        If the two solvers disagree on feasibility at a state.
    """
    from controller.minmax_qp import solve_all_rows_cvxpy
    from controller.registry import build_controller
    from controller.scenario import builtin

    scn = builtin("ch3-self")
    ctrl = build_controller(scn.replace(options={**scn.options, "qp_backend": backend}))
    rng = np.random.default_rng(seed)
    states = [rng.uniform([-12, -5], [12, 5]) for _ in range(samples)]
    ctrl.step(0, states[0])  # first call pays for lazy setup
    fast, ref, diffs = [], [], []
    for x in states:
        t0 = time.perf_counter()
        sols = ctrl.solve_all(x)
        fast.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        refs = [solve_all_rows_cvxpy(ctrl.tables[H], x) for H in ctrl.settings.horizons]
        ref.append(time.perf_counter() - t0)
        for s, r in zip(sols, refs):
            if s.feasible != r.feasible:
                raise RuntimeError(f"feasibility disagrees at x={x}, H={s.H}")
            if s.feasible:
                diffs.append(abs(s.value - r.value) / max(1.0, abs(r.value)))
    out = {
        "decisions": samples,
        "vertex_sequences": int(ctrl.tables[1].VGc.shape[0]),
        "fast_median_ms": float(np.median(fast) * 1e3),
        "fast_p99_ms": float(np.percentile(fast, 99) * 1e3),
        "cvxpy_median_ms": float(np.median(ref) * 1e3),
        "ratio": float(np.median(ref) / np.median(fast)),
        "max_rel_value_difference": float(max(diffs) if diffs else 0.0),
        "sampling_period_ms": 10.0,
    }
    if not echo:
        return out
    print(f"one self-triggered decision (H = 1..{ctrl.N}, {out['vertex_sequences']} vertex sequences), "
          f"{samples} random states")
    print(f"  ours (constraint generation + {backend}): median {out['fast_median_ms']:.2f} ms, "
          f"p99 {out['fast_p99_ms']:.2f} ms")
    print(f"  cvxpy + Clarabel, all vertex rows:   median {out['cvxpy_median_ms']:.2f} ms")
    print(f"  ratio {out['ratio']:.1f}x; largest relative value difference {out['max_rel_value_difference']:.2e}; "
          f"sampling period 10 ms")
    return out



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench minmax``."""
    parser.add_argument("--samples", type=int, default=20, help="random states (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the states (default 0)")
    parser.add_argument("--backend", choices=["daqp", "osqp"], default="daqp", help="QP solver (default daqp)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    out = bench_minmax(args.samples, args.seed, args.backend, echo=not args.json)
    if args.json:
        print(json.dumps(out))
    return 0
