"""One self-triggered min-max decision (all H) against cvxpy.

``ncs bench minmax [--samples N] [--seed S] [--backend daqp|osqp] [--json]``. Printed, not a
timed test. Compares, in the same run and on the same states,

* the online solver of :mod:`controller.minmax` (constraint generation on small dense QPs,
  DAQP by default or OSQP with ``--backend osqp``, exact worst case by the split cost), and
* the same problem through cvxpy + Clarabel with every vertex row at once
  (:func:`controller.minmax_qp.solve_all_rows_cvxpy`),

and prints the median time per decision, the ratio, and the largest value difference.

``ncs bench minmax --nonlinear`` prints the nonlinear chapter 3 decision's time in its closed
loop (median, CPU, p99) against its 2 ms target.

``ncs bench minmax --scaling`` prints instead one line per system and horizon (n-fold
integrators, n = 2, 3, 4; N = 5, 10) with the design time and the decision time of the exact
worst case (tabulated, or branch and bound) and of the ``"bound"`` route, and the bound's
largest relative gap to the exact value on the same states where both exist.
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



def bench_nonlinear(steps: int = 200, echo: bool = True) -> dict:
    """Time the nonlinear chapter 3 decision (``ch3-nonlinear-self``) in its closed loop.

    Wall and CPU time per decision (every H), over the decisions of a ``simulate`` run of
    ``steps`` steps; the target is 2 ms (a fifth of the 10 ms period, so ``--realtime`` holds).

    Parameters
    ----------
    steps : int
        Steps of the closed loop.
    echo : bool
        Print the report.

    Returns
    -------
    dict
        ``decisions``, ``median_ms``, ``p99_ms`` (wall), ``cpu_median_ms``.
    """
    from controller.registry import build_controller
    from controller.scenario import builtin
    from plant.simulation import simulate

    scn = builtin("ch3-nonlinear-self")
    ctrl = build_controller(scn)
    decide = ctrl.step
    cpu: list[float] = []

    def timed(*a, **k):
        t0 = time.process_time()
        out = decide(*a, **k)
        cpu.append(time.process_time() - t0)
        return out

    ctrl.step = timed
    traj = simulate(scn, steps=steps, controller=ctrl)
    wall = np.array(traj.solve_times_s)
    out = {"decisions": int(wall.size), "median_ms": float(np.median(wall) * 1e3),
           "p99_ms": float(np.percentile(wall, 99) * 1e3), "cpu_median_ms": float(np.median(cpu) * 1e3),
           "target_ms": 2.0, "sampling_period_ms": 10.0}
    if echo:
        print(f"nonlinear ch. 3 decision (ch3-nonlinear-self, H = 1..{max(ctrl.horizons)}, "
              f"{len(ctrl.scen_p)} scenarios), {out['decisions']} decisions of a {steps}-step closed loop")
        print(f"  median {out['median_ms']:.2f} ms (CPU {out['cpu_median_ms']:.2f} ms), p99 {out['p99_ms']:.2f} ms;"
              f" target <= 2 ms, period 10 ms")
    return out


def chain_integrator(n: int, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The n-fold integrator sampled with a zero-order hold (n = 3: the triple integrator).

    Parameters
    ----------
    n : int
        States.
    dt : float
        Sampling period.

    Returns
    -------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, 1)
    """
    from math import factorial

    A, B = np.eye(n), np.zeros((n, 1))
    for i in range(n):
        for j in range(i + 1, n):
            A[i, j] = dt ** (j - i) / factorial(j - i)
        B[i, 0] = dt ** (n - i) / factorial(n - i)
    return A, B


