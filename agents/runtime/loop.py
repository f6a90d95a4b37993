"""The asyncio shell around one agent core: inbox, tick schedule, publish, telemetry.

Simulated time is ``t = speed * (wall - t0) + offset``. Ticks are scheduled on an absolute grid
``t0 + k / (rate * speed)`` (plus seeded jitter), so they do not drift; a tick that wakes more than one
period late skips the slots it missed and counts them. The core integrates over the time that really
elapsed. The clock is injected, so tests can drive it.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from lftrack.agents.runtime.agent import FollowerCore, LeaderCore
from lftrack.agents.runtime.telemetry import TelemetryWriter, tick_record
from lftrack.transport import keys
from lftrack.transport.base import Transport
from lftrack.transport.errors import WireError
from lftrack.transport.wire import check_envelope, decode, encode

__all__ = ["AgentCounters", "Clock", "SystemClock", "TickPlan", "run_agent"]

_log = logging.getLogger("lftrack.agent")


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

    @property
    def period_wall(self) -> float:
        return 1.0 / (self.rate_hz * self.speed)

    def sim_time(self, wall: float) -> float:
        return self.speed * (wall - self.t0) + self.offset


@dataclass
class AgentCounters:
    sent: Counter[str] = field(default_factory=Counter)  # messages published, per destination
    received: Counter[str] = field(default_factory=Counter)  # messages accepted into the mailbox, per sender
    rejected: Counter[str] = field(default_factory=Counter)  # messages refused, per reason
    missed: int = 0  # tick slots skipped because the agent woke up more than a period late
    ticks: int = 0

    def as_record(self, t: float, core: FollowerCore | LeaderCore) -> dict[str, Any]:
        return {"k": "stats", "t": t, "sent": dict(self.sent), "received": dict(self.received),
                "rejected": dict(self.rejected), "missed": self.missed, "ticks": self.ticks,
                "stale": getattr(core, "stale", 0), "overwritten": getattr(core, "overwritten", 0),
                "expired": getattr(core, "expired", 0)}


class _RejectLog:
    """Log a rejection reason at most once per ``interval`` wall seconds (with the count since)."""

    def __init__(self, agent: str, interval: float = 5.0) -> None:
        self.agent, self.interval = agent, interval
        self._last: dict[str, float] = {}
        self._since: Counter[str] = Counter()

    def __call__(self, exc: WireError, key: str) -> None:
        now = time.monotonic()
        self._since[exc.reason] += 1
        if now - self._last.get(exc.reason, -math.inf) >= self.interval:
            _log.warning("%s: rejected %d message(s) (%s) on %s: %s", self.agent, self._since[exc.reason],
                         exc.reason, key, exc.detail)
            self._last[exc.reason] = now
            self._since[exc.reason] = 0


def _inbox_handler(core: FollowerCore | LeaderCore, run: str, now: Callable[[], float],
                   counters: AgentCounters) -> Callable[[str, bytes], None]:
    senders = getattr(core, "senders", frozenset())
    log = _RejectLog(core.id)

    def handle(key: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
            check_envelope(msg, key=key, run=run, me=core.id, neighbours=senders)
            kept = isinstance(core, FollowerCore) and core.on_message(msg, now())
        except WireError as exc:
            counters.rejected[exc.reason] += 1
            log(exc, key)
            return
        if kept:
            counters.received[msg.src] += 1

    return handle


async def run_agent(core: FollowerCore | LeaderCore, transport: Transport, plan: TickPlan, *, run: str,
                    telemetry: TelemetryWriter, clock: Clock | None = None,
                    stop: asyncio.Event | None = None) -> AgentCounters:
    """Tick ``core`` on ``plan`` until ``plan.duration`` (or ``stop``), publishing over ``transport``."""
    clock = clock or SystemClock()
    stop = stop or asyncio.Event()
    counters = AgentCounters()
    transport.subscribe(keys.inbox_key(run, core.id),
                        _inbox_handler(core, run, lambda: plan.sim_time(clock.wall()), counters))
    rng = np.random.default_rng(plan.seed)
    period = plan.period_wall
    t = 0.0
    k = max(0, math.ceil((clock.wall() - plan.t0) / period))  # a (re)start joins at the current slot
    try:
        while not stop.is_set():
            target = plan.t0 + k * period + (rng.uniform(-0.5, 0.5) * plan.jitter * period if plan.jitter else 0.0)
            await clock.sleep_until(target)
            if stop.is_set():
                break
            wall = clock.wall()
            late = wall - target
            t = plan.sim_time(wall)
            if t > plan.duration + 0.5 / plan.rate_hz:
                break
            for msg in core.tick(t):
                transport.publish(keys.data_key(run, msg.src, msg.dst), encode(msg))
                counters.sent[msg.dst] += 1
            counters.ticks += 1
            ages = core.ages(t) if isinstance(core, FollowerCore) else None
            telemetry.write(tick_record(t, core.telemetry(), late=late, ages=ages))
            skipped = max(0, int(late // period)) if late > period else 0
            counters.missed += skipped
            k += 1 + skipped
    finally:
        telemetry.write(counters.as_record(t, core))
        telemetry.flush()
    return counters
