"""``ncs play``: playback over zenoh, the controller test, the wire contract's files and example."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from network import play as player
from network.cli import main as ncs
from network.session import free_port, open_session, tcp
from network.wire_schemas import DEFAULT_DIR, schema_files
from recordings.mcap_io import RecordingWriter, read_recording
from recordings.make_golden import GOLDEN_TOLERANCE

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = sorted((ROOT / "recordings" / "golden").glob("*.mcap"))
CH2 = ROOT / "recordings" / "golden" / "ch2-event.mcap"
EXAMPLE = ROOT / "docs" / "examples" / "lqr_controller.py"
EXAMPLE_SCENARIO = ROOT / "docs" / "examples" / "lqr_scenario.toml"  # the example's recording (wire-contract.md)
# the example's law, u = sat(K x) in 3-step scheduled plans, as the multi-process tests' controller
FACTORY = f"{Path(__file__).resolve().parent / 'test_run_multiprocess.py'}:fixed_gain"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _rewrite(src: Path, dst: Path, edit=None, metadata: dict | None = None) -> None:
    rec = read_recording(src)
    w = RecordingWriter(dst, metadata if metadata is not None else rec.metadata)
    for m in rec.messages:
        raw = m.raw
        if edit is not None:
            raw = edit(m) or raw
        w.add(m.topic, m.schema, raw, m.log_time_ns)
    w.close()


def _play(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "network.cli", "play", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT)


# -- fast ----------------------------------------------------------------------------------------------
def test_schema_files_are_current():
    for name, text in schema_files().items():
        path = DEFAULT_DIR / name
        assert path.exists() and path.read_text(encoding="utf-8") == text, \
            f"docs/schemas/{name} is stale: run python -m network.wire_schemas"


def test_the_json_of_a_controller_test_holds_counts_timed_out_included():
    """Issue 32, item 11: ``timed_out`` was null (or a sentence) where the other keys are counts.
    Route: the documented key list (docs/wire-contract.md) and the JSON types by hand: every
    count an int, 0 for a test where nothing happened yet."""
    counts = player.TestResult().as_json()
    assert {k: counts[k] for k in ("measurements", "answered", "matched", "rejected", "timed_out")} == \
        {"measurements": 0, "answered": 0, "matched": 0, "rejected": 0, "timed_out": 0}
    assert type(counts["timed_out"]) is int


def test_max_abs_diff_and_retarget():
    assert player.max_abs_diff({"a": [1.0, 2.0]}, {"a": [1.5, 2.0], "b": 3}) == 0.5
    assert player.retarget("ncs/r1/tx/uplink/measurement", "r1", "r2") == "ncs/r2/tx/uplink/measurement"
    assert player.retarget("ncs/r1/meta", "r1", None) == "ncs/r1/meta"


def test_an_older_format_is_refused_in_one_line(tmp_path, capsys):
    old = tmp_path / "old.mcap"
    _rewrite(CH2, old, metadata={**read_recording(CH2).metadata, "format_version": 3})
    assert ncs(["play", str(old), "--fast"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "format version 3" in err[0]


def test_a_damaged_recording_plays_its_prefix_and_says_so(tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = CH2.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert ncs(["play", str(cut), "--fast", "--keys", "uplink"]) == 0
    out = capsys.readouterr()
    assert "damaged" in out.err and "intact prefix" in out.err
    assert "messages played" in out.out


def test_bad_keys_and_missing_file_are_bad_input(tmp_path, capsys):
    assert ncs(["play", str(tmp_path / "none.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err


# -- slow: real processes ------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("golden", GOLDEN, ids=lambda p: p.stem)
def test_the_self_test_passes_on_every_golden(golden):
    """A live controller node (``ncs node controller``, started by the self-test) answers every
    recorded delivery of each golden as recorded. Called in process (``ncs play``'s own
    function; the verb's output is tested on an altered golden below): a second of start-up
    less per golden."""
    res = player.test_controller(player.load(golden), tolerance=GOLDEN_TOLERANCE, timeout_s=30.0)
    counts = res.as_json()
    assert res.ok, counts
    assert counts["measurements"] == counts["answered"] == counts["matched"] > 0
    assert counts["first_divergence"] is None  # within GOLDEN_TOLERANCE (made on another machine)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_altered_plan_is_named(tmp_path):
    altered = tmp_path / "altered.mcap"

    def edit(m):
        if m.topic.endswith("/tx/downlink/plan") and m.data["seq"] == 5:
            d = json.loads(m.raw)
            d["plan"]["inputs"][1][0] += 0.25
            return json.dumps(d).encode()
        return None

    _rewrite(CH2, altered, edit)
    r = _play(str(altered), "--test-controller", "--timeout-s", "30")
    assert r.returncode == 1
    assert "DIVERGED" in r.stdout and "seq=5:plan.inputs[1][0]" in r.stdout, r.stdout + r.stderr


def _example(run_id: str, port: int, program: Path = EXAMPLE) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(program), "--run-id", run_id, "--listen", tcp(port)],
                            env={**os.environ, "PYTHONPATH": ""}, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


EXAMPLE_GAIN = "K = np.array([[-0.4991, -0.9546]])"


def _example_with_gain_off(tmp_path: Path) -> Path:
    """A copy of the example controller whose gain is K x 1.001 (issue 32, item 12)."""
    text = EXAMPLE.read_text()
    assert text.count(EXAMPLE_GAIN) == 1
    off = tmp_path / "lqr_gain_off.py"
    off.write_text(text.replace(EXAMPLE_GAIN, "K = 1.001 * np.array([[-0.4991, -0.9546]])"))
    return off


def _load_example(path: Path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_documented_recording_keeps_the_examples_inputs_inside_u(tmp_path):
    """Issue 32, item 12: the example's recording saturated at ±5 throughout, so a copy of the
    example with K x 1.001 answered every measurement alike. Route: the documented run's law
    (the factory ``fixed_gain``) simulated in process on the documented scenario, its inputs
    read with numpy (strictly inside |u| <= 5 on every step); then the example's ``plan`` and
    the K x 1.001 copy's on each sampled state, compared as ``ncs play`` compares (tolerance
    0): every plan differs."""
    from controller.scenario import load_scenario
    from network.nodes.runtime import load_factory
    from plant.simulation import simulate
    from recordings.verify import first_difference

    scn = load_scenario(str(EXAMPLE_SCENARIO))
    traj = simulate(scn, seed=0, steps=60, controller=load_factory(FACTORY)(scn))
    assert np.abs(traj.u).max() < 5.0 - 1e-6
    example, off = _load_example(EXAMPLE), _load_example(_example_with_gain_off(tmp_path))
    sampled = traj.trigger_times
    assert len(sampled) == 20
    for t in sampled:
        a, b = example.plan(t, traj.x[t].tolist()), off.plan(t, traj.x[t].tolist())
        assert first_difference(a, b, "plan", 0.0) is not None, t


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_third_party_example_passes_the_same_law_and_fails_ch2_event(tmp_path):
    """The documented example (docs/wire-contract.md) on the documented recording: it passes, a
    copy with K x 1.001 and the thesis' recording fail. Route: real processes, the verdicts of
    ``ncs play`` and ``ncs verify``."""
    r = subprocess.run([sys.executable, "-m", "network.cli", "run", str(EXAMPLE_SCENARIO), "--steps", "60",
                        "--run-id", "lqr", "--out", str(tmp_path), "--controller-factory", FACTORY],
                       capture_output=True, text=True, timeout=240, env=ENV, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    # ncs verify of that run: only with its factory (which agrees), not with the scenario's
    # controller (which would "diverge" at its design message); another law diverges
    from controller.errors import UsageError
    from network.cli.verify import verify_file

    with pytest.raises(UsageError, match="came from --controller-factory .*test_run_multiprocess.py:fixed_gain"):
        verify_file(tmp_path / "lqr.mcap")
    res = verify_file(tmp_path / "lqr.mcap", factory=FACTORY)
    assert res.ok and not res.incomplete and res.counts["plans"] == 20 and res.notes == [], res.notes
    other = verify_file(tmp_path / "lqr.mcap", factory="controller.registry:build_controller")
    assert not other.ok and other.first.check == "controller" and "the run's controller was" in other.notes[0]
    # ncs play's self-test likewise: refused without the factory, every plan matched with it
    # (the self-test starts the controller node of a built-in scenario: a run of ch2-event itself)
    r = subprocess.run([sys.executable, "-m", "network.cli", "run", "ch2-event", "--steps", "60",
                        "--run-id", "lqr-builtin", "--out", str(tmp_path), "--controller-factory", FACTORY],
                       capture_output=True, text=True, timeout=240, env=ENV, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    r = _play(str(tmp_path / "lqr-builtin.mcap"), "--test-controller")
    assert r.returncode == 2 and "--controller-factory" in r.stderr and "fixed_gain" in r.stderr, r.stderr
    r = _play(str(tmp_path / "lqr-builtin.mcap"), "--test-controller", "--controller-factory", FACTORY, "--json")
    assert r.returncode == 0, r.stderr
    counts = json.loads(r.stdout)
    assert counts["matched"] == counts["measurements"] == 20
    # the example passes; a copy with K x 1.001 fails on the same recording (issue 32, item 12)
    cases = ((tmp_path / "lqr.mcap", "lqr", EXAMPLE, True), (tmp_path / "lqr.mcap", "lqr", _example_with_gain_off(tmp_path), False),
             (CH2, "ch2-event", EXAMPLE, False))
    for rec, run_id, program, ok in cases:
        port = free_port()
        proc = _example(run_id, port, program)
        try:
            r = _play(str(rec), "--test-controller", "--connect", tcp(port), "--timeout-s", "10", "--json")
        finally:
            proc.kill()
            proc.wait(timeout=10)
        counts = json.loads(r.stdout)
        assert counts["timed_out"] == 0  # a count, 0 where every measurement was answered (issue 32, item 11)
        if ok:
            assert r.returncode == 0, r.stderr
            assert counts["matched"] == counts["measurements"] > 0
        else:
            assert r.returncode == 1
            assert "DIVERGED: controller:" in r.stderr and "field=" in r.stderr and "recorded=" in r.stderr
            assert counts["first_divergence"] is not None


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_garbage_answers_are_rejected_and_counted(tmp_path):
    port = free_port()
    session = open_session([tcp(port)], [])
    stop = threading.Event()

    def answer(sample: zenoh.Sample) -> None:
        session.put("ncs/ch2-periodic/tx/downlink/plan", b'{"type": "plan", "seq": "seven"}')

    sub = session.declare_subscriber("ncs/ch2-periodic/rx/uplink/measurement", answer)
    try:
        r = _play(str(ROOT / "recordings" / "golden" / "ch2-periodic.mcap"), "--test-controller", "--connect",
                  tcp(port), "--timeout-s", "2", "--json")
    finally:
        stop.set()
        sub.undeclare()
        session.close()
    assert r.returncode == 1
    counts = json.loads(r.stdout)
    assert counts["rejected"] >= 1 and counts["answered"] == 0
    assert counts["timed_out"] == 1  # a count (issue 32, item 11): the first unanswered measurement ends the test
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "rejected" in err[0] and "FAILED: no answer to the measurement of step 0" in err[0]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_an_unreachable_endpoint_is_one_line_and_bad_input():
    r = _play(str(CH2), "--test-controller", "--connect", tcp(free_port()), "--peers-timeout-s", "2", timeout=50)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "peers" in err[0]


def _digest(content) -> str:
    h = hashlib.sha256()
    for topic, t, raw in sorted(content):  # the order within one log time follows the recorder's flushes
        if topic.endswith("/meta"):
            continue  # the recorder writes its own run metadata (versions, commit)
        h.update(topic.encode() + b"\0" + str(t).encode() + b"\0" + raw)
    return h.hexdigest()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_playback_into_a_recorder_round_trips(tmp_path):
    rec = read_recording(CH2)
    meta = rec.metadata
    port = free_port()
    out = tmp_path / "again.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "network.nodes", "recorder", "--run-id", meta["run_id"], "--scenario",
         meta["scenario"]["name"], "--seed", str(meta["seed"]), "--steps", str(meta["steps"]),
         "--network-json", json.dumps(meta["network"]), "--listen", tcp(port), "--recording", str(out),
         "--idle-timeout-s", "20"], env=ENV, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        r = _play(str(CH2), "--fast", "--connect", tcp(port), "--wait-for", "recorder", timeout=60)
        assert r.returncode == 0, r.stderr
        assert recorder.wait(timeout=60) == 0, recorder.stderr.read().decode()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    again = read_recording(out)
    assert again.complete
    a = sorted(c for c in again.content() if not c[0].endswith("/meta"))
    b = sorted(c for c in rec.content() if not c[0].endswith("/meta"))
    assert _digest(again.content()) == _digest(rec.content()), (
        [(c[0], c[1], c[2][:120]) for c in a if c not in b][:3], [(c[0], c[1], c[2][:120]) for c in b if c not in a][:3])


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ctrl_c_stops_a_looping_play_with_130():
    import signal

    proc = subprocess.Popen([sys.executable, "-m", "network.cli", "play", str(CH2), "--loop", "--rate", "10"],
                            env=ENV, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(3.0)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 130
        assert "interrupted" in proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
