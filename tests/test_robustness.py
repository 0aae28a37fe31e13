"""Faults a hostile but fair user tries on a live run (issue 12): real processes, real Zenoh
sessions on loopback, real MCAP files.

A foreign Zenoh peer (:class:`LiveRun`) connects to the ports of the running nodes, as one
connecting to the ports ``ps`` shows would, and puts messages on the keys they read. Those
runs have open sessions (``secure=False``): access control (network.security) would stop the
peer before any node reads its message; validation is what stands behind it, against a node
with valid credentials that sends something malformed. Each test
names the fault of README's "Faults" table it stands for.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from controller.errors import InputError
from controller.guard import GuardedController
from controller.plan import Decision, Plan
from controller.scenario import load_scenario
from network import messages as wire
from network.cli import main as ncs
from network.keys import Keys
from network.launcher import RunConfig, RunFailed, RunIdInUse, run
from network.session import open_session, tcp
from recordings.mcap_io import plant_trajectory, read_recording

HERE = Path(__file__).resolve()
FIXED = f"{HERE.parent / 'test_run_multiprocess.py'}:fixed_gain"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


# -- a run with a foreign peer ------------------------------------------------------------------
def node_children() -> dict[str, dict]:
    """The node processes this process started: name -> pid, listening port, connect ports."""
    out = {}
    for f in Path(f"/proc/{os.getpid()}/task").glob("*/children"):
        try:
            pids = f.read_text().split()
        except OSError:
            continue
        for pid in pids:
            try:
                argv = [a.decode() for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
            except OSError:
                continue
            if "network.nodes" not in argv:
                continue
            name = argv[argv.index("network.nodes") + 1]
            ports = [int(argv[i + 1].rsplit(":", 1)[1]) for i, a in enumerate(argv) if a in ("--listen", "--connect")]
            out[name] = {"pid": int(pid), "ports": ports}
    return out


class LiveRun:
    """``run(cfg)`` in a thread; once its first telemetry arrives, a foreign peer is connected to
    every node and to the launcher (whose port is the first each node connects to).

    Attributes
    ----------
    summary : dict or None
        What :func:`run` returned; ``error`` what it raised.
    nodes : dict
        :func:`node_children` while the run was live.
    """

    def __init__(self, cfg: RunConfig, timeout_s: float = 120.0) -> None:
        # open sessions (secure=False): under the run's access control a foreign peer cannot
        # connect, and a node may put only on its role's keys; what is tested here is the second
        # line, what a node with valid credentials but a bug (or an attacker holding them) can put
        self.cfg, self.timeout_s = dataclasses.replace(cfg, secure=False), timeout_s
        self.summary = self.error = None
        self.keys = Keys(cfg.run_id)
        self.started = threading.Event()

    def _target(self) -> None:
        try:
            self.summary = run(self.cfg)
        except BaseException as exc:  # noqa: BLE001 -- handed to the test
            self.error = exc

    def __enter__(self) -> "LiveRun":
        self.thread = threading.Thread(target=self._target, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + self.timeout_s
        while len(self.nodes_now()) < 4:
            assert self.thread.is_alive(), f"the run ended before its nodes were up: {self.error!r}"
            assert time.monotonic() < deadline, "the nodes did not start"
            time.sleep(0.05)
        self.nodes = self.nodes_now()
        ports = sorted({p for n in self.nodes.values() for p in n["ports"]})
        self.session = open_session([], [tcp(p) for p in ports])
        self.sub = self.session.declare_subscriber(self.keys.telemetry, lambda s: self.started.set())
        while not self.started.wait(0.05):
            assert self.thread.is_alive(), f"the run ended before its first telemetry: {self.error!r}"
            assert time.monotonic() < deadline, "no telemetry"
        time.sleep(0.2)  # our declarations have reached every node
        return self

    @staticmethod
    def nodes_now() -> dict:
        return node_children()

    def put(self, rel: str, payload: bytes) -> None:
        # blocking, as an attacker who wants it delivered would: under Zenoh's default (drop),
        # a fragmented message above a megabyte was dropped on a loaded machine (seen here)
        self.session.put(f"{self.keys.root}/{rel}", payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def __exit__(self, *exc) -> None:
        """Wait for the run to end, then close the foreign session (once)."""
        self.thread.join(self.timeout_s)
        if not self.session.is_closed():
            self.sub.undeclare()
            self.session.close()


# -- one run, attacked with malformed messages while it runs ------------------------------------
ATTACKS = {
    # the two one-message crashes of the issue
    "plan_rx without hop": ("rx/downlink/plan", b'{"type":"plan_rx","seq":1}'),
    "telemetry with t1 'abc'": ("plant/telemetry", b'{"type":"telemetry","t1":"abc"}'),
    # schema-valid but with 2000 states in x (n = 2); and one above the size limit (1 MB)
    "measurement of the wrong dimension": ("tx/uplink/measurement", wire.encode(wire.measurement(
        7, 3, 3.0, np.zeros(2000), "threshold"))),
    "oversized measurement": ("tx/uplink/measurement", wire.encode(wire.measurement(
        7, 3, 3.0, np.zeros(300_000), "threshold"))),
    "a channel of its own": ("intruder/event", wire.encode(wire.event("plant", 5.0, "fallback"))),
    "control without data": ("control/stop", b'{"type":"control","node":"*","data":5}'),
}


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """ch2-event (the thesis controller, 1500 steps) with :data:`ATTACKS` put on it while it runs,
    and a second run with the same id tried meanwhile."""
    out = tmp_path_factory.mktemp("attacked")
    cfg = RunConfig(scenario="ch2-event", steps=1500, out=str(out), run_id="attacked", watchdog_s=60.0)
    with LiveRun(cfg) as live:
        try:
            run(RunConfig(scenario="ch2-event", steps=10, out=str(out), run_id="attacked"))
        except RunIdInUse as exc:
            second = exc
        else:
            second = None
        for rel, payload in ATTACKS.values():
            live.put(rel, payload)
    return live, second


def test_malformed_and_oversized_messages_crash_nothing_and_the_run_completes(attacked):
    """Fault rows "malformed message", "oversized message": route, the real run of 1500 steps
    that ends normally with every node's report, while the peer's messages are counted as
    rejected by the nodes that read them (the plant: plan_rx; the shim: both measurements)."""
    live, _ = attacked
    assert live.error is None, live.error
    got = live.summary
    assert got["steps"] == 1500
    assert got["network"]["rejected"]["plant"] == 1
    assert got["transmissions"]["uplink"]["rejected"] == 2


def test_the_recording_holds_no_rejected_message_as_a_send_and_verifies(attacked):
    """Route: the recording read back; every message on a link channel has the scenario's
    dimensions, the attacks are listed as rejections (by the shim for its link, by the recorder
    for the other keys), and ``ncs verify`` re-drives the run exactly."""
    live, _ = attacked
    rec = read_recording(live.summary["recording"])
    assert all(len(m.data["x"]) == 2 for m in rec.on("tx/uplink/measurement") + rec.on("rx/uplink/measurement"))
    assert all("hop" in m.data for m in rec.on("rx/downlink/plan"))
    assert len(rec.on("tx/uplink/measurement")) == live.summary["transmissions"]["uplink"]["sent"]
    rejected = [m.data["detail"] for m in rec.on("recorder/event") if m.data["kind"] == "rejected"]
    # the recorder takes the link hops from the shim, which rejects what it cannot check and
    # hands it on to be recorded as a rejection; the other keys the recorder reads itself
    assert {"intruder/event", "plant/telemetry"} <= {d["key"].split("/", 2)[2] for d in rejected}
    shim = [m.data["detail"] for m in rec.on("shim/event") if m.data["kind"] == "rejected"]
    assert len(shim) == 2 and any("exceeds the limit" in d["error"] for d in shim)
    assert not [m for m in rec.messages if "intruder" in m.topic]
    assert ncs(["verify", live.summary["recording"]]) == 0


def test_a_second_run_with_a_run_id_in_use_refuses_naming_the_pid_and_nothing_is_overwritten(attacked, tmp_path):
    """Fault row "reused run id": route, a second launcher started while the first one runs
    (same id, same folder) refuses with exit status 2 naming the pid in the lock file (the
    first launcher: this test process); after the run, the recording is not overwritten."""
    live, second = attacked
    assert second is not None and second.exit_status == 2
    assert f"in use by pid {os.getpid()}" in str(second)
    path = Path(live.summary["recording"])
    before = path.read_bytes()
    with pytest.raises(RunIdInUse, match="--overwrite"):
        run(RunConfig(scenario="ch2-event", steps=10, out=str(path.parent), run_id="attacked"))
    assert path.read_bytes() == before and not list(path.parent.glob("*.lock"))
    # with --overwrite the run goes past that check (to the disk check, made to fail here)
    with pytest.raises(InputError, match="MB free"):
        run(RunConfig(scenario="ch2-event", steps=10, out=str(path.parent), run_id="attacked",
                      overwrite=True, min_free_mb=1e15))
    assert path.read_bytes() == before


def test_a_run_without_enough_free_disk_refuses_at_start_with_exit_2(tmp_path, capsys):
    """Fault row "full disk": route, ``ncs run --min-free-mb`` above the free space of the
    folder (shutil.disk_usage): exit status 2 before any node starts, no file left."""
    free_mb = __import__("shutil").disk_usage(tmp_path).free / 1e6
    code = ncs(["run", "ch2-event", "--steps", "10", "--out", str(tmp_path), "--min-free-mb", str(free_mb * 10)])
    assert code == 2 and "MB free" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# -- the controller's guard -----------------------------------------------------------------------
def test_the_guard_answers_a_huge_or_non_finite_state_with_the_declared_fallback(ch2_scenario):
    """Fault row "huge state": route, the thesis controller itself raises on a state near the
    largest float (linprog refuses inf in its data, as in the issue); the guard answers that
    solve, a huge state (6e87, not solved on) and NaN with a one-step plan of the declared
    fallback (hold: its last plan's input for that step) and counts each."""
    from network.design_cache import cached_controller

    inner = cached_controller(ch2_scenario)
    x_max = np.array([1e308, 1e308])
    with pytest.raises(ValueError, match="inf"), np.errstate(all="ignore"):
        inner.step(0, x_max)
    guard = GuardedController(cached_controller(ch2_scenario), 2, 1, fallback="hold")
    first = guard.step(0, np.array([1.0, 0.5])).plan
    assert first.status == "optimal"
    guard.limit = np.inf  # the solve itself fails on x_max (above, unguarded)
    p = guard.step(1, x_max).plan
    assert p.status == "fallback" and "ValueError" in p.note
    guard.limit = 1e12  # a huge state: not solved on (the default limit is 1e150)
    for t, x in ((2, np.array([6e87, -6e87])), (3, np.array([np.nan, 0.0]))):
        p = guard.step(t, x).plan
        assert p.status == "fallback" and p.horizon == 1 and p.kind == "scheduled"
        np.testing.assert_array_equal(p.inputs[0], first.inputs[min(t, first.length - 1)])
        wire.decode("plan", wire.encode(wire.plan_message(0, 0, float(t), p)), 2, 1)  # it travels
    assert guard.fallbacks == 3 and [e["t"] for e in guard.take_events()] == [1, 2, 3]


class Pusher:
    """The thesis controller, except that its first plans hold u = 5 for 30 steps (the unstable
    plant, eigenvalues 1.1 and 1.3, leaves X and cannot be brought back) and that its solves of
    steps 30-32 raise."""

    terminal_reading = None

    def __init__(self, scn) -> None:
        from network.design_cache import cached_controller

        self.inner, self.n = cached_controller(scn), scn.n

    def reset(self) -> None:
        self.inner.reset()

    def trigger_tables(self):
        return None

    def step(self, t, x, u_ahead=None):
        if 30 <= t < 33:
            raise RuntimeError("the solver crashed")  # the guard answers with the fallback
        if t < 30:
            return Decision(Plan(t=t, inputs=np.full((30 - t, 1), 5.0), nominal=np.tile(x, (31 - t, 1))), 0.0)
        d = self.inner.step(t, x)
        return Decision(Plan(t=t, inputs=d.plan.inputs, nominal=d.plan.nominal, status=d.plan.status,
                             sample_after=d.plan.horizon, note=d.plan.note), d.solve_time_s)


def pusher(scn) -> Pusher:
    return Pusher(scn)


def test_a_diverging_run_completes_says_diverged_and_fails_strict(tmp_path, capsys):
    """Fault rows "huge state", "raising solve": route, ``ncs run --strict --json`` of a run
    driven out of X (states beyond 1e12, :class:`Pusher`): it completes (no node crashes), the
    guard's fallback plans for the three raising solves are recorded as events and count as
    infeasible solves, the summary says
    ``diverged`` (its definition: outside X at each of the last 10 states, checked here on the
    recorded states), and --strict exits 1 naming why."""
    code = ncs(["run", "ch2-event", "--steps", "200", "--out", str(tmp_path), "--json", "--strict",
                "--controller-factory", f"{HERE}:pusher"])
    cap = capsys.readouterr()
    summary = __import__("json").loads(cap.out)
    assert code == 1 and "diverged" in cap.err and "constraint violations" in cap.err
    assert summary["steps"] == 200 and summary["diverged"] is True
    rec = read_recording(summary["recording"])
    x = np.array(plant_trajectory(rec)["x"])
    scn = load_scenario("ch2-event")
    assert not scn.X.contains(x[-10:]).any() and np.abs(x).max() > 1e12
    fallbacks = [m.data for m in rec.on("controller/event") if m.data["kind"] == "fallback_plan"]
    assert [f["detail"]["t"] for f in fallbacks] == [30, 31, 32]
    assert all("RuntimeError: the solver crashed" in f["detail"]["reason"] for f in fallbacks)
    assert summary["infeasible_solves"] >= len(fallbacks)


# -- stalls, start-up failures, messages ---------------------------------------------------------
@pytest.mark.wallclock
def test_a_stopped_controller_in_real_time_is_named_by_the_watchdog_at_the_step_reached(tmp_path):
    """Fault row "SIGSTOP": route, SIGSTOP of the real controller process of a --realtime run
    (the plant goes on with its fallback, so telemetry keeps flowing); the launcher names the
    controller within its watchdog, and the step in the message is the last one recorded."""
    cfg = RunConfig(scenario="ch2-event", steps=3000, out=str(tmp_path), run_id="stopped", realtime=True,
                    period_ms=10.0, controller_factory=FIXED, watchdog_s=1.0)
    with LiveRun(cfg) as live:
        os.kill(live.nodes["controller"]["pid"], signal.SIGSTOP)
        t_stop = time.monotonic()
    assert isinstance(live.error, RunFailed), live.error
    assert live.error.node == "controller" and "controller hung" in str(live.error)
    assert time.monotonic() - t_stop < 15.0
    steps = len(plant_trajectory(read_recording(live.error.recording))["u"])
    assert int(re.search(r"at step (\d+)", str(live.error)).group(1)) == steps and steps > 100


def not_a_controller(scn):
    return object()


def test_a_scenario_error_found_by_a_node_is_exit_2_with_its_line_and_leaves_nothing(tmp_path, monkeypatch):
    """Fault row "bad controller": route, a factory returning no controller, which only the
    controller node finds: the launcher exits 2 with the node's own line, and leaves neither a
    recording nor a node-log folder (tempfile's folder pointed at a fresh one)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    with pytest.raises(InputError) as err:
        run(RunConfig(scenario="ch2-event", steps=20, out=str(tmp_path / "runs"), run_id="bad",
                      controller_factory=f"{HERE}:not_a_controller"))
    assert err.value.exit_status == 2
    assert str(err.value).startswith("ncs node controller: error:") and "is not a controller" in str(err.value)
    assert list((tmp_path / "runs").iterdir()) == [] and list(tmp.iterdir()) == []


def test_a_stale_lock_of_a_dead_launcher_is_taken_over(tmp_path):
    """Route: a lock file holding the pid of a process that has exited (a launcher killed with
    SIGKILL leaves one): the next launcher takes it over, writing its own pid."""
    import subprocess

    from network.launcher import _lock_run_id

    dead = subprocess.Popen(["true"])
    dead.wait()
    (tmp_path / "x.mcap.lock").write_text(f"{dead.pid}\n")
    lock = _lock_run_id(tmp_path / "x.mcap", "x")
    assert lock.read_text().split() == [str(os.getpid())]


def test_diverged_means_outside_x_at_each_of_the_last_10_states(ch2_scenario):
    """Route: hand-built trajectories against X = |x1| <= 30, |x2| <= 10 (the scenario's): out
    for the last 10 states (or not finite) is divergence; back inside at any of them is not."""
    from recordings.metrics import diverged

    X = ch2_scenario.X
    inside, outside = [0.0, 0.0], [0.0, 50.0]
    assert diverged(np.array([inside] * 5 + [outside] * 10), X)
    assert not diverged(np.array([inside] * 5 + [outside] * 9), X)
    assert not diverged(np.array([outside] * 20 + [inside]), X)
    assert diverged(np.array([inside] * 5 + [outside] * 9 + [[np.inf, 0.0]]), X)
    assert diverged(np.array([outside] * 3), X) and not diverged(np.zeros((0, 2)), X)


class Runaway:
    """One plan of u = 5 for 3000 steps: the unstable plant's state grows as 1.3^t and overflows."""

    terminal_reading = None

    def __init__(self, scn) -> None:
        pass

    def reset(self) -> None:
        pass

    def trigger_tables(self):
        return None

    def step(self, t, x, u_ahead=None):
        return Decision(Plan(t=t, inputs=np.full((3000, 1), 5.0), nominal=np.tile(x, (3001, 1))), 0.0)


def runaway(scn) -> Runaway:
    return Runaway(scn)


def test_a_state_that_overflows_ends_the_run_at_its_last_finite_step(tmp_path):
    """Fault row "state overflow": route, a real run whose state grows as 1.3^t (:class:`Runaway`)
    until it is no longer a float (about step 2700): the plant stops at the last finite step
    (JSON carries no infinity), the launcher names it with exit 1, and the recording holds every
    step before it, all finite."""
    with pytest.raises(RunFailed) as err:
        run(RunConfig(scenario="ch2-event", steps=3000, out=str(tmp_path), run_id="overflow",
                      controller_factory=f"{HERE}:runaway", watchdog_s=30.0))
    assert err.value.node == "plant" and "the state is not finite after step" in str(err.value)
    t = int(re.search(r"not finite after step (\d+)", str(err.value)).group(1))
    x = np.array(plant_trajectory(read_recording(err.value.recording))["x"])
    assert 2000 < t < 3000 and len(x) == t + 1 and np.all(np.isfinite(x)) and np.abs(x).max() > 1e300


def test_a_solver_failure_of_the_tube_baseline_is_answered_with_the_fallback():
    """The tube baseline started outside its design region under 10 % loss reaches states where
    OSQP ends its QP as "problem non convex" (a MinMaxError, a RunError). Route: the run in
    process (network.virtual, the node's guard) completes all its steps instead of dying, and
    every step where the solve failed is a counted fallback event whose reason names the
    solver (hand check: the reasons' text)."""
    from controller.scenario import scenario_from_mapping
    from network.virtual import run_in_process

    scn = scenario_from_mapping({"base": "ch3-tube-self", "x0": [-30.0, 10.0], "network": {"loss": 0.1}})
    vr = run_in_process(scn, 0, 400)
    tel = [m for topic, _ns, m, _b in vr.messages if topic.endswith("/plant/telemetry")]
    assert max(int(m["t1"]) for m in tel) == 400
    reasons = [m["detail"]["reason"] for topic, _ns, m, _b in vr.messages
               if topic.endswith("/controller/event") and m.get("kind") == "fallback_plan"]
    assert any("MinMaxError" in r and "non convex" in r for r in reasons), reasons[:3]
