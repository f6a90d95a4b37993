"""The real-time clock of an agent: an asyncio loop driving its :class:`~lftrack.agents.runtime.shell.AgentShell`.

Simulated time is ``t = speed * (wall - t0) + offset``. Ticks are scheduled on an absolute grid
``t0 + (k + phase) / (rate * speed)`` (plus seeded jitter), so they do not drift; a tick that wakes more than one
period late skips the slots it missed and counts them. The core integrates over the time that really
elapsed. The clock is injected, so tests can drive it.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lftrack.agents.runtime.shell import AgentShell, ShellStatistics
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.transport.base import Transport

__all__ = ["Clock", "SystemClock", "TickPlan", "run_agent"]


class Clock(Protocol):
    def wall(self) -> float: ...  # seconds, comparable between processes (the launcher hands out t0 on it)

    async def sleep_until(self, wall: float) -> None: ...


class SystemClock:
    """``time.time()`` (shared by every process and container of one host) and asyncio sleeps."""

    def wall(self) -> float:
        return time.time()

    async def sleep_until(self, wall: float) -> None:
        delay = wall - time.time()
        if delay > 0:
            await asyncio.sleep(delay)


@dataclass(frozen=True)
class TickPlan:
    """When an agent ticks: ``rate_hz`` in simulated time, ``speed`` simulated s per wall s."""

    t0: float  # wall time of simulated t = 0
    rate_hz: float
    duration: float  # simulated seconds
    speed: float = 1.0
    jitter: float = 0.0  # fraction of a period, uniform in [-jitter/2, +jitter/2]
    offset: float = 0.0  # this agent's clock offset, simulated s
    seed: int = 0
    phase: float = 0.0  # the grid's shift, a fraction of a period in [0, 1): agents sharing a loop spread their ticks

    def __post_init__(self) -> None:
        if not 0.0 <= self.phase < 1.0:
            raise ValueError(f"tick phase must be in [0, 1) of a period, got {self.phase!r}")

    @property
    def period_wall(self) -> float:
        return 1.0 / (self.rate_hz * self.speed)

    def sim_time(self, wall: float) -> float:
        return self.speed * (wall - self.t0) + self.offset


async def run_agent(shell: AgentShell, transport: Transport, plan: TickPlan, *, telemetry: TelemetryWriter,
                    clock: Clock | None = None, stop: asyncio.Event | None = None) -> ShellStatistics:
    """Tick ``shell`` on ``plan`` until ``plan.duration``, ``stop`` or divergence, publishing over ``transport``.

    ``shell`` writes its records to ``telemetry`` (``AgentShell(..., record=telemetry.write,
    reject_log=RejectLog(agent, time.monotonic))``); the final ``stats`` record goes there too.
    """
    clock = clock or SystemClock()
    stop = stop or asyncio.Event()
    transport.subscribe(shell.inbox_key, lambda key, payload: shell.on_data(key, payload,
                                                                            plan.sim_time(clock.wall())))
    rng = np.random.default_rng(plan.seed)
    period = plan.period_wall
    k = max(0, math.ceil((clock.wall() - plan.t0) / period - plan.phase))  # a (re)start joins at the current slot
    try:
        while not stop.is_set():
            target = plan.t0 + (k + plan.phase) * period
            if plan.jitter:
                target += rng.uniform(-0.5, 0.5) * plan.jitter * period
            await clock.sleep_until(target)
            if stop.is_set():
                break
            wall = clock.wall()
            late = wall - target
            t = plan.sim_time(wall)
            if t > plan.duration + 0.5 / plan.rate_hz:
                break
            if not shell.tick(t, transport.publish, late=late):
                break  # diverged: the shell wrote the event
            skipped = max(0, int(late // period)) if late > period else 0
            shell.missed(skipped)
            k += 1 + skipped
    finally:
        shell.ended = True  # messages still arriving (a lingering agent stays subscribed) are not this run's input
        telemetry.write(shell.stats_record())  # stamped with the last tick, as in virtual time
        telemetry.flush()
    return shell.statistics()
