"""A host's one timer (:class:`~lftrack.agents.runtime.loop.Ticker`): each agent ticks as it would on its own timer
(only a stop takes effect sooner: at once, where an agent on its own timer notices it at its next slot).

The clock here is injected: a timer fires at the next turn of the loop and the wall time jumps to its slot (plus a
stall once, for a late wake-up), so the slots are exact and the same clock drives an agent on its own timer.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.host import SLOTS, spread_ticks
from lftrack.agents.runtime.loop import Ticker, TickPlan, run_agent
from lftrack.agents.runtime.process import AgentOptions
from lftrack.agents.runtime.shell import AgentShell
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.agents.testing.soundness import tick_accounting
from lftrack.transport.memory import MemoryBus

RATE = 64.0  # 1 / 64 and quarters of it are exact in binary
RUN = "ticker"


class _JumpClock:
    """Wall time that jumps to what was slept or timed until; once it passes ``at``, ``stall`` s more."""

    def __init__(self, start: float, at: float = float("inf"), stall: float = 0.0) -> None:
        self.now, self.at, self.stall = start, at, stall
        self.wakes = 0  # timer wake-ups (a Ticker's)

    def wall(self) -> float:
        return self.now

    def _jump(self, wall: float) -> None:
        if self.now < self.at <= wall:
            wall += self.stall
        self.now = max(self.now, wall)

    async def sleep_until(self, wall: float) -> None:
        self._jump(wall)
        await asyncio.sleep(0)

    def call_at(self, wall: float, callback: Callable[[], None]) -> asyncio.Handle:
        def fire() -> None:
            self._jump(wall)
            self.wakes += 1
            callback()

        return asyncio.get_running_loop().call_soon(fire)


def _scenario() -> scenarios.Scenario:
    sc = scenarios.load("paper-first-order")
    return dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=RATE))


def _run(tmp_path: Path, phases: dict[str, float], clock: _JumpClock, *, shared: bool, duration: float = 1.0,
         setup: Callable[[dict[str, AgentShell], dict[str, asyncio.Event]], None] | None = None) -> dict[str, object]:
    """Run the agents of ``phases`` (on one Ticker, or each on its own timer); per agent its records, or the
    exception its run raised."""
    sc = _scenario()

    async def main() -> dict[str, object]:
        bus = MemoryBus(asyncio.get_running_loop())
        cores = cores_for(sc, RUN, only=set(phases))
        ticker = Ticker(clock) if shared else None
        writers = {a: TelemetryWriter(tmp_path / f"{a}.telemetry") for a in phases}
        shells = {a: AgentShell(cores[a], run=RUN, record=writers[a].write) for a in phases}
        stops = {a: asyncio.Event() for a in phases}
        if setup is not None:
            setup(shells, stops)
        runs = [run_agent(shells[a], bus.connect(a), TickPlan(t0=100.0, rate_hz=RATE, duration=duration,
                                                              phase=phase),
                          telemetry=writers[a], clock=clock, stop=stops[a], ticker=ticker)
                for a, phase in phases.items()]
        results = await asyncio.gather(*runs, return_exceptions=True)
        for w in writers.values():
            w.close()
        return {a: r if isinstance(r, BaseException) else read_records(tmp_path / f"{a}.telemetry")
                for a, r in zip(phases, results, strict=True)}

    return asyncio.run(main())


def _ticks(records: object) -> list[tuple[float, float]]:
    assert isinstance(records, list)
    return [(r["t"], r["late"]) for r in records if r["k"] == "tick"]


@pytest.mark.parametrize("phases", [{"f1": 0.0, "f2": 0.0, "f3": 0.5}, {"f3": 0.75, "f2": 0.25}],
                         ids=["shared-phase", "later-slot-first"])
def test_every_agent_ticks_on_its_own_slots_and_a_shared_phase_is_one_wake_up(tmp_path: Path,
                                                                              phases: dict[str, float]) -> None:
    """The second case adds the agent with the later slot first: the timer is moved earlier for the next one."""
    clock = _JumpClock(100.0)
    out = _run(tmp_path, phases, clock, shared=True)
    slots = set()
    for agent, phase in phases.items():
        ticks = _ticks(out[agent])
        due = int(RATE * 1.0 + 0.5 - phase) + 1  # slots up to duration + half a period: (k + phase) / 64 <= 1 + 1/128
        assert ticks == [((k + phase) / RATE, 0.0) for k in range(due)], agent
        assert out[agent][-1]["k"] == "stats" and out[agent][-1]["missed"] == 0
        slots |= {k + phase for k in range(due + 1)}  # and one more wake-up to find the run over
    assert clock.wakes == len(slots)  # agents sharing a phase tick in one wake-up


def test_a_host_behind_its_slots_still_lets_the_loop_turn_between_passes(tmp_path: Path) -> None:
    """Each tick takes 6 ms of a 15.6 ms period: 4 agents of one phase need 24 ms per slot. A pass ticks the slots
    due when it began; the slots due meanwhile wait one turn of the loop, in which receptions, signals and
    timers run (here a probe that counts the turns)."""
    clock = _JumpClock(100.0)
    turns = [0]

    def setup(shells: dict[str, AgentShell], stops: dict[str, asyncio.Event]) -> None:
        for shell in shells.values():
            def busy(now: float, *args: object, _tick: Callable[..., bool] = shell.tick, **kw: object) -> bool:
                clock.now += 0.006
                return _tick(now, *args, **kw)

            shell.tick = busy  # type: ignore[method-assign]
        loop = asyncio.get_running_loop()

        def probe() -> None:
            turns[0] += 1
            if not all(s.ended for s in shells.values()):
                loop.call_soon(probe)

        loop.call_soon(probe)

    out = _run(tmp_path, {"f1": 0.0, "f2": 0.0, "f3": 0.0, "f4": 0.0}, clock, shared=True, setup=setup)
    assert clock.wakes > 20 and turns[0] >= clock.wakes - 1  # a probe's turn between every two passes
    for records in out.values():
        stats = records[-1]
        assert stats["k"] == "stats" and stats["missed"] > 0  # behind: slots skipped and counted
        ticks = _ticks(records)
        assert len(ticks) + stats["missed"] >= 60  # every slot but the last ones ticked or counted


def test_a_ticker_on_the_system_clock_ticks_or_counts_every_slot(tmp_path: Path) -> None:
    """Real time, at any load: every slot from the first tick to the last was ticked or counted missed."""
    sc = _scenario()

    async def main() -> None:
        bus = MemoryBus(asyncio.get_running_loop())
        cores = cores_for(sc, RUN, only={"f1", "f2"})
        ticker = Ticker()
        t0 = ticker.clock.wall() + 0.05
        with TelemetryWriter(tmp_path / "f1.telemetry") as w1, TelemetryWriter(tmp_path / "f2.telemetry") as w2:
            await asyncio.gather(*(
                run_agent(AgentShell(cores[a], run=RUN, record=w.write), bus.connect(a),
                          TickPlan(t0=t0, rate_hz=RATE, duration=0.5, phase=phase), telemetry=w, ticker=ticker)
                for a, w, phase in (("f1", w1, 0.0), ("f2", w2, 0.5))))

    asyncio.run(main())
    for agent, phase in (("f1", 0.0), ("f2", 0.5)):
        records = read_records(tmp_path / f"{agent}.telemetry")
        start = {"k": "event", "t": 0.0, "what": "start", "agent": agent, "speed": 1.0, "phase": phase}
        [(ticked, missed, first, last)] = tick_accounting([start, *records], RATE)
        assert ticked + missed == last - first + 1 and ticked > 0, (agent, ticked, missed, first, last)
        assert records[-1]["k"] == "stats"


def test_an_agent_on_a_ticker_takes_no_other_clock(tmp_path: Path) -> None:
    async def main() -> None:
        bus = MemoryBus(asyncio.get_running_loop())
        core = cores_for(_scenario(), RUN, only={"f1"})["f1"]
        with TelemetryWriter(tmp_path / "f1.telemetry") as w:
            await run_agent(AgentShell(core, run=RUN, record=w.write), bus.connect("f1"),
                            TickPlan(t0=0.0, rate_hz=RATE, duration=0.1), telemetry=w, clock=_JumpClock(0.0),
                            ticker=Ticker(_JumpClock(0.0)))

    with pytest.raises(ValueError, match="ticker's clock"):
        asyncio.run(main())


def test_on_the_ticker_an_agent_ticks_as_on_its_own_timer_late_wake_ups_included(tmp_path: Path) -> None:
    """A wake-up 5.3 periods late at t = 0.5: the slots it missed are skipped and counted, on either timer."""
    stall = dict(at=100.5, stall=5.3 / RATE)
    own = _run(tmp_path / "own", {"f2": 0.25}, _JumpClock(100.0, **stall), shared=False)
    shared = _run(tmp_path / "shared", {"f2": 0.25, "f3": 0.75}, _JumpClock(100.0, **stall), shared=True)
    assert _ticks(own["f2"]) == _ticks(shared["f2"])
    assert own["f2"][-1]["missed"] == shared["f2"][-1]["missed"] == 5
    # f3's slot at 32.75 periods was due half a period after f2's stalled one: 4.8 periods late
    assert shared["f3"][-1]["missed"] == 4
    lates = [late for _, late in _ticks(shared["f2"]) if late]
    assert len(lates) == 1 and lates[0] == pytest.approx(5.3 / RATE, abs=1e-9)


class _Odd(BaseException):
    """Not an ``Exception``: it still ends only the agent that raised it."""


def test_an_agent_stopped_or_failing_ends_alone(tmp_path: Path) -> None:
    clock = _JumpClock(100.0)

    def setup(shells: dict[str, AgentShell], stops: dict[str, asyncio.Event]) -> None:
        tick_f1, tick_f2, tick_f4 = shells["f1"].tick, shells["f2"].tick, shells["f4"].tick

        def odd(now: float, *args: object, **kw: object) -> bool:
            if now >= 0.75:
                raise _Odd("f4's odd end")
            return tick_f4(now, *args, **kw)

        def failing(now: float, *args: object, **kw: object) -> bool:
            if now >= 0.25:
                raise RuntimeError("f1's bug")
            return tick_f1(now, *args, **kw)

        def stopping(now: float, *args: object, **kw: object) -> bool:
            if now >= 0.5:
                stops["f2"].set()  # as a signal would, between two of its ticks
            return tick_f2(now, *args, **kw)

        shells["f1"].tick, shells["f2"].tick, shells["f4"].tick = failing, stopping, odd  # type: ignore[method-assign]

    out = _run(tmp_path, {"f1": 0.0, "f2": 0.0, "f3": 0.0, "f4": 0.0}, clock, shared=True, setup=setup)
    assert isinstance(out["f1"], RuntimeError) and "f1's bug" in str(out["f1"])
    assert isinstance(out["f4"], _Odd)
    assert max(t for t, _ in _ticks(read_records(tmp_path / "f1.telemetry"))) < 0.25
    assert max(t for t, _ in _ticks(out["f2"])) == 0.5  # the tick that set its stop was its last
    assert _ticks(out["f3"]) == [(k / RATE, 0.0) for k in range(65)]  # the others tick on to the end


def test_a_host_shares_its_phases_beyond_slots_agents(tmp_path: Path) -> None:
    agents = [AgentOptions(run="r", agent_id=f"f{j}", out=tmp_path) for j in range(2 * SLOTS + 3)]
    phases = [o.phase for o in spread_ticks(agents)]
    assert sorted(set(phases)) == [j / SLOTS for j in range(SLOTS)]
    assert phases[:SLOTS] == phases[SLOTS:2 * SLOTS]  # agent j and j + SLOTS share a slot
    assert [o.phase for o in spread_ticks(agents[:5], slots=2)] == [0.0, 0.5, 0.0, 0.5, 0.0]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="tick slots must be an integer"):
            spread_ticks(agents, slots=bad)  # type: ignore[arg-type]
