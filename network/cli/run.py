"""CLI verbs of the co-simulation: ``ncs run``, ``ncs node`` (its benchmark: ``ncs bench run``)."""

from __future__ import annotations

import argparse
import json
import sys


def _network_overrides(args: argparse.Namespace) -> dict:
    """Flags over the scenario's [network] table (explicit flag > scenario > defaults)."""
    net: dict = {}
    if args.network_json:
        try:
            net.update(json.loads(args.network_json))
        except json.JSONDecodeError as exc:
            from controller.errors import UsageError

            raise UsageError(f"--network-json: not JSON ({exc})") from None
    for flag, key in (("delay_ms", "delay_ms"), ("jitter_ms", "jitter_ms"), ("loss", "loss"),
                      ("loss_model", "loss_model"), ("fallback", "fallback"),
                      ("resend_timeout_ms", "resend_timeout_ms"), ("compensate_steps", "compensate_steps")):
        v = getattr(args, flag)
        if v is not None:
            net[key] = v
    if args.delays_ms:
        net["delays_ms"] = [float(v) for v in args.delays_ms.split(",") if v.strip()]
    return net


def _cmd_run(args: argparse.Namespace) -> int:
    from controller.errors import UsageError
    from network.launcher import RunConfig, RunFailed, run
    from network.session import SessionError

    if not args.startup_timeout_s > 0:
        raise UsageError(f"--startup-timeout-s: must be > 0, got {args.startup_timeout_s:g}")
    live = live_target(args.rerun) if args.rerun else None
    node_args = {"recorder": ["--rerun", live]} if live else {}
    cfg = RunConfig(scenario=args.scenario, seed=args.seed, steps=args.steps, run_id=args.run_id,
                    out=args.out, network=_network_overrides(args), realtime=args.realtime,
                    period_ms=args.period_ms, controller_factory=args.controller_factory,
                    watchdog_s=args.watchdog_s, startup_s=args.startup_timeout_s,
                    progress=not args.json and sys.stderr.isatty(), overwrite=args.overwrite,
                    min_free_mb=args.min_free_mb, pin=args.pin == "auto", node_args=node_args)
    try:
        summary = run(cfg)
    except (ValueError, SessionError) as exc:
        raise UsageError(str(exc)) from None
    except RunFailed as exc:
        print(f"ncs run: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary))
    else:
        t = summary["transmissions"]
        print(f"{summary['scenario']} seed {summary['seed']}: Jp {summary['Jp']:.4f}, "
              f"{summary['solves']} solves, avg sampling period {summary['avg_sampling_period']:.4f}, "
              f"{summary['constraint_violations']} constraint violations")
        for link in ("uplink", "downlink"):
            c = t[link]
            print(f"  {link:8s} sent {c['sent']}, delivered {c['delivered']}, dropped {c['dropped']}, "
                  f"late {c['late']}, {c['bytes']} bytes")
        n = summary["network"]
        print(f"  late plans {n['late_plans']}, fallback steps {n['fallback_steps']} ({n['fallback']}), "
              f"resends {n['resends']}")
        rejected = {k: v for k, v in (n.get("rejected") or {}).items() if v}
        if rejected or summary.get("launcher_rejected"):
            counts = {**rejected, **({"launcher": summary["launcher_rejected"]} if summary.get("launcher_rejected")
                                     else {})}
            print("  rejected messages: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
            for r in summary.get("rejections", [])[:5]:
                print(f"    {r['node']}: {r['key']}: {r['error'][:160]}")
        print(f"  recording: {summary['recording']}")
    if args.strict:
        faults = strict_faults(summary)
        if faults:
            print(f"ncs run: --strict: {'; '.join(faults)}", file=sys.stderr)
            return 1
    return 0


def live_target(text: str) -> str | None:
    """``--rerun``'s value for the recorder node (:func:`recordings.live_rerun.parse_target`):
    a save file made absolute (the node resolves nothing against the caller's directory), and
    ``spawn`` done here, where its failure is seen: the viewer started (or found) on
    127.0.0.1:9876 and the recorder told to connect to it. A viewer that does not start is a
    warning, and the run goes on without the live view (None).

    Parameters
    ----------
    text : str
        ``spawn``, ``connect``, ``connect=ADDR`` or ``save=FILE.rrd``.

    Returns
    -------
    str or None

    Raises
    ------
    UsageError
        Any other value.
    """
    from pathlib import Path

    from controller.errors import UsageError
    from recordings.live_rerun import parse_target, spawn_viewer

    try:
        target = parse_target(text)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if target.kind == "save":
        return f"save={Path(target.where).resolve()}"
    if target.kind == "spawn":
        try:
            return f"connect={spawn_viewer()}"
        except (RuntimeError, OSError) as exc:
            print(f"ncs run: warning: --rerun spawn: {exc}; the run goes on without the live view", file=sys.stderr)
            return None
    return text


def strict_faults(summary: dict) -> list[str]:
    """What makes a completed run fail ``ncs run --strict``: violations, infeasible solves,
    deadline misses (0 when the summary does not count them) and divergence.

    Parameters
    ----------
    summary : dict
        The run summary (:func:`network.launcher.run`).

    Returns
    -------
    list of str
        One phrase per fault, empty for a clean run.
    """
    out = []
    for key, what in (("constraint_violations", "constraint violations"), ("infeasible_solves", "infeasible solves"),
                      ("deadline_misses", "deadline misses")):
        value = summary.get(key) or 0
        if isinstance(value, dict):  # counted per node or per link
            value = sum(v for v in value.values() if isinstance(v, (int, float)))
        if value:
            out.append(f"{value:g} {what}")
    if summary.get("diverged"):
        out.append("the state diverged (left X and did not come back)")
    return out


def _cmd_node(args: argparse.Namespace) -> int:
    from network.nodes import exit_node_process, node_main

    exit_node_process(node_main(args))
    return 0  # not reached


def register(sub: argparse._SubParsersAction) -> None:
    from network.nodes.startup import STARTUP_TIMEOUT_S

    p = sub.add_parser("run", help="co-simulate over Zenoh: plant, controller, shim, recorder as processes")
    p.add_argument("scenario", help="built-in scenario name or TOML file (paths: from the current directory)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--run-id", default=None, help="default <scenario>-s<seed>")
    p.add_argument("--out", default="runs", help="directory of the recording (default: runs)")
    p.add_argument("--delay-ms", type=float, default=None, help="constant delay per link")
    p.add_argument("--jitter-ms", type=float, default=None, help="uniform extra delay in [0, J] per message")
    p.add_argument("--delays-ms", default=None, help="per-message delays, comma-separated (both links)")
    p.add_argument("--loss", type=float, default=None, help="loss probability per message (Bernoulli)")
    p.add_argument("--loss-model", choices=("none", "bernoulli", "gilbert-elliott"), default=None)
    p.add_argument("--fallback", choices=("hold", "zero"), default=None,
                   help="input when no plan covers a step (default: hold the last input)")
    p.add_argument("--resend-timeout-ms", type=float, default=None,
                   help="a lost message is re-sent after this (default: one sampling period)")
    p.add_argument("--compensate-steps", type=int, default=None, metavar="D",
                   help="delay-aware loop (ours, not the thesis): plans start D steps after their "
                        "measurement, from the predicted state (default: the scenario's, else 0 = off)")
    p.add_argument("--network-json", default=None, help="JSON object merged over the scenario's [network]")
    p.add_argument("--realtime", action="store_true", help="run against the wall clock")
    p.add_argument("--period-ms", type=float, default=None, help="real-time step period")
    p.add_argument("--watchdog-s", type=float, default=20.0,
                   help="once the run has begun: no progress for this long = a hung node")
    p.add_argument("--startup-timeout-s", type=float, default=STARTUP_TIMEOUT_S, metavar="S",
                   help="time for every node to be ready, the controller's design included; "
                        f"after it the run fails naming the slow node (default {STARTUP_TIMEOUT_S:g})")
    p.add_argument("--controller-factory", default=None, metavar="SPEC",
                   help="MODULE:CALLABLE or FILE.py:CALLABLE building the controller from the scenario, "
                        "instead of the scenario's own (the recording names it; docs/wire-contract.md)")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 for a completed run with constraint violations, infeasible solves, deadline "
                        "misses or divergence (for CI)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording of the same run id")
    p.add_argument("--min-free-mb", type=float, default=100.0, metavar="MB",
                   help="refuse to start with less free space than this where the recording goes (default 100)")
    p.add_argument("--pin", choices=("auto", "off"), default="auto",
                   help="auto (default): with two CPUs or more, the plant, the shim and the controller "
                        "share one (a transmission crosses them one after the other) and the recorder "
                        "has the others; off: the OS places the nodes")
    p.add_argument("--rerun", default=None, metavar="spawn|connect[=ADDR]|save=FILE.rrd",
                   help="live view: the recorder streams the run to Rerun as it records it, with the "
                        "layout of ncs replay (spawn a viewer, connect to one, default "
                        "rerun+http://127.0.0.1:9876/proxy, or save the stream to a .rrd)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_run)

    from network.nodes import build_node_parser

    pn = sub.add_parser("node", help="run one node by hand (--listen/--connect: nodes on different hosts)")
    build_node_parser(pn)
    pn.set_defaults(func=_cmd_node)
