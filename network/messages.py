"""Wire messages: one JSON schema per message type, declared once.

The same declarations validate what a node receives (:func:`decode`) and document the
recording (the recorder writes them as the MCAP channels' ``jsonschema`` schemas). Numbers
travel as JSON numbers in their shortest round-trip form, so a plan decoded on
the plant side is bit-for-bit the plan the controller computed (which is what makes ``ncs run``
with zero delay equal to ``ncs simulate``). NaN and infinities are not JSON and are refused
on both sides.

Times: ``t`` is an integer virtual step; ``vt`` is a virtual time in steps (a float: delays
are modelled in time, not only in whole steps).
"""

from __future__ import annotations

import functools
import math
import os
import sys
from dataclasses import dataclass
from itertools import chain
from typing import Any, Callable

import numpy as np
import orjson

from controller.errors import InputError
from controller.plan import Plan, RelativeRule
from controller.trigger_sets import TriggerTables, tables_from_dict, tables_to_dict


# The recording format (docs/recording-format.md): any change to a schema below is a format
# change. 2: plans carry ``sample_after`` (H) and their whole prediction. 3: measurements carry
# ``u_ahead`` (the delay-aware loop, controller/delay.py). 4: event plans carry λ* and no
# half-spaces; the trigger tables travel once, in the ``design`` message. 5: plans of kind
# ``relative`` carry ``relative`` (σ, norm, reference state) and measurements the reason
# ``relative`` (the classic event-triggered rule, controller/classic.py).
FORMAT_VERSION = 5


class MessageError(InputError):
    """A message that is not valid JSON, fails its schema, or has the wrong dimensions."""


def _max_message_bytes() -> int:
    raw = os.environ.get("NCS_MAX_MESSAGE_BYTES", "")
    try:
        return int(raw) if raw.strip() else 1_000_000
    except ValueError:
        raise InputError(f"NCS_MAX_MESSAGE_BYTES: expected a number of bytes, got {raw!r}") from None


# A received payload longer than this is refused before it is parsed (a 50 MB message must not
# cost a node the time and memory of parsing it). The environment variable
# ``NCS_MAX_MESSAGE_BYTES`` sets it for a run: the launcher's children inherit it.
MAX_MESSAGE_BYTES = _max_message_bytes()


# Every number on the wire has its range (issue 28). Floats: finite (JSON has no infinity, and
# every receiver refuses NaN); integers: within int64, which every reader's arrays hold; virtual
# times: at least 0 and below what MCAP's log time (unsigned 64-bit nanoseconds) can hold. A run's
# receivers also check the run's own limits (:class:`RunLimits`: steps, sampling period).
INT64_MAX = 2 ** 63 - 1
FLOAT_MAX = sys.float_info.max
LOG_TIME_MAX_NS = 2 ** 64 - 1  # MCAP's log time: nanoseconds in an unsigned 64-bit field
# the largest virtual time (steps) whose log time fits at a sampling period of 1 s; a run with a
# longer period has a lower limit (RunLimits.vt_max)
VT_MAX = float(LOG_TIME_MAX_NS // 10 ** 9)

_NUM = {"type": "number", "minimum": -FLOAT_MAX, "maximum": FLOAT_MAX}
_VEC = {"type": "array", "items": _NUM}
_MAT = {"type": "array", "items": _VEC}


def _int(lo: int = 0, hi: int = INT64_MAX, description: str | None = None) -> dict:
    """An integer field within [lo, hi] (by default a count or step: 0 .. int64's largest)."""
    out: dict = {"type": "integer", "minimum": lo, "maximum": hi}
    if description:
        out["description"] = description
    return out


def _vt(description: str = "virtual send time (steps)") -> dict:
    return {"type": "number", "minimum": 0, "maximum": VT_MAX, "description": description}


_HOP = {
    "type": "object",
    "description": "Added by the shim when it forwards a message: what the link did to it.",
    "properties": {
        "delay_ms": {"type": "number", "minimum": 0, "maximum": FLOAT_MAX},
        "vt_delivered": _vt("virtual delivery time (steps)"),
        "late": {"type": "boolean", "description": "delay above the link's deadline"},
    },
    "required": ["delay_ms", "vt_delivered", "late"],
    "additionalProperties": False,
}
REASONS = ["initial", "threshold", "exhausted", "scheduled", "recovery", "periodic", "relative"]


def _obj(title: str, description: str, properties: dict, required: list[str]) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"type": {"const": title}, **properties},
        "required": ["type", *required],
        "additionalProperties": False,
    }


