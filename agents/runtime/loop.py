"""The real-time clock of an agent: an asyncio loop driving its :class:`~lftrack.agents.runtime.shell.AgentShell`.

Simulated time is ``t = speed * (wall - t0) + offset``. Ticks are scheduled on an absolute grid
``t0 + (k + phase) / (rate * speed)`` (plus seeded jitter), so they do not drift; a tick that wakes more than one
period late skips the slots it missed and counts them. The core integrates over the time that really
elapsed. The clock is injected, so tests can drive it.

An agent alone sleeps until each of its slots. The agents of a host share one :class:`Ticker`: one timer for all of
them, firing at the earliest slot due and ticking every agent whose slot had come by then, one after the other
(agents sharing a phase, without jitter, tick in one wake-up of the loop instead of one each); what falls due
meanwhile waits one turn of the loop, so that receptions, signals and timers are served between two passes even when
the host is behind. Either way the slots, the late rule and the records are those of :class:`TickGrid`. A stop
ends an agent on its own timer at its next slot, on a ticker at once.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lftrack.agents.runtime.shell import AgentShell, ShellStatistics
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.transport.base import Transport

__all__ = ["Clock", "SystemClock", "TickGrid", "TickPlan", "Ticker", "TimerClock", "run_agent"]


class Clock(Protocol):
    def wall(self) -> float: ...  # seconds, comparable between processes (the launcher hands out t0 on it)

    async def sleep_until(self, wall: float) -> None: ...


class TimerClock(Clock, Protocol):
    """A :class:`Clock` with timers: what a :class:`Ticker` runs on."""

    def call_at(self, wall: float, callback: Callable[[], None]) -> asyncio.Handle:
        """Call ``callback`` on the running loop once ``wall`` has come."""
        ...


class SystemClock:
    """``time.time()`` (shared by every process and container of one host) and asyncio sleeps."""

    def wall(self) -> float:
        return time.time()

    async def sleep_until(self, wall: float) -> None:
        delay = wall - time.time()
        if delay > 0:
            await asyncio.sleep(delay)

    def call_at(self, wall: float, callback: Callable[[], None]) -> asyncio.Handle:
        return asyncio.get_running_loop().call_later(max(0.0, wall - time.time()), callback)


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


class TickGrid:
    """One agent's slots on ``plan`` from wall time ``wall`` on (a restart joins at the current slot) and what a
    wake-up at a slot does: :meth:`tick`."""

    def __init__(self, plan: TickPlan, wall: float) -> None:
        self.plan, self.period = plan, plan.period_wall
        self._rng = np.random.default_rng(plan.seed)
        self._k = max(0, math.ceil((wall - plan.t0) / self.period - plan.phase))
        self.target = self._target()  # wall time of the next slot (jittered)

    def _target(self) -> float:
        plan = self.plan
        target = plan.t0 + (self._k + plan.phase) * self.period
        if plan.jitter:
            target += self._rng.uniform(-0.5, 0.5) * plan.jitter * self.period
        return target

    def tick(self, shell: AgentShell, publish: Callable[[str, bytes], None], wall: float) -> bool:
        """Woken at ``wall`` for the slot :attr:`target`: tick ``shell`` (or end), skip and count the slots a late
        wake-up missed, move to the next slot. False once the agent is done (the run's end, divergence)."""
        plan, period = self.plan, self.period
        late = wall - self.target
        t = plan.sim_time(wall)
        if t > plan.duration + 0.5 / plan.rate_hz:
            return False
        if not shell.tick(t, publish, late=late):
            return False  # diverged: the shell wrote the event
        skipped = max(0, int(late // period)) if late > period else 0
        shell.missed(skipped)
        self._k += 1 + skipped
        self.target = self._target()
        return True


class _Ticking:
    """One agent on a :class:`Ticker`: its grid, what a tick does, its stop and its end."""

    __slots__ = ("done", "grid", "step", "stop")

    def __init__(self, grid: TickGrid, step: Callable[[float], bool], stop: asyncio.Event,
                 done: asyncio.Future[None]) -> None:
        self.grid, self.step, self.stop, self.done = grid, step, stop, done


class Ticker:
    """One timer for the agents of a loop (a host's): at the earliest slot due, tick every agent whose slot had come
    by then, in slot order, each at its own wall time (so each one's ``late`` is its own)."""

    def __init__(self, clock: TimerClock | None = None) -> None:
        self.clock = clock or SystemClock()
        self._due: list[tuple[float, int, _Ticking]] = []  # heap of (slot, order of arrival, agent)
        self._order = itertools.count()
        self._timer: asyncio.Handle | None = None
        self._timer_at = math.inf

    async def run(self, grid: TickGrid, step: Callable[[float], bool], stop: asyncio.Event) -> None:
        """Tick ``step(wall)`` on ``grid``'s slots until it returns False or ``stop`` is set; an exception it raises
        ends this agent (and is raised here), not the others."""
        agent = _Ticking(grid, step, stop, asyncio.get_running_loop().create_future())
        self._add(agent)
        stopped = asyncio.ensure_future(stop.wait())
        error: BaseException | None = None
        try:
            await asyncio.wait({agent.done, stopped}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()
            if not agent.done.done():
                agent.done.cancel()  # stopped: the timer drops it when its slot comes
            elif not agent.done.cancelled():
                error = agent.done.exception()  # retrieved even if this run() is being cancelled
        if error is not None:
            raise error

    def _add(self, agent: _Ticking) -> None:
        heapq.heappush(self._due, (agent.grid.target, next(self._order), agent))
        self._arm()

    def _arm(self) -> None:
        if self._due and self._due[0][0] < self._timer_at:
            if self._timer is not None:
                self._timer.cancel()
            at = self._due[0][0]
            self._timer = self.clock.call_at(at, self._fire)
            self._timer_at = at

    def _fire(self) -> None:
        self._timer, self._timer_at = None, math.inf
        due, wall = self._due, self.clock.wall
        now = wall()  # the slots due now; what falls due during this pass waits one turn of the loop
        try:
            while due and due[0][0] <= now:
                agent = heapq.heappop(due)[2]
                if agent.done.done():
                    continue  # its run() saw the stop
                if agent.stop.is_set():  # set since its last tick: no more ticks, as on its own timer
                    agent.done.set_result(None)
                    continue
                try:
                    going = agent.step(wall())
                except (KeyboardInterrupt, SystemExit):
                    raise
                except asyncio.CancelledError:
                    agent.done.cancel()
                    continue
                except BaseException as exc:  # this agent's error, raised by its run(); the others tick on
                    agent.done.set_exception(exc)
                    continue
                if going:
                    heapq.heappush(due, (agent.grid.target, next(self._order), agent))
                else:
                    agent.done.set_result(None)
        finally:
            self._arm()


async def run_agent(shell: AgentShell, transport: Transport, plan: TickPlan, *, telemetry: TelemetryWriter,
                    clock: Clock | None = None, stop: asyncio.Event | None = None,
                    ticker: Ticker | None = None) -> ShellStatistics:
    """Tick ``shell`` on ``plan`` until ``plan.duration``, ``stop`` or divergence, publishing over ``transport``;
    on its own timer, or on ``ticker``'s (shared with the other agents of a host; its clock is then the clock: a
    different ``clock`` is refused).

    ``shell`` writes its records to ``telemetry`` (``AgentShell(..., record=telemetry.write,
    reject_log=RejectLog(agent, time.monotonic))``); the final ``stats`` record goes there too.
    """
    if ticker is not None and clock is not None and clock is not ticker.clock:
        raise ValueError("run_agent: an agent on a ticker runs on the ticker's clock; pass no other clock")
    clock = ticker.clock if ticker is not None else clock or SystemClock()
    stop = stop or asyncio.Event()
    transport.subscribe(shell.inbox_key, lambda key, payload: shell.on_data(key, payload,
                                                                            plan.sim_time(clock.wall())))
    grid = TickGrid(plan, clock.wall())
    publish = transport.publish
    try:
        if ticker is not None:
            await ticker.run(grid, lambda wall: grid.tick(shell, publish, wall), stop)
        else:
            while not stop.is_set():
                await clock.sleep_until(grid.target)
                if stop.is_set() or not grid.tick(shell, publish, clock.wall()):
                    break
    finally:
        shell.ended = True  # messages still arriving (a lingering agent stays subscribed) are not this run's input
        telemetry.write(shell.stats_record())  # stamped with the last tick, as in virtual time
        telemetry.flush()
    return shell.statistics()
