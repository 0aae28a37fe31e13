"""Printed benchmarks, each reachable as ``ncs bench NAME`` (ratios in one run, not timed tests).

Each module of :data:`BENCHMARKS` exposes ``add_arguments(parser)`` (its options) and
``main(args) -> int`` (run and print). Importing one is cheap: the solvers, Zenoh and Rerun
are imported when the benchmark runs, so ``ncs`` can register them all at start-up.
"""

from __future__ import annotations

# NAME of ``ncs bench NAME`` -> one line for --help. ``ncs bench`` alone runs DEFAULT.
BENCHMARKS = {
    "decision": "one chapter-2 decision (QP + trigger half-spaces) vs the same QP through cvxpy",
    "minmax": "one chapter-3 self-triggered min-max decision (all H) vs cvxpy + Clarabel",
    "run": "a step of `ncs run` vs a step of `simulate` vs a raw Zenoh round trip",
    "replay": "write, read, analyse and export to Rerun recordings of 10^3..10^5 steps",
    "design": "chapter-2 design time, QP rows, decision, plan bytes, trigger test over user systems and N",
    "wire": "bytes per plan and downlink totals of ch2-event vs ch2-periodic, the plant's trigger-test time",
    "sweep": "runs per second of `ncs sweep` at 1 and 2 workers and on Ray vs the same runs one by one",
}
DEFAULT = "decision"
