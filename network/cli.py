"""The ``ncs`` command: a thin shell over the pure core.

Each verb lives in the module that owns its subject and exposes ``register(subparsers)``,
which adds its sub-parser and sets ``func`` (a callable taking the parsed args and returning
an exit status). Errors a user can act on (:class:`UsageError`, ``ScenarioError``, set and
solver errors) become one line on stderr and exit status 2; a run that failed returns 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from controller.polytope import SetError
from controller.scenario import ScenarioError

# Modules that contribute verbs, in the order they appear in --help.
VERB_MODULES = [
    "controller.cli_verbs",
    "recordings.cli_verify",
    "recordings.cli_replay",
    "network.cli_run",
]


class UsageError(ValueError):
    """Bad command-line input (exit status 2)."""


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
    except (UsageError, ScenarioError, SetError) as exc:
        print(f"ncs {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ncs {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
