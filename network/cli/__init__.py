"""The ``ncs`` command: a thin shell over the pure core.

Each verb lives in the module that owns its subject and exposes ``register(subparsers)``,
which adds its sub-parser and sets ``func`` (a callable taking the parsed args and returning
an exit status). Every error the project raises derives from :class:`controller.errors.NcsError`; the CLI
catches that root alone and prints one line: bad input (:class:`~controller.errors.InputError`)
exits 2, a failed design, run or check (:class:`~controller.errors.RunError`) exits 1.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import signal
import sys
import threading
from pathlib import Path

from controller.errors import NcsError, UsageError

# Modules that contribute verbs, in the order they appear in --help, and the verbs of each.
# ``ncs VERB ...`` imports only VERB's module (the others pull in cvxpy and scipy, about 1.5 s
# of every ``ncs analyze``); ``ncs --help`` or an unknown verb imports all of them.
# tests/test_cli_verbs.py checks this table against what each module registers.
VERBS = {
    "network.cli.design": ("bench", "scenarios", "design", "simulate", "reproduce"),
    "network.cli.verify": ("verify", "golden"),
    "network.cli.replay": ("replay", "analyze"),
    "network.cli.run": ("run", "node"),
    "network.cli.play": ("play",),
    "network.cli.trace": ("trace",),
    "network.cli.sweep": ("sweep",),
    "network.cli.certs": ("certs",),
    "network.cli.export": ("export",),
    "network.cli.audit": ("audit",),
}
VERB_MODULES = list(VERBS)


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


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line naming the argument, with a suggestion.

    argparse prints the whole usage before its error (12 lines for ``ncs simulate --seed
    abc``), and leaves an unknown option of a verb to the top-level parser, which names no
    verb. Here the verb's own parser reports it, ``ncs simulate: error: unrecognized argument
    --stpes (did you mean --steps?)``, and exits 2; ``--help`` still prints the usage.
    Sub-parsers inherit the class (argparse's ``parser_class``).
    """

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            # an argument no parser took is an error of this (the innermost) parser
            self.error(f"unrecognized argument{'s' if len(extras) > 1 else ''} {' '.join(extras)}")
        return namespace, extras

    def error(self, message: str):
        """Print ``PROG: error: MESSAGE`` and a close match when there is one; exit 2."""
        print(f"{self.prog}: error: {message}{self._suggestion(message)}", file=sys.stderr)
        self.exit(2)

    def _suggestion(self, message: str) -> str:
        unknown = re.match(r"unrecognized arguments? (\S+)", message)
        if unknown and unknown.group(1).startswith("-"):
            word, known = unknown.group(1).split("=", 1)[0], [o for o in self._option_string_actions
                                                              if o.startswith("--")]
        else:
            choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
            if not choice:
                return f" (see {self.prog} --help)" if "required" in message else ""
            word, known = choice.group(1), re.findall(r"'([^']*)'", choice.group(2))
        close = difflib.get_close_matches(word, known, n=1, cutoff=0.6)
        return f" (did you mean {close[0]}?)" if close else f" (see {self.prog} --help)"


def recording_path(path: str | Path) -> Path:
    """``path`` as a recording to read: an existing file that starts with MCAP's magic.

    Raises
    ------
    UsageError
        Naming what is wrong (exit status 2): no such file, a directory, or a file that is not
        MCAP (a scenario's TOML given to ``ncs verify``), checked before any reader sees it.
    """
    from recordings.mcap_io import _MAGIC  # the format's 8 magic bytes, declared by the reader

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path}: is a directory, not a recording (give the .mcap file inside it)")
    if not path.is_file():
        raise UsageError(f"{path}: no such recording")
    try:
        with path.open("rb") as fh:
            head = fh.read(len(_MAGIC))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head != _MAGIC:
        what = "it is empty" if not head else f"it starts with {head!r}"
        raise UsageError(f"{path}: not an MCAP file ({what}; a recording starts with {_MAGIC!r})")
    return path


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The ``ncs`` parser: every verb, or only ``verb``'s module when it is a known verb."""
    parser = OneLineParser(
        prog="ncs",
        description="Event- and self-triggered robust MPC, co-simulated over Zenoh, recorded to MCAP.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    modules = [m for m, verbs in VERBS.items() if verb in verbs] or VERB_MODULES
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a verb cleans up as after Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """``ncs``: parse, run the verb, one line and an exit status for what it raised.

    SIGTERM is handled like Ctrl-C (``kill`` of an ``ncs run`` stops its nodes and leaves a
    readable recording, where the default action killed the launcher alone and left its four
    nodes running the rest of the run), with the shell's status for it, 143. A closed stdout
    (the reader of a pipe exited) ends quietly with the status of SIGPIPE, 141.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    else:
        previous = None
    try:
        return int(args.func(args) or 0)
    except NcsError as exc:
        print(f"ncs {args.verb}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except Terminated:
        print(f"ncs {args.verb}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"ncs {args.verb}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (``ncs ... --json | head -c 50``): end quietly, with the shell's
        # status for SIGPIPE; stdout goes to /dev/null so the flush at exit cannot raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)

