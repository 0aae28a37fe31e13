"""What a step of ``ncs run`` costs: against ``simulate`` and a raw Zenoh round trip.

``ncs bench run [SCENARIO] [--steps T] [--json]``. Printed, not a timed test; all measured in
the same invocation, on the same machine:

* ``simulate``: wall time per step of :func:`plant.simulation.simulate`, split into steps
  with a solve (a transmission in ``ncs run``) and steps without;
* ``ncs run``: the plant process's wall time per step, split the same way (from the
  recording's ``plant/diag``), zero delay and no loss;
* a raw Zenoh ping-pong between two processes with the session options of ``ncs run``
  (FIFO subscriber, express publisher), for a measurement-sized and a plan-sized payload;
* the floor of a transmission: the same hops as in ``ncs run`` (plant, shim, controller,
  shim, plant: the controller's diagnostic attached to its plan, and the shim handing a
  recorder the hops of eight transmissions and their diagnostics in one message), through bare relay
  processes (four processes, this one the plant), with the payload sizes of a run's
  recording and the same session options, and no work at all. It is measured twice, just
  before and just after the run (2000 round trips each), and the ratio is against the median
  of both: on these machines the same relays' median moves by up to a third from one minute
  to the next, so one block of a second is a poor estimate of the floor the run saw. The
  payload sizes come from a short run of the same scenario first (300 steps);
* where the CPU goes: each process's CPU per transmission, its own Python thread and its other
  threads (Zenoh's runtime, watchdogs) apart, over the run's phase (the launcher's
  ``cpu_ms``) and over the floor's round trips. The run's path keeps a CPU busy, so this is
  what its step is made of.

The aims (issue 11): a step with a transmission costs at most 3x the floor; a step without
one at most 2x the same step in ``simulate``; a whole run (start-up and summary included) at
most 6x ``simulate`` of the same steps (read with ``--steps 100000``).

The ping-pong's far end and the relays are this module run as a child process
(``python -m network.bench.run --pong PORT`` or ``--relay ROLE PORT0 PORT1``), an internal
mechanism, not a command.
"""

from __future__ import annotations

import argparse
import json
import os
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
    first = _say_ready(session, sub, "bench/ready")
    while True:
        data = (first or sub.recv()).payload.to_bytes()
        first = None
        pub.put(data)
        if not data:
            break
    time.sleep(0.05)
    session.close()
    return 0


def _relay(role: str, port0: int, port1: int, sizes: tuple[int, ...] = (0, 0, 0, 0, 0)) -> int:
    """A bare relay standing for the shim, the controller or the recorder: no decoding, no work.

    ``sizes`` are the payload sizes of a transmission's four link hops (tx up, rx up, tx down,
    rx down) and of the controller's diagnostic: the shim answers a tx with an rx of the run's
    size and hands the recorder eight transmissions' hops in one message, with the diagnostic
    attached to the plan, as the shim node does (:class:`network.nodes.runtime.HopBatch`); the
    controller answers with a plan-sized payload and a diagnostic-sized attachment; the
    recorder only receives.
    """
    from network.nodes.runtime import HopBatch
    from network.nodes.shim import HOPS_HELD, HOPS_PER_MESSAGE
    from network.session import open_session, publisher, tcp, wait_for_peers

    _, rx_up, tx_down, rx_down, diag_size = sizes
    batch = HopBatch(HOPS_PER_MESSAGE, HOPS_HELD)
    rx_of = {"bench/tx/up": ("bench/rx/up", b"r" * rx_up), "bench/tx/down": ("bench/rx/down", b"r" * rx_down)}
    if role == "shim":
        session = open_session([tcp(port1)], [tcp(port0)])
        sub = session.declare_subscriber("bench/tx/**")
        pubs = {"bench/tx/up": publisher(session, "bench/rx/up"), "bench/tx/down": publisher(session, "bench/rx/down")}
        hops = publisher(session, "bench/hops")
        peers = 3
    elif role == "controller":
        session = open_session([tcp(port1 + 1)], [tcp(port0), tcp(port1)])
        sub = session.declare_subscriber("bench/rx/up")
        pubs = {"bench/rx/up": publisher(session, "bench/tx/down")}
        plan, diag = b"p" * tx_down, b"d" * diag_size
        peers = 3
    else:  # recorder
        session = open_session([], [tcp(port0), tcp(port1), tcp(port1 + 1)])
        sub = session.declare_subscriber("bench/hops")
        peers = 3
    wait_for_peers(session, peers, 10.0, role)
    first = _say_ready(session, sub, f"bench/ready/{role}")
    while True:
        sample, first = first or sub.recv(), None
        data = sample.payload.to_bytes()
        key = str(sample.key_expr)
        if role == "recorder":
            if not data:
                break
            continue
        if role == "shim":
            rx_key, rx = rx_of[key]
            out = rx if data else b""
            pubs[key].put(out)
            if not data:
                hops.put(b"")
                if key == "bench/tx/down":
                    break
                continue
            att = sample.attachment
            parts = [(key, data, 0.0), (rx_key, out, 0.0)]
            if att is not None:
                parts.append(("bench/diag", att.to_bytes(), None))
            packed = batch.add(parts, "uplink" if key == "bench/tx/up" else "downlink")
            if packed is not None:
                hops.put(packed)
        else:
            if data:
                pubs[key].put(plan, attachment=diag)
            else:
                pubs[key].put(b"")
                break
    time.sleep(0.05)
    session.close()
    return 0


