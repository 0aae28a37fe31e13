"""The sweep spec: a TOML file that names scenarios, seeds, steps and a grid of scenario keys.

Layout::

    scenarios = ["ch2-event", "ch2-periodic", "own.toml"]  # built-in names or paths
    seeds = "0-9"            # "A-B", "N", N or a list of N (default: each scenario's own)
    steps = 1000             # default: each scenario's own
    optional = ["options.beta"]   # grid keys skipped where they do not apply

    [grid]                   # dotted scenario keys -> the values to try; the full product
    "network.loss" = [0, 0.05, 0.1]
    "options.beta" = [1, 2, 5]

    [[cases]]                # optional: explicit combinations, each crossed with the grid
    "network.delay_ms" = 0
    [[cases]]
    "network.delay_ms" = 4
    "network.compensate_steps" = 1

A configuration is one scenario with one combination applied, one seed and the steps. Keys
are applied to the scenario's resolved dict form (:meth:`controller.scenario.Scenario.to_dict`)
and the result is built by :func:`controller.scenario.scenario_from_mapping`, so every value is
validated by the scenario loader itself. Paths in ``scenarios`` are relative to the spec
file's folder (a spec travels with its own scenario files).

A key that the loader rejects as unknown for a scenario (``options.beta`` for a chapter-2
controller) is an error unless it is listed in ``optional``: then that scenario runs without
it and its column holds null there. Every error here is one line (exit status 2 at the CLI).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.errors import ScenarioError, UsageError
from controller.scenario import BUILTINS, KNOWN_KEYS, Scenario, load_scenario, scenario_from_mapping

SPEC_KEYS = ("scenarios", "seeds", "steps", "grid", "cases", "optional")
# scenario fields a grid may not set: the sweep's own axes, and the identity of a scenario
RESERVED_FIELDS = {"seed": "seeds", "steps": "steps", "base": "scenarios", "name": "scenarios"}
HASH_LENGTH = 16
# the fields that make two runs' Jp comparable: the plant, its sets, the weights, x(0), T
SYSTEM_FIELDS = ("plant", "A", "B", "E", "W", "X", "U", "Q", "R", "x0", "sampling_period_s", "disturbance", "steps")


@dataclass(frozen=True)
class Config:
    """One run of a sweep.

    Parameters
    ----------
    scenario : str
        The scenario's name (the ``scenario`` of the run's summary).
    seed : int
    steps : int
    values : dict
        Grid key -> the value applied (None where an optional key does not apply).
    scenario_dict : dict
        The resolved scenario (:meth:`Scenario.to_dict`, with ``seed`` and ``steps`` set).
    config_hash : str
        :func:`config_hash` of ``scenario_dict``, ``seed`` and ``steps``.
    """

    scenario: str
    seed: int
    steps: int
    values: dict
    scenario_dict: dict = field(repr=False)
    config_hash: str = ""

    @property
    def system(self) -> str:
        """A short hash of :data:`SYSTEM_FIELDS`: runs with the same one have Jp on one scale."""
        d = {k: self.scenario_dict.get(k) for k in SYSTEM_FIELDS}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]

    @property
    def run_id(self) -> str:
        """``<scenario>-<config_hash>``: a key chunk for Zenoh and a recording's file name."""
        slug = "".join(c if c.isalnum() or c in "-_" else "-" for c in self.scenario)[:40]
        return f"{slug}-{self.config_hash}"


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec (see the module docstring).

    Parameters
    ----------
    path : Path
        The spec file (scenario paths are relative to its folder).
    scenarios : list of str
    seeds : list of int or None
        None: each scenario's own seed.
    steps : int or None
        None: each scenario's own.
    grid : dict
        Dotted key -> list of values.
    cases : list of dict
        Explicit combinations (dotted key -> value), crossed with the grid's product.
    optional : frozenset of str
        Keys skipped where they do not apply.
    """

    path: Path
    scenarios: list[str]
    seeds: list[int] | None
    steps: int | None
    grid: dict[str, list]
    cases: list[dict[str, Any]]
    optional: frozenset[str]

    @property
    def keys(self) -> list[str]:
        """Every key the grid and the cases set, in the order given (one column each)."""
        out = list(self.grid)
        for case in self.cases:
            out += [k for k in case if k not in out]
        return out

    def combinations(self) -> list[dict[str, Any]]:
        """The grid's full product, crossed with each case (or alone when there are none)."""
        names = list(self.grid)
        product = [dict(zip(names, combo)) for combo in itertools.product(*(self.grid[k] for k in names))]
        if not self.cases:
            return product
        return [{**p, **case} for p in product for case in self.cases]


