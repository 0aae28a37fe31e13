"""Which class runs which controller family: the one place that knows every controller.

:mod:`controller.scenario` names the families (:data:`~controller.scenario.CONTROLLER_FAMILIES`)
without importing any controller, so that the controllers can import the scenario type; this
module sits above both (tested to cover exactly the families a scenario accepts).
"""

from __future__ import annotations

import importlib
from typing import Callable

from controller.protocols import Controller
from controller.scenario import Scenario

# family -> (module, class); the class's ``from_scenario`` builds it. Imported on first use: a
# process builds one family's controller and need not import every family's solvers (each
# co-simulated run starts a controller node).
CONTROLLERS: dict[str, tuple[str, str]] = {
    "event": ("controller.interpolation", "InterpolationMPC"),
    "periodic": ("controller.interpolation", "InterpolationMPC"),
    "ch3-self": ("controller.minmax", "SelfTriggeredMinMaxMPC"),
    "ch3-periodic": ("controller.minmax", "SelfTriggeredMinMaxMPC"),
    "ch3-tube-self": ("controller.tube_self", "TubeSelfTriggeredMPC"),
    "ch3-nonlinear-self": ("controller.nonlinear_minmax", "NonlinearMinMaxMPC"),
    "ch3-nonlinear-periodic": ("controller.nonlinear_minmax", "NonlinearMinMaxMPC"),
    "etc-relative": ("controller.classic", "RelativeTriggeredFeedback"),
    "stc-lqr": ("controller.classic", "RelativeTriggeredFeedback"),
    "periodic-h": ("controller.classic", "SampledPeriodicMPC"),
}


def controller_builder(family: str) -> Callable[[Scenario], Controller]:
    """The builder of one controller family (its class's ``from_scenario``), imported on demand.

    Parameters
    ----------
    family : str
        A key of :data:`CONTROLLERS` (a scenario's ``controller``).

    Returns
    -------
    callable
        ``builder(scenario) -> Controller``.
    """
    module, name = CONTROLLERS[family]
    return getattr(importlib.import_module(module), name).from_scenario


def build_controller(scn: Scenario) -> Controller:
    """The controller object of a scenario (the same object in simulation, process and replay).

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    Controller
        The plain controller of ``scn.controller``; delay compensation is a wrapper around
        it (:func:`controller.delay.compensated`).
    """
    return controller_builder(scn.controller)(scn)
