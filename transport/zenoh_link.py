"""Eclipse Zenoh transport; the only module of lftrack that imports ``zenoh``.

zenoh-python 1.10 has no asyncio API: callbacks run on zenoh-owned threads (directly, ``indirect=False``: no
Python thread per subscriber), so each one here only copies the bytes out of the sample and hands them to the
owner's loop (a bounded per-subscription queue, one ``loop.call_soon_threadsafe`` per burst, drained in slices: a
flood of samples cannot starve the loop's timers); handlers run on the loop thread. A sample larger than
``ZenohOptions.max_payload`` is not copied at all: the handler gets an
:class:`~lftrack.transport.base.OversizePayload` (its size, no bytes), which every size check rejects.

:data:`TUNED_CONFIG` (unless a config file is given): multicast scouting off (explicit
endpoints only); gossip off, so each pair of peers has exactly the one link its explicit endpoints make
(with gossip, peers also dial back, and after a partition heals the two half-sessions can merge into a
dead one: eclipse-zenoh/zenoh#2806, seen here in 4 of 9 healed partitions);
listening on loopback only (``tcp/127.0.0.1:0`` for a peer; zenoh's default, ``tcp/[::]:0``, is every
interface: give ``-l`` to be reachable from other machines); ``scouting/delay`` 100 ms (``open()`` waits at
most that for its connect endpoints); lease 2000 ms with 4 keep-alives per lease (a hung or cut-off peer is
declared dead after 2 s instead of 10 s; a closed or killed one, TCP reset, at once); connect retry 250 ms
doubling to 1000 ms (a restarted peer is back within ~1 s); unicast open/accept timeouts
2000 ms (a handshake with a hung peer is given up after 2 s instead of 10 s).
``ZENOH_RUNTIME`` defaults to :data:`DEFAULT_ZENOH_RUNTIME` (4 rx workers, zenoh's default
is 2); it only counts if set before zenoh starts, hence before ``import zenoh``.

QoS: estimates are latest-value data, so :meth:`ZenohTransport.publish` uses
``CongestionControl.DROP`` (a stale estimate is worth less than a fresh one) and priority ``DATA_HIGH``, not
``express``: a lone sample goes out as soon as the link is free either way (the same latency here), while an
express one costs a frame and a write of its own (1.3-1.6x the CPU of a put paced as an agent's, ~7x in
bursts); :meth:`ZenohTransport.reliable_publish` (telemetry) uses ``BLOCK`` at ``DATA_LOW``, a separate queue that
cannot starve estimates.

Estimates for the session's own subscriptions (an agent host's neighbours) skip zenoh: :meth:`ZenohTransport.publish`
hands them to those subscriptions itself (:class:`_LocalRoutes`), and puts them on the wire only while a subscriber
of another session matches the key (a publisher to remote sessions only, with a matching listener).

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
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping
from contextlib import suppress
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from lftrack.transport.base import Handler, OversizePayload, TokenHandler, TransportStatistics
from lftrack.transport.errors import BrokenTransportError, ClosedTransportError
from lftrack.transport.keys import validate_key_expr

DEFAULT_ZENOH_RUNTIME = "(rx: (worker_threads: 4))"
os.environ.setdefault("ZENOH_RUNTIME", DEFAULT_ZENOH_RUNTIME)

import zenoh  # noqa: E402  (after ZENOH_RUNTIME is set)

__all__ = [
    "DEFAULT_MAX_PAYLOAD",
    "DEFAULT_ZENOH_RUNTIME",
    "TUNED_CONFIG",
    "ZenohOptions",
    "ZenohTransport",
    "free_port",
    "free_tcp_endpoint",
]

_log = logging.getLogger(__name__)

DRAIN_SLICE = 64  # samples delivered per loop callback before the loop gets to run its timers
MAX_QUEUED = 1024  # samples waiting for the loop, per subscription; beyond, the oldest is dropped
DEFAULT_MAX_PAYLOAD = 65536  # bytes: far above any lftrack payload (estimates <= 4096, starts <= 256)

#: Config overrides applied on top of zenoh's defaults (see the module docstring), JSON5 values.
TUNED_CONFIG: Mapping[str, str] = MappingProxyType(
    {
        "scouting/multicast/enabled": "false",
        "scouting/gossip/enabled": "false",
        "listen/endpoints": '{"router": ["tcp/127.0.0.1:7447"], "peer": ["tcp/127.0.0.1:0"], "client": []}',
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
    "express": False,  # zenoh batches what is queued: less CPU per put, same latency (BENCHMARKS "Agent host")
}
_RELIABLE_QOS: dict[str, Any] = {
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "priority": zenoh.Priority.DATA_LOW,
    "express": False,
}
_BULK_QOS: dict[str, Any] = {  # telemetry chunks: never block an agent's loop; a dropped chunk is fetched later
    "congestion_control": zenoh.CongestionControl.DROP,
    "priority": zenoh.Priority.BACKGROUND,
    "express": False,
}
MAX_REPLIES = 64  # replies kept per query (a query fans out to every matching queryable)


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
    max_payload: int = DEFAULT_MAX_PAYLOAD  # bytes: larger samples are not copied (OversizePayload)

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


LISTEN_PORTS = (10_000, 32_767)  # where free_port looks first: below Linux's default ephemeral range
_handed_out: set[int] = set()  # ports this process gave out: not given twice


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for ``bind(0)`` and the source ports of outgoing connections."""
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        return 32_768, 60_999
    return low, high


