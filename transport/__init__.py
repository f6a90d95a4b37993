"""Transport layer of lftrack: keys, wire format, the Transport protocol and its implementations.

Modules:

- :mod:`lftrack.transport.keys` — key expressions ``lftrack/<run>/<src>/<dst>``, inboxes, liveliness;
- :mod:`lftrack.transport.wire` — msgpack codec (schema version 1) with strict validation;
- :mod:`lftrack.transport.base` — the :class:`Transport` and :class:`Scheduler` protocols;
- :mod:`lftrack.transport.memory` — in-process :class:`MemoryBus` (tests, virtual time);
- :mod:`lftrack.transport.zenoh_link` — Eclipse Zenoh; the only module that imports ``zenoh``, so it is
  not imported here: ``from lftrack.transport.zenoh_link import ZenohTransport`` when you need it;
- :mod:`lftrack.transport.errors` — the error tree.
"""

from lftrack.transport.base import Handler, Scheduler, TokenHandler, Transport, TransportStatistics
from lftrack.transport.errors import (
    BrokenTransportError,
    ClosedTransportError,
    InvalidKeyError,
    TransportError,
    WireError,
)
from lftrack.transport.memory import MemoryBus, MemoryTransport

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
