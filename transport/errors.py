"""Errors raised by the transport package.

The tree::

    TransportError                      base of everything raised on purpose here
    ├── ClosedTransportError            you closed it: publish/subscribe after close()
    ├── BrokenTransportError            something outside failed: the network layer refused to
    │                                   open, declare or send (wraps the zenoh error)
    ├── InvalidKeyError (ValueError)    a run id, agent id or key expression is malformed
    └── WireError (ValueError)          a payload or its envelope was rejected; ``reason`` is
                                        one of :data:`REJECT_REASONS`, ``detail`` says why

``WireError`` is what a receiver counts (by ``reason``) and logs (with ``detail``); an agent
never dies of one. The other three are programming or environment errors and propagate.
"""

from __future__ import annotations

__all__ = [
    "DECODE_REASONS",
    "ENVELOPE_REASONS",
    "REJECT_REASONS",
    "BrokenTransportError",
    "ClosedTransportError",
    "InvalidKeyError",
    "TransportError",
    "WireError",
]

#: Reasons :func:`lftrack.transport.wire.decode` and :func:`~lftrack.transport.wire.decode_start` reject payloads for.
DECODE_REASONS: tuple[str, ...] = (
    "oversize",  # longer than max_size bytes
    "malformed",  # not msgpack, not a map, or trailing bytes
    "version",  # schema version is not one this code reads
    "missing",  # a required key is absent (or there are no estimate fields)
    "type",  # a value has the wrong type or form (e.g. seq is a string, src is not an agent id)
    "non_finite",  # NaN or infinity in the stamp or an estimate (or a start message)
    "dim",  # a vector is not 1..3 float64 values, or the fields disagree in length
    "unknown_field",  # a key or estimate name outside the schema
    "out_of_range",  # a start message's speed or duration outside its bounds
    "clock_skew",  # a start message's run is not within a day of the receiver's wall clock
)
#: Reasons :func:`lftrack.transport.wire.check_envelope` rejects a decoded message for.
ENVELOPE_REASONS: tuple[str, ...] = (
    "key_mismatch",  # the key's run/src/dst disagree with the payload's
    "run_mismatch",  # the message belongs to another run
    "wrong_dst",  # the message is addressed to another agent
    "not_neighbour",  # the sender is not one of the receiver's in-neighbours
)
#: Every reason a :class:`WireError` can carry (a closed set: counters can be pre-allocated).
REJECT_REASONS: tuple[str, ...] = DECODE_REASONS + ENVELOPE_REASONS


class TransportError(Exception):
    """Base class of the errors this package raises on purpose."""


class ClosedTransportError(TransportError):
    """The transport was closed by its owner; open a new one to keep talking."""


class BrokenTransportError(TransportError):
    """The network layer failed (could not open the session, declare or send)."""


class InvalidKeyError(TransportError, ValueError):
    """A run id, agent id or key expression does not have the expected form."""


class WireError(TransportError, ValueError):
    """A payload was rejected.

    Parameters
    ----------
    reason:
        One of :data:`REJECT_REASONS` (short, stable, good for counters).
    detail:
        Human-readable explanation (for logs).
    """

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REJECT_REASONS:
            raise ValueError(f"unknown WireError reason {reason!r}; expected one of {REJECT_REASONS}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self) -> tuple[type[WireError], tuple[str, str]]:
        # Keep the error picklable (it crosses process boundaries in launchers and tests).
        return (type(self), (self.reason, self.detail))
