"""``make setup`` with an interpreter it must refuse, or an install that fails (issue 32, item 7).

Route: the real Makefile run by GNU make in a scratch copy of the project's two files it reads
(Makefile, pyproject.toml), with stand-in interpreters written here as shell scripts (a
"Python 3.10" that fails every version check; a Python whose venv's pip fails at once), so no
package is downloaded. What is checked is what the issue reports: the one-line error (beside
make's own ``make: *** [...] Error 1``), and that no half-made ``.venv`` is left for the next
``make setup`` to reuse.
"""

from __future__ import annotations

import shutil
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="GNU make is not installed")

# A stand-in for python3.10: every `-c` check fails (as sys.version_info (3, 10) does), `-c`
# asking for the version prints 3.10.12, and `-m venv DIR` makes a venv whose python fails.
PY310 = """#!/bin/sh
case "$*" in
  *platform*) echo 3.10.12; exit 0;;
  -c*) exit 1;;
  "-m venv "*) mkdir -p "$3/bin"; printf '#!/bin/sh\\nexit 1\\n' > "$3/bin/python"; chmod +x "$3/bin/python"; exit 0;;
esac
exit 1
"""

# A Python in range whose new venv cannot install anything (pip exits 1 at once).
PY_OK_PIP_FAILS = """#!/bin/sh
case "$*" in
  *platform*) echo 3.12.0; exit 0;;
  -c*) exit 0;;
  "-m venv "*) mkdir -p "$3/bin"; printf '#!/bin/sh\\ncase "$*" in -c*) exit 0;; esac\\nexit 1\\n' > "$3/bin/python"; chmod +x "$3/bin/python"; exit 0;;
esac
exit 1
"""


def _project(tmp_path: Path, **scripts: str) -> Path:
    proj = tmp_path / "proj"
    proj.mkdir()
    for name in ("Makefile", "pyproject.toml"):
        shutil.copy(ROOT / name, proj / name)
    for name, text in scripts.items():
        p = tmp_path / name
        p.write_text(text)
        p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return proj


def _make_setup(proj: Path, py: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", f"PY={py}", "setup"], cwd=proj, capture_output=True,
                          text=True, timeout=60)


def test_an_interpreter_out_of_range_is_one_line_and_makes_no_venv(tmp_path):
    """``make PY=python3.10 setup``: refused before a ``.venv`` is made, in one line naming the
    version; run twice, the second answer is the same (nothing half-made was reused)."""
    proj = _project(tmp_path, python310=PY310)
    for _ in range(2):
        out = _make_setup(proj, tmp_path / "python310")
        assert out.returncode != 0
        errors = [line for line in out.stderr.splitlines() if line.startswith("make: ") and "***" not in line]
        assert len(errors) == 1 and "3.10.12" in errors[0] and "3.11-3.13" in errors[0], out.stderr
        assert not (proj / ".venv").exists()


def test_a_failed_install_removes_the_venv_it_made(tmp_path):
    """A Python in range whose install fails: the new ``.venv`` does not stay behind."""
    proj = _project(tmp_path, python312=PY_OK_PIP_FAILS)
    out = _make_setup(proj, tmp_path / "python312")
    assert out.returncode != 0
    assert "the install failed" in out.stderr
    assert not (proj / ".venv").exists()


def test_an_existing_venv_of_another_version_is_refused_with_the_remedy(tmp_path):
    """A ``.venv`` left by an older ``make`` with Python 3.10 in it: one line saying so and how
    to remove it, and the venv is left as it was (it is not ours to delete)."""
    proj = _project(tmp_path, python310=PY310)
    (proj / ".venv" / "bin").mkdir(parents=True)
    shutil.copy(tmp_path / "python310", proj / ".venv" / "bin" / "python")
    out = _make_setup(proj, tmp_path / "python310")
    assert out.returncode != 0
    errors = [line for line in out.stderr.splitlines() if line.startswith("make: ") and "***" not in line]
    assert len(errors) == 1 and "holds Python 3.10.12" in errors[0] and "rm -rf .venv" in errors[0], out.stderr
    assert (proj / ".venv" / "bin" / "python").exists()
