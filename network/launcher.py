"""``ncs run``: start the four node processes, watch them, stop them in order, summarise.

Topology: peer-to-peer on loopback, no router. Every session listens on its own free port
``tcp/127.0.0.1:P`` and connects to the sessions started before it, in the order launcher,
recorder, shim, controller, plant (a full mesh, so no message takes two hops); multicast and
gossip scouting are off (:mod:`network.session`).

Paths (the scenario file, ``out``, a ``FILE.py`` controller factory) are the caller's: they are
made absolute against the launcher's working directory before any node is started, since the
nodes run in another directory.

Start: each node declares its subscribers, waits for its four peers, says ``ready``; when all
four are ready the launcher tells the plant ``go``. The controller designs itself before it
says ready, which for a user's system can take minutes: the others wait (no idle watchdog
applies before the run begins, :mod:`network.nodes.startup`), each node says what it is doing
on ``control/status``, the launcher shows it on a terminal (``controller designing ... 12 s``)
and, after ``startup_s``, fails naming the node that is not ready and what it was doing.

Ordered shutdown (tested): the plant finishes its steps, publishes its last telemetry and its
report; the launcher then sends ``stop`` to the controller and the shim, which publish their
reports; the recorder, holding all three reports (each the last message of its session, so
everything before it has arrived), writes and closes the MCAP file and publishes ``exit``; every
node then closes its session and exits. The launcher waits for each process, bounded in time.

Failure: a node that exits early, a run that makes no progress for ``watchdog_s`` (the hang is
blamed on the node holding the outstanding transmission), or a controller or shim that leaves
messages waiting on it unanswered for ``watchdog_s`` while the run moves on (real time: the
plant does not wait) makes the launcher send ``abort``;
the recorder closes the file with everything it has, the others exit, stragglers are killed
(by PID, only the launcher's own children), and the run returns exit status 1 with one line
naming the node and the last step reached (the plant's last telemetry, which it sends on abort).

Guards: the run id is locked for the run (``<out>/<id>.mcap.lock`` holding the launcher's pid:
a second launcher with the same id refuses, naming it); an existing recording is kept unless
``overwrite``; the start refuses below ``min_free_mb`` of free space; a failed start-up leaves
no recording; a node that refuses its input during start-up (exit status 2) makes the run
exit 2 with the node's own line. What the launcher reads is validated like what the nodes
read (a malformed message is counted in ``launcher_rejected``, never fatal).

Security (:mod:`network.security`): each run has its own credentials, a random password and
Zenoh id per role, in a private temporary directory (mode 0700, files 0600) that is removed
when the run ends; each node gets the directory's path (``--credentials``), never a secret on
its command line. Every session authenticates as its role and applies the run's access
control, so a peer without the credentials cannot connect, and a node's put on a key not of
its role is dropped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from controller.errors import EXIT_USAGE, InputError, RunError
from network import messages as wire
from network.keys import Keys, check_run_id
from network.messages import MessageError
from network.nodes.runtime import (WHERE, node_cpus, caller_factory, caller_path, caller_scenario, resolve_run,
                                   run_limits_of, where_key)
from network.nodes.startup import RUNNING, startup_progress
from network import security as sec
from network.session import SessionError, free_port, node_security, open_session, tcp
from recordings.analysis import recorded_summary
from recordings.mcap_io import run_counts_from_file

ORDER = ("recorder", "shim", "controller", "plant")
# Seconds between the launcher's go messages until the plant says it runs (_Monitor.follow).
GO_REPEAT_S = 0.5
REPORT_GRACE_S = 2.0  # a node that exited: how long its report may still take to arrive


class NodeInputError(InputError):
    """A node found the input bad during start-up (exit status 2); the message is the node's own line."""

    def __init__(self, message: str, node: str) -> None:
        super().__init__(message)
        self.node = node


class RunFailed(RunError):
    """A node died or hung; ``node`` names it, ``recording`` is the (partial) MCAP path."""

    def __init__(self, message: str, node: str, recording: Path | None, summary: dict | None = None) -> None:
        super().__init__(message)
        self.node, self.recording, self.summary = node, recording, summary


