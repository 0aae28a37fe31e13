"""The fixed mutants of ``make mutate`` (tests/mutate.py) still apply to the code as it is."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("ncs_mutate", ROOT / "tests" / "mutate.py")
mutate = sys.modules.setdefault("ncs_mutate", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(mutate)


@pytest.mark.parametrize("mutant", mutate.MUTANTS, ids=lambda m: m.name)
def test_each_mutants_text_occurs_once_in_its_file(mutant):
    """Route: the source file read as text. A mutant whose text moved (a refactor) would make
    ``make mutate`` stop with an error instead of testing the suite; this finds it in the fast
    suite, and the mutation changes the text."""
    text = (ROOT / mutant.path).read_text()
    assert text.count(mutant.old) == 1, f"{mutant.name}: update tests/mutate.py ({mutant.path} changed)"
    assert mutant.new != mutant.old