def _fail(path: Path, message: str) -> UsageError:
    return UsageError(f"{path}: {message}")


def _check_key(path: Path, key: Any, where: str) -> str:
    if not isinstance(key, str) or not key or any(not part for part in key.split(".")):
        raise _fail(path, f"{where}: {key!r} is not a dotted scenario key")
    head = key.split(".")[0]
    if head in RESERVED_FIELDS:
        raise _fail(path, f"{where}: '{key}' is set by the spec's '{RESERVED_FIELDS[head]}', not by a grid")
    if head not in KNOWN_KEYS:
        raise _fail(path, f"{where}: unknown key '{key}' (a scenario has {', '.join(sorted(KNOWN_KEYS - set(RESERVED_FIELDS)))})")
    return key


def _seeds(path: Path, value: Any) -> list[int]:
    from network.cli import parse_seeds

    if isinstance(value, bool):
        raise _fail(path, f"seeds: expected \"A-B\", N or a list of N, got {value!r}")
    if isinstance(value, int):
        value = str(value)
    if isinstance(value, str):
        try:
            return parse_seeds(value)
        except UsageError:
            raise _fail(path, f"seeds: expected \"A-B\" with 0 <= A <= B or N >= 0, got {value!r}") from None
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                 for s in value):
        if len(set(value)) != len(value):
            raise _fail(path, "seeds: a seed is listed twice")
        return list(value)
    raise _fail(path, f"seeds: expected \"A-B\", N or a non-empty list of N >= 0, got {value!r}")


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec's shape (the scenarios are loaded by :func:`expand`).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    SweepSpec

    Raises
    ------
    UsageError
        A missing or malformed file, an unknown key, an empty grid or case, a key both in
        the grid and in a case.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such sweep spec") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise _fail(path, f"unknown field '{unknown[0]}' (a sweep spec has {', '.join(SPEC_KEYS)})")
    scenarios = data.get("scenarios")
    if (not isinstance(scenarios, list) or not scenarios
            or not all(isinstance(s, str) and s for s in scenarios)):
        raise _fail(path, "scenarios: expected a non-empty list of built-in names or paths")
    if len(set(scenarios)) != len(scenarios):
        raise _fail(path, "scenarios: a scenario is listed twice")
    seeds = _seeds(path, data["seeds"]) if "seeds" in data else None
    steps = data.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise _fail(path, f"steps: expected a positive integer, got {steps!r}")
    grid_raw = data.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise _fail(path, "grid: expected a table of dotted keys -> lists of values")
    if "grid" in data and not grid_raw:
        raise _fail(path, "grid: empty (give at least one key, or leave the table out)")
    grid = {}
    for key, values in grid_raw.items():
        if isinstance(values, dict):
            raise _fail(path, f"grid: '{key}' is a table; quote dotted keys (\"{key}.x\" = [...])")
        _check_key(path, key, "grid")
        if not isinstance(values, list) or not values:
            raise _fail(path, f"grid: '{key}' must map to a non-empty list of values, got {values!r}")
        grid[key] = values
    cases_raw = data.get("cases", [])
    if not isinstance(cases_raw, list) or not all(isinstance(c, dict) for c in cases_raw):
        raise _fail(path, "cases: expected [[cases]] tables of dotted keys -> values")
    if "cases" in data and not cases_raw:
        raise _fail(path, "cases: empty")
    cases = []
    for i, case in enumerate(cases_raw):
        if not case:
            raise _fail(path, f"cases[{i}]: empty")
        for key, value in case.items():
            if isinstance(value, dict):
                raise _fail(path, f"cases[{i}]: '{key}' is a table; quote dotted keys (\"{key}.x\" = ...)")
            _check_key(path, key, f"cases[{i}]")
            if key in grid:
                raise _fail(path, f"cases[{i}]: '{key}' is in the grid too")
        cases.append(dict(case))
    optional = data.get("optional", [])
    if not isinstance(optional, list) or not all(isinstance(k, str) for k in optional):
        raise _fail(path, "optional: expected a list of grid keys")
    spec = SweepSpec(path=path, scenarios=list(scenarios), seeds=seeds, steps=steps, grid=grid,
                     cases=cases, optional=frozenset(optional))
    stray = sorted(set(optional) - set(spec.keys))
    if stray:
        raise _fail(path, f"optional: '{stray[0]}' is not a key of the grid or the cases")
    return spec


