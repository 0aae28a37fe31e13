"""The golden recordings (recordings/golden/) verify; an altered one fails and names the place.

The goldens are `ncs run` recordings of the built-in scenarios with and without delay and
loss (recordings/make_golden.py, docs/verify.md). CI verifies every one of them.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from network import messages as wire
from network.cli import main as ncs
from recordings.make_golden import GOLDEN_DIR, GOLDENS
from recordings.mcap_io import RecordingWriter, read_recording
from recordings.make_golden import GOLDEN_TOLERANCE

REPO = Path(__file__).resolve().parent.parent
RERUN = Path(sys.executable).parent / "rerun"
GOLDEN_FILES = sorted(GOLDEN_DIR.glob("*.mcap"))


def test_the_golden_set_is_the_declared_one_and_small():
    assert sorted(p.stem for p in GOLDEN_FILES) == sorted(g.name for g in GOLDENS), \
        "recordings/golden/ differs from recordings.make_golden.GOLDENS: run `ncs golden regenerate`"
    total = sum(p.stat().st_size for p in GOLDEN_FILES)
    assert total < 2_000_000, f"golden recordings total {total} bytes (keep them under 2 MB)"


def test_the_goldens_cover_both_chapters_and_a_lossy_delayed_network():
    scenarios = {g.scenario for g in GOLDENS}
    assert {"ch2-event", "ch2-periodic", "ch3-self"} <= scenarios
    assert any(g.delay_ms > 0 and g.loss > 0 and g.scenario.startswith("ch2") for g in GOLDENS)
    # chapter 3 under delay: blocked, its controllers' fallback plan is not finite (make_golden.py)
    assert any(g.loss > 0 and g.scenario.startswith("ch3") for g in GOLDENS)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("path", GOLDEN_FILES, ids=lambda p: p.stem)
def test_ncs_verify_passes_on_a_golden_recording(path, capsys):
    assert ncs(["verify", "--tolerance", str(GOLDEN_TOLERANCE), str(path)]) == 0, capsys.readouterr().out
    assert "OK" in capsys.readouterr().out


def _rewrite(src: Path, dst: Path, alter) -> None:
    """Copy a recording message by message through ``alter(topic, data) -> data or None``."""
    rec = read_recording(src)
    w = RecordingWriter(dst, rec.metadata)
    for m in rec.messages:
        data = alter(m.topic, m.data)
        w.add(m.topic, m.schema, m.raw if data is None else wire.encode(data), m.log_time_ns)
    w.close()


@pytest.mark.timeout(120)
def test_a_golden_with_one_altered_plan_value_fails_and_names_the_place(tmp_path, capsys):
    src = GOLDEN_DIR / "ch2-event-loss.mcap"
    if not src.exists():
        pytest.fail("golden ch2-event-loss.mcap missing: run `ncs golden regenerate`")
    target = {}

    def alter(topic: str, data: dict):
        if topic.endswith("tx/downlink/plan") and not target and data["plan"]["t"] >= 20:
            data = dict(data, plan=dict(data["plan"]))
            data["plan"]["inputs"] = [list(r) for r in data["plan"]["inputs"]]
            data["plan"]["inputs"][0][0] += 1e-2  # far beyond GOLDEN_TOLERANCE
            target.update(seq=data["seq"], t=data["plan"]["t"], value=data["plan"]["inputs"][0][0], topic=topic)
            return data
        return None

    altered = tmp_path / "altered.mcap"
    _rewrite(src, altered, alter)
    assert ncs(["verify", "--tolerance", str(GOLDEN_TOLERANCE), str(altered)]) == 1
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "controller:" in ln)
    assert f"topic={target['topic']}" in line
    assert f"field=seq={target['seq']}:plan.inputs[0][0]" in line
    assert f"recorded={target['value']!r}" in line
    assert re.search(r"controller: t=[0-9.]+ ", line)


@pytest.mark.timeout(120)
def test_a_golden_copied_unchanged_still_verifies(tmp_path):
    src = GOLDEN_DIR / "ch2-event.mcap"
    copy = tmp_path / "copy.mcap"
    _rewrite(src, copy, lambda topic, data: None)
    assert ncs(["verify", "--tolerance", str(GOLDEN_TOLERANCE), str(copy)]) == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("path", GOLDEN_FILES, ids=lambda p: p.stem)
def test_a_golden_passes_rerun_mcap_check(path):
    proc = subprocess.run([str(RERUN), "mcap", "check", str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.timeout(60)
def test_a_golden_opens_in_rerun_mcap_convert(tmp_path):
    out = tmp_path / "golden.rrd"
    proc = subprocess.run([str(RERUN), "mcap", "convert", str(GOLDEN_FILES[0]), "-o", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0


def test_the_recording_format_doc_names_every_message_type_and_topic():
    doc = (REPO / "docs" / "recording-format.md").read_text()
    for name in wire.SCHEMAS:
        assert f"`{name}`" in doc, f"docs/recording-format.md does not document message type {name!r}"
    for topic in ("tx/uplink/measurement", "rx/uplink/measurement", "tx/downlink/plan", "rx/downlink/plan",
                  "plant/telemetry", "/meta", "shim/uplink/drop"):
        assert topic in doc


def test_ncs_verify_json_reports_counts_and_the_first_divergence(tmp_path, capsys):
    assert ncs(["verify", "--json", "--tolerance", str(GOLDEN_TOLERANCE), str(GOLDEN_DIR / "ch2-event.mcap")]) == 0
    report = __import__("json").loads(capsys.readouterr().out)
    assert report["ok"] is True and report["first"] is None and report["counts"]["plans"] > 0


def test_a_negative_tolerance_is_bad_input(capsys):
    assert ncs(["verify", "--tolerance", "-1", str(GOLDEN_DIR / "ch2-event.mcap")]) == 2


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_regenerating_a_golden_gives_the_same_messages(tmp_path):
    """Virtual time: the same scenario, seed and run id record the same messages on every
    channel, in the same order (diag and the run metadata, which names the git commit and
    package versions, left out). Expected value: the committed golden. Across channels, messages
    of one virtual instant (the nodes' final reports) are written in the order they arrive,
    which the processes' scheduling decides: that order is not compared."""
    from recordings.make_golden import regenerate

    name = "ch3-tube-self"
    (new,) = regenerate([name], out_dir=tmp_path)

    def content(path: Path) -> dict:
        by_topic: dict = {}
        for c in read_recording(path).content():
            if not c[0].endswith("/meta"):
                by_topic.setdefault(c[0], []).append(c)
        return by_topic

    assert content(new) == content(GOLDEN_DIR / f"{name}.mcap")
