"""The four node programs: plant, controller, shim, recorder. Each is its own OS process.


Nodes are thin: they decode, call the pure core (plant loop, controller, shim models, MCAP
writer), encode and publish; what they share is :mod:`network.nodes.runtime`.

Virtual time (default): the plant advances freely while no measurement is outstanding; when it
sends one it waits for the answer's fate (the plan, stamped by the shim with its virtual
delivery time, or a drop notice) and applies the plan from the step at which it arrives.
Real time (``--realtime``): the plant steps against the wall clock and the shim holds each
message for its delay.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Callable

import zenoh

from controller.errors import NcsError
from network.nodes.runtime import (EXIT_USAGE, STARTUP, absolute_node_paths, add_run_args, place_process, resolve_run,
                                   start_status)
from network.keys import Keys
from network.session import add_session_args, session_from_args

# -- entry point -----------------------------------------------------------------------------------
# Each node's module and main, imported by the one process that runs it: a shim or a recorder
# does not import the controllers and their solvers (start-up is paid by every run, four times).
NODE_MAINS: dict[str, str] = {
    "plant": "run_plant", "controller": "run_controller", "shim": "run_shim", "recorder": "run_recorder",
}


def node_function(node: str) -> Callable[[argparse.Namespace, zenoh.Session], int]:
    """The main of one node (``network.nodes.<node>.run_<node>``), imported on demand.

    Parameters
    ----------
    node : str
        A key of :data:`NODE_MAINS`.

    Returns
    -------
    callable
        ``main(args, session) -> exit status``.
    """
    return getattr(importlib.import_module(f"network.nodes.{node}"), NODE_MAINS[node])


def build_node_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="ncs node", description="run one node of a co-simulation")
    p.add_argument("node", choices=sorted(NODE_MAINS), help="which node")
    add_run_args(p)
    add_session_args(p)
    return p


def node_main(args: argparse.Namespace) -> int:
    """Run one node; one-line errors: exit 2 for bad input or endpoints, 1 for a failed run.

    Paths on the command line are the caller's (relative to its working directory): they are
    made absolute first. From the session's opening until the node is ready it says what it is
    doing on ``control/status`` (:mod:`network.nodes.startup`).
    """
    absolute_node_paths(args)
    STARTUP.configure(args.startup_timeout_s, args.parent_pid, getattr(args, "credentials", None))
    try:
        if not args.startup_timeout_s > 0:
            raise ValueError(f"--startup-timeout-s: must be > 0, got {args.startup_timeout_s:g}")
        resolve_run(args)  # bad scenario or network table: fail before touching the network
        keys = Keys(args.run_id)
        place_process(args.cpus)  # before the session: its threads inherit it
        session = session_from_args(args)
    except (NcsError, ValueError) as exc:
        print(f"ncs node {args.node}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    start_status(session, keys, args.node)
    try:
        return node_function(args.node)(args, session)
    except NcsError as exc:
        print(f"ncs node {args.node}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    finally:
        if not session.is_closed():
            session.close()


def exit_node_process(code: int) -> None:
    """End a node process at once, once its session is closed and its output flushed.

    Interpreter finalisation with Zenoh's native threads and the inbox watchdog still alive
    aborted a node now and then under load ("FATAL: exception not rethrown", SIGABRT) after
    it had finished its work; ``os._exit`` skips that finalisation (nothing is left to clean
    up: the recording is closed and the session too).
    """
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