@dataclass
class RunConfig:
    """One ``ncs run``.

    Parameters
    ----------
    scenario : str
        Built-in name or TOML path (each node loads it itself), relative to the caller's
        working directory.
    seed, steps : int or None
        Overrides of the scenario's.
    run_id : str or None
        Default ``<scenario name>-s<seed>``: the same scenario and seed give the same key space
        and hence the same recording path, which a second run refuses to replace without
        ``overwrite`` (and refuses outright while the first one runs: the id's lock file).
    out : str
        Directory of the recording ``<out>/<run_id>.mcap`` (relative: to the caller's working
        directory).
    network : dict
        Merged over the scenario's ``[network]`` table (delay_ms, jitter_ms, loss, ...).
    realtime : bool
    period_ms : float or None
        Real-time step period (default: the scenario's sampling period).
    controller_factory : str or None
        ``MODULE:CALLABLE`` / ``FILE.py:CALLABLE`` (tests, plug-ins); default the scenario's.
    watchdog_s : float
        Once the run has begun: no progress for this long = a hung node.
    startup_s : float
        Time allowed for all nodes to become ready (the controller designs itself first);
        ``ncs run --startup-timeout-s``.
    idle_timeout_s : float or None
        The nodes' own idle watchdog once the run has begun (``--idle-timeout-s`` of each
        node); default ``max(30, watchdog_s + 10)``.
    progress : bool
        Progress on stderr: the start-up (``controller designing ... 12 s``), then a bar.
    node_args : dict
        Extra command-line flags per node (tests: fault injection).
    overwrite : bool
        Replace an existing recording ``<out>/<run_id>.mcap`` (without it the run refuses).
    min_free_mb : float
        Refuse to start when the recording's file system has less free space than this (MB).
    secure : bool
        Per-run credentials and access control (:mod:`network.security`); False opens the
        sessions to anyone who reaches the ports, as before (benchmarks of the cost).
    pin : bool
        Place the nodes (:func:`network.nodes.runtime.node_cpus`): the plant, the shim and the
        controller on one CPU, the recorder on the others. ``ncs run`` (and
        ``ncs bench run``, which measures it) does so unless ``--pin off``; the default here is
        off, for callers that start runs side by side (``ncs sweep --processes``, tests), where
        two runs would often take the same CPU.
    """

    scenario: str
    seed: int | None = None
    steps: int | None = None
    run_id: str | None = None
    out: str = "runs"
    network: dict = field(default_factory=dict)
    realtime: bool = False
    period_ms: float | None = None
    controller_factory: str | None = None
    watchdog_s: float = 20.0
    startup_s: float = 600.0
    idle_timeout_s: float | None = None
    progress: bool = False
    node_args: dict = field(default_factory=dict)  # extra CLI flags per node (tests: fault injection)
    overwrite: bool = False
    min_free_mb: float = 100.0
    secure: bool = True  # per-run credentials and access control (False: open sessions, as before)
    pin: bool = False  # the transmissions' path on one CPU, the recorder on the others (node_cpus)


class _Args:
    """The subset of node arguments :func:`resolve_run` reads."""

    def __init__(self, cfg: RunConfig) -> None:
        self.scenario, self.seed, self.steps = cfg.scenario, cfg.seed, cfg.steps
        self.network_json = json.dumps(cfg.network)


# start-up phases that wait on something else: a node in any other phase (designing) is the slow one
_IDLE_PHASES = ("starting", None, "waiting for peers")
STARTUP_MARGIN_S = 15.0  # the nodes' own start-up limit is later: the launcher's names the slow node


def caller_config(cfg: RunConfig) -> RunConfig:
    """``cfg`` with its paths made absolute against the caller's working directory.

    A ``trace`` in the network overrides is a path too: the nodes run in another directory.
    """
    network = dict(cfg.network)
    if isinstance(network.get("trace"), str):
        network["trace"] = caller_path(network["trace"])
    return dataclasses.replace(cfg, scenario=caller_scenario(cfg.scenario), out=caller_path(cfg.out),
                               controller_factory=caller_factory(cfg.controller_factory), network=network)


