"""``ncs play``: a recording back onto Zenoh, or a live controller tested against it.

Exit status: 0 played / matched; 1 a controller test that failed (divergence, no answer in
time, rejected answers); 2 bad input (older format, no file, unreachable endpoint); 130 on
Ctrl-C. docs/wire-contract.md describes what a controller under test must do.
"""

from __future__ import annotations

import argparse
import json
import sys

from controller.errors import UsageError
from network.session import add_session_args, session_from_args, wait_for_peers


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``play`` verb."""
    p = subparsers.add_parser("play", help="play a recording back over zenoh, or test a live controller against it",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("--run-id", default=None, help="publish under ncs/<ID>/ (default: the recorded run id)")
    p.add_argument("--keys", choices=("uplink", "downlink", "all"), default="all", help="which messages (default all)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rate", type=float, default=1.0, help="wall time = recorded time / R (default 1)")
    g.add_argument("--fast", action="store_true", help="no pacing: as fast as the subscribers take them")
    p.add_argument("--loop", action="store_true", help="start over at the end until Ctrl-C")
    p.add_argument("--wait-peers", type=int, default=None, metavar="K",
                   help="wait for K zenoh peers before playing (default: 1 with --connect, else 0)")
    p.add_argument("--wait-for", default="", metavar="NODES",
                   help="wait until these nodes of the run are up (their liveliness tokens), e.g. recorder")
    p.add_argument("--test-controller", action="store_true",
                   help="send the recorded deliveries to a live controller and compare its plans")
    p.add_argument("--tolerance", type=float, default=0.0, help="tolerance on floats: |a - b| <= T max(1, |b|), absolute below 1, relative above (default 0: exact)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="per answer (default 10)")
    p.add_argument("--startup-timeout-s", type=float, default=300.0,
                   help="self-test: the controller node's design and ready (default 300)")
    p.add_argument("--controller-factory", default=None, metavar="SPEC",
                   help="self-test: the controller node builds MODULE:CALLABLE or FILE.py:CALLABLE, as the run's "
                        "`ncs run --controller-factory` did (a run made so is self-tested only with one)")
    p.add_argument("--json", action="store_true", help="controller test: the counts as JSON")
    add_session_args(p)
    p.set_defaults(func=cmd_play)


def cmd_play(args: argparse.Namespace) -> int:
    """Run ``ncs play``; the exit status."""
    from network import play as player

    if args.tolerance < 0:
        raise UsageError("--tolerance: must be >= 0")
    loaded = player.load(args.recording)
    for note in loaded.notes:
        print(f"ncs play: note: {note}", file=sys.stderr)
    if args.controller_factory and not (args.test_controller and not args.connect):
        raise UsageError("--controller-factory: only for the self-test (--test-controller without --connect)")
    if args.test_controller:
        from network.nodes.runtime import caller_factory

        res = player.test_controller(loaded, connect=args.connect or None, run_id=args.run_id,
                                     tolerance=args.tolerance, timeout_s=args.timeout_s,
                                     startup_timeout_s=args.startup_timeout_s, cfg=args.cfg,
                                     peers_timeout_s=args.peers_timeout_s,
                                     factory=caller_factory(args.controller_factory))
        if args.json:
            print(json.dumps(res.as_json()))
        if res.timed_out:
            extra = f"; {res.rejected} answers rejected ({res.notes[0]})" if res.rejected else ""
            print(f"ncs play: FAILED: {res.timeout}{extra}", file=sys.stderr)
        elif res.first_divergence is not None:
            print(f"ncs play: DIVERGED: {res.first_divergence.line()}", file=sys.stderr if args.json else sys.stdout)
        elif res.rejected:
            print(f"ncs play: FAILED: {res.rejected} answers rejected ({res.notes[0]})", file=sys.stderr)
        elif not args.json:
            print(f"ncs play: OK: {res.matched} of {res.measurements} plans match"
                  f" (max abs diff {res.max_abs_diff:.3g}, tolerance {args.tolerance:g})")
        return 0 if res.ok else 1
    session = session_from_args(args)
    try:
        peers = args.wait_peers if args.wait_peers is not None else (1 if args.connect else 0)
        if peers:
            wait_for_peers(session, peers, args.peers_timeout_s, "ncs play")
            import time
            time.sleep(player.SUBSCRIBE_GRACE_S)
        if args.wait_for:
            from network.keys import Keys
            from network.nodes.startup import wait_alive

            wait_alive(session, Keys(args.run_id or loaded.run_id),
                       [n for n in args.wait_for.split(",") if n], args.peers_timeout_s * 3, node="play")
        tty = sys.stderr.isatty()

        def progress(done: int, total: int) -> None:
            if tty and (done == total or done % 50 == 0):
                print(f"\rncs play: {done}/{total} messages", end="" if done < total else "\n",
                      file=sys.stderr, flush=True)

        n = player.play(loaded, session, run_id=args.run_id, keys=args.keys, rate=args.rate, fast=args.fast,
                        loop=args.loop, progress=progress)
    finally:
        session.close()
    print(f"ncs play: {n} messages played")
    return 0
