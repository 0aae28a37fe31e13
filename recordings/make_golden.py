"""Regenerate the golden recordings in ``recordings/golden/`` (the files CI verifies).

One command, documented in docs/verify.md::

    ncs golden regenerate            # or: python -m recordings.make_golden

Each golden is one ``ncs run`` of a built-in scenario (real processes over Zenoh on loopback,
virtual time), with or without delay and loss, a few hundred steps long; the set is listed in
:data:`GOLDENS`. Virtual time makes the runs deterministic, so regenerating without a change in
behaviour gives recordings with the same messages (``ncs verify`` passes on old and new alike).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"
STARTUP_ATTEMPTS = 3  # runs started again when a node missed the start-up deadline


@dataclass(frozen=True)
class Golden:
    """One golden recording: an ``ncs run`` of ``scenario`` with these settings.

    Parameters
    ----------
    name : str
        File stem in ``recordings/golden/`` (also the run id).
    scenario : str
        A built-in scenario.
    steps : int
        Run length (a few hundred steps; fewer for the slow nonlinear controller).
    seed : int
    delay_ms, jitter_ms, loss : float
        Network settings passed to ``ncs run`` (0: a perfect network).
    compensate_steps : int
        The delay-aware loop's d (``ncs run --compensate-steps``; 0: off).
    """

    name: str
    scenario: str
    steps: int
    seed: int = 0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    compensate_steps: int = 0

    def run_args(self) -> list[str]:
        args = ["run", self.scenario, "--steps", str(self.steps), "--seed", str(self.seed),
                "--run-id", self.name, "--json"]
        if self.delay_ms:
            args += ["--delay-ms", repr(self.delay_ms)]
        if self.jitter_ms:
            args += ["--jitter-ms", repr(self.jitter_ms)]
        if self.loss:
            args += ["--loss", repr(self.loss)]
        if self.compensate_steps:
            args += ["--compensate-steps", str(self.compensate_steps)]
        return args


# Built-in scenarios, with and without delay and loss. Delays are against the 10 ms sampling
# period: 3 ms plus up to 6 ms of jitter makes every plan arrive after its sampling instant.
# No chapter 3 golden has a delay yet: under any delay the chapter 3 controllers' fallback plan
# carries a non-finite value and `ncs run` stops (reported; add one when that is fixed).
GOLDENS: tuple[Golden, ...] = (
    Golden("ch2-event", "ch2-event", 300),
    Golden("ch2-event-loss", "ch2-event", 300, seed=1, loss=0.1),
    Golden("ch2-event-delay-loss", "ch2-event", 150, seed=1, delay_ms=3.0, jitter_ms=6.0, loss=0.1),
    # the delay-aware loop (ours): up to 16 ms of delay against d = 1 step, so some plans are late
    Golden("ch2-event-comp-delay-loss", "ch2-event", 200, seed=1, delay_ms=4.0, jitter_ms=12.0, loss=0.1,
           compensate_steps=1),
    Golden("ch2-periodic", "ch2-periodic", 200),
    Golden("ch3-self", "ch3-self", 200),
    Golden("ch3-self-loss", "ch3-self", 200, seed=2, loss=0.1),
    Golden("ch3-tube-self", "ch3-tube-self", 200),
    Golden("ch3-nonlinear-self", "ch3-nonlinear-self", 40),
    # the classic baselines (controller/classic.py): the relative rule tested by the plant,
    # the self-triggered schedule, the sampled periodic MPC (one each: CI verifies and plays
    # every golden)
    Golden("etc-relative", "etc-relative", 200),
    Golden("stc-lqr", "stc-lqr", 200),
    Golden("periodic-h2", "periodic-h2", 200),
)


def regenerate(names: list[str] | None = None, out_dir: Path = GOLDEN_DIR, timeout_s: float = 600.0) -> list[Path]:
    """Run ``ncs run`` for each golden (or those in ``names``) and move its MCAP to ``out_dir``.

    Raises
    ------
    ValueError
        For an unknown golden name.
    RuntimeError
        When a run fails (its stderr's last line is in the message).
    """
    chosen = list(GOLDENS)
    if names:
        known = {g.name: g for g in GOLDENS}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ValueError(f"no golden named {unknown[0]!r} (known: {', '.join(known)})")
        chosen = [known[n] for n in names]
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for g in chosen:
        with tempfile.TemporaryDirectory(prefix="ncs-golden-") as tmp:
            cmd = [sys.executable, "-m", "network.cli", *g.run_args(), "--out", tmp]
            for _attempt in range(STARTUP_ATTEMPTS):
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                      cwd=Path(__file__).resolve().parent.parent, env={**os.environ})
                # on a loaded machine a node can miss the start-up deadline; the run is
                # deterministic in virtual time, so starting it again records the same messages
                if proc.returncode == 0 or "during start-up" not in proc.stderr:
                    break
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
                raise RuntimeError(f"golden {g.name}: `ncs {' '.join(g.run_args())}` exited {proc.returncode}: {last}")
            summary = json.loads(proc.stdout.strip().splitlines()[-1])
            target = out_dir / f"{g.name}.mcap"
            shutil.move(summary["recording"], target)
            written.append(target)
            print(f"{target.name}: {g.steps} steps, {target.stat().st_size} bytes, "
                  f"uplink {summary['transmissions']['uplink']['sent']} sent", file=sys.stderr)
    return written


def main(argv: list[str] | None = None) -> int:
    names = list(sys.argv[1:] if argv is None else argv)
    regenerate(names or None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
