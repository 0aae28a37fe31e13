"""Docstrings of the public API, checked as python-control checks its own.

For every public function, class and public method of the modules in :data:`MODULES`:
there is a docstring; and where it has a numpydoc ``Parameters`` section (with ``Other
Parameters``, if any), the names documented are exactly the signature's (``self``/``cls``
excluded; ``*args``/``**kwargs`` documented as such or without their stars). A class's
``Parameters`` section documents its constructor. A docstring without a ``Parameters``
section is not checked further: a one-line summary is enough for a self-evident signature.
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
import types

import pytest

# The modules held to this test; extend the list as modules are brought in line.
MODULES = [
    "controller.polytope",
    "controller.invariant",
    "controller.plan",
    "controller.errors",
    "controller.registry",
    "network.messages",
    "network.keys",
    "recordings.metrics",
    "recordings.analysis",
    "recordings.run_counts",
    "recordings.run_data",
    "recordings.run_columns",
    "recordings.run_messages",
    "recordings.run_telemetry",
    "recordings.trajectory_messages",
    "recordings.mcap_io",
    "recordings.verify",
    "controller.protocols",
    "controller.settings",
    "controller.gains",
    "controller.scenario",
    "controller.delay",
    "controller.guard",
    "controller.nonlinear_model",
    "controller.model_code",
    "controller.user_code",
    "controller.nonlinear_codegen",
    "controller.interpolation",
    "controller.interpolation_design",
    "controller.minmax",
    "controller.minmax_qp",
    "controller.nonlinear_minmax",
    "controller.nonlinear_kernel",
    "controller.tube_self",
    "controller.classic",
    "recordings.report_baselines",
    "plant.loop",
    "plant.plan_buffer",
    "plant.simulation",
    "plant.models",
    "plant.nonlinear",
    "plant.disturbance",
    "network.shim",
    "network.session",
    "network.virtual",
    "recordings.virtual_run",
    "network.cli.trace",
    "network.sweeps.spec",
    "network.sweeps.runner",
    "network.cli.sweep",
    "network.bench.sweep",
    "recordings.fronts",
    "recordings.fronts_plots",
    "network.security",
    "network.api",
    "recordings.result",
    "recordings.audit",
    "network.cli.audit",
    "network.cli.export",
    "network.design_cache",
    "recordings.phase_sets",
    "recordings.replay_rerun",
    "recordings.live_rerun",
]

_SECTION = re.compile(r"^\s*(\S.*?)\s*\n\s*-{3,}\s*$", re.MULTILINE)
_PARAM_SECTIONS = ("Parameters", "Other Parameters")


def documented_parameters(doc: str) -> list[str] | None:
    """The names in a numpydoc docstring's ``Parameters`` sections, or None if it has none.

    Parameters
    ----------
    doc : str
        The docstring, as :func:`inspect.getdoc` returns it (indentation removed).

    Returns
    -------
    list of str or None
        In order; ``a, b : int`` gives ``["a", "b"]``.
    """
    lines = doc.expandtabs().splitlines()
    headers = [i for i in range(len(lines) - 1)
               if lines[i].strip() and re.fullmatch(r"\s*-{3,}\s*", lines[i + 1])
               and len(lines[i + 1].strip()) >= len(lines[i].strip()) - 1]
    names: list[str] | None = None
    for k, i in enumerate(headers):
        if lines[i].strip() not in _PARAM_SECTIONS:
            continue
        names = names or []
        end = headers[k + 1] if k + 1 < len(headers) else len(lines)
        body = [ln for ln in lines[i + 2:end] if ln.strip()]
        if not body:
            continue
        indent = min(len(ln) - len(ln.lstrip()) for ln in body)
        for ln in body:
            if len(ln) - len(ln.lstrip()) == indent:
                head = ln.strip().split(" : ", 1)[0].rstrip(":").strip()
                names += [n.strip() for n in head.split(",") if n.strip()]
    return names


def signature_parameters(func) -> list[str]:
    """The names a docstring documents for ``func``: its parameters bar ``self``/``cls``."""
    names = []
    for p in inspect.signature(func).parameters.values():
        if p.name in ("self", "cls") and not names:
            continue
        prefix = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        names.append(prefix + p.name)
    return names


def parameter_problems(name: str, doc: str, func) -> list[str]:
    """What is wrong with the ``Parameters`` section of ``func``'s docstring (may be empty)."""
    documented = documented_parameters(doc)
    if documented is None:
        return []
    try:
        expected = signature_parameters(func)
    except (TypeError, ValueError):  # no signature (a builtin)
        return []
    stars = {n.lstrip("*"): n for n in expected}
    doc_names = [stars.get(n.lstrip("*"), n) for n in documented]
    problems = []
    missing = [n for n in expected if n not in doc_names]
    extra = [n for n in doc_names if n not in expected]
    if missing:
        problems.append(f"{name}: parameters not documented: {', '.join(missing)}")
    if extra:
        problems.append(f"{name}: documented but not in the signature: {', '.join(extra)}")
    return problems


