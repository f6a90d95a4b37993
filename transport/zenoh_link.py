"""Eclipse Zenoh transport; the only module of lftrack that imports ``zenoh``.

zenoh-python 1.10 has no asyncio API: callbacks run on zenoh-owned threads (directly, ``indirect=False``),
so each one here only copies the bytes out of the sample and hands them to the owner's loop
(``loop.call_soon_threadsafe``, once per batch of samples); handlers run on the loop thread.

:data:`TUNED_CONFIG` (unless a config file is given): multicast scouting off (explicit
endpoints only); gossip off, so each pair of peers has exactly the one link its explicit endpoints make
(with gossip, peers also dial back, and after a partition heals the two half-sessions can merge into a
dead one: eclipse-zenoh/zenoh#2806, seen here in 4 of 9 healed partitions);
``scouting/delay`` 100 ms (``open()`` waits at most that for its connect
endpoints); lease 2000 ms with 4 keep-alives per lease (a hung or cut-off peer is declared dead
after 2 s instead of 10 s; a closed or killed one, TCP reset, at once); connect retry 250 ms
doubling to 1000 ms (a restarted peer is back within ~1 s); unicast open/accept timeouts
2000 ms (a handshake with a hung peer is given up after 2 s instead of 10 s).
``ZENOH_RUNTIME`` defaults to :data:`DEFAULT_ZENOH_RUNTIME` (4 rx workers, zenoh's default
is 2); it only counts if set before zenoh starts, hence before ``import zenoh``.

QoS: estimates are latest-value data, so :meth:`ZenohTransport.publish` uses
``CongestionControl.DROP`` (a stale estimate is worth less than a fresh one), ``express`` (no
batching delay) and priority ``DATA_HIGH``; :meth:`ZenohTransport.reliable_publish`
(telemetry) uses ``BLOCK`` at ``DATA_LOW``, a separate queue that cannot starve estimates.

Pitfalls: fork worker processes before opening sessions; close every transport (a callback
subscriber owns a non-daemon thread that hangs interpreter exit; an exit hook closes
forgotten transports as a last resort).
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import threading
import weakref
from collections import deque
from collections.abc import Mapping
from contextlib import suppress
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from lftrack.transport.base import Handler, TokenHandler, TransportStatistics
from lftrack.transport.errors import BrokenTransportError, ClosedTransportError
from lftrack.transport.keys import validate_key_expr

DEFAULT_ZENOH_RUNTIME = "(rx: (worker_threads: 4))"
os.environ.setdefault("ZENOH_RUNTIME", DEFAULT_ZENOH_RUNTIME)

import zenoh  # noqa: E402  (after ZENOH_RUNTIME is set)

__all__ = [
    "DEFAULT_ZENOH_RUNTIME",
    "TUNED_CONFIG",
    "ZenohOptions",
    "ZenohTransport",
    "free_tcp_endpoint",
]

_log = logging.getLogger(__name__)

#: Config overrides applied on top of zenoh's defaults (see the module docstring), JSON5 values.
TUNED_CONFIG: Mapping[str, str] = MappingProxyType(
    {
        "scouting/multicast/enabled": "false",
        "scouting/gossip/enabled": "false",
        "scouting/delay": "100",
        "transport/link/tx/lease": "2000",
        "transport/link/tx/keep_alive": "4",
        "connect/retry": "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}",
        "transport/unicast/open_timeout": "2000",
        "transport/unicast/accept_timeout": "2000",
    }
)

_ESTIMATE_QOS: dict[str, Any] = {
    "congestion_control": zenoh.CongestionControl.DROP,
    "priority": zenoh.Priority.DATA_HIGH,
    "express": True,
}
_RELIABLE_QOS: dict[str, Any] = {
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "priority": zenoh.Priority.DATA_LOW,
    "express": False,
}


@dataclass(slots=True)
class ZenohOptions:
    """How to open a session; the fields mirror zenoh's example flags.

    Precedence: ``config_file`` (else zenoh defaults + :data:`TUNED_CONFIG`), then ``mode``,
    ``connect`` and ``listen`` (when non-empty), then each ``cfg`` entry ``"KEY:VALUE"``
    (``VALUE`` is JSON5, e.g. ``"transport/link/tx/lease:5000"``).
    """

    mode: Literal["peer", "client"] = "peer"  # --mode
    connect: list[str] = field(default_factory=list)  # -e/--connect, e.g. "tcp/10.0.0.2:7447"
    listen: list[str] = field(default_factory=list)  # -l/--listen, e.g. "tcp/0.0.0.0:7447"
    config_file: str | None = None  # -c/--config
    cfg: list[str] = field(default_factory=list)  # --cfg KEY:VALUE

    def build_config(self) -> zenoh.Config:
        """Build the zenoh config; raise ``ValueError`` on a bad mode, endpoint or entry."""
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode must be 'peer' or 'client', got {self.mode!r}")
        if self.config_file is not None:
            try:
                config = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as exc:
                raise ValueError(f"cannot load zenoh config {self.config_file!r}: {exc}") from None
            entries: list[tuple[str, str]] = []
        else:
            config = zenoh.Config()
            entries = list(TUNED_CONFIG.items())
        entries.append(("mode", json.dumps(self.mode)))
        if self.connect:
            entries.append(("connect/endpoints", json.dumps(list(self.connect))))
        if self.listen:
            entries.append(("listen/endpoints", json.dumps(list(self.listen))))
        for entry in self.cfg:
            key, sep, value = entry.partition(":")
            if not sep or not key or not value:
                raise ValueError(f"bad --cfg entry {entry!r}: expected KEY:VALUE with a JSON5 value")
            entries.append((key, value))
        for key, value in entries:
            try:
                config.insert_json5(key, value)
            except zenoh.ZError as exc:
                raise ValueError(f"bad zenoh config entry {key}={value}: {exc}") from None
        return config


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """Return ``"tcp/<host>:<port>"`` for a port free right now (it may be taken later)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port = sock.getsockname()[1]
    return f"tcp/[{host}]:{port}" if family == socket.AF_INET6 else f"tcp/{host}:{port}"


