"""Transport layer of lftrack: keys, wire format, the Transport protocol and its implementations.

Modules:

- :mod:`transport.keys` — key expressions ``lftrack/<run>/<src>/<dst>``, inboxes, liveliness;
- :mod:`transport.wire` — msgpack codec (schema version 1) with strict validation;
- :mod:`transport.base` — the :class:`Transport` and :class:`Scheduler` protocols;
- :mod:`transport.memory` — in-process :class:`MemoryBus` (tests, virtual time);
- :mod:`transport.zenoh_link` — Eclipse Zenoh; the only module that imports ``zenoh``, so it is
  not imported here: ``from transport.zenoh_link import ZenohTransport`` when you need it;
- :mod:`transport.errors` — the error tree.
"""

from transport.base import Handler, Scheduler, TokenHandler, Transport, TransportStatistics
from transport.errors import (
    BrokenTransportError,
    ClosedTransportError,
    InvalidKeyError,
    TransportError,
    WireError,
)
from transport.memory import MemoryBus, MemoryTransport

__all__ = [
    "BrokenTransportError",
    "ClosedTransportError",
    "Handler",
    "InvalidKeyError",
    "MemoryBus",
    "MemoryTransport",
    "Scheduler",
    "TokenHandler",
    "Transport",
    "TransportError",
    "TransportStatistics",
    "WireError",
]
