"""The single-process reference closed loop: plant, sensor trigger, plan buffer, controller.

No network and no I/O: ``ncs simulate`` prints what this returns, and ``ncs run`` with zero
delay and no loss must reproduce it exactly (same inputs, same trigger times, same Jp).

Timing convention (2.14)-(2.18): at step t the sensor measures x(t); if the plan buffer says a
measurement is due (threshold left, plan exhausted, scheduled, or no plan yet) the
controller solves on x(t) and the new plan's input ``inputs[0]`` is applied at t itself.

Delay-aware loop (``network.compensate_steps = d >= 1``, :mod:`controller.delay`): the
measurement of step t > 0 carries the d inputs the plant will apply at t .. t+d-1, and its
answer starts at t + d: the plant keeps the plan in force until then and sends no measurement
while the answer waits; a plan's due measurement (exhausted, scheduled) is sent d steps before
its step H, so that the answer takes over at H (:class:`plant.plan_buffer.PlanBuffer`). The
answer to the measurement of step 0 is applied from step 0 (the loop is closed before the
plant starts moving). This reference has zero network delay; where
no plan covers a step the network's declared fallback (``hold`` or ``zero``) applies, as in
the plant node. With d = 0 the loop is exactly the one above.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.plan import Decision, Plan
from controller.scenario import Scenario
from controller.registry import build_controller
from plant.disturbance import Disturbance
from plant.models import LinearPlant
from plant.plan_buffer import PlanBuffer


@dataclass
class Trajectory:
    """A closed-loop run. Shapes: x (T+1, n), u (T, m), w (T, n)."""

    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    trigger_times: list[int] = field(default_factory=list)
    trigger_reasons: list[str] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    solve_times_s: list[float] = field(default_factory=list)
    u_ahead: list[np.ndarray] = field(default_factory=list)
    fallback_steps: int = 0


def _chen_allgower(scn: Scenario):
    from plant.chen_allgower import plant_from_scenario

    return plant_from_scenario(scn)


# The constructors of controller.scenario.PLANT_MODELS.
PLANTS = {
    "linear": lambda scn: LinearPlant(scn.A, scn.B, scn.x0),
    "chen-allgower": _chen_allgower,
}


def make_plant(scn: Scenario, seed: int | None = None):
    """The plant model named by the scenario's ``plant`` field.

    A plant with parametric uncertainty (plant/chen_allgower.py) draws it from ``seed``, the
    run's seed, so that every place that builds the plant (simulation, plant node, verify)
    gets the same realisation.
    """
    plant = PLANTS[scn.plant](scn)
    if hasattr(plant, "seed_uncertainty"):
        plant.seed_uncertainty(scn.seed if seed is None else seed)
    return plant


def disturbance_sequence(scn: Scenario, seed: int, steps: int) -> np.ndarray:
    """The disturbance realisation of a seed: shared by every controller run on that seed."""
    return Disturbance(scn.W, scn.disturbance, seed).sequence(steps)


def simulate(
    scn: Scenario,
    seed: int | None = None,
    steps: int | None = None,
    controller=None,
    progress: Callable[[int], None] | None = None,
) -> Trajectory:
    """Run the closed loop for ``steps`` steps with the disturbance of ``seed``.

    ``controller`` is the plain controller (``step(t, x)``); with ``compensate_steps >= 1`` in
    the scenario's network table it is wrapped here (:func:`controller.delay.compensated`).
    """
    from controller.delay import DelayCompensated, compensated, compensate_steps

    seed = scn.seed if seed is None else seed
    steps = scn.steps if steps is None else steps
    d = compensate_steps(scn.network)
    ctrl = compensated(scn, build_controller(scn) if controller is None else controller)
    fallback = scn.network.get("fallback", "hold")
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = np.zeros((steps + 1, scn.n))
    u = np.zeros((steps, scn.m))
    x[0] = plant.reset()
    buffer = PlanBuffer(lead=d)
    traj = Trajectory(x=x, u=u, w=w)
    last_u = np.zeros(scn.m)
    for t in range(steps):
        buffer.advance(t)
        # while an answer waits for its start step no measurement is sent (d >= 1 only)
        reason = None if buffer.waiting else buffer.trigger_reason(t, x[t])
        if reason is not None:
            if isinstance(ctrl, DelayCompensated):
                ahead = (np.zeros((0, scn.m)) if t == 0
                         else buffer.inputs_ahead(t, d, last_u, fallback))
                decision: Decision = ctrl.step(t, x[t], ahead)
                traj.u_ahead.append(ahead)
            else:
                decision = ctrl.step(t, x[t])
            buffer.install(decision.plan, t)
            traj.trigger_times.append(t)
            traj.trigger_reasons.append(reason)
            traj.plans.append(decision.plan)
            traj.solve_times_s.append(decision.solve_time_s)
        ut = buffer.input_at(t)
        if ut is None:
            # only with d >= 1 (a plan with fewer inputs than its due step + d): as the plant node
            ut = last_u if fallback == "hold" else np.zeros(scn.m)
            traj.fallback_steps += 1
        u[t] = ut
        last_u = u[t].copy()
        x[t + 1] = plant.step(u[t], w[t])
        if progress is not None:
            progress(t)
    return traj
