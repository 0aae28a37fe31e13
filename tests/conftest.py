"""Shared fixtures: the thesis' chapter-2 design is computed once per test session.

The design cache (:mod:`network.design_cache`) of the whole session, node processes
included, lives in a folder of its own that is removed at the end: tests neither read a
user's cache nor leave one behind.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile

import pytest

from controller.interpolation_design import design
from controller.scenario import load_scenario

_CACHE = tempfile.mkdtemp(prefix="ncs-test-cache-")
os.environ["NCS_CACHE_DIR"] = _CACHE
# Generated model kernels are keyed by their own text (controller/nonlinear_codegen.py), so a
# folder kept between sessions is safe and spares each session numba's first compilation.
os.environ.setdefault("NCS_KERNEL_DIR", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "ncs-kernels"))

# A suite started in the background of a non-interactive shell (``make test &``, some CI
# runners) inherits SIGINT *ignored*, and so would every process it starts: the tests that
# send Ctrl-C to ``ncs run`` or ``ncs play`` then saw a run that simply went on. A Python
# handler here becomes SIG_DFL across exec, so each child's Python turns SIGINT into
# KeyboardInterrupt as it does in a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def ch2_scenario():
    return load_scenario("ch2-event")


@pytest.fixture(scope="session")
def ch2_design(ch2_scenario):
    return design(ch2_scenario)
