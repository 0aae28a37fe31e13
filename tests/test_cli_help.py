"""What ``ncs ... --help`` and README's Commands table say (issue 32, item 11).

Route: the real parser's help text, and README read as text, against the options and names
written here by hand from the issue (and against ``controller.scenario.BUILTINS``, the list
``ncs scenarios`` prints).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from network.cli import main

from docs_text import documentation_text

README = documentation_text()  # README and the pages of docs/ (the Commands table is on docs/guide.md)


def _help(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--help"])
    assert stop.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("chapter, own, foreign", [
    ("baselines", ["--loss", "--controllers", "--seeds", "--json"], ["--betas", "--scenario"]),
    ("ch3", ["--betas", "--seeds", "--json"], ["--loss", "--scenario", "--controllers"]),
    ("ch2", ["--scenario", "--seeds", "--json"], ["--loss", "--betas", "--controllers"]),
])
def test_each_reproduce_chapter_has_its_own_help(capsys, chapter, own, foreign):
    """``ncs reproduce baselines --help`` printed the generic help; each comparison lists its
    own options and no other's."""
    text = _help(capsys, ["reproduce", chapter])
    assert text.startswith(f"usage: ncs reproduce {chapter}")
    for option in own:
        assert option in text, option
    for option in foreign:
        assert option not in text, option


def test_an_option_of_another_comparison_is_refused_by_name(capsys):
    """``--betas`` is chapter 3's: given to ch2 it is one line naming it, exit 2."""
    with pytest.raises(SystemExit) as stop:
        main(["reproduce", "ch2", "--betas", "1"])
    assert stop.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("ncs reproduce ch2: error: ") and "--betas" in line


def test_run_help_lists_the_controller_factory(capsys):
    """``ncs run --help`` hid ``--controller-factory``, which README and the wire contract use."""
    text = _help(capsys, ["run"])
    assert "--controller-factory SPEC" in text


def test_readme_commands_table_lists_every_built_in_scenario():
    """README listed 7 built-ins where ``ncs scenarios`` lists 10: every name of BUILTINS is in
    the table's ``ncs scenarios`` row, and no other."""
    from controller.scenario import BUILTINS

    (row,) = [line for line in README.splitlines() if line.startswith("| `ncs scenarios` |")]
    assert set(re.findall(r"`([a-z0-9-]+)`", row.split("|")[2])) == set(BUILTINS)
    run_row = next(line for line in README.splitlines() if line.startswith("| `ncs run SCENARIO"))
    assert "[--controller-factory SPEC]" in run_row
