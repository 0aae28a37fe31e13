"""The wire's JSON schemas as files (docs/schemas/<type>.json), from :data:`network.messages.SCHEMAS`.

``python -m network.wire_schemas [DIR]`` writes them; ``tests/test_play.py`` checks that the
files in docs/schemas are current.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from network.messages import FORMAT_VERSION, SCHEMAS

DEFAULT_DIR = Path(__file__).resolve().parent.parent / "docs" / "schemas"


def schema_files() -> dict[str, str]:
    """File name -> text of every schema (sorted keys, two-space indent, a final newline)."""
    out = {f"{name}.json": json.dumps({**schema, "x-ncs-format-version": FORMAT_VERSION}, indent=2,
                                      sort_keys=True, ensure_ascii=False) + "\n"
           for name, schema in SCHEMAS.items()}
    return out


def write_schemas(directory: str | Path = DEFAULT_DIR) -> list[Path]:
    """Write :func:`schema_files` into ``directory``; the paths written."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in schema_files().items():
        (d / name).write_text(text, encoding="utf-8")
        paths.append(d / name)
    return paths


if __name__ == "__main__":
    for path in write_schemas(sys.argv[1] if len(sys.argv) > 1 else DEFAULT_DIR):
        print(path)
