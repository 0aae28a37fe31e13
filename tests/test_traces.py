"""Networks from traces: ``network.trace`` replayed by the shim's links, ``ncs trace`` extracting one.

Independent routes: the trace file read back with the :mod:`csv` module (what each message
must have met), the run the trace was extracted from (a virtual run replays to the same
summary; a real-time run to the same trajectory up to the step ``ncs trace`` names), and the
real launcher with its shim node replaying the same file.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.errors import ScenarioError
from controller.scenario import load_scenario
from network.cli import main
from network.virtual import run_in_process
from recordings.run_data import run_data_from_messages

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def factory(ch2_design):
    from controller.interpolation import InterpolationMPC

    return lambda s: InterpolationMPC.from_scenario(s, design=ch2_design)


def _csv_rows(path: Path) -> dict[str, list[dict]]:
    """The trace as the csv module reads it: rows per link, comment lines skipped."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    return {link: [r for r in rows if r["link"] == link] for link in ("uplink", "downlink")}


def _fates(run) -> dict[str, dict[int, tuple[bool, float | None]]]:
    """Per link, seq -> (lost, delay_ms) of every message the run sent."""
    return {link: {m.seq: (m.status == "dropped", m.delay_ms) for m in run.messages(link)}
            for link in ("uplink", "downlink")}


def test_a_trace_by_seq_is_replayed_message_by_message_and_repeats_past_its_end(tmp_path, factory):
    """Message k of a link meets row k mod K of the file (read back with csv)."""
    path = tmp_path / "t.csv"
    lines = ["# a hand-written trace", "link,seq,delay_ms,lost"]
    lines += [f"uplink,{k},{(3 * k) % 7}.5,{int(k % 5 == 3)}" for k in range(11)]
    lines += [f"downlink,{k},{(2 * k) % 13},{int(k % 4 == 1)}" for k in range(6)]
    path.write_text("\n".join(lines) + "\n")
    scn = load_scenario("ch2-event").replace(network={"trace": str(path)})
    run = run_data_from_messages(run_in_process(scn, 0, 150, controller_factory=factory).messages)
    rows = _csv_rows(path)
    for link, fates in _fates(run).items():
        assert len(fates) > len(rows[link])  # the run goes past the trace's end
        for seq, (lost, delay) in fates.items():
            row = rows[link][seq % len(rows[link])]
            assert lost == (row["lost"] == "1"), (link, seq)
            if not lost:
                assert delay == float(row["delay_ms"]), (link, seq)


def test_a_trace_by_time_gives_each_message_the_row_in_force_when_it_is_sent(tmp_path, factory):
    """The row of a message is the last with t_s <= its send time, the trace repeating after
    its last time plus its mean spacing (brute force over the csv rows)."""
    path = tmp_path / "t.csv"
    times = [0.0, 0.05, 0.12, 0.2, 0.33]
    body = ["link,t_s,delay_ms,lost"] + [f"uplink,{t},{4 * i + 1},{int(i == 2)}" for i, t in enumerate(times)]
    path.write_text("\n".join(body) + "\n")
    scn = load_scenario("ch2-event").replace(network={"trace": str(path)})
    run = run_data_from_messages(run_in_process(scn, 1, 200, controller_factory=factory).messages)
    rows = _csv_rows(path)["uplink"]
    period = times[-1] + (times[-1] - times[0]) / (len(times) - 1)
    for msg in run.uplink:
        t = msg.sent_s % period
        row = [r for r in rows if float(r["t_s"]) <= t + 1e-12][-1]
        assert (msg.status == "dropped") == (row["lost"] == "1"), msg.seq
        if msg.status != "dropped":
            assert msg.delay_ms == float(row["delay_ms"])
    assert run.uplink[-1].sent_s > period  # it did wrap
    assert all(m.delay_ms == 0.0 for m in run.downlink)  # a link the file does not name keeps its models


