"""Build the documentation site into ``build/docs`` (``make docs``).

1. Stage ``docs/`` and README (as the landing page ``index.md``, its ``docs/`` links made
   relative to the site) into ``build/site-src``.
2. Execute each notebook of ``docs/notebooks/`` (nbclient, in its own folder, with a time
   limit per cell) and render it to Markdown with its outputs (nbconvert) beside the pages.
3. ``mkdocs build --strict``: a broken link, a missing page or an API reference that does
   not resolve fails the build.

Exit status 0 when the site is built; 1 when a notebook or the build fails (the message
names it).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
STAGE = ROOT / "build" / "site-src"
NOTEBOOKS = DOCS / "notebooks"


def stage() -> None:
    """Copy docs/ and README into the staging folder."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    shutil.copytree(DOCS, STAGE, ignore=shutil.ignore_patterns("build_site.py", "*.ipynb", "__pycache__"))
    readme = (ROOT / "README.md").read_text()
    readme = re.sub(r"\]\(docs/", "](", readme)
    readme = re.sub(r"\]\((notebooks/[\w-]+)\.ipynb\)", r"](\1.md)", readme)  # the rendered notebook
    (STAGE / "index.md").write_text(readme)


def execute_notebooks(timeout_s: int = 600) -> list[Path]:
    """Execute and render every notebook; the rendered Markdown files."""
    import nbformat
    from nbclient import NotebookClient
    from nbconvert import MarkdownExporter

    out_dir = STAGE / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        t0 = time.perf_counter()
        nb = nbformat.read(path, as_version=4)
        client = NotebookClient(nb, timeout=timeout_s, kernel_name="python3",
                                resources={"metadata": {"path": str(NOTEBOOKS)}})
        client.execute()
        body, resources = MarkdownExporter().from_notebook_node(nb, resources={"output_files_dir": f"{path.stem}_files"})
        md = out_dir / f"{path.stem}.md"
        md.write_text(body)
        for name, data in resources.get("outputs", {}).items():
            target = out_dir / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        nbformat.write(nb, out_dir / path.name)
        print(f"docs: executed {path.name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        written.append(md)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Build the documentation site into build/docs.")
    p.add_argument("--skip-notebooks", action="store_true", help="stage and build without executing the notebooks")
    args = p.parse_args(argv)
    stage()
    if args.skip_notebooks:
        for path in sorted(NOTEBOOKS.glob("*.ipynb")):
            (STAGE / "notebooks").mkdir(exist_ok=True)
            (STAGE / "notebooks" / f"{path.stem}.md").write_text(f"# {path.stem}\n\n(not executed in this build)\n")
    else:
        try:
            execute_notebooks()
        except Exception as exc:  # noqa: BLE001 - a failing notebook fails the build with its message
            print(f"docs: a notebook failed: {type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}",
                  file=sys.stderr)
            return 1
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml")],
                          cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        print("docs: mkdocs build --strict failed", file=sys.stderr)
        return 1
    print(f"docs: built {ROOT / 'build' / 'docs' / 'index.html'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
