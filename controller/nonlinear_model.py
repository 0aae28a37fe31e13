"""A user's nonlinear model as data: x(t+1) = f(x(t), u(t), w(t), v(t)), read from a scenario file.

The ``[model]`` table of a scenario (chapter 3, nonlinear case)::

    [model]
    states = ["theta", "omega"]
    inputs = ["tau"]
    constants = { T = 0.05, g = 9.81, l = 0.5, b = 0.1 }
    parameters = { m = [0.9, 1.1] }      # parametric uncertainty w: an interval each, time-varying
    nominal = { m = 1.0 }                # optional: the midpoints otherwise
    disturbances = { v1 = [-0.002, 0.002], v2 = [-0.005, 0.005] }   # additive v: an interval each
    f = ["theta + T*omega + v1",
         "omega + T*(g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)) + v2"]

``f`` gives x(t+1), one expression per state. An expression may hold numbers, the declared
names, ``+ - * / **``, parentheses and the functions of :data:`FUNCTIONS`; nothing else. The
file is data and may come from anyone: an expression is parsed by :func:`ast.parse` into a
tree that is checked node by node against that grammar, and then only *interpreted* (a tree
of closures, :meth:`NonlinearModel.step`) or printed into numba source by the project's own
printer (:mod:`controller.nonlinear_codegen`). It is never passed to ``eval``, ``exec`` or
``sympify``. Derivatives are exact: sympy differentiates the same tree
(:func:`controller.nonlinear_codegen.symbolic`).

Disturbances and the wire. The disturbance stream w(t) that the plant draws, the telemetry and
verify carry is in R^n, as for the linear plants. A model declares at most n disturbances; the
i-th declared one is coordinate i of w(t), and the coordinates past the declared ones are the
interval [0, 0] (so ``disturbances = {}`` is W = {0}). The scenario's W is that box.

Parametric uncertainty. ``parameters`` are drawn by the plant once per step, one uniform draw
per parameter, in the order declared (:class:`plant.nonlinear.NonlinearPlant`); the law is the
scenario's ``options.parameter_law``.
"""

from __future__ import annotations

import ast
import keyword
import math
import operator
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from controller.errors import InputError, ScenarioError

FUNCTIONS: dict[str, Callable[[float], float]] = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp, "log": math.log,
    "sqrt": math.sqrt, "tanh": math.tanh, "abs": abs,
}
"""The functions an expression may call, one argument each (the plant's arithmetic)."""

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
           ast.Pow: operator.pow}
_BINOP_TEXT = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
MODEL_KEYS = ("states", "inputs", "constants", "parameters", "nominal", "disturbances", "f")
EQUILIBRIUM_TOL = 1e-9
"""|f(0, 0, nominal, 0)| above this (in any coordinate) is refused: the origin must be an equilibrium."""


class ModelEvaluationError(InputError):
    """f could not be evaluated at a point (a math domain error, a division by zero, an overflow)."""


def _identifier_list(value: Any, where: str, allow_empty: bool = False) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(s, str) for s in value) or (not value and not allow_empty):
        raise ScenarioError(f"field 'model.{where}': a list of names, got {value!r}")
    for s in value:
        _check_name(s, where)
    return tuple(value)


def _check_name(s: str, where: str) -> None:
    if not s.isidentifier() or keyword.iskeyword(s) or s in FUNCTIONS:
        raise ScenarioError(f"field 'model.{where}': {s!r} is not a usable name")


def _name_table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ScenarioError(f"field 'model.{where}': a table of names, got {value!r}")
    for s in value:
        _check_name(s, where)
    return value


