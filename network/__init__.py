"""network: the wire, the shim's network models, Zenoh sessions, and the application shell.

The public API (imported on first use, so ``import network`` loads no Zenoh; the functions
are :mod:`network.api`'s):

- :func:`run` ``(scenario, seed=0, steps=None, out="runs", run_id=None, **network)`` ->
  :class:`~recordings.result.Result`: the four processes of ``ncs run``, recorded;
  ``.recording`` is the MCAP's path.
- :func:`sweep` ``(spec_path_or_dict, out=None, workers=None)`` -> pandas DataFrame: the
  results table of ``ncs sweep``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["run", "sweep"]


def __getattr__(name: str) -> Any:
    if name in ("run", "sweep"):
        from network import api

        return getattr(api, name)
    raise AttributeError(f"module 'network' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
