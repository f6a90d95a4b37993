"""MemoryBus specifics: any Scheduler works, delivery is deterministic, close drops pending work."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import pytest

from lftrack.transport.base import Scheduler
from lftrack.transport.keys import alive_key, alive_pattern, data_key, inbox_key
from lftrack.transport.memory import MemoryBus


class StepScheduler:
    """A minimal virtual-time scheduler: callbacks run only when the test says so."""

    def __init__(self) -> None:
        self.now = 0.0
        self.ready: deque[Callable[[], object]] = deque()

    def call_soon(self, callback: Callable[[], object], /) -> object:
        self.ready.append(callback)
        return None

    def call_later(self, delay: float, callback: Callable[[], object], /) -> object:
        raise NotImplementedError  # the bus never needs it

    def run(self) -> int:
        count = 0
        while self.ready:
            self.ready.popleft()()
            count += 1
        return count


def test_step_scheduler_is_a_scheduler() -> None:
    scheduler: Scheduler = StepScheduler()
    assert callable(scheduler.call_soon)


def test_delivery_waits_for_the_scheduler_and_is_ordered() -> None:
    scheduler = StepScheduler()
    bus = MemoryBus(scheduler)
    a, b = bus.connect("a"), bus.connect("b")
    got: list[tuple[str, bytes]] = []
    b.subscribe(inbox_key("r", "f1"), lambda key, payload: got.append((key, payload)))
    buffer = bytearray(b"one")
    a.publish(data_key("r", "leader", "f1"), buffer)
    buffer[:] = b"xxx"  # the bus froze a copy
    a.publish(data_key("r", "f2", "f1"), b"two")
    assert got == []
    assert scheduler.run() == 2
    assert got == [("lftrack/r/leader/f1", b"one"), ("lftrack/r/f2/f1", b"two")]


def test_close_discards_pending_deliveries_and_frees_the_name() -> None:
    scheduler = StepScheduler()
    bus = MemoryBus(scheduler)
    a, b = bus.connect("a"), bus.connect("b")
    got: list[bytes] = []
    b.subscribe("**", lambda key, payload: got.append(payload))
    a.publish("k", b"in flight")
    b.close()
    scheduler.run()
    assert got == [] and b.statistics().delivered == 0
    with pytest.raises(ValueError, match="already connected"):
        bus.connect("a")
    assert bus.connect("b").name == "b"
    assert "closed" in repr(b) and b.closed


def test_tokens_are_reference_counted() -> None:
    scheduler = StepScheduler()
    bus = MemoryBus(scheduler)
    watcher, first, second = bus.connect("w"), bus.connect("1"), bus.connect("2")
    events: list[tuple[str, bool]] = []
    watcher.watch_tokens(alive_pattern("r"), lambda key, alive: events.append((key, alive)))
    key = alive_key("r", "f1")
    first.declare_token(key)
    second.declare_token(key)
    first.close()
    scheduler.run()
    assert events == [(key, True)]
    second.close()
    scheduler.run()
    assert events == [(key, True), (key, False)]


def test_reliable_publish_is_publish() -> None:
    scheduler = StepScheduler()
    bus = MemoryBus(scheduler)
    a = bus.connect("a")
    got: list[bytes] = []
    a.subscribe("k", lambda key, payload: got.append(payload))
    a.reliable_publish("k", b"t")
    scheduler.run()
    assert got == [b"t"] and a.statistics().published == 1
