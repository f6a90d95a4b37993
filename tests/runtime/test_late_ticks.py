"""A tick that comes late is integrated in bounded sub-steps, counted, and does not throw the agent off.

The paper's first- and second-order scenarios at 100 Hz, every agent ticking in lockstep (messages delivered
between ticks); one follower pauses from 10 s to 15 s. One 5 s Euler step moved f3 (first order) from 0.10 to
-1.51 and (second order) from 12.95 to 15.66; split into 500 sub-steps with its last tick's inputs held (what
it would have done on time, hearing nothing new) it ends at -0.52 and 13.60, while the leader moved 3.18 and
7.93.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime._steps import LATE_AFTER, substeps
from lftrack.agents.runtime.agent import FollowerCore, LeaderCore, cores_for
from lftrack.agents.runtime.loop import TickPlan, run_agent
from lftrack.agents.runtime.shell import AgentShell
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.transport.memory import MemoryBus
from lftrack.transport.wire import decode

RUN = "late"
RATE = 100.0
PAUSE = (10.0, 15.0)  # the paused agent's last tick before, and its first after


def _lockstep(name: str, who: str, until: float, *, period: bool = True) -> tuple[dict, FollowerCore | LeaderCore]:
    """Every agent ticks at k / RATE except ``who`` inside the pause; x of ``who`` and x0 at every tick."""
    sc = scenarios.load(name)
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=RATE))
    cores = cores_for(sc, RUN)
    if not period:
        cores[who].period = None  # the old behaviour: one step over whatever elapsed
    seen: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for k in range(round(until * RATE) + 1):
        t = k / RATE
        paused = PAUSE[0] < t < PAUSE[1]
        out = [m for agent, core in cores.items() if not (paused and agent == who) for m in core.tick(t)]
        if not paused:
            seen[t] = (cores[who].state["x"].copy(), cores["leader"].state["x"].copy())
        for m in out:
            cores[m.dst].on_message(m, t)
    return seen, cores[who]


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
@pytest.mark.parametrize("who", ["f1", "f3"])
def test_a_late_tick_is_split_counted_and_moves_no_more_than_the_leader(name: str, who: str) -> None:
    seen, core = _lockstep(name, who, PAUSE[1] + 1.0)
    assert core.statistics().late_steps == 500  # 5 s in sub-steps of one 10 ms period
    (x_before, x0_before), (x_after, x0_after) = seen[PAUSE[0]], seen[PAUSE[1]]
    assert np.abs(x_after - x_before).max() <= np.abs(x0_after - x0_before).max()
    _, one_step = _lockstep(name, who, PAUSE[1], period=False)
    assert one_step.statistics().late_steps == 0
    assert not np.allclose(one_step.state["x"], x_after)  # the split is what changed it


def test_the_leader_splits_its_late_ticks_on_its_own_input_profile() -> None:
    seen, leader = _lockstep("paper-first-order", "leader", PAUSE[1])
    assert leader.statistics().late_steps == 500
    sc = scenarios.load("paper-first-order")
    exact = sc.leader.x0 + (1 - np.cos(0.2 * np.pi * PAUSE[1])) / (0.2 * np.pi)  # x0 = integral of sin(0.2 pi t)
    assert abs(seen[PAUSE[1]][1][0] - exact[0]) < 0.02  # Euler at 10 ms the whole way, as if on time


def test_on_time_ticks_are_one_step_late_ones_are_bounded() -> None:
    period = 0.01
    for elapsed in (0.0, 0.005, 0.01, 0.019, LATE_AFTER * period):
        assert substeps(elapsed, period) == (1, elapsed)  # jitter < 1 period never splits
    for elapsed in (0.0201, 0.5, 5.0, 123.456):
        n, h = substeps(elapsed, period)
        assert n > 1 and h <= period * (1 + 1e-12) and n * h == pytest.approx(elapsed)
    assert substeps(5.0, None) == (1, 5.0)


def test_the_stats_record_carries_the_late_steps() -> None:
    sc = scenarios.load("paper-first-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=RATE))
    records: list[dict] = []
    shell = AgentShell(cores_for(sc, RUN)["f2"], run=RUN, record=records.append)
    sent: list[bytes] = []
    for t in (0.0, 0.01, 5.01):
        shell.tick(t, lambda key, payload: sent.append(payload))
    assert shell.statistics().late_steps == 500
    assert shell.stats_record()["late_steps"] == 500
    assert all(np.isfinite(decode(p).fields["u0_hat"]).all() for p in sent)


class _StallingClock:
    """Wall time that jumps ``stall`` s forward once, at ``at`` (a process paused, a laptop lid closed)."""

    def __init__(self, at: float, stall: float) -> None:
        self.now, self.at, self.stall = 0.0, at, stall

    def wall(self) -> float:
        return self.now

    async def sleep_until(self, wall: float) -> None:
        if self.now < self.at <= wall:
            wall += self.stall
        self.now = max(self.now, wall)
        await asyncio.sleep(0)


def test_the_real_time_loop_gets_the_split_through_the_shell(tmp_path: Path) -> None:
    rate = 128.0  # 1 / 128 is exact in binary: the slot arithmetic has no rounding
    sc = scenarios.load("paper-first-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=rate))

    async def main() -> dict:
        transport = MemoryBus(asyncio.get_running_loop()).connect("f2")
        with TelemetryWriter(tmp_path / "f2.telemetry") as telemetry:
            shell = AgentShell(cores_for(sc, RUN)["f2"], run=RUN, record=telemetry.write)
            await run_agent(shell, transport, TickPlan(t0=0.0, rate_hz=rate, duration=8.0), telemetry=telemetry,
                            clock=_StallingClock(at=1.0, stall=5.0))
        return read_records(tmp_path / "f2.telemetry")[-1]

    stats = asyncio.run(main())
    assert stats["k"] == "stats" and stats["missed"] == 640  # the loop skips the 5 s of slots it slept through ...
    assert stats["late_steps"] == 641  # ... and the core integrates them (and the tick's own) in 1-period sub-steps
