"""A nonlinear model written in Python: ``model = "my_plant.py:build"`` in a scenario file.

For users who would rather write code than a ``[model]`` table. The scenario names a callable,
``FILE.py:CALLABLE`` (the file relative to the scenario file) or ``MODULE:CALLABLE`` (an
importable module); it is called with no arguments and returns a mapping with the keys of the
``[model]`` table (:mod:`controller.nonlinear_model`). Its ``f`` is either the table's list of
expression strings, or a Python function::

    from sympy import sin

    def f(theta, omega, tau, m, v1, v2, T, g, l, b):
        return [theta + T*omega + v1,
                omega + T*(g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)) + v2]

    def build():
        return {"states": ["theta", "omega"], "inputs": ["tau"],
                "constants": {"T": 0.05, "g": 9.81, "l": 0.5, "b": 0.1},
                "parameters": {"m": [0.9, 1.1]},
                "disturbances": {"v1": [-0.002, 0.002], "v2": [-0.005, 0.005]},
                "f": f}

The function takes the declared names it needs as keyword arguments (or ``**names``) and
returns one expression per state. It is called once, with a sympy symbol for every name, and
what it returns is printed back into the table's grammar (:func:`expression_text`: float
literals written with ``repr``, so exactly, though sympy may reorder a sum's terms, which moves
a result by its last bit at most); from there the model is the table's, checked by
the same :func:`controller.nonlinear_model.parse_model`, with the same exact derivatives and
compiled kernel. Math functions are sympy's (``sympy.sin``; ``math.sin`` takes no symbol): the
grammar's ``sin cos tan exp log sqrt tanh abs``; any other function (``atan``, ``Max``,
``Piecewise``) is refused by the grammar, by name.

Trust. The callable is code, and it runs under ``--controller-factory``'s rule: only when the
caller names it, here by naming the scenario file that names it (a command line's SCENARIO, a
node's ``--scenario``, :func:`controller.load_scenario` with a path). What it returns is data,
and data is what is kept: the recording carries the traced table, so ``ncs verify``, ``replay``,
``analyze`` and ``audit`` read the model from the file alone and never run the module; a
mapping that is not a file the caller named (a recording's scenario, a sweep's row) and holds a
module name is refused (:func:`controller.scenario.scenario_from_mapping`).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from controller.errors import ScenarioError
from controller.nonlinear_model import MODEL_KEYS
from controller.user_code import CallableSpecError, load_callable

_GROUPS = ("states", "inputs", "constants", "parameters", "disturbances")


def load_model_callable(spec: str, base: Path) -> Any:
    """The callable of ``FILE.py:CALLABLE`` (``FILE`` relative to ``base``) or ``MODULE:CALLABLE``.

    Parameters
    ----------
    spec : str
        The scenario's ``model`` string.
    base : Path
        The folder of the scenario file.

    Returns
    -------
    Any
        The callable (its module executed).

    Raises
    ------
    ScenarioError
        A malformed spec, a missing file, a module that fails to import, no such callable.
    """
    try:
        return load_callable(spec, base, module_prefix="_ncs_model_")
    except CallableSpecError as exc:
        if exc.kind == "malformed":
            raise ScenarioError(f"field 'model': {spec!r} is neither a table nor FILE.py:CALLABLE or "
                                "MODULE:CALLABLE") from None
        hint = " (a model module's path is relative to its scenario file)" if exc.kind == "no file" else ""
        raise ScenarioError(f"field 'model': {exc}{hint}") from None
    except Exception as exc:  # the user's module: any failure is theirs, said in one line
        raise ScenarioError(f"field 'model': {spec.rpartition(':')[0]} failed to load: {type(exc).__name__}: "
                            f"{exc}") from None


def expression_text(expr: Any) -> str:
    """A sympy expression in the ``[model]`` grammar (``abs``, not ``Abs``; floats by ``repr``).

    Parameters
    ----------
    expr : Any
        A sympy expression, or a number.

    Returns
    -------
    str
        Text that :func:`controller.nonlinear_model.check_expression` reads back to the same
        value (``pi`` and ``E`` as their floats; anything outside the grammar is left for it
        to refuse by name).
    """
    import math

    import sympy
    from sympy.printing.str import StrPrinter

    class _Printer(StrPrinter):
        def _print_Float(self, e):
            return repr(float(e))

        def _print_Abs(self, e):
            return f"abs({self._print(e.args[0])})"

        def _print_Pi(self, e):
            return repr(math.pi)

        def _print_Exp1(self, e):
            return repr(math.e)

    return _Printer().doprint(sympy.sympify(expr) if isinstance(expr, (int, float)) else expr)


def trace_f(f: Any, table: Mapping[str, Any]) -> list[str]:
    """Call a model's Python ``f`` once on sympy symbols; its expressions as the table's strings.

    Parameters
    ----------
    f : Any
        The callable: keyword arguments named after declared names (or ``**names``).
    table : Mapping[str, Any]
        The rest of the model mapping (its declared names).

    Returns
    -------
    list[str]
        One expression per value returned, in :func:`expression_text`'s form.

    Raises
    ------
    ScenarioError
        An argument that is not a declared name, a failure inside f (``math.sin`` of a
        symbol, say), a result that is not a sequence of expressions.
    """
    import sympy

    names: list[str] = []
    for group in _GROUPS:
        value = table.get(group, [] if group in ("states", "inputs") else {})
        names.extend(value if isinstance(value, (list, Mapping)) else [])  # a table's names are its keys
    symbols = {n: sympy.Symbol(n) for n in names if isinstance(n, str)}
    try:
        params = inspect.signature(f).parameters.values()
    except (TypeError, ValueError):
        params = []
    if any(p.kind is p.VAR_KEYWORD for p in params):
        kwargs = symbols
    else:
        wanted = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        unknown = [n for n in wanted if n not in symbols]
        if unknown:
            raise ScenarioError(f"field 'model.f': the function's argument {unknown[0]!r} is not a declared name "
                                f"(declared: {', '.join(symbols)})")
        kwargs = {n: symbols[n] for n in wanted}
    try:
        out = f(**kwargs)
    except Exception as exc:  # the user's code
        symbolic = isinstance(exc, TypeError) and any(w in str(exc) for w in ("Symbol", "real number", "float"))
        hint = (" (math's and numpy's functions take numbers, not symbols: use sympy's, from sympy import sin)"
                if symbolic else "")
        raise ScenarioError(f"field 'model.f': the function failed on symbols: {type(exc).__name__}: {exc}{hint}") \
            from None
    if isinstance(out, (str, bytes)) or not hasattr(out, "__len__"):
        raise ScenarioError(f"field 'model.f': the function must return one expression per state, got {out!r}")
    texts = []
    for i, e in enumerate(out):
        if not isinstance(e, (int, float, sympy.Basic)) or isinstance(e, bool):
            raise ScenarioError(f"field 'model.f[{i}]': not an expression: {e!r}")
        texts.append(expression_text(e))
    return texts


def model_table_from_code(spec: str, base: Path) -> dict[str, Any]:
    """Run the scenario's model callable and return its ``[model]`` table (data only).

    Parameters
    ----------
    spec : str
        ``FILE.py:CALLABLE`` or ``MODULE:CALLABLE``.
    base : Path
        The folder of the scenario file.

    Returns
    -------
    dict[str, Any]
        The mapping ``build()`` returned, with a Python ``f`` traced into strings; checked
        afterwards by :func:`controller.nonlinear_model.parse_model` like any table.
    """
    build = load_model_callable(spec, base)
    try:
        table = build()
    except Exception as exc:  # the user's code
        raise ScenarioError(f"field 'model': {spec} raised {type(exc).__name__}: {exc}") from None
    if not isinstance(table, Mapping):
        raise ScenarioError(f"field 'model': {spec} must return a mapping with the [model] keys "
                            f"({', '.join(MODEL_KEYS)}), got {type(table).__name__}")
    table = dict(table)
    if callable(table.get("f")):
        table["f"] = trace_f(table["f"], table)
    return table

