"""One chapter-2 controller decision (QP (2.13) + trigger half-spaces (2.17)) against cvxpy.

``ncs bench decision [SCENARIO] [--repeats N] [--json]`` (also plain ``ncs bench``; SCENARIO
is a chapter-2 built-in or TOML file, ``ch2-event`` by default). Compares, in one
process and on the same states (taken from a closed-loop run), the controller's own path (QP
template + DAQP, and the OSQP option) with the same problem through cvxpy with Parameters
(solver Clarabel), and prints medians and ratios. A ratio, not
an absolute time, is the figure to read: the machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np


def _median_us(fn, states: list[np.ndarray]) -> float:
    times = []
    for x in states:
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def bench_decision(repeats: int = 300, scenario: str = "ch2-event") -> dict:
    """Median decision time of the controller's paths and of cvxpy, on ``repeats`` states.

    Parameters
    ----------
    repeats : int
        Number of closed-loop states (of the scenario, seed 0) each path decides on.
    scenario : str, optional
        A chapter-2 built-in name or TOML file.

    Returns
    -------
    dict
        ``ncs_daqp_us``, ``ncs_osqp_us``, ``cvxpy_us`` (medians, microseconds), the ratios
        ``ratio_daqp`` and ``ratio_osqp``, and ``lines``, the printed report.
    """
    import cvxpy as cp

    from controller.interpolation import InterpolationMPC
    from controller.interpolation_design import design
    from controller.scenario import load_scenario
    from plant.simulation import simulate

    scn = load_scenario(scenario)
    if not scn.is_ch2:
        from controller.errors import UsageError

        raise UsageError(f"bench decision: {scenario} is a {scn.controller} scenario; it times the "
                         "chapter-2 decision (see `ncs bench minmax` for chapter 3)")
    d = design(scn)
    ctrl = InterpolationMPC(d, "event")
    traj = simulate(scn, seed=0, steps=max(repeats, 30), controller=ctrl)
    states = [traj.x[t] for t in range(repeats)]

    osqp_ctrl = InterpolationMPC(design(scn.replace(options={**scn.options, "qp_solver": "osqp"})), "event")

    # cvxpy with Parameters: the same QP, data passed through parameters (DPP), Clarabel.
    qp0 = ctrl._template.at(states[0])
    v, rows = d.v, qp0.A_in.shape[0]
    lam = cp.Variable(v)
    A_p, b_p = cp.Parameter((rows, v)), cp.Parameter(rows)
    L_p, q_p = cp.Parameter((v, v)), cp.Parameter(v)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L_p @ lam) + q_p @ lam),
                      [A_p @ lam <= b_p, lam >= 0, cp.sum(lam) <= 1])

    def cvxpy_decision(x: np.ndarray) -> None:
        qp = ctrl._template.at(x)
        # Scaled as a user of cvxpy would (rows to unit norm, cost by its curvature): Clarabel
        # fails on the raw data of some states (costs of order 1e5).
        rs = np.maximum(np.linalg.norm(qp.A_in, axis=1), 1e-9)
        cs = float(np.max(np.abs(qp.H)))
        A_p.value, b_p.value = qp.A_in / rs[:, None], qp.b_in / rs
        L_p.value, q_p.value = np.linalg.cholesky(qp.H / cs).T, qp.q / cs
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "solution may be inaccurate" on a few states
            prob.solve(solver=cp.CLARABEL)
        lam_v = np.clip(np.asarray(lam.value), 0, 1)
        ctrl.nominal(x, lam_v)
        ctrl.trigger_halfspaces(lam_v)

    cvxpy_decision(states[0])  # compile once, outside the timing
    ours = _median_us(lambda x: ctrl.step(0, x), states)
    ours_osqp = _median_us(lambda x: osqp_ctrl.step(0, x), states)
    ref = _median_us(cvxpy_decision, states)
    lines = [
        f"chapter-2 decision (QP (2.13) + trigger half-spaces), median over {len(states)} closed-loop states:",
        f"  ncs (template + DAQP)      {ours:8.1f} us",
        f"  ncs (template + OSQP)      {ours_osqp:8.1f} us",
        f"  cvxpy Parameters (Clarabel) {ref:7.1f} us",
        f"  ratio cvxpy / ncs-DAQP     {ref / ours:8.1f} x   (goal >= 20 x)",
        f"  ratio cvxpy / ncs-OSQP     {ref / ours_osqp:8.1f} x",
        f"  sampling period            {scn.sampling_period_s * 1e6:8.0f} us",
    ]
    return {"ncs_daqp_us": ours, "ncs_osqp_us": ours_osqp, "cvxpy_us": ref,
            "ratio_daqp": ref / ours, "ratio_osqp": ref / ours_osqp, "lines": lines}



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench decision``."""
    parser.add_argument("scenario", nargs="?", default="ch2-event",
                        help="chapter-2 built-in name or TOML file (default ch2-event)")
    parser.add_argument("--repeats", type=int, default=300, help="closed-loop states decided on (default 300)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    result = bench_decision(repeats=args.repeats, scenario=getattr(args, "scenario", "ch2-event"))
    if args.json:
        print(json.dumps(result))
    else:
        for line in result["lines"]:
            print(line)
    return 0
