"""A model's exact derivatives (sympy) and its compiled kernel (numba), built from the checked tree.

Why sympy and numba, not CasADi (README, "Nonlinear models", has the measurements): the
decision's inner loop is one compiled pass over every scenario, step and offset
(:mod:`controller.nonlinear_kernel`), called a few dozen times per decision. numba compiles
that loop with the model's f and Jacobians inlined; sympy, 6 MB and pure Python, gives the
Jacobians symbolically. CasADi (about 280 MB) would give the same derivatives by AD, but its
functions are called from Python one at a time, which costs more than the whole compiled pass.

Safety. Nothing of the user's text is executed. sympy's expressions are built node by node
from the syntax tree that :func:`controller.nonlinear_model.check_expression` accepted (no
``sympify``); the source handed to numba is printed by this module from that tree (f, kept in
the order written) and from sympy's derivatives (printed by sympy's Python printer), with the
user's names replaced by generated ones (``x_theta``, ``p_m``, ...) and every float constant a
named module constant written with ``repr`` (exact).

The one I/O of the core: :func:`load_kernel` writes the generated module into a cache folder
(``$NCS_KERNEL_DIR``, else ``kernels/`` in the design cache's folder) under a hash of its own
text, imports it, and lets numba cache its compiled code beside it, as numba's ``cache=True``
does for any module.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np

from controller.errors import ScenarioError
from controller.nonlinear_model import NonlinearModel, print_expression

_SYMPY_FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh")
_KERNELS: dict[str, ModuleType] = {}


def _names(model: NonlinearModel) -> dict[str, str]:
    """Declared name -> the generated name (one prefix per kind: no clash with the kernel's)."""
    out = {}
    for prefix, group in (("x_", model.states), ("u_", model.inputs), ("p_", model.parameters),
                          ("v_", model.disturbances), ("k_", model.constants)):
        for name in group:
            out[name] = prefix + name
    return out


class _Symbolic:
    """The model's f as sympy expressions, with its float literals as named constants."""

    def __init__(self, model: NonlinearModel) -> None:
        import sympy

        self.sp = sympy
        self.model = model
        self.rename = _names(model)
        self.symbol = {name: sympy.Symbol(gen, real=True) for name, gen in self.rename.items()}
        self.literals: dict[str, float] = {}  # generated name -> value
        self.f = [self._expr(t) for t in model.trees()]
        self.x = [self.symbol[s] for s in model.states]
        self.u = [self.symbol[s] for s in model.inputs]

    def _literal(self, value: float):
        name = f"n_{len(self.literals)}"
        self.literals[name] = float(value)
        return self.sp.Symbol(name, real=True)

    def _expr(self, node: ast.expr):
        sp = self.sp
        if isinstance(node, ast.Constant):
            return sp.Integer(node.value) if isinstance(node.value, int) else self._literal(node.value)
        if isinstance(node, ast.Name):
            return self.symbol[node.id]
        if isinstance(node, ast.UnaryOp):
            a = self._expr(node.operand)
            return -a if isinstance(node.op, ast.USub) else a
        if isinstance(node, ast.BinOp):
            a, b = self._expr(node.left), self._expr(node.right)
            op = type(node.op)
            if op is ast.Add:
                return a + b
            if op is ast.Sub:
                return a - b
            if op is ast.Mult:
                return a * b
            if op is ast.Div:
                return a / b
            return a ** b
        name = node.func.id  # type: ignore[attr-defined]  (a checked call)
        fn = sp.Abs if name == "abs" else getattr(sp, name)
        return fn(self._expr(node.args[0]))  # type: ignore[attr-defined]

    def jacobians(self):
        """(f_x, f_u) as sympy matrices, shapes (n, n) and (n, m)."""
        F = self.sp.Matrix(self.f)
        return F.jacobian(self.x), F.jacobian(self.u)

    def values(self, model: NonlinearModel) -> dict:
        """The substitution of the origin: x = 0, u = 0, nominal parameters, v = 0, constants."""
        sp = self.sp
        vals = {self.symbol[s]: 0 for s in (*model.states, *model.inputs, *model.disturbances)}
        vals.update({self.symbol[k]: sp.Float(repr(v), 17) for k, v in model.nominal.items()})
        vals.update({self.symbol[k]: sp.Float(repr(float(v)), 17) for k, v in model.constants.items()})
        vals.update({sp.Symbol(k, real=True): sp.Float(repr(v), 17) for k, v in self.literals.items()})
        return vals


def linearisation(model: NonlinearModel) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) = (df/dx, df/du) at the origin with nominal parameters and v = 0, exactly (sympy).

    Parameters
    ----------
    model : NonlinearModel

    Returns
    -------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)

    Raises
    ------
    ScenarioError
        Where a derivative is not finite at the origin (``sqrt(x)``, ``abs(x)``, ...).
    """
    sym = _Symbolic(model)
    fx, fu = sym.jacobians()
    at = sym.values(model)
    out = []
    for M, what in ((fx, "df/dx"), (fu, "df/du")):
        vals = np.empty(M.shape)
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                v = M[i, j].subs(at)
                try:
                    vals[i, j] = float(v.evalf(17))
                except (TypeError, ValueError):
                    vals[i, j] = np.nan
        bad = np.argwhere(~np.isfinite(vals))
        if bad.size:
            i, j = (int(k) for k in bad[0])
            name = (model.states if what == "df/dx" else model.inputs)[j]
            raise ScenarioError(f"field 'model.f[{i}]': its derivative in '{name}' is not finite at the origin "
                                f"(the linearisation {what} does not exist there)")
        out.append(vals)
    return out[0], out[1]


def model_source(model: NonlinearModel) -> str:
    """The generated functions ``model_f`` and ``model_jac`` of a model, as numba source text.

    ``model_f(x, u, p, v, out)`` writes f; ``model_jac(x, u, p, v, out, fx, fu)`` writes f and
    its Jacobians. f is printed from the checked tree as written (so its arithmetic is that of
    the plant's interpreter); the Jacobians are sympy's, after common-subexpression elimination.
    """
    from sympy.printing.pycode import PythonCodePrinter

    sym = _Symbolic(model)
    sp = sym.sp
    printer = PythonCodePrinter({"fully_qualified_modules": True, "standard": "python3"})
    fx, fu = sym.jacobians()
    entries = [e for e in (*fx, *fu)]
    reps, reduced = sp.cse(entries, symbols=sp.numbered_symbols("t_"), optimizations=None)
    functions = {name: f"math.{name}" for name in _SYMPY_FUNCTIONS} | {"abs": "abs"}
    # the f printed from the tree uses float literals inline (repr is exact); the derivatives' n_k
    lines = ["# --- generated from the scenario's [model] table (controller/nonlinear_codegen.py) ---", ""]
    for name in model.constants:
        lines.append(f"{sym.rename[name]} = {float(model.constants[name])!r}")
    for name, value in sym.literals.items():
        lines.append(f"{name} = {value!r}")
    unpack = []
    for group, arr in ((model.states, "x"), (model.inputs, "u"), (tuple(model.parameters), "p"),
                       (tuple(model.disturbances), "v")):
        for i, name in enumerate(group):
            unpack.append(f"    {sym.rename[name]} = {arr}[{i}]")
    f_lines = [f"    out[{i}] = {print_expression(t, sym.rename, functions)}" for i, t in enumerate(model.trees())]
    lines += ["", "", "@njit(cache=True)", "def model_f(x, u, p, v, out):  # pragma: no cover - compiled",
              *unpack, *f_lines, "", "", "@njit(cache=True)",
              "def model_jac(x, u, p, v, out, fx, fu):  # pragma: no cover - compiled", *unpack]
    for s, e in reps:
        lines.append(f"    {s} = {printer.doprint(e)}")
    n, m = model.n, model.m
    for k, e in enumerate(reduced):
        where = f"fx[{k // n}, {k % n}]" if k < n * n else f"fu[{(k - n * n) // m}, {(k - n * n) % m}]"
        lines.append(f"    {where} = {printer.doprint(e)}")
    lines += f_lines
    return "\n".join(lines) + "\n"


def kernel_dir() -> Path:
    """Where generated kernels live: ``$NCS_KERNEL_DIR``, else ``kernels/`` in the cache folder."""
    if os.environ.get("NCS_KERNEL_DIR"):
        return Path(os.environ["NCS_KERNEL_DIR"])
    if os.environ.get("NCS_CACHE_DIR"):
        return Path(os.environ["NCS_CACHE_DIR"]) / "kernels"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ncs-cosim" / "kernels"


def kernel_text(model: NonlinearModel) -> str:
    """The whole generated module: the kernel template followed by the model's functions."""
    template = (Path(__file__).parent / "nonlinear_kernel.py").read_text()
    return template + "\n\n" + model_source(model)


def load_kernel(model: NonlinearModel) -> ModuleType:
    """The compiled kernel module of a model (generated, written and imported once per text).

    Parameters
    ----------
    model : NonlinearModel

    Returns
    -------
    module
        With ``evaluate_rows``, ``rollout_rows``, ``step_points``, ``sqp_qp``, ``model_f``,
        ``model_jac`` (numba dispatchers; compiled on first call, or loaded from numba's cache).
    """
    text = kernel_text(model)
    digest = hashlib.sha256(text.encode()).hexdigest()[:20]
    if digest in _KERNELS:
        return _KERNELS[digest]
    folder = kernel_dir()
    folder.mkdir(parents=True, exist_ok=True)
    name = f"ncs_kernel_{digest}"
    path = folder / f"{name}.py"
    if not path.exists() or path.read_text() != text:
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    _KERNELS[digest] = module
    return module
