"""What every run reports (SPEC, "What every run reports"): the one run summary.

Pure functions. :func:`run_summary` is the summary; :func:`summarize` feeds it a single-process
simulation (``ncs simulate``), :func:`recordings.analysis.recorded_summary` a recording (``ncs
run`` and ``ncs analyze``), so the three agree by construction on the quantities they share.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from controller.plan import Plan
from controller.polytope import Polytope
from controller.scenario import CH2_FAMILIES, Scenario

if TYPE_CHECKING:  # a reader of recordings needs no simulator (and not the controllers it imports)
    from plant.simulation import Trajectory


# Jp's sum is taken in blocks of this many steps, the same blocks whether the steps come as
# one array (a simulation) or batch by batch (a recording read as it streams): both routes
# add the same floats in the same order, so they agree to the last bit.
COST_BLOCK = 4096
# Families whose plans' horizon is a cap, not a decision: the relative event-triggered rule
# (controller/classic.py) sends its plan with H = max_interval and the sensor fires when the
# rule does, so the summary's ``H`` lists the intervals realised between solves instead.
REALISED_H_FAMILIES = ("etc-relative",)


class CostSum:
    """sum_t x(t)'Q x(t) + u(t)'R u(t) over steps fed in order, in blocks of :data:`COST_BLOCK`.

    Memory is one block of states and inputs, whatever the number of steps.

    Parameters
    ----------
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)
    """

    def __init__(self, Q: np.ndarray, R: np.ndarray) -> None:
        self.Q, self.R = np.asarray(Q, float), np.asarray(R, float)
        n, m = self.Q.shape[0], self.R.shape[0]
        self._x, self._u = np.empty((COST_BLOCK, n)), np.empty((COST_BLOCK, m))
        self._fill = 0
        self.steps = 0
        self._total = 0.0

    def _fold(self) -> None:
        k = self._fill
        if k:
            xs, us = self._x[:k], self._u[:k]
            self._total += float(np.einsum("ti,ij,tj->", xs, self.Q, xs) + np.einsum("ti,ij,tj->", us, self.R, us))
            self._fill = 0

    def add(self, x: np.ndarray, u: np.ndarray) -> None:
        """Add steps: ``x`` shape (k, n), ``u`` shape (k, m), the next k steps in order."""
        k, i = int(u.shape[0]), 0
        while i < k:
            take = min(k - i, COST_BLOCK - self._fill)
            self._x[self._fill:self._fill + take] = x[i:i + take]
            self._u[self._fill:self._fill + take] = u[i:i + take]
            self._fill += take
            i += take
            if self._fill == COST_BLOCK:
                self._fold()
        self.steps += k

    def total(self) -> float:
        """The sum over every step added so far."""
        self._fold()
        return self._total


def performance_index(x: np.ndarray, u: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    """Jp = (1/T) sum_{t<T} x(t)'Q x(t) + u(t)'R u(t); x has shape (>=T, n), u shape (T, m).

    The sum is :class:`CostSum`'s (blocks of :data:`COST_BLOCK` steps), so a recording's
    streamed summary gives the same float.
    """
    T = u.shape[0]
    acc = CostSum(Q, R)
    acc.add(np.asarray(x, float)[:T], np.asarray(u, float))
    return float(np.float64(acc.total()) / T)


def constraint_violations(x: np.ndarray, u: np.ndarray, X: Polytope, U: Polytope, tol: float = 1e-7) -> int:
    """Number of steps t < T at which x(t) is outside X or u(t) is outside U.

    x(T), the state after the last input, is not counted: it is the state the run hands on,
    and Jp (also over t < T) does not weigh it either.
    """
    T = u.shape[0]
    bad_x = ~X.contains(x[:T], tol=tol)
    bad_u = ~U.contains(u, tol=tol)
    return int(np.count_nonzero(bad_x | bad_u))


DIVERGE_STEPS = 10


def diverged(x: np.ndarray, X: Polytope, k: int = DIVERGE_STEPS, tol: float = 1e-7) -> bool:
    """Whether the state left X and did not come back: outside X at each of the last ``k`` states.

    The states looked at are the last ``k`` rows of ``x`` (x(T) included when given; all rows
    when there are fewer than ``k``); a non-finite state is outside X. A run that ends inside X,
    or that was back in X at any of its last ``k`` states, has not diverged.

    Parameters
    ----------
    x : ndarray, shape (T + 1, n) or (T, n)
    X : Polytope
    k : int
    tol : float

    Returns
    -------
    bool
    """
    tail = np.asarray(x, dtype=float)[-k:]
    if tail.shape[0] == 0:
        return False
    finite = np.all(np.isfinite(tail), axis=1)
    inside = np.zeros(tail.shape[0], dtype=bool)
    if finite.any():
        with np.errstate(over="ignore", invalid="ignore"):
            inside[finite] = X.contains(tail[finite], tol=tol)
    return bool(not inside.any())


def percentile_us(samples_s: list[float] | np.ndarray) -> dict:
    """Median and 99th percentile of durations given in seconds, in microseconds."""
    s = np.asarray(samples_s, dtype=float)
    if s.size == 0:
        return {"median": None, "p99": None}
    return {"median": float(np.median(s) * 1e6), "p99": float(np.percentile(s, 99) * 1e6)}


# The chapter-2 controllers decide no horizon of their own: a summary lists H only for the others.


def run_summary(
    *,
    scenario: str,
    controller: str,
    seed: int,
    x: np.ndarray,
    u: np.ndarray,
    trigger_times: list[int],
    plans: Sequence[Plan],
    Q: np.ndarray,
    R: np.ndarray,
    X: Polytope,
    U: Polytope,
    terminal_reading: str | None,
    solve_times_s: list[float],
) -> dict:
    """The summary printed by ``ncs simulate --json`` (and shared by ``run`` and ``analyze``).

    Parameters
    ----------
    scenario, controller : str
        The scenario's name and its controller's.
    seed : int
    x : ndarray, shape (T + 1, n) or (T, n)
        States; x(T) is not weighed (see :func:`performance_index`).
    u : ndarray, shape (T, m)
        Applied inputs.
    trigger_times : list of int
        Steps at which a measurement was solved on (t = 0 included); the average sampling
        period is T_sim / number of solves (SPEC, Table 2.1).
    plans : sequence of Plan
        The plans of those solves, in order: ``lambda_first`` is the first plan's λ,
        ``infeasible_solves`` counts those not ``optimal``, and ``H`` (not for the
        chapter-2 controllers, :data:`controller.scenario.CH2_FAMILIES`) lists every plan's horizon
        (for :data:`REALISED_H_FAMILIES`, the interval to the next solve, or to the run's end).
    Q, R : ndarray
        Stage-cost weights of Jp.
    X, U : Polytope
        State and input constraints (``constraint_violations``).
    terminal_reading : str or None
        Which reading of (2.13h) the controller used.
    solve_times_s : list of float
        Wall-clock solve times in seconds (``solve_time_us``: median and p99).

    Returns
    -------
    dict
        ``scenario``, ``controller``, ``seed``, ``steps``, ``Jp``, ``solves``,
        ``avg_sampling_period``, ``triggers_first_30``, ``trigger_times``,
        ``inter_event_times``, ``lambda_first``, ``constraint_violations``, ``diverged``
        (:func:`diverged`), ``infeasible_solves``, ``terminal_reading``, ``solve_time_us`` and, for the
        chapter-3 controllers, ``H``.
    """
    first = plans[0] if plans else None
    return summary_of(
        scenario=scenario, controller=controller, seed=seed, steps=int(u.shape[0]),
        Jp=performance_index(x, u, Q, R), trigger_times=trigger_times,
        lambda_first=[float(v) for v in first.lam] if first is not None and first.lam.size else None,
        constraint_violations=constraint_violations(x, u, X, U), diverged=diverged(x, X),
        infeasible_solves=sum(1 for p in plans if p.status != "optimal"), terminal_reading=terminal_reading,
        solve_times_s=solve_times_s, horizons=[p.horizon for p in plans])


def summary_of(*, scenario: str, controller: str, seed: int, steps: int, Jp: float, trigger_times: Sequence[int],
               lambda_first: list | None, constraint_violations: int, diverged: bool, infeasible_solves: int,
               terminal_reading: str | None, solve_times_s: Sequence[float], horizons: Sequence[int]) -> dict:
    """:func:`run_summary`'s dict from the quantities it is made of (a recording's streamed
    counts give them without the per-step arrays: :mod:`recordings.run_counts`).

    Parameters
    ----------
    scenario, controller : str
    seed, steps : int
    Jp : float
    trigger_times : sequence of int
    lambda_first : list of float or None
    constraint_violations : int
    diverged : bool
    infeasible_solves : int
    terminal_reading : str or None
    solve_times_s : sequence of float
        Or an array.
    horizons : sequence of int
        Every plan's horizon (listed as ``H`` except for the chapter-2 controllers); an array too.

    Returns
    -------
    dict
        The keys :func:`run_summary` lists.
    """
    T = int(steps)
    times = trigger_times.tolist() if isinstance(trigger_times, np.ndarray) else [int(t) for t in trigger_times]
    out = {
        "scenario": scenario,
        "controller": controller,
        "seed": int(seed),
        "steps": T,
        "Jp": Jp,
        "solves": len(times),
        "avg_sampling_period": T / len(times) if times else None,
        "triggers_first_30": sum(1 for t in times if t < 30),
        "trigger_times": times,
        "inter_event_times": [b - a for a, b in zip(times, times[1:])],
        "lambda_first": lambda_first,
        "constraint_violations": int(constraint_violations),
        "diverged": bool(diverged),
        "infeasible_solves": int(infeasible_solves),
        "terminal_reading": terminal_reading,
        "solve_time_us": percentile_us(solve_times_s),
    }
    if controller in REALISED_H_FAMILIES:
        # the plan's horizon is the rule's cap (10): H is the interval the rule realised, to the
        # next solve (the last plan's: to the run's end)
        out["H"] = np.diff(np.asarray([*times, T], np.int64)).tolist() if times else []
    elif controller not in CH2_FAMILIES:
        out["H"] = np.asarray(horizons, np.int64).tolist()
    return out


def summarize(scn: Scenario, traj: Trajectory, seed: int, controller=None) -> dict:
    """The keys of ``ncs simulate --json`` for one run of the single-process simulation.

    Parameters
    ----------
    scn : Scenario
    traj : Trajectory
        What :func:`plant.simulation.simulate` returned.
    seed : int
    controller : object, optional
        The controller that ran; its ``terminal_reading`` (if any) is reported, else the
        scenario's option.

    Returns
    -------
    dict
        :func:`run_summary` of the trajectory.
    """
    return run_summary(
        scenario=scn.name,
        controller=scn.controller,
        seed=seed,
        x=traj.x,
        u=traj.u,
        trigger_times=traj.trigger_times,
        plans=traj.plans,
        Q=scn.Q,
        R=scn.R,
        X=scn.X,
        U=scn.U,
        terminal_reading=scn.options.get("terminal_reading") if controller is None else controller.terminal_reading,
        solve_times_s=traj.solve_times_s,
    )
