"""The project's documentation as one text: README (the landing page) and every page of docs/.

Tests that check what the documentation says read this, so a table or a sentence may live on
whichever page the site puts it.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def documentation_text() -> str:
    """README.md and docs/*.md, concatenated."""
    return "\n".join(p.read_text() for p in PAGES)