def _node_cmd(name: str, cfg: RunConfig, run_id: str, seed: int, steps: int, ports: dict, recording: Path,
              credentials: Path | None = None) -> list[str]:
    names = ("launcher", *ORDER)
    earlier = names[: names.index(name)]
    idle = cfg.idle_timeout_s if cfg.idle_timeout_s is not None else max(30.0, cfg.watchdog_s + 10.0)
    cmd = [sys.executable, "-m", "network.nodes", name, "--run-id", run_id, "--scenario", cfg.scenario,
           "--seed", str(seed), "--steps", str(steps), "--network-json", json.dumps(cfg.network),
           "--listen", tcp(ports[name]), "--peers", str(len(names) - 1),
           "--idle-timeout-s", str(idle), "--startup-timeout-s", str(cfg.startup_s + STARTUP_MARGIN_S),
           "--parent-pid", str(os.getpid()), "--recording", str(recording)]
    for other in earlier:
        cmd += ["--connect", tcp(ports[other])]
    if credentials is not None:
        cmd += ["--credentials", str(credentials)]
    if cfg.realtime:
        cmd.append("--realtime")
    if cfg.period_ms:
        cmd += ["--period-ms", str(cfg.period_ms)]
    if cfg.controller_factory and name in ("controller", "recorder"):
        # the controller builds it; the recorder names it in the file (ncs verify asks for it)
        cmd += ["--controller-factory", cfg.controller_factory]
    if name in ("recorder", "controller"):
        # the recorder off the link keys: the shim hands it each hop, and the controller's
        # diagnostics ride on its plans to the shim, which hands them over with the hops
        cmd += ["--links-via", "shim"]
    if cfg.pin and (cpus := node_cpus(os.sched_getaffinity(0), os.getpid()).get(name)):
        cmd += ["--cpus", ",".join(map(str, sorted(cpus)))]
    cmd += list(cfg.node_args.get(name, ()))
    return cmd


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


PORT_ATTEMPTS = 3


class _PortTaken(Exception):
    """A node (or the launcher) could not bind the loopback port picked for it."""


