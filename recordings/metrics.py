"""What every run reports (SPEC, "What every run reports"), computed from a trajectory.

Pure functions: the single-process simulation, ``ncs run`` and ``ncs analyze`` all call
:func:`run_summary`, so the three agree by construction on the quantities they share.
"""

from __future__ import annotations

import numpy as np

from controller.polytope import Polytope
from controller.scenario import Scenario
from plant.simulation import Trajectory


def performance_index(x: np.ndarray, u: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    """Jp = (1/T) sum_{t<T} x(t)'Q x(t) + u(t)'R u(t); x has shape (>=T, n), u shape (T, m)."""
    T = u.shape[0]
    xs = x[:T]
    return float((np.einsum("ti,ij,tj->", xs, Q, xs) + np.einsum("ti,ij,tj->", u, R, u)) / T)


def constraint_violations(x: np.ndarray, u: np.ndarray, X: Polytope, U: Polytope, tol: float = 1e-7) -> int:
    """Number of steps t < T at which x(t) is outside X or u(t) is outside U.

    x(T), the state after the last input, is not counted: it is the state the run hands on,
    and Jp (also over t < T) does not weigh it either.
    """
    T = u.shape[0]
    bad_x = ~X.contains(x[:T], tol=tol)
    bad_u = ~U.contains(u, tol=tol)
    return int(np.count_nonzero(bad_x | bad_u))


def percentile_us(samples_s: list[float] | np.ndarray) -> dict:
    """Median and 99th percentile of durations given in seconds, in microseconds."""
    s = np.asarray(samples_s, dtype=float)
    if s.size == 0:
        return {"median": None, "p99": None}
    return {"median": float(np.median(s) * 1e6), "p99": float(np.percentile(s, 99) * 1e6)}


def run_summary(
    *,
    scenario: str,
    controller: str,
    seed: int,
    x: np.ndarray,
    u: np.ndarray,
    trigger_times: list[int],
    Q: np.ndarray,
    R: np.ndarray,
    X: Polytope,
    U: Polytope,
    lambda_first: list[float] | None,
    infeasible_solves: int,
    terminal_reading: str | None,
    solve_times_s: list[float],
    horizons: list[int] | None = None,
) -> dict:
    """The summary printed by ``ncs simulate --json`` (and shared by ``run`` and ``analyze``).

    ``trigger_times`` are the steps at which a measurement was solved on (t = 0 included);
    the average sampling period is T_sim / number of solves (SPEC, Table 2.1).
    """
    T = int(u.shape[0])
    times = [int(t) for t in trigger_times]
    out = {
        "scenario": scenario,
        "controller": controller,
        "seed": int(seed),
        "steps": T,
        "Jp": performance_index(x, u, Q, R),
        "solves": len(times),
        "avg_sampling_period": T / len(times) if times else None,
        "triggers_first_30": sum(1 for t in times if t < 30),
        "trigger_times": times,
        "inter_event_times": [b - a for a, b in zip(times, times[1:])],
        "lambda_first": lambda_first,
        "constraint_violations": constraint_violations(x, u, X, U),
        "infeasible_solves": int(infeasible_solves),
        "terminal_reading": terminal_reading,
        "solve_time_us": percentile_us(solve_times_s),
    }
    if horizons is not None:
        out["H"] = [int(h) for h in horizons]
    return out


def summarize(scn: Scenario, traj: Trajectory, seed: int, controller=None) -> dict:
    """The keys of ``ncs simulate --json`` for one run."""
    plans = traj.plans
    return run_summary(
        scenario=scn.name,
        controller=scn.controller,
        seed=seed,
        x=traj.x,
        u=traj.u,
        trigger_times=traj.trigger_times,
        Q=scn.Q,
        R=scn.R,
        X=scn.X,
        U=scn.U,
        lambda_first=[float(v) for v in plans[0].lam] if plans and plans[0].lam.size else None,
        infeasible_solves=sum(1 for p in plans if p.status != "optimal"),
        terminal_reading=scn.options.get("terminal_reading") if controller is None else controller.terminal_reading,
        solve_times_s=traj.solve_times_s,
        horizons=[p.horizon for p in plans] if scn.controller not in ("event", "periodic") else None,
    )