def free_port(host: str = "127.0.0.1", *, tries: int = 200) -> int:
    """A TCP port on ``host`` nobody listens on right now, for a process that will listen on it later.

    Picked at random outside the kernel's ephemeral range: a port from ``bind(0)`` is from the range the kernel
    also takes the source port of every outgoing connection from, so on a busy loopback (a Zenoh mesh dials
    dozens of connections) one of them can take it before its listener binds it (seen: an agent that died
    with "Address already in use" before its run). Never the same port twice in one process. Falls back to
    ``bind(0)`` when no port outside the range is free. An address this machine does not have (or a name that
    does not resolve) raises :class:`OSError` saying so, at once."""
    import errno
    import random

    try:  # resolved once: a name is not looked up again for every port tried
        family, _, _, _, address = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        raise OSError(f"cannot listen on {host!r}: {exc.strerror or exc}") from exc
    low, high = _ephemeral_range()
    outside = [r for r in ((LISTEN_PORTS[0], min(LISTEN_PORTS[1], low - 1)),
                           (max(LISTEN_PORTS[0], high + 1), 65_535)) if r[1] > r[0]]
    candidates = [random.randint(*random.choice(outside)) for _ in range(tries)] if outside else []
    for port in [*candidates, 0]:
        if port in _handed_out:
            continue
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            try:
                sock.bind((address[0], port, *address[2:]))
            except OSError as exc:
                if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                    continue  # taken (or reserved): the next one
                raise OSError(exc.errno, f"cannot listen on {host!r}: {exc.strerror}") from exc
            port = sock.getsockname()[1]
        _handed_out.add(port)
        return port
    raise OSError(f"no free TCP port on {host}")


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``"tcp/<host>:<port>"`` for a :func:`free_port` (free right now; see there why it stays free)."""
    port = free_port(host)
    return f"tcp/[{host}]:{port}" if ":" in host else f"tcp/{host}:{port}"


class _Resources:
    """Everything a transport declared, released once (by close, GC or the exit hook)."""

    def __init__(self, session: zenoh.Session, *, owns_session: bool = True) -> None:
        self.session, self.owns_session = session, owns_session
        self.publishers: dict[str, _Estimate] = {}  # estimates (publish)
        self.reliable: dict[str, zenoh.Publisher] = {}
        self.bulk: dict[str, zenoh.Publisher] = {}
        self.subscribers: list[Any] = []  # subscribers and queryables
        self.tokens: dict[str, zenoh.LivelinessToken] = {}

    def release(self) -> None:
        entities: list[Any] = [*self.subscribers, *self.tokens.values()]
        entities += [*self.publishers.values(), *self.reliable.values(), *self.bulk.values()]
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with a broken session: nothing to free
                _log.debug("undeclare failed during close: %s", exc)
        for container in (self.subscribers, self.tokens, self.publishers, self.reliable, self.bulk):
            container.clear()
        if not self.owns_session:
            return
        try:
            self.session.close()
        except zenoh.ZError as exc:
            _log.debug("session close failed: %s", exc)


class _Inbox:
    """Samples of one subscription on their way to the loop: one wake-up per burst, drained in slices.

    The zenoh thread appends under a lock and wakes the loop only if no drain is pending (one
    ``call_soon_threadsafe`` per burst instead of one per sample); the loop delivers at most :data:`DRAIN_SLICE`
    samples per callback and then yields (``call_soon``), so a flood cannot hold off its timers. Order is kept.
    Bounded: beyond :data:`MAX_QUEUED` waiting samples the oldest is dropped (counted in :attr:`overflowed`), as
    zenoh's own ``CongestionControl.DROP`` would: the data here is latest-value data.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, deliver: Any) -> None:
        self._loop, self._deliver = loop, deliver
        self._queue: deque[tuple[str, bytes]] = deque()
        self._lock = threading.Lock()
        self._scheduled = False
        self.overflowed = 0
        self._loop_thread = threading.get_ident()  # subscriptions are made on the loop's thread

    def push(self, key: str, data: bytes) -> None:  # zenoh thread, or the loop's (a put of its own session)
        with self._lock:
            if len(self._queue) >= MAX_QUEUED:
                self._queue.popleft()
                self.overflowed += 1
            self._queue.append((key, data))
            if self._scheduled:
                return
            self._scheduled = True
        with suppress(RuntimeError):  # RuntimeError: the loop is closed, its owner gone
            if threading.get_ident() == self._loop_thread:  # inside a put of this session: no self-pipe write
                self._loop.call_soon(self._drain)
            else:
                self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:  # loop thread
        queue, deliver = self._queue, self._deliver
        with self._lock:
            batch = [queue.popleft() for _ in range(min(DRAIN_SLICE, len(queue)))]
            more = bool(queue)
            self._scheduled = more
        for key, data in batch:
            deliver(key, data)
        if more:
            self._loop.call_soon(self._drain)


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