def write_credentials(run_id: str) -> Path:
    """Fresh credentials of a run in a new private directory (0700; its files 0600).

    The directory holds :data:`network.security.CREDENTIALS_FILE` and the dictionary file;
    the caller removes it when the run ends.
    """
    creds = sec.new_credentials()
    d = Path(tempfile.mkdtemp(prefix=f"ncs-{run_id}-cred-"))  # mkdtemp: mode 0700
    for name, text in ((sec.CREDENTIALS_FILE, creds.to_json()), (sec.DICTIONARY_FILE, creds.dictionary())):
        fd = os.open(d / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    return d


def _port_taken(logdir: Path) -> bool:
    """Whether a node's log says its listening port was taken before it could bind it."""
    return any("Address already in use" in f.read_text(errors="replace") for f in logdir.glob("*.err"))


def run(cfg: RunConfig) -> dict:
    """Run the co-simulation; the summary dict (keys of ``ncs simulate --json`` and more).

    The loopback ports are picked free just before the nodes bind them; another process can
    take one in between (a client connection's ephemeral source port, say). A start-up that
    fails that way, before the run begins, is started again on fresh ports, up to
    :data:`PORT_ATTEMPTS` times.

    Parameters
    ----------
    cfg : RunConfig

    Returns
    -------
    dict

    Raises
    ------
    ScenarioError, ValueError
        Bad scenario, network table or run id (exit status 2 at the CLI).
    SessionError
        The launcher's own session cannot open (exit status 2).
    RunFailed
        A node died, hung or was not ready within ``cfg.startup_s`` (exit status 1); the
        recording is readable up to the failure.
    """
    ccfg = caller_config(cfg)
    scn, seed, _ = resolve_run(_Args(ccfg))
    run_id = check_run_id(ccfg.run_id or f"{scn.name}-s{seed}")
    recording = Path(ccfg.out) / f"{run_id}.mcap"
    recording.parent.mkdir(parents=True, exist_ok=True)
    lock = _lock_run_id(recording, run_id)
    try:
        if recording.exists() and not cfg.overwrite:
            raise RunIdInUse(f"recording {recording} exists: give another --run-id, or --overwrite to replace it")
        _check_free_space(recording.parent, cfg.min_free_mb)
        for attempt in range(1, PORT_ATTEMPTS + 1):
            try:
                return _run_once(cfg, last_attempt=attempt == PORT_ATTEMPTS)
            except _PortTaken:
                continue
        raise AssertionError("unreachable: the last attempt raises")
    finally:
        lock.unlink(missing_ok=True)


class RunIdInUse(InputError):
    """The run id is taken: another live run holds its lock, or its recording exists (exit status 2)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_run_id(recording: Path, run_id: str) -> Path:
    """Take ``<recording>.lock`` (holding this pid); :class:`RunIdInUse` naming the live pid holding it.

    A lock whose pid is no longer alive (a launcher killed with SIGKILL) is stale and taken over.
    """
    lock = recording.with_name(recording.name + ".lock")
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                pid = None
            if pid is not None and _pid_alive(pid):
                raise RunIdInUse(f"run id {run_id!r} is in use by pid {pid} (lock file {lock}); "
                                 "give another --run-id") from None
            if pid is None and time.time() - _mtime(lock) < 5.0:
                time.sleep(0.2)  # being written by the launcher that just created it
                continue
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        return lock
    raise RunIdInUse(f"run id {run_id!r}: cannot take the lock file {lock}")


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def _check_free_space(folder: Path, min_free_mb: float) -> None:
    """:class:`~controller.errors.InputError` when ``folder``'s file system has less than ``min_free_mb`` free."""
    free_mb = shutil.disk_usage(folder).free / 1e6
    if free_mb < min_free_mb:
        raise InputError(f"only {free_mb:.0f} MB free in {folder}, below the {min_free_mb:g} MB a run needs "
                         "(--min-free-mb)")


def _run_once(cfg: RunConfig, last_attempt: bool) -> dict:
    """One start of the co-simulation (see :func:`run`).

    Raises
    ------
    ScenarioError, ValueError
        Bad scenario, network table or run id (exit status 2 at the CLI).
    SessionError
        The launcher's own session cannot open (exit status 2).
    RunFailed
        A node died, hung or was not ready within ``cfg.startup_s`` (exit status 1); the
        recording is readable up to the failure.
    """
    cfg = caller_config(cfg)
    scn, seed, steps = resolve_run(_Args(cfg))
    run_id = check_run_id(cfg.run_id or f"{scn.name}-s{seed}")
    keys = Keys(run_id)
    recording = Path(cfg.out) / f"{run_id}.mcap"
    recording.parent.mkdir(parents=True, exist_ok=True)
    ports = {name: free_port() for name in ("launcher", *ORDER)}
    creds = write_credentials(run_id) if cfg.secure else None
    try:
        session = open_session([tcp(ports["launcher"])], [],
                               security=node_security(run_id, "launcher", str(creds)) if creds else None)
    except SessionError as exc:
        if creds is not None:
            shutil.rmtree(creds, ignore_errors=True)
        if "Address already in use" in str(exc) and not last_attempt:
            raise _PortTaken() from exc
        raise
    q: queue.Queue = queue.Queue()
    subs = [session.declare_subscriber(k, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
            for k in (keys.root + "/control/ready", keys.root + "/control/status", keys.root + "/*/report",
                      keys.telemetry)]
    # no subscriber on the link keys (each one costs every put of the run): progress comes from
    # the telemetry, and on a hang the nodes say what they hold (``where``, _Monitor.blame)
    subs.append(session.declare_subscriber(where_key(keys), lambda s: q.put((str(s.key_expr), s.payload.to_bytes()))))
    # the nodes' stderr: removed after a clean run, kept (and named) after a failed one
    logdir = Path(tempfile.mkdtemp(prefix=f"ncs-{run_id}-"))
    procs: dict[str, subprocess.Popen] = {}
    t_wall = time.monotonic()
    bar = None
    started = False
    try:
        for name in ORDER:
            err = open(logdir / f"{name}.err", "wb")
            procs[name] = subprocess.Popen(_node_cmd(name, cfg, run_id, seed, steps, ports, recording, creds),
                                           stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL,
                                           cwd=Path(__file__).resolve().parent.parent)
            err.close()
        state = _Monitor(keys, procs, logdir, recording)
        state.realtime = bool(cfg.realtime)
        state.limits = run_limits_of(scn, steps)
        state.wait_ready(q, cfg.startup_s, cfg.progress)
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=steps, desc=f"ncs run {run_id}", unit="step", file=sys.stderr, leave=False)
        started = True
        state.go(session)
        t_go = time.monotonic()
        state.follow(q, session, cfg.watchdog_s, bar)
        wall_run = time.monotonic() - t_go
        state.wait_exits(10.0)
    except RunFailed as exc:
        if not started:
            _remove_unstarted(procs, recording)
        if not started and not last_attempt and _port_taken(logdir):
            shutil.rmtree(logdir, ignore_errors=True)
            raise _PortTaken() from exc
        raise RunFailed(f"{exc}; node logs kept in {logdir}", exc.node, exc.recording, exc.summary) from exc
    except BaseException as exc:
        if started and isinstance(exc, KeyboardInterrupt):
            _stop_nodes(session, keys, procs, exc)
        if not started:
            _remove_unstarted(procs, recording)
        if isinstance(exc, NodeInputError):
            shutil.rmtree(logdir, ignore_errors=True)  # the node's own line says it all
        else:
            exc.add_note(f"node logs kept in {logdir}")
        raise
    finally:
        if bar is not None:
            bar.close()
        for sub in subs:
            sub.undeclare()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
        session.close()
        if creds is not None:
            shutil.rmtree(creds, ignore_errors=True)
    # the summary is what was recorded: recounted from the recording, as `ncs analyze` does, in
    # one streaming pass that keeps nothing per step (recordings/run_counts.py)
    try:
        stats = run_counts_from_file(recording)
        summary = recorded_summary(stats)
    except Exception as exc:  # noqa: BLE001 -- named in one line with the recording, never a traceback
        raise RunFailed(f"the run ended but its recording cannot be summarised ({type(exc).__name__}: {exc}); "
                        f"node logs kept in {logdir}", "recorder", recording) from None
    summary["recording"] = str(recording)
    if stats.rejections:  # what the nodes rejected, named (absent when none; counts in network.rejected)
        summary["rejections"] = stats.rejections
    summary["run_id"] = run_id
    summary["pids"] = {"launcher": os.getpid(), **{k: p.pid for k, p in procs.items()}}
    if state.rejected:  # malformed messages on the keys the launcher reads (absent when none)
        summary["launcher_rejected"] = state.rejected
    summary["wall_s"] = {"total": time.monotonic() - t_wall, "run": wall_run,
                         "per_step_us": wall_run / max(summary["steps"], 1) * 1e6}
    # peak resident sets in MB (the kernel's VmHWM): the launcher's after the summary, each node's
    # as last read while it ran (issue 11, item 3: none may grow with the run)
    summary["peak_rss_MB"] = {"launcher": peak_rss_mb(os.getpid()), **state.peak_mb}
    # each node's CPU over the run's phase (from the go to the plant's report), milliseconds
    summary["cpu_ms"] = cpu_between(state.cpu_at_go, state.cpu_at_end)
    shutil.rmtree(logdir, ignore_errors=True)
    return summary


def peak_rss_mb(pid: int) -> float | None:
    """A process's peak resident set in MB (``VmHWM`` of ``/proc/PID/status``; None when gone).

    Not ``ru_maxrss``: Linux carries the parent's high-water mark over fork and exec, so a node
    started by the launcher would report at least the launcher's.
    """
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            for line in f:
                if line.startswith(b"VmHWM:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def thread_cpu_ns(pid: int) -> tuple[int, dict[int, int]] | None:
    """CPU time each thread of a process has used so far: ``(pid, {tid: ns})``.

    The first field of each thread's ``/proc/PID/task/TID/schedstat`` (the scheduler's time on
    a CPU, to the nanosecond). A node's main thread (tid = pid) runs its Python loop; the others
    are Zenoh's runtime (network.session.RUNTIME) and the node's watchdogs. None when the
    process is gone, when its main thread could not be read, or when the kernel keeps no
    schedstat (or there is no ``/proc``).
    """
    threads: dict[int, int] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat", "rb") as f:
                threads[int(tid)] = int(f.read().split()[0])
        except (FileNotFoundError, ProcessLookupError):  # a thread (or the process) that ended meanwhile
            continue
        except (OSError, ValueError, IndexError):
            return None
    return (pid, threads) if pid in threads else None


def cpu_between(before: dict, after: dict) -> dict[str, dict[str, float]]:
    """Per process, the CPU milliseconds of its main thread and of its other threads from ``before`` to ``after``.

    Both map a name to :func:`thread_cpu_ns`; a name missing from either (or None) is left out.
    A thread is counted from ``before`` (or from its start, when it started after) to
    ``after``; what a thread that ended in between used is not in ``after``, and is left out.
    """
    out = {}
    for name, b in before.items():
        a = after.get(name)
        if a is None or b is None:
            continue
        pid, now = a
        then = b[1]
        other = sum(ns - then.get(tid, 0) for tid, ns in now.items() if tid != pid)
        out[name] = {"main": (now[pid] - then[pid]) / 1e6, "other": other / 1e6}
    return out


STOP_WAIT_S = 10.0  # after a signal: how long the nodes have to end and the recorder to close the file


def _stop_nodes(session, keys: Keys, procs: dict, exc: BaseException) -> None:
    """SIGINT or SIGTERM of a running ``ncs run``: abort the nodes and wait for them, bounded.

    The recorder takes the plant's last telemetry and the shim's last hops, writes that the
    run was stopped and at which step, and finishes the file (its summary section and footer):
    the recording reads whole (``ncs verify``: "stopped at step N"). Killing the nodes at once,
    as before, cut the file in the middle of a record. A second signal ends the wait (the
    caller's clean-up then kills what is left).
    """
    name = "SIGTERM" if type(exc).__name__ == "Terminated" else "SIGINT"
    try:
        session.put(keys.control_stop, wire.encode(wire.control("*", verb="abort", reason=f"stopped by {name}")))
        deadline = time.monotonic() + STOP_WAIT_S
        for p in [procs[n] for n in ("recorder", *[n for n in procs if n != "recorder"]) if n in procs]:
            while p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
    except (zenoh.ZError, KeyboardInterrupt):
        pass  # a second signal, or the session already closed: the caller kills what is left


def _remove_unstarted(procs: dict, recording: Path) -> None:
    """After a failed start-up: stop the nodes and remove the recording, which holds no step."""
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait(timeout=5)
    recording.unlink(missing_ok=True)


class _Monitor:
    """The launcher's view of a run: readiness, progress, reports, and who to blame."""

    def __init__(self, keys: Keys, procs: dict, logdir: Path, recording: Path) -> None:
        self.keys, self.procs, self.logdir, self.recording = keys, procs, logdir, recording
        self.ready: set[str] = set()
        self.doing: dict[str, str] = {}  # what each node last said it was doing (start-up)
        self.reports: dict[str, dict] = {}
        self.step = 0  # the last step reached: the end of the latest telemetry batch
        self.where: dict[str, dict] = {}  # the nodes' hop counters, as they answered ``where``
        self.rejected = 0  # malformed messages on the keys the launcher reads
        self.limits: wire.RunLimits | None = None  # the run's steps and loggable times (set by the launcher)
        self.queue: queue.Queue | None = None
        self.go_at = 0.0  # when the last go was put
        self._probe_t = time.monotonic()
        self.realtime = False  # set by the launcher: the stall probe runs in real time only
        self._outputs: dict[str, tuple] = {}
        self.peak_mb: dict[str, float] = {}  # each node's peak resident set (VmHWM), as last read
        self._mem_t = 0.0
        # each node's CPU (thread_cpu_ns) at the first go and when the plant has reported: what
        # the run's phase cost each (ncs bench run prints it per transmission)
        self.cpu_at_go: dict[str, tuple[int, dict[int, int]] | None] = {}
        self.cpu_at_end: dict[str, tuple[int, dict[int, int]] | None] = {}

    def sample_memory(self, every_s: float = 0.5) -> None:
        """Read each live node's peak resident set (at most every ``every_s`` seconds)."""
        now = time.monotonic()
        if now - self._mem_t < every_s:
            return
        self._mem_t = now
        for name, p in self.procs.items():
            mb = peak_rss_mb(p.pid)
            if mb is not None:
                self.peak_mb[name] = max(mb, self.peak_mb.get(name, 0.0))

    def _fail(self, node: str, what: str, session=None) -> None:
        if session is not None:
            session.put(self.keys.control_stop, wire.encode(wire.control("*", verb="abort", reason=f"{node} {what}")))
            deadline = time.monotonic() + 5.0
            # the recorder closes the file after the plant's last telemetry; without a recorder,
            # the plant's own exit says its last telemetry is out
            last = self.procs["recorder" if node != "recorder" else "plant"]
            while last.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
        self._drain()  # the plant's last telemetry (sent on abort) says the step reached
        detail = _last_line(self.logdir / f"{node}.err")
        msg = f"{node} {what} at step {self.step}"
        if detail:
            msg += f" ({detail})"
        msg += f"; recording up to the failure: {self.recording}"
        raise RunFailed(msg, node, self.recording)

    def _drain(self) -> None:
        """Take what is queued (telemetry, reports) without waiting: the last step reached."""
        while self.queue is not None:
            try:
                self._take(*self.queue.get_nowait(), None)
            except queue.Empty:
                return

    def _check_procs(self, session, allowed: set[str]) -> None:
        for name, p in self.procs.items():
            code = p.poll()
            if code is not None and name not in allowed:
                if code == 0 and name in self.reports:
                    continue
                if name not in self.reports and self._report_comes(name):
                    continue  # its report says why it ended (the caller reads it next)
                self._fail(name, f"died (exit status {code})", session)

    def _report_comes(self, name: str, grace_s: float = REPORT_GRACE_S) -> bool:
        """Whether the report of a node that has exited arrives within ``grace_s`` (read as it
        comes): a node that ends the run itself (the plant, on a state that is no longer finite)
        exits right after its report, which may still be on its way."""
        deadline = time.monotonic() + grace_s
        while self.queue is not None and name not in self.reports and time.monotonic() < deadline:
            try:
                self._take(*self.queue.get(timeout=0.05), None)
            except queue.Empty:
                pass
        return name in self.reports

    def _take(self, key: str, payload: bytes, bar) -> None:
        rel = key[len(self.keys.root) + 1:]
        try:
            # what the launcher reads is checked as the nodes check theirs: a malformed message
            # is counted and ignored, it never ends the run
            msg = wire.parse(payload)
            kind = "telemetry" if rel == "plant/telemetry" else "report" if rel.endswith("/report") else "control"
            wire.validate(kind, msg, limits=self.limits)
            if kind == "report" and msg["node"] != rel.partition("/")[0]:
                raise MessageError(f"a report of node {msg['node']!r} on {rel}")
        except MessageError:
            self.rejected += 1
            return
        if rel == "control/ready":
            self.ready.add(str(msg["node"]))
        elif rel == "control/status":
            self.doing[str(msg["node"])] = str(msg["data"].get("doing", ""))
        elif rel == "control/where":
            data = msg["data"]
            self.where[str(data.get("who"))] = data.get("progress", {}) if isinstance(data.get("progress"), dict) else {}
        elif kind == "report":
            self.reports[msg["node"]] = msg["data"]
            self.sample_memory(every_s=0.0)  # a node's report is its last message: its peak is reached
        elif kind == "telemetry":
            t1 = max(self.step, int(msg["t1"]))
            if bar is not None:
                bar.update(t1 - self.step)
            self.step = t1

    def blame(self, q: queue.Queue, session, timeout_s: float = 2.0) -> str:
        """Who holds the outstanding transmission when nothing moves (one is in flight at most).

        The launcher is off the link keys: it asks the plant, the shim and the controller for
        their hop counters (``where``; each answers from a thread of its own, so a node whose
        main loop hangs still answers) and compares them. A node that does not answer within
        ``timeout_s`` is the one blamed.
        """
        self.where = {}
        session.put(self.keys.control_stop, wire.encode(wire.control("*", verb=WHERE)))
        deadline = time.monotonic() + timeout_s
        nodes = ("plant", "shim", "controller")
        while not set(nodes) <= set(self.where) and time.monotonic() < deadline:
            try:
                self._take(*q.get(timeout=0.05), None)
            except queue.Empty:
                pass
        silent = [n for n in nodes if n not in self.where]
        if silent:
            return silent[0]
        plant, shim, ctrl = (self.where[n] for n in nodes)
        if plant.get("meas_sent", 0) > shim.get("uplink_out", 0):
            return "shim"
        if shim.get("uplink_delivered", 0) > ctrl.get("plans_sent", 0):
            return "controller"
        if ctrl.get("plans_sent", 0) > shim.get("downlink_out", 0):
            return "shim"
        return "plant"

    def pending(self) -> dict[str, str | None]:
        """The nodes not ready yet, in start order, and what each last said it was doing."""
        return {n: self.doing.get(n) for n in ORDER if n not in self.ready}

    def wait_ready(self, q: queue.Queue, timeout_s: float, progress: bool = False) -> None:
        """Until every node is ready; progress on stderr if asked; :class:`RunFailed` on time-out.

        The time-out names the nodes not ready and what they last said they were doing (the
        slow one first: a node doing something before one merely waiting for its peers).
        """
        t0 = time.monotonic()
        shown = 0.0
        self.queue = q
        try:
            while not set(ORDER) <= self.ready:
                try:
                    self._take(*q.get(timeout=0.05), None)
                except queue.Empty:
                    pass
                for name, p in self.procs.items():
                    code = p.poll()
                    if code is not None:
                        detail = _last_line(self.logdir / f"{name}.err")
                        if code == EXIT_USAGE and not _port_taken(self.logdir):
                            raise NodeInputError(detail or f"{name} refused its input (exit status {code})",
                                                 name)
                        raise RunFailed(f"{name} exited during start-up (exit status {code})"
                                        + (f": {detail}" if detail else ""), name, None)
                now = time.monotonic()
                if now - t0 > timeout_s:
                    pending = self.pending()
                    slow = sorted(pending, key=lambda n: _IDLE_PHASES.index(pending[n])
                                  if pending[n] in _IDLE_PHASES else -1)
                    what = ", ".join(f"{n} ({pending[n] or 'no word from it'})" for n in slow)
                    raise RunFailed(f"start-up timed out after {timeout_s:g} s (--startup-timeout-s): "
                                    f"not ready: {what}", slow[0], None)
                if progress and now - t0 >= 1.0 and now - shown >= 1.0:
                    shown = now
                    line = f"ncs run: {startup_progress(self.pending(), now - t0)}"
                    width = shutil.get_terminal_size().columns - 1  # one line, or \r cannot redraw it
                    print(f"\r{line[:width]}\x1b[K", end="", file=sys.stderr, flush=True)
        finally:
            if shown:
                print("\r\x1b[K", end="", file=sys.stderr, flush=True)

    def stalled(self, q: queue.Queue, session, watchdog_s: float) -> tuple[str, str] | None:
        """(node, why) for a controller or shim that stalls while the run moves on, else None.

        In real time the plant does not wait for answers (it applies its fallback), so telemetry
        keeps flowing while a stopped controller answers nothing. Every ``watchdog_s`` the
        launcher asks the nodes ``where`` they are (:meth:`blame`): a node that does not answer
        is stalled, and so is one that owes messages (the controller: measurements delivered and
        not answered; the shim: messages taken and not passed on) without having passed any on
        since the previous probe.
        """
        now = time.monotonic()
        if now - self._probe_t < watchdog_s:
            return None
        self._probe_t = now
        timeout = min(2.0, watchdog_s)
        node = self.blame(q, session, timeout_s=timeout)
        if node not in self.where:
            return node, f"hung (no answer to the launcher within {timeout:g} s)"
        plant, shim, ctrl = (self.where.get(n, {}) for n in ("plant", "shim", "controller"))
        owes = {"controller": (shim.get("uplink_delivered", 0) > ctrl.get("plans_sent", 0), ctrl.get("plans_sent", 0)),
                "shim": (plant.get("meas_sent", 0) > shim.get("uplink_out", 0)
                         or ctrl.get("plans_sent", 0) > shim.get("downlink_out", 0),
                         (shim.get("uplink_out", 0), shim.get("downlink_out", 0)))}
        for name, (owing, out) in owes.items():
            before, self._outputs[name] = self._outputs.get(name), out
            if owing and before == out:
                return name, f"hung (messages waiting on it, none answered for {watchdog_s:g} s)"
        return None

    def go(self, session) -> None:
        """Tell the plant to start (again every :data:`GO_REPEAT_S` until it says it runs:
        :meth:`follow`)."""
        if not self.cpu_at_go:
            self.cpu_at_go = {name: thread_cpu_ns(p.pid) for name, p in self.procs.items()}
        session.put(self.keys.control_go, wire.encode(wire.control("plant", verb="go")))
        self.go_at = time.monotonic()

    def plant_running(self) -> bool:
        """Whether the plant has said it runs, or anything of the run has come (telemetry, a report)."""
        return self.doing.get("plant") == RUNNING or self.step > 0 or bool(self.reports)

    def follow(self, q: queue.Queue, session, watchdog_s: float, bar) -> None:
        self.queue = q
        last = time.monotonic()
        stopping = False
        running = False
        while "recorder" not in self.reports:
            try:
                self._take(*q.get(timeout=0.05), bar)
                last = time.monotonic()
            except queue.Empty:
                pass
            if not running:
                # a go put before this session knew the plant's subscriber (their declarations
                # can come after the plant's ready) reaches nobody: repeat it until the plant
                # says it runs (seen once in CI: "plant hung at step 0" after every node was ready)
                running = self.plant_running()
                if not running and time.monotonic() - self.go_at >= GO_REPEAT_S:
                    self.go(session)
            if not stopping and "plant" in self.reports:
                stopping = True
                # the plant waits for its stop: every node is still there to be read
                self.cpu_at_end = {name: thread_cpu_ns(p.pid) for name, p in self.procs.items()}
                if self.reports["plant"].get("aborted"):
                    self._fail("plant", f"stopped: {self.reports['plant']['aborted']}", session)
                for node in ("controller", "shim"):
                    session.put(self.keys.control_stop, wire.encode(wire.control(node, verb="stop")))
                last = time.monotonic()
            self._check_procs(session, allowed=set())
            self.sample_memory()
            # real time only: in virtual time the plant waits, so a stall stops all progress
            stalled = None if stopping or not self.realtime else self.stalled(q, session, watchdog_s)
            if stalled is not None:
                self._fail(*stalled, session)
            if time.monotonic() - last > watchdog_s:
                node = self.blame(q, session) if not stopping else next(
                    (n for n in ("controller", "shim", "recorder") if n not in self.reports), "recorder")
                self._fail(node, f"hung (no progress for {watchdog_s:g} s)", session)

    def wait_exits(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for name, p in self.procs.items():
            try:
                code = p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
                raise RunFailed(f"{name} did not exit after the run (killed)", name, self.recording) from None
            if code != 0:
                self._fail(name, f"exited with status {code} after the run", None)
