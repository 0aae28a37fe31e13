"""What a step of ``ncs run`` costs: against ``simulate`` and a raw Zenoh round trip.

``ncs bench run [SCENARIO] [--steps T] [--json]``. Printed, not a timed test; all measured in
the same invocation, on the same machine:

* ``simulate``: wall time per step of :func:`plant.simulation.simulate`, split into steps
  with a solve (a transmission in ``ncs run``) and steps without;
* ``ncs run``: the plant process's wall time per step, split the same way (from the
  recording's ``plant/diag``), zero delay and no loss;
* a raw Zenoh ping-pong between two processes with the session options of ``ncs run``
  (FIFO subscriber, express publisher), for a measurement-sized and a plan-sized payload;
* the same four hops as a transmission (plant, shim, controller, shim, plant) through two
  bare relay processes: the floor of a transmission with no node code at all.

The aim (issue 3): a step without a transmission costs about what it costs in ``simulate``;
a step with one costs no more than three round trips plus the controller's decision.

The ping-pong's far end and the relays are this module run as a child process
(``python -m network.bench.run --pong PORT`` or ``--relay ROLE PORT0 PORT1``), an internal
mechanism, not a command.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _pong(port: int) -> int:
    """The far end of the ping-pong: echo every message until an empty one."""
    from network.session import open_session, publisher, tcp, wait_for_peers

    session = open_session([], [tcp(port)])
    sub = session.declare_subscriber("bench/ping")
    pub = publisher(session, "bench/pong")
    wait_for_peers(session, 1, 10.0, "pong")
    session.put("bench/ready", b"1")
    while True:
        data = sub.recv().payload.to_bytes()
        pub.put(data)
        if not data:
            break
    time.sleep(0.05)
    session.close()
    return 0


def _relay(role: str, port0: int, port1: int) -> int:
    """A bare relay standing for the shim or the controller: no decoding, no work."""
    from network.session import open_session, publisher, tcp, wait_for_peers

    if role == "shim":
        session = open_session([tcp(port1)], [tcp(port0)])
        sub = session.declare_subscriber("bench/tx/**")
        pubs = {"bench/tx/up": publisher(session, "bench/rx/up"), "bench/tx/down": publisher(session, "bench/rx/down")}
        peers = 2
    else:
        session = open_session([], [tcp(port0), tcp(port1)])
        sub = session.declare_subscriber("bench/rx/up")
        pubs = {"bench/rx/up": publisher(session, "bench/tx/down")}
        peers = 2
    wait_for_peers(session, peers, 10.0, role)
    session.put(f"bench/ready/{role}", b"1")
    while True:
        sample = sub.recv()
        data = sample.payload.to_bytes()
        pubs[str(sample.key_expr)].put(data)
        if not data and (role == "controller" or str(sample.key_expr) == "bench/tx/down"):
            break
    time.sleep(0.05)
    session.close()
    return 0


def relay_loop(size: int = 8192, n: int = 1000) -> dict:
    """The floor of one transmission: plant -> shim -> controller -> shim -> plant, bare relays.

    Parameters
    ----------
    size : int
        Payload bytes.
    n : int
        Timed round trips.

    Returns
    -------
    dict
        ``median`` and ``p99`` of the loop, microseconds.
    """
    from network.session import free_port, open_session, publisher, tcp

    p0, p1 = free_port(), free_port()
    session = open_session([tcp(p0)], [])
    sub = session.declare_subscriber("bench/rx/down")
    ready = session.declare_subscriber("bench/ready/*")
    pub = publisher(session, "bench/tx/up")
    root = Path(__file__).resolve().parent.parent
    kids = [subprocess.Popen([sys.executable, "-m", "network.bench.run", "--relay", role, str(p0), str(p1)], cwd=root)
            for role in ("shim", "controller")]
    try:
        ready.recv()
        ready.recv()
        time.sleep(0.2)
        stats = _timed_round_trips(pub, sub, b"x" * size, n)
        pub.put(b"")
        for k in kids:
            k.wait(timeout=10)
    finally:
        for k in kids:
            if k.poll() is None:
                k.kill()
                k.wait(timeout=5)
        session.close()
    return stats


def _timed_round_trips(pub, sub, payload: bytes, n: int) -> dict:
    """Median and p99 (us) of ``n`` put-then-receive round trips, after 100 warm-up ones."""
    for _ in range(100):
        pub.put(payload)
        sub.recv()
    ts = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        pub.put(payload)
        sub.recv()
        ts[i] = time.perf_counter() - t
    return {"median": float(np.median(ts) * 1e6), "p99": float(np.percentile(ts, 99) * 1e6)}


def ping_pong(sizes: tuple[int, ...] = (64, 8192), n: int = 2000) -> dict[int, dict]:
    """Median and p99 round trip (us) between this process and a child, per payload size.

    Parameters
    ----------
    sizes : tuple of int
        Payload sizes, bytes.
    n : int
        Timed round trips per size.

    Returns
    -------
    dict of int to dict
        Size -> ``median`` and ``p99``, microseconds.
    """
    from network.session import free_port, open_session, publisher, tcp

    port = free_port()
    session = open_session([tcp(port)], [])
    sub = session.declare_subscriber("bench/pong")
    ready = session.declare_subscriber("bench/ready")
    pub = publisher(session, "bench/ping")
    child = subprocess.Popen([sys.executable, "-m", "network.bench.run", "--pong", str(port)],
                             cwd=Path(__file__).resolve().parent.parent)
    try:
        ready.recv()
        time.sleep(0.1)
        out = {}
        for size in sizes:
            out[size] = _timed_round_trips(pub, sub, b"x" * size, n)
        pub.put(b"")
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)
        session.close()
    return out


def simulate_steps(scenario: str, steps: int, factory: str | None) -> dict:
    """Per-step wall time of the single-process loop, with and without a solve."""
    from controller.scenario import load_scenario
    from network.nodes.runtime import load_factory
    from plant.simulation import simulate

    scn = load_scenario(scenario)
    ctrl = load_factory(factory)(scn)
    stamps = [time.perf_counter()]
    traj = simulate(scn, steps=steps, controller=ctrl, progress=lambda t: stamps.append(time.perf_counter()))
    dts = np.diff(stamps)
    solved = np.zeros(steps, dtype=bool)
    solved[traj.trigger_times] = True
    solve = np.array(traj.solve_times_s)
    return {"with": float(np.median(dts[solved]) * 1e6), "without": float(np.median(dts[~solved]) * 1e6),
            "decision": float(np.median(solve) * 1e6) if solve.size else 0.0, "solves": int(solved.sum())}


def run_steps(scenario: str, steps: int, factory: str | None) -> dict:
    """Per-step wall time of the plant process of ``ncs run`` (zero delay, no loss)."""
    from network.launcher import RunConfig, run
    from recordings.mcap_io import read_recording

    with tempfile.TemporaryDirectory() as out:
        summary = run(RunConfig(scenario=scenario, steps=steps, out=out, run_id="bench",
                                controller_factory=factory))
        rec = read_recording(summary["recording"])
    diag = next(m.data["data"] for m in rec.on("plant/diag"))
    return {"with": diag["step_us"]["with"]["median"], "without": diag["step_us"]["without"]["median"],
            "with_p99": diag["step_us"]["with"]["p99"], "without_p99": diag["step_us"]["without"]["p99"],
            "per_step": summary["wall_s"]["per_step_us"], "solves": summary["solves"],
            "decision": summary["solve_time_us"]["median"] or 0.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench run``."""
    parser.add_argument("scenario", nargs="?", default="ch2-event", help="scenario (default ch2-event)")
    parser.add_argument("--steps", type=int, default=1000, help="steps of each run (default 1000)")
    parser.add_argument("--controller-factory", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    sim = simulate_steps(args.scenario, args.steps, args.controller_factory)
    net = run_steps(args.scenario, args.steps, args.controller_factory)
    rtt = ping_pong()
    loop = relay_loop()
    out = {"scenario": args.scenario, "steps": args.steps, "simulate_us": sim, "run_us": net, "ping_pong_us": rtt,
           "relay_loop_us": loop}
    if getattr(args, "json", False):
        print(json.dumps(out))
        return 0
    r64, r8k = rtt[64]["median"], rtt[8192]["median"]
    print(f"ncs bench run {args.scenario}, {args.steps} steps (medians, microseconds per step)")
    print(f"  simulate      without a solve {sim['without']:9.1f}   with a solve {sim['with']:9.1f}"
          f"   (decision {sim['decision']:.1f}, {sim['solves']} solves)")
    print(f"  ncs run       without a tx    {net['without']:9.1f}   with a tx    {net['with']:9.1f}"
          f"   (p99 {net['without_p99']:.1f} / {net['with_p99']:.1f}; whole run {net['per_step']:.1f} per step)")
    print(f"  zenoh ping-pong round trip     64 B {r64:7.1f} (p99 {rtt[64]['p99']:.1f})"
          f"   8 KiB {r8k:7.1f} (p99 {rtt[8192]['p99']:.1f})")
    print(f"  bare 4-hop loop plant>shim>controller>shim>plant, 3 processes, 8 KiB: {loop['median']:.1f}"
          f" (p99 {loop['p99']:.1f})")
    budget = 3 * r8k + net["decision"]
    print(f"  target for a step with a tx: 3 round trips (8 KiB) + decision = {budget:.1f}"
          f" -> {'met' if net['with'] <= budget else 'NOT met'} ({net['with']:.1f})")
    print(f"  a step without a tx vs simulate: {net['without'] / max(sim['without'], 1e-9):.2f}x")
    return 0



def _child_main(argv: list[str] | None = None) -> int:
    """The child processes of the measurements: ping-pong's far end or a relay."""
    p = argparse.ArgumentParser(prog="python -m network.bench.run",
                                description="internal: a helper process of `ncs bench run`")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--pong", type=int, metavar="PORT")
    g.add_argument("--relay", nargs=3, metavar=("ROLE", "PORT0", "PORT1"))
    args = p.parse_args(argv)
    if args.pong is not None:
        return _pong(args.pong)
    return _relay(args.relay[0], int(args.relay[1]), int(args.relay[2]))


if __name__ == "__main__":
    sys.exit(_child_main())