def apply_key(d: dict, key: str, value: Any) -> dict:
    """A copy of a scenario's dict form with the dotted ``key`` set to ``value``.

    Parameters
    ----------
    d : dict
        :meth:`Scenario.to_dict` (or a mapping the loader reads).
    key : str
        ``"N"``, ``"network.loss"``, ``"network.uplink.delay_ms"``, ``"options.beta"``.
    value : object

    Returns
    -------
    dict
    """
    out = copy.deepcopy(d)
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        nxt = node.get(part)
        if not isinstance(nxt, dict):
            nxt = {}
            node[part] = nxt
        node = nxt
    node[parts[-1]] = value
    return out


def config_hash(scenario_dict: dict, seed: int, steps: int) -> str:
    """A stable hash of a resolved configuration: its canonical JSON, SHA-256, 16 hex digits.

    Parameters
    ----------
    scenario_dict : dict
        The resolved scenario (JSON-serialisable).
    seed, steps : int

    Returns
    -------
    str
    """
    text = json.dumps({"scenario": scenario_dict, "seed": int(seed), "steps": int(steps)},
                      sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:HASH_LENGTH]


def loader_form(scn: Scenario) -> dict:
    """``scn.to_dict()``: the form :func:`scenario_from_mapping` reads back to the same scenario."""
    return scn.to_dict()


def _load(spec: SweepSpec, entry: str) -> Scenario:
    if entry in BUILTINS:
        return load_scenario(entry)
    p = Path(entry)
    p = p if p.is_absolute() else spec.path.parent / p
    if not p.exists():
        raise ScenarioError(f"{spec.path}: scenarios: no built-in scenario or file named '{entry}' "
                            f"(looked for {p}; paths are relative to the spec's folder)")
    try:
        return load_scenario(str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{spec.path}: scenarios: {exc}") from None


def _applies(base: dict, key: str, value: Any) -> str | None:
    """None if the loader accepts ``key`` for this scenario, else its complaint (an unknown key)."""
    if "." not in key:
        return None  # a top-level field: every scenario has it
    try:
        scenario_from_mapping(apply_key(base, key, value))
    except ScenarioError as exc:
        if "unknown" in str(exc):
            return str(exc)
    return None


def expand(spec: SweepSpec) -> list[Config]:
    """Every configuration of ``spec``: scenarios x combinations x seeds, in that order.

    Parameters
    ----------
    spec : SweepSpec

    Returns
    -------
    list of Config
        Configurations that resolve to the same hash (an optional key skipped) appear once.

    Raises
    ------
    ScenarioError
        A missing or invalid scenario, a value the loader rejects, a key that does not apply
        to a scenario and is not optional, two scenarios with the same name.
    """
    out: list[Config] = []
    seen: set[str] = set()
    names: dict[str, str] = {}
    combos = spec.combinations()
    for entry in spec.scenarios:
        scn = _load(spec, entry)
        if scn.name in names:
            raise ScenarioError(f"{spec.path}: scenarios '{names[scn.name]}' and '{entry}' are both named "
                                f"'{scn.name}': give each its own name")
        names[scn.name] = entry
        base = loader_form(scn)
        skip = set()
        for key in spec.keys:
            first = spec.grid[key][0] if key in spec.grid else next(c[key] for c in spec.cases if key in c)
            why = _applies(base, key, first)
            if why is None:
                continue
            if key not in spec.optional:
                raise ScenarioError(f"{spec.path}: '{key}' does not apply to scenario '{scn.name}' ({why}); "
                                    f"list it in optional = [...] to skip it there")
            skip.add(key)
        for combo in combos:
            d = base
            values = {}
            for key in spec.keys:
                if key in combo and key not in skip:
                    d = apply_key(d, key, combo[key])
                    values[key] = combo[key]
                else:
                    values[key] = None
            try:
                resolved = scenario_from_mapping(d)
            except ScenarioError as exc:
                shown = ", ".join(f"{k} = {v!r}" for k, v in values.items() if v is not None)
                raise ScenarioError(f"{spec.path}: scenario '{scn.name}' with {shown}: {exc}") from None
            rd = loader_form(resolved)
            steps = spec.steps if spec.steps is not None else resolved.steps
            for seed in (spec.seeds if spec.seeds is not None else [resolved.seed]):
                rd_seed = {**rd, "seed": int(seed), "steps": int(steps)}
                h = config_hash(rd_seed, seed, steps)
                if h in seen:
                    continue
                seen.add(h)
                out.append(Config(scenario=scn.name, seed=int(seed), steps=int(steps), values=dict(values),
                                  scenario_dict=rd_seed, config_hash=h))
    return out
