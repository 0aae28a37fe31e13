"""Every table README (and docs/chapter3.md) prints is recomputed here and compared with the text.

The routes are the commands the tables name: ``ncs reproduce ch2 --seeds 0-9``,
``ncs reproduce ch3 --seeds 0-4 --betas ... ``, and ``ncs run`` over real processes. A row is
compared as printed, so the tolerance is the printing's: one unit of the last digit shown
(:func:`rows_agree`; 4 decimals for Table 2.1 and the chapter-3 table), and 4 significant
digits for Jp in the network table. These are slow (real runs over 10 seeds, real processes).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from docs_text import documentation_text

ROOT = Path(__file__).resolve().parents[1]
README = documentation_text()  # README and the pages of docs/ (the tables are on docs/results.md and docs/guide.md)
CHAPTER3 = (ROOT / "docs" / "chapter3.md").read_text()

pytestmark = pytest.mark.slow


def table_rows(text: str, first_cell: str) -> list[str]:
    """The markdown table rows of ``text`` whose first cell is ``first_cell``, stripped."""
    return [line.strip() for line in text.splitlines()
            if line.startswith("|") and line.split("|")[1].strip() == first_cell]


_NUMBER = re.compile(r"[-+]?\d+(?:\.(\d+))?(?:e[-+]?\d+)?")


def rows_agree(printed: str, computed: str) -> bool:
    """Whether a README row and a computed row print the same, number by number.

    The words and the layout must be equal; two printed numbers may differ by one unit of
    their last digit and no more. Both are rounded, so a value that lies at a rounding boundary
    prints either way when the design's solvers end a few 1e-9 apart on another machine
    (Table 2.1's periodic Jp mean printed 3.6037 on one machine and 3.6036 on another); one
    unit is the least that admits that and refuses any change of two units.
    """
    if _NUMBER.sub("#", printed) != _NUMBER.sub("#", computed):
        return False
    for a, b in zip(_NUMBER.finditer(printed), _NUMBER.finditer(computed)):
        decimals = len(a.group(1) or "")
        x, y = float(a.group(0)), float(b.group(0))
        if decimals == 0 and "e" not in a.group(0):
            if x != y:  # counts (violations, solves) are exact
                return False
        elif abs(x - y) > 1.000001 * 10.0 ** -decimals and "e" not in a.group(0):
            return False
        if "e" in a.group(0) and abs(x - y) > 1e-3 * abs(y):
            return False
    return True


def in_table(row: str, table: str) -> bool:
    """Whether ``table`` (markdown) has a row that :func:`rows_agree` with ``row``."""
    return any(rows_agree(row, line.strip()) for line in table.splitlines())


@pytest.mark.inprocess
def test_readme_table_2_1_is_what_reproduce_ch2_computes():
    """Route: ``reproduce_ch2`` over seeds 0-9 (what ``ncs reproduce ch2 --seeds 0-9`` prints).

    Both rows must appear as printed (:func:`rows_agree`): the means, minima and maxima to one
    unit of the 4 decimals printed, the trigger counts to 0.1, violations and infeasible
    solves exactly.
    The per-seed difference line is checked to its 3 printed decimals.
    """
    from controller.scenario import builtin
    from recordings.report_ch2 import reproduce_ch2

    out = reproduce_ch2(builtin("ch2-event"), list(range(10)))
    md = out["table_markdown"]
    for name in ("periodic", "event"):
        readme = table_rows(README, name)
        assert readme, f"README has no Table 2.1 row {name!r}"
        assert in_table(readme[0], md), f"README's {name} row is not what reproduce computes:\n{md}"
    diffs = out["jp_event_minus_periodic"]
    m = re.search(r"per seed: mean \+([0-9.]+), min \+([0-9.]+), max \+([0-9.]+)", README)
    assert m, "README lost its Jp(event) - Jp(periodic) line"
    got = (sum(diffs) / len(diffs), min(diffs), max(diffs))
    for printed, value in zip(m.groups(), got):
        assert value == pytest.approx(float(printed), abs=5e-4)
    assert all(d > 0 for d in diffs)  # README: "above the periodic one on all 10 seeds"


@pytest.mark.inprocess
def test_chapter3_table_rows_at_beta_5_are_what_reproduce_ch3_computes():
    """Route: ``reproduce_ch3`` over seeds 0-4 at beta = 5 (one row block of docs/chapter3.md's
    table, made by ``ncs reproduce ch3 --seeds 0-4 --betas 1,2,5,20,100``). Rows as printed:
    4 decimals (±5e-5) for periods and Jp, one decimal for the solve counts."""
    from recordings.report_ch3 import reproduce_ch3

    out = reproduce_ch3(list(range(5)), [5.0])
    for row in out["table_markdown"].splitlines():
        if row.startswith("| ") and not row.startswith("| controller") and "| 5 |" in row:
            assert in_table(row, CHAPTER3), f"docs/chapter3.md does not print this row: {row}"


def _network_row(scenario: str, network: str) -> list[str]:
    for line in README.splitlines():
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if len(cells) == 11 and cells[0] == f"`{scenario}`" and cells[1] == network:
            return cells
    raise AssertionError(f"README's network table has no row {scenario} / {network}")


@pytest.mark.parametrize("network, flags", [
    ("perfect", {}),
    ("`--loss 0.1`", {"loss": 0.1}),
])
def test_readme_network_table_rows_are_what_ncs_run_gives(tmp_path, network, flags):
    """Route: ``ncs run ch2-event --steps 1000 --seed 0`` over real processes. Jp to the 4
    significant digits printed; counts exactly (the run is deterministic in virtual time)."""
    from network.launcher import RunConfig, run

    cells = _network_row("ch2-event", network)
    got = run(RunConfig(scenario="ch2-event", seed=0, steps=1000, out=str(tmp_path), network=flags,
                        watchdog_s=60.0))
    jp, solves, period, dropped, resends, late, fallback, violations, infeasible = cells[2:]
    assert f"{got['Jp']:.4g}" == jp
    assert got["solves"] == int(solves)
    assert f"{got['avg_sampling_period']:.3f}" == period
    assert got["transmissions"]["uplink"]["dropped"] + got["transmissions"]["downlink"]["dropped"] == int(dropped)
    assert got["network"]["resends"] == int(resends)
    assert got["network"]["late_plans"] == int(late)
    assert got["network"]["fallback_steps"] == int(fallback)
    assert got["constraint_violations"] == int(violations)
    assert got["infeasible_solves"] == int(infeasible)


def test_readme_delay_aware_figure_is_what_ncs_run_gives(tmp_path):
    """Route: ``ncs run ch2-event --delay-ms 4 --loss 0.05 --compensate-steps 1`` (README, "What
    the network does": "ch2-event Jp 4.09 ... without violations"); Jp to the 2 decimals printed."""
    from network.launcher import RunConfig, run

    m = re.search(r"At 4 ms per link with 5 % loss and D = 1: ch2-event Jp ([0-9.]+)", README.replace("\n", " "))
    assert m, "README lost its delay-aware figure"
    got = run(RunConfig(scenario="ch2-event", seed=0, steps=1000, out=str(tmp_path),
                        network={"delay_ms": 4.0, "loss": 0.05, "compensate_steps": 1}, watchdog_s=60.0))
    assert got["Jp"] == pytest.approx(float(m.group(1)), abs=0.005)
    assert got["constraint_violations"] == 0


def test_readme_baselines_row_of_etc_relative_on_a_perfect_network_is_what_reproduce_computes():
    """Route: ``reproduce_baselines`` over seeds 0-9 for one controller (what ``ncs reproduce
    baselines --seeds 0-9`` prints in process), its row compared as printed (3 decimals for the
    period, 4 for Jp, one for bytes per step; counts exactly)."""
    from recordings.report_baselines import reproduce_baselines

    out = reproduce_baselines(list(range(10)), labels=["etc-relative"])
    row = out["table_markdown"].splitlines()[-1]
    readme = [r for r in table_rows(README, "etc-relative") if "| perfect |" in r]
    assert readme, "README's baselines table has no etc-relative / perfect row"
    assert rows_agree(readme[0], row), (readme[0], row)


def rounds_to(printed: str, value: float) -> bool:
    """Whether ``printed`` is ``value`` rounded to the decimals shown (half a unit, and 1e-7 of
    slack for solvers that end a few 1e-9 apart on another machine). Stricter than
    :func:`rows_agree`, which admits a whole unit: README's 4.0351 for a computed 4.0350446
    passed it (issue 32, item 11)."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return abs(float(printed) - value) <= 0.5 * 10.0 ** -decimals + 1e-7


@pytest.mark.inprocess
def test_readme_table_2_1_prints_ours_rounded_as_reproduce_ch2_computes():
    """Route: ``reproduce_ch2`` over seeds 0-9, each of our means, minima and maxima (average
    period and Jp) in README's two rows checked to be the computed value rounded."""
    from controller.scenario import builtin
    from recordings.report_ch2 import reproduce_ch2

    table = reproduce_ch2(builtin("ch2-event"), list(range(10)))["table"]
    for name in ("periodic", "event"):
        cells = [c.strip() for c in table_rows(README, name)[0].split("|")[1:-1]]
        for cell, key in ((cells[2], "avg_sampling_period"), (cells[4], "Jp")):
            printed = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell).groups()
            for text, stat in zip(printed, ("mean", "min", "max")):
                assert rounds_to(text, table[name][key][stat]), (name, key, stat, text, table[name][key][stat])


@pytest.mark.inprocess
def test_readme_baselines_bytes_per_step_on_a_perfect_network_are_reproduces_rounded():
    """Route: ``reproduce_baselines`` over seeds 0-9 in process (``ncs reproduce baselines
    --seeds 0-9``): each perfect-network row's bytes per step in README is the computed mean
    rounded (README said 760.1 for ch2-periodic's 760.04)."""
    from recordings.report_baselines import reproduce_baselines

    out = reproduce_baselines(list(range(10)))
    for row in out["rows"]:
        readme = [r for r in table_rows(README, row["controller"]) if "| perfect |" in r]
        assert readme, row["controller"]
        printed = readme[0].split("|")[-2].strip()
        assert rounds_to(printed, row["bytes_per_step"]), (row["controller"], printed, row["bytes_per_step"])
