"""Running a sweep: a worker pool or Ray, a journal written as runs finish, ``results.parquet``.

Each configuration is an independent, deterministic job (:func:`execute`): in process by
default (:func:`recordings.virtual_run.in_process_summary`), or as a real ``ncs run`` over Zenoh
with ``processes=True`` (:func:`network.launcher.run`). Jobs go to a local process pool of K
workers, or to a Ray cluster (an existing one by address, or one started here with ``"local"``).

Results: every finished job is appended to ``DIR/journal.jsonl`` at once (one JSON line,
flushed and fsynced), and ``DIR/results.parquet`` is rewritten from the journal every few
seconds and at the end, in the spec's order. A sweep that is killed and run again reads the
journal, skips every ``config_hash`` it holds (a failed one too: runs are deterministic) and
computes only the rest; a line cut short by the kill is ignored. A job that fails (its design
is infeasible, say) is journalled with ``status = "failed"`` and its error, and the sweep goes on.

The table (:func:`results_table`): one row per configuration, columns the grid keys (null where
the sweep did not set the key: the scenario's own value applies), ``scenario``, ``seed``,
``config_hash``, ``system`` (:attr:`Config.system`: runs with the same one have Jp on one scale), ``status``, ``error``, ``run_id``, ``recording``, then every key of the run's
summary under its own name. Nested summary blocks (``transmissions``, ``network``) are Arrow
struct columns, not flattened: the summary's names stay exactly as ``ncs run --json`` prints
them, and the grid key ``network.compensate_steps`` cannot collide with the summary's own
``network`` block (Arrow, DuckDB and Polars address ``transmissions.uplink.sent`` directly).
Wall-clock keys (``wall_s``, ``pids``, ``peak_rss_MB``, ``cpu_ms``, ``solve_time_us``) are left out, so the same sweep gives
the same table; per-run wall time stays in the journal.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from controller.errors import RunError, UsageError
from network.sweeps.spec import Config

JOURNAL = "journal.jsonl"
RESULTS = "results.parquet"
RECORDINGS = "recordings"
FRAMES = "frames"
# keys of a run's summary that depend on the wall clock or the host: not in the table
WALL_CLOCK_KEYS = ("wall_s", "pids", "solve_time_us", "peak_rss_MB", "cpu_ms")
# keys the sweep fills itself (the same in both modes)
OWN_KEYS = ("recording", "run_id")
PARQUET_EVERY_S = 5.0
MODES = ("in-process", "processes")


@dataclass(frozen=True)
class Job:
    """What a worker needs for one configuration (plain data: it crosses to other processes).

    Parameters
    ----------
    config_hash, run_id : str
    scenario_dict : dict
        The resolved scenario (:meth:`controller.scenario.Scenario.to_dict` form).
    seed, steps : int
    mode : str
        ``in-process`` or ``processes`` (a real ``ncs run``).
    record_dir : str or None
        Where to keep the run's MCAP (``<record_dir>/<run_id>.mcap``); None keeps none.
    frames_dir : str or None
        Where to write the run's per-step frame (``<frames_dir>/<config_hash>.parquet``,
        :meth:`recordings.result.Result.frame`); None writes none.
    """

    config_hash: str
    run_id: str
    scenario_dict: dict
    seed: int
    steps: int
    mode: str = "in-process"
    record_dir: str | None = None
    frames_dir: str | None = None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def toml_text(d: dict) -> str:
    """A scenario's dict form as TOML (inline tables), for the nodes of a real ``ncs run``.

    Parameters
    ----------
    d : dict
        JSON-like: str, bool, int, float, lists and dicts; None values are left out.

    Returns
    -------
    str
    """
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(str(k))} = {value(x)}" for k, x in v.items() if x is not None) + "}"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    return "".join(f"{json.dumps(str(k))} = {value(v)}\n" for k, v in d.items() if v is not None)


def _after_run(job: Job, rec, summary: dict) -> dict:
    """The audit's columns of a run, and its frame when asked (``--frames``)."""
    from recordings.audit import audit_recording

    audit = audit_recording(rec)
    firsts = [g["first_broken_step"] for g in audit["guarantees"] if g["first_broken_step"] is not None]
    summary["audit_unexplained"] = int(audit["unexplained"])
    summary["audit_first_broken"] = min(firsts) if firsts else None
    if job.frames_dir is not None:
        from recordings.result import result_from_recording

        path = Path(job.frames_dir) / f"{job.config_hash}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        result_from_recording(rec, summary).frame().to_parquet(tmp, index=False)
        os.replace(tmp, path)
    return summary


