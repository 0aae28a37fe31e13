"""A scenario's settings: the ``[network]`` table and the ``[options]`` of each controller family.

Each table is parsed once, when the scenario is built (:class:`controller.scenario.Scenario`
parses both in ``__post_init__``, so a scenario changed with ``replace`` is parsed again), into
frozen dataclasses with one docstring per field. Every default of these tables is written
here and only here; precedence is: explicit CLI flag (merged over the table by ``ncs run``) >
scenario file > the defaults below. A bad value or an unknown key raises
:class:`~controller.errors.ScenarioError` with one line naming the field.

The scenario keeps the raw tables as well (``Scenario.network``, ``Scenario.options``): they
are what a recording's metadata holds, byte for byte.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Union

import numpy as np

from controller.errors import ScenarioError

# -- shared parsing of one value ------------------------------------------------------------


def _number(value: Any, where: str, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, what: str = "") -> float:
    """A finite real in [lo, hi] (or (lo, hi] with ``lo_open``); booleans are refused."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if ok and math.isfinite(v) and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or v <= hi):
        return v
    if not what:
        if lo is not None and hi is not None:
            what = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        elif lo is not None:
            what = f"a finite number {'>' if lo_open else '>='} {lo:g}"
        else:
            what = "a finite number"
    raise ScenarioError(f"field '{where}': must be {what}, got {value!r}")


