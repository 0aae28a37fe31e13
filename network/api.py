"""The Python API behind each folder's ``__init__``: the functions a notebook calls.

``controller.load_scenario``, ``controller.design``, ``plant.simulate``, ``network.run``,
``network.sweep`` and ``recordings.read`` are these functions, imported on first use (so
``import controller`` loads neither cvxpy nor Zenoh). They are the CLI's verbs without the
printing: each returns an object (a :class:`~controller.scenario.Scenario`, a
:class:`DesignResult`, a :class:`~recordings.result.Result`, a pandas DataFrame) and raises
the :class:`~controller.errors.NcsError` subclasses, never ``SystemExit``.

Examples
--------
>>> import controller, plant
>>> scn = controller.load_scenario("ch2-event", steps=60)
>>> res = plant.simulate(scn, seed=0)
>>> res.summary["solves"] == int(res.frame()["triggered"].sum())
True
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.errors import UsageError
from controller.scenario import Scenario, load_scenario as _load_scenario, scenario_from_mapping
from recordings.result import Result, result_from_recording


def _set_key(d: dict, key: str, value: Any) -> None:
    node = d
    parts = key.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value


def load_scenario(name_or_path: str | Scenario, **overrides: Any) -> Scenario:
    """A built-in scenario or a TOML file, with dotted overrides as in sweeps.

    Parameters
    ----------
    name_or_path : str or Scenario
        A built-in name (``ncs scenarios``), a scenario file, or a scenario (returned with the
        overrides applied).
    **overrides
        Keys of the scenario's dict form, dotted into its tables: ``steps=300``,
        ``**{"network.loss": 0.1, "options.beta": 2.0, "model.parameters.m": [0.8, 1.2]}``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        An unknown name or file, a malformed file, or an override that does not parse.

    Examples
    --------
    >>> import controller
    >>> controller.load_scenario("ch2-event", **{"network.loss": 0.1}).net.uplink.loss
    0.1
    """
    scn = name_or_path if isinstance(name_or_path, Scenario) else _load_scenario(str(name_or_path))
    if not overrides:
        return scn
    d = scn.to_dict()
    for key, value in overrides.items():
        _set_key(d, key, value.tolist() if isinstance(value, np.ndarray) else value)
    return scenario_from_mapping(d)


@dataclass
class DesignResult:
    """The offline design of a scenario (what ``ncs design --json`` reports, and the objects).

    Attributes
    ----------
    scenario : Scenario
    controller : object
        The controller built on the design (the same object ``simulate`` would run).
    design : object
        The family's design: :class:`controller.interpolation_design.Design` (chapter 2),
        :class:`controller.nonlinear_minmax.NonlinearDesign` (nonlinear chapter 3), or the
        controller itself (linear chapter 3 and the baselines, which keep their tables).
    report : dict
        ``ncs design --json`` of the scenario.
    design_hash : str or None
        The design cache's key (chapter 2 and nonlinear chapter 3).
    cached : bool or None
        Whether the design came from the cache.
    """

    scenario: Scenario
    controller: Any
    design: Any
    report: dict
    design_hash: str | None = None
    cached: bool | None = None


def design(scenario: str | Scenario) -> DesignResult:
    """The offline design of a scenario, from the design cache where there is one.

    Parameters
    ----------
    scenario : str or Scenario

    Returns
    -------
    DesignResult

    Raises
    ------
    ScenarioError, DesignInputError
        Bad input (an infeasible x(0), an empty terminal set, ...).
    DesignError
        The design failed on valid input.

    Examples
    --------
    >>> import controller
    >>> d = controller.design("ch2-event")
    >>> round(d.report["sigma"], 1)  # the thesis prints 8186.2, truncated
    8186.3
    """
    from network.cli.design import design_report

    scn = load_scenario(scenario)
    report, ctrl, design_obj, key, hit = design_report(scn)
    return DesignResult(scenario=scn, controller=ctrl, design=design_obj, report=report, design_hash=key, cached=hit)


def _per_step_reasons(steps: int, times: list[int], reasons: list[str]) -> list:
    out: list = [None] * steps
    for t, r in zip(times, reasons):
        if 0 <= t < steps:
            out[t] = r
    return out


def simulate(scenario: str | Scenario, seed: int = 0, steps: int | None = None) -> Result:
    """The single-process reference closed loop (``ncs simulate``), as a :class:`~recordings.result.Result`.

    Parameters
    ----------
    scenario : str or Scenario
    seed : int
        The disturbance's (and the parameters') seed.
    steps : int, optional
        Run length; the scenario's by default.

    Returns
    -------
    Result
        ``summary`` is what ``ncs simulate --json`` prints; ``messages()`` the measurements
        and plans a perfect network carries (each delivered), encoded as the nodes send them.
        A scenario whose ``[network]`` table delays or drops runs in the in-process engine of
        sweeps (``network.virtual``: what ``ncs run`` records, message for message), and its
        ``summary`` is then ``ncs run --json``'s without the wall-clock keys.

    Examples
    --------
    >>> import plant
    >>> r = plant.simulate("ch3-self", steps=40)
    >>> r.frame()[["t", "x0", "x1", "u0", "triggered"]].shape
    (40, 5)
    """
    from controller.settings import LinkSettings
    from network import messages as wire
    from network.design_cache import cached_controller
    from plant.simulation import simulate as _simulate
    from recordings.metrics import summarize

    scn = load_scenario(scenario)
    if not (scn.net.uplink == LinkSettings() and scn.net.downlink == LinkSettings() and scn.net.trace is None):
        return _simulate_network(scn, seed, steps)
    ctrl = cached_controller(scn)
    traj = _simulate(scn, seed=seed, steps=steps, controller=ctrl)
    T = traj.u.shape[0]
    rows = []
    dt = float(scn.sampling_period_s)
    for k, (t, reason, plan) in enumerate(zip(traj.trigger_times, traj.trigger_reasons, traj.plans)):
        ahead = traj.u_ahead[k] if k < len(traj.u_ahead) else None
        meas = wire.measurement(k, int(t), float(t), traj.x[t], reason, 0, ahead)
        rows.append({"time_s": t * dt, "step": int(t), "link": "uplink", "key": "tx/uplink/measurement", "seq": k,
                     "bytes": len(wire.encode(meas)), "delivered": True})
        rows.append({"time_s": t * dt, "step": int(t), "link": "downlink", "key": "tx/downlink/plan", "seq": k,
                     "bytes": len(wire.encode(wire.plan_message(k, k, float(t), plan))), "delivered": True})
    return Result(scenario=scn, summary=summarize(scn, traj, seed, ctrl), x=traj.x, u=traj.u, w=traj.w,
                  reason=_per_step_reasons(T, traj.trigger_times, traj.trigger_reasons),
                  plan_t=np.asarray(traj.plan_t, np.int64), source=list(traj.sources), message_rows=rows)


def _simulate_network(scn: Scenario, seed: int, steps: int | None) -> Result:
    """A scenario whose ``[network]`` delays or drops: the in-process engine (``ncs sweep``'s),
    which records what ``ncs run`` would, message for message, read back as a Result."""
    from recordings.virtual_run import in_process_summary

    with tempfile.TemporaryDirectory(prefix="ncs-simulate-") as tmp:
        summary = in_process_summary(scn, seed, steps or scn.steps, record=Path(tmp) / "run.mcap")
        res = read(summary.pop("recording"))
    res.summary, res.recording = summary, None
    return res


def read(path: str | Path) -> Result:
    """A recording read back (``ncs analyze``), as a :class:`~recordings.result.Result`.

    Parameters
    ----------
    path : str or Path
        An ``.mcap`` written by ``ncs run`` (or ``network.run``).

    Returns
    -------
    Result
        ``summary`` is what ``ncs analyze --json`` prints; ``recording`` the path.

    Raises
    ------
    UsageError
        A missing, damaged or foreign file (one line naming what is wrong).
    """
    from network.cli.replay import load_counts
    from recordings.analysis import analyze
    from recordings.mcap_io import read_recording

    path = Path(path)
    summary = analyze(load_counts(path))
    try:
        rec = read_recording(path)
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(f"{path}: cannot read the recording: {exc}") from None
    res = result_from_recording(rec, summary)
    res.recording = path
    return res


def run(scenario: str | Scenario, seed: int = 0, steps: int | None = None, out: str | Path = "runs",
        run_id: str | None = None, **network: Any) -> Result:
    """The co-simulation over real processes (``ncs run``), read back as a :class:`~recordings.result.Result`.

    Parameters
    ----------
    scenario : str or Scenario
        A built-in name or file (the nodes load it), or a scenario object (written to
        ``<out>/<run_id>.scenario.toml`` for the nodes).
    seed : int
    steps : int, optional
    out : str or Path
        The recording's folder: ``<out>/<run_id>.mcap``.
    run_id : str, optional
        Default ``<scenario name>-s<seed>``; an existing recording of that id is replaced.
    **network
        The ``[network]`` keys merged over the scenario's (``delay_ms=4``, ``loss=0.1``, ...).

    Returns
    -------
    Result
        ``summary`` is what ``ncs run --json`` prints; ``recording`` the MCAP's path; the
        frame and messages are read from it.

    Raises
    ------
    ScenarioError, UsageError
        Bad input.
    RunFailed
        A node died or hung (the recording is readable up to the failure).
    """
    from network.launcher import RunConfig, run as _run
    from network.sweeps.runner import toml_text

    spec: str
    if isinstance(scenario, Scenario):
        rid = run_id or f"{scenario.name}-s{seed}"
        Path(out).mkdir(parents=True, exist_ok=True)
        path = Path(out) / f"{rid}.scenario.toml"
        path.write_text(toml_text(scenario.to_dict()))
        spec, run_id = str(path), rid
    else:
        spec = str(scenario)
    summary = _run(RunConfig(scenario=spec, seed=seed, steps=steps, out=str(out), run_id=run_id,
                             network=dict(network), overwrite=True, progress=False))
    res = read(summary["recording"])
    res.summary = summary
    return res


def sweep(spec_path_or_dict: str | Path | dict, out: str | Path | None = None, workers: int | None = None):
    """Many runs (``ncs sweep``): the results table as a pandas DataFrame.

    Parameters
    ----------
    spec_path_or_dict : str, Path or dict
        A sweep spec file, or its mapping (``{"scenarios": [...], "seeds": "0-4", "grid":
        {"network.loss": [0.0, 0.1]}}``; scenario paths in it are relative to the working
        directory).
    out : str or Path, optional
        The sweep's folder (default ``sweeps/<spec name>``, ``sweeps/api`` for a mapping).
    workers : int, optional
        Local worker processes (default: the CPUs).

    Returns
    -------
    pandas.DataFrame
        ``results.parquet``: one row per configuration and seed.
    """
    import pandas as pd

    from network.cli.sweep import sweep as _sweep
    from network.sweeps.runner import toml_text

    if isinstance(spec_path_or_dict, dict):
        d = dict(spec_path_or_dict)
        scenarios = d.get("scenarios", [])
        if isinstance(scenarios, list):
            d["scenarios"] = [str(Path(s).resolve()) if Path(s).suffix == ".toml" else s for s in scenarios]
        out = Path(out) if out is not None else Path("sweeps") / "api"
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", suffix=".toml", dir=out, delete=False) as fh:
            fh.write(toml_text(d))
        spec = fh.name
    else:
        spec = str(spec_path_or_dict)
    result = _sweep(spec, out, workers=workers)
    return pd.read_parquet(result["results"])