_MEAS_PROPS = {
    "seq": _int(description="per-link sequence number (uplink)"),
    "t": _int(description="virtual step of the measurement"),
    "vt": _vt(),
    "x": {**_VEC, "description": "measured state x(t), shape (n,)"},
    "reason": {"enum": REASONS, "description": "why the sensor sent (plant.plan_buffer)"},
    "resend": _int(description="how many losses this recovers"),
    "u_ahead": {**_MAT, "description": "shape (d, m): inputs the plant applies at t..t+d-1 from what it "
                                       "holds (network.compensate_steps = d; empty when d = 0 and at t = 0)"},
}
_PLAN_BODY = {
    "type": "object",
    "description": "controller.plan.Plan",
    "properties": {
        "t": _int(description="the step the plan starts at"),
        "inputs": {**_MAT, "minItems": 1, "description": "shape (L, m), L >= H: the whole prediction"},
        "nominal": {**_MAT, "description": "shape (L+1, n)"},
        "sample_after": _int(1, description="H: the next measurement is due at step t+H at the latest"),
        "kind": {"enum": ["event", "scheduled", "relative"]},
        "relative": {
            "type": "object",
            "description": "kind relative only (controller.plan.RelativeRule): the plant sends at plan step "
                           "i >= 1 when ||x - ref|| > sigma ||x|| in this norm",
            "properties": {"sigma": {"type": "number", "minimum": 0, "maximum": FLOAT_MAX}, "norm": {"enum": ["1", "2", "inf"]},
                           "ref": {**_VEC, "description": "x(t_k), shape (n,)"}},
            "required": ["sigma", "norm", "ref"],
            "additionalProperties": False,
        },
        "lam": {**_VEC, "description": "λ* (v,); with the design message's tables it fixes an event "
                                       "plan's threshold sets"},
        "cost": _NUM,
        "status": {"type": "string"},
        "iterations": _int(-INT64_MAX - 1),
        "note": {"type": "string"},
    },
    "required": ["t", "inputs", "nominal", "sample_after", "kind", "lam", "cost", "status",
                 "iterations", "note"],
    "additionalProperties": False,
}
_PLAN_PROPS = {
    "seq": _int(description="per-link sequence number (downlink)"),
    "answers": _int(description="uplink seq of the measurement"),
    "vt": _vt(),
    "plan": _PLAN_BODY,
}

_FACET_STEP = {
    "type": "object",
    "description": "one plan step i: x-block normals N_i A (r_i, n), supports S (v+1, r_i), and per "
                   "p >= 1 the p-block normals NpA[p-1] (r_pi, n) and supports Sp[p-1] (r_pi,)",
    "properties": {"NA": _MAT, "S": _MAT, "NpA": {"type": "array", "items": _MAT},
                   "Sp": {"type": "array", "items": _VEC}},
    "required": ["NA", "S", "NpA", "Sp"],
    "additionalProperties": False,
}
_TABLES = {
    "type": "object",
    "description": "controller.trigger_sets.TriggerTables: the trigger sets (2.17) of any λ*",
    "properties": {
        "route": {"enum": ["facets", "generators"]},
        "n": _int(1),
        "v": _int(),
        "N": _int(1),
        "facets": {"type": "array", "items": _FACET_STEP, "description": "route facets: N-1 steps"},
        "A": {**_MAT, "description": "route generators: A (n, n)"},
        "gens": {"type": "array", "items": _MAT,
                 "description": "route generators: per p, [Φ_p G_W, ..., Φ_p^(N-1) G_W] (n, (N-1) k_w)"},
        "k_w": _int(description="route generators: generators of W"),
    },
    "required": ["route", "n", "v", "N"],
    "additionalProperties": False,
}

SCHEMAS: dict[str, dict] = {
    "measurement": _obj(
        "measurement", "Plant -> controller: a sampled state, sent when the trigger fires.",
        _MEAS_PROPS, ["seq", "t", "vt", "x", "reason", "resend", "u_ahead"]),
    "measurement_rx": _obj(
        "measurement_rx", "A measurement as the shim delivered it to the controller.",
        {**_MEAS_PROPS, "hop": _HOP}, ["seq", "t", "vt", "x", "reason", "resend", "u_ahead", "hop"]),
    "plan": _obj(
        "plan", "Controller -> plant: the answer to one measurement.",
        _PLAN_PROPS, ["seq", "answers", "vt", "plan"]),
    "plan_rx": _obj(
        "plan_rx", "A plan as the shim delivered it to the plant.",
        {**_PLAN_PROPS, "hop": _HOP}, ["seq", "answers", "vt", "plan", "hop"]),
    "design": _obj(
        "design", "Controller -> plant, once at start-up (and recorded): the trigger tables from which "
        "the plant rebuilds every event plan's threshold sets out of its λ*; null for controllers "
        "without them.",
        {"node": {"type": "string"}, "vt": _vt(),
         "tables": {**_TABLES, "type": ["object", "null"]}},
        ["node", "vt", "tables"]),
    "drop": _obj(
        "drop", "The shim's loss model dropped a message (stands for the sender's timeout).",
        {
            "link": {"enum": ["uplink", "downlink"]},
            "seq": _int(),
            "answers": _int(description="uplink seq concerned"),
            "vt": _vt(),
            "model": {"type": "string", "description": "which loss model and state dropped it"},
        },
        ["link", "seq", "answers", "vt", "model"]),
    "telemetry": _obj(
        "telemetry", "Per-step plant telemetry for steps t0 <= t < t1 (a batch).",
        {
            "t0": _int(),
            "t1": _int(1),
            "x": {**_MAT, "description": "x(t), shape (t1-t0, n)"},
            "x_next": {**_VEC, "description": "x(t1), the state after the batch"},
            "u": {**_MAT, "description": "applied u(t), shape (t1-t0, m)"},
            "w": {**_MAT, "description": "disturbance w(t), shape (t1-t0, n)"},
            "trigger": {"type": "array", "items": {"enum": [*REASONS, None]}},
            "source": {"type": "array", "items": {"enum": ["plan", "fallback"]}},
            "plan_t": {"type": "array", "items": _int(-1),
                       "description": "step of the plan whose input was applied (-1: fallback)"},
            "meas_sent": _int(description="measurements sent so far"),
            "answers": _int(description="plans or drops received so far"),
        },
        ["t0", "t1", "x", "x_next", "u", "w", "trigger", "source", "plan_t", "meas_sent", "answers"]),
    "event": _obj(
        "event", "Something a node did that is not a routine step: fallback, late plan, recovery, "
        "rejected message.",
        {
            "node": {"type": "string"},
            "vt": _vt(),
            "kind": {"type": "string"},
            "detail": {"type": "object"},
        },
        ["node", "vt", "kind", "detail"]),
    "report": _obj(
        "report", "A node's final counters: its last message before it closes.",
        {"node": {"type": "string"}, "vt": _vt("the last virtual time the node saw"), "data": {"type": "object"}},
        ["node", "vt", "data"]),
    "diag": _obj(
        "diag", "Wall-clock diagnostics (solve times, latencies): not deterministic.",
        {"node": {"type": "string"}, "vt": _vt("virtual time of the diagnostic"), "data": {"type": "object"}},
        ["node", "vt", "data"]),
    "meta": _obj(
        "meta", "Run metadata: the scenario as resolved, seed, versions, commit.",
        {
            "run_id": {"type": "string"},
            "scenario": {"type": "object"},
            "seed": _int(),
            "steps": _int(),
            "network": {"type": "object"},
            "mode": {"enum": ["virtual", "realtime"]},
            "versions": {"type": "object"},
            "git_commit": {"type": ["string", "null"]},
        },
        ["run_id", "scenario", "seed", "steps", "network", "mode", "versions", "git_commit"]),
    "control": _obj(
        "control", "Launcher <-> nodes: ready, go, stop, exit.",
        {"node": {"type": "string"}, "data": {"type": "object"}},
        ["node", "data"]),
}

