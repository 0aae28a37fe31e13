"""Zenoh connection options in one place (every node and the launcher use these).

Defaults keep everything on loopback and start fast (ECOSYSTEM.md, "Zenoh"): explicit
endpoints only, multicast and gossip scouting off, ``scouting.delay = 0`` so ``open()`` does
not wait for peers that are not up yet, and a short connect retry so the start order of the
processes costs milliseconds, not seconds. Precedence: explicit flag > ``--cfg KEY:VALUE`` >
these defaults.

A session of a secured run (:mod:`network.security`) also carries its role's credentials and
the run's access control: ``--credentials DIR`` (set by ``ncs run``: the run's private
directory of passwords) and ``--tls DIR`` (nodes on several hosts: ``ncs certs DIR``). The
security entries are inserted last: ``--cfg`` cannot loosen them.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import time

from pathlib import Path

import zenoh

from controller.errors import InputError
from network import security as sec
from network.keys import Keys

LOOPBACK = "127.0.0.1"


class SessionError(InputError):
    """A Zenoh session that could not be opened or connected (bad endpoint, port in use)."""

PEERS_TIMEOUT_S = 10.0  # a wait for connected peers: an endpoint check (exit 2 fast), not a start-up wait


def add_session_args(parser: argparse.ArgumentParser) -> None:
    """The connection flags shared by every node: --mode, --listen, --connect, --cfg."""
    g = parser.add_argument_group("zenoh connection")
    g.add_argument("--mode", choices=("peer", "client", "router"), default="peer",
                   help="zenoh session mode (default: peer; 'router' lets this node route for others)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="raw zenoh config entry, VALUE in JSON5, e.g. 'transport/unicast/lowlatency:true'")
    g.add_argument("--peers-timeout-s", type=float, default=PEERS_TIMEOUT_S, metavar="S",
                   help="how long a wait for connected peers (--peers, --wait-peers) may take before "
                        f"it is an unreachable endpoint, exit 2 (default {PEERS_TIMEOUT_S:g})")


def add_security_args(parser: argparse.ArgumentParser) -> None:
    """The flags of a node's credentials: --tls DIR, and the launcher's --credentials DIR."""
    parser.add_argument("--tls", default=None, metavar="DIR",
                        help="TLS with mutual authentication and access control by role (nodes on "
                             "several hosts): DIR holds ca.pem, NODE.pem, NODE.key from `ncs certs`; "
                             "endpoints must be tls/HOST:PORT")
    parser.add_argument("--credentials", default=None, help=argparse.SUPPRESS)
    # set by the launcher: the run's private directory (credentials.json, usrpwd.txt)


def load_credentials(directory: str | Path) -> tuple[sec.Credentials, str]:
    """The credentials of a run's directory and the path of its dictionary file.

    Raises
    ------
    SessionError
        The directory does not hold them (one line).
    """
    d = Path(directory)
    try:
        creds = sec.Credentials.from_json((d / sec.CREDENTIALS_FILE).read_text())
    except OSError as exc:
        raise SessionError(f"--credentials {d}: {exc.strerror or exc}") from None
    except sec.SecurityError as exc:
        raise SessionError(f"--credentials {d}: {exc}") from None
    return creds, str(d / sec.DICTIONARY_FILE)


def node_security(run_id: str, role: str, credentials: str | None = None,
                  tls: str | None = None) -> sec.SessionSecurity | None:
    """The security of a node's session from its flags, or None (an open session, as before).

    Parameters
    ----------
    run_id : str
    role : str
        The node (its user name and certificate).
    credentials : str or None
        ``--credentials DIR``.
    tls : str or None
        ``--tls DIR``: its ``ca.pem``, ``<role>.pem`` and ``<role>.key`` must be readable.

    Raises
    ------
    SessionError
        A missing or unreadable file, an unknown role (one line).
    """
    if credentials is None and tls is None:
        return None
    creds, dictionary = load_credentials(credentials) if credentials is not None else (None, None)
    if tls is not None:
        d = Path(tls).expanduser().resolve()
        for name in (sec.CA_FILE, f"{role}.pem", f"{role}.key"):
            try:
                (d / name).read_bytes()
            except OSError as exc:
                raise SessionError(f"--tls {tls}: cannot read {name} ({exc.strerror or exc}); "
                                   "make the directory with `ncs certs DIR`") from None
        tls = str(d)
    try:
        return sec.session_security(Keys(run_id), role, creds, dictionary, tls)
    except sec.SecurityError as exc:
        raise SessionError(str(exc)) from None


def session_config(listen: list[str], connect: list[str], mode: str = "peer",
                   extra: list[str] = (), security: sec.SessionSecurity | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` with explicit endpoints and scouting off.

    Parameters
    ----------
    listen, connect : list of str
        Endpoints (``tcp/HOST:PORT``; ``tls/HOST:PORT`` with TLS).
    mode : str
        ``peer``, ``client`` or ``router``.
    extra : list of str
        ``--cfg KEY:VALUE`` entries.
    security : SessionSecurity or None
        Credentials and access control (:mod:`network.security`), inserted last.
    """
    if security is not None and security.tls:
        plain = [e for e in (*listen, *connect) if not e.startswith("tls/")]
        if plain:
            raise SessionError(f"--tls: every endpoint must be tls/HOST:PORT, got {', '.join(plain)}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    # retry fast: the peer we connect to may simply not be up yet
    conf.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 1.5}))
    # a listen endpoint that cannot be bound (port in use) must fail open(), not retry forever
    conf.insert_json5("listen/exit_on_failure", "true")
    transport_config(conf)
    for item in extra:
        key, sep, value = item.partition(":")
        if not sep:
            raise SessionError(f"--cfg {item!r}: expected KEY:VALUE (VALUE in JSON5)")
        try:
            conf.insert_json5(key, value)
        except (zenoh.ZError, ValueError) as exc:
            raise SessionError(f"--cfg {item!r}: {exc}") from None
    for key, value in (security.entries if security is not None else ()):
        try:
            conf.insert_json5(key, json.dumps(value))
        except (zenoh.ZError, ValueError) as exc:
            raise SessionError(f"security configuration {key}: {exc}") from None
    return conf


