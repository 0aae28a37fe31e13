"""Scenarios: the system, the controller, the run and the network, in one validated object.

A scenario is a plain TOML file or a built-in (the thesis' examples), so the main job runs
with no file at all. The defaults of the top-level fields live here and only here, those of
the ``[network]`` and ``[options]`` tables in :mod:`controller.settings`; precedence is:
explicit CLI flag > scenario file > those defaults.

TOML layout (every key optional except where a built-in base is absent)::

    base = "ch2-event"            # start from a built-in and override
    name = "my-plant"
    controller = "event"          # see CONTROLLERS
    plant = "linear"              # linear, or "model" with a [model] table (see PLANT_MODELS)
    A = [[1.1, 1.0], [0.0, 1.3]]
    B = [[1.0], [1.0]]
    X = { lower = [-30, -10], upper = [30, 10] }      # or { H = [[...]], h = [...] }
    U = { lower = [-5], upper = [5] }
    W = { lower = [-0.2, -0.2], upper = [0.2, 0.2] }
    gains = ["lqr", [[-0.0333, -0.4527]]]             # K_0, K_1, ...
    N = 5
    Gamma = 20000
    Q = [[1, 0], [0, 1]]
    R = [[1]]
    x0 = [-30, 10]
    steps = 1000
    seed = 0
    sampling_period_s = 0.01
    disturbance = "uniform"       # uniform | vertices | zero
    E = [[0], [1]]                # optional disturbance input: x+ = A x + B u + E w, w in W ⊂ R^q
    [options]                     # controller-specific (controller/settings.py)
    terminal_reading = "x-block"
    [network]                     # delay, loss, fallback (controller/settings.py)
    delay_ms = 0.0
    [model]                       # a nonlinear plant instead of A, B, W (controller/nonlinear_model.py)
    states = ["theta", "omega"]
    inputs = ["tau"]
    f = ["theta + 0.05*omega", "omega + 0.05*(19.62*sin(theta) + 4*tau)"]

Nonlinear models. With a ``[model]`` table (:mod:`controller.nonlinear_model`) the plant is
x(t+1) = f(x, u, w, v); A and B are not given (they are f's linearisation at the origin with the
nominal parameters, computed exactly by :func:`controller.nonlinear_codegen.linearisation`),
nor is W (the box of the model's disturbances, :attr:`NonlinearModel.disturbance_box`). The
built-in Chen–Allgöwer example is such a file (``controller/models/chen-allgower.toml``).

Disturbances. Without ``E`` the plant is (2.1), x+ = A x + B u + w with w ∈ W ⊂ R^n. With
``E`` (shape (n, q)) it is x+ = A x + B u + E w with w ∈ W ⊂ R^q: the plant adds the n-vector
E w, so the disturbance stream, the wire, the telemetry and verify stay in R^n, and the
designs work with the set E·W ⊂ R^n (:attr:`Scenario.disturbance_set`). W may have no
interior: a box with ``lower == upper`` in some coordinate (also as an axis-aligned
``{H, h}``), or a zonotope ``W = { generators = [[...], ...], center = [...] }`` in which each
inner list is one generator g_k ∈ R^q (W = {c + Σ_k t_k g_k : |t_k| <= 1}; ``center``
defaults to 0). A W given as a general ``{H, h}`` polytope must have an interior and no E. The
flat case is read by the chapter-2 design as described in
:func:`controller.interpolation_design.design_disturbance`.

The ``[network]`` and ``[options]`` tables are parsed when the scenario is built
(:mod:`controller.settings`, ``Scenario.net`` and ``Scenario.opts``); the scenario keeps the
raw tables too, which is what a recording's metadata holds.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controller.errors import ScenarioError
from controller.nonlinear_model import NonlinearModel, parse_model
from controller.polytope import Polytope, SetError, Zonotope, box_as_zonotope
from controller.settings import resolve_trace_path
from controller.settings import (
    ControllerOptions,
    InterpolationOptions,
    MinMaxOptions,
    NetworkSettings,
    NonlinearMinMaxOptions,
    RelativeTriggerOptions,
    SampledInterpolationOptions,
)


DISTURBANCES = ("uniform", "vertices", "zero")
# Controller families by name; controller/registry.py maps each to its class (tested to agree).
CH2_FAMILIES = ("event", "periodic")  # chapter 2: interpolation MPC (InterpolationOptions)
CH3_LINEAR_FAMILIES = ("ch3-self", "ch3-periodic", "ch3-tube-self")  # MinMaxOptions
CH3_NONLINEAR_FAMILIES = ("ch3-nonlinear-self", "ch3-nonlinear-periodic")  # NonlinearMinMaxOptions
PERIODIC_FAMILIES = ("periodic", "ch3-periodic", "ch3-nonlinear-periodic")  # solve every step (H = 1)
RELATIVE_FAMILIES = ("etc-relative", "stc-lqr")  # classic baselines (RelativeTriggerOptions, controller/classic.py)
SAMPLED_CH2_FAMILIES = ("periodic-h",)  # the ch. 2 periodic MPC sampled every h steps (SampledInterpolationOptions)
CLASSIC_FAMILIES = RELATIVE_FAMILIES + SAMPLED_CH2_FAMILIES
CONTROLLER_FAMILIES = CH2_FAMILIES + CH3_LINEAR_FAMILIES + CH3_NONLINEAR_FAMILIES + CLASSIC_FAMILIES
# Plant models by name; plant/simulation.py maps each to its constructor (tested to agree).
PLANT_MODELS = ("linear", "model")
MODELS_DIR = Path(__file__).parent / "models"  # the built-in model files


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs. Arrays are numpy; sets are :class:`Polytope`.

    Parameters
    ----------
    name : str
    controller : str
        Controller family (a name of :data:`CONTROLLER_FAMILIES`).
    A, B : ndarray, shapes (n, n), (n, m)
    X, U : Polytope
        State and input sets.
    W : Polytope or Zonotope
        The disturbance set as given, in R^q (q = n without ``E``); may have no interior.
    gains : tuple
        ``"lqr"`` or an (m, n) array per gain; the first is K_0.
    N : int
        Prediction horizon.
    Gamma : ndarray, shape (v, v)
        Weight on the interpolation variables in (2.13).
    Q, R : ndarray
        Stage-cost weights.
    x0 : ndarray, shape (n,)
    steps : int
        Simulation length T_sim.
    seed : int
        Seed of the disturbance generator (and of the network models).
    sampling_period_s : float
        Physical length of one step (10 ms in the thesis scenarios).
    disturbance : str
        ``uniform`` on W, W's ``vertices``, or ``zero``.
    options : dict
        Controller-specific settings as given (parsed into :attr:`opts`).
    network : dict
        Network settings (delay, jitter, loss, fallback) as given (parsed into :attr:`net`).
    plant : str
        The plant model (a name of :data:`PLANT_MODELS`): ``linear`` is (2.1) with A, B;
        ``model`` the nonlinear plant of ``model`` (A, B are then its linearisation).
    E : ndarray, shape (n, q), optional
        Disturbance input matrix (x+ = A x + B u + E w); None means the identity (2.1).
    model : NonlinearModel, optional
        The ``[model]`` table of a nonlinear plant (:mod:`controller.nonlinear_model`).

    Attributes
    ----------
    net : NetworkSettings
        The parsed ``network`` table.
    opts : InterpolationOptions, MinMaxOptions or NonlinearMinMaxOptions
        The parsed ``options`` of the controller family.

    Raises
    ------
    ScenarioError
        When the ``network`` or ``options`` table does not parse (also after :meth:`replace`).
    """

    name: str
    controller: str
    A: np.ndarray
    B: np.ndarray
    X: Polytope
    U: Polytope
    W: Polytope | Zonotope
    gains: tuple
    N: int
    Gamma: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    steps: int = 1000
    seed: int = 0
    sampling_period_s: float = 0.01
    disturbance: str = "uniform"
    options: dict = field(default_factory=dict)
    network: dict = field(default_factory=dict)
    plant: str = "linear"
    E: np.ndarray | None = None
    model: NonlinearModel | None = None
    net: NetworkSettings = field(init=False, repr=False, compare=False)
    opts: ControllerOptions = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # parsed here, so that every scenario (built, loaded or replaced) carries checked settings
        object.__setattr__(self, "net", NetworkSettings.from_mapping(self.network))
        object.__setattr__(self, "opts", controller_options(self.controller, self.options, self.N, self.n, self.m))
        if self.controller in CH3_NONLINEAR_FAMILIES and self.model is None:
            raise ScenarioError(f"controller '{self.controller}' needs a [model] table (the plant's f: "
                                f"states, inputs, f; see docs/chapter3.md)")
        if (self.model is None) != (self.plant != "model"):
            raise ScenarioError("field 'plant': \"model\" goes with a [model] table, and only with one")

    @property
    def is_ch2(self) -> bool:
        """Whether the controller is chapter 2's interpolation MPC (event or periodic)."""
        return self.controller in CH2_FAMILIES

    @property
    def is_periodic(self) -> bool:
        """Whether the controller solves at every step (H = 1)."""
        return self.controller in PERIODIC_FAMILIES

    @property
    def disturbance_set(self) -> Polytope | Zonotope:
        """E·W ⊂ R^n, the set the plant's additive disturbance E w lies in.

        A :class:`Zonotope` when W is a box (generators E·diag(half-widths)) or a zonotope, so
        its support function is closed-form; otherwise (a full-dimensional W given as
        {H, h}, no E) the :class:`Polytope` W itself.
        """
        W = self.W
        if isinstance(W, Polytope):
            Wz = box_as_zonotope(W)
            if Wz is None:
                return W
            W = Wz
        if self.E is None:
            return W
        return Zonotope(self.E @ W.G, self.E @ W.c)

    @property
    def n(self) -> int:
        """The number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """The number of inputs."""
        return self.B.shape[1]

    def replace(self, **changes: Any) -> Scenario:
        """A copy with ``changes`` applied; its tables are parsed again.

        Parameters
        ----------
        **changes
            Fields to change (e.g. ``network={...}`` from ``ncs run``'s flags).

        Returns
        -------
        Scenario

        Raises
        ------
        ScenarioError
            When the changed ``network`` or ``options`` does not parse.
        """
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The scenario as resolved, JSON-serialisable (used in recordings' metadata)."""
        def arr(a: np.ndarray) -> list:
            return np.asarray(a, dtype=float).tolist()

        def poly(P: Polytope | Zonotope) -> dict:
            if isinstance(P, Zonotope):
                return {"generators": arr(P.G.T), "center": arr(P.c)}
            return {"H": arr(P.H), "h": arr(P.h)}

        return {
            "name": self.name, "controller": self.controller, "A": arr(self.A), "B": arr(self.B),
            "X": poly(self.X), "U": poly(self.U), "W": poly(self.W),
            "gains": [g if isinstance(g, str) else arr(g) for g in self.gains],
            "N": self.N, "Gamma": arr(self.Gamma), "Q": arr(self.Q), "R": arr(self.R),
            "x0": arr(self.x0), "steps": self.steps, "seed": self.seed,
            "sampling_period_s": self.sampling_period_s, "disturbance": self.disturbance,
            "options": _jsonable(self.options), "network": _jsonable(self.network),
            "plant": self.plant,
            **({} if self.E is None else {"E": arr(self.E)}),
            **({} if self.model is None else {"model": _jsonable(self.model.table)}),
        }


def check_x0_in_X(scn: Scenario) -> None:
    """Refuse an x(0) outside X by that name (before a feasibility test would call it infeasible).

    Parameters
    ----------
    scn : Scenario

    Raises
    ------
    ScenarioError
        Naming x(0) and the constraint rows it violates.
    """
    x0 = np.asarray(scn.x0, float)
    excess = scn.X.H @ x0 - scn.X.h
    if np.any(excess > 1e-9):
        raise ScenarioError(f"field 'x0': {np.round(x0, 6).tolist()} is outside X (by {float(excess.max()):.4g} "
                            f"on its row {int(np.argmax(excess))})")


def controller_options(controller: str, options: dict, N: int, n: int, m: int) -> ControllerOptions:
    """The parsed ``[options]`` of a controller family (:mod:`controller.settings`).

    Parameters
    ----------
    controller : str
        The family (a name of :data:`CONTROLLER_FAMILIES`).
    options : dict
    N, n, m : int
        Horizon, state and input dimensions.

    Returns
    -------
    InterpolationOptions, MinMaxOptions or NonlinearMinMaxOptions

    Raises
    ------
    ScenarioError
        For an unknown family, an unknown key or a bad value.
    """
    if not isinstance(options, dict):
        raise ScenarioError("field 'options': must be a table")
    periodic = controller in PERIODIC_FAMILIES
    if controller in CH2_FAMILIES:
        return InterpolationOptions.from_mapping(options, controller)
    if controller in CH3_LINEAR_FAMILIES:
        return MinMaxOptions.from_mapping(options, controller, N, n, m, periodic)
    if controller in CH3_NONLINEAR_FAMILIES:
        return NonlinearMinMaxOptions.from_mapping(options, controller, N, periodic, n)
    if controller in RELATIVE_FAMILIES:
        return RelativeTriggerOptions.from_mapping(options, controller)
    if controller in SAMPLED_CH2_FAMILIES:
        return SampledInterpolationOptions.from_mapping_with_horizon(options, controller, N)
    raise ScenarioError(f"field 'controller': one of {', '.join(sorted(CONTROLLER_FAMILIES))}, got {controller!r}")


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, dict):
            out[k] = _jsonable(v)
        else:
            out[k] = v
    return out


