"""The controller factories the docs name exist (a user copies the command)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from network.nodes.runtime import load_factory

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NAMED = sorted({(doc.name, spec) for doc in DOCS
                for spec in re.findall(r"--controller-factory\s+([^\s`]+:[A-Za-z_]\w*)", doc.read_text())
                if not spec.startswith(("FILE.py", "MODULE", "SPEC"))})


def test_the_docs_name_a_factory():
    """The scan finds the example's command (docs/wire-contract.md): the regular expression is not blind."""
    assert ("wire-contract.md", "tests/test_run_multiprocess.py:fixed_gain") in NAMED


@pytest.mark.parametrize("doc,spec", NAMED)
def test_every_factory_a_doc_names_loads_from_the_repository_root(doc, spec):
    """Loaded as ``ncs run`` loads it (``load_factory``), the path relative to the repository's root,
    where the docs' commands run; docs/wire-contract.md once named ``tests/test_play.py:lqr``, which
    had gone."""
    target, _, name = spec.rpartition(":")
    assert callable(load_factory(f"{ROOT / target}:{name}" if target.endswith(".py") else spec))
