"""controller: the pure maths (sets, designs, the controllers of chapters 2 and 3) and scenarios.

The public API (imported on first use, so ``import controller`` loads neither cvxpy nor
Zenoh; the functions are :mod:`network.api`'s):

- :func:`load_scenario` ``(name_or_path, **overrides)`` -> :class:`~controller.scenario.Scenario`
- :func:`design` ``(scenario)`` -> :class:`~network.api.DesignResult` (the design cache's)
- :class:`Scenario`, and the errors :class:`NcsError`, :class:`InputError`, :class:`RunError`,
  :class:`ScenarioError`, :class:`DesignInputError`, :class:`DesignError`

Examples
--------
>>> import controller
>>> scn = controller.load_scenario("ch2-event", steps=100, **{"network.loss": 0.1})
>>> (scn.steps, scn.n, scn.m)
(100, 2, 1)
"""

from __future__ import annotations

from typing import Any

__all__ = ["load_scenario", "design", "Scenario", "NcsError", "InputError", "RunError", "ScenarioError",
           "DesignInputError", "DesignError"]


def __getattr__(name: str) -> Any:
    if name in ("load_scenario", "design"):
        from network import api

        return getattr(api, name)
    if name == "Scenario":
        from controller.scenario import Scenario

        return Scenario
    if name in ("NcsError", "InputError", "RunError", "ScenarioError", "DesignInputError", "DesignError"):
        from controller import errors

        return getattr(errors, name)
    raise AttributeError(f"module 'controller' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