# -- parsing helpers -------------------------------------------------------------------------
def _matrix(value: Any, field_name: str, shape: tuple[int | None, int | None] | None = None) -> np.ndarray:
    try:
        M = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"field '{field_name}': not a numeric matrix ({exc})") from None
    if M.ndim == 1:
        M = M[None, :] if shape and shape[0] == 1 else M[:, None]
    if M.ndim != 2:
        raise ScenarioError(f"field '{field_name}': expected a matrix, got {M.ndim}-D data")
    if not np.all(np.isfinite(M)):
        raise ScenarioError(f"field '{field_name}': entries must be finite")
    if shape:
        for got, want, what in zip(M.shape, shape, ("rows", "columns")):
            if want is not None and got != want:
                raise ScenarioError(f"field '{field_name}': expected {want} {what}, got {got}")
    return M


def _vector(value: Any, field_name: str, size: int) -> np.ndarray:
    try:
        v = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"field '{field_name}': not a numeric vector ({exc})") from None
    if v.size != size:
        raise ScenarioError(f"field '{field_name}': expected {size} entries, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ScenarioError(f"field '{field_name}': entries must be finite")
    return v


def _polytope(value: Any, field_name: str, dim: int) -> Polytope:
    box_radius = None  # known without an LP for a box (every node loads the scenario: no scipy.optimize)
    if isinstance(value, Polytope):
        P = value
    elif isinstance(value, dict) and {"lower", "upper"} <= value.keys():
        lo = _vector(value["lower"], f"{field_name}.lower", dim)
        up = _vector(value["upper"], f"{field_name}.upper", dim)
        if np.any(lo > up):
            raise ScenarioError(f"field '{field_name}': lower must not exceed upper")
        P = Polytope.box(lo, up)
        box_radius = float(np.min(up - lo)) / 2  # a box's Chebyshev radius: half its shortest side
    elif isinstance(value, dict) and {"H", "h"} <= value.keys():
        H = _matrix(value["H"], f"{field_name}.H", (None, dim))
        h = _vector(value["h"], f"{field_name}.h", H.shape[0])
        P = Polytope(H, h)
    else:
        raise ScenarioError(f"field '{field_name}': give either {{lower, upper}} or {{H, h}}")
    if P.dim != dim:
        raise ScenarioError(f"field '{field_name}': expected a set in R^{dim}, got R^{P.dim}")
    try:
        if not P.contains(np.zeros(dim)):
            raise ScenarioError(f"field '{field_name}': the set must contain the origin")
        radius = P.chebyshev_center()[1] if box_radius is None else box_radius
    except SetError as exc:
        raise ScenarioError(f"field '{field_name}': {exc}") from None
    if radius <= 1e-12:
        raise ScenarioError(f"field '{field_name}': the set must have an interior")
    return P


def _disturbance_set(value: Any, dim: int, with_E: bool) -> Polytope | Zonotope:
    """W: a box or {H, h} (as X and U, but it may be flat), or {generators, center}."""
    if isinstance(value, Zonotope) or (isinstance(value, dict) and "generators" in value):
        if isinstance(value, Zonotope):
            Z = value
        else:
            extra = set(value) - {"generators", "center"}
            if extra:
                raise ScenarioError(f"field 'W.{sorted(extra)[0]}': a zonotope has 'generators' and 'center'")
            G = _matrix(value["generators"], "W.generators", (None, dim)).T
            c = _vector(value.get("center", np.zeros(dim)), "W.center", dim)
            Z = Zonotope(G, c)
        if Z.dim != dim:
            raise ScenarioError(f"field 'W': expected a set in R^{dim}, got R^{Z.dim}")
        # 0 in Z: some |t| <= 1 with G t = -c
        from scipy.optimize import linprog

        k = Z.G.shape[1]
        res = linprog(np.zeros(k), A_eq=Z.G if k else np.zeros((dim, 1)), b_eq=-Z.c,
                      bounds=[(-1, 1)] * max(k, 1), method="highs")
        if res.status != 0:
            raise ScenarioError("field 'W': the set must contain the origin")
        return Z
    if isinstance(value, dict) and {"lower", "upper"} <= value.keys():
        lo = _vector(value["lower"], "W.lower", dim)
        up = _vector(value["upper"], "W.upper", dim)
        if np.any(lo > up):
            raise ScenarioError("field 'W': lower must not exceed upper")
        if np.any(lo > 0) or np.any(up < 0):
            raise ScenarioError("field 'W': the set must contain the origin")
        return Polytope.box(lo, up)
    if isinstance(value, dict) and {"H", "h"} <= value.keys() and not isinstance(value, Polytope):
        H = _matrix(value["H"], "W.H", (None, dim))
        P = Polytope(H, _vector(value["h"], "W.h", H.shape[0]))
    elif isinstance(value, Polytope):
        P = value
    else:
        return _polytope(value, "W", dim)
    if box_as_zonotope(P) is not None:
        if not P.contains(np.zeros(dim)):
            raise ScenarioError("field 'W': the set must contain the origin")
        return P
    if with_E:
        raise ScenarioError("field 'W': with E, give W as a box ({lower, upper}) or a zonotope "
                            "({generators, center})")
    try:
        return _polytope(P, "W", dim)
    except ScenarioError as exc:
        if "interior" in str(exc):
            raise ScenarioError("field 'W': a W without interior must be a box or a zonotope "
                                "({generators, center})") from None
        raise


KNOWN_KEYS = {
    "base", "name", "controller", "A", "B", "X", "U", "W", "gains", "N", "Gamma", "Q", "R",
    "x0", "steps", "seed", "sampling_period_s", "disturbance", "options", "network", "plant", "E", "model",
}


def legacy_chen_allgower(data: dict) -> dict:
    """A scenario mapping of the retired ``plant = "chen-allgower"`` form, as a ``[model]`` mapping.

    Recordings made before models were data name that plant and keep the model's parameters in
    ``options`` (``T``, ``mu_nominal``, ``mu_delta``, ``mu_law``, ``omega``). This rewrites them
    into the form of ``controller/models/chen-allgower.toml`` (same f, same mu stream), so that
    ``ncs verify`` and replay still read them. Any other mapping is returned as it is.
    """
    if data.get("plant") != "chen-allgower":
        return data
    out = {k: v for k, v in data.items() if k not in ("A", "B", "W", "plant")}
    opts = dict(out.get("options", {}))
    T, mu0, dmu = opts.pop("T", 0.2), opts.pop("mu_nominal", 0.5), opts.pop("mu_delta", 0.05)
    if "mu_law" in opts:
        opts["parameter_law"] = opts.pop("mu_law")
    opts.setdefault("omega", 0.08)
    W = _disturbance_set(data.get("W", {"lower": [-5e-4] * 2, "upper": [5e-4] * 2}), 2, False)
    hw = np.asarray(W.support(np.eye(2)), float)
    template = tomllib.loads((MODELS_DIR / "chen-allgower.toml").read_text())["model"]
    out["model"] = {**template, "constants": {"T": T}, "parameters": {"mu": [mu0 - dmu, mu0 + dmu]},
                    "nominal": {"mu": mu0}, "disturbances": {"v1": [-hw[0], hw[0]], "v2": [-hw[1], hw[1]]}}
    out["options"] = opts
    return out


def scenario_from_mapping(data: dict, base: Scenario | None = None) -> Scenario:
    """Build and validate a scenario from a mapping (a parsed TOML file), over ``base``."""
    data = legacy_chen_allgower(data)
    unknown = set(data) - KNOWN_KEYS
    if unknown:
        raise ScenarioError(f"unknown field '{sorted(unknown)[0]}' (known: {', '.join(sorted(KNOWN_KEYS))})")
    if base is None and "base" in data:
        base = builtin(str(data["base"]))
    get = lambda key, default=None: data.get(key, getattr(base, key, default) if base else default)  # noqa: E731
    model_raw = data["model"] if "model" in data else (base.model.table if base is not None and base.model else None)
    if isinstance(model_raw, str):
        raise ScenarioError(f"field 'model': {model_raw!r} names Python code, which runs only from a scenario file "
                            "the caller names (a recording or a sweep's row carries the model's table instead)")
    model = None if model_raw is None else parse_model(model_raw)
    for key in ("A", "B", "X", "U", "W", "N", "x0", "controller"):
        if get(key) is None and not (model is not None and key in ("A", "B", "W")):
            raise ScenarioError(f"missing field '{key}' (or give base = a built-in scenario)")
    if model is not None:
        A, B, W, E = _model_system(model, data)
        n, m = model.n, model.m
    else:
        A = _matrix(get("A"), "A")
        n = A.shape[0]
        if A.shape != (n, n):
            raise ScenarioError(f"field 'A': must be square, got {A.shape[0]}x{A.shape[1]}")
        B = _matrix(get("B"), "B", (n, None))
        m = B.shape[1]
        E_raw = get("E")
        E = None if E_raw is None else _matrix(E_raw, "E", (n, None))
        W = _disturbance_set(get("W"), n if E is None else E.shape[1], E is not None)
    X = _polytope(get("X"), "X", n)
    U = _polytope(get("U"), "U", m)
    family = str(get("controller"))
    for key in ("gains", "Gamma"):
        _unread(data, key, family)
    # a family that reads no gains or no Gamma takes the neutral ones, not a base's
    gains_raw = ("lqr",) if "gains" in UNREAD_FIELDS.get(family, ()) else get("gains", ("lqr",))
    if isinstance(gains_raw, (str, np.ndarray)):
        gains_raw = [gains_raw]
    gains: list = []
    for i, g in enumerate(gains_raw):
        if isinstance(g, str):
            if g != "lqr" or i != 0:
                raise ScenarioError(f"field 'gains[{i}]': only the first gain may be \"lqr\"")
            gains.append("lqr")
        else:
            gains.append(_matrix(g, f"gains[{i}]", (m, n)))
    N = get("N")
    if not isinstance(N, (int, np.integer)) or isinstance(N, bool) or N < 1:
        raise ScenarioError(f"field 'N': must be a positive integer, got {N!r}")
    v = max(len(gains) - 1, 0)
    Gamma_raw = 0.0 if "Gamma" in UNREAD_FIELDS.get(family, ()) else get("Gamma", 0.0)
    if np.ndim(Gamma_raw) and np.size(Gamma_raw) == 0:
        Gamma = np.zeros((0, 0))  # no low gains: ``to_dict`` writes the 0 x 0 matrix as []
    elif np.ndim(Gamma_raw):
        Gamma = np.atleast_2d(np.array(Gamma_raw, dtype=float))
    else:
        Gamma = float(Gamma_raw) * np.eye(max(v, 1))[:v, :v]
    if Gamma.shape != (v, v):
        raise ScenarioError(f"field 'Gamma': expected {v}x{v} (one row per low gain), got {Gamma.shape}")
    if not np.all(np.isfinite(Gamma)) or not np.allclose(Gamma, Gamma.T) or (
            v and np.min(np.linalg.eigvalsh((Gamma + Gamma.T) / 2)) < -1e-12):
        raise ScenarioError(f"field 'Gamma': must be finite, symmetric and positive semidefinite (the weight "
                            f"Λ'ΓΛ of (2.13)), got {Gamma_raw!r}")
    Q = _matrix(get("Q", np.eye(n)), "Q", (n, n))
    R = _matrix(get("R", np.eye(m)), "R", (m, m))
    for name_, M in (("Q", Q), ("R", R)):
        if not np.allclose(M, M.T) or np.min(np.linalg.eigvalsh((M + M.T) / 2)) < -1e-12:
            raise ScenarioError(f"field '{name_}': must be symmetric positive semidefinite")
    x0 = _vector(get("x0"), "x0", n)
    steps = get("steps", 1000)
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 1:
        raise ScenarioError(f"field 'steps': must be a positive integer, got {steps!r}")
    seed = get("seed", 0)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ScenarioError(f"field 'seed': must be a non-negative integer, got {seed!r}")
    dt = get("sampling_period_s", 0.01)
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or dt <= 0:
        raise ScenarioError(f"field 'sampling_period_s': must be a positive number, got {dt!r}")
    dist = get("disturbance", "uniform")
    if dist not in DISTURBANCES:
        raise ScenarioError(f"field 'disturbance': one of {', '.join(DISTURBANCES)}, got {dist!r}")
    plant = "model" if model is not None else get("plant", "linear")
    if plant not in PLANT_MODELS:
        raise ScenarioError(f"field 'plant': one of {', '.join(PLANT_MODELS)}, got {plant!r}")
    controller = str(get("controller"))
    if controller not in CONTROLLER_FAMILIES:
        raise ScenarioError(f"field 'controller': one of {', '.join(sorted(CONTROLLER_FAMILIES))}, "
                            f"got {controller!r}")
    options = dict(getattr(base, "options", {}) if base else {})
    if "options" in data:
        if not isinstance(data["options"], dict):
            raise ScenarioError("field 'options': must be a table")
        options.update(data["options"])
    network = dict(getattr(base, "network", {}) if base else {})
    if "network" in data:
        if not isinstance(data["network"], dict):
            raise ScenarioError("field 'network': must be a table")
        network.update(data["network"])
    return Scenario(
        name=str(get("name", "custom")), controller=controller, A=A, B=B, X=X, U=U, W=W,
        gains=tuple(gains), N=int(N), Gamma=Gamma, Q=Q, R=R, x0=x0, steps=int(steps),
        seed=int(seed), sampling_period_s=float(dt), disturbance=dist, options=options,
        network=network, plant=str(plant), E=E, model=model,
    )


def _model_system(model: NonlinearModel, data: dict) -> tuple[np.ndarray, np.ndarray, Polytope, None]:
    """A, B (f's linearisation at the origin, exact), W (the disturbances' box) of a [model] scenario.

    A recording's scenario (:meth:`Scenario.to_dict`) carries A, B and W as well, for readers
    that want the dimensions, with ``plant = "model"``: with that marker they are the derived
    copies and are computed again (a sweep that changes ``model.parameters`` changes them).
    Without it, a file's A, B or W must be what the model gives, else they are refused by name.
    """
    from controller.nonlinear_codegen import linearisation

    A, B = linearisation(model)
    lo, hi = model.disturbance_box
    W = Polytope.box(lo, hi)
    if "E" in data:
        raise ScenarioError("field 'E': a [model] scenario's disturbances enter through f; leave E out")
    if data.get("plant") == "model":
        return A, B, W, None
    for key, M in (("A", A), ("B", B)):
        if key in data and not (np.shape(data[key]) == M.shape and np.array_equal(np.asarray(data[key], float), M)):
            raise ScenarioError(f"field '{key}': a [model] scenario's {key} is f's linearisation at the origin; "
                                f"leave it out")
    if "W" in data:
        given = _disturbance_set(data["W"], model.n, False)
        if not (isinstance(given, Polytope) and given.H.shape == W.H.shape and np.array_equal(given.H, W.H)
                and np.array_equal(given.h, W.h)):
            raise ScenarioError("field 'W': a [model] scenario's W is the box of its disturbances; leave it out")
    return A, B, W, None


# The top-level fields a family does not read: given with a value other than the neutral one
# ("lqr", a zero Gamma), they are refused by name (chapter 3 takes its gain from options.K and
# weighs no interpolation; the relative rules interpolate nothing); not given, the family takes
# the neutral value, not its base's (so a dict form reads back as it was written).
UNREAD_FIELDS = {
    **{f: ("gains", "Gamma") for f in CH3_LINEAR_FAMILIES},
    **{f: ("gains", "Gamma") for f in CH3_NONLINEAR_FAMILIES},
    **{f: ("Gamma",) for f in RELATIVE_FAMILIES},
}


def _unread(data: dict, key: str, family: str) -> None:
    """Refuse ``data[key]`` where the family does not read ``key`` and the value is not the neutral one."""
    if key not in data or key not in UNREAD_FIELDS.get(family, ()):
        return
    raw = data[key]
    if key == "gains":
        neutral = raw == "lqr" or (isinstance(raw, (list, tuple)) and list(raw) == ["lqr"])
    else:
        try:
            neutral = bool(np.all(np.asarray(raw, dtype=float) == 0))
        except (TypeError, ValueError):
            neutral = False
    if not neutral:
        why = ("chapter 3 takes its feedback gain from options.K" if key == "gains"
               else "it weighs no interpolation")
        raise ScenarioError(f"field '{key}': controller '{family}' does not read it ({why}); remove it")


def load_scenario(spec: str) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    if spec in BUILTINS:
        return builtin(spec)
    path = Path(spec)
    if not path.exists():
        raise ScenarioError(f"no built-in scenario or file named '{spec}' (try `ncs scenarios`)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    if isinstance(data.get("network"), dict):
        data["network"] = resolve_trace_path(data["network"], path.parent)  # relative to the file
    if isinstance(data.get("model"), str):  # model = "my_plant.py:build": the caller named this file
        from controller.model_code import model_table_from_code

        data["model"] = model_table_from_code(data["model"], path.parent)
    return scenario_from_mapping(data)


# -- built-ins ------------------------------------------------------------------------------
BUILTINS: dict[str, tuple[str, Callable[[], Scenario]]] = {}


def register_builtin(name: str, description: str, make: Callable[[], Scenario]) -> None:
    """Make ``make()`` the built-in scenario ``name`` (listed by ``ncs scenarios`` with ``description``)."""
    BUILTINS[name] = (description, make)


def builtin(name: str) -> Scenario:
    """The built-in scenario ``name``; a :class:`ScenarioError` naming the known ones otherwise."""
    if name not in BUILTINS:
        raise ScenarioError(f"no built-in scenario '{name}' (known: {', '.join(sorted(BUILTINS))})")
    return BUILTINS[name][1]()


# Thesis example (2.44)-(2.46).
THESIS_CH2 = {
    "A": [[1.1, 1.0], [0.0, 1.3]],
    "B": [[1.0], [1.0]],
    "X": {"lower": [-30.0, -10.0], "upper": [30.0, 10.0]},
    "U": {"lower": [-5.0], "upper": [5.0]},
    "W": {"lower": [-0.2, -0.2], "upper": [0.2, 0.2]},
    "gains": ["lqr", [[-0.0333, -0.4527]]],
    "N": 5,
    "Gamma": 20000.0,
    "Q": [[1.0, 0.0], [0.0, 1.0]],
    "R": [[1.0]],
    "x0": [-30.0, 10.0],
    "steps": 1000,
    "seed": 0,
    "sampling_period_s": 0.01,
    "disturbance": "uniform",
}


def _ch2(controller: str) -> Callable[[], Scenario]:
    def make() -> Scenario:
        return scenario_from_mapping({**THESIS_CH2, "name": f"ch2-{controller}", "controller": controller})
    return make


register_builtin("ch2-event", "Thesis ch. 2 example (2.44): dynamic event-triggered tube MPC", _ch2("event"))
register_builtin("ch2-periodic", "Thesis ch. 2 example (2.44): the same MPC solved every step", _ch2("periodic"))


# Chapter 3 example (ours: the thesis' section 3.6 is missing from our copy, SPEC): the chapter 2
# system with V = W, Q = I, R = 1, N = 5 and x(0) = [-10, 4] (feasible for every H with LQR K).
def _ch3(controller: str, beta: float) -> Callable[[], Scenario]:
    def make() -> Scenario:
        return scenario_from_mapping({**THESIS_CH2, "name": controller, "controller": controller,
                                      "gains": ["lqr"], "Gamma": 0.0, "x0": [-10.0, 4.0],
                                      "options": {"beta": beta, "h_rule": "min"}})
    return make


def _ch3_nonlinear(controller: str) -> Callable[[], Scenario]:
    def make() -> Scenario:
        # a model file like any user's; the periodic baseline is the standard min-max (beta = 1), SPEC
        data = tomllib.loads((MODELS_DIR / "chen-allgower.toml").read_text())
        data.update(name=controller, controller=controller)
        data["options"]["beta"] = 1.0 if controller in PERIODIC_FAMILIES else 5.0
        return scenario_from_mapping(data)
    return make


register_builtin("ch3-self", "Ch. 3 (ours): self-triggered min-max MPC, linear example", _ch3("ch3-self", 5.0))
register_builtin("ch3-periodic", "Ch. 3 (ours): periodic min-max MPC (H = 1, beta = 1)", _ch3("ch3-periodic", 1.0))
register_builtin("ch3-tube-self", "Ch. 3 (ours): tube-based self-triggered MPC baseline (Brunner et al. 2016)",
                 _ch3("ch3-tube-self", 5.0))
register_builtin("ch3-nonlinear-self", "Ch. 3 (ours): self-triggered min-max MPC, Chen-Allgower system",
                 _ch3_nonlinear("ch3-nonlinear-self"))
register_builtin("ch3-nonlinear-periodic", "Ch. 3 (ours): periodic min-max MPC, Chen-Allgower system",
                 _ch3_nonlinear("ch3-nonlinear-periodic"))


# The classic baselines on the chapter-2 system (controller/classic.py), their parameters as
# TOML over the built-in ch2-event. K is the thesis' low gain K_1 (2.44), not the LQR gain:
# from x(0) = [-30, 10] the saturated LQR law u = sat(K_lqr x) leaves X and diverges even when
# sampled at every step (K_lqr x(0) = 5.43 saturates at 5 and the open loop is unstable),
# while u = K_1 x(0) = -3.53 is inside U and A + B K_1 is stable. sigma is the largest value
# of the grid 0.05, 0.10, ..., 0.95 whose simulations (1000 steps, seeds 0-9, uniform w on W)
# leave X and U at no step (`recordings.report_baselines.sigma_search`; README, "Classic
# baselines"): 0.6 for etc-relative (0.65 leaves X on 1888 steps), 0.75 for stc-lqr (0.8: on
# 1 step). Every smaller grid value has no violation either. max_interval = 10 steps (0.1 s)
# caps the wait between measurements.
CLASSIC_TOML = {
    "etc-relative": """
base = "ch2-event"
name = "etc-relative"
controller = "etc-relative"
gains = [[[-0.0333, -0.4527]]]  # K_1 of (2.44): u = K x
Gamma = 0.0
[options]
sigma = 0.6
norm = 2
max_interval = 10
""",
    "stc-lqr": """
base = "ch2-event"
name = "stc-lqr"
controller = "stc-lqr"
gains = [[[-0.0333, -0.4527]]]  # K_1 of (2.44): u = K x
Gamma = 0.0
[options]
sigma = 0.75
norm = 2
max_interval = 10
""",
    "periodic-h2": """
base = "ch2-periodic"
name = "periodic-h2"
controller = "periodic-h"
[options]
h = 2
""",
}


def _classic(name: str) -> Callable[[], Scenario]:
    def make() -> Scenario:
        return scenario_from_mapping(tomllib.loads(CLASSIC_TOML[name]))
    return make


register_builtin("etc-relative", "Classic baseline: periodic event-triggered state feedback, relative "
                 "threshold (Heemels, Donkers, Teel 2013), ch. 2 system", _classic("etc-relative"))
register_builtin("stc-lqr", "Classic baseline: self-triggered state feedback, the relative rule predicted "
                 "with w = 0 (Anta, Tabuada 2010), ch. 2 system", _classic("stc-lqr"))
register_builtin("periodic-h2", "Classic baseline: the ch. 2 periodic MPC sampled every 2 steps",
                 _classic("periodic-h2"))
