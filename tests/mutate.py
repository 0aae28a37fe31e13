"""Mutation testing with a fixed list of mutants (``make mutate``): does the fast suite notice?

Each mutant is one small, plausible bug planted in one core module: a copy of the source
tree gets the change, and the fast suite (``pytest -m 'not slow' -x``) runs on the copy. A
mutant is *killed* when a test fails, and *survives* when the suite passes. The score is the
share killed; survivors are named, and README's development section lists them.

The first five are the bugs an audit planted (issue 16); the next guard the rules the
README states (the fallback, the trigger schedule, the delay compensation, the loss model,
the RPI recursion, the H* tie rule); the last three are those issue 32's audit found the
suite blind to (the Pontryagin difference of an asymmetric set, the inter-event median of
``ncs analyze``, the journal's repair of a line a kill cut).

Usage: ``python tests/mutate.py [--list] [NAME ...]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("controller", "plant", "network", "recordings", "tests")


@dataclass(frozen=True)
class Mutant:
    """One planted bug: in ``path``, the text ``old`` (which must occur once) becomes ``new``."""

    name: str
    path: str
    old: str
    new: str


MUTANTS = [
    Mutant("input-tightening-zero", "controller/interpolation_design.py",
           "hU[p, j] = _support_sum(Wset, powers[p][:j], HU @ K[p])",
           "hU[p, j] = 0.0 * _support_sum(Wset, powers[p][:j], HU @ K[p])"),
    Mutant("jp-over-T-plus-1", "recordings/metrics.py",
           "return float(np.float64(acc.total()) / T)", "return float(np.float64(acc.total()) / (T + 1))"),
    Mutant("validator-accepts-1.5-as-integer", "network/messages.py",  # the generated check decides
           '"integer": "(type({v}) is int or (type({v}) is float and {v}.is_integer()))"',
           '"integer": "(type({v}) is int or type({v}) is float)"'),
    Mutant("state-tightening-loses-newest-term", "controller/interpolation_design.py",
           "hX[p, j] = _support_sum(Wset, powers[p][:j], HX)",
           "hX[p, j] = _support_sum(Wset, powers[p][:max(j - 1, 0)], HX)"),
    Mutant("threshold-test-from-step-2", "plant/plan_buffer.py",
           "        if i < 1:\n            return None", "        if i < 2:\n            return None"),
    Mutant("exhausted-one-step-late", "plant/plan_buffer.py",
           "if i >= max(plan.horizon - self.lead, 0):", "if i > max(plan.horizon - self.lead, 0):"),
    Mutant("hold-fallback-applies-zero", "plant/loop.py",
           "        return last_u\n", "        return np.zeros_like(last_u)\n"),
    Mutant("delay-prediction-ignores-inputs", "controller/delay.py",
           "xh = A @ xh + B @ u", "xh = A @ xh + 0.0 * (B @ u)"),
    Mutant("bernoulli-loses-half-as-often", "network/shim.py",
           'return "bernoulli" if r < self.p else None', 'return "bernoulli" if r < 0.5 * self.p else None'),
    Mutant("rpi-tightening-not-accumulated", "controller/invariant.py",
           "tightening = tightening + np.asarray(disturbance.support(Hk @ E))",
           "tightening = np.asarray(disturbance.support(Hk @ E))"),
    Mutant("h-star-ties-to-the-smaller-horizon", "controller/minmax.py",
           "return max(tied, key=lambda s: s.H)", "return min(tied, key=lambda s: s.H)"),
    # the three that survived issue 32's audit
    Mutant("pontryagin-difference-of-minus-s", "controller/polytope.py",
           "return Polytope(self.H, self.h - np.asarray(S.support(self.H)))",
           "return Polytope(self.H, self.h - np.asarray(S.support(-self.H)))"),
    Mutant("inter-event-median-is-the-mean", "recordings/analysis.py",
           '"median": float(np.median(gaps)) if gaps else None,', '"median": float(np.mean(gaps)) if gaps else None,'),
    Mutant("journal-repair-of-a-cut-line-inverted", "network/sweeps/runner.py",
           'if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\\n"):',
           'if path.exists() and path.stat().st_size and path.read_bytes().endswith(b"\\n"):'),
]


def run_mutant(mutant: Mutant, pytest_args: list[str]) -> tuple[bool, float, str]:
    """(killed, seconds, the failing test or ''): the fast suite on a mutated copy of the tree."""
    with tempfile.TemporaryDirectory(prefix="ncs-mutant-") as tmp:
        for folder in FOLDERS:
            shutil.copytree(ROOT / folder, Path(tmp) / folder,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "golden"))
        shutil.copytree(ROOT / "recordings" / "golden", Path(tmp) / "recordings" / "golden")
        for name in ("pyproject.toml", "README.md", "Makefile"):  # tests/test_make_setup.py reads the Makefile
            shutil.copy(ROOT / name, Path(tmp) / name)
        shutil.copytree(ROOT / "docs", Path(tmp) / "docs")
        target = Path(tmp) / mutant.path
        text = target.read_text()
        if text.count(mutant.old) != 1:
            raise SystemExit(f"mutant {mutant.name}: its text occurs {text.count(mutant.old)} times in "
                             f"{mutant.path} (the code moved: update tests/mutate.py)")
        target.write_text(text.replace(mutant.old, mutant.new))
        env = {**os.environ, "PYTHONPATH": tmp, "PYTHONDONTWRITEBYTECODE": "1"}
        t0 = time.monotonic()
        # (tests/test_mutants_apply.py checks that a mutant's text is there to mutate: on the
        # mutated copy it would fail by construction, so it does not count as a kill)
        proc = subprocess.run([sys.executable, "-m", "pytest", "-m", "not slow", "-x", "-q", "-p", "no:cacheprovider",
                               "--ignore=tests/test_mutants_apply.py", *pytest_args],
                              cwd=tmp, env=env, capture_output=True, text=True, timeout=1800)
        failed = next((line.split(" ")[1] + (" (error)" if line.startswith("ERROR ") else "")
                       for line in proc.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))),
                      "the suite's exit status")
        return proc.returncode != 0, time.monotonic() - t0, failed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make mutate", description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="run only these mutants (default: all)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.names or m.name in args.names]
    if args.list or not chosen:
        for m in MUTANTS:
            print(f"{m.name:40s} {m.path}")
        return 0 if chosen or args.list else 2
    survivors = []
    for i, m in enumerate(chosen, 1):
        killed, secs, by = run_mutant(m, [])
        print(f"[{i}/{len(chosen)}] {m.name:40s} {'killed by ' + by if killed else 'SURVIVED'} ({secs:.0f} s)",
              flush=True)
        if not killed:
            survivors.append(m.name)
    score = 1 - len(survivors) / len(chosen)
    print(f"mutation score: {len(chosen) - len(survivors)}/{len(chosen)} killed ({score:.0%}); "
          f"survivors: {', '.join(survivors) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