def _summary_in_process(job: Job) -> dict:
    from controller.scenario import scenario_from_mapping
    from network.design_cache import cached_controller
    from network.virtual import run_in_process
    from recordings.analysis import recorded_summary
    from recordings.mcap_io import RecordedMessage, Recording
    from recordings.run_counts import run_counts
    from recordings.virtual_run import write_recording

    scn = scenario_from_mapping(job.scenario_dict)
    record = None if job.record_dir is None else Path(job.record_dir) / f"{job.run_id}.mcap"
    run = run_in_process(scn, job.seed, job.steps, run_id=job.run_id, controller_factory=cached_controller)
    summary = dict(recorded_summary(run_counts(run.messages)))  # what in_process_summary gives
    summary["run_id"] = run.metadata["run_id"]
    if record is not None:
        record.parent.mkdir(parents=True, exist_ok=True)
        write_recording(run, record)
    summary["recording"] = None if record is None else str(record)
    rec = Recording(path=Path(job.run_id), metadata=run.metadata, complete=True,
                    messages=[RecordedMessage(topic, ns, "", data, raw)
                              for (topic, ns, data, _), raw in zip(run.messages, run.payloads)])
    return _after_run(job, rec, summary)


def _summary_processes(job: Job) -> dict:
    from network.launcher import RunConfig, run
    from recordings.mcap_io import read_recording

    tmp = Path(tempfile.mkdtemp(prefix=f"ncs-sweep-{job.run_id}-"))
    try:
        scenario = tmp / "scenario.toml"
        scenario.write_text(toml_text(job.scenario_dict))
        out = job.record_dir if job.record_dir is not None else str(tmp)
        summary = run(RunConfig(scenario=str(scenario), seed=job.seed, steps=job.steps, run_id=job.run_id, out=out))
        summary = _after_run(job, read_recording(summary["recording"]), summary)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if job.record_dir is None:
        summary["recording"] = None
    return summary


def execute(job: Job) -> dict:
    """Run one configuration; its journal line (never raises for a failed run).

    Parameters
    ----------
    job : Job

    Returns
    -------
    dict
        ``config_hash``, ``status`` (``ok`` or ``failed``), ``error`` (one line or None),
        ``summary`` (the run's summary without its wall-clock keys, or None), ``wall_s`` and
        ``pid`` of the worker.
    """
    t0 = time.perf_counter()
    try:
        summary = _summary_in_process(job) if job.mode == "in-process" else _summary_processes(job)
        for key in WALL_CLOCK_KEYS:
            summary.pop(key, None)
        summary["run_id"] = job.run_id
        status, error = "ok", None
    except Exception as exc:  # a failed configuration is a result, not the end of the sweep
        summary, status, error = None, "failed", _one_line(exc)
    return {"config_hash": job.config_hash, "status": status, "error": error, "summary": summary,
            "wall_s": time.perf_counter() - t0, "pid": os.getpid()}


# -- the journal -----------------------------------------------------------------------------
def read_journal(path: Path) -> dict[str, dict]:
    """config_hash -> its journal line, for every whole line of ``path`` (missing file: empty).

    Parameters
    ----------
    path : Path

    Returns
    -------
    dict
    """
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue  # the line a kill cut short: that run is computed again
        if isinstance(entry, dict) and "config_hash" in entry:
            out.setdefault(entry["config_hash"], entry)
    return out


