"""CLI verbs ``verify`` and ``golden`` (recordings as regression tests).

``ncs verify RECORDING.mcap [MORE.mcap ...] [--tolerance T] [--allow-incomplete]
[--controller-factory SPEC] [--json]``
re-drives a fresh controller and plant from each recording (:mod:`recordings.verify`). Exit
status: 0 when every recording agrees, 1 at the first divergence (one line: check, time,
topic, field, recorded value, replayed value) or when a recording is incomplete (unless
``--allow-incomplete``), 2 for bad input (missing or unreadable file, unsupported format).

``ncs golden regenerate [NAME ...]`` rewrites ``recordings/golden/`` (:mod:`recordings.make_golden`);
``ncs golden list`` names the goldens.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from typing import TYPE_CHECKING

from controller.errors import UsageError
from network.cli import recording_path

if TYPE_CHECKING:  # recordings.verify (the solvers, cvxpy) is imported when a verb needs it
    from recordings.verify import VerifyResult


def verify_file(path: str | Path, tolerance: float = 0.0, factory: str | None = None) -> VerifyResult:
    """Read one recording and verify it.

    ``factory``: ``MODULE:CALLABLE`` or ``FILE.py:CALLABLE`` (a file relative to the working directory) building
    the controller to re-solve with, as ``ncs run --controller-factory`` took it; default the
    scenario's controller on the cached design. A recording whose controller came from a
    factory names it, and is verified only with one.

    Raises
    ------
    UsageError
        The file does not exist or is not a readable recording, holds no metadata, or is of a
        format version this ncs does not verify; a factory that does not load; a run made with
        a factory verified without one.
    """
    from network.design_cache import cached_controller
    from network.nodes.runtime import caller_factory, load_factory
    from recordings.mcap_io import RecordingStream
    from recordings.verify import RecordingError, verify_messages

    path = recording_path(path)
    build = cached_controller
    if factory is not None:
        factory = real_factory(caller_factory(factory))
        try:
            build = load_factory(factory)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        except Exception as exc:  # noqa: BLE001 -- the user's file: any error in it is bad input
            raise UsageError(f"--controller-factory {factory}: does not load: {type(exc).__name__}: {exc}") from None
    stream = RecordingStream(path)  # one pass over the file, chunk by chunk: memory does not grow with it
    try:
        result = verify_messages(stream, tolerance=tolerance, truncated=lambda: not stream.complete,
                                 format_version=lambda: recording_format_version(stream.metadata),
                                 schemas=lambda: stream.schemas, build=build, factory=factory,
                                 recorded_factory=lambda: real_factory(stream.metadata.get("controller_factory")))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the recording: {exc}") from None
    except RecordingError as exc:
        raise UsageError(f"{path}: {exc}") from None
    if stream.error:
        result.notes.insert(0, f"read up to the last complete chunk: {stream.error}")
    return result


def real_factory(spec: str | None) -> str | None:
    """``FILE.py:CALLABLE`` with the file's real path (symlinks resolved), so that the factory
    given and the one a recording names compare by the file they are in; others unchanged."""
    if not isinstance(spec, str):
        return None
    target, sep, name = spec.rpartition(":")
    return f"{os.path.realpath(target)}:{name}" if sep and target.endswith(".py") else spec


def recording_format_version(metadata: dict) -> int | None:
    """The format version in a recording's ``ncs`` metadata record (None: unversioned)."""
    v = metadata.get("format_version")
    return None if v is None else int(v)


def _result_json(path: str, res: VerifyResult) -> dict:
    return {
        "recording": path, "ok": res.ok, "incomplete": res.incomplete, "stopped_at": res.stopped_at,
        "tolerance": res.tolerance,
        "counts": res.counts, "notes": res.notes,
        "first": None if res.first is None else vars(res.first),
        "divergences": [vars(d) for d in res.divergences],
    }


def cmd_verify(args: argparse.Namespace) -> int:
    if not (args.tolerance >= 0):
        raise UsageError(f"--tolerance: must be >= 0, got {args.tolerance}")
    status = 0
    reports = []
    for path in args.recordings:
        res = verify_file(path, args.tolerance, args.controller_factory)
        failed = not res.ok or (res.incomplete and not args.allow_incomplete)
        status = max(status, int(failed))
        if args.json:
            reports.append(_result_json(path, res))
            continue
        for note in res.notes:
            print(f"ncs verify: {path}: note: {note}", file=sys.stderr)
        if res.ok:
            what = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in res.counts.items())
            tol = "exactly" if res.tolerance == 0 else f"within {res.tolerance:g}"
            state = ("INCOMPLETE, prefix agrees" if res.incomplete
                     else f"OK, stopped at step {res.stopped_at}" if res.stopped_at is not None else "OK")
            print(f"{path}: {state} ({what} agree {tol})")
        else:
            print(f"{path}: DIVERGES at {res.first.line()}")
            for d in res.divergences:
                if d is not res.first:
                    print(f"  also {d.line()}")
    if args.json:
        print(json.dumps(reports if len(reports) > 1 else reports[0], default=str))
    return status


def cmd_golden(args: argparse.Namespace) -> int:
    from recordings import make_golden

    if args.action == "list":
        for g in make_golden.GOLDENS:
            print(f"{g.name}: {g.scenario}, {g.steps} steps, seed {g.seed}, delay {g.delay_ms} ms "
                  f"+ jitter {g.jitter_ms} ms, loss {g.loss}")
        return 0
    try:
        make_golden.regenerate(args.names or None)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError as exc:
        print(f"ncs golden: {exc}", file=sys.stderr)
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="re-drive a fresh controller and plant from recordings; exit 1 at a divergence",
                       description="Check that a fresh controller decides exactly as recorded, the plant "
                                   "re-simulates to the recorded states, and the recording's invariants hold.")
    p.add_argument("recordings", nargs="+", metavar="RECORDING.mcap")
    p.add_argument("--tolerance", type=float, default=0.0, metavar="T",
                   help="tolerance on floats: |a - b| <= T max(1, |b|), absolute below 1, relative above (default 0: exact)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="exit 0 for a truncated recording whose intact prefix agrees")
    p.add_argument("--controller-factory", default=None, metavar="SPEC",
                   help="re-solve with the controller MODULE:CALLABLE or FILE.py:CALLABLE builds, as the run's "
                        "`ncs run --controller-factory` did (a run made so is verified only with one)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_verify)

    g = sub.add_parser("golden", help="list or regenerate the golden recordings (recordings/golden/)")
    g.add_argument("action", choices=["list", "regenerate"])
    g.add_argument("names", nargs="*", metavar="NAME", help="only these goldens (default: all)")
    g.set_defaults(func=cmd_golden)