def _compile(schema: dict, where: str = "") -> Callable[[Any, str], None]:
    """A fast checker for the subset of JSON Schema used in :data:`SCHEMAS`.

    ``jsonschema`` takes about 1.3 ms for one plan message, more than a Zenoh round trip, and
    every plan is checked on the critical path of a transmission; this interpreter of the same
    declarations takes a small fraction of that. ``tests/test_messages.py`` checks that it
    accepts and refuses what ``jsonschema`` does.
    """
    checks: list[Callable[[Any, str], None]] = []
    if "const" in schema:
        c = schema["const"]
        def _const(v: Any, path: str) -> None:
            if v != c:
                raise MessageError(f"field {path or '(message)'}: expected {c!r}, got {v!r}")
        checks.append(_const)
    if "enum" in schema:
        options = list(schema["enum"])
        def _enum(v: Any, path: str) -> None:
            if not any(v == o and type(v) is type(o) for o in options):
                raise MessageError(f"field {path}: {v!r} is not one of {options}")
        checks.append(_enum)
    t = schema.get("type")
    is_object = t == "object" and ("properties" in schema or "required" in schema)
    if t is not None and not is_object:  # an object's type is checked with its properties
        types = (t,) if isinstance(t, str) else tuple(t)
        def _type(v: Any, path: str) -> None:
            for ty in types:
                if _is_type(v, ty):
                    return
            raise MessageError(f"field {path or '(message)'}: expected {' or '.join(types)}, got {type(v).__name__}")
        checks.append(_type)
    if "minimum" in schema:
        lo = schema["minimum"]
        def _min(v: Any, path: str) -> None:
            if _is_type(v, "number") and v < lo:
                raise MessageError(f"field {path}: {v!r} is less than the minimum {lo}")
        checks.append(_min)
    if "maximum" in schema:
        hi = schema["maximum"]
        def _max(v: Any, path: str) -> None:
            if _is_type(v, "number") and v > hi:
                raise MessageError(f"field {path}: {v!r} is more than the maximum {hi}")
        checks.append(_max)
    depth = _numeric_depth(schema)
    if depth:
        # vectors and matrices of numbers are most of a plan: one tight loop, no closure per entry
        min_items = schema.get("minItems", 0)
        def _tensor(v: Any, path: str) -> None:
            if isinstance(v, list) and len(v) < min_items:
                raise MessageError(f"field {path}: expected at least {min_items} entries")
            _check_tensor(v, depth, path)
        return _tensor
    if "items" in schema:
        item = _compile(schema["items"])
        min_items = schema.get("minItems", 0)
        def _items(v: Any, path: str) -> None:
            if isinstance(v, list):
                if len(v) < min_items:
                    raise MessageError(f"field {path}: expected at least {min_items} entries")
                for i, e in enumerate(v):
                    item(e, f"{path}.{i}" if path else str(i))
        checks.append(_items)
    if "properties" in schema or "required" in schema:
        props = {k: _compile(v) for k, v in schema.get("properties", {}).items()}
        required = list(schema.get("required", ()))
        closed = schema.get("additionalProperties", True) is False
        required_set = frozenset(required)
        # set operations on the keys first (in C); the per-field loop then needs no lookups
        def _props(v: Any, path: str) -> None:
            if not isinstance(v, dict):
                if is_object:
                    raise MessageError(f"field {path or '(message)'}: expected object, got {type(v).__name__}")
                return
            keys = v.keys()
            if not required_set <= keys:
                k = next(k for k in required if k not in v)
                raise MessageError(f"field {path or '(message)'}: {k!r} is a required property")
            if closed and not keys <= props.keys():
                k = next(k for k in v if k not in props)
                raise MessageError(f"field {path or '(message)'}: unexpected property {k!r}")
            prefix = path + "." if path else ""
            for k, e in v.items():
                check = props.get(k)
                if check is not None:
                    check(e, prefix + k)
        checks.append(_props)

    if len(checks) == 1:
        return checks[0]

    def run(v: Any, path: str = "") -> None:
        for c in checks:
            c(v, path)
    return run