def _public_members(module: types.ModuleType):
    """(qualified name, object) of the public functions and classes defined in ``module``."""
    names = getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]
    for n in names:
        obj = getattr(module, n)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == module.__name__:
            yield f"{module.__name__}.{n}", obj


def _public_methods(cls: type):
    """(name, function, docstring) of the public methods and properties ``cls`` itself defines."""
    for n, attr in vars(cls).items():
        if n.startswith("_"):
            continue
        if isinstance(attr, (staticmethod, classmethod)):
            attr = attr.__func__
        if isinstance(attr, property):
            yield n, None, attr.__doc__
        elif inspect.isfunction(attr) and attr.__qualname__.startswith(cls.__qualname__ + "."):
            yield n, attr, attr.__doc__


def docstring_problems(module: types.ModuleType) -> list[str]:
    """Every missing docstring and every mismatched ``Parameters`` section of ``module``."""
    problems = []
    for qualname, obj in _public_members(module):
        doc = obj.__doc__ if inspect.isfunction(obj) else vars(obj).get("__doc__")
        if inspect.isclass(obj) and doc and doc.startswith(obj.__name__ + "("):
            doc = None  # the signature a dataclass writes when it has no docstring
        if not (doc and doc.strip()):
            problems.append(f"{qualname}: no docstring")
            continue
        if inspect.isfunction(obj):
            problems += parameter_problems(qualname, inspect.cleandoc(doc), obj)
            continue
        if "__init__" in vars(obj) or getattr(obj, "__dataclass_fields__", None):
            problems += parameter_problems(qualname, inspect.cleandoc(doc), obj.__init__)
        for mname, func, mdoc in _public_methods(obj):
            if not (mdoc and mdoc.strip()):
                problems.append(f"{qualname}.{mname}: no docstring")
            elif func is not None:
                problems += parameter_problems(f"{qualname}.{mname}", inspect.cleandoc(mdoc), func)
    return problems


@pytest.mark.parametrize("name", MODULES)
def test_public_api_is_documented(name):
    assert docstring_problems(importlib.import_module(name)) == []


# --- the check fails when it should, on a synthetic module ---------------------------------

SYNTHETIC = '''
def good(a, b=1, *args, **kwargs):
    """Fine.

    Parameters
    ----------
    a, b : int
        Two numbers.
    *args
        More.
    kwargs : dict
        Options.
    """


def undocumented(a, b):
    """One is missing.

    Parameters
    ----------
    a : int
        A number.
    """


def misnamed(a, b):
    """One is misnamed.

    Parameters
    ----------
    a : int
        A number.
    c : int
        Not a parameter.

    Returns
    -------
    int
    """


def summary_only(a):
    """A one-line summary, no sections: not checked further."""


def bare(a):
    return a


class Thing:
    """A class.

    Parameters
    ----------
    x : float
        The value.
    """

    def __init__(self, x, y):
        self.x = x

    def method(self, z):
        """A method.

        Parameters
        ----------
        z : int
            A number.
        """

    def nodoc(self):
        pass

    @property
    def value(self):
        return self.x
'''


def test_the_check_fails_on_undocumented_and_misnamed_parameters(tmp_path, monkeypatch):
    (tmp_path / "synthetic_docs.py").write_text(SYNTHETIC)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "synthetic_docs", raising=False)
    module = importlib.import_module("synthetic_docs")
    assert docstring_problems(module) == [
        "synthetic_docs.undocumented: parameters not documented: b",
        "synthetic_docs.misnamed: parameters not documented: b",
        "synthetic_docs.misnamed: documented but not in the signature: c",
        "synthetic_docs.bare: no docstring",
        "synthetic_docs.Thing: parameters not documented: y",
        "synthetic_docs.Thing.nodoc: no docstring",
        "synthetic_docs.Thing.value: no docstring",
    ]
