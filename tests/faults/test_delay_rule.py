"""The delay rule: a message sent at t_s with delay D is used at the receiver's first tick at or after t_s + D
(within DELIVERY_LEAD); a delay of exactly m ticks is used after exactly m ticks, never m + 1 by rounding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Constant, FaultModel, LinkFaults


@pytest.mark.parametrize("hz", [100.0, 200.0])
@pytest.mark.parametrize("delay", [0.0, 0.01, 0.05, 0.1, 0.2, 0.0123])
def test_a_delay_of_m_ticks_is_used_after_m_ticks(paper: Scenario, hz: float, delay: float) -> None:
    sc = dataclasses.replace(paper, runtime=dataclasses.replace(paper.runtime, rate_hz=hz))
    run = simulate_virtual(sc, faults=FaultModel(default=LinkFaults(delay=Constant(delay))), duration=1.5,
                           progress=False)
    period = 1.0 / hz
    # the first tick at or after t_s + D, and never the tick of the send itself
    expected = max(1, int(np.ceil(delay / period - 1e-9))) * period
    for agent in sc.graph.ids:
        ages = [a for r in run.records[agent] if r["k"] == "tick" and r["t"] > delay + 2 * period
                for a in r["age"].values()]
        assert ages and np.allclose(ages, expected, rtol=0, atol=1e-9), (agent, sorted(set(ages))[:4], expected)