def _any_finite(schema: dict) -> bool:
    """Whether ``schema`` is a number field whose range is every finite float (:data:`_NUM`)."""
    return (schema.get("type") == "number" and set(schema) <= {"type", "description", "minimum", "maximum"}
            and schema.get("minimum", -FLOAT_MAX) == -FLOAT_MAX and schema.get("maximum", FLOAT_MAX) == FLOAT_MAX)


def _numeric_depth(schema: dict) -> int:
    """d > 0 if ``schema`` is exactly a d-deep nested array of numbers of any finite value, else 0."""
    if set(schema) - {"type", "items", "description", "minItems"} or schema.get("type") != "array":
        return 0
    item = schema.get("items", {})
    if _any_finite(item):
        return 1
    d = _numeric_depth(item) if "minItems" not in item else 0
    return d + 1 if d else 0


_NUMBER_TYPES = frozenset({float, int})
_LIST_TYPE = frozenset({list})


def _tensor_ok(v: Any, depth: int) -> bool:
    if type(v) is not list:
        return False
    # map() and chain() keep the per-entry work in C: a plan holds hundreds of numbers
    while depth > 1:
        if not v:
            return True
        if not _LIST_TYPE.issuperset(map(type, v)):
            return False
        v = list(chain.from_iterable(v))
        depth -= 1
    return _NUMBER_TYPES.issuperset(map(type, v)) and all(map(math.isfinite, v))


def _check_tensor(v: Any, depth: int, path: str) -> None:
    if _tensor_ok(v, depth):
        return
    if type(v) is not list:
        raise MessageError(f"field {path}: expected array, got {type(v).__name__}")
    if depth == 1:
        for i, e in enumerate(v):
            te = type(e)
            if not ((te is float and math.isfinite(e)) or te is int):
                raise MessageError(f"field {path}.{i}: expected a finite number, got {e!r}")
        return
    for i, e in enumerate(v):
        _check_tensor(e, depth - 1, f"{path}.{i}")


def _is_type(v: Any, ty: str) -> bool:
    if ty == "number":
        return (type(v) is float and math.isfinite(v)) or type(v) is int
    if ty == "integer":
        return type(v) is int or (type(v) is float and v.is_integer())
    if ty == "string":
        return isinstance(v, str)
    if ty == "boolean":
        return type(v) is bool
    if ty == "null":
        return v is None
    if ty == "array":
        return isinstance(v, list)
    if ty == "object":
        return isinstance(v, dict)
    raise ValueError(f"schema type {ty!r} is not supported by the fast checker")


_CHECKERS = {name: _compile(s) for name, s in SCHEMAS.items()}

# -- the same checks as straight-line code: whether a message passes, at a node's receive rate --
_GEN_KEYWORDS = frozenset({"$schema", "title", "description", "type", "properties", "required",
                           "additionalProperties", "const", "enum", "minimum", "maximum", "items",
                           "minItems"})
_GEN_TYPES = {
    "number": "((type({v}) is float and _isfinite({v})) or type({v}) is int)",
    "integer": "(type({v}) is int or (type({v}) is float and {v}.is_integer()))",
    "string": "isinstance({v}, str)", "boolean": "(type({v}) is bool)", "null": "({v} is None)",
    "array": "isinstance({v}, list)", "object": "isinstance({v}, dict)",
}


