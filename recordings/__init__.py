"""recordings: the MCAP recorder and reader, analysis, verification, Rerun export, the goldens.

The public API (imported on first use; the function is :mod:`network.api`'s):

- :func:`read` ``(path)`` -> :class:`~recordings.result.Result`: a recording read back, its
  summary that of ``ncs analyze --json``; ``.frame()`` equals the frame of the simulation it
  came from, column by column.
- :class:`Result`.
"""

from __future__ import annotations

from typing import Any

__all__ = ["read", "Result"]


def __getattr__(name: str) -> Any:
    if name == "read":
        from network import api

        return api.read
    if name == "Result":
        from recordings.result import Result

        return Result
    raise AttributeError(f"module 'recordings' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