@pytest.mark.parametrize("body, match", [
    ("link,seq,delay\nuplink,0,1", "unknown column 'delay'"),
    ("link,seq,t_s,delay_ms,lost\n", "exactly one of the columns seq or t_s"),
    ("link,seq,delay_ms,lost\nuplink,0,1,0\nuplink,2,1,0", "seq 1 is missing"),
    ("link,seq,delay_ms,lost\nuplink,0,1,0\nuplink,0,1,0", "twice"),
    ("link,t_s,delay_ms,lost\nuplink,0.1,1,0\nuplink,0.1,2,0", "does not come after"),
    ("link,seq,delay_ms,lost\nuplink,0,-1,0", "delay_ms must be a finite number >= 0"),
    ("link,seq,delay_ms,lost\nuplink,0,1,maybe", "lost must be 0 or 1"),
    ("link,seq,delay_ms,lost\nsidelink,0,1,0", "link must be uplink or downlink"),
    ("link,seq,delay_ms,lost\n", "no rows"),
])
def test_a_bad_trace_is_refused_at_load_with_one_line_naming_the_line(tmp_path, body, match):
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(ScenarioError, match=match) as exc:
        load_scenario("ch2-event").replace(network={"trace": str(path)})
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)


def test_a_missing_trace_or_one_beside_a_delay_model_is_refused(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read it"):
        load_scenario("ch2-event").replace(network={"trace": str(tmp_path / "none.csv")})
    path = tmp_path / "t.csv"
    path.write_text("link,seq,delay_ms,lost\nuplink,0,1,0\n")
    with pytest.raises(ScenarioError, match="network.loss: the trace"):
        load_scenario("ch2-event").replace(network={"trace": str(path), "loss": 0.1})
    # the link the trace does not name keeps its own models
    net = load_scenario("ch2-event").replace(network={"trace": str(path), "downlink": {"loss": 0.1}}).net
    assert net.downlink.loss == 0.1 and net.trace.downlink is None


def test_a_scenario_files_trace_is_relative_to_the_file(tmp_path, monkeypatch):
    """The same file loaded from another directory finds its trace; the table records it absolute."""
    (tmp_path / "nets").mkdir()
    (tmp_path / "nets" / "t.csv").write_text("link,seq,delay_ms,lost\ndownlink,0,2.5,0\n")
    (tmp_path / "s.toml").write_text('base = "ch2-event"\n[network]\ntrace = "nets/t.csv"\n')
    monkeypatch.chdir(REPO)
    scn = load_scenario(str(tmp_path / "s.toml"))
    assert scn.net.trace.downlink.delays_ms == (2.5,)
    assert scn.network["trace"] == str((tmp_path / "nets" / "t.csv").resolve())


def test_a_virtual_runs_trace_replays_the_same_run(tmp_path, factory):
    """ncs trace of a lossy, jittered virtual run, replayed by seq and by time: the same summary."""
    from recordings.virtual_run import in_process_summary

    scn = load_scenario("ch2-event").replace(network={"loss": 0.15, "delay_ms": 2.0, "jitter_ms": 9.0})
    ref = in_process_summary(scn, 5, 120, record=tmp_path / "a.mcap", controller_factory=factory)
    for by in ("seq", "time"):
        out = tmp_path / f"a-{by}.csv"
        assert main(["trace", str(tmp_path / "a.mcap"), "--out", str(out), "--by", by]) == 0
        got = in_process_summary(load_scenario("ch2-event").replace(network={"trace": str(out)}), 5, 120,
                                 controller_factory=factory)
        for key in ref:
            if key not in ("solve_time_us", "recording"):
                assert got[key] == ref[key], (by, key)
    assert ref["transmissions"]["uplink"]["dropped"] > 0


def test_ncs_trace_refuses_a_missing_recording_with_exit_2(tmp_path, capsys):
    assert main(["trace", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "t.csv")]) == 2
    assert "no such recording" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.wallclock