def _say_ready(session, sub, key: str, timeout_s: float = 30.0):
    """Say ready on ``key`` until the first sample arrives on ``sub``; that sample.

    A single ``ready`` put right after the peers connect can be lost (the other side's
    subscriber is not yet known to this session): under load that hung the benchmark.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        session.put(key, b"1")
        t = time.monotonic() + 0.1
        while time.monotonic() < t:
            sample = sub.try_recv()
            if sample is not None:
                return sample
            time.sleep(0.002)
    raise SystemExit(f"{key}: nothing received after {timeout_s:g} s")


def _wait_ready(ready, count: int, timeout_s: float = 30.0) -> None:
    """Until ``count`` different keys said ready on the subscriber ``ready`` (repeats ignored)."""
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    while len(seen) < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench: only {len(seen)} of {count} helper processes ready after {timeout_s:g} s")
        sample = ready.try_recv()
        if sample is None:
            time.sleep(0.002)
            continue
        seen.add(str(sample.key_expr))


def relay_loop(size: int = 8192, n: int = 2000, sizes: tuple[int, ...] | None = None) -> dict:
    """The floor of one transmission: the run's hops through bare relays, with the run's payload sizes.

    plant -> shim -> controller -> shim -> plant, the controller's diagnostic attached to its
    plan and the shim handing a recorder eight transmissions' hops with them in one message (as
    in ``ncs run``): four processes (this one is the plant), four puts a round trip and one in
    eight to the recorder, the session options of ``ncs run``, and no work (no decoding, no
    decision, no file).

    Parameters
    ----------
    size : int
        Payload bytes of every hop when ``sizes`` is not given.
    n : int
        Timed round trips.
    sizes : tuple of 5 int, optional
        Bytes of tx up, rx up, tx down, rx down and the controller's diagnostic (median sizes
        in a run's recording).

    Returns
    -------
    dict
        ``median`` and ``p99`` of the loop, microseconds, its ``samples``, the ``sizes`` used,
        and ``cpu_ms``: each process's CPU over the round trips (warm-up included, ``round_trips``
        of them), as the launcher counts a run's (:func:`network.launcher.cpu_between`).
    """
    from network.launcher import cpu_between, thread_cpu_ns
    from network.session import free_port, open_session, publisher, tcp

    # an empty payload is the relays' "stop": a hop of 0 bytes (a sizing run without such a
    # message) is sent as 1 byte
    sizes = tuple(max(1, int(s)) for s in sizes) if sizes is not None else (max(1, size),) * 5
    p0, p1 = free_port(), free_port()
    while p1 + 1 == p0 or not _port_free(p1 + 1):
        p1 = free_port()
    session = open_session([tcp(p0)], [])
    sub = session.declare_subscriber("bench/rx/down")
    ready = session.declare_subscriber("bench/ready/*")
    pub = publisher(session, "bench/tx/up")
    root = Path(__file__).resolve().parent.parent
    kids = [subprocess.Popen([sys.executable, "-m", "network.bench.run", "--relay", role, str(p0), str(p1),
                              "--sizes", *map(str, sizes)], cwd=root)
            for role in ("shim", "controller", "recorder")]
    try:
        _wait_ready(ready, len(kids))
        time.sleep(0.2)
        pids = {"plant": os.getpid(), **{role: k.pid for role, k in zip(("shim", "controller", "recorder"), kids)}}
        cpu0 = {name: thread_cpu_ns(pid) for name, pid in pids.items()}
        stats = _timed_round_trips(pub, sub, b"x" * sizes[0], n)
        cpu = cpu_between(cpu0, {name: thread_cpu_ns(pid) for name, pid in pids.items()})
        pub.put(b"")
        for k in kids:
            k.wait(timeout=10)
    finally:
        for k in kids:
            if k.poll() is None:
                k.kill()
                k.wait(timeout=5)
        session.close()
    return {**stats, "sizes": list(sizes), "cpu_ms": cpu, "round_trips": n + WARM_UP}


def _port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


WARM_UP = 100  # round trips before the timed ones


def _timed_round_trips(pub, sub, payload: bytes, n: int) -> dict:
    """Median and p99 (us) of ``n`` put-then-receive round trips, after 100 warm-up ones.

    ``samples`` holds the round trips themselves (us), for pooling several blocks.
    """
    for _ in range(WARM_UP):
        pub.put(payload)
        sub.recv()
    ts = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        pub.put(payload)
        sub.recv()
        ts[i] = time.perf_counter() - t
    return {"median": float(np.median(ts) * 1e6), "p99": float(np.percentile(ts, 99) * 1e6), "samples": ts * 1e6}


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
        _wait_ready(ready, 1)
        time.sleep(0.1)
        out = {}
        for size in sizes:
            out[size] = _timed_round_trips(pub, sub, b"x" * size, n)
            out[size].pop("samples")
        pub.put(b"")
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)
        session.close()
    return out


def simulate_steps(scenario: str, steps: int, factory: str | None) -> dict:
    """Per-step wall time of the single-process loop, with and without a solve, and its total."""
    from controller.scenario import load_scenario
    from network.nodes.runtime import load_factory
    from plant.simulation import simulate

    t0 = time.perf_counter()
    scn = load_scenario(scenario)
    ctrl = load_factory(factory)(scn)
    stamps = [time.perf_counter()]
    traj = simulate(scn, steps=steps, controller=ctrl, progress=lambda t: stamps.append(time.perf_counter()))
    total = time.perf_counter() - t0
    dts = np.diff(stamps)
    solved = np.zeros(steps, dtype=bool)
    solved[traj.trigger_times] = True
    solve = np.array(traj.solve_times_s)
    return {"with": float(np.median(dts[solved]) * 1e6) if solved.any() else 0.0,
            "without": float(np.median(dts[~solved]) * 1e6) if (~solved).any() else 0.0,
            "decision": float(np.median(solve) * 1e6) if solve.size else 0.0, "solves": int(solved.sum()),
            "total_s": total}


HOP_TOPICS = ("tx/uplink/measurement", "rx/uplink/measurement", "tx/downlink/plan", "rx/downlink/plan",
              "controller/diag")


def run_steps(scenario: str, steps: int, factory: str | None, rerun: str | None = None) -> dict:
    """Per-step wall time of the plant process of ``ncs run`` (zero delay, no loss), and its total.

    The nodes are placed as ``ncs run`` places them (``pin``: the path on one CPU,
    :func:`network.nodes.runtime.node_cpus`); the floor's relays are left to the OS, where bare
    relays are faster.

    ``total_s`` is the launcher's whole :func:`network.launcher.run`: the nodes' start-up (the
    controller's design from the cache), the run and the summary read from the recording.
    ``sizes`` are the median payload bytes of the four hops of a transmission and of the
    controller's diagnostic, in the recording (its first 2000 of each). ``rerun``: the live
    view's target (``ncs run --rerun``), None for none.
    """
    from mcap.reader import make_reader

    from network.launcher import RunConfig, run

    with tempfile.TemporaryDirectory() as out:
        summary = run(RunConfig(scenario=scenario, steps=steps, out=out, run_id="bench",
                                controller_factory=factory, pin=True,  # as ncs run places its nodes
                                node_args={"recorder": ["--rerun", rerun]} if rerun else {}))
        # only what is needed, through the file's index (a long run's recording is large)
        with open(summary["recording"], "rb") as fh:
            reader = make_reader(fh)
            root = "ncs/bench/"
            diag = next(json.loads(m.data)["data"] for _, _, m in reader.iter_messages(topics=[root + "plant/diag"]))
            sizes = []
            for topic in HOP_TOPICS:
                lengths = []
                for _, _, m in reader.iter_messages(topics=[root + topic]):
                    lengths.append(len(m.data))
                    if len(lengths) >= 2000:
                        break
                sizes.append(int(np.median(lengths)) if lengths else 0)
    return {"with": diag["step_us"]["with"]["median"], "without": diag["step_us"]["without"]["median"],
            "with_p99": diag["step_us"]["with"]["p99"], "without_p99": diag["step_us"]["without"]["p99"],
            "per_step": summary["wall_s"]["per_step_us"], "solves": summary["solves"],
            "decision": summary["solve_time_us"]["median"] or 0.0, "total_s": summary["wall_s"]["total"],
            "sizes": sizes,
            "cpu_us": cpu_per_transmission(summary.get("cpu_ms", {}), summary["transmissions"]["uplink"]["sent"])}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ncs bench run``."""
    parser.add_argument("scenario", nargs="?", default="ch2-event", help="scenario (default ch2-event)")
    parser.add_argument("--steps", type=int, default=1000,
                        help="steps of each run (default 1000; the whole-run ratio is read at 100000)")
    parser.add_argument("--controller-factory", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--rerun", default=None, metavar="TARGET",
                        help="measure the live view instead (ncs run --rerun TARGET, e.g. save=/tmp/live.rrd): "
                             "--pairs runs without it and with it, alternating, and their step times")
    parser.add_argument("--pairs", type=int, default=4, help="with --rerun: off/on pairs (default 4)")


def live_view_cost(scenario: str, steps: int, factory: str | None, rerun: str, pairs: int) -> dict:
    """The live view's cost on a run's step: ``pairs`` runs without it and with it, alternating
    (off, on, off, on, ...: the machine's drift falls on both), each :func:`run_steps`.

    Returns
    -------
    dict
        ``off`` and ``on``: per run, the plant's median step with and without a transmission,
        the whole run per step and the recorder's CPU per transmission (microseconds).
    """
    out: dict = {"off": [], "on": []}
    for _ in range(pairs):
        for key, target in (("off", None), ("on", rerun)):
            r = run_steps(scenario, steps, factory, rerun=target)
            rec = r["cpu_us"].get("recorder", {})
            out[key].append({"with": r["with"], "without": r["without"], "per_step": r["per_step"],
                             "recorder_cpu": rec.get("main", 0.0) + rec.get("other", 0.0),
                             "path_cpu": sum(c["main"] + c["other"] for n, c in r["cpu_us"].items() if n in PATH)})
    return out


def _live_main(args: argparse.Namespace) -> int:
    if args.pairs < 1:
        from controller.errors import UsageError

        raise UsageError(f"--pairs: at least 1, got {args.pairs}")
    from network.cli.run import live_target

    res = live_view_cost(args.scenario, args.steps, args.controller_factory, live_target(args.rerun), args.pairs)
    if getattr(args, "json", False):
        print(json.dumps({"scenario": args.scenario, "steps": args.steps, "rerun": args.rerun, **res}))
        return 0
    print(f"ncs bench run {args.scenario} --rerun {args.rerun}: {args.pairs} pairs of runs of {args.steps} steps, "
          "without and with the live view, alternating (microseconds; median [min, max] over the runs)")

    def cell(key: str, what: str) -> str:
        v = np.array([r[what] for r in res[key]])
        return f"{np.median(v):8.1f} [{v.min():.1f}, {v.max():.1f}]"

    for what, label in (("with", "plant step with a tx"), ("without", "plant step without a tx"),
                        ("per_step", "whole run per step"), ("path_cpu", "path CPU per tx"),
                        ("recorder_cpu", "recorder CPU per tx")):
        print(f"  {label:24s} off {cell('off', what)}   on {cell('on', what)}")
    return 0


SIZING_STEPS = 300  # the short run whose recording gives the floor's payload sizes


def floor_around(blocks: list[dict]) -> dict:
    """The floor from relay blocks measured around the run: the median and p99 of all their round trips.

    ``blocks`` are :func:`relay_loop` results; the result has each block's own median too
    (``blocks``), so that a reader sees how far the machine moved during the run.
    """
    pooled = np.concatenate([b["samples"] for b in blocks])
    trips = sum(b["round_trips"] for b in blocks)
    cpu = {name: {part: sum(b["cpu_ms"][name][part] for b in blocks) * 1e3 / trips for part in ("main", "other")}
           for name in blocks[0]["cpu_ms"] if all(name in b["cpu_ms"] for b in blocks)}
    return {"median": float(np.median(pooled)), "p99": float(np.percentile(pooled, 99)),
            "blocks": [b["median"] for b in blocks], "sizes": blocks[0]["sizes"], "cpu_us": cpu}


def cpu_per_transmission(cpu_ms: dict, transmissions: int) -> dict:
    """Each node's CPU of a run (``cpu_ms`` of its summary) per transmission, microseconds."""
    return {name: {part: v * 1e3 / max(transmissions, 1) for part, v in parts.items()} for name, parts in cpu_ms.items()}


PATH = ("plant", "shim", "controller")  # the processes a transmission crosses (one CPU in ncs run)


def _cpu_line(cpu_us: dict) -> str:
    if not cpu_us:
        return "n/a (no per-thread counts on this system)"
    order = (*PATH, "recorder")
    parts = [f"{name} {cpu_us[name]['main']:.0f}+{cpu_us[name]['other']:.0f}" for name in order if name in cpu_us]
    path = sum(c["main"] + c["other"] for name, c in cpu_us.items() if name in PATH)
    total = sum(c["main"] + c["other"] for c in cpu_us.values())
    return f"{', '.join(parts)}; the path (plant + shim + controller) {path:.0f}, all {total:.0f}"


def main(args: argparse.Namespace) -> int:
    """Run the benchmark with the parsed options and print its report; exit status 0."""
    if getattr(args, "rerun", None):
        return _live_main(args)
    sim = simulate_steps(args.scenario, args.steps, args.controller_factory)
    sizes = run_steps(args.scenario, min(args.steps, SIZING_STEPS), args.controller_factory)["sizes"]
    before = relay_loop(sizes=sizes)
    net = run_steps(args.scenario, args.steps, args.controller_factory)
    after = relay_loop(sizes=sizes)
    rtt = ping_pong()
    loop = floor_around([before, after])
    ratios = {"with_tx_vs_floor": net["with"] / max(loop["median"], 1e-9),
              "without_tx_vs_simulate": net["without"] / max(sim["without"], 1e-9),
              "whole_run_vs_simulate": net["total_s"] / max(sim["total_s"], 1e-9)}
    out = {"scenario": args.scenario, "steps": args.steps, "simulate_us": sim, "run_us": net, "ping_pong_us": rtt,
           "relay_loop_us": loop, "ratios": ratios}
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
    a, b, c, d, e = loop["sizes"]
    print(f"  floor: the run's puts (4 a round trip, and 1 in 8 to the recorder) through bare relays, 4 processes (plant>shim>controller>shim>plant, the "
          f"controller's diagnostic attached to its plan, the shim handing a recorder 8 transmissions' hops in one "
          f"message), payloads {a}/{b}/{c}/{d} B + {e} B, no work, before and after the run: {loop['median']:.1f} "
          f"(p99 {loop['p99']:.1f}; before {loop['blocks'][0]:.1f}, after {loop['blocks'][1]:.1f})")
    print("  CPU per transmission (each process's own Python thread + its other threads, Zenoh's):")
    print(f"    ncs run   {_cpu_line(net['cpu_us'])} (the run's phase, steps without a transmission included)")
    print(f"    floor     {_cpu_line(loop['cpu_us'])} (its round trips)")
    print(f"  a step with a tx vs the floor:     {ratios['with_tx_vs_floor']:.2f}x (target <= 3)")
    print(f"  a step without a tx vs simulate:   {ratios['without_tx_vs_simulate']:.2f}x (target <= 2)")
    print(f"  whole run vs simulate, {args.steps} steps: {net['total_s']:.1f} s / {sim['total_s']:.1f} s = "
          f"{ratios['whole_run_vs_simulate']:.2f}x (start-up and summary included; target <= 6 at 100000 steps)")
    return 0


def _child_main(argv: list[str] | None = None) -> int:
    """The child processes of the measurements: ping-pong's far end or a relay."""
    p = argparse.ArgumentParser(prog="python -m network.bench.run",
                                description="internal: a helper process of `ncs bench run`")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--pong", type=int, metavar="PORT")
    g.add_argument("--relay", nargs=3, metavar=("ROLE", "PORT0", "PORT1"))
    p.add_argument("--sizes", nargs=5, type=int, default=(0, 0, 0, 0, 0))
    args = p.parse_args(argv)
    if args.pong is not None:
        return _pong(args.pong)
    return _relay(args.relay[0], int(args.relay[1]), int(args.relay[2]), tuple(args.sizes))


if __name__ == "__main__":
    sys.exit(_child_main())
