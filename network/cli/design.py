"""CLI verbs of the controller side: scenarios, design, simulate, reproduce, bench.

stdout carries the result (a table, or one JSON object with ``--json``); progress bars and
notes go to stderr, so scripts can read stdout as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np



def _report_module(scn):
    """The report module of a scenario's controller family (chapter 2 or chapter 3)."""
    if scn.is_ch2:
        from recordings import report_ch2 as ch2_report

        return ch2_report
    from recordings import report_ch3 as ch3_report

    return ch3_report


def _progress(total: int, desc: str, enabled: bool = True):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, mininterval=0.2,
                disable=not enabled or None, delay=1.0)


def _scenario(args: argparse.Namespace):
    from controller.scenario import load_scenario

    scn = load_scenario(args.scenario)
    if getattr(args, "steps", None) is not None:
        if args.steps < 1:
            from controller.errors import UsageError

            raise UsageError("--steps must be a positive integer")
        scn = scn.replace(steps=args.steps)
    return scn


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def cached_ch2_report(d, key: str) -> dict:
    """``report_ch2.design_report(d)``, kept beside the cached design ``key`` and reused.

    The report is a pure function of the design (its region areas are 1,459 LPs, 75 % of an
    ``ncs design`` whose design is cached), so it is stored as ``<key>.report.json`` in the
    design cache's folder, under the design's hash and ``report_ch2.REPORT_FORMAT``, with a
    digest of its own text. A file that does not parse or whose key, format or digest differ is
    recomputed and rewritten (atomically), never trusted; a disk that cannot be written costs
    the next call a recomputation, not this one.

    Parameters
    ----------
    d : Design
    key : str
        The design's :func:`network.design_cache.design_hash`.

    Returns
    -------
    dict
    """
    import hashlib
    import os
    import tempfile

    from network.design_cache import cache_dir
    from recordings import report_ch2

    path = cache_dir() / f"{key}.report.json"
    stamp = {"key": key, "format": report_ch2.REPORT_FORMAT}
    try:
        stored = json.loads(path.read_text())
        text = json.dumps(stored["report"], sort_keys=True)
        if {k: stored.get(k) for k in stamp} == stamp and stored["digest"] == hashlib.sha256(text.encode()).hexdigest():
            return stored["report"]
    except (OSError, ValueError, KeyError, TypeError):
        pass  # absent or not to be trusted: recomputed below
    report = json.loads(json.dumps(report_ch2.design_report(d), default=_json_default))
    digest = hashlib.sha256(json.dumps(report, sort_keys=True).encode()).hexdigest()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json.tmp")
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump({**stamp, "digest": digest, "report": report}, fh)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        pass
    return report


def design_report(scn, out: str | Path | None = None) -> tuple[dict, object, object, str | None, bool | None]:
    """``ncs design --json`` of a scenario, and what it was computed from.

    Parameters
    ----------
    scn : Scenario
    out : str or Path, optional
        Write the design figures there (their paths under ``figures``).

    Returns
    -------
    report : dict
        What ``ncs design --json`` prints.
    controller : object
        The controller built on the design.
    design : object
        The family's design object (``controller`` itself where the family keeps no other).
    design_hash : str or None
    cached : bool or None
    """
    from controller.registry import build_controller
    from controller.scenario import CH3_NONLINEAR_FAMILIES, CLASSIC_FAMILIES

    extra: dict = {}
    key = hit = None
    if scn.is_ch2:
        from controller.interpolation import InterpolationMPC
        from network.design_cache import cached_design
        from recordings import report_ch2

        d, key, hit = cached_design(scn)
        ctrl = InterpolationMPC.from_scenario(scn, design=d)
        report = cached_ch2_report(ctrl.design, key)
        figures = (lambda where: report_ch2.design_figures(ctrl.design, where))
    elif scn.controller in CLASSIC_FAMILIES:
        from recordings import report_baselines

        ctrl = d = build_controller(scn)
        report = report_baselines.design_report(ctrl)
        figures = (lambda where: [])
    elif scn.controller in CH3_NONLINEAR_FAMILIES:
        from controller.nonlinear_minmax import NonlinearMinMaxMPC
        from network.design_cache import cached_nonlinear_design
        from recordings import report_ch3

        d, key, hit = cached_nonlinear_design(scn)
        ctrl = NonlinearMinMaxMPC.from_scenario(scn, design=d)
        report = report_ch3.design_report(ctrl)
        figures = (lambda where: report_ch3.design_figures(ctrl, where))
    else:
        from recordings import report_ch3

        ctrl = d = build_controller(scn)
        report = report_ch3.design_report(ctrl)
        figures = (lambda where: report_ch3.design_figures(ctrl, where))
    if key is not None:
        extra = {"design_hash": key, "design_cached": hit}
    report = {"scenario": scn.name, "controller": scn.controller, **extra, **report}
    if out:
        report["figures"] = [str(p) for p in figures(Path(out))]
    return report, ctrl, d, key, hit


