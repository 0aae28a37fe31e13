"""Printed benchmarks, each reachable as ``ncs bench NAME`` (ratios in one run, not timed tests)."""
