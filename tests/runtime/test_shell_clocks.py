"""One agent shell, two clocks: a scripted sequence of messages and ticks gives identical records in real time
(the asyncio loop over the memory transport, with an injected clock) and in virtual time."""

from __future__ import annotations

import asyncio
import dataclasses
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime._virtual_agent import VirtualAgent, VirtualScheduler
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.loop import TickPlan, run_agent
from lftrack.agents.runtime.shell import AgentShell
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.transport.base import Transport
from lftrack.transport.faults import FaultInjector, FaultModel
from lftrack.transport.keys import data_key
from lftrack.transport.memory import MemoryBus
from lftrack.transport.wire import Message, encode

RUN = "clocks"
RATE = 128.0  # 1 / 128 is exact in binary: k * period == k / rate on both clocks
DURATION = 0.5
AGENT = "f2"  # in the paper's ring: neighbours f1 and f3, no leader link


def _script(scenario: scenarios.Scenario) -> list[tuple[float, str, bytes]]:
    """Messages to f2 between ticks: its neighbours' estimates, duplicates, junk and a non-neighbour."""
    rng = np.random.default_rng(7)
    fields = scenario.algorithm.shared
    out: list[tuple[float, str, bytes]] = []
    seq = {"f1": 0, "f3": 0}
    for k in range(int(DURATION * RATE)):
        t = (k + 0.5) / RATE
        for src in ("f1", "f3"):
            if rng.random() < 0.8:
                msg = Message(RUN, src, AGENT, seq[src], t - 0.004, {q: rng.normal(size=1) for q in fields})
                seq[src] += 1
                out.append((t, data_key(RUN, src, AGENT), encode(msg)))
                if rng.random() < 0.2:  # a duplicate: stale
                    out.append((t, data_key(RUN, src, AGENT), encode(msg)))
        if k % 7 == 3:
            out.append((t, data_key(RUN, "f1", AGENT), b"\xc1 junk"))
        if k % 11 == 5:  # a well-formed message from a non-neighbour
            msg = Message(RUN, "f4", AGENT, 0, t, {q: np.zeros(1) for q in fields})
            out.append((t, data_key(RUN, "f4", AGENT), encode(msg)))
    return out


class ScriptedClock:
    """Wall time that jumps: before each wake-up it publishes the script's messages due by then."""

    def __init__(self, script: list[tuple[float, str, bytes]], sender: Transport) -> None:
        self.script, self.sender, self.now = list(script), sender, 0.0

    def wall(self) -> float:
        return self.now

    async def sleep_until(self, wall: float) -> None:
        while self.script and self.script[0][0] <= wall:
            t, key, payload = self.script.pop(0)
            self.now = t
            self.sender.publish(key, payload)
            await asyncio.sleep(0)  # the memory bus delivers with call_soon
        self.now = max(self.now, wall)


def _real_time(scenario: scenarios.Scenario, script: list[tuple[float, str, bytes]], path: Path) -> list[dict]:
    async def main() -> None:
        bus = MemoryBus(asyncio.get_running_loop())
        transport, sender = bus.connect(AGENT), bus.connect("script")
        core = cores_for(scenario, RUN)[AGENT]
        with TelemetryWriter(path) as telemetry:
            shell = AgentShell(core, run=RUN, record=telemetry.write)
            await run_agent(shell, transport, TickPlan(t0=0.0, rate_hz=RATE, duration=DURATION),
                            telemetry=telemetry, clock=ScriptedClock(script, sender))

    asyncio.run(main())
    return read_records(path)


def _virtual(scenario: scenarios.Scenario, script: list[tuple[float, str, bytes]]) -> list[dict]:
    sched = VirtualScheduler()
    bus = MemoryBus(sched)
    model = FaultModel.none()
    agent = VirtualAgent(cores_for(scenario, RUN)[AGENT], run=RUN, rate=RATE, jitter=0.0, duration=DURATION,
                         offset=0.0, rng=np.random.default_rng(0), sched=sched, bus=bus, model=model,
                         injector=FaultInjector(model, seed=0, clock=sched.now))
    sender = bus.connect("script")
    for t, key, payload in script:
        sched.call_at(t, partial(sender.publish, key, payload))
    agent.start()
    sched.run_until(DURATION + 1.0)
    return [*agent.records, agent.stats()]


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_real_time_and_virtual_shells_agree_exactly(name: str, tmp_path: Path) -> None:
    base = scenarios.load(name)
    scenario = dataclasses.replace(base, runtime=dataclasses.replace(base.runtime, rate_hz=RATE, rates={}))
    script = _script(scenario)
    real = _real_time(scenario, script, tmp_path / "f2.telemetry")
    virtual = [r for r in _virtual(scenario, script) if r.get("what") != "start"]  # the virtual clock's own event
    ticks = [r for r in real if r["k"] == "tick"]
    assert len(ticks) == int(DURATION * RATE) + 1
    assert [r for r in virtual if r["k"] == "tick"] == ticks  # every value, age and stamp, bit for bit
    stats_real, stats_virtual = real[-1], virtual[-1]
    stats_virtual.pop("faults")
    assert stats_real == stats_virtual
    assert stats_real["rejected"] == {"malformed": 9, "not_neighbour": 6} and stats_real["stale"] > 0


def test_messages_after_the_end_are_ignored(tmp_path: Path) -> None:
    """A lingering agent stays subscribed after its run: a neighbour's late message must not reach the closed
    telemetry (it raised 'telemetry ... is closed' in the subscriber's callback) nor the statistics."""
    scenario = scenarios.load("paper-first-order")

    async def main() -> tuple[AgentShell, Transport]:
        bus = MemoryBus(asyncio.get_running_loop())
        transport, sender = bus.connect(AGENT), bus.connect("script")
        with TelemetryWriter(tmp_path / "f2.telemetry") as telemetry:
            shell = AgentShell(cores_for(scenario, RUN)[AGENT], run=RUN, record=telemetry.write, record_inputs=True)
            await run_agent(shell, transport, TickPlan(t0=0.0, rate_hz=RATE, duration=DURATION),
                            telemetry=telemetry, clock=ScriptedClock([], sender))
        before = shell.statistics()
        msg = Message(RUN, "f1", AGENT, 0, DURATION, {q: np.zeros(1) for q in scenario.algorithm.shared})
        sender.publish(data_key(RUN, "f1", AGENT), encode(msg))
        await asyncio.sleep(0.01)  # delivered (call_soon) to a shell whose run ended
        assert shell.statistics() == before
        return shell, transport

    loop = asyncio.new_event_loop()
    errors: list[dict] = []
    loop.set_exception_handler(lambda _, context: errors.append(context))
    try:
        loop.run_until_complete(main())
    finally:
        loop.close()
    assert errors == []