class _Resources:
    """Everything a transport declared, released once (by close, GC or the exit hook)."""

    def __init__(self, session: zenoh.Session, *, owns_session: bool = True) -> None:
        self.session, self.owns_session = session, owns_session
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.reliable: dict[str, zenoh.Publisher] = {}
        self.subscribers: list[zenoh.Subscriber[Any]] = []
        self.tokens: dict[str, zenoh.LivelinessToken] = {}

    def release(self) -> None:
        entities: list[Any] = [*self.subscribers, *self.tokens.values()]
        entities += [*self.publishers.values(), *self.reliable.values()]
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with a broken session: nothing to free
                _log.debug("undeclare failed during close: %s", exc)
        for container in (self.subscribers, self.tokens, self.publishers, self.reliable):
            container.clear()
        if not self.owns_session:
            return
        try:
            self.session.close()
        except zenoh.ZError as exc:
            _log.debug("session close failed: %s", exc)


_OPEN: weakref.WeakSet[ZenohTransport] = weakref.WeakSet()


def _close_all_at_exit() -> None:
    """Close forgotten transports before the interpreter joins non-daemon threads.

    ``atexit`` would run too late: zenoh's callback threads are joined first and never end.
    ``threading._register_atexit`` (as used by ``concurrent.futures``) runs before the join.
    """
    for transport in list(_OPEN):
        transport.close()


threading._register_atexit(_close_all_at_exit)  # type: ignore[attr-defined]


