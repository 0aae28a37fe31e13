"""The offline designs kept on disk (chapter 2, and chapter 3's nonlinear one): computed once per scenario and software, then reused.

The offline design (:func:`controller.interpolation_design.design`) is a pure function of the
scenario's design-relevant fields, so it is stored under a content hash of those fields and of
the versions of the software that computes it (numpy, scipy, cvxpy, clarabel, daqp, ncs-cosim).
The pure core never reads the cache: it takes the design as an argument
(``InterpolationMPC.from_scenario(scn, design=...)``); this module is the shell's I/O.

Files are ``<hash>.npz`` (numpy arrays and strings only, no pickle) in ``$NCS_CACHE_DIR``, or
``$XDG_CACHE_HOME/ncs-cosim``, or ``~/.cache/ncs-cosim``. Each file holds a digest of its own
arrays; a file that does not load, or whose digest or key does not match, is recomputed and
rewritten, never trusted. Writes go to a temporary file and are renamed into place, so two
processes designing the same scenario at once both end with a whole file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from controller.interpolation_design import Design, design
from controller.polytope import Polytope, Zonotope
from controller.scenario import Scenario
from controller.trigger_sets import TriggerTables, tables_from_dict, tables_to_dict

CACHE_FORMAT = 2  # 2: the (2.17) trigger tables (Design.trigger) are kept too
PACKAGES = ("numpy", "scipy", "cvxpy", "clarabel", "daqp", "ncs-cosim")


def cache_dir() -> Path:
    """The cache folder: ``$NCS_CACHE_DIR``, else ``$XDG_CACHE_HOME/ncs-cosim``, else ``~/.cache/ncs-cosim``."""
    if os.environ.get("NCS_CACHE_DIR"):
        return Path(os.environ["NCS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ncs-cosim"


def _versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    out = {}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _set(S: Polytope | Zonotope) -> dict:
    if isinstance(S, Zonotope):
        return {"G": S.G.tolist(), "c": S.c.tolist()}
    return {"H": S.H.tolist(), "h": S.h.tolist()}


def design_hash(scn: Scenario) -> str:
    """The content hash of a chapter-2 scenario's design (fields, options and versions).

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    str
        64 hexadecimal digits.
    """
    key = {
        "format": CACHE_FORMAT, "versions": _versions(),
        "A": scn.A.tolist(), "B": scn.B.tolist(), "E": None if scn.E is None else scn.E.tolist(),
        "X": _set(scn.X), "U": _set(scn.U), "W": _set(scn.W),
        "gains": [g if isinstance(g, str) else np.asarray(g).tolist() for g in scn.gains],
        "N": scn.N, "Gamma": scn.Gamma.tolist(), "Q": scn.Q.tolist(), "R": scn.R.tolist(),
        "options": dataclasses.asdict(scn.opts),
    }
    # repr of floats through json is exact (shortest round-trip form)
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


# -- Design <-> arrays -------------------------------------------------------------------------
def _to_arrays(d: Design) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for f in dataclasses.fields(d):
        v = getattr(d, f.name)
        if isinstance(v, TriggerTables) or (v is None and f.name == "trigger"):
            # exact: JSON writes each float as the shortest repr that reads back to it
            out[f"{f.name}.json"] = np.array(json.dumps(None if v is None else tables_to_dict(v)))
        elif isinstance(v, (Polytope, Zonotope)):
            kind = "Z" if isinstance(v, Zonotope) else "P"
            out[f"{f.name}.kind"] = np.array(kind)
            out[f"{f.name}.a"], out[f"{f.name}.b"] = (v.G, v.c) if kind == "Z" else (v.H, v.h)
        elif isinstance(v, list):
            out[f"{f.name}.len"] = np.array(len(v))
            for i, item in enumerate(v):
                if isinstance(item, list):
                    out[f"{f.name}.{i}.len"] = np.array(len(item))
                    for j, sub in enumerate(item):
                        out[f"{f.name}.{i}.{j}"] = np.asarray(sub)
                else:
                    out[f"{f.name}.{i}"] = np.asarray(item)
        else:
            out[f.name] = np.asarray(v)
    return out


def _from_arrays(a: dict[str, np.ndarray]) -> Design:
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(Design):
        name = f.name
        if f"{name}.json" in a:
            body = json.loads(str(a[f"{name}.json"]))
            kw[name] = None if body is None else tables_from_dict(body)
        elif f"{name}.kind" in a:
            cls = Zonotope if str(a[f"{name}.kind"]) == "Z" else Polytope
            kw[name] = cls(a[f"{name}.a"], a[f"{name}.b"])
        elif f"{name}.len" in a:
            items = []
            for i in range(int(a[f"{name}.len"])):
                if f"{name}.{i}.len" in a:
                    items.append([a[f"{name}.{i}.{j}"] for j in range(int(a[f"{name}.{i}.len"]))])
                else:
                    items.append(a[f"{name}.{i}"])
            kw[name] = items
        else:
            v = a[name]
            if v.dtype.kind == "U":
                kw[name] = str(v)
            elif name in ("N",):
                kw[name] = int(v)
            elif name in ("sigma",):
                kw[name] = float(v)
            else:
                kw[name] = v
    return Design(**kw)


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(v.shape).encode())
        h.update(v.tobytes())
    return h.hexdigest()


def _load_arrays(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored at ``path`` under ``key``, or None when absent, unreadable or inconsistent."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        stored_key = str(arrays.pop("__key__"))
        digest = str(arrays.pop("__digest__"))
        if stored_key != key or digest != _digest(arrays):
            return None
        return arrays
    except Exception:  # noqa: BLE001 - any unreadable or inconsistent file is recomputed
        return None


def _save_arrays(path: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Store ``arrays`` with their digest at ``path`` under ``key`` (a temporary file renamed into place)."""
    arrays = dict(arrays)
    arrays["__digest__"] = np.array(_digest(arrays))
    arrays["__key__"] = np.array(key)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_design(path: Path, key: str) -> Design | None:
    """The design stored at ``path`` under ``key``, or None when it is absent or not to be trusted.

    Parameters
    ----------
    path : Path
    key : str
        The expected :func:`design_hash`.

    Returns
    -------
    Design or None
    """
    arrays = _load_arrays(path, key)
    try:
        return None if arrays is None else _from_arrays(arrays)
    except Exception:  # noqa: BLE001 - a file of another layout is recomputed
        return None