@pytest.mark.timeout(300)
def test_a_realtime_runs_trace_replays_per_seq_in_process_and_through_the_shim_node(tmp_path):
    """A --realtime run's recording -> ncs trace -> replayed: each message meets its row (csv),
    the replay's trajectory is the real-time run's up to the step ncs trace names, and the real
    shim node (ncs run in virtual time) replays the file exactly as the in-process engine does."""
    from network.launcher import RunConfig, run
    from recordings.mcap_io import plant_trajectory, read_recording
    from recordings.virtual_run import in_process_summary

    STEPS = 200
    net = {"loss": 0.1, "resend_timeout_ms": 60.0}
    rt = run(RunConfig(scenario="ch2-event", seed=2, steps=STEPS, out=str(tmp_path), network=net, realtime=True,
                       period_ms=2.0, run_id="rt", watchdog_s=30.0))
    trace = tmp_path / "rt.csv"
    out = subprocess.run([sys.executable, "-m", "network.cli", "trace", rt["recording"], "--out", str(trace),
                          "--json"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    rows = _csv_rows(trace)
    assert len(rows["uplink"]) == rt["transmissions"]["uplink"]["sent"]
    assert sum(r["lost"] == "1" for r in rows["uplink"] + rows["downlink"]) == \
        rt["transmissions"]["uplink"]["dropped"] + rt["transmissions"]["downlink"]["dropped"] > 0
    replay = {"trace": str(trace), "resend_timeout_ms": 60.0}
    scn = load_scenario("ch2-event").replace(network=replay)
    mine = in_process_summary(scn, 2, STEPS, record=tmp_path / "replay.mcap")
    fates = _fates(run_data_from_messages(read_recording(tmp_path / "replay.mcap").stream()))
    for link, by_seq in fates.items():
        for seq, (lost, delay) in by_seq.items():
            row = rows[link][seq % len(rows[link])]
            assert lost == (row["lost"] == "1") and (lost or delay == float(row["delay_ms"])), (link, seq)
    a, b = plant_trajectory(read_recording(rt["recording"])), plant_trajectory(read_recording(tmp_path / "replay.mcap"))
    until = info["exact_until_step"] or STEPS
    assert until > 0
    assert np.array_equal(a["x"][:until + 1], b["x"][:until + 1]) and a["plan_t"][:until] == b["plan_t"][:until]
    real = run(RunConfig(scenario="ch2-event", seed=2, steps=STEPS, out=str(tmp_path), network=replay,
                         run_id="replay", watchdog_s=30.0, overwrite=True))  # replaces the engine's replay.mcap
    for key in mine:
        if key not in ("solve_time_us", "recording", "run_id"):
            assert real[key] == mine[key], key
    assert not math.isnan(mine["Jp"])


def test_launcher_makes_a_relative_trace_override_absolute(tmp_path, monkeypatch):
    """The nodes run in the project's folder, so ``ncs run --network-json '{"trace": ...}'``
    with a path relative to the caller must reach them absolute. Expected value: the path
    joined to the caller's working directory by hand."""
    from network.launcher import RunConfig, caller_config

    monkeypatch.chdir(tmp_path)
    cfg = caller_config(RunConfig(scenario="ch2-event", network={"trace": "net/trace.csv", "loss": 0.0}))
    assert cfg.network == {"trace": str(tmp_path / "net" / "trace.csv"), "loss": 0.0}


def test_a_realtime_runs_last_measurement_left_unanswered_gets_a_row_past_the_end():
    """A real-time run can end while the controller still computes its last answer (seen in CI:
    a least-violation solve at a state far outside the region, longer than what was left of a
    2 ms-period run), so the recording has the measurement but no plan for it. Route: a perfect
    run's messages (plant.simulation through the wire declarations) marked real time, the last
    plan's hops and diagnostic taken out; by hand, its row is the next downlink seq with a
    delay from its step to the run's end (a replay then applies it nowhere, as the run did),
    where before the trace had no row and a replay took its first row (delay 0)."""
    from network.cli.trace import trace_rows
    from plant.simulation import simulate
    from recordings.run_data import messages_from_trajectory

    scn = load_scenario("ch2-event").replace(steps=40)
    traj = simulate(scn)
    msgs = messages_from_trajectory(scn, traj, scn.seed, run_id="t")
    for _t, _n, m in msgs:
        if m["type"] == "meta":
            m["mode"] = "realtime"
    plans = [m["seq"] for _t, _n, m in msgs if m["type"] in ("plan", "plan_rx")]
    last = max(plans)
    kept = [(t, n, m) for t, n, m in msgs
            if not (m["type"] in ("plan", "plan_rx") and m["seq"] == last)
            and not (m["type"] == "diag" and m["data"].get("seq") == last)]
    rows, info = trace_rows(kept, "seq")
    down = [r for r in rows if r["link"] == "downlink"]
    t_last = int(traj.trigger_times[-1])  # the step of the last measurement
    assert down[-1] == {"link": "downlink", "seq": last, "delay_ms": repr((40 - t_last) * 1000.0 * scn.sampling_period_s),
                        "lost": 0}
    assert len(down) == last + 1 and info["downlink"]["rows"] == last + 1
    assert any(f"uplink seq {last}: not answered" in note for note in info["notes"])
    assert info["exact_until_step"] is None
