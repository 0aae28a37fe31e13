"""A node's start-up: what it is doing, the ready handshake, the wait for the others.

From a node process' start until its run begins, no idle watchdog applies (the controller
designs itself before it says ready, which can take minutes for a user's system); the start-up
is bounded by ``--startup-timeout-s`` instead and, for a node started by the launcher, by the
launcher being alive. Meanwhile each node says what it is doing on ``control/status`` about once
a second, which the launcher shows on its terminal (``controller designing ... 12 s``) and names
when the start-up times out. Control messages are not recorded.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import zenoh

from network import messages as wire
from network.keys import Keys
from network.messages import MessageError
from network.security import CREDENTIALS_FILE
from network.session import PEERS_TIMEOUT_S, SessionError, wait_for_peers
from network.zenoh_log import refusals_note

EXIT_FAILED = 1
STARTUP_TIMEOUT_S = 600.0
STATUS_PERIOD_S = 1.0


class StartUp:
    """A node's start-up: from the process' start until the run begins.

    One per node process (:data:`STARTUP`). ``phase`` says what the node is doing
    (``starting``, ``designing``, ``waiting for peers``, ``ready``); the launcher hears it on
    ``control/status`` (:func:`start_status`), shows it and names it when the start-up times
    out. Until the run begins no idle watchdog applies: the start-up is bounded by
    ``timeout_s`` and, when ``parent_pid`` is set (the launcher's PID), by that parent being
    alive.

    Parameters
    ----------
    timeout_s : float
        ``--startup-timeout-s``.
    parent_pid : int or None
        ``--parent-pid`` (set by the launcher).
    credentials : str or None
        ``--credentials DIR`` of a node started by a launcher: removed when the launcher is gone.
    """

    def __init__(self, timeout_s: float = STARTUP_TIMEOUT_S, parent_pid: int | None = None,
                 credentials: str | None = None) -> None:
        self.t0 = time.monotonic()
        self.timeout_s, self.parent_pid, self.credentials = float(timeout_s), parent_pid, credentials
        self.phase = "starting"
        self.ready = False

    def configure(self, timeout_s: float, parent_pid: int | None = None, credentials: str | None = None) -> None:
        """Set the limits from the node's command line (the clock keeps running from the start)."""
        self.timeout_s, self.parent_pid = float(timeout_s), parent_pid
        self.credentials = credentials if parent_pid is not None else None

    @contextlib.contextmanager
    def doing(self, phase: str) -> Iterator[None]:
        """Say ``phase`` (e.g. ``designing``) while the block runs, then what was said before."""
        before, self.phase = self.phase, phase
        try:
            yield
        finally:
            self.phase = before

    def elapsed_s(self) -> float:
        """Seconds since the node process began its start-up."""
        return time.monotonic() - self.t0

    def remaining_s(self) -> float:
        """Seconds left before the start-up times out (at least 0)."""
        return max(0.0, self.timeout_s - self.elapsed_s())

    def launcher_gone(self) -> str | None:
        """Why the node must end because its launcher is gone (start-up or run), or None.

        The nodes of one run keep each other busy, so no idle watchdog fires when only the
        launcher died (killed, SIGKILL): without this check they ran the rest of the run.
        """
        if self.parent_pid is not None and os.getppid() != self.parent_pid:
            self.remove_credentials()
            return f"the launcher (PID {self.parent_pid}) is gone"
        return None

    def remove_credentials(self) -> None:
        """Remove the run's credentials directory, which a launcher that is gone cannot remove.

        Only the launcher's own kind of directory (``ncs-<run>-cred-*`` holding the credentials
        file) is removed: the sessions are open, and nothing reads it again. A SIGKILL of the
        launcher left its passwords on disk (issue 28); whichever node sees it gone first
        removes them.
        """
        d = self.credentials
        if d is None:
            return
        self.credentials = None
        path = Path(d)
        if path.name.startswith("ncs-") and "-cred-" in path.name and (path / CREDENTIALS_FILE).is_file():
            shutil.rmtree(path, ignore_errors=True)

    def given_up(self) -> str | None:
        """Why the start-up must end now (time-out, launcher gone), or None."""
        gone = self.launcher_gone()
        if gone is not None:
            return gone + " during start-up"
        if self.elapsed_s() > self.timeout_s:
            return (f"the run did not begin within {self.timeout_s:g} s "
                    f"(--startup-timeout-s; {self.phase} when it ran out)")
        return None


STARTUP = StartUp()

# What the plant says on ``control/status`` once it has the launcher's go (its run has begun).
RUNNING = "running"


def status_message(node: str) -> bytes:
    """The ``control/status`` message: what ``node`` is doing and for how long it has."""
    return wire.encode(wire.control(node, verb="status", doing=STARTUP.phase,
                                    for_s=round(STARTUP.elapsed_s(), 1), pid=os.getpid()))


def start_status(session: zenoh.Session, keys: Keys, node: str) -> threading.Thread:
    """Until the node is ready: say what it is doing about once a second; end a stuck start-up.

    A node that has not said ready when its start-up gives up (:meth:`StartUp.given_up`)
    prints one line and exits with :data:`EXIT_FAILED` (its main thread may be deep in a
    design that cannot be interrupted; it holds nothing that needs closing yet).
    """
    def beat() -> None:
        while not STARTUP.ready:
            reason = STARTUP.given_up()
            if reason is not None:
                print(f"ncs node {node}: error: {reason}", file=sys.stderr, flush=True)
                os._exit(EXIT_FAILED)
            try:
                session.put(keys.root + "/control/status", status_message(node))
            except zenoh.ZError:
                return  # the session is closed: the node is ending anyway
            for _ in range(int(STATUS_PERIOD_S / 0.05)):
                if STARTUP.ready:
                    return
                time.sleep(0.05)

    thread = threading.Thread(target=beat, name=f"{node}-status", daemon=True)
    thread.start()
    return thread


def startup_progress(pending: dict[str, str | None], elapsed_s: float) -> str:
    """The launcher's start-up progress line, e.g. ``controller designing ... 12 s``.

    Parameters
    ----------
    pending : dict of str to str or None
        The nodes not ready yet and what each last said it was doing (None: not heard yet).
    elapsed_s : float
        Seconds since the start-up began.
    """
    what = ", ".join(f"{node} {doing or 'starting'}" for node, doing in pending.items())
    return f"{what} ... {elapsed_s:.0f} s"


_TOKENS: list = []  # liveliness tokens live as long as the node's session


def announce_ready(session: zenoh.Session, keys: Keys, node: str, args: argparse.Namespace) -> None:
    """Say ``ready`` (to the launcher) and hold a liveliness token (for nodes started by hand).

    ``--peers K`` first waits for K connected peers, up to ``--peers-timeout-s`` (a check of
    the endpoints: the peers' sessions open at their start, before any design). A node other
    than the plant with ``--start-after NODES`` (started by hand) then waits for those nodes'
    tokens before declaring its own; the plant waits after (it starts the run).
    """
    if args.peers:
        STARTUP.phase = "waiting for peers"
        wait_for_peers(session, args.peers, getattr(args, "peers_timeout_s", PEERS_TIMEOUT_S), node)
    after = [n for n in (args.start_after or "").split(",") if n]
    if after and node != "plant":
        # started by hand: hold the token only once the nodes this one sends to are known to
        # it. A token arrives over the same link as, and after, the subscribers its node
        # declared before it, so the plant's --start-after then implies that every node it
        # waits for knows its peers' subscribers. Without this a node whose link to the
        # recorder came up late put its first messages to nobody (seen in CI across two
        # namespaces: the recorder missed the design and the first plan).
        STARTUP.phase = "waiting for " + ",".join(after)
        wait_alive(session, keys, after, node=node)
    _TOKENS.append(session.liveliness().declare_token(f"{keys.root}/alive/{node}"))
    session.put(keys.control_ready, wire.encode(wire.control(node, verb="ready", pid=os.getpid())))
    STARTUP.phase, STARTUP.ready = "ready", True


def wait_alive(session: zenoh.Session, keys: Keys, nodes: list[str], timeout_s: float | None = None,
               node: str = "plant") -> None:
    """Block until every node in ``nodes`` holds its liveliness token (already or later).

    Parameters
    ----------
    session : zenoh.Session
    keys : Keys
    nodes : list of str
        The nodes to wait for (``--start-after``).
    timeout_s : float or None
        Default: what is left of the start-up time-out (``--startup-timeout-s``), since the
        controller says it is alive only once it has designed itself.
    node : str
        The waiting node, for the messages.

    Raises
    ------
    SessionError
        A node not up in time; the message says what it was doing when last heard of
        (its ``control/status``), or that it was never heard of.
    """
    limit_s = STARTUP.timeout_s if timeout_s is None else timeout_s  # as the user set it
    timeout_s = STARTUP.remaining_s() if timeout_s is None else timeout_s
    seen: set[str] = set()
    doing: dict[str, str] = {}
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cond:
                seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
                cond.notify_all()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            msg = wire.parse(sample.payload.to_bytes())
        except MessageError:
            return
        doing[str(msg.get("node"))] = str(msg.get("data", {}).get("doing", ""))

    sub = session.liveliness().declare_subscriber(f"{keys.root}/alive/*", on_token, history=True)
    sub_status = session.declare_subscriber(keys.root + "/control/status", on_status)
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    show = sys.stderr.isatty()
    shown = 0.0
    with cond:
        while not set(nodes) <= seen:
            now = time.monotonic()
            missing = sorted(set(nodes) - seen)
            if now >= deadline:
                what = ", ".join(f"{n} ({doing[n]})" if n in doing else f"{n} (never heard of)" for n in missing)
                raise SessionError(f"{node}: {what} not up after {limit_s:g} s "
                                   "(--startup-timeout-s; start them first, or check --connect endpoints "
                                   "and --run-id)" + refusals_note())
            if show and now - shown >= 1.0 and now - t0 >= 1.0:
                shown = now
                line = startup_progress({n: doing.get(n) for n in missing}, now - t0)
                print(f"\r{node}: waiting for {line}\x1b[K", end="", file=sys.stderr, flush=True)
            cond.wait(min(deadline - now, 0.1))
    if show and shown:
        print("\r\x1b[K", end="", file=sys.stderr, flush=True)
    sub_status.undeclare()
    sub.undeclare()
