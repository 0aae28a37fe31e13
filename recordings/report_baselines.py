"""The classic baselines beside the thesis' controllers on the chapter-2 system (README table).

``ncs reproduce baselines [--seeds 0-9] [--loss P]`` prints one row per controller: the mean
over the seeds of the average sampling period (T_sim / solves) and of Jp, the total number of
steps outside X or U ("violations") and of infeasible solves, and the bytes per step that the
shim counted on both links (measurements plus plans).

* Perfect network (no ``--loss``): the single-process simulation (:func:`plant.simulation.simulate`,
  which ``ncs run`` with zero delay and no loss equals message for message, tests/test_classic.py
  and tests/test_run_multiprocess.py), with the bytes of the messages the nodes would send
  (:func:`wire_bytes`: the same encoder, the same fields).
* Lossy network: real ``ncs run`` processes (the shell passes ``run_one``, a call of
  :func:`network.launcher.run`), since the in-process loop has no loss.

The sigma of the built-ins ``etc-relative`` and ``stc-lqr`` was picked by :func:`sigma_search`.
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from controller.classic import SampledPeriodicMPC
from controller.errors import RunError
from controller.registry import build_controller
from controller.scenario import Scenario, builtin, scenario_from_mapping
from network.messages import encode, measurement, plan_message
from plant.simulation import Trajectory, simulate
from recordings.metrics import summarize

# (label, scenario): the chapter-2 system from x(0) = [-30, 10] under every controller. The
# tube baseline's built-in starts at [-10, 4] (the chapter-3 example); here it starts where the
# others do (it is feasible there).
BASELINES: tuple[tuple[str, dict], ...] = (
    ("ch2-event", {"base": "ch2-event"}),
    ("ch2-periodic", {"base": "ch2-periodic"}),
    ("ch3-tube-self", {"base": "ch3-tube-self", "x0": [-30.0, 10.0]}),
    ("etc-relative", {"base": "etc-relative"}),
    ("stc-lqr", {"base": "stc-lqr"}),
    ("periodic-h2", {"base": "periodic-h2"}),
)
SIGMA_GRID = tuple(round(0.05 * k, 2) for k in range(1, 20))  # 0.05, 0.10, ..., 0.95


def design_report(ctrl) -> dict:
    """What ``ncs design`` prints for a classic baseline: its gain and rule, or the MPC's design.

    Parameters
    ----------
    ctrl : RelativeTriggeredFeedback or SampledPeriodicMPC

    Returns
    -------
    dict
        ``K``, the spectral radius of A + B K, ``sigma``, ``norm``, ``max_interval`` and
        ``self_triggered`` for the relative-threshold controllers; ``h`` and the chapter-2
        design summary (:func:`recordings.report_ch2.design_report`) for ``periodic-h``.
    """
    if isinstance(ctrl, SampledPeriodicMPC):
        from recordings.report_ch2 import design_report as ch2_report

        return {"h": ctrl.h, **ch2_report(ctrl.design)}
    rho = float(np.max(np.abs(np.linalg.eigvals(ctrl.A + ctrl.B @ ctrl.K))))
    return {"K": ctrl.K.tolist(), "spectral_radius_A_BK": rho, "sigma": ctrl.opts.sigma, "norm": ctrl.opts.norm,
            "max_interval": ctrl.opts.max_interval, "self_triggered": ctrl.self_triggered}


def baseline_scenario(label: str) -> Scenario:
    """The scenario of a row of :data:`BASELINES`.

    Parameters
    ----------
    label : str

    Returns
    -------
    Scenario
    """
    mapping = dict(BASELINES)[label]
    return scenario_from_mapping({**mapping, "name": label}) if len(mapping) > 1 else builtin(mapping["base"])


def baseline_toml(label: str) -> str:
    """The row's scenario as a TOML file's text (for ``ncs run``, which loads a name or a file).

    Parameters
    ----------
    label : str

    Returns
    -------
    str
    """
    mapping = dict(BASELINES)[label]
    lines = [f'name = "{label}"']
    for key, value in mapping.items():
        lines.append(f'{key} = "{value}"' if isinstance(value, str) else f"{key} = {list(value)!r}")
    return "\n".join(lines) + "\n"


def wire_bytes(traj: Trajectory) -> int:
    """Bytes the shim counts for a run over a perfect network: every measurement and its plan.

    The messages are those the plant and controller nodes publish with zero delay (virtual
    send time = the step, sequence numbers 0, 1, ... on both links, no resend), encoded as they
    encode them (:func:`network.messages.encode`).

    Parameters
    ----------
    traj : Trajectory

    Returns
    -------
    int
    """
    total = 0
    for seq, (t, reason, plan, ahead) in enumerate(zip(traj.trigger_times, traj.trigger_reasons, traj.plans,
                                                        traj.u_ahead)):
        total += len(encode(measurement(seq, t, float(t), traj.x[t], reason, 0, ahead)))
        total += len(encode(plan_message(seq, seq, float(t), plan)))
    return total


def simulated_row(scn: Scenario, seeds: Iterable[int], steps: int | None = None) -> list[dict]:
    """Per-seed summaries of the in-process simulation, with ``bytes`` (:func:`wire_bytes`).

    Parameters
    ----------
    scn : Scenario
    seeds : iterable of int
    steps : int, optional
        Run length; the scenario's by default.

    Returns
    -------
    list of dict
        :func:`recordings.metrics.summarize` of each run plus ``bytes``.
    """
    ctrl = build_controller(scn)
    out = []
    for seed in seeds:
        ctrl.reset()
        traj = simulate(scn, seed=seed, steps=steps, controller=ctrl)
        s = summarize(scn, traj, seed, ctrl)
        s["bytes"] = wire_bytes(traj)
        out.append(s)
    return out


def network_label(loss: float) -> str:
    """The table's network cell: ``perfect``, or the ``ncs run`` flag of the loss."""
    return "perfect" if not loss else f"`--loss {loss:g}`"


