"""The Transport protocol that agents talk through, and the Scheduler it delivers on.

A transport moves opaque payloads between agents on zenoh-style keys and reports presence
through liveliness tokens. Its methods are synchronous and are called only from the owner's
event-loop (or scheduler) thread. It never calls a handler from inside ``publish``:
every delivery is scheduled (``call_soon``), so handlers always run later, one at a time,
on the owner's thread. Implementations: :mod:`lftrack.transport.memory` (in-process, any
scheduler, virtual time) and :mod:`lftrack.transport.zenoh_link` (Eclipse Zenoh, asyncio loop).

Shared behaviour, checked by ``tests/transport/test_contract.py``:

- a subscription on a key expression receives every publication on a matching key,
  including the transport's own;
- ``watch_tokens`` first reports the tokens already alive (``alive=True``), then every
  appearance and disappearance; a token disappears when its transport closes, and a key
  held by several transports disappears when the last one lets go;
- after ``close()`` no handler runs any more and ``publish`` raises
  :class:`~lftrack.transport.errors.ClosedTransportError`; ``close()`` is idempotent.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol, runtime_checkable

__all__ = ["Handler", "OversizePayload", "Scheduler", "TokenHandler", "Transport", "TransportStatistics"]

#: Data handler: ``(key, payload)``; always invoked on the owner's loop thread.
Handler = Callable[[str, bytes], None]
#: Liveliness handler: ``(key, alive)``; always invoked on the owner's loop thread.
TokenHandler = Callable[[str, bool], None]


class OversizePayload(bytes):
    """What a transport hands a handler for a payload too large to copy: no bytes, but ``len()`` is its size.

    A transport that receives a payload beyond its ``max_payload`` delivers this instead of copying it, so that
    a multi-megabyte packet costs nothing; every size check (``len(payload) > max_size``, as in
    :func:`~lftrack.transport.wire.decode`) still sees the size it had and rejects it as ``oversize``.
    """

    size: int

    def __new__(cls, size: int) -> OversizePayload:
        obj = super().__new__(cls, b"")
        obj.size = int(size)
        return obj

    def __len__(self) -> int:
        return self.size

    def __repr__(self) -> str:
        return f"OversizePayload({self.size})"


class TransportStatistics(NamedTuple):
    """Counters of one transport since it was opened (immutable snapshot)."""

    published: int  # publish() calls accepted (payloads handed to the network)
    delivered: int  # handler invocations for data (one per matching subscription)
    bytes_out: int  # payload bytes of the accepted publications
    bytes_in: int  # payload bytes of the delivered data (counted per invocation)
    overflowed: int = 0  # received, but dropped because the owner fell too far behind (zenoh: MAX_QUEUED)


class Scheduler(Protocol):
    """Where deliveries run: an asyncio event loop satisfies it, so can a virtual-time runner."""

    def call_soon(self, callback: Callable[[], object], /) -> object:
        """Run ``callback`` soon, on the scheduler's thread, after the current callback."""
        ...

    def call_later(self, delay: float, callback: Callable[[], object], /) -> object:
        """Run ``callback`` after ``delay`` seconds of the scheduler's time."""
        ...


@runtime_checkable
class Transport(Protocol):
    """What an agent needs from the network (see the module docstring for the contract)."""

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on the concrete ``key`` (latest-value data: may be dropped under load)."""
        ...

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Call ``handler(key, payload)`` for every publication on a key matching ``key_expr``."""
        ...

    def declare_token(self, key: str) -> None:
        """Hold a liveliness token on ``key`` until :meth:`close` (idempotent per key)."""
        ...

    def watch_tokens(self, key_expr: str, handler: TokenHandler) -> None:
        """Report tokens matching ``key_expr``: the existing ones, then every change."""
        ...

    def statistics(self) -> TransportStatistics:
        """Snapshot of the counters."""
        ...

    def close(self) -> None:
        """Release everything (tokens are dropped, handlers stop); safe to call again."""
        ...
