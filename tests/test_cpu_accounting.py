"""Where a run's CPU goes: the launcher's per-thread counts (``cpu_ms``) and ``ncs bench run``'s figures."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from network.bench.run import cpu_per_transmission, floor_around
from network.launcher import cpu_between, thread_cpu_ns

# A child whose main thread and one other thread each burn CPU, then print what their own
# clocks (CLOCK_THREAD_CPUTIME_ID, time.thread_time) say, and wait with both alive.
_BURNER = textwrap.dedent("""
    import sys, threading, time

    def burn(seconds):
        end = time.thread_time() + seconds
        while time.thread_time() < end:
            pass

    done, release = threading.Event(), threading.Event()
    other = {}

    def side():
        burn(0.3)
        other["s"] = time.thread_time()
        done.set()
        release.wait(30)

    t = threading.Thread(target=side)
    t.start()
    burn(0.2)
    done.wait(30)
    print(time.thread_time(), other["s"], flush=True)
    sys.stdin.readline()
    release.set()
""")


def test_thread_cpu_ns_agrees_with_each_threads_own_clock():
    """The scheduler's count (``/proc/PID/task/TID/schedstat``) against another route: each
    thread's own CPU clock, read inside the child. The main thread is read after it printed
    (a few ms more: the print, then blocking on stdin); the other thread burnt 0.3 s."""
    child = subprocess.Popen([sys.executable, "-c", _BURNER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        own_main, own_other = map(float, child.stdout.readline().split())
        got = thread_cpu_ns(child.pid)
    finally:
        child.stdin.close()
        child.wait(timeout=30)
    assert got is not None and got[0] == child.pid
    main_s = got[1][child.pid] / 1e9
    other_s = sum(ns for tid, ns in got[1].items() if tid != child.pid) / 1e9
    assert own_main >= 0.2 and own_other >= 0.3
    assert own_main - 0.005 <= main_s <= own_main + 0.05, (main_s, own_main)
    assert own_other - 0.005 <= other_s <= own_other + 0.05, (other_s, own_other)


def test_thread_cpu_ns_of_a_process_that_is_gone_is_none():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait(timeout=30)
    assert thread_cpu_ns(child.pid) is None


def test_a_process_whose_main_thread_cannot_be_read_is_none(monkeypatch):
    """No schedstat for the main thread (a kernel without it, a process exiting mid-read): None,
    not a reading of 0 that would make the next difference negative."""
    import builtins

    real_open = builtins.open

    def no_schedstat(path, *args, **kwargs):
        if str(path).endswith("/schedstat"):
            raise FileNotFoundError(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", no_schedstat)
    import os
    assert thread_cpu_ns(os.getpid()) is None


def test_cpu_between_and_the_benchs_figures_by_hand():
    """Differences in ms by thread, computed by hand: a thread that started in between counts
    from 0, one that ended in between is left out (not subtracted from the others), a node
    missing from either reading is left out; the floor pooled over its blocks' round trips and
    a run divided by its transmissions."""
    before = {"plant": (10, {10: 1_000_000, 11: 5_000_000, 12: 300_000_000}), "shim": (20, {20: 0}),
              "gone": (30, {30: 1})}
    # plant: thread 12 ended (its 300 ms are not taken from the others), thread 13 started
    after = {"plant": (10, {10: 4_000_000, 11: 6_000_000, 13: 2_000_000}), "shim": (20, {20: 2_000_000, 21: 500_000}),
             "gone": None}
    assert cpu_between(before, after) == {"plant": {"main": 3.0, "other": 3.0}, "shim": {"main": 2.0, "other": 0.5}}
    blocks = [{"samples": [100.0, 300.0], "median": 200.0, "sizes": [1] * 5, "round_trips": 1000,
               "cpu_ms": {"plant": {"main": 30.0, "other": 60.0}}},
              {"samples": [200.0], "median": 200.0, "sizes": [1] * 5, "round_trips": 3000,
               "cpu_ms": {"plant": {"main": 10.0, "other": 100.0}}}]
    # (30 + 10) ms over 4000 round trips = 10 us; (60 + 100) ms / 4000 = 40 us
    assert floor_around(blocks)["cpu_us"] == {"plant": {"main": pytest.approx(10.0), "other": pytest.approx(40.0)}}
    # 12 ms of the controller's thread over 400 transmissions = 30 us
    assert cpu_per_transmission({"controller": {"main": 12.0, "other": 2.0}}, 400) == {
        "controller": {"main": pytest.approx(30.0), "other": pytest.approx(5.0)}}
