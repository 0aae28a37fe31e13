"""``ncs bench NAME``: every benchmark of network/bench is one sub-command (none is run here)."""

from __future__ import annotations

import pytest

from network import bench
from network.cli import build_parser, main


def test_bench_help_lists_every_benchmark(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["bench", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert set(bench.BENCHMARKS) == {"decision", "minmax", "run", "replay", "design", "wire", "sweep"}
    assert all(name in out for name in bench.BENCHMARKS)
    assert "`ncs bench` alone runs `ncs bench decision`" in " ".join(out.split())


@pytest.mark.parametrize("name", list(bench.BENCHMARKS))
def test_each_name_runs_its_module(name):
    import importlib

    args = build_parser().parse_args(["bench", name])
    assert args.bench == name
    assert args.func is importlib.import_module(f"network.bench.{name}").main


def test_bench_alone_runs_decision_with_its_defaults(monkeypatch, capsys):
    seen = {}

    def fake(repeats, scenario):
        seen["repeats"], seen["scenario"] = repeats, scenario
        return {"lines": ["decision ran"]}

    monkeypatch.setattr("network.bench.decision.bench_decision", fake)
    assert main(["bench"]) == 0
    assert seen == {"repeats": 300, "scenario": "ch2-event"} and capsys.readouterr().out == "decision ran\n"


def test_options_reach_the_benchmark():
    args = build_parser().parse_args(["bench", "minmax", "--samples", "3", "--backend", "osqp"])
    assert (args.samples, args.backend, args.json) == (3, "osqp", False)
    args = build_parser().parse_args(["bench", "run", "ch2-periodic", "--steps", "50"])
    assert (args.scenario, args.steps) == ("ch2-periodic", 50)


def test_the_old_bench_run_verb_is_gone(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["bench-run"])
    assert exc.value.code == 2