class _LocalRoutes:
    """The subscriptions of one session, shared by its transports (:meth:`ZenohTransport.share`): estimates published
    in the session are handed to them here, without a zenoh ``put``.

    An agent host's neighbours mostly talk inside one session. Through zenoh, each such message costs a ``put``
    (routing, and a release and re-take of the GIL, behind any zenoh thread waiting for it) and a callback with a
    ``Sample``; handed over here it is one Python call, to the same hand-off to the subscriber's loop, with the same
    key and bytes, inside the publish as zenoh does it. Estimates are still put on the wire when a subscriber
    elsewhere matches their key (:class:`_Estimate`)."""

    def __init__(self) -> None:
        self._routes: list[tuple[object, zenoh.KeyExpr, Callable[[str, bytes], None]]] = []
        self._of: dict[str, list[tuple[object, Callable[[str, bytes], None]]]] = {}  # per key: (owner, deliver)
        self._delivers: dict[str, tuple[Callable[[str, bytes], None], ...]] = {}
        self.closed = False  # the session is closed (its owner closed): shares can no longer publish

    def add(self, owner: object, key_expr: str, deliver: Callable[[str, bytes], None]) -> None:
        expr = zenoh.KeyExpr(key_expr)
        self._routes.append((owner, expr, deliver))
        for key, found in self._of.items():  # keys already resolved: only those the new subscription matches
            if expr.intersects(key):
                found.append((owner, deliver))
                self._delivers[key] = tuple(d for _, d in found)

    def drop(self, owner: object) -> None:
        self._routes = [r for r in self._routes if r[0] is not owner]
        for key, found in self._of.items():
            if any(o is owner for o, _ in found):
                found[:] = [(o, d) for o, d in found if o is not owner]
                self._delivers[key] = tuple(d for _, d in found)

    def close(self) -> None:
        self.closed = True
        self._routes, self._of, self._delivers = [], {}, {}

    def of(self, key: str) -> tuple[Callable[[str, bytes], None], ...]:
        """The subscriptions matching the concrete ``key``, in the order they were made."""
        found = self._delivers.get(key)
        if found is None:
            self._of[key] = [(o, d) for o, expr, d in self._routes if expr.intersects(key)]
            found = self._delivers[key] = tuple(d for _, d in self._of[key])
        return found