def _generate(schema: dict, name: str) -> Callable[[Any], bool] | None:
    """Whether a message satisfies ``schema``, as one generated Python function (None: not supported).

    The interpreter of :func:`_compile` calls a closure per field and builds each field's path
    for its error message; at a node's receive rate that is most of a message's check. This is
    the same decision written out as straight-line code for the schema at hand (a field's
    checks inline, vectors and matrices through :func:`_tensor_ok`), without the path: it only
    says pass or fail, and :func:`validate` asks the interpreter which field failed.
    ``tests/test_messages.py`` checks that both decide alike on messages mutated at random.
    """
    env: dict[str, Any] = {"_isfinite": math.isfinite, "_tensor_ok": _tensor_ok}
    lines: list[str] = [f"def {name}(v0):"]
    names = iter(range(1, 1 << 20))

    def const(value: Any) -> str:
        key = f"_c{len(env)}"
        env[key] = value
        return key

    def emit(sc: dict, v: str, ind: str) -> bool:
        if set(sc) - _GEN_KEYWORDS or sc.get("additionalProperties") not in (None, False):
            return False  # a keyword the generator does not write: the interpreter alone checks
        out = lines.append
        if "const" in sc:
            out(f"{ind}if {v} != {const(sc['const'])}: return False")
        if "enum" in sc:
            options = list(sc["enum"])
            strs = frozenset(o for o in options if type(o) is str)
            if len(strs) + options.count(None) != len(options):
                return False
            none = f"{v} is None or " if None in options else ""
            out(f"{ind}if not ({none}(type({v}) is str and {v} in {const(strs)})): return False")
        t = sc.get("type")
        is_object = t == "object" and ("properties" in sc or "required" in sc)
        depth = _numeric_depth(sc)
        if depth:
            min_items = sc.get("minItems", 0)
            out(f"{ind}if not _tensor_ok({v}, {depth}): return False")
            if min_items:
                out(f"{ind}if len({v}) < {min_items}: return False")
            return True
        if t is not None and not is_object:
            types = (t,) if isinstance(t, str) else tuple(t)
            if set(types) - set(_GEN_TYPES):
                return False
            out(f"{ind}if not ({' or '.join(_GEN_TYPES[ty].format(v=v) for ty in types)}): return False")
        if "minimum" in sc:
            out(f"{ind}if {_GEN_TYPES['number'].format(v=v)} and {v} < {const(sc['minimum'])}: return False")
        if "maximum" in sc:
            out(f"{ind}if {_GEN_TYPES['number'].format(v=v)} and {v} > {const(sc['maximum'])}: return False")
        if "items" in sc:
            e = f"v{next(names)}"
            out(f"{ind}if isinstance({v}, list):")
            if sc.get("minItems", 0):
                out(f"{ind}    if len({v}) < {sc['minItems']}: return False")
            out(f"{ind}    for {e} in {v}:")
            out(f"{ind}        pass")
            if not emit(sc["items"], e, ind + "        "):
                return False
        if "properties" in sc or "required" in sc:
            props = sc.get("properties", {})
            out(f"{ind}if isinstance({v}, dict):")
            out(f"{ind}    keys = {v}.keys()")
            out(f"{ind}    if not {const(frozenset(sc.get('required', ())))} <= keys: return False")
            if sc.get("additionalProperties", True) is False:
                out(f"{ind}    if not keys <= {const(frozenset(props))}: return False")
            for k, sub in props.items():
                e = f"v{next(names)}"
                out(f"{ind}    if {k!r} in {v}:")
                out(f"{ind}        {e} = {v}[{k!r}]")
                if not emit(sub, e, ind + "        "):
                    return False
            if is_object:
                out(f"{ind}else:")
                out(f"{ind}    return False")
        return True

    if not emit(schema, "v0", "    "):
        return None
    lines.append("    return True")
    exec(compile("\n".join(lines), f"<schema {name}>", "exec"), env)  # noqa: S102 -- our own schemas
    return env[name]


_PASSES = {name: fn for name, s in SCHEMAS.items() if (fn := _generate(s, f"passes_{name}")) is not None}


def schema_layout(schema: Any) -> Any:
    """A schema without its ranges and prose (``minimum``, ``maximum``, ``description``): its layout.

    The ranges (issue 28 gave every number one) narrow what a node may send to what correct
    nodes always sent: a recording of the same format whose embedded schemas predate them holds
    the same messages (:func:`recordings.verify._check_schemas` compares layouts).
    """
    if isinstance(schema, dict):
        return {k: schema_layout(v) for k, v in schema.items() if k not in ("minimum", "maximum", "description")}
    if isinstance(schema, list):
        return [schema_layout(v) for v in schema]
    return schema


_LAYOUT_PASSES = {name: fn for name, s in SCHEMAS.items()
                  if (fn := _generate(schema_layout(s), f"layout_{name}")) is not None}


def range_violation(kind: str, msg: Any) -> str | None:
    """Why ``msg``, in the layout of a ``kind`` message, has a value beyond its schema's range; else None.

    None too for a message that passes, or that is not in the layout at all (a field of
    another type, one missing): the readers of recordings judge those themselves, message by
    message. A value beyond its range (a seq of 2^64 - 1, a vt of -1 or 1e300) is what they
    cannot hold (issue 28).
    """
    passes, layout = _PASSES.get(kind), _LAYOUT_PASSES.get(kind)
    if passes is None or layout is None or passes(msg) or not layout(msg):
        return None
    try:
        _CHECKERS[kind](msg, "")
    except MessageError as exc:
        return f"{kind} message, {exc}"
    return None


@functools.cache
def _validator(kind: str):
    """``jsonschema``'s validator of a schema, built on first use (jsonschema and its
    dependencies take longer to import than a node or a reader of recordings needs)."""
    import jsonschema

    return jsonschema.Draft202012Validator(SCHEMAS[kind])


def validate_strict(kind: str, msg: dict) -> None:
    """Validate with ``jsonschema`` itself (slow; for tests and offline checks)."""
    import jsonschema

    error = jsonschema.exceptions.best_match(_validator(kind).iter_errors(msg))
    if error is not None:
        where = ".".join(str(p) for p in error.absolute_path) or "(message)"
        raise MessageError(f"{kind} message, field {where}: {error.message}")


