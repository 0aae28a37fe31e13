"""The single-process reference closed loop: plant, sensor trigger, plan buffer, controller.

No network and no I/O: ``ncs simulate`` prints what this returns, and ``ncs run`` with zero
delay and no loss must reproduce it exactly (same inputs, same trigger times, same Jp).

Timing convention (2.14)-(2.18): at step t the sensor measures x(t); if the plan buffer says a
measurement is due (threshold left, plan exhausted, scheduled, or no plan yet) the
controller solves on x(t) and the new plan's input ``inputs[0]`` is applied at t itself.

The plant's side is :class:`plant.loop.PlantLoop`, the loop the plant node drives too, here
over a perfect network: every measurement is answered at once. So the delay-aware loop
(``network.compensate_steps = d >= 1``, :mod:`controller.delay`) behaves here as in the node
with zero delay: measurements after step 0 carry the d inputs ahead, answers start at t + d
and wait in the buffer until then, and where no plan covers a step the declared fallback
(``hold`` or ``zero``) applies. With d = 0 the loop is exactly the one above.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.plan import Decision, Plan
from controller.protocols import Controller, Plant
from controller.scenario import Scenario
from plant.disturbance import Disturbance
from plant.loop import PlantLoop
from plant.models import LinearPlant


@dataclass
class Trajectory:
    """A closed-loop run. Shapes: x (T+1, n), u (T, m), w (T, n).

    ``trigger_times``, ``trigger_reasons``, ``plans``, ``solve_times_s`` and ``u_ahead``
    (each shape (d, m), empty when d = 0) have one entry per measurement; ``fallback_steps``
    counts the steps no plan covered; ``sources`` and ``plan_t`` have one entry per step: what
    the actuator applied (``"plan"`` or ``"fallback"``) and the step of the plan it came from
    (-1 for the fallback), as the plant node's telemetry records them.
    """

    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    trigger_times: list[int] = field(default_factory=list)
    trigger_reasons: list[str] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    solve_times_s: list[float] = field(default_factory=list)
    u_ahead: list[np.ndarray] = field(default_factory=list)
    fallback_steps: int = 0
    sources: list[str] = field(default_factory=list)
    plan_t: list[int] = field(default_factory=list)


def _nonlinear(scn: Scenario):
    from plant.nonlinear import NonlinearPlant

    law = getattr(scn.opts, "parameter_law", "uniform")  # a linear family on a model plant: uniform
    return NonlinearPlant(scn.model, scn.x0, parameter_law=law, seed=scn.seed)


# The constructors of controller.scenario.PLANT_MODELS.
PLANTS = {
    "linear": lambda scn: LinearPlant(scn.A, scn.B, scn.x0),
    "model": _nonlinear,
}


def make_plant(scn: Scenario, seed: int | None = None) -> Plant:
    """The plant model named by the scenario's ``plant`` field, reset with the run's seed.

    A plant with parametric uncertainty (plant/nonlinear.py) draws it from ``seed``, so
    that every place that builds the plant (simulation, plant node, verify) gets the same
    realisation.

    Parameters
    ----------
    scn : Scenario
    seed : int, optional
        The run's seed; the scenario's by default.

    Returns
    -------
    Plant
    """
    plant = PLANTS[scn.plant](scn)
    plant.reset(seed=scn.seed if seed is None else seed)
    return plant


def disturbance_sequence(scn: Scenario, seed: int, steps: int) -> np.ndarray:
    """The disturbance realisation of a seed, shape (steps, n): E w(t) (w(t) without E).

    Shared by every controller run on that seed; the draws are those of W alone, so a
    scenario without E keeps its stream bit for bit.
    """
    return Disturbance(scn.W, scn.disturbance, seed, scn.E).sequence(steps)


def simulate(
    scn: Scenario,
    seed: int | None = None,
    steps: int | None = None,
    controller: Controller | None = None,
    progress: Callable[[int], None] | None = None,
) -> Trajectory:
    """Run the closed loop for ``steps`` steps with the disturbance of ``seed``.

    The plant's side is :class:`plant.loop.PlantLoop` over a perfect in-process network: each
    measurement is answered at once, at its own step.

    Parameters
    ----------
    scn : Scenario
    seed : int, optional
        The run's seed (disturbance and parametric uncertainty); the scenario's by default.
    steps : int, optional
        Run length T; the scenario's by default.
    controller : Controller, optional
        The plain controller (the scenario's by default); with ``compensate_steps >= 1`` in
        the scenario's network table it is wrapped here (:func:`controller.delay.compensated`).
    progress : callable, optional
        Called with each step t once it is done.

    Returns
    -------
    Trajectory
    """
    from controller.guard import protected
    from controller.registry import build_controller  # every controller and its solvers: not for the plant node

    seed = scn.seed if seed is None else seed
    steps = scn.steps if steps is None else steps
    ctrl = protected(scn, build_controller(scn) if controller is None else controller)  # the guard
    loop = PlantLoop(scn.m, fallback=scn.net.fallback, lead=scn.net.compensate_steps)
    plant = make_plant(scn, seed)
    w = disturbance_sequence(scn, seed, steps)
    x = np.zeros((steps + 1, scn.n))
    u = np.zeros((steps, scn.m))
    x[0] = plant.reset()
    traj = Trajectory(x=x, u=u, w=w)
    for t in range(steps):
        loop.begin_step(t)
        meas = loop.measure(t, x[t])
        if meas is not None:
            decision: Decision = ctrl.step(t, x[t], meas.u_ahead)
            loop.deliver_plan(t, meas.seq, decision.plan)
            traj.u_ahead.append(meas.u_ahead)
            traj.trigger_times.append(t)
            traj.trigger_reasons.append(meas.reason)
            traj.plans.append(decision.plan)
            traj.solve_times_s.append(decision.solve_time_s)
        act = loop.actuate(t)
        u[t] = act.u
        traj.sources.append(act.source)
        traj.plan_t.append(act.plan_t)
        x[t + 1] = plant.step(u[t], w[t])
        if progress is not None:
            progress(t)
    traj.fallback_steps = loop.counts["fallback_steps"]
    return traj