def _finite(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise ScenarioError(f"field 'model.{where}': a finite number, got {value!r}")
    return float(value)


def _interval(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise ScenarioError(f"field 'model.{where}': an interval [lower, upper], got {value!r}")
    lo, hi = _finite(value[0], where), _finite(value[1], where)
    if lo > hi:
        raise ScenarioError(f"field 'model.{where}': lower {lo:g} exceeds upper {hi:g}")
    return lo, hi


def check_expression(text: Any, where: str, names: set[str]) -> ast.expr:
    """The checked syntax tree of one expression of ``f``.

    Parameters
    ----------
    text : Any
        The expression as written in the file.
    where : str
        Its field (``model.f[1]``), named in errors.
    names : set of str
        The declared names (states, inputs, constants, parameters, disturbances).

    Returns
    -------
    ast.expr
        The body of the parsed expression; every node is one of the grammar's.

    Raises
    ------
    ScenarioError
        For a syntax error, an unknown name, a function that is not allowed, or any other
        construct (attribute, subscript, comparison, keyword argument, string, ...).
    """
    if not isinstance(text, str):
        raise ScenarioError(f"field '{where}': an expression as a string, got {text!r}")
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ScenarioError(f"field '{where}': syntax error at column {exc.offset or 0}: {text!r}") from None
    called = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    for node in ast.walk(tree):
        if id(node) in called and isinstance(node, ast.Name) and node.id in FUNCTIONS:
            continue
        if isinstance(node, (ast.Expression, ast.Load)) or type(node) in _BINOPS or isinstance(node, (ast.USub, ast.UAdd)):
            continue
        if isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                raise ScenarioError(f"field '{where}': operator {type(node.op).__name__} is not allowed "
                                    f"(allowed: + - * / **)")
            continue
        if isinstance(node, ast.UnaryOp):
            if not isinstance(node.op, (ast.USub, ast.UAdd)):
                raise ScenarioError(f"field '{where}': operator {type(node.op).__name__} is not allowed")
            continue
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise ScenarioError(f"field '{where}': only numbers may appear as constants, got {node.value!r}")
            continue
        if isinstance(node, ast.Name):
            if node.id in FUNCTIONS:
                raise ScenarioError(f"field '{where}': function '{node.id}' must be called")
            if node.id not in names:
                raise ScenarioError(f"field '{where}': unknown name '{node.id}' (declared: {', '.join(sorted(names))})")
            continue
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
                raise ScenarioError(f"field '{where}': function '{name}' is not allowed "
                                    f"(allowed: {', '.join(FUNCTIONS)})")
            if len(node.args) != 1 or node.keywords:
                raise ScenarioError(f"field '{where}': {node.func.id}() takes exactly one argument")
            continue
        raise ScenarioError(f"field '{where}': {type(node).__name__} is not allowed in an expression "
                            f"(numbers, names, + - * / **, parentheses, {', '.join(FUNCTIONS)})")
    return tree.body


def _closure(node: ast.expr, slot: dict[str, int]) -> Callable[[list], float]:
    """The checked tree as nested closures over an environment list (the plant's interpreter).

    Python's own float arithmetic, in the order the tree gives it, so that an expression
    written as the built-in Chen–Allgöwer step is computed exactly as that step was.
    """
    if isinstance(node, ast.Constant):
        c = float(node.value) if isinstance(node.value, float) else node.value
        return lambda e: c
    if isinstance(node, ast.Name):
        i = slot[node.id]
        return lambda e: e[i]
    if isinstance(node, ast.UnaryOp):
        a = _closure(node.operand, slot)
        return (lambda e: -a(e)) if isinstance(node.op, ast.USub) else a
    if isinstance(node, ast.BinOp):
        left, right, op = _closure(node.left, slot), _closure(node.right, slot), _BINOPS[type(node.op)]
        if op is operator.pow:
            def power(e):
                r = left(e) ** right(e)
                if isinstance(r, complex):
                    raise ValueError("a negative number to a fractional power")
                return r
            return power
        return lambda e: op(left(e), right(e))
    fn = FUNCTIONS[node.func.id]  # type: ignore[attr-defined]  (a checked Call)
    a = _closure(node.args[0], slot)  # type: ignore[attr-defined]
    return lambda e: fn(a(e))


def print_expression(node: ast.expr, rename: Mapping[str, str], functions: Mapping[str, str]) -> str:
    """The checked tree as source text, fully parenthesised (the order of operations kept).

    Parameters
    ----------
    node : ast.expr
    rename : mapping
        Declared name -> the name to print.
    functions : mapping
        Function name -> the callable's name to print (``math.sin``).

    Returns
    -------
    str
    """
    if isinstance(node, ast.Constant):
        return repr(float(node.value)) if isinstance(node.value, float) else repr(node.value)
    if isinstance(node, ast.Name):
        return rename[node.id]
    if isinstance(node, ast.UnaryOp):
        inner = print_expression(node.operand, rename, functions)
        return f"(-{inner})" if isinstance(node.op, ast.USub) else inner
    if isinstance(node, ast.BinOp):
        return (f"({print_expression(node.left, rename, functions)} {_BINOP_TEXT[type(node.op)]} "
                f"{print_expression(node.right, rename, functions)})")
    return f"{functions[node.func.id]}({print_expression(node.args[0], rename, functions)})"  # type: ignore


@dataclass(frozen=True)
class NonlinearModel:
    """A checked ``[model]`` table (see the module docstring).

    Parameters
    ----------
    states, inputs : tuple of str
    constants : dict
        Name -> value.
    parameters : dict
        Name -> (lower, upper), in the order declared.
    nominal : dict
        Name -> nominal value of each parameter (inside its interval).
    disturbances : dict
        Name -> (lower, upper), in the order declared (at most n).
    f : tuple of str
        One expression per state.
    table : dict
        The table as given (what a recording carries).
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    constants: dict
    parameters: dict
    nominal: dict
    disturbances: dict
    f: tuple[str, ...]
    table: dict

    @property
    def n(self) -> int:
        """The number of states."""
        return len(self.states)

    @property
    def m(self) -> int:
        """The number of inputs."""
        return len(self.inputs)

    @property
    def parameter_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the parameters, shape (p,) each."""
        lo = [a for a, _ in self.parameters.values()]
        hi = [b for _, b in self.parameters.values()]
        return np.array(lo, float), np.array(hi, float)

    @property
    def nominal_parameters(self) -> np.ndarray:
        """The nominal parameter vector, shape (p,)."""
        return np.array([self.nominal[k] for k in self.parameters], float)

    @property
    def disturbance_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of w(t) in R^n: the declared disturbances, then [0, 0] (module docstring)."""
        lo, hi = np.zeros(self.n), np.zeros(self.n)
        for i, (a, b) in enumerate(self.disturbances.values()):
            lo[i], hi[i] = a, b
        return lo, hi

    def trees(self) -> list[ast.expr]:
        """The checked syntax tree of each expression of ``f``."""
        names = set(self.states) | set(self.inputs) | set(self.constants) | set(self.parameters) | set(self.disturbances)
        return [check_expression(e, f"model.f[{i}]", names) for i, e in enumerate(self.f)]

    def slots(self) -> dict[str, int]:
        """Each name's index in the environment ``[x, u, p, v, constants]``."""
        order = [*self.states, *self.inputs, *self.parameters, *self.disturbances, *self.constants]
        return {name: i for i, name in enumerate(order)}

    def evaluator(self) -> Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """f as a function ``(x, u, p, v) -> x(t+1)`` on one point (interpreted, no code run).

        ``v`` holds the declared disturbances (its first ``len(disturbances)`` entries are
        used, so w(t) in R^n may be passed as it is).

        Raises
        ------
        ModelEvaluationError
            From the returned function, where f cannot be evaluated.
        """
        slot = self.slots()
        fs = [_closure(t, slot) for t in self.trees()]
        consts = [float(self.constants[k]) for k in self.constants]
        n, m, p, q = self.n, self.m, len(self.parameters), len(self.disturbances)

        def f(x, u, w, v) -> np.ndarray:
            env = [*map(float, np.asarray(x).reshape(-1)[:n]), *map(float, np.asarray(u).reshape(-1)[:m]),
                   *map(float, np.asarray(w).reshape(-1)[:p]), *map(float, np.asarray(v).reshape(-1)[:q]), *consts]
            try:
                return np.array([fi(env) for fi in fs])
            except (ValueError, ZeroDivisionError, OverflowError) as exc:
                raise ModelEvaluationError(f"model: f cannot be evaluated at x = {list(env[:n])}, "
                                           f"u = {list(env[n:n + m])}: {exc}") from None
        return f


def parse_model(table: Any) -> NonlinearModel:
    """Check a ``[model]`` table (everything but its derivatives and the design's needs).

    Parameters
    ----------
    table : Any
        The table as read from the file.

    Returns
    -------
    NonlinearModel

    Raises
    ------
    ScenarioError
        One line naming the field: an unknown key, a bad name or interval, the wrong number
        of expressions, a syntax error, an unknown name, a nominal value outside its interval,
        more disturbances than states, f(0, 0, nominal, 0) != 0, or a non-finite value there.
    """
    if not isinstance(table, dict):
        raise ScenarioError("field 'model': must be a table")
    unknown = sorted(set(table) - set(MODEL_KEYS))
    if unknown:
        raise ScenarioError(f"field 'model.{unknown[0]}': unknown key (known: {', '.join(MODEL_KEYS)})")
    for key in ("states", "inputs", "f"):
        if key not in table:
            raise ScenarioError(f"field 'model.{key}': missing")
    states = _identifier_list(table["states"], "states")
    inputs = _identifier_list(table["inputs"], "inputs")
    constants = {k: _finite(v, f"constants.{k}") for k, v in _name_table(table.get("constants", {}), "constants").items()}
    parameters = {k: _interval(v, f"parameters.{k}") for k, v in _name_table(table.get("parameters", {}),
                                                                               "parameters").items()}
    disturbances = {k: _interval(v, f"disturbances.{k}") for k, v in _name_table(table.get("disturbances", {}),
                                                                                   "disturbances").items()}
    seen: dict[str, str] = {}
    for group, names in (("states", states), ("inputs", inputs), ("constants", constants),
                         ("parameters", parameters), ("disturbances", disturbances)):
        for s in names:
            if s in seen:
                raise ScenarioError(f"field 'model.{group}': name '{s}' is declared twice (also in {seen[s]})")
            seen[s] = group
    if len(disturbances) > len(states):
        raise ScenarioError(f"field 'model.disturbances': at most one per state ({len(states)}), got "
                            f"{len(disturbances)}")
    nominal_raw = _name_table(table.get("nominal", {}), "nominal")
    nominal = {}
    for k, (lo, hi) in parameters.items():
        val = _finite(nominal_raw[k], f"nominal.{k}") if k in nominal_raw else 0.5 * (lo + hi)
        if not lo <= val <= hi:
            raise ScenarioError(f"field 'model.nominal.{k}': {val:g} is outside its interval [{lo:g}, {hi:g}]")
        nominal[k] = val
    extra = sorted(set(nominal_raw) - set(parameters))
    if extra:
        raise ScenarioError(f"field 'model.nominal.{extra[0]}': not a declared parameter")
    f = table["f"]
    if not isinstance(f, list):
        raise ScenarioError(f"field 'model.f': a list of expressions, one per state, got {f!r}")
    if len(f) != len(states):
        raise ScenarioError(f"field 'model.f': {len(f)} expression(s) for {len(states)} states")
    model = NonlinearModel(states, inputs, constants, parameters, nominal, disturbances, tuple(f), dict(table))
    model.trees()  # every expression checked
    try:
        x0 = model.evaluator()(np.zeros(model.n), np.zeros(model.m), model.nominal_parameters,
                               np.zeros(len(disturbances)))
    except ModelEvaluationError as exc:
        raise ScenarioError(f"field 'model.f': not finite at the origin ({str(exc).split(': ', 2)[-1]})") from None
    if not np.all(np.isfinite(x0)):
        raise ScenarioError(f"field 'model.f': not finite at the origin (f(0, 0, nominal, 0) = {x0.tolist()})")
    bad = np.flatnonzero(np.abs(x0) > EQUILIBRIUM_TOL)
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(f"field 'model.f[{i}]': f(0, 0, nominal, 0) = {x0[i]:.6g}, not 0: the origin must be "
                            f"an equilibrium (shift the state or the input)")
    return model
