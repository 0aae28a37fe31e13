"""``ncs export REC.mcap --format parquet|csv [--out FILE]``: a recording's per-step frame, for users outside Python.

The frame is :meth:`recordings.result.Result.frame` of :func:`recordings.read` (one row per
step: ``t``, ``time_s``, the states, inputs and disturbances, ``triggered``, ``reason``,
``plan_t``, ``source``, and a model's own state and input names). Without ``--out`` the file
is the recording's name with the format's suffix.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from controller.errors import UsageError

FORMATS = ("parquet", "csv")


def export_frame(recording: str | Path, fmt: str = "parquet", out: str | Path | None = None) -> Path:
    """Write a recording's frame as Parquet or CSV.

    Parameters
    ----------
    recording : str or Path
        The ``.mcap`` file.
    fmt : {"parquet", "csv"}
    out : str or Path, optional
        The file to write (default: ``recording`` with the suffix of ``fmt``).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    UsageError
        An unknown format, or a recording that cannot be read.
    """
    from network.api import read

    if fmt not in FORMATS:
        raise UsageError(f"--format: one of {', '.join(FORMATS)}, got {fmt!r}")
    frame = read(recording).frame()
    path = Path(out) if out is not None else Path(recording).with_suffix(f".{fmt}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "parquet":
            frame.to_parquet(path, index=False)
        else:
            frame.to_csv(path, index=False)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror}") from None
    return path


def _cmd_export(args: argparse.Namespace) -> int:
    path = export_frame(args.recording, args.format, args.out)
    print(path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``ncs export``."""
    p = sub.add_parser("export", help="a recording's per-step frame as Parquet or CSV",
                       description="Write the per-step frame of a recording (one row per step) as Parquet or CSV.")
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("--format", choices=FORMATS, default="parquet", help="parquet (default) or csv")
    p.add_argument("--out", help="the file to write (default: the recording's name with the format's suffix)")
    p.set_defaults(func=_cmd_export)
