"""Which class runs which controller family: the one place that knows every controller.

:mod:`controller.scenario` names the families (:data:`~controller.scenario.CONTROLLER_FAMILIES`)
without importing any controller, so that the controllers can import the scenario type; this
module sits above both (tested to cover exactly the families a scenario accepts).
"""

from __future__ import annotations

from typing import Callable

from controller.classic import RelativeTriggeredFeedback, SampledPeriodicMPC
from controller.interpolation import InterpolationMPC
from controller.minmax import SelfTriggeredMinMaxMPC
from controller.nonlinear_minmax import NonlinearMinMaxMPC
from controller.protocols import Controller
from controller.scenario import Scenario
from controller.tube_self import TubeSelfTriggeredMPC

CONTROLLERS: dict[str, Callable[[Scenario], Controller]] = {
    "event": InterpolationMPC.from_scenario,
    "periodic": InterpolationMPC.from_scenario,
    "ch3-self": SelfTriggeredMinMaxMPC.from_scenario,
    "ch3-periodic": SelfTriggeredMinMaxMPC.from_scenario,
    "ch3-tube-self": TubeSelfTriggeredMPC.from_scenario,
    "ch3-nonlinear-self": NonlinearMinMaxMPC.from_scenario,
    "ch3-nonlinear-periodic": NonlinearMinMaxMPC.from_scenario,
    "etc-relative": RelativeTriggeredFeedback.from_scenario,
    "stc-lqr": RelativeTriggeredFeedback.from_scenario,
    "periodic-h": SampledPeriodicMPC.from_scenario,
}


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
    return CONTROLLERS[scn.controller](scn)
