"""A recording cut short (run stopped by a signal, recorder killed) is read up to its last
complete chunk, and the reader and ``ncs verify`` say that it is incomplete.

The fast tests cut a file written by :class:`recordings.mcap_io.RecordingWriter` at many
points; the slow one kills the recorder of a real ``ncs run``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from network import messages as wire
from network.cli import main as ncs
from recordings.mcap_io import RecordingWriter, read_recording
from recordings.verify import verify_messages

sys.path.insert(0, str(Path(__file__).parent))
from test_startup import _group  # noqa: E402  (live processes of a process group, from /proc)
from test_verify import _recording  # noqa: E402  (the synthetic recording of a perfect-network run)

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("integrity") / "run.mcap"
    w = RecordingWriter(path, {"run_id": "t", "seed": 0}, chunk_size=8 * 1024)
    for topic, log_ns, m in _recording("ch2-event", steps=200):
        w.add(topic, m["type"], wire.encode(m), log_ns)
    w.close()
    return path


def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def _verify(path: Path):
    rec = read_recording(path)
    return rec, verify_messages([(m.topic, m.log_time_ns, m.data) for m in rec.messages],
                                truncated=not rec.complete, schemas=rec.schemas)


def test_the_whole_file_is_complete_and_verifies(whole):
    rec, res = _verify(whole)
    assert rec.complete and res.ok and not res.incomplete


@pytest.mark.parametrize("fraction", [0.35, 0.5, 0.61, 0.8, 0.97, 0.999])
def test_a_cut_file_is_read_to_its_last_complete_chunk_and_its_prefix_verifies(whole, tmp_path, fraction):
    cut = _cut(whole, tmp_path / "cut.mcap", fraction)
    rec, res = _verify(cut)
    assert not rec.complete and rec.error
    assert res.incomplete
    assert res.ok, res.first.line()
    # the prefix is all the messages that came before the cut, none invented
    full = read_recording(whole).messages
    assert [m.raw for m in rec.messages] == [m.raw for m in full[: len(rec.messages)]]


def test_ncs_verify_says_incomplete_and_exits_1_unless_allowed(whole, tmp_path, capsys):
    cut = _cut(whole, tmp_path / "cut.mcap", 0.6)
    assert ncs(["verify", str(cut)]) == 1
    out, err = capsys.readouterr()
    assert "INCOMPLETE" in out and "incomplete" in err
    assert ncs(["verify", "--allow-incomplete", str(cut)]) == 0


def test_a_file_cut_inside_its_header_is_refused_with_exit_2(whole, tmp_path, capsys):
    cut = _cut(whole, tmp_path / "cut.mcap", 0.001)
    assert ncs(["verify", str(cut)]) == 2
    assert "no run metadata" in capsys.readouterr().err


def test_a_missing_file_is_exit_2(tmp_path, capsys):
    assert ncs(["verify", str(tmp_path / "nothing.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_a_file_that_is_not_mcap_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not an mcap file\n")
    assert ncs(["verify", str(bad)]) == 2


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_run_whose_recorder_is_killed_leaves_a_readable_incomplete_recording(tmp_path):
    """Kill the recorder of a real `ncs run` mid-run: the file reads up to its last chunk."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "network.cli", "run", "ch2-event", "--steps", "20000", "--run-id", "killed",
         "--out", str(tmp_path), "--json"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        target = tmp_path / "killed.mcap"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (target.exists() and target.stat().st_size > 100_000):
            time.sleep(0.05)
        assert target.exists(), "the run did not start writing its recording"
        out, err = "", ""
        pids = _pids_of(tmp_path, proc)
        os.kill(pids["recorder"], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=20)
    assert proc.returncode != 0, "a run whose recorder died must not exit 0"
    rec, res = _verify(target)
    assert not rec.complete and res.incomplete
    assert res.ok, res.first.line()


