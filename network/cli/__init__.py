"""The ``ncs`` command: a thin shell over the pure core.

Each verb lives in the module that owns its subject and exposes ``register(subparsers)``,
which adds its sub-parser and sets ``func`` (a callable taking the parsed args and returning
an exit status). Every error the project raises derives from :class:`controller.errors.NcsError`; the CLI
catches that root alone and prints one line: bad input (:class:`~controller.errors.InputError`)
exits 2, a failed design, run or check (:class:`~controller.errors.RunError`) exits 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from controller.errors import NcsError, UsageError

# Modules that contribute verbs, in the order they appear in --help.
VERB_MODULES = [
    "network.cli.design",
    "network.cli.verify",
    "network.cli.replay",
    "network.cli.run",
    "network.cli.play",
    "network.cli.trace",
    "network.sweep.cli",
    "network.cli.certs",
]


def parse_seeds(text: str) -> list[int]:
    """``"3"`` -> [3]; ``"0-9"`` -> [0, ..., 9]."""
    try:
        if "-" in text:
            a, b = text.split("-", 1)
            lo, hi = int(a), int(b)
            if lo > hi or lo < 0:
                raise ValueError
            return list(range(lo, hi + 1))
        s = int(text)
        if s < 0:
            raise ValueError
        return [s]
    except ValueError:
        raise UsageError(f"--seeds: expected N or A-B with 0 <= A <= B, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ncs",
        description="Event- and self-triggered robust MPC, co-simulated over Zenoh, recorded to MCAP.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for name in VERB_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NcsError as exc:
        print(f"ncs {args.verb}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print(f"ncs {args.verb}: interrupted", file=sys.stderr)
        return 130

