"""One agent in virtual time: the real-time shell of :mod:`~lftrack.agents.runtime.loop`, on a discrete-event scheduler.

It does what the asyncio shell does, in the same order and with the same records: tick on the absolute grid
``k / rate`` (plus seeded jitter, uniform in ``[-jitter/2, +jitter/2]`` of a period), stamp with its own clock
(true simulated time + its offset), encode every message, decode and check every message it receives, count
``sent``/``received``/``rejected``, write ``tick``/``event``/``stats`` records. On top, the faults the real
shell cannot have by itself: crash (stop ticking, close the transport, so peers see the liveliness token go),
restart (fresh: :meth:`FollowerCore.reset`; resumed: the state kept) and divergence (a non-finite state stops
the agent with an event instead of ending the run).
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Callable
from functools import partial
from itertools import count
from typing import Any

import numpy as np

from lftrack.agents.runtime.agent import FollowerCore, LeaderCore
from lftrack.agents.runtime.telemetry import tick_record
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.faults import Crash, FaultInjector, FaultModel, FaultyTransport
from lftrack.transport.memory import MemoryBus
from lftrack.transport.wire import check_envelope, decode, encode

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
    """One agent (its core, transport, counters and records) driven by a :class:`VirtualScheduler`."""

    def __init__(self, core: FollowerCore | LeaderCore, *, run: str, rate: float, jitter: float, duration: float,
                 offset: float, rng: np.random.Generator, sched: VirtualScheduler, bus: MemoryBus,
                 model: FaultModel, injector: FaultInjector,
                 report: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.id, self.core, self.run, self.rate = core.id, core, run, rate
        self.jitter, self.duration, self.offset, self.rng = jitter, duration, offset, rng
        self.sched, self.bus, self.model, self.injector = sched, bus, model, injector
        self.report = report or (lambda event: None)  # run-wide fault events (crash, restart)
        self.follower = isinstance(core, FollowerCore)
        self.senders = core.senders if isinstance(core, FollowerCore) else frozenset()
        self.records: list[dict[str, Any]] = []
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.ticks, self.k, self.up = 0, 0, False
        self._epoch = 0  # bumped on every stop, so a tick scheduled before a crash never fires after it
        self.transport: FaultyTransport | None = None
        self._lost: set[str] = set()
        self._down_since = 0.0
        targets = core.neighbours if isinstance(core, FollowerCore) else core.followers
        self._keys = {dst: keys.data_key(run, self.id, dst) for dst in targets}
        self.last_t = 0.0  # local time of the last tick

    def local(self) -> float:
        """This agent's clock: true simulated time plus its offset."""
        return self.sched.now() + self.offset

    def event(self, what: str, **extra: Any) -> None:
        self.records.append({"k": "event", "t": self.local(), "what": what, "agent": self.id, **extra})

    # -- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        self.event("start", duration=self.duration, speed=None, virtual=True, offset=self.offset)
        self._connect()
        self._schedule(0)

    def _connect(self) -> None:
        self.transport = FaultyTransport(self.bus.connect(self.id), self.model, self.sched, self.sched.now, 0,
                                         injector=self.injector)
        self.transport.subscribe(keys.inbox_key(self.run, self.id), self._on_data)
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
        core, local = self.core, self.local()
        state = {k: v.copy() for k, v in core.state.items()}
        if "v" in state:
            state["x"] = state["x"] + (self.sched.now() - self._down_since) * state["v"]
        if isinstance(core, FollowerCore):
            core.reset(state["x"], state.get("v"), local)  # restarts the integration clock, empties the mailbox
            if crash.resume:
                core.state = state
        else:  # the leader has no observers: resuming is all it can do
            core.state = state
            core._last_tick, core._rate = local, None  # no public restart on LeaderCore (yet)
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
        core = self.core
        try:
            messages = core.tick(t)
        except ValueError as exc:  # a non-finite estimate cannot be put on the wire: the run diverged here
            self.event("diverged", detail=str(exc))
            self._stop()
            return
        publish, key, sent = self.transport.publish, self._keys, self.sent  # type: ignore[union-attr]
        for msg in messages:
            publish(key[msg.dst], encode(msg))
            sent[msg.dst] += 1
        self.ticks += 1
        self.last_t = t
        self.records.append(tick_record(t, core.telemetry(), ages=core.ages(t) if self.follower else None))
        self._schedule(self.k + 1)

    def _on_data(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
            check_envelope(msg, key=key, run=self.run, me=self.id, neighbours=self.senders)
            kept = self.follower and self.core.on_message(msg, self.sched._now + self.offset)  # type: ignore[union-attr]
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return
        if kept:
            self.received[msg.src] += 1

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
        """The final ``stats`` record (the fields of ``AgentCounters``, plus faults)."""
        mine = f"{self.id}->"
        faults = {link[len(mine):]: dict(n) for link, n in self.injector.link_statistics().items()
                  if link.startswith(mine)}
        return {"k": "stats", "t": self.last_t, "sent": dict(self.sent), "received": dict(self.received),
                "rejected": dict(self.rejected), "missed": 0, "ticks": self.ticks,
                "stale": getattr(self.core, "stale", 0), "overwritten": getattr(self.core, "overwritten", 0),
                "expired": getattr(self.core, "expired", 0),
                "faults": faults}