class Journal:
    """Append-only ``journal.jsonl``: one line per finished run, on disk before the next.

    Parameters
    ----------
    path : Path
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        # a kill can leave a last line without its newline: start on a fresh line
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            with open(path, "ab") as f:
                f.write(b"\n")
        self._f = open(path, "a", encoding="utf-8")

    def append(self, entry: dict) -> None:
        """Write one line and fsync it."""
        self._f.write(json.dumps(entry, allow_nan=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        """Close the file."""
        self._f.close()


# -- the table -------------------------------------------------------------------------------
def table_rows(configs: list[Config], keys: list[str], done: dict[str, dict]) -> list[dict]:
    """One row per configuration that has a journal line, in the spec's order.

    Parameters
    ----------
    configs : list of Config
    keys : list of str
        The grid keys (one column each).
    done : dict
        config_hash -> journal line (:func:`read_journal`).

    Returns
    -------
    list of dict
    """
    rows = []
    for c in configs:
        entry = done.get(c.config_hash)
        if entry is None:
            continue
        row = {k: c.values.get(k) for k in keys}
        summary = dict(entry.get("summary") or {})
        row.update({"scenario": c.scenario, "seed": c.seed, "config_hash": c.config_hash, "system": c.system,
                    "status": entry["status"], "error": entry.get("error"),
                    "run_id": summary.pop("run_id", c.run_id), "recording": summary.pop("recording", None)})
        for k, v in summary.items():
            if k not in ("scenario", "seed"):  # the same as the configuration's, by construction
                row[k] = v
        rows.append(row)
    return rows


LINK_COUNTS = ("sent", "delivered", "dropped", "late", "rejected", "bytes")
NETWORK_COUNTS = ("late_plans", "expired_plans", "fallback_steps", "fallback_events", "resends", "losses_seen",
                  "unexpected")
NODES = ("plant", "controller", "shim", "recorder")


def table_schema() -> dict:
    """The declared Arrow type of every column the sweep fills itself and of every key of the
    run's summary (:func:`recordings.metrics.run_summary`, :func:`recordings.analysis.transmissions`,
    :func:`recordings.analysis.network_summary`), in the table's order.

    The types do not depend on the rows: a column that is null in every row (``error`` in a
    sweep where nothing failed, ``recording`` without ``--record``, ``H`` of chapter-2 runs)
    keeps its declared type, so that two sweeps' tables concatenate (pyarrow, polars).

    Returns
    -------
    dict
        Column name -> ``pyarrow.DataType``.
    """
    import pyarrow as pa

    i64, f64, text, flag = pa.int64(), pa.float64(), pa.string(), pa.bool_()
    link = pa.struct([(k, i64) for k in LINK_COUNTS])
    network = pa.struct([("fallback", text), *((k, i64) for k in NETWORK_COUNTS),
                         ("rejected", pa.struct([(k, i64) for k in NODES])), ("mode", text),
                         ("compensate_steps", i64)])
    return {"scenario": text, "seed": i64, "config_hash": text, "system": text, "status": text, "error": text,
            "run_id": text, "recording": text,
            "controller": text, "steps": i64, "Jp": f64, "solves": i64, "avg_sampling_period": f64,
            "triggers_first_30": i64, "trigger_times": pa.list_(i64), "inter_event_times": pa.list_(i64),
            "lambda_first": pa.list_(f64), "constraint_violations": i64, "diverged": flag,
            "infeasible_solves": i64, "terminal_reading": text,
            "transmissions": pa.struct([("uplink", link), ("downlink", link)]), "network": network,
            "recording_complete": flag, "H": pa.list_(i64), "audit_unexplained": i64, "audit_first_broken": i64}


def grid_types(configs: list[Config], keys: list[str]) -> dict:
    """The Arrow type of each grid column, from every configuration's value (not only the rows
    done so far: a resumed sweep's table keeps its types); string where no value is set.

    Parameters
    ----------
    configs : list of Config
    keys : list of str

    Returns
    -------
    dict
        Key -> ``pyarrow.DataType``.
    """
    import pyarrow as pa

    out = {}
    for k in keys:
        t = pa.array([c.values.get(k) for c in configs]).type
        out[k] = pa.string() if pa.types.is_null(t) else t
    return out


def _same(a: Any, b: Any) -> bool:
    """``a == b`` for JSON-like values, NaN equal to NaN, an integer equal to its float (a
    conversion's round trip: a grid of ``[0, 0.05]`` is a float column)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b and type(a) is type(b)


def results_table(rows: list[dict], grid: dict | None = None):
    """The rows as a :class:`pyarrow.Table` of the declared schema.

    Columns: the grid keys (typed by ``grid``), then every column of :func:`table_schema` (present
    even when no row has it, with its declared type), then any other key of the rows (a
    controller factory's own summary keys; inferred, string where null throughout). A value
    the declared type would change (Arrow drops unknown struct fields and truncates floats
    silently, so every conversion is checked by its round trip), or a column whose shapes
    differ across scenarios, is kept as JSON text.

    Parameters
    ----------
    rows : list of dict
    grid : dict, optional
        Grid key -> Arrow type (:func:`grid_types`); default: inferred from the rows.

    Returns
    -------
    pyarrow.Table
    """
    import pyarrow as pa

    declared = table_schema()
    types = {**(grid or {}), **declared}
    names: list[str] = [k for k in (grid or {})]
    for r in rows:
        names += [k for k in r if k not in names and k not in declared]
    names += [k for k in declared if k not in names]
    for r in rows:
        names += [k for k in r if k not in names]
    columns = {}
    for k in names:
        values = [r.get(k) for r in rows]
        try:
            arr = pa.array(values, types.get(k))
            if k in types and not _same(arr.to_pylist(), values):
                raise pa.ArrowInvalid(f"{k}: the declared type {types[k]} changes a value")
            if pa.types.is_null(arr.type):
                arr = pa.array(values, pa.string())
            columns[k] = arr
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
            # mixed shapes across scenarios (a list here, a number there): kept as JSON text
            columns[k] = pa.array([None if v is None else json.dumps(v) for v in values], pa.string())
    return pa.table(columns)


def write_results(rows: list[dict], path: Path, grid: dict | None = None) -> None:
    """Write ``results.parquet`` atomically (a temporary file renamed into place).

    Parameters
    ----------
    rows : list of dict
    path : Path
    grid : dict, optional
        The grid columns' types (:func:`grid_types`).
    """
    import pyarrow.parquet as pq

    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(results_table(rows, grid), tmp)
    os.replace(tmp, path)


# -- executors -------------------------------------------------------------------------------
def _local_pool(jobs: list[Job], workers: int) -> Iterator[dict]:
    import multiprocessing as mp

    # Workers are forked from a fork server, not from this process: this one may hold Zenoh's
    # runtime threads (a caller that ran `ncs run`, the test session), and a child forked from
    # a process with those threads can hang for good in its first Zenoh call (seen: a
    # `--processes` worker stuck in the launcher's session.close()). The server preloads the
    # engine, so each worker starts with it imported.
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["recordings.virtual_run", "network.sweeps.runner"])
    else:
        ctx = None
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        pending = {pool.submit(execute, job) for job in jobs}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                try:
                    yield fut.result()
                except BrokenProcessPool as exc:
                    raise RunError(f"a sweep worker process died ({exc}); run the sweep again to resume") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def check_ray_address(address: str, timeout_s: float = 3.0) -> None:
    """A :class:`UsageError` unless ``HOST:PORT`` (or ``ray://HOST:PORT``) accepts a TCP connection.

    Parameters
    ----------
    address : str
    timeout_s : float
    """
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--ray: expected HOST:PORT, ray://HOST:PORT, auto or local, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise UsageError(f"--ray: cannot reach a Ray cluster at {hostport} ({exc.strerror or exc})") from None


