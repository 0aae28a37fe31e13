"""The launcher judges a node that has exited by its report when the report is still on its way.

The plant ends a run itself on a state that is no longer finite: it puts its report and exits
with status 1 at once, and the report can reach the launcher after the exit is seen (CI saw
"plant died (exit status 1)" instead of the reason in the report).
"""

from __future__ import annotations

import queue
import subprocess
import sys
import threading

import pytest

from network import messages as wire
from network.keys import Keys
from network.launcher import REPORT_GRACE_S, RunFailed, _Monitor


def _exited(code: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", f"import sys; sys.exit({code})"])
    p.wait(timeout=30)
    return p


def _monitor(tmp_path, proc) -> _Monitor:
    mon = _Monitor(Keys("rep"), {"plant": proc}, tmp_path, tmp_path / "rep.mcap")
    mon.queue = queue.Queue()
    return mon


def test_a_report_that_comes_after_the_exit_is_read_instead_of_naming_a_death(tmp_path):
    """Route: a real process that exited with status 1, and the plant's report (the reason the
    run ended) put into the launcher's queue a third of a second later, as Zenoh may deliver it:
    the check of the processes reads the report and does not fail; the report is the plant's."""
    mon = _monitor(tmp_path, _exited(1))
    report = wire.encode(wire.report("plant", 9.0, {"aborted": "the state is not finite after step 9"}))
    timer = threading.Timer(0.3, lambda: mon.queue.put(("ncs/rep/plant/report", report)))
    timer.start()
    try:
        mon._check_procs(None, allowed=set())
    finally:
        timer.cancel()
    assert mon.reports["plant"]["aborted"] == "the state is not finite after step 9"


def test_an_exit_without_a_report_is_named_once_the_grace_is_over(tmp_path):
    """Route: the same exit and nothing in the queue: the launcher names the death with its exit
    status, after waiting the grace (REPORT_GRACE_S) for a report that does not come."""
    import time

    mon = _monitor(tmp_path, _exited(1))
    t0 = time.monotonic()
    with pytest.raises(RunFailed, match=r"plant died \(exit status 1\)"):
        mon._check_procs(None, allowed=set())
    assert time.monotonic() - t0 >= REPORT_GRACE_S * 0.9
