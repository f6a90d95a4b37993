"""Real Zenoh runs, checked by what holds at any CPU load — above all, that the run equals its own replay.

A loaded machine makes ticks late and moves arrivals across tick boundaries, so a real run's trajectory is
not a fixed target (its distance from the virtual run of the same scenario is a benchmark:
``bench/virtual_vs_real.py``). What must hold at any load: the run completes, every tick slot is ticked or
counted missed, messages flow, the injected loss is what the links lost, no message is used before its
delay, and re-executing every agent from its recorded inputs gives its records to the bit. How well the
agents track is asserted in virtual time, where it is deterministic (last test).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime.launch import run_to_dir
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.virtual import run_virtual_to_dir
from lftrack.agents.testing.soundness import assert_sound
from lftrack.transport.faults import DELIVERY_LEAD

pytestmark = [pytest.mark.integration]

DELAY, LOSS = 0.05, 0.2
FAULTS = (f'\n[network]\nseed = 3\n[network.default]\ndelay = {{kind = "constant", value = {DELAY}}}\n'
          f'loss = {{kind = "bernoulli", p = {LOSS}}}\n')


def _scenario(tmp_path: Path, faults: str) -> scenarios.Scenario:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text().replace("rate_hz = 200.0", "rate_hz = 100.0")
    assert "rate_hz = 100.0" in text
    path = tmp_path / "paper-100hz.toml"
    path.write_text(text + faults)
    return scenarios.load(path)


@pytest.mark.parametrize("faults", ["", FAULTS], ids=["fault-free", "delay-and-loss"])
def test_a_real_run_equals_its_replay(tmp_path: Path, faults: str) -> None:
    scenario = _scenario(tmp_path, faults)
    metrics = run_to_dir(scenario, tmp_path / "real", speed=2.0, duration=20.0)
    assert_sound(tmp_path / "real")  # status, replay to the bit, tick slots, messages flow
    ages = [a for agent in scenario.graph.ids for r in read_records(tmp_path / "real" / "agents" / f"{agent}.telemetry")
            if r["k"] == "tick" for a in r["age"].values()]
    assert min(ages) > 0.0  # causality: nothing is used before it was sent
    if faults:
        assert min(ages) >= DELAY - DELIVERY_LEAD - 1e-9  # nor before its delay
        for link, counts in metrics["network"]["links"].items():  # the configured loss, 4.5 sigma
            n, lost = counts["sent"], counts["lost"]
            assert abs(lost / n - LOSS) < 4.5 * np.sqrt(LOSS * (1 - LOSS) / n), link


# Measured (deterministic, 60 s at 100 Hz, explicit step): tail max |x_i - x0| 0.448 fault-free, 0.993 with 50 ms
# delay and 20% loss (the ideal graph at the same tick: 0.213); the initial offset is 3.
@pytest.mark.parametrize(("faults", "bound"), [("", 0.6), (FAULTS, 1.3)], ids=["fault-free", "delay-and-loss"])
def test_the_same_scenario_tracks_in_virtual_time(tmp_path: Path, faults: str, bound: float) -> None:
    metrics = run_virtual_to_dir(_scenario(tmp_path, faults), tmp_path / "virtual", duration=60.0, progress=False)
    tail = metrics["tracking"]["tail_max"]
    assert tail < bound, tail