def encode(msg: dict) -> bytes:
    """A message as compact JSON bytes (NaN refused: a sender bug should fail loudly).

    orjson writes a plan in a tenth of the time of :mod:`json` (both write the shortest
    representation that reads back to the same float, so values round-trip exactly), but it
    writes NaN and infinities as ``null``: a ``null`` in the output is checked for that.
    """
    try:
        out = orjson.dumps(msg)
    except TypeError as exc:
        raise MessageError(f"cannot encode {msg.get('type', '?')} message: {exc}") from None
    if b"null" in out and _has_nonfinite(msg):
        raise MessageError(f"cannot encode {msg.get('type', '?')} message: NaN or infinity in it")
    return out


def _has_nonfinite(v: Any) -> bool:
    if type(v) is float:
        return not math.isfinite(v)
    if isinstance(v, dict):
        return any(_has_nonfinite(e) for e in v.values())
    if isinstance(v, (list, tuple)):
        return any(_has_nonfinite(e) for e in v)
    return False


def check_size(payload: bytes, limit: int | None = None) -> None:
    """:class:`MessageError` when ``payload`` is longer than ``limit`` (default :data:`MAX_MESSAGE_BYTES`)."""
    limit = MAX_MESSAGE_BYTES if limit is None else limit
    if len(payload) > limit:
        raise MessageError(f"message of {len(payload)} bytes exceeds the limit of {limit} bytes "
                           "(NCS_MAX_MESSAGE_BYTES)")


