"""plant: plant models, disturbances, the plan buffer, the plant loop and the reference simulation.

The public API (imported on first use; the function is :mod:`network.api`'s):

- :func:`simulate` ``(scenario, seed=0, steps=None)`` -> :class:`~recordings.result.Result`:
  the single-process closed loop of ``ncs simulate``, with ``.summary``, ``.frame()`` and
  ``.messages()``.

Examples
--------
>>> import plant
>>> res = plant.simulate("ch2-event", seed=0, steps=30)
>>> int(res.frame()["triggered"].sum()) == res.summary["solves"]
True
"""

from __future__ import annotations

from typing import Any

__all__ = ["simulate"]


def __getattr__(name: str) -> Any:
    if name == "simulate":
        from network import api

        return api.simulate
    raise AttributeError(f"module 'plant' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
