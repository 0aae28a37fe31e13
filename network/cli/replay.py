"""CLI verbs over recordings: ``ncs replay`` (to Rerun) and ``ncs analyze`` (trigger timing).

``ncs replay RECORDING.mcap [MORE.mcap ...] [--rrd OUT.rrd] [--spawn] [--screenshot OUT.png [--at-step K]] [--plane i,j]``
    Converts recordings to one Rerun recording (several side by side, each under its label),
    with the trigger-timing blueprint; opens the viewer, or renders a PNG headless.

``ncs analyze RECORDING.mcap [MORE.mcap ...] [--json] [--plots DIR]``
    From the recordings alone: the summary of ``ncs run --json`` (same keys, same values) plus
    inter-event times, per-link transmissions, bytes, delays and drops. Several recordings give
    one comparison table. A damaged recording is analysed as far as it is intact; what is not
    is printed on stderr (and listed under ``problems`` in the JSON).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from controller.errors import UsageError
from network.cli import recording_path

if TYPE_CHECKING:
    from recordings.run_counts import RunStats
    from recordings.run_data import RunData


def load_run(path: str | Path, label: str | None = None, plans: str | int = "full") -> RunData:
    """A recording file as :class:`RunData` (what is intact of it, with its problems listed).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.
    label : str, optional
        Default: the file name without its suffix.
    plans : str or int
        What of the plans to keep (:func:`recordings.run_data.run_data_from_messages`):
        ``"full"``, ``"headers"`` (``ncs analyze``), or the number of plans kept whole
        (``ncs replay``: those it draws).

    Returns
    -------
    RunData
        :func:`recordings.mcap_io.run_data_from_file` of the file (one streaming pass).

    Raises
    ------
    UsageError
        The file does not exist, is not an MCAP recording, or holds no run metadata.
    """
    from recordings.mcap_io import run_data_from_file

    return _read(path, lambda p: run_data_from_file(p, label=label or p.stem, plans=plans))


def load_counts(path: str | Path, label: str | None = None) -> RunStats:
    """A recording file reduced to its summary's counts (``ncs analyze``; one streaming pass
    that keeps nothing per step: :mod:`recordings.run_counts`).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.
    label : str, optional
        Default: the file name without its suffix.

    Returns
    -------
    RunStats
        :func:`recordings.mcap_io.run_counts_from_file` of the file.

    Raises
    ------
    UsageError
        The file does not exist, is not an MCAP recording, or holds no run metadata.
    """
    from recordings.mcap_io import run_counts_from_file

    return _read(path, lambda p: run_counts_from_file(p, label=label or p.stem))


def _read(path: str | Path, reader):
    path = recording_path(path)
    try:
        return reader(path)
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{path}: {exc}") from None


def _labels(paths: list[str]) -> list[str]:
    """Distinct labels for recordings: their file stems, numbered if two share one."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{s}-{i + 1}" for i, s in enumerate(stems)]


def _warn(verb: str, runs: list[RunData] | list[RunStats]) -> None:
    from recordings.analysis import NOT_DAMAGE

    for run in runs:
        for p in run.problems:
            kind = "note" if p in NOT_DAMAGE else "warning"  # missing diagnostics are not damage
            print(f"ncs {verb}: {kind}: {run.label}: {p}", file=sys.stderr)


