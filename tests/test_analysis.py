"""Trigger-timing analysis from a recording alone: equal to the run's own summary, honest about damage."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from controller.scenario import builtin

from controller.registry import build_controller
from network import messages as wire
from network.keys import Keys
from plant.simulation import simulate
from recordings.analysis import analyze, comparison_table
from recordings.analysis_plots import write_plots
from recordings.metrics import summarize
from recordings.run_counts import run_counts
from recordings.run_data import messages_from_trajectory, run_data_from_messages

STEPS = 60


def _simulated(name: str, steps: int = STEPS, seed: int = 0):
    scn = builtin(name)
    ctrl = build_controller(scn)
    traj = simulate(scn, seed=seed, steps=steps, controller=ctrl)
    return scn, ctrl, traj


@pytest.fixture(scope="module")
def event_case():
    scn, ctrl, traj = _simulated("ch2-event")
    return scn, traj, summarize(scn, traj, 0, ctrl), messages_from_trajectory(scn, traj, 0, run_id="ev", batch=10)


@pytest.fixture(scope="module")
def self_case():
    scn, ctrl, traj = _simulated("ch3-self", steps=40)
    return scn, traj, summarize(scn, traj, 0, ctrl), messages_from_trajectory(scn, traj, 0, run_id="st", batch=10)


def _json_roundtrip(messages):
    """What a JSON recording gives back (floats round-trip exactly through repr)."""
    return [(t, ts, json.loads(wire.encode(m))) for t, ts, m in messages]


def test_plumbing_analysis_of_a_recording_equals_the_runs_own_summary(event_case):
    """Plumbing: both sides end in recordings.metrics.run_summary; what it checks is that the
    recording carries everything the summary needs (Jp's oracle: tests/test_oracles_ch2.py)."""
    _, _, own, msgs = event_case
    a = analyze(run_counts(_json_roundtrip(msgs)))
    assert {k: a[k] for k in own} == own


def test_plumbing_analysis_of_a_self_triggered_recording_reports_its_horizons(self_case):
    """Plumbing, as above: the horizons travel with the recorded plans."""
    _, _, own, msgs = self_case
    a = analyze(run_counts(_json_roundtrip(msgs)))
    assert "H" in own
    assert {k: a[k] for k in own} == own


def test_every_trigger_is_one_uplink_measurement_and_one_downlink_plan(event_case):
    _, traj, own, msgs = event_case
    a = analyze(run_counts(msgs))
    for link, kind in (("uplink", "measurement"), ("downlink", "plan")):
        sizes = [len(wire.encode(m)) for t, _, m in msgs if t.endswith(f"/tx/{link}/{kind}")]
        s = a["links"][link]
        assert s["sent"] == s["delivered"] == own["solves"] == len(sizes)
        assert s["dropped"] == s["unknown"] == s["delayed"] == 0
        assert s["bytes"] == s["bytes_delivered"] == sum(sizes)
        assert s["delay_ms"]["max"] == 0.0
    assert sum(a["inter_event"]["histogram"].values()) == own["solves"] - 1
    assert a["trigger_reasons"] == dict(Counter(traj.trigger_reasons))
    assert a["intact"] and a["problems"] == []


def test_observed_delays_and_drops_are_read_off_the_two_hops(event_case):
    scn, _, _, msgs = event_case
    keys = Keys("ev")
    dt_steps_per_ms = 1.0 / (1000 * scn.sampling_period_s)
    out = []
    for topic, ts, m in msgs:
        if topic == keys.rx_uplink and m["seq"] == 2:
            out.append((keys.drop_uplink, ts, {"type": "drop", "link": "uplink", "seq": 2, "answers": 2,
                                               "vt": m["vt"], "model": "bernoulli"}))
            continue
        if topic == keys.rx_downlink and m["seq"] == 3:
            m = wire.forwarded({k: v for k, v in m.items() if k != "hop"} | {"type": "plan"}, 4.0,
                               m["vt"] + 4.0 * dt_steps_per_ms, True)
        out.append((topic, ts, m))
    a = analyze(run_counts(out))
    up, down = a["links"]["uplink"], a["links"]["downlink"]
    assert (up["dropped"], up["delivered"]) == (1, up["sent"] - 1)
    assert (down["delayed"], down["late"]) == (1, 1)
    assert down["delay_ms"]["max"] == pytest.approx(4.0)
    assert down["bytes_delivered"] == down["bytes"]


def test_a_truncated_recording_is_analysed_up_to_the_damage_and_says_so(event_case):
    scn, traj, _, msgs = event_case
    cut = 30
    kept = [(t, ts, m) for t, ts, m in msgs
            if not (m["type"] == "telemetry" and m["t0"] >= cut)
            and not (m["type"] == "measurement_rx" and m["t"] >= cut - 5)]
    run = run_counts(kept)
    a = analyze(run)
    assert a["steps"] == cut and not a["intact"]
    assert any("intact for steps 0..29 of 60" in p for p in a["problems"])
    assert any("uplink" in p and "neither delivery nor drop" in p for p in a["problems"])
    # measurements whose delivery is not in the file are not counted as solved on; Jp over the
    # intact steps by its definition (1/T) sum x'Qx + u'Ru, written out here
    x, u = traj.x[:cut], traj.u[:cut]
    jp = sum(float(x[t] @ scn.Q @ x[t] + u[t] @ scn.R @ u[t]) for t in range(cut)) / cut
    assert a["Jp"] == pytest.approx(jp, rel=1e-12)
    assert a["trigger_times"] == [t for t in traj.trigger_times if t < cut - 5]
    assert a["links"]["uplink"]["unknown"] > 0


def test_a_recording_without_metadata_is_refused_with_what_to_check(event_case):
    *_, msgs = event_case
    for read in (run_data_from_messages, run_counts):
        with pytest.raises(ValueError, match="no run metadata"):
            read([m for m in msgs if m[2]["type"] != "meta"])


def test_a_recording_mixing_runs_is_refused(event_case):
    *_, msgs = event_case
    other = [(t.replace("ncs/ev/", "ncs/other/"), ts, m) for t, ts, m in msgs[:5]]
    for read in (run_data_from_messages, run_counts):
        with pytest.raises(ValueError, match="mixes runs"):
            read(msgs + other)


def test_comparison_table_has_one_row_per_recording_and_lists_damage(event_case, tmp_path):
    _, _, _, msgs = event_case
    good = analyze(run_counts(msgs, label="event"))
    bad = analyze(run_counts([m for m in msgs if not (m[2]["type"] == "telemetry" and m[2]["t0"] >= 30)],
                                         label="event-cut"))
    table = comparison_table([good, bad]).splitlines()
    assert table[0].split()[:3] == ["recording", "controller", "steps"]
    assert table[2].startswith("event ") and table[3].startswith("event-cut ")
    assert any(line.startswith("event-cut: plant telemetry is intact") for line in table[4:])
    paths = write_plots([good, bad], tmp_path / "plots")
    assert [p.name for p in paths] == ["communication_vs_performance.png", "inter_event_histogram.png"]
    assert all(p.stat().st_size > 5000 and p.read_bytes()[:4] == b"\x89PNG" for p in paths)


# -- through the recorder's MCAP files and the CLI ----------------------------------------------
def _write_mcap(messages, path):
    from recordings.mcap_io import RecordingWriter

    w = RecordingWriter(path, {"run_id": messages[0][2]["run_id"]})
    for topic, ts, m in messages:
        w.add(topic, m["type"], wire.encode(m), ts)
    w.close()
    return path


def _ncs(argv, capsys):
    from network.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_ncs_analyze_json_of_a_recording_equals_the_runs_own_summary(event_case, tmp_path, capsys):
    _, _, own, msgs = event_case
    path = _write_mcap(msgs, tmp_path / "event.mcap")
    code, out, err = _ncs(["analyze", str(path), "--json"], capsys)
    assert code == 0, err
    a = json.loads(out)
    assert {k: a[k] for k in own} == json.loads(json.dumps(own))
    assert a["intact"] and err == ""


def test_ncs_analyze_of_a_truncated_file_reports_the_intact_part_and_the_damage(event_case, tmp_path, capsys):
    _, _, _, msgs = event_case
    path = _write_mcap(msgs, tmp_path / "event.mcap")
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    code, out, err = _ncs(["analyze", str(cut), "--json"], capsys)
    assert code == 0
    a = json.loads(out)
    assert not a["intact"] and a["steps"] < STEPS
    assert a["problems"][0].startswith("the file is truncated or damaged")
    assert "warning: cut: the file is truncated" in err


def test_ncs_analyze_of_several_recordings_prints_one_table_and_writes_plots(event_case, self_case, tmp_path, capsys):
    a = _write_mcap(event_case[3], tmp_path / "event.mcap")
    b = _write_mcap(self_case[3], tmp_path / "self.mcap")
    code, out, err = _ncs(["analyze", str(a), str(b), "--plots", str(tmp_path / "plots")], capsys)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("recording") and lines[2].startswith("event ") and lines[3].startswith("self ")
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "communication_vs_performance.png", "inter_event_histogram.png"]


