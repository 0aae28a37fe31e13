"""The messages a run over a perfect network records, made from a single-process simulation.

:func:`messages_from_trajectory` gives, for a :func:`plant.simulation.simulate` trajectory, the
``(topic, log_time_ns, message)`` an ``ncs run`` with no delay and no loss records (tested equal),
so that analysis, replay and verify can be driven without processes. Re-exported by
:mod:`recordings.run_data`.
"""

from __future__ import annotations

from typing import Any


# -- from the single-process simulation -------------------------------------------------------
def messages_from_trajectory(
    scenario: Any, traj: Any, seed: int, run_id: str = "sim", batch: int = 100
) -> list[tuple[str, int, dict]]:
    """The messages a run over a perfect network (no delay, no loss) records for ``traj``.

    Built with the wire declarations of :mod:`network.messages`, on the keys of
    :mod:`network.keys`: one measurement and one plan per trigger instant, delivered at once;
    telemetry in batches of ``batch`` steps; one controller diagnostic per solve.

    Parameters
    ----------
    scenario : controller.scenario.Scenario
    traj : plant.simulation.Trajectory
    seed : int
    run_id : str
    batch : int
        Telemetry batch length in steps.
    """
    from network import messages as wire
    from network.keys import Keys

    keys = Keys(run_id)
    dt_ns = int(round(scenario.sampling_period_s * 1e9))
    scn = scenario.to_dict()
    T = int(traj.u.shape[0])
    out: list[tuple[str, int, dict]] = [(keys.meta, 0, {
        "type": "meta", "run_id": run_id, "scenario": scn, "seed": int(seed), "steps": T,
        "network": scn.get("network", {}), "mode": "virtual", "versions": {}, "git_commit": None})]
    # the controller's trigger tables, once before its first plan (as the controller node sends them)
    tables = next((p.trigger for p in traj.plans if p.trigger is not None), None)
    if traj.plans:
        t_first = int(traj.trigger_times[0])
        out.append((keys.design, t_first * dt_ns, wire.design_message("controller", tables, float(t_first))))
    reasons: list[str | None] = [None] * T
    for k, r in zip(traj.trigger_times, traj.trigger_reasons):
        reasons[k] = r
    for seq, (tk, reason, plan, st) in enumerate(
            zip(traj.trigger_times, traj.trigger_reasons, traj.plans, traj.solve_times_s)):
        ts = int(tk) * dt_ns
        # the delay-aware loop's measurements carry the inputs the plant was about to apply
        ahead = traj.u_ahead[seq] if seq < len(getattr(traj, "u_ahead", ())) else ()
        meas = wire.measurement(seq, int(tk), float(tk), traj.x[tk], reason, 0, ahead)
        out.append((keys.tx_uplink, ts, meas))
        out.append((keys.rx_uplink, ts, wire.forwarded(meas, 0.0, float(tk), False)))
        pm = wire.plan_message(seq, seq, float(tk), plan)
        out.append((keys.diag("controller"), ts, wire.diag("controller", float(tk),
                                                           {"t": int(tk), "seq": seq, "answers": seq,
                                                            "solve_time_s": float(st)})))
        out.append((keys.tx_downlink, ts, pm))
        out.append((keys.rx_downlink, ts, wire.forwarded(pm, 0.0, float(tk), False)))
    for t0 in range(0, T, batch):
        t1 = min(T, t0 + batch)
        out.append((keys.telemetry, t1 * dt_ns, {
            "type": "telemetry", "t0": t0, "t1": t1, "x": traj.x[t0:t1].tolist(),
            "x_next": traj.x[t1].tolist(), "u": traj.u[t0:t1].tolist(), "w": traj.w[t0:t1].tolist(),
            "trigger": reasons[t0:t1], "source": list(traj.sources[t0:t1]),
            "plan_t": [int(p) for p in traj.plan_t[t0:t1]], "meas_sent": 0, "answers": 0}))
    out.sort(key=lambda item: item[1])
    return out