def cmd_replay(args: argparse.Namespace) -> int:
    from recordings.replay_rerun import ScreenshotError, export_rrd, screenshot, viewer_binary

    if args.max_overlays < 0:
        raise UsageError(f"--max-overlays: N must be 0 or more, got {args.max_overlays}")
    runs = [load_run(p, label, plans=max(args.max_overlays, 1)) for p, label in zip(args.recordings, _labels(args.recordings))]
    _warn("replay", runs)
    out = Path(args.rrd) if args.rrd else Path(args.recordings[0]).with_suffix(".rrd")
    if out.suffix != ".rrd":
        raise UsageError(f"--rrd: the output should end in .rrd, got {out}")
    steps = sum(r.steps for r in runs)
    plane = (0, 1)
    if args.plane:
        from recordings.phase_sets import parse_plane

        try:
            plane = parse_plane(args.plane, min(r.n for r in runs))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if args.at_step is not None:
        if not args.screenshot:
            raise UsageError("--at-step: needs --screenshot (it chooses the step the screenshot shows)")
        last = max(r.steps for r in runs)
        if not 0 <= args.at_step <= last:
            raise UsageError(f"--at-step: K must be in 0..{last}, got {args.at_step}")
    dt = runs[0].dt
    # the runs are given up to the export, which lets each column go once sent: memory that
    # does not grow with the recording (issue 11)
    audits = None if args.no_audit else [_audit_of(p) for p in args.recordings]
    report = export_rrd(runs, out, max_plan_overlays=args.max_overlays, release=True, plane=plane, audits=audits)
    print(f"{out}: {len(report.entities)} entities, {steps} steps, written in {report.seconds:.2f} s")
    for note in report.notes:
        print(f"  note: {note}")
    if args.screenshot:
        try:
            # a microsecond past the step's time: what is logged at the step itself is in force
            at_s = None if args.at_step is None else args.at_step * dt + 1e-6
            png = screenshot(out, args.screenshot, width=args.width, height=args.height, at_s=at_s)
        except ScreenshotError as exc:
            print(f"ncs replay: error: screenshot: {exc}", file=sys.stderr)
            return 1
        print(f"{png}: screenshot {args.width}x{args.height}"
              + ("" if args.at_step is None else f" at step {args.at_step} ({args.at_step * dt:g} s)"))
    if args.spawn:
        # The viewer outlives this command: it is the user's window, closed by the user.
        subprocess.Popen([viewer_binary(), str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
        print(f"viewer started on {out}")
    return 0


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def cmd_analyze(args: argparse.Namespace) -> int:
    from recordings.analysis import analyze, comparison_table

    runs = [load_counts(p, label) for p, label in zip(args.recordings, _labels(args.recordings))]
    _warn("analyze", runs)
    analyses = [analyze(r) for r in runs]
    if args.plots:
        from recordings.analysis_plots import write_plots  # matplotlib: only when asked

        for p in write_plots(analyses, args.plots):
            print(f"wrote {p}", file=sys.stderr)
    if args.json:
        doc = analyses[0] if len(analyses) == 1 else {"runs": analyses}
        print(json.dumps(doc, default=_json_default))
        return 0
    if len(analyses) == 1:
        for key, val in analyses[0].items():
            if key in ("trigger_times", "inter_event_times", "H") and isinstance(val, list) and len(val) > 12:
                val = f"[{', '.join(map(str, val[:12]))}, ...] ({len(val)} values)"
                print(f"{key:24s} {val}")
                continue
            print(f"{key:24s} {json.dumps(val, default=_json_default)}")
    else:
        print(comparison_table(analyses))
    if not args.no_audit:
        for path, label in zip(args.recordings, _labels(args.recordings)):
            print(f"{label + ': ' if len(args.recordings) > 1 else ''}{_audit_verdict(path)}")
    return 0


def _audit_of(path: str) -> dict | None:
    """``ncs audit``'s result of a recording, or None where it has none (a foreign family)."""
    from recordings.audit import audit_recording
    from recordings.mcap_io import read_recording

    try:
        return audit_recording(read_recording(path))
    except (KeyError, ValueError, TypeError):
        return None


def _audit_verdict(path: str) -> str:
    """``ncs audit``'s one-line verdict of a recording, or why there is none."""
    from recordings.audit import audit_recording, verdict
    from recordings.mcap_io import read_recording

    try:
        return verdict(audit_recording(read_recording(path)))
    except (KeyError, ValueError, TypeError) as exc:
        return f"audit: not available ({type(exc).__name__}: {exc})"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="convert recordings to a Rerun recording laid out for trigger timing",
                       description="Convert MCAP recordings to one Rerun .rrd (several side by side).")
    p.add_argument("recordings", nargs="+", metavar="RECORDING.mcap")
    p.add_argument("--rrd", metavar="OUT.rrd", help="output file (default: the first recording with .rrd)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the result")
    p.add_argument("--screenshot", metavar="OUT.png",
                   help="render headless to a PNG (needs a Vulkan driver: Debian's mesa-vulkan-drivers)")
    p.add_argument("--at-step", type=int, default=None, metavar="K",
                   help="with --screenshot: put the time cursor at step K first, so the phase plane shows "
                        "that step's state, plan and threshold sets (default: the end, following)")
    p.add_argument("--plane", default=None, metavar="i,j",
                   help="the two states of the phase plane, 1-based (default 1,2; for n > 2 systems)")
    p.add_argument("--width", type=int, default=1280, help="screenshot width (default 1280)")
    p.add_argument("--height", type=int, default=720, help="screenshot height (default 720)")
    p.add_argument("--no-audit", action="store_true",
                   help="no 'guarantees' tab (ncs audit's lane per guarantee; the audit re-solves each decision)")
    p.add_argument("--max-overlays", type=int, default=2000, metavar="N",
                   help="draw prediction and threshold polytopes of at most N plans per run (default 2000)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("analyze", help="trigger-timing analysis of recordings (one table for several)",
                       description="Analyse MCAP recordings: Jp, solves, inter-event times, links, delays, drops.")
    p.add_argument("recordings", nargs="+", metavar="RECORDING.mcap")
    p.add_argument("--json", action="store_true",
                   help="one JSON object (the keys of `ncs run --json`, plus the analysis); {\"runs\": [...]} for several")
    p.add_argument("--plots", metavar="DIR", help="write communication-vs-performance and inter-event PNGs to DIR")
    p.add_argument("--no-audit", action="store_true",
                   help="leave out the last line, ncs audit's verdict (the audit re-solves each decision)")
    p.set_defaults(func=cmd_analyze)