class _Estimate:
    """A publisher of estimates to other sessions only, and whether any subscriber there matches its key.

    A matching listener keeps :attr:`remote` up to date (a plain store on a zenoh thread); :meth:`wanted` is read
    before each put, which is skipped while no subscriber elsewhere matches. The status is trusted only
    :data:`SETTLE` s after the declaration: a client's router answers a few ms later (before that it says no
    match), and a peer's declarations may still be on their way; until then every estimate is put."""

    SETTLE = 1.0  # s

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.publisher = session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE, **_ESTIMATE_QOS)
        self._lock = threading.Lock()
        self._heard = False  # the listener spoke: its word is newer than any status read here
        self.remote = True
        try:
            self.listener = self.publisher.declare_matching_listener(_direct(self._matching))
            status = bool(self.publisher.matching_status.matching)
        except zenoh.ZError:
            with suppress(zenoh.ZError):
                self.publisher.undeclare()
            raise
        with self._lock:
            if not self._heard:
                self.remote = status
        self._settled = time.monotonic() + self.SETTLE

    def _matching(self, status: zenoh.MatchingStatus) -> None:  # zenoh thread
        with self._lock:
            self._heard, self.remote = True, bool(status.matching)

    def wanted(self) -> bool:
        """Whether to put an estimate on the wire now."""
        return self.remote or time.monotonic() < self._settled

    def undeclare(self) -> None:
        try:
            self.listener.undeclare()
        finally:
            self.publisher.undeclare()


def _direct(callback: Any) -> zenoh.handlers.Callback[Any]:
    """``callback`` run on the zenoh thread that received the sample (``indirect=False``).

    zenoh-python's default (``indirect=True``) starts one Python thread per subscriber and hands each sample to
    it: for a host of many agents, hundreds of threads contending for the GIL, a thread switch per message. Our
    callbacks only copy the bytes and hop to the loop, which is what a zenoh thread may do.
    """
    return zenoh.handlers.Callback(callback, indirect=False)


