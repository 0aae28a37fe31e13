"""``ncs design`` with its design cached reuses the design's report too (issue 32, item 8).

The areas of Fig. 2.1 are 1,459 LPs (``report_ch2.interpolated_boundary``), 75 % of the CPU of
an ``ncs design`` whose design was already cached. The report is kept beside the design.
"""

from __future__ import annotations

import json

import pytest

from network.cli import main
from recordings import report_ch2


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NCS_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _design_json(capsys) -> dict:
    assert main(["design", "ch2-event", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_cached_design_reports_without_computing_the_areas_again(cache, capsys, monkeypatch):
    """Route: the first call computes everything; the second runs with the boundary's LPs
    replaced by a function that fails, and must print the same JSON (the areas included)."""
    first = _design_json(capsys)
    assert first["design_cached"] is False and "terminal_region_areas" in first

    def refuse(*args, **kwargs):
        raise AssertionError("the areas were recomputed for a cached design")

    monkeypatch.setattr(report_ch2, "interpolated_boundary", refuse)
    second = _design_json(capsys)
    assert second["design_cached"] is True
    assert {k: v for k, v in second.items() if k != "design_cached"} == \
        {k: v for k, v in first.items() if k != "design_cached"}


def test_a_tampered_report_is_recomputed(cache, capsys):
    """A report file whose area was edited (its digest no longer matches) is not trusted: the
    next call prints the area computed afresh, which the first call printed."""
    first = _design_json(capsys)
    (path,) = cache.glob("*.report.json")
    stored = json.loads(path.read_text())
    stored["report"]["terminal_region_areas"]["interpolated"] = 1.0
    path.write_text(json.dumps(stored))
    again = _design_json(capsys)
    assert again["terminal_region_areas"] == first["terminal_region_areas"]
    assert json.loads(path.read_text())["report"]["terminal_region_areas"] == first["terminal_region_areas"]


def test_the_benchmark_measures_a_cold_and_a_cached_design_in_fresh_processes():
    """``ncs bench design``'s last line (issue 32, item 8's aim is a figure it prints, not a timed
    test). Route: the OS's accounting of the two child processes; the cached call says it was
    cached, and costs less CPU than the one that designed (the design alone is seconds of LPs
    and SDPs against an import and a file read: a margin no load on the machine closes)."""
    from network.bench.design import cli_design_cpu

    got = cli_design_cpu("ch2-event")
    assert got["cached"] is True
    assert 0 < got["cached_cpu_s"] < got["first_cpu_s"]