def _ray(jobs: list[Job], address: str, workers: int | None) -> Iterator[dict]:
    if address != "local":
        check_ray_address(address)
    try:
        import ray
    except ImportError:
        raise UsageError("--ray: Ray is not installed (pip install 'ncs-cosim[ray]')") from None
    root = str(Path(__file__).resolve().parents[2])
    if address == "local":
        env = {"PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        kwargs = {"num_cpus": workers, "runtime_env": {"env_vars": env}}
    else:
        kwargs = {"address": address}
    started = ray.is_initialized()
    if not started:
        try:
            ray.init(include_dashboard=False, log_to_driver=False, logging_level="ERROR", **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise UsageError(f"--ray {address}: {_one_line(exc)}") from None
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(execute)
        refs = [remote.remote(job) for job in jobs]
        while refs:
            finished, refs = ray.wait(refs, num_returns=1)
            for ref in finished:
                yield ray.get(ref)
    finally:
        if not started:
            ray.shutdown()


# -- the sweep -------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Parameters
    ----------
    rows : list of dict
        The table's rows (:func:`table_rows`), every configuration.
    computed : int
        Runs computed by this invocation (the others came from the journal).
    results : Path
        ``results.parquet``.
    wall_s : float
    run_wall_s : list of float
        Each computed run's own wall time (in its worker).
    """

    rows: list[dict]
    computed: int
    results: Path
    wall_s: float
    run_wall_s: list[float] = field(default_factory=list)

    @property
    def failed(self) -> int:
        """Rows with ``status = "failed"``."""
        return sum(1 for r in self.rows if r["status"] != "ok")


def run_sweep(
    configs: list[Config],
    keys: list[str],
    out: str | Path,
    *,
    workers: int | None = None,
    ray: str | None = None,
    processes: bool = False,
    record: bool = False,
    progress: bool = False,
    on_result: Callable[[dict], None] | None = None,
    frames: bool = False,
) -> SweepResult:
    """Run every configuration not yet in ``out``'s journal; write ``results.parquet``.

    Parameters
    ----------
    configs : list of Config
        From :func:`network.sweeps.spec.expand`.
    keys : list of str
        The grid keys (columns).
    out : str or Path
        The sweep's folder (created).
    workers : int, optional
        Local worker processes (default ``os.cpu_count()``); with ``ray="local"``, the CPUs of
        the Ray cluster started here.
    ray : str, optional
        ``"local"`` (start a Ray cluster here) or the address of an existing one.
    processes : bool
        Each configuration as a real ``ncs run`` (four processes over Zenoh).
    record : bool
        Keep one MCAP per run under ``out/recordings``.
    progress : bool
        A progress bar (count and ETA) on stderr.
    on_result : callable, optional
        Called with each journal line as it is written.
    frames : bool
        Write one Parquet per run, ``out/frames/<config_hash>.parquet``, in the columns of
        :meth:`recordings.result.Result.frame` (trajectories without MCAP).

    Returns
    -------
    SweepResult

    Raises
    ------
    UsageError
        Bad ``workers``, Ray not installed or its address unreachable.
    RunError
        A worker process died (the journal keeps what finished).
    """
    t0 = time.perf_counter()
    if workers is not None and workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    journal_path, results = out / JOURNAL, out / RESULTS
    done = read_journal(journal_path)
    todo = [c for c in configs if c.config_hash not in done]
    mode = "processes" if processes else "in-process"
    record_dir = str((out / RECORDINGS).resolve()) if record else None
    frames_dir = str((out / FRAMES).resolve()) if frames else None
    jobs = [Job(c.config_hash, c.run_id, c.scenario_dict, c.seed, c.steps, mode, record_dir, frames_dir) for c in todo]
    run_wall: list[float] = []
    grid = grid_types(configs, keys)
    if jobs:
        if ray is not None:
            stream: Iterable[dict] = _ray(jobs, ray, workers)
        else:
            stream = _local_pool(jobs, workers or os.cpu_count() or 1)
        from tqdm import tqdm

        journal = Journal(journal_path)
        bar = tqdm(total=len(configs), initial=len(configs) - len(todo), desc="ncs sweep", unit="run",
                   file=sys.stderr, disable=not progress, smoothing=0.1)
        last_write = time.monotonic()
        try:
            for entry in stream:
                journal.append(entry)
                done[entry["config_hash"]] = entry
                run_wall.append(entry["wall_s"])
                bar.update(1)
                if on_result is not None:
                    on_result(entry)
                if time.monotonic() - last_write > PARQUET_EVERY_S:
                    write_results(table_rows(configs, keys, done), results, grid)
                    last_write = time.monotonic()
        finally:
            bar.close()
            journal.close()
            if hasattr(stream, "close"):
                stream.close()
            write_results(table_rows(configs, keys, done), results, grid)  # also after an interrupt
    rows = table_rows(configs, keys, done)
    write_results(rows, results, grid)
    return SweepResult(rows=rows, computed=len(run_wall), results=results,
                       wall_s=time.perf_counter() - t0, run_wall_s=run_wall)