class ZenohTransport:
    """A :class:`lftrack.transport.base.Transport` over one zenoh session, delivering on ``loop``."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop, *,
                 max_payload: int = DEFAULT_MAX_PAYLOAD, owns_session: bool = True,
                 handoff: _Handoff | None = None, routes: _LocalRoutes | None = None) -> None:
        """Wrap an open session (use :meth:`open`); the transport owns and closes it (not a :meth:`share`)."""
        if isinstance(max_payload, bool) or not isinstance(max_payload, int) or max_payload < 0:
            raise ValueError(f"max_payload must be an int >= 0, got {max_payload!r}")
        self._loop, self._max_payload = loop, max_payload
        self._handoff = handoff or _Handoff(loop)  # liveliness changes, one wake-up per batch
        self._routes = routes or _LocalRoutes()  # the session's subscriptions, for its own estimates
        self._res = _Resources(session, owns_session=owns_session)
        self._finalizer = weakref.finalize(self, self._res.release)
        self._closed = False
        self._published = self._delivered = self._bytes_out = self._bytes_in = 0
        self._inboxes: list[_Inbox] = []
        _OPEN.add(self)

    @classmethod
    def open(cls, options: ZenohOptions, loop: asyncio.AbstractEventLoop) -> ZenohTransport:
        """Open a session (blocks up to ``scouting/delay`` while connecting to the endpoints)."""
        config = options.build_config()
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"cannot open zenoh session ({options}): {exc}") from None
        return cls(session, loop, max_payload=options.max_payload)

    def share(self) -> ZenohTransport:
        """Another transport over this one's session, with its own publishers, subscriptions, tokens and counters.

        Its :meth:`close` undeclares only what it declared (its tokens disappear, its handlers stop), as if a
        process had left; the session stays open until this transport closes. An agent host gives each of its
        agents one, so that an agent ending early looks to the others like a process ending.
        """
        self._check_open("share")
        return ZenohTransport(self._res.session, self._loop, max_payload=self._max_payload, owns_session=False,
                              handoff=self._handoff, routes=self._routes)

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
        """Send latest-value data (DROP under congestion, priority DATA_HIGH): to the subscriptions of this session
        directly (:class:`_LocalRoutes`), on the wire only while a subscriber elsewhere matches ``key``."""
        self._check_open("publish")
        if self._routes.closed:
            raise BrokenTransportError(f"cannot publish on {key!r}: the session is closed")
        out = self._res.publishers.get(key)
        try:
            if out is None:
                validate_key_expr(key, wildcards=False)
                out = self._res.publishers[key] = _Estimate(self._res.session, key)
            for deliver in self._routes.of(key):
                deliver(key, payload)
            if out.wanted():
                out.publisher.put(payload)
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"zenoh refused to publish on {key!r}: {exc}") from None
        self._published += 1
        self._bytes_out += len(payload)

    def reliable_publish(self, key: str, payload: bytes) -> None:
        """Send data that must not be dropped (BLOCK under congestion, priority DATA_LOW)."""
        self._put(self._res.reliable, key, payload, _RELIABLE_QOS)

    def bulk_publish(self, key: str, payload: bytes) -> None:
        """Send bulk data that may be dropped under congestion (priority BACKGROUND): telemetry chunks."""
        self._put(self._res.bulk, key, payload, _BULK_QOS)

    def serve(self, key: str, answer: Callable[[str], bytes | None]) -> None:
        """Answer queries on ``key`` with ``answer(parameters)`` (``None``: no reply).

        ``answer`` runs on a zenoh thread: it must not touch the loop's objects (reading a file is fine)."""
        self._check_open("serve")
        validate_key_expr(key, wildcards=False)

        def on_query(query: zenoh.Query) -> None:  # zenoh thread
            try:
                reply = answer(str(query.parameters))
            except Exception:  # a bad query must not kill zenoh's thread
                _log.exception("queryable %s failed", key)
                return
            if reply is not None:
                with suppress(zenoh.ZError):
                    query.reply(key, reply)

        self._declare(lambda: self._res.session.declare_queryable(key, _direct(on_query)), key)

    async def fetch(self, key_expr: str, parameters: str = "", timeout: float = 5.0) -> list[bytes]:
        """Query ``key_expr`` with ``parameters``; the payloads of the successful replies (at most
        :data:`MAX_REPLIES`), after at most ``timeout`` s."""
        self._check_open("query")
        validate_key_expr(key_expr)
        session = self._res.session

        def query() -> list[bytes]:
            replies = session.get(f"{key_expr}?{parameters}" if parameters else key_expr, timeout=timeout)
            out = []
            for reply in replies:
                if reply.ok is not None and len(out) < MAX_REPLIES:
                    out.append(reply.ok.payload.to_bytes())
            return out

        try:
            return await self._loop.run_in_executor(None, query)
        except zenoh.ZError as exc:
            raise BrokenTransportError(f"query on {key_expr!r} failed: {exc}") from None

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Call ``handler(key, payload)`` on the loop for every sample matching ``key_expr``."""
        self._check_open("subscribe")
        validate_key_expr(key_expr)
        put, limit = zenoh.SampleKind.PUT, self._max_payload
        inbox = _Inbox(self._loop, partial(self._deliver, handler))
        self._inboxes.append(inbox)
        push = inbox.push

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: copy out and hop, nothing else
            if sample.kind == put:
                payload = sample.payload
                size = len(payload)  # before copying: an oversize payload is never copied
                push(str(sample.key_expr), payload.to_bytes() if size <= limit else OversizePayload(size))

        def on_local(key: str, payload: bytes) -> None:  # an estimate of this session (loop thread)
            push(key, payload if len(payload) <= limit else OversizePayload(len(payload)))

        self._declare(lambda: self._res.session.declare_subscriber(key_expr, _direct(on_sample)), key_expr)
        self._routes.add(self, key_expr, on_local)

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
        return TransportStatistics(self._published, self._delivered, self._bytes_out, self._bytes_in,
                                   sum(inbox.overflowed for inbox in self._inboxes))

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call again."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        if self._res.owns_session:
            self._routes.close()
        else:
            self._routes.drop(self)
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
