"""``ncs run``: real processes, real Zenoh sessions on loopback, real MCAP files.

Most tests use a small deterministic controller defined here (a fixed gain sending scheduled
plans of 3 steps, loaded by the controller process through ``--controller-factory``), so they
start in about a second; the equality with ``ncs simulate`` uses the thesis' controller.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.plan import Decision, Plan
from controller.scenario import load_scenario
from controller.registry import build_controller
from network.launcher import RunConfig, RunFailed, run
from network.shim import links_from_network
from plant.simulation import simulate
from recordings.metrics import summarize
from recordings.mcap_io import plant_trajectory, read_recording

HERE = Path(__file__).resolve()
FACTORY = f"{HERE}:fixed_gain"
REPO = HERE.parent.parent

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


class FixedGain:
    """u = sat(K x) over a 3-step open-loop plan (a scheduled, self-triggered plan)."""

    K = np.array([[-0.4991, -0.9546]])
    terminal_reading = None

    def __init__(self, scn) -> None:
        self.A, self.B = scn.A, scn.B

    def reset(self) -> None:
        pass

    def trigger_tables(self) -> None:
        return None

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        H = 3
        xs, us = [np.asarray(x, float)], []
        for _ in range(H):
            u = np.clip(self.K @ xs[-1], -5.0, 5.0)
            us.append(u)
            xs.append(self.A @ xs[-1] + self.B @ u)
        return Decision(Plan(t=t, inputs=np.array(us), nominal=np.array(xs), kind="scheduled"), 0.0)


def fixed_gain(scn) -> FixedGain:
    return FixedGain(scn)


FIRST_DECISION_S = 0.1  # ten periods of 10 ms


class SlowFirstDecision(FixedGain):
    """:class:`FixedGain` whose first decision takes :data:`FIRST_DECISION_S` (a one-time cost)."""

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | None = None) -> Decision:
        if not getattr(self, "_warm", False):
            self._warm = True
            time.sleep(FIRST_DECISION_S)
        return super().step(t, x, u_ahead)


def slow_first_decision(scn) -> SlowFirstDecision:
    return SlowFirstDecision(scn)


def _cfg(tmp_path, **kw) -> RunConfig:
    base = dict(scenario="ch2-event", steps=60, out=str(tmp_path), controller_factory=FACTORY, watchdog_s=10.0)
    base.update(kw)
    return RunConfig(**base)


def _reference(steps: int, seed: int = 0):
    scn = load_scenario("ch2-event")
    traj = simulate(scn, seed=seed, steps=steps, controller=FixedGain(scn))
    return scn, traj


def test_run_over_zenoh_equals_single_process_simulation_for_the_thesis_controller(tmp_path):
    scn = load_scenario("ch2-event")
    ctrl = build_controller(scn)
    ref = summarize(scn, simulate(scn, seed=1, steps=120, controller=ctrl), seed=1, controller=ctrl)
    got = run(RunConfig(scenario="ch2-event", seed=1, steps=120, out=str(tmp_path), watchdog_s=30.0))
    for key in ("Jp", "solves", "trigger_times", "inter_event_times", "avg_sampling_period", "lambda_first",
                "constraint_violations", "infeasible_solves", "triggers_first_30", "terminal_reading"):
        assert got[key] == ref[key], key
    assert set(ref) <= set(got)
    assert set(got["pids"]) == {"launcher", "plant", "controller", "shim", "recorder"}
    # every process's peak resident set, read from the kernel (VmHWM): each imports numpy and
    # zenoh, so none is below 30 MB; none of these short runs needs 1 GB. The launcher here is
    # the test's own process (run() called in it), whose peak holds every test before this one
    # on its worker (CI saw 1.17 GB): of it, only the reading is checked.
    assert set(got["peak_rss_MB"]) == set(got["pids"])
    nodes = {k: mb for k, mb in got["peak_rss_MB"].items() if k != "launcher"}
    assert all(30 < mb < 1024 for mb in nodes.values()), got["peak_rss_MB"]
    assert got["peak_rss_MB"]["launcher"] > 30
    # each node's CPU over the run's phase (go to the plant's report), against the wall clock: a
    # node's one Python thread cannot use more CPU than the phase lasted (1 ms: the launcher
    # reads the nodes one after the other), and each did some work
    assert set(got["cpu_ms"]) == {"plant", "controller", "shim", "recorder"}
    run_ms = got["wall_s"]["run"] * 1e3
    assert all(0 < c["main"] <= run_ms + 1.0 and c["other"] >= 0 for c in got["cpu_ms"].values()), (
        got["cpu_ms"], run_ms)


def test_run_reproduces_the_reference_trajectory_exactly(tmp_path):
    scn, traj = _reference(60)
    got = run(_cfg(tmp_path))
    rec = read_recording(got["recording"])
    tr = plant_trajectory(rec)
    assert np.array_equal(tr["x"], traj.x) and np.array_equal(tr["u"], traj.u) and np.array_equal(tr["w"], traj.w)
    assert tr["trigger_times"] == traj.trigger_times
    assert rec.complete and got["recording_complete"]


def test_two_runs_with_same_seed_and_run_id_record_the_same_content(tmp_path):
    """Expected value: the other run, message for message in file order. The nodes' reports
    come after the run's last telemetry but carry the last time each node saw, inside the last
    batch: the recorder writes that batch with them, in one sorted flush, so the order does not
    depend on which report arrived first (it did, and this test failed in about two runs of
    three, before)."""
    a = run(_cfg(tmp_path / "a", run_id="same", network={"delay_ms": 4.0, "jitter_ms": 3.0, "loss": 0.1}))
    b = run(_cfg(tmp_path / "b", run_id="same", network={"delay_ms": 4.0, "jitter_ms": 3.0, "loss": 0.1}))
    ra, rb = read_recording(a["recording"]), read_recording(b["recording"])
    # other engineers commit to this working tree while the tests run: the commit may move
    # between the two runs, everything else must be identical
    for rec in (ra, rb):
        meta = rec.on("/meta")[0]
        assert meta.data["git_commit"] is None or len(meta.data["git_commit"]) == 40
        meta.raw = json.dumps({**meta.data, "git_commit": None}).encode()
    assert ra.content() == rb.content()
    assert len(ra.content()) > 100
    times = [t for _, t, _ in ra.content()]
    assert times == sorted(times)  # the reports inside the file's time order, not after it
    assert any("/diag" in m.topic for m in ra.messages)  # diagnostics are recorded, just not compared


def test_counts_agree_between_summary_recording_and_shim_and_delays_follow_the_model(tmp_path):
    net = {"delay_ms": 3.0, "jitter_ms": 6.0, "loss": 0.15}
    got = run(_cfg(tmp_path, steps=80, network=net))
    rec = read_recording(got["recording"])
    scn = load_scenario("ch2-event").replace(network=net)
    model = links_from_network(scn.network, 0, scn.sampling_period_s)
    for link, tx, rx in (("uplink", "tx/uplink/measurement", "rx/uplink/measurement"),
                         ("downlink", "tx/downlink/plan", "rx/downlink/plan")):
        sent = {m.data["seq"]: m for m in rec.on(tx)}
        delivered = {m.data["seq"]: m for m in rec.on(rx)}
        dropped = {m.data["seq"] for m in rec.on(f"shim/{link}/drop")}
        c = got["transmissions"][link]
        assert c["sent"] == len(sent) and c["delivered"] == len(delivered) and c["dropped"] == len(dropped)
        assert c["bytes"] == sum(len(m.raw) for m in sent.values())
        assert set(delivered) | dropped == set(sent) and not (set(delivered) & dropped)
        for seq, m in delivered.items():
            twin = sent[seq].data
            assert {k: v for k, v in m.data.items() if k not in ("type", "hop")} == \
                   {k: v for k, v in twin.items() if k != "type"}
            d = model[link].delay.delay(0, link, seq)
            assert m.data["hop"]["delay_ms"] == d
            assert m.data["hop"]["vt_delivered"] == pytest.approx(twin["vt"] + d / 10.0)
        drawn = {s for s in sent if model[link].loss.lost(0, link, s)}
        assert drawn == dropped
    drops = len(rec.on("shim/uplink/drop")) + len(rec.on("shim/downlink/drop"))
    assert got["network"]["losses_seen"] == drops
    # every loss is recovered by a re-send, except one whose timeout falls after the last step
    assert drops - 1 <= got["network"]["resends"] <= drops


def test_run_with_delay_and_loss_completes_and_records_late_plans_fallbacks_and_recoveries(tmp_path):
    got = run(_cfg(tmp_path, steps=100, network={"delay_ms": 12.0, "loss": 0.2, "fallback": "zero"}))
    rec = read_recording(got["recording"])
    kinds = {m.data["kind"] for m in rec.on("plant/event")}
    assert {"late_plan", "loss", "recovery", "fallback"} <= kinds
    assert got["steps"] == 100 and got["network"]["late_plans"] > 0 and got["network"]["resends"] > 0
    tr = plant_trajectory(rec)
    assert all(np.all(tr["u"][t] == 0) for t in range(100) if tr["source"][t] == "fallback")
    assert got["network"]["fallback_steps"] == tr["source"].count("fallback")


@pytest.mark.parametrize("kind", ["type", "dim", "nan", "json"])
def test_malformed_messages_are_rejected_counted_recorded_and_the_run_carries_on(tmp_path, kind):
    ref_scn, traj = _reference(40)
    got = run(_cfg(tmp_path, steps=40, node_args={"plant": ["--inject", f"5:{kind}"],
                                                   "controller": ["--inject", f"9:{kind}"]}))
    assert got["network"]["rejected"]["shim"] == 2
    assert got["transmissions"]["uplink"]["rejected"] == 1 and got["transmissions"]["downlink"]["rejected"] == 1
    rec = read_recording(got["recording"])
    errors = [m.data for m in rec.on("shim/event") if m.data["kind"] == "rejected"]
    assert len(errors) == 2 and all(e["detail"]["error"] for e in errors)
    assert got["Jp"] == summarize(ref_scn, traj, 0)["Jp"]  # the run was not disturbed




def test_controller_killed_mid_run_is_named_and_the_recording_reads_up_to_the_failure(tmp_path):
    with pytest.raises(RunFailed) as err:
        run(_cfg(tmp_path, steps=200, node_args={"controller": ["--inject", "30:die"]}))
    assert err.value.node == "controller"
    assert "controller died" in str(err.value) and "\n" not in str(err.value)
    rec = read_recording(err.value.recording)
    tr = plant_trajectory(rec)
    assert 0 < len(tr["u"]) <= 30
    assert rec.on("tx/uplink/measurement")[-1].data["t"] >= 30


@pytest.mark.wallclock
def test_hung_controller_is_caught_by_the_watchdog(tmp_path):
    with pytest.raises(RunFailed) as err:
        run(_cfg(tmp_path, steps=100, watchdog_s=2.0, node_args={"controller": ["--inject", "12:hang"]}))
    assert err.value.node == "controller" and "hung" in str(err.value)


def _ncs(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    ncs = Path(sys.executable).parent / "ncs"  # the installed entry point, as a user runs it
    return subprocess.run([str(ncs), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_missing_scenario_is_a_one_line_error_with_exit_status_2(tmp_path):
    out = _ncs("run", "no-such-scenario", "--out", str(tmp_path))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no-such-scenario" in out.stderr


def test_node_on_a_port_in_use_is_a_one_line_error_with_exit_status_2():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = _ncs("node", "shim", "--run-id", "x", "--scenario", "ch2-event", "--listen", f"tcp/127.0.0.1:{port}")
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr


def test_node_with_unreachable_endpoint_is_a_one_line_error_with_exit_status_2():
    out = _ncs("node", "shim", "--run-id", "x", "--scenario", "ch2-event", "--connect", "tcp/127.0.0.1:9",
               "--peers", "1", "--peers-timeout-s", "2")
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "only 0 of 1 zenoh peers reachable after 2 s" in out.stderr


def test_run_json_prints_the_summary_keys(tmp_path):
    out = _ncs("run", "ch2-event", "--steps", "30", "--out", str(tmp_path), "--json",
               "--controller-factory", FACTORY)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    for key in ("Jp", "solves", "recording", "run_id", "pids", "transmissions"):
        assert key in s
    for link in ("uplink", "downlink"):
        assert {"sent", "delivered", "dropped", "bytes"} <= set(s["transmissions"][link])


@pytest.mark.wallclock
def test_realtime_run_completes_against_the_wall_clock(tmp_path):
    got = run(_cfg(tmp_path, steps=40, realtime=True, period_ms=10.0))
    assert got["steps"] == 40 and got["network"]["mode"] == "realtime"
    assert got["wall_s"]["run"] >= 40 * 0.010 * 0.9  # it kept to the clock
    assert got["transmissions"]["uplink"]["sent"] == got["solves"] + got["transmissions"]["uplink"]["dropped"]


@pytest.mark.wallclock
def test_a_realtime_runs_first_plan_is_awaited_and_applied_from_step_0(tmp_path):
    """Real time, a first decision ten periods long: the schedule starts with the first plan, so
    step 0 applies it rather than the fallback. Route: the recorded u(0) against sat(K x(0))
    by hand (the gain and x(0) of the scenario), and the plant's events of the first steps
    (before the fix: fallback from step 0 and the first plan late, seen diverging at step 2)."""
    from mcap.reader import make_reader

    got = run(_cfg(tmp_path, steps=30, realtime=True, period_ms=10.0,
                   controller_factory=f"{HERE}:slow_first_decision"))
    assert got["steps"] == 30
    scn = load_scenario("ch2-event")
    u0 = np.clip(FixedGain.K @ np.asarray(scn.x0, float), -5.0, 5.0)
    early, first_tel = [], None
    with open(got["recording"], "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages():
            msg = json.loads(m.data)
            if ch.topic.endswith("/plant/event") and msg["vt"] < 3:
                early.append(msg["kind"])
            if ch.topic.endswith("/plant/telemetry") and msg["t0"] == 0:
                first_tel = msg
    assert first_tel is not None and first_tel["source"][0] == "plan" and first_tel["plan_t"][0] == 0
    np.testing.assert_allclose(first_tel["u"][0], u0, rtol=0, atol=1e-12)
    assert "fallback" not in early and "late_plan" not in early, early


def test_nodes_started_by_hand_with_explicit_endpoints_make_a_complete_recording(tmp_path):
    """Nodes by hand, the recorder started last: the recording is whole and re-drives exactly.

    The recorder comes up seconds after the others, so the shim's and the controller's links
    to it come up late (their connect retries); with ``--start-after recorder`` they declare
    themselves up only once they know it, and the plant waits for them. Independent routes:
    the in-process reference run (same seed) for the trajectory, and the messages themselves
    on a perfect network: a design, and every hop heard on both of its sides (what CI missed
    across two namespaces before the fix: the design and the first plan).
    """
    from network.session import free_port

    ncs = str(Path(sys.executable).parent / "ncs")
    pr, ps, pc = free_port(), free_port(), free_port()
    common = ["--run-id", "byhand", "--scenario", "ch2-event", "--steps", "50",
              "--controller-factory", FACTORY, "--idle-timeout-s", "20"]
    ep = lambda p: f"tcp/127.0.0.1:{p}"  # noqa: E731
    procs = [
        subprocess.Popen([ncs, "node", "shim", *common, "--listen", ep(ps), "--connect", ep(pr),
                          "--start-after", "recorder,controller"]),
        subprocess.Popen([ncs, "node", "controller", *common, "--listen", ep(pc), "--connect", ep(pr),
                          "--connect", ep(ps), "--start-after", "recorder"]),
    ]
    try:
        plant = subprocess.Popen([ncs, "node", "plant", *common, "--connect", ep(pr), "--connect", ep(ps),
                                  "--connect", ep(pc), "--start-after", "recorder,shim,controller"],
                                 stderr=subprocess.PIPE, text=True)
        time.sleep(3.0)  # the others are up and retrying their connects to the recorder
        procs.append(subprocess.Popen([ncs, "node", "recorder", *common, "--listen", ep(pr),
                                       "--out", str(tmp_path)]))
        _, plant_err = plant.communicate(timeout=90)
        codes = [p.wait(timeout=30) for p in procs]
    finally:
        for p in [*procs, plant]:
            if p.poll() is None:
                p.kill()
    assert plant.returncode == 0, plant_err
    assert codes == [0, 0, 0]
    rec = read_recording(tmp_path / "byhand.mcap")
    assert rec.complete
    _, traj = _reference(50)
    assert np.array_equal(plant_trajectory(rec)["x"], traj.x)
    assert len(rec.on("controller/design")) == 1
    for link, kind in (("uplink", "measurement"), ("downlink", "plan")):
        sent = [m.data["seq"] for m in rec.on(f"tx/{link}/{kind}")]
        heard = [m.data["seq"] for m in rec.on(f"rx/{link}/{kind}")]
        assert sent == heard == list(range(len(sent))) and sent, link