def test_ncs_analyze_of_a_missing_file_is_a_usage_error(tmp_path, capsys):
    code, _, err = _ncs(["analyze", str(tmp_path / "nope.mcap")], capsys)
    assert code == 2 and "no such recording" in err


# -- against a real `ncs run` ------------------------------------------------------------------------
WALL_CLOCK_KEYS = {"pids", "wall_s", "peak_rss_MB", "cpu_ms"}  # the only keys of `ncs run --json` a recording cannot hold


@pytest.mark.slow
@pytest.mark.parametrize("scenario, network", [
    ("ch2-event", []),
    ("ch2-event", ["--loss", "0.2", "--delay-ms", "3", "--jitter-ms", "4"]),
    ("ch2-event", ["--delay-ms", "4", "--compensate-steps", "1"]),
    ("ch3-self", []),  # self-triggered: the H* of every decision is in both summaries
], ids=["perfect-network", "lossy-delayed-network", "compensated-delay", "self-triggered"])
def test_ncs_analyze_json_equals_what_ncs_run_json_printed(scenario, network, tmp_path, capsys):
    import subprocess
    import sys
    from pathlib import Path

    ncs = Path(sys.executable).parent / "ncs"
    res = subprocess.run([str(ncs), "run", scenario, "--steps", "40", "--json", "--out", str(tmp_path), *network],
                         capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    printed = json.loads(res.stdout)
    code, out, err = _ncs(["analyze", printed["recording"], "--json"], capsys)
    assert code == 0, err
    analysed = json.loads(out)
    shared = {k: v for k, v in printed.items() if k not in WALL_CLOCK_KEYS}
    assert {k: analysed.get(k) for k in shared} == shared
    assert analysed["intact"], analysed["problems"]


GOLDEN = sorted((Path(__file__).resolve().parent.parent / "recordings" / "golden").glob("*.mcap"))


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_golden_recordings_recount_to_the_nodes_own_counters(path):
    """Transmissions, drops, fallbacks and resends recounted from the messages agree with the
    final reports the shim and the plant recorded (a disagreement would be listed)."""
    from network.cli.replay import load_counts

    a = analyze(load_counts(path))
    assert a["intact"], a["problems"]
    shim = load_counts(path).reports["shim"]["links"]
    for link in ("uplink", "downlink"):
        assert a["transmissions"][link]["sent"] == shim[link]["sent"]
        assert a["transmissions"][link]["bytes"] == shim[link]["bytes"]


def test_the_files_metadata_record_stands_in_for_a_missing_meta_message(event_case, tmp_path, capsys):
    from recordings.mcap_io import RecordingWriter

    _, _, own, msgs = event_case
    meta = next(m for _, _, m in msgs if m["type"] == "meta")
    w = RecordingWriter(tmp_path / "nometa.mcap", {k: v for k, v in meta.items() if k != "type"})
    for topic, ts, m in msgs:
        if m["type"] != "meta":
            w.add(topic, m["type"], wire.encode(m), ts)
    w.close()
    code, out, err = _ncs(["analyze", str(tmp_path / "nometa.mcap"), "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["Jp"] == own["Jp"]


def test_ncs_analyze_json_of_several_recordings_lists_them_in_order(event_case, self_case, tmp_path, capsys):
    a = _write_mcap(event_case[3], tmp_path / "event.mcap")
    b = _write_mcap(self_case[3], tmp_path / "self.mcap")
    code, out, err = _ncs(["analyze", str(a), str(b), "--json"], capsys)
    assert code == 0, err
    runs = json.loads(out)["runs"]
    assert [r["label"] for r in runs] == ["event", "self"]
    assert [r["Jp"] for r in runs] == [event_case[2]["Jp"], self_case[2]["Jp"]]


def test_a_recording_with_no_intact_step_gives_the_minimal_summary(event_case, tmp_path, capsys):
    _, _, _, msgs = event_case
    path = _write_mcap([m for m in msgs if m[2]["type"] == "meta" or m[1] == 0], tmp_path / "start.mcap")
    code, out, err = _ncs(["analyze", str(path), str(path), "--plots", str(tmp_path / "p")], capsys)
    assert code == 0, err
    assert "no plant telemetry is intact (0 of 60 steps)" in err
    assert out.splitlines()[2].split()[:3] == ["start-1", "event", "0"]


def test_a_recording_of_event_plans_without_its_design_message_is_refused_with_what_to_do():
    scn = builtin("ch2-event").replace(steps=30)
    msgs = [item for item in messages_from_trajectory(scn, simulate(scn), scn.seed) if item[2]["type"] != "design"]
    for read in (run_data_from_messages, run_counts):
        with pytest.raises(ValueError, match="no design message.*re-record"):
            read(msgs)


def test_the_golden_event_recording_analyses_with_its_plans_rebuilt():
    from recordings.make_golden import GOLDEN_DIR
    from recordings.mcap_io import read_recording, run_counts_from_file, run_data_from_recording

    run = run_data_from_recording(read_recording(GOLDEN_DIR / "ch2-event.mcap"))
    assert run.plans and all(p.trigger is not None for p in run.plans if p.kind == "event")
    out = analyze(run_counts_from_file(GOLDEN_DIR / "ch2-event.mcap"))
    assert out["intact"], out["problems"]
    assert out["transmissions"]["downlink"]["sent"] == len(run.plans)


def test_a_recording_without_controller_diagnostics_is_intact_with_a_note(event_case, tmp_path, capsys):
    """Issue 32, item 14: ``ncs play --fast`` into ``ncs node recorder`` records the run again
    without its ``/diag`` messages (play does not send them), and ``ncs analyze`` called that
    valid recording damaged (``intact NO``) where ``ncs verify`` said OK. Route: a real MCAP of
    the run's messages with every ``/diag`` topic left out, as such a re-recording is; the
    verdicts of ``ncs verify`` and ``ncs analyze`` on that file. Missing diagnostics are a note,
    not damage."""
    from recordings.mcap_io import is_diag

    _, _, _, msgs = event_case
    path = _write_mcap([m for m in msgs if not is_diag(m[0])], tmp_path / "replayed.mcap")
    code, _, err = _ncs(["verify", str(path)], capsys)
    assert code == 0, err
    code, out, err = _ncs(["analyze", str(path), "--json"], capsys)
    assert code == 0, err
    a = json.loads(out)
    assert a["intact"] is True and a["problems"] == []
    assert a["notes"] == ["no solve times in the recording (controller diagnostics missing)"]
    assert err == "ncs analyze: note: replayed: no solve times in the recording (controller diagnostics missing)\n"
    other = _write_mcap(msgs, tmp_path / "original.mcap")
    code, out, err = _ncs(["analyze", str(path), str(other)], capsys)
    rows = {line.split()[0]: line.split()[-1] for line in out.splitlines()[2:4]}
    assert rows == {"replayed": "yes", "original": "yes"}
    assert "replayed: note: no solve times in the recording (controller diagnostics missing)" in out


def test_the_inter_event_statistics_are_numpys_over_the_trigger_instants(event_case):
    """Issue 32's blind spot: no test read ``inter_event``'s median, mean, min or max (a median
    computed as a mean passed). Route: the simulation's own trigger instants, differenced and
    reduced by numpy; the run's gaps are skewed (mostly 1, a few 4 and 5), so the median (1)
    and the mean (about 1.6) differ."""
    _, traj, _, msgs = event_case
    gaps = np.diff(np.asarray(traj.trigger_times))
    got = analyze(run_counts(_json_roundtrip(msgs)))["inter_event"]
    assert np.median(gaps) != np.mean(gaps)
    assert got["median"] == float(np.median(gaps))
    assert got["mean"] == pytest.approx(float(np.mean(gaps)), rel=1e-15)
    assert (got["min"], got["max"]) == (int(gaps.min()), int(gaps.max()))
    values, counts = np.unique(gaps, return_counts=True)
    assert got["histogram"] == {str(int(v)): int(c) for v, c in zip(values, counts)}