class _Handoff:
    """Samples from zenoh threads to the loop: queued, and the loop woken once per batch, not once per sample.

    ``put`` (any thread) appends and schedules :meth:`drain` only if none is pending; ``drain`` (the loop's
    thread) first clears the flag, then runs what is queued, in arrival order: a sample queued while it runs
    either is among those it runs or schedules the next drain. One per session, shared by its transports.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop, self._queue = loop, deque()
        self._pending = False

    def put(self, deliver: Any, *args: Any) -> None:
        self._queue.append((deliver, args))
        if not self._pending:
            self._pending = True
            with suppress(RuntimeError):  # RuntimeError: the loop is closed, its owner gone
                self._loop.call_soon_threadsafe(self.drain)

    def drain(self) -> None:
        self._pending = False
        queue = self._queue
        for _ in range(len(queue)):  # what came meanwhile waits for the drain it scheduled
            deliver, args = queue.popleft()
            try:
                deliver(*args)
            except Exception as exc:  # as the loop does for a failing callback: report, go on with the rest
                self._loop.call_exception_handler({"message": "zenoh handler failed", "exception": exc})


def _direct(callback: Any) -> zenoh.handlers.Callback[Any]:
    """``callback`` run on the zenoh thread that received the sample (``indirect=False``).

    zenoh-python's default (``indirect=True``) starts one Python thread per subscriber and hands each sample to
    it: for a host of many agents, hundreds of threads contending for the GIL, a thread switch per message. Our
    callbacks only copy the bytes and hop to the loop, which is what a zenoh thread may do.
    """
    return zenoh.handlers.Callback(callback, indirect=False)


class ZenohTransport:
    """A :class:`lftrack.transport.base.Transport` over one zenoh session, delivering on ``loop``."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop, *, owns_session: bool = True,
                 handoff: _Handoff | None = None) -> None:
        """Wrap an open session (use :meth:`open`); the transport owns and closes it (not a :meth:`share`)."""
        self._loop = loop
        self._handoff = handoff or _Handoff(loop)
        self._res = _Resources(session, owns_session=owns_session)
        self._finalizer = weakref.finalize(self, self._res.release)
        self._closed = False
        self._published = self._delivered = self._bytes_out = self._bytes_in = 0
        _OPEN.add(self)

    @classmethod
    def open(cls, options: ZenohOptions, loop: asyncio.AbstractEventLoop) -> ZenohTransport:
        """Open a session (blocks up to ``scouting/delay`` while connecting to the endpoints)."""
        config = options.build_config()
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"cannot open zenoh session ({options}): {exc}") from None
        return cls(session, loop)

    def share(self) -> ZenohTransport:
        """Another transport over this one's session, with its own publishers, subscriptions, tokens and counters.

        Its :meth:`close` undeclares only what it declared (its tokens disappear, its handlers stop), as if a
        process had left; the session stays open until this transport closes. An agent host gives each of its
        agents one, so that an agent ending early looks to the others like a process ending.
        """
        self._check_open("share")
        return ZenohTransport(self._res.session, self._loop, owns_session=False, handoff=self._handoff)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise ClosedTransportError(f"cannot {what}: this zenoh transport is closed")

    def _put(self, cache: dict[str, zenoh.Publisher], key: str, payload: bytes, qos: dict[str, Any]) -> None:
        self._check_open("publish")
        publisher = cache.get(key)
        try:
            if publisher is None:
                validate_key_expr(key, wildcards=False)
                publisher = cache[key] = self._res.session.declare_publisher(key, **qos)
            publisher.put(payload)
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"zenoh refused to publish on {key!r}: {exc}") from None
        self._published += 1
        self._bytes_out += len(payload)

    def publish(self, key: str, payload: bytes) -> None:
        """Send latest-value data (DROP under congestion, express, priority DATA_HIGH)."""
        self._put(self._res.publishers, key, payload, _ESTIMATE_QOS)

    def reliable_publish(self, key: str, payload: bytes) -> None:
        """Send data that must not be dropped (BLOCK under congestion, priority DATA_LOW)."""
        self._put(self._res.reliable, key, payload, _RELIABLE_QOS)

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Call ``handler(key, payload)`` on the loop for every sample matching ``key_expr``."""
        self._check_open("subscribe")
        validate_key_expr(key_expr)
        hand, deliver, put = self._handoff.put, self._deliver, zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: copy out and hop, nothing else
            if sample.kind == put:
                hand(deliver, handler, str(sample.key_expr), sample.payload.to_bytes())

        self._declare(lambda: self._res.session.declare_subscriber(key_expr, _direct(on_sample)), key_expr)

    def declare_token(self, key: str) -> None:
        """Hold a liveliness token on ``key`` until :meth:`close`."""
        self._check_open("declare a token")
        validate_key_expr(key, wildcards=False)
        if key not in self._res.tokens:
            try:
                self._res.tokens[key] = self._res.session.liveliness().declare_token(key)
            except zenoh.ZError as exc:
                raise BrokenTransportError(f"cannot declare token {key!r}: {exc}") from None

    def watch_tokens(self, key_expr: str, handler: TokenHandler) -> None:
        """Report tokens matching ``key_expr``: the existing ones (history), then every change."""
        self._check_open("watch tokens")
        validate_key_expr(key_expr)
        hand, deliver, put = self._handoff.put, self._deliver_token, zenoh.SampleKind.PUT

        def on_token(sample: zenoh.Sample) -> None:  # zenoh thread: hop, nothing else
            hand(deliver, handler, str(sample.key_expr), sample.kind == put)

        liveliness = self._res.session.liveliness()
        self._declare(lambda: liveliness.declare_subscriber(key_expr, _direct(on_token), history=True), key_expr)

    def _declare(self, declare: Any, key_expr: str) -> None:
        try:
            self._res.subscribers.append(declare())
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"cannot subscribe to {key_expr!r}: {exc}") from None

    def statistics(self) -> TransportStatistics:
        """Snapshot of the counters."""
        return TransportStatistics(self._published, self._delivered, self._bytes_out, self._bytes_in)

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call again."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        self._finalizer()

    def _deliver(self, handler: Handler, key: str, payload: bytes) -> None:
        if self._closed:
            return
        self._delivered += 1
        self._bytes_in += len(payload)
        handler(key, payload)

    def _deliver_token(self, handler: TokenHandler, key: str, alive: bool) -> None:
        if not self._closed:
            handler(key, alive)