def _start_long_run(tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    """``ncs run`` of 20000 steps in a session of its own, once its recording holds 100 kB."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "network.cli", "run", "ch2-event", "--steps", "20000", "--run-id", "stopped",
         "--out", str(tmp_path), "--json"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    target = tmp_path / "stopped.mcap"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (target.exists() and target.stat().st_size > 100_000):
        time.sleep(0.05)
    assert target.exists(), "the run did not start writing its recording"
    return proc, target


def _left_running(pgid: int, within_s: float) -> list[int]:
    """The processes of group ``pgid`` still alive after ``within_s`` seconds (from /proc)."""
    deadline = time.monotonic() + within_s
    while (left := _group(pgid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_run_stopped_by_a_signal_ends_its_nodes_and_closes_the_recording_whole(tmp_path, sig, capsys):
    """Ctrl-C or ``kill``: the launcher aborts its nodes and waits for them (none is left
    running, by /proc), and exits 130 or 143; the recorder takes the last telemetry and hops,
    says at which step the run was stopped and why, and finishes the file: it reads whole
    (footer and summary section), and ``ncs verify`` says "stopped at step N" -- not
    incomplete -- and passes without --allow-incomplete; analyze says the same.

    Before issue 28 the launcher killed the nodes at once: the file ended inside a record and
    everything after the last flush was lost.
    """
    proc, target = _start_long_run(tmp_path)
    try:
        proc.send_signal(sig)
        proc.communicate(timeout=60)
        assert _left_running(proc.pid, 10.0) == [], "nodes outlived their launcher"
    finally:
        if proc.poll() is None or _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=20)
    assert proc.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig]
    rec, res = _verify(target)
    assert rec.complete, rec.error
    steps = plant_steps(rec)
    assert not res.incomplete and res.stopped_at == steps > 0, (res.incomplete, res.stopped_at, steps)
    assert res.ok, res.first.line()
    name = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}[sig]
    stopped = [m.data["detail"] for m in rec.on("recorder/event") if m.data["kind"] == "stopped"]
    assert stopped == [{"step": steps, "reason": f"stopped by {name}"}]
    capsys.readouterr()
    assert ncs(["verify", str(target)]) == 0
    assert f"OK, stopped at step {steps}" in capsys.readouterr().out
    assert ncs(["analyze", str(target)]) == 0
    assert f"the run was stopped at step {steps}" in capsys.readouterr().err


def plant_steps(rec) -> int:
    """The steps the plant's recorded telemetry covers (the end of its last batch)."""
    return max(int(m.data["t1"]) for m in rec.on("plant/telemetry"))


def _run_dirs() -> set[str]:
    """The credentials directories of runs of id ``stopped`` in the system's temp folder."""
    import tempfile

    return {p.name for p in Path(tempfile.gettempdir()).glob("ncs-stopped-cred-*")}


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_nodes_whose_launcher_is_killed_mid_run_end_remove_its_credentials_and_close_the_recording(tmp_path):
    """SIGKILL (no clean-up possible): each node sees its launcher's PID gone and ends within
    seconds (by /proc); the first to see it removes the run's credentials directory (passwords
    inside), the recorder the run id's lock file holding the dead launcher's pid; the recording
    reads whole, up to where it stopped, and verifies."""
    before = _run_dirs()
    proc, target = _start_long_run(tmp_path)
    try:
        assert len(_run_dirs() - before) == 1, "the run's credentials directory"
        proc.kill()
        proc.wait(timeout=20)
        assert _left_running(proc.pid, 15.0) == [], "nodes outlived their launcher"
    finally:
        if _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
    assert _run_dirs() - before == set(), "the credentials directory outlived the run"
    assert not target.with_name(target.name + ".lock").exists()
    rec = read_recording(target)
    assert rec.complete and rec.on("tx/uplink/measurement")
    assert ncs(["verify", str(target)]) == 0


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("node", ["plant", "controller", "shim"])
def test_after_any_single_nodes_sigkill_verify_allow_incomplete_reports_no_false_divergence(tmp_path, node, capsys):
    """SIGKILL of one node mid-run (the shim holds up to eight transmissions' hops for the
    recorder, and dies with them): the run fails naming the node, and ``ncs verify
    --allow-incomplete`` agrees with what the recording holds -- steps after the last recorded
    transmission are named as not verified, never as a divergence. (The recorder's own SIGKILL:
    test_a_run_whose_recorder_is_killed_leaves_a_readable_incomplete_recording.)"""
    proc, target = _start_long_run(tmp_path)
    try:
        os.kill(_pids_of(tmp_path, proc)[node], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None or _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=20)
    assert proc.returncode == 1 and f"{node} died (exit status -9)" in err
    capsys.readouterr()
    code = ncs(["verify", "--allow-incomplete", str(target)])
    out = capsys.readouterr()
    assert code == 0, out.out + out.err


def _pids_of(tmp_path: Path, proc: subprocess.Popen) -> dict[str, int]:
    """PIDs of the run's nodes, from the launcher's process tree (children named by module)."""
    out = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(proc.pid)], capture_output=True, text=True).stdout
    pids = {}
    for line in out.splitlines():
        pid, _, args = line.strip().partition(" ")
        for node in ("plant", "controller", "shim", "recorder"):
            if node in args.split() or f"node {node}" in args or f"nodes {node}" in args:
                pids[node] = int(pid)
    assert "recorder" in pids, f"recorder process not found among the launcher's children: {out!r}"
    return pids


# -- damaged and foreign files (issue 28, item 5): one line from every tool, never a traceback ------
TOOLS = (["analyze"], ["verify"], ["replay"], ["trace", "--out", "{tmp}/t.csv"], ["play", "--fast"])