def save_design(path: Path, key: str, d: Design) -> None:
    """Store ``d`` at ``path`` under ``key`` (atomically: a temporary file renamed into place).

    Parameters
    ----------
    path : Path
    key : str
    d : Design
    """
    _save_arrays(path, key, _to_arrays(d))


def cached_design(scn: Scenario) -> tuple[Design, str, bool]:
    """The design of a chapter-2 scenario from the cache, computed and stored when missing.

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    design : Design
    key : str
        Its :func:`design_hash`.
    hit : bool
        Whether it came from the cache.
    """
    key = design_hash(scn)
    path = cache_dir() / f"{key}.npz"
    d = load_design(path, key) if path.exists() else None
    if d is not None:
        return d, key, True
    d = design(scn)
    try:
        save_design(path, key, d)
    except OSError:
        pass  # a read-only or full disk costs the next run a recomputation, not this one
    return d, key, False


# -- the nonlinear chapter-3 design ----------------------------------------------------------
NONLINEAR_FORMAT = 1
NONLINEAR_PACKAGES = ("numpy", "scipy", "cvxpy", "clarabel", "numba", "sympy", "ncs-cosim")


def nonlinear_design_hash(scn: Scenario) -> str:
    """The content hash of a nonlinear chapter-3 scenario's design (model, sets, weights, options, versions).

    Parameters
    ----------
    scn : Scenario
        With a ``model``.

    Returns
    -------
    str
        64 hexadecimal digits.
    """
    opts = dataclasses.asdict(scn.opts)
    key = {"format": NONLINEAR_FORMAT, "versions": _versions(NONLINEAR_PACKAGES), "model": scn.model.table, "X": _set(scn.X),
           "U": _set(scn.U), "Q": scn.Q.tolist(), "R": scn.R.tolist(),
           "options": {k: opts[k] for k in ("omega", "terminal_scale")}}
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=list).encode()).hexdigest()


def cached_nonlinear_design(scn: Scenario, kernel=None):
    """The design of a nonlinear chapter-3 scenario from the cache, computed and stored when missing.

    Parameters
    ----------
    scn : Scenario
    kernel : module, optional
        The model's compiled kernel (loaded when the design must be computed).

    Returns
    -------
    design : controller.nonlinear_minmax.NonlinearDesign
    key : str
        Its :func:`nonlinear_design_hash`.
    hit : bool
        Whether it came from the cache.
    """
    from controller.nonlinear_minmax import NonlinearDesign, nonlinear_design

    key = nonlinear_design_hash(scn)
    path = cache_dir() / f"nl-{key}.npz"
    a = _load_arrays(path, key) if path.exists() else None
    if a is not None and {"K", "P", "sigma", "Xf.H", "Xf.h", "residual_bound", "disturbance_bound",
                          "omega"} <= a.keys():
        d = NonlinearDesign(K=a["K"], P=a["P"], sigma=float(a["sigma"]), Xf=Polytope(a["Xf.H"], a["Xf.h"]),
                            residual_bound=a["residual_bound"], disturbance_bound=a["disturbance_bound"],
                            omega=a["omega"])
        return d, key, True
    d = nonlinear_design(scn, kernel)
    arrays = {"K": d.K, "P": d.P, "sigma": np.asarray(d.sigma), "Xf.H": d.Xf.H, "Xf.h": d.Xf.h,
              "residual_bound": d.residual_bound, "disturbance_bound": d.disturbance_bound, "omega": d.omega}
    try:
        _save_arrays(path, key, arrays)
    except OSError:
        pass  # a read-only or full disk costs the next run a recomputation, not this one
    return d, key, False


def cached_controller(scn: Scenario):
    """The scenario's controller; a chapter-2 or nonlinear chapter-3 one built on the cached design.

    Parameters
    ----------
    scn : Scenario

    Returns
    -------
    Controller
    """
    from controller.registry import build_controller
    from controller.scenario import CH3_NONLINEAR_FAMILIES

    if scn.controller in CH3_NONLINEAR_FAMILIES:
        from controller.nonlinear_minmax import NonlinearMinMaxMPC

        return NonlinearMinMaxMPC.from_scenario(scn, design=cached_nonlinear_design(scn)[0])
    if not scn.is_ch2:
        return build_controller(scn)
    from controller.interpolation import InterpolationMPC

    return InterpolationMPC.from_scenario(scn, design=cached_design(scn)[0])
