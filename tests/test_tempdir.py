"""The node logs of ``ncs run`` (``ncs-<run id>-*`` in the temp folder): gone after a clean run,
kept and named after a failed one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from network.launcher import RunConfig, RunFailed, run

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_a_clean_run_leaves_no_log_folder(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    out = subprocess.run([sys.executable, "-m", "network.cli", "run", "ch2-event", "--steps", "20",
                          "--out", str(tmp_path / "runs")],
                         capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "runs" / "ch2-event-s0.mcap").exists()
    assert list(tmp.glob("ncs-*")) == []


@pytest.mark.slow
def test_a_failed_run_keeps_its_log_folder_and_names_it(tmp_path, monkeypatch):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    with pytest.raises(RunFailed) as err:
        run(RunConfig(scenario="ch2-event", steps=40, out=str(tmp_path / "runs"), run_id="dies",
                      node_args={"controller": ["--inject", "5:die"]}))
    kept = list(tmp.glob("ncs-dies-*"))
    assert len(kept) == 1 and (kept[0] / "controller.err").exists()
    message = str(err.value)
    assert "controller died" in message and "\n" not in message
    assert re.search(r"node logs kept in (\S+)$", message).group(1) == str(kept[0])
