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


def bench_minmax(samples: int = 20, seed: int = 0, backend: str = "daqp", echo: bool = True,
                 spec: str = "ch3-self") -> dict:
    """Time one linear chapter-3 decision (every horizon) by our solver and by cvxpy + Clarabel.

    Parameters
    ----------
    samples : int
        Number of random states (``ch3-self``: uniform in the box [-12, 12] x [-5, 5]; another
        scenario: uniform in 0.4 times the bounding box of its X).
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

    from controller.errors import ScenarioError
    from controller.scenario import CH3_LINEAR_FAMILIES, load_scenario

    scn = builtin("ch3-self") if spec == "ch3-self" else load_scenario(spec)
    if scn.controller not in CH3_LINEAR_FAMILIES:
        raise ScenarioError(f"{spec}: controller {scn.controller!r} is not a linear chapter-3 one "
                            f"({', '.join(CH3_LINEAR_FAMILIES)}) and it has no [model] table")
    ctrl = build_controller(scn.replace(options={**scn.options, "qp_backend": backend}))
    rng = np.random.default_rng(seed)
    if spec == "ch3-self":
        lo, hi = np.array([-12.0, -5.0]), np.array([12.0, 5.0])
    else:
        hi = 0.4 * np.asarray(scn.X.support(np.eye(scn.n)), float)
        lo = -0.4 * np.asarray(scn.X.support(-np.eye(scn.n)), float)
    states = [rng.uniform(lo, hi) for _ in range(samples)]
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



TARGETS_MS = {(2, 8): 2.0, (3, 6): 10.0}
"""Decision-time targets (issue 27): n = 2, N = 8 within 2 ms; n = 3, N = 6 within 10 ms."""


def bench_nonlinear(spec: str = "ch3-nonlinear-self", steps: int | None = None, echo: bool = True) -> dict:
    """Time a nonlinear chapter 3 scenario: its cold design and its decision in closed loop.

    The design is timed cold: the model's kernel is generated and compiled by numba into an
    empty folder (no cache), then K, P and X_f are computed (no design cache). The decision
    (every H) is timed, wall and CPU, over the decisions of a ``simulate`` run.

    Parameters
    ----------
    spec : str
        A built-in name or a scenario file with a ``[model]`` table.
    steps : int, optional
        Steps of the closed loop (the scenario's, at most 300, by default).
    echo : bool
        Print the report.

    Returns
    -------
    dict
        ``n``, ``N``, ``scenarios``, ``compile_s``, ``design_s``, ``decisions``, ``median_ms``,
        ``p99_ms`` (wall), ``cpu_median_ms``, ``avg_sampling_period`` and ``target_ms`` (None
        where issue 27 sets none).
    """
    import os
    import tempfile

    from controller.errors import ScenarioError
    from controller.nonlinear_codegen import load_kernel
    from controller.nonlinear_minmax import NonlinearMinMaxMPC, nonlinear_design
    from controller.scenario import load_scenario
    from plant.simulation import simulate

    scn = load_scenario(spec)
    if scn.model is None:
        raise ScenarioError(f"{spec}: no [model] table (a linear chapter-3 scenario is timed without --nonlinear)")
    scn = scn.replace(steps=steps or min(scn.steps, 300))
    saved = os.environ.get("NCS_KERNEL_DIR")
    with tempfile.TemporaryDirectory(prefix="ncs-bench-kernel-") as tmp:
        os.environ["NCS_KERNEL_DIR"] = tmp
        try:
            from controller import nonlinear_codegen

            nonlinear_codegen._KERNELS.clear()
            t0 = time.perf_counter()
            kernel = load_kernel(scn.model)
            t1 = time.perf_counter()
            design = nonlinear_design(scn, kernel)
            t2 = time.perf_counter()
            ctrl = NonlinearMinMaxMPC.from_scenario(scn, design=design)  # compiles the kernel for its types
            t3 = time.perf_counter()
        finally:
            nonlinear_codegen._KERNELS.clear()
            if saved is None:
                os.environ.pop("NCS_KERNEL_DIR", None)
            else:
                os.environ["NCS_KERNEL_DIR"] = saved
    decide = ctrl.step
    cpu: list[float] = []

    def timed(*a, **k):
        c0 = time.process_time()
        out = decide(*a, **k)
        cpu.append(time.process_time() - c0)
        return out

    ctrl.step = timed
    traj = simulate(scn, controller=ctrl)
    wall = np.array(traj.solve_times_s)
    n, N = scn.n, scn.N
    out = {"scenario": scn.name, "n": n, "m": scn.m, "N": N, "horizons": list(ctrl.horizons),
           "scenarios": int(len(ctrl.scen_p)), "compile_s": (t1 - t0) + (t3 - t2), "design_s": t2 - t1,
           "cold_total_s": t3 - t0, "decisions": int(wall.size), "median_ms": float(np.median(wall) * 1e3),
           "p99_ms": float(np.percentile(wall, 99) * 1e3), "cpu_median_ms": float(np.median(cpu) * 1e3),
           "avg_sampling_period": float(scn.steps / max(len(traj.trigger_times), 1)),
           "target_ms": TARGETS_MS.get((n, N)), "steps": scn.steps}
    if echo:
        target = f"target <= {out['target_ms']:g} ms" if out["target_ms"] else "no target set for this size"
        print(f"nonlinear ch. 3 decision ({scn.name}, n = {n}, m = {scn.m}, N = {N}, H = "
              f"{min(ctrl.horizons)}..{max(ctrl.horizons)}, {out['scenarios']} scenarios)")
        print(f"  cold design {out['cold_total_s']:.1f} s (kernel generated and compiled {out['compile_s']:.1f} s, "
              f"K, P, X_f {out['design_s']:.1f} s); target <= 60 s")
        print(f"  {out['decisions']} decisions of a {scn.steps}-step closed loop: median {out['median_ms']:.2f} ms "
              f"(CPU {out['cpu_median_ms']:.2f} ms), p99 {out['p99_ms']:.2f} ms; {target}")
        print(f"  average sampling period {out['avg_sampling_period']:.3f} steps")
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
    parser.add_argument("scenario", nargs="?", default=None,
                        help="a scenario file or built-in: a [model] file times its cold design and decisions "
                             "(as --nonlinear), a linear chapter-3 one its decision against cvxpy")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    if args.scaling:
        rows = bench_scaling(min(args.samples, 5), args.seed, echo=not args.json)
        if args.json:
            print(json.dumps(rows))
        return 0
    nonlinear = args.nonlinear
    if args.scenario is not None:
        from controller.scenario import load_scenario

        nonlinear = load_scenario(args.scenario).model is not None
    if nonlinear:
        out = bench_nonlinear(args.scenario or "ch3-nonlinear-self", echo=not args.json)
        if args.json:
            print(json.dumps(out))
        return 0
    out = bench_minmax(args.samples, args.seed, args.backend, echo=not args.json, spec=args.scenario or "ch3-self")
    if args.json:
        print(json.dumps(out))
    return 0