def _choice(value: Any, where: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ScenarioError(f"field '{where}': one of {', '.join(choices)}, got {value!r}")
    return value


def _reject_unknown(table: Mapping[str, Any], known: tuple[str, ...], family: str) -> None:
    unknown = [k for k in table if k not in known]
    if unknown:
        raise ScenarioError(f"field 'options.{sorted(unknown)[0]}': unknown option for controller '{family}' "
                            f"(known: {', '.join(known)})")


# -- [network] ------------------------------------------------------------------------------
FALLBACKS = ("hold", "zero")
DEFAULT_FALLBACK = "hold"
LOSS_MODELS = ("none", "bernoulli", "gilbert-elliott")
LINK_NAMES = ("uplink", "downlink")
LINK_KEYS = ("delay_ms", "jitter_ms", "delays_ms", "deadline_ms", "loss", "loss_model", "p_gb", "p_bg",
             "loss_good", "loss_bad", "burst_len")
NODE_KEYS = ("fallback", "resend_timeout_ms", "compensate_steps", "trace")
COMPENSATE_KEY = "compensate_steps"
TRACE_KEY = "trace"


def parse_compensate_steps(value: Any) -> int:
    """``network.compensate_steps``: an integer >= 0.

    Parameters
    ----------
    value : Any
        The table's value.

    Returns
    -------
    int

    Raises
    ------
    ScenarioError
        For anything but an integer >= 0 (booleans and floats are refused: a step count of
        1.5 has no meaning).
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ScenarioError(f"network.{COMPENSATE_KEY}: an integer >= 0 (steps of delay to compensate), "
                            f"got {value!r}")
    return int(value)


@dataclass(frozen=True)
class LinkSettings:
    """The delay and loss of one link, as resolved from the flat keys and the link's sub-table."""

    delay_ms: float = 0.0
    """Constant part of the delay (ms, >= 0)."""
    jitter_ms: float = 0.0
    """Width of a uniform one-sided jitter added to the delay (ms, >= 0)."""
    delays_ms: tuple[float, ...] = ()
    """Per-message delays (ms) by sequence number; later messages get ``delay_ms``."""
    deadline_ms: float = 0.0
    """A delivered message whose delay exceeds this is counted late (0: any delay is late)."""
    loss: float = 0.0
    """Bernoulli loss probability, or the mean loss rate of the Gilbert model."""
    loss_model: str = "none"
    """``none``, ``bernoulli`` or ``gilbert-elliott`` (default: bernoulli when ``loss > 0``)."""
    p_gb: float = 0.0
    """Gilbert–Elliott: probability good -> bad between two messages (derived from ``loss`` if absent)."""
    p_bg: float = 1.0
    """Gilbert–Elliott: probability bad -> good (``1 / burst_len`` when derived from ``loss``)."""
    loss_good: float = 0.0
    """Gilbert–Elliott: loss probability in the good state."""
    loss_bad: float = 1.0
    """Gilbert–Elliott: loss probability in the bad state."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any], where: Mapping[str, str]) -> LinkSettings:
        """One link's settings from its merged keys.

        Parameters
        ----------
        cfg : mapping
            The flat keys of ``[network]`` updated by the link's sub-table.
        where : mapping
            The field name to report for each key (``network.delay_ms`` or
            ``network.uplink.delay_ms``).

        Returns
        -------
        LinkSettings

        Raises
        ------
        ScenarioError
            For a bad value; the message names the field.
        """
        def num(key: str, default: float, **kw: Any) -> float:
            return _number(cfg[key], where[key], **kw) if key in cfg else default

        delay_ms = num("delay_ms", 0.0, lo=0.0)
        jitter_ms = num("jitter_ms", 0.0, lo=0.0)
        deadline_ms = num("deadline_ms", 0.0, lo=0.0)
        raw = cfg.get("delays_ms", ())
        if not isinstance(raw, (list, tuple)):
            raise ScenarioError(f"field '{where.get('delays_ms')}': must be a list of delays in ms, got {raw!r}")
        delays = tuple(_number(v, f"{where['delays_ms']}[{i}]", lo=0.0) for i, v in enumerate(raw))
        p = num("loss", 0.0, lo=0.0, hi=1.0)
        kind = _choice(cfg["loss_model"], where["loss_model"], LOSS_MODELS) if "loss_model" in cfg else (
            "bernoulli" if p > 0 else "none")
        p_gb = num("p_gb", 0.0, lo=0.0, hi=1.0)
        p_bg = num("p_bg", 1.0, lo=0.0, hi=1.0)
        if kind == "gilbert-elliott" and "p_gb" not in cfg:
            if not 0.0 < p < 1.0:
                raise ScenarioError("network: gilbert-elliott needs its mean loss rate 'loss' in (0, 1) "
                                    "or its transition probabilities 'p_gb' and 'p_bg'")
            burst = num("burst_len", 4.0, lo=1.0, what="a mean burst length >= 1 message")
            # the Gilbert model with stationary loss rate p_gb / (p_gb + p_bg) = p
            p_bg = 1.0 / burst
            p_gb = p * p_bg / (1.0 - p)
        return cls(delay_ms=delay_ms, jitter_ms=jitter_ms, delays_ms=delays, deadline_ms=deadline_ms, loss=p,
                   loss_model=kind, p_gb=p_gb, p_bg=p_bg, loss_good=num("loss_good", 0.0, lo=0.0, hi=1.0),
                   loss_bad=num("loss_bad", 1.0, lo=0.0, hi=1.0))

# -- network.trace: per-message delays and losses replayed from a file (docs/traces.md) -------
TRACE_INDEXES = ("seq", "t_s")
TRACE_COLUMNS = ("link", "delay_ms", "lost")
_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")
# the statistical link keys a trace replaces (a traced link may keep its deadline_ms)
_TRACED_KEYS = ("delay_ms", "jitter_ms", "delays_ms", "loss", "loss_model", "p_gb", "p_bg", "loss_good",
                "loss_bad", "burst_len")


@dataclass(frozen=True)
class LinkTrace:
    """One link's rows of a network trace: for each message, its delay and whether it is lost.

    Parameters
    ----------
    by : str
        ``"seq"``: row ``k`` is the fate of the link's message with sequence number ``k``;
        ``"t_s"``: a row holds for the messages sent from its time ``keys[k]`` (seconds of
        virtual time) until the next row's.
    keys : tuple of float
        ``0, 1, ..., K-1`` (by seq) or the rows' times, strictly increasing (by time).
    delays_ms : tuple of float
        Delay of each row's messages, ms >= 0 (a lost row's is not used).
    lost : tuple of bool
    source : str
        The file it was read from (for messages and reports).

    Notes
    -----
    Past its end a trace repeats from its first row: by seq, message ``k`` takes row
    ``k mod K``; by time, the trace lasts from its first time to its last plus the mean
    spacing of its rows, and repeats with that period. A replayed run usually sends another
    number of messages than the run a trace was taken from (another controller, another
    trigger rule), and repeating keeps the trace's delays and losses in their measured
    proportions, as trace-driven emulators (Mahimahi's packet traces) do; holding the last
    row would turn a measured network into a constant one, and an error would stop a sweep
    for a run that merely sends more.
    """

    by: str
    keys: tuple[float, ...]
    delays_ms: tuple[float, ...]
    lost: tuple[bool, ...]
    source: str = field(default="", compare=False)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def period_s(self) -> float:
        """By time: the length after which the trace repeats (``inf`` for a single row)."""
        if len(self.keys) < 2:
            return math.inf
        span = self.keys[-1] - self.keys[0]
        return span + span / (len(self.keys) - 1)

    def row(self, seq: int, t_s: float | None = None) -> int:
        """The index of the row that holds for message ``seq`` sent at ``t_s`` seconds.

        Parameters
        ----------
        seq : int
            The message's sequence number on its link.
        t_s : float, optional
            Its virtual send time in seconds (required by a time-indexed trace).

        Returns
        -------
        int
        """
        if self.by == "seq":
            return int(seq) % len(self.keys)
        if t_s is None:
            raise ValueError(f"{self.source}: a trace by time needs the message's send time")
        t0, period = self.keys[0], self.period_s
        t = float(t_s)
        if t >= t0 + period:
            t = t0 + math.fmod(t - t0, period)
        return max(0, bisect.bisect_right(self.keys, t + 1e-12) - 1)


@dataclass(frozen=True)
class NetworkTrace:
    """A network trace file, parsed: the rows of each link it names.

    Parameters
    ----------
    path : str
        The file (absolute once the scenario is loaded from a file).
    by : str
        ``"seq"`` or ``"t_s"`` (one indexing for the whole file).
    uplink, downlink : LinkTrace or None
        None for a link the file has no rows for (its table's models apply).
    """

    path: str
    by: str
    uplink: LinkTrace | None = None
    downlink: LinkTrace | None = None

    def link(self, name: str) -> LinkTrace | None:
        """The rows of link ``name`` (``"uplink"`` or ``"downlink"``), or None."""
        return getattr(self, name)


def _trace_flag(value: str, where: str) -> bool:
    v = value.strip().lower()
    if v in _TRUE:
        return True
    if v in _FALSE:
        return False
    raise ScenarioError(f"{where}: lost must be 0 or 1 (or true/false), got {value!r}")


def parse_trace(text: str, source: str = "trace") -> NetworkTrace:
    """A network trace from the text of its CSV file (format: docs/traces.md).

    A header row names the columns ``link``, ``delay_ms``, ``lost`` and one of ``seq`` or
    ``t_s``, in any order; lines starting with ``#`` are comments. ``link`` is ``uplink`` or
    ``downlink``; ``delay_ms`` a number >= 0 (may be empty on a lost row); ``lost`` 0 or 1.

    Parameters
    ----------
    text : str
    source : str
        Named in the error messages (and kept as :attr:`NetworkTrace.path`).

    Returns
    -------
    NetworkTrace

    Raises
    ------
    ScenarioError
        One line naming the file, the line and what is wrong: a missing or unknown column,
        a bad value, by seq a sequence number missing or twice, by time times that do not
        increase, or no row at all.
    """
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ScenarioError(f"network.trace {source}: no header and no rows")
    header_no, header = lines[0]
    cols = [c.strip() for c in next(csv.reader(io.StringIO(header)))]
    index = [c for c in cols if c in TRACE_INDEXES]
    unknown = [c for c in cols if c not in TRACE_COLUMNS + TRACE_INDEXES]
    missing = [c for c in TRACE_COLUMNS if c not in cols]
    if unknown or missing or len(index) != 1 or len(set(cols)) != len(cols):
        what = (f"unknown column '{unknown[0]}'" if unknown else f"no column '{missing[0]}'" if missing
                else "a column twice" if len(set(cols)) != len(cols) else "exactly one of the columns seq or t_s")
        raise ScenarioError(f"network.trace {source} line {header_no}: {what} (the header is "
                            "link,seq,delay_ms,lost or link,t_s,delay_ms,lost)")
    by = index[0]
    rows: dict[str, list[tuple[float, float, bool, int]]] = {"uplink": [], "downlink": []}
    for no, ln in lines[1:]:
        values = next(csv.reader(io.StringIO(ln)))
        where = f"network.trace {source} line {no}"
        if len(values) != len(cols):
            raise ScenarioError(f"{where}: {len(values)} values for {len(cols)} columns")
        row = dict(zip(cols, (v.strip() for v in values)))
        link = row["link"]
        if link not in rows:
            raise ScenarioError(f"{where}: link must be uplink or downlink, got {link!r}")
        lost = _trace_flag(row["lost"], where)
        try:
            delay = 0.0 if (lost and row["delay_ms"] == "") else float(row["delay_ms"])
            key = float(row[by])
        except ValueError:
            raise ScenarioError(f"{where}: {by} and delay_ms must be numbers, got {row[by]!r} and "
                                f"{row['delay_ms']!r}") from None
        if not (math.isfinite(delay) and delay >= 0):
            raise ScenarioError(f"{where}: delay_ms must be a finite number >= 0, got {row['delay_ms']!r}")
        if not (math.isfinite(key) and key >= 0) or (by == "seq" and not key.is_integer()):
            raise ScenarioError(f"{where}: {by} must be a {'whole ' if by == 'seq' else ''}number >= 0, "
                                f"got {row[by]!r}")
        rows[link].append((key, delay, lost, no))
    links: dict[str, LinkTrace | None] = {}
    for link, items in rows.items():
        if not items:
            links[link] = None
            continue
        if by == "seq":
            items.sort()
            for k, (key, _d, _l, no) in enumerate(items):
                if int(key) != k:
                    problem = "twice" if int(key) < k else f"after seq {k - 1}, seq {k} is missing"
                    raise ScenarioError(f"network.trace {source} line {no}: {link} seq {int(key)} {problem} "
                                        "(by seq, each link's rows are seq 0, 1, 2, ...)")
        else:
            for (a, *_), (b, _d, _l, no) in zip(items, items[1:]):
                if b <= a:
                    raise ScenarioError(f"network.trace {source} line {no}: {link} t_s {b:g} does not come "
                                        f"after {a:g} (by time, each link's rows go forward in time)")
        links[link] = LinkTrace(by=by, keys=tuple(i[0] for i in items), delays_ms=tuple(i[1] for i in items),
                                lost=tuple(i[2] for i in items), source=source)
    if links["uplink"] is None and links["downlink"] is None:
        raise ScenarioError(f"network.trace {source}: no rows (a header and at least one row per traced link)")
    return NetworkTrace(path=source, by=by, uplink=links["uplink"], downlink=links["downlink"])


def read_trace(path: str | Path) -> NetworkTrace:
    """Read and parse a network trace file (:func:`parse_trace`).

    Parameters
    ----------
    path : str or Path
        A relative path is taken from the current directory (a scenario file's relative
        trace is made absolute against the file's folder when it is loaded).

    Returns
    -------
    NetworkTrace

    Raises
    ------
    ScenarioError
        When the file cannot be read, or does not parse.
    """
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"network.trace {path}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"network.trace {path}: not a text (CSV) file") from None
    return parse_trace(text, str(p))


def resolve_trace_path(network: Mapping[str, Any], base: str | Path) -> dict:
    """A ``[network]`` table with a relative ``trace`` made absolute against ``base``.

    A scenario file's paths are relative to the file (:func:`controller.scenario.load_scenario`
    calls this with the file's folder), so the recorded table names the file wherever a node
    or ``ncs verify`` runs.

    Parameters
    ----------
    network : mapping
    base : str or Path
        The folder relative paths start from.

    Returns
    -------
    dict
        A copy of ``network`` (unchanged when it has no relative ``trace``).
    """
    out = dict(network)
    value = out.get(TRACE_KEY)
    if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
        out[TRACE_KEY] = str((Path(base) / value).resolve())
    return out


@dataclass(frozen=True)
class NetworkSettings:
    """The ``[network]`` table of a scenario, parsed (flat link keys apply to both links).

    Link keys: ``delay_ms``, ``jitter_ms``, ``delays_ms``, ``deadline_ms``, ``loss``,
    ``loss_model``, ``p_gb``, ``p_bg``, ``loss_good``, ``loss_bad``, ``burst_len`` (see
    :class:`LinkSettings`); the sub-tables ``uplink`` / ``downlink`` take the same keys and
    override the flat ones for that link. The other keys belong to the plant and the
    controller nodes.
    """

    uplink: LinkSettings = field(default_factory=LinkSettings)
    """Delay and loss of plant -> controller."""
    downlink: LinkSettings = field(default_factory=LinkSettings)
    """Delay and loss of controller -> plant."""
    fallback: str = DEFAULT_FALLBACK
    """What the plant applies when no plan covers a step: ``hold`` the last input, or ``zero``."""
    resend_timeout_ms: float | None = None
    """After this long without an answer the plant sends a fresh measurement (None: one step)."""
    compensate_steps: int = 0
    """Steps of delay the controller compensates (the delay-aware loop, :mod:`controller.delay`)."""
    trace: NetworkTrace | None = None
    """Per-message delays and losses replayed from a CSV file (``network.trace``, docs/traces.md):
    they replace the delay and loss models of each link the file names."""

    @classmethod
    def from_mapping(cls, network: Mapping[str, Any]) -> NetworkSettings:
        """Parse a ``[network]`` table.

        Parameters
        ----------
        network : mapping
            The table as read from the scenario (with ``ncs run``'s flags merged over it).

        Returns
        -------
        NetworkSettings

        Raises
        ------
        ScenarioError
            For an unknown key, a sub-table that is not a table, or a bad value.
        """
        if not isinstance(network, Mapping):
            raise ScenarioError("field 'network': must be a table")
        known = LINK_KEYS + NODE_KEYS + LINK_NAMES
        unknown = [k for k in network if k not in known]
        if unknown:
            raise ScenarioError(f"network: unknown key '{sorted(unknown)[0]}' (known: {', '.join(sorted(known))})")
        links = {}
        for name in LINK_NAMES:
            sub = network.get(name, {})
            if not isinstance(sub, Mapping):
                raise ScenarioError(f"network.{name}: must be a table")
            bad = [k for k in sub if k not in LINK_KEYS]
            if bad:
                raise ScenarioError(f"network.{name}: unknown key '{sorted(bad)[0]}' "
                                    f"(known: {', '.join(sorted(LINK_KEYS))})")
            cfg = {k: v for k, v in network.items() if k in LINK_KEYS}
            cfg.update(sub)
            where = {k: f"network.{name}.{k}" if k in sub else f"network.{k}" for k in LINK_KEYS}
            links[name] = LinkSettings.from_mapping(cfg, where)
        fallback = _choice(network.get("fallback", DEFAULT_FALLBACK), "network.fallback", FALLBACKS)
        timeout = network.get("resend_timeout_ms")
        if timeout is not None:
            timeout = _number(timeout, "network.resend_timeout_ms", lo=0.0)
        trace = None
        if TRACE_KEY in network:
            path = network[TRACE_KEY]
            if not isinstance(path, str) or not path.strip():
                raise ScenarioError(f"field 'network.trace': the path of a CSV trace file, got {path!r}")
            trace = read_trace(path)
            for name in LINK_NAMES:
                given = [k for k in _TRACED_KEYS if k in network or k in network.get(name, {})]
                if trace.link(name) is not None and given:
                    raise ScenarioError(f"network.{given[0]}: the trace {path} gives the {name}'s delays and "
                                        f"losses; drop one of the two (a traced link keeps only deadline_ms)")
        return cls(uplink=links["uplink"], downlink=links["downlink"], fallback=fallback,
                   resend_timeout_ms=timeout,
                   compensate_steps=parse_compensate_steps(network.get(COMPENSATE_KEY, 0)), trace=trace)

    def resend_timeout_steps(self, sampling_period_s: float) -> int:
        """The resend timeout in whole steps (at least 1; one step when not given).

        Parameters
        ----------
        sampling_period_s : float

        Returns
        -------
        int
        """
        step_ms = 1000.0 * sampling_period_s
        timeout = step_ms if self.resend_timeout_ms is None else self.resend_timeout_ms
        return max(1, math.ceil(timeout / step_ms - 1e-9))


# -- [options] of chapter 2 ----------------------------------------------------------------
TERMINAL_READINGS = ("x-block", "literal", "none")
QP_SOLVERS = ("daqp", "osqp")
P_SOURCES = ("solve", "thesis")


@dataclass(frozen=True)
class InterpolationOptions:
    """Options of the chapter-2 controllers (``event``, ``periodic``)."""

    terminal_reading: str = "x-block"
    """Reading of (2.13h): ``x-block`` (default, feasible), ``literal`` or ``none`` (see
    :mod:`controller.interpolation`)."""
    P_source: str = "solve"
    """Terminal weight: ``solve`` the LMI (2.46), or the ``thesis``' printed P (2.45)."""
    qp_solver: str = "daqp"
    """Online solver of (2.13): ``daqp`` (dense active set, exact) or ``osqp`` (for comparison)."""
    rpi_max_iter: int = 1000
    """Cap on the steps of the maximal-RPI recursion of Z_f (2.9); a slow low gain
    (spectral radius near 1) needs many."""
    flat_w_margin: float = 0.1
    """When E·W has no interior in R^n, or is thin (smallest singular value of its generators
    below this fraction of the largest): the tubes and trigger sets use E·W plus a box of this
    relative half-width (times the largest half-width of E·W) in every state; see
    :func:`controller.interpolation_design.design_disturbance`. 0 keeps the exact set."""

    def __post_init__(self) -> None:
        _choice(self.terminal_reading, "options.terminal_reading", TERMINAL_READINGS)
        _choice(self.P_source, "options.P_source", P_SOURCES)
        _choice(self.qp_solver, "options.qp_solver", QP_SOLVERS)
        if not isinstance(self.rpi_max_iter, (int, np.integer)) or isinstance(self.rpi_max_iter, bool) \
                or self.rpi_max_iter < 1:
            raise ScenarioError(f"field 'options.rpi_max_iter': a positive integer, got {self.rpi_max_iter!r}")
        _number(self.flat_w_margin, "options.flat_w_margin", lo=0.0)

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any], family: str) -> InterpolationOptions:
        """Parse the ``[options]`` of a chapter-2 scenario.

        Parameters
        ----------
        options : mapping
        family : str
            The controller family (named in the error).

        Returns
        -------
        InterpolationOptions

        Raises
        ------
        ScenarioError
            For an unknown key or a bad value.
        """
        known = tuple(f.name for f in fields(cls))
        _reject_unknown(options, known, family)
        return cls(**{k: options[k] for k in known if k in options})


# -- [options] of chapter 3, linear --------------------------------------------------------
H_RULES = ("min", "threshold", "excess")
QP_BACKENDS = ("osqp", "daqp")
K_DESIGNS = ("lqr", "joint")
WORST_CASE_METHODS = ("exact", "bound")


@dataclass(frozen=True)
class MinMaxSettings:
    """Settings of the linear self-triggered min-max MPC (frozen once built)."""

    beta: float = 5.0
    """Relaxation factor beta >= 1 of the first H stage costs (thesis cost J_N^H)."""
    horizons: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Candidate H (``(1,)`` is the periodic min-max baseline)."""
    h_rule: str = "min"
    """``min`` (default, SPEC), ``threshold`` (largest H with value <= value of H = 1), or
    ``excess`` (ours: value minus the value at the origin; see :func:`controller.minmax.choose_horizon`)."""
    tie_tol: float = 1e-9
    """Relative tolerance under which two optimal values tie (ties go to the larger H)."""
    worst_case: bool = True
    """True: min-max cost. False: nominal cost (the tube baseline)."""
    qp_backend: str = "daqp"
    """``daqp`` (default: dense dual active set, about 4x faster here) or ``osqp`` (polished
    ADMM); both are checked against Clarabel on all vertex rows in the tests."""
    worst_case_method: str = "exact"
    """Option ``worst_case``: ``exact`` (default: the exact max over the vertex sequences of
    V^N) or ``bound`` (ours: an upper bound, exact linear part and an S-procedure bound of the
    quadratic part; :class:`controller.minmax_worst.BoundWorstCase`)."""
    max_vertex_sequences: int = 2 ** 20
    """Limit of the exact route: above this many vertex sequences per horizon (``|T|^N``) the
    design is refused before any table is built (:func:`controller.minmax_worst.check_size`)."""
    max_sdp_size: int = 80
    """Limit of the ``"bound"`` route: above this side N·q of its offline SDPs the design is
    refused before any is built (:func:`controller.minmax_worst.check_bound_size`; side 80
    takes about 15 s and 0.7 GB per horizon here)."""
    enumerate_up_to: int = 4096
    """The exact route tabulates every vertex sequence (one product per cut search, fastest)
    up to this many, and runs branch and bound above; 0 forces branch and bound."""

    def __post_init__(self) -> None:
        _number(self.beta, "options.beta", lo=1.0, what="a number >= 1 (thesis cost)")
        _choice(self.h_rule, "options.h_rule", H_RULES)
        _choice(self.qp_backend, "options.qp_backend", QP_BACKENDS)
        _choice(self.worst_case_method, "options.worst_case", WORST_CASE_METHODS)
        for name in ("max_vertex_sequences", "enumerate_up_to", "max_sdp_size"):
            val = getattr(self, name)
            if not isinstance(val, (int, np.integer)) or isinstance(val, bool) or val < 0:
                raise ScenarioError(f"field 'options.{name}': an integer >= 0, got {val!r}")
        _number(self.tie_tol, "options.tie_tol", lo=0.0)
        if not self.horizons or not all(isinstance(H, (int, np.integer)) and not isinstance(H, bool)
                                        and H >= 1 for H in self.horizons):
            raise ScenarioError(f"field 'options.horizons': a non-empty list of integers >= 1, got {self.horizons!r}")


def _horizons(options: Mapping[str, Any], N: int, periodic: bool) -> tuple[int, ...]:
    if periodic:
        return (1,)
    raw = options.get("horizons", range(1, N + 1))
    try:
        hs = tuple(raw)
    except TypeError:
        hs = ()
    if not hs or not all(isinstance(H, (int, np.integer)) and not isinstance(H, bool) and 1 <= H <= N for H in hs):
        raise ScenarioError(f"field 'options.horizons': a non-empty list of integers in 1..N={N}, got {raw!r}")
    return tuple(int(H) for H in hs)


@dataclass(frozen=True)
class MinMaxOptions:
    """Options of the linear chapter-3 controllers (``ch3-self``, ``ch3-periodic``, ``ch3-tube-self``)."""

    settings: MinMaxSettings
    """``beta``, ``h_rule``, ``horizons`` (forced to ``(1,)`` for ch3-periodic), ``qp_backend``,
    ``worst_case`` (``exact`` | ``bound``), ``max_vertex_sequences`` and ``max_sdp_size``."""
    K: str | np.ndarray = "lqr"
    """The feedback gain after H: ``lqr``, ``joint`` (designed with P by one LMI) or an (m, n) matrix."""

    KEYS = ("beta", "h_rule", "horizons", "K", "qp_backend", "worst_case", "max_vertex_sequences", "max_sdp_size")

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any], family: str, N: int, n: int, m: int,
                     periodic: bool) -> MinMaxOptions:
        """Parse the ``[options]`` of a linear chapter-3 scenario.

        Parameters
        ----------
        options : mapping
        family : str
            The controller family (named in the error).
        N : int
            Prediction horizon (bounds the candidate H).
        n, m : int
            State and input dimensions (the shape of a given K).
        periodic : bool
            True for the periodic baseline (H = 1 only).

        Returns
        -------
        MinMaxOptions

        Raises
        ------
        ScenarioError
            For an unknown key or a bad value.
        """
        _reject_unknown(options, cls.KEYS, family)
        beta = _number(options.get("beta", 5.0), "options.beta", lo=1.0, what="a number >= 1 (thesis cost)")
        settings = MinMaxSettings(beta=beta, horizons=_horizons(options, N, periodic),
                                  h_rule=options.get("h_rule", "min"), qp_backend=options.get("qp_backend", "daqp"),
                                  worst_case_method=options.get("worst_case", "exact"),
                                  max_vertex_sequences=options.get("max_vertex_sequences", 2 ** 20),
                                  max_sdp_size=options.get("max_sdp_size", 80))
        K = options.get("K", "lqr")
        if isinstance(K, str):
            _choice(K, "options.K", K_DESIGNS)
        else:
            try:
                K = np.atleast_2d(np.asarray(K, dtype=float))
            except (TypeError, ValueError):
                raise ScenarioError(f"field 'options.K': 'lqr', 'joint' or an ({m}, {n}) matrix, got {K!r}") from None
            if K.shape != (m, n) or not np.all(np.isfinite(K)):
                raise ScenarioError(f"field 'options.K': 'lqr', 'joint' or a finite ({m}, {n}) matrix, "
                                    f"got shape {K.shape}")
        return cls(settings=settings, K=K)


# -- the nonlinear chapter-3 controllers -------------------------------------------------------
PARAMETER_LAWS = ("uniform", "vertices", "nominal", "low", "high")
"""How a nonlinear plant draws its parameters w(t) each step (:mod:`plant.nonlinear`)."""
PARAMETER_STREAM = 0x6D75
"""Second entry of the parameter generator's seed sequence ("mu": the stream the built-in
Chen–Allgöwer plant drew its mu from), independent of the additive-disturbance stream."""


def _omega(value: Any, n: int | None) -> float | tuple[float, ...] | None:
    """``options.omega``: a half-width > 0 for every state, or one per state."""
    if isinstance(value, (list, tuple)):
        vals = tuple(_number(v, "options.omega", lo=0.0, lo_open=True) for v in value)
        if n is not None and len(vals) != n:
            raise ScenarioError(f"field 'options.omega': one half-width per state ({n}), got {len(vals)}")
        return vals
    return _number(value, "options.omega", lo=0.0, lo_open=True, what="a number > 0 or a list of them")


@dataclass(frozen=True)
class NonlinearMinMaxOptions:
    """Options of the nonlinear chapter-3 controllers (``ch3-nonlinear-self``, ``-periodic``)."""

    beta: float = 5.0
    """Relaxation factor beta >= 1 of the first H stage costs."""
    horizons: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Candidate H (``(1,)`` for the periodic baseline)."""
    h_rule: str = "min"
    """H* rule, as for the linear controller."""
    margin: float = 0.02
    """Back-off of X and U as a fraction of their bounds (absorbs what the scenario set misses)."""
    omega: float | tuple[float, ...] | None = None
    """Half-width of the box Omega in which X_f is computed: one for every state, or one per
    state. None (the default): the design picks it (:func:`controller.nonlinear_minmax.terminal_design`)."""
    terminal_scale: float = 1.0
    """Factor on the LMI's P (> 1 adds margin for the nonlinearity)."""
    parameter_law: str = "uniform"
    """How the plant draws its parameters each step: one of :data:`PARAMETER_LAWS`."""

    KEYS = ("beta", "h_rule", "horizons", "margin", "omega", "terminal_scale", "parameter_law")

    def __post_init__(self) -> None:
        _number(self.beta, "options.beta", lo=1.0, what="a number >= 1 (thesis cost)")
        _choice(self.h_rule, "options.h_rule", H_RULES)
        _number(self.margin, "options.margin", lo=0.0, hi=0.99)
        if self.omega is not None:
            _omega(self.omega, None)
        _number(self.terminal_scale, "options.terminal_scale", lo=0.0, lo_open=True)
        _choice(self.parameter_law, "options.parameter_law", PARAMETER_LAWS)

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any], family: str, N: int, periodic: bool,
                     n: int | None = None) -> NonlinearMinMaxOptions:
        """Parse the ``[options]`` of a nonlinear chapter-3 scenario.

        Parameters
        ----------
        options : mapping
        family : str
            The controller family (named in the error).
        N : int
            Prediction horizon (bounds the candidate H).
        periodic : bool
            True for the periodic baseline (H = 1 only).
        n : int, optional
            The number of states (the length of a per-state ``omega``).

        Returns
        -------
        NonlinearMinMaxOptions

        Raises
        ------
        ScenarioError
            For an unknown key or a bad value.
        """
        _reject_unknown(options, cls.KEYS, family)
        kw: dict[str, Any] = {k: _number(options[k], f"options.{k}") for k in ("beta", "margin", "terminal_scale")
                              if k in options}
        for k in ("h_rule", "parameter_law"):
            if k in options:
                kw[k] = options[k]
        if "omega" in options:
            kw["omega"] = _omega(options["omega"], n)
        return cls(horizons=_horizons(options, N, periodic), **kw)


