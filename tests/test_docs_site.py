"""The documentation site builds from the tree, runs its notebooks, and fails on a broken reference.

Route: ``make docs``' own script (docs/build_site.py) in a subprocess, and the site it writes
read back as HTML; the strictness is checked by building our mkdocs configuration on a page
that references an API name that does not exist.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.slow


@pytest.mark.timeout(900)
def test_the_site_builds_with_its_api_reference_and_executed_notebooks():
    proc = subprocess.run([sys.executable, str(ROOT / "docs" / "build_site.py")], cwd=ROOT, capture_output=True,
                          text=True, timeout=880)
    assert proc.returncode == 0, proc.stderr[-3000:]
    site = ROOT / "build" / "docs"
    index = (site / "index.html").read_text()
    assert "The two commands" in index  # README is the landing page
    api = (site / "api.html").read_text()
    for name in ("load_scenario", "simulate", "network.api.run", "sweep", "read", "Result", "frame", "messages"):
        assert name in api, name
    for page in ("table-2-1-and-a-front", "your-own-system"):
        html = (site / "notebooks" / f"{page}.html").read_text()
        assert "<img" in html and "Traceback" not in html, page  # executed, with its plot
    assert "ch2-event" in (site / "notebooks" / "table-2-1-and-a-front.html").read_text()


def test_a_broken_api_reference_fails_the_strict_build(tmp_path):
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    docs = tmp_path / "src"
    docs.mkdir()
    (docs / "index.md").write_text("# x\n\n::: network.api.no_such_function\n")
    config.update(docs_dir=str(docs), site_dir=str(tmp_path / "site"), nav=[{"Home": "index.md"}])
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(config))
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(tmp_path / "mkdocs.yml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(ROOT), "NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode != 0
    assert "no_such_function" in proc.stderr
