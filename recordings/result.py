"""A run as one object, whether simulated, run over processes, or read back from a recording.

:class:`Result` holds the per-step arrays of a closed loop and the summary its CLI verb prints
with ``--json``; :meth:`Result.frame` and :meth:`Result.messages` give them as pandas
DataFrames (pandas is imported only there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.scenario import Scenario

MESSAGE_COLUMNS = ("time_s", "step", "link", "key", "seq", "bytes", "delivered")
"""The columns of :meth:`Result.messages`."""


@dataclass
class Result:
    """One closed-loop run: its scenario, per-step arrays, summary and (where recorded) messages.

    Parameters
    ----------
    scenario : Scenario
    summary : dict
        What the matching ``--json`` prints: ``ncs simulate`` (:func:`plant.simulate`),
        ``ncs run`` (:func:`network.run`), ``ncs analyze`` (:func:`recordings.read`).
    x : ndarray, shape (T+1, n)
    u : ndarray, shape (T, m)
    w : ndarray, shape (T, n)
    reason : list of str or None, length T
        Why the sensor sent a measurement at step t (``initial``, ``threshold``, ...), or None.
    plan_t : ndarray of int, shape (T,)
        The step of the plan each input came from (-1 for the fallback).
    source : list of str, length T
        ``"plan"`` or ``"fallback"``.
    recording : Path, optional
        The MCAP file, for a run over processes or a recording read back.
    message_rows : list of dict
        The wire messages (:data:`MESSAGE_COLUMNS`).
    """

    scenario: Scenario
    summary: dict
    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    reason: list
    plan_t: np.ndarray
    source: list
    recording: Path | None = None
    message_rows: list = field(default_factory=list)

    @property
    def steps(self) -> int:
        """T, the number of steps."""
        return int(self.u.shape[0])

    def columns(self) -> list[str]:
        """The frame's columns, in order (see :meth:`frame`)."""
        n, m = self.x.shape[1], self.u.shape[1]
        cols = ["t", "time_s", *(f"x{i}" for i in range(n)), *(f"u{j}" for j in range(m)),
                *(f"w{i}" for i in range(self.w.shape[1])), "triggered", "reason", "plan_t", "source"]
        model = self.scenario.model
        if model is not None:
            cols += [s for s in model.states if s not in cols] + [s for s in model.inputs if s not in cols]
        return cols

    def frame(self):
        """One row per step t = 0..T-1: the state x(t), the input u(t) applied at t, the disturbance w(t).

        Returns
        -------
        pandas.DataFrame
            Columns ``t``, ``time_s`` (t times the sampling period), ``x0..x{n-1}``,
            ``u0..u{m-1}``, ``w0..``, ``triggered`` (bool: a measurement was sent at t),
            ``reason`` (str or None), ``plan_t`` (the step of the plan the input came from,
            -1 for the fallback), ``source`` (``plan`` | ``fallback``); for a model with named
            states and inputs, those names as well (the same values as ``x{i}``, ``u{j}``).
        """
        import pandas as pd

        T = self.steps
        data: dict[str, Any] = {"t": np.arange(T, dtype=np.int64),
                                "time_s": np.arange(T, dtype=float) * float(self.scenario.sampling_period_s)}
        for i in range(self.x.shape[1]):
            data[f"x{i}"] = self.x[:T, i]
        for j in range(self.u.shape[1]):
            data[f"u{j}"] = self.u[:, j]
        for i in range(self.w.shape[1]):
            data[f"w{i}"] = self.w[:T, i]
        data["triggered"] = np.array([r is not None for r in self.reason[:T]], dtype=bool)
        data["reason"] = pd.Series(list(self.reason[:T]), dtype=object)
        data["plan_t"] = np.asarray(self.plan_t[:T], dtype=np.int64)
        data["source"] = pd.Series(list(self.source[:T]), dtype=object)
        model = self.scenario.model
        if model is not None:
            for i, name in enumerate(model.states):
                data.setdefault(name, self.x[:T, i])
            for j, name in enumerate(model.inputs):
                data.setdefault(name, self.u[:, j])
        return pd.DataFrame(data, columns=self.columns())

    def messages(self):
        """The wire messages, one row each.

        Returns
        -------
        pandas.DataFrame
            Columns :data:`MESSAGE_COLUMNS`: ``time_s`` (virtual send time in seconds),
            ``step``, ``link`` (``uplink`` measurements, ``downlink`` plans), ``key`` (the key
            expression), ``seq``, ``bytes`` (the payload as sent), ``delivered`` (True, False
            when the network dropped it, None when the run ended before its fate was known).
        """
        import pandas as pd

        return pd.DataFrame(self.message_rows, columns=list(MESSAGE_COLUMNS))

    def Jp(self) -> float:
        """(1/T) sum_t x(t)'Q x(t) + u(t)'R u(t), from the per-step arrays (SPEC, "Jp")."""
        Q, R = self.scenario.Q, self.scenario.R
        x, u = self.x[: self.steps], self.u
        return float((np.einsum("ti,ij,tj->", x, Q, x) + np.einsum("ti,ij,tj->", u, R, u)) / max(self.steps, 1))


def result_from_recording(rec, summary: dict) -> Result:
    """A :class:`~recordings.result.Result` of a recording's messages (read back, or an in-process run's).

    Parameters
    ----------
    rec : recordings.mcap_io.Recording
    summary : dict

    Returns
    -------
    Result
        ``recording`` None (:func:`read` sets it).
    """
    from controller.scenario import scenario_from_mapping
    from recordings.mcap_io import plant_trajectory

    scn = scenario_from_mapping(dict(rec.metadata["scenario"]))
    tr = plant_trajectory(rec)
    T = int(np.asarray(tr["u"]).shape[0])
    dt = float(scn.sampling_period_s)
    fate: dict[tuple[str, int], bool] = {}
    for m in rec.messages:
        topic = m.topic.split("/", 2)[-1]
        if topic in ("rx/uplink/measurement", "rx/downlink/plan"):
            fate[(topic.split("/")[1], int(m.data["seq"]))] = True
        elif topic in ("shim/uplink/drop", "shim/downlink/drop"):
            fate.setdefault((topic.split("/")[1], int(m.data["seq"])), False)
    rows = []
    for m in rec.messages:
        topic = m.topic.split("/", 2)[-1]
        if topic not in ("tx/uplink/measurement", "tx/downlink/plan"):
            continue
        link, seq, vt = topic.split("/")[1], int(m.data["seq"]), float(m.data["vt"])
        rows.append({"time_s": vt * dt, "step": int(np.floor(vt)), "link": link, "key": topic, "seq": seq,
                     "bytes": len(m.raw), "delivered": fate.get((link, seq))})
    rows.sort(key=lambda r: (r["time_s"], r["link"] != "uplink", r["seq"]))
    reason = [None if r is None else str(r) for r in tr["trigger"]]
    return Result(scenario=scn, summary=summary, x=np.asarray(tr["x"], float), u=np.asarray(tr["u"], float),
                  w=np.asarray(tr["w"], float), reason=reason[:T], plan_t=np.asarray(tr["plan_t"], np.int64),
                  source=[str(s) for s in tr["source"]], message_rows=rows)