# -- [options] of the classic baselines (controller/classic.py) ------------------------------
RELATIVE_NORM_NAMES = ("1", "2", "inf")  # controller.plan.RELATIVE_NORMS


def _relative_norm(value: Any) -> str:
    """``options.norm``: 1, 2 or "inf" (also "1", "2") -> the plan's name of that norm."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value in (1, 2):
        return str(int(value))
    if isinstance(value, str) and value in RELATIVE_NORM_NAMES:
        return value
    raise ScenarioError(f"field 'options.norm': one of 1, 2, \"inf\", got {value!r}")


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ScenarioError(f"field '{where}': an integer >= 1 (steps), got {value!r}")
    return int(value)


@dataclass(frozen=True)
class RelativeTriggerOptions:
    """Options of the classic relative-threshold baselines (``etc-relative``, ``stc-lqr``)."""

    sigma: float = 0.1
    """The relative threshold σ > 0: a measurement is due when ||x - x(t_k)|| > σ ||x||."""
    norm: str = "2"
    """The norm of the rule: 1, 2 (default) or "inf" (stored as "1", "2", "inf")."""
    max_interval: int = 10
    """Steps after which a measurement is due whatever the rule says (the plan's H), >= 1."""

    KEYS = ("sigma", "norm", "max_interval")

    def __post_init__(self) -> None:
        _number(self.sigma, "options.sigma", lo=0.0, lo_open=True)
        _relative_norm(self.norm)
        _positive_int(self.max_interval, "options.max_interval")

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any], family: str) -> RelativeTriggerOptions:
        """Parse the ``[options]`` of an ``etc-relative`` or ``stc-lqr`` scenario.

        Parameters
        ----------
        options : mapping
        family : str
            The controller family (named in the error).

        Returns
        -------
        RelativeTriggerOptions

        Raises
        ------
        ScenarioError
            For an unknown key or a bad value.
        """
        _reject_unknown(options, cls.KEYS, family)
        kw: dict[str, Any] = {}
        if "sigma" in options:
            kw["sigma"] = _number(options["sigma"], "options.sigma", lo=0.0, lo_open=True)
        if "norm" in options:
            kw["norm"] = _relative_norm(options["norm"])
        if "max_interval" in options:
            kw["max_interval"] = _positive_int(options["max_interval"], "options.max_interval")
        return cls(**kw)


@dataclass(frozen=True)
class SampledInterpolationOptions(InterpolationOptions):
    """Options of ``periodic-h``: the chapter-2 periodic MPC's options and the sampling interval h."""

    h: int = 2
    """Steps between two measurements (1 <= h <= N); the plant applies the plan's inputs between."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive_int(self.h, "options.h")

    @classmethod
    def from_mapping_with_horizon(cls, options: Mapping[str, Any], family: str, N: int) -> SampledInterpolationOptions:
        """Parse the ``[options]`` of a ``periodic-h`` scenario (h must not exceed N).

        Parameters
        ----------
        options : mapping
        family : str
            The controller family (named in the error).
        N : int
            Prediction horizon: a plan holds N inputs, so h <= N.

        Returns
        -------
        SampledInterpolationOptions

        Raises
        ------
        ScenarioError
            For an unknown key or a bad value.
        """
        opts = cls.from_mapping(options, family)
        if opts.h > N:
            raise ScenarioError(f"field 'options.h': at most N = {N} (a plan holds N inputs), got {opts.h}")
        return opts


ControllerOptions = Union[InterpolationOptions, MinMaxOptions, NonlinearMinMaxOptions, RelativeTriggerOptions]
