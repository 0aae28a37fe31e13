"""``--tolerance T`` is defined in one place, and the definition is what the code does (issue 32, item 13).

docs/wire-contract.md called the tolerance absolute; the code (``recordings.verify.within``)
accepts ``|a - b| <= T max(1, |b|)``. The docs are read as text; the behaviour is checked on
values whose verdicts are computed here by hand from the documented formula.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from recordings.verify import first_difference

DOCS = Path(__file__).resolve().parents[1] / "docs"
FORMULA = "`|a - b| <= T max(1, |b|)`"


def test_the_wire_contract_points_at_verifys_definition_and_does_not_call_it_absolute():
    """Route: the two pages' text. verify.md holds the formula; wire-contract.md links there."""
    verify, contract = (DOCS / "verify.md").read_text(), (DOCS / "wire-contract.md").read_text()
    assert FORMULA in verify
    assert "absolutely" not in contract
    section = contract[contract.index("## What is compared"):contract.index("## The schemas as files")]
    assert "verify.md#what-ncs-verify-checks" in section
    assert re.search(r"^## What `ncs verify` checks$", verify, re.MULTILINE)  # the anchor's heading


@pytest.mark.parametrize("recorded, replayed, T, agree", [
    # |a - b| = 0.5, T max(1, |b|) = 1e-3 * 1000.5 = 1.0005: agree (an absolute 1e-3 would not)
    (1000.0, 1000.5, 1e-3, True),
    # |a - b| = 2.0 > 1e-3 * 1002 = 1.002
    (1000.0, 1002.0, 1e-3, False),
    # below 1 it is absolute: |0 - 0.0005| = 5e-4 <= 1e-3 * max(1, 5e-4) = 1e-3
    (0.0, 0.0005, 1e-3, True),
    # |0 - 0.002| = 2e-3 > 1e-3
    (0.0, 0.002, 1e-3, False),
    # T = 0: bit for bit
    (0.1 + 0.2, 0.3, 0.0, False),
])
def test_the_documented_formula_is_what_the_comparison_does(recorded, replayed, T, agree):
    """Route: each verdict computed by hand from the documented formula (in the comments)."""
    diff = first_difference({"v": recorded}, {"v": replayed}, "plan", T)
    assert (diff is None) is agree
