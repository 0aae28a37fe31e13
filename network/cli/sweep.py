"""The verb ``ncs sweep SPEC.toml``: expand, run (resuming), write the table and the fronts."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def sweep(spec_path: str | Path, out: str | Path | None = None, *, workers: int | None = None,
          ray: str | None = None, processes: bool = False, record: bool = False,
          progress: bool = False, stat: str = "mean", frames: bool = False) -> dict:
    """Run a sweep spec end to end; what ``ncs sweep --json`` prints.

    Parameters
    ----------
    spec_path : str or Path
    out : str or Path, optional
        The sweep's folder (default ``sweeps/<spec name>``).
    workers : int, optional
    ray : str, optional
    processes, record, progress, frames : bool
        See :func:`network.sweeps.runner.run_sweep`.
    stat : str
        ``mean`` or ``median``: what stands for a point's seeds in the fronts
        (:func:`recordings.fronts.front_points`).

    Returns
    -------
    dict
        ``runs`` (rows of the table), ``failed``, ``results`` (the parquet's path), ``fronts``
        (``points`` and the ``files`` written) and ``wall_s``.

    Raises
    ------
    UsageError, ScenarioError
        A bad spec (exit status 2).
    """
    from network.sweeps.runner import check_ray_address, run_sweep
    from network.sweeps.spec import expand, load_spec
    from recordings.fronts import front_points
    from recordings.fronts_plots import write_fronts

    spec = load_spec(spec_path)
    if ray is not None and ray != "local":
        check_ray_address(ray)  # before the scenarios load: a bad address is a one-line error at once
    configs = expand(spec)
    out = Path(out) if out is not None else Path("sweeps") / Path(spec_path).stem
    result = run_sweep(configs, spec.keys, out, workers=workers, ray=ray, processes=processes,
                       record=record, progress=progress, frames=frames)
    points = front_points(result.rows, spec.keys, stat)
    files = write_fronts(points, out, title=f"ncs sweep {Path(spec_path).name}")
    return {"runs": len(result.rows), "failed": result.failed, "results": str(result.results),
            "fronts": {"points": points, "files": [str(p) for p in files]}, "wall_s": result.wall_s,
            "computed": result.computed}


def _cmd_sweep(args: argparse.Namespace) -> int:
    out = sweep(args.spec, args.out, workers=args.workers, ray=args.ray, processes=args.processes,
                record=args.record, progress=sys.stderr.isatty(), stat=args.stat, frames=args.frames)
    computed = out.pop("computed")
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['runs']} runs ({computed} computed now, {out['runs'] - computed} from the journal), "
              f"{out['failed']} failed, {out['wall_s']:.1f} s")
        print(f"  results: {out['results']}")
        for f in out["fronts"]["files"]:
            print(f"  fronts:  {f}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``ncs sweep`` to the CLI."""
    p = sub.add_parser("sweep", help="many runs: scenarios x a grid of keys x seeds -> results.parquet and fronts",
                       description="Run every configuration of a sweep spec (TOML) in process (default) or as "
                                   "real `ncs run`s, on a local pool or Ray; resumable: a rerun skips what "
                                   "DIR/journal.jsonl holds. See docs/sweeps/.")
    p.add_argument("spec", metavar="SPEC.toml")
    p.add_argument("--out", metavar="DIR", default=None, help="the sweep's folder (default sweeps/<spec name>)")
    p.add_argument("--workers", type=int, default=None, metavar="K", help="local worker processes (default: cores)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on the Ray cluster at ADDRESS (HOST:PORT, ray://HOST:PORT, auto), or 'local' to "
                        "start one here (pip install 'ncs-cosim[ray]')")
    p.add_argument("--processes", action="store_true", help="each configuration as a real `ncs run` over Zenoh")
    p.add_argument("--record", action="store_true", help="keep one MCAP per run in DIR/recordings")
    p.add_argument("--frames", action="store_true",
                   help="keep each run's per-step frame (one row per step) as DIR/frames/<config_hash>.parquet")
    p.add_argument("--stat", choices=("mean", "median"), default="mean",
                   help="what stands for a point's seeds in the fronts (default mean; median: one diverging "
                        "seed does not move a point)")
    p.add_argument("--json", action="store_true",
                   help='print {"runs", "failed", "results", "fronts", "wall_s"}')
    p.set_defaults(func=_cmd_sweep)
