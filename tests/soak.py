"""``make soak``: one long ``ncs run`` (10^5 steps), memory watched, the recording verified.

While the run goes, the resident set size (VmRSS, /proc/<pid>/status) of the launcher and of
each node process is sampled twice a second. Memory is *bounded* when, for every process, the
largest RSS of the last quarter of the run exceeds the median RSS of its second quarter by at
most ``--max-growth-mb`` (default 25 MB: a leak of 300 bytes per step would exceed it over the
last three quarters of 10^5 steps). The peak (VmHWM) of each process is printed too. Then
``ncs verify`` must pass on the recording. Exit status 0 when both hold, else 1.

Usage: ``python tests/soak.py [--steps N] [--scenario NAME] [--out DIR] [--max-growth-mb MB]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from network.cli import main as ncs  # noqa: E402
from network.keys import Keys  # noqa: E402
from network.launcher import RunConfig, run  # noqa: E402
from network.session import open_session, tcp  # noqa: E402
from test_robustness import node_children  # noqa: E402  (the node processes this one started, from /proc)


def _status_kb(pid: int, field: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the soak; 0 when memory stayed bounded and the recording verifies, else 1."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--scenario", default="ch2-event")
    p.add_argument("--out", default=None, help="folder of the recording (default: a temporary one, removed)")
    p.add_argument("--max-growth-mb", type=float, default=25.0)
    args = p.parse_args(argv)
    tmp = None if args.out else tempfile.TemporaryDirectory(prefix="ncs-soak-")
    out = args.out or tmp.name
    samples: dict[str, list[tuple[int, float]]] = {}  # process -> (step reached, RSS in MB) per sample
    peaks: dict[str, float] = {}
    result: dict = {}

    def target() -> None:
        try:
            result["summary"] = run(RunConfig(scenario=args.scenario, steps=args.steps, out=out, run_id="soak",
                                              overwrite=True, watchdog_s=120.0))
        except BaseException as exc:  # noqa: BLE001 -- reported below
            result["error"] = exc

    t0 = time.monotonic()
    worker = threading.Thread(target=target, daemon=True)
    worker.start()
    progress = {"t1": 0}
    session = None
    while worker.is_alive():
        time.sleep(0.5)
        nodes = node_children()
        if len(nodes) < 4:
            continue  # starting or ending
        if session is None:
            # the step reached, from the plant's telemetry (a peer of the run, as the launcher is)
            ports = sorted({p for n in nodes.values() for p in n["ports"]})
            session = open_session([], [tcp(port) for port in ports])
            session.declare_subscriber(Keys("soak").telemetry, lambda smp: progress.__setitem__(
                "t1", max(progress["t1"], int(json.loads(smp.payload.to_bytes())["t1"]))))
        step = progress["t1"]
        for name, pid in {**{n: v["pid"] for n, v in nodes.items()}, "launcher": os.getpid()}.items():
            rss, hwm = _status_kb(pid, "VmRSS"), _status_kb(pid, "VmHWM")
            if rss is not None:
                samples.setdefault(name, []).append((step, rss / 1024))
                peaks[name] = max(peaks.get(name, 0.0), (hwm or rss) / 1024)
    if session is not None:
        session.close()
    if "error" in result:
        print(f"soak: the run failed: {result['error']}", file=sys.stderr)
        return 1
    summary = result["summary"]
    print(f"soak: {summary['steps']} steps of {args.scenario} in {time.monotonic() - t0:.0f} s "
          f"({summary['wall_s']['per_step_us']:.0f} us per step), {summary['solves']} solves")
    ok = True  # memory bounded
    print(f"  {'process':10s} {'RSS q2 (MB)':>12s} {'RSS q4 max':>11s} {'growth':>8s} {'peak':>8s}")
    n = summary["steps"]
    for name, points in sorted(samples.items()):
        q2 = [r for t, r in points if n / 4 <= t < n / 2]
        q4 = [r for t, r in points if t >= 3 * n / 4]
        if not q2 or not q4:
            print(f"  {name}: too few samples in the second or last quarter (run too short to judge)")
            ok = False
            continue
        base = statistics.median(q2)
        late = max(q4)
        growth = late - base
        bounded = growth <= args.max_growth_mb
        ok &= bounded
        print(f"  {name:10s} {base:12.1f} {late:11.1f} {growth:+8.1f} {peaks[name]:8.1f}"
              + ("" if bounded else f"  GROWS more than {args.max_growth_mb:g} MB"))
    code = ncs(["verify", summary["recording"]])
    print(f"soak: memory {'bounded' if ok else 'NOT bounded'}; verify exit status {code}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