def _design(args: argparse.Namespace) -> int:
    report = design_report(_scenario(args), args.out)[0]
    if args.json:
        print(json.dumps(report, default=_json_default))
    else:
        for key, val in report.items():
            if key in ("P",):
                val = np.round(np.array(val), 1).tolist()
            print(f"{key:24s} {json.dumps(val, default=_json_default)}")
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from network.cli import parse_seeds
    from network.design_cache import cached_controller
    from plant.simulation import simulate
    from recordings.metrics import summarize

    scn = _scenario(args)
    seeds = parse_seeds(args.seeds) if args.seeds else [scn.seed if args.seed is None else args.seed]
    ctrl = cached_controller(scn)
    runs = []
    with _progress(len(seeds) * scn.steps, f"simulate {scn.name}") as bar:
        for seed in seeds:
            traj = simulate(scn, seed=seed, controller=ctrl, progress=lambda t: bar.update(1))
            runs.append(summarize(scn, traj, seed, ctrl))
            if args.out:
                out = Path(args.out) if len(seeds) == 1 else Path(args.out) / f"seed{seed}"
                runs[-1]["figures"] = [str(p) for p in _report_module(scn).simulation_figures(scn, traj, out)]
    if args.json:
        print(json.dumps(runs[0] if len(runs) == 1 and not args.seeds else {"runs": runs}, default=_json_default))
    else:
        for r in runs:
            print(f"{r['scenario']} seed {r['seed']}: Jp {r['Jp']:.4f}, solves {r['solves']}, "
                  f"avg sampling period {r['avg_sampling_period']:.4f}, triggers t<30 {r['triggers_first_30']}, "
                  f"violations {r['constraint_violations']}, infeasible {r['infeasible_solves']}, "
                  f"solve median {r['solve_time_us']['median']:.0f} us")
    bad = sum(r["infeasible_solves"] for r in runs)
    if bad:
        print(f"ncs simulate: note: {bad} infeasible solve(s); the fallback was applied (see plans' note)",
              file=sys.stderr)
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from controller.scenario import load_scenario
    from controller.errors import UsageError
    from network.cli import parse_seeds

    seeds = parse_seeds(args.seeds)
    if args.chapter == "ch2":
        from recordings.report_ch2 import reproduce_ch2

        scn = load_scenario(args.scenario or "ch2-event")
        if not scn.is_ch2:
            raise UsageError(f"--scenario: {args.scenario} is a {scn.controller} scenario; ch2 compares "
                             "the chapter-2 event-triggered and periodic controllers")
        with _progress(2 * len(seeds), "Table 2.1") as bar:
            result = reproduce_ch2(scn, seeds, progress=bar.update)
    elif args.chapter == "ch3":
        from recordings.report_ch3 import reproduce_ch3

        if args.scenario:
            raise UsageError("--scenario: only `ncs reproduce ch2` takes a scenario file so far")

        betas = [float(b) for b in args.betas.split(",")] if args.betas else [1.0, 2.0, 5.0, 10.0]
        with _progress(0, "chapter 3") as bar:
            result = reproduce_ch3(seeds, betas, progress=bar.update)
    elif args.chapter == "baselines":
        result = _reproduce_baselines(args, seeds)
    else:
        raise UsageError(f"unknown chapter {args.chapter!r} (ch2, ch3 or baselines)")
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        print(result["table_markdown"])
        scenario = f" --scenario {args.scenario}" if args.scenario else ""
        loss = f" --loss {args.loss:g}" if args.loss else ""
        print(f"\nCommand: ncs reproduce {args.chapter} --seeds {args.seeds}{scenario}{loss}")
    return 0


def _reproduce_baselines(args: argparse.Namespace, seeds: list[int]) -> dict:
    """``ncs reproduce baselines``: in process on a perfect network, real ``ncs run``s with --loss."""
    import tempfile

    from controller.errors import UsageError
    from recordings.report_baselines import BASELINES, baseline_toml, reproduce_baselines

    if args.scenario or args.betas:
        raise UsageError("--scenario and --betas do not apply to `ncs reproduce baselines`")
    if not 0.0 <= args.loss < 1.0:
        raise UsageError(f"--loss: a probability in [0, 1), got {args.loss:g}")
    labels = [b[0] for b in BASELINES]
    if args.controllers:
        labels = args.controllers.split(",")
        unknown = [c for c in labels if c not in dict(BASELINES)]
        if unknown:
            raise UsageError(f"--controllers: {unknown[0]!r} is not a row (rows: {', '.join(dict(BASELINES))})")
    if not args.loss:
        with _progress(len(labels) * len(seeds), "baselines") as bar:
            return reproduce_baselines(seeds, labels=labels, progress=bar.update)
    from network.launcher import RunConfig, RunFailed, run

    with tempfile.TemporaryDirectory(prefix="ncs-baselines-") as tmp:
        def run_one(label: str, seed: int, loss: float) -> dict:
            path = Path(tmp) / f"{label}.toml"
            path.write_text(baseline_toml(label))
            cfg = RunConfig(scenario=str(path), seed=seed, out=tmp, run_id=f"{label}-s{seed}",
                            network={"loss": loss}, watchdog_s=120.0)
            for attempt in range(3):
                try:
                    return run(cfg)
                except RunFailed as exc:
                    # a run is deterministic in virtual time: on a loaded machine a node may miss
                    # the start-up deadline, and the same run started again gives the same result
                    if attempt == 2 or "during start-up" not in str(exc):
                        raise
                    print(f"ncs reproduce baselines: {label} seed {seed}: {exc}; starting it again",
                          file=sys.stderr)

        with _progress(len(labels) * len(seeds), "baselines (real runs)") as bar:
            return reproduce_baselines(seeds, loss=args.loss, run_one=run_one, labels=labels, progress=bar.update)


