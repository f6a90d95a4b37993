"""``leader-relay`` (the delay-aware comparator, not the paper's design): with 100 ms of delay and 30% loss on
every link it tracks to within 0.05 in first and second order, where the paper's laws are off by about 1."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

FAULTS = FaultModel(default=LinkFaults(delay=Constant(0.1), loss=Bernoulli(0.3)))


def _at_100_hz(name: str, algorithm: str) -> scenarios.Scenario:
    sc = scenarios.load(name)
    return dataclasses.replace(sc, algorithm=ALGORITHMS[algorithm],
                               runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, rates={}))


@pytest.mark.parametrize(("name", "relay", "paper"), [
    ("paper-first-order", "leader-relay", "first-order"),
    ("paper-second-order", "leader-relay-second-order", "second-order"),
])
def test_the_relay_tracks_through_delay_and_loss(name: str, relay: str, paper: str) -> None:
    tails = {}
    for alg in (relay, paper):
        sc = _at_100_hz(name, alg)
        run = simulate_virtual(sc, faults=FAULTS, progress=False)
        _, metrics = summarize(sc, run.records, duration=run.duration)
        tails[alg] = metrics["tracking"]["tail_max"]
    assert tails[relay] < 0.05, tails  # measured 0.018 in both orders
    assert tails[paper] > 10 * tails[relay], tails


def test_every_follower_holds_the_freshest_copy_and_its_leader_time_never_goes_back() -> None:
    sc = _at_100_hz("paper-first-order", "leader-relay")
    run = simulate_virtual(sc, faults=FAULTS, duration=10.0, progress=False)
    for f in sc.graph.ids:
        stamps = np.array([r["v"]["t0r"][0] for r in run.records[f] if r["k"] == "tick"])
        heard = stamps[stamps > 0]
        assert heard.size > 0.9 * stamps.size and np.all(np.diff(heard) >= 0), f
        ages = np.array([r["t"] for r in run.records[f] if r["k"] == "tick"])[stamps > 0] - heard
        assert ages.max() < 1.5  # a few hops of 100 ms plus losses, never stale for long