def parse(payload: bytes) -> dict:
    """JSON bytes to a dict, refusing NaN/Infinity; :class:`MessageError` when malformed.

    The length is checked first (:func:`check_size`): an oversized payload is never parsed.
    """
    check_size(payload)
    try:
        obj = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise MessageError(f"not JSON (NaN and Infinity are not JSON either): {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(f"expected a JSON object, got {type(obj).__name__}")
    return obj


@dataclass(frozen=True)
class RunLimits:
    """What one run's receivers know beyond the schemas: the largest step and virtual time.

    Parameters
    ----------
    t_max : int
        The largest step a message may name (``t``, a plan's ``t``, telemetry's ``t0``/``t1``,
        ``plan_t``): the run's steps plus the delay-aware loop's lead (a plan starts d steps
        after its measurement).
    vt_max : float
        The largest virtual time (``vt``, ``hop.vt_delivered``): the one whose MCAP log time
        (``vt * sampling period`` in ns) still fits in 64 bits.
    """

    t_max: int
    vt_max: float


def run_limits(steps: int, sampling_period_s: float, lead: int = 0) -> RunLimits:
    """The :class:`RunLimits` of a run of ``steps`` steps at ``sampling_period_s`` (lead: d)."""
    vt_max = min(VT_MAX, float(LOG_TIME_MAX_NS // 10 ** 9) / float(sampling_period_s)) if sampling_period_s > 0 else VT_MAX
    return RunLimits(t_max=int(steps) + max(int(lead), 0), vt_max=vt_max)


def _check_limits(kind: str, msg: dict, limits: RunLimits) -> None:
    """:class:`MessageError` when a validated message names a step or a time beyond the run's."""
    vt_max, t_max = limits.vt_max, limits.t_max
    vt = msg.get("vt")
    if vt is not None and vt > vt_max:
        raise MessageError(f"{kind} message, field vt: {vt!r} is beyond the run's last loggable time {vt_max:g}")
    hop = msg.get("hop")
    if isinstance(hop, dict) and hop["vt_delivered"] > vt_max:
        raise MessageError(f"{kind} message, field hop.vt_delivered: {hop['vt_delivered']!r} is beyond the run's "
                           f"last loggable time {vt_max:g}")
    steps = [("t", msg.get("t")), ("t0", msg.get("t0")), ("t1", msg.get("t1"))]
    if isinstance(msg.get("plan"), dict):
        steps.append(("plan.t", msg["plan"]["t"]))
    if kind == "telemetry" and msg["plan_t"]:
        steps.append(("plan_t", max(msg["plan_t"])))
    for name, t in steps:
        if t is not None and t > t_max:
            raise MessageError(f"{kind} message, field {name}: {t!r} is beyond the run's last step {t_max}")


def validate(kind: str, msg: dict, n: int | None = None, m: int | None = None,
             limits: RunLimits | None = None) -> dict:
    """``msg`` itself if it satisfies the schema of ``kind`` (and dimensions n, m if given).

    The dimensions are checked for measurements (x: n, u_ahead rows: m), plans (inputs rows:
    m, nominal: L+1 rows of n) and telemetry (t1 > t0, every per-step array t1 - t0 long, x
    and w rows n, x_next n, u rows m). Numbers are finite everywhere (JSON has no NaN), and
    within their schema's range; with ``limits``, steps and virtual times within the run's.

    Raises
    ------
    MessageError
        Naming the first failing field, e.g. ``plan.inputs[0]: expected 1 entries, got 2``.
    """
    passes = _PASSES.get(kind)
    if passes is None or not passes(msg):
        check = _CHECKERS.get(kind)
        if check is None:
            raise MessageError(f"unknown message type {kind!r} (known: {', '.join(SCHEMAS)})")
        try:
            check(msg, "")  # which field fails (the generated check says only that one does)
        except MessageError as exc:
            raise MessageError(f"{kind} message, {exc}") from None
        if passes is not None:  # never seen: the two are tested to agree
            raise MessageError(f"{kind} message: fails its schema")
    if kind.startswith("measurement") and n is not None:
        _check_len(msg["x"], n, "x")
        if m is not None:
            _check_rows(msg["u_ahead"], m, "u_ahead")
    if kind.startswith("plan") and n is not None and m is not None:
        _check_plan_dims(msg["plan"], n, m)
    if kind == "telemetry":
        _check_telemetry_dims(msg, n, m)
    if limits is not None:
        _check_limits(kind, msg, limits)
    return msg


def decode(kind: str, payload: bytes, n: int | None = None, m: int | None = None,
           limits: RunLimits | None = None) -> dict:
    """Parse and validate one received message of type ``kind``.

    Every receiver validates what it receives from every role, the shim's copies included:
    the shim is a node like the others, and a buggy one must not crash the plant or the
    controller (issue 28).
    """
    msg = parse(payload)
    if msg.get("type") != kind:
        raise MessageError(f"expected a {kind} message, got type {msg.get('type')!r}")
    return validate(kind, msg, n, m, limits)


def _check_len(v: list, size: int, where: str) -> None:
    if len(v) != size:
        raise MessageError(f"field {where}: expected {size} entries, got {len(v)}")


def _check_rows(rows: list, size: int, where: str) -> None:
    if set(map(len, rows)) <= {size}:
        return
    for i, row in enumerate(rows):
        _check_len(row, size, f"{where}[{i}]")


def _check_telemetry_dims(msg: dict, n: int | None, m: int | None) -> None:
    T = int(msg["t1"]) - int(msg["t0"])
    if T < 1:
        raise MessageError(f"telemetry message, field t1: {msg['t1']} is not above t0 = {msg['t0']}")
    for f in ("x", "u", "w", "trigger", "source", "plan_t"):
        _check_len(msg[f], T, f"{f} (t1 - t0 rows)")
    if n is not None:
        _check_rows(msg["x"], n, "x")
        _check_rows(msg["w"], n, "w")
        _check_len(msg["x_next"], n, "x_next")
    if m is not None:
        _check_rows(msg["u"], m, "u")


def _check_plan_dims(p: dict, n: int, m: int) -> None:
    L, H = len(p["inputs"]), p["sample_after"]
    if H > L:
        raise MessageError(f"field plan.sample_after: {H} exceeds the {L} inputs of the plan")
    _check_rows(p["inputs"], m, "plan.inputs")
    _check_len(p["nominal"], L + 1, "plan.nominal (L+1 rows)")
    _check_rows(p["nominal"], n, "plan.nominal")


# -- Plan <-> wire ---------------------------------------------------------------------------
def plan_to_wire(plan: Plan) -> dict:
    """The ``plan`` body of a plan message (exact floats; an event plan's sets travel as ``lam``)."""
    return {
        "t": int(plan.t),
        "inputs": np.asarray(plan.inputs, dtype=float).tolist(),
        "nominal": np.asarray(plan.nominal, dtype=float).tolist(),
        "sample_after": int(plan.horizon),
        "kind": plan.kind,
        "lam": np.asarray(plan.lam, dtype=float).reshape(-1).tolist(),
        "cost": float(plan.cost),
        "status": str(plan.status),
        "iterations": int(plan.iterations),
        "note": str(plan.note),
        **({} if plan.relative is None else {"relative": {
            "sigma": float(plan.relative.sigma), "norm": plan.relative.norm,
            "ref": np.asarray(plan.relative.ref, dtype=float).tolist()}}),
    }


def plan_from_wire(body: dict, n: int, m: int, tables: TriggerTables | None = None) -> Plan:
    """A :class:`Plan` from a validated ``plan`` body; shapes (L, m), (L+1, n).

    Parameters
    ----------
    body : dict
    n, m : int
    tables : TriggerTables, optional
        The trigger tables of the ``design`` message: an event plan needs them.

    Returns
    -------
    Plan

    Raises
    ------
    MessageError
        For an event plan without tables, or one that does not fit them.
    """
    L = len(body["inputs"])
    if body["kind"] == "event" and tables is None:
        raise MessageError("an event plan arrived but no design message (trigger tables) did: the plant "
                           "cannot rebuild its threshold sets")
    try:
        return Plan(
            t=int(body["t"]),
            inputs=np.array(body["inputs"], dtype=float).reshape(L, m),
            nominal=np.array(body["nominal"], dtype=float).reshape(L + 1, n),
            sample_after=int(body["sample_after"]),
            kind=body["kind"],
            trigger=tables if body["kind"] == "event" else None,
            lam=np.array(body["lam"], dtype=float),
            cost=float(body["cost"]),
            status=body["status"],
            iterations=int(body["iterations"]),
            note=body["note"],
            relative=None if "relative" not in body else RelativeRule(
                sigma=float(body["relative"]["sigma"]), norm=body["relative"]["norm"],
                ref=np.array(body["relative"]["ref"], dtype=float).reshape(n)),
        )
    except ValueError as exc:
        raise MessageError(f"plan message: {exc}") from None


def design_message(node: str, tables: TriggerTables | None, vt: float = 0.0) -> dict:
    """The ``design`` message: the trigger tables (None: a controller without them), sent once."""
    return {"type": "design", "node": node, "vt": float(vt),
            "tables": None if tables is None else tables_to_dict(tables)}


def tables_from_design(msg: dict, n: int | None = None) -> TriggerTables | None:
    """The trigger tables of a validated ``design`` message, or None; :class:`MessageError` when
    they do not fit together or do not have ``n`` states."""
    if msg.get("tables") is None:
        return None
    try:
        tables = tables_from_dict(msg["tables"])
    except (ValueError, KeyError, TypeError) as exc:
        raise MessageError(f"design message, field tables: {exc}") from None
    if n is not None and tables.n != n:
        raise MessageError(f"design message, field tables.n: expected {n}, got {tables.n}")
    return tables


def measurement(seq: int, t: int, vt: float, x: np.ndarray, reason: str, resend: int = 0,
                u_ahead: np.ndarray | list = ()) -> dict:
    """A measurement message (``x`` shape (n,), ``u_ahead`` shape (d, m), empty when d = 0)."""
    return {"type": "measurement", "seq": int(seq), "t": int(t), "vt": float(vt),
            "x": np.asarray(x, dtype=float).tolist(), "reason": reason, "resend": int(resend),
            "u_ahead": [np.asarray(u, dtype=float).reshape(-1).tolist() for u in u_ahead]}


def plan_message(seq: int, answers: int, vt: float, plan: Plan) -> dict:
    """A plan message answering uplink ``answers``."""
    return {"type": "plan", "seq": int(seq), "answers": int(answers), "vt": float(vt),
            "plan": plan_to_wire(plan)}


def forwarded(msg: dict, delay_ms: float, vt_delivered: float, late: bool) -> dict:
    """The shim's copy of ``msg`` for the receiving side (type ``<type>_rx`` with ``hop``)."""
    out = dict(msg)
    out["type"] = f"{msg['type']}_rx"
    out["hop"] = {"delay_ms": float(delay_ms), "vt_delivered": float(vt_delivered), "late": bool(late)}
    return out


def event(node: str, vt: float, kind: str, **detail: Any) -> dict:
    """An ``event`` message: what ``node`` did (``kind``, with ``detail``) at virtual time ``vt``."""
    return {"type": "event", "node": node, "vt": float(vt), "kind": kind, "detail": detail}


def report(node: str, vt: float, data: dict) -> dict:
    """A ``report`` message: ``node``'s final counters ``data``, its last message before it closes."""
    return {"type": "report", "node": node, "vt": float(vt), "data": data}


def diag(node: str, vt: float, data: dict) -> dict:
    """A ``diag`` message: ``node``'s wall-clock diagnostics ``data`` (not deterministic)."""
    return {"type": "diag", "node": node, "vt": float(vt), "data": data}


def control(node: str, **data: Any) -> dict:
    """A ``control`` message between the launcher and ``node`` (``data``: verb and its arguments)."""
    return {"type": "control", "node": node, "data": data}


def forwarded_bytes(payload: bytes, msg: dict, delay_ms: float, vt_delivered: float, late: bool) -> bytes:
    """``encode(forwarded(msg, ...))`` without re-encoding the body (the shim's hot path).

    :func:`encode` writes ``type`` first, so the forwarded copy is the sender's bytes with the
    type renamed and ``hop`` appended; anything not in that shape is re-encoded instead.
    """
    prefix = b'{"type":"' + msg["type"].encode() + b'",'
    if payload.startswith(prefix) and payload.endswith(b"}"):
        hop = {"delay_ms": float(delay_ms), "vt_delivered": float(vt_delivered), "late": bool(late)}
        return (b'{"type":"' + msg["type"].encode() + b'_rx",' + payload[len(prefix):-1]
                + b',"hop":' + orjson.dumps(hop) + b"}")
    return encode(forwarded(msg, delay_ms, vt_delivered, late))


_HOP_CHECK = _compile(_HOP)


def is_forwarded_copy(rx_payload: bytes, msg: dict, tx_payload: bytes | None) -> bool:
    """Whether ``rx_payload`` (parsed: ``msg``) is exactly the shim's copy of ``tx_payload`` with a valid hop.

    The shim forwards a message as its sender's bytes with the type renamed and ``hop``
    appended (:func:`forwarded_bytes`); a reader that has validated ``tx_payload`` can accept
    such a copy after checking only the hop (the recorder does: a plan's full check costs
    tens of microseconds). Anything else -- another body, a hop that is not in the shim's
    form, extra fields -- is False, and must be validated in full.
    """
    hop = msg.get("hop")
    if tx_payload is None or not isinstance(hop, dict):
        return False
    kind = msg.get("type", "")
    prefix = b'{"type":"' + kind[:-3].encode() + b'",'
    if not (kind.endswith("_rx") and tx_payload.startswith(prefix) and tx_payload.endswith(b"}")):
        return False
    try:
        _HOP_CHECK(hop, "hop")
    except MessageError:
        return False
    expected = (b'{"type":"' + kind.encode() + b'",' + tx_payload[len(prefix):-1] + b',"hop":'
                + orjson.dumps(hop) + b"}")
    return rx_payload == expected

