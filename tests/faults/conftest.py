"""Shared runs for the fault tests: the paper's first-order scenario at 100 Hz, in virtual time."""

from __future__ import annotations

import dataclasses

import pytest

from lftrack import scenarios
from lftrack.agents.testing import RunResult, run
from lftrack.scenarios import Scenario
from lftrack.transport.faults import FaultModel


@pytest.fixture(scope="session")
def paper() -> Scenario:
    """Section 5, first order (ring of 5, the leader talks to f1 only), every agent at 100 Hz, no jitter.

    The rate is pinned here so the thresholds below do not move when the shipped file's rate changes.
    """
    sc = scenarios.load("paper-first-order")
    return dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, rates={}, jitter=0.0),
                               faults=FaultModel.none())


@pytest.fixture(scope="session")
def clean_run(paper: Scenario) -> RunResult:
    """60 s without any fault: the reference the fault tests compare with."""
    return run(paper, faults=FaultModel.none())
