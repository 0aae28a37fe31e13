"""Shared fixtures: the thesis' chapter-2 design is computed once per test session."""

from __future__ import annotations

import pytest

from controller.interpolation import design
from controller.scenario import load_scenario


@pytest.fixture(scope="session")
def ch2_scenario():
    return load_scenario("ch2-event")


@pytest.fixture(scope="session")
def ch2_design(ch2_scenario):
    return design(ch2_scenario)