def _each_tool(path: Path, tmp_path: Path, capsys) -> dict[str, tuple[int, list[str]]]:
    """Every reading verb of ``ncs`` on ``path``: verb -> (exit status, stderr lines). A traceback
    would surface here as the exception itself."""
    out = {}
    for argv in TOOLS:
        argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
        code = ncs([argv[0], str(path), *argv[1:]])
        out[argv[0]] = (code, [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()])
    return out


def test_a_flipped_byte_in_the_footers_length_is_damage_read_up_to_it_in_one_line(tmp_path, capsys):
    """Route: the golden ch2-event recording with one bit set in the high bytes of its footer
    record's length (the record before the closing magic: opcode 0x02, length 20). The length is
    checked against the file's size before anything is read: every tool reads what comes before
    and names the damage in one line (verify: incomplete, exit 1; the others exit 0)."""
    data = bytearray((REPO / "recordings" / "golden" / "ch2-event.mcap").read_bytes())
    pos = len(data) - 8 - 20 - 9
    assert data[pos] == 0x02 and int.from_bytes(data[pos + 1:pos + 9], "little") == 20
    data[pos + 6] ^= 0x40  # length 20 + 2^46: a MemoryError before the check
    bad = tmp_path / "footer.mcap"
    bad.write_bytes(bytes(data))
    got = _each_tool(bad, tmp_path, capsys)
    for verb, (code, err) in got.items():
        assert code == (1 if verb == "verify" else 0), (verb, code, err)
        damage = [ln for ln in err if "claims" in ln and "bytes" in ln]
        assert len(damage) == 1, (verb, err)
    assert ncs(["verify", "--allow-incomplete", str(bad)]) == 0


def _foreign_protobuf(path: Path) -> Path:
    """An MCAP file of another program: a protobuf schema and channel, bytes that are not UTF-8."""
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="another program")
        sid = w.register_schema(name="foxglove.Log", encoding="protobuf", data=b"\x0a\x05hello\xff\xfe")
        cid = w.register_channel(topic="/log", message_encoding="protobuf", schema_id=sid)
        for i in range(5):
            w.add_message(channel_id=cid, log_time=i, data=b"\xff\xfe\x00\x81", publish_time=i)
        w.finish()
    return path


def test_a_foreign_mcap_with_protobuf_channels_is_refused_naming_the_encoding(tmp_path, capsys):
    """Route: a file written with mcap's own writer, as another program would (protobuf schema
    and channel). Every tool refuses it with exit 2 and one line that names 'protobuf'."""
    got = _each_tool(_foreign_protobuf(tmp_path / "protobuf.mcap"), tmp_path, capsys)
    for verb, (code, err) in got.items():
        assert code == 2 and len(err) == 1 and "'protobuf'" in err[0], (verb, code, err)


def test_a_foreign_mcap_with_an_ncs_metadata_record_is_refused_naming_what_it_lacks(tmp_path, capsys):
    """Route: another program's file with a metadata record named ``ncs`` (a run id and a note)
    and JSON channels, no meta message. Every tool refuses it with exit 2 and one line that lists
    the run metadata it lacks (the meta schema's required fields, written out here)."""
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="another program")
        w.add_metadata("ncs", {"run_id": '"x"', "note": '"not ours"'})
        sid = w.register_schema(name="thing", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/thing", message_encoding="json", schema_id=sid)
        for i in range(5):
            w.add_message(channel_id=cid, log_time=i, data=b'{"a": 1}', publish_time=i)
        w.finish()
    got = _each_tool(path, tmp_path, capsys)
    for verb, (code, err) in got.items():
        assert code == 2 and len(err) == 1, (verb, code, err)
        assert "lacks scenario, seed, steps, network, mode, versions, git_commit" in err[0], (verb, err)


def test_a_recorded_value_beyond_its_range_is_damage_the_readers_stop_at(whole, tmp_path, capsys):
    """Route: the synthetic recording rewritten with one measurement's seq set to 2^64 - 1 (what
    the recorder now refuses, issue 28): the readers check what they read against the schemas,
    read up to it and say where (analyze exits 0 noting the damage; verify says incomplete)."""
    rec = read_recording(whole)
    bad = tmp_path / "range.mcap"
    w = RecordingWriter(bad, {"run_id": "t", "seed": 0}, chunk_size=8 * 1024)
    hit = False
    for m in rec.messages:
        raw = m.raw
        if not hit and m.topic.endswith("tx/uplink/measurement") and m.data["seq"] == 40:
            raw = wire.encode({**m.data, "seq": 2 ** 64 - 1})
            hit = True
        w.add(m.topic, m.schema, raw, m.log_time_ns)
    w.close()
    got = _each_tool(bad, tmp_path, capsys)
    for verb, (code, err) in got.items():
        assert code in (0, 1), (verb, code, err)
        assert any("fails its schema" in ln and "18446744073709551615" in ln for ln in err), (verb, err)
    assert got["verify"][0] == 1 and got["analyze"][0] == 0
