"""The virtual-time clock of an agent: its :class:`~lftrack.agents.runtime.shell.AgentShell` on a discrete-event
scheduler.

The same shell as in real time (inbox, counters, ticks, records, divergence); this clock only decides when:
ticks on the absolute grid ``k / rate`` (plus seeded jitter, uniform in ``[-jitter/2, +jitter/2]`` of a
period), stamped with the agent's own clock (true simulated time + its offset). On top, the faults a real agent
cannot do to itself: crash (stop ticking, close the transport, so peers see the liveliness token go) and
restart (:meth:`AgentCore.restart`, fresh or resumed).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from functools import partial
from itertools import count
from typing import Any

import numpy as np

from lftrack.agents.runtime.agent import AgentCore
from lftrack.agents.runtime.guard import MessageGuard
from lftrack.agents.runtime.shell import AgentShell
from lftrack.transport import keys
from lftrack.transport.faults import Crash, FaultInjector, FaultModel, FaultyTransport
from lftrack.transport.memory import MemoryBus

__all__ = ["VirtualAgent", "VirtualScheduler"]


class VirtualScheduler:
    """A discrete-event scheduler in simulated seconds; satisfies :class:`lftrack.transport.base.Scheduler`.

    Callbacks run in ``(time, order of scheduling)`` order, so ``call_soon`` from a callback at ``t`` runs
    after everything already due at ``t`` (as on an asyncio loop, where due timers run before the
    callbacks they schedule).
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._heap: list[tuple[float, int, Callable[[], object]]] = []
        self._order = count()

    def now(self) -> float:
        return self._now

    def call_at(self, when: float, callback: Callable[[], object], /) -> None:
        heapq.heappush(self._heap, (max(when, self._now), next(self._order), callback))

    def call_soon(self, callback: Callable[[], object], /) -> None:
        heapq.heappush(self._heap, (self._now, next(self._order), callback))

    def call_later(self, delay: float, callback: Callable[[], object], /) -> None:
        heapq.heappush(self._heap, (self._now + max(delay, 0.0), next(self._order), callback))

    @property
    def pending(self) -> int:
        return len(self._heap)

    def run_until(self, t: float) -> int:
        """Run every callback due at or before ``t``; then the time is ``t``. Returns how many ran."""
        heap, pop, ran = self._heap, heapq.heappop, 0
        while heap and heap[0][0] <= t:
            when, _, callback = pop(heap)
            self._now = when
            callback()
            ran += 1
        self._now = max(self._now, t)
        return ran


class VirtualAgent:
    """One agent (its shell, transport and records) driven by a :class:`VirtualScheduler`."""

    def __init__(self, core: AgentCore, *, run: str, rate: float, jitter: float, duration: float,
                 offset: float, rng: np.random.Generator, sched: VirtualScheduler, bus: MemoryBus,
                 model: FaultModel, injector: FaultInjector,
                 report: Callable[[dict[str, Any]], None] | None = None, guard: MessageGuard | None = None,
                 record_inputs: bool = False) -> None:
        self.id, self.core, self.run, self.rate = core.id, core, run, rate
        self.jitter, self.duration, self.offset, self.rng = jitter, duration, offset, rng
        self.sched, self.bus, self.model, self.injector = sched, bus, model, injector
        self.report = report or (lambda event: None)  # run-wide fault events (crash, restart)
        self.records: list[dict[str, Any]] = []
        self.shell = AgentShell(core, run=run, record=self.records.append, guard=guard, record_inputs=record_inputs)
        self.k, self.up = 0, False
        self._epoch = 0  # bumped on every stop, so a tick scheduled before a crash never fires after it
        self.transport: FaultyTransport | None = None
        self._lost: set[str] = set()
        self._down_since = 0.0

    def local(self) -> float:
        """This agent's clock: true simulated time plus its offset."""
        return self.sched.now() + self.offset

    def event(self, what: str, **extra: Any) -> None:
        self.shell.event(self.local(), what, **extra)

    # -- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        self.event("start", duration=self.duration, speed=None, virtual=True, offset=self.offset, run=self.run)
        self._connect()
        self._schedule(0)

    def _connect(self) -> None:
        self.transport = FaultyTransport(self.bus.connect(self.id), self.model, self.sched, self.sched.now, 0,
                                         injector=self.injector)
        self.transport.subscribe(self.shell.inbox_key, self._on_data)
        self.transport.watch_tokens(keys.alive_pattern(self.run), self._on_token)
        self.transport.declare_token(keys.alive_key(self.run, self.id))
        self.up = True

    def _stop(self) -> None:
        self.up = False
        self._epoch += 1
        self._down_since = self.sched.now()
        if self.transport is not None:
            self.transport.close()

    def crash(self, crash: Crash) -> None:
        if not self.up:
            return
        self.event("crash", restart=crash.restart, resume=crash.resume)
        self.report({"t": self.sched.now(), "agent": self.id, "kind": "crash"})
        self._stop()
        if crash.restart is not None:
            self.sched.call_at(crash.restart, partial(self.restart, crash))

    def restart(self, crash: Crash) -> None:
        """Back up: the plant held still while down (``u = 0``); observers resumed or fresh."""
        if self.shell.diverged:
            return
        self.shell.restart(self.local(), resume=crash.resume, down_for=self.sched.now() - self._down_since)
        self._lost.clear()
        self._connect()
        self.event("restart", resume=crash.resume)
        self.report({"t": self.sched.now(), "agent": self.id, "kind": "restart", "resume": crash.resume})
        self._schedule(max(self.k, math.ceil(self.sched.now() * self.rate - 1e-9)))

    # -- ticks and messages -------------------------------------------------------------------------

    def _schedule(self, k: int) -> None:
        self.k = k
        shift = (self.rng.uniform(-0.5, 0.5) * self.jitter) if self.jitter else 0.0
        self.sched.call_at((k + shift) / self.rate, partial(self._tick, self._epoch))

    def _tick(self, epoch: int) -> None:
        if epoch != self._epoch:
            return
        t = self.sched._now + self.offset  # this agent's clock (see local())
        if t > self.duration + 0.5 / self.rate:
            return
        if not self.shell.tick(t, self.transport.publish):  # type: ignore[union-attr]
            self._stop()  # diverged: the shell wrote the event
            return
        self._schedule(self.k + 1)

    def _on_data(self, key: str, payload: bytes) -> None:
        self.shell.on_data(key, payload, self.sched._now + self.offset)

    def _on_token(self, key: str, alive: bool) -> None:
        _, agent = keys.parse_alive_key(key)
        if agent == self.id:
            return
        if not alive:
            self._lost.add(agent)
            self.event("peer_lost", peer=agent)
        elif agent in self._lost:
            self._lost.discard(agent)
            self.event("peer_back", peer=agent)

    def stats(self) -> dict[str, Any]:
        """The final ``stats`` record (:class:`~lftrack.agents.runtime.shell.ShellStatistics`, plus faults)."""
        mine = f"{self.id}->"
        faults = {link[len(mine):]: dict(n) for link, n in self.injector.link_statistics().items()
                  if link.startswith(mine)}
        return self.shell.stats_record(faults=faults)