def _register_bench(sub: argparse._SubParsersAction) -> None:
    """``ncs bench [NAME] [options]``: one sub-parser per module of :mod:`network.bench`."""
    import importlib

    from network.bench import BENCHMARKS, DEFAULT

    names = ", ".join(BENCHMARKS)
    p = sub.add_parser("bench", help=f"printed benchmarks ({names}; default {DEFAULT})",
                       description=f"Printed benchmarks: ratios measured in one run, not timed tests. "
                                   f"`ncs bench` alone runs `ncs bench {DEFAULT}` with its defaults; "
                                   f"`ncs bench NAME --help` lists a benchmark's options.")
    benches = p.add_subparsers(dest="bench", metavar="NAME")
    parsers = {}
    for name, summary in BENCHMARKS.items():
        module = importlib.import_module(f"network.bench.{name}")
        q = benches.add_parser(name, help=summary, description=module.__doc__.split("\n\n")[0])
        module.add_arguments(q)
        q.set_defaults(func=module.main)
        parsers[name] = q

    def _default(args: argparse.Namespace) -> int:
        return importlib.import_module(f"network.bench.{DEFAULT}").main(parsers[DEFAULT].parse_args([]))

    p.set_defaults(func=_default)


def register(sub: argparse._SubParsersAction) -> None:
    from controller.scenario import BUILTINS

    p = sub.add_parser("scenarios", help="list the built-in scenarios")

    def _list(args: argparse.Namespace) -> int:
        for name, (desc, _) in sorted(BUILTINS.items()):
            print(f"{name:24s} {desc}")
        return 0

    p.set_defaults(func=_list)

    p = sub.add_parser("design", help="offline design of a scenario (sets, gains, LMIs, regions)")
    p.add_argument("scenario", help="built-in name (see `ncs scenarios`) or a TOML file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", metavar="DIR", help="write the design figures (Fig. 2.1 / 3.1) as PNG")
    p.set_defaults(func=_design)

    p = sub.add_parser("simulate", help="single-process closed loop (the reference simulation)")
    p.add_argument("scenario")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seed", type=int, help="disturbance seed (default: the scenario's)")
    g.add_argument("--seeds", metavar="A-B", help="a range of seeds; --json prints {\"runs\": [...]}")
    p.add_argument("--steps", type=int, help="number of steps (default: the scenario's)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", metavar="DIR", help="write the trajectory figures as PNG")
    p.set_defaults(func=_simulate)

    # one sub-parser per comparison, so that `ncs reproduce baselines --help` lists its own
    # options (and an option of another comparison is refused by name)
    p = sub.add_parser("reproduce", help="the thesis' comparison tables, ours beside theirs",
                       description="The thesis' comparisons, ours beside theirs: `ncs reproduce CHAPTER --help` "
                                   "lists each one's options.")
    chapters = p.add_subparsers(dest="chapter", metavar="CHAPTER")
    chapters.required = True
    for chapter, text in (("ch2", "Table 2.1: event-triggered against periodic, ours beside the thesis'"),
                          ("ch3", "chapter 3: self-triggered min-max MPC against its baselines, over beta"),
                          ("baselines", "the classic trigger rules beside the thesis' controllers")):
        q = chapters.add_parser(chapter, help=text, description=text + ".")
        q.add_argument("--seeds", default="0-9", metavar="A-B", help="disturbance seeds (default 0-9)")
        if chapter == "ch2":
            q.add_argument("--scenario", metavar="FILE", help="compare event vs periodic on this scenario "
                           "(built-in name or TOML file; default ch2-event)")
        if chapter == "ch3":
            q.add_argument("--betas", help="comma-separated beta values (default 1,2,5,10)")
        if chapter == "baselines":
            q.add_argument("--loss", type=float, default=0.0, metavar="P",
                           help="loss probability per link (real runs over Zenoh; default 0: in process)")
            q.add_argument("--controllers", metavar="A,B", help="only these rows (default: all)")
        q.add_argument("--json", action="store_true", help="print one JSON object")
        q.set_defaults(func=_reproduce, **{k: v for k, v in (("scenario", None), ("betas", None), ("loss", 0.0),
                                                            ("controllers", None))
                                         if not any(a.dest == k for a in q._actions)})

    _register_bench(sub)
