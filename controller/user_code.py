"""A user's callable named ``FILE.py:CALLABLE`` or ``MODULE:CALLABLE``: the one loader of both.

``--controller-factory`` (:func:`network.nodes.runtime.load_factory`) and a scenario's Python
model (:func:`controller.model_code.load_model_callable`) name code this way. Both run it under
one rule, the caller names it; each says the three spec faults below in its own words.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from typing import Any, Callable


class CallableSpecError(ValueError):
    """The spec names nothing callable; ``kind`` is ``malformed``, ``no file`` or ``no callable``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def load_callable(spec: str, base: Path | None = None, module_prefix: str = "_ncs_user_") -> Callable[..., Any]:
    """Import the target of ``spec`` and return its callable.

    Parameters
    ----------
    spec : str
        ``FILE.py:CALLABLE`` or ``MODULE:CALLABLE``.
    base : Path, optional
        The folder a relative ``FILE`` is read from (default: as given, from the working folder).
    module_prefix : str, optional
        The prefix of the module name a file is executed under.

    Returns
    -------
    Callable[..., Any]

    Raises
    ------
    CallableSpecError
        A malformed spec, no such file, no such callable. What the user's module raises while
        it is imported propagates as it is.
    """
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name.isidentifier():
        raise CallableSpecError("malformed", "expected MODULE:CALLABLE or FILE.py:CALLABLE")
    if target.endswith(".py"):
        path = Path(target) if base is None else (base / target).resolve()
        if not path.is_file():
            raise CallableSpecError("no file", f"no file {path}")
        loader_spec = importlib.util.spec_from_file_location(f"{module_prefix}{path.stem}", path)
        module = importlib.util.module_from_spec(loader_spec)
        loader_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    found = getattr(module, name, None)
    if not callable(found):
        raise CallableSpecError("no callable", f"{target} has no callable {name!r}")
    return found
