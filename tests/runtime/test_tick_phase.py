"""A tick grid shifted by a phase: the hosted agents of one loop spread their ticks over the period.

Ticking together, the last of a host's K agents starts K ticks' work after its slot (25 agents at 50 Hz: ~13 ms
of a 20 ms period, late by the on-time rule of half a period); shifted by ``j / K`` of a period each starts on its
own slot. The clock here is injected and never late, so the slots are exact.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.host import spread_ticks
from lftrack.agents.runtime.loop import TickPlan, run_agent
from lftrack.agents.runtime.process import AgentOptions
from lftrack.agents.runtime.shell import AgentShell
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.agents.testing.soundness import tick_accounting
from lftrack.transport.memory import MemoryBus

RATE = 64.0  # 1 / 64 and quarters of it are exact in binary


class _ExactClock:
    """Wall time that is exactly what the loop slept until (starting at ``start``)."""

    def __init__(self, start: float) -> None:
        self.now = start

    def wall(self) -> float:
        return self.now

    async def sleep_until(self, wall: float) -> None:
        self.now = max(self.now, wall)
        await asyncio.sleep(0)


def _ticks(tmp_path: Path, plan: TickPlan, start: float) -> tuple[list[float], list[float], dict]:
    sc = scenarios.load("paper-first-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=RATE))

    async def main() -> None:
        transport = MemoryBus(asyncio.get_running_loop()).connect("f2")
        with TelemetryWriter(tmp_path / "f2.telemetry") as telemetry:
            shell = AgentShell(cores_for(sc, "phase")["f2"], run="phase", record=telemetry.write)
            await run_agent(shell, transport, plan, telemetry=telemetry, clock=_ExactClock(start))

    asyncio.run(main())
    records = read_records(tmp_path / "f2.telemetry")
    ticks = [r for r in records if r["k"] == "tick"]
    return [r["t"] for r in ticks], [r["late"] for r in ticks], records[-1]


def test_a_phase_shifts_every_tick_by_that_fraction_of_a_period(tmp_path: Path) -> None:
    times, late, stats = _ticks(tmp_path, TickPlan(t0=100.0, rate_hz=RATE, duration=2.0, phase=0.25), start=100.0)
    assert times == [(k + 0.25) / RATE for k in range(len(times))]
    assert len(times) == 129  # up to duration + half a period: (128 + 0.25) / 64 <= 2 + 1 / 128
    assert set(late) == {0.0} and stats["missed"] == 0


def test_a_start_in_the_middle_of_the_run_joins_at_the_next_shifted_slot(tmp_path: Path) -> None:
    plan = TickPlan(t0=100.0, rate_hz=RATE, duration=2.0, phase=0.75)
    times, late, _ = _ticks(tmp_path, plan, start=100.0 + 1.3 / RATE)  # a restart 1.3 periods into the run
    assert times[0] == 1.75 / RATE and times[1] == 2.75 / RATE  # 0.75 is gone, 1.75 is the next slot
    assert set(late) == {0.0}


@pytest.mark.parametrize("phase", [0.5, 0.75])
def test_the_soundness_check_counts_the_slots_of_a_shifted_grid(tmp_path: Path, phase: float) -> None:
    """Half a period is where rounding the unshifted slot would go either way (round(2.5) == 2, round(3.5) == 4)."""
    plan = TickPlan(t0=100.0, rate_hz=RATE, duration=2.0, phase=phase)
    _ticks(tmp_path, plan, start=100.0)
    ticks = read_records(tmp_path / "f2.telemetry")
    start = {"k": "event", "t": 0.0, "what": "start", "agent": "f2", "speed": 1.0, "phase": phase}
    [(ticked, missed, first, last)] = tick_accounting([start, *ticks], RATE)
    assert (first, missed) == (0, 0) and last == ticked - 1  # slot k is the k-th tick


@pytest.mark.parametrize("phase", [-0.1, 1.0, 2.5, float("nan")])
def test_a_phase_outside_one_period_is_refused(phase: float) -> None:
    with pytest.raises(ValueError, match="tick phase must be in"):
        TickPlan(t0=0.0, rate_hz=RATE, duration=1.0, phase=phase)


def test_a_host_spreads_its_agents_evenly_over_the_period(tmp_path: Path) -> None:
    agents = [AgentOptions(run="r", agent_id=a, out=tmp_path) for a in ("leader", "f1", "f2", "f3")]
    spread = spread_ticks(agents)
    assert [o.phase for o in spread] == [0.0, 0.25, 0.5, 0.75]
    assert [o.agent_id for o in spread] == ["leader", "f1", "f2", "f3"]
    assert [dataclasses.replace(o, phase=0.0) for o in spread] == agents  # nothing else changes
    assert spread_ticks(agents[:1])[0].phase == 0.0  # alone: the plain grid
