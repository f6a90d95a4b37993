"""In-process transport: a hub (:class:`MemoryBus`) and its endpoints (:class:`MemoryTransport`).

Everything happens on the bus's scheduler: a publication schedules one ``call_soon`` per
matching subscription, so handlers never run inside ``publish`` and, with a virtual-time
scheduler, a run is deterministic (deliveries in subscription order, FIFO). Liveliness
tokens are reference-counted per key across the bus, like zenoh's: watchers see a key appear
when its first holder declares it and disappear when its last holder closes.

Usage::

    bus = MemoryBus(asyncio.get_running_loop())
    leader, f1 = bus.connect("leader"), bus.connect("f1")
    f1.subscribe(inbox_key(run, "f1"), on_message)
    leader.publish(data_key(run, "leader", "f1"), payload)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from lftrack.transport.base import Handler, Scheduler, TokenHandler, TransportStatistics
from lftrack.transport.errors import ClosedTransportError
from lftrack.transport.keys import key_matches, validate_key_expr

__all__ = ["MemoryBus", "MemoryTransport"]


@dataclass(frozen=True, slots=True)
class _Subscription:
    owner: MemoryTransport
    key_expr: str
    handler: Handler


@dataclass(frozen=True, slots=True)
class _Watch:
    owner: MemoryTransport
    key_expr: str
    handler: TokenHandler


class MemoryBus:
    """An in-process network: connects named transports that deliver through ``scheduler``."""

    def __init__(self, scheduler: Scheduler) -> None:
        self.scheduler = scheduler
        self._endpoints: dict[str, MemoryTransport] = {}
        self._subscriptions: list[_Subscription] = []
        self._routes: dict[str, list[_Subscription]] = {}  # key -> matching subscriptions (cleared on change)
        self._watches: list[_Watch] = []
        self._tokens: dict[str, int] = {}  # key -> number of open transports holding it

    def connect(self, name: str) -> MemoryTransport:
        """Open a transport called ``name`` (unique among the open ones; used in messages)."""
        if name in self._endpoints:
            raise ValueError(f"a transport named {name!r} is already connected; close it first")
        transport = MemoryTransport(self, name)
        self._endpoints[name] = transport
        return transport

    # -- called by MemoryTransport ---------------------------------------------------------------

    def _publish(self, key: str, payload: bytes) -> None:
        call_soon = self.scheduler.call_soon
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = [s for s in self._subscriptions if key_matches(s.key_expr, key)]
        for sub in route:
            call_soon(partial(sub.owner._deliver, sub.handler, key, payload))

    def _subscribe(self, sub: _Subscription) -> None:
        self._subscriptions.append(sub)
        self._routes.clear()

    def _watch(self, watch: _Watch) -> None:
        self._watches.append(watch)
        for key in list(self._tokens):
            if key_matches(watch.key_expr, key):
                self._notify(watch, key, True)

    def _add_token(self, key: str) -> None:
        count = self._tokens.get(key, 0)
        self._tokens[key] = count + 1
        if count == 0:
            self._notify_all(key, True)

    def _drop_token(self, key: str) -> None:
        count = self._tokens.pop(key) - 1
        if count:
            self._tokens[key] = count
        else:
            self._notify_all(key, False)

    def _notify_all(self, key: str, alive: bool) -> None:
        for watch in self._watches:
            if key_matches(watch.key_expr, key):
                self._notify(watch, key, alive)

    def _notify(self, watch: _Watch, key: str, alive: bool) -> None:
        self.scheduler.call_soon(partial(watch.owner._deliver_token, watch.handler, key, alive))

    def _disconnect(self, transport: MemoryTransport) -> None:
        self._subscriptions = [s for s in self._subscriptions if s.owner is not transport]
        self._routes.clear()
        self._watches = [w for w in self._watches if w.owner is not transport]
        for key in transport._tokens:
            self._drop_token(key)
        del self._endpoints[transport.name]


class MemoryTransport:
    """One endpoint of a :class:`MemoryBus`; implements :class:`lftrack.transport.base.Transport`."""

    def __init__(self, bus: MemoryBus, name: str) -> None:
        self.name = name
        self._bus = bus
        self._closed = False
        self._tokens: list[str] = []
        self._valid_keys: set[str] = set()
        self._published = self._delivered = self._bytes_out = self._bytes_in = 0

    def __repr__(self) -> str:
        return f"<MemoryTransport {self.name!r}{' closed' if self._closed else ''}>"

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise ClosedTransportError(f"cannot {what}: transport {self.name!r} is closed")

    def publish(self, key: str, payload: bytes) -> None:
        """Schedule delivery of ``payload`` to every subscription matching ``key``."""
        self._check_open("publish")
        if key not in self._valid_keys:  # a run publishes on few keys: check each once
            validate_key_expr(key, wildcards=False)
            self._valid_keys.add(key)
        payload = bytes(payload)  # freeze: the sender may reuse a bytearray
        self._published += 1
        self._bytes_out += len(payload)
        self._bus._publish(key, payload)

    reliable_publish = publish  # in memory nothing is ever dropped: same as publish

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Call ``handler(key, payload)`` for later publications on keys matching ``key_expr``."""
        self._check_open("subscribe")
        validate_key_expr(key_expr)
        self._bus._subscribe(_Subscription(self, key_expr, handler))

    def declare_token(self, key: str) -> None:
        """Hold a liveliness token on ``key`` until :meth:`close`."""
        self._check_open("declare a token")
        validate_key_expr(key, wildcards=False)
        if key not in self._tokens:
            self._tokens.append(key)
            self._bus._add_token(key)

    def watch_tokens(self, key_expr: str, handler: TokenHandler) -> None:
        """Report existing tokens matching ``key_expr`` (alive=True), then every change."""
        self._check_open("watch tokens")
        validate_key_expr(key_expr)
        self._bus._watch(_Watch(self, key_expr, handler))

    def statistics(self) -> TransportStatistics:
        """Snapshot of the counters."""
        return TransportStatistics(self._published, self._delivered, self._bytes_out, self._bytes_in)

    def close(self) -> None:
        """Drop tokens and subscriptions; pending deliveries to this transport are discarded."""
        if self._closed:
            return
        self._closed = True
        self._bus._disconnect(self)
        self._tokens.clear()

    def _deliver(self, handler: Handler, key: str, payload: bytes) -> None:
        if self._closed:
            return
        self._delivered += 1
        self._bytes_in += len(payload)
        handler(key, payload)

    def _deliver_token(self, handler: TokenHandler, key: str, alive: bool) -> None:
        if not self._closed:
            handler(key, alive)
