"""Start-up of ``ncs run`` and ``ncs node``: the caller's paths, a slow design, the time-out.

The slow designs are controller factories of this module, loaded by the controller process
through ``--controller-factory FILE.py:CALLABLE``: one sleeps longer than the nodes' idle
timeout and then builds the scenario's own controller (so ``ncs verify`` re-drives it), one
never finishes.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from network.launcher import RunConfig, run
from network.nodes.runtime import absolute_node_paths, caller_factory, caller_scenario
from network.nodes.startup import startup_progress

HERE = Path(__file__).resolve()
REPO = HERE.parent.parent
SLOW_DESIGN_S = 4.0  # longer than the idle timeout of the test below


def slow_thesis_design(scn):
    """The scenario's controller (on the cached design), after :data:`SLOW_DESIGN_S` of sleep."""
    from network.design_cache import cached_controller

    time.sleep(SLOW_DESIGN_S)
    return cached_controller(scn)


def endless_design(scn):
    """A design that does not end within any test's start-up time-out."""
    time.sleep(300.0)
    raise AssertionError("the start-up time-out should have ended this process")


def _env() -> dict:
    # the child processes import this worktree's code whatever their working directory
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _ncs(*args: str, cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "network.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=_env())


# -- fast: the pieces --------------------------------------------------------------------------------
def test_the_progress_line_names_what_the_slow_node_is_doing_and_for_how_long():
    assert startup_progress({"controller": "designing"}, 12.4) == "controller designing ... 12 s"
    assert startup_progress({"controller": "designing", "plant": None}, 3.0) == \
        "controller designing, plant starting ... 3 s"


def test_a_relative_scenario_file_is_made_absolute_and_a_built_in_name_is_kept(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert caller_scenario("ch2-event") == "ch2-event"
    assert caller_scenario("my.toml") == str(tmp_path / "my.toml")
    assert caller_scenario("sub/../my.toml") == str(tmp_path / "my.toml")


def test_a_file_controller_factory_is_made_absolute_and_a_module_one_is_kept(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert caller_factory("f.py:make") == f"{tmp_path / 'f.py'}:make"
    assert caller_factory("package.module:make") == "package.module:make"
    assert caller_factory(None) is None


def test_a_node_started_by_hand_makes_its_path_flags_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(scenario="my.toml", controller_factory="f.py:make", out="runs",
                              recording="r/x.mcap")
    absolute_node_paths(args)
    assert (args.scenario, args.controller_factory, args.out, args.recording) == (
        str(tmp_path / "my.toml"), f"{tmp_path / 'f.py'}:make", str(tmp_path / "runs"),
        str(tmp_path / "r" / "x.mcap"))


# -- slow: real processes ----------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_run_from_another_directory_with_relative_paths_lands_where_the_caller_expects(tmp_path):
    (tmp_path / "my.toml").write_text('base = "ch2-event"\nname = "mine"\nx0 = [-10, 4]\nsteps = 30\n')
    factory = f"{os.path.relpath(HERE.parent / 'test_run_multiprocess.py', tmp_path)}:fixed_gain"
    out = _ncs("run", "my.toml", "--out", "out", "--controller-factory", factory, "--json",
               cwd=tmp_path, timeout=100)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "out" / "mine-s0.mcap").is_file()
    assert not (REPO / "out").exists()


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_a_design_slower_than_the_idle_timeout_completes_and_verifies(tmp_path):
    got = run(RunConfig(scenario="ch2-event", steps=60, out=str(tmp_path), watchdog_s=10.0,
                        controller_factory=f"{HERE}:slow_thesis_design", idle_timeout_s=SLOW_DESIGN_S / 2))
    assert got["steps"] == 60 and got["recording_complete"]
    # re-solved with the run's own factory (a run made with one is verified only so)
    verify = _ncs("verify", got["recording"], "--controller-factory", f"{HERE}:slow_thesis_design",
                  cwd=tmp_path, timeout=100)
    assert verify.returncode == 0, verify.stdout + verify.stderr


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_start_up_timeout_shorter_than_the_design_fails_in_one_line_naming_the_controller(tmp_path):
    # 7 s: the line must say "designing", so the nodes' imports must be done by then (under a
    # second since cvxpy and scipy's optimize and spatial are imported lazily; 10 s was once
    # seen on two loaded cores with them)
    out = _ncs("run", "ch2-event", "--steps", "20", "--out", "runs", "--startup-timeout-s", "7",
               "--controller-factory", f"{HERE}:endless_design", cwd=tmp_path, timeout=100)
    assert out.returncode == 1, out.stderr
    assert out.stderr.count("\n") == 1, out.stderr
    assert "start-up timed out after 7 s" in out.stderr and "not ready: controller (designing)" in out.stderr
    assert "node logs kept in" in out.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_node_started_by_hand_waits_past_its_idle_timeout_and_gives_up_at_the_start_up_timeout(tmp_path):
    t0 = time.monotonic()
    out = _ncs("node", "shim", "--run-id", "alone", "--scenario", "ch2-event", "--idle-timeout-s", "1",
               "--startup-timeout-s", "5", cwd=tmp_path, timeout=50)
    waited = time.monotonic() - t0
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert "did not begin within 5 s" in out.stderr
    assert waited >= 5.0


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_controller_started_by_hand_that_designs_past_the_start_up_timeout_says_so(tmp_path):
    out = _ncs("node", "controller", "--run-id", "alone", "--scenario", "ch2-event",
               "--controller-factory", f"{HERE}:endless_design", "--startup-timeout-s", "6",
               cwd=tmp_path, timeout=50)
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert "did not begin within 6 s" in out.stderr and "designing when it ran out" in out.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_plant_started_by_hand_waits_for_the_others_up_to_the_start_up_timeout(tmp_path):
    t0 = time.monotonic()
    out = _ncs("node", "plant", "--run-id", "alone", "--scenario", "ch2-event", "--idle-timeout-s", "1",
               "--start-after", "controller", "--startup-timeout-s", "5", cwd=tmp_path, timeout=50)
    assert out.returncode != 0 and out.stderr.count("\n") == 1, out.stderr
    assert "controller (never heard of) not up after 5 s" in out.stderr
    assert time.monotonic() - t0 >= 5.0


def _group(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_nodes_waiting_for_a_design_end_when_their_launcher_is_gone(tmp_path):
    launcher = subprocess.Popen([sys.executable, "-m", "network.cli", "run", "ch2-event", "--out", "runs",
                                 "--controller-factory", f"{HERE}:endless_design"],
                                cwd=tmp_path, env=_env(), start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    nodes: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(nodes) < 4 and time.monotonic() < deadline:
            nodes = [pid for pid in _group(launcher.pid) if pid != launcher.pid]
            time.sleep(0.2)
        assert len(nodes) == 4
        time.sleep(3.0)
        launcher.kill()
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and set(_group(launcher.pid)) & set(nodes):
            time.sleep(0.2)
        assert not set(_group(launcher.pid)) & set(nodes)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for pid in set(_group(launcher.pid)) & set(nodes):
            os.kill(pid, 9)


@contextlib.contextmanager
def _node_waiting_for_a_peer(tmp_path: Path, node: str, *flags: str):
    """A node started by hand that waits for a peer that never comes, once zenoh's threads are
    up (its session open): its pid; killed on leaving. numpy's BLAS may start a thread of its
    own at import (OPENBLAS_NUM_THREADS=2), before the node sets anything."""
    proc = subprocess.Popen([sys.executable, "-m", "network.cli", "node", node, "--run-id", f"alone-{node}",
                             "--scenario", "ch2-event", "--peers", "1", "--startup-timeout-s", "30", *flags],
                            cwd=tmp_path, env={**_env(), "OPENBLAS_NUM_THREADS": "2"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20.0
        names: set = set()
        while not any(n.startswith(("app", "tx")) for n in names):
            assert time.monotonic() < deadline and proc.poll() is None, f"no zenoh threads: {names}"
            time.sleep(0.05)
            try:
                names = {p.read_text().strip() for p in Path(f"/proc/{proc.pid}/task").glob("*/comm")}
            except OSError:  # a thread ended between the listing and the read
                continue
        yield proc.pid
    finally:
        proc.kill()
        proc.wait(timeout=10)


def _cpus_of_threads(pid: int) -> set[str]:
    """The CPU list of every thread of ``pid`` (``Cpus_allowed_list`` of /proc/PID/task/*/status)."""
    out = set()
    for status in Path(f"/proc/{pid}/task").glob("*/status"):
        try:
            text = status.read_text()
        except OSError:
            continue
        out |= {line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("Cpus_allowed_list")}
    return out


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_node_with_cpus_runs_every_thread_there_zenohs_included(tmp_path):
    """Route: the kernel's view (/proc/PID/task/*/status, Cpus_allowed_list) of a node started
    by hand with ``--cpus`` of one CPU, while it waits for a peer: every thread on that CPU,
    zenoh's among them."""
    cpu = max(os.sched_getaffinity(0))
    with _node_waiting_for_a_peer(tmp_path, "shim", "--cpus", str(cpu)) as pid:
        assert _cpus_of_threads(pid) == {str(cpu)}


@pytest.mark.parametrize("value,says", [(None, "not among those"), (",", "no CPU id"), ("x", "comma-separated")])
def test_cpus_the_process_may_not_use_are_refused_with_exit_2_naming_the_option(tmp_path, value, says):
    value = value if value is not None else str(max(os.sched_getaffinity(0)) + 1000)
    out = _ncs("node", "shim", "--run-id", "x", "--scenario", "ch2-event", "--cpus", value, cwd=tmp_path, timeout=30)
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode == 2 and "--cpus" in last and says in last, out.stderr


def test_ncs_run_puts_the_transmissions_path_on_one_cpu_and_the_recorder_on_the_others(tmp_path):
    """Expected by hand: of CPUs {0, 2, 5}, pick 4 takes the second (4 % 3 = 1), so 2 for the
    plant, the shim and the controller and {0, 5} for the recorder; one CPU places nothing;
    and the launcher's node commands carry it (``--pin off``: none)."""
    from network.launcher import _node_cmd
    from network.nodes.runtime import node_cpus

    placed = node_cpus({5, 0, 2}, 4)
    assert placed == {"plant": {2}, "shim": {2}, "controller": {2}, "recorder": {0, 5}}
    assert node_cpus({3}, 7) == {}
    ports = {k: 1 for k in ("launcher", "recorder", "shim", "controller", "plant")}
    for pin in (True, False):
        cfg = RunConfig(scenario="ch2-event", steps=10, pin=pin)
        cmds = {name: _node_cmd(name, cfg, "r", 0, 10, ports, tmp_path / "r.mcap")
                for name in ("recorder", "shim", "controller", "plant")}
        given = {name: c[c.index("--cpus") + 1] for name, c in cmds.items() if "--cpus" in c}
        if not pin or len(os.sched_getaffinity(0)) < 2:
            assert given == {}
            continue
        path = {given["plant"], given["shim"], given["controller"]}
        assert len(path) == 1
        (cpu,) = path
        assert set(given["recorder"].split(",")) == {str(c) for c in os.sched_getaffinity(0)} - {cpu}


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_lost_go_is_repeated_and_the_run_completes_as_simulated(tmp_path, monkeypatch):
    """The launcher's first go reaches nobody (as when it is put before the launcher's session
    knows the plant's subscriber: CI saw a run hang at step 0 once every node was ready). The
    launcher repeats the go until the plant says it runs, so the run completes; route: the
    same run's trigger instants and Jp from ``ncs simulate``, in process, which has no go."""
    from controller.scenario import builtin
    from network import launcher
    from plant.simulation import simulate
    from recordings.metrics import summarize

    dropped = []

    class FirstGoLost:
        def __init__(self, session):
            self._session = session

        def put(self, key, payload, *a, **k):
            if str(key).endswith("/control/go") and not dropped:
                dropped.append(key)
                return None
            return self._session.put(key, payload, *a, **k)

        def __getattr__(self, name):
            return getattr(self._session, name)

    real_open = launcher.open_session
    monkeypatch.setattr(launcher, "open_session", lambda *a, **k: FirstGoLost(real_open(*a, **k)))
    got = run(RunConfig(scenario="ch2-event", seed=0, steps=40, out=str(tmp_path), watchdog_s=20.0))
    assert dropped, "the first go was not put"
    scn = builtin("ch2-event")
    ref = summarize(scn, simulate(scn, seed=0, steps=40), 0)
    assert got["steps"] == 40 and got["recording_complete"]
    assert got["trigger_times"] == ref["trigger_times"] and got["Jp"] == ref["Jp"]
