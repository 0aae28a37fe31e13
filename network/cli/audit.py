"""``ncs audit REC.mcap [MORE ...] [--json]``: every guarantee of the thesis checked on a recording.

The checks are :mod:`recordings.audit`'s. ``--json`` prints, per recording, one JSON object
``{"recording", "guarantees": [{"name", "premises", "premises_held", "held",
"first_broken_step", "explained_by"}], "unexplained", ...}`` (one line each for several).
Without it, one table per recording, a line per guarantee. Exit status 0 where every
recording's ``unexplained`` is 0, 1 where one is not, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from controller.errors import UsageError


def audit_file(path: str | Path) -> dict:
    """The audit of one recording file (re-solves use the scenario's own controller, whatever
    controller made the recording: a recording of a wrong controller is audited against the
    thesis' scheme).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
        :func:`recordings.audit.audit_recording` of the file.

    Raises
    ------
    UsageError
        A missing, damaged or foreign file, or a controller with no declared guarantees.
    """
    from network.cli import recording_path
    from recordings.audit import audit_recording
    from recordings.mcap_io import read_recording

    p = recording_path(path)
    try:
        rec = read_recording(p)
        return audit_recording(rec)
    except (KeyError, ValueError, TypeError) as exc:
        raise UsageError(f"{p}: cannot audit: {type(exc).__name__}: {exc}") from None


def table(audit: dict) -> str:
    """The audit as a table, a line per guarantee."""
    lines = [f"{audit['recording']} ({audit['controller']}, {audit['steps']} steps): "
             f"{audit['unexplained']} unexplained",
             f"  {'guarantee':42s} {'premises':9s} {'held':5s} {'first broken':12s} explained by"]
    for g in audit["guarantees"]:
        first = "-" if g["first_broken_step"] is None else str(g["first_broken_step"])
        why = g["explained_by"] or ("-" if g["held"] else "UNEXPLAINED")
        lines.append(f"  {g['name']:42s} {'held' if g['premises_held'] else 'broken':9s} "
                     f"{'yes' if g['held'] else 'NO':5s} {first:12s} {why}")
    return "\n".join(lines)


def _cmd_audit(args: argparse.Namespace) -> int:
    audits = [audit_file(p) for p in args.recordings]
    for a in audits:
        if args.json:
            print(json.dumps(a))
        else:
            print(table(a))
    return 1 if any(a["unexplained"] for a in audits) else 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``ncs audit``."""
    p = sub.add_parser("audit", help="check the thesis' guarantees and their premises on recordings",
                       description="Check every guarantee of the thesis, and its premises, at every step of a "
                                   "recording; exit 1 where one broke while its premises held.")
    p.add_argument("recordings", nargs="+", metavar="REC.mcap")
    p.add_argument("--json", action="store_true", help="one JSON object per recording")
    p.set_defaults(func=_cmd_audit)