LOWLATENCY_ENV = "NCS_ZENOH_LOWLATENCY"

# Zenoh's runtimes in a process (zenoh-runtime, read from this variable when the first session
# opens): by default five (app, acc, tx, rx with two workers, net), six threads. On two shared
# cores with five processes of a run, all of them are handed over to one application thread:
# the receive, accept and network work about 0.9x the run phase and its CPU, the sends too
# another 0.93x the step, its floor alike (README, "Benchmarks"). With the sends on that
# thread, nothing on it may wait for the application: a subscriber's FIFO that is full makes it
# wait (so a node's inbox is large, network.nodes.runtime.INBOX_CAPACITY), and no callback of
# ours puts to the network (a node answers the launcher's ``where`` from a thread of its own;
# the other callbacks hand samples to a queue or put to their own session). A ZENOH_RUNTIME of
# the user's own is kept.
RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME = ("(tx: (handover: app), rx: (handover: app), acc: (handover: app), net: (handover: app), "
           "app: (worker_threads: 1))")


def transport_config(conf: zenoh.Config) -> None:
    """Zenoh's transport settings (a separate hunk from the connection and security settings).

    With ``NCS_ZENOH_LOWLATENCY=1`` in the environment (inherited by the nodes the launcher
    starts, so every session of a run agrees): the low-latency unicast transport with QoS off
    (``transport/unicast/lowlatency``). It is not the default: it does not fragment, so a
    message larger than a batch (64 KiB; a large system's design message can be) cannot be
    sent, and one bare relay hung once in about ten tries (ECOSYSTEM.md). ``--cfg`` entries
    come after and override it.
    """
    if os.environ.get(LOWLATENCY_ENV, "") not in ("", "0"):
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")


def open_session(listen: list[str], connect: list[str], mode: str = "peer",
                 extra: list[str] = (), security: sec.SessionSecurity | None = None) -> zenoh.Session:
    """An open session; :class:`SessionError` with a one-line reason if it cannot open.

    Parameters
    ----------
    listen, connect : list of str
    mode : str
    extra : list of str
    security : SessionSecurity or None
        See :func:`session_config`.
    """
    conf = session_config(listen, connect, mode, extra, security)
    os.environ.setdefault(RUNTIME_ENV, RUNTIME)  # before the first session: children inherit it
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SessionError(
            f"cannot open zenoh session (listen {listen or '-'}, connect {connect or '-'}): {first}"
        ) from None


def session_from_args(args: argparse.Namespace) -> zenoh.Session:
    """A Zenoh session opened with the connection options of :func:`add_session_args`.

    A node's (``args.node``) with ``--credentials`` or ``--tls`` (:func:`add_security_args`)
    is secured as its role.
    """
    security = None
    if getattr(args, "credentials", None) or getattr(args, "tls", None):
        security = node_security(args.run_id, args.node, args.credentials, args.tls)
    if security is not None and security.tls:
        from network.zenoh_log import watch_handshakes

        watch_handshakes(getattr(args, "node", None), args.listen)  # a refused handshake is said, not waited on
    return open_session(args.listen, args.connect, args.mode, args.cfg, security)


def wait_for_peers(session: zenoh.Session, count: int, timeout_s: float, what: str) -> None:
    """Block until the session has ``count`` peers (or routers), else :class:`SessionError`."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        have = len(info.peers_zid()) + len(info.routers_zid())
        if have >= count:
            return
        if time.monotonic() > deadline:
            from network.zenoh_log import refusals_note

            raise SessionError(
                f"{what}: only {have} of {count} zenoh peers reachable after {timeout_s:g} s "
                "(check --connect endpoints and that the other nodes are running)" + refusals_note()
            )
        time.sleep(0.002)


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on ``host`` that is free right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def tcp(port: int, host: str = LOOPBACK) -> str:
    """The Zenoh TCP endpoint ``tcp/HOST:PORT`` (loopback by default)."""
    return f"tcp/{host}:{port}"


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for control traffic: reliable, blocking on congestion, express (no batching).

    Losses belong to the shim, where they are counted (ECOSYSTEM.md: DROP lost half a stream).
    """
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE, express=True,
    )
