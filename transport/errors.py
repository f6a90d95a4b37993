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
    "shown",
]

SHOWN_MAX = 40  # characters of an untrusted string quoted in an error detail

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
    "unauthorised",  # a start message that is not the coordinator's: no or a wrong authenticator (when the receiver
    #                  holds the run's start token), other parameters than the agent was given, a second different
    #                  start, or a run that is over (a replay)
)
#: Reasons a receiver rejects a decoded message for: :func:`lftrack.transport.wire.check_envelope` (its key, run,
#: receiver and sender) and the agent's guard (its stamp against the receiver's clock, its values against the
#: scenario: :mod:`lftrack.agents.runtime.guard`).
ENVELOPE_REASONS: tuple[str, ...] = (
    "key_mismatch",  # the key's run/src/dst disagree with the payload's
    "run_mismatch",  # the message belongs to another run
    "wrong_dst",  # the message is addressed to another agent
    "not_neighbour",  # the sender is not one of the receiver's in-neighbours
    "future",  # stamped further ahead of the receiver's clock than its bound ([runtime] max_future)
    "implausible",  # a value beyond the receiver's plausibility bound ([runtime] plausible)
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


def shown(value: object, limit: int = SHOWN_MAX) -> str:
    """A short description of an untrusted value for an error detail: never ``repr`` of a container.

    ``repr`` of attacker data is unbounded in size and, for a payload nested ~1000 deep, raises
    ``RecursionError``. Here strings and bytes are quoted up to ``limit`` characters, numbers shown as they
    are (a float's or a 64-bit int's ``repr`` is short), anything else by its type and length.
    """
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, (int, float)):
        text = repr(value)
        return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} digits)"
    if isinstance(value, (str, bytes)):
        text = repr(value[:limit])
        return text if len(value) <= limit else f"{text}... ({len(value)} long)"
    try:
        size = f" of {len(value)}"  # type: ignore[arg-type]
    except TypeError:
        size = ""
    return f"<{type(value).__name__}{size}>"