def bench_scaling(samples: int = 5, seed: int = 0, sizes=((2, 5), (2, 10), (3, 5), (3, 10), (4, 5), (4, 10)),
                  echo: bool = True) -> list[dict]:
    """Design and decision times of the exact and the bound worst case on n-fold integrators.

    X = [-5, 5]^n, U = [-2, 2], V = [-0.01, 0.01]^n, Q = I, R = 1, every H in 1..N; the states
    are uniform in [-0.5, 0.5]^n. The exact route is refused over the default size limit
    (``options.max_vertex_sequences``), which the table says.

    Parameters
    ----------
    samples : int
        States per configuration.
    seed : int
        Seed of the states.
    sizes : sequence of (int, int)
        The (n, N) pairs.
    echo : bool
        Print the table.

    Returns
    -------
    list of dict
        One row per (n, N, route).
    """
    from controller.errors import ScenarioError
    from controller.minmax import SelfTriggeredMinMaxMPC
    from controller.minmax_qp import nominal_cost
    from controller.polytope import Polytope
    from controller.settings import MinMaxSettings

    rows = []
    if echo:
        print("| n | N | worst case | route | design (s) | decision median (ms) | max (ms) | bound gap (max, rel.) |")
        print("|---|---|---|---|---|---|---|---|")
    for n, N in sizes:
        A, B = chain_integrator(n)
        sets = (Polytope.box([-5] * n, [5] * n), Polytope.box([-2], [2]), Polytope.box([-0.01] * n, [0.01] * n))
        rng = np.random.default_rng(seed)
        states = [rng.uniform(-0.5, 0.5, n) for _ in range(samples)]
        built, here = {}, []
        for method in ("exact", "bound"):
            settings = MinMaxSettings(beta=5.0, horizons=tuple(range(1, N + 1)), worst_case_method=method)
            t0 = time.perf_counter()
            try:
                ctrl = SelfTriggeredMinMaxMPC.from_data(A, B, np.eye(n), np.eye(1), *sets, N, settings=settings)
            except ScenarioError:
                here.append({"n": n, "N": N, "worst_case": method,
                             "route": f"refused: {2 ** n}^{N} sequences over the limit"})
                continue
            design = time.perf_counter() - t0
            built[method] = ctrl
            times = []
            for x in states:
                t0 = time.perf_counter()
                ctrl.step(0, x)
                times.append(time.perf_counter() - t0)
            here.append({"n": n, "N": N, "worst_case": method, "route": ctrl.worst_case_route, "design_s": design,
                         "decision_median_ms": float(np.median(times) * 1e3),
                         "decision_max_ms": float(max(times) * 1e3)})
        if len(built) == 2:
            # at the exact scheme's decisions: the bound against the exact worst case (sol.value)
            gaps = []
            for x in states:
                for sol in built["exact"].solve_all(x):
                    if sol.feasible:
                        tab = built["exact"].tables[sol.H]
                        bound = nominal_cost(tab, x, sol.c) + built["bound"].oracles[sol.H].maximise(sol.c, x)[0]
                        gaps.append((bound - sol.value) / abs(sol.value))
            here[-1]["bound_gap_max"] = float(max(gaps)) if gaps else None
        rows += here
        if echo:
            for r in here:
                if "design_s" not in r:
                    print(f"| {n} | {N} | {r['worst_case']} | {r['route']} | - | - | - | - |")
                    continue
                g = f"{r['bound_gap_max']:.1e}" if r.get("bound_gap_max") is not None else "-"
                print(f"| {n} | {N} | {r['worst_case']} | {r['route']} | {r['design_s']:.1f} | "
                      f"{r['decision_median_ms']:.1f} | {r['decision_max_ms']:.1f} | {g} |", flush=True)
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench minmax``."""
    parser.add_argument("--samples", type=int, default=20, help="random states (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the states (default 0)")
    parser.add_argument("--backend", choices=["daqp", "osqp"], default="daqp", help="QP solver (default daqp)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--scaling", action="store_true",
                        help="exact vs bound worst case on n-fold integrators (n = 2..4, N = 5, 10)")
    parser.add_argument("--nonlinear", action="store_true",
                        help="the nonlinear chapter 3 decision in its closed loop (ch3-nonlinear-self)")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    if args.scaling:
        rows = bench_scaling(min(args.samples, 5), args.seed, echo=not args.json)
        if args.json:
            print(json.dumps(rows))
        return 0
    if args.nonlinear:
        out = bench_nonlinear(echo=not args.json)
        if args.json:
            print(json.dumps(out))
        return 0
    out = bench_minmax(args.samples, args.seed, args.backend, echo=not args.json)
    if args.json:
        print(json.dumps(out))
    return 0