def aggregate(label: str, runs: list[dict], loss: float = 0.0) -> dict:
    """One table row from per-seed summaries (``bytes`` = both links' bytes of the run).

    Parameters
    ----------
    label : str
    runs : list of dict
        Summaries with ``steps``, ``avg_sampling_period``, ``Jp``, ``constraint_violations``,
        ``infeasible_solves`` and ``bytes``.
    loss : float
        The network's loss probability (the ``network`` cell).

    Returns
    -------
    dict
        ``controller``, ``network``, ``seeds``, ``avg_period`` and ``Jp`` (means), ``violations`` and
        ``infeasible`` (totals), ``bytes_per_step`` (mean of bytes / steps).
    """
    return {
        "controller": label, "network": network_label(loss), "seeds": [int(r["seed"]) for r in runs],
        "avg_period": float(np.mean([r["avg_sampling_period"] for r in runs])),
        "Jp": float(np.mean([r["Jp"] for r in runs])),
        "violations": int(sum(r["constraint_violations"] for r in runs)),
        "infeasible": int(sum(r["infeasible_solves"] for r in runs)),
        "bytes_per_step": float(np.mean([r["bytes"] / r["steps"] for r in runs])),
    }


def format_row(row: dict) -> str:
    """A row as README prints it (3 decimals for the period, 4 for Jp, one for bytes per step).

    A Jp of 10^4 or more (a run that diverged) prints in exponent form, 3 significant digits.

    A row whose run failed prints a dash in every figure (the failure is in ``row["failed"]``).
    """
    if row.get("failed"):
        return f"| {row['controller']} | {row['network']} | — | — | — | — | — |"
    jp = f"{row['Jp']:.4f}" if row["Jp"] < 1e4 else f"{row['Jp']:.2e}"  # a diverged run: its magnitude
    return (f"| {row['controller']} | {row['network']} | {row['avg_period']:.3f} | {jp} | {row['violations']} | "
            f"{row['infeasible']} | {row['bytes_per_step']:.1f} |")


def reproduce_baselines(seeds: list[int], loss: float = 0.0, steps: int | None = None,
                        run_one: Callable[[str, int, float], dict] | None = None,
                        labels: Iterable[str] | None = None,
                        progress: Callable[[int], None] | None = None) -> dict:
    """The baselines table: every controller of :data:`BASELINES` over ``seeds``.

    Parameters
    ----------
    seeds : list of int
    loss : float
        Loss probability on each link; > 0 needs ``run_one``.
    steps : int, optional
        Run length (the scenarios' 1000 by default).
    run_one : callable, optional
        ``run_one(label, seed, loss) -> summary`` of one real run (``ncs run --json``'s keys);
        used for every row when given. Without it the rows are simulated in process.
    labels : iterable of str, optional
        A subset of the rows.
    progress : callable, optional
        Called with 1 after each run.

    Returns
    -------
    dict
        ``rows`` (:func:`aggregate` each, or ``controller``, ``network`` and ``failed`` for a
        row whose run failed: a node died), ``loss``, ``seeds`` and ``table_markdown``.

    Raises
    ------
    ValueError
        For a loss without ``run_one``.
    """
    if loss > 0 and run_one is None:
        raise ValueError("a lossy network needs real runs (run_one)")
    rows = []
    for label in (labels or [b[0] for b in BASELINES]):
        if run_one is None:
            runs = simulated_row(baseline_scenario(label), seeds, steps)
            if progress is not None:
                progress(len(runs))
        else:
            runs, failed = [], None
            for seed in seeds:
                try:
                    s = run_one(label, seed, loss)
                except RunError as exc:
                    # a node that dies is a result too: the row says so, and its other seeds are skipped
                    failed = f"seed {seed}: {exc}"
                    break
                finally:
                    if progress is not None:
                        progress(1)
                tx = s["transmissions"]
                runs.append({**s, "bytes": tx["uplink"]["bytes"] + tx["downlink"]["bytes"]})
            if failed is not None:
                rows.append({"controller": label, "network": network_label(loss), "failed": failed})
                continue
        rows.append(aggregate(label, runs, loss))
    notes = [f"- {r['controller']} ({r['network']}): no figures, the run failed at {r['failed']}"
             for r in rows if r.get("failed")]
    head = ("| controller | network | average period | Jp | violations | infeasible | bytes per step |\n"
            "|---|---|---|---|---|---|---|")
    return {"rows": rows, "loss": loss, "seeds": list(seeds),
            "table_markdown": "\n".join([head, *map(format_row, rows), *([""] + notes if notes else [])])}


def sigma_search(name: str, seeds: Iterable[int] = range(10), grid: Iterable[float] = SIGMA_GRID,
                 steps: int | None = None) -> dict:
    """The rule that picked the built-ins' sigma: the largest of ``grid`` with no violation.

    Each sigma is simulated from the scenario's x(0) over ``seeds``; a sigma qualifies when no
    run leaves X or U at any step and no solve is infeasible.

    Parameters
    ----------
    name : str
        A built-in of a relative-threshold family (``etc-relative``, ``stc-lqr``).
    seeds : iterable of int
    grid : iterable of float
    steps : int, optional

    Returns
    -------
    dict
        ``per_sigma`` (sigma -> total violations, infeasible solves, mean average period) and
        ``sigma`` (the largest qualifying one, or None).
    """
    base = builtin(name)
    per, best = {}, None
    seeds = list(seeds)
    for sigma in grid:
        scn = base.replace(options={**base.options, "sigma": float(sigma)})
        runs = simulated_row(scn, seeds, steps)
        v = sum(r["constraint_violations"] for r in runs)
        inf = sum(r["infeasible_solves"] for r in runs)
        per[float(sigma)] = {"violations": v, "infeasible": inf,
                             "avg_period": float(np.mean([r["avg_sampling_period"] for r in runs]))}
        if v == 0 and inf == 0:
            best = float(sigma) if best is None else max(best, float(sigma))
    return {"per_sigma": per, "sigma": best}
